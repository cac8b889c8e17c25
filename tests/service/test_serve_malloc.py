"""glibc malloc's thresholds fixed by ``quaketag serve`` (issue 7: the soak's flat RSS).

By default a freed large block raises glibc's mmap threshold to its size, so later blocks
of that size come from the arena heaps and stay resident there after they are freed. With
:meth:`service.serve.MallocTrim.fix_thresholds` they keep their own mapping. Each case runs in
a fresh interpreter (the thresholds are process-wide); ``mallinfo2().hblks`` counts the
blocks malloc has mapped on their own.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from service.serve import MALLOC_TRIM_EVERY_S, MallocTrim

REPO = Path(__file__).resolve().parents[2]

PROBE = """
import ctypes, sys
from service.serve import MallocTrim

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
if sys.argv[1] == "fixed":
    assert MallocTrim().fix_thresholds()
libc.free(libc.malloc(8 << 20))  # glibc's default: the mmap threshold rises to 8 MiB
before = libc.mallinfo2().hblks
block = libc.malloc(2 << 20)
print(libc.mallinfo2().hblks - before)
libc.free(block)
"""


def _blocks_mapped_for_2_mib(mode: str) -> int:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode], cwd=REPO, capture_output=True, text=True, check=True
    )
    return int(out.stdout)


def test_a_large_block_keeps_its_own_mapping_after_a_larger_one_was_freed():
    assert _blocks_mapped_for_2_mib("fixed") == 1


def test_without_the_fix_glibc_serves_it_from_the_heap():
    """The contrast the fix is for (and proof that the probe can tell)."""
    assert _blocks_mapped_for_2_mib("default") == 0


def test_malloc_trim_runs_at_most_every_interval():
    times = iter([100.0, 101.0, 100.0 + MALLOC_TRIM_EVERY_S, 100.1 + MALLOC_TRIM_EVERY_S])
    trim = MallocTrim(clock=lambda: next(times))
    assert [trim.maybe_trim() for _ in range(4)] == [True, False, True, False]
