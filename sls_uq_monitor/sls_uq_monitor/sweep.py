"""`sls-uq sweep`: gains x measurement-noise families x plant-parameter uncertainty x seeds, on Dask.

A **point** is one combination (Kp, Ki, Kd, noise, gain factor, time-constant factor). Per point:

* **Prediction** (depends on the gains and the noise only, computed once per such pair and shared
  by its points): ``analysis.propagate(method="exact")`` of the *nominal* loop -- the scenario's
  identified control model, the PID with those gains, the noise spec as the camera's per-frame
  error eps_t (the scenario's pixel noise and rounding, if any, stay). Figures, per tick k:
  error and power 5 % / 95 % quantiles (the 90 % bands), P(|E| <= settle band), and the clamp
  mass P(P = p_min) + P(P = p_max). From them: ``pred_settling_tick`` (first tick after which
  P(|E| <= band) >= settle probability at every later tick; -1 if never within the run),
  ``pred_power_band`` (width of the last tick's central 95 % power interval), ``pred_clamp_mass``
  (largest clamp mass over the ticks), ``pred_error_std`` / ``pred_power_mean`` (last tick).
* **Realisation**, per seed: ``runs`` seeded Monte Carlo runs of the closed loop on the **true
  plant**, which differs from the model the controller was tuned on: its static gain K and time
  constant tau are the model's times ``gain_factor`` and ``tau_factor`` (a = exp(-dt/tau'),
  b = K'(1 - a); the heater offset and the initial temperature are unchanged). The loop is
  ``analysis.loop_step`` (the one definition of a tick) on that model; the noise is
  ``analysis.sample_noise(..., seed=seed)``. The same figures from the samples (settling tick,
  95 % power band width, largest share of runs at a clamp, last tick's error std and power mean),
  and how often the realised error / power fall inside the prediction's 90 % bands: over all
  ticks and runs (``error_in_band``, ``power_in_band``) and at the last tick (``*_in_band_last``).
  With both factors 1 the realisation is a Monte Carlo check of the prediction (about 0.90).

**Determinism.** A row depends only on the scenario, its point, its seed and the settings
(``runs``, ``iterations``, settle band / probability): the Monte Carlo noise is drawn from
``numpy.random.default_rng(seed)`` (through ``analysis.sample_noise``), the same stream for every
gain set and plant of that seed and noise (common random numbers: differences between gains are
not sampling noise). No state is carried between tasks except the prediction, which is itself
deterministic, so a run on a cluster writes the same table as ``--serial``, bit for bit.

**Robustness.** Tasks run on ``dask.distributed`` (a LocalCluster by default, or ``--scheduler``);
a lost worker's tasks are rerun by the scheduler (its predictions too: the client holds their
futures). Each finished point's rows are appended to the CSV table and flushed at once, so an
interrupted sweep continues with ``--resume``; at the end the table is rewritten in grid order.
Pure Python (no ROS).
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import itertools
import json
import math
import os
import sys
import time
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

PREDICTION_FIELDS = ("pred_method", "pred_settling_tick", "pred_power_band", "pred_power_mean", "pred_clamp_mass",
                     "pred_error_std")
REALISED_FIELDS = ("settling_tick", "power_band", "power_mean", "clamp_share", "error_std", "error_in_band",
                   "power_in_band", "error_in_band_last", "power_in_band_last")
POINT_FIELDS = ("kp", "ki", "kd", "noise", "gain_factor", "tau_factor")
COLUMNS = (*POINT_FIELDS, "seed", *PREDICTION_FIELDS, *REALISED_FIELDS)
INT_COLUMNS = {"seed", "pred_settling_tick", "settling_tick"}
STR_COLUMNS = {"noise", "pred_method"}
TABLE = "sweep.csv"
META = "sweep-meta.json"
BAND_LEVELS = (0.05, 0.95)   # the prediction's 90 % bands
POWER_BAND = 0.95            # the steady-state power band: central 95 % interval of the last tick


@dataclass(frozen=True)
class Settings:
    """What every point of a sweep shares (a resumed sweep must use the same)."""

    scenario_yaml: str
    scenario_name: str
    iterations: int
    runs: int
    settle_band: float
    settle_prob: float

    def as_meta(self) -> dict:
        return {"scenario": self.scenario_name, "scenario_sha1": hashlib.sha1(self.scenario_yaml.encode()).hexdigest(),
                "iterations": self.iterations, "runs": self.runs, "settle_band": self.settle_band,
                "settle_prob": self.settle_prob}


@dataclass(frozen=True)
class Point:
    kp: float
    ki: float
    kd: float
    noise: str
    gain_factor: float
    tau_factor: float

    @property
    def gains(self) -> tuple:
        return (self.kp, self.ki, self.kd, self.noise)


# --- the models a point runs -----------------------------------------------------------------------
@lru_cache(maxsize=64)
def _scenario(yaml_text: str, name: str, kp: float, ki: float, kd: float, iterations: int):
    from .scenario import parse_scenario
    base = parse_scenario(yaml_text, name)
    return base.with_overrides(iterations=iterations, pid_controller={"kp": kp, "ki": ki, "kd": kd})


@lru_cache(maxsize=64)
def _noise(spec: str):
    from sls_thermal_plant.measurement_noise import frame_error_distribution, parse_noise_spec
    return frame_error_distribution(*parse_noise_spec(spec))


def true_plant(model, gain_factor: float, tau_factor: float):
    """The true plant: ``model`` (a ControlModel) with its static gain and time constant scaled,
    discretised like ``ControlModel.from_identified`` (factors 1 give ``model``'s a and b exactly)."""
    tau = model.time_constant * tau_factor
    gain = model.gain * gain_factor
    a = math.exp(-model.dt / tau)
    return replace(model, a=a, b=gain * (1 - a), gain=gain, time_constant=tau,
                   origin=f"{model.origin}; true plant: gain x{gain_factor:g}, tau x{tau_factor:g}")


def settling_tick(inside: np.ndarray, prob: float) -> int:
    """First tick after which ``inside`` (P(|E| <= band) per tick) stays >= ``prob``; -1 if the
    last tick's is below it (``tune.settling``, the one definition, with -1 for never)."""
    from .tune import settling
    tick, _ = settling(inside, prob)
    return -1 if tick is None else tick


def predict(settings: Settings, kp: float, ki: float, kd: float, noise: str) -> dict:
    """The exact analysis of the nominal loop for these gains and noise (module docstring):
    per-tick bands (arrays) and the prediction's figures. Bit-identical wherever it runs: the
    core's results depend only on their inputs (tests/test_core_registry.py), and BLAS runs in one
    thread here as on a Dask worker (the order of its sums depends on the thread count: ~1e-13
    relative in a Laplace analysis's power interval)."""
    from threadpoolctl import threadpool_limits
    with threadpool_limits(1):   # BLAS sums in one thread's order, wherever it runs (Dask sets 1 thread)
        return _predict(settings, kp, ki, kd, noise)


def _predict(settings: Settings, kp: float, ki: float, kd: float, noise: str) -> dict:
    from .analysis import propagate
    from .tune import clamp_mass, within_probability
    scenario = _scenario(settings.scenario_yaml, settings.scenario_name, kp, ki, kd, settings.iterations)
    res = propagate(scenario, method="exact", noise=_noise(noise), iterations=settings.iterations)
    n, pid, band = settings.iterations, scenario.pid, settings.settle_band
    bands = np.empty((n, 4))
    inside, clamp = np.empty(n), np.empty(n)
    for k in range(n):
        e, p = res.error[k], res.power[k]
        bands[k] = [*(float(e.quantile(q)) for q in BAND_LEVELS), *(float(p.quantile(q)) for q in BAND_LEVELS)]
        inside[k] = within_probability(e, band)
        clamp[k] = clamp_mass(p, pid.p_min, pid.p_max)
    lo, hi = res.power[n - 1].interval(POWER_BAND)
    methods = sorted({str(res.error[n - 1].method), str(res.power[n - 1].method)})
    figures = {"pred_method": "+".join(methods), "pred_settling_tick": settling_tick(inside, settings.settle_prob),
               "pred_power_band": float(hi - lo), "pred_power_mean": float(res.power[n - 1].mean()),
               "pred_clamp_mass": float(clamp.max()), "pred_error_std": float(res.error[n - 1].std())}
    return {"bands": bands, "figures": figures}


def realise(settings: Settings, point: Point, seed: int, prediction: dict) -> dict:
    """One seed's Monte Carlo of the true plant's loop and its figures against the prediction."""
    from .analysis import sample_noise, simulate
    scenario = _scenario(settings.scenario_yaml, settings.scenario_name, point.kp, point.ki, point.kd,
                         settings.iterations)
    model = true_plant(scenario.control_model(), point.gain_factor, point.tau_factor)
    noise = sample_noise(scenario, settings.runs, seed, _noise(point.noise), settings.iterations)
    err, pw = simulate(scenario, noise, model=model)
    b = prediction["bands"]
    e_in = (err >= b[:, 0:1]) & (err <= b[:, 1:2])
    p_in = (pw >= b[:, 2:3]) & (pw <= b[:, 3:4])
    inside = np.mean(np.abs(err) <= settings.settle_band, axis=1)
    at_clamp = np.mean((pw <= scenario.pid.p_min) | (pw >= scenario.pid.p_max), axis=1)
    lo, hi = np.quantile(pw[-1], [(1 - POWER_BAND) / 2, (1 + POWER_BAND) / 2])
    return {"settling_tick": settling_tick(inside, settings.settle_prob), "power_band": float(hi - lo),
            "power_mean": float(pw[-1].mean()), "clamp_share": float(at_clamp.max()),
            "error_std": float(err[-1].std(ddof=1)), "error_in_band": float(e_in.mean()),
            "power_in_band": float(p_in.mean()), "error_in_band_last": float(e_in[-1].mean()),
            "power_in_band_last": float(p_in[-1].mean())}


def run_point(settings: Settings, point: Point, seeds: tuple, prediction: dict) -> list[dict]:
    """The table's rows of one point, one per seed (a Dask task)."""
    from threadpoolctl import threadpool_limits
    base = {**vars(point), **prediction["figures"]}
    with threadpool_limits(1):
        return [{**base, "seed": int(s), **realise(settings, point, int(s), prediction)} for s in seeds]


# --- the grid --------------------------------------------------------------------------------------
def parse_values(text: str, option: str, positive: bool = False) -> list[float]:
    """``a,b,c`` or ``start:stop:n`` (n evenly spaced values, both ends included) -> floats;
    ValueError naming ``option``."""
    text = str(text).strip()
    if not text:
        raise ValueError(f"{option}: empty list")
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise ValueError(f"{option}: a range is start:stop:n, got {text!r}")
        try:
            start, stop, n = float(parts[0]), float(parts[1]), int(parts[2])
        except ValueError:
            raise ValueError(f"{option}: a range is start:stop:n with an integer n, got {text!r}") from None
        if n < 1:
            raise ValueError(f"{option}: a range needs n >= 1 values, got {n}")
        values = [start] if n == 1 else np.linspace(start, stop, n).tolist()
    else:
        items = [v.strip() for v in text.split(",")]
        if any(not v for v in items):
            raise ValueError(f"{option}: empty entry in {text!r}")
        try:
            values = [float(v) for v in items]
        except ValueError:
            raise ValueError(f"{option}: values must be numbers separated by commas, got {text!r}") from None
    for v in values:
        if not math.isfinite(v):
            raise ValueError(f"{option}: {v!r} is not a finite number")
        if positive and v <= 0:
            raise ValueError(f"{option}: factors must be > 0, got {v!r}")
    return list(dict.fromkeys(float(v) for v in values))   # order kept, duplicates dropped


def build_grid(args, scenario) -> tuple[list[Point], tuple]:
    """The points (grid order: kp, ki, kd, noise, gain factor, tau factor) and seeds of ``args``;
    ValueError naming the bad option."""
    from sls_thermal_plant.measurement_noise import format_noise_spec, parse_noise_spec
    gains = {}
    for name in ("kp", "ki", "kd"):
        text = getattr(args, name)
        gains[name] = [getattr(scenario.pid, name)] if text is None else parse_values(text, f"--{name}")
        for v in gains[name]:
            try:
                replace(scenario.pid, **{name: v})
            except ValueError as exc:
                raise ValueError(f"--{name}: {exc}") from None
    noises = args.noise or [format_noise_spec(scenario.camera.noise, scenario.camera.noise_parameters)]
    for spec in noises:
        try:
            name, _ = parse_noise_spec(spec)
        except ValueError as exc:
            raise ValueError(f"--noise: {exc}") from None
        if name == "none":
            raise ValueError("--noise: 'none' has no measurement error to propagate; give a noise family")
    noises = list(dict.fromkeys(s.strip() for s in noises))
    gf = parse_values(args.gain_factor, "--gain-factor", positive=True)
    tf = parse_values(args.tau_factor, "--tau-factor", positive=True)
    if args.seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
    points = [Point(*c) for c in itertools.product(gains["kp"], gains["ki"], gains["kd"], noises, gf, tf)]
    return points, tuple(range(1, args.seeds + 1))


# --- the table -------------------------------------------------------------------------------------
def _cell(value) -> str:
    return repr(float(value)) if isinstance(value, float) else str(value)


def _parse_row(raw: dict) -> dict:
    row = {}
    for c in COLUMNS:
        v = raw[c]
        row[c] = v if c in STR_COLUMNS else int(v) if c in INT_COLUMNS else float(v)
    return row


def point_of(row: dict) -> Point:
    return Point(*(row[f] for f in POINT_FIELDS))


def read_table(path) -> list[dict]:
    """The complete rows of a (possibly interrupted) table: a last line without its line end (torn
    by a kill mid-write) is skipped, and so is any line that does not parse."""
    text = Path(path).read_text()
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines.pop()
    rows = []
    for raw in csv.DictReader(lines):
        try:
            rows.append(_parse_row(raw))
        except (KeyError, TypeError, ValueError):
            continue
    return rows


def write_table(path, rows) -> None:
    """The whole table at once (atomically: a temporary file renamed over it)."""
    path = Path(path)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        w.writerows([_cell(r[c]) for c in COLUMNS] for r in rows)
    os.replace(tmp, path)


class Appender:
    """Appends a finished point's rows and flushes them to disk before the next one."""

    def __init__(self, path):
        self._f = open(path, "a", newline="")
        self._w = csv.writer(self._f)

    def write(self, rows) -> None:
        self._w.writerows([_cell(r[c]) for c in COLUMNS] for r in rows)
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self):
        self._f.close()


