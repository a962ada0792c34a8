"""``np.clip`` (and ``np.maximum`` / ``np.minimum`` with a constant) of an uncertain value.

For further propagation a clip is statistically linearised (:func:`_clip`), with a fast path
that keeps the value and adds a zero-variance *phantom* source when the clipped mass is
negligible, closed-form tail moments for forms of Gaussian and uniform sources (the largest
uniform terms exact, the rest Gaussian, with an Edgeworth error estimate), for forms with other
sources quadrature over the dominant non-Gaussian source's nodes with the rest Gaussian plus its
first Edgeworth terms in closed form (``_split_plan``, with an error estimate; the remainder's part
that is a function of that source goes to *derived* sources of it, ``_TailRemainders``), and
quadrature over the exact (COS) distribution when neither estimate is small enough. ``evaluate``
of a clipped value itself is exact (``exact``).
"""
from __future__ import annotations

import contextlib
import math

import numpy as np
from scipy import special as _special

from . import sources as _sources
from .affine_law import DERIVED_KIND as _DERIVED_KIND
from .affine_law import _kernels, quadrature_nodes
from .forms import _EMPTY, _append_source, _involves_heavy, _involves_other, add_source
from .linearise import RESIDUAL_ERR_UNIT
from .sources import REGISTRY
from .value import UncertainValue, _check_const, _new

_INF = math.inf
#: A clip whose (Gaussian-approximated) expected excess E|clip(v) - v| is below this fraction of
#: std(v) is propagated as the identity plus a phantom error source; otherwise it is linearised.
CLIP_SKIP_REL = 1e-7


def _gauss_excess(z):
    """E[(Z - z)+] for a standard normal Z."""
    if z > 38:
        return 0.0
    return math.exp(-0.5 * z * z) / 2.5066282746310002 - z * 0.5 * math.erfc(z / 1.4142135623730951)


def _h_excess(z):
    """H(z) = integral_z^inf E[(Z - u)+] du = ((1 + z^2) Phi(-z) - z phi(z)) / 2."""
    if z > 38:
        return 0.0
    return 0.5 * ((1 + z * z) * 0.5 * math.erfc(z / 1.4142135623730951)
                  - z * math.exp(-0.5 * z * z) / 2.5066282746310002)


def _uniform_gauss_excess(a, o, n, var, tl, th):
    """Expected excess E[(v - mu - th)+] + E[(mu - tl - v)+] approximating v - mu as its largest
    uniform term (exact, half-width R) plus a Gaussian with the remaining variance: closed form
    (s^2 / 2R) [H((t - R)/s) - H((t + R)/s)]. Tails of forms dominated by a few uniform terms
    are far lighter than the Gaussian approximation of equal variance says."""
    au = np.abs(a) * REGISTRY.unif[o:o + n]
    i = int(np.argmax(au))
    a1 = float(au[i])
    if a1 <= 0.0:
        return math.inf
    R = 1.7320508075688772 * a1
    s2 = var - a1 * a1
    out = 0.0
    for t in (tl, th):
        if not math.isfinite(t):
            continue
        if s2 <= 1e-24 * var:
            out += max(R - t, 0.0) ** 2 / (4 * R)
        else:
            s = math.sqrt(s2)
            out += s2 / (2 * R) * (_h_excess((t - R) / s) - _h_excess((t + R) / s))
    return out


#: Closed-form clip moments for forms made of Gaussian and uniform sources only: the ``m`` largest
#: uniform terms (at most CLIP_EXACT_UNIFORMS) are integrated exactly and the rest is replaced by a
#: Gaussian of the same variance. Accepted when the leading Edgeworth estimate of that
#: replacement's effect on the tail moments, ``|kappa_4(rest)| / (48 R_1 s_rest^2)`` (``R_1`` the
#: largest uniform half-width, which bounds the smoothed tail function's curvature by 1/(2 R_1)),
#: is below CLIP_CLOSED_REL * std(v); otherwise quadrature over the exact COS distribution is
#: used. The error carried by the clip (3x, for mean, slope and residual std) is the leading
#: Edgeworth correction at the actual bounds, ``|kappa_4(rest)| / 24 * |d^4/dt^4 E(D - t)_+|``
#: (``_edgeworth``): an estimate, not a rigorous bound (Goldstein's W1 bound sum E|X|^3 / s^2 would
#: be ~100x larger for the paper's loop).
CLIP_EXACT_UNIFORMS = 3
CLIP_CLOSED_REL = 1e-3
_SQRT2PI = 2.5066282746310002
_SQRT3 = 1.7320508075688772
_E3_UNIF = 3.0 * _SQRT3 / 4.0        # E|a U|^3 / |a|^3 for a standardised uniform U
_ERFC = math.erfc
_EXP = math.exp


def _psi(z, nmax):
    """[E (Z - z)_+^n for n = 0..nmax], Z standard normal (recurrence from Stein's identity)."""
    q = 0.5 * _ERFC(z * 0.7071067811865476)
    ph = _EXP(-0.5 * z * z) / _SQRT2PI if z * z < 1400.0 else 0.0
    out = [q, ph - z * q]
    for n in range(2, nmax + 1):
        out.append((n - 1) * out[n - 2] - z * out[n - 1])
    return out


#: Memo of tail moments and Edgeworth terms: the clips of one value (the PID's clamp and the two
#: sides of its anti-windup excess) need the same few tails; cleared when it grows past 64 keys.
_TAIL_MEMO: dict = {}


def _tail_moments(t, s, R):
    """(P(D > t), E(D - t)_+, E(D - t)_+^2) for D = sum_i R_i U_i + s Z (U_i uniform on [-1, 1]).

    Memoised. For t < 0 (the tail holding most of the mass) always from the moments at -t, by
    the symmetry of D: (D - t)_+ = (D - t) + (t - D)_+ and t - D ~ D + t -- always, so the result
    is a function of (t, s, R) alone, never of what the memo happened to hold."""
    key = (t, s, R)
    memo = _TAIL_MEMO
    hit = memo.get(key)
    if hit is not None:
        return hit
    if t < 0.0 and (s > 0.0 or R):
        p, e1, e2 = _tail_moments(-t, s, R)
        var_d = s * s + sum(r * r for r in R) / 3.0
        out = (1.0 - p, e1 - t, max(var_d + t * t - e2, 0.0))
    else:
        out = _tail_moments_direct(t, s, R)
    if len(memo) >= 64:
        memo.clear()
    memo[key] = out
    return out


