"""The exact law of an affine form: cumulants, characteristic function, COS density, quadrature.

Used by the ``exact`` evaluator (``core.exact``) and by the linearisation of nonlinear steps
(``linearise``, ``clip``), which need E[g(v)] over the exact distribution of v.

For ``v = c + sum_j a_j Z_j`` with independent standardised sources, the cumulants are exact
(``kappa_r = sum_j a_j^r kappa_r(Z_j)``, ``kappa_1 = c``) and the characteristic function is
``phi_v(t) = exp(i c t) prod_j phi_j(a_j t)``. Gaussian terms (sources and linearisation
residuals) are merged into one variance; uniform terms use ``sinc`` (with a cumulant series for
the many small terms of a long sum); Laplace terms ``1/(1 + a^2 t^2 / 2)``; others the cf table of
their source (``sources.CfTable``: computed once per source, interpolated; its error bound joins
the COS error), one table per group of terms sharing a source, the group's small terms by the
table's cumulant series on their power sums (``CfTable.series``, within the same error bound).
The per-frequency products, the bound and the COS coefficients run as compiled loops
(``cf_kernels``: one fused pass over the terms per frequency; a chunk of the COS loop's frequencies
is two calls, its bound and then the cf where the bound is not negligible; the loop's truncation
estimate sums in numpy's pairwise order, so the term count and every number keep numpy's bits).
Frequencies where a cheap bound on ``|phi|`` is negligible are not computed (``_CharFunction``).
A source with *derived* terms (``sources.DerivedSource``: functions of it, uncorrelated with it,
made by a clip's linearisation) is one factor with them, their joint cf (``sources.pair_cf``: the
source's own table plus a node sum over the few nodes where the derived terms are non-linear;
a form's pairs in one compiled call per base table, ``sources.PairFactors``), and the cumulants
get the pairs' cross terms (:func:`derived_cross_cumulants`); such forms take the Python loop
below.

The density is recovered with the COS method (Fang & Oosterlee, SIAM J. Sci. Comput. 30, 2008)
on ``[a, b] = kappa_1 -+ L sqrt(kappa_2 + sqrt|kappa_4|)`` (``L`` = 10, 12 for tolerances below
1e-9), intersected with the exact support when all sources are bounded. Forms of Gaussian and
uniform terms only are sub-Gaussian with variance proxy = variance (a uniform is strictly
sub-Gaussian: sinh(x)/x <= exp(x^2/6)), so the half-width is instead ``sum R_top + L s_rest``
(the largest uniform half-widths taken whole, the rest by its std; mass outside
``<= 2 exp(-L^2/2)``), the smallest over 0..3 top terms: a loop's error, one dominant uniform
term plus a narrow rest, gets an interval ~4x narrower than its support and as many fewer terms.
The number of terms ``K`` doubles from 64 until the estimated W1 truncation error is below
``tolerance * std``: the Parseval bound on the cdf error ``(b - a) sqrt(sum_{k >= K} 2 |phi(t_k)|^2
/ (k pi)^2)`` with the omitted terms either estimated by the last half of the computed ones or
bounded by ``_CharFunction.bound`` (non-increasing), whichever is smaller; at most ``2**16``
terms. Single-source and all-Gaussian forms are returned in closed form instead.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.special import zeta as _zeta

from .cos import CosDist
from .result import AffineSourceDist, NormalDist, PointMass
from .result import kernels as _kernels   # (clip imports it from here)
from .sources import FAMILY_SIZE, KIND_CODES, REGISTRY, PairFactors, common_family, group_source

SQRT3 = math.sqrt(3.0)
K_MIN = 64
K_MAX = 2 ** 16
K_START_MAX = 2 ** 12   # largest K chosen up front from the cf bound
# kind code -> is Gaussian / is sub-Gaussian with variance proxy = variance (norm, uniform, residual;
# public: the pixel batch vectorises the same decisions);
# table lookups: np.isin costs ~30 us per call
IS_GAUSS = np.zeros(16, dtype=bool)
IS_GAUSS[[0, 8]] = True
IS_SUBGAUSS = IS_GAUSS.copy()
IS_SUBGAUSS[1] = True
#: kind code -> the exact method reads the source's cf from its table (``cf_kernels.split_terms``'
#: other terms: neither Gaussian, uniform nor Laplace; a phantom has no law): the twin builds the
#: tables of a merge's aggregates of these kinds at once
READS_TABLE = ~IS_GAUSS
READS_TABLE[[1, 2, 9, 13]] = False
_BOUND_TOP = 8          # terms per source group bounded by the table's envelope (rest: quadratic)
_LAPLACE = []


def _laplace_table():
    """The standard Laplace's cf table (for the cf bound of Laplace terms)."""
    if not _LAPLACE:
        from scipy import stats
        from .sources import make_source
        _LAPLACE.append(make_source(stats.laplace(0.0, math.sqrt(0.5))).cf_table())
    return _LAPLACE[0]


