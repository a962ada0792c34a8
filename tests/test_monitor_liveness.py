"""The monitor's view of its peers going quiet (in-process, no other node): the controller across
DDS discovery, and a camera outage.

A subscription matches a publisher before the publisher's transient-local history arrives. Ticks
that waited through discovery must not be finished without their answers in that gap: under load
a lockstep run recorded tick 0's status without the controller's messages (flags NO_MEASUREMENT |
NO_POWER) when the 8-tick book filled right after the match."""
import time

import numpy as np
from rclpy.parameter import Parameter

from helpers import GAUSSIAN_YAML
from monitor_helpers import make_monitor
from sls_graph import uq_wire
from sls_graph.image import image_from_array
from sls_uq_monitor.monitor.node import UNMATCHED_PENDING_TICKS
from sls_uq_monitor.monitor.ticks import MAX_PENDING_TICKS

DT = 250_000_000
STATUS_TIMEOUT = 0.5


class Sink:
    """Stands in for a publisher: keeps what would have been published."""

    def __init__(self):
        self.msgs = []

    def publish(self, msg):
        self.msgs.append(msg)


FRAME = np.full((24, 32), 167.0, dtype=np.float32)


def _offline(node, matched: list):
    """The node's publishers replaced by sinks; its controller 'matched' as ``matched[0]`` says."""
    node.error_pub, node.power_pub, node.status_pub, node.diag_pub = Sink(), Sink(), Sink(), Sink()
    node._controller_matched = lambda: matched[0]


def _frame(node, k: int):
    node._on_frame(image_from_array(FRAME, k * DT, "mlx90640_optical_frame"))


def test_ticks_held_through_discovery_wait_for_the_history_after_the_match(ros_context):
    node = make_monitor(GAUSSIAN_YAML, [Parameter("status_timeout", value=STATUS_TIMEOUT)])
    try:
        matched = [False]
        _offline(node, matched)
        for k in range(MAX_PENDING_TICKS + 1):        # discovery: more ticks than the matched book holds
            _frame(node, k)
        assert node.status_pub.msgs == [] and node._pending_limit() == UNMATCHED_PENDING_TICKS
        matched[0] = True                                # matched; the history is still on its way
        _frame(node, MAX_PENDING_TICKS + 1)
        node._on_timer()
        assert node.status_pub.msgs == [], "a tick was finished before the controller's history could arrive"
        for k in range(MAX_PENDING_TICKS + 2):           # the history arrives
            node._controller_msg(k * DT, "measured", 167.0)
            node._controller_msg(k * DT, "power", 1.2)
        rows = [uq_wire.decode(m) for m in node.status_pub.msgs]
        assert [int(r["tick"]) for r in rows] == list(range(MAX_PENDING_TICKS + 2))
        missing = uq_wire.NO_MEASUREMENT | uq_wire.NO_POWER
        assert all(int(r["flags"]) & missing == 0 for r in rows)
        time.sleep(STATUS_TIMEOUT * 1.2)                 # settled: the normal limits hold again
        assert node._pending_limit() == MAX_PENDING_TICKS and node._status_timeout() == STATUS_TIMEOUT
        matched[0] = False                               # the controller went away: discovery again
        assert node._pending_limit() == UNMATCHED_PENDING_TICKS
    finally:
        node.destroy_node()


