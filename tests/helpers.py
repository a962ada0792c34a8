"""Helpers shared by the tests (import: `from helpers import ...`)."""
import subprocess
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "sls_uq_monitor" / "sls_uq_monitor" / "scenarios"
GAUSSIAN_YAML = SCENARIOS / "paper_gaussian.yaml"
UNIFORM_YAML = SCENARIOS / "paper_uniform.yaml"


def ros2_run(*args, **popen_kwargs) -> subprocess.Popen:
    """Start `ros2 run ...` in its own process group (so a test can kill the whole tree)."""
    return subprocess.Popen(["ros2", "run", *args], start_new_session=True, text=True, **popen_kwargs)


def spin_until(executor, predicate, timeout_s: float) -> bool:
    """Spin ``executor`` until ``predicate()`` holds or ``timeout_s`` wall seconds passed.

    Timeouts here only bound a test that is stuck; no test asserts on speed."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        executor.spin_once(timeout_sec=0.05)
    return True