#: standard-normal nodes and weights (Gaussian forms; shared with the pixel batch)
NORMAL_Z = np.linspace(-9.0, 9.0, 2049)
NORMAL_W = np.exp(-0.5 * NORMAL_Z * NORMAL_Z)
NORMAL_W /= NORMAL_W.sum()


def terms(uv):
    """(c, ids, coef) of the non-zero, non-phantom terms of an uncertain value's form."""
    return _terms_at(uv)[:3]


def _terms_at(uv):
    """(c, ids, coef, at) of :func:`terms`, with ``at(column)`` the registry column's values at
    those ids: a slice of the dense range plus a small take when the form lies in it (a lookup by
    id array checks for released ids first, ~10 us per column on a monitor's tick); by id
    otherwise (a released id with a non-zero coefficient raises ``ReleasedSourceError``)."""
    a = uv._a
    n = a.shape[0]
    if n == 0:
        empty = np.zeros(0, dtype=np.int64)
        return uv._c, empty, np.zeros(0), lambda col: col[empty]
    o = uv._o
    if o >= REGISTRY.base:
        pos, coef = _kernels().used_terms(a, REGISTRY.var[o:o + n])
        return uv._c, o + pos, coef, lambda col: col[o:o + n][pos]
    nz = np.flatnonzero(a)
    ids = o + nz
    keep = REGISTRY.var[ids] > 0
    ids = ids[keep]
    return uv._c, ids, a[nz][keep], lambda col: col[ids]


def cumulants_of(c, ids, coef):
    return _cumulants(c, coef, REGISTRY.k3[ids], REGISTRY.k4[ids])


def _cumulants(c, coef, k3, k4):
    k2, a3, a4 = _kernels().coefficient_powers(np.ascontiguousarray(coef, dtype=float))
    return (c, float(k2), float(a3 @ k3), float(a4 @ k4))


DERIVED_KIND = KIND_CODES["derived"]
#: A law takes at most this many sources with derived terms (``sources.DerivedSource``) jointly,
#: the latest by id (in a loop: the latest ticks' clips); the older derived terms count as
#: independent Gaussians of their variance, each adding E|b G - b N| <= |b| (1 + sqrt(2/pi)) (the
#: linearisation residual's coupling bound, ``linearise.RESIDUAL_ERR_UNIT``) to the law's
#: approximation error (``details["derived_independent_error"]``). Each joint pair costs a node
#: sum per frequency. Measured on the t(5) loop (power W1 / sampling error of a 4e5-sample MC at
#: k = 100, 120, ..., 180, 199; the law's CPU time): 16 joint: up to 6.8, 3.9 ms; 32: up to 2.9,
#: 5.8 ms; 48: up to 1.9, 9.3 ms; 64: up to 1.7, 11.6 ms (the latest by id are those of the
#: largest coefficients there: the same figures).
DERIVED_JOINT_MAX = 48
_FOLD_ERR_UNIT = 1.0 + math.sqrt(2.0 / math.pi)


def derived_groups(ids, coef, kinds=None):
    """The derived terms of a form (``ids`` ascending, ``coef``) grouped by their base source:
    [(base Source, base position in ids or -1, its coefficient a, [(DerivedSource, b)], the
    derived terms' positions in ids)]."""
    if kinds is None:
        kinds = REGISTRY.kind[ids]
    pos = np.flatnonzero((kinds == DERIVED_KIND) & (coef != 0.0))
    if not pos.size:
        return []
    srcs = REGISTRY.sources
    groups = {}
    for p, i, b in zip(pos.tolist(), ids[pos].tolist(), coef[pos].tolist()):
        d = srcs[i]
        g = groups.get(d.base_id)
        if g is None:
            g = groups[d.base_id] = ([], [])
        g[0].append((d, b))
        g[1].append(p)
    # the bases' positions in ids (-1: a base the form does not hold) in one search
    bases = np.fromiter(groups, dtype=np.int64, count=len(groups))
    js = np.minimum(np.searchsorted(ids, bases), ids.size - 1)
    js = np.where(ids[js] == bases, js, -1).tolist()
    return [(derived[0][0].base, j, float(coef[j]) if j >= 0 else 0.0, derived, p)
            for (derived, p), j in zip(groups.values(), js)]


