"""The uq_monitor's /diagnostics rules. Pure Python/numpy, no ROS.

Four statuses, ``hardware_id`` "sls_uq_monitor":

* ``uq_monitor: tracking error`` -- OK / WARN if P(|E| > error_limit) > error_exceedance_warn /
  ERROR if > error_exceedance_error; message e.g. "P(|E| > 2.5 degC) = 0.00 % (within the 5 % limit)".
* ``uq_monitor: laser power`` -- 95 % interval width vs power_interval_warn / power_interval_error.
* ``uq_monitor: camera frames`` -- WARN for ``problem_hold_ticks`` ticks after a bad, duplicated,
  out-of-order or missing frame, naming the problem and the tick; OK "frames good".
* ``uq_monitor: controller messages`` -- WARN after a non-finite or missing measured temperature /
  power, or a stale one; OK otherwise.

Each status carries key/values (tick, counters, latency p50/p99 over the last 1000 ticks, the
p99 of the whole frame callback including merges (``work_ms_p99``), ...).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OK, WARN, ERROR = 0, 1, 2   # diagnostic_msgs/DiagnosticStatus levels
HARDWARE_ID = "sls_uq_monitor"


@dataclass(frozen=True)
class Status:
    level: int
    name: str
    message: str
    values: list      # [(key, text)]


def key_values(**kw) -> list[tuple[str, str]]:
    return [(k, f"{v:.6g}" if isinstance(v, float) else str(v)) for k, v in kw.items()]


def _grade(value: float, warn: float, error: float):
    """(level, the limit it is compared with, "within"/"above") of ``value`` against two limits."""
    level = ERROR if value > error else WARN if value > warn else OK
    return level, error if level == ERROR else warn, "within" if level == OK else "above"


def _percentile(values, q) -> float:
    return float(np.percentile(values, q)) if values else 0.0


class Health:
    """Levels and messages from the latest status row, the counters and the held problems.

    ``limits``: the monitor's parameters error_limit, error_exceedance_warn/_error,
    power_interval_warn/_error, problem_hold_ticks."""

    def __init__(self, limits: dict):
        self.p = limits
        self.frame_problem = None      # (last tick it is reported for, message)
        self.ctl_problem = None
        self._state = None

    def raise_frame_problem(self, message: str, tick: int):
        self.frame_problem = (tick + self.p["problem_hold_ticks"], message)

    def raise_controller_problem(self, message: str, tick: int):
        self.ctl_problem = (tick + self.p["problem_hold_ticks"], message)

    @staticmethod
    def _held(problem, tick: int, ok_message: str):
        if problem is not None and tick <= problem[0]:
            return WARN, problem[1]
        return OK, ok_message

    def statuses(self, row, tick: int, counts: dict, latencies=(), work_ms=()) -> list[Status]:
        """The statuses at ``tick`` (the twin's latest); ``row`` = the latest status row or None."""
        p = self.p
        out = []
        if row is not None:
            pe = row["p_error_exceeds"]
            level, limit, word = _grade(pe, p["error_exceedance_warn"], p["error_exceedance_error"])
            out.append(Status(
                level, "uq_monitor: tracking error",
                f"P(|E| > {p['error_limit']:g} degC) = {100 * pe:.2f} % ({word} the {100 * limit:g} % limit)",
                key_values(tick=int(row["tick"]), mean=row["error_mean"], std=row["error_std"],
                           ci95_lo=row["error_ci95_lo"], ci95_hi=row["error_ci95_hi"], p_exceeds=pe,
                           live_error=row["live_error"], live_error_cdf=row["live_error_cdf"])))
            width = row["power_ci95_hi"] - row["power_ci95_lo"]
            level, limit, word = _grade(width, p["power_interval_warn"], p["power_interval_error"])
            out.append(Status(
                level, "uq_monitor: laser power",
                f"95 % interval of the laser power is {width:.3f} W wide ({word} the {limit:g} W limit)",
                key_values(tick=int(row["tick"]), mean=row["power_mean"], std=row["power_std"],
                           ci95_lo=row["power_ci95_lo"], ci95_hi=row["power_ci95_hi"],
                           latency_ms_p50=_percentile(latencies, 50), latency_ms_p99=_percentile(latencies, 99),
                           work_ms_p99=_percentile(work_ms, 99), tracked_sources=int(row["tracked_sources"]))))
        c = counts
        level, message = self._held(self.frame_problem, tick, "frames good")
        out.append(Status(level, "uq_monitor: camera frames", message, key_values(
            ticks=c["ticks"], bad_frames=c["bad_frames"], duplicate_frames=c["duplicate_frames"],
            out_of_order_frames=c["out_of_order_frames"], missed_ticks=c["missed_ticks"])))
        level, message = self._held(self.ctl_problem, tick, "controller messages good")
        out.append(Status(level, "uq_monitor: controller messages", message, key_values(
            bad_measurements=c["bad_measurements"], missing_measurements=c["missing_measurements"],
            bad_powers=c["bad_powers"], missing_powers=c["missing_powers"],
            stale_messages=c["stale_controller_messages"])))
        return out

    def should_publish(self, statuses, periodic: bool = False) -> bool:
        """Publish when a status's level or message class (the text before a ':') changed, and
        on every periodic call."""
        state = tuple((s.name, s.level, s.message.split(":")[0]) for s in statuses)
        if not periodic and state == self._state:
            return False
        self._state = state
        return True
