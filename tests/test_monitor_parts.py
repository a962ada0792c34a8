"""The uq_monitor's pure parts without a graph: tick bookkeeping (monitor.ticks), distribution
summaries (monitor.summary) and the /diagnostics rules (monitor.health)."""
import math
import subprocess
import sys
from types import SimpleNamespace

import pytest

from sls_graph import uq_wire as W
from sls_uq_monitor.monitor.health import ERROR, OK, WARN, Health
from sls_uq_monitor.monitor.summary import Finite, exceedance, finite_row, status_row, summarize
from sls_uq_monitor.monitor.ticks import COUNTERS, MAX_PENDING_TICKS, TickBook

DT = 250_000_000
LIMITS = {"error_limit": 2.5, "error_exceedance_warn": 0.05, "error_exceedance_error": 0.25,
          "power_interval_warn": 0.5, "power_interval_error": 1.0, "problem_hold_ticks": 3}


def open_tick(book, k, twin_tick=None):
    stamp = k * DT
    assert book.old_frame(stamp) is None
    rec = book.new_tick(book.accept_frame(stamp), stamp)
    book.align(rec, k if twin_tick is None else twin_tick)
    book.add(rec)
    return rec


# --------------------------------------------------------------------------------- ticks ---
def test_duplicate_and_out_of_order_frames_are_counted_and_flag_the_next_tick():
    book = TickBook(DT)
    open_tick(book, 0)
    open_tick(book, 1)
    assert "duplicated frame (stamp 0.250 s re-sent)" == book.old_frame(DT)
    assert book.old_frame(0).startswith("out-of-order frame (stamp 0.000 s after 0.250 s)")
    assert book.counts["duplicate_frames"] == book.counts["out_of_order_frames"] == 1
    rec = open_tick(book, 2)
    assert W.flag_names(rec.flags) == ["DUPLICATE_FRAME", "OUT_OF_ORDER_FRAME"]
    assert open_tick(book, 3).flags == 0          # carried once only
    assert book.counts["ticks"] == 4


def test_a_stamp_jump_counts_the_missed_ticks_and_a_late_rounding_stamp_is_moved_up():
    book = TickBook(DT)
    stamp = 5 * DT
    rec = book.new_tick(book.accept_frame(stamp), stamp)
    assert book.align(rec, 2) == 3 and rec.missed == 3 and rec.flags == W.MISSED_FRAMES
    assert book.counts["missed_ticks"] == 3
    stamp = 5 * DT + DT // 3             # newer than the last one, but tick 5 again
    rec = book.new_tick(book.accept_frame(stamp), stamp)
    assert book.align(rec, 6) == 0 and rec.tick == 6


def test_ticks_wait_for_both_controller_messages_in_order():
    book = TickBook(DT)
    r0, r1 = open_tick(book, 0), open_tick(book, 1)
    assert book.controller_msg(DT, "power", 1.0) == ("attach", r1)
    book.attach(r1, "power", 1.0)
    book.attach(r1, "measured", 165.0)
    assert r1.complete() and book.next_complete() is None     # tick 0 first
    verdict, rec = book.controller_msg(0, "measured", 160.0)
    assert (verdict, rec) == ("attach", r0)
    book.attach(r0, "measured", 160.0)
    assert book.next_complete() is None
    book.attach(r0, "power", 2.0)
    assert book.next_complete() is r0 and book.close(r0) is None
    assert book.next_complete() is r1 and book.close(r1) is None
    assert not book.pending and r0.flags == r1.flags == 0


def test_early_messages_wait_for_their_frame_and_stale_ones_are_flagged():
    book = TickBook(DT)
    open_tick(book, 0)
    assert book.controller_msg(2 * DT, "power", 1.5) == ("early", None)
    assert book.controller_msg(DT, "power", 1.0) == ("early", None)
    stamp = 2 * DT
    rec = book.new_tick(book.accept_frame(stamp), stamp)
    book.align(rec, 2)
    assert book.add(rec) == [("power", 1.5)]
    book.drop_early_before(stamp)
    assert book.early == {}
    book.attach(rec, "power", 1.5)
    verdict, same = book.controller_msg(stamp, "power", 1.5)
    assert verdict == "repeated" and same is rec
    book.stale(same)
    assert rec.flags & W.STALE_CONTROLLER_MESSAGE and book.counts["stale_controller_messages"] == 1
    assert book.controller_msg(DT, "measured", 1.0) == ("old", rec)   # newest pending carries it
    book.stale(None)
    assert open_tick(book, 3).flags & W.STALE_CONTROLLER_MESSAGE


def test_non_finite_and_missing_controller_values_are_flagged_and_reported():
    book = TickBook(DT)
    rec = open_tick(book, 0)
    assert book.attach(rec, "measured", math.inf) == "non-finite measured temperature for tick 0"
    assert book.attach(rec, "power", math.nan) == "power command without a finite effort[0] for tick 0"
    assert math.isnan(rec.measured) and rec.flags == W.BAD_MEASUREMENT | W.BAD_POWER
    lost = open_tick(book, 1)
    assert book.close(lost) == "no power command from the controller for tick 1"
    assert W.flag_names(lost.flags) == ["NO_MEASUREMENT", "NO_POWER"]
    assert book.counts["missing_measurements"] == book.counts["missing_powers"] == 1


