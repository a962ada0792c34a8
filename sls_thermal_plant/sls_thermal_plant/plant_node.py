"""`thermal_plant` node: runs the heat-bed grid simulator, owns simulated time.

Each control tick k (sim time t_k = k * dt, dt = 1 / control_rate_hz) it publishes /clock = t_k,
the temperature field and the true ROI temperature, all stamped t_k. In lockstep mode it then waits
for the controller's power command stamped t_k, applies it over [t_k, t_k+1) and publishes tick
k+1; a run is deterministic and as fast as the CPU allows. If no answer comes within
``resend_timeout`` (wall clock) it re-publishes tick k (the camera re-sends an identical frame).
With ``monitor_max_lag`` >= 0 (``sls-uq run`` sets 8 when it starts a monitor) the plant also
waits, before publishing tick k+1, until the uq_monitor has published its status for tick
k - monitor_max_lag, so a lockstep run goes at the monitor's pace and its bag has every monitor
tick; a monitor silent for ``monitor_timeout`` s is no longer waited for (warned).
In real-time mode a wall-clock timer advances the plant every dt with the latest command; it
starts once tick 0 has been answered (re-published every ``resend_timeout`` until then): DDS
discovery can take seconds under load, and best-effort frames sent before the controller's
endpoints matched were lost (a 64 Hz run began with ~100 unanswered ticks).
The laser power applied is always clamped to [0, laser_p_max].

Power commands are stamp-checked against the plant's own sim time t_k (``sls_graph.stamps.
stamp_problem``): a negative stamp, one more than 1 ms off the tick grid or one beyond t_k + dt is
rejected (throttled warning naming the stamp and t_k, counted in ``rejected_commands``) and never
applied: in lockstep only the answer stamped t_k advances the plant (older ones are stale re-sent
answers, ignored silently), in real time a rejected command does not count as a fresh command, so
the command timeout still falls back to 0 W.
"""
from __future__ import annotations

import math
import time
from dataclasses import fields

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Temperature

from sls_graph import uq_wire
from sls_graph.geometry import control_period, specimen_roi_mask
from sls_graph.image import image_from_array
from sls_graph.node import create_publisher, create_subscription, run_node
from sls_graph.params import Param, StartupError, declare, shared_params
from sls_graph.stamps import ns_to_stamp, period_ns, stamp_of_tick, stamp_problem, stamp_to_ns
from sls_graph.topics import (
    CLOCK_TOPIC,
    FIELD_TOPIC,
    IMAGE_TOPIC,
    POWER_TOPIC,
    ROI_TOPIC,
    UQ_STATUS_TOPIC,
    format_topic_counts,
    parse_topic_counts,
)

from .camera_model import CameraConfig, ThermalCamera
from .plant_model import HeatBedPlant, PlantParams

_PLANT_DOC = {
    "density": ("kg/m^3", "powder bulk density rho"),
    "heat_capacity": ("J/(kg K)", "specific heat capacity c"),
    "conductivity": ("W/(m K)", "thermal conductivity k of the powder bed"),
    "absorptivity": ("-", "absorptivity A of the powder at the laser wavelength, (0, 1]"),
    "beam_radius": ("m", "1/e^2 beam radius w (eq. 5)"),
    "penetration_depth": ("m", "optical penetration depth d_p (eq. 5)"),
    "layer_depth": ("m", "thickness of the modelled top layer"),
    "h_top": ("W/(m^2 K)", "surface loss coefficient (convection + linearised radiation)"),
    "h_cake": ("W/(m^2 K)", "conduction loss coefficient into the powder cake"),
    "heater_temperature": ("degC", "temperature the heaters hold with the laser off"),
    "initial_temperature": ("degC", "surface temperature at t = 0"),
    "layer_height_mm": ("mm", "layer height"),
    "hatch_mm": ("mm", "hatch distance"),
    "scan_speed_mm_s": ("mm/s", "scan speed"),
    "cell_mm": ("mm", "grid cell size; must divide 90 mm"),
    "substeps": ("-", "diffusion sub-steps per control period"),
    "path_step_mm": ("mm", "spacing of laser positions integrated along the path"),
    "laser_p_max": ("W", "laser power limit; the plant never applies more"),
}
_RANGES = {"absorptivity": (1e-6, 1.0), "substeps": (1, 10000), "heater_temperature": (-50.0, 400.0),
           "initial_temperature": (-50.0, 400.0)}


