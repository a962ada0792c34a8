"""Replay: the camera frames of a recorded multi-process run, fed in lockstep to a fresh controller
and a fresh monitor, reproduce the recorded power and monitor outputs exactly (same floats)."""
import subprocess
import sys

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from helpers import REPO, spin_until
from sls_pid_controller.controller_node import PidControllerNode
from sls_thermal_plant.node_common import command_qos, stamp_to_ns
from sls_uq_monitor import bagio, replay
from sls_uq_monitor import monitor_node as mn

TICKS = 120


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    bag = tmp_path_factory.mktemp("replay") / "run"
    proc = subprocess.run([sys.executable, "-m", "sls_uq_monitor", "run", "--config", "paper-uniform",
                           "--iterations", str(TICKS), "--bag", str(bag), "--no-progress"],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return bag


def _recorded(bag, topic):
    out = {}
    for m in bagio.read_messages(bag, [topic]):
        if topic == "/sls/laser/power":
            out[m.msg.header.stamp.sec * 10**9 + m.msg.header.stamp.nanosec] = float(m.msg.effort[0])
        else:
            data = np.asarray(m.msg.data, dtype=float)
            out[int(data[0])] = data
    return out


def test_replay_reproduces_power_and_monitor_outputs(ros_context, recorded_run, tmp_path):
    bag = recorded_run
    params = tmp_path / "scenario.yaml"
    params.write_text(bagio.open_bag(bag).scenario_yaml)
    args = ["--ros-args", "--params-file", str(params)]
    controller = PidControllerNode(cli_args=args)
    monitor = mn.UqMonitorNode(cli_args=args)
    probe = Node("replay_probe")
    live = {"power": {}, "/sls/uq/error": {}, "/sls/uq/power": {}, "/sls/uq/status": {}}
    probe.create_subscription(JointState, "/sls/laser/power",
                              lambda m: live["power"].setdefault(stamp_to_ns(m.header.stamp), m.effort[0]),
                              command_qos())
    for topic in ("/sls/uq/error", "/sls/uq/power", "/sls/uq/status"):
        probe.create_subscription(Float64MultiArray, topic,
                                  lambda m, t=topic: live[t].setdefault(int(m.data[0]), np.asarray(m.data)),
                                  command_qos())
    ex = SingleThreadedExecutor()
    for n in (controller, monitor, probe):
        ex.add_node(n)
    try:
        opts = replay.parse_args([str(bag), "--lockstep", "--topics", "/clock", "/sls/camera/image", "--quiet"])
        replay.play(opts, executor=ex)
        assert spin_until(ex, lambda: len(live["/sls/uq/status"]) >= TICKS, 60)
    finally:
        for n in (controller, monitor, probe):
            ex.remove_node(n)
            n.destroy_node()
    assert live["power"] == _recorded(bag, "/sls/laser/power")  # same stamps, same floats
    latency = mn.STATUS_FIELDS.index("latency_ms")
    for topic in ("/sls/uq/error", "/sls/uq/power", "/sls/uq/status"):
        rec = _recorded(bag, topic)
        assert sorted(rec) == sorted(live[topic]) == list(range(TICKS))
        for k in range(TICKS):
            a, b = rec[k], live[topic][k]
            if topic == "/sls/uq/status":  # the compute latency is the only wall-clock field
                a, b = np.delete(a, latency), np.delete(b, latency)
            assert np.array_equal(a, b), (topic, k)
