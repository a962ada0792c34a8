"""Compiled kernels of the exact method's hot loops: the characteristic function of an affine
form over all frequencies, its cheap bound, and the COS result's quantile inversion.

Hand-written (numba) because the numpy versions built (terms x frequencies) temporaries and
spent most of a monitor tick in numpy's per-call overhead on small arrays: these loops make one
fused pass over the terms per frequency instead. They implement exactly the rules documented in
``affine_law`` (``_CharFunction``), ``sources.CfTable`` and ``cos.CosDist``, operation by
operation, so results agree with the former numpy code to rounding (libm vs numpy SIMD); the
later ones (the COS loop's chunks and truncation estimate, the mode, the live-term selection, the
support and clipped-law sums) keep numpy's bits exactly: sums in numpy's pairwise order
(:func:`np_sum`), dot products and |phi| left to numpy.
Imported lazily by those modules: ROS nodes that never evaluate a distribution do not pay
numba's import.
"""
from __future__ import annotations

import cmath
import math

import numpy as np
from ..kernel_cache import njit

#: log sinc x = -sum_n c_n x^(2n): the series' own switch and maximal length (``affine_law``)
_SERIES_N = 16


@njit(cache=True)
def kind_flags(kinds, is_gauss, is_subgauss):
    """(all terms Gaussian, any Gaussian, all sub-Gaussian with variance proxy = variance) of a
    form's kind codes (a numpy lookup on int8 codes costs ~15 us here)."""
    all_g = True
    any_g = False
    all_sub = True
    for k in kinds:
        g = is_gauss[k]
        all_g = all_g and g
        any_g = any_g or g
        all_sub = all_sub and is_subgauss[k]
    return all_g, any_g, all_sub


@njit(cache=True)
def split_terms(kinds, coef, is_gauss, sqrt3):
    """A form's terms by kind: (Gaussian variance, uniform half-widths sqrt3 |a| ascending,
    their cumulative squares from 0, log-sum of the widest ones from each index, Laplace
    coefficients, mask of the terms of other kinds)."""
    n = coef.size
    s2 = 0.0
    nu = 0
    nl = 0
    for j in range(n):
        k = kinds[j]
        if is_gauss[k]:
            s2 += coef[j] * coef[j]
        elif k == 1:
            nu += 1
        elif k == 2:
            nl += 1
    w = np.empty(nu)
    lap = np.empty(nl)
    other = np.zeros(n, dtype=np.bool_)
    iu = 0
    il = 0
    for j in range(n):
        k = kinds[j]
        if is_gauss[k]:
            continue
        if k == 1:
            w[iu] = abs(coef[j]) * sqrt3
            iu += 1
        elif k == 2:
            lap[il] = coef[j]
            il += 1
        else:
            other[j] = True
    w.sort()
    w2cum = np.empty(nu + 1)
    w2cum[0] = 0.0
    for j in range(nu):
        w2cum[j + 1] = w2cum[j] + w[j] ** 2
    logw_tail = np.empty(nu + 1)
    logw_tail[nu] = 0.0
    for j in range(nu - 1, -1, -1):
        logw_tail[j] = logw_tail[j + 1] + math.log(w[j])
    return s2, w, w2cum, logw_tail, lap, other


@njit(cache=True)
def group_terms(a, n_top):
    """One source group's coefficients prepared for the cf and its bound: (positive ones,
    negated negative ones, the ``n_top`` largest |a| descending, the rest ascending, the rest's
    cumulative squares from 0, max |a|)."""
    n = a.size
    npos = 0
    for j in range(n):
        if a[j] > 0:
            npos += 1
    nneg = 0
    for j in range(n):
        if a[j] < 0:
            nneg += 1
    apos = np.empty(npos)
    aneg = np.empty(nneg)
    ip = 0
    ineg = 0
    for j in range(n):
        if a[j] > 0:
            apos[ip] = a[j]
            ip += 1
        elif a[j] < 0:
            aneg[ineg] = -a[j]
            ineg += 1
    aa = np.sort(np.abs(a))                 # ascending
    nt = min(n_top, n)
    top = aa[n - nt:][::-1].copy()
    rest = aa[:n - nt].copy()
    r2cum = np.empty(rest.size + 1)
    r2cum[0] = 0.0
    for j in range(rest.size):
        r2cum[j + 1] = r2cum[j] + rest[j] * rest[j]
    amax = aa[n - 1] if n else 0.0
    return apos, aneg, top, rest, r2cum, amax


@njit(cache=True)
def _spill_into_log(q, s, reset):
    """Every q[k] > 1e250 moved into the log sum: s[k] += log1p(q[k]), q[k] = reset (0 for a product
    kept as its excess over 1, 1 for the product itself): a long running product cannot overflow."""
    for k in range(q.size):
        if q[k] > 1e250:
            s[k] += math.log1p(q[k])
            q[k] = reset


#: a COS chunk's explicit sinc factors: frequencies between direct cos / sin anchors (``closed_phi``)
ROTATE_SPAN = 32


@njit(cache=True)
def closed_phi(t, c, s2, ws, series_c, wx, lap, dt):
    """exp(i c t - s2 t^2 / 2) prod_j sinc(w_j t) prod_l 1 / (1 + lap_l^2 t^2 / 2) at every t.

    ``ws``: uniform half-widths summed by the log-sinc series on power sums scaled by their
    maximum (as many series terms as the largest ``w t`` needs); ``wx``: the explicit sinc
    terms (sin y / y; t = 0 gives 1). ``dt`` > 0: the t are integer multiples of it, ascending
    (a COS chunk's frequencies), and the explicit terms' sines are rotated (below; direct sines
    were most of the monitor's uniform laws' time: ~30 terms x 64 frequencies);
    0: direct sines."""
    n = t.size
    logmag = np.empty(n)
    tmax = 0.0
    for k in range(n):
        logmag[k] = -0.5 * s2 * t[k] * t[k]
        tk = abs(t[k])
        if tk > tmax:
            tmax = tk
    if ws.size:
        wmax = ws.max()
        r = wmax * tmax / math.pi
        n_terms = _SERIES_N
        if r < 0.45:
            n_terms = max(1, min(n_terms, math.ceil(-15.0 / math.log10(max(r, 1e-300)) / 2.0)))
        p = np.zeros(n_terms)
        for j in range(ws.size):
            r2 = (ws[j] / wmax) ** 2
            q = 1.0
            for m in range(n_terms):
                q *= r2
                p[m] += q
        for k in range(n):
            y = (wmax * t[k]) ** 2
            acc = 0.0
            for m in range(n_terms - 1, -1, -1):   # Horner in y
                acc = (acc + series_c[m] * p[m]) * y
            logmag[k] -= acc
    if lap.size:
        # sum_j log1p(x_j^2 / 2) as log1p of the product minus 1, q (one log per frequency
        # instead of one per term): (1 + q)(1 + y) - 1 = q + y + q y keeps q's relative accuracy
        # when every y is small; q is moved into the log before it could overflow. Terms outer,
        # frequencies inner, the overflow test after each term's pass: each frequency's q sees
        # the same operations in the same order, but the branch-free inner loop over independent
        # frequencies vectorises (~7x faster than the latency-bound recurrence term by term)
        q = np.zeros(n)
        s = np.zeros(n)
        for j in range(lap.size):
            lj = lap[j]
            over = 0
            for k in range(n):
                x = lj * t[k]
                y = 0.5 * (x * x)
                qk = q[k]
                qk = qk + y + qk * y
                q[k] = qk
                over += qk > 1e250
            if over:
                _spill_into_log(q, s, 0.0)
        for k in range(n):
            logmag[k] -= s[k] + math.log1p(q[k])
    out = np.empty(n, dtype=np.complex128)
    nx = wx.size
    rotated = nx > 0 and dt > 0.0
    # rotated sines (``dt`` > 0): e^{i m theta_j}, theta_j = w_j dt, for t = m dt, rotated by
    # e^{i theta_j} from the previous frequency's, or anchored by direct cos / sin every
    # ROTATE_SPAN frequencies and where m does not step by 1: two transcendental calls per term
    # and span instead of a sine per frequency; each rotation adds ~1 ulp to |e^{i m theta}| = 1,
    # so each sine's absolute error, and each factor sin(y) / y's, stays below ~ROTATE_SPAN ulp:
    # phi within (explicit terms) x ROTATE_SPAN ulp of the direct sines' (measured ~1e-14,
    # ``tests/test_cos_rotated_sines.py``); sin(y) / y as sin(y) (1 / w_j) (1 / t) (no division per term)
    th = np.empty(nx if rotated else 0)
    cr = np.empty(th.size)
    ci = np.empty(th.size)
    zr = np.empty(th.size)
    zi = np.empty(th.size)
    iw = np.empty(th.size)
    for j in range(th.size):
        th[j] = wx[j] * dt
        cr[j] = math.cos(th[j])
        ci[j] = math.sin(th[j])
        iw[j] = 1.0 / wx[j]
    prev = -2
    since = 0
    for k in range(n):
        v = cmath.exp(complex(logmag[k], c * t[k]))
        if rotated:
            m = int(t[k] / dt + 0.5)
            if m != prev + 1 or since == ROTATE_SPAN:
                for j in range(nx):
                    a = float(m) * th[j]
                    zr[j] = math.cos(a)
                    zi[j] = math.sin(a)
                since = 0
            else:
                for j in range(nx):
                    r = zr[j] * cr[j] - zi[j] * ci[j]
                    zi[j] = zr[j] * ci[j] + zi[j] * cr[j]
                    zr[j] = r
            since += 1
            prev = m
            if t[k] != 0.0:
                inv_t = 1.0 / t[k]
                prod = 1.0
                for j in range(nx):
                    prod *= zi[j] * (iw[j] * inv_t)
                v *= prod
        elif nx and t[k] != 0.0:
            prod = 1.0
            for j in range(nx):
                y = wx[j] * t[k]
                prod *= math.sin(y) / y
            v *= prod
        out[k] = v
    return out


