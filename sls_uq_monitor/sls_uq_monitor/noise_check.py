"""Innovations of the live loop and a sequential check of the assumed measurement noise. Pure, no ROS.

Innovation
----------
The model's prediction of the true ROI temperature at tick k is deterministic given the powers the
controller commanded before it: x_0 = the model's initial state, x_{j+1} = a x_j + b P_j (the
control model's own ``step``), prediction_k = output(x_k). The innovation is

    nu_k = measured_k - prediction_k

(``InnovationTracker``). With a right model nu_k is the measurement error of tick k plus the
model's own error, and the measurement errors are independent draws of the noise law (one per
frame). The identified model's error on the paper's grid plant is below 0.008 degC at every tick of
a 1500-tick closed-loop run (measured; tests/test_noise_check.py checks 600 ticks against
``MODEL_ERROR``), against a noise std of 0.5 degC.

The check
---------
Under the assumed noise law F (the sum of the ROI error terms, ``NoiseLaw``, widened by the model's
error ``MODEL_ERROR``), u_k = F(nu_k) are iid uniform and z_k = Phi^-1(u_k) iid standard normal.
Eight one-sided CUSUMs (Page 1954: S_k = max(0, S_{k-1} + x_k), alarm when S_k >= h) watch z_k
for the departures a person can act on:

====================  ============================================================  ======
statistic             increment x_k (log-likelihood ratio of an alternative for z)  h
====================  ============================================================  ======
biased high / low     +-z - 1/2              (z ~ N(+-1, 1): a bias of one std)     18
noisier / quieter     log-LR of N(0, s^2) vs N(0, 1), s = 1.5 / 1/1.5               18
lighter / heavier     log-LR of the unit-variance generalised normal of shape 4 /   18
tails                 shape 1 (Laplace) vs N(0, 1)
skewed right / left   +-sqrt(7) P_3(2u - 1) - 1/4 (Neyman's smooth component 3)     38
====================  ============================================================  ======

A likelihood-ratio CUSUM is the fastest detector of its alternative for a given false-alarm rate
(Lorden 1971); the skewness component is a bounded score (Legendre polynomial of u) because no one
skewed alternative is natural. Thresholds were chosen by simulation under the model
(``python -m sls_uq_monitor.noise_check --calibrate``): over 1000 runs of 10^5 ticks no
statistic reached its threshold (the largest maxima: 16.9 of 18 and 33.3 of 38; 99.9 % quantiles
16.0 and 30.6). Measured detection delays (300 runs each): a bias of +1 std median 34 / 95 % 61
ticks; std x 1.5: 77 / 153; uniform noise assumed Gaussian of the same std: 230 / 298; Laplace
assumed Gaussian: 243 / 415.

A per-run offset
----------------
Error terms drawn once per run (``ErrorTerm.per_run``: the emissivity of a ``noise: mlx90640``
camera) add one offset d to every innovation, nu_k = d + eta_k, so the nu_k are not independent
draws of one law. The check then splits them: the *recursive residuals*
r_k = (nu_k - mean(nu_1 .. nu_{k-1})) sqrt((k-1)/k) do not contain d and are iid draws of the
per-tick law (exactly for a Gaussian per-tick law; the eight CUSUMs watch them as above), and the
running mean of the innovations must lie in the range the per-run law allows: its 1e-4 and 1 - 1e-4
quantiles widened by MODEL_ERROR + 4 std(eta) / sqrt(k) (score = distance from the range's centre
/ its half-width: >= 1 outside, WARN; >= 2 ERROR). Measured on the grid plant's mlx90640 loop: six
600-tick runs, largest score 0.40 (the same innovations against the sum of all terms as one
per-tick law alarm within a few ticks).

Level: WARN once a statistic reaches its threshold h, ERROR at 2 h (twice the evidence); the
message names the departure and the figures behind it, e.g. "measurement noise inconsistent with
the model after 140 ticks (noisier than assumed): innovations std 0.74 degC vs assumed 0.50
degC" -- the innovation statistics over the last ``SUMMARY_WINDOW`` ticks.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy import special

from sls_thermal_plant.measurement_noise import ErrorTerm

SUMMARY_WINDOW = 500     # ticks of innovations behind the mean/std/skewness/kurtosis in messages
#: degC: the model's own error in the innovation (< 0.008 degC on the paper's grid plant, measured in
#: tests/test_noise_check.py). The check tests the law of noise + U(-MODEL_ERROR, MODEL_ERROR): for a
#: law with bounded support (uniform noise) an innovation a few mK past its edge is then unlikely,
#: not impossible -- without it, such innovations alarm the check at nominal within ~2000 ticks.
MODEL_ERROR = 0.01
_SMOOTH_NODES, _SMOOTH_WEIGHTS = np.polynomial.legendre.leggauss(8)
_U_CLIP = 1e-9           # PIT values kept inside [1e-9, 1 - 1e-9]: |z| <= 6, bounded increments


def _gennorm_unit(beta: float):
    """(log normalising constant, scale) of the unit-variance generalised normal of shape beta."""
    alpha = math.sqrt(math.gamma(1.0 / beta) / math.gamma(3.0 / beta))
    return math.log(beta / (2.0 * alpha * math.gamma(1.0 / beta))), alpha


_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_LIGHT = _gennorm_unit(4.0)   # shape 4: lighter tails than a Gaussian (kurtosis 2.19)
_HEAVY = _gennorm_unit(1.0)   # shape 1: the Laplace law (kurtosis 6)
_S = 1.5                      # the scale alternatives: std x 1.5 and / 1.5


@dataclass(frozen=True)
class Statistic:
    name: str          # the departure, as the message says it ("noisier than assumed")
    threshold: float
    shows: str         # which innovation moment the message quotes: mean | std | skewness | kurtosis


STATISTICS = (
    Statistic("biased high", 18.0, "mean"),
    Statistic("biased low", 18.0, "mean"),
    Statistic("noisier than assumed", 18.0, "std"),
    Statistic("quieter than assumed", 18.0, "std"),
    Statistic("lighter tails than assumed", 18.0, "kurtosis"),
    Statistic("heavier tails than assumed", 18.0, "kurtosis"),
    Statistic("skewed right", 38.0, "skewness"),
    Statistic("skewed left", 38.0, "skewness"),
)
THRESHOLDS = np.array([s.threshold for s in STATISTICS])


def increments(u) -> np.ndarray:
    """The CUSUM increments of PIT values ``u`` (scalar or array): shape (..., 8), in the order of
    ``STATISTICS``."""
    u = np.clip(np.asarray(u, dtype=float), _U_CLIP, 1.0 - _U_CLIP)
    z = special.ndtri(u)
    z2 = z * z
    g3 = math.sqrt(7.0) * special.eval_legendre(3, 2.0 * u - 1.0)
    light_c, light_a = _LIGHT
    heavy_c, heavy_a = _HEAVY
    base = _LOG_SQRT_2PI + 0.5 * z2
    return np.stack([
        z - 0.5, -z - 0.5,
        -math.log(_S) + 0.5 * (1.0 - 1.0 / _S**2) * z2,
        math.log(_S) + 0.5 * (1.0 - _S**2) * z2,
        light_c - (np.abs(z) / light_a) ** 4 + base,
        heavy_c - np.abs(z) / heavy_a + base,
        g3 - 0.25, -g3 - 0.25,
    ], axis=-1)


def cusum_paths(u) -> np.ndarray:
    """All eight CUSUM paths S_k of a sequence of PIT values at once (shape (n, 8)); the same numbers
    as feeding :class:`NoiseCheck` one value at a time (Lindley's recursion as a running minimum:
    S_k = C_k - min(0, min_{j<=k} C_j), C the cumulative sum of increments)."""
    c = np.cumsum(increments(u), axis=0)
    return c - np.minimum.accumulate(np.minimum(c, 0.0), axis=0)


@dataclass(frozen=True)
class NoiseLaw:
    """The assumed law of one tick's measurement error: cdf and moments, and what it is.

    ``cdf`` is the law's own; ``pit`` is what the check uses: the cdf of the law plus the model's
    error U(-MODEL_ERROR, MODEL_ERROR) (8-node Gauss-Legendre average of the cdf over the window)."""

    cdf: object          # callable: x -> F(x), vectorised
    mean: float
    std: float
    skewness: float
    kurtosis: float      # Pearson (3 for a Gaussian)
    describe: str

    @classmethod
    def from_scipy(cls, dist, describe: str) -> "NoiseLaw":
        m, v, s, k = (float(x) for x in dist.stats(moments="mvsk"))
        return cls(dist.cdf, m, math.sqrt(v), s, k + 3.0, describe)

    def quantile(self, q: float) -> float:
        """x with cdf(x) = q (bisection: the law's cdf may be a table of the core's)."""
        from scipy.optimize import brentq
        lo, hi = self.mean - 40 * self.std, self.mean + 40 * self.std
        return float(brentq(lambda x: float(self.cdf(x)) - q, lo, hi, xtol=1e-12 * max(self.std, 1e-300)))

    def pit(self, x):
        x = np.asarray(x, dtype=float)
        shifted = x[..., None] + MODEL_ERROR * _SMOOTH_NODES
        return np.clip(np.asarray(self.cdf(shifted)) @ (_SMOOTH_WEIGHTS / 2.0), 0.0, 1.0)

    @classmethod
    def from_terms(cls, terms, describe: str) -> "NoiseLaw | None":
        """The law of the sum of independent ``ErrorTerm``s (``measurement_noise``): one term is its
        own scipy law; a sum is computed by the core's exact method (characteristic functions). None
        for no terms (no noise assumed)."""
        terms = list(terms)
        if not terms:
            return None
        if len(terms) == 1 and hasattr(terms[0].distribution, "stats"):   # a scipy law (not a sample array)
            return cls.from_scipy(terms[0].distribution, describe)
        from . import analysis
        from . import core as uq
        from .core.forms import release_sources
        value = analysis.total(analysis.noise_sources(terms))
        d = uq.evaluate(value, method="exact")
        law = cls(np.vectorize(lambda x: float(d.cdf(x))), float(d.mean()), float(d.std()), float(d.skewness()),
                  float(d.kurtosis()), describe)
        release_sources(value.source_ids())
        return law


def learned_noise_terms(innovations, last_tick: int):
    """The error terms of a noise learned from ``innovations`` (collected up to ``last_tick``): one
    term, their empirical law, standing for all the ROI error terms together (the innovations hold
    them all). The sample array is read-only, so the core builds its empirical source once and every
    tick's new source shares it."""
    samples = np.array(innovations, dtype=float)
    samples.setflags(write=False)
    what = (f"learned from {samples.size} innovations up to tick {last_tick} (mean {samples.mean():+.3f}, "
            f"std {samples.std(ddof=1):.3f} degC)")
    return (ErrorTerm(what, samples),)


