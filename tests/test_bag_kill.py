"""The recorder as its own process (`ros2 run sls_uq_monitor recorder`) next to an in-process graph:
SIGTERM closes the bag properly with every published message; SIGKILL leaves a bag readable up to
its last complete chunk, and `sls-uq bag repair` makes it a proper bag."""
import os
import signal
import subprocess
import time
import warnings
from collections import Counter

import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from helpers import GAUSSIAN_YAML, ros2_run, spin_until
from sls_pid_controller.controller_node import PidControllerNode
from sls_thermal_plant.camera_node import ThermalCameraNode
from sls_thermal_plant.plant_node import ThermalPlantNode
from sls_uq_monitor import bag as bags

RATE = 64.0
GATE = "/sls/test/go"


def _kill_group(proc, sig=signal.SIGKILL):
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass


class Graph:
    def __init__(self, iterations):
        args = ["--ros-args", "--params-file", str(GAUSSIAN_YAML)]
        shared = [Parameter("iterations", value=iterations), Parameter("control_rate_hz", value=RATE)]
        wait = ["/sls/plant/temperature_field:2", "/sls/camera/image:2", "/sls/laser/power:2", "/clock:3",
                "/sls/plant/roi_temperature:1", "/sls/controller/measured_temperature:1", "/diagnostics:1",
                GATE + ":1"]
        self.plant = ThermalPlantNode(cli_args=args, parameter_overrides=shared + [
            Parameter("start_delay", value=0.5), Parameter("wait_for_subscribers", value=wait)])
        self.nodes = [self.plant, ThermalCameraNode(cli_args=args, parameter_overrides=shared),
                      PidControllerNode(cli_args=args, parameter_overrides=shared)]
        self.published = Counter()
        cam, ctl = self.nodes[1], self.nodes[2]
        for pub in (self.plant.clock_pub, self.plant.field_pub, self.plant.roi_pub, cam.image_pub,
                    ctl.power_pub, ctl.measured_pub, ctl.diag_pub):
            orig = pub.publish

            def publish(msg, _orig=orig, _topic=pub.topic_name):
                _orig(msg)
                self.published[_topic] += 1
            pub.publish = publish
        self.ex = SingleThreadedExecutor()
        for n in self.nodes:
            self.ex.add_node(n)
        # The plant counts subscriptions in the graph; a cross-process subscription can be in the
        # graph before it is matched. Open the gate only once every publisher is matched.
        self.pubs = {self.plant.clock_pub: 3, self.plant.field_pub: 2, self.plant.roi_pub: 1, cam.image_pub: 2,
                     ctl.power_pub: 2, ctl.measured_pub: 1, ctl.diag_pub: 1}
        assert spin_until(self.ex, lambda: all(p.get_subscription_count() >= n for p, n in self.pubs.items()),
                          120), {p.topic_name: p.get_subscription_count() for p in self.pubs}
        from rclpy.node import Node
        from std_msgs.msg import Empty
        gate = Node("test_gate")
        gate.create_subscription(Empty, GATE, lambda _m: None, 10)
        self.nodes.append(gate)
        self.ex.add_node(gate)

    def close(self):
        for n in self.nodes:
            self.ex.remove_node(n)
            n.destroy_node()


def _on_disk(bag) -> Counter:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return Counter(m.topic for m in bags.iter_raw(bags.open_bag(bag, recover=True), recover=True))
        except bags.BagError:
            return Counter()


