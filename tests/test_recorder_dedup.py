"""Issue #14 item 5: a re-created recorder subscription re-receives the transient-local history;
those copies are not written twice (counted in custom_data dedup.<topic>), while a publisher's own
re-send of a tick (same stamp, same bytes, a new sample) is kept and counted by the tick view."""
import time

import yaml
from helpers import GAUSSIAN_YAML, spin_until
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy
from sensor_msgs.msg import JointState
from sls_graph.qos import command_qos
from sls_graph.stamps import ns_to_stamp, stamp_of_tick, stamp_to_ns
from sls_uq_monitor.recorder import make_recorder_node

from sls_uq_monitor import bag as bags

TOPIC = "/sls/laser/power"
DT = 0.25


def power(tick):
    msg = JointState()
    ns_to_stamp(stamp_of_tick(tick, DT), msg.header.stamp)
    msg.name = ["laser"]
    msg.effort = [0.1 * tick]
    return msg


def test_redelivered_history_is_dropped_and_a_genuine_resend_kept(ros_context, tmp_path):
    bag = tmp_path / "run"
    args = ["--ros-args", "--params-file", str(GAUSSIAN_YAML)]
    recorder = make_recorder_node(cli_args=args, parameter_overrides=[
        Parameter("bag", value=str(bag)), Parameter("scenario_file", value=str(GAUSSIAN_YAML)),
        Parameter("topics", value=[TOPIC]), Parameter("discovery_period", value=60.0)])
    assert recorder._subs[TOPIC][3] == DurabilityPolicy.VOLATILE   # the table's start-up subscription
    ex = SingleThreadedExecutor()
    talker = Node("dedup_talker")
    pub = talker.create_publisher(JointState, TOPIC, command_qos())   # transient local, keep last 1000
    for n in (recorder, talker):
        ex.add_node(n)
    try:
        assert spin_until(ex, lambda: pub.get_subscription_count() >= 1, 10)
        for k in range(5):
            pub.publish(power(k))
        assert spin_until(ex, lambda: recorder.counts().get(TOPIC, 0) >= 5, 10)
        recorder._on_discovery()      # the graph shows a transient-local publisher: re-subscribe
        assert recorder._subs[TOPIC][3] == DurabilityPolicy.TRANSIENT_LOCAL
        assert spin_until(ex, lambda: recorder.dropped().get(TOPIC, 0) >= 5, 10)   # history re-delivered
        for k in range(5, 10):
            pub.publish(power(k))
        assert spin_until(ex, lambda: recorder.counts().get(TOPIC, 0) >= 10, 10)
        time.sleep(0.3)
        pub.publish(power(9))         # the publisher re-sends tick 9: same stamp, same bytes
        assert spin_until(ex, lambda: recorder.counts().get(TOPIC, 0) >= 11, 10)
        spin_until(ex, lambda: False, 0.5)   # nothing else arrives
        recorder.close()
    finally:
        for n in (recorder, talker):
            ex.remove_node(n)
            n.destroy_node()

    assert recorder.counts() == {TOPIC: 11} and recorder.dropped() == {TOPIC: 5}
    b = bags.open_bag(bag)
    stamps = [stamp_to_ns(m.header.stamp) for *_, m in bags.read_messages(b, [TOPIC])]
    assert stamps == [stamp_of_tick(k, DT) for k in [*range(10), 9]]   # no copy, the re-send kept
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["custom_data"][f"dedup.{TOPIC}"] == "5"
    assert meta["topics_with_message_count"][0]["message_count"] == 11
    run = bags.open_run(bag, require=())
    c = run.counts[TOPIC]
    assert (c.messages, c.ticks, c.duplicates, c.conflicting) == (11, 10, 1, 0)   # the re-send, reported
