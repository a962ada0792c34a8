"""The paper's Table 1 on our methods: accuracy (W1 to a ground truth) and run time, shared by
`sls-uq compare` and `sls-uq bench`.

Protocol (stated above every table this module prints, see :func:`protocol_text`):

* **Ground truth** of the steady-state (last-iteration) tracking error: the core's ``exact``
  method at a COS tolerance 100x tighter than its default, cross-checked against a plain
  vectorised Monte Carlo (``analysis.simulate``) with >= 10^6 runs. The two agree when their W1 is
  within the MC's own sampling error, E[W1] ~ sqrt(2/(pi m)) * integral sqrt(F(1-F)) dx (for a
  Gaussian of std sigma that is ~1.29*sigma/sqrt(m)).
* **Rows**: ``exact`` (default tolerance), ``ttr`` with N atoms -- both of the core's modes:
  ``independent`` (the paper's pairwise arithmetic under independence) and ``tracked`` (TTR of
  each source, affine forms propagated exactly, the result quantised to N atoms) -- and ``mc``
  with m samples. W1 is
  taken between the method's full output (the numerical cdf of ``exact``, the weighted atoms of
  the Dirac mixture, the empirical samples of MC) and the truth's cdf, mean +- std over the
  repeats; exact and ttr are deterministic, so their repeat std of W1 is 0 (stated, not measured).
  Run time is the whole 200-iteration analysis (``analysis.propagate`` including the last
  iteration's distributions), ``time.perf_counter``, mean +- std over the repeats.
* A Dirac mixture of N atoms cannot be closer than ~1.25*sigma/N to a Gaussian in W1; the
  paper's Laplace figures lie below that floor: they were measured by another protocol.
* **Speed-up** at equal W1: MC time at the method's W1 (log-log interpolation between the MC
  rows that bracket it) / the method's time; when no MC row is as accurate, a lower bound
  (largest MC row's time / the method's time) -- the result says which. One function computes
  it (:func:`speedup`) and one renders it (:func:`speedup_text`), always with the MC rows it
  rests on: a lower bound grows with the largest MC row (the quick comparison's rows stop at
  m = 32,000, the bench's at 10^6), so a figure without its rows is not comparable.

Pure Python (numpy/scipy), no ROS.
"""
from __future__ import annotations

import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from . import core as uq

SIZES = (4, 16, 32, 64, 128)
SAMPLES = (256, 512, 1152, 2048, 4096, 8192, 16000, 32000)
BENCH_SAMPLES = SAMPLES + (1_000_000,)
TRUTH_SAMPLES = 1_000_000
TRUTH_SEED = 20240917          # ground-truth MC seed; repeat r of an MC row uses seed 1 + r
GAUSS_MC_CONST = 1.29          # E[W1] of m Gaussian samples ~ 1.29 sigma / sqrt(m)
DIRAC_FLOOR_CONST = 1.25       # min W1 of an N-atom mixture to a Gaussian ~ 1.25 sigma / N
TTR_MODES = uq.TTR_MODES               # the core's ttr_mode options, both reported
MAX_REPEATS_LARGE_MC = 3       # MC rows with >= 10^5 samples are repeated at most this often
AGREEMENT_FACTOR = 2.0         # truth vs MC "agree": W1 <= factor * expected sampling error


# --- helpers -------------------------------------------------------------------------------------
def default_tolerance() -> float:
    """The core's default ``evaluate(tolerance=...)``."""
    return float(uq.option_default("exact", "tolerance"))


def noise_name(scenario) -> str:
    return "none" if not scenario.assumed_error_terms() else str(scenario.assumed_noise()[0])


def expected_mc_w1(dist, m: int, points: int = 4001) -> float:
    """Expected W1 of an m-sample empirical distribution to ``dist`` (large-m asymptotics):
    sqrt(2/(pi m)) * integral sqrt(F(1-F)) dx."""
    lo, hi = (float(v) for v in dist.quantile([1e-7, 1 - 1e-7]))
    x = np.linspace(lo, hi, points)
    F = np.clip(np.asarray(dist.cdf(x), float), 0.0, 1.0)
    y = np.sqrt(F * (1 - F))
    integral = float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(x)))
    return math.sqrt(2.0 / (math.pi * m)) * integral


