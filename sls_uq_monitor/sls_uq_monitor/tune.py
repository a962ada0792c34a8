"""`sls-uq tune`: uncertainty-aware PID tuning on distributional objectives (issue #13, item 3).

What it optimises (every figure from the loop's exact per-tick distributions, ``analysis.propagate``):

* **Objective, the settling tick** s: the first tick from which P(|E_k| <= ``settle_within``) >=
  ``settle_probability`` holds at every later tick k of the horizon (the scenario's iterations).
  E is the loop's tracking error, setpoint - measured temperature (what ``propagate`` and the
  monitor give): it contains the tick's measurement error itself, so no gains can push
  P(|E| <= t) above P(|noise| <= t) (2/3 for t = 1 degC under the paper's uniform +-1.5 degC noise).
  A set for which the condition fails at the last tick never settles (s = None).
* **Constraint, the steady-state power band**: the width of the central 95 % interval of the
  power pooled over the last ``steady_ticks`` ticks (the quantiles of the equal-weight mixture of
  their distributions: the range the power stays in 95 % of the time at steady state; a mean still
  drifting in the window widens it) <= ``max_band`` W (default: ``band_tolerance`` x the band of the
  scenario's own gains).
* **Constraint, the clamp mass**: P(P_k <= p_min) + P(P_k >= p_max) <= ``max_clamp_mass`` at every
  tick (the clipped power's atoms at the bounds).

Search: a grid over (Kp, Ki, Kd) (log-spaced, by default over [g/10, 10 g] around the scenario's
gains g) and then Nelder-Mead (scipy.optimize, bounded) from the best grid point in the grid's
normalised (log) coordinates. The settling tick is an integer, flat between gain sets, so the
refinement minimises a continuous surrogate: the crossing tick interpolated linearly between the
last tick below the probability and the settling tick (in (s - 1, s]); an infeasible set scores
above every feasible one, more the further it misses (``penalised``). The chosen set is the
feasible set with the smallest settling tick (then surrogate, then band) over everything
evaluated, rounded to 6 significant digits and evaluated again as written.

The grid is screened in one batched analysis (:func:`screen_gain_sets`: the traced loop's
closed-form summaries over all sets at once, ``analysis.propagate_gains``; the steady band bounded
from above); the refinement and the candidates -- the best feasible sets, analysed again as
written until one is feasible -- use the exact per-set analysis (:func:`evaluate_gain_sets`), so
the chosen gains' figures are always exact.
Verification: a Monte Carlo of the same loop with the chosen gains (:func:`verify_mc`) and, with
``--verify-live``, a recorded run of the graph with the written params file (:func:`verify_live`).
Pure Python except ``verify_live`` (ROS through ``runner``).
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

GAINS = ("kp", "ki", "kd")
GAIN_UNITS = {"kp": "W/degC", "ki": "W/(degC s)", "kd": "W s/degC"}
DEFAULT_SPAN = 10.0          # default gain range: [g / span, g * span] around the scenario's gain g
ROUND_DIGITS = 6             # significant digits of the written (and re-evaluated) gains
LIVE_LEVEL = 0.90            # central band the live run is checked against
SIGMAS = 4.0                 # MC agreement: within this many standard errors
CROSSING_TOLERANCE = 0.1     # ticks: interpolated crossings this close agree
CONFIRM_CANDIDATES = 10      # best feasible sets (screened or exact) analysed exactly, as written, in turn


@dataclass(frozen=True)
class Criteria:
    """Objective and constraints (see the module docstring)."""

    settle_within: float = 1.0         # degC
    settle_probability: float = 0.9
    steady_ticks: int = 20             # ticks of the steady-state window (the last ones)
    band_tolerance: float = 1.0        # max band = this x the scenario's own band (unless max_band)
    max_band: float | None = None      # W, absolute
    max_clamp_mass: float = 1e-3

    def band_limit(self, own_band: float) -> float:
        return float(self.max_band) if self.max_band is not None else self.band_tolerance * own_band


@dataclass
class GainSummary:
    """What tune needs of one gain set's loop analysis (arrays over the ticks 0..n-1)."""

    kp: float
    ki: float
    kd: float
    p_within: np.ndarray        # P(|E_k| <= settle_within)
    power_band95: np.ndarray    # per-tick central 95 % interval width of the power, W
    clamp_mass: np.ndarray      # P(P_k <= p_min) + P(P_k >= p_max)
    steady_band: float          # pooled 95 % band over the last steady_ticks ticks, W
    steady_interval: tuple      # its (low, high), W
    bands90: dict | None = None     # {'error': (n, 2), 'power': (n, 2)} central 90 % intervals
    last: tuple | None = None       # (error, power) distributions of the last tick (core results)
    method: str = "exact"           # or "screened: <how the batch made it>" (screen_gain_sets)

    @property
    def gains(self) -> tuple:
        return (self.kp, self.ki, self.kd)


def with_gains(scenario, kp: float, ki: float, kd: float):
    """The scenario with its pid_controller gains replaced (validated by PidConfig)."""
    return scenario.with_overrides(pid_controller={"kp": float(kp), "ki": float(ki), "kd": float(kd)})


def pooled_interval(dists, level: float = 0.95) -> tuple[float, float]:
    """Central ``level`` interval of the equal-weight mixture of ``dists`` (core results).

    A mixture quantile lies between its components' quantiles, so each is bracketed by them and
    found by Brent's method on the mixture cdf (a jump, e.g. a clamp atom, is found as its point)."""
    from scipy.optimize import brentq

    out = []
    for q in ((1 - level) / 2, (1 + level) / 2):
        qs = [float(d.quantile(q)) for d in dists]
        a, b = min(qs), max(qs)

        def g(x, q=q):
            return float(np.mean([d.cdf(x) for d in dists])) - q
        out.append(a if b <= a or g(a) >= 0 else brentq(g, a, b, xtol=1e-12, rtol=1e-12))
    return out[0], out[1]


def within_probability(error, band: float) -> float:
    """P(|E| <= band) of an error result (the settling criterion's probability)."""
    return float(error.cdf(band)) - float(error.cdf_left(-band))