def test_a_bad_frame_needs_no_measured_temperature_and_the_queue_is_bounded():
    book = TickBook(DT)
    rec = open_tick(book, 0)
    book.mark_bad_frame(rec)
    book.attach(rec, "power", 0.0)
    assert rec.complete() and book.close(rec) is None and rec.flags == W.BAD_FRAME | W.NO_MEASUREMENT
    assert book.counts["missing_measurements"] == 0 and book.counts["bad_frames"] == 1
    for k in range(1, MAX_PENDING_TICKS + 1):
        open_tick(book, k)
    assert book.full() and book.oldest().tick == 1
    assert book.next_timed_out(3600.0) is None and book.next_timed_out(-1.0).tick == 1


# ------------------------------------------------------------------------------- summary ---
class Dist:
    """A result-like stand-in: standard normal-ish statistics, optionally broken."""

    def __init__(self, bad=False):
        self.bad = bad
        self.error_estimate = None
        self.info = {"clip_mass_lo": 0.1}

    def quantile(self, p):
        return [math.nan if self.bad else 10.0 * x for x in p]

    def mean(self):
        return math.inf if self.bad else 1.0

    def std(self):
        return 0.5

    def skewness(self):
        return math.nan

    def kurtosis(self):
        return math.nan

    def mode(self):
        return 1.0

    def cdf(self, x):
        return math.nan if self.bad else 0.5


def test_summaries_replace_non_finite_values_and_say_so():
    finite = Finite()
    s = summarize(Dist(), [0.25, 0.5, 0.025, 0.975], 0.0, finite)
    assert not finite.replaced     # skewness and kurtosis of a point mass are not a fault
    assert (s["skewness"], s["kurtosis"], s["error_estimate"], s["mass_lower"]) == (0.0, 3.0, -1.0, 0.1)
    assert s["quantiles"] == [2.5, 5.0] and s["ci95"] == (0.25, 9.75)
    s = summarize(Dist(bad=True), [0.5, 0.025, 0.975], 0.0, finite)
    assert finite.replaced and s["mean"] == 0.0 and s["quantiles"] == [0.0]
    assert exceedance(SimpleNamespace(cdf=lambda x: 0.0 if x < 0 else 0.9), 2.5) == pytest.approx(0.1)


def test_normal_quantiles_from_the_cached_levels_are_the_results_own_bits():
    """summary.quantiles: a normal law and a clipped one from the levels' normal quantiles
    computed once -- bit for bit the result's own quantile(), at any levels (0 and 1 too); other
    laws by their own quantile()."""
    import numpy as np
    from scipy import stats

    from sls_uq_monitor import core as uq
    from sls_uq_monitor.core.result import ClippedDist, NormalDist
    from sls_uq_monitor.monitor.summary import quantiles
    rng = np.random.default_rng(3)
    for levels in (np.concatenate((np.arange(1, 20) / 20, [0.025, 0.975])), np.array([0.0, 1e-12, 0.5, 1.0])):
        for _ in range(50):
            mu, sigma = rng.normal(0, 50), rng.uniform(1e-3, 30)
            lo, hi = sorted(rng.normal(mu, 2 * sigma, 2))
            for d in (NormalDist(mu, sigma), ClippedDist(NormalDist(mu, sigma), lo, hi),
                      ClippedDist(NormalDist(mu, sigma), -math.inf, hi)):
                got, want = quantiles(d, levels), np.asarray(d.quantile(levels))
                assert got.tobytes() == want.tobytes()
        x = uq.source(stats.uniform(-1, 2)) + uq.source(stats.norm(0, 0.3))
        d = uq.evaluate(np.clip(x, -0.5, 2.0))
        assert quantiles(d, levels).tobytes() == np.asarray(d.quantile(levels)).tobytes()
    with pytest.raises(ValueError):
        quantiles(NormalDist(0.0, 1.0), np.array([0.5, 1.5]))


def test_the_status_row_carries_every_field_and_flags_a_non_finite_cdf():
    finite = Finite()
    rec = SimpleNamespace(tick=4, stamp=DT * 4, flags=0, missed=0, measured=166.0, power=1.2, latency_ms=1.0,
                          tracked_sources=17, innovation=0.25, innovation_pit=0.6, noise_score=0.1)
    rec.err = summarize(Dist(), [0.5, 0.025, 0.975], 0.0, finite)
    rec.pw = summarize(Dist(bad=True), [0.5, 0.025, 0.975], 0.0, finite)
    rec.err["p_exceeds"] = 0.0
    row = status_row(rec, 167.5)
    assert list(row) == list(W.STATUS_FIELDS)
    assert (row["stamp_sec"], row["stamp_nanosec"], row["live_error"], row["live_error_cdf"]) == (1, 0, 1.5, 0.5)
    assert row["live_power_cdf"] == -1.0 and row["flags"] == W.NONFINITE_OUTPUT
    assert (row["innovation"], row["innovation_pit"], row["noise_check"]) == (0.25, 0.6, 0.1)
    assert finite_row({"a": math.nan, "b": 2})["a"] == 0.0