def gaussian_mc_w1(sigma: float, m: int) -> float:
    return GAUSS_MC_CONST * sigma / math.sqrt(m)


def mc_paths(scenario, samples: int, seed: int = TRUTH_SEED, noise=None, chunk: int = 100_000,
             dtype=np.float32, progress=None):
    """Plain MC (``analysis.simulate`` on ``analysis.sample_noise`` draws) in chunks of runs,
    memory-light: returns (error, power), each (iterations, samples) of ``dtype`` (float32 halves
    the memory of 10^6 runs). ``noise`` replaces the scenario's per-frame error."""
    from .analysis import sample_noise, simulate

    n = scenario.iterations
    rng = np.random.default_rng(seed)   # one stream over the chunks
    err = np.empty((n, samples), dtype=dtype)
    pw = np.empty((n, samples), dtype=dtype)
    for start in range(0, samples, chunk):
        c = min(chunk, samples - start)
        e, p = simulate(scenario, sample_noise(scenario, c, seed=rng, noise=noise))
        err[:, start:start + c] = e
        pw[:, start:start + c] = p
        if progress is not None:
            progress.update(c)
    return err, pw


def machine() -> dict:
    """CPU model, cores, Python / numpy / scipy versions, platform."""
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import scipy

    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "scipy": scipy.__version__, "platform": platform.platform()}


def _bar(progress, total, desc):
    if not progress:
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, file=sys.stderr, leave=False, unit="run")


# --- ground truth ----------------------------------------------------------------------------------
@dataclass
class GroundTruth:
    noise: str
    tolerance: float
    method: str                     # the truth result's method (exact, or an MC fallback)
    error: object                   # steady-state tracking error distribution (core result)
    power: object                   # steady-state laser power distribution
    mc_samples: int
    mc_seed: int
    w1_error_vs_mc: float
    w1_power_vs_mc: float
    expected_error_mc_w1: float     # sqrt(2/(pi m)) * int sqrt(F(1-F)) for the truth's error
    expected_power_mc_w1: float
    gaussian_error_mc_w1: float     # 1.29 sigma / sqrt(m)
    runtime_s: float
    mc_error: np.ndarray | None = None   # steady-state MC samples (for figures)
    mc_power: np.ndarray | None = None
    fallback_reason: str = ""             # why the truth is the MC sample instead of the exact result

    @property
    def agrees(self) -> bool:
        """The truth's tracking-error distribution (what Table 1 measures) agrees with the MC."""
        return self.w1_error_vs_mc <= AGREEMENT_FACTOR * self.expected_error_mc_w1

    @property
    def power_agrees(self) -> bool:
        """The same for the laser power. Near p_max the exact method linearises the propagated
        clamp, which can leave it a few 1e-4 W from the truth: visible to 10^6 runs."""
        return self.w1_power_vs_mc <= AGREEMENT_FACTOR * self.expected_power_mc_w1

    @property
    def sigma(self) -> float:
        return float(self.error.std())

    def to_dict(self) -> dict:
        e, p = self.error, self.power
        return {"noise": self.noise, "method": self.method, "tolerance": self.tolerance,
                "error_mean": float(e.mean()), "error_std": float(e.std()),
                "error_kurtosis": float(e.kurtosis()), "power_mean": float(p.mean()), "power_std": float(p.std()),
                "mc_samples": self.mc_samples, "mc_seed": self.mc_seed,
                "w1_error_vs_mc": self.w1_error_vs_mc, "w1_power_vs_mc": self.w1_power_vs_mc,
                "expected_error_mc_w1": self.expected_error_mc_w1,
                "expected_power_mc_w1": self.expected_power_mc_w1,
                "gaussian_error_mc_w1": self.gaussian_error_mc_w1,
                "agreement_factor": AGREEMENT_FACTOR, "agrees": self.agrees, "power_agrees": self.power_agrees,
                "fallback_reason": self.fallback_reason, "runtime_s": self.runtime_s}


