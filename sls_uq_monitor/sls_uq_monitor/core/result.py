"""Distribution results returned by ``evaluate`` and the record of how they were made.

All results share one interface: ``mean() std() var() skewness() kurtosis()`` (Pearson: 3 for a
Gaussian), ``mode() quantile(q) cdf(x) pdf(x) interval(p) sample(n, rng) histogram(bins)`` and
a :class:`Provenance` -- the typed record of how it was made (method actually used, method
requested, validated options, error estimate, fallback reason, method-specific details such as
clipped masses or the number of COS terms) -- stamped once by the evaluator that made it
(``core.methods``). ``method``, ``error_estimate`` and ``info`` are read-only views of it.

Kinds: :class:`PointMass`, :class:`NormalDist`, :class:`AffineSourceDist` (an affine map of one
source, exact through scipy), ``cos.CosDist`` (Fourier-cosine recovery of a density from its
characteristic function, module ``cos``), :class:`AffineMapDist`, :class:`ClippedDist` (continuous part plus
point masses at the bounds), :class:`MonotoneDist` (exp/log/sqrt/... of a distribution),
:class:`FoldedDist` (abs), :class:`DiracMixture` (TTR atoms) and :class:`SampleDist` (MC).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np
from scipy import special, stats

_SQRT2PI = math.sqrt(2 * math.pi)


_KERNELS = []


def kernels():
    """``core.cf_kernels``, imported on first use (numba's import costs ~0.5 s: ROS nodes that never
    evaluate a law do not pay it), then returned from here (an import statement in a function
    costs ~4 us per call, several per monitor tick)."""
    if not _KERNELS:
        from . import cf_kernels
        _KERNELS.append(cf_kernels)
    return _KERNELS[0]


#: Densities within this fraction of their maximum count as the maximum (:func:`mode_on_grid`).
MODE_PLATEAU_REL = 1e-3


def mode_on_grid(x, f):
    """The mode of a density tabulated on an even grid ``x``: the centre of the run of cells
    around the argmax whose density is within MODE_PLATEAU_REL of the maximum (its ends
    interpolated linearly at that level), or for a run of one cell the vertex of the parabola
    through its neighbours. A flat-topped density -- a uniform noise term convolved with a
    narrower rest, the loop's error under the paper's uniform noise -- has no unique argmax: its
    numerical ripple (up to ~1e-3 relative where the COS series has few terms) would pick one end
    of the plateau or the other from the last bits (1.7 degC apart on the monitor's error), so
    its centre is reported, as for a single uniform source. Around a smooth peak the run is
    +-0.045 std wide (Gaussian) and its centre the peak to O(skewness * 1e-3) std."""
    # compiled (``cf_kernels.mode_on_grid``, the same operations): the numpy version's ~10 calls
    # on the table cost ~50 us per distribution on the monitor's tick
    return float(kernels().mode_on_grid(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(f, dtype=float),
                        MODE_PLATEAU_REL))   # (a float: scalar cdf fast paths take it)


def _rng(rng):
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng(rng)


def _check_n(n):
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"sample: n must be a non-negative integer, got {n!r}")
    return int(n)


def check_quantile_levels(q):
    """q as a float array; ValueError naming it unless every level lies in [0, 1] (NaN included)."""
    qa = np.asarray(q, dtype=float)
    if qa.size and not (qa.min() >= 0.0 and qa.max() <= 1.0):   # (NaN fails both comparisons)
        raise ValueError(f"quantile: q must lie in [0, 1], got {q!r}")
    return qa


def _moments_from_nodes(x, w):
    x = np.ascontiguousarray(x, dtype=float)
    m = float(w @ x)
    d2, d3, d4 = kernels().central_powers(x, m)   # (one pass for the three power arrays)
    v = float(w @ d2)
    if v <= 0:
        return m, 0.0, math.nan, math.nan
    s = float(w @ d3) / v ** 1.5
    k = float(w @ d4) / (v * v)
    return m, v, s, k


def _normal_parameters(d):
    """(mean, std) of a distribution that is exactly normal by construction, else None."""
    if type(d) is NormalDist and d.sigma > 0:
        return d.mu, d.sigma
    if (type(d) is AffineSourceDist and not d._empirical and d.a != 0
            and getattr(getattr(d._dist, "dist", None), "name", "") == "norm"):
        return d.mean(), d.std()
    return None


def _clipped_normal_moments(mu, sigma, lo, hi):
    """(mean, var, skewness, kurtosis) of clip(N(mu, sigma^2), lo, hi) in closed form. With
    W = clip(Z, a, b), a = (lo - mu) / sigma, b = (hi - mu) / sigma: E W^n = a^n Phi(a) +
    b^n Phi(-b) + M_n, M_n = int_a^b z^n phi(z) dz by M_n = (n-1) M_{n-2} + a^(n-1) phi(a) -
    b^(n-1) phi(b). (A quadrature grid is only first-order accurate at the clip's kinks: 1e-5 of
    the power's std in the paper's loop.)"""
    a = (lo - mu) / sigma if math.isfinite(lo) else -math.inf
    b = (hi - mu) / sigma if math.isfinite(hi) else math.inf

    def tail_term(z, k):   # z^k phi(z), 0 at +-inf
        return 0.0 if not math.isfinite(z) else z ** k * math.exp(-0.5 * z * z) / _SQRT2PI

    cdf_a = float(special.ndtr(a)) if math.isfinite(a) else 0.0
    sf_b = float(special.ndtr(-b)) if math.isfinite(b) else 0.0
    inside = float(special.ndtr(-a) - special.ndtr(-b)) if a > 0 else float(special.ndtr(b) - special.ndtr(a))
    M = [inside, tail_term(a, 0) - tail_term(b, 0)]
    for n in range(2, 5):
        M.append((n - 1) * M[n - 2] + tail_term(a, n - 1) - tail_term(b, n - 1))
    raw = [(a ** n * cdf_a if cdf_a else 0.0) + (b ** n * sf_b if sf_b else 0.0) + M[n] for n in range(5)]
    m = raw[1]
    v = raw[2] - m * m
    if not v > 0:
        return mu + sigma * m, 0.0, math.nan, math.nan
    c3 = raw[3] - 3 * m * raw[2] + 2 * m ** 3
    c4 = raw[4] - 4 * m * raw[3] + 6 * m * m * raw[2] - 3 * m ** 4
    return mu + sigma * m, sigma * sigma * v, c3 / v ** 1.5, c4 / (v * v)


_NO_INFO = MappingProxyType({})


@dataclass(frozen=True)
class Provenance:
    """How a distribution was made.

    ``method``: the method that actually produced the numbers; ``requested``: the method asked for
    (they differ for a fallback, e.g. requested "exact", method "mc", ``fallback_reason`` says
    why); ``options``: the validated options of the requested method; ``error_estimate``:
    estimated W1 error of the result (None when the method gives none); ``info``: method-specific
    details (read-only)."""
    method: str
    requested: str
    options: Any = None
    error_estimate: float | None = None
    fallback_reason: str | None = None
    info: Mapping = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "info", MappingProxyType(dict(self.info)))

    @property
    def label(self) -> str:
        """``method``, ``"<method> (<variant>)"`` when ``info`` names a variant of it (e.g. "exact
        (conditioned on 1 source, 4 strata)"), or ``"<method> (fallback from <requested>)"``."""
        if self.method == self.requested:
            variant = self.info.get("variant")
            return self.method if variant is None else f"{self.method} ({variant})"
        return f"{self.method} (fallback from {self.requested})"


def stamp(dist, provenance: Provenance):
    """Attach ``provenance`` to a new distribution, once (the evaluator that made it does)."""
    if dist._provenance is not None:
        raise ValueError("a distribution's provenance is set once, by the evaluator that made it")
    dist._provenance = provenance
    return dist


class Distribution:
    """Common interface (see module docstring)."""
    is_discrete = False

    def __init__(self):
        self.details = {}          # method-specific details while the evaluator builds it
        self._provenance = None
        self._mom = None

    @property
    def provenance(self) -> Provenance | None:
        """How it was made (None for a distribution built directly, not by ``evaluate``)."""
        return self._provenance

    @property
    def method(self):
        """The method that produced it (``Provenance.label``: e.g. "mc (fallback from exact)")."""
        p = self._provenance
        return None if p is None else p.label

    @property
    def error_estimate(self):
        p = self._provenance
        return None if p is None else p.error_estimate

    @property
    def info(self) -> Mapping:
        p = self._provenance
        return _NO_INFO if p is None else p.info

    # ---- to provide: cdf, pdf, quantile, bounds, _quad (nodes for smooth integrals) ----------
    def cdf_left(self, x):
        return self.cdf(x)

    def jumps(self):
        return np.zeros(0)

    def _moments(self):
        if self._mom is None:
            x, w = self._quad()
            self._mom = _moments_from_nodes(np.asarray(x, float), np.asarray(w, float))
        return self._mom

    def mean(self):
        return self._moments()[0]

    def var(self):
        return self._moments()[1]

    def std(self):
        return math.sqrt(max(self.var(), 0.0))

    def skewness(self):
        return self._moments()[2]

    def kurtosis(self):
        """Pearson kurtosis (3 for a Gaussian, 1.8 for a uniform)."""
        return self._moments()[3]

    def cumulants(self):
        m, v, s, k = self._moments()
        return (m, v, s * v ** 1.5, (k - 3.0) * v * v)

    def interval(self, p):
        p = float(p)
        if not 0 < p < 1:
            raise ValueError(f"interval: p must lie in (0, 1), got {p!r}")
        return (float(self.quantile((1 - p) / 2)), float(self.quantile((1 + p) / 2)))

    def median(self):
        return float(self.quantile(0.5))

    def sample(self, n, rng=None):
        n = _check_n(n)
        return np.asarray(self.quantile(_rng(rng).random(n)), dtype=float)

    def histogram(self, bins=50, range=None):
        """(density, edges) like ``np.histogram(..., density=True)`` of an infinite sample."""
        if np.ndim(bins) == 0:
            nb = int(bins)
            if nb < 1:
                raise ValueError(f"histogram: bins must be >= 1, got {bins!r}")
            lo, hi = range if range is not None else (float(self.quantile(1e-6)),
                                                      float(self.quantile(1 - 1e-6)))
            if hi <= lo:
                hi = lo + 1e-12 + abs(lo) * 1e-12
            edges = np.linspace(lo, hi, nb + 1)
        else:
            edges = np.asarray(bins, dtype=float)
        F = np.asarray(self.cdf(edges), dtype=float)
        F[0] = self.cdf_left(edges[0])
        mass = np.diff(F)
        total = F[-1] - F[0]
        dens = mass / np.diff(edges) / (total if total > 0 else 1.0)
        return dens, edges

    def mode(self):
        lo, hi = self.bounds()
        if not hi > lo:
            return float(lo)
        xs = np.linspace(lo, hi, 8193)
        return mode_on_grid(xs, np.asarray(self.pdf(xs), dtype=float))

    def _invert(self, q):
        """Generic vectorised bisection of the cdf."""
        q = np.asarray(q, dtype=float)
        lo, hi = self.bounds()
        a = np.full(q.shape, lo, dtype=float)
        b = np.full(q.shape, hi, dtype=float)
        for _ in range(64):
            m = 0.5 * (a + b)
            below = np.asarray(self.cdf(m)) < q
            a = np.where(below, m, a)
            b = np.where(below, b, m)
        return b

    def __repr__(self):
        return (f"<{type(self).__name__} method={self.method} mean={self.mean():.6g} "
                f"std={self.std():.6g}>")


class PointMass(Distribution):
    is_discrete = True

    def __init__(self, c):
        super().__init__()
        self.c = float(c)
        self._mom = (self.c, 0.0, math.nan, math.nan)

    def cdf(self, x):
        return (np.asarray(x, dtype=float) >= self.c).astype(float)

    def cdf_left(self, x):
        return (np.asarray(x, dtype=float) > self.c).astype(float)

    def pdf(self, x):
        return np.zeros(np.shape(x))

    def quantile(self, q):
        qa = check_quantile_levels(q)
        return np.full(qa.shape, self.c) if qa.ndim else self.c

    def bounds(self):
        return (self.c, self.c)

    def jumps(self):
        return np.array([self.c])

    def atoms(self):
        return np.array([self.c]), np.array([1.0])

    def mode(self):
        return self.c

    def _quad(self):
        return np.array([self.c]), np.array([1.0])


class NormalDist(Distribution):
    def __init__(self, mu, sigma):
        super().__init__()
        self.mu = float(mu)
        self.sigma = float(sigma)
        self._mom = (self.mu, self.sigma ** 2, 0.0, 3.0)

    def cdf(self, x):
        if type(x) is float:   # scalar fast path, same arithmetic
            return special.ndtr((x - self.mu) / self.sigma)
        return special.ndtr((np.asarray(x, dtype=float) - self.mu) / self.sigma)

    def pdf(self, x):
        z = (np.asarray(x, dtype=float) - self.mu) / self.sigma
        return np.exp(-0.5 * z * z) / (_SQRT2PI * self.sigma)

    def quantile(self, q):
        return self.mu + self.sigma * special.ndtri(check_quantile_levels(q))

    def bounds(self):
        return (self.mu - 12 * self.sigma, self.mu + 12 * self.sigma)

    def mode(self):
        return self.mu

    def _quad(self):
        z = np.linspace(-9, 9, 2001)
        w = np.exp(-0.5 * z * z)
        return self.mu + self.sigma * z, w / w.sum()


class AffineSourceDist(Distribution):
    """c + a * Z for one standardised source Z: exact (scipy's cdf/pdf/ppf)."""

    def __init__(self, src, c, a, cumulants):
        super().__init__()
        self.src = src
        self.c = float(c)
        self.a = float(a)
        k1, k2, k3, k4 = cumulants
        self._mom = (k1, k2, k3 / k2 ** 1.5, 3.0 + k4 / (k2 * k2))
        self._empirical = getattr(src, "kind", "") == "empirical"
        self._dist = getattr(src, "dist", None)
        if self._dist is None and not self._empirical:
            self._dist = stats.norm()
            self._mu, self._sig = 0.0, 1.0
        else:
            self._mu, self._sig = getattr(src, "mu", 0.0), getattr(src, "sigma", 1.0)

    def _z(self, x):
        return (np.asarray(x, dtype=float) - self.c) / self.a

    def _zcdf(self, z):
        if self._empirical:
            return self.src.cdf(z)
        return self._dist.cdf(self._mu + self._sig * z) if self._dist is not None else \
            special.ndtr(z)

    def _zpdf(self, z):
        if self._empirical:
            return self.src.pdf(np.asarray(z, float))
        return self._sig * self._dist.pdf(self._mu + self._sig * z)

    def _zppf(self, q):
        if self._empirical:
            return self.src.ppf_z(special.ndtri(q))
        return (self._dist.ppf(q) - self._mu) / self._sig

    def cdf(self, x):
        z = self._z(x)
        return self._zcdf(z) if self.a > 0 else 1.0 - self._zcdf(z)

    def pdf(self, x):
        return self._zpdf(self._z(x)) / abs(self.a)

    def quantile(self, q):
        q = check_quantile_levels(q)
        return self.c + self.a * self._zppf(q if self.a > 0 else 1.0 - q)

    def bounds(self):
        lo, hi = self.src.lo, self.src.hi
        if not math.isfinite(lo):
            lo = float(self._zppf(1e-14))
        if not math.isfinite(hi):
            hi = float(self._zppf(1 - 1e-14))
        e = sorted((self.c + self.a * lo, self.c + self.a * hi))
        return (e[0], e[1])

    def _quad(self):
        x, w = self.src.nodes()
        return self.c + self.a * x, w

    def mode(self):
        if getattr(self.src, "kind", "") in ("norm", "residual"):
            return self.c
        if self._dist is not None and getattr(self.src, "family", "") == "uniform":
            return self.c   # any point of the support is a mode; report the centre
        return super().mode()


class AffineMapDist(Distribution):
    """s * X + t for a distribution X (s != 0)."""

    def __init__(self, base, s, t):
        super().__init__()
        self.base, self.s, self.t = base, float(s), float(t)
        self.is_discrete = base.is_discrete

    def _inv(self, y):
        return (np.asarray(y, dtype=float) - self.t) / self.s

    def cdf(self, y):
        return self.base.cdf(self._inv(y)) if self.s > 0 else 1.0 - self.base.cdf_left(self._inv(y))

    def cdf_left(self, y):
        return self.base.cdf_left(self._inv(y)) if self.s > 0 else 1.0 - self.base.cdf(self._inv(y))

    def pdf(self, y):
        return self.base.pdf(self._inv(y)) / abs(self.s)

    def quantile(self, q):
        q = check_quantile_levels(q)
        return self.t + self.s * self.base.quantile(q if self.s > 0 else 1.0 - q)

    def bounds(self):
        lo, hi = self.base.bounds()
        e = sorted((self.t + self.s * lo, self.t + self.s * hi))
        return (e[0], e[1])

    def jumps(self):
        return self.t + self.s * self.base.jumps()

    def mode(self):
        return self.t + self.s * self.base.mode()

    def _quad(self):
        x, w = self.base._quad()
        return self.t + self.s * x, w

    def __getattr__(self, name):
        if name in ("mass_lo", "mass_hi", "clip_bounds"):
            v = getattr(self.base, name)
            if name == "clip_bounds":
                return tuple(sorted(self.t + self.s * b for b in v))
            return v
        raise AttributeError(name)


class ClippedDist(Distribution):
    """clip(V, lo, hi): V's continuous part on (lo, hi) plus point masses F(lo) at lo and
    1 - F(hi-) at hi (``mass_lo``, ``mass_hi``). ``pdf`` is the density of the continuous part
    (the atoms are reported separately by ``atoms()``)."""

    def __init__(self, base, lo, hi):
        super().__init__()
        self.base = base
        self.lo = float(lo)
        self.hi = float(hi)
        self.mass_lo = float(base.cdf(self.lo)) if math.isfinite(self.lo) else 0.0
        self.mass_hi = float(1.0 - base.cdf_left(self.hi)) if math.isfinite(self.hi) else 0.0
        self.clip_bounds = (self.lo, self.hi)

    def cdf(self, y):
        if type(y) is float:   # scalar fast path, same rule
            return np.float64(0.0 if y < self.lo else 1.0 if y >= self.hi else self.base.cdf(y))
        y = np.asarray(y, dtype=float)
        return np.where(y < self.lo, 0.0, np.where(y >= self.hi, 1.0, self.base.cdf(y)))

    def cdf_left(self, y):
        if type(y) is float:
            return np.float64(0.0 if y <= self.lo else 1.0 if y > self.hi else self.base.cdf_left(y))
        y = np.asarray(y, dtype=float)
        return np.where(y <= self.lo, 0.0, np.where(y > self.hi, 1.0, self.base.cdf_left(y)))

    def pdf(self, y):
        y = np.asarray(y, dtype=float)
        return np.where((y > self.lo) & (y < self.hi), self.base.pdf(y), 0.0)

    def quantile(self, q):
        # (np.minimum / np.maximum: the same values as np.clip without its wrapper's cost)
        return np.minimum(np.maximum(self.base.quantile(check_quantile_levels(q)), self.lo), self.hi)

    def bounds(self):
        lo, hi = self.base.bounds()
        return (min(max(lo, self.lo), self.hi), max(min(hi, self.hi), self.lo))

    def jumps(self):
        j = []
        if self.mass_lo > 0:
            j.append(self.lo)
        if self.mass_hi > 0:
            j.append(self.hi)
        return np.array(j)

    def atoms(self):
        j, m = [], []
        if self.mass_lo > 0:
            j.append(self.lo)
            m.append(self.mass_lo)
        if self.mass_hi > 0:
            j.append(self.hi)
            m.append(self.mass_hi)
        return np.array(j), np.array(m)

    def _quad(self):
        x, w = self.base._quad()
        return np.clip(x, self.lo, self.hi), w

    def _moments(self):
        if self._mom is not None:
            return self._mom
        normal = _normal_parameters(self.base)
        if normal is not None:
            self._mom = _clipped_normal_moments(*normal, self.lo, self.hi)
        nodes = getattr(self.base, "clipped_nodes", None)     # (a COS law, ``cos.CosDist``)
        if self._mom is None and nodes is not None:
            # the continuous part integrated exactly on the cdf's interpolant, cells split at
            # the bounds, plus the exact atoms
            self._mom = _moments_from_nodes(*nodes(self.lo, self.hi, self.mass_lo, self.mass_hi))
        if self._mom is None:
            x, w = self.base._quad()
            inside = (x > self.lo) & (x < self.hi)
            wi = np.where(inside, w, 0.0)
            cont = float(wi.sum())
            # exact masses at the bounds, continuous part from the quadrature
            xs = np.concatenate((x[inside], [self.lo, self.hi]))
            ws = np.concatenate((wi[inside] * ((1.0 - self.mass_lo - self.mass_hi) /
                                                cont if cont > 0 else 0.0),
                                 [self.mass_lo, self.mass_hi]))
            ok = np.isfinite(xs)
            self._mom = _moments_from_nodes(xs[ok], ws[ok] / ws[ok].sum())
        return self._mom

    def mode(self):
        compiled = getattr(self.base, "clipped_mode", None)   # (a COS law: this rule compiled)
        if compiled is not None and CLIPPED_MODE_COMPILED:
            return compiled(self.lo, self.hi, self.mass_lo, self.mass_hi)
        m = self.base.mode()
        m = min(max(m, self.lo), self.hi)
        # an atom is the mode when it holds more mass than a 0.1-std bin around the density peak
        width = 0.1 * max(self.base.std(), 1e-300)
        peak = float(self.base.cdf(m + width / 2) - self.base.cdf(m - width / 2))
        best, best_mass = m, peak
        for loc, mass in ((self.lo, self.mass_lo), (self.hi, self.mass_hi)):
            if mass > best_mass:
                best, best_mass = loc, mass
        return float(best)


#: False: ``ClippedDist.mode`` runs its Python rule for a COS law too (the tests compare the two)
CLIPPED_MODE_COMPILED = True


_MONO = {
    # name: (g, ginv, d ginv/dy, domain lo of x, increasing)
    "exp": (np.exp, np.log, lambda y: 1.0 / y, -np.inf),
    "log": (np.log, np.exp, np.exp, 0.0),
    "sqrt": (np.sqrt, np.square, lambda y: 2.0 * y, 0.0),
    "log10": (np.log10, lambda y: 10.0 ** y, lambda y: math.log(10.0) * 10.0 ** y, 0.0),
    "log2": (np.log2, np.exp2, lambda y: math.log(2.0) * np.exp2(y), 0.0),
    "log1p": (np.log1p, np.expm1, np.exp, -1.0),
    "expm1": (np.expm1, np.log1p, lambda y: 1.0 / (1.0 + y), -np.inf),
    "cbrt": (np.cbrt, lambda y: y ** 3, lambda y: 3.0 * y * y, -np.inf),
    "arctan": (np.arctan, np.tan, lambda y: 1.0 / np.cos(y) ** 2, -np.inf),
    "tanh": (np.tanh, np.arctanh, lambda y: 1.0 / (1.0 - y * y), -np.inf),
    "sinh": (np.sinh, np.arcsinh, lambda y: 1.0 / np.sqrt(1.0 + y * y), -np.inf),
}


class MonotoneDist(Distribution):
    """g(X) for a strictly increasing function g (exact change of variables)."""

    def __init__(self, base, name):
        super().__init__()
        self.base = base
        self.name = name
        self.g, self.ginv, self.dginv, self.dom = _MONO[name]

    def _x(self, y):
        y = np.asarray(y, dtype=float)
        with np.errstate(all="ignore"):
            x = self.ginv(y)
        lo_y, hi_y = self._range()
        x = np.where(y <= lo_y, -np.inf, np.where(y >= hi_y, np.inf, x))
        return x

    def _range(self):
        with np.errstate(all="ignore"):
            lo = float(self.g(np.float64(max(self.dom, -np.inf)))) if np.isfinite(self.dom) \
                else float(self.g(np.float64(-np.inf)))
            hi = float(self.g(np.float64(np.inf)))
        return lo, hi

    def cdf(self, y):
        x = self._x(y)
        with np.errstate(all="ignore"):
            return np.where(np.isneginf(x), 0.0, np.where(np.isposinf(x), 1.0, self.base.cdf(x)))

    def pdf(self, y):
        y = np.asarray(y, dtype=float)
        x = self._x(y)
        with np.errstate(all="ignore"):
            v = self.base.pdf(np.where(np.isfinite(x), x, 0.0)) * self.dginv(y)
        return np.where(np.isfinite(x) & np.isfinite(v), v, 0.0)

    def quantile(self, q):
        with np.errstate(all="ignore"):
            return self.g(self.base.quantile(check_quantile_levels(q)))

    def bounds(self):
        lo, hi = self.base.bounds()
        with np.errstate(all="ignore"):
            return (float(self.g(np.float64(max(lo, self.dom)))), float(self.g(np.float64(hi))))

    def _quad(self):
        x, w = self.base._quad()
        with np.errstate(all="ignore"):
            y = self.g(x)
        ok = np.isfinite(y)
        return y[ok], w[ok] / w[ok].sum()

    def mode(self):
        lo, hi = self.bounds()
        # density of g(X) on a grid in x mapped to y
        xq = np.asarray(self.base.quantile(np.linspace(1e-6, 1 - 1e-6, 8193)))
        with np.errstate(all="ignore"):
            ys = self.g(xq)
        f = self.pdf(ys)
        return float(ys[int(np.nanargmax(f))])


class FoldedDist(Distribution):
    """|X| (exact: F(y) = F_X(y) - F_X(-y-))."""

    def __init__(self, base):
        super().__init__()
        self.base = base

    def cdf(self, y):
        y = np.asarray(y, dtype=float)
        return np.where(y < 0, 0.0, self.base.cdf(y) - self.base.cdf_left(-y))

    def cdf_left(self, y):
        y = np.asarray(y, dtype=float)
        return np.where(y <= 0, 0.0, self.base.cdf_left(y) - self.base.cdf(-y))

    def pdf(self, y):
        y = np.asarray(y, dtype=float)
        return np.where(y < 0, 0.0, self.base.pdf(y) + self.base.pdf(-y))

    def quantile(self, q):
        return self._invert(check_quantile_levels(q))

    def bounds(self):
        lo, hi = self.base.bounds()
        return (0.0 if lo <= 0 <= hi else min(abs(lo), abs(hi)), max(abs(lo), abs(hi)))

    def _quad(self):
        x, w = self.base._quad()
        return np.abs(x), w


def _kde_mode(x, w):
    m, v, _, _ = _moments_from_nodes(x, w)
    if v <= 0:
        return float(m)
    neff = 1.0 / float(np.sum(w * w))
    h = 1.06 * math.sqrt(v) * neff ** (-0.2)
    grid = np.linspace(x.min() - 3 * h, x.max() + 3 * h, 2049)
    if x.size > 20000:
        hist, edges = np.histogram(x, bins=4096, weights=w)
        x = 0.5 * (edges[1:] + edges[:-1])
        w = hist
    dens = np.zeros(grid.size)
    for s in range(0, grid.size, 256):
        d = (grid[s:s + 256, None] - x[None, :]) / h
        dens[s:s + 256] = np.exp(-0.5 * d * d) @ w
    return float(grid[int(np.argmax(dens))])


class DiracMixture(Distribution):
    """A weighted mixture of point masses (TTR result): ``atoms`` and ``weights``."""
    is_discrete = True

    def __init__(self, atoms, weights):
        super().__init__()
        x = np.asarray(atoms, dtype=float)
        w = np.asarray(weights, dtype=float)
        order = np.argsort(x, kind="stable")
        self.x = x[order]
        self.w = w[order] / w.sum()
        self._cw = np.cumsum(self.w)

    @property
    def size(self):
        return self.x.size

    def atoms(self):
        return self.x.copy(), self.w.copy()

    def cdf(self, y):
        i = np.searchsorted(self.x, np.asarray(y, dtype=float), side="right")
        return np.where(i > 0, self._cw[np.maximum(i - 1, 0)], 0.0)

    def cdf_left(self, y):
        i = np.searchsorted(self.x, np.asarray(y, dtype=float), side="left")
        return np.where(i > 0, self._cw[np.maximum(i - 1, 0)], 0.0)

    def pdf(self, y):
        """Gaussian-kernel smoothed density of the atoms (a mixture has no density)."""
        m, v, _, _ = self._moments()
        neff = 1.0 / float(np.sum(self.w * self.w))
        h = max(1.06 * math.sqrt(max(v, 1e-300)) * neff ** (-0.2), 1e-300)
        y = np.asarray(y, dtype=float)
        d = (y[..., None] - self.x) / h
        return (np.exp(-0.5 * d * d) @ self.w) / (_SQRT2PI * h)

    def quantile(self, q):
        q = check_quantile_levels(q)
        i = np.searchsorted(self._cw, q * self._cw[-1] - 1e-15, side="left")
        return self.x[np.clip(i, 0, self.x.size - 1)]

    def bounds(self):
        return (float(self.x[0]), float(self.x[-1]))

    def jumps(self):
        return self.x

    def _quad(self):
        return self.x, self.w

    def sample(self, n, rng=None):
        n = _check_n(n)
        return _rng(rng).choice(self.x, size=n, p=self.w)

    def mode(self):
        return _kde_mode(self.x, self.w)


class SampleDist(Distribution):
    """An empirical distribution of (equally weighted) samples (MC result)."""
    is_discrete = True

    def __init__(self, samples):
        super().__init__()
        s = np.sort(np.asarray(samples, dtype=float).reshape(-1))
        self.samples = s

    @property
    def size(self):
        return self.samples.size

    def cdf(self, y):
        return np.searchsorted(self.samples, np.asarray(y, dtype=float), side="right") \
            / self.samples.size

    def cdf_left(self, y):
        return np.searchsorted(self.samples, np.asarray(y, dtype=float), side="left") \
            / self.samples.size

    def pdf(self, y):
        """Gaussian-kernel density estimate (Silverman bandwidth)."""
        if not hasattr(self, "_kde"):
            sub = self.samples if self.samples.size <= 20000 else \
                self.samples[np.linspace(0, self.samples.size - 1, 20000).astype(int)]
            self._kde = stats.gaussian_kde(sub)
        return self._kde(np.atleast_1d(np.asarray(y, dtype=float))).reshape(np.shape(y))

    def quantile(self, q):
        q = check_quantile_levels(q)
        return np.quantile(self.samples, q)

    def bounds(self):
        return (float(self.samples[0]), float(self.samples[-1]))

    def jumps(self):
        return self.samples

    def _quad(self):
        return self.samples, np.full(self.samples.size, 1.0 / self.samples.size)

    def _moments(self):
        if self._mom is None:
            s = self.samples
            m = float(s.mean())
            d = s - m
            v = float(np.mean(d * d))
            if v <= 0:
                self._mom = (m, 0.0, math.nan, math.nan)
            else:
                self._mom = (m, v, float(np.mean(d ** 3)) / v ** 1.5,
                             float(np.mean(d ** 4)) / v ** 2)
        return self._mom

    def sample(self, n, rng=None):
        n = _check_n(n)
        return _rng(rng).choice(self.samples, size=n)

    def mode(self):
        return _kde_mode(self.samples, np.full(self.samples.size, 1.0 / self.samples.size))


# ------------------------------------------------------------------------------- W1 --------
