"""Damaged bags: truncated or corrupt .mcap, missing metadata.yaml, another scenario_version ->
clear errors naming the file; every message before the damage stays readable; repair; CLI."""
import json
import os
import shutil
import subprocess
import warnings

import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Image, JointState

from helpers import GAUSSIAN_YAML
from sls_uq_monitor import bag as bags

N = 300


def _power(k):
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(k * 250_000_000, 10**9)
    m.name = ["laser"]
    m.effort = [0.001 * k]
    return serialize_message(m)


def _frame(k):
    m = Image()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(k * 250_000_000, 10**9)
    m.height, m.width, m.encoding, m.step = 24, 32, "32FC1", 128
    m.data = bytes([k % 256]) * (24 * 128)
    return serialize_message(m)


def _make_bag(path, scenario_text=None):
    msgs = []
    for k in range(N):
        msgs.append(("/sls/camera/image", 10**18 + k * 1000, _frame(k)))
        msgs.append(("/sls/laser/power", 10**18 + k * 1000 + 1, _power(k)))
    topics = {"/sls/camera/image": "sensor_msgs/msg/Image", "/sls/laser/power": "sensor_msgs/msg/JointState"}
    bags.write_bag(path, msgs, topics, bags.provenance(scenario_text or GAUSSIAN_YAML.read_text()),
                   chunk_size=8192)
    return msgs


def _sls_uq(*args):
    return subprocess.run(["sls-uq", *args], capture_output=True, text=True, timeout=60)


@pytest.fixture
def bag(tmp_path):
    path = tmp_path / "good"
    msgs = _make_bag(path)
    return path, msgs


def _chunk_offsets(mcap):
    from mcap.reader import make_reader
    with open(mcap, "rb") as f:
        return [c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes]


def _is_prefix(read, msgs):
    return 0 < len(read) < len(msgs) and [(m.topic, m.log_time_ns, m.data) for m in read] == \
        [(t, ts, d) for t, ts, d in msgs[:len(read)]]


def test_good_bag_round_trip(bag):
    path, msgs = bag
    b = bags.open_bag(path)
    assert b.complete and b.scenario_yaml == GAUSSIAN_YAML.read_text()
    read = list(bags.iter_raw(b))
    assert [(m.topic, m.log_time_ns, m.data) for m in read] == msgs
    assert [m.msg.effort[0] for m in bags.read_messages(path, ["/sls/laser/power"])] == \
        [0.001 * k for k in range(N)]
    assert len(_chunk_offsets(b.mcap_path)) > 20          # small chunks


def test_missing_metadata_yaml(bag):
    path, msgs = bag
    (path / "metadata.yaml").unlink()
    with pytest.raises(bags.BagDamagedError) as err:
        bags.open_bag(path)
    assert str(path / "metadata.yaml") in str(err.value) and "missing" in str(err.value)
    b = bags.open_bag(path, recover=True)
    assert b.scenario_yaml == GAUSSIAN_YAML.read_text()     # provenance survives in the .mcap
    assert [(m.topic, m.log_time_ns, m.data) for m in bags.iter_raw(b)] == msgs
    info = bags.info(path)
    assert not info["complete"] and info["message_count"] == len(msgs)


