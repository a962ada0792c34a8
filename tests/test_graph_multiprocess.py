"""The graph as separate processes through `ros2 run` (real Fast DDS between processes)."""
import json
import os
import signal
import subprocess
import sys
import time

from helpers import REPO


def sls_uq(*args, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "sls_uq_monitor", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO, start_new_session=True, **kwargs)


def test_run_through_ros2_run_completes_and_exits_cleanly():
    proc = sls_uq("run", "--config", "paper-uniform", "--iterations", "60", "--no-record", "--no-monitor", "--json")
    try:
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["ticks"] == 60 and not summary["interrupted"]
    assert set(summary["exit_codes"]) == {"thermal_plant", "thermal_camera", "pid_controller"}
    assert all(code in (0, -signal.SIGINT) for code in summary["exit_codes"].values()), summary
    assert 0 < summary["final_power_w"] <= 2.3


def test_ctrl_c_stops_every_process_cleanly():
    proc = sls_uq("run", "--iterations", "100000", "--no-record", "--no-monitor", "--json", "--realtime")
    try:
        time.sleep(8)  # let the nodes start and the run begin (any progress is fine)
        assert proc.poll() is None, proc.communicate()
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["interrupted"]
    assert all(code in (0, -signal.SIGINT) for code in summary["exit_codes"].values()), summary


def test_bad_scenario_is_refused_before_anything_starts(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text((REPO / "sls_uq_monitor/sls_uq_monitor/scenarios/paper_gaussian.yaml").read_text()
                   .replace("control_rate_hz: 4.0", "control_rate_hz: 5.0"))
    proc = sls_uq("run", "--config", str(bad), "--no-record", "--no-monitor")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert "control_rate_hz" in err and "64" in err
