"""`pid_controller` node: the paper's PID laser-power controller.

For every camera frame it computes the measured temperature (``measurement``), runs one
``pid.pid_step`` and publishes the laser power (`sensor_msgs/JointState`, name ['laser'],
effort [W]) stamped with the frame's tick. A frame that is malformed or has non-finite ROI pixels
never reaches the integrator: the controller commands ``safe_power`` for that tick, warns (throttled)
naming the problem, and resumes with the next good frame. If frames stop for ``frame_timeout``
wall seconds it commands ``safe_power`` until they return. The command is always within
[p_min, p_max]. A re-sent frame (same stamp) gets the same answer again; an older one is ignored.
"""
from __future__ import annotations

import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState, Temperature

from sls_graph.geometry import control_period
from sls_graph.image import FrameError, decode_image
from sls_graph.node import create_publisher, create_subscription, run_node
from sls_graph.params import Param, StartupError, declare, shared_params
from sls_graph.stamps import ns_to_stamp, stamp_to_ns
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
        self.roi = default_roi()
        self.state = PidState()
        self._last_stamp = None
        self._last_power = None
        self._last_frame_wall = None
        self._status = (DiagnosticStatus.OK, "waiting for frames")
        self.bad_frames = 0
        self.power_pub = create_publisher(self, POWER_TOPIC)
        self.measured_pub = create_publisher(self, MEASURED_TOPIC)
        self.diag_pub = create_publisher(self, DIAGNOSTICS_TOPIC)
        create_subscription(self, IMAGE_TOPIC, self._on_frame, shared["lockstep"])
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(min(0.25, self.frame_timeout / 4), self._on_watchdog, clock=steady)
        self.get_logger().info(f"controller ready: Kp={self.cfg.kp} Ki={self.cfg.ki} Kd={self.cfg.kd} "
                               f"setpoint={self.cfg.setpoint} degC, clamp [{self.cfg.p_min}, {self.cfg.p_max}] W")

    def _publish_power(self, stamp_ns: int, power: float):
        power = min(max(float(power), self.cfg.p_min), self.cfg.p_max)  # never outside the clamp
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
                                           values=[KeyValue(key="bad_frames", value=str(self.bad_frames))])]
            self.diag_pub.publish(arr)

    def _on_frame(self, msg: Image):
        stamp = stamp_to_ns(msg.header.stamp)
        self._last_frame_wall = time.monotonic()
        if self._last_stamp is not None and stamp <= self._last_stamp:
            if stamp == self._last_stamp and self._last_power is not None:
                self._publish_power(stamp, self._last_power)  # re-sent frame: same answer
            else:
                self.get_logger().warning(f"ignored an out-of-order frame (stamp {stamp} ns <= {self._last_stamp})",
                                          throttle_duration_sec=1.0)
            return
        self._last_stamp = stamp
        try:
            pixels = decode_image(msg)
            measured = frame_temperature(pixels, self.roi)
        except FrameError as exc:
            self.bad_frames += 1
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
    raise SystemExit(run_node(PidControllerNode, args))


if __name__ == "__main__":
    main()
