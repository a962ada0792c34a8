"""The traced exact analysis batched over gain sets: one more array axis (no ROS).

``loop_step`` is traced once with the PID's Kp, Ki, Kd and setpoint as per-set arrays
(``traced.Param``); the replay then carries, per gain set, what the exact method's clip
linearisation reads from an affine form -- the mean, the variance (the registers' covariance
matrix, propagated exactly: every source is independent) and, for uniform noise, the coefficient
of every uniform source (for the largest terms and the fourth cumulant) -- and applies the
core's closed-form clip linearisation (``core.clip``: Gaussian, Gaussian + the largest uniform
terms exact, same skip rules, same thresholds) vectorised over the sets. Noise families without
that closed form (Laplace, logistic, mixtures, samples, or a per-run source shared by the ticks)
and sets whose forms leave it (the core would switch to quadrature) are analysed set by set with
the single traced replay, and labelled (``Batch.per_set``).

Results. ``Batch.propagation(i)`` is set i's full ``analysis.Propagation`` (the core's results:
mean/std/quantile/cdf/... at every iteration), computed on first access by the single traced
replay with that set's gains: identical to ``analysis.propagate`` of the scenario with those
gains. ``Batch.summaries`` are per-iteration arrays of shape (m, iterations) that need no result
objects (module docstring of :func:`propagate_gains`).
"""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
from scipy import special

from . import traced as _tr
from .core import clip as _clip

_SQRT3 = math.sqrt(3.0)
_SQRT2PI = math.sqrt(2.0 * math.pi)
_INF = math.inf
_FACT = tuple(float(math.factorial(i)) for i in range(12))


# -------------------------------------------------- the core's clip closed forms, vectorised -----
def _psi(z, nmax):
    """[E (Z - z)_+^n, n = 0..nmax] for arrays z (core.clip._psi)."""
    q = 0.5 * special.erfc(z * 0.7071067811865476)
    with np.errstate(under="ignore"):
        ph = np.where(z * z < 1400.0, np.exp(-0.5 * z * z) / _SQRT2PI, 0.0)
    out = [q, ph - z * q]
    for n in range(2, nmax + 1):
        out.append((n - 1) * out[n - 2] - z * out[n - 1])
    return out


def _corners(t, R, m):
    """Corner shifts and signs of m uniform half-widths R[:, :m] (core.clip._corners)."""
    den = np.prod(2.0 * R[:, :m], axis=1) if m else np.ones(t.shape)
    out = []
    for mask in range(1 << m):
        shift = t.copy()
        sign = 1.0
        for i in range(m):
            if mask >> i & 1:
                shift = shift + R[:, i]
                sign = -sign
            else:
                shift = shift - R[:, i]
        out.append((shift, sign))
    return out, den


def tail_moments(t, s, R, m):
    """(P(D > t), E(D - t)_+, E(D - t)_+^2) for D = sum_i R_i U_i + s Z, arrays over sets with m
    exact uniform terms each (core.clip._tail_moments_direct); t = +inf gives zeros."""
    t = np.asarray(t, dtype=float)
    fin = np.isfinite(t)
    tt = np.where(fin, t, 0.0)
    acc = [np.zeros(t.shape) for _ in range(3)]
    pos = s > 0.0
    ss = np.where(pos, s, 1.0)
    corners, den = _corners(tt, R, m)
    for shift, sign in corners:
        p = _psi(shift / ss, m + 2)
        y = np.maximum(-shift, 0.0)
        for k in range(3):
            n = k + m
            acc[k] = acc[k] + sign * (np.where(pos, ss ** n * p[n], y ** n) / _FACT[n])
    out = [acc[0] / den, acc[1] / den, 2.0 * acc[2] / den]
    if m == 0:   # no uniform term and s = 0: a point mass at 0
        out[0] = np.where(pos, out[0], (tt < 0.0).astype(float))
    return [np.where(fin, o, 0.0) for o in out]


