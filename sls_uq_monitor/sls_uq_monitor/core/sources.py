"""Independent sources of uncertainty and the global source registry.

Every source is stored *standardised*: a source ``S`` with mean ``mu`` and standard deviation
``sigma`` enters affine forms as ``mu + sigma * Z`` where ``Z`` has mean 0 and variance 1. The
registry keeps, per source id, the variance weight (1 for a real source, 0 for a *phantom*
error-tracking source), the standardised third and fourth cumulants, and the W1 error per unit
coefficient of the approximation the source stands for (0 for real sources).

Kinds of source and how the exact method gets their characteristic function (cf):

* ``norm``, ``uniform``, ``laplace``, ``logistic``, ``expon``, ``gamma``: closed-form cf.
* any other continuous ``scipy.stats`` frozen distribution (``generic``): the cf is computed by
  quadrature once per evaluation from a fixed table of quantile nodes
  ``x_m = Q(Phi(z_m))`` on a uniform normal-score grid ``z_m`` (trapezoid rule in ``z``,
  exponentially convergent for smooth quantile functions, and exact in the tails where the
  density may be singular); this table is computed once per source from ``ppf``/``isf``.
* ``empirical`` (a 1-D sample array): a variance-preserving Gaussian kernel smoothing of the
  sample -- ``Z = lambda * z_J + h * xi`` with ``J`` a uniformly drawn sample index, ``xi`` standard
  normal, Silverman's bandwidth ``h`` (standardised units) and ``lambda = sqrt(1 - h^2)`` so mean
  and variance equal the sample's (``ddof=0``). All three methods use this same smoothed
  distribution (so they agree with each other); its cf is the sample cf times ``exp(-h^2 t^2/2)``.
* ``residual``: the independent remainder introduced by a statistical linearisation of a
  nonlinear step (Gaussian with the matching variance), see ``affine``.
* ``phantom``: a zero-variance marker that only carries the sensitivity of the result to the
  error of an approximation (e.g. a clip whose clipped mass was negligible).
"""
from __future__ import annotations

import copy
import math

import numpy as np
from scipy import special, stats

SQRT3 = math.sqrt(3.0)
_Z_NODES = 4097          # normal-score quadrature nodes for generic sources
_Z_MAX = 8.5


class SourceRegistry:
    """Growable per-source arrays indexed by source id (never shrinks)."""

    def __init__(self, capacity: int = 1024):
        self.n = 0
        self.var = np.zeros(capacity)      # variance weight: 1 real source, 0 phantom
        self.k3 = np.zeros(capacity)       # standardised 3rd cumulant (= skewness)
        self.k4 = np.zeros(capacity)       # standardised 4th cumulant (= excess kurtosis)
        self.err = np.zeros(capacity)      # W1 error per unit |coefficient| (approximations)
        self.kind = np.zeros(capacity, dtype=np.int8)
        self.slo = np.zeros(capacity)      # standardised support (phantom: 0)
        self.shi = np.zeros(capacity)
        self.unif = np.zeros(capacity)     # 1.0 for uniform sources (clip tail approximation)
        self.sources: list = []

    def add(self, src) -> int:
        i = self.n
        if i >= self.var.shape[0]:
            cap = 2 * self.var.shape[0]
            for name in ("var", "k3", "k4", "err", "kind", "slo", "shi", "unif"):
                old = getattr(self, name)
                new = np.zeros(cap, dtype=old.dtype)
                new[:i] = old[:i]
                setattr(self, name, new)
        self.var[i] = src.var_weight
        self.k3[i] = src.k3
        self.k4[i] = src.k4
        self.err[i] = src.err_unit
        self.kind[i] = src.kind_code
        self.slo[i] = src.lo if src.var_weight > 0 else 0.0
        self.shi[i] = src.hi if src.var_weight > 0 else 0.0
        self.unif[i] = 1.0 if src.kind == "uniform" else 0.0
        self.sources.append(src)
        self.n = i + 1
        return i

    def add_phantom(self, err_unit: float) -> int:
        """Fast path for a zero-variance error-tracking source (no Source object)."""
        i = self.n
        if i >= self.var.shape[0]:
            self.add(PhantomSource(err_unit, "clip"))
            return i
        self.var[i] = 0.0
        self.k3[i] = 0.0
        self.k4[i] = 0.0
        self.err[i] = err_unit
        self.kind[i] = 9
        self.slo[i] = 0.0
        self.shi[i] = 0.0
        self.unif[i] = 0.0
        self.sources.append(None)
        self.n = i + 1
        return i


