"""Benchmark of the traced exact analysis (issue #13), measured side by side in one run.

    python -m sls_uq_monitor.bench_traced [--sets 10000] [--repeats 7] [--json] [--paths-only | --batch-only]

Per paper noise: the 200-iteration exact analysis through ``propagate``'s default (the compiled
single run, ``traced.propagate_compiled``, where it applies), through the tape
(``traced='tape'``) and through the core's value objects (``traced=False``), and plain
vectorised Monte Carlo with 416 000 samples
(``method='mc'``) -- median wall time of ``repeats`` runs after one warm-up (MC: fewer), the
ratios, and W1 of each to a 10^6-sample MC (another seed) at k = 199, error and power. Batched
(``traced_batch.propagate_gains``): a grid of gain sets around the paper's, per-set CPU time
against one single traced analysis' (median CPU time: the ratio is the issue's target, and CPU
time is what a process gets of a shared machine) and against that analysis plus the batch's own
per-iteration summaries from its results (``traced_batch._exact_summaries``: the same output for
one set through the single path), and the wall time of ``--sets`` sets. Per noise family (the paper
noises, every ``bench_families`` family, a sample array, mlx90640's per-run terms): the compiled
single run where it applies (``traced.propagate_compiled``), the tape
(``traced.propagate_tape``), the composed rows (``traced.propagate_traced``) and the value objects, median warm time and each traced path's
max |difference| to the objects (``--paths-only``: just that). The issue's targets are printed
next to the figures, not asserted (tests never time anything).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time

import numpy as np

from . import analysis, traced_batch
from . import core as uq
from .table1 import machine

TARGETS = {"exact_ms": 2.0, "mc_ratio": 300.0, "batch_fraction": 1.0 / 20.0, "sets_10k_s": 10.0}


def _median_time(fn, repeats, clock=time.perf_counter):
    """Median ``clock`` time of ``repeats`` calls after one warm-up (wall by default)."""
    fn()
    ts = []
    for _ in range(repeats):
        t0 = clock()
        fn()
        ts.append(clock() - t0)
    return statistics.median(ts)


def gain_grid(count, seed=0):
    """``count`` gain sets (Kp, Ki, Kd) drawn uniformly around the paper's (0.1, 0.05, 5e-5)."""
    rng = np.random.default_rng(seed)
    return np.column_stack((rng.uniform(0.05, 0.3, count), rng.uniform(0.01, 0.1, count),
                            rng.uniform(0.0, 1e-3, count)))


def bench_noise(name, repeats, mc_repeats, truth_samples=10 ** 6):
    sc = analysis.load_scenario(name)
    k = sc.iterations - 1
    load = os.getloadavg()[0]
    t_traced = _median_time(lambda: analysis.propagate(sc), repeats)
    t_tape = _median_time(lambda: analysis.propagate(sc, traced="tape"), repeats)
    t_objects = _median_time(lambda: analysis.propagate(sc, traced=False), repeats)
    t_mc = _median_time(lambda: analysis.propagate(sc, method="mc", samples=416_000, seed=1), mc_repeats)
    truth = analysis.propagate(sc, method="mc", samples=truth_samples, seed=12345)
    res = {"traced": analysis.propagate(sc), "objects": analysis.propagate(sc, traced=False),
           "mc416k": analysis.propagate(sc, method="mc", samples=416_000, seed=1)}
    w1 = {key: {"error": uq.wasserstein(r.error[k], truth.error[k]),
                "power": uq.wasserstein(r.power[k], truth.power[k])} for key, r in res.items()}
    return {"scenario": name, "traced_ms": 1e3 * t_traced, "tape_ms": 1e3 * t_tape, "objects_ms": 1e3 * t_objects,
            "mc416k_ms": 1e3 * t_mc, "traced_vs_objects": t_objects / t_traced,
            "mc416k_vs_traced": t_mc / t_traced, "mc416k_vs_tape": t_mc / t_tape, "w1_vs_mc1e6_k199": w1,
            "evaluator": res["traced"].options["evaluator"], "load_1min": [load, os.getloadavg()[0]]}


def _max_diff(a, b, n):
    """max |a - b| over mean, std, quantiles and cdf points of every iteration's error and power."""
    qs = (0.01, 0.1, 0.3, 0.5, 0.9, 0.99)

    def st(d, pts):
        return np.array([d.mean(), d.std()] + [float(d.quantile(q)) for q in qs] + [float(d.cdf(x)) for x in pts])
    worst = 0.0
    for k in range(n):
        for da, db, pts in ((a.error[k], b.error[k], (-1.0, 0.0, 0.7)), (a.power[k], b.power[k], (0.0, 0.5, 2.25))):
            worst = max(worst, float(np.max(np.abs(st(da, pts) - st(db, pts)))))
    return worst