def _corners(t, R):
    """The 2^m corners of a sum of m uniforms: [(t + sum_i eps_i R_i, prod_i eps_i)] over the sign
    choices eps (the central-difference stencil both tail functions below sum over), and
    prod(2 R_i)."""
    m = len(R)
    den = 1.0
    for r in R:
        den *= 2.0 * r
    out = []
    for mask in range(1 << m):
        shift = t
        sign = 1.0
        for i in range(m):
            if mask >> i & 1:
                shift += R[i]
                sign = -sign
            else:
                shift -= R[i]
        out.append((shift, sign))
    return out, den


def _tail_moments_direct(t, s, R):
    """_tail_moments computed: each uniform is a central difference of the next-order Gaussian
    partial moment."""
    m = len(R)
    if m == 0:
        if s <= 0.0:
            return (1.0 if t < 0 else 0.0, max(-t, 0.0), max(-t, 0.0) ** 2)
        p = _psi(t / s, 2)
        return p[0], s * p[1], s * s * p[2]
    # sum over the 2^m corners: sign * Psi_{k+m}(t + sum eps_i R_i) / prod(2 R_i)
    acc = [0.0, 0.0, 0.0]
    fact = (1.0, 1.0, 2.0, 6.0, 24.0, 120.0)
    corners, den = _corners(t, R)
    for shift, sign in corners:
        if s > 0.0:
            p = _psi(shift / s, m + 2)
            for k in range(3):
                n = k + m
                acc[k] += sign * s ** n * p[n] / fact[n]
        else:
            y = max(-shift, 0.0)
            for k in range(3):
                n = k + m
                acc[k] += sign * y ** n / fact[n]
    return acc[0] / den, acc[1] / den, 2.0 * acc[2] / den


def _edgeworth(t, s, R, k4):
    """|kappa_4 / 24 * d^4/dt^4 E(D - t)_+|: the leading Edgeworth correction to the excess when the
    non-exact part of D (fourth cumulant -k4) is replaced by a Gaussian of std s. Even in t (D is
    symmetric), memoised."""
    t = abs(t)
    key = ("edgeworth", t, s, R, k4)
    hit = _TAIL_MEMO.get(key)
    if hit is None:
        if len(_TAIL_MEMO) >= 64:
            _TAIL_MEMO.clear()
        hit = _TAIL_MEMO[key] = _edgeworth_direct(t, s, R, k4)
    return hit


def _edgeworth_direct(t, s, R, k4):
    m = len(R)
    if s <= 0.0 or m == 0:
        return 0.0
    corners, den = _corners(t, R)
    acc = 0.0
    for shift, sign in corners:
        z = shift / s
        if m == 3:
            g = 0.5 * _ERFC(z * 0.7071067811865476)
        else:
            ph = _EXP(-0.5 * z * z) / _SQRT2PI if z * z < 1400.0 else 0.0
            g = ph / s if m == 2 else z * ph / (s * s)
        acc += sign * g
    return k4 / 24.0 * abs(acc / den)


_CLIP_CACHE = [None, 0, None]   # last (coefficient array, offset, form statistics)


def _form_stats(a, o, n):
    """(var, uniform half-widths kept exactly, Gaussian rest std, W1 bound) of a form of Gaussian
    and uniform sources, or None when the closed form does not apply / is not accurate enough."""
    c = _CLIP_CACHE
    if c[0] is a and c[1] == o:
        return c[2]
    reg = REGISTRY
    a2 = a * a
    var = float(a2 @ reg.var[o:o + n])
    if _involves_other(o, n, a):
        st = (var, None, 0.0, _INF, 0.0)
    else:
        au2 = a2 * reg.unif[o:o + n]
        vu = float(au2.sum())
        if vu <= 0.0:
            st = (var, (), math.sqrt(var), 0.0, 0.0)
        else:
            k = CLIP_EXACT_UNIFORMS
            t2 = np.sort(au2)[:-k - 1:-1]     # the k largest, descending (a full sort of ~1e3
            t2 = t2[t2 > 0.0].tolist()         # floats is ~10x faster than argpartition)
            s4 = 1.2 * float(au2 @ au2)        # |kappa_4| of all uniform terms
            target = CLIP_CLOSED_REL * math.sqrt(var)
            R1 = _SQRT3 * math.sqrt(t2[0])
            st = (var, None, 0.0, _INF, 0.0)
            for m in range(1, len(t2) + 1):     # fewest exact terms meeting the target
                ex = t2[:m]
                rest2 = max(var - sum(ex), 0.0)
                k4 = max(s4 - 1.2 * sum(v * v for v in ex), 0.0)
                if k4 <= 1e-15 * s4:
                    bound = 0.0
                else:   # leading Edgeworth term: |kappa_4(rest)| sup|h''''| / 24
                    bound = k4 / (48.0 * R1 * rest2) if rest2 > 0.0 else _INF
                if bound <= target or m == len(t2):
                    R = tuple(_SQRT3 * math.sqrt(v) for v in ex)
                    st = (var, R, math.sqrt(rest2), bound, k4)
                    break
    c[0], c[1], c[2] = a, o, st
    return st


