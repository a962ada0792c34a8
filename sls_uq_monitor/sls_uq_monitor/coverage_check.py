"""Is the monitor calibrated on the plant it watches? Pooled coverage of the twin's bands over many
seeds of the pure models: the grid plant, the camera, the PID (no ROS).

``python -m sls_uq_monitor.coverage_check --config paper-gaussian --seeds 8 --ticks 1500``

The twin's per-tick distributions do not depend on the live data (they are the closed loop's
predicted distributions), so they are computed once (``DistributionalTwin``, the monitor's method
and options). Each seed then runs the loop the live graph runs -- ``HeatBedPlant`` stepped on the
commanded power, ``ThermalCamera`` frames with that seed, the controller's ROI mean, ``pid_step``
-- and counts how often the live error and power lie inside the central 90 % band and below the
predicted median. A calibrated monitor gives 90 % and 50 %. Ticks of one run are correlated (the
power strongly: with a perfect model the below-median share of one 1500-tick run has a std of
~0.05), so only the pooled figures over several seeds are meaningful.

Across runs (``--runs N``, :func:`across_runs`): with a per-run noise term (``noise: mlx90640``: the
scene's emissivity and reflected temperature are drawn once per run) one run's ticks share its
offset, so only many runs test the spread. Each run (camera seed 1..N: its own emissivity draw and
pixel noise) is one sample of the last tick's live error and power: their PIT values (the twin's
cdf at the live value) must be uniform (KS test), and the pooled 90 % coverage over every tick of
every run must be 90 %. ``--independent`` runs the twin that treats the per-run terms as fresh per
tick (what the sharing is for: it must fail). The pooled coverage over runs has the sampling error
of the runs' own draws (a run's ticks share its offset): ~sqrt(0.09 / N), 2.1 % at N = 200;
``--stratified`` draws the runs' emissivities stratified over the range (:func:`stratified_draws`)
so that only the twin's own miss is left.

``python -m sls_uq_monitor.coverage_check --config mlx90640 --runs 200``
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, replace

from scipy import stats

import numpy as np

from sls_graph.geometry import specimen_roi_mask
from sls_pid_controller.pid import PidState, pid_step
from sls_thermal_plant.camera_model import ThermalCamera
from sls_thermal_plant.plant_model import HeatBedPlant

from .scenario import Scenario, load_scenario
from .twin import DistributionalTwin

LEVELS = (0.05, 0.5, 0.95)


@dataclass
class Coverage:
    seeds: int
    ticks: int
    error_inside: float        # share of ticks with the live error inside the central 90 % band
    error_below_median: float
    power_inside: float
    power_below_median: float
    per_seed: list             # [(error_inside, power_inside, error_below, power_below)] per seed

    def as_dict(self) -> dict:
        return dict(vars(self))


def _quantiles(twin, values) -> list[float]:
    """Error q05, q50, q95 and power q05, q50, q95 of one tick's twin values."""
    e, p = twin.evaluate(values.error), twin.evaluate(values.power)
    return [*(float(e.quantile(q)) for q in LEVELS), *(float(p.quantile(q)) for q in LEVELS)]


def predicted_bands(scenario: Scenario, ticks: int, method: str = "exact") -> np.ndarray:
    """(ticks, 6): error q05, q50, q95, power q05, q50, q95 of the monitor's twin."""
    twin = DistributionalTwin(scenario, method=method)
    return np.array([_quantiles(twin, twin.advance()) for _ in range(ticks)])


def _grid_loop(scenario: Scenario, seed: int, ticks: int, run_override=None):
    """The grid plant's closed loop with the camera's noise of ``seed``, as the live graph runs it:
    yields (measured ROI temperature, error, power) per tick; the plant steps on the power after.
    ``run_override``: (eps, Tr) for a noise: mlx90640 camera instead of the seed's draw."""
    plant = HeatBedPlant(scenario.plant)
    config = replace(scenario.camera, seed=seed)
    if run_override is not None:
        config = replace(config, sensor=replace(config.sensor, run_override=tuple(run_override)))
    camera = ThermalCamera(config, plant.n)
    roi = specimen_roi_mask(plant.specimen)
    state = PidState()
    for k in range(ticks):
        measured = float(camera.frame(plant.field, k)[roi].mean())
        p, e, state = pid_step(scenario.pid, state, measured)
        yield measured, float(e), float(p)
        plant.step(float(p), scenario.dt)


