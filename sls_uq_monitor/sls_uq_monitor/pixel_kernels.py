"""Compiled loops of the all-pixel exact evaluator (``pixel_batch``).

Hand-written (numba) because numpy cannot fuse them. The conditioned mixture's characteristic
function at ~1024 frequencies x 4 strata x 768 pixels is ~3e6 complex values, each a Gaussian
factor, two sincs and a phase: as whole-array numpy passes that was ~10 (rows x terms)
temporaries per stratum (memory traffic: ~250 ms of the ~450 ms batch), and a transcendental call
per value costs ~20 ns on this machine. :func:`mixture_cf` walks each row's terms in blocks of
``BLOCK``: a block's values are block-start values times per-row tables of the offsets (angle
addition for the cosines / sines, exp(-alpha (kb + l)^2) = exp(-alpha kb^2) exp(-alpha l^2)
exp(-2 alpha kb l) for the Gaussian factor), the tables (by steps of 1, then of ``STRIDE``) and
the block starts by rotations / ratios from exact values -- rounding <= ~1e-14 absolute against
direct np.exp / np.sin / np.cos (tests/test_mlx90640_batch.py), far below what the numbers it
feeds resolve. The others
fuse a row's passes into one loop without (rows x n) temporaries: the cdf table and quantile
inversion (:func:`table_quantiles`, one merge pass per row), the real FFT's input
(:func:`table_input`), the series' trim (:func:`series_trim`), the product rule's nodes, g
at them and the moments (:func:`rule_linearise`), the product's moments (:func:`product_moments`),
the stacked rows' columns (:func:`shared_column_layout`), the table bound's sums
(:func:`derivative_square_sums`) and the fewer-node rule's bound (:func:`rule_nodes_needed`). Sums run in
order (no fastmath: no reassociation), so results move from the numpy passes' by rounding only
(batch vs per-pixel path: still <= ~1e-12 relative). No parallel (the cores are shared).
Imported only by ``pixel_batch`` (numba's import and first call from its cache take ~1 s).
"""
from __future__ import annotations

import math

import numpy as np

# (inlined at compile time: kernel_cache's hash over both files keeps the cache in step with it)
from .core.cf_kernels import hermite_cell_inverse
from .kernel_cache import njit

#: terms per block: within a block the values are a block-start value times a table over the
#: block's offsets (angle addition; exp(-alpha (kb + l)^2) = exp(-alpha kb^2) exp(-alpha l^2)
#: exp(-2 alpha kb l)), a loop without a recurrence, so the compiler vectorises it
BLOCK = 64
#: the offsets' tables' second step (:func:`mixture_cf`)
STRIDE = 8


@njit(cache=True, error_model="numpy", inline="always")
def _block_two_uniforms(A, L, P, T, it, C, S, x, cl, sl, re, im, o, first):
    """One block of :func:`mixture_cf` for a component of two uniform terms (angles 1, 2) and the
    phase (angle 0), its passes fused into one: buf = A L P, times each sinc, added to re / im,
    P stepped -- the same operations in the same order (bit for bit the generic passes'), without
    the block buffer's loads and stores. ``first``: the block of k = 0 (sinc(0) = 1)."""
    c1, s1, x1 = C[1], S[1], x[1]
    c2, s2, x2 = C[2], S[2], x[2]
    c0, s0 = C[0], S[0]
    cl0, sl0, cl1, sl1, cl2, sl2 = cl[0], sl[0], cl[1], sl[1], cl[2], sl[2]
    ito = it[o:o + BLOCK]
    reo = re[o:o + BLOCK]
    imo = im[o:o + BLOCK]
    m0 = 0
    if first:                    # (k = 0: sinc(0) = 1)
        reo[0] += A * (c0 * cl0[0] - s0 * sl0[0])
        imo[0] += A * (s0 * cl0[0] + c0 * sl0[0])
        m0 = 1
    for m in range(m0, BLOCK):
        v = A * L[m] * P[m]
        v *= (s1 * cl1[m] + c1 * sl1[m]) * (ito[m] * x1)
        v *= (s2 * cl2[m] + c2 * sl2[m]) * (ito[m] * x2)
        reo[m] += v * (c0 * cl0[m] - s0 * sl0[m])
        imo[m] += v * (s0 * cl0[m] + c0 * sl0[m])
    for m in range(BLOCK):
        P[m] *= T[m]


