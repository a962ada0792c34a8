"""The uq_monitor node in the live graph: calibration against the live loop, bad input, and the
multi-process run through `sls-uq run`."""
import json
import math
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from scipy import stats
from sensor_msgs.msg import Image, JointState, Temperature

from helpers import GAUSSIAN_YAML, REPO, spin_until
from monitor_helpers import UqProbe, make_monitor, run_live_graph
from sls_graph import uq_wire
from sls_graph.image import image_from_array
from sls_graph.params import StartupError
from sls_graph.qos import command_qos, sensor_qos
from sls_graph.stamps import ns_to_stamp
from sls_pid_controller.measurement import default_roi

DT_NS = 250_000_000


def all_finite(probe):
    return all(math.isfinite(v) for row in probe.raw for v in row)


# ------------------------------------------------------------------------------ calibration ---
@pytest.fixture(scope="module")
def long_run(ros_context):
    # (the wall-clock watchdogs at 30 s: in one CI run the test process stalled 2 s at tick 1368,
    # the controller commanded its safe power, the plant re-sent the tick and the monitor flagged
    # the duplicate -- correct handling of a stall, which tests/test_stamp_faults*.py and the fault
    # tests check; this run is about calibration and a fault-free monitor)
    return run_live_graph(2300, seed=3, watchdog_s=30.0)


def test_live_error_is_calibrated_against_the_prediction(long_run):
    monitor, probe, plant = long_run
    status = probe.status
    assert [int(s["tick"]) for s in status] == list(range(2300))
    assert [int(e["tick"]) for e in probe.error] == list(range(2300))
    assert all_finite(probe)
    steady = [s for s in status if s["tick"] >= 300]
    errors = {int(e["tick"]): e for e in probe.error}
    live = np.array([s["live_error"] for s in steady])
    lo = np.array([errors[int(s["tick"])]["q0.05"] for s in steady])
    hi = np.array([errors[int(s["tick"])]["q0.95"] for s in steady])
    coverage = float(np.mean((live >= lo) & (live <= hi)))
    cdf = np.array([s["live_error_cdf"] for s in steady])
    ks = stats.kstest(cdf, "uniform")
    print(f"calibration over {len(steady)} ticks: 90 % interval coverage {coverage:.4f}, KS p = {ks.pvalue:.3f}")
    assert abs(coverage - 0.90) <= 0.03
    assert ks.pvalue > 0.01
    assert all(int(s["flags"]) & ~uq_wire.ERROR_LIMIT == 0 for s in status)   # no input problems
    # the twin's state stayed bounded over the run: it does not grow with run length, and holds the
    # sources of at most window + merge_every + 1 ticks (the status is taken before the tick's due
    # merge, which the node runs after publishing): per tick its noise source and at most one
    # marker per clamp step of the PID (three), plus the merge's aggregates and bound carriers
    tracked = [s["tracked_sources"] for s in status]
    assert 1 <= tracked[1] - tracked[0] <= 4
    assert max(tracked[1300:]) <= max(tracked[300:1300])
    assert max(tracked) <= 4 * (monitor.twin.window + monitor.twin.merge_every + 1) + 32


def test_status_is_consistent_with_the_distributions(long_run):
    _, probe, _ = long_run
    s, e, p = probe.status[-1], probe.error[-1], probe.power[-1]
    assert s["tick"] == e["tick"] == p["tick"] == 2299
    assert (s["stamp_sec"], s["stamp_nanosec"]) == divmod(2299 * DT_NS, 10**9)
    assert s["error_mean"] == e["mean"] and s["power_std"] == p["std"]
    assert s["error_ci95_lo"] < e["q0.05"] < e["q0.5"] < e["q0.95"] < s["error_ci95_hi"]
    assert 0 < s["power_ci95_lo"] < s["power_ci95_hi"] <= 2.3
    assert s["error_kurtosis"] == pytest.approx(3.0, abs=0.05)
    assert 0 <= s["live_error_cdf"] <= 1 and s["latency_ms"] > 0
    levels = [d for d in probe.monitor_statuses() if d.name == "uq_monitor: tracking error"]
    assert levels and levels[-1].level == b"\x00"


# ------------------------------------------------------------------------------ bad input -----
class FakeLoop(Node):
    """Publishes frames and controller messages the way the camera / controller would."""

    def __init__(self):
        super().__init__("fake_loop")
        self.image = self.create_publisher(Image, "/sls/camera/image", sensor_qos(True))
        self.measured = self.create_publisher(Temperature, "/sls/controller/measured_temperature", command_qos())
        self.power = self.create_publisher(JointState, "/sls/laser/power", command_qos())

    def frame(self, tick, kind="good"):
        img = np.full((24, 32), 166.0, dtype=np.float32)
        if kind == "nan":
            img[default_roi()] = np.nan
        msg = image_from_array(img, tick * DT_NS, "mlx90640_optical_frame")
        if kind == "malformed":
            msg.height = 10
        self.image.publish(msg)

    def controller(self, tick, measured=166.0, power=1.0):
        if measured is not None:
            t = Temperature()
            ns_to_stamp(tick * DT_NS, t.header.stamp)
            t.temperature = measured
            self.measured.publish(t)
        if power is not None:
            j = JointState()
            ns_to_stamp(tick * DT_NS, j.header.stamp)
            j.name = ["laser"]
            j.effort = [] if power == "empty" else [power]
            self.power.publish(j)


