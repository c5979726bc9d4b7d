"""Smoke tests of the benchmark scripts in examples/: they run end to end on tiny sizes.

The figures themselves are not checked here (performance is measured by the scripts, not
by timed unit tests); a broken import, API change or sign-check failure makes the script
exit non-zero, which these tests catch.
"""

import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.mark.slow
def test_benchmark_estimator_quick():
    # --quick: 128 px images, a 2x2x2 bias grid, few trials and repetitions (~5-10 s on an
    # idle 2-core machine). A subprocess keeps the script's own warnings policy and state.
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / "benchmark_estimator.py"), "--quick", "--trials", "6", "--reps", "2"],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proc.stdout
    # every section ran and the README table was printed
    for marker in ("== 1. Noise-free bias", "== 2-3. Precision", "== 4. Speed", "== 5. Peers",
                   "| method | bias px"):
        assert marker in out, marker


@pytest.mark.slow
def test_benchmark_stack_quick():
    # --quick: 512 x 512 and 856 x 1024 tracking stacks of 6 frames, a 12-frame throughput
    # stack of 256 x 256 (serial, 2 processes, a 2-worker Dask cluster) and a 200-frame memory
    # stack; the script asserts that every frame is measured.
    proc = subprocess.run([sys.executable, str(EXAMPLES / "benchmark_stack.py"), "--quick"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proc.stdout
    for marker in ("tracking: measure_stack over", "periodic    856x1024", "coded       512x512",
                   "stack runner's own time", "processes (workers=2)", "dask LocalCluster", "peak(long) / peak(short)"):
        assert marker in out, marker


@pytest.mark.slow
def test_benchmark_robot_setup_runs():
    # the named case and one random view of the robot paper's camera, without worker
    # processes (~10 s on an idle machine); the script exits non-zero on any wrong position
    proc = subprocess.run([sys.executable, str(EXAMPLES / "benchmark_robot_setup.py"), "--trials", "1", "--workers", "1"],
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for marker in ("named case (middle, theta = 0): right", "random views:", "time per measure"):
        assert marker in proc.stdout, marker


@pytest.mark.slow
def test_benchmark_view_error_runs():
    # two views at 6.43 px per period (~10 s on an idle machine)
    proc = subprocess.run([sys.executable, str(EXAMPLES / "benchmark_view_error.py"), "--periods", "6.43",
                           "--thetas", "0.3", "--views", "2"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "| 6.43 | 0.3 |" in proc.stdout and "largest noise-free error" in proc.stdout
