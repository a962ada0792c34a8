"""Compiled kernels of the batched closed-form analysis (``traced_batch``), no ROS.

Hand-written with numba because the work is scalar loops whose shape differs from set to set:
the 2^m corners of a form's m exact uniform terms (m differs between sets and ticks), every
uniform source of its forms (one per tick, so O(n^2) over a run) and the tick's small affine
maps. :func:`forward` runs the whole forward pass of one gain set -- every tick's register
moments, clip linearisations, uniform coefficients and summaries -- before the next set, so a
set's state (a few KB) stays in cache and nothing returns to Python between ticks; as numpy passes
over all sets per tick, each step cost temporaries, a pass over memory and Python dispatch.
Each function is the scalar form of the core's closed form (``core.clip``: ``_psi``,
``_tail_moments``, ``_edgeworth_direct``, ``_form_stats``, ``clip_plan``'s closed branch) with the
same rules and thresholds; only the last bits may differ (libm's erfc/exp, summation order).
"""
from __future__ import annotations

import math

import numpy as np
from .kernel_cache import njit

from .core import clip as _clip

SQRT3 = math.sqrt(3.0)
_SQRT2PI = math.sqrt(2.0 * math.pi)
_FACT = np.array([float(math.factorial(i)) for i in range(24)])
_CLOSED_REL = _clip.CLIP_CLOSED_REL
_SKIP_REL = _clip.CLIP_SKIP_REL
_EXACT_UNIFORMS = _clip.CLIP_EXACT_UNIFORMS
#: Most exact uniform terms a form may keep (2^KMAX corners): where the core's
#: CLIP_EXACT_UNIFORMS do not meet its accuracy target (the core would integrate the exact law
#: by quadrature), the batch keeps up to this many exact (``traced_batch``, labelled).
KMAX = 8
#: forward's failure codes (traced_batch words them)
FAIL_CLIP_FORM, FAIL_ERROR_FORM, FAIL_QUANTILE = 1, 2, 3
#: the kinds of a closed-form clip plan (``_clip``; clip.clip_plan's "value", "phantom" over the
#: input's coefficients, "bound" at lo / hi, "phantom" over scaled ones, "residual")
PLAN_VALUE, PLAN_IDENTITY, PLAN_LO, PLAN_HI, PLAN_PHANTOM, PLAN_RESIDUAL = 0, 1, 2, 3, 4, 5
#: forward's far-tail skip (:func:`_bound_moments`): where |t| - sum R_i > Z_FAR * s, D's tail
#: beyond |t| is at most that of s Z beyond z > Z_FAR (the U_i are bounded), so by the Mills bounds
#: P <= phi(z) / z < 1e-17, E_+ <= s phi(z) / z^2, E_+^2 <= 2 s^2 phi(z) / z^3 (< 1e-16 of the
#: means and variances they enter) and the Edgeworth term k4 / 24 |f''| <= k4 / 24 (z^2 - 1)
#: phi(z) / s^3 (forward reads it only for the residual's "value" test, a residual < 1e-13 std):
#: zeros instead.
Z_FAR = 8.5


# ------------------------------------------------------------ the closed form's corner sums -----
@njit(cache=True, error_model="numpy", inline="always")
def _psi(z, nmax, out):
    """out[n] = E (Z - z)_+^n for n = 0..nmax (core.clip._psi; nmax >= 1); returns the normal
    density at z."""
    if z > 40.0:   # erfc(z / sqrt 2) underflows to 0 beyond z = 38.6 and phi beyond 37.4: all exactly 0
        for n in range(nmax + 1):
            out[n] = 0.0
        return 0.0
    q = 0.5 * math.erfc(z * 0.7071067811865476)
    ph = math.exp(-0.5 * z * z) / _SQRT2PI if z * z < 1400.0 else 0.0
    out[0] = q
    out[1] = ph - z * q
    for n in range(2, nmax + 1):
        out[n] = (n - 1) * out[n - 2] - z * out[n - 1]
    return ph


@njit(cache=True, error_model="numpy", inline="always")
def _den(R, row, m):
    d = 1.0
    for i in range(m):
        d *= 2.0 * R[row, i]
    return d


@njit(cache=True, error_model="numpy", inline="always")
def _shift(t, R, row, m, mask):
    """The corner t + sum_i eps_i R_i of the sign choices eps_i = +1 where bit i of ``mask`` is
    set (else -1), and its stencil weight (-1)^(number of +1): without branches (eps_i R_i is
    exact, so the same sums as core.clip._corners)."""
    shift = t
    sign = 1.0
    for i in range(m):
        eps = 2.0 * ((mask >> i) & 1) - 1.0
        shift += eps * R[row, i]
        sign *= -eps
    return shift, sign


@njit(cache=True, error_model="numpy", inline="always")
def _corners(t, s, R, row, m, ps):
    """For D = sum_i R_i U_i + s Z (m exact uniform terms R[row, :m], U_i on [-1, 1]; the R's of
    every function here are rows of a 2-d array: a view made per call costs two atomic reference
    counts) at a finite t:
    (P(D > t), E(D - t)_+, E(D - t)_+^2, |d^4/dt^4 E(D - t)_+|), the last the Edgeworth term's
    derivative (0 without uniform terms or s = 0), all from one pass over the 2^m corners
    (core.clip._tail_moments_direct / _edgeworth_direct): sign * s^n Psi_n(corner / s) / n!,
    n = m, m+1, m+2, / prod(2 R_i); the derivative is the stencil of s^(m-3) Psi_(m-3) / (m-3)!
    (m >= 3), Psi_(-1) = phi / s, Psi_(-2) = z phi / s^2."""
    pos = s > 0.0
    ss = s if pos else 1.0
    if m == 0 and pos:   # Gaussian: the one corner's sums directly (the same numbers, no powers)
        _psi(t / ss, 2, ps)
        return ps[0], ss * ps[1], (ss * ss) * ps[2], 0.0
    c0 = ss ** m / _FACT[m]
    c1 = ss ** (m + 1) / _FACT[m + 1]
    c2 = ss ** (m + 2) / _FACT[m + 2]
    ce = ss ** (m - 3) / _FACT[m - 3] if m >= 3 else 0.0
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    ae = 0.0
    for mask in range(1 << m):
        shift, sign = _shift(t, R, row, m, mask)
        if pos:
            z = shift / ss
            ph = _psi(z, m + 2, ps)
            a0 += sign * (c0 * ps[m])
            a1 += sign * (c1 * ps[m + 1])
            a2 += sign * (c2 * ps[m + 2])
            if m == 3:
                g = ps[0]
            elif m == 2:
                g = ph / ss
            elif m == 1:
                g = z * ph / (ss * ss)
            elif m > 3:
                g = ce * ps[m - 3]
            else:
                g = 0.0
            ae += sign * g
        else:
            y = max(-shift, 0.0)
            a0 += sign * (y ** m / _FACT[m])
            a1 += sign * (y ** (m + 1) / _FACT[m + 1])
            a2 += sign * (y ** (m + 2) / _FACT[m + 2])
    if m == 0:   # no uniform term: s = 0 is a point mass at 0
        return (a0 if pos else (1.0 if t < 0.0 else 0.0)), a1, 2.0 * a2, 0.0
    d = _den(R, row, m)
    return a0 / d, a1 / d, 2.0 * a2 / d, (abs(ae / d) if pos else 0.0)