def test_a_history_slower_than_status_timeout_still_answers_the_held_ticks(ros_context, monkeypatch):
    """Under load the history came more than status_timeout after the match (a CI run finished tick
    0 without its measurement): the discovery limits hold until it has begun to arrive on every
    controller topic; a matched controller that stays silent gets UNMATCHED_STATUS_TIMEOUT."""
    from sls_uq_monitor.monitor import node as node_module
    monkeypatch.setattr(node_module, "UNMATCHED_STATUS_TIMEOUT", 3 * STATUS_TIMEOUT)
    node = make_monitor(GAUSSIAN_YAML, [Parameter("status_timeout", value=STATUS_TIMEOUT)])
    try:
        matched = [True]
        _offline(node, matched)
        for k in range(MAX_PENDING_TICKS + 2):
            _frame(node, k)
        time.sleep(STATUS_TIMEOUT * 1.5)                 # matched, history not here yet
        _frame(node, MAX_PENDING_TICKS + 2)
        node._on_timer()
        assert node.status_pub.msgs == [], "a held tick was finished while the history was still on its way"
        node._controller_msg(0, "measured", 167.0)       # one topic's history begins: not yet settled
        time.sleep(STATUS_TIMEOUT * 0.2)
        node._on_timer()
        assert node.status_pub.msgs == [] and node._pending_limit() == UNMATCHED_PENDING_TICKS
        node._controller_msg(0, "power", 1.2)            # both topics: tick 0 answered
        for k in range(1, MAX_PENDING_TICKS + 3):
            node._controller_msg(k * DT, "measured", 167.0)
            node._controller_msg(k * DT, "power", 1.2)
        rows = [uq_wire.decode(m) for m in node.status_pub.msgs]
        assert [int(r["tick"]) for r in rows] == list(range(MAX_PENDING_TICKS + 3))
        assert all(int(r["flags"]) & (uq_wire.NO_MEASUREMENT | uq_wire.NO_POWER) == 0 for r in rows)
        assert node._pending_limit() == UNMATCHED_PENDING_TICKS    # status_timeout after the history began
        time.sleep(STATUS_TIMEOUT * 1.2)
        assert node._pending_limit() == MAX_PENDING_TICKS and node._status_timeout() == STATUS_TIMEOUT
        matched[0] = False                               # gone, back, and silent: settles after the long wait
        assert node._pending_limit() == UNMATCHED_PENDING_TICKS
        matched[0] = True
        assert node._pending_limit() == UNMATCHED_PENDING_TICKS
        time.sleep(STATUS_TIMEOUT * 3.2)
        assert node._pending_limit() == MAX_PENDING_TICKS
    finally:
        node.destroy_node()


def _camera_status(node):
    return next(s for s in node.diag_pub.msgs[-1].status if s.name == "uq_monitor: camera frames")


def test_a_camera_outage_is_reported_once_and_clears_after_the_frames_resume(ros_context):
    node = make_monitor(GAUSSIAN_YAML, [Parameter("frame_timeout", value=0.2)])
    try:
        node.error_pub, node.power_pub, node.status_pub, node.diag_pub = Sink(), Sink(), Sink(), Sink()
        node._on_timer()
        assert node.counts["frame_outages"] == 0, "no frame yet is not an outage (the camera may start later)"
        node._on_frame(image_from_array(FRAME, 0, "mlx90640_optical_frame"))
        node._on_timer()
        assert node.counts["frame_outages"] == 0
        time.sleep(0.6)                       # past max(frame_timeout, 2 control periods = 0.5 s)
        node._on_timer()
        node._on_timer()
        assert node.counts["frame_outages"] == 1
        status = _camera_status(node)
        assert status.level == b"\x01" and status.message.startswith("no camera frame for ")
        assert status.message.endswith("(last: tick 0)")
        assert ("frame_outages", "1") in [(kv.key, kv.value) for kv in status.values]
        hold = node.p["problem_hold_ticks"]
        for k in range(1, hold + 2):      # frames resume: the warning is held, then clears
            _frame(node, k)
        node._publish_diagnostics(periodic=True)
        assert _camera_status(node).message == "frames good" and node.counts["frame_outages"] == 1
        last = node._last_tick                # the run's last tick: silence after it is its normal end
        for k in range(hold + 2, last + 1):
            _frame(node, k)
        time.sleep(0.6)                       # past max(frame_timeout, 2 control periods = 0.5 s)
        node._on_timer()
        assert node.counts["frame_outages"] == 1 and _camera_status(node).message == "frames good"
    finally:
        node.destroy_node()
