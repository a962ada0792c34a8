"""`uq_monitor` node: online uncertainty quantification of the live loop, every control tick.

``ros2 run sls_uq_monitor uq_monitor --ros-args --params-file <scenario.yaml>``

The node builds the distributional twin (``twin.DistributionalTwin``: the scenario's control
model + PID, run by ``analysis.loop_step`` on the core's uncertain values) from the scenario file
(parameter ``scenario_file``, else the ``--params-file`` of the command line, else the shared
``scenario`` name if it is a built-in scenario) and follows the live loop tick by tick:

* a tick is each new camera frame stamp on ``/sls/camera/image``; tick k = round(stamp / dt).
  If stamps jump by more than dt (missing frames), the twin is advanced once per missed tick and
  the status says so (flag MISSED_FRAMES, field ``missed_ticks``). A frame with a stamp equal to
  the last one (re-sent) or older (out of order) does not advance the twin; it is counted, the
  ``camera frames`` diagnostic is raised and the next published tick carries the flag. A frame
  that is malformed or has non-finite ROI pixels (checked with the controller's own
  ``measurement.decode_frame`` / ``frame_temperature``) still advances the twin (the tick
  happened), flag BAD_FRAME, the way the controller handles it: the plant on ``safe_power``, the
  PID memory unchanged (``DistributionalTwin.advance(bad_frame=True)``).
* for every tick the node publishes the predicted distributions of the tracking error E_k and the
  laser power P_k, then -- when the controller's measured temperature and power for that tick have
  arrived (they may come after the next frame; up to 8 ticks wait, in order), or ``status_timeout``
  wall seconds passed -- the status.
  No published number is ever NaN or infinite (such a value is replaced as documented below and
  flagged NONFINITE_OUTPUT).

Topics
------
``/sls/uq/error``, ``/sls/uq/power`` -- ``std_msgs/Float64MultiArray``, reliable, one per tick.
``layout.dim[0].label`` = ``"sls_uq_dist_v1:" + ",".join(field names)``, ``size = stride =``
number of elements, ``data_offset = 0``. Elements, in order (units: degC for the error, W for the
power):

====  =====================  ===========================================================
idx   name                   meaning
====  =====================  ===========================================================
0     tick                   control tick k (stamp = k * dt)
1     stamp_sec              the tick's stamp, seconds part (sim time)
2     stamp_nanosec          the tick's stamp, nanoseconds part
3     mean                   mean
4     std                    standard deviation
5     skewness               skewness (0 for a point mass)
6     kurtosis               Pearson kurtosis (3 = Gaussian; 3 for a point mass)
7     mode                   mode of the density
8     mass_lower             probability mass at the lower clamp (power: P(P = p_min)); 0 for E
9     mass_upper             probability mass at the upper clamp (power: P(P = p_max)); 0 for E
10    error_estimate         the method's estimated W1 error of this distribution (exact: COS
                             numerical + linearisation estimate; mc: 1.29 std/sqrt(m); ttr: -1)
11    truncation_bound       W1 bound from the twin's merging of old sources (``twin``)
12..  q<p>                   quantiles at p = i/(quantile_count+1), i = 1..quantile_count (default
                             19: p = 0.05, 0.10, ..., 0.95); the label names each, e.g. ``q0.05``
====  =====================  ===========================================================

``/sls/uq/status`` -- ``std_msgs/Float64MultiArray``, reliable, one per tick, label
``"sls_uq_status_v1:" + names``:

 0 tick, 1 stamp_sec, 2 stamp_nanosec, 3 flags (bit mask below), 4 missed_ticks (ticks advanced
 without a frame just before this one), 5 error_mean, 6 error_std, 7 error_skewness,
 8 error_kurtosis, 9 error_mode, 10 error_ci95_lo, 11 error_ci95_hi, 12 power_mean, 13 power_std,
 14 power_skewness, 15 power_kurtosis, 16 power_mode, 17 power_ci95_lo, 18 power_ci95_hi,
 19 live_error (setpoint - the controller's measured temperature of this tick, degC; 0 if not
 available), 20 live_error_cdf (F_E(live_error) in the predicted distribution; -1 if not
 available), 21 live_power (the controller's command for this tick, W; 0 if not available),
 22 live_power_cdf (-1 if not available), 23 p_error_exceeds (P(|E| > error_limit)),
 24 latency_ms (wall time from the frame's arrival to the distributions being published),
 25 truncation_bound_error, 26 truncation_bound_power, 27 error_estimate_error,
 28 error_estimate_power, 29 tracked_sources (sources in the twin's state: bounded).

Flags: 1 BAD_FRAME, 2 DUPLICATE_FRAME, 4 OUT_OF_ORDER_FRAME, 8 MISSED_FRAMES, 16 NO_MEASUREMENT,
32 BAD_MEASUREMENT (non-finite), 64 NO_POWER, 128 BAD_POWER (missing/non-finite effort[0]),
256 ERROR_LIMIT (P(|E| > error_limit) > error_exceedance_warn), 512 POWER_INTERVAL_LIMIT (95 %
interval of P wider than power_interval_warn), 1024 NONFINITE_OUTPUT (a computed value was not
finite and was replaced by 0; -1 for a cdf), 2048 STALE_CONTROLLER_MESSAGE (a controller message
for an older tick, or a repeated one, arrived and was ignored).

``/diagnostics`` -- ``diagnostic_msgs/DiagnosticArray`` (stamp = latest tick), published when a
level or message class changes and every ``diagnostic_period`` wall seconds; four statuses,
``hardware_id`` "sls_uq_monitor":

* ``uq_monitor: tracking error`` -- OK / WARN if P(|E| > error_limit) > error_exceedance_warn /
  ERROR if > error_exceedance_error; message e.g. "P(|E| > 2.5 degC) = 0.0 % (warn above 5 %)".
* ``uq_monitor: laser power`` -- 95 % interval width vs power_interval_warn / power_interval_error.
* ``uq_monitor: camera frames`` -- WARN for ``problem_hold_ticks`` ticks after a bad, duplicated,
  out-of-order or missing frame, naming the problem and the tick; OK "frames good".
* ``uq_monitor: controller messages`` -- WARN after a non-finite or missing measured temperature /
  power, or a stale one; OK otherwise.
Each status carries KeyValues (tick, counters, latency p50/p99 over the last 1000 ticks, the p99 of
the whole frame callback including merges (``work_ms_p99``), ...).

Parameters: see ``monitor_param_list`` (all read-only, validated at start-up; a scenario the
twin cannot handle stops the node with a message naming the parameter).
"""
from __future__ import annotations