def path_cases():
    """(label, scenario, error terms) of the per-noise comparison: the paper noises, every family
    of ``bench_families`` (on paper-gaussian), a learned sample array, the mlx90640 scenario (its
    per-run emissivity / reflected-temperature sources)."""
    from sls_thermal_plant.measurement_noise import ErrorTerm
    from scipy import stats
    from .bench_families import families
    gauss = analysis.load_scenario("paper-gaussian")
    rng = np.random.default_rng(4)
    samples = np.concatenate((rng.normal(-0.5, 0.2, 1500), rng.normal(0.6, 0.3, 1000)))
    samples.flags.writeable = False
    out = [(name, analysis.load_scenario(name), None) for name in ("paper-gaussian", "paper-uniform")]
    out += [(name, gauss, gauss.measurement_error_terms(d)) for name, d in families().items()]
    out += [("sample array (2500 values)", gauss, (ErrorTerm("learned", samples), ErrorTerm("pixel", stats.norm(0, 0.05)))),
            ("mlx90640 (per-run terms)", analysis.load_scenario("mlx90640"), None)]
    return [(label, sc, sc.assumed_error_terms() if terms is None else terms) for label, sc, terms in out]


def bench_paths(repeats=3, iterations=200, only=None):
    """Per noise: the exact analysis through the tape, the composed rows and the value objects
    (median wall time of ``repeats`` warm runs; each run a new run of any per-run term), and each
    traced path's max |difference| to the objects over every statistic and iteration."""
    from . import traced
    opts = uq.options_for("exact", fallback=None).params()
    paths = {"compiled": traced.propagate_compiled, "tape": traced.propagate_tape, "rows": traced.propagate_traced,
             "objects": lambda sc, o, terms, n: analysis.propagate_objects(sc, "exact", o, terms, n)}
    rows = []
    for label, sc, terms in path_cases():
        if only and label not in only:
            continue
        times, res = {}, {}
        for path, fn in paths.items():
            def one(fn=fn, sc=sc, terms=terms):
                return fn(sc, opts, tuple(t.next_run() for t in terms), iterations)
            try:
                times[path] = _median_time(one, repeats)
            except traced.NotCompiled:    # the compiled run does not apply to this noise
                times[path], res[path] = math.nan, None
                continue
            res[path] = one()
        rows.append({"noise": label, **{f"{p}_ms": 1e3 * t for p, t in times.items()},
                     "tape_vs_rows": times["tape"] / times["rows"],
                     "compiled_max_diff": (math.nan if res["compiled"] is None
                                           else _max_diff(res["compiled"], res["tape"], iterations)),
                     "tape_max_diff": _max_diff(res["tape"], res["objects"], iterations),
                     "rows_max_diff": _max_diff(res["rows"], res["objects"], iterations)})
    return rows


def bench_batch(name, sets, single_ms, small=200):
    """Per-set CPU time of ``propagate_gains`` over ``small`` and over ``sets`` gain sets, against
    ``single_ms`` (one traced analysis' CPU time), and the wall time of the ``sets``, after a
    warm-up call (its time: ``first_call_s``, the compiled kernels' one-off load from numba's
    cache, or their compilation on a fresh clone)."""
    sc = analysis.load_scenario(name)
    g = gain_grid(sets)
    t0 = time.perf_counter()
    traced_batch.propagate_gains(sc, g[:2], iterations=3)
    first_call = time.perf_counter() - t0
    c0 = time.process_time()
    traced_batch.propagate_gains(sc, g[:small])
    per_set_ms = 1e3 * (time.process_time() - c0) / small
    t0, c0 = time.perf_counter(), time.process_time()
    b = traced_batch.propagate_gains(sc, g)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    closed = float(np.mean([str(m).startswith("closed form") for m in b.method]))
    return {"scenario": name, "sets_small": small, "per_set_ms": per_set_ms,
            "per_set_vs_single": per_set_ms / single_ms, "sets": sets, "sets_wall_s": wall,
            "per_set_ms_at_sets": 1e3 * cpu / sets, "per_set_vs_single_at_sets": 1e3 * cpu / sets / single_ms,
            "closed_form_fraction": closed, "first_call_s": first_call}


def run(sets=10_000, repeats=7, mc_repeats=2, paths=True, batch_only=False):
    out = {"machine": machine(), "targets": TARGETS, "noises": [], "batch": [],
           "paths": bench_paths() if paths and not batch_only else []}
    for name in ("paper-gaussian", "paper-uniform"):
        if not batch_only:
            out["noises"].append(bench_noise(name, repeats, mc_repeats))
        # the batch's yardstick: one traced analysis' CPU time
        sc = analysis.load_scenario(name)
        single_ms = 1e3 * _median_time(lambda sc=sc: analysis.propagate(sc), repeats, time.process_time)
        # and at equal output: that analysis plus the batch's per-iteration summaries from its
        # results (what one set's row of ``Batch.summaries`` costs through the single path)
        full_ms = 1e3 * _median_time(lambda sc=sc: traced_batch._exact_summaries(
            analysis.propagate(sc), sc.iterations), repeats, time.process_time)
        row = bench_batch(name, sets, single_ms)
        out["batch"].append(dict(row, single_traced_cpu_ms=single_ms, single_with_summaries_cpu_ms=full_ms,
                                 per_set_vs_single_with_summaries=row["per_set_ms_at_sets"] / full_ms,
                                 load_1min=os.getloadavg()[0]))
    return out


