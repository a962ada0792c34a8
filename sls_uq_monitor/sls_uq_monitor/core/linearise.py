"""Statistical linearisation of nonlinear steps: unary functions, products and quotients.

``g(v)`` is replaced by ``alpha + beta * v + sigma_r * R`` where ``R`` is a new independent
(Gaussian) *residual* source and ``alpha, beta, sigma_r`` match the exact mean, covariance with
every source and variance (:func:`_linearise_unary`, :func:`_mul_uncertain`,
:func:`_div_uncertain`). The residual source also carries the sensitivity of later results to the
approximation: the estimated W1 error of a result is ``sum_r |a_r| * err_unit_r`` over the
approximation sources in its form (``UncertainValue.error_estimate``). Clip is in ``clip``.
"""
from __future__ import annotations

import contextlib
import math

import numpy as np

from . import sources as _sources
from .affine_law import IS_GAUSS, IS_SUBGAUSS, quadrature_nodes, terms
from .forms import _EMPTY, _append_source
from .graph import unary_function
from .sources import REGISTRY
from .value import UncertainValue, _new, _set_args

#: W1 error bound per unit coefficient of a Gaussian residual source (coupling argument:
#: E|g(v) - alpha - beta v| + E|sigma_r R| <= sigma_r (1 + sqrt(2/pi))).
RESIDUAL_ERR_UNIT = 1.0 + math.sqrt(2.0 / math.pi)


def _new_residual(sigma_r, what):
    src = _sources.ResidualSource(RESIDUAL_ERR_UNIT, what)
    return REGISTRY.add(src)


#: the product rule: Gauss-Legendre nodes per uniform term, Gauss-Hermite for the Gaussian rest,
#: for forms of at most this many uniform terms
PRODUCT_MAX_UNIFORMS = 3
PRODUCT_NODES = (6, 4)     # (measured: (5, 4) and (8, 6) give the same numbers to 1e-15)
#: (nodes, weights) of the two rules (public: the pixel batch builds the same rule for rows of forms)
PRODUCT_LEGENDRE = np.polynomial.legendre.leggauss(PRODUCT_NODES[0])
PRODUCT_HERMITE = np.polynomial.hermite_e.hermegauss(PRODUCT_NODES[1])
_SQRT3 = math.sqrt(3.0)
_RULE = ["grid"]
_KINKED = ("absolute",)


@contextlib.contextmanager
def product_rule_steps():
    """Within: a smooth unary step of a form of 2+ uniform and Gaussian terms, at most
    PRODUCT_MAX_UNIFORMS of them uniform, is linearised with the product rule's nodes instead of
    the form's COS density grid (``quadrature_nodes``). For a near-box form (a uniform plus narrow
    terms: the conditioned exact method's strata) the grid needs up to 32768 COS terms and its
    ringing moves Var g by ~2e-6 relative; the product rule needs <= 864 nodes and is exact for
    polynomials of degree < 12 per term (the unconditioned exact method keeps the grid)."""
    prev = _RULE[0]
    _RULE[0] = "product"
    try:
        yield
    finally:
        _RULE[0] = prev


def _product_nodes(x):
    """The product rule's nodes of ``x``'s form where the rule applies, else None (Gauss-Legendre
    per uniform term, Gauss-Hermite for the Gaussian rest; rows of forms: ``pixel_batch._product_rule``)."""
    c, ids, coef = terms(x)
    if ids.size < 2:
        return None
    kinds = REGISTRY.kind[ids]
    if not IS_SUBGAUSS[kinds].all() or IS_GAUSS[kinds].all() or np.sum(kinds == 1) > PRODUCT_MAX_UNIFORMS:
        return None
    # (one form: outer sums, the same additions as the pixel batch's compiled rows,
    # pixel_kernels._rule_nodes)
    u = kinds == 1
    nodes = np.array([c])
    x1 = PRODUCT_LEGENDRE[0]
    for r in (np.abs(coef[u]) * _SQRT3).tolist():
        nodes = np.add.outer(nodes, r * x1).ravel()
    g = coef[~u]
    s = math.sqrt(float(g @ g)) if g.size else 0.0
    if s > 0:
        nodes = np.add.outer(nodes, s * PRODUCT_HERMITE[0]).ravel()
    return nodes, product_rule_weights(int(u.sum()), s > 0)


def product_rule_weights(n_uniform, gauss):
    """The product rule's tensor weights for forms of ``n_uniform`` uniform terms and, if
    ``gauss``, a Gaussian rest (node order as :func:`_product_nodes`; the same for every such
    form: the pixel batch uses them for all its rows)."""
    w = np.ones(1)
    w1 = PRODUCT_LEGENDRE[1] / 2.0
    for _ in range(n_uniform):
        w = np.multiply.outer(w, w1).ravel()
    if gauss:
        w = np.multiply.outer(w, PRODUCT_HERMITE[1] / PRODUCT_HERMITE[1].sum()).ravel()
    return w


_DOMAIN_POS = {"log": True, "log2": True, "log10": True}
_DOMAIN_NONNEG = {"sqrt": True}

