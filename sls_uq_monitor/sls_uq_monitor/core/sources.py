"""Independent sources of uncertainty and the global source registry.

Every source is stored *standardised*: a source ``S`` with mean ``mu`` and standard deviation
``sigma`` enters affine forms as ``mu + sigma * Z`` where ``Z`` has mean 0 and variance 1. The
registry keeps, per source id, the variance weight (1 for a real source, 0 for a *phantom*
error-tracking source), the standardised third and fourth cumulants, and the W1 error per unit
coefficient of the approximation the source stands for (0 for real sources).

Kinds of source and how the exact method gets their characteristic function (cf):

* ``norm``, ``uniform``, ``laplace``: closed-form cf (the exact method's vectorised paths).
* ``logistic``, ``expon``, ``gamma``, ``triang``, ``t`` (Bessel K form): closed-form cf, tabulated
  once per source on a grid of step 0.005 up to |s| = 32 and interpolated (``CfTable``: cubic
  Lagrange, error <= 0.0234 ds^4 E Z^4 ~ 1.5e-11 E Z^4), the closed form beyond.
* any other continuous ``scipy.stats`` frozen distribution (``generic``): the cf is computed once
  per source on the same grid by quadrature over quantile nodes ``x_m = Q(Phi(z_m))`` on a
  uniform normal-score grid ``z_m`` (trapezoid rule in ``z``, exponentially convergent for smooth
  quantile functions, and exact in the tails where the density may be singular), the whole grid
  in one complex matrix product (``_node_transform``); the values' error is estimated by the
  rule on half the nodes and the table ends where that estimate exceeds 1e-10 (``_numeric_table``).
  ``CfTable.error`` states the bound; ``affine_law`` adds it to the COS error.
* a form's many small terms of one table (|s| <= ``CfTable.series``' radius r) take the table's
  cumulant series log phi(s) = sum_{m<=M} kappa_m (is)^m / m! instead (``cf_kernels.table_phi``:
  power sums of the coefficients, one Horner pass per frequency); r is where the series' error
  bound (``_series_error``: Taylor remainder from E|Z|^(M+1), the log pass by a majorant series)
  reaches the table's own interpolation error, so a term's error stays within ``CfTable.error``.
  Cumulants exact for gamma and logistic, moments exact for triang; a numerical table's from its
  quadrature nodes (its values are exactly their cf). t keeps its closed form (4 moments for df 5).
* ``empirical`` (a 1-D sample array): a variance-preserving Gaussian kernel smoothing of the
  sample -- ``Z = lambda * z_J + h * xi`` with ``J`` a uniformly drawn sample index, ``xi`` standard
  normal, bandwidth ``h`` (standardised units) and ``lambda = sqrt(1 - h^2)`` so mean and variance
  equal the sample's (``ddof=0``). All three methods use this same smoothed distribution (so they
  agree with each other); its cf is the sample cf times ``exp(-h^2 t^2/2)``. The bandwidth is the
  improved Sheather-Jones rule (Botev et al. 2010, ``isj_bandwidth``): it estimates the density's
  roughness from the data instead of assuming a normal shape, so it does not oversmooth
  multimodal data the way Silverman's rule does (which assumes a unimodal, near-normal density;
  still available as ``bandwidth="silverman"``). Large samples are binned onto a grid once
  (cdf, density, partial expectation by FFT convolution), so evaluating a 10^5-value source
  costs a few ms, not a pass over every sample per point.
* ``mixture`` (:class:`Mixture` of frozen scipy components): exact cf, cdf, quantile, sampling
  and moments from the components'.
* ``residual``: the independent remainder introduced by a statistical linearisation of a
  nonlinear step (Gaussian with the matching variance), see ``linearise``.
* ``phantom``: a zero-variance marker that only carries the sensitivity of the result to the
  error of an approximation (e.g. a clip whose clipped mass was negligible).
"""
from __future__ import annotations

import math
import weakref

import numpy as np
from scipy import special, stats

from sls_thermal_plant.mixture import Mixture

from .result import kernels as _kernels   # (cf_kernels, imported on first use)

SQRT3 = math.sqrt(3.0)
_Z_NODES = 4097          # normal-score quadrature nodes for generic sources
_Z_MAX = 8.5


# ---- the characteristic function of a standardised source, tabulated once ---------------------
#: Cubic Lagrange interpolation on a grid of step ds has error <= (9/16)/24 ds^4 sup|phi''''| and
#: |phi''''(s)| = |E[Z^4 e^{isZ}]| <= E Z^4: a bound of 0.0234 ds^4 E Z^4.
_LAGRANGE_C = 9.0 / 16.0 / 24.0
_CF_DS = 0.005               # grid step (standardised frequency): interpolation <= 1.5e-11 E Z^4
_CF_S_CLOSED = 32.0          # closed forms: tabulated up to here, evaluated directly beyond
_CF_S_NUMERIC = 64.0         # numerical transforms: at most up to here (see _numeric_table)
_CF_TINY = 1e-15             # |phi| below this from s on: the table ends there, phi = 0 beyond
_CF_BLOCK = 128
_EXP_POLY_MAX_DF = 41        # t with odd df up to here: closed-form cf in the form's kernel


class CfTable:
    """phi(s) of a standardised source on s = 0, ds, ..., s_max, evaluated at any real s by cubic
    Lagrange interpolation on the 4 surrounding grid points (phi(-s) = conj phi(s)); beyond
    s_max the source's direct cf (``direct``), or 0 when |phi| <= ``_CF_TINY`` on the table's
    last stretch and no direct form is given.

    ``error``: bound on |interpolated - true phi| inside the table: the interpolation bound
    0.0234 ds^4 E Z^4 (``m4``; without a finite fourth moment, twice the largest deviation
    measured at the cell midpoints) plus ``value_error``, the error of the tabulated values (0
    for closed forms, the quadrature's estimate for numerical transforms).
    ``log_envelope(s)``: log of a non-increasing function >= |phi(s)| on the grid (the running
    maximum of |phi| from the right); beyond s_max ``env(s_max) s_max / s`` (the Riemann-Lebesgue
    decay of a density of bounded variation: an estimate, not a bound)."""

    __slots__ = ("ds", "M", "s_max", "v", "error", "direct", "q_c", "q_s0", "_env_log", "cells",
                 "tiny_beyond", "exp_poly", "series")

    def __init__(self, values, ds, m4=None, value_error=0.0, direct=None, values_at=None):
        """``values``: phi at s = -ds, 0, ds, ..., (M + 2) ds (M + 4 of them)."""
        v = np.asarray(values, dtype=complex).copy()
        v[1] = 1.0                                 # phi(0), exactly
        v[0] = np.conj(v[2])                       # phi(-ds)
        M = v.size - 4
        self.ds = float(ds)
        self.M = M
        self.s_max = M * self.ds
        self.v = v
        self.direct = direct
        #: (beta, p) when phi(s) = exp(-beta |s|) p(beta |s|) exactly (``ScipySource.exp_poly``):
        #: a form's terms of this source are then evaluated in closed form, not from the cells
        self.exp_poly = None
        #: (c, r) when the form's small terms |s| <= r may take log phi(s) = sum_m c_m (i s)^m instead
        #: of the cells, within the table's own error (:func:`moment_series`); None: cells only
        self.series = None
        # cell i's cubic through the points i-1..i+2 (table entries i..i+3), in powers of the
        # cell fraction f: the Lagrange weights -f(f-1)(f-2)/6, (f+1)(f-1)(f-2)/2, ... expanded
        y0, y1, y2, y3 = v[0:M + 1], v[1:M + 2], v[2:M + 3], v[3:M + 4]
        # (one row per cell: a lookup touches one cache line; ``cf_kernels`` evaluates them)
        cubic = np.stack((y1, -y0 / 3.0 - y1 / 2.0 + y2 - y3 / 6.0, y0 / 2.0 - y1 + y2 / 2.0,
                          (y3 - y0) / 6.0 + (y1 - y2) / 2.0), axis=1)
        self.cells = np.ascontiguousarray(cubic).view(float)      # (M + 1, 8): re, im per power
        env = np.maximum.accumulate(np.abs(v[1:M + 2])[::-1])[::-1]
        self.tiny_beyond = bool(env[-1] <= _CF_TINY)
        if self.tiny_beyond:
            self.direct = None
        if m4 is not None and math.isfinite(m4):
            # (+ 1e-14: rounding of the cubic's evaluation; the bound itself is attained near
            # s = 0, where the fourth derivative is ~ E Z^4)
            interp = _LAGRANGE_C * ds ** 4 * m4 + 1e-14
        else:   # no fourth moment: measure at the midpoints
            mid = (np.arange(M) + 0.5) * ds
            interp = 2.0 * float(np.max(np.abs(self(mid) - values_at(mid))))
        self.error = float(interp + value_error)
        # |phi(s)| <= exp(-q_c min(s, q_s0)^2 / 2) for every s >= 0 (env non-increasing): the
        # bound's cheap path for the many small terms of a long sum
        k = max(2, min(M, int(round(1.0 / ds))))
        sk = np.arange(1, k + 1) * ds
        with np.errstate(divide="ignore"):
            c = -2.0 * np.log(np.minimum(env[1:k + 1], 1.0)) / (sk * sk)
            self._env_log = np.log(np.minimum(env, 1.0))
        self.q_s0 = float(k * ds)
        self.q_c = float(max(np.min(c), 0.0))

    def __call__(self, s):
        s = np.asarray(s, dtype=float)
        out = self.at_nonneg(np.abs(s))
        return np.where(s < 0, np.conj(out), out)

    def at_nonneg(self, a):
        """phi at the frequencies ``a >= 0`` (array): the cell's cubic in Horner form."""
        a = np.asarray(a, dtype=float)
        out = _kernels().table_values(self.cells, np.ascontiguousarray(a.reshape(-1)), 1.0 / self.ds,
                                      self.M).reshape(a.shape)
        if a.size and float(a.max()) > self.s_max:
            beyond = a > self.s_max
            if self.direct is None:
                out[beyond] = 0.0
            else:
                out[beyond] = self.direct(a[beyond])
        return out

    def log_envelope(self, s):
        """log of the envelope at s >= 0 (array)."""
        s = np.asarray(s, dtype=float)
        i = np.minimum((s * (1.0 / self.ds)).astype(np.int64), self.M)
        out = self._env_log[i]
        beyond = s > self.s_max
        if beyond.any():
            with np.errstate(divide="ignore"):
                out = np.where(beyond, self._env_log[self.M] + np.log(self.s_max / np.maximum(s, 1e-300)), out)
        return out


