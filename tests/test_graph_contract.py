"""The graph contract (sls_graph): what the nodes publish is what the table says and what the
recorder records; stamps, ticks, topic:count entries; the pure modules import without rclpy."""
import subprocess
import sys

import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

from helpers import GAUSSIAN_YAML, spin_until
from sls_graph.geometry import MLX90640_RATES_HZ, control_period
from sls_graph.stamps import ns_to_stamp, stamp_of_tick, stamp_to_ns, tick_of_stamp
from sls_graph.topics import QOS_KINDS, TOPICS, Topic, format_topic_counts, parse_topic_counts

IGNORED = {"/rosout", "/parameter_events"}


def _graph_nodes(tmp_path):
    from monitor_helpers import make_monitor
    from sls_pid_controller.controller_node import PidControllerNode
    from sls_thermal_plant.camera_node import ThermalCameraNode
    from sls_thermal_plant.plant_node import ThermalPlantNode
    from sls_uq_monitor.recorder import make_recorder_node

    args = ["--ros-args", "--params-file", str(GAUSSIAN_YAML)]
    publishers = [ThermalPlantNode(cli_args=args), ThermalCameraNode(cli_args=args),
                  PidControllerNode(cli_args=args), make_monitor()]
    recorder = make_recorder_node(cli_args=args + ["-p", f"bag:={tmp_path / 'bag'}"])
    return publishers, recorder


@pytest.fixture(scope="module")
def graph(ros_context, tmp_path_factory):
    publishers, recorder = _graph_nodes(tmp_path_factory.mktemp("contract"))
    ex = SingleThreadedExecutor()
    nodes = publishers + [recorder]
    for n in nodes:
        ex.add_node(n)

    def published():
        out = {}
        for n in publishers:
            for topic, types in n.get_publisher_names_and_types_by_node(n.get_name(), n.get_namespace()):
                if topic not in IGNORED:
                    out.setdefault(topic, set()).update(types)
        return out

    def recorded():
        return {topic: set(types) for topic, types in
                recorder.get_subscriber_names_and_types_by_node(recorder.get_name(), recorder.get_namespace())}

    # graph introspection goes through DDS discovery, even inside one process
    spin_until(ex, lambda: set(published()) >= set(TOPICS) and set(recorded()) >= set(TOPICS), 10)
    try:
        yield publishers, published(), recorded()
    finally:
        for n in nodes:
            ex.remove_node(n)
            n.destroy_node()


def test_the_recorder_records_every_topic_with_the_type_the_nodes_publish(graph):
    _, published, recorded = graph
    assert set(published) == set(TOPICS)
    for topic, types in published.items():
        assert recorded.get(topic) == types, f"{topic}: published as {types}, recorded as {recorded.get(topic)}"


def test_the_nodes_publish_the_table_s_types_and_qos(graph):
    publishers, published, _ = graph
    for topic, types in published.items():
        assert types == {TOPICS[topic].msgtype}, topic
    node = publishers[0]
    for name in TOPICS:
        for info in node.get_publishers_info_by_topic(name):
            # lockstep: every kind is reliable and transient local (``sls_graph.qos``)
            assert info.qos_profile.reliability == ReliabilityPolicy.RELIABLE, name
            assert info.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL, name


def test_the_real_time_sensor_qos_is_best_effort_and_the_rest_stays_reliable():
    from sls_graph.qos import topic_qos
    for name, topic in TOPICS.items():
        rel = topic_qos(name, lockstep=False).reliability
        expected = ReliabilityPolicy.BEST_EFFORT if topic.qos == "sensor" else ReliabilityPolicy.RELIABLE
        assert rel == expected, name
    assert {t.qos for t in TOPICS.values()} == set(QOS_KINDS)
    with pytest.raises(ValueError, match="QoS kind"):
        Topic("/x", "std_msgs/msg/Empty", "fast")


def test_every_table_type_is_importable():
    for topic in TOPICS.values():
        cls = topic.msg_class
        assert f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}" == topic.msgtype


@pytest.mark.parametrize("rate", MLX90640_RATES_HZ)
def test_stamp_and_tick_round_trip_at_every_camera_rate(rate):
    dt = control_period(rate)
    for k in (0, 1, 2, 7, 199, 12345, 10**7):
        ns = stamp_of_tick(k, dt)
        assert ns == round(k * 1e9 / rate)
        assert tick_of_stamp(ns, dt) == k
        assert tick_of_stamp(ns + stamp_of_tick(1, dt) // 3, dt) == k   # a late stamp rounds back

        class Stamp:
            sec = nanosec = None
        assert stamp_to_ns(ns_to_stamp(ns, Stamp())) == ns


def test_topic_count_entries_parse_and_format_round_trip():
    entries = format_topic_counts({"/sls/camera/image": 2, "/clock": 0})
    assert entries == ["/sls/camera/image:2", "/clock:0"]
    assert parse_topic_counts(entries, "x") == [("/sls/camera/image", 2), ("/clock", 0)]
    assert parse_topic_counts(["/a:b:3"], "x") == [("/a:b", 3)]
    for bad in ("/sls/camera/image", "sls:1", "/a:-1", "/a:"):
        with pytest.raises(ValueError, match=r"parameter 'w' entry .* must look like '/topic:count'"):
            parse_topic_counts([bad], "parameter 'w' entry")
    with pytest.raises(ValueError, match=r"--wait-for 'x' must look like /topic:count"):
        parse_topic_counts(["x"], "--wait-for", "/topic:count")


def test_the_pure_contract_modules_import_without_rclpy():
    code = ("import sys; import sls_graph, sls_graph.topics, sls_graph.stamps, sls_graph.geometry, "
            "sls_graph.image, sls_graph.uq_wire; print(sorted(m for m in ('rclpy', 'sensor_msgs') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