def live_run(scenario: Scenario, seed: int, ticks: int, run_override=None) -> tuple[np.ndarray, np.ndarray]:
    """(error, power) per tick of the grid plant's closed loop with the camera's noise of ``seed``."""
    loop = np.array([(e, p) for _, e, p in _grid_loop(scenario, seed, ticks, run_override)])
    return loop[:, 0], loop[:, 1]


def learned_run(scenario: Scenario, seed: int, ticks: int, learn_ticks: int):
    """The monitor's ``noise_model: learned`` on the grid plant's loop of ``seed``: the twin assumes the
    scenario's noise until ``learn_ticks`` innovations (``noise_check.InnovationTracker``) have arrived,
    then their empirical law (``noise_check.learned_noise_terms``, as ``monitor.node`` does). Returns
    (error, power, bands) per tick."""
    from .noise_check import InnovationTracker, learned_noise_terms
    twin = DistributionalTwin(scenario)
    tracker = InnovationTracker(twin.model)
    learned, err, pw, bands = [], np.empty(ticks), np.empty(ticks), np.empty((ticks, 6))
    for k, (measured, e, p) in enumerate(_grid_loop(scenario, seed, ticks)):
        bands[k] = _quantiles(twin, twin.advance())
        err[k], pw[k] = e, p
        if len(learned) < learn_ticks:
            learned.append(tracker.innovation(measured))
            if len(learned) == learn_ticks:
                twin.set_noise_terms(learned_noise_terms(learned, k))
        tracker.advance(p)
    return err, pw, bands


def coverage(scenario: Scenario, seeds, ticks: int, bands=None, progress: bool = False,
             learn_ticks: int | None = None) -> Coverage:
    """Pooled coverage over ``seeds``; with ``learn_ticks`` the monitor learns its noise (per seed)
    and only the ticks after the switch are counted."""
    seeds = list(seeds)
    if learn_ticks is None and bands is None:
        bands = predicted_bands(scenario, ticks)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(seeds) * ticks, desc="grid-plant runs", unit="tick", file=sys.stderr, leave=False)
    per_seed = []
    for seed in seeds:
        if learn_ticks is None:
            (e, p), b = live_run(scenario, seed, ticks), bands
        else:
            e, p, b = learned_run(scenario, seed, ticks, learn_ticks)
            e, p, b = e[learn_ticks:], p[learn_ticks:], b[learn_ticks:]
        per_seed.append((float(np.mean((e >= b[:, 0]) & (e <= b[:, 2]))),
                         float(np.mean((p >= b[:, 3]) & (p <= b[:, 5]))),
                         float(np.mean(e < b[:, 1])), float(np.mean(p < b[:, 4]))))
        if bar is not None:
            bar.update(ticks)
    if bar is not None:
        bar.close()
    a = np.array(per_seed)
    return Coverage(len(seeds), ticks, float(a[:, 0].mean()), float(a[:, 2].mean()), float(a[:, 1].mean()),
                    float(a[:, 3].mean()), per_seed)


@dataclass
class AcrossRuns:
    runs: int
    ticks: int
    independent: bool          # the twin treated the per-run terms as fresh per tick
    stratified: bool           # the runs' emissivities were stratified draws (not the seeds' i.i.d.)
    error_pit_ks_p: float      # KS p-value of the last tick's live-error PIT values vs U(0, 1)
    power_pit_ks_p: float
    error_inside: float        # pooled share of (run, tick) with the live error in the central 90 % band
    power_inside: float
    error_pit: list            # per run, the twin's cdf at the last tick's live error
    power_pit: list
    emissivity: list           # per run, the scene's true emissivity (when the camera draws one)

    def as_dict(self) -> dict:
        return dict(vars(self))


def independent_terms(terms):
    """``terms`` with every per-run term made per-tick (a new draw every tick): the twin that
    ignores the sharing."""
    from sls_thermal_plant.measurement_noise import ErrorTerm
    return tuple(ErrorTerm(t.what + " [as per-tick]", t.distribution) if t.per_run else t for t in terms)


