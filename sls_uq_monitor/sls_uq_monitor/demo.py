"""`sls-uq demo` (= `make demo`): both paper scenarios end to end.

For paper-gaussian and paper-uniform: run the whole graph as separate processes (``runner.run``,
lockstep, recorded into ``bags/demo-<scenario>-<UTC timestamp>``; with the uq_monitor node when
the package has it), then ``sls-uq compare --quick`` on each bag, and print a summary table (ticks,
final power, std of error / power at the last tick, W1 of exact to the truth, the ground-truth
cross-check, the speed-up) with the reports' paths.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

SCENARIOS = ("paper-gaussian", "paper-uniform")


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bag-root", type=Path, default=None,
                   help="folder for the demo bags (default: bags/ of the project)")
    p.add_argument("--iterations", type=int, default=None, help="ticks per run (default: the scenario's, 200)")
    p.add_argument("--repeats", type=int, default=3, help="Table 1 repeats per row (default: %(default)s)")
    p.add_argument("--truth-samples", type=int, default=200_000,
                   help="plain MC runs of the comparison (default: %(default)s)")
    p.add_argument("--scenario", choices=SCENARIOS, action="append", default=None,
                   help="run only this scenario (repeatable; default: both)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")


def monitor_available() -> bool:
    return importlib.util.find_spec("sls_uq_monitor.monitor.node") is not None


def main(args) -> int:
    from . import compare, table1
    from .runner import DEFAULT_BAG_ROOT, run

    root = Path(args.bag_root) if args.bag_root else DEFAULT_BAG_ROOT
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    use_monitor = monitor_available()
    progress = not args.no_progress
    t0 = time.perf_counter()
    rows = []
    for name in args.scenario or SCENARIOS:
        bag = root / f"demo-{name}-{stamp}"
        print(f"[demo] {name}: running the graph ({'with' if use_monitor else 'without'} the uq_monitor node) "
              f"-> {bag}", file=sys.stderr)
        try:
            result = run(config=name, iterations=args.iterations, bag=bag, record=True, monitor=use_monitor,
                         progress=progress)
        except (RuntimeError, FileExistsError, ValueError) as exc:
            print(f"sls-uq demo: {name}: {exc}", file=sys.stderr)
            return 1
        print(f"[demo] {name}: {result.ticks} ticks in {result.wall_s:.1f} s; comparing offline", file=sys.stderr)
        try:
            rep = compare.run_compare(bag, repeats=args.repeats, truth_samples=args.truth_samples, quick=True,
                                      progress=progress)
        except compare.CompareError as exc:
            print(f"sls-uq demo: {name}: {exc}", file=sys.stderr)
            return 1
        t = rep["table1"]
        exact = next(r for r in t["rows"] if r["method"] == "exact")
        sp = t["speedups"]["exact"]
        rows.append({"scenario": name, "bag": str(bag), "report": rep["report"], "ticks": result.ticks,
                     "run_wall_s": result.wall_s, "compare_wall_s": rep["wall_s"],
                     "monitor": use_monitor, "final_power_w": result.final_power_w,
                     "last_error_std_c": rep["last_tick"]["error"]["std"],
                     "last_power_std_w": rep["last_tick"]["power"]["std"],
                     "exact_w1_c": exact["w1_mean"], "exact_ms": exact["runtime_ms_mean"],
                     "truth_vs_mc_w1_c": t["ground_truth"]["w1_error_vs_mc"],
                     "truth_vs_mc_expected_c": t["ground_truth"]["expected_error_mc_w1"],
                     "speedup": sp.get("ratio"), "speedup_bound": sp.get("bound"),
                     "speedup_mc_samples_max": sp.get("mc_samples_max"),
                     "speedup_text": table1.speedup_text(sp),
                     "coverage90_error": rep["coverage"]["error"]["0.9"],
                     "coverage90_power": rep["coverage"]["power"]["0.9"]})
    wall = time.perf_counter() - t0
    if args.json:
        print(json.dumps({"wall_s": wall, "monitor": use_monitor, "scenarios": rows}, indent=2))
        return 0
    print()
    print(summary_text(rows, use_monitor))
    print(f"demo wall time {wall:.1f} s")
    return 0


def summary_text(rows: list, use_monitor: bool) -> str:
    """The demo's summary table (one row per scenario, as collected by :func:`main`). The speed-up
    is ``table1.speedup_text`` of the comparison's figure: with the MC rows it rests on."""
    lines = [
        f"{'scenario':<16} {'ticks':>5} {'P final':>8} {'std E':>8} {'std P':>8} {'W1 exact':>9} "
        f"{'exact ms':>8} {'W1 truth~MC':>11} {'90% cov E/P':>11}  speed-up at equal W1",
        f"{'':<16} {'':>5} {'(W)':>8} {'(degC)':>8} {'(W)':>8} {'(degC)':>9} {'':>8} {'(degC)':>11}"]
    for r in rows:
        fp = f"{r['final_power_w']:.3f}" if r["final_power_w"] is not None else "-"
        cov = f"{100 * r['coverage90_error']:.0f}/{100 * r['coverage90_power']:.0f}%"
        lines.append(f"{r['scenario']:<16} {r['ticks']:>5} {fp:>8} {r['last_error_std_c']:>8.4f} "
                     f"{r['last_power_std_w']:>8.4f} {r['exact_w1_c']:>9.1e} {r['exact_ms']:>8.1f} "
                     f"{r['truth_vs_mc_w1_c']:>11.1e} {cov:>11}  {r['speedup_text']}")
    lines.append("")
    lines += [f"report: {r['report']}" for r in rows]
    lines.append("std E / std P: offline prediction at the last tick; W1 exact: to the ground truth (exact at "
                 "100x tighter tolerance); W1 truth~MC: the truth's cross-check against the comparison's MC; "
                 "speed-up: MC time at exact's W1 / exact time, over the MC rows named (those of the quick "
                 "comparison; >= : a lower bound, which grows with the largest MC row: `sls-uq bench` adds "
                 "m = 10^6 and so reports a larger one; see the reports)")
    if not use_monitor:
        lines.append("note: sls_uq_monitor.monitor.node is not available: the graph ran without the uq_monitor "
                     "node; the monitor's outputs were reproduced offline only")
    return "\n".join(lines)