class InnovationTracker:
    """The model's prediction of the true ROI temperature from the commanded powers (module
    docstring); ticks are fed in order."""

    def __init__(self, model):
        self.model = model
        self.x = model.x0
        self.tick = 0                 # the tick whose prediction ``prediction()`` gives
        self.last_power = None

    def prediction(self) -> float:
        return float(self.model.output(self.x))

    def skip_to(self, tick: int, fallback_power: float) -> None:
        """Advance over ticks without a status (missed frames) on the last commanded power (what the
        plant holds), or ``fallback_power`` before any."""
        while self.tick < tick:
            self.advance(self.last_power if self.last_power is not None else fallback_power)

    def innovation(self, measured: float) -> float:
        return float(measured) - self.prediction()

    def advance(self, power: float) -> None:
        self.x = self.model.step(self.x, float(power))
        self.last_power = float(power)
        self.tick += 1


@dataclass(frozen=True)
class Verdict:
    level: int          # 0 OK, 1 WARN, 2 ERROR (diagnostic_msgs levels)
    message: str
    values: list        # [(key, value)]


#: The per-run offset's range: these quantiles of its law (module docstring, "A per-run offset").
OFFSET_TAIL = 1e-4


class NoiseCheck:
    """The sequential check of the innovations against ``law`` (module docstring); ``offset_law``:
    the law of the error terms drawn once per run (their sum), None when every term is per tick."""

    def __init__(self, law: NoiseLaw | None, offset_law: NoiseLaw | None = None):
        self.law = law
        self.offset_law = offset_law if law is not None else None
        self.s = np.zeros(len(STATISTICS))
        self.checked = 0
        self.first_alarm = None          # checked-count when a statistic first reached its threshold
        self._recent = deque(maxlen=SUMMARY_WINDOW)
        self.last_pit = -1.0
        self._sum, self._n = 0.0, 0      # innovations so far (their running mean: the offset)
        self.offset_score = 0.0
        if self.offset_law is not None:
            self.offset_range = (offset_law.quantile(OFFSET_TAIL), offset_law.quantile(1.0 - OFFSET_TAIL))

    def update(self, innovation: float) -> float:
        """Feed one innovation; returns the PIT value of what is tested: F(innovation), or with a
        per-run offset F(recursive residual) (-1 for the first innovation then, and when no noise
        is assumed)."""
        if self.law is None or not math.isfinite(innovation):
            self.last_pit = -1.0
            return self.last_pit
        x = float(innovation)
        u = -1.0
        if self.offset_law is None:
            u = float(self.law.pit(x))
            self._recent.append(x)
        elif self._n > 0:
            r = (x - self._sum / self._n) * math.sqrt(self._n / (self._n + 1.0))
            u = float(self.law.pit(r))
            self._recent.append(r)   # what is tested: the figures in the messages are its
        self._sum += x
        self._n += 1
        if u >= 0.0:
            self.s = np.maximum(0.0, self.s + increments(u))
            self.checked += 1
        if self.offset_law is not None:
            lo, hi = self.offset_allowed()
            self.offset_score = abs(self._sum / self._n - 0.5 * (lo + hi)) / (0.5 * (hi - lo))
        if self.first_alarm is None and self.score() >= 1.0:
            self.first_alarm = self._n
        self.last_pit = u
        return u

    def offset_allowed(self) -> tuple[float, float]:
        """The range the running mean of the innovations may lie in (module docstring)."""
        lo, hi = self.offset_range
        w = MODEL_ERROR + 4.0 * self.law.std / math.sqrt(max(self._n, 1))
        return lo - w, hi + w

    def score(self) -> float:
        """max_i S_i / h_i (and the per-run offset's score): >= 1 is an alarm (WARN), >= 2 ERROR."""
        return max(float(np.max(self.s / THRESHOLDS)), self.offset_score)

    def innovation_moments(self) -> dict:
        x = np.asarray(self._recent)
        if x.size < 2:
            return {"mean": float(x.mean()) if x.size else 0.0, "std": 0.0, "skewness": 0.0, "kurtosis": 3.0}
        sd = float(x.std(ddof=1))
        c = x - x.mean()
        m2 = float(np.mean(c * c))
        return {"mean": float(x.mean()), "std": sd,
                "skewness": float(np.mean(c**3) / m2**1.5) if m2 > 0 else 0.0,
                "kurtosis": float(np.mean(c**4) / m2**2) if m2 > 0 else 3.0}

    def verdict(self) -> Verdict:
        if self.law is None:
            return Verdict(0, "not checked: the monitor assumes no measurement noise", [("checked_ticks", 0)])
        law = self.law
        got = self.innovation_moments()
        ratio = self.s / THRESHOLDS
        i = int(np.argmax(ratio))
        score = float(ratio[i])
        values = [("checked_ticks", self.checked), ("score", score), ("assumed", law.describe),
                  ("innovation_mean", got["mean"]), ("innovation_std", got["std"]),
                  ("innovation_skewness", got["skewness"]), ("innovation_kurtosis", got["kurtosis"]),
                  ("assumed_mean", law.mean), ("assumed_std", law.std)]
        values += [(f"cusum {s.name}", float(v)) for s, v in zip(STATISTICS, self.s)]
        window = min(self.checked, SUMMARY_WINDOW)
        offset = ""
        if self.offset_law is not None:
            lo, hi = self.offset_allowed()
            mean = self._sum / max(self._n, 1)
            values += [("offset", mean), ("offset_allowed_lo", lo), ("offset_allowed_hi", hi),
                       ("offset_score", self.offset_score)]
            offset = f", per-run offset {mean:+.2f} degC (allowed {lo:+.2f} .. {hi:+.2f})"
            if self.offset_score >= max(1.0, score):
                return Verdict(2 if self.offset_score >= 2.0 else 1,
                               f"measurement noise inconsistent with the model after {self.first_alarm} ticks "
                               f"(offset outside the per-run range): innovations mean {mean:+.2f} degC outside "
                               f"{lo:+.2f} .. {hi:+.2f} degC (assumed {law.describe})", values)
        what = "innovations" if self.offset_law is None else "innovations less the run's offset"
        if score < 1.0:
            # the text before ':' is the message class (monitor.health publishes when it changes): no counts in it
            return Verdict(0, f"consistent with the assumed noise: {law.describe}, {self.checked} ticks checked, "
                              f"{what} mean {got['mean']:+.3g} degC, std {got['std']:.3g} degC (assumed "
                              f"{law.mean:+.3g}, {law.std:.3g}; last {window} ticks){offset}", values)
        stat = STATISTICS[i]
        unit = " degC" if stat.shows in ("mean", "std") else ""
        sign = "+" if stat.shows == "mean" else ""
        ref = getattr(law, stat.shows)
        # two decimals, or three significant digits for a small law (the sensor's ~0.01 degC per tick)
        fmt = f"{{:{sign}.2f}}" if abs(ref) >= 0.1 or ref == 0 or stat.shows not in ("mean", "std") \
            else f"{{:{sign}.3g}}"
        figures = (f"{what} {stat.shows} {fmt.format(got[stat.shows])}{unit} vs assumed "
                   f"{fmt.format(ref)}{unit}")
        return Verdict(2 if score >= 2.0 else 1,
                       f"measurement noise inconsistent with the model after {self.first_alarm} ticks ({stat.name}): "
                       f"{figures} (last {window} ticks; assumed {law.describe})", values)