def stratified_draws(scenario: Scenario, runs: int, seed: int = 0) -> list:
    """(eps, Tr) per run, stratified: run j's emissivity is uniform in stratum pi(j) of ``runs``
    equal parts of the range (pi a seeded permutation), its reflected temperature uniform in its
    range. Each run's draw is still U[lo, hi] x U[Tr +- h]; the set covers the range evenly, so the
    pooled coverage's sampling error from the draws (~sqrt(0.09 / runs) for i.i.d. draws) nearly
    vanishes and what is left of a miss is the twin's (Latin-hypercube sampling)."""
    sensor = scenario.camera.sensor
    if sensor is None:
        raise ValueError("stratified draws need the camera's noise mlx90640")
    rng = np.random.default_rng([seed, 90642])
    lo, hi = sensor.emissivity_range
    strata = rng.permutation(runs)
    eps = lo + (hi - lo) * (strata + rng.uniform(size=runs)) / runs
    tr = sensor.nominal_tr() + sensor.reflected_half_width * rng.uniform(-1.0, 1.0, size=runs)
    return [(float(e), float(t)) for e, t in zip(eps, tr)]


def live_runs(scenario: Scenario, seeds, ticks: int, progress: bool = False, draws=None) -> list:
    """[(error, power) per tick] of the grid plant's loop for each camera seed (``draws``: per seed
    an (eps, Tr) override, e.g. :func:`stratified_draws`)."""
    seeds = list(seeds)
    draws = [None] * len(seeds) if draws is None else list(draws)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(seeds), desc="grid-plant runs", unit="run", file=sys.stderr, leave=False)
    out = []
    for seed, draw in zip(seeds, draws, strict=True):
        out.append(live_run(scenario, seed, ticks, draw))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return out


def across_runs(scenario: Scenario, runs: int, ticks: int | None = None, independent: bool = False,
                progress: bool = False, live=None, stratified: bool = False) -> AcrossRuns:
    """Calibration across runs (module docstring): camera seeds 1..``runs`` of the grid plant's loop
    (``live``: their :func:`live_runs`, if already run); ``stratified``: the runs' emissivity /
    reflected temperature from :func:`stratified_draws` instead of the seeds' i.i.d. draws."""
    draws = stratified_draws(scenario, runs) if stratified else None
    ticks = ticks or scenario.iterations
    terms = scenario.assumed_error_terms()
    twin = DistributionalTwin(scenario, noise_terms=independent_terms(terms) if independent else terms)
    bands = np.empty((ticks, 6))
    for k in range(ticks):
        values = twin.advance()
        bands[k] = _quantiles(twin, values)
    last_e, last_p = twin.evaluate(values.error), twin.evaluate(values.power)
    if live is None:
        live = live_runs(scenario, range(1, runs + 1), ticks, progress, draws)
    e_pit, p_pit, e_in, p_in, eps = [], [], [], [], []
    for seed, (e, p) in zip(range(1, runs + 1), live, strict=True):
        e, p = e[:ticks], p[:ticks]
        e_pit.append(float(last_e.cdf(e[-1])))
        p_pit.append(float(last_p.cdf(p[-1])))
        e_in.append(np.mean((e >= bands[:, 0]) & (e <= bands[:, 2])))
        p_in.append(np.mean((p >= bands[:, 3]) & (p <= bands[:, 5])))
        if draws is not None:
            eps.append(draws[seed - 1][0])
        elif scenario.camera.sensor is not None:
            eps.append(scenario.camera.sensor.run_draw(seed)[0])
    return AcrossRuns(runs, ticks, independent, stratified, float(stats.kstest(e_pit, "uniform").pvalue),
                      float(stats.kstest(p_pit, "uniform").pvalue), float(np.mean(e_in)), float(np.mean(p_in)),
                      e_pit, p_pit, eps)


