"""The ``exact`` method: distributions of affine forms from characteristic functions (COS).

For ``v = c + sum_j a_j Z_j`` with independent standardised sources, the cumulants are exact
(``kappa_r = sum_j a_j^r kappa_r(Z_j)``, ``kappa_1 = c``) and the characteristic function is
``phi_v(t) = exp(i c t) prod_j phi_j(a_j t)``. Gaussian terms (sources and linearisation
residuals) are merged into one variance; uniform terms use ``sinc`` (with a cumulant series for
the many small terms of a long sum); Laplace terms ``1/(1 + a^2 t^2 / 2)``; others their own cf.

The density is recovered with the COS method (Fang & Oosterlee, SIAM J. Sci. Comput. 30, 2008)
on ``[a, b] = kappa_1 -+ L sqrt(kappa_2 + sqrt|kappa_4|)`` (``L`` = 10, 12 for tolerances below
1e-9), intersected with the exact support when all sources are bounded. The number of terms
``K`` doubles from 64 until the estimated W1 truncation error
``(b - a) sqrt(sum_{K/2 <= k < K} 2 |phi(t_k)|^2 / (k pi)^2)`` (Parseval bound on the cdf error,
tail estimated by the last half of the computed terms) is below ``tolerance * std``; at most
``2**16`` terms. Single-source and all-Gaussian forms are returned in closed form instead.
"""
from __future__ import annotations

import math

import numpy as np

from .result import (AffineMapDist, AffineSourceDist, ClippedDist, CosDist, FoldedDist,
                     MonotoneDist, NormalDist, PointMass, _MONO)
from .sources import REGISTRY

SQRT3 = math.sqrt(3.0)
K_MIN = 64
K_MAX = 2 ** 16
_GAUSS = (0, 8)      # norm, residual
_Z = np.linspace(-9.0, 9.0, 2049)
_ZW = np.exp(-0.5 * _Z * _Z)
_ZW /= _ZW.sum()


def terms(uv):
    """(c, ids, coefs) of the non-zero, non-phantom terms of an uncertain value's form."""
    a = uv._a
    if a.shape[0] == 0:
        return uv._c, np.zeros(0, dtype=np.int64), np.zeros(0)
    nz = np.flatnonzero(a)
    ids = uv._o + nz
    coef = a[nz]
    keep = REGISTRY.var[ids] > 0
    return uv._c, ids[keep], coef[keep]


def cumulants_of(c, ids, coef):
    a2 = coef * coef
    k2 = float(a2.sum())
    k3 = float((a2 * coef) @ REGISTRY.k3[ids])
    k4 = float((a2 * a2) @ REGISTRY.k4[ids])
    return (c, k2, k3, k4)


def approximation_error(uv):
    """sum |a_j| err_j over the approximation (residual/phantom) sources of the form."""
    a = uv._a
    n = a.shape[0]
    if n == 0:
        return 0.0
    return float(np.abs(a) @ REGISTRY.err[uv._o:uv._o + n])


def _log_sinc_series(p2, p4, p6, p8, p10, t):
    """sum_j log sinc(sqrt3 a_j t) for small |sqrt3 a_j t| from power sums p_r = sum a^r."""
    u2 = 3.0 * t * t
    return -(u2 * p2 / 6.0 + u2 ** 2 * p4 / 180.0 + u2 ** 3 * p6 / 2835.0
             + u2 ** 4 * p8 / 37800.0 + u2 ** 5 * p10 / 467775.0)


