"""Implausible stamps in the live graph (lockstep, one process): a wall-clock-stamped frame and a
burst of future frames do not stop the loop; the monitor's catch-up is bounded; a normal run ends
without the controller's frame-timeout warning."""
import copy
import threading
import time

from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.time import Time
from sensor_msgs.msg import Image, JointState

import numpy as np
import pytest

from helpers import GAUSSIAN_YAML, spin_until
from monitor_helpers import UqProbe, make_monitor
from sls_graph import uq_wire
from sls_graph.image import image_from_array
from sls_graph.qos import command_qos, sensor_qos
from sls_graph.stamps import ns_to_stamp, stamp_to_ns
from sls_pid_controller.controller_node import PidControllerNode
from sls_thermal_plant.camera_node import ThermalCameraNode
from sls_thermal_plant.plant_node import ThermalPlantNode
from sls_uq_monitor.monitor.ticks import MAX_CATCHUP_TICKS

DT_NS = 250_000_000
WALL_NS = 1_765_000_000 * 10**9   # a wall-clock stamp (~1.8e9 s), what the measured fault carried


class LogTap:
    """Stands in for a node's logger: records (level, text) of every call (throttling aside).
    (Forwarding would confuse rcutils' per-call-site throttle state.)"""

    def __init__(self):
        self.records = []

    def __getattr__(self, level):
        def log(text, *args, **kwargs):
            self.records.append((level, str(text)))
        return log


class Injector(Node):
    """Keeps the latest real camera frame and republishes copies of it with other stamps."""

    def __init__(self, lockstep=True):
        super().__init__("stamp_injector")
        self.last = None
        self.pub = self.create_publisher(Image, "/sls/camera/image", sensor_qos(lockstep))
        self.create_subscription(Image, "/sls/camera/image", self._on, sensor_qos(lockstep))
        self.powers = []
        self.create_subscription(JointState, "/sls/laser/power",
                                 lambda m: self.powers.append((stamp_to_ns(m.header.stamp), m.effort[0])),
                                 command_qos())

    def _on(self, msg):
        if self.last is None or stamp_to_ns(msg.header.stamp) > stamp_to_ns(self.last.header.stamp):
            self.last = msg

    def inject(self, stamp_ns):
        fake = copy.deepcopy(self.last)
        ns_to_stamp(stamp_ns, fake.header.stamp)
        self.pub.publish(fake)


def run_graph(iterations, inject=None, controller_overrides=(), timeout=120.0, after=0.2, lockstep=True,
              plant_overrides=()):
    """plant + camera + controller + monitor + UqProbe + Injector, lockstep, one executor.
    ``inject(plant, injector)`` is called after every spin; returns the nodes and whether the run
    completed in time."""
    args = ["--ros-args", "--params-file", str(GAUSSIAN_YAML)]
    shared = [Parameter("iterations", value=iterations), Parameter("lockstep", value=lockstep)]
    monitor = make_monitor(GAUSSIAN_YAML, shared)
    probe, injector = UqProbe("stamp_probe"), Injector(lockstep)
    ex = SingleThreadedExecutor()
    for n in (monitor, probe, injector):
        ex.add_node(n)
    assert spin_until(ex, lambda: monitor.status_pub.get_subscription_count() >= 1, 10)
    camera = ThermalCameraNode(cli_args=args, parameter_overrides=shared + [Parameter("seed", value=1)])
    controller = PidControllerNode(cli_args=args, parameter_overrides=shared + list(controller_overrides))
    tap = LogTap()
    controller.get_logger = lambda: tap
    plant = ThermalPlantNode(cli_args=args, parameter_overrides=shared + [
        Parameter("start_delay", value=0.2),
        Parameter("wait_for_subscribers", value=["/sls/plant/temperature_field:1", "/sls/camera/image:3",
                                                 "/sls/laser/power:3"])] + list(plant_overrides))
    nodes = [plant, camera, controller, monitor, probe, injector]
    for n in (plant, camera, controller):
        ex.add_node(n)
    deadline = time.monotonic() + timeout

    def spin():
        while not (plant.finished and len(probe.status) >= iterations) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
            if inject is not None:
                inject(plant, injector)
        spin_until(ex, lambda: False, after)

    # spun in a daemon thread: a callback that never returns (the monitor looping over 10^9 missed
    # ticks, as before the stamp checks) fails the test instead of hanging it
    worker = threading.Thread(target=spin, daemon=True)
    worker.start()
    worker.join(timeout + after + 30.0)
    if worker.is_alive():   # the nodes stay as they are: a callback is still running in them
        pytest.fail(f"a callback did not return within {timeout} s (plant at tick {plant.tick})")
    done = plant.finished and len(probe.status) >= iterations
    for n in nodes:
        ex.remove_node(n)
    for n in nodes:
        n.destroy_node()
    return dict(plant=plant, controller=controller, monitor=monitor, probe=probe, injector=injector, tap=tap,
                done=done)