@njit(cache=True, error_model="numpy", inline="always")
def _var_d(s, R, row):
    """Var D = s^2 + sum R_i^2 / 3 (the row R[row] zero beyond its exact terms)."""
    a = 0.0
    for j in range(R.shape[1]):
        a += R[row, j] * R[row, j]
    return s * s + a / 3.0


@njit(cache=True, error_model="numpy", inline="always")
def _from_abs(t, p, e1, e2, var_d):
    """The tail moments at t from those at |t| (p, e1, e2), by the symmetry of D as the core's
    ``_tail_moments``: for t < 0, (1 - p, e1 - t, Var D + t^2 - e2)."""
    if t < 0.0:
        return 1.0 - p, e1 - t, max(var_d + t * t - e2, 0.0)
    return p, e1, e2


@njit(cache=True, error_model="numpy")
def corner_sums(at, s, R, m, k4, p0, p1, p2, edge):
    """Per row, at |t| = at[i] (+inf gives zeros): P(D > |t|), E(D - |t|)_+, E(D - |t|)_+^2 and
    the Edgeworth term |kappa_4 / 24 d^4/dt^4 E(D - t)_+| (core.clip._edgeworth_direct)."""
    ps = np.empty(KMAX + 3)
    for i in range(at.shape[0]):
        if not math.isfinite(at[i]):
            p0[i] = p1[i] = p2[i] = edge[i] = 0.0
            continue
        a, b, c, e = _corners(at[i], s[i], R, i, m[i], ps)
        p0[i] = a
        p1[i] = b
        p2[i] = c
        edge[i] = k4[i] / 24.0 * e


@njit(cache=True, error_model="numpy")
def signed_moments(t, p, e1, e2, s, R, o0, o1, o2):
    """_from_abs per row: the tail moments at t from those at |t|."""
    for i in range(t.shape[0]):
        o0[i], o1[i], o2[i] = _from_abs(t[i], p[i], e1[i], e2[i], _var_d(s[i], R, i))


@njit(cache=True, error_model="numpy", inline="always")
def _prob_density(t, s, R, row, m, ps):
    """(P(D > t), density of D at t) of one form: one corner sum for both (the density is the
    same stencil one order lower: -d/dt P(D > t)); the density clipped at 0."""
    pos = s > 0.0
    ss = s if pos else 1.0
    if m == 0:
        if not pos:
            return (1.0 if t < 0.0 else 0.0), 0.0
        z = t / ss
        return 0.5 * math.erfc(z * 0.7071067811865476), math.exp(-0.5 * z * z) / (_SQRT2PI * ss)
    cp = ss ** m / _FACT[m]
    cd = ss ** (m - 1) / _FACT[m - 1]
    p = 0.0
    f = 0.0
    for mask in range(1 << m):
        shift, sign = _shift(t, R, row, m, mask)
        if pos:
            _psi(shift / ss, m, ps)
            p += sign * (cp * ps[m])
            f += sign * (cd * ps[m - 1])
        else:
            y = max(-shift, 0.0)
            p += sign * (y ** m / _FACT[m])
            f += sign * ((1.0 if y > 0.0 else 0.0) if m == 1 else y ** (m - 1) / _FACT[m - 1])
    d = _den(R, row, m)
    return p / d, max(f / d, 0.0)


@njit(cache=True, error_model="numpy", inline="always")
def _prob(t, s, R, row, m, ps):
    """P(D > t) of one form (:func:`_prob_density`'s first; Gaussian: one erfc, no density)."""
    if m == 0 and s > 0.0:
        return 0.5 * math.erfc(t / s * 0.7071067811865476)
    return _prob_density(t, s, R, row, m, ps)[0]


@njit(cache=True, error_model="numpy", inline="always")
def _quantile(u, z, s, R, row, m, sd, start, ps):
    """(Q_D(u), converged) of one form (``z``: the standard normal quantile of u): closed form
    without exact uniform terms; otherwise Newton on the closed-form cdf, safeguarded by bisection
    inside [-(sum R + 9 s), sum R + 9 s], until |F(q) - u| <= 1e-12, from start * sd (``start``:
    a guess in units of std, e.g. the last tick's; NaN: the Gaussian z). Converged: to <= 1e-10."""
    if m == 0:
        return z * s, True
    target = 1.0 - u
    b = 9.0 * s
    for j in range(m):
        b += R[row, j]
    a = -b
    t = min(max((z if math.isnan(start) else start) * sd, a), b)
    err = 1.0
    for _ in range(30):
        P, f = _prob_density(t, s, R, row, m, ps)
        err = P - target
        if abs(err) <= 1e-12:
            break
        if err < 0.0:      # t above the quantile
            b = t
        else:
            a = t
        newton = t + err / (f if f > 0.0 else 1.0)
        t = newton if (f > 0.0 and a <= newton <= b) else 0.5 * (a + b)
    else:
        err = _prob_density(t, s, R, row, m, ps)[0] - target
    return t, abs(err) <= 1e-10