def _clip(x, lo, hi):
    """np.clip of an uncertain value.

    * ``evaluate`` of the clipped value (or of a scalar affine map of it) gives its exact
      distribution: the affine form's continuous part between the bounds plus the masses
      F(lo) at lo and 1 - F(hi) at hi.
    * For further propagation the clip is statistically linearised (:func:`clip_plan`). Fast
      path: when the expected excess E|clip(v) - v| is below ``CLIP_SKIP_REL * std(v)`` the clip
      is the identity plus a zero-variance *phantom* source that carries that excess as its error
      (and when E|clip(v) - bound| is that small, the constant bound plus such a phantom).
      Otherwise alpha, beta and the residual variance are the exact mean, covariance and
      variance: in closed form for Gaussian forms; for Gaussian + uniform forms with the largest
      uniform terms exact and the rest Gaussian (``CLIP_CLOSED_REL``; its W1 bound joins the
      residual's error); for forms with other sources by quadrature over the dominant
      non-Gaussian source's nodes, the rest Gaussian + Edgeworth terms (``_split_plan``; its
      estimate joins the residual's error likewise); otherwise by quadrature over the exact
      distribution of v, as for smooth unary functions. Excess estimates for forms with other (e.g. heavy-tailed) sources come
      from the exact distribution.
    """
    if type(x) is not UncertainValue:
        raise TypeError("clip: expected an uncertain value")
    lo_f, hi_f = clip_bounds(lo, hi)
    plan = clip_plan(x._c, x._a, x._o, lo_f, hi_f, x)
    return apply_clip_plan(plan, (x, lo_f, hi_f))


def clip_bounds(lo, hi):
    """The clip's bounds as floats (None -> -inf / inf); ValueError for NaN or lo > hi."""
    if type(lo) is float and -_INF < lo < _INF:
        lo_f = lo
    else:
        lo_f = -_INF if lo is None else _check_const(lo, "clip lower bound")
    if type(hi) is float and -_INF < hi < _INF:
        hi_f = hi
    else:
        hi_f = _INF if hi is None else _check_const(hi, "clip upper bound")
    if lo_f > hi_f:
        raise ValueError(f"clip: lower bound {lo_f} is above upper bound {hi_f}")
    return lo_f, hi_f


def apply_clip_plan(plan, args):
    """The clipped value of a :func:`clip_plan`: registers the plan's new source (phantom or
    residual), if any, and builds the value (graph node ``clip`` with ``args``)."""
    kind = plan[0]
    if kind == "value":
        return _new(plan[1], plan[2], plan[3], "clip", args)
    if kind == "bound":
        pid = REGISTRY.add_phantom(plan[2])
        r, o2 = _append_source(_EMPTY, 0, pid, 1.0)
        return _new(plan[1], r, o2, "clip", args)
    if kind == "phantom":
        pid = REGISTRY.add_phantom(plan[4])
        coef, o2 = _append_source(plan[2], plan[3], pid, 1.0)
        return _new(plan[1], coef, o2, "clip", args)
    coef, o2 = plan[2], plan[3]
    for sid, k in plan_sources(plan):
        coef, o2 = _append_source(coef, o2, sid, k)
    return _new(plan[1], coef, o2, "clip", args)


def plan_sources(plan):
    """The sources of a ``residual`` or ``shared`` clip plan beyond its coefficients: [(id,
    coefficient)], registering the new ones (a new residual; the shared remainders' basis
    sources not registered yet, then a phantom for the plan's error estimate)."""
    if plan[0] == "residual":
        return [(REGISTRY.add_residual(plan[5]), plan[4])]
    shared, terms, err = plan[4], plan[5], plan[6]
    comb, dcomb = shared.combination(terms)
    ids = shared.ids
    while len(ids) < len(comb):
        ids.append(REGISTRY.add_residual(RESIDUAL_ERR_UNIT))
    out = [(ids[j], k) for j, k in enumerate(comb) if k != 0.0]
    dids = shared.dids
    while len(dids) < len(dcomb):
        dids.append(add_source(shared.derived_source(len(dids))))
    out += [(dids[j], k) for j, k in enumerate(dcomb) if k != 0.0]
    if err > 0.0:
        out.append((REGISTRY.add_phantom(err), 1.0))
    return out


