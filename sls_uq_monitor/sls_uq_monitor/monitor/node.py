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
  ``sls_graph.image.decode_frame`` and ``measurement.frame_temperature``) still advances the twin
  (the tick happened), flag BAD_FRAME, the way the controller handles it: the plant on ``safe_power``, the
  PID memory unchanged (``DistributionalTwin.advance(bad_frame=True)``).
* stamps are checked first (``sls_graph.stamps.stamp_problem``): a frame or controller message
  stamped negative, more than 1 ms off the tick grid, more than one control period beyond the
  node's sim time (/clock) or, before the first /clock message, more than
  ``MAX_STAMP_JUMP_TICKS`` periods past the latest frame, is rejected -- counted (``bad_stamps``),
  warned about (throttled, naming the stamp and the reference), the ``camera frames`` /
  ``controller messages`` diagnostic raised, flag BAD_STAMP on the next tick -- and never becomes
  the latest stamp. A clock-confirmed gap longer than ``monitor.ticks.MAX_CATCHUP_TICKS`` is
  flagged BAD_STAMP too and the twin catches up only that many ticks (bounded work per frame).
* for every tick the node publishes the predicted distributions of the tracking error E_k and the
  laser power P_k, then -- when the controller's measured temperature and power for that tick have
  arrived (they may come after the next frame; up to 8 ticks wait, in order: ``monitor.ticks``), or
  ``status_timeout`` wall seconds passed -- the status. Discovery under load: while no controller
  publisher is matched, and after the match until the controller's transient-local history has
  begun to arrive (a message on each of its topics; the match comes first, the history can take
  seconds) and for ``status_timeout`` after that, up to ``UNMATCHED_PENDING_TICKS`` ticks wait up to
  ``UNMATCHED_STATUS_TIMEOUT`` (a matched controller that stays silent that long: the normal
  limits).
  No published number is ever NaN or infinite (such a value is replaced as ``monitor.summary`` says
  and flagged NONFINITE_OUTPUT).

Topics: ``/sls/uq/error``, ``/sls/uq/power``, ``/sls/uq/status`` (``std_msgs/Float64MultiArray``,
reliable, one per tick; layouts, fields and flags in ``sls_graph.uq_wire``) and ``/diagnostics``
(``diagnostic_msgs/DiagnosticArray``, stamp = latest tick, published when a level or message class
changes and every ``diagnostic_period`` wall seconds; the rules in ``monitor.health``).

