"""`pid_controller` node: the paper's PID laser-power controller.

For every camera frame it computes the measured temperature (``measurement``), runs one
``pid.pid_step`` and publishes the laser power (`sensor_msgs/JointState`, name ['laser'],
effort [W]) stamped with the frame's tick. A frame that is malformed or has non-finite ROI pixels
never reaches the integrator: the controller commands ``safe_power`` for that tick, warns (throttled)
naming the problem, and resumes with the next good frame. If frames stop for ``frame_timeout``
wall seconds it commands ``safe_power`` until they return. The command is always within
[p_min, p_max]. A re-sent frame (same stamp) gets the same answer again; an older one is ignored.

Stamp sanity (``sls_graph.stamps.stamp_problem``): a frame whose stamp is negative, more than 1 ms
off the tick grid, more than one control period beyond the node's sim time (/clock), or -- before
the first /clock message -- more than ``MAX_STAMP_JUMP_TICKS`` periods past the latest accepted
stamp, is rejected: no command is published for it, it never becomes the latest stamp (so real
frames keep being answered) and it does not feed the frame watchdog; a throttled warning names the
stamp and the reference, /diagnostics goes WARN ("rejected frame stamp: ...", key ``bad_stamps``).

End of run: with ``iterations`` > 0 the run ends after tick ``iterations - 1``; once that tick is
answered the controller logs "run complete" (info, once), publishes OK "run complete" and its
frame watchdog stays silent. A gap before that still warns and commands ``safe_power``.
"""
from __future__ import annotations

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState, Temperature

from sls_graph.geometry import control_period
from sls_graph.image import FrameError, decode_image
from sls_graph.node import create_publisher, create_subscription, run_node
from sls_graph.params import Param, StartupError, declare, shared_params
from sls_graph.stamps import ns_to_stamp, period_ns, sim_clock_ns, stamp_of_tick, stamp_problem, stamp_to_ns
from sls_graph.topics import DIAGNOSTICS_TOPIC, IMAGE_TOPIC, MEASURED_TOPIC, POWER_TOPIC

from .measurement import default_roi, frame_temperature
from .pid import PAPER_KD, PAPER_KI, PAPER_KP, PAPER_SETPOINT, LASER_P_MAX, PidConfig, PidState, pid_step


def controller_param_list() -> list[Param]:
    return [
        Param("kp", PAPER_KP, "Proportional gain (W/degC)", 0.0, 1e6),
        Param("ki", PAPER_KI, "Integral gain (W/(degC s))", 0.0, 1e6),
        Param("kd", PAPER_KD, "Derivative gain (W s/degC)", 0.0, 1e6),
        Param("setpoint", PAPER_SETPOINT, "Temperature setpoint T* (degC)", -50.0, 400.0),
        Param("p_min", 0.0, "Lower power clamp (W)", 0.0, 1e3),
        Param("p_max", LASER_P_MAX, "Upper power clamp (W), at most the laser's limit", 0.0, 1e3),
        Param("tracking_time", 0.0, "Anti-windup back-calculation time (s); 0 = one control period", 0.0, 1e6),
        Param("safe_power", 0.0, "Power commanded while frames are bad or missing (W), within [p_min, p_max]",
              0.0, 1e3),
        Param("frame_timeout", 2.0, "Wall seconds without a frame before safe_power is commanded", 0.01, 3600.0),
    ]