_SERIES_M_MAX = 31           # highest cumulant order of a table's small-term series (Horner cost)


def _cumulants_from_moments(mom):
    """(kappa_0..n, the same recursion on |terms|: its rounding scale) from raw moments mom[0..n]
    (mom[0] = 1): kappa_m = mu_m - sum_{k<m} C(m-1, k-1) kappa_k mu_{m-k}."""
    n = mom.size - 1
    k = np.zeros(n + 1)
    ka = np.zeros(n + 1)
    for m in range(1, n + 1):
        acc = mom[m]
        acc_a = abs(mom[m])
        for j in range(1, m):
            c = math.comb(m - 1, j - 1)
            acc -= c * k[j] * mom[m - j]
            acc_a += c * ka[j] * abs(mom[m - j])
        k[m] = acc
        ka[m] = acc_a
    return k, ka


def _moments_from_cumulants(kappa):
    """Raw moments mu_0..n from cumulants kappa[0..n] (kappa[0] unused)."""
    n = kappa.size - 1
    mu = np.zeros(n + 1)
    mu[0] = 1.0
    for m in range(1, n + 1):
        mu[m] = sum(math.comb(m - 1, j - 1) * kappa[j] * mu[m - j] for j in range(1, m + 1))
    return mu


def _series_error(M, r, kappa, kappa_round, abs_next):
    """Bound on |phi(s) - exp(sum_{m<=M} kappa_m (is)^m / m!)| for |s| <= r (array): the Taylor
    remainder of phi, E|Z|^(M+1) r^(M+1) / (M+1)! (``abs_next``), plus the part of exp(K_M(s))
    beyond degree M, bounded by the same part of the majorant exp(sum |kappa_m| r^m / m!) (both
    expansions agree with phi's Taylor polynomial up to degree M), plus the coefficients' rounding."""
    r = np.asarray(r, dtype=float)
    k = np.array([0.0] + [(abs(kappa[m]) + 1e-14 * kappa_round[m]) / math.factorial(m) for m in range(1, M + 1)])
    # exp(sum_m k_m x^m) = sum_n C_n x^n: its coefficients to degree M (r enters as x = r)
    C = [1.0]
    for n in range(1, M + 1):
        C.append(sum(j * k[j] * C[n - j] for j in range(1, n + 1)) / n)
    with np.errstate(over="ignore", invalid="ignore"):
        lk = np.polyval(k[::-1], r)
        big = np.exp(np.minimum(lk, 700.0))
        tail = np.maximum(big - np.polyval(np.array(C)[::-1], r), 0.0) + 1e-15 * big   # (its rounding)
        rnd = 1e-14 * np.polyval(np.array([0.0] + [kappa_round[m] / math.factorial(m)
                                                    for m in range(1, M + 1)])[::-1], r)
        out = abs_next * r ** (M + 1) / math.factorial(M + 1) + tail + rnd
    return np.where(lk > 50.0, math.inf, out)


_SERIES_R = np.geomspace(1e-3, 4.0, 64)     # the radii a series is tried at, then refined


def _series_reach(M, kappa, kappa_round, a_next, allow):
    """The largest r (0: none) of :data:`_SERIES_R`, refined on 64 steps to the next, with the
    error of :func:`_series_error` <= ``allow`` at it and every grid radius below."""
    def last_ok(r):
        bad = np.flatnonzero(~(_series_error(M, r, kappa, kappa_round, a_next) <= allow))
        return bad[0] if bad.size else r.size
    n = last_ok(_SERIES_R)
    if n == 0:
        return 0.0
    if n == _SERIES_R.size:
        return float(_SERIES_R[-1])
    fine = np.linspace(_SERIES_R[n - 1], _SERIES_R[n], 66)[1:-1]
    m = last_ok(fine)
    return float(fine[m - 1]) if m else float(_SERIES_R[n - 1])


def moment_series(kappa, kappa_round, abs_moment, allow):
    """(c, r): c_m = kappa_m / m! (m = 0..M, c_0 = 0) and the largest r (:func:`_series_reach`,
    up to 4) with the error of :func:`_series_error` <= ``allow`` for every |s| <= r, over
    M = 7, 15, 23, 31 (the most reach); None when not even r = 1e-3 does.
    ``abs_moment(n)``: E|Z|^n (or an upper bound)."""
    best = None
    for M in range(7, min(_SERIES_M_MAX, kappa.size - 1) + 1, 8):
        a_next = abs_moment(M + 1)
        if not (math.isfinite(a_next) and np.all(np.isfinite(kappa[:M + 1]))):
            break
        r = _series_reach(M, kappa, kappa_round, a_next, allow)
        if r > 0.0 and (best is None or r > best[1]):
            best = (M, r)
    if best is None:
        return None
    M, r = best
    c = np.array([0.0] + [kappa[m] / math.factorial(m) for m in range(1, M + 1)])
    return c, r


def _node_series(x, w, allow):
    """:func:`moment_series` of the discrete distribution of nodes ``x``, weights ``w`` (a numerical
    table's values are exactly its cf: its moments are finite sums, its remainder bound exact)."""
    n = _SERIES_M_MAX + 1
    ax = np.abs(x)
    mom = np.array([float(w @ x ** m) for m in range(n + 1)])
    mom[0] = 1.0
    kappa, kround = _cumulants_from_moments(mom)
    return moment_series(kappa, kround, lambda m: float(w @ ax ** m) * (1.0 + 1e-13), allow)


def _raw_moment_series(mom, allow):
    """:func:`moment_series` from exact raw moments mom[0..n] of Z (odd M: E|Z|^(M+1) = mom[M+1])."""
    kappa, kround = _cumulants_from_moments(mom)
    return moment_series(kappa, kround, lambda m: float(mom[m]) * (1.0 + 1e-13), allow)


def _cumulant_series(kappa, allow):
    """:func:`moment_series` from exact cumulants (kappa[0..n]) whose even moments are sums of
    non-negative terms (gamma, logistic)."""
    mu = _moments_from_cumulants(kappa)
    kround = np.abs(kappa) * 1e2          # (the formulas' rounding, generously)
    # (odd M: M + 1 even, E|Z|^(M+1) = E Z^(M+1))
    return moment_series(kappa, kround, lambda m: float(mu[m]) * (1.0 + 1e-13), allow)


def _grid_values(fn, ds, s_max):
    """fn at s = -ds, 0, ds, ..., (M + 2) ds with M = ceil(s_max / ds)."""
    M = max(8, int(math.ceil(s_max / ds)))
    return fn(np.arange(-1, M + 3, dtype=float) * ds)