@njit(cache=True)
def _cell_value(cells, s, inv_ds, M):
    """phi(s), s >= 0, from a cf table's cubic cells: row i holds the cell's cubic in powers of
    the cell fraction f (real and imaginary parts interleaved), evaluated in Horner form in real
    arithmetic (the same operations numpy does on real f times complex coefficients); s beyond
    the table reads the last cell: the caller overrides it."""
    u = s * inv_ds
    i = min(int(u), M)
    f = u - i
    re = cells[i, 0] + f * (cells[i, 2] + f * (cells[i, 4] + f * cells[i, 6]))
    im = cells[i, 1] + f * (cells[i, 3] + f * (cells[i, 5] + f * cells[i, 7]))
    return re, im


@njit(cache=True)
def table_values(cells, s, inv_ds, M):
    """phi at every s >= 0 of a 1-D array (``CfTable.at_nonneg``)."""
    out = np.empty(s.size, dtype=np.complex128)
    for k in range(s.size):
        re, im = _cell_value(cells, s[k], inv_ds, M)
        out[k] = complex(re, im)
    return out


@njit(cache=True)
def _table_prod(cells, a, ta, inv_ds, M, s_max, zero_beyond, a_cut):
    """(prod_j phi(a_j ta) as (re, im), any factor beyond the table skipped) for a_j, ta >= 0,
    the terms a_j <= ``a_cut`` left out (:func:`table_phi`'s series); returns a zero product at
    once when a factor is beyond and ``zero_beyond``."""
    pr = 1.0
    pi = 0.0
    skipped = False
    for j in range(a.size):
        if a[j] <= a_cut:
            continue
        s = a[j] * ta
        if s > s_max:
            if zero_beyond:
                return 0.0, 0.0, False
            skipped = True
            continue
        re, im = _cell_value(cells, s, inv_ds, M)
        pr, pi = pr * re - pi * im, pr * im + pi * re
    return pr, pi, skipped


@njit(cache=True)
def _series_sums(apos, aneg, a_cut, n_c):
    """p[m] = sum of a_j^m over the signed coefficients with |a_j| <= a_cut (m < n_c), and how
    many there were (``aneg``: the negated negative ones)."""
    p = np.zeros(n_c)
    n = 0
    for sign, a in ((1.0, apos), (-1.0, aneg)):
        for j in range(a.size):
            if a[j] <= a_cut:
                x = sign * a[j]
                q = 1.0
                for m in range(1, n_c):
                    q *= x
                    p[m] += q
                n += 1
    return p, n


@njit(cache=True)
def _series_coefficients(apos, aneg, a_cut, ser_c):
    """(ce, co, n): the real (even m) and imaginary (odd m) Horner coefficients in t of
    sum_m ser_c[m] P_m (i t)^m, P_m the power sums of the signed coefficients with |a_j| <= a_cut,
    and how many terms those are."""
    n_c = ser_c.size
    p, n_small = _series_sums(apos, aneg, a_cut, n_c)
    ce = np.zeros(n_c)
    co = np.zeros(n_c)
    for m in range(1, n_c):     # (i t)^m: even m real, sign (-1)^(m/2); odd imaginary, (-1)^((m-1)/2)
        v = ser_c[m] * p[m]
        if m % 4 == 1:
            co[m] = v
        elif m % 4 == 2:
            ce[m] = -v
        elif m % 4 == 3:
            co[m] = -v
        else:
            ce[m] = v
    return ce, co, n_small


@njit(cache=True)
def table_phi(out, t, apos, aneg, cells, inv_ds, M, s_max, zero_beyond, ser_c, ser_r):
    """out[k] *= prod_j phi(a_j t_k) from a cf table, the terms split by sign (``apos`` the
    positive coefficients, ``aneg`` the negated negative ones): phi(-s) = conj phi(s). Beyond
    the table's end a factor is 0 when ``zero_beyond``; else it is skipped here and the caller
    multiplies the table's direct cf in (returns whether any was skipped).

    The terms with |a_j| <= ser_r / 2^e, |t_k| < 2^e (e per frequency, from |t_k| alone: phi(-t)
    stays conj phi(t) exactly whatever the order of t) by the table's cumulant series instead
    (``CfTable.series``: log phi(s) = sum_m ser_c[m] (i s)^m within the table's own error bound for
    |s| <= ser_r): their product is exp(sum_m ser_c[m] P_m (i t)^m) with the power sums
    P_m = sum_j a_j^m, recomputed when e changes (once per octave of an ascending t), one Horner
    pass per frequency instead of one cell lookup per term (``ser_r`` = 0: cells only)."""
    skipped = False
    n_c = ser_c.size
    use = ser_r > 0.0 and n_c > 1
    e_last = 1 << 30
    a_cut = -1.0
    ce = np.zeros(n_c)
    co = np.zeros(n_c)
    for k in range(t.size):
        tk = t[k]
        ta = abs(tk)
        if use and ta > 0.0:
            e = math.frexp(ta)[1]          # ta < 2^e
            if e != e_last:
                e_last = e
                a_cut = math.ldexp(ser_r, -e)
                ce, co, n_small = _series_coefficients(apos, aneg, a_cut, ser_c)
                if not n_small:
                    a_cut = -1.0
            if a_cut > 0.0:
                re = 0.0
                im = 0.0
                for m in range(n_c - 1, 0, -1):   # Horner in t
                    re = (re + ce[m]) * tk
                    im = (im + co[m]) * tk
                out[k] *= cmath.exp(complex(re, im))
            cut = a_cut
        else:
            cut = -1.0
        pr, pi, s1 = _table_prod(cells, apos, ta, inv_ds, M, s_max, zero_beyond, cut)
        nr, ni, s2 = _table_prod(cells, aneg, ta, inv_ds, M, s_max, zero_beyond, cut)
        skipped = skipped or s1 or s2
        if tk < 0.0:
            pi = -pi
        else:
            ni = -ni
        out[k] *= complex(pr * nr - pi * ni, pr * ni + pi * nr)
    return skipped