def clip_plan(c, a, o, lo_f, hi_f, x=None):
    """The statistical linearisation of clip(v, lo_f, hi_f) for the affine form v = c + a . Z
    (coefficients ``a`` over source ids o, o+1, ...), without creating anything. One of

    * ``("value", const, coefs, offset)``: const + coefs . Z, no new source;
    * ``("phantom", const, coefs, offset, err)``: that plus a new phantom source carrying ``err``;
    * ``("bound", bound, err)``: the constant bound plus a new phantom carrying ``err``;
    * ``("residual", const, coefs, offset, sigma, err_unit)``: plus a new Gaussian residual
      source with coefficient ``sigma`` and W1 error unit ``err_unit``;
    * ``("shared", const, coefs, offset, remainders, terms, err)``: plus a combination of the
      form's shared tail remainders (``_TailRemainders``: Gaussian residual sources registered
      once per form and threshold, reused by its other clips) and a phantom carrying ``err``.

    ``coefs`` share the layout of ``a``. ``x``: the value itself when there is one (quadrature
    over its exact law reuses the last form's nodes); built from (c, a, o) otherwise. Used by
    :func:`_clip` and by the traced replay of a loop (``sls_uq_monitor.traced``), so both
    linearise identically."""
    n = a.shape[0]
    if n == 0:
        return ("value", min(max(c, lo_f), hi_f), _EMPTY, 0)
    var, R, s_rest, bound, k4_rest = _form_stats(a, o, n)
    if var <= 0.0:
        val = min(max(c, lo_f), hi_f)
        return ("value", val, a * (1.0 if lo_f < c < hi_f else 0.0), o)
    sd = math.sqrt(var)
    if R is not None and bound <= CLIP_CLOSED_REL * sd:
        tl = lo_f - c
        th = hi_f - c
        # upper excess U = (D - th)+, lower L = (tl - D)+ (D = v - c is symmetric)
        pu, eu, eu2 = _tail_moments(th, s_rest, R) if th < _INF else (0.0, 0.0, 0.0)
        pl, el, el2 = _tail_moments(-tl, s_rest, R) if tl > -_INF else (0.0, 0.0, 0.0)
        skip = CLIP_SKIP_REL * sd
        if k4_rest > 0.0:   # error estimate of the Gaussian replacement at these bounds
            bound = (_edgeworth(th, s_rest, R, k4_rest) if th < _INF else 0.0) + \
                (_edgeworth(-tl, s_rest, R, k4_rest) if tl > -_INF else 0.0)
        if el + eu <= skip:
            return ("phantom", c, a, o, el + eu + bound)
        # all mass beyond one bound: the constant bound (|clip(v) - lo| <= (v - lo)+ and
        # |clip(v) - hi| <= (hi - v)+)
        for bnd, t_mirror in ((lo_f, tl), (hi_f, -th)):
            if -_INF < bnd < _INF:
                other = _tail_moments(t_mirror, s_rest, R)[1]
                if other <= skip:
                    return ("bound", bnd, other + bound)
        mu_ = eu2 + th * eu if th < _INF else 0.0            # E[D U]
        ml_ = -(el2 - tl * el) if tl > -_INF else 0.0         # E[D L]
        eg = c + el - eu
        beta = 1.0 + (ml_ - mu_) / var
        res_var = el2 + eu2 - (el - eu) ** 2 - (ml_ - mu_) ** 2 / var
        var_g = beta * beta * var + max(res_var, 0.0)
        if res_var <= (1e-13 * max(abs(eg), math.sqrt(var_g), 1e-300)) ** 2 and bound == 0.0:
            return ("value", eg, a * beta, o)
        sr = math.sqrt(max(res_var, 0.0))
        if sr <= 0.0:
            return ("phantom", eg, a * beta, o, 3.0 * bound)
        # moment errors of the Gaussian replacement: |d alpha| + |d beta| sd + |d sigma| ~ bound
        return ("residual", eg, a * beta, o, sr, RESIDUAL_ERR_UNIT + 3.0 * bound / sr)
    if R is None:     # non-Gaussian, non-uniform sources: the dominant one exact, the rest Edgeworth
        plan = _split_plan(c, a, o, n, var, sd, lo_f, hi_f)
        if plan is not None:
            return plan
    heavy = _involves_heavy(o, n, a)
    if not heavy:
        zl = (c - lo_f) / sd
        zh = (hi_f - c) / sd
        excess = _gauss_excess(zl) + _gauss_excess(zh)
        if excess > CLIP_SKIP_REL:
            excess = _uniform_gauss_excess(a, o, n, var, c - lo_f, hi_f - c) / sd
        if excess <= CLIP_SKIP_REL:
            return ("phantom", c, a, o, excess * sd)
    if x is None:
        x = _new(c, a, o, "clip", (None,))
    nodes, w = quadrature_nodes(x)
    excess_exact = float(((np.maximum(lo_f - nodes, 0.0) + np.maximum(nodes - hi_f, 0.0))) @ w)
    if excess_exact <= CLIP_SKIP_REL * sd:
        return ("phantom", c, a, o, excess_exact)
    g = np.clip(nodes, lo_f, hi_f)
    eg = float(g @ w)
    egv = float((g * (nodes - c)) @ w)
    eg2 = float((g * g) @ w)
    beta = egv / var
    var_g = max(eg2 - eg * eg, 0.0)
    coefs = a * beta
    res_var = var_g - beta * beta * var
    split = _dominant_split(c, a, o, n, var, lo_f, hi_f, egv, var_g)
    if split is not None:
        coefs, res_var = split
    if res_var <= (1e-13 * max(abs(eg), math.sqrt(var_g), 1e-300)) ** 2:
        return ("value", eg, coefs, o)
    return ("residual", eg, coefs, o, math.sqrt(res_var), RESIDUAL_ERR_UNIT)


def _split_nodes(src):
    """Every 4th of the source's normal-score nodes (1025; the integrand is smoothed by the
    Gaussian rest, so the trapezoid rule in z keeps converging fast), cached on the source."""
    hit = src.__dict__.get("_split_nodes")
    if hit is None:
        x, w = src.nodes()
        x, w = x[::4], w[::4] / w[::4].sum()
        hit = src._split_nodes = (x - float(x @ w), w)
    return hit


def _dominant_split(c, a, o, n, var, lo, hi, egv, var_g):
    """Coefficients matching the clip's covariance with its dominant non-Gaussian source too.

    A statistical linearisation alpha + beta v + residual matches Cov(clip(v), v), and for
    jointly Gaussian sources then also the covariance with every source (Stein's lemma). With a
    dominant non-Gaussian source Z_j (v = c + a_j Z_j + R) it does not: a heavy-tailed Z_j is
    where the clipped mass comes from, so Cov(clip(v), Z_j) differs from beta a_j, and a
    feedback loop that reuses Z_j downstream (the PID's anti-windup feeds 20 x the excess back
    into the integral) then gets the variance wrong (Laplace noise: power std -0.5 %, 3.5
    sampling errors off 10^6-sample MC at k = 199; without the clamp: 1.0). Here
    kappa_j = Cov(clip(v), Z_j) = E[Z_j E_R clip(c + a_j Z_j + R)] is computed by quadrature over
    Z_j's nodes with R ~ Normal(0, Var v - a_j^2) (the rest: many small terms; the Gaussian
    clip moments in closed form); the rest's terms keep a common slope
    beta_R = (Cov(clip, v) - a_j kappa_j) / Var R, so Cov(clip, v) stays exact; the residual takes
    Var clip - kappa_j^2 - beta_R^2 Var R. Returns (coefficients, residual variance), or None
    when there is no such source or the split is inconsistent (negative residual variance).

    Limitation: the residual stays independent of Z_j here (the split, :func:`_split_plan`, gives
    it its part that depends on Z_j: ``_TailRemainders``); this path serves the clips the split
    declines (its error estimate too large, a rest of infinite kurtosis)."""
    reg = REGISTRY
    kinds = reg.kind[o:o + n]
    real = reg.var[o:o + n] > 0
    cand = real & _non_gaussian(kinds) & (a != 0.0)     # non-Gaussian real sources the form uses
    if not cand.any():
        return None
    i = int(np.argmax(np.where(cand, np.abs(a), 0.0)))
    aj = float(a[i])
    var_r = var - aj * aj
    if not var_r > 1e-12 * var:
        return None
    src = reg.sources[o + i]
    if src is None or _has_derived_of(o, n, a, kinds, o + i):
        return None
    x, wz = _split_nodes(src)
    sr = math.sqrt(var_r)
    y = c + aj * x
    # E[clip(Y)] for Y ~ N(y, sr^2): lo + sr psi((lo - y)/sr) - sr psi((hi - y)/sr),
    # psi(z) = E(Z - z)_+ = phi(z) - z Phi(-z)
    h = np.full(y.shape, lo) if math.isfinite(lo) else y.copy()   # E[max(Y, lo)] or E[Y]
    for bound, sign in ((lo, 1.0), (hi, -1.0)):
        if math.isfinite(bound):
            z = (bound - y) / sr
            psi = np.exp(-0.5 * z * z) / _SQRT2PI - z * 0.5 * _special.erfc(z / math.sqrt(2.0))
            h = h + sign * sr * psi
    kappa = float(np.sum(x * h * wz))
    beta_r = (egv - aj * kappa) / var_r
    res_var = var_g - kappa * kappa - beta_r * beta_r * var_r
    if not res_var >= 0.0:
        return None
    coefs = a * beta_r
    coefs[i] = kappa
    return coefs, res_var