def test_truncated_mcap_reads_up_to_the_damage_and_repairs(bag):
    path, msgs = bag
    mcap = path / "good.mcap"
    cut = _chunk_offsets(mcap)[10] + 100                     # in the middle of chunk 10
    with open(mcap, "r+b") as f:
        f.truncate(cut)
    with pytest.raises(bags.BagDamagedError) as err:
        bags.open_bag(path)
    assert str(mcap) in str(err.value) and "truncated" in str(err.value)
    b = bags.open_bag(path, recover=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        read = list(bags.iter_raw(b))
    assert _is_prefix(read, msgs)
    r = _sls_uq("bag", "repair", str(path))
    assert r.returncode == 0, r.stderr
    assert "repaired" in r.stdout
    fixed = bags.open_bag(path)
    assert fixed.complete and fixed.scenario_yaml == GAUSSIAN_YAML.read_text()
    assert [(m.topic, m.log_time_ns, m.data) for m in bags.iter_raw(fixed)] == \
        [(m.topic, m.log_time_ns, m.data) for m in read]
    from rosbags.rosbag2 import Reader
    with Reader(path) as reader:
        assert reader.message_count == len(read)


def test_corrupt_chunk_raises_naming_the_file_after_the_messages_before(bag):
    path, msgs = bag
    mcap = path / "good.mcap"
    offset = _chunk_offsets(mcap)[7]
    with open(mcap, "r+b") as f:                # garbage over chunk 7's record header
        f.seek(offset)
        f.write(b"\x06" + (2**40).to_bytes(8, "little"))
    b = bags.open_bag(path)                     # footer intact: damage is found while reading
    read = []
    with pytest.raises(bags.BagDamagedError) as err:
        for m in bags.iter_raw(b):
            read.append(m)
    assert str(mcap) in str(err.value) and "corrupt" in str(err.value)
    assert _is_prefix(read, msgs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        again = list(bags.iter_raw(b, recover=True))
    # recover skips the damaged chunk and reads every intact one after it (bag-integrity)
    assert again[:len(read)] == read and len(again) == len(msgs) - sum(err.value.lost.values()) > len(read)
    assert set((m.topic, m.log_time_ns, m.data) for m in again) <= set(msgs)


def test_other_scenario_version_is_refused(tmp_path):
    text = GAUSSIAN_YAML.read_text().replace("scenario_version: 1", "scenario_version: 2")
    path = tmp_path / "v2"
    _make_bag(path, scenario_text=text)
    with pytest.raises(bags.BagError) as err:
        bags.open_bag(path)
    assert str(path / "metadata.yaml") in str(err.value) and "scenario_version 2" in str(err.value)


def test_not_a_bag_and_bad_metadata(tmp_path, bag):
    with pytest.raises(bags.BagError, match="does not exist"):
        bags.open_bag(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(bags.BagError, match="not a bag"):
        bags.open_bag(tmp_path / "empty")
    path, _ = bag
    (path / "metadata.yaml").write_text("rosbag2_bagfile_information: [")
    with pytest.raises(bags.BagError) as err:
        bags.open_bag(path)
    assert "metadata.yaml" in str(err.value)


def test_bag_info_cli(bag):
    path, msgs = bag
    r = _sls_uq("bag", "info", str(path), "--json")
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert data["message_count"] == len(msgs) and data["scenario"] == "paper-gaussian"
    assert {t["name"]: t["count"] for t in data["topics"]} == {"/sls/camera/image": N, "/sls/laser/power": N}
    r = _sls_uq("bag", "info", str(path))
    assert r.returncode == 0 and "/sls/laser/power" in r.stdout and "paper-gaussian" in r.stdout
    os.truncate(path / "good.mcap", os.path.getsize(path / "good.mcap") // 2)
    r = _sls_uq("bag", "info", str(path))
    assert r.returncode == 4 and "truncated" in r.stdout
    shutil.rmtree(path)
    r = _sls_uq("bag", "info", str(path))
    assert r.returncode == 1 and str(path) in r.stderr


def test_replay_help_explains_every_option():
    r = _sls_uq("replay", "--help")
    assert r.returncode == 0
    for opt in ("--rate", "--topics", "--exclude", "--remap", "--start-offset", "--loop", "--lockstep",
                "--trigger", "--answer", "--answer-timeout", "--wait-for", "--delay", "--recover"):
        assert opt in r.stdout


def test_timed_replay_with_remap_and_selection(ros_context, bag):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from sls_uq_monitor import replay
    path, msgs = bag
    node = Node("replay_probe")
    got = []
    deep = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)   # --rate 0 publishes in a burst
    node.create_subscription(JointState, "/other/power", lambda m: got.append(m.effort[0]), deep)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    try:
        opts = replay.parse_args([str(path), "--rate", "0", "--topics", "/sls/laser/power", "--remap",
                                  "/sls/laser/power:=/other/power", "--start-offset", str(100 * 1000e-9),
                                  "--wait-for", "/other/power:1", "--quiet"])
        stats = replay.play(opts, executor=ex)
        end = __import__("time").monotonic() + 10
        while len(got) < N - 100 and __import__("time").monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
    finally:
        ex.remove_node(node)
        node.destroy_node()
    assert stats["published"] == {"/sls/laser/power": N - 100}
    assert got == [0.001 * k for k in range(100, N)]