def controller_statuses(probe):
    return [s for arr in probe.diagnostics for s in arr.status if s.name.startswith("pid_controller")]


def test_future_stamped_frames_do_not_stop_the_lockstep_loop(ros_context):
    injected = {}

    def inject(plant, injector):
        if plant.tick >= 20 and "wall" not in injected and injector.last is not None:
            injected["wall"] = plant.tick
            injector.inject(WALL_NS)                       # one frame stamped with the wall clock
        if plant.tick >= 40 and "burst" not in injected:
            k = stamp_to_ns(injector.last.header.stamp) // DT_NS
            injected["burst"] = k
            for j in range(1, 101):                        # 100 frames stamped k+1 ... k+100
                injector.inject((k + j) * DT_NS)

    n = 80
    r = run_graph(n, inject, timeout=90.0)
    plant, controller, monitor, probe = r["plant"], r["controller"], r["monitor"], r["probe"]
    assert r["done"], f"the loop stopped at tick {plant.tick} (injected {injected})"
    assert plant.tick == n and len(plant.applied_powers) == n
    # the controller rejected the wall-clock frame and (nearly all of) the burst, and said so
    assert controller.bad_stamps >= 1 + 100 - 2
    warns = [s for s in controller_statuses(probe) if s.level == DiagnosticStatus.WARN]
    assert any("rejected frame stamp: future stamp" in s.message and "1.765e+09" in s.message for s in warns)
    assert any("future stamp" in t and "reference sim time" in t for lv, t in r["tap"].records if lv == "warning")
    assert controller._last_stamp == (n - 1) * DT_NS
    # the monitor published every tick, in order, and flagged the rejection
    ticks = [int(s["tick"]) for s in probe.status]
    assert ticks == list(range(n))
    assert monitor.counts["bad_stamps"] >= 1
    flagged = [int(s["tick"]) for s in probe.status if int(s["flags"]) & uq_wire.BAD_STAMP]
    assert flagged and min(flagged) >= injected["wall"]
    assert monitor.book.last_stamp == (n - 1) * DT_NS and monitor.twin.tick == n
    # every command the plant applied is within the clamp
    assert all(0.0 <= p <= 2.3 for p in plant.applied_powers)


def test_a_burst_of_future_frames_in_real_time_leaves_the_loop_controlled(ros_context):
    # real time, 4 Hz: 100 frames stamped k+1 ... k+100 at tick 8 (measured before the stamp checks:
    # ~25 s without control, the plant falling to 0 W); now at most the next tick is taken from the burst
    injected = {}

    def inject(plant, injector):
        if plant.tick >= 8 and not injected and injector.last is not None:
            k = stamp_to_ns(injector.last.header.stamp) // DT_NS
            injected["k"] = k
            for j in range(1, 101):
                injector.inject((k + j) * DT_NS)

    n = 32
    # the plant's watchdog at 4 s, not 1 s: all six nodes share one executor thread here, and with
    # the other test worker on the second core it once stalled > 1 s (0 W for one tick, every tick
    # still answered); the burst's failure mode is ~25 s without control, still caught
    r = run_graph(n, inject, timeout=60.0, lockstep=False, plant_overrides=[Parameter("command_timeout", value=4.0)])
    plant, controller = r["plant"], r["controller"]
    assert r["done"] and injected
    k = injected["k"]
    answered = {s for s, _ in r["injector"].powers}
    # every tick after the burst is answered by the controller, but for the few right after it while
    # the executor that all six nodes share here works through the 100 frames: none on a quiet
    # machine, ticks k + 2 ... k + 6 once under load 4 on the 2 cores (CI beside two other jobs).
    # The burst taken as the next ticks' frames would leave every later tick unanswered.
    missing = [t for t in range(k + 2, n) if t * DT_NS not in answered]
    assert all(t < k + 2 + 8 for t in missing), (missing, sorted(answered))
    assert controller._last_stamp == (n - 1) * DT_NS
    assert controller.bad_stamps >= 1
    assert min(plant.applied_powers[k + 3:]) > 0.0      # never fell to 0 W after the burst


