"""Conditioning the exact method on a few sources: stratify them, replay the graph, mix the laws.

The exact method's statistical linearisation is accurate while each nonlinear step's argument is
narrow relative to the step's curvature. A source that is wide AND enters a curved step (an
uncertain emissivity through ``1 / emissivity`` and the product with the pixel word in the
MLX90640 conversion) leaves a Gaussian residual where the truth is a deterministic curve.
Conditioning removes most of it exactly, by the law of total probability:

    F(x) = sum_k P(S in I_k) F(x | S in I_k),

with I_k the ``strata`` equal-probability intervals of the source S (in u = F_S(s): for a
uniform source equal sub-intervals, for a normal one truncated normals). In each stratum the
value's graph is replayed (:func:`replay`) with S replaced by a new source of its conditional
law (:func:`stratum_sources`), so every nonlinear step is linearised again over a range
``strata`` times narrower: the linearisation residuals of a smooth step shrink ~strata^-2 (their
share of the variance ~strata^-4). The decomposition itself is exact (no quadrature in S: fixing
S at nodes instead leaves a kinked integrand whenever the conditional law has a bounded support,
e.g. the pixel word's quantisation, and Gauss-Legendre then converges only as n^-2 -- measured:
16 nodes give W1 ~5e-4 degC on the MLX90640 pixel vs ~2e-4 for 4 strata).

The mixture's law (:func:`mixture_law`): COS coefficients are linear in the density, so the
mixture's are the weighted sum of the components' on one common interval -- one Fourier-cosine
series of the mixture's characteristic function ``sum_k w_k phi_k`` (the components' affine
forms' exact cfs, ``affine_law._CharFunction``), with the exact method's COS rules (interval: the
union of the components' intervals; terms doubled until the Parseval estimate of the truncation
error, or the bound ``sum_k w_k B_k``, is below ``tolerance * std``). A stratum's law alone is
narrower and closer to a box (many more terms); the mixture is as smooth as the unconditioned law.

Error estimate: the COS error plus ``sum_k w_k`` (the stratum's approximation error), the core's
coupling bound of each stratum's linearisations (W1 of a mixture <= the weighted sum of the
components' W1): a stated bound, pessimistic (measured 5-15x above the real W1 on the pixel).

Which sources (:func:`auto_sources`, ``condition_on="auto"``): each linearisation residual of
the value whose variance share is at least ``AUTO_SHARE`` (its std >= 0.3 % of the value's) is
charged to the real sources of the step's arguments; the stratifiable source (uniform or normal)
with the largest total charge is conditioned on (at most ``AUTO_MAX`` sources), none if no
residual reaches the share. On the MLX90640 pixel: the product pix * (1/emissivity) (share
1.0e-4, sources word and emissivity) and 1/emissivity (3.5e-5, emissivity) -> the emissivity.
Quantisation alone: the largest residual share is 2.8e-7 -> no conditioning (the exact method
already meets Monte Carlo's noise floor there).
"""
from __future__ import annotations

import math

import numpy as np
from scipy import special, stats

from .affine_law import (IS_GAUSS, IS_SUBGAUSS, K_MAX, K_MIN, K_START_MAX, _CharFunction, _subgaussian_half_width,
                         _support, cumulants_of, terms)
from .cos import CosDist
from .graph import OPS, TRACED_OP, topological
from .linearise import product_rule_steps
from .sources import REGISTRY, ResidualSource
from .forms import _EMPTY, _append_source, add_source
from .value import UncertainValue, from_form, new_source

#: a residual whose share of the value's variance is at least this drives the automatic choice
AUTO_SHARE = 1e-5
#: at most this many sources are conditioned on automatically (strata ** n components)
AUTO_MAX = 1
#: nonlinear ops whose linearisation leaves a residual source
_NONLINEAR = ("unary", "mul", "div", "rdivc", "powc", "clip")


def _source_of(node):
    """The Source of a ``src`` graph node."""
    return node._args[0]


def _source_nodes(x):
    order, _ = topological([x])
    return order, [n for n in order if n._op == "src"]


def stratifiable(node) -> bool:
    """Whether a source node's law can be split into equal-probability strata here."""
    return getattr(_source_of(node), "kind", None) in ("uniform", "norm")


