"""A tick's predicted distributions as the numbers the ``/sls/uq/*`` wire format carries.

No published number is ever NaN or infinite: a non-finite value is replaced (0, or -1 for a cdf
and an error estimate; 0 skewness and Pearson kurtosis 3 for a point mass) and, where the wire
format says so, reported so that the tick gets the NONFINITE_OUTPUT flag. Pure numpy, no ROS."""
from __future__ import annotations

import math

import numpy as np
from scipy import special

from sls_graph import uq_wire as W

from ..core.cos import CosDist
from ..core.result import ClippedDist, NormalDist, check_quantile_levels


class Finite:
    """Replaces non-finite values and remembers whether any counted one was replaced."""

    def __init__(self):
        self.replaced = False

    def __call__(self, value, replacement=0.0, counted=True) -> float:
        v = float(value)
        if math.isfinite(v):
            return v
        if counted:
            self.replaced = True
        return replacement


#: a levels array (its shape and bytes) -> (the levels checked, contiguous 1-D; the standard
#: normal's quantiles there), for :func:`quantiles`
_LEVELS: dict = {}


def quantiles(d, levels) -> np.ndarray:
    """``d.quantile(levels)`` as a float array. A normal law (the exact method's Gaussian forms),
    or one clipped (the loop's power), from the standard normal's quantiles at ``levels``
    computed once; a COS law (Gaussian + uniform forms), or one clipped, from the levels checked
    once (``CosDist.quantiles_checked``): the same operations as ``NormalDist`` / ``CosDist`` /
    ``ClippedDist.quantile`` on them, so the same bits, without re-checking (and for a normal
    law re-inverting) the levels every tick."""
    t = type(d)
    base = d.base if t is ClippedDist else d
    tb = type(base)
    if tb is not NormalDist and tb is not CosDist:
        return np.atleast_1d(np.asarray(d.quantile(levels), dtype=float))
    key = (levels.shape, levels.tobytes())
    got = _LEVELS.get(key)
    if got is None:
        if len(_LEVELS) >= 16:
            _LEVELS.clear()
        checked = check_quantile_levels(levels)
        got = _LEVELS[key] = (np.ascontiguousarray(checked.reshape(-1)), special.ndtri(checked))
    if tb is CosDist:
        if levels.ndim != 1:
            return np.atleast_1d(np.asarray(d.quantile(levels), dtype=float))
        q = base.quantiles_checked(got[0])
    else:
        q = base.mu + base.sigma * got[1]
    return q if t is tb else np.minimum(np.maximum(q, d.lo), d.hi)


def summarize(d, levels, truncation_bound, finite: Finite) -> dict:
    """Statistics of the result ``d`` keyed as ``uq_wire.DIST_STATS``, plus 'quantiles' (at
    ``levels[:-2]``), 'ci95' (at ``levels[-2:]``, 0.025 and 0.975) and 'dist' (``d``)."""
    qs = quantiles(d, np.asarray(levels, dtype=float))
    info = getattr(d, "info", {}) or {}
    est = d.error_estimate
    ql = qs.tolist()
    mean, std, skew, kurt, mode = (float(d.mean()), float(d.std()), float(d.skewness()), float(d.kurtosis()),
                                   float(d.mode()))
    lo, hi = float(info.get("clip_mass_lo", 0.0)), float(info.get("clip_mass_hi", 0.0))
    est = -1.0 if est is None else float(est)
    trunc = float(truncation_bound)
    if not all(map(math.isfinite, (mean, std, skew, kurt, mode, lo, hi, est, trunc, *ql))):
        # (the rare case: each value through ``finite``; all finite, the values as they are)
        mean, std, skew, kurt, mode = (finite(mean), finite(std), finite(skew, 0.0, counted=False),
                                       finite(kurt, 3.0, counted=False), finite(mode))
        lo, hi, est, trunc = finite(lo), finite(hi), finite(est, -1.0), finite(trunc)
        ql = [finite(q) for q in ql]
    return {
        "mean": mean, "std": std, "skewness": skew, "kurtosis": kurt, "mode": mode,
        "mass_lower": lo, "mass_upper": hi, "error_estimate": est, "truncation_bound": trunc,
        "quantiles": ql[:-2], "ci95": (ql[-2], ql[-1]), "dist": d,
    }


def exceedance(d, limit: float) -> float:
    """P(|E| > limit) for the error distribution ``d``, clipped to [0, 1]."""
    p = float(d.cdf_left(-limit)) + 1.0 - float(d.cdf(limit)) if hasattr(d, "cdf_left") else \
        float(d.cdf(-limit)) + 1.0 - float(d.cdf(limit))
    return min(max(p, 0.0), 1.0)


def status_row(rec, setpoint: float) -> dict:
    """The status of tick ``rec`` (a ``ticks.Tick`` with its summaries ``err``/``pw``), keyed as
    ``uq_wire.STATUS_FIELDS``; a non-finite cdf of a live value sets NONFINITE_OUTPUT on ``rec``."""
    finite = Finite()
    err_d, pw_d = rec.err["dist"], rec.pw["dist"]
    if rec.measured is not None and math.isfinite(rec.measured):
        live_error = setpoint - rec.measured
        live_error_cdf = finite(err_d.cdf(live_error), -1.0)
    else:
        live_error, live_error_cdf = 0.0, -1.0
    if rec.power is not None and math.isfinite(rec.power):
        live_power = rec.power
        live_power_cdf = finite(pw_d.cdf(live_power), -1.0)
    else:
        live_power, live_power_cdf = 0.0, -1.0
    if finite.replaced:
        rec.flags |= W.NONFINITE_OUTPUT
    e, p = rec.err, rec.pw
    sec, nsec = divmod(rec.stamp, 1_000_000_000)
    return {"tick": rec.tick, "stamp_sec": sec, "stamp_nanosec": nsec, "flags": rec.flags,
            "missed_ticks": rec.missed,
            "error_mean": e["mean"], "error_std": e["std"], "error_skewness": e["skewness"],
            "error_kurtosis": e["kurtosis"], "error_mode": e["mode"],
            "error_ci95_lo": e["ci95"][0], "error_ci95_hi": e["ci95"][1],
            "power_mean": p["mean"], "power_std": p["std"], "power_skewness": p["skewness"],
            "power_kurtosis": p["kurtosis"], "power_mode": p["mode"],
            "power_ci95_lo": p["ci95"][0], "power_ci95_hi": p["ci95"][1],
            "live_error": finite(live_error, counted=False), "live_error_cdf": live_error_cdf,
            "live_power": finite(live_power, counted=False), "live_power_cdf": live_power_cdf,
            "p_error_exceeds": e["p_exceeds"], "latency_ms": rec.latency_ms,
            "truncation_bound_error": e["truncation_bound"], "truncation_bound_power": p["truncation_bound"],
            "error_estimate_error": e["error_estimate"], "error_estimate_power": p["error_estimate"],
            "tracked_sources": rec.tracked_sources,
            "innovation": 0.0 if rec.innovation is None else finite(rec.innovation, counted=False),
            "innovation_pit": rec.innovation_pit, "noise_check": rec.noise_score}


def finite_row(row: dict) -> dict:
    """``row`` with every non-finite value replaced by 0 (what goes on the wire)."""
    finite = Finite()
    return {k: finite(v) for k, v in row.items()}
