"""Benchmark of the traced exact analysis (issue #13), measured side by side in one run.

    python -m sls_uq_monitor.bench_traced [--sets 10000] [--repeats 7] [--json]

Per paper noise: the 200-iteration exact analysis through the traced replay and through the
core's value objects (``traced=False``), and plain vectorised Monte Carlo with 416 000 samples
(``method='mc'``) -- median wall time of ``repeats`` runs after one warm-up (MC: fewer), the
ratios, and W1 of each to a 10^6-sample MC (another seed) at k = 199, error and power. Batched
(``traced_batch.propagate_gains``): a grid of gain sets around the paper's, per-set cost against
one single traced analysis, and the wall time of ``--sets`` sets. The issue's targets are
printed next to the figures, not asserted (tests never time anything).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np

from . import analysis, traced_batch
from . import core as uq
from .table1 import machine

TARGETS = {"exact_ms": 2.0, "mc_ratio": 300.0, "batch_fraction": 1.0 / 20.0, "sets_10k_s": 10.0}


def _median_time(fn, repeats):
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def gain_grid(count, seed=0):
    """``count`` gain sets (Kp, Ki, Kd) drawn uniformly around the paper's (0.1, 0.05, 5e-5)."""
    rng = np.random.default_rng(seed)
    return np.column_stack((rng.uniform(0.05, 0.3, count), rng.uniform(0.01, 0.1, count),
                            rng.uniform(0.0, 1e-3, count)))


def bench_noise(name, repeats, mc_repeats, truth_samples=10 ** 6):
    sc = analysis.load_scenario(name)
    k = sc.iterations - 1
    t_traced = _median_time(lambda: analysis.propagate(sc), repeats)
    t_objects = _median_time(lambda: analysis.propagate(sc, traced=False), repeats)
    t_mc = _median_time(lambda: analysis.propagate(sc, method="mc", samples=416_000, seed=1), mc_repeats)
    truth = analysis.propagate(sc, method="mc", samples=truth_samples, seed=12345)
    res = {"traced": analysis.propagate(sc), "objects": analysis.propagate(sc, traced=False),
           "mc416k": analysis.propagate(sc, method="mc", samples=416_000, seed=1)}
    w1 = {key: {"error": uq.wasserstein(r.error[k], truth.error[k]),
                "power": uq.wasserstein(r.power[k], truth.power[k])} for key, r in res.items()}
    return {"scenario": name, "traced_ms": 1e3 * t_traced, "objects_ms": 1e3 * t_objects,
            "mc416k_ms": 1e3 * t_mc, "traced_vs_objects": t_objects / t_traced,
            "mc416k_vs_traced": t_mc / t_traced, "w1_vs_mc1e6_k199": w1,
            "evaluator": res["traced"].options["evaluator"]}


def bench_batch(name, sets, single_ms, small=200):
    sc = analysis.load_scenario(name)
    g = gain_grid(sets)
    b_small = traced_batch.propagate_gains(sc, g[:small])
    per_set_ms = 1e3 * b_small.runtime_s / small
    t0 = time.perf_counter()
    b = traced_batch.propagate_gains(sc, g)
    wall = time.perf_counter() - t0
    closed = float(np.mean([str(m).startswith("closed form") for m in b.method]))
    return {"scenario": name, "sets_small": small, "per_set_ms": per_set_ms,
            "per_set_vs_single": per_set_ms / single_ms, "sets": sets, "sets_wall_s": wall,
            "per_set_ms_at_sets": 1e3 * wall / sets, "per_set_vs_single_at_sets": 1e3 * wall / sets / single_ms,
            "closed_form_fraction": closed}


def run(sets=10_000, repeats=7, mc_repeats=2):
    out = {"machine": machine(), "targets": TARGETS, "noises": [], "batch": []}
    for name in ("paper-gaussian", "paper-uniform"):
        r = bench_noise(name, repeats, mc_repeats)
        out["noises"].append(r)
        out["batch"].append(bench_batch(name, sets, r["traced_ms"]))
    return out


def report(out) -> str:
    lines = [f"machine: {out['machine']['cpu']}, {out['machine']['cores']} cores, python "
             f"{out['machine']['python']}, numpy {out['machine']['numpy']}, scipy {out['machine']['scipy']}"]
    for r in out["noises"]:
        w = r["w1_vs_mc1e6_k199"]
        lines.append(
            f"{r['scenario']}: traced exact {r['traced_ms']:.1f} ms (target <= {TARGETS['exact_ms']} ms: "
            f"{'met' if r['traced_ms'] <= TARGETS['exact_ms'] else 'NOT met'}), object path "
            f"{r['objects_ms']:.1f} ms ({r['traced_vs_objects']:.2f}x), MC 416k {r['mc416k_ms']:.0f} ms "
            f"({r['mc416k_vs_traced']:.0f}x the traced time; target >= {TARGETS['mc_ratio']:.0f}x: "
            f"{'met' if r['mc416k_vs_traced'] >= TARGETS['mc_ratio'] else 'NOT met'})")
        lines.append("    W1 to 1e6-sample MC at k=199 (error / power): " + ", ".join(
            f"{key} {v['error']:.2e} / {v['power']:.2e}" for key, v in w.items()))
    for b in out["batch"]:
        lines.append(
            f"{b['scenario']} batched: per set {b['per_set_ms']:.3f} ms over {b['sets_small']} sets = "
            f"{b['per_set_vs_single']:.3f} of one traced analysis, {b['per_set_ms_at_sets']:.3f} ms over "
            f"{b['sets']} sets = {b['per_set_vs_single_at_sets']:.3f} (target <= 1/20: "
            f"{'met' if b['per_set_vs_single_at_sets'] <= TARGETS['batch_fraction'] else 'NOT met'} at "
            f"{b['sets']} sets); "
            f"{b['sets']} sets {b['sets_wall_s']:.1f} s (target <= {TARGETS['sets_10k_s']:.0f} s for 10^4: "
            + (("met" if b['sets_wall_s'] <= TARGETS['sets_10k_s'] else "NOT met") if b['sets'] == 10_000
               else "not measured at 10^4") + "), closed form for "
            f"{100 * b['closed_form_fraction']:.1f} % of the sets")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sls_uq_monitor.bench_traced", description=__doc__.split("\n\n")[0])
    p.add_argument("--sets", type=int, default=10_000, help="gain sets of the batched wall-time figure")
    p.add_argument("--repeats", type=int, default=7, help="timed runs per exact figure (median)")
    p.add_argument("--mc-repeats", type=int, default=2, help="timed runs of the 416k-sample MC")
    p.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    args = p.parse_args(argv)
    out = run(args.sets, args.repeats, args.mc_repeats)
    print(json.dumps(out, indent=2) if args.json else report(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
