"""Merging sources: replace the old part of a set of state values by a few new independent
sources with the same covariance and matched cumulants, with a W1 bound carried by phantoms.

Used by the monitor's twin to keep a long closed-loop run bounded (see ``twin`` for the loop
bookkeeping). For state values ``v_j`` (plant state, PID memory, ...) and the ids ``keep`` of the
sources to keep exactly, :func:`merge_state` writes the merged part (every other source the
values depend on) as a vector T = A Z and

* splits it into its Gaussian part (Gaussian and residual sources) and its non-Gaussian part;
  each part T_g / T_n is written via an SVD A = U S W^T as U S G with G = W^T Z uncorrelated
  standardised combinations;
* replaces the Gaussian part by independent standard normals: **exact** (same joint law);
* replaces each non-Gaussian component G_i by an independent aggregate with the same mean,
  variance, skewness and excess kurtosis (:func:`aggregate_components`), so the covariance of the
  state is exact and the components' cumulants match up to order 4;
* **error bound** (W1, rigorous): with the independent coupling of T_n and its replacement T_n',
  E|T_nj - T_nj'| <= sqrt(2 Var T_nj); for a later output y = c + w . T + (rest),
  W1(y, y') <= sum_j |w_j| sqrt(2 Var T_nj). The merge adds one zero-variance *phantom* source
  per state value (coefficient 1, error unit sqrt(2 Var T_nj) plus the bounds of the earlier
  merges' phantoms ``trunc_ids`` it merges away, by the triangle inequality); the loop
  propagates the phantom's coefficient exactly like the state, so :func:`error_contribution`
  over the truncation phantoms is the bound at any later tick. The approximation errors carried
  by merged clip phantoms / residuals go to separate phantoms (``carry_ids``), so the core's own
  ``error_estimate`` of a result stays an upper estimate.

Each state value is rebuilt as one ``lincomb`` node (``value.lincomb_single_sources``: the exact
affine form in O(n) numpy) over the kept sources' handles (``h - mu``, one shared node per kept
source, cached by the caller across merges) and the new aggregates, so the ``mc`` and ``ttr``
evaluators can still replay the (now bounded) expression graph. Phantoms enter only affine forms
(:func:`with_phantoms`), never the graph, as the core's own clip phantoms.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

from .forms import _EMPTY, _append_source, lin_comb
from .sources import KIND_CODES, REGISTRY, PhantomSource
from .value import UncertainValue, _new, lincomb_single_sources, new_source

_GAUSS_KINDS = (KIND_CODES["norm"], KIND_CODES["residual"])

# Frozen pieces shared by all merges (a new frozen scipy distribution per aggregate would fill the
# core's source caches with identical copies).
_STD_NORMAL = stats.norm(0.0, 1.0)
_STD_UNIFORM = stats.uniform(-math.sqrt(3.0), 2 * math.sqrt(3.0))
_STD_LAPLACE = stats.laplace(0.0, 1.0 / math.sqrt(2.0))
_MEAN_STD: dict = {}


def _mean_std(dist):
    """(mean, std) of a frozen piece, computed once per shared piece."""
    hit = _MEAN_STD.get(id(dist))
    if hit is not None and hit[0] is dist:
        return hit[1], hit[2]
    m, s = float(dist.mean()), float(dist.std())
    if dist is _STD_NORMAL or dist is _STD_UNIFORM or dist is _STD_LAPLACE:
        _MEAN_STD[id(dist)] = (dist, m, s)
    return m, s


def aggregate_components(k3: float, k4: float):
    """Independent pieces [(coef, frozen dist)]: sum_i coef_i (D_i - E D_i) / std D_i has mean 0,
    variance 1, third cumulant ``k3`` and fourth cumulant ``k4`` as far as feasible: normal +
    uniform for negative excess kurtosis, normal + Laplace for positive, normal + gamma when
    skewed (the kurtosis is then matched when 1.5 k3^2 <= k4, else the skewness alone)."""
    eps = 1e-12
    if abs(k3) <= eps and abs(k4) <= eps:
        return [(1.0, _STD_NORMAL)]
    if abs(k3) <= eps:
        if k4 < 0:   # uniform (standardised: excess kurtosis -1.2)
            beta = min(1.0, (-k4 / 1.2) ** 0.25)
            piece = _STD_UNIFORM
        else:        # Laplace (standardised: excess kurtosis 3)
            beta = min(1.0, (k4 / 3.0) ** 0.25)
            piece = _STD_LAPLACE
    else:            # gamma, standardised: skewness 2/sqrt(a), excess kurtosis 6/a
        if k4 > 0 and 1.5 * k3 * k3 / k4 <= 1.0:
            beta = math.sqrt(1.5 * k3 * k3 / k4)
        else:
            beta = 1.0
        a = 4.0 * beta ** 6 / (k3 * k3)
        out = [(math.copysign(beta, k3), stats.gamma(a))]   # standardised by the caller
        if beta < 1.0:
            out.append((math.sqrt(1.0 - beta * beta), _STD_NORMAL))
        return out
    out = [(beta, piece)]
    if beta < 1.0:
        out.append((math.sqrt(1.0 - beta * beta), _STD_NORMAL))
    return out


@dataclass(frozen=True)
class Phantom:
    """A zero-variance source carrying ``err_unit`` of W1 error per unit coefficient: its id and
    the block-aligned coefficient vector (coefficient 1 on it) with its offset."""
    sid: int
    coef: np.ndarray
    offset: int


def phantom(err_unit: float, what: str = "") -> Phantom:
    """A new phantom source (see :class:`Phantom`); add it to a value with :func:`with_phantoms`."""
    sid = REGISTRY.add(PhantomSource(err_unit, what))
    coef, o = _append_source(_EMPTY, 0, sid, 1.0)
    return Phantom(sid, coef, o)


def with_phantoms(value, phantoms):
    """``value`` with the phantoms added to its affine form (coefficient 1 each); the same
    expression-graph node (phantoms have zero variance: the sample evaluators do not see them)."""
    a, o = value._a, value._o
    for ph in phantoms:
        a, o = lin_comb(a, o, 1.0, ph.coef, ph.offset, 1.0)
    return _new(value._c, a, o, value._op, value._args)


def error_contribution(value, ids) -> float:
    """sum over the sources ``ids`` of |coefficient in value| * their W1 error unit (0 for a
    plain number): e.g. the twin's truncation bound over its merge phantoms."""
    if type(value) is not UncertainValue:
        return 0.0
    a, o = value._a, value._o
    total = 0.0
    for sid in ids:
        i = sid - o
        if 0 <= i < a.shape[0]:
            total += abs(float(a[i])) * float(REGISTRY.err[sid])
    return total