def derived_cross_cumulants(ids, coef, kinds=None, groups=None):
    """(k3, k4) of the form minus those of its terms taken as independent: the cross terms
    between each base source and its derived terms (``sources.DerivedSource``: uncorrelated, so
    k1 and k2 are sums; k3 and k4 are not), on the base's nodes. ``groups``: the form's
    :func:`derived_groups` when known."""
    d3 = d4 = 0.0
    if groups is None:
        groups = derived_groups(ids, coef, kinds)
    # the usual case, the derived terms of one linearisation (sources.DerivedFamily): with the
    # coefficients c over (x, g_1, g_2), orthonormal on the nodes, k3 = T3 c^3 and
    # k4 = T4 c^4 - 3 |c|^4, all groups in one einsum
    tens, rest = [], []
    base_coef, at_g, at_i, coefs = [], [], [], []
    for g in groups:
        fam = common_family(g[3])
        t = None if fam is None else fam.tensors()
        if t is None:
            rest.append(g)
            continue
        row = len(tens)
        tens.append(t)
        base_coef.append(g[2])
        for d, b in g[3]:
            at_g.append(row)
            at_i.append(d.index)
            coefs.append(b)
    if tens:
        C = np.zeros((len(tens), FAMILY_SIZE))
        C[:, 0] = base_coef
        np.add.at(C, (at_g, at_i), coefs)
        T3 = np.array([t[0] for t in tens])
        T4 = np.array([t[1] for t in tens])
        C2 = C * C
        diag3 = np.einsum("giii->gi", T3)
        d3 = float(np.einsum("gijk,gi,gj,gk->", T3, C, C, C) - np.sum(C2 * C * diag3))
        diag4 = np.einsum("giiii->gi", T4)
        norm2 = C2.sum(axis=1)
        d4 = float(np.einsum("gijkl,gi,gj,gk,gl->", T4, C, C, C, C) - 3.0 * np.sum(norm2 * norm2)
                   - np.sum(C2 * C2 * (diag4 - 3.0)))
    for _, _, a, derived, _ in rest:
        x, w = derived[0][0].x, derived[0][0].w
        gs = [(d.values(), b) for d, b in derived]
        y = a * x
        for g, b in gs:
            y = y + b * g
        y2 = y * y
        x2 = x * x
        var = a * a + sum(b * b for _, b in gs)
        d3 += float(y2 * y @ w) - a ** 3 * float(x2 * x @ w) - sum(b ** 3 * d.k3 for d, b in derived)
        d4 += (float(y2 @ (y2 * w)) - 3.0 * var * var) - a ** 4 * (float(x2 @ (x2 * w)) - 3.0) \
            - sum(b ** 4 * d.k4 for d, b in derived)
    return d3, d4


def approximation_error(uv):
    """sum |a_j| err_j over the approximation (residual/phantom) sources of the form."""
    return uv.error_estimate()


#: log sinc x = -sum_n c_n x^(2n),  c_n = zeta(2n) / (n pi^(2n))  (from sin x = x prod(1 - x^2/(k pi)^2)).
#: 16 terms for x <= 1.5: truncation <= 1e-12 per term (c_17 1.5^34 / (1 - (1.5/pi)^2)). The sum
#: over the terms with w_j t <= _SERIES_X uses power sums of the w_j scaled by their maximum, as
#: many series terms as the largest w_j t needs ((x/pi)^(2n) <= 1e-15, all 16 from x ~ 1.4 on);
#: (w_max t)^2 stays below ~1e10 (t <= K_MAX pi / width, the COS interval wider than the largest
#: uniform term): y^n cannot overflow (``cf_kernels.closed_phi``).
_SERIES_X = 1.5
SINC_SWITCH = 2.1298834838961294   # exp(-x^2/6) = 1/x
_SERIES_C = np.array([_zeta(2 * n) / (n * math.pi ** (2 * n)) for n in range(1, 17)])
_EMPTY = np.zeros(0)


