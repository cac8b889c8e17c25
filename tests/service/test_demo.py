"""`quaketag demo` (what `make demo` runs): simulate, serve, replay, tag, stop, end to end."""

import subprocess
import sys


def test_the_demo_runs_end_to_end_and_prints_the_tag_beside_the_truth(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "cli", "demo", "--out", str(tmp_path / "demo")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "  tag: " in done.stdout and "(true " in done.stdout
    assert "the service stopped cleanly" in done.stdout