def stratum_sources(node, strata):
    """``strata`` new source values, the law of the source of ``node`` conditioned on each of its
    equal-probability intervals (uniform: equal sub-intervals; normal: truncated normals)."""
    src = _source_of(node)
    kind = getattr(src, "kind", None)
    if kind not in ("uniform", "norm"):
        raise ValueError(f"evaluate: condition_on: only uniform and normal sources can be stratified, "
                         f"got {src.describe()}")
    key = (kind, float(src.mu), float(src.sigma), int(strata))
    laws = _STRATA.get(key)
    if laws is None:        # (a frozen scipy law costs ~3 ms: the same strata share them)
        mu, sigma = key[1], key[2]
        if kind == "uniform":
            lo, width = mu - math.sqrt(3.0) * sigma, 2.0 * math.sqrt(3.0) * sigma
            laws = [stats.uniform(lo + width * k / strata, width / strata) for k in range(strata)]
        else:
            z = special.ndtri(np.arange(strata + 1) / strata)
            laws = [stats.truncnorm(z[k], z[k + 1], loc=mu, scale=sigma) for k in range(strata)]
        if len(_STRATA) >= 64:
            _STRATA.clear()
        _STRATA[key] = laws
    return [new_source(d) for d in laws]


_STRATA: dict = {}


def replay(x, replace):
    """``x`` rebuilt with the source nodes ``replace`` (node -> new value) substituted: every node
    that depends on them is recomputed through the graph's op table (a nonlinear step is
    linearised again over its new argument), every other node is reused as it is."""
    order, _ = topological([x])
    new = {id(n): v for n, v in replace.items()}
    tp = UncertainValue
    for node in order:
        if id(node) in new or node._op == "src":
            continue
        args = node._args
        if not any(type(a) is tp and id(a) in new for a in args):
            continue
        if node._op == TRACED_OP:   # pragma: no cover - topological refuses traced values first
            raise TypeError("condition_on: a traced value has no graph to replay")
        vals = [new.get(id(a), a) if type(a) is tp else a for a in args]
        if node._op == "lincomb":
            spec = vals[0]
            acc = vals[1] * spec.w[0] + spec.c
            for i in range(1, len(spec.w)):
                acc = acc + vals[i + 1] * spec.w[i]
            new[id(node)] = acc
            continue
        if node._op == "clip":      # (np.maximum / np.minimum record an infinite bound: None here)
            lo, hi = (None if not math.isfinite(b) else b for b in vals[1:3])
            new[id(node)] = np.clip(vals[0], lo, hi)
            continue
        arity, fn = OPS[node._op]
        new[id(node)] = fn(*vals[:arity], *vals[arity:])
    return new.get(id(x), x)


def auto_sources(x, share=AUTO_SHARE, max_sources=AUTO_MAX):
    """The source nodes to condition on (see the module docstring): a list, maybe empty."""
    c, a, o = x.form()
    var = float((a * a) @ REGISTRY.var[o:o + a.size]) if a.size else 0.0
    if not var > 0:
        return []
    order, srcs = _source_nodes(x)
    sid = {int(n.source_ids()[0]): n for n in srcs if n.source_ids().size}
    charge = {}
    for node in order:
        if node._op not in _NONLINEAR:
            continue
        ids = node.source_ids()
        if ids.size == 0:
            continue
        r = int(ids[-1])                             # a residual is the newest source of its step
        if not (o <= r < o + a.size) or not isinstance(REGISTRY.sources[r], ResidualSource):
            continue
        if any(type(g) is UncertainValue and g.source_ids().size and int(g.source_ids()[-1]) >= r
               for g in node._args):
            continue                                 # (not made here: an argument has it)
        s = a[r - o] ** 2 / var
        if s < share:
            continue
        for g in node._args:
            if type(g) is not UncertainValue:
                continue
            gi = g.source_ids()
            for i in gi.tolist():
                n = sid.get(int(i))
                if n is not None and stratifiable(n):
                    charge[id(n)] = charge.get(id(n), 0.0) + s
    ranked = sorted((n for n in srcs if id(n) in charge), key=lambda n: -charge[id(n)])
    return ranked[:max_sources]