class _CharFunction:
    """phi_v(t) of the form c + sum coef_j Z_{ids_j}, set up once per form.

    Gaussian terms (sources and residuals) give one variance; uniform terms sinc(sqrt3 a_j t),
    by the series on power sums for the terms with sqrt3 |a_j| t <= 1.5 at the chunk's largest
    t and explicitly for the rest; Laplace terms 1/(1 + a^2 t^2 / 2); others their own cf.
    ``bound(t)`` is a cheap upper bound on |phi(t)|, non-increasing in t: |sinc x| <= exp(-x^2/6)
    for x <= pi (all terms of log sinc are negative) and <= 1/x, the smaller of the two switching
    at x = 2.1299; Laplace and other terms (grouped by source) by their cf table's envelope for
    the ``_BOUND_TOP`` largest coefficients and ``exp(-q_c min(s, s0)^2 / 2)`` for the rest
    (``sources.CfTable``; beyond a table's end its envelope is an estimate)."""

    def __init__(self, c, ids, coef, kinds=None, at=None):
        """``kinds``: the terms' kind codes, ``at``: their registry columns (:func:`_terms_at`),
        by id when None."""
        if at is None:
            at = _by_id(ids)
        if kinds is None:
            kinds = at(REGISTRY.kind)
        self.c = c
        self.s2, self.w, self.w2cum, self.logw_tail, self.laplace, other = _kernels().split_terms(
            np.ascontiguousarray(kinds), np.ascontiguousarray(coef, dtype=float), IS_GAUSS, SQRT3)
        # other sources grouped by their (shared, standardised) Source object: one table per
        # group; its terms split by sign (phi(-s) = conj phi(s)), evaluated at |a| t >= 0
        self.groups = []
        # bound terms (table, top |a| descending, rest ascending, the rest's cumulative squares)
        # for the Laplace and the other groups
        self._bprep = []
        self.t_beyond = math.inf     # above it some term falls beyond a table without continuation
        self.table_error = 0.0
        #: factors of a source and its derived terms (``derived_groups``; ``_cos`` sets them):
        #: their joint cf, ``sources.PairFactors``, |.| <= 1 in the bound
        self.pairs = None
        kern = _kernels()
        if other.any():
            grp = at(REGISTRY.grp)[other]
            oc = coef[other]
            if grp[0] == grp.min() == grp.max():      # (the common case: one group)
                parts = [(int(grp[0]), oc)]
            else:
                order = np.argsort(grp, kind="stable")
                gs = grp[order]
                cuts = np.flatnonzero(np.diff(gs)) + 1
                starts = np.concatenate(([0], cuts)).tolist()
                parts = [(int(gs[lo]), oc[order[lo:hi]])
                         for lo, hi in zip(starts, np.concatenate((cuts, [gs.size])).tolist())]
            for g, a in parts:
                tab = group_source(g).cf_table()
                apos, aneg, top, rest, r2cum, amax = kern.group_terms(np.ascontiguousarray(a), _BOUND_TOP)
                self.groups.append((tab, a, apos, aneg))
                self._bprep.append((tab, top, rest, r2cum))
                if tab.direct is None and not tab.tiny_beyond and tab.exp_poly is None:
                    self.t_beyond = min(self.t_beyond, tab.s_max / amax)
                # (a closed form in the kernel: its rounding only, as the table's own 1e-14)
                self.table_error += (tab.error if tab.exp_poly is None else _EXP_POLY_ERROR) * a.size
        if self.laplace.size:
            self._bprep.append((_laplace_table(),) + kern.group_terms(self.laplace, _BOUND_TOP)[2:5])
        self.table_error = float(self.table_error)
        # the groups as the kernels take them (``cf_kernels.form_phi`` / ``log_bound``; numba
        # cannot iterate an empty tuple: a group without terms stands in, skipped there)
        # (a group's small terms by its table's cumulant series when it has one: each within the
        # table's own error bound, so ``table_error`` holds for them too; ``MOMENT_SERIES``)
        self._tgroups = tuple((tab.cells, apos, aneg, 1.0 / tab.ds, tab.M, tab.s_max, tab.direct is None)
                              + (tab.exp_poly or _NO_EXP_POLY) + _series_of(tab)
                              for tab, _, apos, aneg in self.groups) or _NO_TABLE_GROUP
        self._bgroups = tuple((top, rest, r2cum, tab._env_log, 1.0 / tab.ds, tab.M, tab.s_max, tab.q_c, tab.q_s0)
                              for tab, top, rest, r2cum in self._bprep) or _NO_BOUND_GROUP

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        return self._phi(np.ascontiguousarray(t.reshape(-1))).reshape(t.shape)

    def _phi(self, t, dt=0.0):
        """phi at every t of a contiguous 1-D array; ``dt`` > 0: the t are ascending integer
        multiples of it (a COS chunk: ``cf_kernels.closed_phi``'s rotated sines)."""
        kern = _kernels()
        out, g = kern.form_phi(t, self.c, self.s2, self.w, _SERIES_X, _SERIES_C, self.laplace, self._tgroups, dt)
        while g >= 0:
            # factors beyond group g's table's end: its direct cf, phi(-s) = conj phi(s); then
            # the later groups' tables (the factors in the same order as group by group)
            tab, a = self.groups[g][:2]
            ta = np.abs(t)
            for aj in a[np.abs(a) * float(ta.max()) > tab.s_max].tolist():
                far = abs(aj) * ta > tab.s_max
                v = tab.direct(abs(aj) * ta[far])
                out[far] *= np.where((aj < 0) != (t[far] < 0), np.conj(v), v)
            g = kern.tables_phi(out, t, self._tgroups, g + 1)
        if self.pairs is not None:
            self.pairs.multiply(out, t, dt)
        return out

    def bound(self, t):
        """Upper bound on |phi(t)| for t > 0, non-increasing in t: the Gaussian and uniform terms'
        (``cf_kernels.log_bound_uniform``), per source group the largest terms by the table's
        envelope, the rest by exp(-q_c min(s, s0)^2 / 2) (``cf_kernels.log_bound_table``)."""
        t = np.asarray(t, dtype=float)
        log_b = _kernels().log_bound(np.ascontiguousarray(t.reshape(-1)), self.s2, self.w, self.w2cum,
                                     self.logw_tail, SINC_SWITCH, self._bgroups)
        return _kernels().exp_values(log_b).reshape(t.shape)

    def chunk_bound(self, k0, k1, width):
        """(t_k = k pi / width for k0 <= k < k1, the bound there; 1 at t = 0) in one call."""
        t, log_b = _kernels().chunk_log_bound(k0, k1, width, self.s2, self.w, self.w2cum, self.logw_tail,
                                              SINC_SWITCH, self._bgroups)
        return t, _kernels().exp_values(log_b)