def ground_truth(scenario, noise=None, mc_samples: int = TRUTH_SAMPLES, seed: int = TRUTH_SEED,
                 mc=None, progress=False) -> GroundTruth:
    """Exact at 100x the default tolerance, cross-checked against ``mc_samples`` plain MC runs
    (``mc``: precomputed (error, power) MC arrays of shape (iterations, m) to reuse)."""
    from . import core as uq
    from .analysis import propagate

    t0 = time.perf_counter()
    tol = default_tolerance() / 100.0
    truth = propagate(scenario, method="exact", noise=noise, tolerance=tol)
    e_t, p_t = truth.error[-1], truth.power[-1]
    if mc is None:
        bar = _bar(progress, mc_samples, f"ground truth MC {noise_name(scenario)}")
        err, pw = mc_paths(scenario, mc_samples, seed, noise, progress=bar)
        if bar is not None:
            bar.close()
        e_mc, p_mc = np.asarray(err[-1], float), np.asarray(pw[-1], float)
        del err, pw
    else:
        e_mc, p_mc = np.asarray(mc[0][-1], float), np.asarray(mc[1][-1], float)
        mc_samples = e_mc.size
    w1e = uq.wasserstein(e_t, e_mc)
    w1p = uq.wasserstein(p_t, p_mc)
    expected_e = expected_mc_w1(e_t, mc_samples)
    method, reason = str(getattr(e_t, "method", "exact")), ""
    if w1e > AGREEMENT_FACTOR * expected_e:
        # The exact result is not the truth here (its clamp linearisation drifts once the clamp holds
        # mass): measuring the rows against it would report its drift as their error. The MC sample is.
        reason = (f"the exact method is W1 {w1e:.2e} degC from {mc_samples:,}-sample MC, more than "
                  f"{AGREEMENT_FACTOR:g}x that MC's sampling error {expected_e:.2e}: the MC sample is the truth")
        e_t, p_t, method = uq.SampleDist(e_mc), uq.SampleDist(p_mc), f"mc ({mc_samples} samples)"
    return GroundTruth(noise=noise_name(scenario), tolerance=tol, method=method,
                       error=e_t, power=p_t, mc_samples=int(mc_samples), mc_seed=seed,
                       w1_error_vs_mc=w1e, w1_power_vs_mc=w1p,
                       expected_error_mc_w1=expected_e,
                       expected_power_mc_w1=expected_mc_w1(p_t, mc_samples),
                       gaussian_error_mc_w1=gaussian_mc_w1(float(e_t.std()), mc_samples),
                       runtime_s=time.perf_counter() - t0, mc_error=e_mc, mc_power=p_mc, fallback_reason=reason)


# --- rows --------------------------------------------------------------------------------------------
@dataclass
class Row:
    method: str                   # exact | ttr | mc
    n: int | None                 # ttr size N or mc samples m (None for exact)
    mode: str = ""                # ttr: 'independent' (the paper's pairwise arithmetic) or 'tracked'
    w1: list = field(default_factory=list)
    runtime_s: list = field(default_factory=list)
    deterministic: bool = False
    result_kind: str = ""
    dist: object = None           # the last repeat's steady-state error distribution (figures)
    theory_w1: float | None = None  # MC: expected sampling W1; ttr: Dirac floor 1.25 sigma / N
    paper: dict | None = None

    @property
    def label(self) -> str:
        if self.method == "ttr":
            return f"ttr N={self.n}" if self.mode == "independent" else f"ttr-{self.mode} N={self.n}"
        return {"exact": "exact", "mc": f"mc m={self.n}"}[self.method]

    @property
    def w1_mean(self):
        return float(np.mean(self.w1)) if self.w1 else math.nan

    @property
    def w1_std(self):
        return 0.0 if self.deterministic or len(self.w1) < 2 else float(np.std(self.w1, ddof=1))

    @property
    def ms_mean(self):
        return float(np.mean(self.runtime_s)) * 1e3

    @property
    def ms_std(self):
        return float(np.std(self.runtime_s, ddof=1)) * 1e3 if len(self.runtime_s) > 1 else 0.0

    def to_dict(self) -> dict:
        return {"method": self.method, "label": self.label, "n": self.n, "ttr_mode": self.mode or None, "repeats": len(self.runtime_s),
                "w1_mean": self.w1_mean, "w1_std": self.w1_std, "w1_std_is_zero_by_determinism": self.deterministic,
                "runtime_ms_mean": self.ms_mean, "runtime_ms_std": self.ms_std, "result_kind": self.result_kind,
                "theory_w1": self.theory_w1, "paper": self.paper}


