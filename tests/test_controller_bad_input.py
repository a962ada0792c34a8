"""Bad frames and bad parameters: nothing bad reaches the integrator, the laser stays in its limits,
the message names the problem."""
import subprocess

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, JointState

from helpers import GAUSSIAN_YAML, ros2_run, spin_until
from sls_graph.image import FrameError, decode_frame, image_from_array
from sls_graph.params import StartupError
from sls_graph.qos import command_qos, sensor_qos
from sls_graph.stamps import ns_to_stamp, stamp_to_ns
from sls_pid_controller.controller_node import PidControllerNode
from sls_pid_controller.measurement import default_roi, frame_temperature


def frame(tick, value=165.0, shape=(24, 32), encoding=None, nan_roi=False, inf=False):
    img = np.full(shape, value, dtype=np.float32)
    if nan_roi:
        img[default_roi()] = np.nan
    if inf:
        img[default_roi().nonzero()[0][0], default_roi().nonzero()[1][0]] = np.inf
    msg = image_from_array(img, int(tick * 0.25e9), "mlx90640_optical_frame")
    if encoding:
        msg.encoding = encoding
    return msg


@pytest.mark.parametrize("kwargs, match", [
    ({"encoding": "mono8"}, "encoding 'mono8'"), ({"shape": (32, 24)}, "expected 24x32"),
    ({"nan_roi": True}, "NaN or infinite"), ({"inf": True}, "1 of"),
])
def test_frame_checks_name_the_problem(kwargs, match):
    m = frame(0, **kwargs)
    with pytest.raises(FrameError, match=match):
        frame_temperature(decode_frame(m.encoding, m.height, m.width, m.step, m.is_bigendian, m.data), default_roi())


def test_truncated_frame_is_rejected():
    m = frame(0)
    with pytest.raises(FrameError, match="bytes"):
        decode_frame(m.encoding, m.height, m.width, m.step, m.is_bigendian, bytes(m.data)[:-4])


class Harness:
    def __init__(self, **overrides):
        params = [Parameter(k, value=v) for k, v in overrides.items()]
        self.ctl = PidControllerNode(cli_args=["--ros-args", "--params-file", str(GAUSSIAN_YAML)],
                                     parameter_overrides=params)
        self.io = Node("bad_input_probe")
        self.pub = self.io.create_publisher(Image, "/sls/camera/image", sensor_qos(True))
        self.clock = self.io.create_publisher(Clock, "/clock", command_qos())
        self.power = []
        self.io.create_subscription(JointState, "/sls/laser/power",
                                    lambda m: self.power.append((stamp_to_ns(m.header.stamp), m.effort[0])),
                                    command_qos())
        self.ex = SingleThreadedExecutor()
        self.ex.add_node(self.ctl)
        self.ex.add_node(self.io)
        assert spin_until(self.ex, lambda: self.pub.get_subscription_count() > 0
                          and self.io.count_publishers("/sls/laser/power") > 0, 20)

    def send(self, msg):
        n = len(self.power)
        self.pub.publish(msg)
        assert spin_until(self.ex, lambda: len(self.power) > n, 10)
        return self.power[-1][1]

    def close(self):
        for n in (self.ctl, self.io):
            self.ex.remove_node(n)
            n.destroy_node()


def test_bad_frames_command_safe_power_and_never_reach_the_integrator(ros_context):
    h = Harness(safe_power=0.5)
    try:
        p0 = h.send(frame(0))
        integral = h.ctl.state.integral
        for k, bad in enumerate([dict(nan_roi=True), dict(shape=(12, 16)), dict(encoding="16UC1"),
                                 dict(inf=True)], start=1):
            assert h.send(frame(k, **bad)) == 0.5
            assert h.ctl.state.integral == integral  # untouched
        assert h.ctl.bad_frames == 4
        p5 = h.send(frame(5))  # the loop resumes
        assert p5 != 0.5 and 0 <= p5 <= 2.3
        assert h.ctl.state.integral == pytest.approx(integral + 2.5 * 0.25)
        assert p0 == pytest.approx(0.1 * 2.5 + 0.05 * 2.5 * 0.25, abs=1e-6)
        # a re-sent frame gets the same answer; an older one is ignored
        assert h.send(frame(5)) == p5
        n = len(h.power)
        h.pub.publish(frame(3))
        spin_until(h.ex, lambda: False, 0.3)
        assert len(h.power) == n
        # temperatures outside the MLX90640's range [-40, 300] degC are no measurement: safe power, integrator
        # untouched (finite but absurd values used to reach the PID and could overflow its integral to NaN)
        integral = h.ctl.state.integral
        assert h.send(frame(6, value=-1e30)) == 0.5
        assert h.send(frame(7, value=1e30)) == 0.5
        assert h.send(frame(8, value=301.0)) == 0.5
        assert h.ctl.state.integral == integral and "outside the MLX90640's range" in h.ctl.last_problem
    finally:
        h.close()


def test_missing_frames_time_out_to_safe_power(ros_context):
    h = Harness(safe_power=0.0, frame_timeout=0.3)
    try:
        h.send(frame(0, value=160.0))
        clock = Clock()
        ns_to_stamp(int(0.25e9), clock.clock)
        h.clock.publish(clock)
        assert spin_until(h.ex, lambda: len(h.power) >= 2, 10)  # no frame: the watchdog answers
        assert h.power[1] == (int(0.25e9), 0.0)
        assert h.send(frame(2, value=160.0)) > 0.5  # and frames bring the loop back
    finally:
        h.close()


@pytest.mark.parametrize("node, args, names", [
    (("sls_pid_controller", "pid_controller"), ["-p", "kp:=-1.0"], ["kp"]),
    (("sls_pid_controller", "pid_controller"), ["-p", "p_max:=0.0"], ["p_max"]),
    (("sls_pid_controller", "pid_controller"), ["-p", "safe_power:=5.0"], ["safe_power"]),
    (("sls_thermal_plant", "thermal_camera"), ["-p", "noise:=banana"], ["banana", "gaussian"]),
    (("sls_thermal_plant", "thermal_camera"), ["-p", "control_rate_hz:=3.0"], ["control_rate_hz", "64"]),
    (("sls_thermal_plant", "thermal_plant"), ["-p", "density:=-5.0"], ["density"]),
    (("sls_thermal_plant", "thermal_plant"), ["-p", "substeps:=0"], ["substeps", "[1, 10000]"]),
])
def test_bad_parameters_stop_the_node_with_a_clear_message(node, args, names):
    # node-qualified (-p node:name:=value): a plain -p is a wildcard, which the file's node section overrides
    args = [a if a == "-p" else f"{node[1]}:{a}" for a in args]
    proc = ros2_run(*node, "--ros-args", "--params-file", str(GAUSSIAN_YAML), *args,
                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode not in (0, None), out
    for name in names:
        assert name in out, out


def test_startup_error_names_the_parameter_in_process(ros_context):
    with pytest.raises(StartupError, match="'kd'"):
        PidControllerNode(parameter_overrides=[Parameter("kd", value=-1.0)])