def write_parquet(path, rows) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq
    table = pa.table({c: [r[c] for r in rows] for c in COLUMNS})
    pq.write_table(table, path)
    return Path(path)


# --- running it ------------------------------------------------------------------------------------
def _key(prefix: str, *parts) -> str:
    return f"sweep-{prefix}-" + hashlib.sha1(repr(parts).encode()).hexdigest()[:20]


def run_serial(settings, points, seeds, on_point):
    predictions = {}
    for point in points:
        if point.gains not in predictions:
            predictions[point.gains] = predict(settings, *point.gains)
        on_point(point, run_point(settings, point, seeds, predictions[point.gains]))


def run_dask(client, settings, points, seeds, on_point):
    """Every point as a task of ``client``'s cluster; its prediction a task it depends on. Rows are
    handed to ``on_point`` as points finish (any order)."""
    from distributed import as_completed
    predictions = {}
    for point in points:
        if point.gains not in predictions:
            predictions[point.gains] = client.submit(predict, settings, *point.gains,
                                                     key=_key("predict", settings.as_meta(), point.gains))
    futures = {client.submit(run_point, settings, point, seeds, predictions[point.gains],
                             key=_key("point", settings.as_meta(), point, seeds)): point for point in points}
    for fut in as_completed(futures):
        on_point(futures[fut], fut.result())
        fut.release()