def clamp_mass(power, p_min: float, p_max: float) -> float:
    """P(P <= p_min) + P(P >= p_max) of a power result: the clipped law's atoms at the bounds."""
    return float(power.cdf(p_min)) + 1.0 - float(power.cdf_left(p_max))


def evaluate_gain_sets(scenario, gains, settle_within: float = 1.0, steady_ticks: int = 20,
                       bands: bool = False, progress=None) -> list[GainSummary]:
    """Per-set summaries of the loop's exact per-tick distributions for each (Kp, Ki, Kd) row of
    ``gains``: one ``analysis.propagate(method='exact')`` per set on the scenario with the gains
    replaced. ``bands``: also the per-tick central 90 % intervals and the last tick's
    distributions (for verification). ``progress``: a tqdm-like bar, updated once per set.

    The only place tune calls the analysis (a batched analysis over gain sets can replace it)."""
    from .analysis import propagate

    gains = np.asarray(gains, dtype=float).reshape(-1, 3) if np.size(gains) % 3 == 0 else np.asarray(gains)
    if gains.ndim != 2 or gains.shape[1] != 3:
        raise ValueError(f"gains must have shape (sets, 3) = (Kp, Ki, Kd) rows, got {gains.shape}")
    out = []
    for kp, ki, kd in gains:
        sc = with_gains(scenario, kp, ki, kd)
        res = propagate(sc, method="exact")
        n = len(res)
        lo, hi = sc.pid.p_min, sc.pid.p_max
        tol = float(settle_within)
        p_within = np.array([within_probability(d, tol) for d in res.error])
        clamp = np.empty(n)
        band95 = np.empty(n)
        bands90 = {"error": np.empty((n, 2)), "power": np.empty((n, 2))} if bands else None
        for k, d in enumerate(res.power):
            # the clipped power carries its atoms at the bounds: P(<= p_min) + P(>= p_max)
            clamp[k] = clamp_mass(d, lo, hi)
            q = np.asarray(d.quantile([0.025, 0.975, 0.05, 0.95]), float)
            band95[k] = q[1] - q[0]
            if bands:
                bands90["power"][k] = q[2:]
                bands90["error"][k] = np.asarray(res.error[k].quantile([0.05, 0.95]), float)
        window = list(res.power[max(0, n - steady_ticks):])
        interval = pooled_interval(window, 0.95)
        out.append(GainSummary(float(kp), float(ki), float(kd), np.clip(p_within, 0.0, 1.0), band95,
                               np.clip(clamp, 0.0, 1.0), interval[1] - interval[0], interval, bands90,
                               (res.error[n - 1], res.power[n - 1]) if bands else None))
        if progress is not None:
            progress.update(1)
    return out


def screen_gain_sets(scenario, gains, settle_within: float = 1.0, steady_ticks: int = 20,
                     progress=None) -> list[GainSummary]:
    """Screening figures of many gain sets in one batched analysis (``analysis.propagate_gains``'s
    per-tick summaries, no result objects): P(|E| <= settle_within), the 95 % power band, the clamp
    mass, and the steady band bounded from above by [min q2.5 %, max q97.5 %] over the window (the
    pooled interval lies inside it: a mixture's quantiles lie between its components'). Gaussian
    noise: the exact figures (<= 1e-12) but for that bound; uniform noise: the closed form's, within
    a few 1e-4 (``traced_batch``). What tune chooses is analysed again by :func:`evaluate_gain_sets`."""
    from .analysis import propagate_gains

    gains = np.asarray(gains, dtype=float).reshape(-1, 3)
    if gains.shape[0] == 0:
        return []
    b = propagate_gains(scenario, gains, within=settle_within)
    s = b.summaries
    out = []
    for i, (kp, ki, kd) in enumerate(gains):
        q025, q975 = s["power_q025"][i], s["power_q975"][i]
        lo, hi = float(np.min(q025[-steady_ticks:])), float(np.max(q975[-steady_ticks:]))
        band = hi - lo if math.isfinite(hi - lo) else math.inf
        out.append(GainSummary(float(kp), float(ki), float(kd), np.clip(s["p_error_within"][i], 0.0, 1.0),
                               q975 - q025, np.clip(s["clamp_mass"][i], 0.0, 1.0), band, (lo, hi),
                               method=f"screened: {b.method[i]}"))
    if progress is not None:
        progress.update(len(out))
    return out


# --- objective ------------------------------------------------------------------------------------------
def settling(p_within, probability: float) -> tuple[int | None, float]:
    """(settling tick, interpolated crossing tick) of per-tick probabilities: the first tick from
    which every later one has p >= probability (None, inf when the last tick fails); the crossing
    is interpolated linearly between the tick before it and it (0 when it holds from tick 0)."""
    p = np.asarray(p_within, float)
    ok = p >= probability
    if not ok[-1]:
        return None, math.inf
    bad = np.flatnonzero(~ok)
    if not bad.size:
        return 0, 0.0
    s = int(bad[-1]) + 1
    p0, p1 = p[s - 1], p[s]
    return s, float(s - 1 + (probability - p0) / (p1 - p0)) if p1 > p0 else float(s)


@dataclass
class Score:
    settle: int | None
    crossing: float
    steady_band: float
    max_clamp: float
    feasible: bool
    penalised: float          # what the refinement minimises
    violations: dict = field(default_factory=dict)


def score(summary: GainSummary, criteria: Criteria, band_limit: float) -> Score:
    n = len(summary.p_within)
    settle, crossing = settling(summary.p_within, criteria.settle_probability)
    max_clamp = float(summary.clamp_mass.max())
    v = {"band": max(0.0, summary.steady_band / band_limit - 1.0),
         # orders of magnitude over the limit (a floor keeps log10 finite)
         "clamp": max(0.0, math.log10(max(max_clamp, 1e-300) / criteria.max_clamp_mass)),
         "settle": 0.0 if settle is not None else
         (criteria.settle_probability - float(summary.p_within[-1])) / criteria.settle_probability}
    feasible = settle is not None and v["band"] == 0.0 and v["clamp"] == 0.0
    penalised = crossing if feasible else n + 1.0 + n * sum(v.values())
    return Score(settle, crossing, summary.steady_band, max_clamp, feasible, penalised, v)


