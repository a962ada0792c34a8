"""The traced exact analysis batched over gain sets: one more array axis (no ROS).

``loop_step`` is traced once with the PID's Kp, Ki, Kd and setpoint as per-set arrays
(``traced.Param``); the replay then carries, per gain set, what the exact method's clip
linearisation reads from an affine form -- the mean, the variance (the registers' covariance
matrix, propagated exactly: every source is independent) and, for uniform noise, the coefficient
of every uniform source (for the largest terms and the fourth cumulant) -- and applies the
core's closed-form clip linearisation (``core.clip``: Gaussian, Gaussian + the largest uniform
terms exact, same skip rules, same thresholds) set by set in compiled kernels
(``batch_kernels``: the 2^m corner sums, the forms' top uniform terms, the registers' uniform
coefficients -- O(ticks^2) per set -- and the tick's Gaussian algebra), with the Python tick
loop over all sets at once. Where the core's 3 exact uniform terms miss its accuracy target (the
core would integrate the exact law by quadrature) the batch keeps up to ``KMAX`` = 8 exact
(labelled). Noise families without that closed form (Laplace, logistic, mixtures, samples, or a
per-run source shared by the ticks) and sets whose forms leave it are analysed set by set with
the single traced replay, and labelled (``Batch.method``).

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

from . import batch_kernels as _k
from . import traced as _tr
from .core import clip as _clip

_INF = math.inf
KMAX = _k.KMAX


# ------------------------------------------- the core's clip closed forms, over sets (kernels) -----
def _outs(sets):
    return (np.zeros(sets, dtype=np.int64), np.zeros((sets, KMAX)), np.zeros(sets), np.zeros(sets), np.zeros(sets))


def form_stats(var, au2, k=_clip.CLIP_EXACT_UNIFORMS):
    """core.clip._form_stats for forms of Gaussian and uniform sources, over sets: ``var`` (m,)
    and ``au2`` (m, n): the squared coefficients of the uniform sources (0 where none); at most
    ``k`` (<= KMAX) uniform terms exact (the core: 3). Returns (m exact terms, R (sets, KMAX),
    s_rest, bound, k4_rest)."""
    var = np.ascontiguousarray(var, dtype=float)
    out = _outs(var.shape[0])
    _k.form_stats(var, np.ascontiguousarray(au2, dtype=float), int(k), *out)
    return out


class _Tails:
    """Tail moments of one form at several t, per set with its own number of exact uniform terms
    (memo per t-key, as the core's memo serves the PID's three clips)."""

    def __init__(self, mexact, R, s_rest, k4):
        self.m = np.ascontiguousarray(mexact, dtype=np.int64)
        self.R = np.ascontiguousarray(R, dtype=float)
        self.s = np.ascontiguousarray(s_rest, dtype=float)
        self.k4 = np.ascontiguousarray(k4, dtype=float)
        self.var_d = None     # Var D, when a tail at t < 0 needs it
        self.memo = {}

    def moments(self, key, t):
        """(P(D > t), E(D - t)_+, E(D - t)_+^2) per set (t = +inf gives zeros); for t < 0 from
        the moments at -t by the symmetry of D, as the core's ``_tail_moments``: (1 - p, e1 - t,
        Var D + t^2 - e2). ``key`` = (side, bound): the two sides of one bound (t = b - c and
        c - b) share the moments at |t|."""
        hit = self.memo.get(key)
        if hit is None:
            t = np.ascontiguousarray(t, dtype=float)
            at = np.abs(t)
            pos = self.memo.get(("|t|", key[1]))
            if pos is None or not np.array_equal(pos[0], at):
                pos = (at, [np.empty(t.shape) for _ in range(3)])
                _k.tail_moments(at, self.s, self.R, self.m, *pos[1])
                self.memo[("|t|", key[1])] = pos
            p, e1, e2 = pos[1]
            neg = t < 0.0
            if neg.any():
                if self.var_d is None:
                    self.var_d = self.s * self.s + (self.R * self.R).sum(axis=1) / 3.0
                hit = [np.where(neg, 1.0 - p, p), np.where(neg, e1 - t, e1),
                       np.where(neg, np.maximum(self.var_d + t * t - e2, 0.0), e2)]
            else:
                hit = pos[1]
            self.memo[key] = hit
        return hit

    def prob(self, t):
        out = np.empty(np.shape(t))
        _k.tail_prob(np.ascontiguousarray(t, dtype=float), self.s, self.R, self.m, out)
        return out

    def quantile(self, u, sd, start=None):
        """(Q_D(u), converged) per set: closed form without exact uniform terms, Newton otherwise,
        from ``start`` * sd (a guess in units of std per set; None or NaN: the Gaussian one)."""
        q = np.empty(self.s.shape)
        ok = np.empty(self.s.shape, dtype=bool)
        z = math.sqrt(2.0) * float(special.erfinv(2.0 * u - 1.0))
        start = np.full(self.s.shape, np.nan) if start is None else np.ascontiguousarray(start, dtype=float)
        _k.quantile(float(u), z, self.s, self.R, self.m, np.ascontiguousarray(sd, dtype=float), start, q, ok)
        return q, ok

    def edgeworth(self, t, key=None):
        """|kappa_4 / 24 d^4/dt^4 E(D - t)_+| per set; even in t, so memoised per ``key`` (the
        bound) when given: the PID's clips share their bounds."""
        hit = None if key is None else self.memo.get(("e", key))
        if hit is None:
            hit = np.empty(np.shape(t))
            _k.edgeworth(np.ascontiguousarray(t, dtype=float), self.s, self.R, self.m, self.k4, hit)
            if key is not None:
                self.memo[("e", key)] = hit
        return hit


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
        eb = (np.where(hfin, tails.edgeworth(np.where(hfin, th, 0.0), _key(hi)), 0.0) if hfin.any() else zero) + \
            (np.where(lfin, tails.edgeworth(np.where(lfin, -tl, 0.0), _key(lo)), 0.0) if lfin.any() else zero)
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


