"""Stamp sanity: the rule every consumer of frames and commands applies (sls_graph.stamps.stamp_problem),
and the monitor's bounded catch-up (monitor.ticks). Pure Python, no graph."""
import pytest

from sls_graph import uq_wire as W
from sls_graph.stamps import GRID_TOLERANCE_NS, MAX_STAMP_JUMP_TICKS, stamp_problem
from sls_uq_monitor.monitor.ticks import MAX_CATCHUP_TICKS, TickBook

DT = 250_000_000
WALL = 1_765_000_000 * 10**9          # a wall-clock stamp (Dec 2025), on the 0.25 s grid


@pytest.mark.parametrize("stamp, clock, last, expected", [
    (10 * DT, 10 * DT, 9 * DT, None),                 # the current tick
    (11 * DT, 10 * DT, 10 * DT, None),                # one period ahead of the clock: a lagging /clock
    (5 * DT, 10 * DT, 10 * DT, None),                 # older: not this rule's business
    (12 * DT, 10 * DT, 10 * DT, "future stamp"),      # two periods ahead
    (WALL, 87 * DT, 86 * DT, "future stamp"),         # the measured fault: a wall-clock stamp
    (-DT, 10 * DT, None, "negative stamp"),
    (10 * DT + GRID_TOLERANCE_NS + 1, 10 * DT, None, "off the tick grid"),
    (10 * DT - GRID_TOLERANCE_NS, 10 * DT, None, None),
    (3 * DT, None, None, None),                       # no reference at all
    ((9 + MAX_STAMP_JUMP_TICKS) * DT, None, 9 * DT, None),   # a gap: missed frames
    ((10 + MAX_STAMP_JUMP_TICKS) * DT, None, 9 * DT, "jumps"),
    (WALL, None, 86 * DT, "jumps"),
    (10**9 * DT, 10**9 * DT, 0, None),                # a long gap the clock confirms
])
def test_stamp_problem_rule(stamp, clock, last, expected):
    problem = stamp_problem(stamp, DT, clock, last)
    if expected is None:
        assert problem is None
    else:
        assert expected in problem
        assert f"{stamp * 1e-9:.9g}" in problem          # names the stamp
        if clock is not None and expected == "future stamp":
            assert f"{clock * 1e-9:.9g}" in problem     # and the reference


def test_a_rejected_frame_is_counted_flags_the_next_tick_and_is_not_remembered():
    book = TickBook(DT)
    rec = book.new_tick(book.accept_frame(0), 0)
    book.add(rec)
    text = book.reject("frame", WALL, "future stamp ...")
    assert text == "frame rejected: future stamp ..."
    assert book.last_stamp == 0 and book.counts["bad_stamps"] == 1
    nxt = book.new_tick(book.accept_frame(DT), DT)
    assert W.flag_names(nxt.flags) == ["BAD_STAMP"]


def test_the_catch_up_after_a_long_gap_is_bounded_and_flagged():
    book = TickBook(DT)
    stamp = 10**9 * DT
    rec = book.new_tick(book.accept_frame(stamp), stamp)
    assert book.align(rec, 1) == MAX_CATCHUP_TICKS
    assert rec.missed == 10**9 - 1 and set(W.flag_names(rec.flags)) == {"MISSED_FRAMES", "BAD_STAMP"}
    rec = book.new_tick(book.accept_frame(stamp + 3 * DT), stamp + 3 * DT)
    assert book.align(rec, 10**9 + 1) == 2 and W.flag_names(rec.flags) == ["MISSED_FRAMES"]


# ------------------------------------------------------------------------- the plant's commands --
def _command(stamp_ns, power=1.0):
    from sensor_msgs.msg import JointState

    from sls_graph.stamps import ns_to_stamp
    msg = JointState()
    ns_to_stamp(stamp_ns, msg.header.stamp)
    msg.name, msg.effort = ["laser"], [power]
    return msg


@pytest.mark.parametrize("lockstep", [True, False])
def test_the_plant_rejects_implausible_command_stamps_and_never_applies_them(ros_context, lockstep):
    from rclpy.parameter import Parameter

    from helpers import GAUSSIAN_YAML
    from sls_thermal_plant.plant_node import ThermalPlantNode
    plant = ThermalPlantNode(cli_args=["--ros-args", "--params-file", str(GAUSSIAN_YAML)],
                             parameter_overrides=[Parameter("lockstep", value=lockstep)])
    try:
        plant.started = True                      # as if tick 0 had been published
        for stamp in (WALL, -DT, 2 * DT, DT // 2):   # wall clock, negative, 2 periods ahead, off the grid
            plant._on_power(_command(stamp, 2.0))
        assert plant.rejected_commands == 4
        assert plant.tick == 0 and plant.applied_powers == [] and plant._latest_power_wall is None
        plant._on_power(_command(DT, 2.0))       # one period ahead: plausible, but not tick 0's answer
        assert plant.tick == 0 and plant.rejected_commands == 4
        if lockstep:
            plant._on_power(_command(0, 1.5))     # the answer to tick 0 advances the plant
            assert plant.tick == 1 and plant.applied_powers == [1.5]
    finally:
        plant.destroy_node()


def test_the_real_time_clock_starts_once_tick_0_is_answered(ros_context):
    """Real time: tick 0 is re-published until the controller answers it, then the free-running
    clock starts (frames sent before DDS discovery matched the controller were lost: a 64 Hz run
    began with ~100 unanswered ticks)."""
    import time

    from rclpy.parameter import Parameter

    from helpers import GAUSSIAN_YAML
    from sls_thermal_plant.plant_node import ThermalPlantNode
    plant = ThermalPlantNode(cli_args=["--ros-args", "--params-file", str(GAUSSIAN_YAML)],
                             parameter_overrides=[Parameter("lockstep", value=False),
                                                  Parameter("start_delay", value=0.0),
                                                  Parameter("resend_timeout", value=0.05)])
    try:
        plant._start_condition_holds = lambda: True
        plant._on_watchdog()
        plant._on_watchdog()
        assert plant.started and plant.tick == 0 and plant._rt_timer is None
        first = plant._last_publish
        time.sleep(0.1)
        plant._on_watchdog()                      # no answer yet: tick 0 again, no clock
        assert plant._last_publish > first and plant.tick == 0 and plant._rt_timer is None
        plant._on_power(_command(DT, 1.0))        # not tick 0's answer
        assert plant._rt_timer is None
        plant._on_power(_command(0, 1.5))         # the loop is closed
        assert plant._rt_timer is not None and plant._latest_power == 1.5 and plant.tick == 0
    finally:
        plant.destroy_node()