REGISTRY = SourceRegistry()

KIND_CODES = {"norm": 0, "uniform": 1, "laplace": 2, "logistic": 3, "expon": 4, "gamma": 5,
              "generic": 6, "empirical": 7, "residual": 8, "phantom": 9}


class Source:
    """A standardised independent source ``Z`` (mean 0, variance 1).

    ``mu`` and ``sigma`` give the natural-unit variable ``mu + sigma * Z``.
    """
    kind = "generic"
    heavy = True       # tails possibly heavier than Gaussian (affects the clip fast path)
    var_weight = 1.0
    err_unit = 0.0
    bounded = False
    lo = -math.inf   # standardised support
    hi = math.inf

    def __init__(self, name=None):
        self.name = name
        self.id = -1
        self._nodes = None
        self._ttr = {}

    @property
    def kind_code(self):
        return KIND_CODES[self.kind]

    # ---- characteristic function of Z, vectorised over t (any shape) -------------------------
    def cf(self, t):
        x, w = self.nodes()
        t = np.asarray(t, dtype=float)
        flat = t.reshape(-1)
        out = np.empty(flat.shape, dtype=complex)
        step = max(1, 2 ** 22 // max(1, x.size))
        for s in range(0, flat.size, step):
            out[s:s + step] = np.exp(1j * np.multiply.outer(flat[s:s + step], x)) @ w
        return out.reshape(t.shape)

    # ---- quadrature nodes: x_m = Q_Z(Phi(z_m)), weights from the normal-score trapezoid -------
    def nodes(self):
        if self._nodes is None:
            z = np.linspace(-_Z_MAX, _Z_MAX, _Z_NODES)
            w = np.exp(-0.5 * z * z)
            w /= w.sum()
            x = self.ppf_z(z)
            self._nodes = (x, w)
        return self._nodes

    def ppf_z(self, z):
        """Standardised quantile at normal score z: Q_Z(Phi(z)), accurate in both tails."""
        raise NotImplementedError

    def cdf(self, x):
        raise NotImplementedError

    def partial_expectation(self, x):
        """E[Z; Z <= x] (vectorised), used for the TTR splitting.

        Generic version: cumulative quadrature over the node table, evaluated at the normal
        score z* = Phi^-1(F(x)) of each threshold (linear interpolation between nodes).
        """
        xs, w = self.nodes()
        cum = getattr(self, "_cum", None)
        if cum is None:
            xw = xs * w
            cum = np.cumsum(xw) - 0.5 * xw
            cum = cum - (cum[-1] + 0.5 * xw[-1]) * (np.cumsum(w) - 0.5 * w)  # total mean -> 0
            self._cum = cum
        x = np.asarray(x, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            zs = special.ndtri(np.clip(self.cdf(x), 0.0, 1.0))
        dz = 2 * _Z_MAX / (_Z_NODES - 1)
        pos = (np.clip(zs, -_Z_MAX, _Z_MAX) + _Z_MAX) / dz
        out = np.interp(pos, np.arange(_Z_NODES, dtype=float), cum)
        return np.where(np.isinf(x) | (zs <= -_Z_MAX) | (zs >= _Z_MAX), 0.0, out)

    def sample(self, rng, n):
        raise NotImplementedError

    def describe(self):
        return self.kind


class ScipySource(Source):
    """A frozen scipy.stats continuous distribution."""

    def __init__(self, dist, name=None):
        super().__init__(name)
        self.dist = dist
        family = getattr(getattr(dist, "dist", None), "name", "")
        try:
            m, v, s, k = (float(np.asarray(q)) for q in dist.stats(moments="mvsk"))
        except Exception as exc:  # pragma: no cover - scipy internal failure
            raise ValueError(f"source: cannot compute the moments of {dist!r}: {exc}") from exc
        if not (math.isfinite(m) and math.isfinite(v)):
            raise ValueError(f"source: the distribution {family or dist!r} has no finite mean and "
                             f"variance (mean={m}, var={v}); the core needs both")
        if not v > 0:
            raise ValueError(f"source: the distribution {family or dist!r} has zero or negative "
                             f"variance ({v}); use a plain float for a constant")
        self.mu = m
        self.sigma = math.sqrt(v)
        self.k3 = s if math.isfinite(s) else 0.0
        self.k4 = k if math.isfinite(k) else math.inf
        self.family = family
        kind = family if family in ("norm", "uniform", "laplace", "logistic", "expon", "gamma") \
            else "generic"
        self.kind = kind
        lo, hi = (float(b) for b in dist.support())
        self.lo = (lo - m) / self.sigma
        self.hi = (hi - m) / self.sigma
        self.bounded = math.isfinite(self.lo) and math.isfinite(self.hi)
        self.heavy = not (self.bounded or kind == "norm")
        if kind == "norm":
            self.k3, self.k4 = 0.0, 0.0
        elif kind == "uniform":
            self.k3, self.k4 = 0.0, -1.2
        elif kind == "gamma":
            self.shape = float(dist.kwds.get("a", dist.args[0] if dist.args else 1.0))
        if kind != "gamma" and family == "gamma":  # pragma: no cover
            self.kind = "generic"
        if not math.isfinite(self.k4):
            self.k4 = 0.0
            self.heavy_tailed = True
        else:
            self.heavy_tailed = False

    def describe(self):
        return f"{self.family}(mean={self.mu:.6g}, std={self.sigma:.6g})"

    # closed forms of the cf of Z (the standardised variable)
    def cf(self, t):
        k = self.kind
        t = np.asarray(t, dtype=float)
        if k == "norm":
            return np.exp(-0.5 * t * t).astype(complex)
        if k == "uniform":
            return np.sinc(SQRT3 * t / math.pi).astype(complex)
        if k == "laplace":
            return (1.0 / (1.0 + 0.5 * t * t)).astype(complex)
        if k == "logistic":
            x = np.abs(SQRT3 * t)
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                r = np.where(x < 1e-8, 1.0, np.exp(np.log(np.maximum(x, 1e-300)) - x
                                                   - np.log1p(-np.exp(-2 * x)) + math.log(2.0)))
            return r.astype(complex)
        if k == "expon":
            return np.exp(-1j * t) / (1.0 - 1j * t)
        if k == "gamma":
            a = self.shape
            sa = math.sqrt(a)
            return np.exp(-a * np.log(1.0 - 1j * t / sa) - 1j * sa * t)
        return super().cf(t)

    def ppf_z(self, z):
        z = np.asarray(z, dtype=float)
        if self.kind == "norm":
            return z.copy()
        lower = self.dist.ppf(special.ndtr(np.minimum(z, 0.0)))
        upper = self.dist.isf(special.ndtr(-np.maximum(z, 0.0)))
        x = np.where(z <= 0, lower, upper)
        return (x - self.mu) / self.sigma

    def cdf(self, x):
        x = np.asarray(x, dtype=float)
        if self.kind == "norm":
            return special.ndtr(x)
        return self.dist.cdf(self.mu + self.sigma * x)

    def partial_expectation(self, x):
        x = np.asarray(x, dtype=float)
        if self.kind == "norm":
            return -np.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)
        if self.kind == "uniform":
            xc = np.clip(x, -SQRT3, SQRT3)
            return (xc * xc - 3.0) / (4.0 * SQRT3)
        if self.kind == "laplace":
            # Z = Laplace with scale b = 1/sqrt(2); E[Z; Z<=x]
            b = 1.0 / math.sqrt(2.0)
            with np.errstate(over="ignore"):
                neg = 0.5 * np.exp(np.minimum(x, 0.0) / b) * (np.minimum(x, 0.0) - b)
                pos = -0.5 * np.exp(-np.maximum(x, 0.0) / b) * (np.maximum(x, 0.0) + b)
            return np.where(x <= 0, neg, pos)
        return super().partial_expectation(x)

    def sample(self, rng, n):
        if self.kind == "norm":
            return rng.standard_normal(n)
        if self.kind == "uniform":
            return SQRT3 * (2.0 * rng.random(n) - 1.0)
        return (self.dist.rvs(size=n, random_state=rng) - self.mu) / self.sigma


class EmpiricalSource(Source):
    """Variance-preserving Gaussian-kernel smoothing of a 1-D sample (see module docstring)."""
    kind = "empirical"

    def __init__(self, samples, bandwidth=None, name=None):
        super().__init__(name)
        x = np.asarray(samples, dtype=float)
        if x.ndim != 1:
            raise ValueError(f"source: empirical samples must be a 1-D array, got shape {x.shape}")
        if x.size < 2:
            raise ValueError(f"source: an empirical source needs at least 2 samples, got {x.size}")
        if not np.all(np.isfinite(x)):
            raise ValueError("source: empirical samples must all be finite (found NaN or inf)")
        m = float(x.mean())
        s = float(x.std())
        if not s > 0:
            raise ValueError("source: empirical samples have zero spread; use a plain float for a "
                             "constant")
        z = (x - m) / s
        if bandwidth is None:
            q75, q25 = np.percentile(z, [75, 25])
            spread = min(1.0, (q75 - q25) / 1.34) if q75 > q25 else 1.0
            h = 0.9 * spread * x.size ** (-0.2)
        else:
            h = float(bandwidth) / s
            if not (math.isfinite(h) and 0 < h < 1):
                raise ValueError(f"source: bandwidth must be > 0 and below the sample std "
                                 f"({s:.6g}), got {bandwidth!r}")
        lam = math.sqrt(1.0 - h * h)
        self.h = h
        self.lam = lam
        self.points = np.sort(lam * z)
        self.mu = m
        self.sigma = s
        self.k3 = float(lam ** 3 * np.mean(z ** 3))
        self.k4 = float(lam ** 4 * (np.mean(z ** 4) - 3.0))
        self.n_samples = x.size
        # cf support: binned points for large samples (linear binning, error << bandwidth)
        if x.size > 8192:
            edges = np.linspace(self.points[0], self.points[-1], 4097)
            centres = 0.5 * (edges[1:] + edges[:-1])
            wts, _ = np.histogram(self.points, bins=edges)
            keep = wts > 0
            self._cf_pts = centres[keep]
            self._cf_w = wts[keep] / x.size
        else:
            self._cf_pts = self.points
            self._cf_w = np.full(x.size, 1.0 / x.size)

    def describe(self):
        return f"empirical(n={self.n_samples}, mean={self.mu:.6g}, std={self.sigma:.6g})"

    def cf(self, t):
        t = np.asarray(t, dtype=float)
        flat = t.reshape(-1)
        out = np.empty(flat.shape, dtype=complex)
        step = max(1, 2 ** 22 // self._cf_pts.size)
        for s in range(0, flat.size, step):
            tt = flat[s:s + step]
            out[s:s + step] = (np.exp(1j * np.multiply.outer(tt, self._cf_pts)) @ self._cf_w) \
                * np.exp(-0.5 * self.h ** 2 * tt * tt)
        return out.reshape(t.shape)

    def cdf(self, x):
        x = np.asarray(x, dtype=float)
        flat = x.reshape(-1)
        out = np.empty(flat.shape)
        step = max(1, 2 ** 22 // self.points.size)
        for s in range(0, flat.size, step):
            out[s:s + step] = special.ndtr(
                np.subtract.outer(flat[s:s + step], self.points) / self.h).mean(axis=1)
        return out.reshape(x.shape)

    def partial_expectation(self, x):
        x = np.asarray(x, dtype=float)
        flat = x.reshape(-1)
        out = np.empty(flat.shape)
        step = max(1, 2 ** 22 // self.points.size)
        h = self.h
        for s in range(0, flat.size, step):
            d = np.subtract.outer(flat[s:s + step], self.points) / h
            with np.errstate(invalid="ignore"):
                v = self.points * special.ndtr(d) - h * np.exp(-0.5 * d * d) / math.sqrt(2 * math.pi)
            v = np.where(np.isneginf(d), 0.0, v)
            out[s:s + step] = v.mean(axis=1)
        out = np.where(np.isposinf(flat), 0.0, out)
        return out.reshape(x.shape)

    def ppf_z(self, z):
        u = special.ndtr(np.asarray(z, dtype=float))
        lo = self.points[0] - 12 * self.h
        hi = self.points[-1] + 12 * self.h
        grid = np.linspace(lo, hi, 8193)
        F = self.cdf(grid)
        return np.interp(u, F, grid)

    def sample(self, rng, n):
        idx = rng.integers(0, self.points.size, n)
        return self.points[idx] + self.h * rng.standard_normal(n)


class ResidualSource(Source):
    """Gaussian remainder of a statistical linearisation (mean 0, variance 1 standardised)."""
    kind = "residual"
    heavy = False

    def __init__(self, err_unit, what=""):
        super().__init__(what)
        self.err_unit = float(err_unit)
        self.k3 = 0.0
        self.k4 = 0.0
        self.mu = 0.0
        self.sigma = 1.0

    def cf(self, t):
        t = np.asarray(t, dtype=float)
        return np.exp(-0.5 * t * t).astype(complex)

    def cdf(self, x):
        return special.ndtr(np.asarray(x, dtype=float))

    def ppf_z(self, z):
        return np.asarray(z, dtype=float).copy()

    def partial_expectation(self, x):
        x = np.asarray(x, dtype=float)
        return -np.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)

    def sample(self, rng, n):
        return rng.standard_normal(n)

    def describe(self):
        return f"residual({self.name})"


class PhantomSource(Source):
    """Zero-variance marker carrying the sensitivity to an approximation's error."""
    kind = "phantom"
    heavy = False
    var_weight = 0.0

    def __init__(self, err_unit, what=""):
        super().__init__(what)
        self.err_unit = float(err_unit)
        self.k3 = 0.0
        self.k4 = 0.0
        self.mu = 0.0
        self.sigma = 0.0

    def cf(self, t):
        return np.ones(np.shape(t), dtype=complex)

    def sample(self, rng, n):
        return np.zeros(n)

    def describe(self):
        return f"phantom({self.name})"


_PROTOTYPES: dict = {}


def _proto_key(dist):
    try:
        key = (dist.dist.name, tuple(float(a) for a in dist.args),
               tuple(sorted((k, float(v)) for k, v in dist.kwds.items())))
        hash(key)
        return key
    except (TypeError, ValueError):
        return None


_BY_ID: dict = {}


def make_source(spec, bandwidth=None, name=None) -> Source:
    """Build a Source from a frozen scipy.stats continuous distribution or a 1-D sample array.

    Scipy sources with the same family and parameters share one (immutable, standardised)
    Source object -- moments, quadrature nodes, TTR atoms -- so creating a new independent
    source per control tick is cheap; independence comes from the distinct registry ids and
    graph nodes, not from distinct objects.
    """
    hit = _BY_ID.get(id(spec))
    if hit is not None and hit[0] is spec:
        return hit[1]
    if hasattr(spec, "dist") and hasattr(spec, "rvs") and hasattr(spec, "stats"):
        if not isinstance(getattr(spec, "dist", None), stats.rv_continuous):
            raise TypeError("source: only continuous scipy.stats distributions are supported "
                            f"(got {type(getattr(spec, 'dist', spec)).__name__}); for discrete "
                            "data pass the samples as an array")
        key = _proto_key(spec)
        proto = _PROTOTYPES.get(key) if key is not None else None
        if proto is None:
            proto = ScipySource(spec)
            proto.nodes()  # compute the shared quadrature table once
            if key is not None:
                if len(_PROTOTYPES) > 4096:
                    _PROTOTYPES.clear()
                _PROTOTYPES[key] = proto
        if len(_BY_ID) > 4096:
            _BY_ID.clear()
        _BY_ID[id(spec)] = (spec, proto)   # keeps spec alive, so its id is not reused
        return proto
    if isinstance(spec, (list, tuple, np.ndarray)):
        return EmpiricalSource(spec, bandwidth=bandwidth, name=name)
    raise TypeError(f"source: expected a frozen scipy.stats continuous distribution or a 1-D "
                    f"array of samples, got {type(spec).__name__}")