def _measure(scenario, method, n, truth, noise, repeats, bar, mode=""):
    from . import core as uq
    from .analysis import propagate
    from . import paper_reference as ref

    row = Row(method, n, mode=mode, deterministic=method != "mc")
    reps = repeats
    if method == "mc" and n >= 100_000:
        reps = max(1, min(repeats, MAX_REPEATS_LARGE_MC))
    for r in range(reps):
        kw = {"exact": {}, "ttr": {"size": n, "ttr_mode": mode}, "mc": {"samples": n, "seed": 1 + r}}[method]
        t0 = time.perf_counter()
        res = propagate(scenario, method=method, noise=noise, **kw)
        d = res.error[-1]
        row.runtime_s.append(time.perf_counter() - t0)
        if method == "mc" or r == 0:
            row.w1.append(float(uq.wasserstein(d, truth.error)))
        row.dist = d
        del res
        if bar is not None:
            bar.update(1)
    if bar is not None and reps < repeats:
        bar.update(repeats - reps)
    row.result_kind = type(row.dist).__name__
    sigma = truth.sigma
    if method == "mc":
        row.theory_w1 = expected_mc_w1(truth.error, n)
    elif method == "ttr":
        row.theory_w1 = DIRAC_FLOOR_CONST * sigma / n
    paper_core = {"ttr": "laplace", "mc": "mc"}.get(method)
    if paper_core and truth.noise in ref.NOISES and mode != "tracked":
        row.paper = ref.lookup(truth.noise, paper_core, n)
    return row


def measure_rows(scenario, truth: GroundTruth, sizes=SIZES, samples=SAMPLES, repeats: int = 30,
                 noise=None, progress=False, ttr_modes=TTR_MODES) -> list[Row]:
    specs = ([("exact", None, "")] + [("ttr", int(n), mode) for mode in ttr_modes for n in sizes]
             + [("mc", int(m), "") for m in samples])
    bar = _bar(progress, len(specs) * repeats, f"Table 1 {truth.noise}")
    try:
        rows = [_measure(scenario, method, n, truth, noise, repeats, bar, mode) for method, n, mode in specs]
    finally:
        if bar is not None:
            bar.close()
    return rows


# --- speed-up ---------------------------------------------------------------------------------------
def speedup(rows: list[Row], ref: Row) -> dict:
    """THE speed-up figure (the one definition every output uses; see module docstring for the
    rule): MC time at ``ref``'s W1 divided by ``ref``'s time, over the MC rows of ``rows``.
    ``mc_samples`` lists the MC rows it rests on (``mc_samples_max`` the largest): a lower bound
    grows with the largest MC row, so the figure is always reported with them
    (:func:`speedup_text`)."""
    mc = sorted((r for r in rows if r.method == "mc"), key=lambda r: r.n)
    target = ref.w1_mean
    out = {"reference": ref.label, "reference_w1": target, "reference_ms": ref.ms_mean,
           "mc_samples": [r.n for r in mc], "mc_samples_max": mc[-1].n if mc else None}
    if not mc or not math.isfinite(target):
        return {**out, "ratio": None, "rule": "no MC rows"}
    for a, b in zip(mc, mc[1:]):
        if a.w1_mean >= target >= b.w1_mean and a.w1_mean > b.w1_mean and target > 0:
            f = (math.log(target) - math.log(a.w1_mean)) / (math.log(b.w1_mean) - math.log(a.w1_mean))
            ms = math.exp(math.log(a.ms_mean) + f * (math.log(b.ms_mean) - math.log(a.ms_mean)))
            return {**out, "ratio": ms / ref.ms_mean, "mc_ms_at_equal_w1": ms,
                    "mc_samples_at_equal_w1": math.exp(math.log(a.n) + f * (math.log(b.n) - math.log(a.n))),
                    "rule": f"MC time interpolated (log-log) at the reference's W1 between {a.label} and {b.label}",
                    "bound": "equal"}
    if mc[0].w1_mean <= target:
        return {**out, "ratio": mc[0].ms_mean / ref.ms_mean, "mc_ms_at_equal_w1": mc[0].ms_mean,
                "rule": f"even the smallest MC row ({mc[0].label}) is as accurate: its time / the reference's "
                        "(an upper bound on the speed-up)", "bound": "upper"}
    big = mc[-1]
    return {**out, "ratio": big.ms_mean / ref.ms_mean, "mc_ms_at_equal_w1": None,
            "rule": f"no MC row reaches the reference's W1; the largest ({big.label}, W1 {big.w1_mean:.2e}) "
                    "is still less accurate: its time / the reference's is a lower bound", "bound": "lower"}


