"""The uq_monitor's /diagnostics rules. Pure Python/numpy, no ROS.

Five statuses, ``hardware_id`` "sls_uq_monitor":

* ``uq_monitor: tracking error`` -- graded *relative to the nominal trajectory*, so the designed
  start-up transient (the loop starts 2.5 degC below the setpoint) is not an alarm while a fault is.
  E_nom(k) = the mean of the twin's predicted error at tick k (the model's expected trajectory
  under zero-mean noise: ``error_mean`` of the status row). Two exceedance figures, each graded
  WARN above error_exceedance_warn / ERROR above error_exceedance_error, the worse one counts:

  - spread: P(|E - E_nom| > error_limit), the predicted error's deviation from its own nominal
    (normal approximation from ``error_std``: the error is a sum of many noise terms);
  - live: the share of the last ``TRACKING_WINDOW`` ticks whose measured error (setpoint -
    measured ROI temperature, ``live_error``) is more than error_limit off E_nom(k); ticks without
    a measurement are not counted. A bias (a plant that cannot reach the setpoint, a wrong
    model) or noise far above the assumption shows here.

  Message classes (text before the first ':'): "start-up transient (expected)" while both
  figures are within their limits but the twin's P(|E| > error_limit) is above
  error_exceedance_warn (the nominal trajectory itself is that far from the setpoint, as at the
  start of every run, which the absolute rule graded ERROR for ~20 ticks), "tracking as expected"
  otherwise when OK, "tracking error off the nominal" for WARN/ERROR; e.g. "tracking as
  expected: P(|E - E_nom| > 2.5 degC) = 0.00 %, live error off the nominal on 0 of the last 20
  ticks (within the 5 % limit)". The twin's own P(|E| > error_limit) stays in the key/values
  (``p_exceeds``) and in /sls/uq/status.
* ``uq_monitor: laser power`` -- 95 % interval width vs power_interval_warn / power_interval_error.
* ``uq_monitor: camera frames`` -- WARN for ``problem_hold_ticks`` ticks after a bad, duplicated,
  out-of-order or missing frame, naming the problem and the tick, and from ``frame_timeout`` wall
  seconds without any frame (after the first, before the run's last tick) until
  ``problem_hold_ticks`` ticks after they resume ("no camera frame for 3.1 s (last: tick 41)");
  OK "frames good".
* ``uq_monitor: controller messages`` -- WARN after a non-finite or missing measured temperature /
  power, or a stale one; OK otherwise.
* ``uq_monitor: measurement noise`` -- the sequential check of the innovations against the assumed
  noise (``sls_uq_monitor.noise_check``): OK "consistent with the assumed noise: ...", WARN / ERROR
  "measurement noise inconsistent with the model after N ticks (noisier than assumed): innovations
  std 0.74 degC vs assumed 0.50 degC ...".

Each status carries key/values (tick, counters, latency p50/p99 over the last 1000 ticks, the
p99 of the whole frame callback including merges (``work_ms_p99``), ...).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

OK, WARN, ERROR = 0, 1, 2   # diagnostic_msgs/DiagnosticStatus levels
HARDWARE_ID = "sls_uq_monitor"
TRACKING_WINDOW = 20   # ticks over which the live error's deviation from the nominal is counted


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


def spread_exceedance(limit: float, std: float) -> float:
    """P(|E - E_nom| > limit) for E ~ N(E_nom, std^2)."""
    if not std > 0 or not math.isfinite(std):
        return 0.0
    return float(math.erfc(limit / (std * math.sqrt(2.0))))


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
        self._live_tick = None                           # last status row counted in the window
        self._live_off = deque(maxlen=TRACKING_WINDOW)   # per tick: live error off the nominal?

    def _observe(self, row):
        """Count the row's live error once per tick (statuses() is called several times a tick)."""
        tick = int(row["tick"])
        if tick == self._live_tick:
            return
        self._live_tick = tick
        if row["live_error_cdf"] < 0:   # no (finite) measured temperature for this tick
            return
        deviation = row["live_error"] - row["error_mean"]
        self._live_off.append(bool(abs(deviation) > self.p["error_limit"]))

    def _tracking(self, row) -> Status:
        p = self.p
        limit = p["error_limit"]
        self._observe(row)
        nominal = row["error_mean"]
        spread = spread_exceedance(limit, row["error_std"])
        off = sum(self._live_off)
        live = off / TRACKING_WINDOW
        warn, error = p["error_exceedance_warn"], p["error_exceedance_error"]
        level_s, limit_s, word_s = _grade(spread, warn, error)
        level_l, limit_l, word_l = _grade(live, warn, error)
        level, limit_pct, word = (level_l, limit_l, word_l) if level_l >= level_s else (level_s, limit_s, word_s)
        share = f"live error off the nominal on {off} of the last {TRACKING_WINDOW} ticks"
        if level != OK:
            head = "tracking error off the nominal"
        elif row["p_error_exceeds"] > warn:   # the old absolute rule would alarm: the nominal is far off
            head = "start-up transient (expected)"
        else:
            head = "tracking as expected"
        message = (f"{head}: P(|E - E_nom| > {limit:g} degC) = {100 * spread:.2f} %, {share} "
                   f"({word} the {100 * limit_pct:g} % limit); E_nom = {nominal:.2f} degC")
        return Status(level, "uq_monitor: tracking error", message,
                      key_values(tick=int(row["tick"]), mean=row["error_mean"], std=row["error_std"],
                                 ci95_lo=row["error_ci95_lo"], ci95_hi=row["error_ci95_hi"],
                                 p_exceeds=row["p_error_exceeds"], nominal=nominal, p_spread_exceeds=spread,
                                 live_off_nominal=off, live_window=TRACKING_WINDOW,
                                 live_error=row["live_error"], live_error_cdf=row["live_error_cdf"]))

    def raise_frame_problem(self, message: str, tick: int):
        self.frame_problem = (tick + self.p["problem_hold_ticks"], message)

    def raise_controller_problem(self, message: str, tick: int):
        self.ctl_problem = (tick + self.p["problem_hold_ticks"], message)

    @staticmethod
    def _held(problem, tick: int, ok_message: str):
        if problem is not None and tick <= problem[0]:
            return WARN, problem[1]
        return OK, ok_message

    def statuses(self, row, tick: int, counts: dict, latencies=None, work_ms=None, noise=None,
                 evaluator: str = "") -> list[Status]:
        """The statuses at ``tick`` (the twin's latest); ``row`` = the latest status row or None;
        ``noise`` = the noise check's ``Verdict`` (``noise_check``) or None; ``evaluator`` = what
        computes the twin's tick (``DistributionalTwin.evaluator``, beside the latencies).
        ``latencies`` / ``work_ms`` (ms per tick): their percentiles go into the laser-power status's
        values when given (None: left out; they set no level or message, so :meth:`should_publish`
        decides the same without them, and the node computes them -- ~0.4 ms each on a 1000-tick
        window -- only for a message it publishes)."""
        p = self.p
        out = []
        if row is not None:
            out.append(self._tracking(row))
            width = row["power_ci95_hi"] - row["power_ci95_lo"]
            level, limit, word = _grade(width, p["power_interval_warn"], p["power_interval_error"])
            out.append(Status(
                level, "uq_monitor: laser power",
                f"95 % interval of the laser power is {width:.3f} W wide ({word} the {limit:g} W limit)",
                key_values(tick=int(row["tick"]), mean=row["power_mean"], std=row["power_std"],
                           ci95_lo=row["power_ci95_lo"], ci95_hi=row["power_ci95_hi"],
                           **({} if latencies is None else
                              {"latency_ms_p50": _percentile(latencies, 50), "latency_ms_p99": _percentile(latencies, 99),
                               "work_ms_p99": _percentile(work_ms or (), 99)}),
                           tracked_sources=int(row["tracked_sources"]), evaluator=evaluator)))
        c = counts
        level, message = self._held(self.frame_problem, tick, "frames good")
        out.append(Status(level, "uq_monitor: camera frames", message, key_values(
            ticks=c["ticks"], bad_frames=c["bad_frames"], duplicate_frames=c["duplicate_frames"],
            out_of_order_frames=c["out_of_order_frames"], missed_ticks=c["missed_ticks"],
            frame_outages=c["frame_outages"])))
        level, message = self._held(self.ctl_problem, tick, "controller messages good")
        out.append(Status(level, "uq_monitor: controller messages", message, key_values(
            bad_measurements=c["bad_measurements"], missing_measurements=c["missing_measurements"],
            bad_powers=c["bad_powers"], missing_powers=c["missing_powers"],
            stale_messages=c["stale_controller_messages"])))
        if noise is not None:
            out.append(Status(noise.level, "uq_monitor: measurement noise", noise.message, key_values(**dict(noise.values))))
        return out

    def should_publish(self, statuses, periodic: bool = False) -> bool:
        """Publish when a status's level or message class (the text before a ':') changed, and
        on every periodic call."""
        state = tuple((s.name, s.level, s.message.split(":")[0]) for s in statuses)
        if not periodic and state == self._state:
            return False
        self._state = state
        return True