# --- search ---------------------------------------------------------------------------------------------
@dataclass
class Axis:
    name: str
    low: float
    high: float

    @property
    def fixed(self) -> bool:
        return self.low == self.high

    @property
    def log(self) -> bool:
        return self.low > 0

    def value(self, u: float) -> float:
        u = min(max(float(u), 0.0), 1.0)
        if self.fixed:
            return self.low
        return self.low * (self.high / self.low) ** u if self.log else self.low + u * (self.high - self.low)

    def points(self, n: int) -> np.ndarray:
        if self.fixed or n == 1:   # one point: the range's (log) centre, the scenario's gain by default
            return np.array([self.value(0.5)])
        return np.array([self.value(u) for u in np.linspace(0, 1, n)])

    def coordinate(self, v: float) -> float:
        if self.fixed:
            return 0.0
        return math.log(v / self.low) / math.log(self.high / self.low) if self.log else \
            (v - self.low) / (self.high - self.low)


def default_axes(scenario, ranges: dict | None = None) -> list[Axis]:
    """Gain ranges: given (name -> (min, max)) or [g / span, g * span] around the scenario's gain g
    (a gain of 0 stays 0)."""
    ranges = ranges or {}
    axes = []
    for name in GAINS:
        if ranges.get(name) is not None:
            lo, hi = ranges[name]
        else:
            g = float(getattr(scenario.pid, name))
            lo, hi = g / DEFAULT_SPAN, g * DEFAULT_SPAN
        axes.append(Axis(name, float(lo), float(hi)))
    return axes


def round_sig(v: float, digits: int = ROUND_DIGITS) -> float:
    return float(f"{v:.{digits}g}") if v else 0.0


def _key(gains) -> tuple:
    """Cache key of a gain set: 12 significant digits (sets closer than that are one set)."""
    return tuple(round_sig(float(v), 12) for v in gains)


@dataclass
class TuneResult:
    scenario: object
    criteria: Criteria
    axes: list
    band_limit: float
    own: GainSummary
    own_score: Score
    chosen: GainSummary | None
    chosen_score: Score | None
    evaluated: list                 # every GainSummary analysed (grid, refinement, own, chosen)
    scores: list
    grid_sets: int
    refine_sets: int
    seconds: float


def tune(scenario, criteria: Criteria = Criteria(), ranges: dict | None = None, grid: int = 5,
         refine_evals: int = 60, progress: bool = True) -> TuneResult:
    """Grid + Nelder-Mead refinement (see the module docstring)."""
    from scipy.optimize import minimize

    t0 = time.perf_counter()
    axes = default_axes(scenario, ranges)
    free = [i for i, a in enumerate(axes) if not a.fixed]
    grid_sets = [tuple(g) for g in np.array(np.meshgrid(*[a.points(grid) for a in axes], indexing="ij")).reshape(3, -1).T]
    total = 1 + len(grid_sets) + (refine_evals if free else 0) + 1
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=total, desc=f"tune {scenario.name}", unit="set", file=sys.stderr, leave=False)
    cache: dict[tuple, tuple[GainSummary, Score]] = {}
    evaluated, scores = [], []
    kw = {"settle_within": criteria.settle_within, "steady_ticks": criteria.steady_ticks}

    own = evaluate_gain_sets(scenario, [[scenario.pid.kp, scenario.pid.ki, scenario.pid.kd]], bands=True,
                             progress=bar, **kw)[0]
    band_limit = criteria.band_limit(own.steady_band)
    if not (math.isfinite(band_limit) and band_limit > 0):
        raise ValueError(f"the power band limit must be > 0 W (got {band_limit}; see --max-band / --band-tolerance)")

    def add(summaries):
        for s in summaries:
            sc = score(s, criteria, band_limit)
            cache[_key(s.gains)] = (s, sc)
            evaluated.append(s)
            scores.append(sc)
    add([own])
    todo = [g for g in grid_sets if _key(g) not in cache]
    add(screen_gain_sets(scenario, todo, progress=bar, **kw))   # one batch; the refinement is exact
    n_grid = len(todo)

    def gains_at(u):
        g = [a.low for a in axes]
        for j, i in enumerate(free):
            g[i] = axes[i].value(u[j])
        return tuple(g)

    n_refine = [0]

    def objective(u):
        g = gains_at(u)
        key = _key(g)
        if key not in cache:
            if n_refine[0] >= refine_evals:
                return math.inf
            n_refine[0] += 1
            add(evaluate_gain_sets(scenario, [g], progress=bar, **kw))
        return cache[key][1].penalised

    if free and refine_evals > 0:
        best = min(range(len(evaluated)), key=lambda i: scores[i].penalised)
        u0 = np.array([axes[i].coordinate(evaluated[best].gains[i]) for i in free])
        u0 = np.clip(u0, 0.0, 1.0)
        step = 1.0 / max(grid - 1, 1)
        simplex = [u0] + [np.clip(u0 + step * np.eye(len(free))[j] * (1 if u0[j] + step <= 1 else -1), 0, 1)
                          for j in range(len(free))]
        minimize(objective, u0, method="Nelder-Mead", bounds=[(0.0, 1.0)] * len(free),
                 options={"initial_simplex": np.array(simplex), "maxfev": refine_evals, "xatol": 1e-3,
                          "fatol": 1e-3})

    # the chosen set: feasible, earliest settling, then crossing, then band; as written (rounded)
    chosen = chosen_score = None
    order = sorted((i for i, s in enumerate(scores) if s.feasible),
                   key=lambda i: (scores[i].settle, scores[i].crossing, scores[i].steady_band))
    for i in order[:CONFIRM_CANDIDATES]:
        g = tuple(round_sig(v) for v in evaluated[i].gains)
        key = _key(g)
        hit = cache.get(key)
        if hit is not None and hit[0].bands90 is not None:   # already analysed as written (e.g. the scenario's)
            s, sc = hit
        else:   # with the bands verification needs; a set already analysed is replaced, not counted twice
            s = evaluate_gain_sets(scenario, [g], bands=True, progress=None, **kw)[0]
            sc = score(s, criteria, band_limit)
            j = next((j for j, e in enumerate(evaluated) if _key(e.gains) == key), None)
            if j is None:
                evaluated.append(s)
                scores.append(sc)
            else:
                evaluated[j], scores[j] = s, sc
            cache[key] = (s, sc)
        if sc.feasible:
            chosen, chosen_score = s, sc
            break
    if bar is not None:
        bar.update(1)
        bar.close()
    return TuneResult(scenario, criteria, axes, band_limit, own, scores[0], chosen, chosen_score, evaluated, scores,
                      n_grid, n_refine[0], time.perf_counter() - t0)