def _stats_of(var, top, s4, k, ok, reason, what):
    """A form's statistics from its squared uniform coefficients' top-KMAX list and sum of
    squared squares (batch_kernels.select; None: no uniform source): the fewest exact terms meeting the core's accuracy
    target, so the core's choice when its 3 suffice (the same first three choices), more where
    they do not (the core would use quadrature over the exact law: ``approx``); sets still
    missing it leave the batch (``ok``, ``reason``). Returns (stats, approximate mask)."""
    var = np.ascontiguousarray(var, dtype=float)
    st = _outs(var.shape[0])
    if top is None:   # no uniform source: Gaussian
        st[2][:] = np.sqrt(var)
    else:
        _k.select(var, top, s4, KMAX, *st)
    good = (var > 0.0) & (st[3] <= _clip.CLIP_CLOSED_REL * np.sqrt(np.maximum(var, 0.0)))
    lost = np.flatnonzero(~good)
    if lost.size:
        reason[lost[ok[lost]]] = f"tick {k}: {what} leaves the closed form"
        ok[lost] = False
    return st, good & (st[0] > _clip.CLIP_EXACT_UNIFORMS)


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
        progs.append(([(np.ascontiguousarray(w), np.ascontiguousarray(c0)) for w, c0 in inputs], clips,
                      np.ascontiguousarray(W), np.ascontiguousarray(C), power_clip))
    R = progs[1][2].shape[2] - 1 - len(progs[1][1])
    # per program: the clips' input forms' weights (inputs, m, R + 1) and each clip's input
    win = [np.ascontiguousarray(np.stack([w for w, _ in p[0]])) for p in progs]
    clip_in = [np.array([j for _s, j, _lo, _hi in p[1]], dtype=np.int64) for p in progs]
    mu_n = sum(t[0] for t in noise_terms)
    var_n = sum(t[1] * t[1] for t in noise_terms)
    unif_sd = np.array([t[1] for t in noise_terms if t[2]], dtype=float)
    reg_c = np.zeros((m, R))       # the registers' means and covariance, set-major
    G = np.zeros((m, R, R))
    # the registers' std-scaled coefficients on every uniform source so far, set-major (one
    # set's block stays in cache while the kernels pass over its sources)
    U = np.zeros((m, R, n * unif_sd.size))
    M = np.zeros((m, R, R))     # the transition since the last fold (batch_kernels.advance_uniform)
    M[:, np.arange(R), np.arange(R)] = 1.0
    n_old = ncol = 0
    # the general tick's clip forms' weights on the registers: the pass that advances U also
    # collects the next tick's clip forms' top uniform terms (top_c, s4_c); the error's: top_e, s4_e
    Wn = np.ascontiguousarray(win[1][:, :, :R].transpose(1, 0, 2))
    top_c, s4_c = np.zeros((Wn.shape[1], m, KMAX)), np.zeros((Wn.shape[1], m))
    top_e, s4_e = np.zeros((m, KMAX)), np.zeros(m)
    q_last = None
    out = {k: np.zeros((m, n)) for k in SUMMARY_FIELDS}
    ok = np.ones(m, dtype=bool)
    approx = np.zeros(m, dtype=bool)
    reason = np.full(m, "", dtype=object)
    for k in range(n):
        inputs, clips, W, C, power_clip = progs[0 if k == 0 else 1]
        nc = len(clips)
        forms = []
        for jf, (w, c0) in enumerate(inputs):
            c_v, var_v = np.empty(m), np.empty(m)
            _k.form_moments(w, c0, reg_c, G, float(mu_n), float(var_n), c_v, var_v)
            wn = np.ascontiguousarray(w[:, R])
            # its uniform terms: the registers' (from the last tick's pass) and the tick's noise
            top = s4 = None
            if unif_sd.size:
                top, s4 = (top_c[jf].copy(), s4_c[jf].copy()) if k else (np.zeros((m, KMAX)), np.zeros(m))
                _k.add_terms(top, s4, wn, unif_sd, KMAX)
            (mex, Rw, s_rest, bound, k4), apx = _stats_of(var_v, top, s4, k, ok, reason, "a clip's form")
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
        # outputs = A . [registers, noise, residuals] + mean: their means and covariance
        nO = W.shape[1]
        mean, cov = np.empty((m, nO)), np.empty((m, nO, nO))
        keep, kn = np.empty((m, R + 1, R)), np.empty((m, R + 1))
        _k.outputs_step(W, C, reg_c, G, float(mu_n), float(var_n), beta, eg, sr, win[0 if k == 0 else 1],
                        clip_in[0 if k == 0 else 1], mean, cov, keep, kn)
        # summaries: error (an affine form) and power (the clip's exact clipped law, closed form)
        ce, ve = mean[:, R].copy(), np.maximum(cov[:, R, R], 0.0)
        out["error_mean"][:, k] = ce
        out["error_std"][:, k] = np.sqrt(ve)
        # the registers' uniform coefficients advance (in place) and the error's are read
        if unif_sd.size:
            n_old, ncol = _k.advance_uniform(U, M, n_old, ncol, keep, kn, unif_sd, Wn, KMAX, top_e, s4_e, top_c, s4_c,
                                             (k + 1) % _k.FOLD_TICKS == 0)
        (mex, Rw, s_rest, bound, k4), _ = _stats_of(ve, top_e if unif_sd.size else None, s4_e, k, ok, reason,
                                                    "the error's form")
        te = _Tails(mex, Rw, s_rest, k4)
        out["p_error_within"][:, k] = 1.0 - te.prob(within - ce) - te.prob(within + ce)
        if power_sum is not None:
            (pl, pu, eg_lin, var_g), (c_v, var_v, tails, bound_v, sd_v), lo_v, hi_v = power_sum
            out["power_mean"][:, k] = eg_lin
            out["power_std"][:, k] = np.sqrt(var_g)
            out["clamp_mass"][:, k] = pl + pu
            # D is symmetric: Q(0.025) = -Q(0.975); Newton from the last tick's (in units of std)
            q, conv = tails.quantile(0.975, sd_v, q_last)
            q_last = q / np.where(sd_v > 0, sd_v, np.nan)
            out["power_q025"][:, k] = np.clip(c_v - q, lo_v, hi_v)
            out["power_q975"][:, k] = np.clip(c_v + q, lo_v, hi_v)
            if not conv.all():
                reason[~conv & ok] = f"tick {k}: the power quantile did not converge"
                ok &= conv
        else:   # power not a clip: an affine form
            cp, vp = mean[:, R + 1], np.maximum(cov[:, R + 1, R + 1], 0.0)
            out["power_mean"][:, k], out["power_std"][:, k] = cp, np.sqrt(vp)
            out["power_q025"][:, k] = np.nan
            out["power_q975"][:, k] = np.nan
        reg_c, G = np.ascontiguousarray(mean[:, :R]), np.ascontiguousarray(cov[:, :R, :R])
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
      estimate below 1e-3 std), ``"closed form (some clips with up to 8 exact uniform terms)"``
      (where 3 do not meet that estimate and the core would use quadrature) or ``"exact per set
      (<reason>)"`` (from ``propagation(i)``'s results: noise families without that closed
      form, or forms that leave it).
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