# ------------------------------------------------------------------------- the clip's decision -----
@njit(cache=True, error_model="numpy", inline="always")
def _clip(c, var, k4, bound, lo, hi, mlo, mhi, var_d):
    """The core's closed-form clip decision (``core.clip.clip_plan``'s closed branch) of one
    form (mean c, variance var > 0, fourth cumulant of its Gaussian rest k4, accuracy bound)
    clipped to [lo, hi]: (eg, beta, sigma_r) of clip(v) ~ eg + beta (v - c) + sigma_r R, and
    (P(v < lo), P(v > hi), E clip(v), Var clip(v)), and the plan's kind (PLAN_*: clip_plan's
    "value", "phantom" with the coefficients kept / scaled, "bound" at lo / hi, "residual") with
    the W1 error unit its new source carries (a residual's: beyond RESIDUAL_ERR_UNIT). ``mlo`` / ``mhi``: the corner sums
    (P, E_+, E_+^2, Edgeworth term) at |lo - c| / |hi - c| (tuples; unread for an infinite bound)."""
    sd = math.sqrt(var)
    tl = lo - c
    th = hi - c
    hfin = math.isfinite(th)
    lfin = math.isfinite(tl)
    pu = eu = eu2 = 0.0
    pl = el = el2 = 0.0
    if hfin:
        pu, eu, eu2 = _from_abs(th, mhi[0], mhi[1], mhi[2], var_d)
    if lfin:
        pl, el, el2 = _from_abs(-tl, mlo[0], mlo[1], mlo[2], var_d)
    skip = _SKIP_REL * sd
    if k4 > 0.0:   # the Edgeworth estimate at the actual bounds replaces the form's bound
        bound = (mhi[3] if hfin else 0.0) + (mlo[3] if lfin else 0.0)
    mu_ = eu2 + th * eu if hfin else 0.0
    ml_ = -(el2 - tl * el) if lfin else 0.0
    eg_lin = c + el - eu
    dm = ml_ - mu_
    beta = 1.0 + dm / var
    de = el - eu
    res_var = el2 + eu2 - de * de - dm * dm / var
    var_g = beta * beta * var + max(res_var, 0.0)
    lim = 1e-13 * max(max(abs(eg_lin), math.sqrt(var_g)), 1e-300)
    tiny = res_var <= lim * lim and bound == 0.0
    sr = 0.0 if tiny else math.sqrt(max(res_var, 0.0))
    eg = eg_lin
    # in the core's order: the identity when the clip is negligible, then all mass at lo, at hi;
    # the plan's kind and the error its new source carries as clip_plan's closed branch
    ident = el + eu <= skip
    plan = PLAN_IDENTITY if ident else PLAN_RESIDUAL
    err = el + eu + bound
    if lfin and not ident:
        other = _from_abs(tl, mlo[0], mlo[1], mlo[2], var_d)[1]
        if other <= skip:
            eg, beta, sr, plan, err = lo, 0.0, 0.0, PLAN_LO, other + bound
    if hfin and plan == PLAN_RESIDUAL:
        other = _from_abs(-th, mhi[0], mhi[1], mhi[2], var_d)[1]
        if other <= skip:
            eg, beta, sr, plan, err = hi, 0.0, 0.0, PLAN_HI, other + bound
    if ident:
        eg, beta, sr = c, 1.0, 0.0
    if plan == PLAN_RESIDUAL:
        if tiny:
            plan, err = PLAN_VALUE, 0.0
        elif sr <= 0.0:
            plan, err = PLAN_PHANTOM, 3.0 * bound
        else:   # beyond the residual's own error unit (the caller adds RESIDUAL_ERR_UNIT)
            err = 3.0 * bound / sr
    return eg, beta, sr, pl, pu, eg_lin, var_g, plan, err


@njit(cache=True, error_model="numpy")
def clip_rows(c, var, s, R, k4, bound, lo, hi, mlo, mhi, eg, beta, sr, pl, pu, eg_lin, var_g):
    """_clip per row: mlo / mhi (4, rows), the corner sums at |lo - c| / |hi - c|."""
    for i in range(c.shape[0]):
        eg[i], beta[i], sr[i], pl[i], pu[i], eg_lin[i], var_g[i], _, _ = _clip(
            c[i], var[i], k4[i], bound[i], lo[i], hi[i], (mlo[0, i], mlo[1, i], mlo[2, i], mlo[3, i]),
            (mhi[0, i], mhi[1, i], mhi[2, i], mhi[3, i]), _var_d(s[i], R, i))


# ------------------------------------------------------------------ the forms' uniform terms -----
@njit(cache=True, error_model="numpy", inline="always")
def _push(top, x, k):
    """Insert x into the descending top-k list top[:k] (kept when larger than its last)."""
    if x <= top[k - 1]:
        return
    j = k - 1
    while j > 0 and top[j - 1] < x:
        top[j] = top[j - 1]
        j -= 1
    top[j] = x


@njit(cache=True, error_model="numpy", inline="always")
def _select(var, top, s4, k, Rw, row):
    """core.clip._form_stats' choice for one form from its k largest squared uniform terms
    ``top`` (descending, 0 where fewer) and ``s4`` = 1.2 * the sum of all their squares
    (|kappa_4|): the fewest exact terms whose Edgeworth bound meets CLIP_CLOSED_REL * std, else
    the last of them (all positive ones, at most k) with its bound, which the caller then finds
    above the target. Returns (exact terms m, s_rest, bound, k4 of the rest); their half-widths
    into Rw[row] (zero beyond m)."""
    for j in range(Rw.shape[1]):
        Rw[row, j] = 0.0
    if not top[0] > 0.0:   # no uniform term: Gaussian
        return 0, math.sqrt(var), 0.0, 0.0
    npos = 0
    for j in range(k):
        if top[j] > 0.0:
            npos += 1
    target = _CLOSED_REL * math.sqrt(var)
    R1 = SQRT3 * math.sqrt(top[0])
    ex_sum = 0.0
    ex_sq = 0.0
    for mm in range(1, npos + 1):
        ex_sum += top[mm - 1]
        ex_sq += top[mm - 1] * top[mm - 1]
        rest2 = max(var - ex_sum, 0.0)
        k4 = max(s4 - 1.2 * ex_sq, 0.0)
        if k4 <= 1e-15 * s4:
            b = 0.0
        elif rest2 > 0.0:
            b = k4 / (48.0 * R1 * rest2)
        else:
            b = math.inf
        if b <= target or mm == npos:
            for j in range(mm):
                Rw[row, j] = SQRT3 * math.sqrt(top[j])
            return mm, math.sqrt(rest2), b, k4
    return 0, math.sqrt(var), 0.0, 0.0   # not reached (npos >= 1)


@njit(cache=True, error_model="numpy")
def form_stats(var, au2, k, mex, Rw, s_rest, bound, k4o):
    """core.clip._form_stats per row of squared uniform coefficients ``au2`` (rows, n)."""
    top = np.empty(k)
    for i in range(var.shape[0]):
        top[:] = 0.0
        s4 = 0.0
        for j in range(au2.shape[1]):
            x = au2[i, j]
            s4 += x * x
            _push(top, x, k)
        mex[i], s_rest[i], bound[i], k4o[i] = _select(var[i], top, 1.2 * s4, k, Rw, i)


@njit(cache=True, error_model="numpy", inline="always")
def _row_stats(a, n, top, k, cand):
    """Squares of a[:n] -> top := their k largest (descending), and the sum of their squares
    (four partial sums: independent chains). The list in top on entry (the last tick's) sets a
    threshold, 0.8 of its k-th value: squares above it (few: a rarely taken branch) are the
    candidates ranked; exact whenever at least k are (every other square is below the k-th
    largest), else all are ranked."""
    thr = 0.8 * top[k - 1]
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    s3 = 0.0
    nc = 0
    j = 0
    while j + 4 <= n:   # one pass: the sums and the candidates (stored always, kept where >= thr)
        x0 = a[j] * a[j]
        x1 = a[j + 1] * a[j + 1]
        x2 = a[j + 2] * a[j + 2]
        x3 = a[j + 3] * a[j + 3]
        s0 += x0 * x0
        s1 += x1 * x1
        s2 += x2 * x2
        s3 += x3 * x3
        cand[nc] = x0
        nc += x0 >= thr
        cand[nc] = x1
        nc += x1 >= thr
        cand[nc] = x2
        nc += x2 >= thr
        cand[nc] = x3
        nc += x3 >= thr
        j += 4
    while j < n:
        x0 = a[j] * a[j]
        s0 += x0 * x0
        cand[nc] = x0
        nc += x0 >= thr
        j += 1
    top[:] = 0.0
    if nc < k and thr > 0.0:
        for j in range(n):
            _push(top, a[j] * a[j], k)
    else:
        for j in range(nc):
            _push(top, cand[j], k)
    return (s0 + s1) + (s2 + s3)