def test_a_normal_run_ends_without_the_frame_timeout_warning(ros_context):
    r = run_graph(30, controller_overrides=[Parameter("frame_timeout", value=0.2)], after=1.0)
    assert r["done"]
    controller, probe, tap = r["controller"], r["probe"], r["tap"]
    assert controller.run_complete
    statuses = controller_statuses(probe)
    assert not [s for s in statuses if s.level == DiagnosticStatus.ERROR], [s.message for s in statuses]
    assert statuses[-1].level == DiagnosticStatus.OK and statuses[-1].message == "run complete"
    assert not [t for lv, t in tap.records if lv in ("warning", "warn", "error")], tap.records
    assert [t for lv, t in tap.records if lv == "info" and t.startswith("run complete")] != []
    # no safe-power command after the last tick's answer
    assert [s for s, _ in r["injector"].powers] == [k * DT_NS for k in range(30)]


def test_a_mid_run_gap_still_times_out_to_safe_power(ros_context):
    # frames stop at tick 10 of 30 (the camera is removed): the watchdog must still fire
    stopped = {}

    def inject(plant, injector):
        if plant.tick >= 10 and not stopped:
            stopped["at"] = plant.tick
            plant.destroy_timer(plant._watchdog)          # no re-sent tick either
            plant.finished = True                         # the plant goes silent mid-run

    r = run_graph(30, inject, controller_overrides=[Parameter("frame_timeout", value=0.2)], timeout=30.0,
                  after=1.0)
    statuses = controller_statuses(r["probe"])
    assert any(s.level == DiagnosticStatus.ERROR and "no frame for 0.2 s" in s.message for s in statuses)
    assert any(lv == "warning" and "no camera frame" in t for lv, t in r["tap"].records)
    assert not getattr(r["controller"], "run_complete", False)


# ------------------------------------------------------------------------------ monitor alone --
def frame(stamp_ns):
    return image_from_array(np.full((24, 32), 166.0, dtype=np.float32), stamp_ns, "mlx90640_optical_frame")


def call_bounded(fn, *args, timeout=20.0):
    """Run fn(*args) in a daemon thread; True if it returned within ``timeout`` s."""
    t = threading.Thread(target=fn, args=args, daemon=True)
    t.start()
    t.join(timeout)
    return not t.is_alive()


def test_the_monitor_rejects_a_stamp_a_billion_ticks_ahead_promptly(ros_context):
    monitor = make_monitor()
    try:
        monitor._on_frame(frame(0))
        assert call_bounded(monitor._on_frame, frame(10**9 * DT_NS)), "the monitor loops over the gap"
        assert monitor.counts["bad_stamps"] == 1 and monitor.counts["missed_ticks"] == 0
        assert monitor.book.last_stamp == 0 and monitor.twin.tick == 1
        monitor._on_frame(frame(DT_NS))                       # the loop goes on; the next tick carries the flag
        rec = monitor.book.pending[DT_NS]
        names = uq_wire.flag_names(rec.flags)
        assert "BAD_STAMP" in names and "MISSED_FRAMES" not in names and rec.missed == 0
        assert "frame rejected: stamp 250000000 s jumps 1e+09 periods" in monitor.health.frame_problem[1]
    finally:
        monitor.destroy_node()


def test_the_monitor_with_a_sim_clock_rejects_a_future_frame_and_bounds_a_confirmed_gap(ros_context):
    monitor = make_monitor()
    try:
        clock = monitor.get_clock()
        clock.set_ros_time_override(Time(nanoseconds=DT_NS, clock_type=clock.clock_type))
        monitor._on_frame(frame(DT_NS))
        assert call_bounded(monitor._on_frame, frame(WALL_NS))
        assert monitor.counts["bad_stamps"] == 1 and monitor.book.last_stamp == DT_NS
        assert "future stamp 1.765e+09 s: sim time is 0.25 s" in monitor.health.frame_problem[1]
        # the plant's clock confirms a gap of 10^9 ticks: accepted, but the twin catches up a bounded amount
        far = 10**9 * DT_NS
        clock.set_ros_time_override(Time(nanoseconds=far, clock_type=clock.clock_type))
        t0 = time.monotonic()
        assert call_bounded(monitor._on_frame, frame(far), timeout=60.0)
        rec = monitor.book.pending[far]
        assert {"BAD_STAMP", "MISSED_FRAMES"} <= set(uq_wire.flag_names(rec.flags))
        assert rec.missed == 10**9 - 2 and monitor.twin.tick == 10**9 + 1
        assert f"twin advanced {MAX_CATCHUP_TICKS} ticks" in monitor.health.frame_problem[1]
        assert time.monotonic() - t0 < 60
    finally:
        monitor.destroy_node()
