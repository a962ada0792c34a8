"""Tick bookkeeping of the uq_monitor. Pure Python, no ROS.

A tick is each new camera frame stamp; tick k = round(stamp / dt). A frame with a stamp equal to
the last one (re-sent) or older (out of order) opens no tick: it is counted and its flag is
carried to the next tick's status. If the new tick is more than one after the twin's, the ticks
in between were missed. Each tick then waits (``pending``, oldest first, at most
``MAX_PENDING_TICKS``) for the controller's measured temperature and power of its stamp, which may
come after the next frame; messages that come before their frame wait in ``early``.

Stamps are checked first (``sls_graph.stamps.stamp_problem``, against the monitor's sim time, or
the latest frame stamp before the first /clock message): an implausible frame or controller
message is rejected (``reject``: counted in ``bad_stamps``, flag BAD_STAMP on the next tick) and
never becomes ``last_stamp`` nor an ``early`` entry. A gap the sim clock confirms but that is longer
than ``MAX_CATCHUP_TICKS`` is a stamp fault too: the tick is kept, flagged BAD_STAMP and
MISSED_FRAMES, and the twin catches up at most that many ticks (``align`` returns the count to run).
"""
from __future__ import annotations

import math
import time

from sls_graph import uq_wire as W
from sls_graph.stamps import MAX_STAMP_JUMP_TICKS

#: At most this many ticks wait for their controller messages; older ones are published without.
MAX_PENDING_TICKS = 8
#: At most this many stamps of controller messages that came before their frame are kept.
MAX_EARLY_STAMPS = 64
#: At most this many missed ticks are run through the twin before a new tick (each costs a twin
#: step); a longer gap is a stamp fault, not a run of missed frames.
MAX_CATCHUP_TICKS = MAX_STAMP_JUMP_TICKS

COUNTERS = ("ticks", "bad_frames", "duplicate_frames", "out_of_order_frames", "missed_ticks", "frame_outages",
            "bad_measurements", "missing_measurements", "bad_powers", "missing_powers",
            "stale_controller_messages", "nonfinite_outputs", "bad_stamps")


class Tick:
    """Per-tick record: predictions, then the live controller messages, then the status."""
    __slots__ = ("tick", "stamp", "flags", "missed", "err", "pw", "latency_ms", "measured", "power",
                 "bad_frame", "born", "pub_error", "pub_power", "tracked_sources", "innovation",
                 "innovation_pit", "noise_score")

    def __init__(self, tick, stamp):
        self.tick = tick
        self.stamp = stamp
        self.flags = 0
        self.missed = 0
        self.measured = None
        self.power = None
        self.bad_frame = False
        self.born = time.monotonic()
        self.innovation = None    # measured minus the model's prediction (noise_check), set at the status
        self.innovation_pit = -1.0
        self.noise_score = 0.0

    def complete(self) -> bool:
        """Has the controller's answer (a bad frame gets no measured temperature by design)."""
        return self.power is not None and (self.measured is not None or self.bad_frame)