@dataclass
class _Parts:
    """What a merge rebuilds the state values from: single-source handles (kept noise sources as
    ``h - mu``, then the fresh aggregates), their source ids and coefficients on them, and for
    the kept ones the source's sigma (a state value's coefficient a on source i becomes weight
    a / sigma_i on the standardised handle)."""
    handles: tuple
    ids: np.ndarray
    unit: np.ndarray
    kept_sigma: np.ndarray
    term_coefs: np.ndarray   # (number of aggregate handles, number of state values)
    consts: np.ndarray       # the handles' constants


def _rebuild(v, parts: _Parts, j):
    """State value ``v`` rebuilt as  const + sum_kept (h - mu) * a / sigma + sum_terms handle * coef,
    one ``lincomb`` node (an exact affine form; the ``mc``/``ttr`` evaluators fold it term by
    term)."""
    a, o, n = v._a, v._o, v._a.shape[0]
    nk = parts.kept_sigma.shape[0]
    idx = parts.ids[:nk] - o
    inside = (idx >= 0) & (idx < n)
    w = np.zeros(parts.ids.shape[0])
    w[:nk][inside] = a[idx[inside]] / parts.kept_sigma[inside]
    if parts.term_coefs.size:
        w[nk:] = parts.term_coefs[:, j]
    return lincomb_single_sources(float(v._c), parts.handles, w, parts.ids, parts.unit,
                                  parts.consts)


@dataclass
class MergeResult:
    values: list         # the rebuilt state values, in the order given
    trunc_ids: set       # the new phantoms carrying the truncation bound
    carry_ids: set       # the new phantoms carrying the merged approximation errors


