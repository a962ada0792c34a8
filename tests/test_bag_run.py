"""The tick-joined view of a recorded run (`sls_uq_monitor.bag.open_run`): on the committed example
bag (200 ticks of the whole graph with the monitor) and on small synthetic bags written with the
writer (a missing topic is named; re-sent ticks are counted, not double-counted)."""
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Image, JointState, Temperature
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from helpers import GAUSSIAN_YAML
from sls_pid_controller.measurement import default_roi, frame_temperature
from sls_uq_monitor import bag as bags
from sls_graph import uq_wire
from sls_graph.topics import IMAGE_TOPIC, MEASURED_TOPIC, POWER_TOPIC, ROI_TOPIC, UQ_TOPICS

EXAMPLE_BAG = Path(__file__).resolve().parents[1] / "bags" / "example"
TICKS = 200
STATUS = "/sls/uq/status"


@pytest.fixture(scope="module")
def example():
    return bags.open_run(EXAMPLE_BAG)


def test_example_ticks_and_counts(example):
    run = example
    assert run.scenario.name == "paper-gaussian" and run.rate_hz == 4.0
    assert run.n_ticks == TICKS and list(run.ticks) == list(range(TICKS))
    for topic in (POWER_TOPIC, MEASURED_TOPIC, ROI_TOPIC, IMAGE_TOPIC, *UQ_TOPICS):
        c = run.counts[topic]
        assert (c.messages, c.ticks, c.duplicates, c.conflicting, c.undecodable) == (TICKS, TICKS, 0, 0, 0), topic
    assert run.tick_of(1_750_000_000) == 7                            # 1.75 s at 4 Hz


def test_example_power_error_and_true_temperature(example):
    run = example
    pid = run.scenario.pid
    assert run.power.shape == run.measured.shape == run.error.shape == (TICKS,)
    assert np.all(np.isfinite(run.power)) and np.all((pid.p_min <= run.power) & (run.power <= pid.p_max))
    assert np.array_equal(run.error, pid.setpoint - run.measured)
    # the camera's noise is what separates the measured from the true ROI temperature (sigma 0.5 degC)
    assert np.all(np.isfinite(run.roi_temperature))
    assert 0.3 < np.std(run.measured - run.roi_temperature) < 0.8


def test_example_monitor_outputs_for_every_tick(example):
    run = example
    assert sorted(run.uq) == sorted(UQ_TOPICS)
    for topic in UQ_TOPICS:
        assert sorted(run.uq[topic]) == list(range(TICKS)), topic
        assert np.array_equal(run.uq_field(topic, "tick"), np.arange(TICKS))
        stamp = run.uq_field(topic, "stamp_sec") + run.uq_field(topic, "stamp_nanosec") * 1e-9
        assert np.array_equal(np.round(stamp * run.rate_hz), np.arange(TICKS))
    for topic in UQ_TOPICS[:2]:
        assert np.all(run.uq_field(topic, "std") > 0) and "q0.5" in run.uq[topic][0]
    # joined on the same tick: the monitor saw exactly the recorded live error and power
    assert np.array_equal(run.uq_field(STATUS, "live_error"), run.error)
    assert np.array_equal(run.uq_field(STATUS, "live_power"), run.power)
    assert np.all(np.isnan(run.uq_field(STATUS, "no_such_field")))


def test_example_frames(example):
    frames = example.frames
    assert frames.shape == (TICKS, 24, 32) and frames.dtype == np.float64 and np.all(np.isfinite(frames))
    # the controller's measurement is the ROI mean of the frame of the same tick
    roi = default_roi()
    assert np.array_equal([frame_temperature(f, roi) for f in frames], example.measured)
    eager = bags.open_run(EXAMPLE_BAG, frames=True)
    assert np.array_equal(eager.frames, frames)


# --- synthetic bags ---------------------------------------------------------------------------------
RATE = 4.0          # the Gaussian scenario's control rate
TYPES = {POWER_TOPIC: "sensor_msgs/msg/JointState", MEASURED_TOPIC: "sensor_msgs/msg/Temperature",
         IMAGE_TOPIC: "sensor_msgs/msg/Image", "/sls/uq/error": "std_msgs/msg/Float64MultiArray"}


def _stamp(m, k, rate=RATE):
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(round(k * 1e9 / rate), 10**9)


def _power(k, value=None, effort=True, rate=RATE):
    m = JointState()
    _stamp(m, k, rate)
    m.name, m.effort = ["laser"], ([0.01 * k if value is None else value] if effort else [])
    return serialize_message(m)


def _measured(k, rate=RATE):
    m = Temperature()
    _stamp(m, k, rate)
    m.temperature = 160.0 + k
    return serialize_message(m)


def _frame(k):
    m = Image()
    _stamp(m, k)
    m.height, m.width, m.encoding, m.step = 24, 32, "32FC1", 128
    m.data = np.full((24, 32), 150.0 + k, "<f4").tobytes()
    return serialize_message(m)


def _uq(k, mean, label="sls_uq_dist_v1:tick,stamp_sec,stamp_nanosec,mean"):
    m = Float64MultiArray()
    m.layout.dim = [MultiArrayDimension(label=label, size=4, stride=4)]
    m.data = [float(k), 0.0, 0.0, mean]
    return serialize_message(m)