class TickBook:
    """The ticks between a frame's arrival and their status; the counters of ``COUNTERS``."""

    def __init__(self, dt_ns: int):
        self.dt_ns = dt_ns
        self.last_stamp = None
        # ticks whose status waits for the controller's messages, oldest first (a frame k+1 can
        # arrive before the answer to frame k: the status of k must still get its live values)
        self.pending: dict[int, Tick] = {}
        self.early: dict[int, dict] = {}        # controller messages that arrived before their frame
        self.carry_flags = 0                     # duplicate/out-of-order frames -> next tick's status
        self.counts = dict.fromkeys(COUNTERS, 0)

    # -- stamps
    def reject(self, what: str, stamp: int, problem: str) -> str:
        """Count a frame or controller message (``what``) with an implausible stamp and flag the next
        tick; returns the text to report. The stamp is not remembered anywhere."""
        self.counts["bad_stamps"] += 1
        self.carry_flags |= W.BAD_STAMP
        return f"{what} rejected: {problem}"

    # -- frames
    def old_frame(self, stamp: int) -> str | None:
        """For a frame not newer than the last one: count it, carry its flag to the next tick and
        return what it is ("duplicated frame (...)"); None for a new frame."""
        if self.last_stamp is None or stamp > self.last_stamp:
            return None
        dup = stamp == self.last_stamp
        self.counts["duplicate_frames" if dup else "out_of_order_frames"] += 1
        self.carry_flags |= W.DUPLICATE_FRAME if dup else W.OUT_OF_ORDER_FRAME
        return (f"duplicated frame (stamp {stamp * 1e-9:.3f} s re-sent)" if dup else
                f"out-of-order frame (stamp {stamp * 1e-9:.3f} s after {self.last_stamp * 1e-9:.3f} s)")

    def accept_frame(self, stamp: int) -> int:
        """A new frame's stamp becomes the last one; returns its tick."""
        self.last_stamp = stamp
        return int(round(stamp / self.dt_ns))

    def full(self, limit: int = MAX_PENDING_TICKS) -> bool:
        return len(self.pending) >= limit

    def oldest(self) -> Tick | None:
        return next(iter(self.pending.values()), None)

    def new_tick(self, tick: int, stamp: int) -> Tick:
        rec = Tick(tick, stamp)
        rec.flags |= self.carry_flags
        self.carry_flags = 0
        return rec

    def mark_bad_frame(self, rec: Tick):
        rec.flags |= W.BAD_FRAME
        rec.bad_frame = True
        self.counts["bad_frames"] += 1

    def align(self, rec: Tick, twin_tick: int) -> int:
        """Put ``rec`` at or after the twin's next tick; returns how many missed ticks the twin must
        run before it: the ticks missed, at most ``MAX_CATCHUP_TICKS`` (a longer gap also sets
        BAD_STAMP; the caller then moves the twin's tick counter up to ``rec.tick``)."""
        if rec.tick < twin_tick:
            # stamp newer than the last one but rounding to an already advanced tick
            rec.tick = twin_tick
        missed = rec.tick - twin_tick
        if missed > 0:
            rec.flags |= W.MISSED_FRAMES
            rec.missed = missed
            self.counts["missed_ticks"] += missed
        if missed > MAX_CATCHUP_TICKS:
            rec.flags |= W.BAD_STAMP
            self.counts["bad_stamps"] += 1
            return MAX_CATCHUP_TICKS
        return missed

    def add(self, rec: Tick) -> list[tuple[str, float]]:
        """Start waiting for ``rec``'s controller messages; returns those that came early."""
        self.counts["ticks"] += 1
        self.pending[rec.stamp] = rec
        early = self.early.pop(rec.stamp, None)
        return list(early.items()) if early else []

    def drop_early_before(self, stamp: int):
        """Forget early messages of stamps up to ``stamp`` (their frame will not come)."""
        self.early = {s: e for s, e in self.early.items() if s > stamp}

    # -- controller messages
    def controller_msg(self, stamp: int, kind: str, value: float) -> tuple[str, Tick | None]:
        """Where a controller message (kind 'measured' or 'power') goes: ("attach", tick),
        ("repeated", tick), ("old", newest pending tick or None) or ("early", None)."""
        rec = self.pending.get(stamp)
        if rec is not None:
            return ("repeated" if getattr(rec, kind) is not None else "attach"), rec
        if self.last_stamp is not None and stamp <= self.last_stamp:
            return "old", next(reversed(self.pending.values()), None)
        if len(self.early) < MAX_EARLY_STAMPS:
            self.early.setdefault(stamp, {})[kind] = value
        return "early", None

    def stale(self, rec: Tick | None):
        """Count an ignored controller message; flag ``rec`` (or the next tick without one)."""
        self.counts["stale_controller_messages"] += 1
        if rec is not None and rec.born is not None:
            rec.flags |= W.STALE_CONTROLLER_MESSAGE
        else:
            self.carry_flags |= W.STALE_CONTROLLER_MESSAGE

    def attach(self, rec: Tick, kind: str, value: float) -> str | None:
        """Store a controller value on its tick; a non-finite one is flagged, counted, stored as
        NaN and described by the returned text."""
        text = None
        if not math.isfinite(value):
            if kind == "measured":
                rec.flags |= W.BAD_MEASUREMENT
                self.counts["bad_measurements"] += 1
                text = f"non-finite measured temperature for tick {rec.tick}"
            else:
                rec.flags |= W.BAD_POWER
                self.counts["bad_powers"] += 1
                text = f"power command without a finite effort[0] for tick {rec.tick}"
            value = math.nan
        setattr(rec, kind, value)
        return text

    # -- status
    def next_complete(self) -> Tick | None:
        """The oldest pending tick if it has its controller messages (statuses go in tick order)."""
        rec = self.oldest()
        return rec if rec is not None and rec.complete() else None

    def next_timed_out(self, timeout: float) -> Tick | None:
        """The oldest pending tick if it waited more than ``timeout`` wall seconds."""
        rec = self.oldest()
        return rec if rec is not None and time.monotonic() - rec.born > timeout else None

    def close(self, rec: Tick) -> str | None:
        """Stop waiting for ``rec``: flag what did not come; returns the controller problem to
        report, if any."""
        if self.pending.get(rec.stamp) is rec:
            del self.pending[rec.stamp]
        problem = None
        if rec.measured is None:
            rec.flags |= W.NO_MEASUREMENT
            if not rec.bad_frame:   # a bad frame gets no measurement from the controller by design
                self.counts["missing_measurements"] += 1
                problem = f"no measured temperature from the controller for tick {rec.tick}"
        if rec.power is None:
            rec.flags |= W.NO_POWER
            self.counts["missing_powers"] += 1
            problem = f"no power command from the controller for tick {rec.tick}"
        return problem