def _node_transform(x, w, ds, n):
    """sum_m w_m exp(i s x_m) at s = (j - 1) ds, j = 0..n-1, by blocks: exp(i (bB + j) ds x) =
    exp(i j ds x) exp(i bB ds x), so the whole table is one complex matrix product (B x N) @
    (N x blocks) instead of n N complex exponentials."""
    B = _CF_BLOCK
    nb = -(-n // B)
    inner = np.exp(1j * np.multiply.outer(np.arange(B) * ds, x))                 # (B, N)
    outer = np.exp(1j * np.multiply.outer(x, (np.arange(nb) * B - 1) * ds)) * w[:, None]  # (N, nb)
    return (inner @ outer).T.reshape(-1)[:n]


_COLUMNS = ("var", "k3", "k4", "err", "kind", "slo", "shi", "unif", "grp")
_DTYPES = (float, float, float, float, np.int8, float, float, float, np.int64)
#: group number of a source object (``grp`` column): sources sharing one standardised Source
#: object (scipy prototypes) share it, so the exact method groups a form's terms with numpy.
#: Weak values: a group disappears with its last source (the registry's rows hold them).
#: Residual sources get none (-1): their cf is closed form, nothing groups them, and each
#: linearisation makes a new one (two weak-dictionary entries per clip of a monitor's tick);
#: derived sources neither (their law is joint with their base's).
_GROUPS: weakref.WeakValueDictionary = weakref.WeakValueDictionary()
_GROUP_OF: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_NEXT_GROUP = [0]


def group_of(src) -> int:
    g = _GROUP_OF.get(src)
    if g is None:
        g = _NEXT_GROUP[0]
        _NEXT_GROUP[0] = g + 1
        _GROUP_OF[src] = g
        _GROUPS[g] = src
    return g


def group_source(g):
    """The Source object of group ``g``."""
    return _GROUPS[g]
_ALIGN = 128             # the registry's dense range starts at a multiple of this (= forms.BLOCK)
_OVERFLOW_COST = 16      # a live id moved out of the dense range must save this many slots
_MIN_CAPACITY = 4096     # dense slots kept after a compaction (~4 analyses' sources, 300 kB)
_COMPACT_AFTER = 4096    # released slots before a compaction (and at least as many as the live ones)


class ReleasedSourceError(LookupError):
    """A released source id was looked up (a value over it was kept past its owner's release)."""


class _IdColumn:
    """One per-source column indexed by *global* source id (ints, slices, id arrays).

    The registry stores ids ``[base, n)`` densely; the few live ids below ``base`` (sources kept
    alive while everything around them was released) sit in a small overflow table, and released
    ids below ``base`` read as 0 in slices (only zero coefficients of block-aligned vectors ever
    cover them) but raise :class:`ReleasedSourceError` when looked up individually."""
    __slots__ = ("_reg", "_j")

    def __init__(self, reg, j):
        self._reg = reg
        self._j = j

    @property
    def dtype(self):
        return self._reg._cols[self._j].dtype

    @property
    def shape(self):
        return (self._reg.n,)

    def __len__(self):
        return self._reg.n

    def __getitem__(self, key):
        reg = self._reg
        b = reg.base
        if type(key) is slice:
            start = key.start
            if start is not None and key.step is None and start >= b and key.stop is not None:
                return reg._cols[self._j][start - b:key.stop - b]
            start, stop, step = key.indices(max(reg.n, key.stop or 0))
            return self._gather(np.arange(start, stop, step), strict=False)
        if isinstance(key, (int, np.integer)):
            k = int(key)
            if k < 0:
                k += reg.n
            if k >= b:
                return reg._cols[self._j][k - b]
            return self._gather(np.array([k]), strict=True)[0]
        ids = np.asarray(key)
        if ids.dtype == bool:
            ids = np.flatnonzero(ids)
        if ids.size == 0 or int(ids.min()) >= b:
            return reg._cols[self._j][ids - b]
        return self._gather(ids, strict=True)

    def _gather(self, ids, strict):
        reg = self._reg
        b = reg.base
        col = reg._cols[self._j]
        out = np.zeros(ids.shape, dtype=col.dtype)
        hi = ids >= b
        out[hi] = col[ids[hi] - b]
        low = ids[~hi]
        ov = reg._ov_ids
        pos = np.minimum(np.searchsorted(ov, low), max(ov.size - 1, 0))
        found = ov[pos] == low if ov.size else np.zeros(low.shape, dtype=bool)
        if strict and not found.all():
            k = int(low[~found][0])
            raise ReleasedSourceError(f"source {k} was released from the registry")
        vals = np.zeros(low.shape, dtype=col.dtype)
        vals[found] = reg._ov_cols[self._j][pos[found]]
        out[~hi] = vals
        return out

    def __array__(self, dtype=None, copy=None):
        arr = self[0:self._reg.n]
        return arr if dtype is None else arr.astype(dtype)


class _SourceList:
    """The Source objects by global id (None for phantoms and released sources)."""
    __slots__ = ("_reg",)

    def __init__(self, reg):
        self._reg = reg

    def __len__(self):
        return self._reg.n

    def __getitem__(self, k):
        reg = self._reg
        k = int(k)
        if k < 0:
            k += reg.n
        if not 0 <= k < reg.n:
            raise IndexError(f"source id {k} out of range")
        if k >= reg.base:
            src = reg._src[k - reg.base]
            if src is LAZY_RESIDUAL:
                src = reg._src[k - reg.base] = reg._residual(k - reg.base)
            return src
        row = reg._overflow.get(k)
        if row is None:
            raise ReleasedSourceError(f"source {k} was released from the registry")
        return row[-1]

    def __setitem__(self, k, value):
        reg = self._reg
        k = int(k)
        if k >= reg.base:
            reg._src[k - reg.base] = value
        elif k in reg._overflow:
            row = reg._overflow[k]
            reg._overflow[k] = row[:-1] + (value,)


#: A registry slot whose Source object is a clip's ``ResidualSource`` not made yet: made from the
#: slot's ``err`` column on first access (``SourceRegistry.add_block``: a compiled analysis
#: registers hundreds per call, and only a few are ever looked up as objects).
LAZY_RESIDUAL = object()


class SourceRegistry:
    """Per-source data indexed by global source id.

    Ids are handed out in increasing order and never reused (coefficient vectors are laid out by
    id). Sources that no live value uses any more can be *released* (:meth:`release`); the
    registry then drops their Source objects and, once enough were released, compacts its storage
    to the range of ids still live, so a long-running program that releases what it merged away
    (the monitor's twin) keeps a bounded registry. ``var``, ``k3``, ``k4``, ``err``, ``kind``,
    ``slo``, ``shi``, ``unif`` and ``sources`` are indexed by global id as before.
    """

    def __init__(self, capacity: int = _MIN_CAPACITY):
        self.n = 0
        self.base = 0                      # the dense arrays hold ids [base, base + capacity)
        self._cols = [np.zeros(capacity, dtype=dt) for dt in _DTYPES]
        self._live = np.zeros(capacity, dtype=bool)
        self._src: list = []
        self._overflow: dict = {}          # live id < base -> (column values..., Source)
        self._ov_ids = np.zeros(0, dtype=np.int64)   # the overflow's ids (sorted) and columns
        self._ov_cols = [np.zeros(0, dtype=dt) for dt in _DTYPES]
        self._released = 0                 # released ids in the dense range
        for j, name in enumerate(_COLUMNS):
            setattr(self, name, _IdColumn(self, j))
        self.sources = _SourceList(self)

    # ---- sizes ------------------------------------------------------------------------------
    def live_count(self) -> int:
        """Sources not released (what the registry's memory is proportional to)."""
        return self.n - self.base - self._released + len(self._overflow)

    def stored_count(self) -> int:
        """Slots the registry currently stores (dense range + overflow)."""
        return self._cols[0].shape[0] + len(self._overflow)

    # ---- adding -----------------------------------------------------------------------------
    def _slot(self):
        i = self.n - self.base
        if i >= self._cols[0].shape[0]:
            if self._released * 2 >= i:
                self._compact()
                i = self.n - self.base
            if i >= self._cols[0].shape[0]:
                self._resize(max(2 * self._cols[0].shape[0], _ALIGN))
        return i

    def _resize(self, cap):
        i = self.n - self.base
        cap = cap + (-cap) % _ALIGN
        for j, old in enumerate(self._cols):
            new = np.zeros(cap, dtype=old.dtype)
            new[:i] = old[:i]
            self._cols[j] = new
        live = np.zeros(cap, dtype=bool)
        live[:i] = self._live[:i]
        self._live = live

    def add(self, src) -> int:
        real = src.var_weight > 0
        return self._add_row((src.var_weight, src.k3, src.k4, src.err_unit, src.kind_code,
                              src.lo if real else 0.0, src.hi if real else 0.0,
                              1.0 if src.kind == "uniform" else 0.0,
                              group_of(src) if real and src.kind not in ("residual", "derived") else -1), src)

    def add_phantom(self, err_unit: float) -> int:
        """Fast path for a zero-variance error-tracking source (no Source object)."""
        return self._add_row((0.0, 0.0, 0.0, err_unit, _PHANTOM_CODE, 0.0, 0.0, 0.0, -1), None)

    def add_residual(self, err_unit: float) -> int:
        """Fast path for a clip's Gaussian residual source: its registry row now (as :meth:`add`
        writes it), its ResidualSource object on first access (:data:`LAZY_RESIDUAL`; most are
        never looked up)."""
        return self._add_row((1.0, 0.0, 0.0, err_unit, _RESIDUAL_CODE, -math.inf, math.inf, 0.0, -1),
                             LAZY_RESIDUAL)

    def _add_row(self, row, src) -> int:
        """Register one source: its column values (``_COLUMNS`` order) and object; its id."""
        i = self._slot()
        for col, v in zip(self._cols, row):
            col[i] = v
        self._live[i] = True
        self._src.append(src)
        k = self.n
        self.n = k + 1
        return k

    def add_block(self, columns, sources) -> int:
        """Register ``len(sources)`` sources at once: ``columns`` the 9 per-source arrays in
        ``_COLUMNS`` order (the values :meth:`add` / :meth:`add_phantom` would write; a scalar
        for a column equal for all), ``sources``
        their Source objects (None for phantoms, :data:`LAZY_RESIDUAL` for a clip residual made
        on first access). Returns the first id; the ids are consecutive."""
        m = len(sources)
        first = self.n
        if m == 0:
            return first
        i = self._slot()
        if i + m > self._cols[0].shape[0]:
            self._resize(max(2 * self._cols[0].shape[0], i + m))
        for col, v in zip(self._cols, columns):
            col[i:i + m] = v      # (cast to the column's dtype)
        self._live[i:i + m] = True
        self._src.extend(sources)
        self.n = first + m
        return first

    def _residual(self, i):
        """The ResidualSource of a lazily registered clip residual at dense slot ``i``."""
        return ResidualSource(float(self._cols[3][i]), "clip")

    def align(self) -> None:
        """Let the next id start a block of ``_ALIGN`` ids (the skipped ids are never used).

        Forms lay their coefficients out by id in blocks, and numpy's and BLAS's sums group terms by
        their position: where in its block a computation's first source falls changes the last
        bits of its results (1 ulp in a loop analysis's power quantiles). An analysis that starts
        aligned gives the same bits whatever the process computed before."""
        pad = (-self.n) % _ALIGN
        if pad:
            # one block of released zero-variance slots (kind and group as add_phantom)
            first = self.add_block((0.0, 0.0, 0.0, 0.0, 9, 0.0, 0.0, 0.0, -1), [None] * pad)
            i = first - self.base
            self._live[i:i + pad] = False
            self._released += pad

    # ---- releasing --------------------------------------------------------------------------
    def release(self, ids) -> None:
        """Mark the sources ``ids`` as no longer used by any live value (their Source objects are
        dropped; their slots are reclaimed by a later compaction). Releasing an id twice, or an id
        some live value still has a non-zero coefficient on, is the caller's error: such a value
        can no longer be evaluated (``ReleasedSourceError``) once the slot is reclaimed."""
        b = self.base
        ids = np.unique(np.asarray(ids, dtype=np.int64))
        i = ids[(ids >= b) & (ids < self.n)] - b
        i = i[self._live[i]]
        self._live[i] = False
        src = self._src
        for j in i.tolist():
            src[j] = None
        self._released += int(i.size)
        ov_changed = False
        for k in ids[ids < b].tolist():
            if self._overflow.pop(k, None) is not None:
                ov_changed = True
        self._released_some(ov_changed)

    def _released_some(self, overflow_changed):
        """After a release: the overflow's arrays rebuilt if it lost ids; a compaction once the
        released slots are many and at least as many as the live ones."""
        if overflow_changed:
            self._overflow_arrays()
        if self._released >= max(_COMPACT_AFTER, self.n - self.base - self._released):
            self._compact()

    def release_range(self, first, stop) -> None:
        """:meth:`release` of the ids ``first`` .. ``stop - 1`` (the block of one analysis, those of
        its ids already released included), by slices rather than per id."""
        b = self.base
        i0, i1 = max(first, b) - b, max(min(stop, self.n), b) - b
        if i1 > i0:
            self._released += int(np.count_nonzero(self._live[i0:i1]))
            self._live[i0:i1] = False
            self._src[i0:i1] = [None] * (i1 - i0)
        gone = [k for k in self._overflow if first <= k < stop]
        for k in gone:
            del self._overflow[k]
        self._released_some(bool(gone))

    def _overflow_arrays(self):
        ids = sorted(self._overflow)
        self._ov_ids = np.array(ids, dtype=np.int64)
        self._ov_cols = [np.array([self._overflow[k][j] for k in ids], dtype=dt)
                         for j, dt in enumerate(_DTYPES)]

    def _compact(self):
        """Move the dense range up to the live ids (a few stragglers go to the overflow)."""
        b = self.base
        m = self.n - b
        live = np.flatnonzero(self._live[:m])
        if live.size:
            # keep ids >= live[k] dense, live[:k] in the overflow: minimise the stored size
            cost = (m - live) + _OVERFLOW_COST * np.arange(live.size)
            k = int(np.argmin(cost))
            new_b = b + int(live[k])
        else:
            k = 0
            new_b = self.n
        new_b -= new_b % _ALIGN
        moved = False
        for i in live[:k].tolist():
            if b + i < new_b:
                src = self._residual(i) if self._src[i] is LAZY_RESIDUAL else self._src[i]
                self._overflow[b + i] = tuple(col[i].item() for col in self._cols) + (src,)
                moved = True
        if moved:
            self._overflow_arrays()
        s = new_b - b
        keep = m - s
        cap = max(2 * keep, _MIN_CAPACITY)
        cap += (-cap) % _ALIGN
        if cap <= self._cols[0].shape[0] <= 4 * cap:
            # the same arrays, the kept slots shifted down (no fresh pages: an analysis compacts
            # the previous one's released block away every few calls); the slots past the kept
            # ones are zero again, as never-used slots (forms' blocks read a little past n)
            for col in self._cols:
                col[:keep] = col[s:m]
                col[keep:m] = 0
            self._live[:keep] = self._live[s:m]
            self._live[keep:m] = False
        else:
            for j, old in enumerate(self._cols):
                new = np.zeros(cap, dtype=old.dtype)
                new[:keep] = old[s:m]
                self._cols[j] = new
            live_arr = np.zeros(cap, dtype=bool)
            live_arr[:keep] = self._live[s:m]
            self._live = live_arr
        self._src = self._src[s:]
        self.base = new_b
        self._released = keep - int(np.count_nonzero(self._live[:keep]))


REGISTRY = SourceRegistry()

KIND_CODES = {"norm": 0, "uniform": 1, "laplace": 2, "logistic": 3, "expon": 4, "gamma": 5,
              "generic": 6, "empirical": 7, "residual": 8, "phantom": 9, "triang": 10, "t": 11,
              "mixture": 12, "derived": 13}
_RESIDUAL_CODE, _PHANTOM_CODE = KIND_CODES["residual"], KIND_CODES["phantom"]
#: scipy families with a closed-form cf; all but norm/uniform/laplace (evaluated in closed form
#: by the exact method's vectorised paths; Laplace's table only serves the cf bound) are
#: evaluated from a table of it (``CfTable``)
_CLOSED_KINDS = ("norm", "uniform", "laplace", "logistic", "expon", "gamma", "triang", "t")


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
        """phi_Z(t) from the source's cf table (``cf_table``; computed once per source)."""
        t = np.asarray(t, dtype=float)
        return self.cf_table()(t.reshape(-1)).reshape(t.shape)

    def cf_table(self):
        """The source's :class:`CfTable` (built on first use, then shared by every evaluation)."""
        tab = self.__dict__.get("_cf_tab")
        if tab is None:
            tab = self._cf_tab = self._make_cf_table()
        return tab

    def _make_cf_table(self):
        return _numeric_table(self)

    def _direct_cf(self, t):
        """phi_Z(t) by the normal-score quadrature over ``nodes()`` (no table)."""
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
        kind = family if family in _CLOSED_KINDS else "generic"
        if kind in ("triang", "t"):
            shapes, loc, scale = dist.dist._parse_args(*dist.args, **dist.kwds)
            self._shapes = tuple(float(np.asarray(v)) for v in shapes)
            self._loc, self._scale = float(np.asarray(loc)), float(np.asarray(scale))
            if kind == "triang":
                c = self._shapes[0]
                if not 1e-6 < c < 1.0 - 1e-6:   # degenerate triangles: numerical transform
                    kind = "generic"
                else:   # raw moments of Y on [0, 1] for the small-u series
                    y = dist.dist(c)
                    # (7 terms: truncation <= 0.05^8 / 8! ~ 1e-15 for |u| < 0.05; the closed
                    # form's cancellation there is ~ 1e-16 / u^2 <= 4e-14)
                    self._raw_moments_y = tuple(float(y.moment(n)) for n in range(1, 8))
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
        if self.kind in ("norm", "uniform", "laplace"):
            return self._closed_cf(t)
        ep = self.cf_table().exp_poly
        if ep is not None:   # an odd-df t: the closed form the forms' kernel evaluates (exp_poly)
            beta, p = ep
            x = beta * np.abs(np.asarray(t, dtype=float))
            return (np.exp(-x) * np.polyval(p[::-1], x)).astype(complex)
        return super().cf(t)     # the cf table (from the closed form, or numerical)

    def _make_cf_table(self):
        if self.kind in _CLOSED_KINDS:
            m4 = 3.0 + self.k4 if not self.heavy_tailed else None
            vals = _grid_values(self._closed_cf, _CF_DS, _CF_S_CLOSED)
            tab = CfTable(vals, _CF_DS, m4=m4, direct=self._closed_cf, values_at=self._closed_cf)
            tab.exp_poly = self.exp_poly()
            kappa = self.cumulants()
            if kappa is not None:
                tab.series = _cumulant_series(kappa, tab.error)
            elif self.kind == "triang":
                tab.series = _raw_moment_series(self._triang_moments(), tab.error)
            return tab
        return _numeric_table(self)

    def cumulants(self, n=_SERIES_M_MAX + 1):
        """kappa_0..n of Z in closed form (gamma, logistic; kappa_0 unused), else None."""
        m = np.arange(n + 1)
        if self.kind == "gamma":        # Y ~ gamma(a): kappa_m = (m - 1)! a; Z = (Y - a) / sqrt(a)
            a = self.shape
            k = np.array([0.0] + [math.factorial(j - 1) * a ** (1.0 - 0.5 * j) for j in m[1:]])
            k[1] = 0.0
            return k
        if self.kind == "logistic":     # log phi_Y = log Gamma(1 + it) + log Gamma(1 - it), Z = Y sqrt3 / pi
            k = np.zeros(n + 1)
            for j in range(2, n + 1, 2):
                k[j] = 2.0 * math.factorial(j - 1) * float(special.zeta(j)) * (3.0 / math.pi ** 2) ** (j // 2)
            return k
        return None

    def _triang_moments(self, n=_SERIES_M_MAX + 1):
        """E Z^m, m = 0..n, of a triangular source: Y on [0, 1] with mode c, u = Y - mu_Y, the
        density's two linear pieces integrated in closed form, / sigma_Y^m."""
        c = self._shapes[0]
        y = self.dist.dist(c)
        mu, sd = float(y.mean()), float(y.std())
        lo, mid, hi = -mu, c - mu, 1.0 - mu
        out = np.empty(n + 1)
        for m in range(n + 1):
            # (2 / c) int_lo^mid (u + mu) u^m du + (2 / (1 - c)) int_mid^hi ((1 - mu) - u) u^m du
            p1, p2 = m + 1, m + 2
            left = (mid ** p2 - lo ** p2) / p2 + mu * (mid ** p1 - lo ** p1) / p1
            right = (1.0 - mu) * (hi ** p1 - mid ** p1) / p1 - (hi ** p2 - mid ** p2) / p2
            out[m] = (2.0 / c * left + 2.0 / (1.0 - c) * right) / sd ** m
        out[0] = 1.0
        return out

    def exp_poly(self):
        """(beta, p) with phi_Z(s) = exp(-beta |s|) p(beta |s|), p a polynomial (coefficients
        ascending), for a Student t of odd df = 2m + 1 <= _EXP_POLY_MAX_DF; None otherwise.

        K_{m+1/2}(x) = sqrt(pi / (2x)) e^{-x} sum_{k<=m} (m+k)! / (k! (m-k)!) (2x)^{-k}, so the
        t's cf K_{nu/2}(x) x^{nu/2} / (Gamma(nu/2) 2^{nu/2-1}) at x = sqrt(nu) |u| is e^{-x} times
        sum_k (m+k)! / (k! (m-k)!) 2^{-k} x^{m-k}, divided by its value (2m)! / (m! 2^m) at x = 0;
        u = s scale / sigma. The form's kernel evaluates it per term in a few multiply-adds
        (``cf_kernels.exp_poly_phi``) instead of the table's interpolation."""
        if self.kind != "t" or self._loc != self.mu:
            return None
        nu = self._shapes[0]
        m2 = nu - 1.0
        if not (m2 == int(m2) and int(m2) % 2 == 0 and 3 <= nu <= _EXP_POLY_MAX_DF):
            return None
        m = int(m2) // 2
        f = math.factorial
        norm = f(2 * m) / (f(m) * 2.0 ** m)
        p = np.zeros(m + 1)
        for k in range(m + 1):
            p[m - k] = f(m + k) / (f(k) * f(m - k) * 2.0 ** k) / norm
        return math.sqrt(nu) * self._scale / self.sigma, p

    def _closed_cf(self, t):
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
        # loc-scale families: Z = (loc + scale Y - mu) / sigma, phi_Z(t) = e^{i t (loc - mu)/sigma}
        # phi_Y(t scale / sigma)
        u = t * (self._scale / self.sigma)
        shift = np.exp(1j * t * ((self._loc - self.mu) / self.sigma))
        if k == "triang":
            # Y triangular on [0, 1], mode c: phi(u) = -2 ((1 - c) - e^{iuc} + c e^{iu}) / (c (1 - c) u^2)
            # (-2 [(b - c) e^{iua} - (b - a) e^{iuc} + (c - a) e^{iub}] / ((b-a)(c-a)(b-c) u^2));
            # for |u| < 0.05 its Taylor series (the closed form cancels catastrophically there)
            c = self._shapes[0]
            with np.errstate(divide="ignore", invalid="ignore"):
                big = -2.0 * ((1.0 - c) - np.exp(1j * u * c) + c * np.exp(1j * u)) / (c * (1.0 - c) * u * u)
            small = np.ones(u.shape, dtype=complex)
            term = np.ones(u.shape, dtype=complex)
            for n, mn in enumerate(self._raw_moments_y, start=1):   # sum (iu)^n E Y^n / n!
                term = term * (1j * u) / n
                small = small + term * mn
            return shift * np.where(np.abs(u) < 0.05, small, big)
        if k == "t":
            # Student t with nu degrees of freedom: phi(u) = K_{nu/2}(sqrt(nu)|u|) (sqrt(nu)|u|)^{nu/2}
            # / (Gamma(nu/2) 2^{nu/2 - 1})   (Hurst 1995; in logs, with the scaled Bessel kve)
            nu = self._shapes[0]
            x = math.sqrt(nu) * np.abs(u)
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                lg = np.log(special.kve(0.5 * nu, np.maximum(x, 1e-300))) - x + 0.5 * nu * np.log(np.maximum(x, 1e-300)) \
                    - special.gammaln(0.5 * nu) - (0.5 * nu - 1.0) * math.log(2.0)
                r = np.where(x < 1e-12, 1.0, np.exp(lg))
            return shift * r
        raise AssertionError(f"no closed-form cf for {k}")  # pragma: no cover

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


_NUM_NODES = 8193           # normal-score nodes of the numerical transform
_NUM_ZMAX = 8.5             # (mass beyond |z| = 8.5: 2e-17)
_NUM_TOL = 1e-10            # the table ends where the tabulated values' error estimate exceeds this


def _numeric_table(src, ds=_CF_DS, s_cap=_CF_S_NUMERIC):
    """cf table of a source without a closed form: the normal-score quadrature
    ``phi(s) = sum_m w_m exp(i s x_m)``, ``x_m = Q_Z(Phi(z_m))`` on a uniform grid of
    ``_NUM_NODES`` normal scores ``z_m`` (trapezoid rule in z: exponentially convergent for a
    smooth quantile function, and exact in the tails where a density may be singular), all
    frequencies at once (``_node_transform``). The tabulated values' error is estimated by the
    same rule on every other node (the full rule converges much faster than that difference);
    the table stops where this estimate first exceeds ``_NUM_TOL`` (the quadrature no longer
    resolves the oscillation: heavier tails, larger s), at most at ``s_cap``; beyond it the
    table gives 0 and ``affine_law`` counts the envelope there as error."""
    z = np.linspace(-_NUM_ZMAX, _NUM_ZMAX, _NUM_NODES)
    w = np.exp(-0.5 * z * z)
    w /= w.sum()
    x = np.asarray(src.ppf_z(z), dtype=float)
    ok = np.isfinite(x)
    x, w = x[ok], w[ok] / w[ok].sum()
    x = x - float(x @ w)          # the quadrature's mean exactly 0 (Z is centred)
    M = max(8, int(math.ceil(s_cap / ds)))
    full = _node_transform(x, w, ds, M + 4)
    wh = w[::2] / w[::2].sum()
    half = _node_transform(x[::2] - float(x[::2] @ wh), wh, ds, M + 4)
    est = np.abs(full - half)
    bad = np.flatnonzero(est[1:] > _NUM_TOL)
    if bad.size:
        M = max(8, int(bad[0]) - 3)
    vals = full[:M + 4]
    value_error = float(est[:M + 4].max())
    m4 = 3.0 + src.k4 if (math.isfinite(src.k4) and not getattr(src, "heavy_tailed", False)) else None

    def direct(t):
        t = np.asarray(t, dtype=float)
        out = np.empty(t.shape, dtype=complex)
        step = max(1, 2 ** 21 // x.size)
        for s0 in range(0, t.size, step):
            out[s0:s0 + step] = np.exp(1j * np.multiply.outer(t[s0:s0 + step], x)) @ w
        return out

    # no direct continuation beyond the table (the quadrature there is slow and no longer
    # accurate): the exact method takes the factor as 0 and adds its envelope to the COS error
    tab = CfTable(vals, ds, m4=m4, value_error=value_error, direct=None, values_at=direct)
    # (the series stands for the same node sum the values are: within the interpolation's share)
    tab.series = _node_series(x, w, tab.error - value_error)
    return tab


def mixture(weights, components):
    """A :class:`Mixture` of frozen scipy.stats components (see there)."""
    return Mixture(weights, components)


class MixtureSource(Source):
    """A finite mixture of scipy sources, standardised. Exact cf (the weighted sum of the
    components' cfs, each shifted and scaled to the mixture's standardisation, tabulated like a
    closed form), cdf, quantile (``Mixture``), sampling and moments (from the components')."""
    kind = "mixture"

    def __init__(self, spec: Mixture, name=None):
        super().__init__(name)
        self.dist = spec
        self.family = "mixture"
        self.mu = spec.mean()
        self.sigma = spec.std()
        self.k3 = spec._skew
        self.heavy_tailed = not math.isfinite(spec._exkurt)
        self.k4 = 0.0 if self.heavy_tailed else spec._exkurt
        lo, hi = spec.support()
        self.lo = (lo - self.mu) / self.sigma
        self.hi = (hi - self.mu) / self.sigma
        self.bounded = math.isfinite(self.lo) and math.isfinite(self.hi)
        self.heavy = not self.bounded
        self._parts = [(float(w), make_source(c)) for w, c in zip(spec.weights, spec.components)]

    def describe(self):
        return f"{self.dist!r}(mean={self.mu:.6g}, std={self.sigma:.6g})"

    def _closed_cf(self, t):
        t = np.asarray(t, dtype=float)
        out = np.zeros(t.shape, dtype=complex)
        for w, src in self._parts:
            out += w * np.exp(1j * t * ((src.mu - self.mu) / self.sigma)) * src.cf(t * (src.sigma / self.sigma))
        return out

    def _make_cf_table(self):
        vals = _grid_values(self._closed_cf, _CF_DS, _CF_S_CLOSED)
        err = sum(w * (src.cf_table().error if src.kind not in ("norm", "uniform", "laplace") else 0.0)
                  for w, src in self._parts)
        return CfTable(vals, _CF_DS, m4=None if self.heavy_tailed else 3.0 + self.k4,
                       value_error=err, direct=self._closed_cf, values_at=self._closed_cf)

    def ppf_z(self, z):
        z = np.asarray(z, dtype=float)
        lower = self.dist.ppf(special.ndtr(np.minimum(z, 0.0)))
        upper = self.dist.isf(special.ndtr(-np.maximum(z, 0.0)))
        return (np.where(z <= 0, lower, upper) - self.mu) / self.sigma

    def cdf(self, x):
        return self.dist.cdf(self.mu + self.sigma * np.asarray(x, dtype=float))

    def sample(self, rng, n):
        return (self.dist.rvs(size=n, random_state=rng) - self.mu) / self.sigma


def isj_bandwidth(z):
    """Improved Sheather-Jones bandwidth (Botev, Grotowski & Kroese, Ann. Stat. 38, 2010) of the
    sample ``z``: the fixed point t = xi gamma^[7](t) of the plug-in equations for the Gaussian
    KDE's AMISE-optimal bandwidth, solved on the sample's DCT over a 2^14-bin histogram. Unlike
    Silverman's rule it assumes nothing about the shape (no normal reference), so multimodal data
    are not oversmoothed. Written here: neither scipy nor any installed package provides it
    (scipy's gaussian_kde offers Scott/Silverman only). Returns None when the equation has no
    root (e.g. data on very few distinct values)."""
    from scipy import fft as _fft
    from scipy.optimize import brentq
    n_bins = 2 ** 14
    lo, hi = float(z.min()), float(z.max())
    span = hi - lo
    lo, hi = lo - span / 10.0, hi + span / 10.0
    R = hi - lo
    hist, _ = np.histogram(z, bins=n_bins, range=(lo, hi))
    a = _fft.dct(hist / z.size, type=2)
    k2 = np.arange(1, n_bins, dtype=float) ** 2
    a2 = (a[1:] / 2.0) ** 2
    N = z.size

    keep = a2 > 1e-300 * a2.max()       # (terms that are exactly 0 change nothing)
    k2, a2 = k2[keep], a2[keep]
    ka = {s: k2 ** s * a2 for s in range(2, 8)}
    pk2 = -k2 * math.pi ** 2

    def term(s, t):
        # sum_k k^(2s) a_k^2 exp(-k^2 pi^2 t) over the terms above exp(-700) (denormals are slow)
        n = int(np.searchsorted(k2, 700.0 / (math.pi ** 2 * t))) if t > 0 else k2.size
        return 2.0 * math.pi ** (2 * s) * float(np.sum(ka[s][:n] * np.exp(pk2[:n] * t)))

    def xi_gamma(t):
        ell = 7
        f = term(ell, t)
        for s in range(ell - 1, 1, -1):
            K0 = float(np.prod(np.arange(1, 2 * s, 2))) / math.sqrt(2.0 * math.pi)
            const = (1.0 + 0.5 ** (s + 0.5)) / 3.0
            time = (2.0 * const * K0 / (N * f)) ** (2.0 / (3.0 + 2.0 * s))
            f = term(s, time)
        return t - (2.0 * N * math.sqrt(math.pi) * f) ** (-0.4)

    grid = [1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 0.1]
    vals = [xi_gamma(t) for t in grid]
    for (t0, v0), (t1, v1) in zip(zip(grid, vals), zip(grid[1:], vals[1:])):
        if np.isfinite(v0) and np.isfinite(v1) and v0 < 0 <= v1:
            return math.sqrt(brentq(xi_gamma, t0, t1, xtol=1e-14, rtol=1e-10)) * R
    return None


_GRID_N = 8192      # samples above this size use the density grid (binned, FFT convolution)
_GRID_BINS = 2 ** 15


class EmpiricalSource(Source):
    """Variance-preserving Gaussian-kernel smoothing of a 1-D sample (see module docstring).

    Bandwidth: the improved Sheather-Jones rule (``isj_bandwidth``; Silverman's rule of thumb
    when it has no root), or ``bandwidth`` (natural units), or ``bandwidth="silverman"``. For
    more than ``_GRID_N`` samples the points are linearly binned onto ``_GRID_BINS`` cells and
    the cdf, density and partial expectation are tabulated by FFT convolution with the kernel's
    (cdf, pdf) once; the binning moves each point by at most half a cell keeping its mass and
    mean, so the tabulated cdf is within ``dx^2 / (8 h^2) max|phi'|`` of the exact KDE's."""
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
        h = None
        self.bandwidth_rule = "given"
        if bandwidth is None:
            h = isj_bandwidth(z)
            self.bandwidth_rule = "isj"
            if h is not None and not 0 < h < 1:
                h = None
        if h is None and (bandwidth is None or bandwidth == "silverman"):
            q75, q25 = np.percentile(z, [75, 25])
            spread = min(1.0, (q75 - q25) / 1.34) if q75 > q25 else 1.0
            h = 0.9 * spread * x.size ** (-0.2)
            self.bandwidth_rule = "silverman"
        elif h is None:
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
        z2 = z * z      # (np.sum, not a BLAS dot: ~100x faster on a loaded machine here)
        self.k3 = float(lam ** 3 * np.sum(z2 * z) / z.size)
        self.k4 = float(lam ** 4 * (np.sum(z2 * z2) / z.size - 3.0))
        self.n_samples = x.size
        # cf support: for large samples the points linearly binned onto 2^14 cells (each point's
        # mass and mean kept, so |d phi(s)| <= (s dx)^2 / 8 before the kernel's exp(-h^2 s^2/2):
        # <= dx^2 / (4 e h^2) in all)
        self._cf_bin_err = 0.0
        if x.size > _GRID_N:
            G = 2 ** 14
            lo, hi = float(self.points[0]), float(self.points[-1])
            dx = (hi - lo) / (G - 1)
            pos = (self.points - lo) / dx
            i = np.minimum(pos.astype(np.int64), G - 2)
            f = pos - i
            wts = np.bincount(i, 1.0 - f, G) + np.bincount(i + 1, f, G)
            keep = wts > 0
            self._cf_pts = (lo + dx * np.arange(G))[keep]
            self._cf_w = wts[keep] / x.size
            self._cf_bin_err = dx * dx / (4.0 * math.e * h * h)
            self._grid = self._make_grid()
        else:
            self._cf_pts = self.points
            self._cf_w = np.full(x.size, 1.0 / x.size)
            self._grid = None

    def _make_grid(self):
        """(grid, cdf, pdf, partial expectation) of the KDE on a uniform grid: linear binning +
        FFT convolution with the kernel's cdf / pdf (kernel cut at 9 h: mass beyond 2e-19)."""
        from scipy.signal import fftconvolve
        h = self.h
        lo, hi = self.points[0] - 9.5 * h, self.points[-1] + 9.5 * h
        G = _GRID_BINS
        g = np.linspace(lo, hi, G)
        dx = g[1] - g[0]
        pos = (self.points - lo) / dx
        i = np.minimum(pos.astype(np.int64), G - 2)
        f = pos - i
        w = np.bincount(i, 1.0 - f, G) + np.bincount(i + 1, f, G)
        w /= self.points.size
        m = int(math.ceil(9.0 * h / dx))
        u = np.arange(-m, m + 1) * dx / h
        k_cdf = special.ndtr(u)
        k_pdf = np.exp(-0.5 * u * u) / (math.sqrt(2 * math.pi) * h)
        below = np.concatenate((np.zeros(m + 1), np.cumsum(w)[:G - m - 1]))   # bins < i - m
        cdf = fftconvolve(w, k_cdf)[m:m + G] + below
        pdf = fftconvolve(w, k_pdf)[m:m + G]
        # E[Z; Z <= x] = sum_b w_b (c_b Phi(d) - h phi(d)), d = (x - c_b) / h
        wc = w * g
        below_c = np.concatenate((np.zeros(m + 1), np.cumsum(wc)[:G - m - 1]))
        pe = fftconvolve(wc, k_cdf)[m:m + G] + below_c - h * h * pdf
        cdf = np.maximum.accumulate(np.clip(cdf, 0.0, 1.0))
        return g, cdf, np.maximum(pdf, 0.0), pe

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

    def _make_cf_table(self):
        # the (binned) sample cf on the grid in one matrix product, times the kernel's cf; the
        # table ends where the kernel's factor is below 1e-17 (or at 64), the exact sum beyond
        s_max = min(_CF_S_NUMERIC, 8.8 / self.h)
        M = max(8, int(math.ceil(s_max / _CF_DS)))
        sg = np.arange(-1, M + 3, dtype=float) * _CF_DS
        vals = _node_transform(self._cf_pts, self._cf_w, _CF_DS, M + 4) * np.exp(-0.5 * self.h ** 2 * sg * sg)
        return CfTable(vals, _CF_DS, m4=3.0 + self.k4, value_error=self._cf_bin_err, direct=self.cf,
                       values_at=self.cf)

    def cdf(self, x):
        x = np.asarray(x, dtype=float)
        if self._grid is not None:
            g, F, f, _ = self._grid
            from .cos import _hermite
            v = np.clip(_hermite(g[0], g[1] - g[0], F, f, x), 0.0, 1.0)
            return np.where(x <= g[0], 0.0, np.where(x >= g[-1], 1.0, v))
        flat = x.reshape(-1)
        out = np.empty(flat.shape)
        step = max(1, 2 ** 22 // self.points.size)
        for s in range(0, flat.size, step):
            out[s:s + step] = special.ndtr(
                np.subtract.outer(flat[s:s + step], self.points) / self.h).mean(axis=1)
        return out.reshape(x.shape)

    def pdf(self, x):
        x = np.asarray(x, dtype=float)
        if self._grid is not None:
            g, _, f, _ = self._grid
            return np.interp(x, g, f, left=0.0, right=0.0)
        d = np.subtract.outer(x, self.points) / self.h
        return (np.exp(-0.5 * d * d) / (math.sqrt(2 * math.pi) * self.h)).mean(axis=-1)

    def partial_expectation(self, x):
        x = np.asarray(x, dtype=float)
        if self._grid is not None:
            g, _, _, pe = self._grid
            out = np.interp(x, g, pe, left=0.0, right=0.0)
            return np.where(np.isinf(x), 0.0, out)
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
        if self._grid is not None:
            g, F, _, _ = self._grid
            keep = np.concatenate(([True], np.diff(F) > 0))
            return np.interp(u, F[keep], g[keep])
        lo = self.points[0] - 12 * self.h
        hi = self.points[-1] + 12 * self.h
        grid = np.linspace(lo, hi, 8193)
        F = self.cdf(grid)
        return np.interp(u, F, grid)

    def sample(self, rng, n):
        idx = rng.integers(0, self.points.size, n)
        return self.points[idx] + self.h * rng.standard_normal(n)


class _ApproximationSource(Source):
    """A source an approximation adds: centred, no higher cumulants, standard deviation
    ``SIGMA``, carrying ``err_unit`` of W1 error per unit coefficient."""
    heavy = False
    SIGMA = 1.0

    def __init__(self, err_unit, what=""):
        super().__init__(what)
        self.err_unit = float(err_unit)
        self.k3 = 0.0
        self.k4 = 0.0
        self.mu = 0.0
        self.sigma = self.SIGMA


class ResidualSource(_ApproximationSource):
    """Gaussian remainder of a statistical linearisation (mean 0, variance 1 standardised)."""
    kind = "residual"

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


#: A derived source's nodes of weight below this are left out of its cf correction: each adds at
#: most 2 w to |phi| (``DerivedSource.dropped``, counted in the law's numeric error); the split's
#: nodes reach weights of ~1e-19 in the far tails. Measured on the t(5) loop: 31 % of the nonzero
#: nodes lie below 1e-12 and weigh 7e-12 per derived source (1e-9 of a law's numeric error budget
#: at ~100 derived terms), so the pair kernel's work falls by a third for that
DERIVED_MIN_WEIGHT = 1e-12


class DerivedFamily:
    """A base source's node values and those of the derived sources one linearisation made of it
    (orthonormal on the nodes: the base's x and each g_i, mean 0), for the cumulants' cross terms:
    the moment tensors of (x, g_1, ..., g_d) padded to FAMILY_SIZE rows (``tensors``)."""
    __slots__ = ("w", "rows", "_tensors", "_parts", "_packed")

    def __init__(self, x, w):
        self.w = w
        self.rows = [x]
        self._tensors = None
        self._parts = []            # per derived source (M, active, const, lin)
        self._packed = None

    def add(self, g, M, active, const, lin) -> int:
        """Add a derived source's values ``g`` = M - const - lin x (``active``: the nodes of its
        correction); its row index."""
        self.rows.append(g)
        self._parts.append((M, active, const, lin))
        self._tensors = self._packed = None
        return len(self.rows) - 1

    def packed(self):
        """(x, w, M, const, lin) over the union of the members' active nodes, for
        ``PairFactors``: M one row per member (rows FAMILY_SIZE - 1, zeros beyond the members),
        const and lin likewise; None beyond that size."""
        if len(self.rows) > FAMILY_SIZE:
            return None
        if self._packed is None:
            used = np.zeros(self.w.size, dtype=bool)
            for _, active, _, _ in self._parts:
                used[active] = True
            idx = np.flatnonzero(used)
            F = FAMILY_SIZE - 1
            M, const, lin = np.zeros((F, idx.size)), np.zeros(F), np.zeros(F)
            for i, (Mi, _, ci, li) in enumerate(self._parts):
                M[i], const[i], lin[i] = Mi[idx], ci, li
            self._packed = (self.rows[0][idx], self.w[idx], M, const, lin)
        return self._packed

    def tensors(self):
        """(T3, T4): E[V_i V_j V_k] and E[V_i V_j V_k V_l] over the nodes, V the rows padded with
        zero rows to FAMILY_SIZE; None beyond that size."""
        if len(self.rows) > FAMILY_SIZE:
            return None
        if self._tensors is None:
            F = FAMILY_SIZE
            V = np.zeros((F, self.w.size))
            V[:len(self.rows)] = self.rows
            VVw = (V[:, None, :] * V[None, :, :]).reshape(F * F, -1) * self.w    # (two small products)
            self._tensors = ((VVw @ V.T).reshape(F, F, F),
                             (VVw @ (V[:, None, :] * V[None, :, :]).reshape(F * F, -1).T).reshape(F, F, F, F))
        return self._tensors


#: rows of a DerivedFamily's moment tensors: the base and a clip's two thresholds' derived parts
FAMILY_SIZE = 3


def common_family(derived):
    """The DerivedFamily of derived terms [(DerivedSource, b)] when they all come from one
    linearisation (the usual case), else None."""
    fam = derived[0][0].family
    return fam if all(d.family is fam for d, _ in derived) else None


class DerivedSource(Source):
    """A standardised function ``G = g(Z)`` of another source ``Z`` (its *base*, registry id
    ``base_id``): mean 0, variance 1 and uncorrelated with ``Z`` and with every other source, so a
    form's variance and covariances stay sums over its terms as for independent sources; only its
    joint law with ``Z`` is not a product (``affine_law``: the pair's cf by quadrature over Z's
    nodes, the cumulants' cross terms). Made by a clip's linearisation (``clip._TailRemainders``:
    the part of the clip's remainder that is a function of the form's dominant source).

    ``g`` is given on the base's quadrature nodes ``x`` (weights ``w``; mean 0 and variance 1 on
    them) as ``g(x) = M(x) - const - lin x``, ``M`` non-zero only on a tail of the nodes (a clip's
    excess is 0 on one side of its threshold, linear far on the other), so few nodes add anything
    beyond the base's own cf: ``active`` those of them of weight >= DERIVED_MIN_WEIGHT,
    ``dropped`` the weight of the others (each moves the cf correction by at most 2 w).

    It carries no error unit of its own: evaluated jointly with its base its law is the
    linearisation's (whose error the clip's other sources carry); a law that takes it as an
    independent Gaussian instead (``affine_law.DERIVED_JOINT_MAX``) adds E|b G - b N| <=
    |b| (1 + sqrt(2/pi)) to its approximation error."""
    kind = "derived"
    heavy = True

    def __init__(self, base, base_id, x, w, M, const, lin, family=None, what=""):
        """``family``: the DerivedFamily of the base's other derived sources from the same
        linearisation (a new one when None)."""
        super().__init__(what)
        self.base, self.base_id = base, int(base_id)
        self.x, self.w = x, w
        self.M, self.const, self.lin = M, float(const), float(lin)
        g, self.k3, self.k4, self.active, self.dropped = _kernels().derived_terms(
            M, self.const, self.lin, x, w, DERIVED_MIN_WEIGHT)
        self._g = g
        self.mu, self.sigma = 0.0, 1.0
        self.family = DerivedFamily(x, w) if family is None else family
        self.index = self.family.add(g, M, self.active, self.const, self.lin)

    def values(self):
        """g at every node of the base (read-only)."""
        return self._g

    def cf(self, t):
        """phi_G(t): the pair's cf (:func:`pair_cf`) with the base's coefficient 0."""
        t = np.asarray(t, dtype=float)
        return pair_cf(self.base, 0.0, [(self, 1.0)], np.ascontiguousarray(t.reshape(-1))).reshape(t.shape)

    def sample(self, rng, n):
        raise TypeError("a derived source is a function of its base source: it has no samples "
                        "of its own (sample the base's value)")

    def describe(self):
        return f"derived({self.name})"


def pair_terms(a, derived):
    """(a', c', the nodes where some M_i is non-zero, M = sum b_i M_i on them) of ``a Z + sum_i b_i
    G_i`` for a base source Z and derived sources G_i = M_i(Z) - const_i - lin_i Z of it
    (``derived``: [(DerivedSource, b_i)], all on Z's nodes): a' = a - sum b_i lin_i,
    c' = -sum b_i const_i."""
    d0 = derived[0][0]
    a1 = a - sum(b * d.lin for d, b in derived)
    c1 = -sum(b * d.const for d, b in derived)
    if len(derived) == 1:
        return a1, c1, d0.active, derived[0][1] * d0.M[d0.active]
    used = np.zeros(d0.x.size, dtype=bool)
    for d, _ in derived:
        used[d.active] = True
    idx = np.flatnonzero(used)
    M = np.zeros(idx.size)
    for d, b in derived:
        M += b * d.M[idx]
    return a1, c1, idx, M


def _pack(terms, nodes):
    """(a', B, first, X, W, Mrows) of pairs' :func:`pair_terms` as ``cf_kernels.pairs_phi`` takes
    them: pair p's nodes ``first[p]:first[p + 1]`` of X and W (from ``nodes[p]``, its base's (x, w):
    the split orders them by the sign of the dominant coefficient), its M as the one row of Mrows
    there (B = 1)."""
    first = np.zeros(len(terms) + 1, dtype=np.int64)
    for p, tm in enumerate(terms):
        first[p + 1] = first[p] + tm[2].size
    return (np.array([tm[0] for tm in terms]), np.ones((len(terms), 1)), first,
            np.concatenate([x[tm[2]] for tm, (x, _) in zip(terms, nodes)]),
            np.concatenate([w[tm[2]] for tm, (_, w) in zip(terms, nodes)]),
            np.concatenate([tm[3] for tm in terms])[None, :])


def pair_cf(base, a, derived, t, dt=0.0):
    """phi(t) of ``a Z + sum_i b_i G_i`` (:func:`pair_terms`) at the real frequencies ``t`` (1-D;
    ``dt`` > 0: ascending integer multiples of it): exp(i t c') [phi_Z(a' t) + sum_n w_n
    exp(i t a' x_n) (exp(i t M_n) - 1)], the base's own cf (its table, its direct cf beyond) and
    the node quadrature of the correction over the nodes where some M_i is non-zero
    (``cf_kernels.pairs_phi``), packed as :class:`PairFactors` packs a law's pairs."""
    packed, c1 = _pack_pairs([(base, a, derived)])
    out = _table_plus_correction(base.cf_table(), packed, t, dt)
    if c1 != 0.0:
        out *= np.exp(1j * c1 * t)
    return out


def _table_plus_correction(tab, packed, t, dt):
    """phi_Z(a' t) + the node correction of ONE pair's packing (its table, its direct cf beyond)."""
    out = np.ones(t.size, dtype=complex)
    _kernels().pairs_phi(out, t, dt, *packed, tab.cells, 1.0 / tab.ds, tab.M, tab.s_max, False)
    a1 = float(packed[0][0])
    out += tab(a1 * t) if a1 != 0.0 else 1.0
    return out


def _select(packed, pairs):
    """The packing of the pairs ``pairs`` (positions) of a :func:`_pack_pairs` packing."""
    a1, B, first, X, W, Mrows = packed
    sel = np.concatenate([np.arange(first[p], first[p + 1]) for p in pairs])
    sub = np.concatenate(([0], np.cumsum(np.diff(first)[pairs])))
    return a1[pairs], B[pairs], sub, X[sel], W[sel], Mrows[:, sel]


class PairFactors:
    """The product of the joint cf factors of a form's pairs (a base source and its derived terms:
    :func:`pair_cf` each), set up once per law: the pairs of one base table in one compiled call
    (``cf_kernels.pairs_phi``); a pair whose base factor would reach beyond its table where the
    table has a direct cf, as :func:`pair_cf` (the direct cf there). ``pairs``: [(base Source, a,
    derived)]."""

    def __init__(self, pairs):
        by_table = {}
        for base, a, derived in pairs:
            tab = base.cf_table()
            by_table.setdefault(id(tab), (tab, []))[1].append((base, a, derived))
        self.c1 = 0.0
        self._parts = []
        for tab, members in by_table.values():
            packed, c1 = _pack_pairs(members)
            self.c1 += c1
            self._parts.append((tab, packed))

    def multiply(self, out, t, dt=0.0):
        """out *= the product at the frequencies ``t`` (as :func:`pair_cf`'s)."""
        pairs_phi = _kernels().pairs_phi
        t_max = float(np.abs(t).max()) if t.size else 0.0
        for tab, packed in self._parts:
            far = (np.abs(packed[0]) * t_max > tab.s_max) if tab.direct is not None else None
            if far is not None and far.any():
                # (rare: the base's direct cf beyond its table) those pairs one by one as
                # pair_cf, the others as usual
                for p in np.flatnonzero(far).tolist():
                    out *= _table_plus_correction(tab, _select(packed, [p]), t, dt)
                near = np.flatnonzero(~far)
                if not near.size:
                    continue
                packed = _select(packed, near)
            pairs_phi(out, t, dt, *packed, tab.cells, 1.0 / tab.ds, tab.M, tab.s_max, True)
        if self.c1 != 0.0:
            out *= np.exp(1j * self.c1 * t)
        return out


def _pack_pairs(members):
    """((a', B, first, X, W, Mrows) as ``cf_kernels.pairs_phi`` takes them, sum c') of pairs
    [(base, a, derived)]. The usual case, each pair's derived terms from one linearisation: the
    family's nodes and rows (``DerivedFamily.packed``; a term the form does not hold has B = 0),
    a few array operations for every pair at once; else :func:`_pack` of their
    :func:`pair_terms`."""
    fams = [common_family(derived) for _, _, derived in members]
    packs = [None if f is None else f.packed() for f in fams]
    if any(pk is None for pk in packs):
        terms = [pair_terms(a, derived) for _, a, derived in members]
        nodes = [(derived[0][0].x, derived[0][0].w) for _, _, derived in members]
        return _pack(terms, nodes), sum(tm[1] for tm in terms)
    B = np.zeros((len(members), FAMILY_SIZE - 1))
    for p, (_, _, derived) in enumerate(members):
        for d, b in derived:
            B[p, d.index - 1] += b
    A = np.array([a for _, a, _ in members])
    a1 = A - (B * np.array([pk[4] for pk in packs])).sum(axis=1)
    c1 = -float((B * np.array([pk[3] for pk in packs])).sum())
    first = np.concatenate(([0], np.cumsum([pk[0].size for pk in packs])))
    return (a1, B, first, np.concatenate([pk[0] for pk in packs]), np.concatenate([pk[1] for pk in packs]),
            np.concatenate([pk[2] for pk in packs], axis=1)), c1


class PhantomSource(_ApproximationSource):
    """Zero-variance marker carrying the sensitivity to an approximation's error."""
    kind = "phantom"
    var_weight = 0.0
    SIGMA = 0.0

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
#: Size limit of the two caches above: each entry keeps a frozen scipy
#: distribution (a few kB) or a prototype with its quadrature table (64 kB) alive; the least
#: recently used entry is dropped first.
_CACHE_MAX = 128
#: Every prototype still alive (held by a registry row, a value, a cached compiled noise) by key:
#: a law evicted from _PROTOTYPES but still in use keeps its one Source object, and so its group
#: number (``grp``), instead of a second object and group for the same law.
_LIVE_PROTOTYPES: weakref.WeakValueDictionary = weakref.WeakValueDictionary()


def make_source(spec, bandwidth=None, name=None) -> Source:
    """Build a Source from a frozen scipy.stats continuous distribution or a 1-D sample array.

    Scipy sources with the same family and parameters share one (immutable, standardised)
    Source object -- moments, quadrature nodes, TTR atoms -- so creating a new independent
    source per control tick is cheap; independence comes from the distinct registry ids and
    graph nodes, not from distinct objects.
    """
    hit = _BY_ID.get(id(spec))
    if hit is not None and hit[0] is spec:
        if len(_BY_ID) > 1:
            _BY_ID[id(spec)] = _BY_ID.pop(id(spec))   # least recently used entries go first
        return hit[1]
    if isinstance(spec, Mixture):
        src = MixtureSource(spec, name=name)
        if len(_BY_ID) >= _CACHE_MAX:
            del _BY_ID[next(iter(_BY_ID))]
        _BY_ID[id(spec)] = (spec, src)
        return src
    if hasattr(spec, "dist") and hasattr(spec, "rvs") and hasattr(spec, "stats"):
        if not isinstance(getattr(spec, "dist", None), stats.rv_continuous):
            raise TypeError("source: only continuous scipy.stats distributions are supported "
                            f"(got {type(getattr(spec, 'dist', spec)).__name__}); for discrete "
                            "data pass the samples as an array")
        key = _proto_key(spec)
        proto = _PROTOTYPES.pop(key, None) if key is not None else None
        if proto is None and key is not None:
            proto = _LIVE_PROTOTYPES.get(key)
        if proto is None:
            proto = ScipySource(spec)
            proto.nodes()  # compute the shared quadrature table once
            if key is not None:
                _LIVE_PROTOTYPES[key] = proto
        if key is not None:
            if len(_PROTOTYPES) >= _CACHE_MAX:
                del _PROTOTYPES[next(iter(_PROTOTYPES))]
            _PROTOTYPES[key] = proto
        if len(_BY_ID) >= _CACHE_MAX:
            del _BY_ID[next(iter(_BY_ID))]
        _BY_ID[id(spec)] = (spec, proto)   # keeps spec alive, so its id is not reused
        return proto
    if isinstance(spec, np.ndarray) and not spec.flags.writeable and bandwidth is None and name is None:
        # a read-only sample array cannot change: like a scipy law, one Source (bandwidth, cf table)
        # serves every new source drawn from it (a learned noise: one per control tick)
        src = EmpiricalSource(spec)
        if len(_BY_ID) >= _CACHE_MAX:
            del _BY_ID[next(iter(_BY_ID))]
        _BY_ID[id(spec)] = (spec, src)
        return src
    if isinstance(spec, (list, tuple, np.ndarray)):
        return EmpiricalSource(spec, bandwidth=bandwidth, name=name)
    raise TypeError(f"source: expected a frozen scipy.stats continuous distribution or a 1-D "
                    f"array of samples, got {type(spec).__name__}")