class PidControllerNode(Node):
    def __init__(self, **kwargs):
        super().__init__("pid_controller", **kwargs)
        shared = declare(self, shared_params())
        v = declare(self, controller_param_list())
        try:
            self.cfg = PidConfig(kp=v["kp"], ki=v["ki"], kd=v["kd"], setpoint=v["setpoint"], p_min=v["p_min"],
                                 p_max=v["p_max"], dt=control_period(shared["control_rate_hz"]),
                                 tracking_time=v["tracking_time"] or None)
        except ValueError as exc:
            raise StartupError(f"pid_controller: {exc}") from exc
        if not self.cfg.p_min <= v["safe_power"] <= self.cfg.p_max:
            raise StartupError(f"pid_controller: parameter 'safe_power' must lie in [p_min, p_max] = "
                               f"[{self.cfg.p_min}, {self.cfg.p_max}] W (got {v['safe_power']})")
        self.safe_power = v["safe_power"]
        self.frame_timeout = v["frame_timeout"]
        self.dt_ns = period_ns(self.cfg.dt)
        self.iterations = shared["iterations"]
        # stamp of the run's last tick: once it is answered, silence is the normal end of the run
        self._final_stamp = stamp_of_tick(self.iterations - 1, self.cfg.dt) if self.iterations else None
        self.run_complete = False
        self.roi = default_roi()
        self.state = PidState()
        self._last_stamp = None
        self._last_power = None
        self._last_frame_wall = None
        self._status = (DiagnosticStatus.OK, "waiting for frames")
        self.bad_frames = 0
        self.bad_stamps = 0
        self.last_problem = None     # what was wrong with the latest frame (None: it was used)
        self.power_pub = create_publisher(self, POWER_TOPIC)
        self.measured_pub = create_publisher(self, MEASURED_TOPIC)
        self.diag_pub = create_publisher(self, DIAGNOSTICS_TOPIC)
        create_subscription(self, IMAGE_TOPIC, self._on_frame, shared["lockstep"])
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(min(0.25, self.frame_timeout / 4), self._on_watchdog, clock=steady)
        self.get_logger().info(f"controller ready: Kp={self.cfg.kp} Ki={self.cfg.ki} Kd={self.cfg.kd} "
                               f"setpoint={self.cfg.setpoint} degC, clamp [{self.cfg.p_min}, {self.cfg.p_max}] W")

    def _publish_power(self, stamp_ns: int, power: float):
        power = float(power)
        if not math.isfinite(power):   # min/max pass NaN through: never command it
            self.get_logger().error(f"non-finite power command {power}: commanding safe power {self.safe_power} W",
                                    throttle_duration_sec=1.0)
            power = self.safe_power
        power = min(max(power, self.cfg.p_min), self.cfg.p_max)  # never outside the clamp
        msg = JointState()
        ns_to_stamp(stamp_ns, msg.header.stamp)
        msg.header.frame_id = "laser"
        msg.name = ["laser"]
        msg.effort = [power]
        self.power_pub.publish(msg)
        self._last_power = power

    def _set_status(self, level, message: str, stamp_ns: int):
        changed = (level, message) != self._status
        self._status = (level, message)
        if changed:
            arr = DiagnosticArray()
            ns_to_stamp(stamp_ns, arr.header.stamp)
            arr.status = [DiagnosticStatus(level=level, name="pid_controller: measurement",
                                           message=message, hardware_id="mlx90640",
                                           values=[KeyValue(key="bad_frames", value=str(self.bad_frames)),
                                                   KeyValue(key="bad_stamps", value=str(self.bad_stamps))])]
            self.diag_pub.publish(arr)

    def _on_frame(self, msg: Image):
        stamp = stamp_to_ns(msg.header.stamp)
        self.last_problem = None
        clock = sim_clock_ns(self)
        problem = stamp_problem(stamp, self.dt_ns, clock, self._last_stamp)
        if problem is not None:
            self._reject_stamp(stamp, problem, clock)
            return
        if self._last_stamp is not None and stamp <= self._last_stamp:
            if stamp == self._last_stamp and self._last_power is not None:
                self._last_frame_wall = time.monotonic()      # the camera is alive: re-sent frame
                self._publish_power(stamp, self._last_power)  # re-sent frame: same answer
            else:
                self.last_problem = f"out-of-order frame (stamp {stamp} ns <= {self._last_stamp} ns)"
                self.get_logger().warning(f"ignored an {self.last_problem}", throttle_duration_sec=1.0)
            return
        self._last_stamp = stamp
        self._last_frame_wall = time.monotonic()
        try:
            self._control(msg, stamp)
        finally:
            if stamp == self._final_stamp and not self.run_complete:
                self.run_complete = True
                self.get_logger().info(f"run complete: tick {self.iterations - 1} answered, "
                                       f"no more frames expected")
                if self._status[0] == DiagnosticStatus.OK:   # a bad last frame keeps its WARN
                    self._set_status(DiagnosticStatus.OK, "run complete", stamp)

    def _reject_stamp(self, stamp: int, problem: str, clock):
        self.bad_stamps += 1
        self.last_problem = f"rejected frame stamp: {problem}"
        ref = (f"sim time {clock} ns" if clock is not None else
               f"latest accepted stamp {self._last_stamp} ns" if self._last_stamp is not None else "no reference")
        self.get_logger().warning(f"{self.last_problem} (stamp {stamp} ns, reference {ref}): frame ignored",
                                  throttle_duration_sec=1.0)
        self._set_status(DiagnosticStatus.WARN, self.last_problem, self._last_stamp or 0)

    def _control(self, msg: Image, stamp: int):
        try:
            pixels = decode_image(msg)
            measured = frame_temperature(pixels, self.roi)
        except FrameError as exc:
            self.bad_frames += 1
            self.last_problem = f"bad frame: {exc}"
            self.get_logger().warning(f"bad frame at t={stamp * 1e-9:.3f} s: {exc}; commanding safe power "
                                      f"{self.safe_power} W", throttle_duration_sec=1.0)
            self._set_status(DiagnosticStatus.WARN, f"bad frame: {exc}", stamp)
            self._publish_power(stamp, self.safe_power)
            return
        power, error, self.state = pid_step(self.cfg, self.state, measured)
        self._set_status(DiagnosticStatus.OK, "frames good", stamp)
        out = Temperature()
        ns_to_stamp(stamp, out.header.stamp)
        out.header.frame_id = msg.header.frame_id
        out.temperature = measured
        out.variance = 0.0
        self.measured_pub.publish(out)
        self._publish_power(stamp, float(power))

    def _on_watchdog(self):
        if self.run_complete:
            return   # the plant stopped after the last tick: silence is expected
        if self._last_frame_wall is None or time.monotonic() - self._last_frame_wall < self.frame_timeout:
            return
        now_ns = self.get_clock().now().nanoseconds
        self.get_logger().warning(f"no camera frame for {self.frame_timeout} s: commanding safe power "
                                  f"{self.safe_power} W", throttle_duration_sec=5.0)
        self._set_status(DiagnosticStatus.ERROR, f"no frame for {self.frame_timeout} s", now_ns)
        if self._last_stamp is None or now_ns > self._last_stamp:
            self._last_stamp = now_ns
            self._publish_power(now_ns, self.safe_power)
        self._last_frame_wall = time.monotonic()


def main(args=None):
    raise SystemExit(run_node(PidControllerNode, args, name="pid_controller",
                              params=shared_params() + controller_param_list()))


if __name__ == "__main__":
    main()