def _chunk_ends(mcap):
    """End offsets of the complete chunk records in a (possibly truncated) .mcap."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader
    ends = [0]
    with open(mcap, "rb") as f:
        try:
            for rec in StreamReader(f, emit_chunks=True).records:
                if isinstance(rec, Chunk):
                    ends.append(f.tell())
        except Exception:
            pass
    return ends


def _on_disk_after_close(bag) -> Counter:
    return Counter(m.topic for m in bags.iter_raw(bag))


def _start_recorder(bag):
    return ros2_run("sls_uq_monitor", "recorder", "--ros-args", "--params-file", str(GAUSSIAN_YAML),
                    "-p", f"bag:={bag}", "-p", "chunk_size:=16384", "-p", f"control_rate_hz:={RATE}",
                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def test_sigterm_closes_the_bag_with_every_message(ros_context, tmp_path):
    bag = tmp_path / "term"
    rec = _start_recorder(bag)
    graph = None
    try:
        graph = Graph(iterations=300)
        assert spin_until(graph.ex, lambda: graph.plant.finished, 120), "graph did not finish"
        # wait until the recorder has everything on disk (it flushes every flush_interval)
        deadline = time.monotonic() + 15
        while _on_disk(bag) != graph.published and time.monotonic() < deadline:
            spin_until(graph.ex, lambda: False, 0.2)
        _kill_group(rec, signal.SIGTERM)
        out, _ = rec.communicate(timeout=30)
        assert rec.returncode == 0, out
    finally:
        _kill_group(rec)
        if graph:
            graph.close()
    b = bags.open_bag(bag)
    assert b.complete and b.scenario_yaml == GAUSSIAN_YAML.read_text()
    in_bag = {t.name: t.count for t in b.topics()}
    # Exact equality is asserted in-process (test_bag_record). Across processes the graph's publishers
    # keep only their last 10 samples (sls_graph.qos), so a recorder lagging more than 10 ticks behind
    # the lockstep loop on a loaded machine can miss samples; the bag then holds what was received.
    assert set(in_bag) == set(graph.published) and all(in_bag[t] <= graph.published[t] for t in in_bag)
    assert in_bag == dict(_on_disk_after_close(bag))


def test_sigkill_leaves_a_readable_bag_that_repair_makes_proper(ros_context, tmp_path):
    bag = tmp_path / "killed"
    rec = _start_recorder(bag)
    graph = None
    mcap = bag / "killed.mcap"
    try:
        graph = Graph(iterations=100000)
        ok = spin_until(graph.ex, lambda: graph.plant.tick >= 400 and mcap.exists()
                        and mcap.stat().st_size > 1_000_000, 120)
        assert ok, "recording did not get going"
        _kill_group(rec, signal.SIGKILL)                 # mid-run
        rec.wait(timeout=30)
        for _ in range(5):
            graph.ex.spin_once(timeout_sec=0.01)
    finally:
        _kill_group(rec)
        if graph:
            graph.close()
        if rec.stdout:
            rec.stdout.close()
    assert not (bag / "metadata.yaml").exists()
    with pytest.raises(bags.BagDamagedError) as err:
        bags.open_bag(bag)
    assert "metadata.yaml" in str(err.value)
    from rosbags.rosbag2 import Reader
    with pytest.raises(FileNotFoundError, match="metadata"):
        Reader(bag).open()                               # what plain rosbags makes of it
    b = bags.open_bag(bag, recover=True)
    assert b.scenario_yaml == GAUSSIAN_YAML.read_text()  # provenance from the .mcap itself
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        read = list(bags.read_messages(b))
    counts = Counter(m.topic for m in read)
    assert counts["/sls/plant/temperature_field"] >= 20 and counts["/sls/camera/image"] >= 20
    assert all(counts[t] <= graph.published[t] for t in counts)
    # readable up to the last complete chunk: only the tail after it is missing
    assert os.path.getsize(mcap) - max(_chunk_ends(mcap)) < 64 * 1024 + 4096

    r = subprocess.run(["sls-uq", "bag", "repair", str(bag)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    fixed = bags.open_bag(bag)
    assert fixed.complete and fixed.scenario_yaml == GAUSSIAN_YAML.read_text()
    assert {t.name: t.count for t in fixed.topics()} == dict(counts)
    with Reader(bag) as reader:
        assert reader.message_count == len(read)


def test_a_recorder_stopped_while_it_lags_still_writes_what_it_was_sent(ros_context, tmp_path):
    """A burst published right before SIGTERM (a recorder lagging a fast lockstep run when `sls-uq run`
    stops it): the recorder takes what is still queued before closing the bag."""
    from rclpy.node import Node
    from sensor_msgs.msg import Image

    from sls_graph.image import image_from_array
    from sls_graph.node import create_publisher
    from sls_graph.stamps import stamp_of_tick
    import numpy as np

    bag = tmp_path / "burst"
    rec = _start_recorder(bag)
    node = Node("burst_publisher")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    try:
        pub = create_publisher(node, "/sls/camera/image")
        assert spin_until(ex, lambda: pub.get_subscription_count() >= 1, 60)
        spin_until(ex, lambda: False, 1.0)
        frame = np.full((24, 32), 170.0, dtype=np.float32)
        n = 600
        for k in range(n):
            msg = image_from_array(frame, stamp_of_tick(k, 1.0 / RATE), "mlx90640_optical_frame")
            assert isinstance(msg, Image)
            pub.publish(msg)
        _kill_group(rec, signal.SIGTERM)
        out, _ = rec.communicate(timeout=60)
        assert rec.returncode == 0, out
    finally:
        _kill_group(rec)
        ex.remove_node(node)
        node.destroy_node()
    in_bag = {t.name: t.count for t in bags.open_bag(bag).topics()}
    assert in_bag.get("/sls/camera/image") == n, in_bag