#: Ticks between folds of the accumulated transition into the stored coefficients (_advance)
FOLD_TICKS = 16


@njit(cache=True, error_model="numpy", inline="always")
def _advance(U, M, n_old, ncol, K, kn, usd, Wn, k, top_e, top_c, s4_c, fold, rows, buf, cand, Mn, V):
    """One tick of one set's registers' uniform coefficients. Their std-scaled coefficients on the
    uniform sources so far are M @ U[:, j] for the n_old "old" sources j < n_old (U stored at the
    last fold, M the transition since) and U[:, j] for the recent ones (n_old <= j < ncol). The
    tick: M <- K[:R] @ M, recent columns <- K[:R] @ them, the tick's new sources at ncol,
    ncol+1, ... <- kn[:R] * usd (recent too); with ``fold``, the transition is applied to the old
    columns and every source becomes old (M = I). So an old source costs a few dot products a
    tick (read only), not a matrix product and a write-back. On the way, the squared
    coefficients' top-k list of the error (output row R: K[R] @ coefficients + kn[R] * usd) into
    top_e, and of the next tick's clip forms Wn[f] . registers (over the sources so far; that tick
    adds its own) into top_c[f], their sums of squared squares into s4_c[f]; the lists on entry
    (the last tick's, or zeros) only set the candidates' threshold. ``rows`` (1 + forms, cap),
    ``buf`` (R, cap), ``cand`` (cap,), ``Mn`` (R, R), ``V`` (1 + forms, R): scratch.
    Returns (n_old, n) after and the error's sum of squared squares."""
    nR = U.shape[0]
    nf = Wn.shape[0]
    nu = usd.shape[0]
    n = ncol + nu
    for r in range(nR):
        for c in range(nR):
            a = 0.0
            for q in range(nR):
                a += K[r, q] * M[q, c]
            Mn[r, c] = a
    for c in range(nR):
        a = 0.0
        for q in range(nR):
            a += K[nR, q] * M[q, c]
        V[0, c] = a
    for f in range(nf):
        for c in range(nR):
            a = 0.0
            for q in range(nR):
                a += Wn[f, q] * Mn[q, c]
            V[1 + f, c] = a
    # old columns: the error (through K[R] @ M) and the clip forms (through Wn @ K[:R] @ M)
    for g in range(1 + nf):
        v0 = V[g, 0]
        for j in range(n_old):
            rows[g, j] = v0 * U[0, j]
    for q in range(1, nR):
        for g in range(1 + nf):
            vq = V[g, q]
            for j in range(n_old):
                rows[g, j] += vq * U[q, j]
    # recent columns: the error from them, then they advance; the new sources join them
    for j in range(n_old, ncol):
        a = 0.0
        for q in range(nR):
            a += K[nR, q] * U[q, j]
        rows[0, j] = a
    for r in range(nR):
        for j in range(n_old, ncol):
            a = 0.0
            for q in range(nR):
                a += K[r, q] * U[q, j]
            buf[r, j] = a
    for r in range(nR):
        for j in range(n_old, ncol):
            U[r, j] = buf[r, j]
        for t in range(nu):
            U[r, ncol + t] = kn[r] * usd[t]
    for t in range(nu):
        rows[0, ncol + t] = kn[nR] * usd[t]
    for f in range(nf):
        for j in range(n_old, n):
            a = 0.0
            for q in range(nR):
                a += Wn[f, q] * U[q, j]
            rows[1 + f, j] = a
    s4_e = _row_stats(rows[0], n, top_e, k, cand)
    for f in range(nf):
        s4_c[f] = _row_stats(rows[1 + f], n, top_c[f], k, cand)
    if fold:
        for r in range(nR):
            m0 = Mn[r, 0]
            for j in range(n_old):
                buf[r, j] = m0 * U[0, j]
            for q in range(1, nR):
                mq = Mn[r, q]
                for j in range(n_old):
                    buf[r, j] += mq * U[q, j]
        for r in range(nR):
            for j in range(n_old):
                U[r, j] = buf[r, j]
            for c in range(nR):
                M[r, c] = 1.0 if r == c else 0.0
    else:
        for r in range(nR):
            for c in range(nR):
                M[r, c] = Mn[r, c]
    return (n if fold else n_old), n, s4_e


# ------------------------------------------------------------------ the tick's Gaussian algebra -----
@njit(cache=True, error_model="numpy", inline="always")
def _form_moments(win, f, c0, reg_c, G, mu_n, var_n):
    """Mean and variance of the form c0 + w[:R] . registers + w[R] * noise (w = win[f]): registers
    with means reg_c (R,) and covariance G (R, R), noise mean mu_n, variance var_n."""
    nR = reg_c.shape[0]
    a = 0.0
    for r in range(nR):
        a += win[f, r] * reg_c[r]
    c = c0 + a + win[f, nR] * mu_n
    v = 0.0
    for s in range(nR):
        t = 0.0
        for r in range(nR):
            t += win[f, r] * G[r, s]
        v += t * win[f, s]
    return c, v + win[f, nR] * win[f, nR] * var_n


@njit(cache=True, error_model="numpy", inline="always")
def _outputs(W, C, reg_c, G, mu_n, var_n, beta, eg, sr, win, clip_in, nc, nV, mean, cov, keep, kn, A, T):
    """A tick's outputs (the traced program's affine maps) with its clips linearised (clip j ~
    eg + beta (input - its mean) + sr * residual): mean (out,) and covariance (out, out) of the
    outputs from the registers' means reg_c (R,) and covariance G (R, R) and the noise (mean
    mu_n, variance var_n) -- the covariance of the first nV outputs only (the others' is not
    read); and the outputs' weights on the registers and the noise for the first
    R + 1 outputs (the registers and the error): keep (R + 1, R), kn (R + 1,). W (out, R + 1 +
    clips), C (out,); win (inputs, R + 1): the clips' input forms' weights, clip_in: each clip's
    input; beta, eg, sr (the first nc: the clips); A (out, R + 1), T (out, R): scratch."""
    nO = W.shape[0]
    nR = reg_c.shape[0]
    for o in range(nO):
        for c in range(nR + 1):
            A[o, c] = W[o, c]
        m0 = 0.0
        for r in range(nR):
            m0 += W[o, r] * reg_c[r]
        mo = C[o] + m0 + W[o, nR] * mu_n
        for jj in range(nc):
            wq = W[o, nR + 1 + jj]
            if wq == 0.0:   # most outputs read few clips: skip the exact zeros
                continue
            b = wq * beta[jj]
            for c in range(nR + 1):
                A[o, c] += b * win[clip_in[jj], c]
            mo += wq * eg[jj]
        mean[o] = mo
        if o >= nV:
            continue
        for s in range(nR):
            a = 0.0
            for r in range(nR):
                a += A[o, r] * G[r, s]
            T[o, s] = a
    for o in range(nV):
        for p in range(o + 1):     # symmetric
            a = 0.0
            for s in range(nR):
                a += T[o, s] * A[p, s]
            a += var_n * A[o, nR] * A[p, nR]
            r2 = 0.0
            for jj in range(nc):
                if W[o, nR + 1 + jj] != 0.0 and W[p, nR + 1 + jj] != 0.0:
                    r2 += (W[o, nR + 1 + jj] * sr[jj]) * (W[p, nR + 1 + jj] * sr[jj])
            cov[o, p] = a + r2
            cov[p, o] = a + r2
    for o in range(nR + 1):
        for c in range(nR):
            keep[o, c] = A[o, c]
        kn[o] = A[o, nR]