def plant_param_list() -> list[Param]:
    out = []
    for f in fields(PlantParams):
        unit, text = _PLANT_DOC[f.name]
        default = f.default
        low, high = _RANGES.get(f.name, (0.0, 1e9) if f.name not in ("h_top", "h_cake") else (0.0, 1e6))
        out.append(Param(f.name, default, f"{text} ({unit})", low, high))
    return out


def plant_node_param_list() -> list[Param]:
    """Every parameter of the thermal_plant node (besides the shared ones): the physics, start-up and timeouts."""
    return plant_param_list() + [
        Param("wait_for_subscribers", format_topic_counts({FIELD_TOPIC: 1, IMAGE_TOPIC: 1, POWER_TOPIC: 1}),
              "Start condition, 'topic:count' entries: tick 0 is published once every topic has at "
              "least that many subscriptions"),
        Param("start_delay", 0.3, "Wall seconds to wait after the start condition holds (lets DDS "
              "endpoints match)", 0.0, 60.0),
        Param("resend_timeout", 1.0, "Lockstep (and real time until tick 0 is answered): wall seconds "
              "without an answer before tick k is published again", 0.01, 3600.0),
        Param("command_timeout", 1.0, "Real time: wall seconds without a power command before the "
              "plant applies 0 W", 0.01, 3600.0),
        Param("monitor_max_lag", -1, "Lockstep: advance past tick k only once the uq_monitor has published its "
              "status for tick k - monitor_max_lag (-1 = do not wait for a monitor)", -1, 10**6),
        Param("monitor_timeout", 10.0, "Lockstep: wall seconds to wait for a lagging monitor before the plant "
              "stops waiting for it (with a warning)", 0.1, 3600.0),
    ]