def _linearise_unary(x, name, param=None):
    """Statistical linearisation of g(x) for a unary function g.

    The exact moments E[g(v)], E[g(v)(v - mu)] and E[g(v)^2] are computed by quadrature over the
    *exact* distribution of the affine form v (its source's quantile nodes for a single source,
    Gauss-Hermite-type nodes for a Gaussian form, the COS density grid otherwise). The result is
    ``E[g] + beta (v - mu) + sigma_r R`` with ``beta = Cov(g, v) / Var(v)`` and an independent
    Gaussian residual ``R`` whose variance makes Var exact. The approximation's W1 error is
    estimated by ``(1 + sqrt(2/pi)) sigma_r`` (a coupling bound). Non-finite moments (e.g. 1/x
    with mass near 0) give a result whose error estimate is infinite, so ``evaluate`` falls back
    to Monte Carlo.
    """
    fn = unary_function(name, param)
    args = (x, name) if param is None else (x, name, param)
    op = "unary"
    a = x._a
    n = a.shape[0]
    if n == 0 or not a.any():
        with np.errstate(all="ignore"):
            val = float(fn(np.float64(x._c)))
        return _new(val, _EMPTY, 0, op, args)
    pn = _product_nodes(x) if _RULE[0] == "product" and name not in _KINKED else None
    nodes, w = pn if pn is not None else quadrature_nodes(x)
    mu = x._c
    var = x.var()
    with np.errstate(all="ignore"):
        g = fn(nodes)
    if name in _DOMAIN_POS or name in _DOMAIN_NONNEG or name in ("reciprocal", "power"):
        bad = ~np.isfinite(g)
        if np.any(bad & (w > 1e-14)):
            eg = math.nan
        else:
            g = np.where(bad, 0.0, g)
            eg = None
    else:
        eg = None
    with np.errstate(all="ignore"):
        if eg is None:
            eg = float(g @ w)
            egv = float((g * (nodes - mu)) @ w)
            d = g - eg     # centred: E g^2 - (E g)^2 cancels ~8 digits for a narrow form
            var_g = float((d * d) @ w)
        else:
            egv = var_g = math.nan
    finite = math.isfinite(eg) and math.isfinite(egv) and math.isfinite(var_g)
    if not finite:
        # no usable linearisation: constant + phantom with infinite error -> MC fallback
        pid = REGISTRY.add(_sources.PhantomSource(math.inf, f"{name}: non-finite moments"))
        coef, o = _append_source(a * 0.0, x._o, pid, 1.0)
        return _new(eg if math.isfinite(eg) else 0.0, coef, o, op, args)
    beta = egv / var if var > 0 else 0.0
    var_g = max(var_g, 0.0)
    res_var = var_g - beta * beta * var
    scale = max(abs(eg), math.sqrt(var_g), 1e-300)
    if res_var <= (1e-13 * scale) ** 2:
        return _new(eg, a * beta, x._o, op, args)
    sid = _new_residual(math.sqrt(res_var), name)
    coef, o = _append_source(a * beta, x._o, sid, math.sqrt(res_var))
    return _new(eg, coef, o, op, args)


def _mul_uncertain(x, y):
    """Product of two uncertain values: exact second-order statistical linearisation.

    With standardised independent sources (E Z = 0, E Z^2 = 1, E Z^3 = g_j, E Z^4 = 3 + k_j),
    x = cx + X, y = cy + Y, the mean, the covariance with every source and the variance of x*y
    are computed exactly:  E[xy] = cx cy + sum a_j b_j;  Cov(xy, Z_j) = cx b_j + cy a_j +
    a_j b_j g_j;  E[X^2 Y^2] = (sum a^2)(sum b^2) + 2 (sum ab)^2 + sum a^2 b^2 k_j.
    The remaining variance goes to an independent Gaussian residual source.
    """
    ax, ay = x._a, y._a
    if ax.shape[0] == 0 or not ax.any():
        out = y * x._c
        _set_args(out, "mul", x, y)
        return out
    if ay.shape[0] == 0 or not ay.any():
        out = x * y._c
        _set_args(out, "mul", x, y)
        return out
    # align
    o = min(x._o, y._o)
    e = max(x._o + ax.shape[0], y._o + ay.shape[0])
    A = np.zeros(e - o)
    B = np.zeros(e - o)
    A[x._o - o:x._o - o + ax.shape[0]] = ax
    B[y._o - o:y._o - o + ay.shape[0]] = ay
    var = REGISTRY.var[o:e]
    g3 = REGISTRY.k3[o:e]
    k4 = REGISTRY.k4[o:e]
    cx, cy = x._c, y._c
    AB = A * B * var
    sab = float(AB.sum())
    saa = float((A * A) @ var)
    sbb = float((B * B) @ var)
    mean = cx * cy + sab
    beta = cx * B + cy * A + A * B * g3
    ex2y = float((A * A * B) @ g3)
    exy2 = float((A * B * B) @ g3)
    ex2y2 = saa * sbb + 2 * sab * sab + float((AB * A * B) @ k4)
    second = (cx * cy) ** 2 + cx * cx * sbb + cy * cy * saa + ex2y2 + 4 * cx * cy * sab \
        + 2 * cx * exy2 + 2 * cy * ex2y
    var_xy = max(second - mean * mean, 0.0)
    lin_var = float((beta * beta) @ var)
    res_var = var_xy - lin_var
    scale = max(abs(mean), math.sqrt(var_xy), 1e-300)
    if res_var <= (1e-13 * scale) ** 2:
        return _new(mean, beta, o, "mul", (x, y))
    sid = _new_residual(math.sqrt(res_var), "product")
    coef, o2 = _append_source(beta, o, sid, math.sqrt(res_var))
    return _new(mean, coef, o2, "mul", (x, y))


def _div_uncertain(x, y):
    """x / y = x * (1/y): reciprocal linearised (see _linearise_unary), then the product."""
    ay = y._a
    if ay.shape[0] == 0 or not ay.any():
        if y._c == 0:
            raise ZeroDivisionError("division by an uncertain value that is exactly 0")
        out = x * (1.0 / y._c)
        _set_args(out, "div", x, y)
        return out
    r = _linearise_unary(y, "reciprocal")
    out = _mul_uncertain(x, r) if type(x) is UncertainValue else r * x
    _set_args(out, "div", x, y)
    return out