@njit(cache=True, error_model="numpy", inline="always")
def _load(i, W, C, win, c0, clip_in, lo, hi, Wc, Cc, winc, c0c, cic, loc, hic):
    """Set i's program (forward's arrays) into the scratch Wc .. hic, once per program and set:
    views made per tick cost two atomic reference counts each. Returns (forms, clips)."""
    for o in range(W.shape[1]):
        Cc[o] = C[i, o]
        for c in range(W.shape[2]):
            Wc[o, c] = W[i, o, c]
    for f in range(win.shape[1]):
        c0c[f] = c0[i, f]
        for c in range(win.shape[2]):
            winc[f, c] = win[i, f, c]
    for j in range(clip_in.shape[0]):
        cic[j] = clip_in[j]
        loc[j] = lo[i, j]
        hic[j] = hi[i, j]
    return win.shape[1], clip_in.shape[0]


@njit(cache=True, error_model="numpy", inline="always")
def _form_scratch(nf, ncl):
    """Per clip form (nf forms, ncl clips): mean, variance, std, exact uniform terms, their
    half-widths, rest std, bound, k4, Var D; and the corner-sum memo per distinct finite bound
    (count, bounds, moments: a form's clips share bounds, :func:`_bound_moments`)."""
    return (np.empty(nf), np.empty(nf), np.empty(nf), np.empty(nf, dtype=np.int64), np.zeros((nf, KMAX)),
            np.empty(nf), np.empty(nf), np.empty(nf), np.empty(nf), np.zeros(nf, dtype=np.int64),
            np.empty((nf, 2 * ncl)), np.empty((nf, 2 * ncl, 4)))


@njit(cache=True, error_model="numpy", inline="always")
def _bound_moments(j, c, lo, hi, fs, fR, fm, fk4, nb, bval, bmom, ps, zfar):
    """The corner sums (P, E_+, E_+^2, Edgeworth term) of clip form j (mean c, rest std fs[j],
    exact half-widths fR[j, :fm[j]], rest fourth cumulant fk4[j]) at |lo - c| and |hi - c|:
    computed once per distinct finite bound of the form (memo nb / bval / bmom), the rows
    returned for _clip (an infinite bound's row is unread). Zeros where |t| - sum R > zfar * s
    (forward: Z_FAR's rigorous bound; inf: never). Tuples, not views of bmom: a view made in the
    tick loop costs two atomic reference counts."""
    mlo = mhi = (0.0, 0.0, 0.0, 0.0)
    for side in range(2):
        b = lo if side == 0 else hi
        if not math.isfinite(b - c):
            continue
        hit = -1
        for q in range(nb[j]):
            if bval[j, q] == b:
                hit = q
        if hit < 0:
            hit = nb[j]
            nb[j] += 1
            bval[j, hit] = b
            at = abs(b - c)
            for q in range(fm[j]):
                at -= fR[j, q]
            if at > zfar * fs[j]:
                a0 = a1 = a2 = ae = 0.0
            else:
                a0, a1, a2, ae = _corners(abs(b - c), fs[j], fR, j, fm[j], ps)
            bmom[j, hit, 0] = a0
            bmom[j, hit, 1] = a1
            bmom[j, hit, 2] = a2
            bmom[j, hit, 3] = fk4[j] / 24.0 * ae
        row = (bmom[j, hit, 0], bmom[j, hit, 1], bmom[j, hit, 2], bmom[j, hit, 3])
        if side == 0:
            mlo = row
        else:
            mhi = row
    return mlo, mhi


# --------------------------------------------------------------------- the whole forward pass -----
@njit(cache=True, error_model="numpy")
def forward(idx, n, within, mu_n, var_n, usd, z975,
            W0, C0, win0, c00, clip_in0, lo0, hi0, pc0,
            W1, C1, win1, c01, clip_in1, lo1, hi1, pc1,
            out, fail_tick, fail_code, approx):
    """The closed-form forward pass of every gain set, one set after the other (``traced_batch``).

    Per program (0: the first tick, 1: the others), per set i: W (m, out, R + 1 + clips) and
    C (m, out), the outputs' affine maps on [registers, noise, clip outputs]; win (m, inputs,
    R + 1) and c0 (m, inputs), the clips' input forms; clip_in (clips,) each clip's input; lo, hi
    (m, clips) its bounds; pc the clip that is the power (-1: none). The noise: mean mu_n,
    variance var_n, of which the std-scaled uniform sources usd (one source each per tick).
    Writes set i's summaries into out[:, idx[i], :] (traced_batch.SUMMARY_FIELDS' order);
    a set whose forms leave the closed form stops there: fail_tick[i], fail_code[i]. approx[i]:
    some clip kept more than the core's CLIP_EXACT_UNIFORMS exact uniform terms."""
    nR = W1.shape[2] - 1 - clip_in1.shape[0]
    nu = usd.shape[0]
    nf = win1.shape[1]
    nfx = max(nf, win0.shape[1])
    ncx = max(clip_in0.shape[0], clip_in1.shape[0])
    nO = W1.shape[1]
    cap = max(n * nu, 1)
    ps = np.empty(KMAX + 3)
    reg_c = np.empty(nR)
    G = np.empty((nR, nR))
    mean = np.empty(nO)
    cov = np.empty((nO, nO))
    keep = np.empty((nR + 1, nR))
    kn = np.empty(nR + 1)
    A = np.empty((nO, nR + 1))
    T = np.empty((nO, nR))
    eg = np.empty(ncx)
    beta = np.empty(ncx)
    sr = np.empty(ncx)
    fc, fvar, fsd, fmex, fR, fs, fbound, fk4, fvd, nb, bval, bmom = _form_scratch(nfx, ncx)
    ftop = np.empty(KMAX)
    eR = np.empty((1, KMAX))   # the error's exact half-widths (row 0)
    # the registers' uniform coefficients (_advance) and their scratch
    U = np.empty((nR, cap))
    M = np.empty((nR, nR))
    top_e = np.empty(KMAX)
    top_c = np.empty((nf, KMAX))
    s4_c = np.empty(nf)
    rows = np.empty((1 + nf, cap))
    buf = np.empty((nR, cap))
    cand = np.empty(cap)
    Mn = np.empty((nR, nR))
    V = np.empty((1 + nf, nR))
    Wn = np.empty((nf, nR))
    Wc = np.empty((nO, max(W0.shape[2], W1.shape[2])))
    Cc = np.empty(nO)
    win = np.empty((nfx, nR + 1))
    c0 = np.empty(nfx)
    clip_in = np.empty(ncx, dtype=np.int64)
    lo_ = np.empty(ncx)
    hi_ = np.empty(ncx)
    _sets(idx, n, within, mu_n, var_n, usd, z975, (W0, C0, win0, c00, clip_in0, lo0, hi0),
          (W1, C1, win1, c01, clip_in1, lo1, hi1), pc0, pc1, out, fail_tick, fail_code, approx,
          (ps, reg_c, G, mean, cov, keep, kn, A, T, eg, beta, sr, ftop, eR),
          (fc, fvar, fsd, fmex, fR, fs, fbound, fk4, fvd, nb, bval, bmom),
          (U, M, top_e, top_c, s4_c, rows, buf, cand, Mn, V, Wn),
          (Wc, Cc, win, c0, clip_in, lo_, hi_))