def _write(path, msgs, scenario=True, **params):
    custom = bags.provenance(GAUSSIAN_YAML.read_text(), **{f"param.{k}": v for k, v in params.items()})
    if not scenario:
        del custom["scenario_yaml"]
    topics = {t: TYPES[t] for t, _ in msgs}
    bags.write_bag(path, [(t, 10**18 + i, data) for i, (t, data) in enumerate(msgs)], topics, custom)
    return path


def test_missing_topics_are_named(tmp_path):
    power_only = _write(tmp_path / "power", [(POWER_TOPIC, _power(k)) for k in range(5)])
    with pytest.raises(bags.RunError) as err:
        bags.open_run(power_only)
    assert "no messages on /sls/controller/measured_temperature" in str(err.value)
    assert str(power_only) in str(err.value) and "/sls/laser/power" not in str(err.value).split("(")[0]
    run = bags.open_run(power_only, require=())                     # what there is stays readable
    assert run.n_ticks == 5 and np.array_equal(run.power, 0.01 * np.arange(5)) and run.ticks.size == 0
    for what, topic in ((lambda r: r.measured, MEASURED_TOPIC), (lambda r: r.frames, IMAGE_TOPIC),
                        (lambda r: r.roi_temperature, ROI_TOPIC), (lambda r: r.uq_field(STATUS, "flags"), STATUS)):
        with pytest.raises(bags.RunError, match=topic):
            what(run)
    frames_only = _write(tmp_path / "frames", [(IMAGE_TOPIC, _frame(k)) for k in range(3)])
    with pytest.raises(bags.RunError, match="/sls/laser/power, /sls/controller/measured_temperature"):
        bags.open_run(frames_only)
    with pytest.raises(bags.RunError, match="scenario_yaml"):
        bags.open_run(_write(tmp_path / "noscenario", [(POWER_TOPIC, _power(0))], scenario=False))
    with pytest.raises(bags.BagError, match="no such bag"):
        bags.open_run(tmp_path / "nothing")


def test_duplicate_ticks_are_counted_not_double_counted(tmp_path):
    msgs = []
    for k in range(5):
        msgs += [(IMAGE_TOPIC, _frame(k)), (POWER_TOPIC, _power(k)), (MEASURED_TOPIC, _measured(k)),
                 ("/sls/uq/error", _uq(k, 10.0 + k))]
        if k == 2:   # the plant re-sent tick 2 twice: same frame, same answer
            msgs += [(IMAGE_TOPIC, _frame(k)), (POWER_TOPIC, _power(k))] * 2
    msgs += [(POWER_TOPIC, _power(3, value=9.0)),                     # another value for tick 3
             (POWER_TOPIC, _power(4, effort=False)),                  # no effort[0]: undecodable
             ("/sls/uq/error", _uq(1, 99.0)),                         # tick 1 again, another value
             ("/sls/uq/error", _uq(5, 0.0, label="other_layout:tick,mean"))]
    run = bags.open_run(_write(tmp_path / "dups", msgs))
    assert run.n_ticks == 5 and list(run.ticks) == list(range(5))
    c = run.counts[POWER_TOPIC]
    assert (c.messages, c.ticks, c.duplicates, c.conflicting, c.undecodable) == (9, 5, 3, 1, 1)
    assert np.array_equal(run.power, 0.01 * np.arange(5))            # the first message of a tick is kept
    assert np.array_equal(run.error, 167.5 - (160.0 + np.arange(5)))
    c = run.counts[IMAGE_TOPIC]
    assert (c.messages, c.ticks, c.duplicates, c.conflicting) == (7, 5, 2, 0)
    assert np.array_equal(run.frames[:, 0, 0], 150.0 + np.arange(5))
    c = run.counts["/sls/uq/error"]
    assert (c.messages, c.ticks, c.duplicates, c.conflicting, c.undecodable) == (7, 5, 1, 1, 1)
    assert np.array_equal(run.uq_field("/sls/uq/error", "mean"), 10.0 + np.arange(5))
    assert run.uq["/sls/uq/error"][1] == {"tick": 1.0, "stamp_sec": 0.0, "stamp_nanosec": 0.0, "mean": 11.0}


def test_the_view_decodes_with_the_wire_module():
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label="sls_uq_status_v1:tick,flags", size=2, stride=2)]
    msg.data = [3.0, 256.0]
    assert uq_wire.decode(msg) == {"tick": 3.0, "flags": 256.0}
    msg.layout.dim[0].label = "sls_uq_status_v1:flags,latency_ms"          # no tick: not a tick record
    with pytest.raises(uq_wire.WireError):
        uq_wire.decode(msg)
    msg.layout.dim = []
    with pytest.raises(uq_wire.WireError):
        uq_wire.decode(msg)


def test_ticks_follow_the_recorded_control_rate(tmp_path):
    """A graph started with `-p control_rate_hz:=64 -p iterations:=6` over the 4 Hz scenario file:
    the recorder stores those in custom_data ('param.*') and the view joins at 64 Hz."""
    msgs = [(t, f(k, rate=64.0)) for k in range(8) for t, f in ((POWER_TOPIC, _power), (MEASURED_TOPIC, _measured))]
    run = bags.open_run(_write(tmp_path / "fast", msgs, control_rate_hz=64.0, iterations=6))
    assert run.rate_hz == run.scenario.control_rate_hz == 64.0 and run.scenario.iterations == 6
    assert run.counts[POWER_TOPIC].ticks == 8 and run.counts[POWER_TOPIC].duplicates == 0
    assert list(run.ticks) == list(range(8)) and run.n_ticks == 6          # the arrays stop at iterations
    assert np.array_equal(run.power, 0.01 * np.arange(6))