@njit(cache=True)
def exp_poly_phi(out, t, apos, aneg, beta, poly):
    """out[k] *= prod_j exp(-x_j) p(x_j), x_j = beta |a_j t_k| (a source group whose cf is
    exp(-beta |s|) p(beta |s|), real and even: ``sources.ScipySource.exp_poly``): the exponentials
    as one, exp(-beta |t_k| sum_j |a_j|); the product of the p(x_j) (>= 1: positive coefficients,
    p(0) = 1) moved into a log before it could overflow. Terms outer, frequencies inner (the
    inner loops vectorise, as :func:`closed_phi`'s Laplace terms)."""
    n = t.size
    ta = np.empty(n)
    for k in range(n):
        ta[k] = abs(t[k])
    q = np.ones(n)
    s = np.zeros(n)
    x = np.empty(n)
    p = np.empty(n)
    deg = poly.size - 1
    asum = 0.0
    for a in (apos, aneg):
        for j in range(a.size):
            bj = beta * a[j]
            asum += a[j]
            for k in range(n):
                x[k] = bj * ta[k]
                p[k] = poly[deg]
            for m in range(deg - 1, -1, -1):   # Horner in x
                c = poly[m]
                for k in range(n):
                    p[k] = p[k] * x[k] + c
            over = 0
            for k in range(n):
                qk = q[k] * p[k]
                q[k] = qk
                over += qk > 1e250
            if over:
                _spill_into_log(q, s, 1.0)
    for k in range(n):
        out[k] *= math.exp(s[k] + math.log(q[k]) - beta * asum * ta[k])


@njit(cache=True)
def tables_phi(out, t, tgroups, start):
    """out *= each source group's table product (:func:`table_phi`; ``tgroups``: (cells, apos, aneg,
    1 / ds, M, s_max, zero_beyond, beta, poly, series c, series r) per group, entries without terms skipped; a group
    with a polynomial ``poly`` by :func:`exp_poly_phi` instead) from group ``start`` on; stops after
    the first group whose product skipped factors beyond its table and returns its index (the
    caller multiplies its direct cf in, then continues), -1 when none did."""
    for g in range(start, len(tgroups)):
        cells, apos, aneg, inv_ds, M, s_max, zero_beyond, beta, poly, ser_c, ser_r = tgroups[g]
        if not (apos.size or aneg.size):
            continue
        if poly.size:
            exp_poly_phi(out, t, apos, aneg, beta, poly)
        elif table_phi(out, t, apos, aneg, cells, inv_ds, M, s_max, zero_beyond, ser_c, ser_r):
            return g
    return -1


@njit(cache=True)
def form_phi(t, c, s2, w, series_x, series_c, lap, tgroups, dt):
    """(phi at every t, :func:`tables_phi`'s group index): the closed-form terms by
    :func:`closed_phi` -- the uniform half-widths ``w`` (ascending) with ``w max|t| <= series_x``
    by the series; ``dt``: its frequency step (0: any t) -- then the source groups' tables
    (``affine_law._CharFunction``)."""
    n_small = w.size
    tmax = 0.0
    for k in range(t.size):
        tmax = max(tmax, abs(t[k]))
    if w.size and t.size and tmax > 0:
        n_small = np.searchsorted(w, series_x / tmax, side="right")
    if not t.size:
        n_small = 0
    out = closed_phi(t, c, s2, w[:n_small], series_c, w[n_small:], lap, dt)
    return out, tables_phi(out, t, tgroups, 0)


@njit(cache=True)
def log_bound(t, s2, w, w2cum, logw_tail, switch, bgroups):
    """log of ``_CharFunction.bound`` at every t > 0: :func:`log_bound_uniform` plus
    :func:`log_bound_table` per source group (``bgroups``: (top, rest, r2cum, env_log, 1 / ds, M,
    s_max, q_c, q_s0) per group, entries without terms skipped)."""
    log_b = log_bound_uniform(t, s2, w, w2cum, logw_tail, switch)
    for g in bgroups:
        top, rest, r2cum, env_log, inv_ds, M, s_max, q_c, q_s0 = g
        if top.size or rest.size:
            log_bound_table(log_b, t, top, rest, r2cum, env_log, inv_ds, M, s_max, q_c, q_s0)
    return log_b


@njit(cache=True)
def chunk_log_bound(k0, k1, width, s2, w, w2cum, logw_tail, switch, bgroups):
    """(t_k = k pi / width for k = k0..k1-1, log of the bound there; 0 at t = 0, |phi(0)| = 1):
    the COS loop's frequencies and their :func:`log_bound` in one call."""
    t = np.empty(k1 - k0)
    for i in range(t.size):
        t[i] = float(k0 + i) * math.pi / width
    if k0 == 0:
        lb = np.zeros(t.size)
        lb[1:] = log_bound(t[1:], s2, w, w2cum, logw_tail, switch, bgroups)
        return t, lb
    return t, log_bound(t, s2, w, w2cum, logw_tail, switch, bgroups)


@njit(cache=True)
def _block_sum(a, lo, n):
    """numpy's pairwise-sum leaf on a[lo:lo + n], n <= 128: a plain loop below 8, else 8
    accumulators combined as ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7)), then the rest."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r = a[lo:lo + 8].copy()
    i = 8
    while i < n - n % 8:
        for j in range(8):
            r[j] += a[lo + i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True)
def _pairwise_sum(a, lo, n):
    """sum of a[lo:lo + n] in numpy's pairwise order (``pairwise_sum`` of numpy's add loops: leaves
    of <= 128 by :func:`_block_sum`, above that the two halves, the first a multiple of 8 long),
    so a compiled sum gives numpy's bits. An explicit stack instead of recursion (a recursive
    kernel reloaded from numba's cache crashed)."""
    los = np.empty(64, dtype=np.int64)
    ns = np.empty(64, dtype=np.int64)
    stage = np.zeros(64, dtype=np.int64)    # 0 new, 1 left half running, 2 right half running
    part = np.empty(64)                     # a node's left half's sum
    sp = 0
    los[0] = lo
    ns[0] = n
    while True:
        m = ns[sp]
        if m > 128:                         # split: the left half first
            n2 = m // 2
            n2 -= n2 % 8
            stage[sp] = 1
            sp += 1
            los[sp] = los[sp - 1]
            ns[sp] = n2
            stage[sp] = 0
            continue
        v = _block_sum(a, los[sp], m)
        while True:                         # node sp is done with sum v: hand it to its parent
            if sp == 0:
                return v
            p = sp - 1
            if stage[p] == 1:               # its left half: now the right half
                part[p] = v
                stage[p] = 2
                n2 = ns[p] // 2
                n2 -= n2 % 8
                los[sp] = los[p] + n2
                ns[sp] = ns[p] - n2
                stage[sp] = 0
                break
            v = part[p] + v                 # its right half: the parent is done
            sp = p