def report(out) -> str:
    lines = [f"machine: {out['machine']['cpu']}, {out['machine']['cores']} cores, python "
             f"{out['machine']['python']}, numpy {out['machine']['numpy']}, scipy {out['machine']['scipy']}"]
    for r in out["noises"]:
        w = r["w1_vs_mc1e6_k199"]
        lines.append(
            f"{r['scenario']}: traced exact ({r['evaluator']}) {r['traced_ms']:.2f} ms (target <= {TARGETS['exact_ms']} ms: "
            f"{'met' if r['traced_ms'] <= TARGETS['exact_ms'] else 'NOT met'}), tape {r['tape_ms']:.1f} ms, object path "
            f"{r['objects_ms']:.1f} ms ({r['traced_vs_objects']:.2f}x), MC 416k {r['mc416k_ms']:.0f} ms "
            f"({r['mc416k_vs_traced']:.0f}x the default's time, {r['mc416k_vs_tape']:.0f}x the tape's; target >= "
            f"{TARGETS['mc_ratio']:.0f}x: {'met' if r['mc416k_vs_traced'] >= TARGETS['mc_ratio'] else 'NOT met'}); "
            f"load (1 min) {r['load_1min'][0]:.1f} -> {r['load_1min'][1]:.1f}")
        lines.append("    W1 to 1e6-sample MC at k=199 (error / power): " + ", ".join(
            f"{key} {v['error']:.2e} / {v['power']:.2e}" for key, v in w.items()))
    if out["paths"]:
        lines.append("per noise, 200 iterations, median warm time: compiled (nan: not applicable) / tape / "
                     "composed rows / value objects (tape / rows), max |traced - objects| over every statistic "
                     "and iteration (tape / rows), max |compiled - tape|")
    for r in out["paths"]:
        lines.append(f"    {r['noise']:42s} {r['compiled_ms']:6.2f} / {r['tape_ms']:7.1f} / {r['rows_ms']:7.1f} / "
                     f"{r['objects_ms']:7.1f} ms ({r['tape_vs_rows']:.2f}x), diff {r['tape_max_diff']:.1e} / "
                     f"{r['rows_max_diff']:.1e}, compiled {r['compiled_max_diff']:.1e}")
    for b in out["batch"]:
        lines.append(
            f"{b['scenario']} batched: per set {b['per_set_ms']:.3f} ms CPU over {b['sets_small']} sets = "
            f"{b['per_set_vs_single']:.3f} of one traced analysis' CPU time "
            f"({b['single_traced_cpu_ms']:.3f} ms), {b['per_set_ms_at_sets']:.3f} ms over "
            f"{b['sets']} sets = {b['per_set_vs_single_at_sets']:.3f} (target <= 1/20: "
            f"{'met' if b['per_set_vs_single_at_sets'] <= TARGETS['batch_fraction'] else 'NOT met'} at "
            f"{b['sets']} sets); at equal output (one analysis plus the same per-iteration summaries "
            f"from its results, {b['single_with_summaries_cpu_ms']:.1f} ms) {b['per_set_vs_single_with_summaries']:.4f}; "
            f"{b['sets']} sets {b['sets_wall_s']:.1f} s (target <= {TARGETS['sets_10k_s']:.0f} s for 10^4: "
            + (("met" if b['sets_wall_s'] <= TARGETS['sets_10k_s'] else "NOT met") if b['sets'] == 10_000
               else "not measured at 10^4") + "), closed form for "
            f"{100 * b['closed_form_fraction']:.1f} % of the sets; first call (kernels load) {b['first_call_s']:.2f} s; "
            f"load (1 min) {b['load_1min']:.1f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sls_uq_monitor.bench_traced", description=__doc__.split("\n\n")[0])
    p.add_argument("--sets", type=int, default=10_000, help="gain sets of the batched wall-time figure")
    p.add_argument("--repeats", type=int, default=7, help="timed runs per exact figure (median)")
    p.add_argument("--mc-repeats", type=int, default=2, help="timed runs of the 416k-sample MC")
    p.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    p.add_argument("--batch-only", action="store_true",
                   help="only the batched rows (and the single traced analysis they are measured against)")
    p.add_argument("--paths-only", action="store_true",
                   help="only the per-noise comparison of the tape, the composed rows and the value objects")
    args = p.parse_args(argv)
    if args.paths_only:
        out = {"machine": machine(), "targets": TARGETS, "noises": [], "batch": [], "paths": bench_paths()}
    else:
        out = run(args.sets, args.repeats, args.mc_repeats, batch_only=args.batch_only)
    print(json.dumps(out, indent=2) if args.json else report(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