import math
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState, Temperature
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from sls_pid_controller.controller_node import MEASURED_TOPIC
from sls_pid_controller.measurement import FrameError, decode_frame, default_roi, frame_temperature
from sls_thermal_plant.node_common import (
    Param,
    StartupError,
    command_qos,
    control_period,
    declare,
    ns_to_stamp,
    params_file_from_argv,
    run_node,
    sensor_qos,
    shared_params,
    stamp_to_ns,
)
from sls_thermal_plant.plant_node import IMAGE_TOPIC, POWER_TOPIC

from . import core as uq
from .twin import DistributionalTwin, TwinError

#: At most this many ticks wait for their controller messages; older ones are published without.
MAX_PENDING_TICKS = 8

ERROR_TOPIC = "/sls/uq/error"
POWER_UQ_TOPIC = "/sls/uq/power"
STATUS_TOPIC = "/sls/uq/status"
DIST_VERSION = "sls_uq_dist_v1"
STATUS_VERSION = "sls_uq_status_v1"

DIST_HEADER = ("tick", "stamp_sec", "stamp_nanosec", "mean", "std", "skewness", "kurtosis", "mode",
               "mass_lower", "mass_upper", "error_estimate", "truncation_bound")
STATUS_FIELDS = ("tick", "stamp_sec", "stamp_nanosec", "flags", "missed_ticks",
                 "error_mean", "error_std", "error_skewness", "error_kurtosis", "error_mode",
                 "error_ci95_lo", "error_ci95_hi",
                 "power_mean", "power_std", "power_skewness", "power_kurtosis", "power_mode",
                 "power_ci95_lo", "power_ci95_hi",
                 "live_error", "live_error_cdf", "live_power", "live_power_cdf", "p_error_exceeds",
                 "latency_ms", "truncation_bound_error", "truncation_bound_power",
                 "error_estimate_error", "error_estimate_power", "tracked_sources")