_NO_EXP_POLY = (0.0, _EMPTY)     # a table group's (beta, poly): evaluated from the table's cells
_NO_SERIES = (_EMPTY, 0.0)       # a table group's (series c, r): every term from the cells
_NO_TABLE_GROUP = ((np.zeros((1, 8)), _EMPTY, _EMPTY, 1.0, 0, 0.0, True) + _NO_EXP_POLY + _NO_SERIES,)
#: False: every cf-table term from the table's cells (the reference the tests compare the series to)
MOMENT_SERIES = True


def _series_of(tab):
    """(c, r) of a table's small-term series (``cf_kernels.table_phi``), or none."""
    if tab.series is None or not MOMENT_SERIES:
        return _NO_SERIES
    return tab.series
_EXP_POLY_ERROR = 1e-14          # |error| of one closed-form factor (rounding; CfTable's own term)
_NO_BOUND_GROUP = ((_EMPTY, _EMPTY, np.zeros(1), np.zeros(1), 1.0, 0, 0.0, 0.0, 0.0),)


def _subgaussian_half_width(w, k2, L):
    """min over m = 0..3 of (sum of the m largest uniform half-widths) + L * std(rest);
    ``w``: the uniform half-widths sqrt3 |a_j|, ascending (``cf_kernels.subgaussian_half_width``)."""
    return _kernels().subgaussian_half_width(np.ascontiguousarray(w, dtype=float), float(k2), float(L))


def _support(c, ids, coef, at=None):
    if at is None:
        at = _by_id(ids)
    finite, low, high = _kernels().support_sums(np.ascontiguousarray(coef, dtype=float),
                                                at(REGISTRY.slo), at(REGISTRY.shi))
    if not finite:
        return -math.inf, math.inf
    return c + low, c + high


#: source groups per form the cf kernels are loaded for by :func:`load_group_kernels` (numba
#: compiles per tuple length): a twin's form holds its noise's group and the aggregates of its
#: merges (measured: <= 3 table groups, 4 bound groups with the Laplace terms' over the families
#: of bench_families)
WARM_TABLE_GROUPS = 4
WARM_BOUND_GROUPS = 5


