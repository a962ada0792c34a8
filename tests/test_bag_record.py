"""Recorder in the same process as the graph: nothing lost, the bag readable by every reader,
metadata.yaml as Jazzy's `ros2 bag info` expects, ENOSPC handled, replay reproduces the power."""
import errno
from collections import Counter

import pytest
import yaml
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from helpers import GAUSSIAN_YAML, spin_until
from sls_pid_controller.controller_node import PidControllerNode
from sls_thermal_plant.camera_node import ThermalCameraNode
from sls_thermal_plant.plant_node import ThermalPlantNode
from sls_uq_monitor import bag as bags
from sls_uq_monitor.recorder import make_recorder_node

TICKS = 2000
RATE = 64.0
GRAPH_TOPICS = ["/clock", "/sls/plant/temperature_field", "/sls/plant/roi_temperature", "/sls/camera/image",
                "/sls/controller/measured_temperature", "/sls/laser/power", "/diagnostics"]


def _count_publishes(pub, counter):
    original = pub.publish

    def publish(msg):
        original(msg)
        counter[pub.topic_name] += 1
    pub.publish = publish


def record_run(bag, ticks=TICKS, rate=RATE, recorder_overrides=(), before_spin=None):
    """Run plant + camera + controller + recorder in one executor; return (published, recorder, plant)."""
    args = ["--ros-args", "--params-file", str(GAUSSIAN_YAML)]
    shared = [Parameter("iterations", value=ticks), Parameter("control_rate_hz", value=rate)]
    wait = ["/sls/plant/temperature_field:2", "/sls/camera/image:2", "/sls/laser/power:2", "/clock:3",
            "/sls/plant/roi_temperature:1", "/sls/controller/measured_temperature:1", "/diagnostics:1"]
    recorder = make_recorder_node(cli_args=args, parameter_overrides=shared + [
        Parameter("bag", value=str(bag)), Parameter("scenario_file", value=str(GAUSSIAN_YAML)),
        *recorder_overrides])
    plant = ThermalPlantNode(cli_args=args, parameter_overrides=shared + [
        Parameter("start_delay", value=0.3), Parameter("wait_for_subscribers", value=wait)])
    camera = ThermalCameraNode(cli_args=args, parameter_overrides=shared)
    controller = PidControllerNode(cli_args=args, parameter_overrides=shared)
    published = Counter()
    for pub in (plant.clock_pub, plant.field_pub, plant.roi_pub, camera.image_pub, controller.power_pub,
                controller.measured_pub, controller.diag_pub):
        _count_publishes(pub, published)
    nodes = [recorder, plant, camera, controller]
    ex = SingleThreadedExecutor()
    for n in nodes:
        ex.add_node(n)
    if before_spin:
        before_spin(recorder)
    try:
        spin_until(ex, lambda: plant.finished or recorder.failed is not None, 300)
        # let the recorder drain its queues (bounded wait; no assertion on speed)
        spin_until(ex, lambda: recorder.failed is not None or
                   all(recorder.counts().get(t, 0) >= published[t] for t in published), 60)
        recorder.close()
    finally:
        for n in nodes:
            ex.remove_node(n)
            n.destroy_node()
    return published, recorder, plant


@pytest.fixture(scope="module")
def recorded(ros_context, tmp_path_factory):
    bag = tmp_path_factory.mktemp("rec") / "run"
    published, recorder, plant = record_run(bag)
    return bag, published, recorder, plant


def test_no_message_lost(recorded):
    bag, published, recorder, plant = recorded
    assert plant.finished and plant.tick == TICKS
    assert set(published) == set(GRAPH_TOPICS)
    assert published["/sls/laser/power"] >= TICKS and published["/clock"] >= TICKS
    in_bag = {t["name"]: t["count"] for t in bags.info(bag)["topics"]}
    assert in_bag == dict(published)                       # recorded count == published count
    read = Counter(m.topic for m in bags.iter_raw(bag))
    assert read == published
    # stamps kept in the messages; one power answer per tick (re-sent ticks repeat a stamp)
    stamps = sorted({bags.deserialize(m.data, m.msgtype).header.stamp.sec * 10**9 +
                     bags.deserialize(m.data, m.msgtype).header.stamp.nanosec
                     for m in bags.iter_raw(bag, ["/sls/laser/power"])})
    assert stamps == [round(k * 1e9 / RATE) for k in range(TICKS)]


def test_metadata_is_what_jazzy_ros2_bag_info_reads(recorded):
    bag, published, _, _ = recorded
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["relative_file_paths"] == ["run.mcap"] and (bag / "run.mcap").is_file()
    assert meta["compression_mode"] == "" and meta["compression_format"] == ""
    assert meta["message_count"] == sum(published.values())
    assert meta["files"][0]["path"] == "run.mcap" and meta["files"][0]["message_count"] == meta["message_count"]
    assert meta["duration"]["nanoseconds"] > 0 and meta["starting_time"]["nanoseconds_since_epoch"] > 1.6e18
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert set(topics) == set(GRAPH_TOPICS)
    for name, t in topics.items():
        tm = t["topic_metadata"]
        assert t["message_count"] == published[name]
        assert tm["serialization_format"] == "cdr" and tm["type_description_hash"].startswith("RIHS01_")
        qos = tm["offered_qos_profiles"]
        assert isinstance(qos, list) and len(qos) == 1           # v9: a list of mappings, one per publisher
        # as rosbag2 records them: discovered publisher QoS (DDS does not announce history: "unknown")
        assert qos[0]["reliability"] == "reliable" and qos[0]["history"] in ("keep_last", "unknown")
        assert set(qos[0]) >= {"depth", "durability", "deadline", "lifespan", "liveliness",
                               "liveliness_lease_duration", "avoid_ros_namespace_conventions"}
    assert topics["/sls/camera/image"]["topic_metadata"]["type"] == "sensor_msgs/msg/Image"
    custom = meta["custom_data"]
    assert custom["scenario_yaml"] == GAUSSIAN_YAML.read_text()
    assert custom["scenario"] == "paper-gaussian" and custom["software_version"]
    assert len(custom["git_commit"]) == 40 or custom["git_commit"] == "unknown"


