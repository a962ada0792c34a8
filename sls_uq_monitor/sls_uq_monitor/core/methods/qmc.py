"""The ``qmc`` evaluator: randomised quasi-Monte Carlo over the few sources a value depends on.

For a nonlinear function of a few sources (a calibration equation, a sensor conversion) the exact
method's statistical linearisation is biased and plain Monte Carlo converges as m^-1/2. Here the
value's expression graph is replayed -- every node exactly as written, like ``mc`` -- on
``replicates`` independent Owen-scrambled Sobol point sets of ``points`` points each in the unit
cube of the graph's sources, each coordinate mapped to its source by the source's quantile
function. The result is the empirical distribution of all ``replicates * points`` outputs
(equally weighted nodes).

Why it is better than MC: for a smooth function of d sources the scrambled net's error falls like
m^-1/2-1/(2d) or faster (much faster when a few sources dominate), against MC's m^-1/2; the
sources are given the Sobol coordinates in decreasing order of their linear sensitivity (the
affine form's coefficient), since the first coordinates are the most uniform.

The error estimate is computed, not assumed: every scrambled set is an unbiased estimate of the
output's cdf F (each point is uniform in the cube), so the pooled cdf's error at x has standard
deviation s(x) / sqrt(R), s(x) the spread of the R replicates' cdfs at x; the estimated W1 error
is sqrt(2/pi) * integral s(x) / sqrt(R) dx (the mean absolute value of a centred normal error),
summed over quantiles of the pooled sample.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import special
from scipy.stats import qmc as _scipy_qmc

from .. import mc as _mc
from ..graph import topological
from ..result import Provenance, SampleDist, stamp
from . import Method, MethodOptions, register

#: scipy's Sobol generator supports this many dimensions (direction numbers of Joe & Kuo).
MAX_SOURCES = 21201
_U_LO, _U_HI = 2.0 ** -60, 1.0 - 2.0 ** -53     # keep quantile maps finite at the cube's faces


def _check_pow2(value, what, lo, hi):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or \
            not lo <= value <= hi or value & (value - 1):
        raise ValueError(f"evaluate: {what} must be a power of two in {lo}..{hi}, got {what}={value!r}")
    return int(value)


@dataclass(frozen=True)
class QmcOptions(MethodOptions):
    """``points``: Sobol points per randomisation (a power of two, 2**4..2**22); ``replicates``:
    independent scramblings (2..1024; their spread gives the error estimate); ``seed``: of the
    scramblings."""
    points: int = 2 ** 16
    replicates: int = 16
    seed: int = 0

    def __post_init__(self):
        object.__setattr__(self, "points", _check_pow2(self.points, "points", 2 ** 4, 2 ** 22))
        r = self.replicates
        if isinstance(r, bool) or not isinstance(r, (int, np.integer)) or not 2 <= r <= 1024:
            raise ValueError(f"evaluate: replicates must be an integer in 2..1024, got replicates={r!r}")
        object.__setattr__(self, "replicates", int(r))


def graph_sources(x):
    """The source nodes of ``x``'s expression graph (one per independent source), ordered by
    decreasing |linear coefficient| of ``x`` on them (ties: graph order)."""
    order, _ = topological([x])
    nodes = [n for n in order if n._op == "src"]
    _, coef = x.coefficients()
    weight = [abs(coef.get(int(n.source_ids()[0]), 0.0)) if n.source_ids().size else 0.0 for n in nodes]
    return [nodes[i] for i in sorted(range(len(nodes)), key=lambda i: -weight[i])]


def _source_values(src, u):
    """The source's natural-unit values at the cube coordinates ``u`` (its quantile function)."""
    if src.sigma == 0.0:
        return np.full(u.shape, float(src.mu))
    if getattr(src, "kind", None) == "uniform":
        z = math.sqrt(3.0) * (2.0 * u - 1.0)
    else:
        z = src.ppf_z(special.ndtri(u))
    return src.mu + src.sigma * z


def replay(x, nodes, u):
    """``x`` evaluated at the points ``u`` (shape (n, len(nodes))): column j feeds ``nodes[j]``."""
    order, consumers = topological([x])
    col = {id(nd): j for j, nd in enumerate(nodes)}
    remaining = dict(consumers)
    vals = {}
    tp = type(x)
    with np.errstate(all="ignore"):
        for node in order:
            if node._op == "src":
                vals[id(node)] = _source_values(node._args[0], u[:, col[id(node)]])
            else:
                vals[id(node)] = _mc._apply(node, vals, u.shape[0], None)
            for arg in node._args:
                if type(arg) is tp:
                    k = id(arg)
                    remaining[k] -= 1
                    if remaining[k] == 0 and arg is not x:
                        vals.pop(k, None)
    return np.broadcast_to(np.asarray(vals[id(x)], dtype=float), (u.shape[0],))


def w1_error_estimate(replicate_samples, pooled=None, grid_points=8193):
    """sqrt(2/pi) * integral sd_r(F_r(x)) / sqrt(R) dx (module docstring): the expected W1 error
    of the pooled distribution of R independent unbiased replicates. The integrand is smooth, so
    it is summed on ``grid_points`` quantiles of the pooled sample (midpoint rule), not on every
    point."""
    R = len(replicate_samples)
    if pooled is None:
        pooled = np.sort(np.concatenate(replicate_samples))
    g = pooled[np.linspace(0, pooled.size - 1, grid_points).round().astype(np.int64)]
    mid = 0.5 * (g[:-1] + g[1:])
    s1 = np.zeros(mid.size)
    s2 = np.zeros(mid.size)
    for s in replicate_samples:
        F = np.searchsorted(np.sort(s), mid, side="right") / s.size
        s1 += F
        s2 += F * F
    var = np.maximum(s2 - s1 * s1 / R, 0.0) / (R - 1)
    return float(math.sqrt(2.0 / math.pi) * np.sum(np.sqrt(var / R) * np.diff(g)))


def evaluate(x, options: QmcOptions):
    nodes = graph_sources(x)
    d = len(nodes)
    if d > MAX_SOURCES:
        raise ValueError(f"evaluate: method 'qmc' supports at most {MAX_SOURCES} sources (Sobol "
                         f"dimensions); this value depends on {d}")
    n, R = options.points, options.replicates
    m = n.bit_length() - 1
    reps = []
    for r in range(R):
        rng = np.random.default_rng([options.seed, r])
        u = _scipy_qmc.Sobol(d, scramble=True, seed=rng).random_base2(m) if d else np.empty((n, 0))
        y = replay(x, nodes, np.clip(u, _U_LO, _U_HI))
        bad = int(np.count_nonzero(~np.isfinite(y)))
        if bad:
            raise ValueError(f"evaluate: method 'qmc': the value is not finite at {bad} of {n} points "
                             "(e.g. the log or the quotient of an argument that can reach 0 or below)")
        reps.append(y)
    dist = SampleDist(np.concatenate(reps))
    err = w1_error_estimate(reps, dist.samples)
    return stamp(dist, Provenance("qmc", "qmc", options, err,
                                  info={"points": n, "replicates": R, "sources": d,
                                        "evaluations": n * R, "seed": options.seed}))


register(Method("qmc", QmcOptions, evaluate, rank=3,
                summary="randomised quasi-Monte Carlo (scrambled Sobol) over the value's few sources, "
                        "error from independent scramblings"))