def _count(n: int, unicode: bool) -> str:
    if unicode and n >= 10 ** 6 and math.log10(n).is_integer():
        return "10" + str(int(math.log10(n))).translate(str.maketrans("0123456789", "⁰¹²³⁴⁵⁶⁷⁸⁹"))
    return f"{n:,}".replace(",", " " if unicode else ",")


def speedup_text(s: dict, unicode: bool = False, rule: bool = False) -> str:
    """The one rendering of a :func:`speedup` figure, used by every output (bench, compare,
    demo, README): bound sign, ratio, and the MC rows it rests on, e.g.
    ``">= 653x over MC m = 256..1,000,000"``; ``rule=True`` appends how it was obtained."""
    if s.get("ratio") is None:
        return "- (no MC rows)"
    sign = {"lower": ">= ", "upper": "<= "}.get(s.get("bound"), "")
    x = "x"
    ratio = s["ratio"]
    num = f"{ratio:.0f}" if ratio >= 100 else f"{ratio:.1f}"
    ms = s["mc_samples"]
    rows = f"MC m = {_count(ms[0], unicode)}..{_count(ms[-1], unicode)}" if len(ms) > 1 else \
        f"MC m = {_count(ms[0], unicode)}"
    if unicode:
        sign = sign.replace(">=", "≥").replace("<=", "≤")
        x = "×"
        rows = rows.replace("..", " … ")
    out = f"{sign}{num}{x} over {rows}"
    return out + (f" ({s['rule']})" if rule else "")


# --- the whole table -----------------------------------------------------------------------------------
@dataclass
class Table1:
    scenario: str
    truth: GroundTruth
    rows: list
    repeats: int
    speedups: dict

    def row(self, label):
        return next(r for r in self.rows if r.label == label)

    def to_dict(self) -> dict:
        from . import paper_reference as ref
        return {"scenario": self.scenario, "noise": self.truth.noise, "repeats": self.repeats,
                "protocol": protocol_text(self.truth), "ground_truth": self.truth.to_dict(),
                "rows": [r.to_dict() for r in self.rows], "speedups": self.speedups,
                "paper": {"citation": ref.CITATION,
                          "rows": ref.table1(self.truth.noise) if self.truth.noise in ref.NOISES else [],
                          "equal_accuracy": ref.PAPER_EQUAL_ACCURACY.get(self.truth.noise),
                          "speedup_text": ref.PAPER_SPEEDUP_TEXT}}


def build(scenario, noise=None, repeats: int = 30, sizes=SIZES, samples=SAMPLES,
          truth_samples: int = TRUTH_SAMPLES, truth: GroundTruth | None = None, progress=False,
          ttr_modes=TTR_MODES) -> Table1:
    if truth is None:
        truth = ground_truth(scenario, noise, truth_samples, progress=progress)
    rows = measure_rows(scenario, truth, sizes, samples, repeats, noise, progress, ttr_modes)
    exact = next(r for r in rows if r.method == "exact")
    speedups = {"exact": speedup(rows, exact)}
    ttr_rows = [r for r in rows if r.method == "ttr"]
    if ttr_rows:
        best = min(ttr_rows, key=lambda r: (r.w1_mean, r.ms_mean))
        speedups["best_ttr"] = speedup(rows, best)
    return Table1(scenario.name, truth, rows, repeats, speedups)


