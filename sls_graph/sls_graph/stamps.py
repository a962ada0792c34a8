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


# -- stamp sanity ------------------------------------------------------------------------------
#: A stamp may lie this far (ns) off the tick grid k * dt: the graph's stamps are exact integer
#: nanoseconds (``stamp_of_tick``), 1 ms leaves room for a tool that stamps from float seconds and
#: is below half of every MLX90640 period (>= 15.6 ms).
GRID_TOLERANCE_NS = 1_000_000
#: A stamp may lead the reference time (the node's sim clock) by at most this many control periods:
#: in lockstep a frame or command for tick k can arrive before the node's /clock shows t_k, never
#: before it shows t_(k-1).
FUTURE_TOLERANCE_TICKS = 1
#: Without a sim clock (before the first /clock message, or with use_sim_time off), the reference is
#: the latest accepted stamp and a stamp may lead it by at most this many periods: frames do go
#: missing, so a gap is not a fault, but beyond this bound it is (a stamp fault, not missed frames).
MAX_STAMP_JUMP_TICKS = 256


def stamp_problem(stamp_ns: int, dt_ns: int, clock_ns: int | None, last_ns: int | None) -> str | None:
    """Why ``stamp_ns`` is implausible, or None if it may be used.

    The rule (every consumer of frames and commands applies it before anything else):

    * negative stamps are rejected;
    * a stamp more than ``GRID_TOLERANCE_NS`` off the tick grid k * dt is rejected;
    * with a sim clock (``clock_ns`` not None: the node's /clock-driven time, ROS's 0 = "not yet
      set" is passed as None), a stamp beyond ``clock_ns + FUTURE_TOLERANCE_TICKS * dt`` is
      rejected ("future stamp");
    * without one, a stamp beyond ``last_ns + MAX_STAMP_JUMP_TICKS * dt`` (``last_ns`` = the
      latest accepted stamp) is rejected; with neither reference, nothing more is checked.

    A rejected stamp must never become the consumer's latest accepted stamp. Older or equal stamps
    are not this function's business (duplicates and out-of-order frames have their own handling).
    """
    stamp_ns, dt_ns = int(stamp_ns), int(dt_ns)
    if stamp_ns < 0:
        return f"negative stamp {stamp_ns * 1e-9:.9g} s"
    rest = stamp_ns % dt_ns
    off = min(rest, dt_ns - rest)   # distance to the nearest k * dt, exact integer arithmetic
    if off > GRID_TOLERANCE_NS:
        return (f"stamp {stamp_ns * 1e-9:.9g} s is {off * 1e-6:.3f} ms off the tick grid "
                f"(k * {dt_ns * 1e-9:g} s, tolerance {GRID_TOLERANCE_NS * 1e-6:g} ms)")
    if clock_ns is not None:
        limit = int(clock_ns) + FUTURE_TOLERANCE_TICKS * dt_ns
        if stamp_ns > limit:
            return (f"future stamp {stamp_ns * 1e-9:.9g} s: sim time is {int(clock_ns) * 1e-9:.9g} s "
                    f"(at most {FUTURE_TOLERANCE_TICKS} control period ahead accepted)")
    elif last_ns is not None:
        limit = int(last_ns) + MAX_STAMP_JUMP_TICKS * dt_ns
        if stamp_ns > limit:
            return (f"stamp {stamp_ns * 1e-9:.9g} s jumps {(stamp_ns - int(last_ns)) / dt_ns:.6g} periods past the "
                    f"latest accepted {int(last_ns) * 1e-9:.9g} s (no sim clock yet; at most "
                    f"{MAX_STAMP_JUMP_TICKS} accepted)")
    return None


def sim_clock_ns(node) -> int | None:
    """The node's /clock-driven time (ns), or None if it has none yet: use_sim_time is off, or no
    /clock message has set it (ROS time 0 means "not set")."""
    clock = node.get_clock()
    if not getattr(clock, "ros_time_is_active", False):
        return None
    ns = clock.now().nanoseconds
    return ns if ns > 0 else None