def resolve(x, condition_on):
    """The source nodes of ``x`` named by ``condition_on``: "auto", or values / nodes that are
    sources of ``x`` (a source value made by ``core.source``)."""
    if isinstance(condition_on, str):
        if condition_on != "auto":
            raise ValueError(f"evaluate: condition_on must be 'auto' or source values, got {condition_on!r}")
        return auto_sources(x)
    items = condition_on if isinstance(condition_on, (list, tuple)) else [condition_on]
    _, srcs = _source_nodes(x)
    ids = {int(n.source_ids()[0]): n for n in srcs if n.source_ids().size}
    out = []
    for it in items:
        if type(it) is not UncertainValue or it._op != "src":
            raise ValueError("evaluate: condition_on must be 'auto' or source values (made by core.source), "
                             f"got {it!r}")
        n = ids.get(int(it.source_ids()[0]))
        if n is None:
            raise ValueError("evaluate: condition_on: the value does not depend on that source")
        if not stratifiable(n):
            raise ValueError(f"evaluate: condition_on: only uniform and normal sources can be stratified, "
                             f"got {_source_of(n).describe()}")
        if all(n is not m for m in out):
            out.append(n)
    return out


def fresh(node):
    """A new independent source value with the law of the source of ``node``."""
    src = _source_of(node)
    coef, o = _append_source(_EMPTY, 0, add_source(src), src.sigma)
    return from_form(src.mu, coef, o, "src", (src,))


def components(x, nodes, strata):
    """The replayed values of every stratum combination (strata ** len(nodes)) and their weights.
    The other sources of ``x`` are replaced by fresh copies too (the same law: each stratum's
    law is a marginal), so the replayed forms span only new registry ids: a form spanning the
    value's old ids and the strata's new ones would be a dense vector over every source made
    in between (768 pixels' values built first, then evaluated: quadratic cost)."""
    _, srcs = _source_nodes(x)
    cond = {id(n) for n in nodes}
    base = {n: fresh(n) for n in srcs if id(n) not in cond}
    combos = [(base, 1.0)]
    for node in nodes:
        parts = stratum_sources(node, strata)
        combos = [({**rep, node: p}, w / strata) for rep, w in combos for p in parts]
    with product_rule_steps():     # (the strata's near-box forms: see linearise.product_rule_steps)
        vals = [replay(x, rep) for rep, _ in combos]
    return vals, np.array([w for _, w in combos])


# ------------------------------------------------------------------------- the mixture law -----
def mixture_cumulants(cums, weights):
    """The first four cumulants of the mixture of laws with cumulants ``cums`` (k1..k4 each)."""
    c = np.asarray(cums, dtype=float)
    w = np.asarray(weights, dtype=float)
    m = float(w @ c[:, 0])
    d = c[:, 0] - m
    k2, k3, k4 = c[:, 1], c[:, 2], c[:, 3]
    c2 = float(w @ (k2 + d * d))
    c3 = float(w @ (k3 + 3 * k2 * d + d ** 3))
    c4 = float(w @ (k4 + 3 * k2 * k2 + 4 * k3 * d + 6 * k2 * d * d + d ** 4))
    return (m, c2, c3, c4 - 3 * c2 * c2)


def component_interval(c, ids, coef, cum, L):
    """The exact method's COS interval of one affine form (``affine_law._cos``'s rule) and its cf."""
    k1, k2, _, k4 = cum
    kinds = REGISTRY.kind[ids]
    cf = _CharFunction(c, ids, coef, kinds)
    half = L * math.sqrt(k2 + math.sqrt(abs(k4)))
    if IS_SUBGAUSS[kinds].all():
        half = min(half, _subgaussian_half_width(cf.w, k2, L))
    a, b = k1 - half, k1 + half
    if not IS_GAUSS[kinds].any():
        slo, shi = _support(c, ids, coef)
        a, b = max(a, slo), min(b, shi)
    return a, b, cf