def test_bad_input_keeps_ticking_flags_and_raises_diagnostics(ros_context):
    monitor = make_monitor(GAUSSIAN_YAML, [Parameter("status_timeout", value=0.3)])
    probe = UqProbe()
    fake = FakeLoop()
    ex = SingleThreadedExecutor()
    for n in (monitor, probe, fake):
        ex.add_node(n)
    try:
        assert spin_until(ex, lambda: monitor.status_pub.get_subscription_count() >= 1
                          and fake.image.get_subscription_count() >= 1
                          and fake.power.get_subscription_count() >= 1, 10)

        def step(tick, kind="good", measured=166.0, power=1.0, expect_status=True):
            n = len(probe.status)
            fake.frame(tick, kind)
            spin_until(ex, lambda: False, 0.05)
            fake.controller(tick, measured, power)
            if expect_status:
                assert spin_until(ex, lambda: len(probe.status) > n, 5), f"no status for tick {tick}"
            else:
                spin_until(ex, lambda: False, 0.2)

        step(0)
        step(1, measured=math.nan)                      # NaN controller measurement
        step(1, expect_status=False)                    # duplicated frame (same stamp)
        step(0, expect_status=False)                    # out-of-order frame
        step(2, kind="nan", measured=None)              # non-finite ROI pixels (controller sends no measurement)
        step(3, kind="malformed", measured=None)        # wrong shape
        step(6)                                         # ticks 4 and 5 missing
        step(7, power=math.inf)                         # non-finite power command
        step(8, power="empty")                          # power message without effort
        step(9, measured=None, power=None)              # controller silent: status after status_timeout
        spin_until(ex, lambda: False, 0.3)
    finally:
        for n in (monitor, probe, fake):
            ex.remove_node(n)
            n.destroy_node()
    by_tick = {int(s["tick"]): s for s in probe.status}
    assert sorted(by_tick) == [0, 1, 2, 3, 6, 7, 8, 9]
    assert len(probe.status) == 8 and len(probe.error) == 8 and len(probe.power) == 8
    flags = {k: set(uq_wire.flag_names(s["flags"])) - {"ERROR_LIMIT"} for k, s in by_tick.items()}
    assert flags[0] == set()
    assert flags[1] == {"BAD_MEASUREMENT"} and by_tick[1]["live_error_cdf"] == -1.0
    assert {"DUPLICATE_FRAME", "OUT_OF_ORDER_FRAME", "BAD_FRAME"} <= flags[2]
    assert "BAD_FRAME" in flags[3]
    assert "MISSED_FRAMES" in flags[6] and by_tick[6]["missed_ticks"] == 2
    assert "BAD_POWER" in flags[7] and by_tick[7]["live_power_cdf"] == -1.0
    assert "BAD_POWER" in flags[8]
    assert {"NO_MEASUREMENT", "NO_POWER"} <= flags[9]
    assert monitor.twin.tick == 10                      # advanced for every tick incl. the missing ones
    assert all_finite(probe)                           # never NaN / inf on any /sls/uq topic
    assert by_tick[6]["error_std"] > 0
    msgs = [(d.name, d.level, d.message) for d in probe.monitor_statuses()]
    frames = [m for n, lv, m in msgs if n == "uq_monitor: camera frames" and lv == b"\x01"]
    ctl = [m for n, lv, m in msgs if n == "uq_monitor: controller messages" and lv == b"\x01"]
    assert any("duplicated frame" in m for m in frames)
    assert any("out-of-order frame" in m for m in frames)
    assert any("bad frame at tick 2" in m and "NaN" in m for m in frames)
    assert any("bad frame at tick 3" in m for m in frames)
    assert any("missing before tick 6" in m for m in frames)
    assert any("non-finite measured temperature for tick 1" in m for m in ctl)
    assert any("power command without a finite effort[0] for tick 7" in m for m in ctl)
    assert any("no measured temperature" in m or "no power command" in m for m in ctl)


def test_bad_parameters_stop_the_monitor_naming_the_parameter(ros_context, tmp_path):
    with pytest.raises(StartupError, match="'method'"):
        make_monitor(GAUSSIAN_YAML, [Parameter("method", value="laplace")]).destroy_node()
    bad = tmp_path / "q.yaml"
    bad.write_text(GAUSSIAN_YAML.read_text().replace("pixel_noise_std: 0.0", "pixel_noise_std: -1.0"))
    with pytest.raises(StartupError, match="'pixel_noise_std'"):
        make_monitor(bad).destroy_node()


# ------------------------------------------------------------------------------ multi-process --
def test_sls_uq_run_starts_the_monitor_and_it_publishes_every_tick(ros_context):
    probe = UqProbe("uq_probe_mp")
    ex = SingleThreadedExecutor()
    ex.add_node(probe)
    proc = subprocess.Popen([sys.executable, "-m", "sls_uq_monitor", "run", "--no-record", "--iterations", "100",
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            start_new_session=True)
    try:
        while proc.poll() is None:
            ex.spin_once(timeout_sec=0.05)
        out, err = proc.communicate(timeout=60)
        spin_until(ex, lambda: False, 0.2)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        ex.remove_node(probe)
        probe.destroy_node()
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["ticks"] == 100
    assert "uq_monitor" in summary["exit_codes"]
    assert summary["exit_codes"]["uq_monitor"] in (0, -signal.SIGINT)
    ticks = [int(s["tick"]) for s in probe.status]
    # discovery between processes may swallow the first messages; everything after is there
    assert len(ticks) >= 80 and ticks == sorted(set(ticks)) and ticks[-1] == 99
    assert ticks == list(range(ticks[0], 100))
    assert all_finite(probe)