def merge_state(values, keep, handles, kept_cache: dict, trunc_ids=()) -> MergeResult:
    """Merge every source of the uncertain ``values`` except ``keep`` (module docstring).

    ``keep``: ids of single sources to keep exactly, each with its value ``handles[id]`` (as
    returned by ``core.source``); ``kept_cache``: the caller's dict id -> shared ``h - mu`` node,
    filled on first use (pass the same dict to every merge, drop the ids it no longer keeps);
    ``trunc_ids``: the truncation phantoms of earlier merges (their bounds are folded into the new
    truncation phantoms, every other error-carrying source into the carry phantoms). Sources the
    old values used and the new ones do not can be released by the caller afterwards."""
    reg = REGISTRY
    keep = list(keep)
    keep_set = set(keep)
    lo = min(v._o for v in values)
    hi = max(v._o + v._a.shape[0] for v in values)
    A = np.zeros((len(values), hi - lo))
    for j, v in enumerate(values):
        A[j, v._o - lo:v._o - lo + v._a.shape[0]] = v._a
    ids = np.arange(lo, hi)
    kept_mask = np.isin(ids, np.fromiter(keep_set, dtype=np.int64, count=len(keep_set)))
    merged = (~kept_mask) & np.any(A != 0.0, axis=0)
    m_ids = ids[merged]
    Am = A[:, merged]
    var = reg.var[m_ids]
    err = reg.err[m_ids]
    kinds = reg.kind[m_ids]
    real = var > 0
    gauss = real & np.isin(kinds, _GAUSS_KINDS)
    nongauss = real & ~gauss
    # merged approximation errors (clip phantoms / residuals) and earlier bounds, per value
    # (column sums in column order: np.add.accumulate is a sequential scan)
    trunc_ids = set(trunc_ids)
    in_trunc = np.isin(m_ids, np.fromiter(trunc_ids, dtype=np.int64, count=len(trunc_ids)))
    trunc_prev = np.zeros(len(values))
    carry = np.zeros(len(values))
    for out, mask in ((trunc_prev, in_trunc), (carry, ~in_trunc & (err > 0))):
        if mask.any():
            out += np.add.accumulate(np.abs(Am[:, mask]) * err[mask], axis=1)[:, -1]
    # new representation of the merged part: c_j + sum terms over fresh sources
    terms: list[tuple[np.ndarray, object]] = []   # (coefficient per value, source handle)
    for part in (gauss, nongauss):
        if not part.any():
            continue
        Ap = Am[:, part] * np.sqrt(var[part])
        U, S, Wt = np.linalg.svd(Ap, full_matrices=False)
        rank = int(np.sum(S > 1e-14 * max(S[0], 1e-300)))
        for i in range(rank):
            w = Wt[i]
            coefs = U[:, i] * S[i]
            if part is gauss:
                terms.append((coefs, new_source(_STD_NORMAL, name="twin aggregate")))
                continue
            pk = m_ids[part]
            k3 = float(np.sum(w ** 3 * reg.k3[pk]))
            k4 = float(np.sum(w ** 4 * reg.k4[pk]))
            for c, dist in aggregate_components(k3, k4):
                src = new_source(dist, name="twin aggregate")
                mu, sd = _mean_std(dist)
                # standardised piece Z = (src - mu) / sd, scaled by c
                terms.append((coefs * (c / sd), src - mu))
    trunc = trunc_prev.copy()
    if nongauss.any():
        Ap = Am[:, nongauss]
        trunc += np.sqrt(2.0 * (Ap * Ap) @ var[nongauss])
    new_trunc, new_carry = set(), set()
    phantoms = []
    for j in range(len(values)):
        for amount, target, what in ((trunc[j], new_trunc, "twin truncation bound"),
                                     (carry[j], new_carry, "twin carried approximation")):
            if amount > 0:
                ph = phantom(float(amount), what)
                target.add(ph.sid)
                phantoms.append((j, ph))
    hs, hids, unit, sigma = [], [], [], []
    for sid in keep:
        kept = kept_cache.get(sid)
        if kept is None:   # first merge that keeps this source
            h = handles[sid]
            src = reg.sources[sid]
            # h - mu, shared by the state values (an "addc" node with an empty form: only the
            # rebuilt values' coefficients carry it)
            kept = kept_cache[sid] = (_new(h._c - src.mu, _EMPTY, 0, "addc", (h, -src.mu)),
                                      float(h._a[sid - h._o]), src.sigma)
        hs.append(kept[0])
        unit.append(kept[1])
        sigma.append(kept[2])
    hids.extend(keep)
    for _coefs, handle in terms:
        k = int(np.flatnonzero(handle._a)[0])
        hs.append(handle)
        hids.append(handle._o + k)
        unit.append(float(handle._a[k]))
    parts = _Parts(tuple(hs), np.array(hids, dtype=np.int64), np.array(unit),
                   np.array(sigma), np.array([c for c, _ in terms]).reshape(len(terms), len(values)),
                   np.array([h._c for h in hs]))
    new_vals = []
    for j, v in enumerate(values):
        acc = _rebuild(v, parts, j)
        extra = [ph for jj, ph in phantoms if jj == j]
        if extra and type(acc) is UncertainValue:
            acc = with_phantoms(acc, extra)
        new_vals.append(acc)
    return MergeResult(new_vals, new_trunc, new_carry)