def parseval_error(mag, K, width):
    """The COS truncation estimate from the last half of K coefficients' |phi| (``affine_law``)."""
    kk = np.arange(K // 2, K, dtype=float)
    return width * math.sqrt(float(np.sum(2.0 * mag[K // 2:] ** 2 / (kk * math.pi) ** 2)))


def tail_bound(bound_at_K, K, width):
    """The Parseval sum of the terms k >= K under a non-increasing cf bound (``affine_law``)."""
    return width * bound_at_K * math.sqrt(2.0 / (math.pi ** 2 * (K - 1)))


def next_terms(K, tail, target):
    """The first K to compute: where the bound already meets the target, else K_MIN."""
    k = K
    while k < K_START_MAX and tail(k) > target:
        k *= 2
    return k if tail(k) <= target else K


def mixture_law(values, weights, tolerance=1e-6):
    """The exact method's law of the mixture of the affine forms of ``values`` with ``weights``
    (a :class:`~.cos.CosDist`; its ``numeric_error`` the COS error)."""
    forms = [terms(v) for v in values]
    if any(ids.size == 0 for _, ids, _ in forms):
        raise ValueError("evaluate: condition_on: a stratum's value is constant (the value depends on the "
                         "conditioned source only through a point mass); evaluate without conditioning")
    cums = [cumulants_of(c, ids, coef) for c, ids, coef in forms]
    cum = mixture_cumulants(cums, weights)
    L = 10.0 if tolerance >= 1e-9 else 12.0
    parts = [component_interval(c, ids, coef, cm, L) for (c, ids, coef), cm in zip(forms, cums)]
    a = min(p[0] for p in parts)
    b = max(p[1] for p in parts)
    cfs = [p[2] for p in parts]
    w = [float(x) for x in weights]
    width = b - a
    target = tolerance * math.sqrt(cum[1])
    skip = 1e-5 * target / width
    t_beyond = min(cf.t_beyond for cf in cfs)
    beyond = [0.0]

    def bound(t):
        return sum(wk * cf.bound(t) for wk, cf in zip(w, cfs))

    def chunk(k0, k1):
        t = np.arange(k0, k1, dtype=float) * math.pi / width
        phi = np.zeros(t.shape, dtype=complex)
        mag = np.ones(t.shape)
        pos = t > 0
        mag[pos] = bound(t[pos])
        need = mag > skip
        if need.any():
            bnd = mag[need]
            tn = t[need]
            phi[need] = sum(wk * cf(tn) for wk, cf in zip(w, cfs))
            m = np.abs(phi[need])
            far = tn > t_beyond
            if far.any():     # a cf table ended (see affine_law._cos): its envelope joins the error
                kf = np.arange(k0, k1)[need][far]
                beyond[0] += float(np.sum(2.0 * bnd[far] ** 2 / (kf * math.pi) ** 2))
                m[far] = np.maximum(m[far], bnd[far])
            mag[need] = m
        return phi, mag

    def tail(K):
        return tail_bound(float(bound(np.array([K * math.pi / width]))[0]), K, width)

    K = next_terms(K_MIN, tail, target)
    phi, mag = chunk(0, K)
    while True:
        err = min(parseval_error(mag, K, width), tail(K))
        if err <= target or K >= K_MAX:
            break
        p2, m2 = chunk(K, 2 * K)
        phi, mag = np.concatenate((phi, p2)), np.concatenate((mag, m2))
        K *= 2
    mag = np.abs(phi)
    big = np.flatnonzero(mag > 1e-16 * mag[0])
    Kt = max(16, int(big[-1]) + 1 if big.size else 1)
    t = np.arange(Kt, dtype=float) * math.pi / width
    Fk = (2.0 / width) * np.real(phi[:Kt] * np.exp(-1j * t * a))
    Fk[0] = 2.0 / width
    d = CosDist(a, b, Fk, cum)
    table = sum(wk * cf.table_error for wk, cf in zip(w, cfs))
    d.numeric_error = float(err + width * table / math.sqrt(3.0) + width * math.sqrt(beyond[0]))
    d.details["cos_terms"] = int(K)
    d.details["cos_interval"] = (float(a), float(b))
    return d


def describe(nodes, strata):
    """The method variant's label: "conditioned on 1 source, 4 strata"."""
    n = len(nodes)
    return f"conditioned on {n} source{'s' if n != 1 else ''}, {strata ** n} strata"


def evaluate_conditioned(x, nodes, strata, tolerance):
    """(distribution, error estimate, approximation error) of ``x`` conditioned on ``nodes``."""
    vals, w = components(x, nodes, strata)
    d = mixture_law(vals, w, tolerance)
    approx = float(sum(wk * v.error_estimate() for wk, v in zip(w, vals)))
    d.details.update({"conditioned_on": [_source_of(n).describe() for n in nodes], "strata": strata,
                      "components": len(vals), "variant": describe(nodes, strata),
                      "tolerance": tolerance, "approximation_error": approx,
                      "numeric_error": d.numeric_error})
    return d, float(d.numeric_error + approx), approx