@njit(cache=True)
def np_sum(a):
    """np.sum of a 1-D contiguous float array, bit for bit (numpy's reduction: the pairwise sum
    added to its identity 0; ``tests/test_cf_kernels.py`` checks sizes up to 40000)."""
    return 0.0 + _pairwise_sum(a, 0, a.size)


@njit(cache=True)
def parseval_half(mag, K):
    """sum_{k = K/2}^{K-1} 2 |phi_k|^2 / (k pi)^2 (``mag``: K magnitudes), in numpy's order and
    operations (the COS loop's truncation estimate; it decides K, so it keeps numpy's bits)."""
    h = K // 2
    v = np.empty(K - h)
    for i in range(K - h):
        m = mag[h + i]
        kp = float(h + i) * math.pi
        v[i] = 2.0 * (m * m) / (kp * kp)
    return np_sum(v)


@njit(cache=True)
def log_bound_uniform(t, s2, w, w2cum, logw_tail, switch):
    """log of the Gaussian and uniform terms' bound on |phi(t)| (t > 0): each sinc by
    exp(-x^2/6) up to x = ``switch``, by 1/x beyond (``w`` ascending)."""
    n = t.size
    out = np.empty(n)
    nw = w.size
    for k in range(n):
        tk = t[k]
        lb = -0.5 * s2 * tk * tk
        if nw:
            j = np.searchsorted(w, switch / tk, side="right")
            lb = lb - tk * tk / 6.0 * w2cum[j] - (logw_tail[j] + (nw - j) * math.log(tk))
        out[k] = lb
    return out


@njit(cache=True)
def log_bound_table(log_b, t, top, rest, r2cum, env_log, inv_ds, M, s_max, q_c, q_s0):
    """log_b += the bound of one source group's terms: the ``top`` coefficients by the table's
    envelope (``CfTable.log_envelope``), the ``rest`` (ascending) by exp(-q_c min(s, s0)^2 / 2)."""
    nr = rest.size
    for k in range(t.size):
        tk = t[k]
        acc = 0.0
        for j in range(top.size):
            s = top[j] * tk
            if s > s_max:
                acc += env_log[M] + math.log(s_max / max(s, 1e-300))
            else:
                acc += env_log[min(int(s * inv_ds), M)]
        lb = log_b[k] + acc
        if nr:
            i = np.searchsorted(rest, q_s0 / tk, side="right")
            lb = lb - 0.5 * q_c * (tk * tk * r2cum[i] + (nr - i) * q_s0 * q_s0)
        log_b[k] = lb


@njit(cache=True)
def cos_coefficients(phi, mag, width, a):
    """The COS cosine coefficients F_k = (2 / width) Re(phi(t_k) exp(-i t_k a)), t_k = k pi / width,
    up to the last k with |phi_k| (``mag``) > 1e-16 |phi_0| (at least 16: negligible trailing
    terms make cheaper tables); F_0 = 2 / width exactly (phi(0) = 1; ``CosDist`` halves it)."""
    last = -1
    for k in range(mag.size):
        if mag[k] > 1e-16 * mag[0]:
            last = k
    n = max(16, last + 1 if last >= 0 else 1)
    out = np.empty(n)
    for k in range(n):
        x = k * math.pi / width * a
        out[k] = (2.0 / width) * (phi[k].real * math.cos(x) + phi[k].imag * math.sin(x))
    out[0] = 2.0 / width
    return out


@njit(cache=True, fastmath={"contract"})
def np_abs(z):
    """|z| as numpy's SIMD complex absolute computes it (not libm's hypot, which differs in the
    last bit for ~1/4 of the values): max * sqrt(r * r + 1), r = min / max of |re|, |im| (0 when
    max is 0), inf if a part is inf, else NaN if one is NaN. ``contract`` lets LLVM fuse r * r + 1
    exactly where numpy's kernel does (MulAdd: fused when the CPU has FMA, both follow the host)."""
    re = abs(z.real)
    im = abs(z.imag)
    if math.isinf(re) or math.isinf(im):
        return math.inf
    if math.isnan(re) or math.isnan(im):
        return math.nan
    larger = max(re, im)
    smaller = min(re, im)
    ratio = smaller / larger if larger != 0.0 else 0.0
    return math.sqrt(ratio * ratio + 1.0) * larger


@njit(cache=True)
def exp_values(x):
    """np.exp of a float array with libm's exp, as the compiled loops take it: on a CPU with
    AVX-512 numpy's exp is its own SIMD kernel, which differs from libm in the last bit for some
    values (the Python reference loop then no longer matched the compiled one bit for bit)."""
    out = np.empty(x.size)
    for k in range(x.size):
        out[k] = math.exp(x[k])
    return out


@njit(cache=True)
def abs_values(phi):
    """np.abs of a complex array, bit for bit (:func:`np_abs`)."""
    out = np.empty(phi.size)
    for k in range(phi.size):
        out[k] = np_abs(phi[k])
    return out


@njit(cache=True)
def subgaussian_half_width(w, k2, L):
    """min over m = 0..3 of (sum of the m largest uniform half-widths) + L * std(rest);
    ``w``: the uniform half-widths sqrt3 |a_j|, ascending (``affine_law._subgaussian_half_width``;
    max / min as Python's: the first argument unless the second is larger / smaller)."""
    best = L * math.sqrt(k2)
    whole = 0.0
    rest = k2
    n = w.size
    for i in range(min(3, n)):
        r = w[n - 1 - i]
        whole += r
        x = rest - r * r / 3.0
        rest = 0.0 if 0.0 > x else x
        v = whole + L * math.sqrt(rest)
        if v < best:
            best = v
    return best


@njit(cache=True)
def cos_interval(k1, k2, k4, tolerance, w, all_subgauss, slo, shi):
    """``affine_law._cos``'s COS interval and thresholds: (a, b, width, target, skip) for cumulants
    k1, k2, k4, the uniform half-widths ``w`` (ascending), the support [slo, shi] (+-inf when
    unbounded); min / max as Python's."""
    sd = math.sqrt(k2)
    L = 10.0 if tolerance >= 1e-9 else 12.0
    half = L * math.sqrt(k2 + math.sqrt(abs(k4)))
    if all_subgauss:
        h = subgaussian_half_width(w, k2, L)
        if h < half:
            half = h
    a = k1 - half
    b = k1 + half
    if slo > a:
        a = slo
    if shi < b:
        b = shi
    width = b - a
    target = tolerance * sd
    # terms whose |phi| bound is below `skip` are set to 0 without computing them: even all
    # K_MAX of them would move the cdf by < 1e-5 of the target (Parseval, as the estimate)
    skip = 1e-5 * target / width
    return a, b, width, target, skip


_PI2 = math.pi ** 2   # (as Python computes it: a compile-time constant)


@njit(cache=True)
def _parseval_tail(K, width, bound_K):
    """``affine_law._cos``'s tail(K): width B(t_K) sqrt(2 / (pi^2 (K - 1)))."""
    return width * bound_K * math.sqrt(2.0 / (_PI2 * (K - 1)))


@njit(cache=True)
def _cos_chunk(k0, k1, width, skip, c, s2, w, w2cum, logw_tail, switch, series_x, series_c, lap, tgroups,
               bgroups):
    """``affine_law._cos``'s chunk(k0, k1) for a form without cf tables: (phi, |phi| or the bound
    where phi was not computed)."""
    t, lb = chunk_log_bound(k0, k1, width, s2, w, w2cum, logw_tail, switch, bgroups)
    bnd = np.exp(lb)
    need = bnd > skip
    n_need = np.count_nonzero(need)
    dt = math.pi / width    # (t_k = k pi / width: multiples of it)
    if n_need == t.size:
        phi = form_phi(t, c, s2, w, series_x, series_c, lap, tgroups, dt)[0]
        return phi, abs_values(phi)
    phi = np.zeros(t.size, dtype=np.complex128)
    if not n_need:
        return phi, bnd
    phi[need] = form_phi(t[need], c, s2, w, series_x, series_c, lap, tgroups, dt)[0]
    mag = abs_values(phi)
    for k in range(t.size):
        if not need[k]:
            mag[k] = bnd[k]
    return phi, mag