def noise_check_for(terms, noise_spec: str) -> NoiseCheck:
    """The check of the monitor's assumed error terms: the per-tick terms' law, and the law of the
    per-run terms as the offset's (fresh draws of them: the laws' sources are released after)."""
    tick = [t for t in terms if not t.per_run]
    run = [t.next_run() for t in terms if t.per_run]
    describe = " + ".join([noise_spec, *(t.what.split(" (")[0] for t in terms if not t.what.startswith("per-frame"))])
    law = NoiseLaw.from_terms(tick, describe) if tick else None
    if law is None:
        return NoiseCheck(None)
    return NoiseCheck(law, NoiseLaw.from_terms(run, describe) if run else None)


def calibrate(runs: int = 1000, ticks: int = 100_000, seed: int = 0):
    """Maxima of every statistic over ``runs`` simulated runs of ``ticks`` ticks under the model
    (PIT values iid uniform): how the thresholds were chosen. Returns an array (runs, 8)."""
    rng = np.random.default_rng(seed)
    return np.array([cusum_paths(rng.random(ticks)).max(axis=0) for _ in range(runs)])


def _main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m sls_uq_monitor.noise_check",
                                 description="Simulate the noise check under the model: the largest value of each "
                                             "statistic over many runs, against its threshold.")
    ap.add_argument("--calibrate", action="store_true", help="run the calibration (default action)")
    ap.add_argument("--runs", type=int, default=1000, help="simulated runs (default: %(default)s)")
    ap.add_argument("--ticks", type=int, default=100_000, help="ticks per run (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    mx = calibrate(args.runs, args.ticks, args.seed)
    print(f"{args.runs} runs x {args.ticks} ticks under the model: runs with an alarm "
          f"{int((mx >= THRESHOLDS).any(axis=1).sum())}")
    for s, col in zip(STATISTICS, mx.T):
        print(f"  {s.name:28s} threshold {s.threshold:5.1f}  max {col.max():6.2f}  99 % {np.quantile(col, 0.99):6.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