# --- verification -----------------------------------------------------------------------------------------
def verify_mc(scenario, summary: GainSummary, criteria: Criteria, band_limit: float, samples: int = 10**6,
              seed: int = 0, chunk: int = 2**15, progress=None) -> dict:
    """Plain Monte Carlo (``analysis.simulate`` on ``analysis.sample_noise`` draws) of the loop with
    the summary's gains, compared with the exact figures the choice rests on.

    Memory-light: runs are simulated ``chunk`` at a time and reduced at once (per-tick counts, the
    last tick's samples, the steady window's power). Sampling errors: binomial for probabilities,
    batch means over the chunks for the pooled band, E[W1] of m samples to the exact law
    (``table1.expected_mc_w1``) for W1."""
    from . import core as uq
    from .analysis import sample_noise, simulate
    from .table1 import expected_mc_w1

    sc = with_gains(scenario, *summary.gains)
    n, w = sc.iterations, min(criteria.steady_ticks, sc.iterations)
    lo, hi, tol = sc.pid.p_min, sc.pid.p_max, criteria.settle_within
    chunk = max(1, min(chunk, -(-samples // 10)))   # >= 10 batches for the batch-means errors
    rng = np.random.default_rng(seed)
    within = np.zeros(n)
    clamped = np.zeros(n)
    last_e = np.empty(samples)
    last_p = np.empty(samples)
    window = np.empty((w, samples), dtype=np.float32)
    batch_bands = []
    t0 = time.perf_counter()
    for start in range(0, samples, chunk):
        c = min(chunk, samples - start)
        e, p = simulate(sc, sample_noise(sc, c, seed=rng))
        within += np.count_nonzero(np.abs(e) <= tol, axis=1)
        clamped += np.count_nonzero((p <= lo) | (p >= hi), axis=1)
        last_e[start:start + c] = e[-1]
        last_p[start:start + c] = p[-1]
        window[:, start:start + c] = p[n - w:]
        if c >= 100:
            q = np.quantile(p[n - w:], [0.025, 0.975])
            batch_bands.append(q[1] - q[0])
        if progress is not None:
            progress.update(c)
    seconds = time.perf_counter() - t0
    p_mc = within / samples
    clamp_mc = clamped / samples
    settle, crossing = settling(p_mc, criteria.settle_probability)
    q = np.quantile(window, [0.025, 0.975])
    band = float(q[1] - q[0])
    band_se = float(np.std(batch_bands, ddof=1) / math.sqrt(len(batch_bands))) if len(batch_bands) > 1 else math.nan
    p_se = np.sqrt(np.maximum(p_mc * (1 - p_mc), 1.0 / samples) / samples)
    dev = np.abs(summary.p_within - p_mc)
    k_worst = int(np.argmax(dev / p_se))
    exact_settle, exact_crossing = settling(summary.p_within, criteria.settle_probability)
    # the settling ticks agree if equal, if every tick between them has its MC probability within
    # SIGMAS standard errors of the threshold (sampling decides the side), or if the interpolated
    # crossings are within CROSSING_TOLERANCE ticks (a crossing that close to a tick boundary flips
    # the integer with the exact method's small linearisation drift)
    if settle == exact_settle or abs(crossing - exact_crossing) <= CROSSING_TOLERANCE:
        settle_ok = True
    elif settle is None or exact_settle is None:
        settle_ok = bool(abs(p_mc[-1] - criteria.settle_probability) <= SIGMAS * p_se[-1])
    else:
        a, b = sorted((settle, exact_settle))
        ks = range(a - 1, b)
        settle_ok = all(abs(p_mc[k] - criteria.settle_probability) <= SIGMAS * p_se[k] for k in ks)
    clamp_se = float(np.sqrt(max(clamp_mc.max(), 1.0 / samples) / samples))
    err_d, pow_d = summary.last
    w1_e, w1_p = float(uq.wasserstein(err_d, last_e)), float(uq.wasserstein(pow_d, last_p))
    exp_e, exp_p = expected_mc_w1(err_d, samples), expected_mc_w1(pow_d, samples)
    bound_e = err_d.error_estimate if err_d.error_estimate is not None else 0.0
    bound_p = pow_d.error_estimate if pow_d.error_estimate is not None else 0.0
    out = {
        "samples": samples, "seed": seed, "seconds": seconds,
        "settling_tick": settle, "crossing_tick": crossing if math.isfinite(crossing) else None,
        "exact_settling_tick": exact_settle,
        "exact_crossing_tick": exact_crossing if math.isfinite(exact_crossing) else None,
        "settling_agrees": bool(settle_ok),
        "p_within_max_deviation": float(dev[k_worst]), "p_within_max_deviation_tick": k_worst,
        "p_within_max_deviation_sigmas": float(dev[k_worst] / p_se[k_worst]),
        "steady_band": band, "steady_band_se": band_se, "exact_steady_band": summary.steady_band,
        "band_agrees": bool(abs(band - summary.steady_band) <= SIGMAS * band_se + 1e-9) if math.isfinite(band_se) else None,
        "band_within_limit": bool(band <= band_limit + SIGMAS * (band_se if math.isfinite(band_se) else 0.0)),
        "max_clamp_mass": float(clamp_mc.max()), "max_clamp_mass_se": clamp_se,
        "exact_max_clamp_mass": float(summary.clamp_mass.max()),
        "clamp_within_limit": bool(clamp_mc.max() <= criteria.max_clamp_mass + SIGMAS * clamp_se),
        # reported, not part of ``agrees``: the exact method's clamp tail mass is a linearisation
        # (conservative where checked: the anti-windup thins the tail it keeps Gaussian)
        "clamp_mass_agrees": bool(abs(clamp_mc.max() - summary.clamp_mass.max()) <= SIGMAS * clamp_se),
        "w1_error_last": w1_e, "w1_error_sampling": exp_e, "w1_error_bound": float(bound_e),
        "w1_power_last": w1_p, "w1_power_sampling": exp_p, "w1_power_bound": float(bound_p),
    }
    # W1 beyond the sampling error but within the exact method's own stated error bound is the
    # clamp's linearisation (README), not a disagreement
    out["w1_agrees"] = bool(w1_e <= max(3 * exp_e, bound_e) and w1_p <= max(3 * exp_p, bound_p))
    # the verdict: MC confirms the settling tick, that the constraints hold and the exact method's
    # own error bound; band_agrees / clamp_mass_agrees report how close the exact figures are
    out["agrees"] = bool(out["settling_agrees"] and out["band_within_limit"] and out["clamp_within_limit"]
                         and out["w1_agrees"])
    return out


def live_coverage(bands90: dict, live_error, live_power) -> dict:
    """Fraction of the recorded ticks whose live error / power lies in the predicted central 90 %
    intervals (ticks without a live value are left out)."""
    out = {}
    for name, live in (("error", np.asarray(live_error, float)), ("power", np.asarray(live_power, float))):
        b = bands90[name]
        n = min(len(live), len(b))
        x, lo, hi = live[:n], b[:n, 0], b[:n, 1]
        ok = np.isfinite(x)
        inside = (x >= lo - 1e-12) & (x <= hi + 1e-12) & ok
        out[name] = {"ticks": int(ok.sum()), "fraction_in_band": float(inside.sum() / max(ok.sum(), 1))}
    return out


def verify_live(params_file: Path, summary: GainSummary, bag: Path, min_fraction: float, progress: bool = True) -> dict:
    """Run the graph with ``params_file`` (``runner.run``), read the recorded bag's tick-joined view,
    and check the live error / power against the predicted 90 % bands: ``ok`` is False when either
    fraction is below ``min_fraction``."""
    from .bag import open_run
    from .runner import run

    t0 = time.perf_counter()
    result = run(config=str(params_file), bag=bag, progress=progress)
    rec = open_run(result.bag)
    cov = live_coverage(summary.bands90, rec.error, rec.power)
    ok = all(c["fraction_in_band"] >= min_fraction and c["ticks"] > 0 for c in cov.values())
    return {"bag": result.bag, "ticks": result.ticks, "level": LIVE_LEVEL, "min_fraction": min_fraction,
            **{f"{k}_fraction_in_band": v["fraction_in_band"] for k, v in cov.items()},
            "live_ticks": cov["error"]["ticks"], "ok": bool(ok), "seconds": time.perf_counter() - t0}


# --- outputs ----------------------------------------------------------------------------------------------
def yaml_float(v: float) -> str:
    """A float both PyYAML and rcl read as a double (always a '.', never an exponent)."""
    return np.format_float_positional(float(v), trim="0")


def _set_in_section(text: str, section: str, values: dict) -> str:
    """``text`` with ``key: value`` lines of the YAML top-level ``section`` replaced (comments kept)."""
    lines = text.splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if re.match(rf"^['\"]?{re.escape(section)}['\"]?\s*:", ln)), None)
    if start is None:
        return text
    end = next((i for i in range(start + 1, len(lines)) if re.match(r"^[^\s#]", lines[i])), len(lines))
    for i in range(start + 1, end):
        m = re.match(r"^([ \t]+)([A-Za-z_]\w*)([ \t]*:[ \t]*)([^#\r\n]*?)([ \t]*)(#[^\r\n]*)?(\r?\n)?$", lines[i])
        if m and m.group(2) in values:
            value = values[m.group(2)]
            value, comment = value if isinstance(value, tuple) else (value, m.group(6))
            head = f"{m.group(1)}{m.group(2)}{m.group(3)}{value}"
            if comment:   # keep the comment's column
                column = m.start(6) if m.group(6) else len(head) + 1
                head = head.ljust(max(column, len(head) + 1)) + comment
            lines[i] = head + (m.group(7) or "")
    return "".join(lines)


def tuned_params_yaml(scenario, base_text: str, gains: tuple, header: list[str], iterations: int | None = None) -> str:
    """The scenario's YAML with the chosen gains in pid_controller's ros__parameters and the name
    ``<scenario>-tuned`` (comments kept), a header saying how it was tuned; checked by parsing it
    back (falls back to a plain dump of the parameters if the text edit did not take)."""
    from .scenario import parse_scenario

    name = f"{scenario.name}-tuned"
    values = dict(zip(GAINS, (yaml_float(g) for g in gains)))
    text = _set_in_section(base_text, "pid_controller", values)
    shared = {"scenario": name,
              **({"iterations": (str(iterations), "# the tuned horizon (sls-uq tune --iterations)")} if iterations else {})}
    text = _set_in_section(text, "/**", shared)
    head = "".join(f"# {line}\n" for line in header)

    def good(t):
        sc = parse_scenario(t)
        return (sc.pid.kp, sc.pid.ki, sc.pid.kd) == tuple(float(values[g]) for g in GAINS) and sc.name == name \
            and (not iterations or sc.iterations == iterations)
    if good(text):
        return head + text
    over = {"pid_controller": {g: float(values[g]) for g in GAINS}, "scenario": name}
    if iterations:
        over["iterations"] = iterations
    text = scenario.with_overrides(**over).yaml_text
    if not good(text):
        raise RuntimeError("could not write the tuned gains into the scenario YAML")
    return head + text


def pareto_figure(result: TuneResult, path: Path) -> Path:
    """Settling tick vs steady-state power band of every evaluated set; clamp-feasible sets in
    colour, the non-dominated ones joined, the band limit, the scenario's and the chosen gains."""
    from .figures import _plt, _save

    plt = _plt()
    n = result.scenario.iterations
    fig, ax = plt.subplots(figsize=(7.0, 4.8))
    band = np.array([s.steady_band for s in result.scores])
    settle = np.array([s.settle if s.settle is not None else np.nan for s in result.scores], float)
    clamp_ok = np.array([s.violations["clamp"] == 0.0 for s in result.scores])
    never = np.isnan(settle)
    y = np.where(never, n, settle)
    ax.scatter(band[clamp_ok & ~never], y[clamp_ok & ~never], s=14, c="tab:blue",
               label=f"clamp mass <= {result.criteria.max_clamp_mass:g}")
    ax.scatter(band[~clamp_ok & ~never], y[~clamp_ok & ~never], s=14, c="tab:gray", alpha=0.6,
               label="clamp mass too high")
    if never.any():
        ax.scatter(band[never], y[never], s=14, marker="x", c="tab:red", alpha=0.6,
                   label=f"never settles within {n} ticks (plotted at {n})")
    ok = clamp_ok & ~never
    if ok.any():   # Pareto front: no other clamp-feasible set is both earlier and narrower
        idx = np.flatnonzero(ok)
        front = [i for i in idx if not any((band[j] <= band[i] and y[j] <= y[i]) and (band[j] < band[i] or y[j] < y[i])
                                           for j in idx)]
        front.sort(key=lambda i: band[i])
        ax.step(band[front], y[front], where="post", c="tab:blue", lw=1.0, alpha=0.8, label="Pareto front")
    ax.axvline(result.band_limit, ls="--", c="k", lw=0.8, label=f"band limit {result.band_limit:.4f} W")
    o = result.own_score
    ax.scatter([o.steady_band], [o.settle if o.settle is not None else n], marker="D", s=70, facecolors="none",
               edgecolors="tab:orange", lw=2, label=f"scenario's gains ({result.own.kp:g}, {result.own.ki:g}, {result.own.kd:g})")
    if result.chosen is not None:
        c = result.chosen_score
        ax.scatter([c.steady_band], [c.settle], marker="*", s=180, c="tab:green", edgecolors="k", zorder=5,
                   label=f"chosen ({result.chosen.kp:.4g}, {result.chosen.ki:.4g}, {result.chosen.kd:.4g})")
    cr = result.criteria
    ax.set_xlabel(f"steady-state power band (central 95 %, last {cr.steady_ticks} ticks pooled) / W")
    ax.set_ylabel(f"settling tick (P(|E| <= {cr.settle_within:g} °C) >= {cr.settle_probability:g} for good)")
    ax.set_title(f"{result.scenario.name}: {len(result.evaluated)} gain sets analysed (exact)")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return _save(fig, path)


# --- command line -----------------------------------------------------------------------------------------
def _finite(text: str, what: str = "a number") -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def _positive(text):
    v = _finite(text, "a number > 0")
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def _probability(text):
    v = _finite(text, "a probability")
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"must lie in (0, 1), got {text!r}")
    return v