@njit(cache=True)
def cos_loop_closed(c, s2, w, w2cum, logw_tail, width, a, target, skip, switch, series_x, series_c, lap,
                    tgroups, bgroups, start_k, start_kpi, k_max):
    """``affine_law._cos``'s doubling loop, in one call, for a form whose cf needs no Python step:
    Gaussian, uniform and Laplace terms, and cf-table groups never evaluated beyond their table
    (``affine_law._cos`` decides; no table error to add): the start K from the bound at
    ``start_k`` (k pi at ``start_kpi``), chunks, the Parseval estimate, the tail bound, doubling
    until err <= target or K >= k_max, then the COS coefficients. The Python loop's steps and
    kernels in its order (the same bits): returns (Fk, err, K)."""
    tails = np.exp(log_bound(start_kpi / width, s2, w, w2cum, logw_tail, switch, bgroups))
    ns = start_k.size
    K = start_k[0]
    i = 0
    while i < ns - 1 and _parseval_tail(K, width, tails[i]) > target:
        K *= 2
        i += 1
    if _parseval_tail(K, width, tails[i]) > target:
        K = start_k[0]
        i = 0
    phi, mag = _cos_chunk(0, K, width, skip, c, s2, w, w2cum, logw_tail, switch, series_x, series_c, lap,
                          tgroups, bgroups)
    while True:
        err = width * math.sqrt(parseval_half(mag, K))
        if i < ns:
            bK = tails[i]
        else:
            bK = math.exp(log_bound(np.array([K * math.pi / width]), s2, w, w2cum, logw_tail, switch,
                                    bgroups)[0])
        tl = _parseval_tail(K, width, bK)
        if tl < err:     # (Python's min(err, tail): the first unless the second is smaller)
            err = tl
        if err <= target or K >= k_max:
            break
        p2, m2 = _cos_chunk(K, 2 * K, width, skip, c, s2, w, w2cum, logw_tail, switch, series_x, series_c,
                            lap, tgroups, bgroups)
        phi = np.concatenate((phi, p2))
        mag = np.concatenate((mag, m2))
        K *= 2
        i += 1
    return cos_coefficients(phi, abs_values(phi), width, a), err, K


@njit(cache=True)
def _clamp01(x):
    """x clamped to [0, 1], NaN kept (as np.minimum(np.maximum(x, 0), 1))."""
    if x != x:
        return x
    return min(max(x, 0.0), 1.0)


@njit(cache=True, error_model="numpy", inline="always")
def hermite_cell_inverse(q, y0, dy, d0, d1):
    """The cell fraction t in [0, 1] where a cdf's cubic Hermite cell (values y0 and y0 + dy,
    slopes d0 and d1 per cell width) reaches q: a linear start, 3 Newton steps clamped to the
    cell; a flat cell (zero density, NaN step) gives its midpoint. IEEE division
    (``error_model``) as numpy's. Shared by ``CosDist`` and the pixel batch's tables."""
    c2 = 3 * dy - 2 * d0 - d1
    c3 = d0 + d1 - 2 * dy
    t = _clamp01((q - y0) / dy)
    for _ in range(3):
        H = y0 + t * (d0 + t * (c2 + t * c3))
        dH = d0 + t * (2 * c2 + 3 * t * c3)
        t = _clamp01(t - (H - q) / dH)
    if not math.isfinite(t):
        t = 0.5
    return t


@njit(cache=True, error_model="numpy")
def cubic_quantile(q, xg, F, f, h):
    """Invert the cdf's cubic Hermite cells (``CosDist``): the bracketing cell by bisection,
    then :func:`hermite_cell_inverse` on it."""
    out = np.empty(q.size)
    n = F.size
    for m in range(q.size):
        qm = q[m]
        i = min(max(np.searchsorted(F, qm), 1), n - 1) - 1
        t = hermite_cell_inverse(qm, F[i], F[i + 1] - F[i], f[i] * h, f[i + 1] * h)
        out[m] = xg[i] + t * h
    return out


@njit(cache=True)
def cubic_density_nodes(xg, F, f, h, i0, i1, u, v, gl_x, gl_w):
    """Gauss-Legendre nodes and weights of the density of the cdf's cubic Hermite cells i0..i1-1
    (``CosDist.density_nodes``), each cell cut to [u, v]: (nodes, weights), len(gl_x) per cell."""
    ng = gl_x.size
    y = np.empty((i1 - i0) * ng)
    w = np.empty((i1 - i0) * ng)
    for i in range(i0, i1):
        left = max(xg[i], u)
        right = min(xg[i + 1], v)
        d0 = f[i] * h
        d1 = f[i + 1] * h
        dy = F[i + 1] - F[i]
        c2 = 3 * dy - 2 * d0 - d1
        c3 = d0 + d1 - 2 * dy
        half = 0.5 * (right - left)
        mid = 0.5 * (left + right)
        for g in range(ng):
            m = (i - i0) * ng + g
            y[m] = mid + half * gl_x[g]
            t = (y[m] - xg[i]) / h
            w[m] = half * gl_w[g] * ((d0 + t * (2 * c2 + 3 * c3 * t)) / h)
    return y, w


@njit(cache=True)
def cubic_cdf(x, a, b, F, f, h):
    """The COS table's cdf at a scalar x (``CosDist.cdf``'s scalar rule, operation by operation:
    NaN for NaN, 0 at or below a, 1 at or above b, else the bracketing cubic Hermite cell clamped
    to [0, 1])."""
    if x != x:
        return math.nan
    if x <= a:
        return 0.0
    if x >= b:
        return 1.0
    pos = (x - a) / h
    i = min(max(int(math.floor(pos)), 0), F.shape[0] - 2)
    t = pos - i
    t2 = t * t
    t3 = t2 * t
    v = ((2 * t3 - 3 * t2 + 1) * F[i] + (t3 - 2 * t2 + t) * h * f[i]
         + (-2 * t3 + 3 * t2) * F[i + 1] + (t3 - t2) * h * f[i + 1])
    return _py_min(_py_max(v, 0.0), 1.0)


@njit(cache=True)
def _py_max(x, y):
    """Python's max(x, y) on floats: x unless y > x."""
    return y if y > x else x


@njit(cache=True)
def _py_min(x, y):
    """Python's min(x, y) on floats: x unless y < x."""
    return y if y < x else x


@njit(cache=True, error_model="numpy")
def clipped_cubic_mode(xg, F, f, h, a, b, lo, hi, mass_lo, mass_hi, std, plateau_rel):
    """``ClippedDist.mode`` of a COS law's clip (its rule, operation by operation): the base's
    :func:`mode_on_grid` clamped to [lo, hi]; an atom is the mode when it holds more mass than
    a 0.1-std bin around it (the bin's mass from :func:`cubic_cdf`)."""
    m = mode_on_grid(xg, f, plateau_rel)
    m = _py_min(_py_max(m, lo), hi)
    width = 0.1 * _py_max(std, 1e-300)
    best = m
    best_mass = cubic_cdf(m + width / 2, a, b, F, f, h) - cubic_cdf(m - width / 2, a, b, F, f, h)
    if mass_lo > best_mass:
        best, best_mass = lo, mass_lo
    if mass_hi > best_mass:
        best, best_mass = hi, mass_hi
    return best


