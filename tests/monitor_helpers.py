"""Helpers for the uq_monitor tests: the live graph in one process with the monitor and a probe."""
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64MultiArray

from helpers import GAUSSIAN_YAML, spin_until
from sls_graph.qos import command_qos
from sls_graph.uq_wire import decode
from sls_pid_controller.controller_node import PidControllerNode
from sls_thermal_plant.camera_node import ThermalCameraNode
from sls_thermal_plant.plant_node import ThermalPlantNode
from sls_uq_monitor.monitor.node import UqMonitorNode


class UqProbe(Node):
    """Collects /sls/uq/error, /sls/uq/power, /sls/uq/status (decoded) and /diagnostics."""

    def __init__(self, name="uq_probe"):
        super().__init__(name)
        self.error, self.power, self.status, self.diagnostics, self.raw = [], [], [], [], []
        for topic, store in (("/sls/uq/error", self.error), ("/sls/uq/power", self.power),
                             ("/sls/uq/status", self.status)):
            self.create_subscription(Float64MultiArray, topic, self._cb(store), command_qos())
        self.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, command_qos())

    def _cb(self, store):
        def f(msg):
            self.raw.append(list(msg.data))
            store.append(decode(msg))
        return f

    def monitor_statuses(self):
        return [s for arr in self.diagnostics for s in arr.status if s.name.startswith("uq_monitor")]


def make_monitor(yaml=GAUSSIAN_YAML, overrides=()):
    args = ["--ros-args", "--params-file", str(yaml)]
    return UqMonitorNode(cli_args=args, parameter_overrides=list(overrides))


def run_live_graph(iterations, seed=1, yaml=GAUSSIAN_YAML, monitor_overrides=(), timeout=600.0, watchdog_s=None):
    """plant + camera + controller + monitor + probe, lockstep, in one executor. ``watchdog_s``:
    the controller's frame_timeout and the plant's resend_timeout (wall seconds; default theirs,
    2 and 1 s), for runs that test something else than the watchdogs on a shared machine."""
    watch = [] if watchdog_s is None else [float(watchdog_s)]
    args = ["--ros-args", "--params-file", str(yaml)]
    shared = [Parameter("iterations", value=iterations)]
    monitor = make_monitor(yaml, monitor_overrides)
    probe = UqProbe()
    ex = SingleThreadedExecutor()
    for n in (monitor, probe):
        ex.add_node(n)
    assert spin_until(ex, lambda: monitor.status_pub.get_subscription_count() >= 1
                      and monitor.error_pub.get_subscription_count() >= 1, 10)
    camera = ThermalCameraNode(cli_args=args, parameter_overrides=shared + [Parameter("seed", value=seed)])
    controller = PidControllerNode(cli_args=args, parameter_overrides=shared + [
        Parameter("frame_timeout", value=w) for w in watch])
    plant = ThermalPlantNode(cli_args=args, parameter_overrides=shared + [
        Parameter("resend_timeout", value=w) for w in watch] + [
        Parameter("start_delay", value=0.2),
        Parameter("wait_for_subscribers", value=["/sls/plant/temperature_field:1", "/sls/camera/image:2",
                                                 "/sls/laser/power:2"])])
    nodes = [plant, camera, controller, monitor, probe]
    for n in (plant, camera, controller):
        ex.add_node(n)
    try:
        assert spin_until(ex, lambda: plant.finished and len(probe.status) >= iterations, timeout)
        spin_until(ex, lambda: False, 0.2)
    finally:
        for n in nodes:
            ex.remove_node(n)
        for n in nodes:
            n.destroy_node()
    return monitor, probe, plant
