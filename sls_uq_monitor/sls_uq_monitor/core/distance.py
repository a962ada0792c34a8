"""The 1-Wasserstein distance between results or sample sets (:func:`wasserstein`)."""
from __future__ import annotations

import numpy as np
from scipy import stats

from .result import DiracMixture, Distribution, PointMass, SampleDist


def as_distribution(x):
    if isinstance(x, Distribution):
        return x
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 1 or arr.size < 1:
        raise ValueError("wasserstein: a sample set must be a non-empty 1-D array")
    if not np.all(np.isfinite(arr)):
        raise ValueError("wasserstein: samples must be finite")
    return SampleDist(arr)


def wasserstein(p, q, grid_points=65537):
    """1-Wasserstein distance between two results (or 1-D sample arrays).

    Discrete vs discrete (atoms, samples): exact, via ``scipy.stats.wasserstein_distance`` with
    weights. Otherwise W1 = integral |F_p - F_q| dx on a fine grid over both supports that also
    contains every jump point; on each cell step parts are exact and continuous parts linear.
    """
    P = as_distribution(p)
    Q = as_distribution(q)

    def atoms(D):
        if isinstance(D, SampleDist):
            return D.samples, None
        if isinstance(D, (DiracMixture, PointMass)):
            return D.atoms()
        return None

    ap, aq = atoms(P), atoms(Q)
    if ap is not None and aq is not None:
        return float(stats.wasserstein_distance(ap[0], aq[0], ap[1], aq[1]))
    lo = min(P.bounds()[0], Q.bounds()[0])
    hi = max(P.bounds()[1], Q.bounds()[1])
    if not hi > lo:
        return 0.0
    g = np.linspace(lo, hi, grid_points)
    jumps = np.concatenate((np.asarray(P.jumps(), float), np.asarray(Q.jumps(), float)))
    if jumps.size:
        g = np.unique(np.concatenate((g, jumps[(jumps >= lo) & (jumps <= hi)])))
    d0 = np.asarray(P.cdf(g[:-1]), float) - np.asarray(Q.cdf(g[:-1]), float)
    d1 = np.asarray(P.cdf_left(g[1:]), float) - np.asarray(Q.cdf_left(g[1:]), float)
    h = np.diff(g)
    a0, a1 = np.abs(d0), np.abs(d1)
    same = (d0 * d1) >= 0
    with np.errstate(invalid="ignore", divide="ignore"):
        cross = (d0 * d0 + d1 * d1) / (2 * (a0 + a1))
    val = np.where(same, 0.5 * (a0 + a1), np.where(a0 + a1 > 0, cross, 0.0))
    return float(np.sum(val * h))