class ThermalPlantNode(Node):
    def __init__(self, **kwargs):
        super().__init__("thermal_plant", **kwargs)
        shared = declare(self, shared_params())
        values = declare(self, plant_node_param_list())
        try:
            self.dt = control_period(shared["control_rate_hz"])
            self.params_ = PlantParams(**{f.name: values[f.name] for f in fields(PlantParams)})
            self.start_condition = parse_topic_counts(values["wait_for_subscribers"],
                                                     "parameter 'wait_for_subscribers' entry")
        except ValueError as exc:
            raise StartupError(f"thermal_plant: {exc}") from exc
        self.lockstep = shared["lockstep"]
        self.iterations = shared["iterations"]
        self.start_delay = values["start_delay"]
        self.resend_timeout = values["resend_timeout"]
        self.command_timeout = values["command_timeout"]
        self.monitor_max_lag = values["monitor_max_lag"] if self.lockstep else -1
        self.monitor_timeout = values["monitor_timeout"]
        self._monitor_tick = -1          # latest tick the monitor published a status for
        self._held_power = None          # lockstep: the answer to this tick, held while the monitor lags
        self._held_since = 0.0

        self.plant = HeatBedPlant(self.params_)
        self._camera_geometry = ThermalCamera(CameraConfig(noise="none"), self.plant.n)
        self._roi = specimen_roi_mask(self.plant.specimen)

        self.clock_pub = create_publisher(self, CLOCK_TOPIC)
        self.field_pub = create_publisher(self, FIELD_TOPIC, self.lockstep)
        self.roi_pub = create_publisher(self, ROI_TOPIC)
        create_subscription(self, POWER_TOPIC, self._on_power)
        if self.monitor_max_lag >= 0:
            create_subscription(self, UQ_STATUS_TOPIC, self._on_monitor_status)

        self.tick = 0
        self.started = False
        self.finished = False
        self._condition_met_at = None
        self._last_publish = 0.0
        self._latest_power = 0.0
        self._latest_power_wall = None
        self.applied_powers: list[float] = []
        self.rejected_commands = 0
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._watchdog = self.create_timer(0.05, self._on_watchdog, clock=steady)
        self._rt_timer = None  # real time: created once tick 0 has been answered
        self.get_logger().info(
            f"plant ready: dt={self.dt} s, {'lockstep' if self.lockstep else 'real time'}, "
            f"iterations={self.iterations or 'unlimited'}, grid {self.plant.n}x{self.plant.n} cells, "
            f"layer scan time {self.plant.path.layer_time_s:.2f} s")

    # -- time and publishing ---------------------------------------------------------------
    def stamp_ns(self, tick: int) -> int:
        return stamp_of_tick(tick, self.dt)

    def _publish_tick(self):
        ns = self.stamp_ns(self.tick)
        clock = ClockMsg()
        ns_to_stamp(ns, clock.clock)
        self.clock_pub.publish(clock)
        field = self.plant.field
        self.field_pub.publish(image_from_array(np.flipud(field), ns, "print_bed"))
        roi = Temperature()
        ns_to_stamp(ns, roi.header.stamp)
        roi.header.frame_id = "print_bed"
        roi.temperature = float(self._camera_geometry.true_image(field)[self._roi].mean())
        roi.variance = 0.0
        self.roi_pub.publish(roi)
        self._last_publish = time.monotonic()

    def _advance(self, power: float):
        p = min(max(float(power), 0.0), self.params_.laser_p_max)
        self.applied_powers.append(p)
        self.plant.step(p, self.dt)
        self.tick += 1
        if self.iterations and self.tick >= self.iterations:
            self.finished = True
            self.get_logger().info(f"run complete: {self.tick} ticks")
            return
        self._publish_tick()

    # -- callbacks -------------------------------------------------------------------------
    def _on_power(self, msg):
        if not msg.effort or not math.isfinite(msg.effort[0]):
            self.get_logger().warning("ignored a power command without a finite effort[0]",
                                      throttle_duration_sec=1.0)
            return
        power = float(msg.effort[0])
        stamp = stamp_to_ns(msg.header.stamp)
        now = self.stamp_ns(self.tick)
        problem = stamp_problem(stamp, period_ns(self.dt), now, None)
        if problem is not None:
            self.rejected_commands += 1
            self.get_logger().warning(f"rejected a power command stamped {stamp} ns (sim time t_{self.tick} = {now} ns):"
                                      f" {problem}", throttle_duration_sec=1.0)
            return
        if self.lockstep:
            if not self.started or self.finished:
                return
            if stamp != now:
                return  # stale answer to an earlier tick (a re-sent frame), already applied
            if self._monitor_lags():
                self._held_power, self._held_since = power, time.monotonic()
                return
            self._advance(power)
        else:
            self._latest_power = power
            self._latest_power_wall = time.monotonic()
            if self._rt_timer is None and self.started and stamp == now:
                # tick 0 answered: the loop is closed, the free-running clock starts
                self._rt_timer = self.create_timer(self.dt, self._on_realtime_tick,
                                                   clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _monitor_lags(self) -> bool:
        return self.monitor_max_lag >= 0 and self.tick - self._monitor_tick > self.monitor_max_lag

    def _on_monitor_status(self, msg):
        try:
            tick = int(round(uq_wire.decode(msg)["tick"]))
        except uq_wire.WireError:
            return
        self._monitor_tick = max(self._monitor_tick, tick)
        self._release_held()

    def _release_held(self):
        if self._held_power is not None and not self._monitor_lags():
            power, self._held_power = self._held_power, None
            self._advance(power)

    def _on_watchdog(self):
        now = time.monotonic()
        if not self.started:
            if not self._start_condition_holds():
                self._condition_met_at = None
                return
            if self._condition_met_at is None:
                self._condition_met_at = now
            if now - self._condition_met_at < self.start_delay:
                return
            self.started = True
            self.get_logger().info("start condition met: publishing tick 0")
            self._publish_tick()
            return
        if self._held_power is not None and now - self._held_since > self.monitor_timeout:
            self.get_logger().warning(f"the uq_monitor published no status for tick {self.tick - self.monitor_max_lag} "
                                      f"within {self.monitor_timeout} s (latest: {self._monitor_tick}): no longer "
                                      "waiting for it")
            self.monitor_max_lag = -1
            self._release_held()
            return
        if (self.lockstep or self._rt_timer is None) and not self.finished and self._held_power is None \
                and now - self._last_publish > self.resend_timeout:
            self.get_logger().warning(f"no power command for tick {self.tick} within {self.resend_timeout} s: "
                                      "publishing it again", throttle_duration_sec=5.0)
            self._publish_tick()

    def _on_realtime_tick(self):
        if self.finished:
            return
        power = self._latest_power
        if self._latest_power_wall is None or time.monotonic() - self._latest_power_wall > self.command_timeout:
            if self.tick > 0:
                self.get_logger().warning(f"no power command for {self.command_timeout} s: applying 0 W",
                                          throttle_duration_sec=5.0)
            power = 0.0
        self._advance(power)

    def _start_condition_holds(self) -> bool:
        return all(self.count_subscribers(topic) >= count for topic, count in self.start_condition)


def main(args=None):
    raise SystemExit(run_node(ThermalPlantNode, args, name="thermal_plant",
                              params=shared_params() + plant_node_param_list()))


if __name__ == "__main__":
    main()
