"""Replay: the camera frames of a recorded multi-process run, fed in lockstep to a fresh controller
and a fresh monitor (each its own process, as `ros2 run` starts them), reproduce the recorded power
and monitor outputs exactly (same floats).

A fresh process matters for the monitor: the core numbers its sources globally, and the layout of
coefficient vectors (hence the last bits of a sum) follows those numbers."""
import contextlib
import os
import signal
import subprocess
import sys
import warnings

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from helpers import REPO, ros2_run, spin_until
from sls_graph import uq_wire
from sls_graph.qos import command_qos
from sls_graph.stamps import stamp_to_ns
from sls_graph.topics import UQ_STATUS_TOPIC, UQ_TOPICS
from sls_uq_monitor import bag as bags
from sls_uq_monitor import replay

TICKS = 120


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    """A recorded run whose monitor had every controller message. Under load the recording monitor
    published tick 0's status without them (seen twice in CI: the book filled between the DDS match
    and the controller's history, fixed and tested in test_monitor_discovery.py); should a recording
    still miss them, it is made again (at most 3 tries) with a warning: not what this module tests."""
    missing = uq_wire.NO_MEASUREMENT | uq_wire.NO_POWER
    for _ in range(3):
        bag = tmp_path_factory.mktemp("replay") / "run"
        proc = subprocess.run([sys.executable, "-m", "sls_uq_monitor", "run", "--config", "paper-uniform",
                               "--iterations", str(TICKS), "--bag", str(bag), "--no-progress"],
                              cwd=REPO, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr
        flags = bags.open_run(bag).uq_field(UQ_STATUS_TOPIC, "flags").astype(int)
        if not np.any(flags & missing):
            return bag
        warnings.warn(f"recorded monitor ticks without the controller's messages: "
                      f"{np.nonzero(flags & missing)[0].tolist()[:10]}; recording again", stacklevel=2)
    pytest.fail(f"3 recordings in a row had monitor ticks without the controller's messages (ticks "
                f"{np.nonzero(flags & missing)[0].tolist()[:10]})")


def test_replay_reproduces_power_and_monitor_outputs(ros_context, recorded_run, tmp_path):
    bag = recorded_run
    params = tmp_path / "scenario.yaml"
    run = bags.open_run(bag)
    params.write_text(run.bag.scenario_yaml)
    args = ["--ros-args", "--params-file", str(params)]
    # The probe sees the monitor's subscriptions, not whether the controller (another process) has
    # matched them: under load that took longer than the monitor's 2 s status_timeout once in CI, and
    # tick 0's status went out without the controller's messages. The controller's topics are transient
    # local, so a monitor that waits longer gets them: it waits up to 60 s here.
    nodes = [ros2_run("sls_pid_controller", "pid_controller", *args, stdout=subprocess.DEVNULL,
                      stderr=subprocess.DEVNULL),
             ros2_run("sls_uq_monitor", "uq_monitor", *args, "-p", "status_timeout:=60.0",
                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    probe = Node("replay_probe")
    live = {"power": {}, "/sls/uq/error": {}, "/sls/uq/power": {}, "/sls/uq/status": {}}
    probe.create_subscription(JointState, "/sls/laser/power",
                              lambda m: live["power"].setdefault(stamp_to_ns(m.header.stamp), m.effort[0]),
                              command_qos())

    def on_uq(msg, topic):
        rec = uq_wire.decode(msg)
        live[topic].setdefault(int(rec["tick"]), rec)
    for topic in UQ_TOPICS:
        probe.create_subscription(Float64MultiArray, topic, lambda m, t=topic: on_uq(m, t), command_qos())
    ex = SingleThreadedExecutor()
    ex.add_node(probe)
    try:
        # both fresh nodes subscribe to the frames, and the monitor to the controller's power (with this
        # probe: 2) and measured temperature, before replay: a monitor whose controller subscriptions
        # are not matched yet publishes tick 0's status without them (NO_MEASUREMENT | NO_POWER)
        assert spin_until(ex, lambda: probe.count_subscribers("/sls/camera/image") >= 2
                          and probe.count_subscribers("/sls/laser/power") >= 2
                          and probe.count_subscribers("/sls/controller/measured_temperature") >= 1
                          and probe.count_publishers("/sls/uq/status") >= 1, 60)
        opts = replay.parse_args([str(bag), "--lockstep", "--topics", "/clock", "/sls/camera/image", "--quiet",
                                  "--wait-for", "/sls/camera/image:2", "--delay", "0.5"])
        replay.play(opts, executor=ex)
        assert spin_until(ex, lambda: len(live["/sls/uq/status"]) >= TICKS, 120)
    finally:
        for proc in nodes:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGINT)
        for proc in nodes:
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        ex.remove_node(probe)
        probe.destroy_node()
    power = {run.tick_of(s): p for s, p in live["power"].items()}
    assert run.n_ticks == TICKS and sorted(power) == list(range(TICKS))
    assert np.array_equal([power[k] for k in range(TICKS)], run.power)   # same ticks, same floats
    for topic in UQ_TOPICS:
        rec = run.uq[topic]
        assert sorted(rec) == sorted(live[topic]) == list(range(TICKS))
        for k in range(TICKS):
            a, b = dict(rec[k]), dict(live[topic][k])
            if topic == "/sls/uq/status":  # the compute latency is the only wall-clock field
                del a["latency_ms"], b["latency_ms"]
            assert a == b, (topic, k)


def test_lockstep_plays_in_sim_time_order():
    """A recorder that matched the camera late logs its frame history after newer clocks and
    frames: lockstep replay sends the frames by sim time (tick k after tick k-1), /clock with them."""
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image

    from sls_uq_monitor.bag import RawMessage, typestore
    from sls_uq_monitor.replay import _in_sim_time_order, _sim_time_ns

    def clock(k):
        m = Clock()
        m.clock.sec, m.clock.nanosec = divmod(k * 250_000_000, 10**9)
        return RawMessage("/clock", "rosgraph_msgs/msg/Clock", 0, serialize_message(m))

    def frame(k):
        m = Image()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(k * 250_000_000, 10**9)
        return RawMessage("/sls/camera/image", "sensor_msgs/msg/Image", 0, serialize_message(m))

    logged = [clock(0), clock(1), frame(1), clock(2), frame(0), frame(2), frame(2)]   # frame 0 late, 2 re-sent
    store = typestore()
    played = [(m.topic, _sim_time_ns(m.data, m.msgtype, store) // 250_000_000)
              for m in _in_sim_time_order(logged, store)]
    c, f = "/clock", "/sls/camera/image"
    assert played == [(c, 0), (f, 0), (c, 1), (f, 1), (c, 2), (f, 2), (f, 2)]