def char_function(c, ids, coef, t):
    """phi_v(t) for the form c + sum coef_j Z_{ids_j} (vectorised over a 1-D array t)."""
    t = np.asarray(t, dtype=float)
    kinds = REGISTRY.kind[ids]
    logmag = np.zeros(t.shape)
    phase = c * t
    extra = np.ones(t.shape, dtype=complex)
    g = np.isin(kinds, _GAUSS)
    if g.any():
        s2 = float(coef[g] @ coef[g])
        logmag -= 0.5 * s2 * t * t
    tmax = float(np.max(np.abs(t))) if t.size else 0.0
    u = kinds == 1
    if u.any():
        cu = coef[u]
        small = np.abs(cu) * SQRT3 * tmax <= 0.5
        if small.sum() > 32:
            cs = cu[small]
            c2 = cs * cs
            logmag += _log_sinc_series(c2.sum(), (c2 * c2).sum(), (c2 ** 3).sum(),
                                       (c2 ** 4).sum(), (c2 ** 5).sum(), t)
            cu = cu[~small]
        if cu.size:
            prod = np.ones(t.shape)
            step = max(1, 2 ** 21 // max(1, t.size))
            for s in range(0, cu.size, step):
                prod *= np.prod(np.sinc(np.multiply.outer(cu[s:s + step], t) * (SQRT3 / math.pi)),
                                axis=0)
            extra *= prod
    lp = kinds == 2
    if lp.any():
        cl = coef[lp]
        step = max(1, 2 ** 21 // max(1, t.size))
        for s in range(0, cl.size, step):
            logmag -= np.log1p(0.5 * np.multiply.outer(cl[s:s + step], t) ** 2).sum(axis=0)
    other = ~(g | u | lp)
    if other.any():
        for sid, a in zip(ids[other], coef[other]):
            extra *= REGISTRY.sources[int(sid)].cf(a * t)
    return np.exp(logmag + 1j * phase) * extra


def _support(c, ids, coef):
    lo = REGISTRY.slo[ids]
    hi = REGISTRY.shi[ids]
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        return -math.inf, math.inf
    p = coef > 0
    low = c + float(np.sum(np.where(p, coef * lo, coef * hi)))
    high = c + float(np.sum(np.where(p, coef * hi, coef * lo)))
    return low, high


def affine_distribution(uv, tolerance=1e-6):
    """Exact distribution of the affine form of an uncertain value (no final nonlinearity)."""
    c, ids, coef = terms(uv)
    return _affine_dist(c, ids, coef, tolerance)


def _affine_dist(c, ids, coef, tolerance):
    if ids.size == 0:
        d = PointMass(c)
        d.info["cos_terms"] = 0
        d.numeric_error = 0.0
        return d
    cum = cumulants_of(c, ids, coef)
    kinds = REGISTRY.kind[ids]
    if ids.size == 1:
        src = REGISTRY.sources[int(ids[0])]
        d = AffineSourceDist(src, c, float(coef[0]), cum)
        d.numeric_error = 0.0
        d.info["cos_terms"] = 0
        return d
    if np.all(np.isin(kinds, _GAUSS)):
        d = NormalDist(c, math.sqrt(cum[1]))
        d.numeric_error = 0.0
        d.info["cos_terms"] = 0
        return d
    return _cos(c, ids, coef, cum, tolerance)


def _cos(c, ids, coef, cum, tolerance):
    k1, k2, k3, k4 = cum
    sd = math.sqrt(k2)
    L = 10.0 if tolerance >= 1e-9 else 12.0
    half = L * math.sqrt(k2 + math.sqrt(abs(k4)))
    a, b = k1 - half, k1 + half
    slo, shi = _support(c, ids, coef)
    a, b = max(a, slo), min(b, shi)
    width = b - a
    K = K_MIN
    k = np.arange(K, dtype=float)
    phi = char_function(c, ids, coef, k * math.pi / width)
    target = tolerance * sd
    err = math.inf
    while True:
        kk = np.arange(K // 2, K, dtype=float)
        err = width * math.sqrt(float(np.sum(2.0 * np.abs(phi[K // 2:]) ** 2 / (kk * math.pi) ** 2)))
        if err <= target or K >= K_MAX:
            break
        knew = np.arange(K, 2 * K, dtype=float)
        phi = np.concatenate((phi, char_function(c, ids, coef, knew * math.pi / width)))
        K *= 2
    # trim negligible trailing terms (cheaper tables)
    mag = np.abs(phi)
    tiny = 1e-16 * mag[0]
    last = int(np.flatnonzero(mag > tiny)[-1]) + 1 if np.any(mag > tiny) else 1
    Kt = max(16, last)
    phi = phi[:Kt]
    t = np.arange(Kt, dtype=float) * math.pi / width
    Fk = (2.0 / width) * np.real(phi * np.exp(-1j * t * a))
    Fk[0] = 2.0 / width     # exactly (phi(0) = 1); CosDist halves the k = 0 term
    d = CosDist(a, b, Fk, cum)
    d.numeric_error = float(err)
    d.info["cos_terms"] = int(K)
    d.info["cos_interval"] = (float(a), float(b))
    return d


def quadrature_nodes(uv):
    """Nodes and weights for E[g(v)] over the exact distribution of v's affine form."""
    c, ids, coef = terms(uv)
    if ids.size == 0:
        return np.array([c]), np.array([1.0])
    kinds = REGISTRY.kind[ids]
    if ids.size == 1:
        x, w = REGISTRY.sources[int(ids[0])].nodes()
        return c + coef[0] * x, w
    if np.all(np.isin(kinds, _GAUSS)):
        return c + math.sqrt(float(coef @ coef)) * _Z, _ZW
    d = _affine_dist(c, ids, coef, 1e-7)
    return d._quad()


def _structure(uv):
    """Peel scalar affine maps off the top of the graph: (inner node, s, t) with
    value = s * inner + t, stopping at a clip / monotone unary / abs node."""
    s, t = 1.0, 0.0
    node = uv
    while True:
        op = node._op
        args = node._args
        if op == "addc":
            t += s * args[1]
            node = args[0]
        elif op == "mulc":
            s *= args[1]
            node = args[0]
        elif op == "divc":
            s /= args[1]
            node = args[0]
        elif op == "neg":
            s = -s
            node = args[0]
        elif op == "rsubc":
            t += s * args[1]
            s = -s
            node = args[0]
        else:
            return node, s, t


def evaluate_exact(uv, tolerance=1e-6):
    """Exact-method distribution of an uncertain value.

    If the value is (a scalar affine map of) ``clip``, ``np.maximum/np.minimum`` with a constant,
    a monotone function (exp, log, sqrt, ...) or ``abs`` of an uncertain value, that last step is
    applied exactly to the distribution of its argument (clip keeps the exact point masses at
    the bounds). Otherwise the distribution of the affine form is returned, whose approximation
    error (from earlier nonlinear steps) is ``error_estimate`` minus the numerical COS error.
    """
    node, s, t = _structure(uv)
    op = node._op
    dist = None
    approx_from = uv
    if s != 0.0:
        if op == "clip":
            inner, lo, hi = node._args
            if type(inner).__name__ == "UncertainValue":
                base = affine_distribution(inner, tolerance)
                dist = ClippedDist(base, lo, hi)
                dist.numeric_error = base.numeric_error
                approx_from = inner
                dist.info.update(base.info)
                dist.info["clip_mass_lo"] = dist.mass_lo
                dist.info["clip_mass_hi"] = dist.mass_hi
        elif op == "unary" and node._args[1] in _MONO:
            inner = node._args[0]
            base = affine_distribution(inner, tolerance)
            dom = _MONO[node._args[1]][3]
            if not math.isfinite(dom) or float(base.cdf(dom)) <= 1e-15:
                dist = MonotoneDist(base, node._args[1])
                dist.numeric_error = base.numeric_error
                dist.info.update(base.info)
                approx_from = inner
        elif op == "unary" and node._args[1] == "absolute":
            inner = node._args[0]
            base = affine_distribution(inner, tolerance)
            dist = FoldedDist(base)
            dist.numeric_error = base.numeric_error
            dist.info.update(base.info)
            approx_from = inner
    if dist is None:
        dist = affine_distribution(uv, tolerance)
        approx = approximation_error(uv)
    else:
        approx = approximation_error(approx_from)
        if s != 1.0 or t != 0.0:
            num = dist.numeric_error
            info = dist.info
            dist = AffineMapDist(dist, s, t)
            dist.info = info
            dist.numeric_error = num * abs(s)
            approx *= abs(s)
    dist.method = "exact"
    dist.approximation_error = approx
    dist.error_estimate = float(dist.numeric_error + approx)
    dist.info["tolerance"] = tolerance
    dist.info["approximation_error"] = approx
    dist.info["numeric_error"] = dist.numeric_error
    return dist