@njit(cache=True)
def clipped_cubic_nodes(xg, F, f, h, a, b, lo, hi, mass_lo, mass_hi, gl_x, gl_w):
    """A COS law's clip to [lo, hi] as quadrature nodes: ``CosDist.density_nodes(lo, hi)`` (its
    cells, :func:`cubic_density_nodes`) and the atoms (:func:`atoms_and_nodes`) in one call."""
    u = _py_max(lo, a)
    v = _py_min(hi, b)
    if not v > u:
        return atoms_and_nodes(np.zeros(0), np.zeros(0), lo, hi, mass_lo, mass_hi)
    i0 = min(int((u - a) / h), F.size - 2)
    i1 = min(max(int(math.ceil((v - a) / h)), i0 + 1), F.size - 1)
    x, w = cubic_density_nodes(xg, F, f, h, i0, i1, u, v, gl_x, gl_w)
    return atoms_and_nodes(x, w, lo, hi, mass_lo, mass_hi)


@njit(cache=True)
def cos_table_input(Fk, L, M):
    """The real FFT input (length 2M) of ``cos._dct1_dst1`` for the COS table (``CosDist._table``):
    X = 0.5 Fk (zero-padded to M + 1) evenly extended, plus S_k = 0.5 Fk_k L / (k pi) (k = 1..K-1,
    zero-padded to M - 1) oddly -- the same operations as the numpy code's arrays, in one pass."""
    K = Fk.size
    z = np.zeros(2 * M)
    z[0] = 0.5 * Fk[0]
    for j in range(1, M):
        x = 0.5 * Fk[j] if j < K else 0.0
        s = 0.5 * Fk[j] * L / (float(j) * math.pi) if j < K else 0.0
        z[j] = x + s
        z[2 * M - j] = x - s
    z[M] = 0.5 * Fk[M] if M < K else 0.0
    return z


@njit(cache=True)
def cos_table_output(y, Fk0, a, b, M, L):
    """The COS table from the real FFT ``y`` of :func:`cos_table_input`: grid x (last point b),
    cdf F (the integrated series clamped to [0, 1], running maximum; NaN propagates as in
    np.maximum) and density f (the DCT part)."""
    x = np.empty(M + 1)
    F = np.empty(M + 1)
    f = np.empty(M + 1)
    step = L / M
    for j in range(M + 1):
        x[j] = a + step * float(j)
        f[j] = y[j].real
    x[M] = b
    F[0] = 0.0
    F[M] = 1.0
    c = 0.5 * Fk0
    for j in range(1, M):
        F[j] = c * (x[j] - a) + (-y[j].imag)
    run = _clamp01(F[0])
    F[0] = run
    for j in range(1, M + 1):
        v = _clamp01(F[j])
        if run != run or v != v:
            run = math.nan
        elif v > run:
            run = v
        F[j] = run
    return x, F, f


@njit(cache=True, error_model="numpy")
def mode_on_grid(x, f, plateau_rel):
    """``result.mode_on_grid`` (its rule, operation by operation): the argmax (the first NaN if
    any, as np.argmax), the run of cells around it within ``plateau_rel`` of the maximum, its
    centre between the level's linear crossings, or for a one-cell run the parabola's vertex.
    One pass instead of ~10 numpy calls on the table; IEEE division (``error_model``) as numpy's."""
    n = f.size
    i = 0
    for k in range(n):
        if f[k] != f[k]:
            i = k
            break
        if f[k] > f[i]:
            i = k
    top = f[i]
    if not top > 0.0:
        return x[i]
    level = (1.0 - plateau_rel) * top
    lo = i
    while lo > 0 and f[lo - 1] >= level:
        lo -= 1
    hi = i
    while hi < n - 1 and f[hi + 1] >= level:
        hi += 1
    h = x[1] - x[0]
    if lo == hi:
        if 0 < i < n - 1:
            y0, y1, y2 = f[i - 1], f[i], f[i + 1]
            den = y0 - 2 * y1 + y2
            off = 0.5 * (y0 - y2) / den if den != 0 else 0.0
            return x[i] + off * h
        return x[i]
    left = x[lo] - (h * (f[lo] - level) / (f[lo] - f[lo - 1]) if lo > 0 else 0.0)
    right = x[hi] + (h * (f[hi] - level) / (f[hi] - f[hi + 1]) if hi < n - 1 else 0.0)
    return 0.5 * (left + right)


@njit(cache=True)
def used_terms(a, var):
    """(positions j with a[j] != 0 and var[j] > 0, a there): a form's terms on live sources
    (``affine_law._terms_at``; as np.flatnonzero(a) then the variance test, in one pass)."""
    n = 0
    for j in range(a.size):
        if a[j] != 0 and var[j] > 0:
            n += 1
    pos = np.empty(n, dtype=np.int64)
    coef = np.empty(n)
    i = 0
    for j in range(a.size):
        if a[j] != 0 and var[j] > 0:
            pos[i] = j
            coef[i] = a[j]
            i += 1
    return pos, coef


@njit(cache=True)
def dense_terms(a, var, kind, k3, k4, slo, shi, is_gauss, is_subgauss):
    """A form's live terms in the registry's dense range and what its law needs from them, in one
    pass (``affine_law.affine_distribution``): (positions, coefficients, kinds, k3 and k4 there,
    :func:`kind_flags`, :func:`coefficient_powers`, :func:`support_sums` when no term is
    Gaussian); the columns are the registry's dense arrays at the form's positions. The same
    selection and sums as :func:`used_terms` and the per-column lookups, so the same bits."""
    pos, coef = used_terms(a, var)
    n = pos.size
    kinds = np.empty(n, dtype=np.int8)
    k3s = np.empty(n)
    k4s = np.empty(n)
    for i in range(n):
        j = pos[i]
        kinds[i] = kind[j]
        k3s[i] = k3[j]
        k4s[i] = k4[j]
    all_g, any_g, all_sub = kind_flags(kinds, is_gauss, is_subgauss)
    k2, a3, a4 = coefficient_powers(coef)
    finite, low, high = False, -math.inf, math.inf
    if not any_g:
        lo = np.empty(n)
        hi = np.empty(n)
        for i in range(n):
            lo[i] = slo[pos[i]]
            hi[i] = shi[pos[i]]
        finite, low, high = support_sums(coef, lo, hi)
    return pos, coef, kinds, k3s, k4s, (all_g, any_g, all_sub), k2, a3, a4, (finite, low, high)


@njit(cache=True)
def used_abs(a, err):
    """(|a_j|, err_j) over the j with a_j != 0, one pass (``value.UncertainValue.error_estimate``
    dots them)."""
    n = 0
    for j in range(a.size):
        if a[j] != 0.0:
            n += 1
    x = np.empty(n)
    y = np.empty(n)
    i = 0
    for j in range(a.size):
        if a[j] != 0.0:
            x[i] = abs(a[j])
            y[i] = err[j]
            i += 1
    return x, y


@njit(cache=True)
def coefficient_powers(coef):
    """(sum a^2 in numpy's order, a^3 = a^2 a, a^4 = a^2 a^2) of a form's coefficients, as
    ``affine_law._cumulants`` computes them (its k3, k4 then dot these with the sources')."""
    n = coef.size
    a2 = np.empty(n)
    a3 = np.empty(n)
    a4 = np.empty(n)
    for j in range(n):
        q = coef[j] * coef[j]
        a2[j] = q
        a3[j] = q * coef[j]
        a4[j] = q * q
    return np_sum(a2), a3, a4


