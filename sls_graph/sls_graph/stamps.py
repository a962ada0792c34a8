"""Stamps and ticks. Pure Python, no ROS.

Tick k happens at sim time t_k = k * dt (dt = 1 / control_rate_hz, an MLX90640 rate, so dt is a
power of two and every t_k is an exact number of nanoseconds). Every per-tick message carries t_k
as its header stamp; a stamp maps back to tick round(stamp / dt) = round(stamp * rate)."""
from __future__ import annotations

NS_PER_S = 1_000_000_000


def stamp_to_ns(stamp) -> int:
    """A ``builtin_interfaces/Time`` (anything with ``sec`` and ``nanosec``) as integer ns."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int, msg_stamp):
    """Write ``ns`` into ``msg_stamp`` (``sec``, ``nanosec``) and return it."""
    msg_stamp.sec, msg_stamp.nanosec = divmod(int(ns), NS_PER_S)
    return msg_stamp


def period_ns(dt: float) -> int:
    """The control period ``dt`` (s) in integer nanoseconds."""
    return int(round(dt * NS_PER_S))


def stamp_of_tick(tick: int, dt: float) -> int:
    """The stamp (ns) of tick ``tick``: k * dt."""
    return int(tick) * period_ns(dt)


def tick_of_stamp(ns: int, dt: float) -> int:
    """The tick a stamp (ns) belongs to: round(stamp / dt)."""
    return int(round(ns / period_ns(dt)))