def load_group_kernels(value) -> None:
    """Call the cf kernels that take a form's source groups as a tuple for 1 .. WARM_TABLE_GROUPS
    table and 1 .. WARM_BOUND_GROUPS bound groups (``value``'s own first group repeated), so a
    monitor loads them at start-up (``warm_kernels``): a count not loaded would compile inside a
    tick. ``value``: a form with table and bound groups (e.g. Gaussian + Laplace + gamma terms)."""
    kern = _kernels()
    c, ids, coef, at = _terms_at(value)
    cf = _CharFunction(c, ids, coef, None, at)
    t = np.linspace(0.0, 3.0, 16)
    for n in range(1, WARM_TABLE_GROUPS + 1):
        out = kern.form_phi(t, cf.c, cf.s2, cf.w, _SERIES_X, _SERIES_C, cf.laplace, cf._tgroups[:1] * n, 0.0)[0]
        kern.tables_phi(out, t, cf._tgroups[:1] * n, 0)     # (``_CharFunction._phi`` after a direct cf)
    for n in range(1, WARM_BOUND_GROUPS + 1):
        kern.log_bound(t[1:], cf.s2, cf.w, cf.w2cum, cf.logw_tail, SINC_SWITCH, cf._bgroups[:1] * n)
        kern.chunk_log_bound(0, 16, 2.0, cf.s2, cf.w, cf.w2cum, cf.logw_tail, SINC_SWITCH, cf._bgroups[:1] * n)


def affine_distribution(uv, tolerance=1e-6):
    """Exact distribution of the affine form of an uncertain value (no final nonlinearity)."""
    a = uv._a
    n = a.shape[0]
    o = uv._o
    reg = REGISTRY
    if n and o >= reg.base and DENSE_TERMS:
        # (the form in the dense range, the usual case: its terms, kinds, cumulant powers and
        # support sums in one compiled pass over the registry's columns instead of ~10 calls;
        # the same values, ``tests/test_cos_statistics.py``)
        i = o - reg.base
        cols = [col[i:i + n] for col in reg._cols[:7]]
        pos, coef, kinds, k3, k4, flags, k2, a3, a4, sup = _kernels().dense_terms(
            a, cols[0], cols[4], cols[1], cols[2], cols[5], cols[6], IS_GAUSS, IS_SUBGAUSS)
        c = uv._c
        ids = o + pos
        if ids.size < 2 or flags[0]:
            return _affine_dist(c, ids, coef, tolerance, lambda col: col[o:o + n][pos])
        cum = (c, float(k2), float(a3 @ k3), float(a4 @ k4))
        support = (c + sup[1], c + sup[2]) if sup[0] else (-math.inf, math.inf)
        return _cos(c, ids, coef, cum, tolerance, kinds, flags, lambda col: col[o:o + n][pos], support)
    c, ids, coef, at = _terms_at(uv)
    return _affine_dist(c, ids, coef, tolerance, at)


#: False: :func:`affine_distribution` takes the general path for every form (the tests compare)
DENSE_TERMS = True


def _affine_dist(c, ids, coef, tolerance, at=None):
    """``at``: the terms' registry columns (:func:`_terms_at`; by id when None)."""
    if ids.size == 0:
        d = PointMass(c)
        d.details["cos_terms"] = 0
        d.numeric_error = 0.0
        return d
    if at is None:
        at = _by_id(ids)
    kinds = at(REGISTRY.kind)
    if ids.size == 1:
        src = REGISTRY.sources[int(ids[0])]
        d = AffineSourceDist(src, c, float(coef[0]), _cumulants(c, coef, at(REGISTRY.k3), at(REGISTRY.k4)))
        d.numeric_error = 0.0
        d.details["cos_terms"] = 0
        return d
    flags = _kernels().kind_flags(kinds, IS_GAUSS, IS_SUBGAUSS)
    if flags[0]:   # all Gaussian: the variance is all it takes (k2 as _cumulants sums it)
        a2 = coef * coef
        d = NormalDist(c, math.sqrt(float(a2.sum())))
        d.numeric_error = 0.0
        d.details["cos_terms"] = 0
        return d
    cum = _cumulants(c, coef, at(REGISTRY.k3), at(REGISTRY.k4))
    return _cos(c, ids, coef, cum, tolerance, kinds, flags, at)


def _by_id(ids):
    """``at(column)`` by id (a released id raises)."""
    return lambda col: col[ids]