@njit(cache=True, error_model="numpy")
def mixture_cf(w, theta_c, W, s2, pw, k0, k1, skip, re_phi, mag):
    """phi[r, k - k0] = sum_j w[j] exp(-s2[j, r] t^2 / 2) prod_i sinc(W[j, r, i] t) exp(i k theta_c[j, r])
    with t = k pw[r], for k0 <= k < k1 (the mixture's cf times exp(-i t a): theta_c = (c_j - a) pw):
    its real part into ``re_phi`` (all the COS coefficients use) and mag = |phi|. sinc(0) = 1; a
    zero half-width W is no term. Returns how many values at k > 0 have mag <= skip[r] (the skip
    rule's candidates: none, the usual case, spares its whole-array pass). (No complex output: its
    imaginary half was 1/3 of the bytes written and read again by the trim.)"""
    J, R, nu = W.shape
    n = k1 - k0
    B = BLOCK
    nb = -(-n // BLOCK) * BLOCK      # (whole blocks: a constant trip count, the compiler vectorises)
    re = np.empty(nb)
    im = np.empty(nb)
    buf = np.empty(B)
    L = np.empty(B)          # exp(-alpha l^2)
    T = np.empty(B)          # exp(-2 alpha B l): P's step from block to block
    P = np.empty(B)          # exp(-2 alpha kb l)
    cl = np.empty((nu + 1, B))
    sl = np.empty((nu + 1, B))
    th = np.empty(nu + 1)
    C = np.empty(nu + 1)
    S = np.empty(nu + 1)
    RC = np.empty(nu + 1)
    RS = np.empty(nu + 1)
    x = np.empty(nu + 1)
    it = np.empty(nb)        # 1 / t at the row's terms: one division per term, not one per sinc
    low = 0
    for r in range(R):
        p = pw[r]
        re[:] = 0.0
        im[:] = 0.0
        for m in range(nb):
            it[m] = 1.0 / ((k0 + m) * p)
        for j in range(J):
            wj = w[j]
            alpha = 0.5 * s2[j, r] * p * p
            ratio = math.exp(-alpha)
            q = math.exp(-2.0 * alpha)
            t1 = math.exp(-2.0 * alpha * B)
            p1 = math.exp(-2.0 * alpha * k0)
            # the angles: 0 the phase, 1.. the uniforms' (those of a non-zero half-width)
            na = 1
            th[0] = theta_c[j, r]
            for i in range(nu):
                if W[j, r, i] != 0.0:
                    x[na] = 1.0 / W[j, r, i]
                    th[na] = W[j, r, i] * p
                    na += 1
            # the offsets' tables: L[l] = exp(-alpha l^2) by ratios; T, P the powers and cl, sl the
            # angles' rotations (cos, sin of l theta) by steps of 1 up to STRIDE, then of STRIDE from
            # those (error ~l / STRIDE + STRIDE ulp): a chain of 64 dependent steps per table cost ~1/4
            # of the kernel, steps STRIDE apart are independent (the compiler vectorises them)
            L[0] = 1.0
            for m in range(1, B):
                L[m] = L[m - 1] * ratio
                ratio *= q
            T[0] = 1.0
            P[0] = 1.0
            for m in range(1, STRIDE + 1):
                T[m] = T[m - 1] * t1
                P[m] = P[m - 1] * p1
            tD, pD = T[STRIDE], P[STRIDE]
            for m in range(STRIDE + 1, B):
                T[m] = T[m - STRIDE] * tD
                P[m] = P[m - STRIDE] * pD
            for a in range(na):
                ca, sa = cl[a], sl[a]
                c1, s1 = math.cos(th[a]), math.sin(th[a])
                ca[0], sa[0] = 1.0, 0.0
                for m in range(1, STRIDE + 1):
                    ca[m] = ca[m - 1] * c1 - sa[m - 1] * s1
                    sa[m] = sa[m - 1] * c1 + ca[m - 1] * s1
                cD, sD = ca[STRIDE], sa[STRIDE]
                for m in range(STRIDE + 1, B):
                    ca[m] = ca[m - STRIDE] * cD - sa[m - STRIDE] * sD
                    sa[m] = sa[m - STRIDE] * cD + ca[m - STRIDE] * sD
            for a in range(na):
                if k0 == 0:          # (the first chunk: cos 0, sin 0 exactly, no calls)
                    C[a], S[a] = 1.0, 0.0
                else:
                    C[a], S[a] = math.cos(th[a] * k0), math.sin(th[a] * k0)
                RC[a], RS[a] = math.cos(th[a] * B), math.sin(th[a] * B)
            # the blocks' Gaussian factors exp(-alpha kb^2) by ratios (exp(-alpha (2 kb B + B^2)),
            # itself stepped by exp(-2 alpha B^2)): an exp call per block cost ~1/8 of the kernel
            A = wj * math.exp(-alpha * float(k0) * float(k0))
            G = math.exp(-alpha * (2.0 * k0 * B + B * B))
            H = math.exp(-2.0 * alpha * B * B)
            for kb in range(k0, k1, B):
                o = kb - k0
                if kb != k0:
                    A *= G
                    G *= H
                if na == 3:          # (the usual two uniforms: one fused pass, the same operations)
                    _block_two_uniforms(A, L, P, T, it, C, S, x, cl, sl, re, im, o, kb == 0)
                    for a in range(na):
                        c = C[a] * RC[a] - S[a] * RS[a]
                        S[a] = S[a] * RC[a] + C[a] * RS[a]
                        C[a] = c
                    continue
                for m in range(B):
                    buf[m] = A * L[m] * P[m]
                for a in range(1, na):
                    ca, sa, xa = C[a], S[a], x[a]
                    cla, sla = cl[a], sl[a]
                    ito = it[o:o + B]
                    for m in range(B):
                        buf[m] *= (sa * cla[m] + ca * sla[m]) * (ito[m] * xa)
                if kb == 0:
                    buf[0] = A               # (sinc(0) = 1)
                ca, sa = C[0], S[0]
                cl0, sl0 = cl[0], sl[0]
                reo, imo = re[o:o + B], im[o:o + B]
                for m in range(B):
                    reo[m] += buf[m] * (ca * cl0[m] - sa * sl0[m])
                    imo[m] += buf[m] * (sa * cl0[m] + ca * sl0[m])
                for m in range(B):
                    P[m] *= T[m]
                for a in range(na):
                    c = C[a] * RC[a] - S[a] * RS[a]
                    S[a] = S[a] * RC[a] + C[a] * RS[a]
                    C[a] = c
        sk = skip[r]
        for k in range(n):
            re_phi[r, k] = re[k]
            m = math.sqrt(re[k] * re[k] + im[k] * im[k])
            mag[r, k] = m
            if m <= sk and k0 + k > 0:
                low += 1
    return low


@njit(cache=True, error_model="numpy")
def table_quantiles(Z, q, a, h, out):
    """``CosDist``'s cdf table and quantile inversion for each row of the real FFT ``Z`` (rows x
    (m + 1), ``pixel_batch.RowLaws._table``: the density f on the grid a + j h is Re Z_j): the
    table F_j = j / m - Im Z_j (0 and 1 at the ends), clipped to [0, 1] and made monotone (its
    running maximum); per level q the cell (F_i, F_i+1] of the first F_j >= q and the cubic
    Hermite inversion on it (F and f h at both ends; ``cf_kernels.hermite_cell_inverse``, as
    ``CosDist.quantile``). Into ``out`` (rows x levels).
    One pass over each row's table with the levels in ascending order (a merge instead of a
    search; the table is never stored), up to the cell of the largest level, which records each
    level's cell; then the inversions, level by level: independent Newton iterations the CPU
    overlaps (one after another in the pass, each waited on its divisions: ~1/3 of the time)."""
    n, m1 = Z.shape
    m = m1 - 1
    order = np.argsort(q)
    nq = q.size
    grid = np.empty(m1)          # j / m (a division per cell costs more than the rest of the pass)
    for j in range(m1):
        grid[j] = j / m
    cell = np.empty(nq, dtype=np.int64)
    y0 = np.empty(nq)
    dy = np.empty(nq)
    for r in range(n):
        hr = h[r]
        k = 0
        top = 0.0                # F_0
        for j in range(1, m1):
            if k == nq:
                break
            v = min(max(grid[j] - Z[r, j].imag, 0.0), 1.0) if j < m else 1.0
            prev = top
            top = max(top, v)
            while k < nq and q[order[k]] <= top:
                cell[k] = j - 1
                y0[k] = prev
                dy[k] = top - prev
                k += 1
        for kk in range(k):
            i = cell[kk]
            t = hermite_cell_inverse(q[order[kk]], y0[kk], dy[kk], Z[r, i].real * hr, Z[r, i + 1].real * hr)
            out[r, order[kk]] = (a[r] + i * hr) + t * hr
        for kk in range(k, nq):      # (a level above 1 or NaN: none; the callers check levels)
            out[r, order[kk]] = np.nan


#: the functions :func:`rule_linearise` evaluates (``pixel_batch._RULE_FUNCTIONS``)
RECIPROCAL, FOURTH_ROOT, POWER = 0, 1, 2


@njit(cache=True, error_model="numpy")
def _rule_nodes(c, R, s, x1, xg, out, scratch):
    """One row's product-rule nodes into ``out``: out[(..(i_1 n1 + i_2) n1 ..) ng + l] =
    ((c + R_1 x1_i1) + R_2 x1_i2 ..) + s xg_l (these sums in this order; ``xg`` empty: no
    Gaussian part), stage by stage (``scratch``: 2 rows of >= n / ng values and one of >= the 1-D
    rules' sizes for the stage's products R x)."""
    nu = R.size
    stages = nu + (1 if xg.size else 0)
    out[0] = c
    scratch[0, 0] = c
    rx = scratch[2]
    n = 1
    for i in range(stages):
        rad = R[i] if i < nu else s
        x = x1 if i < nu else xg
        m = x.size
        for j in range(m):
            rx[j] = rad * x[j]
        src = scratch[i % 2]
        dst = out if i == stages - 1 else scratch[(i + 1) % 2]
        for p in range(n):
            v = src[p]
            for j in range(m):
                dst[p * m + j] = v + rx[j]
        n *= m


@njit(cache=True, error_model="numpy")
def _row_moments(g, v, w, m, guard):
    """(E g, E g (v - m), Var g centred, ok) of one row (``rule_linearise``)."""
    n = w.size
    # (4 interleaved partial sums, added pairwise at the end: the sequential sums' add latency
    # bound the loop; rounding only moves, ~1e-16 of the terms' scale)
    a0 = a1 = a2 = a3 = 0.0
    b0 = b1 = b2 = b3 = 0.0
    n4 = n - n % 4
    for i in range(0, n4, 4):
        a0 += g[i] * w[i]
        a1 += g[i + 1] * w[i + 1]
        a2 += g[i + 2] * w[i + 2]
        a3 += g[i + 3] * w[i + 3]
        b0 += (g[i] * (v[i] - m)) * w[i]
        b1 += (g[i + 1] * (v[i + 1] - m)) * w[i + 1]
        b2 += (g[i + 2] * (v[i + 2] - m)) * w[i + 2]
        b3 += (g[i + 3] * (v[i + 3] - m)) * w[i + 3]
    for i in range(n4, n):
        a0 += g[i] * w[i]
        b0 += (g[i] * (v[i] - m)) * w[i]
    sm = (a0 + a1) + (a2 + a3)
    sv = (b0 + b1) + (b2 + b3)
    if guard and not (math.isfinite(sm) and math.isfinite(sv)):
        # (a non-finite g somewhere: the sums again, one at a negligible weight counting as 0)
        sm = 0.0
        sv = 0.0
        for i in range(n):
            if not math.isfinite(g[i]):
                if w[i] > 1e-14:
                    return sm, sv, 0.0, False
                g[i] = 0.0
            sm += g[i] * w[i]
            sv += (g[i] * (v[i] - m)) * w[i]
    c0 = c1 = c2 = c3 = 0.0
    for i in range(0, n4, 4):
        d0, d1, d2, d3 = g[i] - sm, g[i + 1] - sm, g[i + 2] - sm, g[i + 3] - sm
        c0 += (d0 * d0) * w[i]
        c1 += (d1 * d1) * w[i + 1]
        c2 += (d2 * d2) * w[i + 2]
        c3 += (d3 * d3) * w[i + 3]
    for i in range(n4, n):
        d = g[i] - sm
        c0 += (d * d) * w[i]
    return sm, sv, (c0 + c1) + (c2 + c3), True


@njit(cache=True, error_model="numpy")
def rule_linearise(c, R, s, x1, xg, w, code, p, guard, eg, egv, var_g):
    """``pixel_batch._unary``'s moments by the product rule for rows of forms c + sum_u R_u U_u +
    s Z (``pixel_batch._product_rule``: half-widths R, Gaussian std s, the 1-D rules' nodes x1 /
    xg, the tensor weights w): per row its nodes (:func:`_rule_nodes`), g at them (``code``:
    RECIPROCAL 1 / v, FOURTH_ROOT sqrt(sqrt(v)), POWER v ** p), E g, E g (v - c) and the centred
    Var g = E (g - E g)^2 (centred as the core computes it) into eg, egv, var_g -- one pass per
    row in cache instead of (rows x nodes) arrays for the nodes, g and each product.
    ``guard``: a non-finite g at a node of weight <= 1e-14 counts as 0 (the core's rule for a
    function's domain edge); returns False if one has a larger weight."""
    rows = c.size
    n = w.size
    v = np.empty(n)
    g = np.empty(n)
    scratch = np.empty((3, max(n, x1.size, xg.size)))
    for r in range(rows):
        _rule_nodes(c[r], R[r], s[r], x1, xg, v, scratch)
        if code == RECIPROCAL:
            for i in range(n):
                g[i] = 1.0 / v[i]
        elif code == FOURTH_ROOT:
            for i in range(n):
                g[i] = math.sqrt(math.sqrt(v[i]))
        else:
            for i in range(n):
                g[i] = v[i] ** p
        sm, sv, ss, ok = _row_moments(g, v, w, c[r], guard)
        if not ok:
            return False
        eg[r] = sm
        egv[r] = sv
        var_g[r] = ss
    return True


@njit(cache=True, error_model="numpy")
def table_input(Fk, r, L, m, K, z):
    """The real FFT's input of ``pixel_batch.RowLaws._table`` for rows ``r`` of ``Fk``: with A_k =
    Fk_k / 2 (the density's cosine coefficients) and B_k = A_k L / (k pi) (the cdf's sine
    coefficients), z_0 = A_0, z_k = A_k + B_k and z_(2m-k) = A_k - B_k for 0 < k < K (the even
    extension of A plus the odd extension of B); z's other entries are left as they are (0)."""
    for i in range(r.size):
        row = r[i]
        s = L[i] / math.pi
        z[i, 0] = 0.5 * Fk[row, 0]
        for k in range(1, K):
            a = 0.5 * Fk[row, k]
            b = a * s / k
            z[i, k] = a + b
            z[i, 2 * m - k] = a - b


@njit(cache=True, error_model="numpy")
def series_trim(re_phi, mag, scale, K, Fk):
    """The COS coefficients of rows of cf values (rows x K, times exp(-i t a): their real parts
    ``re_phi``, their moduli ``mag``, negative where the skip rule set phi to 0) as the core trims
    them: Fk[:, k] = scale Re phi_k up to the last |phi_k| > 1e-16 |phi_0| (at least 16 terms),
    Fk[:, 0] = scale, zeros beyond; returns the counts (rows,). ``Fk`` may be ``re_phi`` (in place)."""
    rows = re_phi.shape[0]
    kt = np.empty(rows, dtype=np.int64)
    for i in range(rows):
        th = 1e-16 * abs(mag[i, 0])
        last = 1
        for k in range(K - 1, -1, -1):
            if mag[i, k] > th:
                last = k + 1
                break
        n = max(16, last)
        kt[i] = n
        Fk[i, 0] = scale[i]
        for k in range(1, K):
            Fk[i, k] = scale[i] * re_phi[i, k] if k < n else 0.0
    return kt


@njit(cache=True, error_model="numpy")
def product_moments(A, B, var, g3, k4, cx, cy, beta, mean, var_xy, res_var, const):
    """``pixel_batch._mul``'s moments of x y for rows of forms x = cx + A Z, y = cy + B Z over
    independent standardised columns (variance ``var``, third / fourth standardised cumulants
    ``g3`` / ``k4``): the exact mean, the covariances with each column (``beta``), Var(x y) and the
    residual variance Var(x y) - sum beta^2 var, by ``core.linearise._mul_uncertain``'s formulas;
    one pass per row instead of a dozen whole-array passes. A row where x or y has no coefficient
    (``const``): the exact scaling, mean cx cy and beta = cx B or cy A, as the core does."""
    rows, n = A.shape
    for i in range(rows):
        x, y = cx[i], cy[i]
        sab = 0.0
        saa = 0.0
        sbb = 0.0
        ex2y = 0.0
        exy2 = 0.0
        q4 = 0.0
        sb = 0.0
        for j in range(n):
            a, b = A[i, j], B[i, j]
            ab = a * b
            abv = ab * var[j]
            sab += abv
            saa += (a * a) * var[j]
            sbb += (b * b) * var[j]
            ex2y += ((a * a) * b) * g3[j]
            exy2 += (ab * b) * g3[j]
            q4 += ((abv * a) * b) * k4[j]
            bj = x * b + y * a + ab * g3[j]
            beta[i, j] = bj
            sb += (bj * bj) * var[j]
        xk = True
        yk = True
        for j in range(n):
            xk = xk and A[i, j] == 0.0
            yk = yk and B[i, j] == 0.0
        const[i] = xk or yk
        if xk:
            for j in range(n):
                beta[i, j] = x * B[i, j]
        elif yk:
            for j in range(n):
                beta[i, j] = y * A[i, j]
        m = x * y if (xk or yk) else x * y + sab
        ex2y2 = saa * sbb + 2 * sab * sab + q4
        second = (x * y) ** 2 + x * x * sbb + y * y * saa + ex2y2 + 4 * x * y * sab + 2 * x * exy2 + 2 * y * ex2y
        v = max(second - (x * y + sab) ** 2, 0.0)
        mean[i] = m
        var_xy[i] = v
        res_var[i] = v - sb


@njit(cache=True, error_model="numpy")
def shared_column_layout(A, real, kind, cols):
    """Whether every row of ``A`` uses (A[i, j] != 0 on a ``real`` column j) as many columns, of
    the same kinds in the same order (``pixel_batch._groups``' stacked case): then their count m
    (> 1), with each row's columns ascending in ``cols[:, :m]``, and whether all rows use row 0's
    columns; else (0, False). One pass instead of ~8 whole-array numpy passes (~5 ms a batch)."""
    rows, n = A.shape
    m = 0
    for j in range(n):
        if A[0, j] != 0.0 and real[j]:
            cols[0, m] = j
            m += 1
    if m < 2:
        return 0, False
    same = True
    for i in range(1, rows):
        c = 0
        for j in range(n):
            if A[i, j] != 0.0 and real[j]:
                if c == m or kind[j] != kind[cols[0, c]]:
                    return 0, False
                cols[i, c] = j
                same = same and j == cols[0, c]
                c += 1
        if c != m:
            return 0, False
    return m, same


@njit(cache=True, error_model="numpy")
def derivative_square_sums(Fk, s6, s8):
    """s6[i] = sum_k Fk[i, k]^2 k^6 and s8[i] = sum_k Fk[i, k]^2 k^8 (``pixel_batch.table_cells``'
    bound: by Parseval the L2 norms of the series density's third and fourth derivatives): one
    pass, no (rows x K) temporary."""
    rows, K = Fk.shape
    for i in range(rows):
        a = 0.0
        b = 0.0
        for k in range(1, K):
            fk = float(k)
            k2 = fk * fk
            t = (Fk[i, k] * Fk[i, k]) * (k2 * k2 * k2)
            a += t
            b += t * k2
        s6[i] = a
        s8[i] = b


@njit(cache=True, error_model="numpy")
def rule_nodes_needed(c, R, s, xu, zg, kappa, eps, t, most_u, most_g):
    """``pixel_batch._fewest_nodes``' bound, one pass over the rows: the least (n_u, n_g) <=
    (most_u, most_g) with nu u_max^(2 n_u) and u_g^(2 n_g) each <= the row's share, for every row
    (``xu`` / ``zg``: the core's rule's largest |node| per uniform / Gaussian term; ``t``: the
    bound's scale ``_SQ_T``, ``kappa`` the function's |g_1| c / |g(c)|); (-1, -1) where the bound
    does not apply (c <= 0, t rho > 0.5, kappa' <= 0 or a share that is not finite)."""
    rows, nu = R.shape
    sq_c = 0.0
    for n in range(2, 400):
        sq_c = max(sq_c, (n - 1) / t ** n)
    need_u = 1.0
    need_g = 1.0
    for r in range(rows):
        cr = c[r]
        if not cr > 0.0:
            return -1, -1
        amax = 0.0
        asum = 0.0
        var = s[r] * s[r]
        for i in range(nu):
            a = R[r, i] * xu / cr
            asum += a
            amax = max(amax, a)
            var += R[r, i] * R[r, i] / 3.0
        ag = s[r] * zg / cr
        rho1 = asum + ag
        rho = t * rho1
        kap = kappa - rho1 / (1.0 - rho1)
        if not (rho <= 0.5 and kap > 0.0):
            return -1, -1
        lam2 = var / (cr * cr)
        half = 0.5 * eps * lam2 * min(0.5 * kap, 2.0 * kap * kap / (2.0 * sq_c + 4.0 * rho1 / (1.0 - rho1)))
        half *= 1.0 - rho
        if not (half > 0.0 and math.isfinite(half)):
            return -1, -1
        if amax > 0.0 and nu > 0:
            u = t * amax / (1.0 - rho + t * amax)
            need_u = max(need_u, math.log(half / nu) / math.log(u))
        if ag > 0.0:
            u = t * ag / (1.0 - rho + t * ag)
            need_g = max(need_g, math.log(half) / math.log(u))
    return min(most_u, max(1, int(math.ceil(need_u / 2.0)))), min(most_g, max(1, int(math.ceil(need_g / 2.0))))
