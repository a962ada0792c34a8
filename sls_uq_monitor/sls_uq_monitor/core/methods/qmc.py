"""The ``qmc`` evaluator: randomised quasi-Monte Carlo over the few sources a value depends on.

For a nonlinear function of a few sources (a calibration equation, a sensor conversion) the exact
method's statistical linearisation is biased and plain Monte Carlo converges as m^-1/2. Here the
value's expression graph is replayed -- every node exactly as written, like ``mc`` -- at points of
the unit cube of its d sources, each coordinate mapped to its source by the source's quantile
function; the sources get the coordinates in decreasing order of their linear sensitivity (the
affine form's coefficient), the most sensitive first.

**Smoothed estimator** (the most sensitive source is bounded, e.g. a uniform, and the graph has no
clip or abs, whose kinks and point masses a linear interpolation would smear): that source is
integrated along a grid instead of sampled. For each of ``points`` Owen-scrambled Sobol points of
the other d - 1 sources the value is evaluated at ``nodes + 1`` equally spaced levels u_k = k/K of
the first source's cdf, and between two levels it is taken as linear in u: the conditional law is
a mixture of K uniform cells [y_k, y_k+1] of mass 1/K each (a flat cell is a point mass). The
result is the mixture of all cells over all points and ``replicates`` independent scramblings
(:class:`CellMixture`: exact cdf, quantile and moments of that mixture). Integrating one source
out makes the cdf a continuous function of the others, so the scrambled net's error falls about
as m^-1 instead of the indicator's m^-1/2 (measured on the FLIR calibration: the error estimate
falls 4x per 4x points; MC: 2x).
**Plain estimator** (otherwise): the empirical distribution of the values at
``points * 2^floor(log2(nodes + 1))`` scrambled Sobol points in all d sources per randomisation
(about the same budget).

**Error estimate** (W1, computed): every scrambled set is an unbiased estimate of its cdf (each
point is uniform in the cube), so the pooled cdf's error at x has standard deviation
s(x) / sqrt(R), s(x) the spread of the R replicates' cdfs at x; the random part of the estimate
is sqrt(2/pi) * integral s(x) / sqrt(R) dx (the mean absolute value of a centred normal error).
The smoothed estimator adds the bias of the linear interpolation between levels, O(K^-2): the W1
between the results with K and K/2 cells (every other level, same evaluations) divided by 3.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import special
from scipy.stats import qmc as _scipy_qmc

from .. import mc as _mc
from ..graph import topological
from ..result import Distribution, Provenance, SampleDist, check_quantile_levels, stamp
from . import Method, MethodOptions, register

#: scipy's Sobol generator supports this many dimensions (direction numbers of Joe & Kuo).
MAX_SOURCES = 21201
_U_LO, _U_HI = 2.0 ** -60, 1.0 - 2.0 ** -53     # keep quantile maps finite at the cube's faces
_GRID = 8193                                      # knots of the error-estimate integrals


def _check_pow2(value, what, lo, hi):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or \
            not lo <= value <= hi or value & (value - 1):
        raise ValueError(f"evaluate: {what} must be a power of two in {lo}..{hi}, got {what}={value!r}")
    return int(value)


@dataclass(frozen=True)
class QmcOptions(MethodOptions):
    """``points``: Sobol points per randomisation (a power of two, 2**2..2**22); ``nodes``: cells K
    of the integrated source (an even number 2..1024; see the module docstring);
    ``replicates``: independent scramblings (2..1024; their spread gives the error estimate);
    ``seed``: of the scramblings."""
    points: int = 2 ** 11
    nodes: int = 32
    replicates: int = 16
    seed: int = 0

    def __post_init__(self):
        object.__setattr__(self, "points", _check_pow2(self.points, "points", 2 ** 2, 2 ** 22))
        k = self.nodes
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 2 <= k <= 1024 or k % 2:
            raise ValueError(f"evaluate: nodes must be an even integer in 2..1024, got nodes={k!r}")
        object.__setattr__(self, "nodes", int(k))
        r = self.replicates
        if isinstance(r, bool) or not isinstance(r, (int, np.integer)) or not 2 <= r <= 1024:
            raise ValueError(f"evaluate: replicates must be an integer in 2..1024, got replicates={r!r}")
        object.__setattr__(self, "replicates", int(r))


# ---- the value's sources and its replay at given points ----------------------------------------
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
    y = np.broadcast_to(np.asarray(vals[id(x)], dtype=float), (u.shape[0],))
    bad = int(np.count_nonzero(~np.isfinite(y)))
    if bad:
        raise ValueError(f"evaluate: method 'qmc': the value is not finite at {bad} of {y.size} points "
                         "(e.g. the log or the quotient of an argument that can reach 0 or below)")
    return y


#: ops with a kink or a flat part: linear interpolation across one would smear a point mass
_KINKED = ("clip",)
_KINKED_UNARY = ("absolute",)


def _smooth(x):
    """Whether ``x``'s graph has no clip / abs (the smoothed estimator's cells need a smooth map)."""
    order, _ = topological([x])
    return not any(n._op in _KINKED or (n._op == "unary" and n._args[1] in _KINKED_UNARY) for n in order)


def _sobol(d, m, seed, r):
    rng = np.random.default_rng([seed, r])
    return _scipy_qmc.Sobol(d, scramble=True, seed=rng).random_base2(m)


# ---- the mixture of uniform cells ----------------------------------------------------------------
class CellMixture(Distribution):
    """A mixture of uniform distributions on cells [lo_c, hi_c] with weights w_c and of point
    masses (cells of zero width): its cdf is piecewise linear between the cells' ends, so cdf,
    quantile and moments are exact (moments by 3-point Gauss-Legendre per cell)."""

    def __init__(self, a, b, w):
        super().__init__()
        a, b, w = (np.asarray(v, dtype=float).reshape(-1) for v in (a, b, w))
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        flat = hi <= lo
        self._lo, self._hi, self._w = lo[~flat], hi[~flat], w[~flat]
        self._atoms = np.sort(lo[flat])
        self._aw = w[flat][np.argsort(lo[flat])]
        self._acum = np.concatenate(([0.0], np.cumsum(self._aw)))
        # F_cont(x) = S(x) x - ST(x): sums of the slopes w/(hi-lo) switched on at lo, off at hi
        self._c = float(np.median(lo)) if lo.size else 0.0     # (less cancellation)
        s = self._w / (self._hi - self._lo)
        t = np.concatenate((self._lo, self._hi)) - self._c
        ss = np.concatenate((s, -s))
        o = np.argsort(t)     # (ties in any order: the slope sums agree after every tie)
        self._t, ss = t[o], ss[o]
        self._S = np.concatenate(([0.0], np.cumsum(ss)))
        self._ST = np.concatenate(([0.0], np.cumsum(ss * self._t)))
        self._total = float(self._w.sum() + self._aw.sum())
        self._knots = None

    def _cont(self, x):
        xc = np.asarray(x, dtype=float) - self._c
        k = np.searchsorted(self._t, xc, side="right")
        return np.clip(self._S[k] * xc - self._ST[k], 0.0, None), k

    def cdf(self, x):
        F, _ = self._cont(x)
        A = self._acum[np.searchsorted(self._atoms, np.asarray(x, dtype=float), side="right")]
        return np.minimum((F + A) / self._total, 1.0)

    def cdf_left(self, x):
        F, _ = self._cont(x)
        A = self._acum[np.searchsorted(self._atoms, np.asarray(x, dtype=float), side="left")]
        return np.minimum((F + A) / self._total, 1.0)

    def pdf(self, x):
        _, k = self._cont(x)
        return np.maximum(self._S[k], 0.0) / self._total

    def bounds(self):
        ends = np.concatenate((self._t + self._c, self._atoms))
        return (float(ends.min()), float(ends.max()))

    def jumps(self):
        return self._atoms

    def _cdf_knots(self):
        """(x, F) at every cell end and both sides of every atom: the cdf is linear between."""
        if self._knots is None:
            t = self._t
            Fc = np.clip(self._S[1:] * t - self._ST[1:], 0.0, None)   # continuous part at the ends
            x = t + self._c
            if self._atoms.size:
                a = self._atoms
                x = np.concatenate((x, a, a))
                Fa = self._cont(a)[0]
                Fc = np.concatenate((Fc + self._acum[np.searchsorted(a, x[:t.size], side="right")],
                                     Fa + self._acum[np.searchsorted(a, a, side="left")],
                                     Fa + self._acum[np.searchsorted(a, a, side="right")]))
                first = np.ones(x.size, dtype=np.int8)
                first[t.size:t.size + a.size] = 0         # an atom's left side first
                o = np.lexsort((first, x))
                x, Fc = x[o], Fc[o]
            self._knots = (x, np.maximum.accumulate(np.minimum(Fc / self._total, 1.0)))
        return self._knots

    def quantile(self, q):
        qa = check_quantile_levels(q)
        x, F = self._cdf_knots()
        out = np.interp(qa, F, x)
        return float(out) if np.ndim(out) == 0 else out

    def _quad(self):
        mid, half = 0.5 * (self._lo + self._hi), 0.5 * (self._hi - self._lo)
        g = math.sqrt(0.6)
        x = np.concatenate((mid - g * half, mid, mid + g * half, self._atoms))
        w = np.concatenate((self._w * (5 / 18), self._w * (8 / 18), self._w * (5 / 18), self._aw))
        return x, w / self._total


# ---- error estimates -------------------------------------------------------------------------------
def cells_cdf_on_grid(a, b, g):
    """The cdf of the equal-weight mixture of uniform cells [a_c, b_c] (a flat cell: a point
    mass) at the sorted knots ``g`` (binned slope sums: no sort of the cells)."""
    a, b = np.asarray(a, float).reshape(-1), np.asarray(b, float).reshape(-1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    flat = hi <= lo
    s = np.where(flat, 0.0, 1.0 / np.where(flat, 1.0, hi - lo))
    G = g.size
    # slope sums S(g_m) and S*t sums over the ends t <= g_m; flat cells are steps at lo
    i_lo = np.searchsorted(g, lo, side="left")
    i_hi = np.searchsorted(g, hi, side="left")
    S = np.cumsum(np.bincount(i_lo, s, G + 1) - np.bincount(i_hi, s, G + 1))[:G]
    ST = np.cumsum(np.bincount(i_lo, s * lo, G + 1) - np.bincount(i_hi, s * hi, G + 1))[:G]
    step = np.cumsum(np.bincount(np.searchsorted(g, lo[flat], side="left"), None, G + 1))[:G]
    return np.clip((S * g - ST + step) / a.size, 0.0, 1.0)


def _w1_on_grid(F1, F2, g):
    return float(np.sum(0.5 * (np.abs(F1[1:] - F2[1:]) + np.abs(F1[:-1] - F2[:-1])) * np.diff(g)))


def spread_error(cdfs, g):
    """sqrt(2/pi) * integral sd_r(F_r(x)) / sqrt(R) dx on the knots ``g`` (module docstring): the
    expected W1 error of the pooled cdf of R independent unbiased replicates ``cdfs`` (R, len(g))."""
    F = np.asarray(cdfs, dtype=float)
    R = F.shape[0]
    sd = F.std(axis=0, ddof=1) / math.sqrt(R)
    return float(math.sqrt(2.0 / math.pi) * np.sum(0.5 * (sd[1:] + sd[:-1]) * np.diff(g)))


def w1_error_estimate(replicate_samples, pooled=None, grid_points=_GRID):
    """:func:`spread_error` of R replicate sample sets (the plain estimator)."""
    if pooled is None:
        pooled = np.sort(np.concatenate(replicate_samples))
    g = pooled[np.linspace(0, pooled.size - 1, grid_points).round().astype(np.int64)]
    cdfs = [np.searchsorted(np.sort(s), g, side="right") / s.size for s in replicate_samples]
    return spread_error(cdfs, g)


# ---- the evaluator ---------------------------------------------------------------------------------
def _smoothed(x, nodes, options):
    n, K, R = options.points, options.nodes, options.replicates
    d = len(nodes)
    levels = np.linspace(0.0, 1.0, K + 1)
    cells, coarse = [], []
    for r in range(R if d > 1 else 1):      # (one source: nothing random, one set of cells)
        outer = _sobol(d - 1, n.bit_length() - 1, options.seed, r) if d > 1 else np.empty((1, 0))
        rows = outer.shape[0]
        u = np.empty((rows * (K + 1), d))
        u[:, 0] = np.tile(levels, rows)
        u[:, 1:] = np.repeat(outer, K + 1, axis=0)
        y = replay(x, nodes, np.clip(u, _U_LO, _U_HI)).reshape(rows, K + 1)
        cells.append((y[:, :-1], y[:, 1:]))
        coarse.append((y[:, :-2:2], y[:, 2::2]))     # every other level: K/2 cells

    a = np.concatenate([c[0].reshape(-1) for c in cells])
    b = np.concatenate([c[1].reshape(-1) for c in cells])
    dist = CellMixture(a, b, np.ones(a.size))
    lo, hi = dist.bounds()
    g = np.linspace(lo, hi, _GRID)
    random = spread_error([cells_cdf_on_grid(*c, g) for c in cells], g) if d > 1 else 0.0
    ca = np.concatenate([c[0].reshape(-1) for c in coarse])
    cb = np.concatenate([c[1].reshape(-1) for c in coarse])
    interp = _w1_on_grid(cells_cdf_on_grid(a, b, g), cells_cdf_on_grid(ca, cb, g), g) / 3.0
    info = {"estimator": "smoothed", "integrated_source": nodes[0]._args[0].describe(),
            "random_error": random, "interpolation_error": interp,
            "evaluations": (R * n if d > 1 else 1) * (K + 1)}
    return dist, random + interp, info


def _plain(x, nodes, options):
    n = options.points * (1 << int(math.log2(options.nodes + 1)))   # ~ the smoothed one's budget
    reps = [replay(x, nodes, np.clip(_sobol(len(nodes), n.bit_length() - 1, options.seed, r), _U_LO, _U_HI))
            for r in range(options.replicates)]
    dist = SampleDist(np.concatenate(reps))
    err = w1_error_estimate(reps, dist.samples)
    return dist, err, {"estimator": "plain", "random_error": err, "evaluations": n * options.replicates}


def evaluate(x, options: QmcOptions):
    nodes = graph_sources(x)
    d = len(nodes)
    if d > MAX_SOURCES:
        raise ValueError(f"evaluate: method 'qmc' supports at most {MAX_SOURCES} sources (Sobol "
                         f"dimensions); this value depends on {d}")
    if d and getattr(nodes[0]._args[0], "bounded", False) and _smooth(x):
        dist, err, info = _smoothed(x, nodes, options)
    elif d:
        dist, err, info = _plain(x, nodes, options)
    else:   # pragma: no cover - an uncertain value always has a source
        raise ValueError("evaluate: method 'qmc': the value depends on no source")
    info.update({"sources": d, "points": options.points, "nodes": options.nodes,
                 "replicates": options.replicates, "seed": options.seed})
    return stamp(dist, Provenance("qmc", "qmc", options, err, info=info))


register(Method("qmc", QmcOptions, evaluate, rank=3,
                summary="randomised quasi-Monte Carlo (scrambled Sobol) over the value's few sources, "
                        "one bounded source integrated on a grid; error from independent scramblings"))