def sweep(settings: Settings, points, seeds, out_dir, client=None, resume: bool = False, progress: bool = False,
          callback=None) -> dict:
    """Run the sweep into ``out_dir`` (``TABLE``, ``META``): on ``client`` (a distributed.Client)
    or serially when None. ``callback(done, total)`` after each finished point. Returns a summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table, meta = out / TABLE, out / META
    wanted = set(points)
    kept = []
    if resume and table.exists():
        old = json.loads(meta.read_text()) if meta.exists() else None
        if old != settings.as_meta():
            raise ValueError(f"--resume: {table} was made with other settings ({old}); now {settings.as_meta()}")
        by_point = {}
        for row in read_table(table):
            by_point.setdefault(point_of(row), {})[row["seed"]] = row
        for point, rows in by_point.items():
            if point in wanted and set(seeds) <= set(rows):
                kept.extend(rows[s] for s in seeds)
    meta.write_text(json.dumps(settings.as_meta(), indent=1))
    write_table(table, kept)
    done = {point_of(r) for r in kept}
    todo = [p for p in points if p not in done]
    results = {(point_of(r), r["seed"]): r for r in kept}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(points), initial=len(done), desc="sweep points", unit="point", file=sys.stderr)
    appender = Appender(table)
    finished = [len(done)]

    def on_point(point, rows):
        appender.write(rows)
        for r in rows:
            results[(point, r["seed"])] = r
        finished[0] += 1
        if bar is not None:
            bar.update(1)
        if callback is not None:
            callback(finished[0], len(points))

    t0 = time.perf_counter()
    try:
        if client is None:
            run_serial(settings, todo, seeds, on_point)
        else:
            run_dask(client, settings, todo, seeds, on_point)
    finally:
        appender.close()
        if bar is not None:
            bar.close()
    rows = [results[(p, s)] for p in points for s in seeds]
    write_table(table, rows)
    return {"points": len(points), "rows": len(rows), "resumed_points": len(done), "computed_points": len(todo),
            "seeds": len(seeds), "seconds": time.perf_counter() - t0, "table": str(table), "rows_data": rows}


# --- figures ---------------------------------------------------------------------------------------
def _gain_label(p) -> str:
    return f"{p[0]:g}/{p[1]:g}/{p[2]:g}"


def _select(rows, noise, gains=None, plant=None):
    return [r for r in rows if r["noise"] == noise and (gains is None or (r["kp"], r["ki"], r["kd"]) == gains)
            and (plant is None or (r["gain_factor"], r["tau_factor"]) == plant)]


def figures(rows, out_dir) -> list[str]:
    """Heat maps of how often the realised error and power fall in the prediction's 90 % bands
    (gain sets x true plants, mean over seeds; one column per noise) and box plots of the realised
    settling tick and power band per gain set (over seeds and plants; the prediction marked)."""
    from .figures import _plt, _save
    plt = _plt()
    noises = list(dict.fromkeys(r["noise"] for r in rows))
    gains = list(dict.fromkeys((r["kp"], r["ki"], r["kd"]) for r in rows))
    plants = list(dict.fromkeys((r["gain_factor"], r["tau_factor"]) for r in rows))
    labels = [_gain_label(g) for g in gains]
    paths = []
    fig, axes = plt.subplots(2, len(noises), squeeze=False, layout="constrained",
                             figsize=(2.5 + len(noises) * (1.2 + 0.45 * len(gains)), 3.0 + 0.6 * len(plants)))
    for col, noise in enumerate(noises):
        for row, (column, what) in enumerate((("error_in_band", "tracking error"), ("power_in_band", "laser power"))):
            ax = axes[row][col]
            grid = np.array([[np.mean([r[column] for r in _select(rows, noise, g, pl)]) for g in gains]
                             for pl in plants])
            im = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="RdYlGn", aspect="auto")
            for (i, j), v in np.ndenumerate(grid):
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7)
            ax.set_xticks(range(len(gains)), labels, rotation=60, ha="right", fontsize=7)
            ax.set_yticks(range(len(plants)), [f"K×{a:g}, τ×{b:g}" for a, b in plants], fontsize=7)
            ax.set_title(f"{what}, noise {noise}", fontsize=9)
            ax.grid(False)
            if row == 1:
                ax.set_xlabel("gains Kp / Ki / Kd")
    fig.colorbar(im, ax=axes.ravel().tolist(), label="share of ticks x runs inside the predicted 90 % band")
    fig.suptitle("Realised loop on the true plant (K×, τ× the model's) vs the nominal loop's 90 % bands")
    paths.append(str(_save(fig, Path(out_dir) / "coverage_heatmap.png")))

    fig, axes = plt.subplots(2, len(noises), squeeze=False, layout="constrained",
                             figsize=(2.5 + len(noises) * (1.5 + 0.45 * len(gains)), 6.5))
    for col, noise in enumerate(noises):
        for row, (real, pred, label) in enumerate((("settling_tick", "pred_settling_tick", "settling tick"),
                                                   ("power_band", "pred_power_band", "95 % power band (W)"))):
            ax = axes[row][col]
            data, marks = [], []
            for g in gains:
                sel = _select(rows, noise, g)
                vals = np.array([r[real] for r in sel], float)
                data.append(vals[vals >= 0] if real == "settling_tick" else vals)
                p = float(sel[0][pred])
                marks.append(math.nan if real == "settling_tick" and p < 0 else p)
            ax.boxplot([d if len(d) else [math.nan] for d in data], positions=range(len(gains)), widths=0.6)
            ax.plot(range(len(gains)), marks, "r_", markersize=14, mew=2, label="prediction (nominal loop)")
            if real == "settling_tick" and not any(len(d) for d in data) and all(math.isnan(m) for m in marks):
                ax.text(0.5, 0.5, "never settled within the run", transform=ax.transAxes, ha="center")
            ax.set_xticks(range(len(gains)), labels, rotation=60, ha="right", fontsize=7)
            ax.set_ylabel(label)
            if row == 0:
                ax.set_title(f"noise {noise}", fontsize=9)
                ax.legend(fontsize=7)
            else:
                ax.set_xlabel("gains Kp / Ki / Kd")
    fig.suptitle("Realised figures over seeds and true plants (boxes; settling: the runs that settle) vs the "
                 "nominal prediction (red)")
    paths.append(str(_save(fig, Path(out_dir) / "figures_boxplot.png")))
    return paths


# --- command line ----------------------------------------------------------------------------------
def configure_parser(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Sweep gains x measurement-noise families x plant-parameter uncertainty x seeds, on Dask. Per point "
        "(Kp, Ki, Kd, noise, gain factor, tau factor): the exact analysis of the nominal loop (the scenario's "
        "control model) predicts the settling tick, the steady-state power band, the clamp mass, the error std "
        "and 90 % bands per tick; per seed, a seeded Monte Carlo of the loop on the TRUE plant (the model's "
        "static gain and time constant times the factors) gives the same figures realised and how often the "
        "realised error and power fall in the predicted bands. One table row per point and seed.")
    p.epilog = ("LIST: comma-separated numbers (0.05,0.1,0.2) or a range start:stop:n (n evenly spaced values, "
                "ends included). Columns: " + ", ".join(COLUMNS) + " (pred_*: the prediction; settling ticks -1: "
                "not settled within the run). Every row is deterministic from its point, seed and the settings "
                "(Monte Carlo noise from numpy.random.default_rng(seed)), so --serial and any cluster write the "
                "same table. Details: the module sls_uq_monitor.sweep.")
    p.add_argument("--config", default="paper-gaussian",
                   help="scenario name (paper-gaussian, paper-uniform) or scenario YAML path (default: %(default)s)")
    for name, unit in (("kp", "W/degC"), ("ki", "W/(degC s)"), ("kd", "W s/degC")):
        p.add_argument(f"--{name}", metavar="LIST", default=None,
                       help=f"{name.capitalize()} values, {unit} (default: the scenario's)")
    p.add_argument("--noise", nargs="+", metavar="SPEC", default=None,
                   help="measurement-noise families, each the camera's per-frame error as name[:p1,...] "
                        "(gaussian:0.5, uniform:1.5, laplace:0,0.35, t:4,0,0.4, ...; default: the scenario's)")
    p.add_argument("--gain-factor", metavar="LIST", default="1",
                   help="true plant's static gain K as multiples of the control model's (default: %(default)s)")
    p.add_argument("--tau-factor", metavar="LIST", default="1",
                   help="true plant's time constant tau as multiples of the control model's (default: %(default)s)")
    p.add_argument("--seeds", type=int, default=4,
                   help="Monte Carlo seeds 1..N per point, one table row each; a seed draws the same noise for "
                        "every gain set and plant (common random numbers) (default: %(default)s)")
    p.add_argument("--runs", type=int, default=1000,
                   help="Monte Carlo closed-loop runs of the true plant per seed, >= 2 (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=None, help="ticks per run (default: the scenario's)")
    p.add_argument("--settle-band", type=float, default=1.0,
                   help="settled means |E| <= this, degC (default: %(default)s)")
    p.add_argument("--settle-prob", type=float, default=0.9,
                   help="... with at least this probability at every later tick (default: %(default)s)")
    p.add_argument("--out", default="sweep-out", help="output directory (default: %(default)s)")
    p.add_argument("--format", choices=("csv", "parquet"), default="csv",
                   help="table format: csv (always written) or parquet too (pyarrow) (default: %(default)s)")
    p.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes (default: %(default)s)")
    p.add_argument("--threads-per-worker", type=int, default=1,
                   help="threads per LocalCluster worker; core analyses still run one at a time per process "
                        "(default: %(default)s)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="use an existing Dask cluster (e.g. tcp://host:8786) instead of a LocalCluster; its "
                        "workers need this project importable")
    p.add_argument("--serial", action="store_true", help="no Dask: every point in this process, in grid order")
    p.add_argument("--resume", action="store_true",
                   help="keep the finished points of --out's table (same settings required) and compute the rest")
    p.add_argument("--no-figures", action="store_true", help="write the table only")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true",
                   help="print a JSON summary on stdout: points, rows, seconds (computing the points), total_seconds, "
                        "outputs, workers, settings")


def settings_from_args(args):
    from .scenario import load_scenario
    scenario = load_scenario(args.config)
    n = scenario.iterations if args.iterations is None else args.iterations
    if n < 1:
        raise ValueError(f"--iterations must be >= 1, got {n}")
    if args.runs < 2:
        raise ValueError(f"--runs must be >= 2, got {args.runs}")
    if not (math.isfinite(args.settle_band) and args.settle_band > 0):
        raise ValueError(f"--settle-band must be a finite number > 0, got {args.settle_band}")
    if not (math.isfinite(args.settle_prob) and 0 < args.settle_prob < 1):
        raise ValueError(f"--settle-prob must lie in (0, 1), got {args.settle_prob}")
    if args.workers < 1 or args.threads_per_worker < 1:
        raise ValueError("--workers and --threads-per-worker must be >= 1")
    if args.serial and args.scheduler:
        raise ValueError("--serial and --scheduler exclude each other")
    settings = Settings(scenario.yaml_text, scenario.name, n, args.runs, float(args.settle_band),
                        float(args.settle_prob))
    points, seeds = build_grid(args, scenario)
    return settings, points, seeds


def main(args) -> int:
    try:
        settings, points, seeds = settings_from_args(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"sls-uq sweep: {exc}", file=sys.stderr)
        return 2
    t_start = time.perf_counter()
    cluster = client = None
    workers = {"mode": "serial", "workers": 1}
    try:
        if not args.serial:
            import logging

            from distributed import Client, LocalCluster
            if args.scheduler:
                client = Client(args.scheduler)
                workers = {"mode": "scheduler", "scheduler": args.scheduler}
            else:
                cluster = LocalCluster(n_workers=args.workers, threads_per_worker=args.threads_per_worker,
                                       processes=True, dashboard_address=None, silence_logs=logging.ERROR)
                client = Client(cluster)
                workers = {"mode": "local-cluster", "threads_per_worker": args.threads_per_worker}
            workers["workers"] = len(client.scheduler_info().get("workers", {}))
        summary = sweep(settings, points, seeds, args.out, client=client, resume=args.resume,
                        progress=not args.no_progress)
    except ValueError as exc:
        print(f"sls-uq sweep: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sls-uq sweep: interrupted; the finished points are in {Path(args.out) / TABLE}: continue with "
              "--resume", file=sys.stderr)
        return 130
    except (RuntimeError, OSError) as exc:
        print(f"sls-uq sweep: {exc}", file=sys.stderr)
        return 1
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    rows = summary.pop("rows_data")
    outputs = {"table": summary.pop("table"), "meta": str(Path(args.out) / META)}
    if args.format == "parquet":
        outputs["parquet"] = str(write_parquet(Path(args.out) / "sweep.parquet", rows))
    if not args.no_figures:
        outputs["figures"] = figures(rows, args.out)
    # seconds: the points' computation; total_seconds also the cluster's start, the Parquet and the figures
    summary.update(outputs=outputs, **workers, settings=settings.as_meta(),
                   total_seconds=time.perf_counter() - t_start)
    if args.json:
        json.dump(summary, sys.stdout)
        print()
    else:
        print(f"sweep: {summary['points']} point(s) x {summary['seeds']} seed(s) = {summary['rows']} rows "
              f"({summary['computed_points']} computed, {summary['resumed_points']} resumed) in "
              f"{summary['seconds']:.1f} s ({workers['mode']}, {workers['workers']} workers) -> {outputs['table']}")
    return 0