def tail_prob(t, s, R, m):
    """P(D > t) alone (tail_moments' first entry, cheaper)."""
    t = np.asarray(t, dtype=float)
    pos = s > 0.0
    ss = np.where(pos, s, 1.0)
    corners, den = _corners(t, R, m)
    acc = np.zeros(t.shape)
    for shift, sign in corners:
        p = _psi(shift / ss, max(m, 1))
        y = np.maximum(-shift, 0.0)
        acc = acc + sign * (np.where(pos, ss ** m * p[m], y ** m) / _FACT[m])
    if m == 0:
        return np.where(pos, acc, (t < 0.0).astype(float))
    return acc / den


def edgeworth(t, s, R, m, k4):
    """|kappa_4 / 24 d^4/dt^4 E(D - t)_+| (core.clip._edgeworth), arrays."""
    t = np.abs(np.asarray(t, dtype=float))
    if m == 0:
        return np.zeros(t.shape)
    pos = s > 0.0
    ss = np.where(pos, s, 1.0)
    corners, den = _corners(t, R, m)
    acc = np.zeros(t.shape)
    for shift, sign in corners:
        z = shift / ss
        if m == 3:
            g = 0.5 * special.erfc(z * 0.7071067811865476)
        else:
            with np.errstate(under="ignore"):
                ph = np.where(z * z < 1400.0, np.exp(-0.5 * z * z) / _SQRT2PI, 0.0)
            g = ph / ss if m == 2 else z * ph / (ss * ss)
        acc = acc + sign * g
    return np.where(pos, k4 / 24.0 * np.abs(acc / den), 0.0)


KMAX = 5   # exact uniform terms where the core's 3 do not meet its accuracy target