@njit(cache=True, error_model="numpy", _nrt=False)
def _sets(idx, n, within, mu_n, var_n, usd, z975, prog0, prog1, pc0, pc1, out, fail_tick, fail_code, approx,
          tick, forms, unif, cur):
    """:func:`forward`'s loop over the sets and ticks, on its scratch (the tuples): compiled
    without reference counting, which costs two atomic operations per array view or alias the
    inlined helpers make (measured: half the time of the Gaussian tick). ``_nrt=False`` is a private
    numba option (checked with the pinned numba 0.68.1): this function must allocate nothing and
    take only arrays its caller keeps alive; tests/test_traced.py's batch tests check its results."""
    W0, C0, win0, c00, clip_in0, lo0, hi0 = prog0
    W1, C1, win1, c01, clip_in1, lo1, hi1 = prog1
    ps, reg_c, G, mean, cov, keep, kn, A, T, eg, beta, sr, ftop, eR = tick
    fc, fvar, fsd, fmex, fR, fs, fbound, fk4, fvd, nb, bval, bmom = forms
    U, M, top_e, top_c, s4_c, rows, buf, cand, Mn, V, Wn = unif
    Wc, Cc, win, c0, clip_in, lo_, hi_ = cur
    m = W1.shape[0]
    nR = W1.shape[2] - 1 - clip_in1.shape[0]
    nu = usd.shape[0]
    nf = win1.shape[1]
    for i in range(m):
        o = idx[i]
        reg_c[:] = 0.0
        G[:] = 0.0
        M[:] = 0.0
        for r in range(nR):
            M[r, r] = 1.0
        top_e[:] = 0.0
        top_c[:] = 0.0
        s4_c[:] = 0.0
        for f in range(nf):
            for r in range(nR):
                Wn[f, r] = win1[i, f, r]
        n_old = 0
        ncol = 0
        q_last = math.nan
        for k in range(n):
            first = k == 0
            if first:
                nfk, nck = _load(i, W0, C0, win0, c00, clip_in0, lo0, hi0, Wc, Cc, win, c0, clip_in, lo_, hi_)
            elif k == 1:
                nfk, nck = _load(i, W1, C1, win1, c01, clip_in1, lo1, hi1, Wc, Cc, win, c0, clip_in, lo_, hi_)
            pc = pc0 if first else pc1
            code = 0
            # the clips' input forms: moments, uniform terms (the registers' from the last tick's
            # _advance, plus the tick's noise), the core's exact-term choice
            for jf in range(nfk):
                cv, vv = _form_moments(win, jf, c0[jf], reg_c, G, mu_n, var_n)
                if nu:
                    s4 = 0.0
                    for j in range(KMAX):
                        ftop[j] = 0.0 if first else top_c[jf, j]
                    if not first:
                        s4 = s4_c[jf]
                    for t in range(nu):
                        a = win[jf, nR] * usd[t]
                        x = a * a
                        s4 += x * x
                        _push(ftop, x, KMAX)
                    mex, s_rest, bnd, k4 = _select(vv, ftop, 1.2 * s4, KMAX, fR, jf)
                else:
                    for j in range(KMAX):
                        fR[jf, j] = 0.0
                    mex, s_rest, bnd, k4 = 0, math.sqrt(vv), 0.0, 0.0
                if not (vv > 0.0 and bnd <= _CLOSED_REL * math.sqrt(max(vv, 0.0))):
                    code = FAIL_CLIP_FORM
                    break
                if mex > _EXACT_UNIFORMS:
                    approx[i] = True
                fc[jf], fvar[jf], fsd[jf], fmex[jf], fs[jf] = cv, vv, math.sqrt(vv), mex, s_rest
                fbound[jf], fk4[jf], fvd[jf], nb[jf] = bnd, k4, _var_d(s_rest, fR, jf), 0
            if code:
                fail_tick[i], fail_code[i] = k, code
                break
            # the clips, each form's corner sums once per distinct finite bound
            pj = -1
            p_l = p_u = p_eg = p_vg = p_lo = p_hi = 0.0
            for jj in range(nck):
                j = clip_in[jj]
                lo = lo_[jj]
                hi = hi_[jj]
                mlo, mhi = _bound_moments(j, fc[j], lo, hi, fs, fR, fmex, fk4, nb, bval, bmom, ps, Z_FAR)
                eg[jj], beta[jj], sr[jj], cpl, cpu, ceg, cvg, _, _ = _clip(fc[j], fvar[j], fk4[j], fbound[j], lo, hi,
                                                                           mlo, mhi, fvd[j])
                if jj == pc:
                    pj, p_l, p_u, p_eg, p_vg, p_lo, p_hi = j, cpl, cpu, ceg, cvg, lo, hi
            # the outputs: the registers, the error, the power
            _outputs(Wc, Cc, reg_c, G, mu_n, var_n, beta, eg, sr, win, clip_in, nck, nR + 1 if pc >= 0 else nR + 2,
                     mean, cov, keep, kn, A, T)
            ce = mean[nR]
            ve = max(cov[nR, nR], 0.0)
            out[0, o, k] = ce
            out[1, o, k] = math.sqrt(ve)
            # the registers' uniform coefficients advance and the error's are read
            if nu:
                n_old, ncol, s4_e = _advance(U, M, n_old, ncol, keep, kn, usd, Wn, KMAX, top_e, top_c, s4_c,
                                             (k + 1) % FOLD_TICKS == 0, rows, buf, cand, Mn, V)
                mex, s_rest, bnd, k4 = _select(ve, top_e, 1.2 * s4_e, KMAX, eR, 0)
            else:
                for j in range(KMAX):
                    eR[0, j] = 0.0
                mex, s_rest, bnd, k4 = 0, math.sqrt(ve), 0.0, 0.0
            if not (ve > 0.0 and bnd <= _CLOSED_REL * math.sqrt(ve)):
                fail_tick[i], fail_code[i] = k, FAIL_ERROR_FORM
                break
            out[2, o, k] = 1.0 - _prob(within - ce, s_rest, eR, 0, mex, ps) - _prob(within + ce, s_rest, eR, 0, mex, ps)
            if pj >= 0:   # the power's clip: its exact clipped law, closed form
                out[3, o, k] = p_eg
                out[4, o, k] = math.sqrt(p_vg)
                out[7, o, k] = p_l + p_u
                # D is symmetric: Q(0.025) = -Q(0.975); Newton from the last tick's (in units of std)
                q, conv = _quantile(0.975, z975, fs[pj], fR, pj, fmex[pj], fsd[pj], q_last, ps)
                q_last = q / fsd[pj] if fsd[pj] > 0.0 else math.nan
                out[5, o, k] = min(max(fc[pj] - q, p_lo), p_hi)
                out[6, o, k] = min(max(fc[pj] + q, p_lo), p_hi)
                if not conv:
                    fail_tick[i], fail_code[i] = k, FAIL_QUANTILE
                    break
            else:   # power not a clip: an affine form
                out[3, o, k] = mean[nR + 1]
                out[4, o, k] = math.sqrt(max(cov[nR + 1, nR + 1], 0.0))
                out[5, o, k] = math.nan
                out[6, o, k] = math.nan
            for r in range(nR):
                reg_c[r] = mean[r]
                for c in range(nR):
                    G[r, c] = cov[r, c]