def _int_at_least(low):
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {text!r}")
        return v
    return parse


def _gain_range(text):
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX, got {text!r}")
    lo, hi = (_finite(p.strip(), "a number") for p in parts)
    if lo < 0 or hi < 0:
        raise argparse.ArgumentTypeError(f"gains must be >= 0, got {text!r}")
    if lo > hi:
        raise argparse.ArgumentTypeError(f"MIN must not exceed MAX, got {text!r}")
    return lo, hi


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Uncertainty-aware PID tuning on the loop's exact per-tick distributions: minimise the settling tick "
        "(first tick from which P(|E| <= --settle-within) >= --settle-probability at every later tick; E = "
        "setpoint - measured temperature, noise included) subject to a steady-state power band (central 95 % "
        "interval of the power pooled over the last --steady-ticks ticks) no wider than the limit and a clamp "
        "mass P(P <= p_min) + P(P >= p_max) <= --max-clamp-mass at every tick. Grid over (Kp, Ki, Kd), then "
        "Nelder-Mead on the interpolated crossing tick; writes a params YAML and a Pareto figure, and checks "
        "the chosen gains by Monte Carlo (and a live run with --verify-live).")
    p.epilog = ("Exit status: 0 = gains chosen (and verified); 1 = no analysed gain set is feasible, or the Monte Carlo "
                "or live check disagrees (said on stderr / in --json); 2 = bad options.")
    p.add_argument("--config", default="paper-gaussian",
                   help="scenario name (paper-gaussian, paper-uniform) or scenario YAML path (default: %(default)s)")
    p.add_argument("--iterations", type=_int_at_least(2), default=None,
                   help="ticks of the analysis horizon, also written into the params file (default: the scenario's)")
    for g in GAINS:
        p.add_argument(f"--{g}", type=_gain_range, default=None, metavar="MIN,MAX",
                       help=f"{g.capitalize()} range in {GAIN_UNITS[g]} (>= 0; MIN = MAX fixes it; log-spaced when "
                            f"MIN > 0, else linear; default: [g/{DEFAULT_SPAN:g}, {DEFAULT_SPAN:g} g] around the "
                            "scenario's gain g, fixed if g = 0)")
    p.add_argument("--grid", type=_int_at_least(1), default=5,
                   help="grid points per gain axis, log-spaced over the range including its ends (1: the range's centre, "
                        "the scenario's gain by default; default: %(default)s, i.e. 125 sets)")
    p.add_argument("--refine-evals", type=_int_at_least(0), default=60,
                   help="gain sets the Nelder-Mead refinement may analyse after the grid (0: grid only; "
                        "default: %(default)s)")
    p.add_argument("--settle-within", type=_positive, default=1.0, metavar="DEGC",
                   help="settling band: |E| <= this many degC (default: %(default)s)")
    p.add_argument("--settle-probability", type=_probability, default=0.9, metavar="P",
                   help="settled once P(|E| <= --settle-within) >= P at every later tick (default: %(default)s)")
    p.add_argument("--steady-ticks", type=_int_at_least(1), default=20, metavar="W",
                   help="steady-state window: the last W ticks, pooled, for the power band (default: %(default)s)")
    p.add_argument("--band-tolerance", type=_positive, default=1.0, metavar="F",
                   help="power band limit = F x the scenario's own gains' steady-state band (default: %(default)s "
                        "= no wider)")
    p.add_argument("--max-band", type=_positive, default=None, metavar="W",
                   help="absolute power band limit in W (replaces --band-tolerance)")
    p.add_argument("--max-clamp-mass", type=_probability, default=1e-3, metavar="M",
                   help="largest P(P <= p_min) + P(P >= p_max) allowed at any tick (default: %(default)s)")
    p.add_argument("--verify-samples", type=_int_at_least(0), default=10**6, metavar="M",
                   help="Monte Carlo runs that check the chosen gains (0: no check; default: %(default)s)")
    p.add_argument("--seed", type=_int_at_least(0), default=0, help="Monte Carlo seed (default: %(default)s)")
    p.add_argument("--verify-live", action="store_true",
                   help="also run the graph with the params file (sls-uq run), record it and check the live error "
                        "and power against the predicted 90 %% bands; exit 1 if a fraction is below --live-min-fraction")
    p.add_argument("--live-min-fraction", type=_probability, default=0.75, metavar="F",
                   help="--verify-live fails below this fraction of ticks in the 90 %% bands (default: %(default)s)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output folder: <scenario>-tuned.yaml, pareto.png, live-bag-<UTC time>/ (default: tuned/<scenario>)")
    p.add_argument("--no-figure", action="store_true", help="do not write the Pareto figure")
    p.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
    p.add_argument("--json", action="store_true",
                   help="machine-readable result on stdout: kp, ki, kd, params_file, objective, constraints, evaluated "
                        "(gain sets analysed), seconds, scenario_gains and chosen (their figures), monte_carlo, live")