def form_stats(var, au2, k=_clip.CLIP_EXACT_UNIFORMS):
    """core.clip._form_stats for forms of Gaussian and uniform sources, over sets: ``var`` (m,)
    and ``au2`` (m, n): the squared coefficients of the uniform sources (0 where none); at most
    ``k`` uniform terms exact (the core: 3). Returns (m exact terms, R (sets, KMAX), s_rest,
    bound, k4_rest)."""
    sets = var.shape[0]
    if au2.shape[1] == 0:
        z = np.zeros(sets)
        return np.zeros(sets, dtype=int), np.zeros((sets, KMAX)), np.sqrt(var), z, z
    vu = au2.sum(axis=1)
    if au2.shape[1] > k:   # the k largest, descending
        top = -np.sort(-np.partition(au2, au2.shape[1] - k, axis=1)[:, -k:], axis=1)
    else:
        top = -np.sort(-au2, axis=1)
    if top.shape[1] < k:
        top = np.concatenate((top, np.zeros((sets, k - top.shape[1]))), axis=1)
    npos = (top > 0.0).sum(axis=1)
    s4 = 1.2 * np.einsum("ij,ij->i", au2, au2)
    target = _clip.CLIP_CLOSED_REL * np.sqrt(var)
    R1 = _SQRT3 * np.sqrt(top[:, 0])
    chosen = np.zeros(sets, dtype=int)
    rest2_c = np.zeros(sets)
    bound_c = np.full(sets, _INF)
    k4_c = np.zeros(sets)
    done = npos == 0
    ex_sum = np.zeros(sets)
    ex_sq = np.zeros(sets)
    for mm in range(1, k + 1):
        ex_sum = ex_sum + top[:, mm - 1]
        ex_sq = ex_sq + top[:, mm - 1] * top[:, mm - 1]
        rest2 = np.maximum(var - ex_sum, 0.0)
        k4 = np.maximum(s4 - 1.2 * ex_sq, 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            b = np.where(k4 <= 1e-15 * s4, 0.0,
                         np.where(rest2 > 0.0, k4 / (48.0 * R1 * np.where(rest2 > 0, rest2, 1.0)), _INF))
        take = ~done & (mm <= npos) & ((b <= target) | (mm == npos))
        chosen = np.where(take, mm, chosen)
        rest2_c = np.where(take, rest2, rest2_c)
        bound_c = np.where(take, b, bound_c)
        k4_c = np.where(take, k4, k4_c)
        done = done | take
    gauss = vu <= 0.0
    chosen = np.where(gauss, 0, chosen)
    s_rest = np.where(gauss, np.sqrt(var), np.sqrt(rest2_c))
    bound = np.where(gauss, 0.0, bound_c)
    k4_c = np.where(gauss, 0.0, k4_c)
    R = np.zeros((sets, KMAX))
    R[:, :k] = _SQRT3 * np.sqrt(top) * (np.arange(k)[None, :] < chosen[:, None])
    return chosen, R, s_rest, bound, k4_c


class _Tails:
    """Tail moments of one form at several t, per group of sets with the same number of exact
    uniform terms (memo per t-key, as the core's memo serves the PID's three clips)."""

    def __init__(self, mexact, R, s_rest, k4):
        self.groups = [(mm, np.flatnonzero(mexact == mm)) for mm in range(KMAX + 1) if np.any(mexact == mm)]
        self.R, self.s, self.k4 = R, s_rest, k4
        self.memo = {}

    def moments(self, key, t):
        hit = self.memo.get(key)
        if hit is None:
            out = [np.zeros(t.shape) for _ in range(3)]
            for mm, idx in self.groups:
                r = tail_moments(t[idx], self.s[idx], self.R[idx], mm)
                for o, v in zip(out, r):
                    o[idx] = v
            hit = self.memo[key] = out
        return hit

    def prob(self, t):
        out = np.zeros(t.shape)
        for mm, idx in self.groups:
            out[idx] = tail_prob(t[idx], self.s[idx], self.R[idx], mm)
        return out

    def quantile(self, u, sd):
        """(Q_D(u), converged) per set: closed form for Gaussian groups, Newton otherwise."""
        q = np.zeros(self.s.shape)
        ok = np.ones(self.s.shape, dtype=bool)
        z = math.sqrt(2.0) * float(special.erfinv(2.0 * u - 1.0))
        for mm, idx in self.groups:
            if mm == 0:
                q[idx] = z * self.s[idx]
            else:
                q[idx], ok[idx] = quantile_closed(u, self.s[idx], self.R[idx], mm, sd[idx])
        return q, ok

    def edgeworth(self, t):
        out = np.zeros(t.shape)
        for mm, idx in self.groups:
            out[idx] = edgeworth(t[idx], self.s[idx], self.R[idx], mm, self.k4[idx])
        return out


def _key(b):
    return float(b) if np.ndim(b) == 0 else id(b)


def clip_closed(c, var, tails, bound, lo, hi):
    """The core's closed-form clip decision (``core.clip.clip_plan``'s closed branch) over sets:
    returns (eg, beta, sigma_r) of clip(v) ~ eg + beta (v - c) + sigma_r R, and for summaries
    (P(v < lo), P(v > hi), E clip(v), Var clip(v))."""
    sets = c.shape[0]
    lo_a = np.broadcast_to(np.asarray(lo, dtype=float), (sets,))
    hi_a = np.broadcast_to(np.asarray(hi, dtype=float), (sets,))
    sd = np.sqrt(var)
    tl = lo_a - c
    th = hi_a - c
    hfin, lfin = np.isfinite(th), np.isfinite(tl)
    zero = np.zeros(sets)
    # T(b - c) and T(c - b) for each finite bound b, shared by the clips of one form
    pu, eu, eu2 = tails.moments(("+", _key(hi)), np.where(hfin, th, _INF)) if hfin.any() else (zero,) * 3
    pl, el, el2 = tails.moments(("-", _key(lo)), np.where(lfin, -tl, _INF)) if lfin.any() else (zero,) * 3
    skip = _clip.CLIP_SKIP_REL * sd
    has_k4 = tails.k4 > 0.0
    if has_k4.any():
        eb = np.where(hfin, tails.edgeworth(np.where(hfin, th, 0.0)), 0.0) + \
            np.where(lfin, tails.edgeworth(np.where(lfin, -tl, 0.0)), 0.0)
        bound = np.where(has_k4, eb, bound)
    thz, tlz = np.where(hfin, th, 0.0), np.where(lfin, tl, 0.0)
    mu_ = np.where(hfin, eu2 + thz * eu, 0.0)
    ml_ = np.where(lfin, -(el2 - tlz * el), 0.0)
    eg_lin = c + el - eu
    beta = 1.0 + (ml_ - mu_) / var
    res_var = el2 + eu2 - (el - eu) ** 2 - (ml_ - mu_) ** 2 / var
    var_g = beta * beta * var + np.maximum(res_var, 0.0)
    tiny = (res_var <= (1e-13 * np.maximum(np.maximum(np.abs(eg_lin), np.sqrt(var_g)), 1e-300)) ** 2) \
        & (bound == 0.0)
    sr = np.where(tiny, 0.0, np.sqrt(np.maximum(res_var, 0.0)))
    eg = eg_lin
    # in the core's order: the identity when the clip is negligible, then all mass at lo, at hi
    ident = el + eu <= skip
    decided = ident
    for b, fin, sign, t_m in ((lo_a, lfin, "+", tlz), (hi_a, hfin, "-", -thz)):
        bk = lo if sign == "+" else hi
        if fin.any():
            other = tails.moments((sign, _key(bk)), np.where(fin, t_m, _INF))[1]
            at = ~decided & fin & (other <= skip)
            eg = np.where(at, b, eg)
            beta = np.where(at, 0.0, beta)
            sr = np.where(at, 0.0, sr)
            decided = decided | at
    eg = np.where(ident, c, eg)
    beta = np.where(ident, 1.0, beta)
    sr = np.where(ident, 0.0, sr)
    return eg, beta, sr, (pl, pu, eg_lin, var_g)


def _density(t, s, R, m):
    """Density of D = sum R_i U_i + s Z at t (the derivative of tail_moments' P(D > t))."""
    pos = s > 0.0
    ss = np.where(pos, s, 1.0)
    if m == 0:
        z = t / ss
        return np.where(pos, np.exp(-0.5 * z * z) / (_SQRT2PI * ss), 0.0)
    corners, den = _corners(t, R, m)
    acc = np.zeros(t.shape)
    n = m - 1
    for shift, sign in corners:
        p = _psi(shift / ss, max(n, 1))
        y = np.maximum(-shift, 0.0)
        g = np.where(pos, ss ** n * p[n], (y > 0.0) if n == 0 else y ** n) / _FACT[n]
        acc = acc + sign * g
    return np.maximum(acc / den, 0.0)


def quantile_closed(u, s, R, m, sd, iterations=30):
    """Quantile of D (m exact uniform terms) at probability u per set: Newton on the closed-form
    cdf, safeguarded by bisection inside [-(sum R + 9 s), sum R + 9 s], from the Gaussian start;
    stops when every set has |F(q) - u| <= 1e-12. Returns (q, converged: <= 1e-10)."""
    target = 1.0 - u
    b = R.sum(axis=1) + 9.0 * s
    a = -b
    t = np.clip(math.sqrt(2.0) * float(special.erfinv(2.0 * u - 1.0)) * sd, a, b)
    for _ in range(iterations):
        P = tail_prob(t, s, R, m)
        err = P - target
        if np.all(np.abs(err) <= 1e-12):
            break
        f = _density(t, s, R, m)
        above = err < 0.0          # t above the quantile
        b = np.where(above, t, b)
        a = np.where(above, a, t)
        newton = t + err / np.where(f > 0, f, 1.0)
        step = np.where((f > 0) & (newton >= a) & (newton <= b), newton, 0.5 * (a + b))
        t = np.where(np.abs(err) <= 1e-14, t, step)
    return t, np.abs(tail_prob(t, s, R, m) - target) <= 1e-10


# ------------------------------------------------------------------------------ the batch -----
SUMMARY_FIELDS = ("error_mean", "error_std", "p_error_within", "power_mean", "power_std",
                  "power_q025", "power_q975", "clamp_mass")


@dataclasses.dataclass
class Batch:
    """What :func:`propagate_gains` returns (see there)."""
    scenario: object
    gains: np.ndarray            # (m, 3): Kp, Ki, Kd
    setpoints: np.ndarray        # (m,)
    iterations: int
    noise: object
    summaries: dict              # name -> (m, iterations) array
    method: np.ndarray           # (m,) str: how each set's summaries were computed
    runtime_s: float
    within: float = 1.0          # degC: p_error_within = P(|E| <= within)
    _cache: dict = dataclasses.field(default_factory=dict, repr=False)

    def __len__(self):
        return self.gains.shape[0]

    def scenario_for(self, i):
        """The scenario with set i's gains (and setpoint)."""
        return _scenario_with(self.scenario, self.gains[i], self.setpoints[i])

    def propagation(self, i):
        """Set i's full exact analysis (the core's results at every iteration), made on first
        access by ``analysis.propagate`` of :meth:`scenario_for` (the traced replay)."""
        i = int(i)
        if i not in self._cache:
            from .analysis import propagate
            self._cache[i] = propagate(self.scenario_for(i), iterations=self.iterations, noise=self.noise)
        return self._cache[i]


def _scenario_with(sc, g, setpoint):
    pid = dataclasses.replace(sc.pid, kp=float(g[0]), ki=float(g[1]), kd=float(g[2]), setpoint=float(setpoint))
    return dataclasses.replace(sc, pid=pid)


def _noise_model(terms):
    """Per-term (mean, std, is_uniform) when every term of a tick's noise is one new normal or
    uniform source per tick (probed on ``analysis.noise_sources`` twice); None otherwise."""
    from .analysis import noise_sources
    from .core.sources import REGISTRY
    seen = set()
    out = None
    for _ in range(2):
        vals = noise_sources(terms)
        if len(vals) != len(terms):
            return None
        cur = []
        for v in vals:
            ids = v.source_ids() if hasattr(v, "source_ids") else ()
            if len(ids) != 1 or int(ids[0]) in seen:
                return None
            sid = int(ids[0])
            seen.add(sid)
            kind = int(REGISTRY.kind[sid])
            if kind not in (0, 1):
                return None
            _, coefs = v.coefficients()
            cur.append((v.mean(), coefs[sid], kind == 1))
        out = cur
    return out


def _validate(gains, setpoints, sc):
    g = np.asarray(gains, dtype=float)
    if g.ndim != 2 or g.shape[1] != 3 or g.shape[0] < 1:
        raise ValueError(f"gains must have shape (m, 3) (Kp, Ki, Kd), got {np.shape(gains)}")
    for j, name in enumerate(("kp", "ki", "kd")):
        col = g[:, j]
        if not np.all(np.isfinite(col)):
            raise ValueError(f"gains: pid parameter '{name}' must be finite (set {int(np.flatnonzero(~np.isfinite(col))[0])})")
        if np.any(col < 0):
            raise ValueError(f"gains: pid parameter '{name}' must be >= 0 (set {int(np.flatnonzero(col < 0)[0])})")
    sp = np.full(g.shape[0], sc.pid.setpoint) if setpoints is None else np.asarray(setpoints, dtype=float)
    if sp.shape != (g.shape[0],) or not np.all(np.isfinite(sp)):
        raise ValueError(f"setpoints must be {g.shape[0]} finite numbers, got shape {sp.shape}")
    return g, sp


def _program_arrays(prog, m):
    """A traced program's maps as arrays over sets."""
    def full(v):
        return np.broadcast_to(np.asarray(v, dtype=float), (m,))
    R, ns = prog.R, prog.n_symbols
    inputs, index, clips = [], {}, []
    for s, lin, lo, hi in prog.clips:
        if id(lin) not in index:
            if any(sym > R for sym in lin.terms):
                raise _tr.TraceError("a clip of a clip's output (not batched)")
            w = np.zeros((m, R + 1))
            for sym, c in lin.terms.items():
                w[:, sym] = full(c)
            index[id(lin)] = len(inputs)
            inputs.append((w, full(lin.const)))
        clips.append((s, index[id(lin)], lo, hi))
    W = np.zeros((m, len(prog.outputs), ns))
    C = np.zeros((m, len(prog.outputs)))
    for i, lin in enumerate(prog.outputs):
        C[:, i] = full(lin.const)
        for sym, c in lin.terms.items():
            W[:, i, sym] = full(c)
    power = prog.outputs[R + 1]
    power_clip = None
    if len(power.terms) == 1 and not np.any(power.const):
        (sym, c), = power.terms.items()
        if np.all(np.asarray(c) == 1.0):
            power_clip = next((i for i, cl in enumerate(clips) if cl[0] == sym), None)
    return inputs, clips, W, C, power_clip


def _stats_of(var, au, k, ok, reason, what):
    """form_stats with the core's 3 exact uniform terms; where they miss the core's accuracy
    target (the core would use quadrature over the exact law) up to KMAX exact terms; sets still
    missing it leave the batch (``ok``, ``reason``). Returns (stats, approximate mask)."""
    au2 = au * au
    st = list(form_stats(var, au2))
    sd = np.sqrt(np.maximum(var, 0.0))
    bad = ~((var > 0.0) & (st[3] <= _clip.CLIP_CLOSED_REL * sd))
    approx = np.zeros(var.shape, dtype=bool)
    for kk in (KMAX,):
        if not bad.any():
            break
        idx = np.flatnonzero(bad)
        more = form_stats(var[idx], au2[idx], kk)
        good = (var[idx] > 0.0) & (more[3] <= _clip.CLIP_CLOSED_REL * sd[idx])
        for j in range(5):
            st[j][idx[good]] = more[j][good]
        approx[idx[good]] = True
        bad[idx[good]] = False
    lost = np.flatnonzero(bad)
    if lost.size:
        reason[lost[ok[lost]]] = f"tick {k}: {what} leaves the closed form"
        ok[lost] = False
    return st, approx


def _bmm(A, B):
    """Stacked small matrix products with the set axis last: (a, b, m) x (b, c, m) -> (a, c, m)
    (in place: one temporary of the output's size)."""
    out = np.multiply(A[:, 0, None, :], B[None, 0, :, :])
    tmp = np.empty_like(out)
    for j in range(1, A.shape[1]):
        np.multiply(A[:, j, None, :], B[None, j, :, :], out=tmp)
        out += tmp
    return out


def _forward(sc, g, sp, n, noise_terms, within=1.0):
    """The closed-form forward pass over the sets -> (summaries, ok mask, reason per set,
    approximate mask: some clip linearised with more exact uniform terms than the core's).
    Arrays keep the set axis last (the small matrix products are a few vector operations)."""
    m = g.shape[0]
    pid = dataclasses.replace(sc.pid)
    for name, col in (("kp", g[:, 0]), ("ki", g[:, 1]), ("kd", g[:, 2]), ("setpoint", sp)):
        object.__setattr__(pid, name, _tr.Param(col))
    model = sc.control_model()
    progs = []
    for prog in _tr.trace_loop(model, pid):
        inputs, clips, W, C, power_clip = _program_arrays(prog, m)
        progs.append(([(np.ascontiguousarray(w.T), c0) for w, c0 in inputs], clips,
                      np.ascontiguousarray(W.transpose(1, 2, 0)), np.ascontiguousarray(C.T), power_clip))
    R = progs[1][2].shape[1] - 1 - len(progs[1][1])
    mu_n = sum(t[0] for t in noise_terms)
    var_n = sum(t[1] * t[1] for t in noise_terms)
    unif_sd = np.array([t[1] for t in noise_terms if t[2]])
    reg_c = np.zeros((R, m))
    G = np.zeros((R, R, m))
    U = np.zeros((R, 0, m))
    out = {k: np.zeros((m, n)) for k in SUMMARY_FIELDS}
    ok = np.ones(m, dtype=bool)
    approx = np.zeros(m, dtype=bool)
    reason = np.full(m, "", dtype=object)
    for k in range(n):
        inputs, clips, W, C, power_clip = progs[0 if k == 0 else 1]
        nc = len(clips)
        forms = []
        for w, c0 in inputs:
            wR, wn = w[:R], w[R]
            c_v = c0 + (wR * reg_c).sum(axis=0) + wn * mu_n
            var_v = ((wR[:, None, :] * G).sum(axis=0) * wR).sum(axis=0) + wn * wn * var_n
            au = np.concatenate(((wR[:, None, :] * U).sum(axis=0), wn[None, :] * unif_sd[:, None]), axis=0).T
            (mex, Rw, s_rest, bound, k4), apx = _stats_of(var_v, au, k, ok, reason, "a clip's form")
            approx |= apx
            forms.append((c_v, np.where(var_v > 0, var_v, 1.0), _Tails(mex, Rw, s_rest, k4), bound,
                          np.sqrt(np.maximum(var_v, 0.0))))
        eg = np.zeros((nc, m))
        beta = np.zeros((nc, m))
        sr = np.zeros((nc, m))
        power_sum = None
        for jj, (_s, j, lo, hi) in enumerate(clips):
            c_v, var_v, tails, bound, _ = forms[j]
            lo_v = lo.v if isinstance(lo, _tr.Param) else lo
            hi_v = hi.v if isinstance(hi, _tr.Param) else hi
            eg[jj], beta[jj], sr[jj], summ = clip_closed(c_v, var_v, tails, bound, lo_v, hi_v)
            if jj == power_clip:
                power_sum = (summ, forms[j], lo_v, hi_v)
        # outputs = A . [registers, noise, residuals] + mean
        Wq = W[:, R + 1:]                          # (out, nc, m): weights on the clip symbols
        A = W[:, :R + 1].copy()
        mean = C + (W[:, :R] * reg_c[None]).sum(axis=1) + W[:, R] * mu_n
        for jj, (_s, j, _lo, _hi) in enumerate(clips):
            A += (Wq[:, jj] * beta[jj])[:, None, :] * inputs[j][0][None, :, :]
            mean += Wq[:, jj] * eg[jj]
        Ares = Wq * sr[None]
        AR, An = A[:, :R], A[:, R]
        cov = _bmm(_bmm(AR, G), AR.transpose(1, 0, 2)) + var_n * An[:, None, :] * An[None, :, :] + \
            _bmm(Ares, Ares.transpose(1, 0, 2))
        keep = AR[:R + 1]                          # the registers and the error
        Unew = np.concatenate((_bmm(keep, U) if U.shape[1] else U[:1].repeat(R + 1, 0),
                               An[:R + 1, None, :] * unif_sd[None, :, None]), axis=1)
        # summaries: error (an affine form) and power (the clip's exact clipped law, closed form)
        ce, ve = mean[R], np.maximum(cov[R, R], 0.0)
        out["error_mean"][:, k] = ce
        out["error_std"][:, k] = np.sqrt(ve)
        (mex, Rw, s_rest, bound, k4), apx = _stats_of(ve, Unew[R].T, k, ok, reason, "the error's form")
        te = _Tails(mex, Rw, s_rest, k4)
        out["p_error_within"][:, k] = 1.0 - te.prob(within - ce) - te.prob(within + ce)
        if power_sum is not None:
            (pl, pu, eg_lin, var_g), (c_v, var_v, tails, bound_v, sd_v), lo_v, hi_v = power_sum
            out["power_mean"][:, k] = eg_lin
            out["power_std"][:, k] = np.sqrt(var_g)
            out["clamp_mass"][:, k] = pl + pu
            q, conv = tails.quantile(0.975, sd_v)      # D is symmetric: Q(0.025) = -Q(0.975)
            out["power_q025"][:, k] = np.clip(c_v - q, lo_v, hi_v)
            out["power_q975"][:, k] = np.clip(c_v + q, lo_v, hi_v)
            if not conv.all():
                reason[~conv & ok] = f"tick {k}: the power quantile did not converge"
                ok &= conv
        else:   # power not a clip: an affine form
            cp, vp = mean[R + 1], np.maximum(cov[R + 1, R + 1], 0.0)
            out["power_mean"][:, k], out["power_std"][:, k] = cp, np.sqrt(vp)
            out["power_q025"][:, k] = np.nan
            out["power_q975"][:, k] = np.nan
        reg_c, G, U = mean[:R], cov[:R, :R], Unew[:R]
    return out, ok, reason, approx


def _exact_summaries(prop, n, within=1.0):
    """The summaries of one set from its full exact results (the per-set path)."""
    out = {k: np.zeros(n) for k in SUMMARY_FIELDS}
    for k in range(n):
        e, p = prop.error[k], prop.power[k]
        out["error_mean"][k], out["error_std"][k] = e.mean(), e.std()
        out["p_error_within"][k] = float(e.cdf(within)) - float(e.cdf_left(-within))
        out["power_mean"][k], out["power_std"][k] = p.mean(), p.std()
        out["power_q025"][k], out["power_q975"][k] = (float(v) for v in p.quantile(np.array([0.025, 0.975])))
        out["clamp_mass"][k] = getattr(p, "mass_lo", 0.0) + getattr(p, "mass_hi", 0.0)
    return out


def propagate_gains(scenario, gains, setpoints=None, iterations=None, noise=None, within: float = 1.0) -> Batch:
    """The exact analysis of the scenario's loop for every gain set, in one call.

    ``gains``: (m, 3) array of (Kp, Ki, Kd); ``setpoints``: (m,) or None (the scenario's);
    ``noise``: as ``analysis.propagate``'s (a frozen scipy.stats per-frame error, or None for the
    noise the monitor assumes). Returns a :class:`Batch`:

    * ``batch.propagation(i)``: set i's ``analysis.Propagation`` -- the core's results
      (``error[k]``, ``power[k]``: mean, std, quantile, cdf, interval, ...) -- identical to
      ``analysis.propagate(batch.scenario_for(i))`` (it is that call, made on first access);
    * ``batch.summaries``: per-iteration arrays of shape (m, iterations), no result objects:
      ``error_mean``, ``error_std`` (exact moments of the error's affine form),
      ``p_error_within`` = P(|E| <= ``within`` degC), ``power_mean``, ``power_std``, ``power_q025`` /
      ``power_q975`` (the central 95 % power interval) and ``clamp_mass`` = P(power at p_min or
      p_max), all of the clipped law of the unclamped command;
    * ``batch.method[i]``: how set i's summaries were made -- ``"closed form"`` (the forward pass
      vectorised over the sets: Gaussian noise exactly; uniform noise with the largest <= 3
      uniform terms exact and the rest Gaussian, the core's clip closed form, its Edgeworth
      estimate below 1e-3 std) or ``"exact per set (<reason>)"`` (from ``propagation(i)``'s
      results: noise families without that closed form, or forms that leave it).
    """
    from .analysis import load_scenario
    t0 = time.perf_counter()
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    g, sp = _validate(gains, setpoints, sc)
    n = sc.iterations if iterations is None else iterations
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"iterations must be an integer >= 1, got {iterations!r}")
    m = g.shape[0]
    terms = sc.assumed_error_terms() if noise is None else sc.measurement_error_terms(noise)
    model = _noise_model(terms)
    method = np.full(m, "closed form", dtype=object)
    within = float(within)
    if not (math.isfinite(within) and within > 0):
        raise ValueError(f"within must be a finite number of degC > 0, got {within!r}")
    batch = Batch(sc, g, sp, n, noise, {}, method, 0.0, within)
    ok = np.zeros(m, dtype=bool)
    reason = np.full(m, "", dtype=object)
    summaries = {k: np.zeros((m, n)) for k in SUMMARY_FIELDS}
    if model is None:
        reason[:] = "the noise is not one new normal or uniform source per term and tick"
    else:
        # the PID's program depends on whether Ki > 0 (its anti-windup): one trace per group
        for idx in (np.flatnonzero(g[:, 1] > 0), np.flatnonzero(g[:, 1] <= 0)):
            if idx.size == 0:
                continue
            try:
                out, ok_i, reason_i, approx = _forward(sc, g[idx], sp[idx], n, model, within)
            except _tr.TraceError as exc:
                reason[idx] = f"not batched: {exc}"
                continue
            for k in SUMMARY_FIELDS:
                summaries[k][idx] = out[k]
            ok[idx], reason[idx] = ok_i, reason_i
            method[idx[approx & ok_i]] = f"closed form (some clips with up to {KMAX} exact uniform terms)"
    for i in np.flatnonzero(~ok):
        method[i] = f"exact per set ({reason[i]})"
        one = _exact_summaries(batch.propagation(i), n, within)
        for k in SUMMARY_FIELDS:
            summaries[k][i] = one[k]
    batch.summaries = summaries
    batch.runtime_s = time.perf_counter() - t0
    return batch