def test_readable_by_rosbags_mcap_and_rclpy(recorded):
    bag, published, _, _ = recorded
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bag) as reader:
        counts = Counter()
        for conn, _ts, raw in reader.messages():
            counts[conn.topic] += 1
            if conn.topic == "/sls/camera/image" and counts[conn.topic] == 5:
                img = store.deserialize_cdr(raw, conn.msgtype)
                assert (img.height, img.width, img.encoding) == (24, 32, "32FC1")
        assert counts == published
        assert {c.topic: c.digest for c in reader.connections}["/sls/laser/power"] == \
            store.hash_rihs01("sensor_msgs/msg/JointState")

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    with open(bag / "run.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        counts = Counter()
        for _schema, channel, _m, decoded in reader.iter_decoded_messages(topics=["/sls/laser/power", "/clock"]):
            counts[channel.topic] += 1
            if channel.topic == "/sls/laser/power":
                assert list(decoded.name) == ["laser"] and 0.0 <= decoded.effort[0] <= 2.3
        assert counts["/sls/laser/power"] == published["/sls/laser/power"]
        assert counts["/clock"] == published["/clock"]

    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    powers = [deserialize_message(m.data, JointState).effort[0]
              for m in bags.iter_raw(bag, ["/sls/laser/power"])]
    ours = [m.msg.effort[0] for m in bags.read_messages(bag, ["/sls/laser/power"])]
    assert powers == ours and len(powers) == published["/sls/laser/power"]


def test_info_reports_topics_and_scenario(recorded):
    bag, published, _, _ = recorded
    info = bags.info(bag)
    assert info["complete"] and info["problems"] == []
    assert info["message_count"] == sum(published.values())
    assert info["scenario"] == "paper-gaussian" and "thermal_plant" in info["scenario_yaml"]
    assert info["duration_s"] > 0


def test_no_space_left_keeps_the_bag_and_reports(ros_context, tmp_path):
    """The .mcap's file object starts failing with ENOSPC (as a full disk does): the recorder stops
    with a clear error and the bag is closed with everything up to the last complete chunk."""
    bag = tmp_path / "full"

    class FullDisk:
        def __init__(self, real, allow):
            self.real, self.allow = real, allow

        def write(self, b):
            if self.real.tell() + len(b) > self.allow:
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.real.write(b)

        def __getattr__(self, name):
            return getattr(self.real, name)

        def flush(self):
            return self.real.flush()

        def tell(self):
            return self.real.tell()

        def close(self):
            self.real.close()

    def fill_disk(recorder):
        storage = recorder.writer._storage
        storage.bio = FullDisk(storage.bio, allow=400_000)

    published, recorder, plant = record_run(bag, ticks=400, recorder_overrides=[
        Parameter("chunk_size", value=16384)], before_spin=fill_disk)
    assert isinstance(recorder.failed, bags.BagSpaceError)
    assert "no space left on device" in str(recorder.failed) and "full.mcap" in str(recorder.failed)
    b = bags.open_bag(bag)                       # closed properly: metadata.yaml, footer
    assert b.complete
    info = bags.info(bag)
    written = sum(recorder.counts().values())
    assert 0 < info["message_count"] <= written
    assert sum(1 for _ in bags.iter_raw(bag)) == info["message_count"]
    assert not (bag / bags.RESERVE_NAME).exists()


def test_replayed_frames_reproduce_the_recorded_power_exactly(recorded):
    """Recorded camera frames fed (lockstep) into a fresh pid_controller give the same floats."""
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from sls_graph.qos import command_qos
    from sls_graph.stamps import stamp_to_ns
    from sls_uq_monitor import replay

    bag, _, _, _ = recorded
    run = bags.open_run(bag)
    assert run.counts["/sls/laser/power"].conflicting == 0        # a re-sent tick got the same answer
    recorded_power = {k: float(run.power[k]) for k in range(run.n_ticks)}
    args = ["--ros-args", "--params-file", str(GAUSSIAN_YAML)]
    controller = PidControllerNode(cli_args=args, parameter_overrides=[
        Parameter("iterations", value=TICKS), Parameter("control_rate_hz", value=RATE)])
    probe = Node("power_probe")
    live = {}
    probe.create_subscription(JointState, "/sls/laser/power",
                              lambda m: live.setdefault(stamp_to_ns(m.header.stamp), m.effort[0]), command_qos())
    ex = SingleThreadedExecutor()
    ex.add_node(controller)
    ex.add_node(probe)
    try:
        opts = replay.parse_args([str(bag), "--lockstep", "--topics", "/clock", "/sls/camera/image", "--quiet"])
        stats = replay.play(opts, executor=ex)
        spin_until(ex, lambda: len(live) >= len(recorded_power), 30)
    finally:
        for n in (controller, probe):
            ex.remove_node(n)
            n.destroy_node()
    assert stats["published"]["/sls/camera/image"] >= TICKS and "/sls/laser/power" not in stats["published"]
    assert len(live) == len(recorded_power) == TICKS
    assert {run.tick_of(s): p for s, p in live.items()} == recorded_power   # same ticks, same floats, exactly