# ------------------------------------------------------------ one gain set, its forms exactly -----
@njit(cache=True, error_model="numpy", inline="always")
def _combine(g, rows, m, out):
    """out[:m] = sum_r g[r] rows[r, :m] over the first rows.shape[0] weights (axpy passes that
    vectorise; zero weights skipped)."""
    g0 = g[0]
    for col in range(m):
        out[col] = g0 * rows[0, col]
    for r in range(1, rows.shape[0]):
        w = g[r]
        if w != 0.0:
            for col in range(m):
                out[col] += w * rows[r, col]


@njit(cache=True, error_model="numpy", inline="always")
def _weighted_squares(a, v):
    """sum a[i]^2 v[i], the even and odd terms in two partial sums (independent chains)."""
    n = a.shape[0]
    even = 0.0
    odd = 0.0
    for j in range(0, n - 1, 2):
        even += a[j] * a[j] * v[j]
        odd += a[j + 1] * a[j + 1] * v[j + 1]
    if n % 2:
        even += a[n - 1] * a[n - 1] * v[n - 1]
    return even + odd


@njit(cache=True, error_model="numpy")
def single_run(n, mu_n, sd_n, unif_n,
               W0, C0, win0, c00, csym0, cin0, lo0, hi0, pc0,
               W1, C1, win1, c01, csym1, cin1, lo1, hi1, pc1,
               E, Ec, P, Pc, PI, PIc, off, width, col_code, col_err, block,
               reg0, reg_c0, var0, unif0, reg_out, reg_c_out):
    """The traced loop's ``n`` ticks for ONE gain set on the exact method's affine forms as dense
    coefficient rows over the run's sources (``traced.propagate_compiled``), every clip through
    the core's closed form (:func:`_clip`: ``clip.clip_plan``'s closed branch with the core's
    CLIP_EXACT_UNIFORMS exact uniform terms). Hand-written because the tape's cost is Python
    dispatch, not arithmetic: ~27 numpy operations and 3 clip plans per tick on rows of <= 800
    floats (measured 47-70 ms a run against this kernel's ~0.7 ms, load ~5).

    Per program (0: the first tick, 1: the others; ``traced._matrices``): W (outputs, symbols)
    and C (outputs,) the outputs' maps on the symbols [R registers, noise, clip outputs]; win
    (inputs, symbols) and c0 (inputs,) the clips' input forms, which read no clip output; csym /
    cin (clips,) each clip's symbol and input; lo, hi (clips,); pc the clip that is the power
    (-1: none). The noise: one new source per term and tick, mean mu_n, coefficient sd_n,
    uniform where unif_n = 1 (else normal). Source columns in the order the tape registers them:
    each tick's noise, then each clip's new source (phantom or residual), if any.

    A clip symbol's row is beta (input's row) plus its new source, so every output of the tick
    is G @ (the registers' rows) on the older columns, G (outputs, R + 1) composed per tick: one
    pass over the columns for the clip inputs' statistics, one for the outputs.

    Writes per tick k, packed at off[k] (the row's columns rounded up to ``block`` -- the forms'
    coefficient block, ``core.forms.BLOCK``, passed by the caller, which reads the rows back -- zeros
    beyond width[k], the sources so far): the error's row E and constant Ec[k], the power's P,
    Pc[k], the power clip's input PI, PIc[k]; per column col_code (the noise term, -1 a clip
    residual, -2 a phantom) and col_err (the new source's err_unit; a residual's beyond
    RESIDUAL_ERR_UNIT). Returns (columns, failed
    tick, code): FAIL_CLIP_FORM where a clip's form leaves the closed form (the core would
    integrate by quadrature), 0 when every tick ran.

    A run may start from given registers (the monitor's twin: one tick from its state): rows
    ``reg0`` (R, m0) over m0 existing columns of variances ``var0`` and uniform flags ``unif0``,
    constants ``reg_c0``; the new columns start at m0 (the analysis: m0 = 0). The last tick's
    registers are copied into ``reg_out`` (R, >= columns) and ``reg_c_out`` (R,) when it is that
    wide (else untouched)."""
    R = W1.shape[0] - 2
    cap = col_code.shape[0]
    ninp = max(win0.shape[0], win1.shape[0])
    ncl = max(csym0.shape[0], csym1.shape[0])
    nO = R + 2
    K = _EXACT_UNIFORMS
    reg = np.zeros((R, cap))
    nxt = np.zeros((R, cap))
    reg_c = np.zeros(R)
    varc = np.zeros(cap)
    unifc = np.zeros(cap)
    m0 = reg0.shape[1]
    for r in range(R):
        reg_c[r] = reg_c0[r]
        for col in range(m0):
            reg[r, col] = reg0[r, col]
    for col in range(m0):
        varc[col] = var0[col]
        unifc[col] = unif0[col]
    cinp, fvar, _, fm, fR, fs, fbound, fk4, fvd, nb, bval, bmom = _form_scratch(ninp, ncl)
    bet = np.zeros(ncl)      # each clip's slope on its input's row (0 at a bound, 1 the identity)
    ccon = np.zeros(ncl)     # its constant
    ccol = np.zeros(ncl, dtype=np.int64)    # its new source's column (-1: none) and coefficient
    ccoef = np.zeros(ncl)
    G = np.zeros((nO, R + 1))
    cst = np.zeros(nO)
    top = np.zeros(K)
    ps = np.empty(KMAX + 3)
    rin = np.zeros(cap)
    return _single_ticks(n, mu_n, sd_n, unif_n, (W0, C0, win0, c00, csym0, cin0, lo0, hi0, pc0),
                         (W1, C1, win1, c01, csym1, cin1, lo1, hi1, pc1),
                         (E, Ec, P, Pc, PI, PIc, off, width, col_code, col_err), block, m0, reg_out, reg_c_out,
                         (reg, nxt, reg_c, varc, unifc, cinp, fvar, fm, fR, fs, fbound, fk4, fvd, nb, bval, bmom,
                          bet, ccon, ccol, ccoef, G, cst, top, ps, rin))