@njit(cache=True)
def support_sums(coef, lo, hi):
    """(all bounds finite, sum_j min(a_j lo_j, a_j hi_j), sum_j max(...)) as ``affine_law._support``
    sums them (np.where on the coefficient's sign, then numpy's pairwise sum: the same bits)."""
    n = coef.size
    for j in range(n):
        if not (math.isfinite(lo[j]) and math.isfinite(hi[j])):
            return False, -math.inf, math.inf
    low = np.empty(n)
    high = np.empty(n)
    for j in range(n):
        if coef[j] > 0:
            low[j] = coef[j] * lo[j]
            high[j] = coef[j] * hi[j]
        else:
            low[j] = coef[j] * hi[j]
            high[j] = coef[j] * lo[j]
    return True, np_sum(low), np_sum(high)


@njit(cache=True)
def atoms_and_nodes(x, w, lo, hi, mass_lo, mass_hi):
    """A clipped law's quadrature (``result.ClippedDist``): the continuous part's nodes ``x, w`` and
    the atoms (lo, mass_lo), (hi, mass_hi), the points with a finite node and positive weight,
    weights divided by their (numpy-order) sum."""
    n = x.size
    xs = np.empty(n + 2)
    ws = np.empty(n + 2)
    xs[:n] = x
    ws[:n] = w
    xs[n] = lo
    xs[n + 1] = hi
    ws[n] = mass_lo
    ws[n + 1] = mass_hi
    m = 0
    for j in range(n + 2):
        if math.isfinite(xs[j]) and ws[j] > 0:
            xs[m] = xs[j]
            ws[m] = ws[j]
            m += 1
    xs = xs[:m].copy()
    ws = ws[:m].copy()
    total = np_sum(ws)
    for j in range(m):
        ws[j] = ws[j] / total
    return xs, ws


@njit(cache=True)
def central_powers(x, m):
    """((x - m)^2, (x - m)^3, (x - m)^4) as numpy computes them from d = x - m: d2 = d d,
    d2 d, d2 d2 (``result._moments_from_nodes``)."""
    n = x.size
    d2 = np.empty(n)
    d3 = np.empty(n)
    d4 = np.empty(n)
    for j in range(n):
        d = x[j] - m
        q = d * d
        d2[j] = q
        d3[j] = q * d
        d4[j] = q * q
    return d2, d3, d4


@njit(cache=True)
def _ndtr(a):
    """Phi(a) as scipy.special.ndtr computes it (cephes: erf near 0, erfc in the tails)."""
    x = a * 0.7071067811865476
    z = abs(x)
    if z < 0.7071067811865476:
        return 0.5 + 0.5 * math.erf(x)
    y = 0.5 * math.erfc(z)
    return 1.0 - y if x > 0 else y


@njit(cache=True)
def _split_excess(m, s, inv_s, e1):
    """(z, Phi(z), phi(z), f1, corr1) at m = y - t: f1 = E (m + sZ)_+ for Z standard normal and
    corr1 its Edgeworth correction phi(z) (e1[0] z + e1[1] (z^2 - 1) + e1[2] ((z^2 - 6) z^2 + 3)),
    z = m / s (:func:`split_tail_window`'s summand and :func:`conditional_excess`'s node value)."""
    z = m * inv_s
    q = _ndtr(z)
    ph = math.exp(-0.5 * z * z) * (1.0 / 2.5066282746310002)
    z2 = z * z
    return z, q, ph, s * ph + m * q, ph * (e1[0] * z + e1[1] * (z2 - 1.0) + e1[2] * ((z2 - 6.0) * z2 + 3.0))


@njit(cache=True)
def split_tail_window(w, xw, y, i0, i1, t, s, e1, e2):
    """The window sums of ``clip._split_tail`` over the dominant source's nodes i0..i1-1:
    (sum f1 w, sum f2 w, sum f1 x w, sum |corr1| w) with m = y - t, z = m / s, f1 = E (m + sZ)_+
    and f2 = E (m + sZ)_+^2 (Z standard normal) plus their Edgeworth corrections
    corr1 = phi(z) (e1[0] z + e1[1] (z^2 - 1) + e1[2] ((z^2 - 6) z^2 + 3)) and
    corr2 = phi(z) (e2[0] + e2[1] z + e2[2] (z^2 - 3) z) (the coefficients from k3, k4 and s,
    computed by the caller). One pass instead of ~25 numpy calls on the window's few hundred
    nodes; sums in order (not BLAS's), erfc / exp from libm: the sums agree to rounding."""
    inv_s = 1.0 / s
    a1 = a2 = a3 = a4 = 0.0
    for i in range(i0, i1):
        m = y[i] - t
        z, q, ph, f1, corr1 = _split_excess(m, s, inv_s, e1)
        f2 = (m * m + s * s) * q + (m * s) * ph
        corr2 = ph * (e2[0] + e2[1] * z + e2[2] * (z * z - 3.0) * z)
        f1 = f1 + corr1
        f2 = f2 + corr2
        a1 += f1 * w[i]
        a2 += f2 * w[i]
        a3 += f1 * xw[i]
        a4 += abs(corr1) * w[i]
    return a1, a2, a3, a4


@njit(cache=True)
def cos_law_closed(kinds, coef, c, k1, k2, k4, tolerance, slo, shi, is_gauss, sqrt3, switch, series_x, series_c,
                   lap, tgroups, bgroups, start_k, start_kpi, k_max):
    """``affine_law._cos`` for a form of Gaussian and uniform terms only, in one call: its terms
    (:func:`split_terms`), interval (:func:`cos_interval`) and loop (:func:`cos_loop_closed`):
    (a, b, width, Fk, err, K) for the form c + sum coef_j Z_j of cumulants k1, k2, k4."""
    s2, w, w2cum, logw_tail = split_terms(kinds, coef, is_gauss, sqrt3)[:4]
    a, b, width, target, skip = cos_interval(k1, k2, k4, tolerance, w, True, slo, shi)
    Fk, err, K = cos_loop_closed(c, s2, w, w2cum, logw_tail, width, a, target, skip, switch, series_x, series_c,
                                 lap, tgroups, bgroups, start_k, start_kpi, k_max)
    return a, b, width, Fk, err, K


#: rotations between two restarts from sincos in :func:`pairs_phi`: each complex product rounds
#: by ~1.1e-16 relative, so a run drifts by < 3e-14, while a restart costs as much as ~60
#: rotations (measured: every 64 steps the restarts were half the kernel)
_ROTATION_RUN = 256
# pi/2 in three parts (Cody-Waite): the first of 33 bits, so q * _PIO2_1 is exact for |q| < 2^20
_PIO2_1 = float.fromhex("0x1.921fb544p+0")
_PIO2_2 = float.fromhex("0x1.0b4611a626331p-34")
_PIO2_3 = float.fromhex("0x1.3198a2e037073p-69")
#: the arguments :func:`_sincos` is accurate for (|q| < 2^20 with room to spare)
SINCOS_REACH = 1e5
# Cephes' sin / cos polynomials on [-pi/4, pi/4]
_SIN_P = (1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
          -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1)
_COS_P = (-1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
          2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2)