# --- text ----------------------------------------------------------------------------------------------
def protocol_text(truth: GroundTruth) -> str:
    s = truth.sigma
    return (
        f"Ground truth: steady-state (last iteration) tracking-error distribution by the core's exact method at "
        f"tolerance {truth.tolerance:.0e} (100x tighter than the default), cross-checked against "
        f"{truth.mc_samples:,} plain Monte Carlo runs (analysis.simulate, seed {truth.mc_seed}): "
        f"W1(truth, MC) = {truth.w1_error_vs_mc:.2e} degC against the MC's own expected sampling error "
        f"{truth.expected_error_mc_w1:.2e} (sqrt(2/(pi m))*int sqrt(F(1-F)) dx; 1.29 sigma/sqrt(m) = "
        f"{truth.gaussian_error_mc_w1:.2e}) -> {'agree' if truth.agrees else 'DISAGREE'} "
        f"(criterion: within {AGREEMENT_FACTOR:g}x); power: W1 {truth.w1_power_vs_mc:.2e} W vs "
        f"{truth.expected_power_mc_w1:.2e} W expected -> "
        + (f"The truth used: {truth.method}, because {truth.fallback_reason}; the rows' W1 then include "
           "that sample's own sampling error. " if truth.fallback_reason else "")
        + ("agree. " if truth.power_agrees else
           "above the MC's sampling error (the exact method linearises the clamp at p_max where it "
           "propagates it; the error distribution is unaffected). ") +
        "Each row: W1 between the method's full output (numerical cdf for exact, weighted atoms for ttr, "
        "empirical samples for mc) and the truth's cdf, mean +- std over the repeats (exact and ttr are "
        "deterministic: their W1 repeat std is 0 by construction); run time = the whole "
        "200-iteration analysis (analysis.propagate incl. the last iteration's distributions), "
        "time.perf_counter, mean +- std over the repeats. 'theory' = expected MC sampling W1 for mc rows, "
        f"the Dirac-mixture floor 1.25 sigma/N (sigma = {s:.3f} degC) for ttr rows. The paper's figures "
        "(its Table 1, 30 repeats, its hardware) were measured by another protocol: its Laplace W1 lie "
        "below the Dirac-mixture floor.")


def _fmt(v, digits=3):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}e}" if (abs(v) < 1e-3 and v != 0) else f"{v:.{digits + 1}f}" if abs(v) < 1 else f"{v:.{digits}g}"


def markdown(table: Table1) -> str:
    """The table as Markdown (ours beside the paper's), with the speed-ups below it."""
    lines = ["| method | N / m | W1 to truth (degC), mean ± std | theory | run time (ms), mean ± std | "
             "result | paper W1 (degC) | paper time (ms) |",
             "|---|---:|---:|---:|---:|---|---:|---:|"]
    for r in table.rows:
        p = r.paper or {}
        w1 = f"{r.w1_mean:.2e} ± {r.w1_std:.1e}" + (" (det.)" if r.deterministic else "")
        paper_w1 = f"{p['w1_mean']:.5f} ± {p['w1_std']:.5f}" if p else "-"
        paper_t = f"{p['runtime_ms_mean']:.1f} ± {p['runtime_ms_std']:.1f}" if p else "-"
        lines.append(f"| {r.method}{(' (' + r.mode + ')') if r.mode else ''} | {r.n if r.n is not None else '-'} | {w1} | "
                     f"{(f'{r.theory_w1:.2e}' if r.theory_w1 is not None else '-')} | "
                     f"{r.ms_mean:.2f} ± {r.ms_std:.2f} | {r.result_kind} | {paper_w1} | {paper_t} |")
    lines.append("")
    for s in table.speedups.values():
        if s.get("ratio") is None:
            continue
        lines.append(f"- speed-up of {s['reference']} (W1 {s['reference_w1']:.2e}, {s['reference_ms']:.2f} ms) "
                     f"at equal W1: **{speedup_text(s, unicode=True)}** — {s['rule']}.")
    return "\n".join(lines)


def text(table: Table1) -> str:
    """Plain-text rendering for the terminal."""
    out = [f"{'method':<18} {'W1 mean':>10} {'W1 std':>9} {'theory':>9} {'ms mean':>10} {'ms std':>8} | "
           f"{'paper W1':>9} {'paper ms':>9}"]
    for r in table.rows:
        p = r.paper or {}
        out.append(f"{r.label:<18} {r.w1_mean:>10.2e} {r.w1_std:>9.1e} "
                   f"{(f'{r.theory_w1:.2e}' if r.theory_w1 is not None else '-'):>9} {r.ms_mean:>10.2f} "
                   f"{r.ms_std:>8.2f} | {(format(p['w1_mean'], '.5f') if p else '-'):>9} "
                   f"{(format(p['runtime_ms_mean'], '.1f') if p else '-'):>9}")
    for s in table.speedups.values():
        if s.get("ratio") is None:
            continue
        out.append(f"speed-up {s['reference']}: {speedup_text(s, rule=True)}")
    return "\n".join(out)
