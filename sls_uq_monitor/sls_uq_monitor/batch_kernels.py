"""Compiled kernels of the batched closed-form clip linearisation (``traced_batch``), no ROS.

Hand-written with numba because the work is a loop per gain set over the 2^m corners of its m
exact uniform terms (m differs between sets) and over every uniform source of its forms (one
per tick, so O(n^2) over a run): as numpy, each corner and each source cost a few (sets,)
temporaries and a pass over memory; here one pass per set, with its coefficients in cache.
Each kernel is the scalar form of the core's closed form (``core.clip``: ``_psi``,
``_tail_moments_direct``, ``_edgeworth_direct``, ``_form_stats``) applied set by set, with the
same rules and thresholds; only the last bits may differ (libm's erfc/exp, summation order).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .core import clip as _clip

SQRT3 = math.sqrt(3.0)
_SQRT2PI = math.sqrt(2.0 * math.pi)
_FACT = np.array([float(math.factorial(i)) for i in range(24)])
_CLOSED_REL = _clip.CLIP_CLOSED_REL
#: Most exact uniform terms a form may keep (2^KMAX corners): where the core's
#: CLIP_EXACT_UNIFORMS do not meet its accuracy target (the core would integrate the exact law
#: by quadrature), the batch keeps up to this many exact (``traced_batch``, labelled).
KMAX = 8


@njit(cache=True, error_model="numpy", inline="always")
def _psi(z, nmax, out):
    """out[n] = E (Z - z)_+^n for n = 0..nmax (core.clip._psi; nmax >= 1)."""
    q = 0.5 * math.erfc(z * 0.7071067811865476)
    ph = math.exp(-0.5 * z * z) / _SQRT2PI if z * z < 1400.0 else 0.0
    out[0] = q
    out[1] = ph - z * q
    for n in range(2, nmax + 1):
        out[n] = (n - 1) * out[n - 2] - z * out[n - 1]


@njit(cache=True, error_model="numpy", inline="always")
def _den(R, m):
    d = 1.0
    for i in range(m):
        d *= 2.0 * R[i]
    return d


@njit(cache=True, error_model="numpy", inline="always")
def _shift(t, R, m, mask):
    """The corner t + sum_i eps_i R_i of the sign choices eps_i = +1 where bit i of ``mask`` is
    set (else -1), and its stencil weight (-1)^(number of +1): without branches (eps_i R_i is
    exact, so the same sums as core.clip._corners)."""
    shift = t
    sign = 1.0
    for i in range(m):
        eps = 2.0 * ((mask >> i) & 1) - 1.0
        shift += eps * R[i]
        sign *= -eps
    return shift, sign


@njit(cache=True, error_model="numpy")
def tail_moments(t, s, R, m, p0, p1, p2):
    """(P(D > t), E(D - t)_+, E(D - t)_+^2) per set for D = sum_i R_i U_i + s Z with m[i] exact
    uniform terms R[i, :m[i]] (core.clip._tail_moments_direct; t = +inf gives zeros), into p0..p2:
    sum over the 2^m corners of sign * s^n Psi_n(corner / s) / n!, n = m, m+1, m+2, / prod(2 R_i)."""
    ps = np.empty(KMAX + 3)
    for i in range(t.shape[0]):
        ti = t[i]
        if not math.isfinite(ti):
            p0[i] = 0.0
            p1[i] = 0.0
            p2[i] = 0.0
            continue
        mi = m[i]
        Ri = R[i]
        pos = s[i] > 0.0
        ss = s[i] if pos else 1.0
        c0 = ss ** mi / _FACT[mi]
        c1 = ss ** (mi + 1) / _FACT[mi + 1]
        c2 = ss ** (mi + 2) / _FACT[mi + 2]
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for mask in range(1 << mi):
            shift, sign = _shift(ti, Ri, mi, mask)
            if pos:
                _psi(shift / ss, mi + 2, ps)
                a0 += sign * (c0 * ps[mi])
                a1 += sign * (c1 * ps[mi + 1])
                a2 += sign * (c2 * ps[mi + 2])
            else:
                y = max(-shift, 0.0)
                a0 += sign * (y ** mi / _FACT[mi])
                a1 += sign * (y ** (mi + 1) / _FACT[mi + 1])
                a2 += sign * (y ** (mi + 2) / _FACT[mi + 2])
        if mi == 0:   # no uniform term: s = 0 is a point mass at 0
            p0[i] = a0 if pos else (1.0 if ti < 0.0 else 0.0)
            p1[i] = a1
            p2[i] = 2.0 * a2
        else:
            d = _den(Ri, mi)
            p0[i] = a0 / d
            p1[i] = a1 / d
            p2[i] = 2.0 * a2 / d


@njit(cache=True, error_model="numpy", inline="always")
def _prob_density(t, s, R, m, ps):
    """(P(D > t), density of D at t) of one set: one corner sum for both (the density is the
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
        shift, sign = _shift(t, R, m, mask)
        if pos:
            _psi(shift / ss, m, ps)
            p += sign * (cp * ps[m])
            f += sign * (cd * ps[m - 1])
        else:
            y = max(-shift, 0.0)
            p += sign * (y ** m / _FACT[m])
            f += sign * ((1.0 if y > 0.0 else 0.0) if m == 1 else y ** (m - 1) / _FACT[m - 1])
    d = _den(R, m)
    return p / d, max(f / d, 0.0)


@njit(cache=True, error_model="numpy")
def tail_prob(t, s, R, m, out):
    """P(D > t) per set into ``out``."""
    ps = np.empty(KMAX + 3)
    for i in range(t.shape[0]):
        out[i] = _prob_density(t[i], s[i], R[i], m[i], ps)[0]


@njit(cache=True, error_model="numpy")
def edgeworth(t, s, R, m, k4, out):
    """|kappa_4 / 24 d^4/dt^4 E(D - t)_+| per set (core.clip._edgeworth_direct) into ``out``."""
    for i in range(t.shape[0]):
        mi = m[i]
        if mi == 0 or not s[i] > 0.0:
            out[i] = 0.0
            continue
        ss = s[i]
        Ri = R[i]
        acc = 0.0
        for mask in range(1 << mi):
            shift, sign = _shift(abs(t[i]), Ri, mi, mask)
            z = shift / ss
            if mi == 3:
                g = 0.5 * math.erfc(z * 0.7071067811865476)
            else:
                ph = math.exp(-0.5 * z * z) / _SQRT2PI if z * z < 1400.0 else 0.0
                g = ph / ss if mi == 2 else z * ph / (ss * ss)
            acc += sign * g
        out[i] = k4[i] / 24.0 * abs(acc / _den(Ri, mi))


@njit(cache=True, error_model="numpy")
def quantile(u, z, s, R, m, sd, start, q, ok, iterations=30):
    """Q_D(u) per set into ``q`` (``z``: the standard normal quantile of u): closed form for sets
    without exact uniform terms; otherwise Newton on the closed-form cdf, safeguarded by bisection
    inside [-(sum R + 9 s), sum R + 9 s], until |F(q) - u| <= 1e-12, from start[i] * sd[i]
    (``start``: a guess in units of std, e.g. the last tick's; NaN: the Gaussian z).
    ``ok``: converged to <= 1e-10."""
    ps = np.empty(KMAX + 3)
    target = 1.0 - u
    for i in range(s.shape[0]):
        mi = m[i]
        if mi == 0:
            q[i] = z * s[i]
            ok[i] = True
            continue
        Ri = R[i]
        b = 9.0 * s[i]
        for j in range(mi):
            b += Ri[j]
        a = -b
        t = min(max((z if math.isnan(start[i]) else start[i]) * sd[i], a), b)
        err = 1.0
        for _ in range(iterations):
            P, f = _prob_density(t, s[i], Ri, mi, ps)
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
            err = _prob_density(t, s[i], Ri, mi, ps)[0] - target
        q[i] = t
        ok[i] = abs(err) <= 1e-10


# ------------------------------------------------------------------ the forms' uniform terms -----
@njit(cache=True, error_model="numpy", inline="always")
def _push(top, row, x, k):
    """Insert x into the descending top-k list top[row, :k] (kept when larger than its last)."""
    if x <= top[row, k - 1]:
        return
    j = k - 1
    while j > 0 and top[row, j - 1] < x:
        top[row, j] = top[row, j - 1]
        j -= 1
    top[row, j] = x


@njit(cache=True, error_model="numpy", inline="always")
def _select(i, var, top, row, s4, k, mex, Rw, s_rest, bound, k4o):
    """core.clip._form_stats' choice for set i from its k largest squared uniform terms top[row]
    (descending, 0 where fewer) and ``s4`` = 1.2 * the sum of all their squares (|kappa_4|): the
    fewest exact terms whose Edgeworth bound meets CLIP_CLOSED_REL * std, else the last of them
    (all positive ones, at most k) with its bound, which the caller then finds above the target."""
    for j in range(Rw.shape[1]):
        Rw[i, j] = 0.0
    if not top[row, 0] > 0.0:   # no uniform term: Gaussian
        mex[i] = 0
        s_rest[i] = math.sqrt(var)
        bound[i] = 0.0
        k4o[i] = 0.0
        return
    npos = 0
    for j in range(k):
        if top[row, j] > 0.0:
            npos += 1
    target = _CLOSED_REL * math.sqrt(var)
    R1 = SQRT3 * math.sqrt(top[row, 0])
    ex_sum = 0.0
    ex_sq = 0.0
    for mm in range(1, npos + 1):
        ex_sum += top[row, mm - 1]
        ex_sq += top[row, mm - 1] * top[row, mm - 1]
        rest2 = max(var - ex_sum, 0.0)
        k4 = max(s4 - 1.2 * ex_sq, 0.0)
        if k4 <= 1e-15 * s4:
            b = 0.0
        elif rest2 > 0.0:
            b = k4 / (48.0 * R1 * rest2)
        else:
            b = math.inf
        if b <= target or mm == npos:
            mex[i] = mm
            s_rest[i] = math.sqrt(rest2)
            bound[i] = b
            k4o[i] = k4
            for j in range(mm):
                Rw[i, j] = SQRT3 * math.sqrt(top[row, j])
            return


@njit(cache=True, error_model="numpy")
def form_stats(var, au2, k, mex, Rw, s_rest, bound, k4o):
    """core.clip._form_stats per row of squared uniform coefficients ``au2`` (rows, n)."""
    top = np.empty((1, k))
    for i in range(var.shape[0]):
        top[0, :] = 0.0
        s4 = 0.0
        for j in range(au2.shape[1]):
            x = au2[i, j]
            s4 += x * x
            _push(top, 0, x, k)
        _select(i, var[i], top, 0, 1.2 * s4, k, mex, Rw, s_rest, bound, k4o)


@njit(cache=True, error_model="numpy")
def select(var, top, s4, k, mex, Rw, s_rest, bound, k4o):
    """_select per set from accumulated top-k lists ``top`` (sets, >= k) and sums of squared
    squares ``s4`` (the outputs of :func:`advance_uniform` / :func:`add_terms`)."""
    for i in range(var.shape[0]):
        _select(i, var[i], top, i, 1.2 * s4[i], k, mex, Rw, s_rest, bound, k4o)


@njit(cache=True, error_model="numpy")
def add_terms(top, s4, wn, usd, k):
    """Add the tick's new uniform sources, coefficient wn[i] * usd[t], to each set's top-k list
    and sum of squared squares (in place)."""
    for i in range(top.shape[0]):
        for t in range(usd.shape[0]):
            a = wn[i] * usd[t]
            x = a * a
            s4[i] += x * x
            _push(top, i, x, k)


@njit(cache=True, error_model="numpy", inline="always")
def _row_stats(a, n, top, row, k, cand):
    """Squares of a[:n] -> top[row] := their k largest (descending), and the sum of their squares
    (four partial sums: independent chains). The list in top[row] on entry (the last tick's)
    sets a threshold, half its k-th value: squares above it are collected without a branch and
    only they are ranked; exact whenever at least k are (every other square is below the k-th
    largest), else all are ranked."""
    thr = 0.8 * top[row, k - 1]
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    s3 = 0.0
    nc = 0
    j = 0
    while j + 4 <= n:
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
    top[row, :] = 0.0
    if nc < k and thr > 0.0:
        for j in range(n):
            _push(top, row, a[j] * a[j], k)
    else:
        for j in range(nc):
            _push(top, row, cand[j], k)
    return (s0 + s1) + (s2 + s3)


#: Ticks between folds of the accumulated transition into the stored coefficients (advance_uniform)
FOLD_TICKS = 16


@njit(cache=True, error_model="numpy")
def advance_uniform(U, M, n_old, ncol, K, kn, usd, Wn, k, top_e, s4_e, top_c, s4_c, fold):
    """One tick of the registers' uniform coefficients. The registers' std-scaled coefficients on
    the uniform sources so far are M[i] @ U[i, :, j] for the n_old "old" sources j < n_old (U
    stored at the last fold, M the transition since) and U[i, :, j] for the recent ones
    (n_old <= j < ncol). The tick: M <- K[i, :R] @ M, recent columns <- K[i, :R] @ them, the
    tick's new sources at ncol, ncol+1, ... <- kn[i, :R] * usd (recent too); with ``fold``, the
    transition is applied to the old columns and every source becomes old (M = I). So an old
    source costs a few dot products a tick (read only, rows innermost: vectorised), not a matrix
    product and a write-back. On the way, the squared coefficients' top-k lists and sums of
    squares of the error (output row R: K[i, R] @ coefficients + kn[i, R] * usd) into top_e
    (sets, k) / s4_e (sets,), and of the next tick's clip forms Wn[i, f] . registers (over the
    sources so far; that tick adds its own with :func:`add_terms`) into top_c (f, sets, k) /
    s4_c (f, sets); their lists on entry (the last tick's, or zeros) only set the candidates'
    threshold. Returns (n_old, n) after."""
    nR = U.shape[1]
    nf = Wn.shape[1]
    nu = usd.shape[0]
    n = ncol + nu
    cap = U.shape[2]
    rows = np.empty((1 + nf, cap))     # 0: the error's coefficients, 1 + f: clip form f's
    buf = np.empty((nR, cap))
    cand = np.empty(cap)
    Mn = np.empty((nR, nR))
    V = np.empty((1 + nf, nR))         # the rows' functionals on the old columns
    for i in range(U.shape[0]):
        for r in range(nR):
            for c in range(nR):
                a = 0.0
                for q in range(nR):
                    a += K[i, r, q] * M[i, q, c]
                Mn[r, c] = a
        for c in range(nR):
            a = 0.0
            for q in range(nR):
                a += K[i, nR, q] * M[i, q, c]
            V[0, c] = a
        for f in range(nf):
            for c in range(nR):
                a = 0.0
                for q in range(nR):
                    a += Wn[i, f, q] * Mn[q, c]
                V[1 + f, c] = a
        # old columns: the error (through K[R] @ M) and the clip forms (through Wn @ K[:R] @ M)
        for g in range(1 + nf):
            v0 = V[g, 0]
            for j in range(n_old):
                rows[g, j] = v0 * U[i, 0, j]
        for q in range(1, nR):
            for g in range(1 + nf):
                vq = V[g, q]
                for j in range(n_old):
                    rows[g, j] += vq * U[i, q, j]
        # recent columns: the error from them, then they advance; the new sources join them
        for j in range(n_old, ncol):
            a = 0.0
            for q in range(nR):
                a += K[i, nR, q] * U[i, q, j]
            rows[0, j] = a
        for r in range(nR):
            for j in range(n_old, ncol):
                a = 0.0
                for q in range(nR):
                    a += K[i, r, q] * U[i, q, j]
                buf[r, j] = a
        for r in range(nR):
            for j in range(n_old, ncol):
                U[i, r, j] = buf[r, j]
            for t in range(nu):
                U[i, r, ncol + t] = kn[i, r] * usd[t]
        for t in range(nu):
            rows[0, ncol + t] = kn[i, nR] * usd[t]
        for f in range(nf):
            for j in range(n_old, n):
                a = 0.0
                for q in range(nR):
                    a += Wn[i, f, q] * U[i, q, j]
                rows[1 + f, j] = a
        s4_e[i] = _row_stats(rows[0], n, top_e, i, k, cand)
        for f in range(nf):
            s4_c[f, i] = _row_stats(rows[1 + f], n, top_c[f], i, k, cand)
        if fold:
            for r in range(nR):
                m0 = Mn[r, 0]
                for j in range(n_old):
                    buf[r, j] = m0 * U[i, 0, j]
                for q in range(1, nR):
                    mq = Mn[r, q]
                    for j in range(n_old):
                        buf[r, j] += mq * U[i, q, j]
            for r in range(nR):
                for j in range(n_old):
                    U[i, r, j] = buf[r, j]
                for c in range(nR):
                    M[i, r, c] = 1.0 if r == c else 0.0
        else:
            for r in range(nR):
                for c in range(nR):
                    M[i, r, c] = Mn[r, c]
    return (n if fold else n_old), n


# ------------------------------------------------------------------ the tick's Gaussian algebra -----
@njit(cache=True, error_model="numpy")
def form_moments(w, c0, reg_c, G, mu_n, var_n, c_out, var_out):
    """Mean and variance of the forms c0 + w[:, :R] . registers + w[:, R] * noise per set (all
    set-major): registers with means reg_c (m, R) and covariance G (m, R, R), noise mean mu_n,
    variance var_n."""
    nR = reg_c.shape[1]
    for i in range(w.shape[0]):
        a = 0.0
        for r in range(nR):
            a += w[i, r] * reg_c[i, r]
        c_out[i] = c0[i] + a + w[i, nR] * mu_n
        v = 0.0
        for s in range(nR):
            t = 0.0
            for r in range(nR):
                t += w[i, r] * G[i, r, s]
            v += t * w[i, s]
        var_out[i] = v + w[i, nR] * w[i, nR] * var_n


@njit(cache=True, error_model="numpy")
def outputs_step(W, C, reg_c, G, mu_n, var_n, beta, eg, sr, win, clip_in, mean, cov, keep, kn):
    """A tick's outputs (the traced program's affine maps) with its clips linearised (clip j ~
    eg + beta (input - its mean) + sr * residual): mean (m, out) and covariance (m, out, out)
    of the outputs from the registers' means reg_c (m, R) and covariance G (m, R, R) and the
    noise (mean mu_n, variance var_n); and the outputs' weights on the registers and the noise
    for the first R + 1 outputs (the registers and the error): keep (m, R + 1, R), kn (m, R + 1).
    W (m, out, R + 1 + clips), C (m, out); win (inputs, m, R + 1): the clips' input forms'
    weights, clip_in: each clip's input; beta, eg, sr (clips, m)."""
    nO = W.shape[1]
    nR = reg_c.shape[1]
    nc = beta.shape[0]
    A = np.empty((nO, nR + 1))
    T = np.empty((nO, nR))
    for i in range(W.shape[0]):
        Wi = W[i]
        for o in range(nO):
            for c in range(nR + 1):
                A[o, c] = Wi[o, c]
            m0 = 0.0
            for r in range(nR):
                m0 += Wi[o, r] * reg_c[i, r]
            mo = C[i, o] + m0 + Wi[o, nR] * mu_n
            for jj in range(nc):
                wq = Wi[o, nR + 1 + jj]
                b = wq * beta[jj, i]
                for c in range(nR + 1):
                    A[o, c] += b * win[clip_in[jj], i, c]
                mo += wq * eg[jj, i]
            mean[i, o] = mo
            for s in range(nR):
                a = 0.0
                for r in range(nR):
                    a += A[o, r] * G[i, r, s]
                T[o, s] = a
        for o in range(nO):
            for p in range(o + 1):     # symmetric
                a = 0.0
                for s in range(nR):
                    a += T[o, s] * A[p, s]
                a += var_n * A[o, nR] * A[p, nR]
                r2 = 0.0
                for jj in range(nc):
                    r2 += (Wi[o, nR + 1 + jj] * sr[jj, i]) * (Wi[p, nR + 1 + jj] * sr[jj, i])
                cov[i, o, p] = a + r2
                cov[i, p, o] = a + r2
        for o in range(nR + 1):
            for c in range(nR):
                keep[i, o, c] = A[o, c]
            kn[i, o] = A[o, nR]