def _figures(s: GainSummary | None, sc: Score | None) -> dict | None:
    if s is None:
        return None
    return {"kp": s.kp, "ki": s.ki, "kd": s.kd, "settling_tick": sc.settle,
            "crossing_tick": sc.crossing if math.isfinite(sc.crossing) else None,
            "p_within_last": float(s.p_within[-1]), "steady_band": s.steady_band,
            "steady_interval": [float(v) for v in s.steady_interval], "max_clamp_mass": sc.max_clamp,
            "max_clamp_mass_tick": int(np.argmax(s.clamp_mass)), "feasible": sc.feasible,
            "violations": sc.violations}


def main(args) -> int:
    from .scenario import load_scenario, scenario_path

    t0 = time.perf_counter()
    try:
        base = load_scenario(args.config)
        base_text = scenario_path(args.config).read_text()
        scenario = base.with_overrides(iterations=args.iterations) if args.iterations else base
        criteria = Criteria(settle_within=args.settle_within, settle_probability=args.settle_probability,
                            steady_ticks=args.steady_ticks, band_tolerance=args.band_tolerance,
                            max_band=args.max_band, max_clamp_mass=args.max_clamp_mass)
        ranges = {g: getattr(args, g) for g in GAINS}
        result = tune(scenario, criteria, ranges, args.grid, args.refine_evals, progress=not args.no_progress)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"sls-uq tune: {exc}", file=sys.stderr)
        return 2
    out_dir = args.out or Path("tuned") / scenario.name
    out_dir.mkdir(parents=True, exist_ok=True)
    cr = criteria
    report = {
        "scenario": scenario.name, "iterations": scenario.iterations,
        "objective": {"name": "settling_tick", "settle_within_degC": cr.settle_within,
                      "settle_probability": cr.settle_probability,
                      "definition": "first tick from which P(|E| <= settle_within) >= settle_probability at every "
                                    "later tick; refined on the linearly interpolated crossing tick"},
        "constraints": {"steady_band_max_W": result.band_limit, "band_tolerance": None if cr.max_band else cr.band_tolerance,
                        "steady_ticks": cr.steady_ticks, "max_clamp_mass": cr.max_clamp_mass,
                        "band_definition": "width of the central 95 % interval of the power pooled over the last "
                                           "steady_ticks ticks (mixture of their distributions)",
                        "clamp_definition": "P(P <= p_min) + P(P >= p_max) at every tick"},
        "ranges": {a.name: [a.low, a.high] for a in result.axes}, "grid": args.grid,
        "evaluated": len(result.evaluated), "grid_sets": result.grid_sets, "refine_sets": result.refine_sets,
        "method": "exact (analysis.propagate per gain set)",
        "scenario_gains": _figures(result.own, result.own_score),
        "chosen": _figures(result.chosen, result.chosen_score), "feasible": result.chosen is not None,
        "kp": None, "ki": None, "kd": None, "params_file": None, "figure": None,
        "tune_seconds": result.seconds,
        "best_p_within_last": float(max(s.p_within[-1] for s in result.evaluated)),
    }
    status = 0
    if result.chosen is not None:
        c = result.chosen
        report.update(kp=c.kp, ki=c.ki, kd=c.kd)
        stamp = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
        header = [f"Tuned by `sls-uq tune --config {args.config}` on {stamp} from scenario {scenario.name}: "
                  f"kp, ki, kd chosen (were {result.own.kp:g}, {result.own.ki:g}, {result.own.kd:g}).",
                  f"Objective: settling tick (P(|E| <= {cr.settle_within:g} degC) >= {cr.settle_probability:g} "
                  f"for good) = {result.chosen_score.settle} (scenario's gains: {result.own_score.settle}).",
                  f"Constraints: steady-state 95 % power band {c.steady_band:.4f} W <= {result.band_limit:.4f} W "
                  f"(last {cr.steady_ticks} ticks); clamp mass {result.chosen_score.max_clamp:.2e} <= "
                  f"{cr.max_clamp_mass:g} at every tick.",
                  f"Exact per-tick distributions (analysis.propagate), {len(result.evaluated)} gain sets analysed."]
        params = out_dir / f"{scenario.name}-tuned.yaml"
        params.write_text(tuned_params_yaml(base, base_text, c.gains, header, args.iterations))
        report["params_file"] = str(params)
        if args.verify_samples:
            bar = None
            if not args.no_progress:
                from tqdm import tqdm
                bar = tqdm(total=args.verify_samples, desc="Monte Carlo check", unit="run", file=sys.stderr, leave=False)
            report["monte_carlo"] = verify_mc(scenario, c, cr, result.band_limit, args.verify_samples, args.seed,
                                              progress=bar)
            if bar is not None:
                bar.close()
            if not report["monte_carlo"]["agrees"]:
                status = 1
        if args.verify_live:
            try:
                live = verify_live(params, c, out_dir / f"live-bag-{stamp.replace(':', '')}", args.live_min_fraction,
                                   progress=not args.no_progress)
            except (RuntimeError, ValueError, FileExistsError, OSError) as exc:
                live = {"ok": False, "error": str(exc)}
            report["live"] = live
            if not live["ok"]:
                status = 1
    else:
        status = 1
    if not args.no_figure:
        report["figure"] = str(pareto_figure(result, out_dir / "pareto.png"))
    report["seconds"] = time.perf_counter() - t0
    if args.json:
        from .compare import _json_default
        print(json.dumps(report, default=_json_default))
    else:
        _print_report(report)
    return status