# -------------------------------------------------------------------------------- health ---
def row(p_exceeds=0.0, width=0.1, tick=9, error_std=0.0):
    keys = ("error_mean", "error_ci95_lo", "error_ci95_hi", "power_mean", "power_std", "live_error",
            "live_error_cdf")
    return {**dict.fromkeys(keys, 0.0), "tick": tick, "p_error_exceeds": p_exceeds, "power_ci95_lo": 1.0,
            "power_ci95_hi": 1.0 + width, "tracked_sources": 3, "error_std": error_std}


COUNTS = dict.fromkeys(COUNTERS, 0)


# the spread P(|E - E_nom| > 2.5) of a normal error with these stds: 0 %, 10.0 %, 50.0 %
@pytest.mark.parametrize("std, level, text", [
    (0.5, OK, "tracking as expected: P(|E - E_nom| > 2.5 degC) = 0.00 %, live error off the nominal on 0 of "
              "the last 20 ticks (within the 5 % limit); E_nom = 0.00 degC"),
    (1.5198, WARN, "tracking error off the nominal: P(|E - E_nom| > 2.5 degC) = 10.00 %, live error off the "
                   "nominal on 0 of the last 20 ticks (above the 5 % limit); E_nom = 0.00 degC"),
    (3.7065, ERROR, "tracking error off the nominal: P(|E - E_nom| > 2.5 degC) = 50.00 %, live error off the "
                    "nominal on 0 of the last 20 ticks (above the 25 % limit); E_nom = 0.00 degC")])
def test_tracking_error_levels_follow_the_exceedance_limits(std, level, text):
    s = Health(LIMITS).statuses(row(error_std=std), 9, COUNTS)
    assert [x.name for x in s] == ["uq_monitor: tracking error", "uq_monitor: laser power",
                                   "uq_monitor: camera frames", "uq_monitor: controller messages"]
    assert s[0].level == level and s[0].message == text
    # the twin's absolute P(|E| > 2.5 degC) alone (the designed start-up transient) is not an alarm
    s = Health(LIMITS).statuses(row(p_exceeds=0.5, error_std=0.5), 9, COUNTS)
    assert s[0].level == OK and s[0].message.startswith("start-up transient (expected): ")


@pytest.mark.parametrize("width, level, text", [(0.1, OK, "0.100 W wide (within the 0.5 W limit)"),
                                                 (0.7, WARN, "0.700 W wide (above the 0.5 W limit)"),
                                                 (1.5, ERROR, "1.500 W wide (above the 1 W limit)")])
def test_power_levels_follow_the_interval_limits(width, level, text):
    s = Health(LIMITS).statuses(row(width=width), 9, COUNTS, latencies=[1.0, 3.0], work_ms=[2.0])
    assert s[1].level == level and s[1].message == "95 % interval of the laser power is " + text
    assert ("latency_ms_p50", "2") in s[1].values and ("tracked_sources", "3") in s[1].values


def test_problems_are_held_for_the_configured_ticks_then_clear():
    h = Health(LIMITS)
    assert [x.name for x in h.statuses(None, 0, COUNTS)] == ["uq_monitor: camera frames",
                                                             "uq_monitor: controller messages"]
    h.raise_frame_problem("bad frame at tick 5: x", 5)
    h.raise_controller_problem("no power command from the controller for tick 6", 6)
    for tick, frames, ctl in ((5, WARN, WARN), (8, WARN, WARN), (9, OK, WARN), (10, OK, OK)):
        s = h.statuses(None, tick, COUNTS)
        assert (s[0].level, s[1].level) == (frames, ctl), tick
    assert (s[0].message, s[1].message) == ("frames good", "controller messages good")


def test_diagnostics_are_published_on_a_change_of_level_or_message_class_and_periodically():
    h = Health(LIMITS)
    first = h.statuses(row(), 9, COUNTS)
    assert h.should_publish(first) and not h.should_publish(first)
    assert h.should_publish(first, periodic=True)
    h.raise_frame_problem("bad frame at tick 9: 3 of 96 ROI pixels are NaN", 9)
    assert h.should_publish(h.statuses(row(), 9, COUNTS))
    h.raise_frame_problem("bad frame at tick 10: other detail", 10)       # class "bad frame at tick 10"
    assert h.should_publish(h.statuses(row(), 10, COUNTS))
    h.raise_frame_problem("bad frame at tick 10: yet another detail", 10)  # same class: not again
    assert not h.should_publish(h.statuses(row(), 10, COUNTS))


def test_the_pure_monitor_parts_import_without_rclpy():
    code = ("import sys; import sls_uq_monitor.monitor.ticks, sls_uq_monitor.monitor.health, "
            "sls_uq_monitor.monitor.summary; print('rclpy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
