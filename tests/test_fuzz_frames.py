"""Property-based tests (hypothesis) of the frame decoder and of the controller's and the
monitor's frame callbacks, driven directly on in-process nodes: random sizes, steps, encodings,
byte lengths, big-endian flags, pixel values (NaN/inf/huge) and stamps (past, equal, future, huge,
negative, off the grid). Never an exception out of a callback, always a named problem for a frame
that is not used, the commanded power always within [p_min, p_max]."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image

from helpers import GAUSSIAN_YAML
from monitor_helpers import make_monitor
from sls_graph import uq_wire
from sls_graph.image import FrameError, decode_frame
from rclpy.time import Time

from sls_graph.stamps import sim_clock_ns, stamp_problem, stamp_to_ns
from sls_pid_controller.controller_node import PidControllerNode
from sls_pid_controller.measurement import default_roi, frame_temperature
from sls_uq_monitor.monitor.ticks import MAX_PENDING_TICKS

DT = 250_000_000
ROWS, COLS = 24, 32
SIZES = {"32FC1": 4, "64FC1": 8}
FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])

pixel_values = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                         st.sampled_from([0.0, 166.0, 167.5, -1e30, 1e30, 3.4e38, -3.4e38, 1e308]))


@st.composite
def frames(draw):
    """(encoding, height, width, step, is_bigendian, data): mostly well-formed, often not."""
    encoding = draw(st.one_of(st.sampled_from(["32FC1", "64FC1"]),
                              st.sampled_from(["mono8", "16UC1", "32FC2", "rgb8", "", "32fc1"]),
                              st.text(alphabet="0123456789CFUSabc", max_size=6)))
    shaped = draw(st.booleans()) or draw(st.booleans())
    height, width = (ROWS, COLS) if shaped else (draw(st.integers(0, 64)), draw(st.integers(0, 64)))
    size = SIZES.get(encoding, draw(st.sampled_from([1, 2, 4, 8])))
    step = width * size if draw(st.integers(0, 3)) else draw(st.integers(0, 4096))
    big = draw(st.sampled_from([0, 1, 2, 255]))
    if draw(st.integers(0, 3)):
        fill = draw(pixel_values)
        with np.errstate(over="ignore", invalid="ignore"):
            arr = np.full((height, width), fill, dtype=">f8" if size == 8 and big else "<f8" if size == 8 else
                          ">f4" if big else "<f4")
        for _ in range(draw(st.integers(0, 3))):
            if arr.size:
                i = draw(st.integers(0, arr.size - 1))
                with np.errstate(over="ignore", invalid="ignore"):
                    arr.flat[i] = draw(pixel_values)
        data = arr.tobytes()
        cut = draw(st.sampled_from([0, 0, 0, 1, 4, -4]))
        data = data[:-cut] if cut > 0 else data + bytes(-cut)
    else:
        data = draw(st.binary(max_size=ROWS * COLS * 8 + 16))
    return encoding, height, width, step, big, data


def expected_problem(f):
    """What the decoder + measurement say about a frame (None: usable); only FrameError allowed."""
    try:
        frame_temperature(decode_frame(*f), default_roi())
    except FrameError as exc:
        assert str(exc)
        return str(exc)
    return None


@FUZZ
@given(frames())
def test_the_decoder_returns_a_frame_or_names_the_problem(f):
    encoding, height, width, step, big, data = f
    try:
        pixels = decode_frame(*f)
    except FrameError as exc:
        assert str(exc)
        return
    assert pixels.shape == (ROWS, COLS) and pixels.dtype == np.float64
    assert encoding in SIZES and len(data) == ROWS * step


def image(f, stamp_ns: int) -> Image:
    encoding, height, width, step, big, data = f
    msg = Image()
    sec, nsec = divmod(stamp_ns, 10**9)
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
    msg.header.frame_id = "mlx90640_optical_frame"
    msg.encoding, msg.height, msg.width, msg.step, msg.is_bigendian = encoding, height, width, step, big
    msg.data = data
    return msg


class Sink:
    """Stands in for a publisher: keeps what would have been published."""

    def __init__(self):
        self.msgs = []

    def publish(self, msg):
        self.msgs.append(msg)


@st.composite
def stamps(draw, last_ns):
    """A stamp relative to the node's latest accepted one: past, equal, next, a gap, future, huge,
    negative, off the grid; in int32 seconds (builtin_interfaces/Time)."""
    last = 0 if last_ns is None else last_ns
    kind = draw(st.sampled_from(["next", "next", "next", "equal", "past", "gap", "jump", "huge", "negative",
                                 "offgrid", "wall"]))
    if kind == "next":
        return last + DT
    if kind == "equal":
        return last
    if kind == "past":
        return max(last - draw(st.integers(1, 8)) * DT, 0)
    if kind == "gap":
        return last + draw(st.integers(2, 4)) * DT
    if kind == "jump":
        return last + draw(st.integers(257, 10**6)) * DT
    if kind == "huge":
        return draw(st.integers(2**31 - 10**4, 2**31 - 1)) * 10**9
    if kind == "negative":
        return -draw(st.integers(1, 2**31)) * 10**9 + draw(st.integers(0, 10**9 - 1))
    if kind == "offgrid":
        return last + DT + draw(st.integers(1_000_001, DT - 1_000_001))
    return 1_765_000_000 * 10**9


def set_clock(node, data, last_ns):
    """Give the node's sim clock a random state: not set yet (0), at the latest stamp, one period
    on, or far ahead; returns what the node now reads (None = no clock)."""
    last = 0 if last_ns is None else last_ns
    ns = data.draw(st.sampled_from([0, last, last + DT, last + 3 * DT]))
    clock = node.get_clock()
    clock.set_ros_time_override(Time(nanoseconds=ns, clock_type=clock.clock_type))
    return sim_clock_ns(node)


@pytest.fixture(scope="module")
def controller(ros_context):
    node = PidControllerNode(cli_args=["--ros-args", "--params-file", str(GAUSSIAN_YAML)],
                             parameter_overrides=[Parameter("safe_power", value=0.5)])
    node.power_pub, node.measured_pub, node.diag_pub = Sink(), Sink(), Sink()
    yield node
    node.destroy_node()


@FUZZ
@given(data=st.data())
def test_the_controller_callback_never_raises_and_names_every_unused_frame(controller, data):
    ctl = controller
    last = ctl._last_stamp
    clock = set_clock(ctl, data, last)
    stamp = data.draw(stamps(last))
    f = data.draw(frames())
    msg = image(f, stamp)
    stamp = stamp_to_ns(msg.header.stamp)
    n_power, integral = len(ctl.power_pub.msgs), ctl.state.integral
    ctl._on_frame(msg)                                       # must not raise
    powers = [m.effort[0] for m in ctl.power_pub.msgs[n_power:]]
    assert all(math.isfinite(p) and ctl.cfg.p_min <= p <= ctl.cfg.p_max for p in powers)
    stamp_bad = stamp_problem(stamp, DT, clock, last)
    if stamp_bad is not None:
        assert powers == [] and ctl._last_stamp == last
        assert ctl.last_problem.startswith("rejected frame stamp: ") and ctl._status[0] == b"\x01"
        return
    if last is not None and stamp <= last:
        assert ctl._last_stamp == last
        if stamp < last:
            assert powers == [] and ctl.last_problem.startswith("out-of-order frame")
        return
    assert ctl._last_stamp == stamp and len(powers) == 1
    problem = expected_problem(f)
    if problem is not None:
        assert powers == [0.5] and ctl.state.integral == integral
        assert ctl.last_problem == f"bad frame: {problem}" and ctl._status == (b"\x01", f"bad frame: {problem}")
    else:
        assert ctl.last_problem is None and ctl._status[0] == b"\x00"


@pytest.fixture(scope="module")
def monitor(ros_context):
    node = make_monitor(GAUSSIAN_YAML, [Parameter("status_timeout", value=3600.0)])
    node.error_pub, node.power_pub, node.status_pub, node.diag_pub = Sink(), Sink(), Sink(), Sink()
    # no controller here: keep the book as small as with a matched one, so statuses go out (8 pending)
    node._pending_limit = lambda: MAX_PENDING_TICKS
    yield node
    node.destroy_node()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_the_monitor_callback_never_raises_flags_every_unused_frame_and_publishes_finite_numbers(monitor, data):
    book = monitor.book
    last = book.last_stamp
    clock = set_clock(monitor, data, last)
    stamp = data.draw(stamps(last))
    f = data.draw(frames())
    msg = image(f, stamp)
    stamp = stamp_to_ns(msg.header.stamp)
    counts = dict(monitor.counts)
    monitor._on_frame(msg)                                   # must not raise
    for pub in (monitor.error_pub, monitor.power_pub, monitor.status_pub):
        assert all(math.isfinite(v) for m in pub.msgs[-10:] for v in m.data)
    if stamp_problem(stamp, DT, clock, last) is not None:
        assert book.last_stamp == last and monitor.counts["bad_stamps"] == counts["bad_stamps"] + 1
        assert book.carry_flags & uq_wire.BAD_STAMP
        assert monitor.health.frame_problem[1].startswith("frame rejected: ")
        return
    if last is not None and stamp <= last:
        key = "duplicate_frames" if stamp == last else "out_of_order_frames"
        assert book.last_stamp == last and monitor.counts[key] == counts[key] + 1
        return
    rec = book.pending[stamp]
    assert bool(rec.flags & uq_wire.BAD_FRAME) == (expected_problem(f) is not None)
    if rec.bad_frame:   # the diagnostic names it (unless a gap in the same frame, reported after it, supersedes it)
        problem = monitor.health.frame_problem[1]
        assert problem.startswith(f"bad frame at tick {rec.tick}: ") or (rec.missed and "missing before" in problem)
    assert monitor.twin.tick == rec.tick + 1