# ---- forms with non-Gaussian, non-uniform sources: dominant source exact, the rest Edgeworth ------
#: A clip of a form c + a_j Z_j + R whose largest non-Gaussian term is Z_j: E over Z_j by
#: quadrature on its normal-score nodes, and given Z_j = x the rest R (many small terms) as a
#: Gaussian of its variance s^2 corrected by the first Edgeworth terms of its exact cumulants
#: k3, k4 (E g(m + R) ~ G + k3/6 G^(3) + k4/24 G^(4) + k3^2/72 G^(6), G(m) = E g(m + sZ); for the
#: tail powers (m + R)_+^n all in closed form). The error estimate is the size of that correction
#: (on the excess E(v - t)_+, summed over the bounds) times the rest's standardised
#: |skewness| + |excess kurtosis| -- the factor by which each Edgeworth order is smaller than the
#: last: an estimate, not a rigorous bound. Used when it is below CLIP_CLOSED_REL * std(v), the
#: rest's std is at least SPLIT_MIN_REST * |a_j| (the Gaussian rest smooths the integrand over
#: Z_j's nodes; narrower rests need more nodes than SPLIT_NODES) and every term of the rest has
#: a finite fourth moment; otherwise quadrature over the exact (COS) law as before.
SPLIT_NODES = 513
SPLIT_MIN_REST = 0.1
_SPLIT = [None, 0, 0.0, None, {}, None]   # last (coefficients, offset, constant, setup, tail sums
#                                           by bound, its shared tail remainders)