@njit(cache=True, inline="always")
def _sincos(x):
    """(cos x, sin x) for |x| <= SINCOS_REACH, within 2.3e-16 of libm's (measured on 10^6 points;
    ``tests/test_core_derived.py``). Hand-written because numba has no vector libm here (no SVML):
    this one is branch-free, so the node loops of :func:`pairs_phi` vectorise over it (measured
    ~1.5x the kernel against scalar math.cos / math.sin)."""
    q = math.floor(x * 0.6366197723675814 + 0.5)
    r = ((x - q * _PIO2_1) - q * _PIO2_2) - q * _PIO2_3
    z = r * r
    s = r + r * z * (((((_SIN_P[0] * z + _SIN_P[1]) * z + _SIN_P[2]) * z + _SIN_P[3]) * z + _SIN_P[4]) * z
                     + _SIN_P[5])
    c = 1.0 - 0.5 * z + z * z * (((((_COS_P[0] * z + _COS_P[1]) * z + _COS_P[2]) * z + _COS_P[3]) * z
                                   + _COS_P[4]) * z + _COS_P[5])
    qi = np.int64(q) & 3
    odd = (qi & 1) == 1
    sn = c if odd else s
    cs = s if odd else c
    sn = -sn if qi >= 2 else sn
    cs = -cs if (qi == 1 or qi == 2) else cs
    return cs, sn


@njit(cache=True)
def sincos_values(x):
    """:func:`_sincos` at every x (for the tests)."""
    c, s = np.empty(x.size), np.empty(x.size)
    for i in range(x.size):
        c[i], s[i] = _sincos(x[i])
    return c, s


@njit(cache=True, fastmath={"reassoc", "contract"})
def pairs_phi(out, t, dt, a1, B, first, X, W, Mrows, cells, inv_ds, m_cells, s_max, with_table):
    """out[i] *= prod_p [phi_Z(a1_p t_i) + sum_n w_n exp(i t_i a1_p x_n) (exp(i t_i M_pn) - 1)] over
    the pairs p of a base source and its derived terms (``sources.PairFactors``): the base's cf
    from its table's cells (0 beyond ``s_max``; none when not ``with_table``) plus the node
    quadrature of the correction over pair p's nodes ``first[p]:first[p + 1]`` of ``X`` / ``W``,
    where M_pn = sum_r B[p, r] Mrows[r, n] (the pair's derived terms' excess on the nodes).
    With ``dt`` > 0 the t are ascending integer multiples of it (a COS chunk): from one t to the
    next every phase advances by a rotation, re-started from sincos every _ROTATION_RUN steps and
    at every gap so that rounding cannot accumulate. (fastmath's reassociation lets the node sums
    vectorise: they move by rounding with the machine's vector width, nothing else reads their
    bits.)"""
    nt, npairs, nr = t.size, a1.size, Mrows.shape[0]
    rotate = np.zeros(nt, dtype=np.bool_)
    prev = -2.0
    run = _ROTATION_RUN
    t_max = 0.0
    for i in range(nt):
        k = t[i] / dt if dt > 0.0 else 0.0
        rotate[i] = dt > 0.0 and abs(k - prev - 1.0) < 1e-6 and run < _ROTATION_RUN
        run = run + 1 if rotate[i] else 0
        prev = k
        t_max = max(t_max, abs(t[i]))
    # pair by pair over every t, on the pair's own arrays from 0: its state (a few kB) stays in L1
    # through the frequencies and the node loops vectorise (measured 2x against one state array
    # indexed from each pair's start). Each node twice: the phase a1 x_n with weight -w_n and
    # a1 x_n + M_pn with +w_n.
    for p in range(npairs):
        lo, hi = first[p], first[p + 1]
        h = hi - lo
        m = 2 * h
        P, Wp = np.empty(m), np.empty(m)
        for n in range(h):
            theta = a1[p] * X[lo + n]
            mu = 0.0
            for r in range(nr):
                mu += B[p, r] * Mrows[r, lo + n]
            P[n], P[h + n] = theta, theta + mu
            Wp[n], Wp[h + n] = -W[lo + n], W[lo + n]
        zr, zi, rr, ri = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
        reach = 0.0
        for n in range(m):
            reach = max(reach, abs(P[n]))
        libm = reach * t_max > SINCOS_REACH
        if dt > 0.0:
            for n in range(m):
                rr[n], ri[n] = _sincos(dt * P[n]) if not libm else (math.cos(dt * P[n]), math.sin(dt * P[n]))
        for i in range(nt):
            ti = t[i]
            re = im = 0.0
            if rotate[i]:
                for n in range(m):
                    a = zr[n]
                    b = zi[n]
                    c = a * rr[n] - b * ri[n]
                    d = a * ri[n] + b * rr[n]
                    zr[n] = c
                    zi[n] = d
                    re += Wp[n] * c
                    im += Wp[n] * d
            elif not libm:
                for n in range(m):
                    c, d = _sincos(ti * P[n])
                    zr[n] = c
                    zi[n] = d
                    re += Wp[n] * c
                    im += Wp[n] * d
            else:                     # (phases beyond _sincos's reach)
                for n in range(m):
                    c = math.cos(ti * P[n])
                    d = math.sin(ti * P[n])
                    zr[n] = c
                    zi[n] = d
                    re += Wp[n] * c
                    im += Wp[n] * d
            if with_table:
                s = a1[p] * ti
                if abs(s) <= s_max:
                    tr, tim = _cell_value(cells, abs(s), inv_ds, m_cells)
                    re += tr
                    im += tim if s >= 0.0 else -tim
            o = out[i]
            out[i] = complex(o.real * re - o.imag * im, o.real * im + o.imag * re)


@njit(cache=True)
def conditional_excess(x, w, y, i0, i1, t, s, e1, floor, min_weight):
    """E[U_t | Z_j = x] on the dominant source's nodes (``clip._split_conditional_excess``: the
    summands of :func:`split_tail_window`'s first sum, node by node; 0 below the window, y - t
    above it), in the representation non-zero on fewer nodes of weight >= ``min_weight``: itself
    or minus (y - t) (they differ by a linear function of Z_j). Values below ``floor`` times the
    largest are 0. Returns (M, E M, E[Z_j M], True when the second representation was taken)."""
    n = y.size
    m = np.zeros(n)
    inv_s = 1.0 / s
    for i in range(i0, i1):
        f1, corr1 = _split_excess(y[i] - t, s, inv_s, e1)[3:]
        m[i] = f1 + corr1
    for i in range(i1, n):
        m[i] = y[i] - t
    low = np.empty(n)
    top = top_low = 0.0
    for i in range(n):
        low[i] = m[i] - (y[i] - t)
        top = max(top, abs(m[i]))
        top_low = max(top_low, abs(low[i]))
    count = count_low = 0
    for i in range(n):
        if abs(m[i]) <= floor * top:
            m[i] = 0.0
        if abs(low[i]) <= floor * top_low:
            low[i] = 0.0
        if w[i] >= min_weight:
            count += m[i] != 0.0
            count_low += low[i] != 0.0
    flip = count_low < count
    M = low if flip else m
    e0 = e1_ = 0.0
    for i in range(n):
        e0 += w[i] * M[i]
        e1_ += w[i] * x[i] * M[i]
    return M, e0, e1_, flip


@njit(cache=True)
def derived_terms(M, const, lin, x, w, min_weight):
    """A derived source's values and moments on its base's nodes (``sources.DerivedSource``): g =
    M - const - lin x, E g^3, E g^4 - 3, the nodes where M is non-zero of weight >= ``min_weight``
    and the weight of those below it -- one pass instead of ~10 numpy calls (~20 us a source, 400
    sources an analysis)."""
    n = M.size
    g = np.empty(n)
    keep = np.empty(n, dtype=np.int64)
    nk = 0
    k3 = k4 = dropped = 0.0
    for i in range(n):
        gi = M[i] - const - lin * x[i]
        g[i] = gi
        g2 = gi * gi
        k3 += g2 * gi * w[i]
        k4 += g2 * g2 * w[i]
        if M[i] != 0.0:
            if w[i] >= min_weight:
                keep[nk] = i
                nk += 1
            else:
                dropped += w[i]
    return g, k3, k4 - 3.0, keep[:nk].copy(), dropped