def _fmt_settle(v, n):
    return f"tick {v}" if v is not None else f"never (within {n} ticks)"


def _print_report(r: dict) -> None:
    n = r["iterations"]
    ob, co = r["objective"], r["constraints"]
    rest = r["evaluated"] - r["grid_sets"] - r["refine_sets"] - 1
    print(f"{r['scenario']}: {r['evaluated']} gain sets analysed ({r['grid_sets']} grid + {r['refine_sets']} "
          f"refinement + the scenario's" + (f" + {rest} rounded for the params file" if rest else "") +
          f") in {r['tune_seconds']:.1f} s: the grid screened in one batched analysis (closed-form "
          f"summaries), the refinement and the chosen gains by the exact method")
    print(f"  objective: settling tick, P(|E| <= {ob['settle_within_degC']:g} degC) >= {ob['settle_probability']:g} "
          f"for good; constraints: steady 95 % power band <= {co['steady_band_max_W']:.4f} W (last "
          f"{co['steady_ticks']} ticks pooled), clamp mass <= {co['max_clamp_mass']:g} at every tick")
    for label, f in (("scenario's gains", r["scenario_gains"]), ("chosen", r["chosen"])):
        if f is None:
            continue
        print(f"  {label:16s} Kp={f['kp']:.6g} Ki={f['ki']:.6g} Kd={f['kd']:.6g}: settles {_fmt_settle(f['settling_tick'], n)}"
              f", P(|E| within) at the last tick {f['p_within_last']:.4f}, band {f['steady_band']:.4f} W, "
              f"max clamp mass {f['max_clamp_mass']:.2e}" + ("" if f["feasible"] else "  [infeasible]"))
    if not r["feasible"]:
        print("  no analysed gain set meets the objective's condition and the constraints: widen the gain ranges or "
              "relax --settle-within / --settle-probability / --max-band / --max-clamp-mass", file=sys.stderr)
        if r["best_p_within_last"] < ob["settle_probability"]:
            print(f"  (the best analysed set reaches P(|E| <= {ob['settle_within_degC']:g}) = {r['best_p_within_last']:.4f} "
                  "at the last tick: E contains the measurement noise, which bounds it)", file=sys.stderr)
    else:
        print(f"  params file: {r['params_file']}")
    if r.get("figure"):
        print(f"  Pareto figure: {r['figure']}")
    m = r.get("monte_carlo")
    if m:
        cross = "" if m["crossing_tick"] is None or m["exact_crossing_tick"] is None else \
            f", crossing {m['crossing_tick']:.2f} vs {m['exact_crossing_tick']:.2f}"
        print(f"  Monte Carlo check ({m['samples']:g} runs, {m['seconds']:.1f} s): settles {_fmt_settle(m['settling_tick'], n)} "
              f"(exact {_fmt_settle(m['exact_settling_tick'], n)}{cross}; largest |dP| {m['p_within_max_deviation']:.2e} = "
              f"{m['p_within_max_deviation_sigmas']:.1f} sigma at tick {m['p_within_max_deviation_tick']}); band "
              f"{m['steady_band']:.4f} +- {m['steady_band_se']:.4f} W (exact {m['exact_steady_band']:.4f}"
              + ("" if m["band_agrees"] is not False else ", outside the MC's sampling error") + f"; limit "
              f"{r['constraints']['steady_band_max_W']:.4f}); max clamp mass "
              f"{m['max_clamp_mass']:.2e} +- {m['max_clamp_mass_se']:.1e} (exact {m['exact_max_clamp_mass']:.2e}"
              + ("" if m["clamp_mass_agrees"] else ", outside the MC's sampling error: the clamp's linearisation") + ")")
        print(f"    W1(exact, MC) at the last tick: error {m['w1_error_last']:.2e} degC (MC sampling "
              f"{m['w1_error_sampling']:.1e}, exact's bound {m['w1_error_bound']:.1e}), power {m['w1_power_last']:.2e} W "
              f"(sampling {m['w1_power_sampling']:.1e}, bound {m['w1_power_bound']:.1e}): "
              + ("agrees" if m["agrees"] else "DISAGREES"))
    live = r.get("live")
    if live:
        if "error" in live:
            print(f"  live run FAILED: {live['error']}", file=sys.stderr)
        else:
            print(f"  live run ({live['live_ticks']} ticks, bag {live['bag']}): error in its 90 % band at "
                  f"{live['error_fraction_in_band']:.1%} of ticks, power {live['power_fraction_in_band']:.1%}"
                  + ("" if live["ok"] else f"  FAR OFF (below {live['min_fraction']:.0%})"))
