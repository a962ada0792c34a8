"""`sls-uq compare` on bags it cannot use: a clear error naming what is missing, non-zero exit."""
import contextlib
import io

from rclpy.serialization import serialize_message
from sensor_msgs.msg import Image, JointState

from helpers import GAUSSIAN_YAML
from sls_uq_monitor import bag as bags
from sls_uq_monitor import cli


def _stamp(m, k):
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(k * 250_000_000, 10**9)


def _power(k):
    m = JointState()
    _stamp(m, k)
    m.name, m.effort = ["laser"], [0.01 * k]
    return serialize_message(m)


def _frame(k):
    m = Image()
    _stamp(m, k)
    m.height, m.width, m.encoding, m.step = 24, 32, "32FC1", 128
    m.data = bytes(24 * 128)
    return serialize_message(m)


def _compare(bag):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(["compare", str(bag), "--quick", "--no-progress", "--no-figures"])
    return code, err.getvalue()


def test_bag_without_scenario(tmp_path):
    bag = tmp_path / "noscenario"
    msgs = [("/sls/laser/power", 10**18 + k, _power(k)) for k in range(5)]
    custom = {k: v for k, v in bags.provenance().items() if k != "scenario_yaml"}
    bags.write_bag(bag, msgs, {"/sls/laser/power": "sensor_msgs/msg/JointState"}, custom)
    code, err = _compare(bag)
    assert code != 0
    assert "scenario" in err and "scenario_yaml" in err


def test_bag_without_the_needed_topics(tmp_path):
    bag = tmp_path / "notopics"
    msgs = [("/sls/camera/image", 10**18 + k, _frame(k)) for k in range(5)]
    bags.write_bag(bag, msgs, {"/sls/camera/image": "sensor_msgs/msg/Image"},
                   bags.provenance(GAUSSIAN_YAML.read_text()))
    code, err = _compare(bag)
    assert code != 0
    assert "/sls/laser/power" in err and "/sls/controller/measured_temperature" in err


def test_bag_with_power_only_names_the_missing_topic(tmp_path):
    bag = tmp_path / "poweronly"
    msgs = [("/sls/laser/power", 10**18 + k, _power(k)) for k in range(5)]
    bags.write_bag(bag, msgs, {"/sls/laser/power": "sensor_msgs/msg/JointState"},
                   bags.provenance(GAUSSIAN_YAML.read_text()))
    code, err = _compare(bag)
    assert code != 0
    assert "/sls/controller/measured_temperature" in err and "no messages on /sls/laser/power" not in err


def test_not_a_bag(tmp_path):
    code, err = _compare(tmp_path / "missing")
    assert code != 0 and "no such bag" in err