def main(argv=None) -> int:
    from sls_thermal_plant.measurement_noise import parse_noise_spec
    ap = argparse.ArgumentParser(prog="python -m sls_uq_monitor.coverage_check", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="paper-gaussian", help="scenario name or YAML (default: %(default)s)")
    ap.add_argument("--noise", default=None, metavar="SPEC",
                    help="camera noise spec name[:p1,...] (e.g. laplace:0,0.35)")
    ap.add_argument("--monitor-noise", default=None, metavar="SPEC",
                    help="the noise the monitor assumes (default: the camera's), or 'learned': the scenario's "
                         "camera noise until --learn-ticks innovations, then their empirical law (only the "
                         "ticks after the switch are counted)")
    ap.add_argument("--learn-ticks", type=int, default=500, help="with --monitor-noise learned (default: %(default)s)")
    ap.add_argument("--seeds", type=int, default=8, help="camera seeds 1..N (default: %(default)s)")
    ap.add_argument("--ticks", type=int, default=None, help="ticks per run (default: 1500; with --runs the "
                    "scenario's iterations)")
    ap.add_argument("--runs", type=int, default=0,
                    help="calibration across runs instead: N runs (camera seeds 1..N, each its own per-run draws) "
                         "of --ticks ticks (default: the scenario's iterations); KS of the last tick's PIT values")
    ap.add_argument("--independent", action="store_true",
                    help="with --runs: the twin treats per-run terms as fresh per tick (must fail)")
    ap.add_argument("--stratified", action="store_true",
                    help="with --runs: stratified (Latin-hypercube) emissivity draws across the runs instead of "
                         "the seeds' i.i.d. ones (removes the draws' sampling error from the pooled coverage)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.runs:
        return _main_runs(args)
    args.ticks = args.ticks or 1500
    if args.seeds < 1 or args.ticks < 1:
        ap.error("--seeds and --ticks must be >= 1")
    try:
        scenario = load_scenario(args.config)
        changes = {"iterations": args.ticks}
        if args.noise:
            name, params = parse_noise_spec(args.noise)
            changes["thermal_camera"] = {"noise": name, "noise_parameters": list(params)}
        learn = args.monitor_noise == "learned"
        if args.monitor_noise and not learn:
            name, params = parse_noise_spec(args.monitor_noise)
            changes["uq_monitor"] = {"noise_model": name, "noise_model_parameters": list(params)}
        if learn and not 20 <= args.learn_ticks < args.ticks:
            raise ValueError("--learn-ticks must be >= 20 and below --ticks")
        scenario = scenario.with_overrides(**changes)
    except (ValueError, FileNotFoundError) as exc:
        print(f"coverage_check: {exc}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    res = coverage(scenario, range(1, args.seeds + 1), args.ticks, progress=not args.no_progress,
                   learn_ticks=args.learn_ticks if learn else None)
    if args.json:
        print(json.dumps({**res.as_dict(), "scenario": scenario.name, "noise": args.noise or scenario.camera.noise,
                          "monitor_noise": args.monitor_noise or "camera's",
                          "seconds": round(time.perf_counter() - t0, 1)}, indent=2))
    else:
        print(f"{scenario.name} ({args.noise or scenario.camera.noise}), {res.seeds} seeds x {res.ticks} ticks of the "
              f"grid plant: error inside the 90 % band {100 * res.error_inside:.1f} %, below the median "
              f"{100 * res.error_below_median:.1f} %; power inside {100 * res.power_inside:.1f} %, below the median "
              f"{100 * res.power_below_median:.1f} % ({time.perf_counter() - t0:.0f} s)")
    return 0


def _main_runs(args) -> int:
    if args.runs < 2 or (args.ticks is not None and args.ticks < 1):
        print("coverage_check: --runs must be >= 2 and --ticks >= 1", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(args.config)
        if args.ticks:
            scenario = scenario.with_overrides(iterations=args.ticks)
    except (ValueError, FileNotFoundError) as exc:
        print(f"coverage_check: {exc}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    res = across_runs(scenario, args.runs, independent=args.independent, progress=not args.no_progress,
                      stratified=args.stratified)
    seconds = round(time.perf_counter() - t0, 1)
    if args.json:
        print(json.dumps({**res.as_dict(), "scenario": scenario.name, "seconds": seconds}, indent=2))
    else:
        twin = "per-run terms as per-tick (independent)" if args.independent else "per-run terms shared"
        twin += ", stratified draws" if args.stratified else ""
        print(f"{scenario.name}: {res.runs} runs x {res.ticks} ticks of the grid plant, twin {twin}: last tick's "
              f"PIT KS p = {res.error_pit_ks_p:.3g} (error), {res.power_pit_ks_p:.3g} (power); pooled 90 % band "
              f"coverage {100 * res.error_inside:.1f} % (error), {100 * res.power_inside:.1f} % (power) "
              f"({seconds:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