BAD_FRAME = 1
DUPLICATE_FRAME = 2
OUT_OF_ORDER_FRAME = 4
MISSED_FRAMES = 8
NO_MEASUREMENT = 16
BAD_MEASUREMENT = 32
NO_POWER = 64
BAD_POWER = 128
ERROR_LIMIT = 256
POWER_INTERVAL_LIMIT = 512
NONFINITE_OUTPUT = 1024
STALE_CONTROLLER_MESSAGE = 2048
FLAG_NAMES = {BAD_FRAME: "BAD_FRAME", DUPLICATE_FRAME: "DUPLICATE_FRAME", OUT_OF_ORDER_FRAME: "OUT_OF_ORDER_FRAME",
              MISSED_FRAMES: "MISSED_FRAMES", NO_MEASUREMENT: "NO_MEASUREMENT", BAD_MEASUREMENT: "BAD_MEASUREMENT",
              NO_POWER: "NO_POWER", BAD_POWER: "BAD_POWER", ERROR_LIMIT: "ERROR_LIMIT",
              POWER_INTERVAL_LIMIT: "POWER_INTERVAL_LIMIT", NONFINITE_OUTPUT: "NONFINITE_OUTPUT",
              STALE_CONTROLLER_MESSAGE: "STALE_CONTROLLER_MESSAGE"}


def quantile_levels(count: int) -> np.ndarray:
    return np.arange(1, count + 1, dtype=float) / (count + 1)


def dist_labels(count: int) -> list[str]:
    return list(DIST_HEADER) + [f"q{p:.6g}" for p in quantile_levels(count)]


def decode(msg: Float64MultiArray) -> dict:
    """Parse a /sls/uq/* message into {field name: value} using its own label."""
    label = msg.layout.dim[0].label
    _, _, names = label.partition(":")
    return dict(zip(names.split(","), msg.data))


def flag_names(flags: int) -> list[str]:
    return [name for bit, name in FLAG_NAMES.items() if int(flags) & bit]


def monitor_param_list() -> list[Param]:
    return [
        Param("scenario_file", "", "Scenario YAML the twin is built from; empty = the --params-file of the "
              "command line (or the built-in scenario named by 'scenario')"),
        Param("method", uq.METHODS[0], f"Evaluation method of the distributions: {' | '.join(uq.METHODS)}",
              additional_constraints=" | ".join(uq.METHODS)),
        Param("size", 32, "ttr: number of Dirac atoms (power of two)", 4, 256),
        Param("samples", 10000, "mc: samples per tick", 100, 10**7),
        Param("seed", 0, "mc: base seed (tick k uses seed + k)", 0, 2**31 - 1),
        Param("tolerance", 1e-6, "exact: COS numerical tolerance relative to the std", 1e-12, 0.1),
        Param("quantile_count", 19, "Quantiles published per distribution, at p = i/(n+1)", 1, 199),
        Param("window", 0, "Noise sources kept exactly in the twin; older ones are merged "
              "(0 = auto: 16 for Gaussian noise, 256 otherwise)", 0, 100000),
        Param("merge_every", 64, "Ticks between merges of old sources", 1, 100000),
        Param("error_limit", 2.5, "|E| limit (degC) for the exceedance probability", 0.0, 1000.0),
        Param("error_exceedance_warn", 0.05, "WARN when P(|E| > error_limit) exceeds this", 0.0, 1.0),
        Param("error_exceedance_error", 0.25, "ERROR when P(|E| > error_limit) exceeds this", 0.0, 1.0),
        Param("power_interval_warn", 0.5, "WARN when the 95 % interval of the laser power is wider (W)",
              0.0, 1000.0),
        Param("power_interval_error", 1.0, "ERROR when the 95 % interval of the laser power is wider (W)",
              0.0, 1000.0),
        Param("problem_hold_ticks", 20, "Ticks a frame/controller-message problem keeps its diagnostic at WARN",
              1, 10**6),
        Param("status_timeout", 0.5, "Wall seconds to wait for the controller's messages of a tick before "
              "its status is published without them", 0.001, 3600.0),
        Param("diagnostic_period", 1.0, "Wall seconds between periodic /diagnostics messages", 0.01, 3600.0),
    ]


def _finite(value, flags_box, replacement=0.0) -> float:
    v = float(value)
    if math.isfinite(v):
        return v
    flags_box[0] |= NONFINITE_OUTPUT
    return replacement


class _Tick:
    """Per-tick record: predictions, then the live controller messages, then the status."""
    __slots__ = ("tick", "stamp", "flags", "missed", "err", "pw", "latency_ms", "measured", "power",
                 "bad_frame", "born", "pub_error", "pub_power", "tracked_sources")

    def __init__(self, tick, stamp):
        self.tick = tick
        self.stamp = stamp
        self.flags = 0
        self.missed = 0
        self.measured = None
        self.power = None
        self.bad_frame = False
        self.born = time.monotonic()


