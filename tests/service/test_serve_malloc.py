"""glibc malloc's thresholds fixed by ``quaketag serve`` (issue 7: the soak's flat RSS).

By default a freed large block raises glibc's mmap threshold to its size, so later blocks
of that size come from the arena heaps and stay resident there after they are freed. With
:meth:`service.serve.MallocTrim.fix_thresholds` they keep their own mapping, and so does a
block the size of zenoh's receive buffers (48 KiB over loopback here, up to 64 KiB; below
glibc's default threshold of 128 KiB) that the heap has no room for. Each case runs in a
fresh interpreter (the thresholds are process-wide); ``mallinfo2().hblks`` counts the blocks
malloc has mapped on their own.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from service.serve import MALLOC_MMAP_THRESHOLD_BYTES, MALLOC_TRIM_EVERY_S, MallocTrim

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
blocks = [libc.malloc(int(sys.argv[2])) for _ in range(int(sys.argv[3]))]
print(libc.mallinfo2().hblks - before)
for block in blocks:
    libc.free(block)
"""


ZENOH_RX_BUFFER_BYTES = (48 << 10, 65_535)
"""What zenoh's receive task allocates per batch read: the TCP link's MTU, 64 KiB rounded
down to the socket's MSS (48 KiB over this machine's loopback), up to 64 KiB."""


def _blocks_mapped_for(mode: str, size_bytes: int, count: int = 1) -> int:
    """Of ``count`` blocks of ``size_bytes`` allocated together, how many malloc mapped."""
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode, str(size_bytes), str(count)],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    return int(out.stdout)


def test_a_large_block_keeps_its_own_mapping_after_a_larger_one_was_freed():
    assert _blocks_mapped_for("fixed", 2 << 20) == 1


def test_without_the_fix_glibc_serves_it_from_the_heap():
    """The contrast the fix is for (and proof that the probe can tell)."""
    assert _blocks_mapped_for("default", 2 << 20) == 0


@pytest.mark.parametrize("size_bytes", ZENOH_RX_BUFFER_BYTES)
def test_zenoh_receive_buffers_beyond_the_heap_get_their_own_mappings(size_bytes):
    """Half a thousand phones' second in zenoh's receive buffers: unmapped when their
    samples go, instead of lying free in a zenoh thread's arena. glibc takes a block from
    the heap's free space while it has some, whatever the threshold: most, not all."""
    assert MALLOC_MMAP_THRESHOLD_BYTES <= size_bytes
    assert _blocks_mapped_for("fixed", size_bytes, 500) >= 400
    assert _blocks_mapped_for("default", size_bytes, 500) == 0


def test_malloc_trim_runs_at_most_every_interval():
    times = iter([100.0, 101.0, 100.0 + MALLOC_TRIM_EVERY_S, 100.1 + MALLOC_TRIM_EVERY_S])
    trim = MallocTrim(clock=lambda: next(times))
    assert [trim.maybe_trim() for _ in range(4)] == [True, False, True, False]
