"""The traced exact analysis batched over gain sets: one more array axis (no ROS).

``loop_step`` is traced once with the PID's Kp, Ki, Kd and setpoint as per-set arrays
(``traced.Param``); the replay then carries, per gain set, what the exact method's clip
linearisation reads from an affine form -- the mean, the variance (the registers' covariance
matrix, propagated exactly: every source is independent) and, for uniform noise, the coefficient
of every uniform source (for the largest terms and the fourth cumulant) -- and applies the
core's closed-form clip linearisation (``core.clip``: Gaussian, Gaussian + the largest uniform
terms exact, same skip rules, same thresholds) in one compiled kernel
(``batch_kernels.forward``: per set, every tick's Gaussian algebra, the 2^m corner sums, the
forms' top uniform terms and the registers' uniform coefficients -- O(ticks^2) per set -- one
set after the other, its state in cache). Where the core's 3 exact uniform terms miss its accuracy target (the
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
def form_stats(var, au2, k=_clip.CLIP_EXACT_UNIFORMS):
    """core.clip._form_stats for forms of Gaussian and uniform sources, over sets: ``var`` (m,)
    and ``au2`` (m, n): the squared coefficients of the uniform sources (0 where none); at most
    ``k`` (<= KMAX) uniform terms exact (the core: 3). Returns (m exact terms, R (sets, KMAX),
    s_rest, bound, k4_rest)."""
    var = np.ascontiguousarray(var, dtype=float)
    rows = var.shape[0]
    out = (np.zeros(rows, dtype=np.int64), np.zeros((rows, KMAX)), np.zeros(rows), np.zeros(rows), np.zeros(rows))
    _k.form_stats(var, np.ascontiguousarray(au2, dtype=float), int(k), *out)
    return out


class _Tails:
    """Tail moments of one form at several t, per row with its own number of exact uniform terms
    (memo per bound, as the core's memo serves the PID's three clips)."""

    def __init__(self, mexact, R, s_rest, k4):
        self.m = np.ascontiguousarray(mexact, dtype=np.int64)
        self.R = np.ascontiguousarray(R, dtype=float)
        self.s = np.ascontiguousarray(s_rest, dtype=float)
        self.k4 = np.ascontiguousarray(k4, dtype=float)
        self.memo = {}

    def at_abs(self, bound, at):
        """(P(D > |t|), E(D - |t|)_+, E(D - |t|)_+^2, Edgeworth term) per row at ``at`` = |t|
        (+inf gives zeros), memoised per ``bound`` (None: not memoised): the two sides of one
        bound (t = b - c and c - b) share them."""
        hit = None if bound is None else self.memo.get(bound)
        if hit is None or not np.array_equal(hit[0], at):
            at = np.ascontiguousarray(at, dtype=float)
            hit = (at, np.empty((4, at.shape[0])))
            _k.corner_sums(at, self.s, self.R, self.m, self.k4, *hit[1])
            if bound is not None:
                self.memo[bound] = hit
        return hit[1]

    def moments(self, key, t):
        """(P(D > t), E(D - t)_+, E(D - t)_+^2) per row (t = +inf gives zeros); for t < 0 from
        the moments at -t by the symmetry of D, as the core's ``_tail_moments``. ``key`` =
        (side, bound)."""
        t = np.ascontiguousarray(t, dtype=float)
        p, e1, e2, _ = self.at_abs(key[1], np.abs(t))
        out = [np.empty(t.shape) for _ in range(3)]
        _k.signed_moments(t, p, e1, e2, self.s, self.R, *out)
        return out

    def edgeworth(self, t, key=None):
        """|kappa_4 / 24 d^4/dt^4 E(D - t)_+| per row; even in t, so memoised per ``key`` (the
        bound) when given."""
        return self.at_abs(key, np.abs(np.asarray(t, dtype=float)))[3]


def _key(b):
    return float(b) if np.ndim(b) == 0 else id(b)


def clip_closed(c, var, tails, bound, lo, hi):
    """The core's closed-form clip decision (``core.clip.clip_plan``'s closed branch) per row
    (``batch_kernels._clip``, the forward pass's own): returns (eg, beta, sigma_r) of clip(v) ~
    eg + beta (v - c) + sigma_r R, and (P(v < lo), P(v > hi), E clip(v), Var clip(v))."""
    c = np.ascontiguousarray(c, dtype=float)
    rows = c.shape[0]
    lo_a = np.ascontiguousarray(np.broadcast_to(np.asarray(lo, dtype=float), (rows,)))
    hi_a = np.ascontiguousarray(np.broadcast_to(np.asarray(hi, dtype=float), (rows,)))
    # the corner sums at |b - c| of each bound, memoised in ``tails`` for the caller's own reads
    tl, th = lo_a - c, hi_a - c
    mlo = tails.at_abs(_key(lo), np.abs(np.where(np.isfinite(tl), tl, _INF)))
    mhi = tails.at_abs(_key(hi), np.abs(np.where(np.isfinite(th), th, _INF)))
    out = [np.empty(rows) for _ in range(7)]
    _k.clip_rows(c, np.ascontiguousarray(var, dtype=float), tails.s, tails.R, tails.k4,
                 np.ascontiguousarray(bound, dtype=float), lo_a, hi_a, mlo, mhi, *out)
    eg, beta, sr, pl, pu, eg_lin, var_g = out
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
    """Per-term (mean, std, is_uniform, id of the probe's source) when every term of a tick's
    noise is one new normal or uniform source per tick (probed on ``analysis.noise_sources``
    twice); None otherwise."""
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
            cur.append((v.mean(), coefs[sid], kind == 1, sid))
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
    """A traced program's maps as set-major arrays (``batch_kernels.forward``'s per program):
    W (m, out, symbols), C (m, out), the clips' input forms win (m, inputs, R + 1) and c0
    (m, inputs), each clip's input (clips,), its bounds lo, hi (m, clips), the power's clip (-1:
    none)."""
    def full(v):
        return np.broadcast_to(np.asarray(v.v if isinstance(v, _tr.Param) else v, dtype=float), (m,))
    R, ns = prog.R, prog.n_symbols
    inputs, index, clip_in, lo, hi = [], {}, [], [], []
    for _s, lin, b_lo, b_hi in prog.clips:
        if id(lin) not in index:
            if any(sym > R for sym in lin.terms):
                raise _tr.TraceError("a clip of a clip's output (not batched)")
            w = np.zeros((m, R + 1))
            for sym, c in lin.terms.items():
                w[:, sym] = full(c)
            index[id(lin)] = len(inputs)
            inputs.append((w, full(lin.const)))
        clip_in.append(index[id(lin)])
        lo.append(full(b_lo))
        hi.append(full(b_hi))
    W = np.zeros((m, len(prog.outputs), ns))
    C = np.zeros((m, len(prog.outputs)))
    for i, lin in enumerate(prog.outputs):
        C[:, i] = full(lin.const)
        for sym, c in lin.terms.items():
            W[:, i, sym] = full(c)
    power = prog.outputs[R + 1]
    power_clip = -1
    if len(power.terms) == 1 and not np.any(power.const):
        (sym, c), = power.terms.items()
        if np.all(np.asarray(c) == 1.0):
            power_clip = next((i for i, cl in enumerate(prog.clips) if cl[0] == sym), -1)
    return (W, C, np.stack([w for w, _ in inputs], axis=1), np.stack([c for _, c in inputs], axis=1),
            np.array(clip_in, dtype=np.int64), np.stack(lo, axis=1), np.stack(hi, axis=1), power_clip)


_FAILS = {_k.FAIL_CLIP_FORM: "a clip's form leaves the closed form",
          _k.FAIL_ERROR_FORM: "the error's form leaves the closed form",
          _k.FAIL_QUANTILE: "the power quantile did not converge"}


def _forward(sc, g, sp, n, noise_terms, within, idx, out):
    """The closed-form forward pass over the sets (``batch_kernels.forward``: each set's whole run
    in one compiled loop) into out[:, idx, :] (SUMMARY_FIELDS, all sets, iterations) -> (ok mask,
    reason per set, approximate mask: some clip linearised with more exact uniform terms than the
    core's)."""
    m = g.shape[0]
    pid = dataclasses.replace(sc.pid)
    for name, col in (("kp", g[:, 0]), ("ki", g[:, 1]), ("kd", g[:, 2]), ("setpoint", sp)):
        object.__setattr__(pid, name, _tr.Param(col))
    first, general = (_program_arrays(prog, m) for prog in _tr.trace_loop(sc.control_model(), pid))
    mu_n = sum(t[0] for t in noise_terms)
    var_n = sum(t[1] * t[1] for t in noise_terms)
    unif_sd = np.array([t[1] for t in noise_terms if t[2]], dtype=float)
    z975 = math.sqrt(2.0) * float(special.erfinv(2.0 * 0.975 - 1.0))
    fail_tick = np.full(m, -1, dtype=np.int64)
    fail_code = np.zeros(m, dtype=np.int64)
    approx = np.zeros(m, dtype=bool)
    _k.forward(np.ascontiguousarray(idx, dtype=np.int64), n, float(within), float(mu_n), float(var_n), unif_sd, z975,
               *first, *general, out, fail_tick, fail_code, approx)
    ok = fail_code == 0
    reason = np.full(m, "", dtype=object)
    for i in np.flatnonzero(~ok):
        reason[i] = f"tick {fail_tick[i]}: {_FAILS[int(fail_code[i])]}"
    return ok, reason, approx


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
    compiled = _tr._compiled_noise(terms)      # (cached per terms: no probe sources after the first call)
    model = None if compiled is None else compiled[0]
    method = np.full(m, "closed form", dtype=object)
    within = float(within)
    if not (math.isfinite(within) and within > 0):
        raise ValueError(f"within must be a finite number of degC > 0, got {within!r}")
    batch = Batch(sc, g, sp, n, noise, {}, method, 0.0, within)
    ok = np.zeros(m, dtype=bool)
    reason = np.full(m, "", dtype=object)
    out = np.zeros((len(SUMMARY_FIELDS), m, n))
    summaries = dict(zip(SUMMARY_FIELDS, out))
    if model is None:
        reason[:] = "the noise is not one new normal or uniform source per term and tick"
    else:
        # the PID's program depends on whether Ki > 0 (its anti-windup): one trace per group
        for idx in (np.flatnonzero(g[:, 1] > 0), np.flatnonzero(g[:, 1] <= 0)):
            if idx.size == 0:
                continue
            try:
                ok_i, reason_i, approx = _forward(sc, g[idx], sp[idx], n, model, within, idx, out)
            except _tr.TraceError as exc:
                reason[idx] = f"not batched: {exc}"
                continue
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
