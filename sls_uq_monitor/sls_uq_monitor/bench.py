"""`sls-uq bench`: the paper's Table 1 on this machine, for both paper noises (no ROS, no bag).

For the Gaussian and the uniform paper scenario: ground truth (exact at 100x tighter tolerance,
cross-checked against 10^6 plain MC runs), then W1 and run time of exact, ttr (N = 4..128, both
core modes) and MC (m = 256..32000 and 10^6) beside the paper's figures, the speed-up at equal W1,
and the machine. The goals below are reported, not asserted:

* the 200-iteration exact analysis takes <= 5 ms per noise type,
* W1(exact, truth) <= 5e-4 degC,
* exact is >= 100x faster than our vectorised MC at equal W1.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

GOAL_EXACT_MS = 5.0
GOAL_EXACT_W1 = 5e-4
GOAL_SPEEDUP = 100.0


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeats", type=int, default=None,
                   help="repeats per row (default: 10, or 3 with --quick; the paper used 30); MC rows with "
                        ">= 10^5 samples are repeated at most 3 times")
    p.add_argument("--quick", action="store_true",
                   help="3 repeats, ground-truth MC of 2x10^5 runs, no 10^6-sample MC row")
    p.add_argument("--noise", choices=("gaussian", "uniform", "both"), default="both",
                   help="which paper scenario(s) to benchmark (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
    p.add_argument("--json", action="store_true", help="machine-readable output on stdout")


def goals(tab) -> dict:
    from . import table1
    ex = tab.row("exact")
    sp = tab.speedups["exact"]
    return {
        "exact_runtime_ms": {"value": ex.ms_mean, "goal": f"<= {GOAL_EXACT_MS} ms", "met": ex.ms_mean <= GOAL_EXACT_MS},
        "exact_w1_to_truth": {"value": ex.w1_mean, "goal": f"<= {GOAL_EXACT_W1:g} degC",
                              "met": ex.w1_mean <= GOAL_EXACT_W1,
                              "truth_vs_mc_w1": tab.truth.w1_error_vs_mc,
                              "truth_vs_mc_expected": tab.truth.expected_error_mc_w1,
                              "truth_agrees_with_mc": tab.truth.agrees},
        "speedup_vs_mc_at_equal_w1": {"value": sp.get("ratio"), "bound": sp.get("bound"), "rule": sp.get("rule"),
                                      "mc_samples_max": sp.get("mc_samples_max"),
                                      "text": table1.speedup_text(sp),
                                      "goal": f">= {GOAL_SPEEDUP:g}x",
                                      "met": sp.get("ratio") is not None and sp["ratio"] >= GOAL_SPEEDUP
                                      and sp.get("bound") in ("equal", "lower")},
    }


def run_bench(repeats=None, quick=False, noises=("gaussian", "uniform"), progress=True) -> dict:
    from . import table1
    from .scenario import load_scenario

    repeats = repeats or (3 if quick else 10)
    if repeats < 1:
        raise ValueError(f"--repeats must be >= 1 (got {repeats})")
    samples = table1.SAMPLES if quick else table1.BENCH_SAMPLES
    truth_samples = 200_000 if quick else table1.TRUTH_SAMPLES
    t0 = time.perf_counter()
    out = {"machine": table1.machine(), "settings": {"repeats": repeats, "quick": quick, "samples": list(samples),
                                                     "sizes": list(table1.SIZES), "truth_samples": truth_samples},
           "tables": {}, "goals": {}, "_tables": {}}
    for noise in noises:
        sc = load_scenario(f"paper-{noise}")
        tab = table1.build(sc, repeats=repeats, samples=samples, truth_samples=truth_samples, progress=progress)
        out["tables"][noise] = tab.to_dict()
        out["goals"][noise] = goals(tab)
        out["_tables"][noise] = tab
    out["wall_s"] = time.perf_counter() - t0
    return out


def main(args) -> int:
    from . import table1
    from . import paper_reference as ref

    noises = ("gaussian", "uniform") if args.noise == "both" else (args.noise,)
    try:
        res = run_bench(args.repeats, args.quick, noises, progress=not args.no_progress)
    except ValueError as exc:
        print(f"sls-uq bench: {exc}", file=sys.stderr)
        return 2
    tables = res.pop("_tables")
    if args.json:
        from .compare import _json_default
        json.dump(res, sys.stdout, default=_json_default)
        print()
        return 0
    m = res["machine"]
    print(f"Machine: {m['cpu']}, {m['cores']} cores; Python {m['python']}, numpy {m['numpy']}, "
          f"scipy {m['scipy']}; {m['platform']}")
    print(f"Settings: {res['settings']}")
    for noise, tab in tables.items():
        print(f"\n=== {noise} noise ({tab.scenario}) ===")
        print("Protocol: " + table1.protocol_text(tab.truth))
        print(table1.text(tab))
        pe = ref.PAPER_EQUAL_ACCURACY[noise]
        print(f"paper ({ref.CITATION}): Laplace N={pe['laplace_size']} {pe['laplace_ms']} ms vs MC "
              f"m={pe['mc_samples']} {pe['mc_ms']} ms at W1 {pe['laplace_w1']}: "
              f"{pe['mc_ms'] / pe['laplace_ms']:.0f}x ({ref.PAPER_SPEEDUP_TEXT})")
        g = res["goals"][noise]
        sp = g["speedup_vs_mc_at_equal_w1"]
        print("goals (reported, not asserted):")
        print(f"  exact 200-iteration analysis {g['exact_runtime_ms']['value']:.2f} ms "
              f"(goal {g['exact_runtime_ms']['goal']}): {'met' if g['exact_runtime_ms']['met'] else 'NOT met'}")
        print(f"  W1(exact, truth) {g['exact_w1_to_truth']['value']:.2e} degC (goal {g['exact_w1_to_truth']['goal']}): "
              f"{'met' if g['exact_w1_to_truth']['met'] else 'NOT met'}; truth vs {tab.truth.mc_samples:,}-run MC "
              f"W1 {tab.truth.w1_error_vs_mc:.2e} (expected {tab.truth.expected_error_mc_w1:.2e}: "
              f"{'agree' if tab.truth.agrees else 'DISAGREE'})")
        print(f"  MC time / exact time at equal W1: {sp['text']} (goal {sp['goal']}): "
              f"{'met' if sp['met'] else 'NOT met'} — {sp['rule']}" if sp["value"] is not None else
              "  speed-up: no MC rows")
    print(f"\nwall time {res['wall_s']:.1f} s")
    return 0