Parameters: see ``monitor_param_list`` (all read-only, validated at start-up; a scenario the
twin cannot handle stops the node with a message naming the parameter).
"""
from __future__ import annotations

import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from threadpoolctl import threadpool_limits

from sls_graph import uq_wire
from sls_graph.geometry import control_period
from sls_graph.image import FrameError, decode_image
from sls_graph.node import create_publisher, create_subscription, run_node
from sls_graph.params import Param, StartupError, declare, params_file_from_argv, shared_params
from sls_graph.stamps import ns_to_stamp, period_ns, sim_clock_ns, stamp_problem, stamp_to_ns
from sls_graph.topics import (
    DIAGNOSTICS_TOPIC,
    IMAGE_TOPIC,
    MEASURED_TOPIC,
    POWER_TOPIC,
    UQ_ERROR_TOPIC,
    UQ_POWER_TOPIC,
    UQ_STATUS_TOPIC,
)
from sls_pid_controller.measurement import default_roi, frame_temperature
from sls_thermal_plant.measurement_noise import NOISE_NAMES, NOISE_PARAMETERS_HELP, format_noise_spec

from .. import core as uq
from ..noise_check import InnovationTracker, NoiseCheck, NoiseLaw, learned_noise_terms, noise_check_for
from ..scenario import LEARNED
from ..warm_kernels import freeze_startup_heap, load_core_kernels, load_twin_kernels
from ..twin import ONLINE_DEFAULTS, ONLINE_METHODS, DistributionalTwin, TwinError
from .health import ERROR, OK, WARN, Health
from .summary import Finite, exceedance, finite_row, status_row, summarize
from .ticks import MAX_CATCHUP_TICKS, MAX_PENDING_TICKS, Tick, TickBook

UNMATCHED_STATUS_TIMEOUT = 30.0   # wall s a tick's status waits while no controller is matched at all
UNMATCHED_PENDING_TICKS = 1000    # ticks that may wait meanwhile (the publishers' history depth)
_LEVELS = {OK: DiagnosticStatus.OK, WARN: DiagnosticStatus.WARN, ERROR: DiagnosticStatus.ERROR}


def _multiarray(label: str, data: list) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(data), stride=len(data))]
    msg.layout.data_offset = 0
    msg.data = data
    return msg


def monitor_param_list() -> list[Param]:
    return [
        Param("scenario_file", "", "Scenario YAML the twin is built from; empty = the --params-file of the "
              "command line (or the built-in scenario named by 'scenario')"),
        Param("method", ONLINE_METHODS[0], f"Evaluation method of the distributions: {' | '.join(ONLINE_METHODS)}",
              additional_constraints=" | ".join(ONLINE_METHODS)),
        Param("size", uq.option_default("ttr", "size"), "ttr: number of Dirac atoms (power of two)", 4, 256),
        Param("samples", ONLINE_DEFAULTS["samples"], "mc: samples per tick", 100, 10**7),
        Param("seed", uq.option_default("mc", "seed"), "mc: base seed (tick k uses seed + k)", 0, 2**31 - 1),
        Param("tolerance", uq.option_default("exact", "tolerance"),
              "exact: COS numerical tolerance relative to the std", 1e-12, 0.1),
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
        # 2 s: longer than the lockstep plant's 1 s re-send timeout, so a controller answer that the loop
        # itself still waits for is never reported missing; in real time at most 8 ticks wait anyway
        Param("status_timeout", 2.0, "Wall seconds to wait for the controller's messages of a tick before "
              "its status is published without them", 0.001, 3600.0),
        Param("frame_timeout", 2.0, "Wall seconds without a camera frame (after the first) before the 'camera "
              "frames' diagnostic reports an outage (at least two control periods)", 0.01, 3600.0),
        Param("diagnostic_period", 1.0, "Wall seconds between periodic /diagnostics messages", 0.01, 3600.0),
        Param("noise_model", "", "Per-frame measurement error the twin assumes: " + ", ".join(NOISE_NAMES)
              + "; empty = the camera's (noise / noise_parameters of the scenario); 'learned' = the camera's "
              "until learn_ticks innovations have arrived, then the noise learned from them"),
        Param("learn_ticks", 500, "noise_model 'learned': innovations collected before the twin switches to "
              "their empirical law", 20, 10**6),
        Param("noise_model_parameters", (), "Parameters of noise_model: " + NOISE_PARAMETERS_HELP
              + "; empty = the name's defaults"),
    ]


class UqMonitorNode(Node):
    def __init__(self, **kwargs):
        super().__init__("uq_monitor", **kwargs)
        shared = declare(self, shared_params())
        v = declare(self, monitor_param_list())
        self.p = v
        if v["method"] not in ONLINE_METHODS:
            raise StartupError(f"uq_monitor: parameter 'method' must be one of {', '.join(ONLINE_METHODS)} "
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
        self.dt_ns = period_ns(self.dt)
        self.scenario = self._load_scenario(v["scenario_file"], shared, kwargs.get("cli_args"))
        if abs(self.scenario.dt - self.dt) > 1e-12:
            raise StartupError(f"uq_monitor: parameter 'control_rate_hz' ({shared['control_rate_hz']} Hz) differs "
                               f"from the scenario file's ({self.scenario.control_rate_hz} Hz)")
        try:
            noise_name, noise_params = self.scenario.assumed_noise(v["noise_model"] or None,
                                                                   v["noise_model_parameters"])
            terms = self.scenario.assumed_error_terms(noise_name, noise_params)
        except ValueError as exc:
            raise StartupError(f"uq_monitor: parameter 'noise_model' / 'noise_model_parameters': {exc}") from exc
        self.noise_spec = format_noise_spec(noise_name, noise_params)
        if v["method"] == "exact":
            # its compiled kernels loaded now, before the twin (its reset aligns the registry past
            # these sources), not in the first tick's frame callback: numba's import and cache
            # load stalled that callback past the wait for the controller's answer
            load_core_kernels()
            load_twin_kernels()
        try:
            self.twin = DistributionalTwin(self.scenario, method=v["method"], window=v["window"],
                                           merge_every=v["merge_every"], noise_terms=terms,
                                           **{k: v[k] for k in uq.option_names() if k in v})
        except TwinError as exc:
            raise StartupError(f"uq_monitor: scenario parameter '{exc.parameter}': {exc}") from exc
        self.innovations = InnovationTracker(self.twin.model)
        self.learning = [] if v["noise_model"] == LEARNED else None   # innovations collected to learn from
        self.noise_check = noise_check_for(terms, self.noise_spec)
        self.setpoint = self.scenario.pid.setpoint
        self.levels = uq_wire.quantile_levels(v["quantile_count"])
        self._all_levels = np.concatenate((self.levels, [0.025, 0.975]))
        self.roi = default_roi()

        self.book = TickBook(self.dt_ns)
        self.counts = self.book.counts
        self.health = Health(v)
        self.latencies = deque(maxlen=1000)
        self.work_ms = deque(maxlen=1000)   # whole frame callback, including a due merge
        self._last_diag_wall = 0.0
        self._latest = None                       # latest status row, for the diagnostics

        self.error_pub = create_publisher(self, UQ_ERROR_TOPIC)
        self.power_pub = create_publisher(self, UQ_POWER_TOPIC)
        self.status_pub = create_publisher(self, UQ_STATUS_TOPIC)
        self.diag_pub = create_publisher(self, DIAGNOSTICS_TOPIC)
        create_subscription(self, IMAGE_TOPIC, self._on_frame, shared["lockstep"])
        self._last_frame_wall = None              # wall time of the latest frame (of any kind)
        self._outage = False                      # no frame for frame_timeout: reported
        self._last_tick = shared["iterations"] - 1 if shared["iterations"] else None   # the run's end
        self._matched_at = None                   # wall time the controller was first seen matched
        self._heard_kinds = set()                 # its topics heard from since the match
        self._heard_at = None                     # wall time all of them had been (its history comes)
        self._controller_subs = (create_subscription(self, MEASURED_TOPIC, self._on_measured),
                                 create_subscription(self, POWER_TOPIC, self._on_power))
        self.create_timer(0.05, self._on_timer, clock=Clock(clock_type=ClockType.STEADY_TIME))
        camera = format_noise_spec(self.scenario.camera.noise, self.scenario.camera.noise_parameters)
        learned = f" (learned after {v['learn_ticks']} innovations)" if self.learning is not None else ""
        self.get_logger().info(
            f"uq monitor ready: scenario {self.scenario.name}, method {v['method']} ({self.twin.evaluator}), assumed noise "
            f"{self.noise_spec}{learned} (camera: {camera}), model {self.twin.model.origin}, window "
            f"{self.twin.window} sources, merge every {self.twin.merge_every} ticks")
        freeze_startup_heap()   # (after start-up: full collections then skip its objects)

    # -- start-up ----------------------------------------------------------------------------
    def _load_scenario(self, scenario_file, shared, cli_args):
        from ..scenario import load_scenario, scenario_names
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
    def _on_frame(self, msg):
        t_in = time.perf_counter()
        self._frame_arrived()
        stamp = stamp_to_ns(msg.header.stamp)
        book = self.book
        clock = sim_clock_ns(self)
        problem = stamp_problem(stamp, self.dt_ns, clock, book.last_stamp)
        if problem is not None:
            text = book.reject("frame", stamp, problem)
            self._raise_frame_problem(f"{text} (stamp {stamp} ns, reference {self._reference(clock)}): ignored",
                                      self.twin.tick)
            return
        dup = stamp == book.last_stamp
        what = book.old_frame(stamp)
        if what is not None:
            self._raise_frame_problem(f"{what}: ignored", self.twin.tick)
            if not dup:
                self.get_logger().warning(f"ignored an {what}", throttle_duration_sec=1.0)
            return
        tick = book.accept_frame(stamp)
        while book.full(self._pending_limit()):
            self._finish(book.oldest())
        rec = book.new_tick(tick, stamp)
        try:
            frame_temperature(decode_image(msg), self.roi)
        except FrameError as exc:
            book.mark_bad_frame(rec)
            self._raise_frame_problem(f"bad frame at tick {tick}: {exc}", tick)
        catch_up = book.align(rec, self.twin.tick)
        if catch_up < rec.missed:
            self._raise_frame_problem(f"{rec.missed} frame(s) missing before tick {rec.tick} (more than "
                                      f"{catch_up}: a stamp fault): twin advanced {catch_up} ticks without them",
                                      rec.tick)
        elif rec.missed > 0:
            self._raise_frame_problem(f"{rec.missed} frame(s) missing before tick {rec.tick}: twin advanced "
                                      "without them", rec.tick)
        for _ in range(catch_up):
            self.twin.advance()
        if self.twin.tick < rec.tick:
            self.twin.tick = rec.tick   # resynchronised after a gap longer than the catch-up bound
        values = self.twin.advance(merge=False, bad_frame=rec.bad_frame)   # mirrors safe_power
        rec.tracked_sources = self.twin.tracked_sources()  # the twin's size at this tick
        self._predict(rec, values)
        rec.latency_ms = (time.perf_counter() - t_in) * 1e3
        self.latencies.append(rec.latency_ms)
        for kind, value in book.add(rec):
            self._attach(rec, kind, value)
        book.drop_early_before(stamp)
        self._flush_complete()
        del values   # the tick's graph; its last reference can free a merged-away history
        self.twin.merge_if_due()   # off the latency path: the distributions are published
        self.work_ms.append((time.perf_counter() - t_in) * 1e3)

    def _predict(self, rec: Tick, values):
        finite = Finite()
        out = []
        for value, pub in ((values.error, self.error_pub), (values.power, self.power_pub)):
            d = self.twin.evaluate(value)
            stats_ = summarize(d, self._all_levels, self.twin.truncation_bound(value), finite)
            pub.publish(_multiarray(*uq_wire.encode_dist(rec.tick, rec.stamp, stats_, stats_["quantiles"])))
            out.append(stats_)
        rec.err, rec.pw = out
        rec.err["p_exceeds"] = finite(exceedance(rec.err["dist"], self.p["error_limit"]))
        if rec.err["p_exceeds"] > self.p["error_exceedance_warn"]:
            rec.flags |= uq_wire.ERROR_LIMIT
        if rec.pw["ci95"][1] - rec.pw["ci95"][0] > self.p["power_interval_warn"]:
            rec.flags |= uq_wire.POWER_INTERVAL_LIMIT
        if finite.replaced:
            rec.flags |= uq_wire.NONFINITE_OUTPUT
            self.counts["nonfinite_outputs"] += 1

    # -- controller messages -----------------------------------------------------------------
    def _on_measured(self, msg):
        self._controller_msg(stamp_to_ns(msg.header.stamp), "measured", float(msg.temperature))

    def _on_power(self, msg):
        value = float(msg.effort[0]) if len(msg.effort) else float("nan")
        self._controller_msg(stamp_to_ns(msg.header.stamp), "power", value)

    def _reference(self, clock) -> str:
        if clock is not None:
            return f"sim time {clock} ns"
        last = self.book.last_stamp
        return f"latest frame stamp {last} ns" if last is not None else "no reference yet"

    def _controller_msg(self, stamp: int, kind: str, value: float):
        if self._heard_at is None:
            self._heard_kinds.add(kind)
            if len(self._heard_kinds) == len(self._controller_subs):
                self._heard_at = time.monotonic()
        clock = sim_clock_ns(self)
        problem = stamp_problem(stamp, self.dt_ns, clock, self.book.last_stamp)
        if problem is not None:
            text = self.book.reject(f"{kind} message", stamp, problem)
            text = f"{text} (stamp {stamp} ns, reference {self._reference(clock)}): ignored"
            self.health.raise_controller_problem(text, self.twin.tick)
            self.get_logger().warning(text, throttle_duration_sec=1.0)
            self._publish_diagnostics(force_check=True)
            return
        verdict, rec = self.book.controller_msg(stamp, kind, value)
        if verdict == "repeated":
            self._stale(f"repeated {kind} message for tick {rec.tick}: ignored", rec)
        elif verdict == "attach":
            self._attach(rec, kind, value)
            self._flush_complete()
        elif verdict == "old":
            self._stale(f"{kind} message for an old tick (stamp {stamp * 1e-9:.3f} s): ignored", rec)

    def _stale(self, message: str, rec):
        self.book.stale(rec)
        self.health.raise_controller_problem(message, self.twin.tick)
        self._publish_diagnostics(force_check=True)

    def _attach(self, rec: Tick, kind: str, value: float):
        text = self.book.attach(rec, kind, value)
        if text is not None:
            self.health.raise_controller_problem(text, rec.tick)
            self.get_logger().warning(text, throttle_duration_sec=1.0)

    def _flush_complete(self):
        """Publish the statuses of the oldest pending ticks that have their controller messages,
        in tick order."""
        while (rec := self.book.next_complete()) is not None:
            self._finish(rec)

    def _controller_matched(self) -> bool:
        """A controller's publishers are matched with our subscriptions (not merely in the ROS graph,
        which can know them from ros_discovery_info before DDS has matched the endpoints)."""
        return all(sub.get_publisher_count() > 0 for sub in self._controller_subs)

    def _controller_settled(self) -> bool:
        """The controller is matched, its transient-local history has begun to arrive (a message on
        each of its topics since the match) and ``status_timeout`` wall seconds have passed since
        then -- or, if it stays silent, UNMATCHED_STATUS_TIMEOUT since the match. A match comes
        before the history it delivers, which under load can take longer than ``status_timeout``:
        ticks that waited through discovery keep the discovery limits until their answers can come."""
        if not self._controller_matched():
            self._matched_at = self._heard_at = None
            self._heard_kinds = set()
            return False
        now = time.monotonic()
        if self._matched_at is None:
            self._matched_at = now
        if self._heard_at is None:
            return now - self._matched_at >= UNMATCHED_STATUS_TIMEOUT
        return now - self._heard_at >= self.p["status_timeout"]

    def _status_timeout(self) -> float:
        """status_timeout, or UNMATCHED_STATUS_TIMEOUT until the controller is settled: DDS
        discovery between two processes can take longer than 2 s under load, and the controller's
        topics are transient local, so its first answers still arrive once it matches."""
        timeout = self.p["status_timeout"]
        return timeout if self._controller_settled() else max(timeout, UNMATCHED_STATUS_TIMEOUT)

    def _pending_limit(self) -> int:
        """Ticks that may wait for the controller's answers: MAX_PENDING_TICKS, or UNMATCHED_PENDING_TICKS
        until the controller is settled (frames keep coming from a replay or a lockstep plant while
        the monitor's link to the controller is still being discovered; its answers arrive once it is)."""
        return MAX_PENDING_TICKS if self._controller_settled() else UNMATCHED_PENDING_TICKS

    def _frame_arrived(self):
        now = time.monotonic()
        if self._outage:
            self._outage = False
            self.get_logger().info(f"camera frames resumed after {now - self._last_frame_wall:.1f} s")
        self._last_frame_wall = now

    def _check_frame_outage(self):
        """A camera (or link) that stopped sends nothing to react to: the timer reports it (not
        after the run's last tick: the normal end)."""
        if self._last_frame_wall is None or (self._last_tick is not None and self.twin.tick > self._last_tick):
            return
        age = time.monotonic() - self._last_frame_wall
        if age <= max(self.p["frame_timeout"], 2.0 * self.dt):   # a slow refresh rate is no outage
            return
        tick = self.twin.tick - 1
        text = f"no camera frame for {age:.1f} s (last: tick {tick})"
        self.health.raise_frame_problem(text, tick)   # the age stays current in the periodic messages
        if not self._outage:
            self._outage = True
            self.counts["frame_outages"] += 1
            self.get_logger().warning(text)
            self._publish_diagnostics(force_check=True)

    def _on_timer(self):
        self._check_frame_outage()
        while (rec := self.book.next_timed_out(self._status_timeout())) is not None:
            self._finish(rec)
        self._flush_complete()
        if time.monotonic() - self._last_diag_wall > self.p["diagnostic_period"] and self._latest is not None:
            self._publish_diagnostics(periodic=True)

    # -- status ------------------------------------------------------------------------------
    def _finish(self, rec: Tick):
        problem = self.book.close(rec)
        if problem is not None:
            self.health.raise_controller_problem(problem, rec.tick)
        self._innovate(rec)
        row = status_row(rec, self.setpoint)
        self.status_pub.publish(_multiarray(*uq_wire.encode_status(finite_row(row))))
        self._latest = row
        self._publish_diagnostics(force_check=True)

    def _innovate(self, rec: Tick):
        """The tick's innovation (measured minus the model's prediction from the commanded powers),
        fed to the noise check; then the prediction advances on the tick's power (the safe power
        when the monitor never got it: what the plant does without a command)."""
        tracker = self.innovations
        if rec.tick - tracker.tick > MAX_CATCHUP_TICKS:   # after a stamp fault: bounded work, then resync
            tracker.skip_to(tracker.tick + MAX_CATCHUP_TICKS, self.scenario.safe_power)
            tracker.tick = rec.tick
        tracker.skip_to(rec.tick, self.scenario.safe_power)
        if tracker.tick != rec.tick:   # a tick older than the prediction (cannot happen: ticks finish in order)
            return
        if not rec.bad_frame and rec.measured is not None and np.isfinite(rec.measured):
            rec.innovation = tracker.innovation(rec.measured)
            rec.innovation_pit = self.noise_check.update(rec.innovation)
            if self.learning is not None:
                self._learn(rec)
        power = rec.power if rec.power is not None and np.isfinite(rec.power) else self.scenario.safe_power
        tracker.advance(power)
        rec.noise_score = self.noise_check.score()
        if rec.noise_score >= 1.0:
            rec.flags |= uq_wire.NOISE_INCONSISTENT

    def _learn(self, rec: Tick):
        """noise_model 'learned': collect innovations; after learn_ticks of them the twin assumes their
        empirical law (the core's kernel-smoothed empirical source) from the next tick on, in place of
        all the camera's error terms (the innovations hold them all), and the noise check restarts
        against it. Said in the log and in the measurement-noise diagnostic."""
        self.learning.append(rec.innovation)
        if len(self.learning) < self.p["learn_ticks"]:
            return
        terms = learned_noise_terms(self.learning, rec.tick)
        what = terms[0].what
        self.twin.set_noise_terms(terms)
        self.noise_spec = what
        self.noise_check = NoiseCheck(NoiseLaw.from_terms(terms, what))
        self.learning = None
        # the twin may already be a few ticks ahead of this status (ticks wait for the controller's answers)
        self.get_logger().info(f"measurement noise {what}: the twin assumes it from tick {self.twin.tick} on")

    # -- diagnostics -------------------------------------------------------------------------
    def _raise_frame_problem(self, message: str, tick: int):
        self.health.raise_frame_problem(message, tick)
        self.get_logger().warning(message, throttle_duration_sec=1.0)
        self._publish_diagnostics(force_check=True)

    def _publish_diagnostics(self, force_check=False, periodic=False):
        args = (self._latest, self.twin.tick - 1, self.counts)
        kw = {"noise": self.noise_check.verdict(), "evaluator": self.twin.evaluator}
        if not self.health.should_publish(self.health.statuses(*args, **kw), periodic):
            return
        statuses = self.health.statuses(*args, self.latencies, self.work_ms, **kw)   # + the latency percentiles
        arr = DiagnosticArray()
        ns_to_stamp(self.book.last_stamp or 0, arr.header.stamp)
        arr.status = [DiagnosticStatus(level=_LEVELS[s.level], name=s.name, hardware_id="sls_uq_monitor",
                                       message=s.message, values=[KeyValue(key=k, value=t) for k, t in s.values])
                      for s in statuses]
        self.diag_pub.publish(arr)
        self._last_diag_wall = time.monotonic()

    def destroy_node(self):
        try:
            for rec in list(self.book.pending.values()):
                self._finish(rec)
        except Exception:  # shutting down
            pass
        return super().destroy_node()


def main(args=None):
    # the twin's linear algebra is on 3 x n matrices: BLAS worker threads only add wake-up jitter
    # to the per-tick latency (measured: p99 -0.3 ms on the paper-uniform bench)
    with threadpool_limits(limits=1, user_api="blas"):
        code = run_node(UqMonitorNode, args, name="uq_monitor", params=shared_params() + monitor_param_list())
    raise SystemExit(code)


if __name__ == "__main__":
    main()