def _cos(c, ids, coef, cum, tolerance, kinds, flags, at=None, support=None):
    """``kinds``: the terms' kind codes, ``flags``: their ``cf_kernels.kind_flags``, ``at``: their
    registry columns (:func:`_terms_at`), ``support``: the form's support when known."""
    k1, k2, k3, k4 = cum
    _, any_gauss, all_subgauss = flags
    kern = _kernels()
    # (any Gaussian term: unbounded support)
    if support is not None:
        slo, shi = support
    else:
        slo, shi = (-math.inf, math.inf) if any_gauss else _support(c, ids, coef, at)
    if all_subgauss and COMPILED_LOOP:
        # Gaussian and uniform terms only (no Laplace, no cf tables): the steps below in one call
        a, b, width, Fk, err, K = kern.cos_law_closed(
            np.ascontiguousarray(kinds), np.ascontiguousarray(coef, dtype=float), c, k1, k2, k4, tolerance, slo, shi,
            IS_GAUSS, SQRT3, SINC_SWITCH, _SERIES_X, _SERIES_C, _EMPTY, _NO_TABLE_GROUP, _NO_BOUND_GROUP,
            _START_K_ARR, _START_KPI, K_MAX)
        return _cos_dist(a, b, Fk, cum, err, width, 0.0, 0.0, K)
    groups, derived = (), None
    if not all_subgauss and (kinds == DERIVED_KIND).any():
        # a source and its derived terms: one joint factor each (the rest as independent terms),
        # the cumulants' cross terms added; beyond the DERIVED_JOINT_MAX latest sources with
        # derived terms, those terms as independent Gaussians
        groups = derived_groups(ids, coef, kinds)
        d3, d4 = derived_cross_cumulants(ids, coef, kinds, groups)
        cum = (k1, k2, k3 + d3, k4 + d4)
        k3, k4 = cum[2], cum[3]
        groups.sort(key=lambda g: -g[3][0][0].base_id)
        fold_err = _FOLD_ERR_UNIT * sum(abs(b) for g in groups[DERIVED_JOINT_MAX:] for _, b in g[3])
        derived = {"derived_pairs": min(len(groups), DERIVED_JOINT_MAX),
                   "derived_pairs_independent": max(len(groups) - DERIVED_JOINT_MAX, 0),
                   "derived_independent_error": fold_err}
        groups = groups[:DERIVED_JOINT_MAX]
        if at is None:
            at = _by_id(ids)
        kinds = kinds.copy()
        kinds[kinds == DERIVED_KIND] = KIND_CODES["residual"]       # (a Gaussian of their variance)
        keep = np.ones(ids.size, dtype=bool)
        for _, j, _, _, pos in groups:
            if j >= 0:
                keep[j] = False
            keep[pos] = False
        at_all = at
        ids, coef, kinds = ids[keep], coef[keep], kinds[keep]
        at = lambda col: at_all(col)[keep]    # noqa: E731
    cf = _CharFunction(c, ids, coef, kinds, at)
    if groups:
        cf.pairs = PairFactors([(base, a, derived) for base, _, a, derived, _ in groups])
        # the nodes of negligible weight left out of each correction: |d phi| <= 2 w each
        cf.table_error += 2.0 * sum(d.dropped for g in groups for d, _ in g[3])
    # the interval (k1 -+ L sqrt(k2 + sqrt|k4|), or the sub-Gaussian half-width), cut to
    # the support; the truncation target; `skip`, the bound below which terms are not computed
    a, b, width, target, skip = kern.cos_interval(k1, k2, k4, tolerance, cf.w, all_subgauss, slo, shi)
    if COMPILED_LOOP and not groups and cf.t_beyond == math.inf and all(g[6] or g[8].size for g in cf._tgroups):
        # no factor is ever skipped beyond a table (each group is 0 there or in closed form): the
        # loop below in one compiled call (its steps in its order, the same bits; ~0.15 ms a law)
        Fk, err, K = kern.cos_loop_closed(c, cf.s2, cf.w, cf.w2cum, cf.logw_tail, width, a, target, skip,
                                          SINC_SWITCH, _SERIES_X, _SERIES_C, cf.laplace, cf._tgroups,
                                          cf._bgroups, _START_K_ARR, _START_KPI, K_MAX)
        d = _cos_dist(a, b, Fk, cum, err, width, cf.table_error, 0.0, K)
        if derived:
            d.details.update(derived)
        return d

    def chunk(k0, k1):
        t, bnd = cf.chunk_bound(k0, k1, width)
        need = bnd > skip
        n_need = int(np.count_nonzero(need))
        dt = math.pi / width
        if n_need == t.size:
            phi = cf._phi(t, dt)
            mag = np.abs(phi)
        else:
            phi = np.zeros(t.size, dtype=complex)
            if not n_need:
                return phi, bnd
            phi[need] = cf._phi(t[need], dt)
            mag = np.where(need, np.abs(phi), bnd)
        if t[-1] > cf.t_beyond:
            # a numerical cf table ended below some a_j t: that factor was taken as 0; its
            # true value is within the bound (the tables' envelopes), which joins the error
            far = need & (t > cf.t_beyond)
            kf = np.arange(k0, k1)[far]
            beyond[0] += float(np.sum(2.0 * bnd[far] ** 2 / (kf * math.pi) ** 2))
            mag[far] = np.maximum(mag[far], bnd[far])
        return phi, mag

    beyond = [0.0]

    # the bound at the starting candidates K_MIN .. K_START_MAX in one call (it is elementwise:
    # the same values as one call per K, in a fifth of the time)
    tails = dict(zip(_START_K, cf.bound(_START_KPI / width).tolist()))

    def tail(K):
        # the omitted terms k >= K are below the bound at t_K (non-increasing), so their Parseval
        # sum is <= 2 B(t_K)^2 sum_{k >= K} 1/(k pi)^2 <= 2 B(t_K)^2 / (pi^2 (K - 1))
        if K not in tails:
            tails[K] = float(cf.bound(K * math.pi / width))
        return width * tails[K] * math.sqrt(2.0 / (math.pi ** 2 * (K - 1)))

    # start where the bound already meets the target (one pass), else double from K_MIN
    K = K_MIN
    while K < K_START_MAX and tail(K) > target:
        K *= 2
    if tail(K) > target:
        K = K_MIN
    phi, mag = chunk(0, K)
    err = math.inf
    while True:
        # (compiled, numpy's summation order: the same bits as np.sum)
        err = width * math.sqrt(kern.parseval_half(mag, K))
        err = min(err, tail(K))
        if err <= target or K >= K_MAX:
            break
        p2, m2 = chunk(K, 2 * K)
        phi = np.concatenate((phi, p2))
        mag = np.concatenate((mag, m2))
        K *= 2
    # negligible trailing terms trimmed (cheaper tables)
    Fk = kern.cos_coefficients(phi, np.abs(phi), width, a)
    d = _cos_dist(a, b, Fk, cum, err, width, cf.table_error, beyond[0], K)
    if derived:
        d.details.update(derived)
    return d