@njit(cache=True, error_model="numpy", _nrt=False)
def _single_ticks(n, mu_n, sd_n, unif_n, prog0, prog1, outs, block, m0, reg_out, reg_c_out, scratch):
    """:func:`single_run`'s loop over the ticks on its scratch (the tuples), compiled without
    reference counting as :func:`_sets` (the same requirements: it allocates nothing and takes
    only arrays its caller keeps alive; measured: the single analysis' CPU time 0.48 -> 0.40 ms,
    Gaussian noise); returns single_run's. tests/test_traced_compiled.py and
    tests/test_twin_compiled.py check its results."""
    W0, C0, win0, c00, csym0, cin0, lo0, hi0, pc0 = prog0
    W1, C1, win1, c01, csym1, cin1, lo1, hi1, pc1 = prog1
    E, Ec, P, Pc, PI, PIc, off, width, col_code, col_err = outs
    (reg, nxt, reg_c, varc, unifc, cinp, fvar, fm, fR, fs, fbound, fk4, fvd, nb, bval, bmom,
     bet, ccon, ccol, ccoef, G, cst, top, ps, rin) = scratch
    R = W1.shape[0] - 2
    nt = sd_n.shape[0]
    nO = R + 2
    K = top.shape[0]
    any_unif = False
    for t in range(nt):
        any_unif = any_unif or unif_n[t] != 0.0
    for col in range(m0):
        any_unif = any_unif or unifc[col] != 0.0
    ncol = m0
    pos = 0
    for k in range(n):
        first = k == 0
        W = W0 if first else W1
        C = C0 if first else C1
        win = win0 if first else win1
        c0 = c00 if first else c01
        csym = csym0 if first else csym1
        cin = cin0 if first else cin1
        lo_ = lo0 if first else lo1
        hi_ = hi0 if first else hi1
        pc = pc0 if first else pc1
        pj = cin[pc] if pc >= 0 else -1
        old = ncol           # columns the registers' rows cover
        cn = mu_n[0]         # the noise's constant (total(): left to right)
        for t in range(1, nt):
            cn = cn + mu_n[t]
        for t in range(nt):
            varc[ncol] = 1.0
            unifc[ncol] = unif_n[t]
            col_code[ncol] = t
            col_err[ncol] = 0.0
            ncol += 1
        off[k] = pos
        # the clip inputs: constant, variance, largest uniform terms (clip._form_stats) in one pass
        for j in range(win.shape[0]):
            c = c0[j]
            for r in range(R):
                if win[j, r] != 0.0:
                    c += win[j, r] * reg_c[r]
            c += win[j, R] * cn
            # the row (axpy passes over the registers' rows), then its sums (two partial sums:
            # independent chains) and, with uniform noise, its largest squared uniform terms
            row = PI[pos:pos + ncol] if j == pj else rin[:ncol]
            _combine(win[j], reg, old, row)
            for t in range(nt):
                row[old + t] = win[j, R] * sd_n[t]
            var = _weighted_squares(row, varc)
            s4 = 0.0
            top[:] = 0.0
            if any_unif:
                for col in range(ncol):
                    if unifc[col] != 0.0:
                        a2 = row[col] * row[col]
                        s4 += a2 * a2
                        _push(top, a2, K)
            mex, s_rest, bnd, k4 = _select(var, top, 1.2 * s4, K, fR, j)
            if var > 0.0 and not bnd <= _CLOSED_REL * math.sqrt(var):
                return ncol, k, FAIL_CLIP_FORM
            cinp[j], fvar[j], fs[j], fm[j] = c, var, s_rest, mex
            fbound[j], fk4[j], fvd[j], nb[j] = bnd, k4, _var_d(s_rest, fR, j), 0
        if pj >= 0:
            PIc[k] = cinp[pj]
        # the clips in the tape's order, each plan's new source registered at its point
        for i in range(csym.shape[0]):
            j = cin[i]
            c = cinp[j]
            var = fvar[j]
            lo = lo_[i]
            hi = hi_[i]
            ccol[i] = -1
            if not var > 0.0:   # clip_plan: a constant form (its coefficients kept where inside)
                bet[i] = 1.0 if lo < c < hi else 0.0
                ccon[i] = min(max(c, lo), hi)
                continue
            # the corner sums at each distinct finite bound, once per form
            mlo, mhi = _bound_moments(j, c, lo, hi, fs, fR, fm, fk4, nb, bval, bmom, ps, math.inf)
            eg, beta, sr, _, _, _, _, plan, err = _clip(c, var, fk4[j], fbound[j], lo, hi, mlo, mhi, fvd[j])
            bet[i] = 0.0 if plan == PLAN_LO or plan == PLAN_HI else (1.0 if plan == PLAN_IDENTITY else beta)
            ccon[i] = eg
            if plan != PLAN_VALUE:   # the plan's new source: a residual or a phantom
                res = plan == PLAN_RESIDUAL
                varc[ncol] = 1.0 if res else 0.0
                unifc[ncol] = 0.0
                col_code[ncol] = -1 if res else -2
                col_err[ncol] = err
                ccol[i] = ncol
                ccoef[i] = sr if res else 1.0
                ncol += 1
        # the outputs as G @ [registers' rows, the noise's row] plus the clips' new sources
        for o in range(nO):
            a = C[o]
            for r in range(R):
                if W[o, r] != 0.0:
                    a += W[o, r] * reg_c[r]
            a += W[o, R] * cn
            for r in range(R + 1):
                G[o, r] = W[o, r]
            for i in range(csym.shape[0]):
                w = W[o, csym[i]]
                if w != 0.0:
                    a += w * ccon[i]
                    for r in range(R + 1):
                        G[o, r] += w * bet[i] * win[cin[i], r]
            cst[o] = a
        for o in range(nO):
            _combine(G[o], reg, old, nxt[o] if o < R else (E[pos:pos + old] if o == R else P[pos:pos + old]))
        for col in range(old, ncol):
            for o in range(nO):
                a = G[o, R] * sd_n[col - old] if col < old + nt else 0.0
                if o < R:
                    nxt[o, col] = a
                elif o == R:
                    E[pos + col] = a
                else:
                    P[pos + col] = a
        for i in range(csym.shape[0]):
            if ccol[i] >= 0:
                col = ccol[i]
                for o in range(nO):
                    a = W[o, csym[i]] * ccoef[i]
                    if o < R:
                        nxt[o, col] += a
                    elif o == R:
                        E[pos + col] += a
                    else:
                        P[pos + col] += a
        wk = ncol + (-ncol) % block
        for col in range(ncol, wk):
            E[pos + col] = 0.0
            P[pos + col] = 0.0
        for col in range(old + nt if pj >= 0 else wk, wk):
            PI[pos + col] = 0.0
        Ec[k] = cst[R]
        Pc[k] = cst[R + 1]
        for r in range(R):
            reg_c[r] = cst[r]
        reg, nxt = nxt, reg
        width[k] = ncol
        pos += wk
    if reg_out.shape[1] >= ncol:
        for r in range(R):
            reg_c_out[r] = reg_c[r]
            for col in range(ncol):
                reg_out[r, col] = reg[r, col]
    return ncol, -1, 0