class UqMonitorNode(Node):
    def __init__(self, **kwargs):
        super().__init__("uq_monitor", **kwargs)
        shared = declare(self, shared_params())
        v = declare(self, monitor_param_list())
        self.p = v
        if v["method"] not in uq.METHODS:
            raise StartupError(f"uq_monitor: parameter 'method' must be one of {', '.join(uq.METHODS)} "
                               f"(got {v['method']!r})")
        if v["method"] == "ttr" and v["size"] & (v["size"] - 1):
            raise StartupError(f"uq_monitor: parameter 'size' must be a power of two (got {v['size']})")
        if v["error_exceedance_error"] < v["error_exceedance_warn"]:
            raise StartupError("uq_monitor: parameter 'error_exceedance_error' must be >= error_exceedance_warn")
        if v["power_interval_error"] < v["power_interval_warn"]:
            raise StartupError("uq_monitor: parameter 'power_interval_error' must be >= power_interval_warn")
        try:
            self.dt = control_period(shared["control_rate_hz"])
        except ValueError as exc:
            raise StartupError(f"uq_monitor: {exc}") from exc
        self.dt_ns = int(round(self.dt * 1e9))
        self.scenario = self._load_scenario(v["scenario_file"], shared, kwargs.get("cli_args"))
        if abs(self.scenario.dt - self.dt) > 1e-12:
            raise StartupError(f"uq_monitor: parameter 'control_rate_hz' ({shared['control_rate_hz']} Hz) differs "
                               f"from the scenario file's ({self.scenario.control_rate_hz} Hz)")
        try:
            self.twin = DistributionalTwin(self.scenario, method=v["method"], window=v["window"],
                                           merge_every=v["merge_every"],
                                           **{k: v[k] for k in uq.option_names() if k in v})
        except TwinError as exc:
            raise StartupError(f"uq_monitor: scenario parameter '{exc.parameter}': {exc}") from exc
        self.setpoint = self.scenario.pid.setpoint
        self.levels = quantile_levels(v["quantile_count"])
        self._all_levels = np.concatenate((self.levels, [0.025, 0.975]))
        self.dist_label = DIST_VERSION + ":" + ",".join(dist_labels(v["quantile_count"]))
        self.status_label = STATUS_VERSION + ":" + ",".join(STATUS_FIELDS)
        self.roi = default_roi()

        self._last_stamp = None
        # ticks whose status waits for the controller's messages, oldest first (a frame k+1 can
        # arrive before the answer to frame k: the status of k must still get its live values)
        self._pending: dict[int, _Tick] = {}
        self._early: dict[int, dict] = {}        # controller messages that arrived before their frame
        self._carry_flags = 0                     # duplicate/out-of-order frames -> next tick's status
        self.counts = {"ticks": 0, "bad_frames": 0, "duplicate_frames": 0, "out_of_order_frames": 0,
                       "missed_ticks": 0, "bad_measurements": 0, "missing_measurements": 0, "bad_powers": 0,
                       "missing_powers": 0, "stale_controller_messages": 0, "nonfinite_outputs": 0}
        self.latencies = deque(maxlen=1000)
        self.work_ms = deque(maxlen=1000)   # whole frame callback, including a due merge
        self._frame_problem = None                # (tick until, message)
        self._ctl_problem = None
        self._diag_state = None
        self._last_diag_wall = 0.0
        self._latest = None                       # latest statistics for the diagnostics

        self.error_pub = self.create_publisher(Float64MultiArray, ERROR_TOPIC, command_qos())
        self.power_pub = self.create_publisher(Float64MultiArray, POWER_UQ_TOPIC, command_qos())
        self.status_pub = self.create_publisher(Float64MultiArray, STATUS_TOPIC, command_qos())
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", command_qos())
        self.create_subscription(Image, IMAGE_TOPIC, self._on_frame, sensor_qos(shared["lockstep"]))
        self.create_subscription(Temperature, MEASURED_TOPIC, self._on_measured, command_qos())
        self.create_subscription(JointState, POWER_TOPIC, self._on_power, command_qos())
        self.create_timer(0.05, self._on_timer, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(
            f"uq monitor ready: scenario {self.scenario.name}, method {v['method']}, noise "
            f"{self.scenario.camera.noise}{list(self.scenario.camera.noise_parameters)}, window {self.twin.window} "
            f"sources, merge every {self.twin.merge_every} ticks")

    # -- start-up ----------------------------------------------------------------------------
    def _load_scenario(self, scenario_file, shared, cli_args):
        from .scenario import load_scenario, scenario_names
        path = scenario_file or params_file_from_argv(cli_args) or params_file_from_argv(sys.argv)
        try:
            if path:
                if not Path(path).is_file():
                    raise StartupError(f"uq_monitor: parameter 'scenario_file': {path} does not exist")
                return load_scenario(path)
            if shared["scenario"] in scenario_names():
                return load_scenario(shared["scenario"])
        except ValueError as exc:
            raise StartupError(f"uq_monitor: parameter 'scenario_file': {exc}") from exc
        raise StartupError("uq_monitor: parameter 'scenario_file': no scenario given (set scenario_file, pass "
                           "--params-file, or name a built-in scenario with 'scenario')")

    # -- frames ------------------------------------------------------------------------------
    def _on_frame(self, msg: Image):
        t_in = time.perf_counter()
        stamp = stamp_to_ns(msg.header.stamp)
        if self._last_stamp is not None and stamp <= self._last_stamp:
            dup = stamp == self._last_stamp
            key = "duplicate_frames" if dup else "out_of_order_frames"
            self.counts[key] += 1
            self._carry_flags |= DUPLICATE_FRAME if dup else OUT_OF_ORDER_FRAME
            what = (f"duplicated frame (stamp {stamp * 1e-9:.3f} s re-sent)" if dup else
                    f"out-of-order frame (stamp {stamp * 1e-9:.3f} s after {self._last_stamp * 1e-9:.3f} s)")
            self._raise_frame_problem(f"{what}: ignored", self.twin.tick)
            if not dup:
                self.get_logger().warning(f"ignored an {what}", throttle_duration_sec=1.0)
            return
        self._last_stamp = stamp
        tick = int(round(stamp / self.dt_ns))
        while len(self._pending) >= MAX_PENDING_TICKS:
            self._finish(next(iter(self._pending.values())))
        rec = _Tick(tick, stamp)
        rec.flags |= self._carry_flags
        self._carry_flags = 0
        try:
            pixels = decode_frame(msg.encoding, msg.height, msg.width, msg.step, msg.is_bigendian, msg.data)
            frame_temperature(pixels, self.roi)
        except FrameError as exc:
            rec.flags |= BAD_FRAME
            rec.bad_frame = True
            self.counts["bad_frames"] += 1
            self._raise_frame_problem(f"bad frame at tick {tick}: {exc}", tick)
        if tick < self.twin.tick:
            # stamp newer than the last one but rounding to an already advanced tick
            tick = self.twin.tick
            rec.tick = tick
        missed = tick - self.twin.tick
        if missed > 0:
            rec.flags |= MISSED_FRAMES
            rec.missed = missed
            self.counts["missed_ticks"] += missed
            self._raise_frame_problem(f"{missed} frame(s) missing before tick {tick}: twin advanced without them",
                                      tick)
            for _ in range(missed):
                self.twin.advance()
        values = self.twin.advance(merge=False, bad_frame=rec.bad_frame)   # mirrors safe_power
        rec.tracked_sources = self.twin.tracked_sources()  # the twin's size at this tick
        self._predict(rec, values)
        rec.latency_ms = (time.perf_counter() - t_in) * 1e3
        self.latencies.append(rec.latency_ms)
        self.counts["ticks"] += 1
        self._pending[stamp] = rec
        early = self._early.pop(stamp, None)
        if early:
            for kind, value in early.items():
                self._attach(rec, kind, value)
        self._early = {s: e for s, e in self._early.items() if s > stamp}
        self._flush_complete()
        del values   # the tick's graph; its last reference can free a merged-away history
        self.twin.merge_if_due()   # off the latency path: the distributions are published
        self.work_ms.append((time.perf_counter() - t_in) * 1e3)

    def _predict(self, rec: _Tick, values):
        flags = [0]
        out = []
        for value, pub in ((values.error, self.error_pub), (values.power, self.power_pub)):
            d = self.twin.evaluate(value)
            qs = np.atleast_1d(np.asarray(d.quantile(self._all_levels), dtype=float))
            info = getattr(d, "info", {}) or {}
            est = d.error_estimate
            stats_ = {
                "mean": _finite(d.mean(), flags), "std": _finite(d.std(), flags),
                "skewness": _finite(d.skewness(), [0], 0.0), "kurtosis": _finite(d.kurtosis(), [0], 3.0),
                "mode": _finite(d.mode(), flags),
                "mass_lower": _finite(info.get("clip_mass_lo", 0.0), flags),
                "mass_upper": _finite(info.get("clip_mass_hi", 0.0), flags),
                "error_estimate": -1.0 if est is None else _finite(est, flags, -1.0),
                "truncation_bound": _finite(self.twin.truncation_bound(value), flags),
                "quantiles": [_finite(q, flags) for q in qs[:-2]],
                "ci95": (_finite(qs[-2], flags), _finite(qs[-1], flags)), "dist": d,
            }
            sec, nsec = divmod(rec.stamp, 1_000_000_000)
            data = [float(rec.tick), float(sec), float(nsec)] + [stats_[k] for k in DIST_HEADER[3:]] \
                + stats_["quantiles"]
            msg = Float64MultiArray()
            msg.layout.dim = [MultiArrayDimension(label=self.dist_label, size=len(data), stride=len(data))]
            msg.layout.data_offset = 0
            msg.data = data
            pub.publish(msg)
            out.append(stats_)
        rec.err, rec.pw = out
        err = rec.err["dist"]
        L = self.p["error_limit"]
        p_exc = float(err.cdf_left(-L)) + 1.0 - float(err.cdf(L)) if hasattr(err, "cdf_left") else \
            float(err.cdf(-L)) + 1.0 - float(err.cdf(L))
        rec.err["p_exceeds"] = _finite(min(max(p_exc, 0.0), 1.0), flags)
        if rec.err["p_exceeds"] > self.p["error_exceedance_warn"]:
            rec.flags |= ERROR_LIMIT
        if rec.pw["ci95"][1] - rec.pw["ci95"][0] > self.p["power_interval_warn"]:
            rec.flags |= POWER_INTERVAL_LIMIT
        if flags[0]:
            rec.flags |= NONFINITE_OUTPUT
            self.counts["nonfinite_outputs"] += 1

    # -- controller messages -----------------------------------------------------------------
    def _on_measured(self, msg: Temperature):
        self._controller_msg(stamp_to_ns(msg.header.stamp), "measured", float(msg.temperature))

    def _on_power(self, msg: JointState):
        value = float(msg.effort[0]) if len(msg.effort) else math.nan
        self._controller_msg(stamp_to_ns(msg.header.stamp), "power", value)

    def _controller_msg(self, stamp: int, kind: str, value: float):
        rec = self._pending.get(stamp)
        if rec is not None:
            if getattr(rec, kind) is not None:
                self._stale(f"repeated {kind} message for tick {rec.tick}: ignored", rec)
                return
            self._attach(rec, kind, value)
            self._flush_complete()
            return
        if self._last_stamp is not None and stamp <= self._last_stamp:
            newest = next(reversed(self._pending.values()), None)
            self._stale(f"{kind} message for an old tick (stamp {stamp * 1e-9:.3f} s): ignored", newest)
            return
        if len(self._early) < 64:
            self._early.setdefault(stamp, {})[kind] = value

    def _stale(self, message: str, rec):
        self.counts["stale_controller_messages"] += 1
        if rec is not None and rec.born is not None:
            rec.flags |= STALE_CONTROLLER_MESSAGE
        else:
            self._carry_flags |= STALE_CONTROLLER_MESSAGE
        self._ctl_problem = (self.twin.tick + self.p["problem_hold_ticks"], message)
        self._publish_diagnostics(force_check=True)

    def _attach(self, rec: _Tick, kind: str, value: float):
        if not math.isfinite(value):
            if kind == "measured":
                rec.flags |= BAD_MEASUREMENT
                self.counts["bad_measurements"] += 1
                text = f"non-finite measured temperature for tick {rec.tick}"
            else:
                rec.flags |= BAD_POWER
                self.counts["bad_powers"] += 1
                text = f"power command without a finite effort[0] for tick {rec.tick}"
            self._ctl_problem = (rec.tick + self.p["problem_hold_ticks"], text)
            self.get_logger().warning(text, throttle_duration_sec=1.0)
            value = math.nan
        setattr(rec, kind, value)

    @staticmethod
    def _complete(rec: _Tick) -> bool:
        return rec.power is not None and (rec.measured is not None or rec.bad_frame)

    def _flush_complete(self):
        """Publish the statuses of the oldest pending ticks that have their controller messages,
        in tick order."""
        while self._pending:
            rec = next(iter(self._pending.values()))
            if not self._complete(rec):
                return
            self._finish(rec)

    def _on_timer(self):
        while self._pending:
            rec = next(iter(self._pending.values()))
            if time.monotonic() - rec.born <= self.p["status_timeout"]:
                break
            self._finish(rec)
        self._flush_complete()
        if time.monotonic() - self._last_diag_wall > self.p["diagnostic_period"] and self._latest is not None:
            self._publish_diagnostics(periodic=True)

    # -- status ------------------------------------------------------------------------------
    def _finish(self, rec: _Tick):
        if self._pending.get(rec.stamp) is rec:
            del self._pending[rec.stamp]
        flags = [0]
        if rec.measured is None:
            if not rec.bad_frame:   # a bad frame gets no measurement from the controller by design
                rec.flags |= NO_MEASUREMENT
                self.counts["missing_measurements"] += 1
                self._ctl_problem = (rec.tick + self.p["problem_hold_ticks"],
                                     f"no measured temperature from the controller for tick {rec.tick}")
            else:
                rec.flags |= NO_MEASUREMENT
        if rec.power is None:
            rec.flags |= NO_POWER
            self.counts["missing_powers"] += 1
            self._ctl_problem = (rec.tick + self.p["problem_hold_ticks"],
                                 f"no power command from the controller for tick {rec.tick}")
        err_d, pw_d = rec.err["dist"], rec.pw["dist"]
        if rec.measured is not None and math.isfinite(rec.measured):
            live_error = self.setpoint - rec.measured
            live_error_cdf = _finite(err_d.cdf(live_error), flags, -1.0)
        else:
            live_error, live_error_cdf = 0.0, -1.0
        if rec.power is not None and math.isfinite(rec.power):
            live_power = rec.power
            live_power_cdf = _finite(pw_d.cdf(live_power), flags, -1.0)
        else:
            live_power, live_power_cdf = 0.0, -1.0
        if flags[0]:
            rec.flags |= NONFINITE_OUTPUT
        e, p = rec.err, rec.pw
        sec, nsec = divmod(rec.stamp, 1_000_000_000)
        row = {"tick": rec.tick, "stamp_sec": sec, "stamp_nanosec": nsec, "flags": rec.flags,
               "missed_ticks": rec.missed,
               "error_mean": e["mean"], "error_std": e["std"], "error_skewness": e["skewness"],
               "error_kurtosis": e["kurtosis"], "error_mode": e["mode"],
               "error_ci95_lo": e["ci95"][0], "error_ci95_hi": e["ci95"][1],
               "power_mean": p["mean"], "power_std": p["std"], "power_skewness": p["skewness"],
               "power_kurtosis": p["kurtosis"], "power_mode": p["mode"],
               "power_ci95_lo": p["ci95"][0], "power_ci95_hi": p["ci95"][1],
               "live_error": _finite(live_error, [0]), "live_error_cdf": live_error_cdf,
               "live_power": _finite(live_power, [0]), "live_power_cdf": live_power_cdf,
               "p_error_exceeds": e["p_exceeds"], "latency_ms": rec.latency_ms,
               "truncation_bound_error": e["truncation_bound"], "truncation_bound_power": p["truncation_bound"],
               "error_estimate_error": e["error_estimate"], "error_estimate_power": p["error_estimate"],
               "tracked_sources": rec.tracked_sources}
        data = [_finite(row[k], [0]) for k in STATUS_FIELDS]
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(label=self.status_label, size=len(data), stride=len(data))]
        msg.data = data
        self.status_pub.publish(msg)
        self._latest = row
        self._publish_diagnostics(force_check=True)

    # -- diagnostics -------------------------------------------------------------------------
    def _raise_frame_problem(self, message: str, tick: int):
        self._frame_problem = (tick + self.p["problem_hold_ticks"], message)
        self.get_logger().warning(message, throttle_duration_sec=1.0)
        self._publish_diagnostics(force_check=True)

    def _statuses(self):
        row = self._latest
        tick = self.twin.tick - 1
        out = []
        kv = lambda **kw: [KeyValue(key=k, value=f"{v:.6g}" if isinstance(v, float) else str(v))  # noqa: E731
                           for k, v in kw.items()]
        if row is not None:
            pe = row["p_error_exceedance"] if "p_error_exceedance" in row else row["p_error_exceeds"]
            L = self.p["error_limit"]
            level = (DiagnosticStatus.ERROR if pe > self.p["error_exceedance_error"] else
                     DiagnosticStatus.WARN if pe > self.p["error_exceedance_warn"] else DiagnosticStatus.OK)
            limit = self.p["error_exceedance_warn"] if level == DiagnosticStatus.OK else (
                self.p["error_exceedance_error"] if level == DiagnosticStatus.ERROR else self.p["error_exceedance_warn"])
            word = "within" if level == DiagnosticStatus.OK else "above"
            out.append(DiagnosticStatus(
                level=level, name="uq_monitor: tracking error", hardware_id="sls_uq_monitor",
                message=f"P(|E| > {L:g} degC) = {100 * pe:.2f} % ({word} the {100 * limit:g} % limit)",
                values=kv(tick=int(row["tick"]), mean=row["error_mean"], std=row["error_std"],
                          ci95_lo=row["error_ci95_lo"], ci95_hi=row["error_ci95_hi"], p_exceeds=pe,
                          live_error=row["live_error"], live_error_cdf=row["live_error_cdf"])))
            width = row["power_ci95_hi"] - row["power_ci95_lo"]
            level = (DiagnosticStatus.ERROR if width > self.p["power_interval_error"] else
                     DiagnosticStatus.WARN if width > self.p["power_interval_warn"] else DiagnosticStatus.OK)
            limit = self.p["power_interval_error"] if level == DiagnosticStatus.ERROR else self.p["power_interval_warn"]
            word = "within" if level == DiagnosticStatus.OK else "above"
            out.append(DiagnosticStatus(
                level=level, name="uq_monitor: laser power", hardware_id="sls_uq_monitor",
                message=f"95 % interval of the laser power is {width:.3f} W wide ({word} the {limit:g} W limit)",
                values=kv(tick=int(row["tick"]), mean=row["power_mean"], std=row["power_std"],
                          ci95_lo=row["power_ci95_lo"], ci95_hi=row["power_ci95_hi"],
                          latency_ms_p50=float(np.percentile(self.latencies, 50)) if self.latencies else 0.0,
                          latency_ms_p99=float(np.percentile(self.latencies, 99)) if self.latencies else 0.0,
                          work_ms_p99=float(np.percentile(self.work_ms, 99)) if self.work_ms else 0.0,
                          tracked_sources=int(row["tracked_sources"]))))
        c = self.counts
        if self._frame_problem is not None and tick <= self._frame_problem[0]:
            level, message = DiagnosticStatus.WARN, self._frame_problem[1]
        else:
            level, message = DiagnosticStatus.OK, "frames good"
        out.append(DiagnosticStatus(level=level, name="uq_monitor: camera frames", hardware_id="sls_uq_monitor",
                                    message=message, values=kv(
                                        ticks=c["ticks"], bad_frames=c["bad_frames"],
                                        duplicate_frames=c["duplicate_frames"],
                                        out_of_order_frames=c["out_of_order_frames"], missed_ticks=c["missed_ticks"])))
        if self._ctl_problem is not None and tick <= self._ctl_problem[0]:
            level, message = DiagnosticStatus.WARN, self._ctl_problem[1]
        else:
            level, message = DiagnosticStatus.OK, "controller messages good"
        out.append(DiagnosticStatus(level=level, name="uq_monitor: controller messages",
                                    hardware_id="sls_uq_monitor", message=message, values=kv(
                                        bad_measurements=c["bad_measurements"],
                                        missing_measurements=c["missing_measurements"],
                                        bad_powers=c["bad_powers"], missing_powers=c["missing_powers"],
                                        stale_messages=c["stale_controller_messages"])))
        return out

    def _publish_diagnostics(self, force_check=False, periodic=False):
        statuses = self._statuses()
        state = tuple((s.name, s.level, s.message.split(":")[0] if s.level else "") for s in statuses)
        if not periodic and state == self._diag_state:
            return
        self._diag_state = state
        arr = DiagnosticArray()
        ns_to_stamp(self._last_stamp or 0, arr.header.stamp)
        arr.status = statuses
        self.diag_pub.publish(arr)
        self._last_diag_wall = time.monotonic()

    def destroy_node(self):
        try:
            for rec in list(self._pending.values()):
                self._finish(rec)
        except Exception:  # shutting down
            pass
        return super().destroy_node()


def main(args=None):
    # the twin's linear algebra is on 3 x n matrices: BLAS worker threads only add wake-up jitter
    # to the per-tick latency (measured: p99 -0.3 ms on the paper-uniform bench)
    with threadpool_limits(limits=1, user_api="blas"):
        code = run_node(UqMonitorNode, args)
    raise SystemExit(code)


if __name__ == "__main__":
    main()
