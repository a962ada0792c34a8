"""Issue #14 item 3: `sls-uq run --realtime` ends when the plant completes, and lists the ticks
that went unanswered, instead of waiting for its --timeout."""
import json
import os
import signal
import subprocess
import sys
import time

from helpers import REPO
from sls_uq_monitor import runner

TIMEOUT = 300.0     # large on purpose: the run must end on the plant's completion, not on this
FAKE_CONTROLLER = [sys.executable, str(REPO / "tests" / "fake_controller.py")]


def test_realtime_run_ends_on_completion_and_lists_unanswered_ticks():
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "sls_uq_monitor", "run", "--realtime", "--control-rate", "16",
                             "--iterations", "80", "--no-record", "--json", "--timeout", str(TIMEOUT)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=TIMEOUT + 60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    wall = time.monotonic() - t0
    summary = json.loads(out)
    # In real time nothing waits for the monitor: a stall of its process longer than its frame
    # queue (seen once in CI beside the other test worker: ticks 14-22 without a status) loses
    # frames, and the run then exits 2 naming those ticks -- by design (issue #11). Anything
    # else missing is a failure here.
    monitor_gap = proc.returncode == 2 and summary["monitor_missing_ticks"] and summary["missing_ticks"] == []
    assert proc.returncode == 0 or monitor_gap, (out, err)      # (the summary names what is missing)
    assert wall < 60, summary           # 5 s of ticks: it did not wait for the 300 s timeout
    assert isinstance(summary["unanswered_ticks"], list) and summary["missing_ticks"] == []
    assert set(summary["unanswered_ticks"]) <= set(range(80))
    assert set(summary["monitor_missing_ticks"]) <= set(range(80))
    assert summary["ticks"] == 80 - len(summary["unanswered_ticks"])
    assert summary["completion"] in ("answers", "plant log", "last clock")
    assert summary["data_missing"] == bool(monitor_gap)


def test_a_tick_without_answer_does_not_make_the_runner_wait_for_its_timeout(monkeypatch):
    """The measured fault: the controller never answers tick 5 and the last tick 39. The plant
    completes anyway (real time); the runner ends and names both ticks."""
    monkeypatch.setitem(runner.NODE_COMMANDS, "pid_controller", FAKE_CONTROLLER)
    monkeypatch.setenv("SLS_FAKE_SKIP_TICKS", "5,39")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(REPO / "tests"), os.environ.get("PYTHONPATH", "")]))
    t0 = time.monotonic()
    result = runner.run(realtime=True, control_rate=16, iterations=40, record=False, monitor=False,
                        timeout=TIMEOUT, progress=False)
    assert time.monotonic() - t0 < 60
    assert {5, 39} <= set(result.unanswered_ticks), result
    assert result.completion in ("plant log", "last clock") and result.missing_ticks == []
    assert not result.data_missing and not result.interrupted   # real time: listed, not a failure
    assert result.ticks == 40 - len(result.unanswered_ticks)


def test_a_monitor_that_skipped_ticks_fails_the_run_loudly(monkeypatch, capsys):
    """Issue #11: `sls-uq run` names the ticks the monitor published no status for and exits 2."""
    monkeypatch.setitem(runner.NODE_COMMANDS, "uq_monitor", [sys.executable, str(REPO / "tests" / "fake_monitor.py")])
    monkeypatch.setenv("SLS_FAKE_SKIP_TICKS", "3,7")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(REPO / "tests"), os.environ.get("PYTHONPATH", "")]))
    result = runner.run(iterations=20, record=False, timeout=TIMEOUT, progress=False)
    assert result.monitor_missing_ticks == [3, 7] and result.data_missing, result
    assert result.missing_ticks == [] and result.unanswered_ticks == []


def test_lockstep_waits_for_a_slow_monitor_so_every_tick_gets_its_status(monkeypatch):
    """Issue #11: a monitor slower than the loop (0.25 s a tick; 40 ticks = 10 s, more than the ~2 s the
    plant alone takes plus the runner's 5 s grace) still has every tick's status: the plant waits for it."""
    monkeypatch.setitem(runner.NODE_COMMANDS, "uq_monitor", [sys.executable, str(REPO / "tests" / "fake_monitor.py")])
    monkeypatch.setenv("SLS_FAKE_DELAY_S", "0.25")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(REPO / "tests"), os.environ.get("PYTHONPATH", "")]))
    t0 = time.monotonic()
    result = runner.run(iterations=40, record=False, timeout=TIMEOUT, progress=False)
    assert result.monitor_missing_ticks == [] and not result.data_missing, result
    assert time.monotonic() - t0 > 40 * 0.25 * 0.9    # it went at the monitor's pace