def _split_nodes_unit(src):
    """SPLIT_NODES normal-score nodes of a standardised source with the quadrature's own mean 0
    and variance 1 exactly (so E v and Var v of the form are exact under it), in ascending and in
    descending order, each with the suffix sums of w, x w, x^2 w (the nodes beyond a window,
    where a tail power is a polynomial in x); cached on the source."""
    hit = src.__dict__.get("_split_nodes_unit")
    if hit is None:
        x, w = src.nodes()
        step = max(1, (x.size - 1) // (SPLIT_NODES - 1))
        x, w = x[::step], w[::step] / w[::step].sum()
        x = x - float(x @ w)
        x = x / math.sqrt(float((x * x) @ w))
        hit = []
        for xs, ws in ((x, w), (x[::-1].copy(), w[::-1].copy())):
            xw = xs * ws
            suffix = np.zeros((3, xs.size + 1))
            suffix[:, :-1] = np.cumsum(np.array([ws, xw, xs * xw])[:, ::-1], axis=1)[:, ::-1]
            hit.append((xs, ws, xw, suffix))
        src._split_nodes_unit = hit
    return hit


#: Beyond |m| = SPLIT_WINDOW s the Gaussian rest's tail terms are below phi(12) ~ 6e-32 (times
#: a polynomial): (m + R)_+^n is then 0 or m^n given Z_j, summed in closed form.
SPLIT_WINDOW = 12.0


_HEAVY_GROUPS = [0, ()]   # (groups scanned: ids below this, ids of those with an infinite kurtosis)


def _heavy_groups():
    """Ids of the source groups whose fourth moment is infinite (group ids only grow: the new
    ones are scanned once)."""
    top = _sources._NEXT_GROUP[0]
    if _HEAVY_GROUPS[0] < top:
        groups = _sources._GROUPS
        new = tuple(g for g in range(_HEAVY_GROUPS[0], top)
                    if getattr(groups.get(g), "heavy_tailed", False))
        _HEAVY_GROUPS[0], _HEAVY_GROUPS[1] = top, _HEAVY_GROUPS[1] + new
    return _HEAVY_GROUPS[1]


def _non_gaussian(kinds):
    """The terms a split may take as its dominant source: real sources that are neither Gaussian
    (normal, residual), phantoms nor derived (a function of another source)."""
    return (kinds != 0) & (kinds != 8) & (kinds != 9) & (kinds != _DERIVED_KIND)


def _has_derived_of(o, n, a, kinds, base_id):
    """Does the form have a derived term (``sources.DerivedSource``) of the source ``base_id``?
    (A derived source is registered after its base: in a loop the tick's new noise, the clips'
    dominant source, is newer than every derived term of its form, so one comparison answers.)"""
    pos = np.flatnonzero((kinds == _DERIVED_KIND) & (a != 0.0))
    if not pos.size or o + int(pos[-1]) < base_id:
        return False
    return any(REGISTRY.sources[o + p].base_id == base_id for p in pos.tolist())


def _split_setup(c, a, o, n, var):
    """(a_j, nodes x, weights w, x w, y = c + a_j x (ascending), s, k3, k4, lambda, j, suffix sums,
    c, the rest's Edgeworth coefficients (e1, e2) of k3, k4) of the split, or None."""
    reg = REGISTRY
    kinds = reg.kind[o:o + n]
    cand = _non_gaussian(kinds)
    i = int(np.argmax(np.where(cand, np.abs(a), 0.0)))
    aj = float(a[i])
    if not cand[i] or aj == 0.0:
        return None
    src = reg.sources[o + i]
    if src is None or _has_derived_of(o, n, a, kinds, o + i):
        return None
    s2 = var - aj * aj
    if not s2 > (SPLIT_MIN_REST * aj) ** 2:
        return None
    heavy = _heavy_groups()
    if heavy:       # every term of the rest needs a finite kurtosis
        cand[i] = False
        used = reg.grp[o:o + n][cand & (a != 0.0)]
        if any((used == g).any() for g in heavy):     # (np.isin: ~30 us for the few groups)
            return None
    r = a.copy()
    r[i] = 0.0                  # the rest's cumulants (not by subtraction: exact 0 when Gaussian)
    # Derived terms count as Gaussian here: their law is the earlier clips' rare excess (a
    # hockey stick of a heavy-tailed source's far tail, excess kurtosis ~1e6), which moves the
    # conditional excess by about its probability, while its cumulants would make the Edgeworth
    # terms meaningless (measured on the t(5) loop: |k4| / s^4 of the rest ~1e2 with them, ~0.2
    # without; the clip's split was then refused on most ticks)
    r[kinds == _DERIVED_KIND] = 0.0
    r2 = r * r
    k3 = float((r2 * r) @ reg.k3[o:o + n])
    k4 = float((r2 * r2) @ reg.k4[o:o + n])
    s = math.sqrt(s2)
    lam = abs(k3) / (s2 * s) + abs(k4) / (s2 * s2)
    x, w, xw, suffix = _split_nodes_unit(src)[0 if aj > 0 else 1]   # y = c + a_j x ascending
    return aj, x, w, xw, c + aj * x, s, k3, k4, lam, i, suffix, c, _edgeworth_coefficients(s, k3, k4)


def _split_tail(st, t):
    """Sums over Z_j's nodes at threshold t: (E U, E U^2, E Z_j U, correction size) for
    U = (v - t)_+, R Gaussian + Edgeworth terms; m = c + a_j Z_j - t."""
    aj, x, w, xw, y, s = st[:6]
    suffix, d, (e1, e2) = st[10], st[11] - t, st[12]       # d = c - t
    i0, i1 = _split_window(y, s, t)
    # nodes above the window: U = m + R, m = (c - t) + a_j x, so E[U | x] = m, E[U^2 | x] = m^2 + s^2
    sw, sxw, sx2w = suffix[:, i1].tolist()
    eu = d * sw + aj * sxw
    eu2 = (d * d + s * s) * sw + 2.0 * d * aj * sxw + aj * aj * sx2w
    ezu = d * sxw + aj * sx2w
    if i1 <= i0:
        return eu, eu2, ezu, 0.0
    a1, a2, a3, a4 = _kernels().split_tail_window(w, xw, y, i0, i1, t, s, e1, e2)
    return eu + a1, eu2 + a2, ezu + a3, a4


def _split_window(y, s, t):
    """The nodes (i0, i1) whose y lies within SPLIT_WINDOW s of the threshold t."""
    return np.searchsorted(y, (t - SPLIT_WINDOW * s, t + SPLIT_WINDOW * s)).tolist()


def _edgeworth_coefficients(s, k3, k4):
    """(e1, e2) of the split's Edgeworth terms: derivatives in m of f1, f2 (d/dm f_n = n f_{n-1},
    f_0 = Phi(m/s)), corr1 = phi(z) (e1 . (z, z^2 - 1, (z^2 - 6) z^2 + 3)),
    corr2 = phi(z) (e2 . (1, z, (z^2 - 3) z))."""
    c3, c4 = k3 / 6.0, k4 / 24.0
    c33 = k3 * k3 / 72.0
    e1 = np.array((-c3 / (s * s), c4 / s ** 3, c33 / s ** 5))
    e2 = np.array((2.0 * c3 / s, -2.0 * c4 / (s * s), -2.0 * c33 / s ** 4))
    return e1, e2


#: Below this fraction of its largest value a node's conditional excess counts as 0 (the window's
#: first nodes sit ~12 std of the rest below the threshold: their excess is ~phi(12) ~ 1e-32 of it)
_EXCESS_FLOOR = 1e-15


def _split_conditional_excess(st, t):
    """(M, E M, E[Z_j M], flipped) with M = E[U_t | Z_j = x] at each of Z_j's nodes x (the split's order),
    U_t = (v - t)_+, the rest Gaussian plus its Edgeworth terms (the summands of
    :func:`_split_tail`'s E U_t, node by node; ``cf_kernels.conditional_excess``): the part of the
    clip's remainder that is a function of the dominant source -- or M minus (y - t), the same
    function up to a linear one, when that is non-zero on fewer nodes (0 below the threshold's
    window, y - t above it; ``flipped``)."""
    aj, x, w, xw, y, s = st[:6]
    e1 = st[12][0]
    i0, i1 = _split_window(y, s, t)
    return _kernels().conditional_excess(x, w, y, i0, i1, t, s, e1, _EXCESS_FLOOR, _sources.DERIVED_MIN_WEIGHT)


#: The part of a split clip's remainder that is a function of the dominant source Z_j, E[rho | Z_j],
#: goes to derived sources of Z_j (``sources.DerivedSource``) when on (the default); off
#: (:func:`independent_remainders`) the whole remainder is independent Gaussians.
_DERIVED = [True]


@contextlib.contextmanager
def independent_remainders():
    """Within: a split clip's remainder is made of independent Gaussian sources only (no derived
    sources of the dominant source). The monitor's twin keeps this: its merges and compiled laws
    take independent sources, and its per-tick cost stays flat (README "exact": what that costs in
    accuracy for heavy-tailed noises)."""
    prev = _DERIVED[0]
    _DERIVED[0] = False
    try:
        yield
    finally:
        _DERIVED[0] = prev


class _TailRemainders:
    """The remainders rho_t = U_t - lin(U_t) of the tails U_t = (v - t)_+ of one form v, shared by
    every clip of v that the split linearises: each the sum of its part that is a function of the
    dominant source Z_j, h_t(Z_j) = E[rho_t | Z_j] (derived sources of Z_j), and of an independent
    rest (new Gaussian residual sources); both parts with their exact joint covariance over the
    thresholds (Gram-Schmidt in the order the thresholds first appear).

    A clip of v at (lo, hi) is lo + U_lo - U_hi, max(v, lo) is lo + U_lo, min(v, hi) is v - U_hi,
    and the linearisation (E f, Cov(f, Z_j), Cov(f, R)) is linear in f: so their remainders are
    rho_lo - rho_hi, rho_lo, -rho_hi. The PID clamps u to P and computes its anti-windup excess
    X = u - P from the two one-sided clamps of u: with a remainder source of its own per clip, the
    plant (through P) and the integrator (through X) saw independent remainders although
    X + P = u exactly, a spurious difference in the loop's later ticks. With the shared
    remainders X + P = u holds for the linearised values too (measured on the t(5) loop: power
    W1 to 4e5-sample MC 8.9 -> 8.5 sampling errors at k = 140).

    Why the derived part: the excess is a hockey stick of a heavy-tailed Z_j; the anti-windup
    feeds it back into the integral, and a remainder independent of Z_j loses its one-sided
    dependence in every later tick (t(5), k = 140: power W1 8.5 sampling errors). h_t is computed
    node by node on Z_j's split nodes with the rest Gaussian + Edgeworth
    (:func:`_split_conditional_excess`): E[U_t | Z_j] - E U_t - kappa_t Z_j (uncorrelated with
    Z_j and R, so the form's variance stays a sum); the rest of rho_t, with variance
    Var rho_t - Var h_t, stays independent Gaussian (a Monte Carlo emulation of both parts:
    docs/experiments/anti_windup_remainder.py).

    Per threshold (the split's sums at t): E U_t, Var U_t, kappa_t = Cov(U_t, Z_j) and
    beta_t = Cov(U_t, R) / s^2; Cov(rho_s, rho_t) = Cov(U_s, U_t) - kappa_s kappa_t
    - beta_s beta_t s^2 with, for s < t, E[U_s U_t] = E U_t^2 + (t - s) E U_t; the independent
    rests' covariance is that minus the derived parts' (node sums)."""
    __slots__ = ("c", "aj", "s2", "tol2", "stats", "rows", "owner", "ids", "split", "dbasis", "drows",
                 "dids", "family")

    def __init__(self, c, aj, s, sd, split=None):
        """``split``: (the split's setup, the dominant source's id) to derive h_t; None: no derived
        part (the whole remainder independent)."""
        self.c, self.aj, self.s2 = c, aj, s * s
        self.tol2 = (1e-13 * sd) ** 2     # a component below this is 0 (as the plain residual's)
        self.stats = {}       # t -> (E U_t, E U_t^2, kappa_t, beta_t)
        self.rows = {}        # t -> coefficients of rho_t's independent rest on the basis
        self.owner = []       # the threshold that added each basis vector
        self.ids = []         # the basis's registry ids (registered by ``plan_sources``)
        self.split = split
        self.dbasis = []      # orthonormal derived parts: (M, const, lin), g = M - const - lin x
        self.drows = {}       # t -> coefficients of h_t on dbasis
        self.dids = []        # their registry ids (registered by ``plan_sources``)
        self.family = None    # their sources.DerivedFamily

    def remainder_cov(self, s, t):
        """Cov(rho_s, rho_t)."""
        lo, hi = min(s, t), max(s, t)
        m_lo, _, k_lo, b_lo = self.stats[lo]
        m_hi, m2_hi, k_hi, b_hi = self.stats[hi]
        cov_u = m2_hi + (hi - lo) * m_hi - m_lo * m_hi       # Cov(U_lo, U_hi) (Var U_t at s = t)
        return cov_u - k_lo * k_hi - b_lo * b_hi * self.s2

    def _cov(self, s, t):
        """Cov of the independent rests of rho_s and rho_t (that of their derived parts off)."""
        return self.remainder_cov(s, t) - sum(x * y for x, y in zip(self.drows[s], self.drows[t]))

    def _derive(self, t):
        """h_t's coefficients on the derived basis, extending it (Gram-Schmidt on the nodes)."""
        if self.split is None:
            return []
        x, w = self.split[0][1:3]
        M, const, lin, _ = _split_conditional_excess(self.split[0], t)
        h = M - const - lin * x        # h_t = m - E m - Cov(m, Z_j) Z_j
        r = []
        for bM, bc, bl in self.dbasis:
            v = bM - bc - bl * x
            k = float((h * v) @ w)
            r.append(k)
            h = h - k * v
            M, const, lin = M - k * bM, const - k * bc, lin - k * bl
        nrm2 = float((h * h) @ w)
        if nrm2 > self.tol2:
            nrm = math.sqrt(nrm2)
            r.append(nrm)
            self.dbasis.append((M / nrm, const / nrm, lin / nrm))
        return r

    def add(self, parts):
        """Make sure every threshold of ``parts`` [(t, sign, split sums at t)] has its rows; False
        when a threshold's remainder would need a negative variance (inconsistent sums)."""
        for t, _, sums in parts:
            if t in self.rows:
                continue
            eu, eu2, ezu = sums[:3]
            beta = (eu2 + (t - self.c) * eu - self.aj * ezu) / self.s2   # Cov(U_t, R) / s^2
            self.stats[t] = (eu, eu2, ezu, beta)
            nd = len(self.dbasis)
            self.drows[t] = self._derive(t)
            # forward substitution on the basis vectors' owners (each row is lower-triangular)
            r = []
            for j, b in enumerate(self.owner):
                rb = self.rows[b]
                r.append((self._cov(t, b) - sum(r[i] * rb[i] for i in range(j))) / rb[j])
            var_t = self._cov(t, t)
            left = var_t - sum(x * x for x in r)
            if left < -max(self.tol2, 1e-12 * (var_t + sum(x * x for x in self.drows[t]))):
                del self.stats[t], self.drows[t]      # (the rows added before it are valid and stay)
                del self.dbasis[nd:]
                return False
            if left > self.tol2:
                r.append(math.sqrt(left))
                self.owner.append(t)
            self.rows[t] = r
        return True

    def combination(self, terms):
        """sum of sign * rho_t over ``terms`` [(t, sign)] as coefficients on the independent basis
        and on the derived basis."""
        out = [0.0] * max((len(self.rows[t]) for t, _ in terms), default=0)
        dout = [0.0] * max((len(self.drows[t]) for t, _ in terms), default=0)
        for t, sign in terms:
            for i, x in enumerate(self.rows[t]):
                out[i] += sign * x
            for i, x in enumerate(self.drows[t]):
                dout[i] += sign * x
        return out, dout

    def derived_source(self, j):
        """The derived basis vector j as a ``sources.DerivedSource`` of the dominant source."""
        st, base_id = self.split
        M, const, lin = self.dbasis[j]
        if self.family is None:
            self.family = _sources.DerivedFamily(st[1], st[2])
        return _sources.DerivedSource(REGISTRY.sources[base_id], base_id, st[1], st[2], M, const, lin,
                                      self.family, "clip tail | dominant source")


def _split_plan(c, a, o, n, var, sd, lo_f, hi_f):
    """clip_plan for a form with non-Gaussian, non-uniform sources by the split above, or None
    when it does not apply or its error estimate is too large."""
    last = _SPLIT
    if last[0] is a and last[1] == o and last[2] == c and (last[5] is None or (last[5].split is None) != _DERIVED[0]):
        st, tails, shared = last[3], last[4], last[5]     # (the same form, planned in the same mode)
    else:
        st, tails, shared = _split_setup(c, a, o, n, var), {}, None
        if st is not None:
            shared = _TailRemainders(c, st[0], st[5], sd, (st, o + st[9]) if _DERIVED[0] else None)
        last[0], last[1], last[2], last[3], last[4], last[5] = a, o, c, st, tails, shared
    if st is None:
        return None
    aj, s, lam, i = st[0], st[5], st[8], st[9]
    sums = {}
    err = 0.0
    for t in (lo_f, hi_f):
        if -_INF < t < _INF:
            hit = tails.get(t)
            if hit is None:
                hit = tails[t] = _split_tail(st, t)
            sums[t] = hit
            err += lam * hit[3]
    if err > CLIP_CLOSED_REL * sd:
        return None
    # upper excess U = (v - hi)+; lower L = (lo - v)+ = U_lo - (v - lo) pointwise, so its sums
    # too, with those of m = c + a_j Z_j - lo exact (the nodes have mean 0, variance 1)
    eu, eu2, ezu = sums[hi_f][:3] if hi_f < _INF else (0.0, 0.0, 0.0)
    if lo_f > -_INF:
        u, u2, zu, _ = sums[lo_f]
        em = c - lo_f
        el, el2, ezl = u - em, em * em + aj * aj + s * s - u2, zu - aj
    else:
        el = el2 = ezl = 0.0
    eu, el = max(eu, 0.0), max(el, 0.0)
    skip = CLIP_SKIP_REL * sd
    if el + eu <= skip:
        return ("phantom", c, a, o, el + eu + err)
    # all mass beyond one bound: the constant bound (|clip(v) - lo| <= (v - lo)+ and
    # |clip(v) - hi| <= (hi - v)+)
    if lo_f > -_INF:
        other = max(sums[lo_f][0], 0.0)
        if other <= skip:
            return ("bound", lo_f, other + err)
    if hi_f < _INF:
        other = max(sums[hi_f][0] - (c - hi_f), 0.0)
        if other <= skip:
            return ("bound", hi_f, other + err)
    # a side whose excess is below the skip level is left out, its excess joining the error:
    # the clip is then linearised as the other side's one-sided clip, which is how that one is
    # planned on its own (the PID's clamp and its excess' one-sided clamps: the same tails)
    lo_on = lo_f > -_INF and el > skip
    hi_on = hi_f < _INF and eu > skip
    if not lo_on:
        err += el
        el = el2 = ezl = 0.0
    if not hi_on:
        err += eu
        eu = eu2 = ezu = 0.0
    th, tl = hi_f - c, lo_f - c
    mu_ = eu2 + th * eu if hi_on else 0.0                # E[D U], D = v - c
    ml_ = -(el2 - tl * el) if lo_on else 0.0              # E[D L]
    eg = c + el - eu
    egv = var - mu_ + ml_                                 # Cov(clip(v), v)
    var_g = max(var - 2.0 * mu_ + 2.0 * ml_ + eu2 + el2 - (el - eu) ** 2, 0.0)
    # the dominant source's own covariance (as _dominant_split): kappa = Cov(clip(v), Z_j)
    kappa = aj - ezu + ezl
    beta_r = (egv - aj * kappa) / (s * s)
    res_var = var_g - kappa * kappa - beta_r * beta_r * s * s
    if res_var >= 0.0:
        coefs = a * beta_r
        coefs[i] = kappa
        # the remainder as the tails' shared remainders (clip = lo + U_lo - U_hi)
        parts = [(t, sign, sums[t]) for t, sign, on in ((lo_f, 1.0, lo_on), (hi_f, -1.0, hi_on)) if on]
        if shared.add(parts):
            return ("shared", eg, coefs, o, shared, [(t, sign) for t, sign, _ in parts], 3.0 * err)
    else:
        beta = egv / var
        coefs = a * beta
        res_var = var_g - beta * beta * var
    if res_var <= (1e-13 * max(abs(eg), math.sqrt(var_g), 1e-300)) ** 2 and err == 0.0:
        return ("value", eg, coefs, o)
    sr = math.sqrt(max(res_var, 0.0))
    if sr <= 0.0:
        return ("phantom", eg, coefs, o, 3.0 * err)
    return ("residual", eg, coefs, o, sr, RESIDUAL_ERR_UNIT + 3.0 * err / sr)
