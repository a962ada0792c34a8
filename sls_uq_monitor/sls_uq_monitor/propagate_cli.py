"""`sls-uq propagate`: the loop analysis without ROS — per-iteration statistics of the tracking
error and laser power, and the last iteration's distributions as quantiles."""
from __future__ import annotations

import argparse
import json
import sys

from . import core as uq

STAT_NAMES = ("mean", "std", "skewness", "kurtosis", "mode", "ci95_low", "ci95_high")


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="paper-gaussian",
                   help="scenario name (paper-gaussian, paper-uniform) or scenario YAML path (default: %(default)s)")
    p.add_argument("--noise", choices=("gaussian", "uniform", "none"), default=None,
                   help="measurement noise: the paper's presets or none (default: the scenario's)")
    p.add_argument("--method", choices=uq.METHODS, default=uq.METHODS[0],
                   help="; ".join(f"{m.name}: {m.summary}" for m in map(uq.methods.get, uq.METHODS)) +
                   " (default: %(default)s)")
    p.add_argument("--size", type=int, default=uq.option_default("ttr", "size"),
                   help="ttr representation size, a power of two 4..256 (default: %(default)s)")
    p.add_argument("--samples", type=int, default=uq.option_default("mc", "samples"),
                   help="mc samples (default: %(default)s)")
    p.add_argument("--seed", type=int, default=uq.option_default("mc", "seed"), help="mc seed (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=None, help="iterations (default: the scenario's)")
    p.add_argument("--quantiles", type=int, default=1001,
                   help="number Q of quantiles of the last iteration's distributions, at levels (i + 0.5)/Q "
                        "(default: %(default)s)")
    p.add_argument("--json", action="store_true", help="machine-readable output on stdout")


def statistics(result) -> dict:
    lo, hi = result.interval(0.95)
    return {"mean": float(result.mean()), "std": float(result.std()), "skewness": float(result.skewness()),
            "kurtosis": float(result.kurtosis()), "mode": float(result.mode()), "ci95_low": float(lo),
            "ci95_high": float(hi)}


def main(args) -> int:
    import numpy as np

    from .analysis import propagate
    from .scenario import load_scenario

    try:
        scenario = load_scenario(args.config)
        if args.noise is not None:
            scenario = scenario.with_overrides(thermal_camera={"noise": args.noise, "noise_parameters": []})
        if args.quantiles < 1:
            raise ValueError(f"--quantiles must be >= 1 (got {args.quantiles})")
        res = propagate(scenario, method=args.method, size=args.size, samples=args.samples, seed=args.seed,
                        iterations=args.iterations)
        per_iteration = {"error": [statistics(d) for d in res.error], "power": [statistics(d) for d in res.power]}
        contributions = None
        terms = scenario.assumed_error_terms()
        if len(terms) > 1 or any(t.per_run for t in terms):
            # what each term contributes (e.g. noise: mlx90640's emissivity vs rounding vs pixel noise)
            from .noise_shares import noise_shares
            shares, totals = noise_shares(scenario, len(res) - 1)
            contributions = {"method": "exact variance shares (affine forms)", **totals,
                             "terms": [s.as_dict() for s in shares]}
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"sls-uq propagate: {exc}", file=sys.stderr)
        return 2
    levels = (np.arange(args.quantiles) + 0.5) / args.quantiles
    last = {"levels": levels.tolist(),
            "error": [float(v) for v in np.atleast_1d(res.error[-1].quantile(levels))],
            "power": [float(v) for v in np.atleast_1d(res.power[-1].quantile(levels))]}
    out = {"scenario": scenario.name, "method": args.method, "iterations": len(res),
           "noise": str(args.noise or scenario.camera.noise), "options": res.options,
           "runtime_ms": res.runtime_s * 1e3, "per_iteration": per_iteration, "last_iteration_quantiles": last}
    if contributions is not None:
        out["noise_contributions"] = contributions
    if args.json:
        json.dump(out, sys.stdout)
        print()
        return 0
    print(f"{scenario.name}: method {args.method}, {len(res)} iterations, run time {res.runtime_s * 1e3:.2f} ms")
    header = f"{'k':>4} | " + " ".join(f"{'E ' + n:>11}" for n in STAT_NAMES[:5]) + " | " + \
        " ".join(f"{'P ' + n:>10}" for n in ("mean", "std", "mode"))
    print(header)
    n = len(res)
    for k in sorted({0, 1, 2, 5, 10, 20, 50, 100, 150, n - 1} & set(range(n))):
        e, p = per_iteration["error"][k], per_iteration["power"][k]
        print(f"{k:>4} | " + " ".join(f"{e[s]:>11.4f}" for s in STAT_NAMES[:5]) + " | " +
              " ".join(f"{p[s]:>10.4f}" for s in ("mean", "std", "mode")))
    if contributions is not None:
        from .noise_shares import Share, format_shares
        print(format_shares([Share(**t) for t in contributions["terms"]], contributions))
    return 0