def _cos_dist(a, b, Fk, cum, err, width, table_error, beyond, K):
    """The CosDist of :func:`_cos`'s loop (Python or compiled): truncation estimate ``err``, the cf
    tables' error sum ``table_error``, the Parseval sum ``beyond`` of the factors beyond a table."""
    d = CosDist(a, b, Fk, cum)
    # plus the cf tables' interpolation/quadrature error: |d phi_v| <= sum_j err_j at every t, so
    # the Parseval sum over k >= 1 adds <= width * sum_j err_j * sqrt(2 sum 1/(k pi)^2)
    d.numeric_error = float(err + width * table_error / math.sqrt(3.0) + width * math.sqrt(beyond))
    d.details["cos_terms"] = int(K)
    d.details["cos_interval"] = (float(a), float(b))
    return d


#: the starting candidates K_MIN .. K_START_MAX (``_cos``) and k pi at each
_START_K = (K_MIN * 2 ** np.arange(int(math.log2(K_START_MAX // K_MIN)) + 1)).tolist()
_START_K_ARR = np.array(_START_K)
_START_KPI = _START_K_ARR * math.pi
#: Gaussian + uniform forms, and forms none of whose table factors is skipped beyond its table, run
#: _cos's loop compiled (``cf_kernels.cos_loop_closed``, the same bits); False runs the Python loop
#: for them (the tests compare the two)
COMPILED_LOOP = True


_QN_LAST = [None, 0, 0.0, None]    # (coefficient array, offset, constant, nodes) of the last form


def quadrature_nodes(uv):
    """Nodes and weights for E[g(v)] over the exact distribution of v's affine form (the last
    form's are kept: a PID clamp and its anti-windup clip the same value three times)."""
    last = _QN_LAST
    if last[0] is uv._a and last[1] == uv._o and last[2] == uv._c:
        return last[3]
    out = _quadrature_nodes(uv)
    last[0], last[1], last[2], last[3] = uv._a, uv._o, uv._c, out
    return out


def _quadrature_nodes(uv):
    c, ids, coef, at = _terms_at(uv)
    if ids.size == 0:
        return np.array([c]), np.array([1.0])
    kinds = at(REGISTRY.kind)
    if ids.size == 1:
        x, w = REGISTRY.sources[int(ids[0])].nodes()
        return c + coef[0] * x, w
    if IS_GAUSS[kinds].all():
        return c + math.sqrt(float(coef @ coef)) * NORMAL_Z, NORMAL_W
    d = _affine_dist(c, ids, coef, 1e-7, at)
    return d._quad()
