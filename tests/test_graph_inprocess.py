"""All nodes of the loop in one process, real rclpy and Fast DDS, 200 lockstep ticks."""
import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image, JointState, Temperature

from helpers import GAUSSIAN_YAML, spin_until
from sls_graph.qos import command_qos, sensor_qos
from sls_graph.stamps import stamp_to_ns
from sls_pid_controller.controller_node import PidControllerNode
from sls_thermal_plant.camera_node import ThermalCameraNode
from sls_thermal_plant.plant_node import ThermalPlantNode


def run_loop(seed=1, iterations=200, noise=None, yaml=GAUSSIAN_YAML):
    args = ["--ros-args", "--params-file", str(yaml)]
    shared = [Parameter("iterations", value=iterations)]
    cam_over = shared + [Parameter("seed", value=seed)]
    if noise is not None:
        cam_over.append(Parameter("noise", value=noise))
    plant = ThermalPlantNode(cli_args=args, parameter_overrides=shared + [
        Parameter("start_delay", value=0.0),
        Parameter("wait_for_subscribers", value=["/sls/plant/temperature_field:1", "/sls/camera/image:2",
                                                 "/sls/laser/power:2"])])
    camera = ThermalCameraNode(cli_args=args, parameter_overrides=cam_over)
    controller = PidControllerNode(cli_args=args, parameter_overrides=shared)
    probe = Node("probe")
    seen = {"power": [], "frames": [], "measured": []}
    probe.create_subscription(JointState, "/sls/laser/power",
                              lambda m: seen["power"].append((stamp_to_ns(m.header.stamp), m.effort[0])), command_qos())
    probe.create_subscription(Image, "/sls/camera/image",
                              lambda m: seen["frames"].append((stamp_to_ns(m.header.stamp), m.height, m.width,
                                                               m.encoding, m.header.frame_id)), sensor_qos(True))
    probe.create_subscription(Temperature, "/sls/controller/measured_temperature",
                              lambda m: seen["measured"].append(m.temperature), command_qos())
    ex = SingleThreadedExecutor()
    nodes = [plant, camera, controller, probe]
    for n in nodes:
        ex.add_node(n)
    try:
        assert spin_until(ex, lambda: plant.finished and len(seen["power"]) >= iterations, 120)
        spin_until(ex, lambda: False, 0.1)
    finally:
        for n in nodes:
            ex.remove_node(n)
            n.destroy_node()
    return plant, seen


@pytest.fixture(scope="module")
def runs(ros_context):
    return {"a": run_loop(seed=1), "b": run_loop(seed=1), "c": run_loop(seed=2), "nominal": run_loop(noise="none")}


def test_lockstep_run_is_complete_and_stamped(runs):
    plant, seen = runs["a"]
    assert plant.tick == 200 and len(plant.applied_powers) == 200
    stamps = [s for s, _ in seen["power"]]
    assert stamps == [int(round(k * 0.25e9)) for k in range(200)]  # one answer per tick, in order
    assert [f[0] for f in seen["frames"]] == stamps
    assert {f[1:] for f in seen["frames"]} == {(24, 32, "32FC1", "mlx90640_optical_frame")}
    assert [p for _, p in seen["power"]] == plant.applied_powers


def test_same_seed_same_power_sequence_other_seed_differs(runs):
    pa = [p for _, p in runs["a"][1]["power"]]
    pb = [p for _, p in runs["b"][1]["power"]]
    pc = [p for _, p in runs["c"][1]["power"]]
    assert pa == pb
    assert pa != pc
    assert max(abs(x - y) for x, y in zip(pa, pc)) > 0.01


def test_nominal_graph_reproduces_the_paper(runs):
    _, seen = runs["nominal"]
    power = np.array([p for _, p in seen["power"]])
    error = 167.5 - np.array(seen["measured"])
    assert error[0] == pytest.approx(2.5, abs=0.2)
    assert abs(error[150]) < 0.1
    assert np.all((power >= 0) & (power <= 2.3))
    assert power[199] == pytest.approx(2.0, abs=0.15)


def test_noisy_graph_spread(runs):
    # one 200-tick run: the error's spread about the nominal path is the measurement noise
    nominal = 167.5 - np.array(runs["nominal"][1]["measured"])
    noisy = 167.5 - np.array(runs["a"][1]["measured"])
    dev = (noisy - nominal)[50:]
    assert dev.std() == pytest.approx(0.5, rel=0.25)  # 150 samples: the std's sampling error is ~6 %
