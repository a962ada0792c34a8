"""`sls-uq compare BAG`: offline Monte Carlo comparison of a recorded run, figures and a report.

What it does, for the scenario stored in the bag (``custom_data['scenario_yaml']``):

1. reads the live run: laser power (/sls/laser/power) and measured temperature
   (/sls/controller/measured_temperature; error = setpoint - measured) per tick, joined on the
   header stamp (tick k = round(stamp * control rate));
2. reproduces offline what the monitor computes (``analysis.propagate`` with the method and options
   of the scenario's ``uq_monitor`` section, default exact) and measures per tick its W1 to a plain
   Monte Carlo (``analysis.simulate``, --truth-samples runs) next to the MC's own expected
   sampling error; if the bag holds the monitor's /sls/uq/* topics, the recorded distributions are
   compared with the offline ones;
3. checks the live run against the offline prediction: the fraction of ticks whose recorded error /
   power lies inside the predicted 50 / 90 / 99 % central intervals (one realisation, correlated
   over ticks: a rough calibration check, not a test);
4. builds the paper's Table 1 for this run's noise (``table1``), the paper's figures beside ours,
   the speed-up at equal W1, and the figures (``figures``);
5. writes ``report/index.md`` + ``report/figures/*.png`` in the bag folder (or --out) and, with
   --json, the same content as JSON on stdout. Progress bars go to stderr.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

QUICK = {"repeats": 3, "truth_samples": 200_000}
FULL_TRUTH_SAMPLES = 1_000_000
STATS_MC_MAX = 200_000          # MC runs used for the per-iteration statistics panels
COVERAGE_LEVELS = (0.5, 0.9, 0.99)


class CompareError(Exception):
    """The bag cannot be compared (missing scenario, topics, ...): the message says what is missing."""


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", type=Path, help="recorded bag folder (sls-uq run / the recorder)")
    p.add_argument("--repeats", type=int, default=None,
                   help="repeats per Table 1 row (default: 30, or 3 with --quick)")
    p.add_argument("--sizes", type=int, nargs="+", default=None,
                   help="ttr sizes N of Table 1 (default: 4 16 32 64 128)")
    p.add_argument("--samples", type=int, nargs="+", default=None,
                   help="MC sample counts m of Table 1 (default: 256 512 1152 2048 4096 8192 16000 32000)")
    p.add_argument("--truth-samples", type=int, default=None,
                   help="plain MC runs for the ground-truth cross-check and the per-tick comparison "
                        "(default: 1000000, or 200000 with --quick)")
    p.add_argument("--quick", action="store_true",
                   help="few repeats and a smaller ground-truth MC (finishes in about a minute)")
    p.add_argument("--out", type=Path, default=None, help="report folder (default: BAG/report)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")


# --- reading the bag -----------------------------------------------------------------------------------
def load_bag(path):
    """(run, live dict) from the bag's tick-joined view, or CompareError naming what is missing. The
    live power and error are those of the closed loop's ticks (both a power and a measured
    temperature recorded), up to the last such tick."""
    import numpy as np

    from .bag import BagError, open_run

    try:
        run = open_run(path)
    except BagError as exc:
        raise CompareError(str(exc)) from exc
    ticks = run.ticks
    n = min(int(ticks[-1]) + 1, run.n_ticks)
    loop = np.zeros(n, dtype=bool)
    loop[ticks[ticks < n]] = True
    return run, {"ticks": len(ticks), "iterations": n, "power": np.where(loop, run.power[:n], np.nan),
                 "error": np.where(loop, run.error[:n], np.nan), "topics": sorted(run.topics)}


def monitor_options(scenario) -> dict:
    """The propagate options the monitor uses (the scenario's uq_monitor section; default exact)."""
    from . import core as uq

    p = scenario.node_params("uq_monitor")
    method = str(p.get("method", "exact"))
    method = method if method in uq.METHODS else "exact"
    given = uq.methods.get(method).options.from_params(p).params()   # the section's keys of this method
    return {"method": method, **{k: v for k, v in given.items() if k in p}}


# --- offline comparison ------------------------------------------------------------------------------
def coverage(results, live, levels=COVERAGE_LEVELS) -> dict:
    import numpy as np
    out = {}
    ok = np.isfinite(live)
    idx = np.nonzero(ok)[0]
    for p in levels:
        inside = 0
        for k in idx:
            lo, hi = results[k].interval(p)
            inside += int(lo - 1e-12 <= live[k] <= hi + 1e-12)
        out[str(p)] = inside / max(1, idx.size)
    # probability integral transform of each tick (uniform if the prediction is calibrated)
    pit = [float(results[k].cdf(live[k])) for k in idx]
    out["pit_mean"] = float(np.mean(pit)) if pit else math.nan
    out["ticks"] = int(idx.size)
    return out


def _per_tick_w1(results, mc, bar=None):
    import numpy as np
    from . import core as uq
    from .table1 import expected_mc_w1

    w, e = np.empty(len(results)), np.empty(len(results))
    for k, d in enumerate(results):
        s = np.asarray(mc[k], float)
        if d.std() == 0 and np.ptp(s) == 0:
            w[k], e[k] = abs(float(d.mean()) - float(s[0])), 0.0
        else:
            w[k] = uq.wasserstein(d, s)
            e[k] = expected_mc_w1(d, s.size) if d.std() > 0 else 0.0
        if bar is not None:
            bar.update(1)
    return w, e


def run_compare(bag_path, repeats=None, sizes=None, samples=None, truth_samples=None, quick=False, out=None,
                figures=True, progress=True) -> dict:
    import numpy as np

    from . import table1
    from . import paper_reference as ref
    from .analysis import nominal, propagate
    from .bag import git_commit

    t_start = time.perf_counter()
    phases = {}
    run, live = load_bag(bag_path)
    bag, scenario = run.bag, run.scenario
    repeats = repeats or (QUICK["repeats"] if quick else 30)
    truth_samples = truth_samples or (QUICK["truth_samples"] if quick else FULL_TRUTH_SAMPLES)
    sizes = tuple(sizes or table1.SIZES)
    samples = tuple(samples or table1.SAMPLES)
    if repeats < 1 or truth_samples < 1000 or any(n < 1 for n in sizes + samples):
        raise CompareError("--repeats must be >= 1, --truth-samples >= 1000, sizes and samples >= 1")
    out = Path(out) if out else Path(bag.path) / "report"
    fig_dir = out / "figures"
    if not scenario.assumed_error_terms():
        raise CompareError(f"{bag.path}: the stored scenario has no measurement noise: nothing to compare")
    n = scenario.iterations
    noise = table1.noise_name(scenario)

    # offline reproduction of the monitor + exact per-iteration results
    mon = monitor_options(scenario)
    t0 = time.perf_counter()
    offline = propagate(scenario, **mon)
    offline_ms = (time.perf_counter() - t0) * 1e3
    exact = offline if mon["method"] == "exact" and "tolerance" not in mon else propagate(scenario, "exact")
    nom_err, nom_pow = nominal(scenario)

    # plain MC paths (per tick) -> per-tick W1, ground truth cross-check
    bar = table1._bar(progress, truth_samples, f"Monte Carlo {noise}")
    mc_err, mc_pow = table1.mc_paths(scenario, truth_samples, table1.TRUTH_SEED, progress=bar)
    if bar is not None:
        bar.close()
    bar = table1._bar(progress, 2 * n, "per-tick W1")
    w1_err, exp_err = _per_tick_w1(offline.error, mc_err, bar)
    w1_pow, exp_pow = _per_tick_w1(offline.power, mc_pow, bar)
    if bar is not None:
        bar.close()
    truth = table1.ground_truth(scenario, mc=(mc_err, mc_pow))
    truth.mc_seed = table1.TRUTH_SEED
    phases["offline_mc_per_tick_s"] = time.perf_counter() - t_start

    # live run vs offline prediction
    m_live = min(live["iterations"], n)
    cov = {"error": coverage(offline.error[:m_live], live["error"][:m_live]),
           "power": coverage(offline.power[:m_live], live["power"][:m_live])}

    # recorded monitor outputs
    monitor = {"present": bool(run.uq), "topics": sorted(run.uq)}
    if run.uq:
        monitor.update(_compare_monitor(run, offline, scenario))

    # Table 1
    t0 = time.perf_counter()
    tab = table1.build(scenario, repeats=repeats, sizes=sizes, samples=samples, truth=truth, progress=progress)
    phases["table1_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()

    # figures
    figs = {}
    notes = []
    if figures:
        from . import figures as F
        sub = min(STATS_MC_MAX, truth_samples)
        ex_err_stats = F.stats_from_results(exact.error)
        ex_pow_stats = F.stats_from_results(exact.power)
        mc_err_stats = F.stats_from_samples(mc_err[:, :sub])
        mc_pow_stats = F.stats_from_samples(mc_pow[:, :sub])
        paper_e = {"std": ref.PAPER_FACTS["error_std_c"].get(noise)} if noise in ref.NOISES else None
        paper_p = {"std": ref.PAPER_FACTS["power_std_w"].get(noise)} if noise in ref.NOISES else None
        tag = f" — {scenario.name} ({noise} noise)"
        lab = f"MC ({sub:,} runs)"
        figs["error_history"] = F.error_history(fig_dir / "error_history.png", nom_err, exact.error,
                                                np.asarray(mc_err[:, :2000], float), 100, live["error"], tag)
        figs["statistics_error"] = F.statistics_panels(fig_dir / "statistics_error.png", "error", ex_err_stats,
                                                       mc_err_stats, paper_e, tag, lab)
        figs["statistics_power"] = F.statistics_panels(fig_dir / "statistics_power.png", "power", ex_pow_stats,
                                                       mc_pow_stats, paper_p, tag, lab)
        figs["evolution_heatmap"] = F.evolution_heatmap(fig_dir / "evolution_heatmap.png", exact.error,
                                                        exact.power, tag)
        figs["evolution_3d"] = F.evolution_3d(fig_dir / "evolution_3d.png", exact.error, exact.power, 10, tag)
        figs["accuracy_runtime"] = F.accuracy_runtime(fig_dir / "accuracy_runtime.png", [tab])
        figs["steady_state_histograms"] = F.steady_state_histograms(
            fig_dir / "steady_state_histograms.png", tab,
            ["exact", "ttr N=4", "ttr N=32", "ttr-tracked N=4", "ttr-tracked N=32", "ttr-tracked N=128",
             "mc m=256", "mc m=2048", "mc m=32000"])
        figs["live_vs_offline"] = F.live_vs_offline(fig_dir / "live_vs_offline.png", offline.error, offline.power,
                                                    live["error"][:m_live], live["power"][:m_live], cov)
        figs["per_tick_w1"] = F.per_tick_w1(fig_dir / "per_tick_w1.png", w1_err, w1_pow, exp_err, exp_pow,
                                            mon["method"], truth_samples)
        try:
            cal = F.calibration(fig_dir / "calibration.png")
        except Exception as exc:  # another engineer's module: never let it sink the report
            cal = None
            notes.append(f"calibration figure skipped: {type(exc).__name__}: {exc}")
        if cal is None and not notes:
            notes.append("calibration figure skipped: sls_uq_monitor.calibration is not available")
        if cal is not None:
            figs["calibration"] = cal
        figs = {k: v for k, v in figs.items() if v is not None}
    del mc_err, mc_pow
    phases["figures_s"] = time.perf_counter() - t0

    last = n - 1
    report = {
        "bag": str(bag.path), "scenario": scenario.name, "noise": noise,
        "run": {"ticks": live["ticks"], "iterations": n, "topics": live["topics"],
                "final_power_w": _f(live["power"][m_live - 1]), "final_error_c": _f(live["error"][m_live - 1]),
                "software_version": bag.software_version, "recorded_git_commit": bag.git_commit,
                "recorded_at_utc": bag.custom_data.get("recorded_at_utc")},
        "monitor_method": mon, "offline_runtime_ms": offline_ms,
        "last_tick": {"error": _stats(offline.error[last]), "power": _stats(offline.power[last])},
        "per_tick_w1": {"mc_samples": truth_samples, "mc_seed": table1.TRUTH_SEED,
                        "error": w1_err.tolist(), "power": w1_pow.tolist(),
                        "error_expected_mc": exp_err.tolist(), "power_expected_mc": exp_pow.tolist(),
                        "summary": {"error_max": float(w1_err.max()), "error_median": float(np.median(w1_err)),
                                    "power_max": float(w1_pow.max()), "power_median": float(np.median(w1_pow)),
                                    "error_max_ratio_to_expected": _ratio_max(w1_err, exp_err),
                                    "power_max_ratio_to_expected": _ratio_max(w1_pow, exp_pow)}},
        "coverage": cov, "monitor": monitor, "table1": tab.to_dict(),
        "table1_markdown": table1.markdown(tab),
        "figures": {k: str(Path(v).relative_to(out)) for k, v in figs.items()}, "notes": notes,
        "machine": table1.machine(), "versions": _versions(), "git_commit": git_commit(),
        "settings": {"quick": quick, "repeats": repeats, "sizes": list(sizes), "samples": list(samples),
                     "truth_samples": truth_samples},
    }
    report["report"] = str(out / "index.md")
    report["wall_s"] = time.perf_counter() - t_start
    report["phases_s"] = phases
    out.mkdir(parents=True, exist_ok=True)
    (out / "index.md").write_text(markdown_report(report, tab))
    (out / "report.json").write_text(json.dumps(report, indent=1, default=_json_default))
    return report


def _compare_monitor(run, offline, scenario) -> dict:
    """Recorded monitor distributions vs their offline reproduction: per tick |d mean|, |d std| and
    the largest quantile difference over the published levels; the status' live PIT and flags."""
    import numpy as np

    res = {}
    n = len(offline.error)
    for topic, name, results in (("/sls/uq/error", "error", offline.error), ("/sls/uq/power", "power", offline.power)):
        count = run.counts.get(topic)
        if not count or not count.messages:
            continue
        recs = run.uq[topic]
        skipped = count.undecodable
        dm, ds, dq, trunc = [], [], [], []
        for k, rec in sorted(recs.items()):
            if not 0 <= k < n:
                continue
            d = results[k]
            dm.append(abs(rec.get("mean", math.nan) - float(d.mean())))
            ds.append(abs(rec.get("std", math.nan) - float(d.std())))
            qs = {float(key[1:]): v for key, v in rec.items() if key.startswith("q") and key[1:].replace(".", "").isdigit()}
            if qs:
                lv = np.array(sorted(qs))
                off = np.atleast_1d(d.quantile(lv))
                dq.append(float(np.max(np.abs(np.array([qs[x] for x in lv]) - off))))
            trunc.append(rec.get("truncation_bound", math.nan))
        res[name] = {"messages": count.messages, "ticks_matched": len(dm), "undecoded": skipped,
                     "max_abs_mean_diff": _nanmax(dm), "max_abs_std_diff": _nanmax(ds),
                     "max_abs_quantile_diff": _nanmax(dq), "max_truncation_bound": _nanmax(trunc),
                     "decoded": bool(dm)}
    status = run.counts.get("/sls/uq/status")
    if status and status.messages:
        recs = run.uq["/sls/uq/status"]
        pit_e = [r["live_error_cdf"] for r in recs.values() if r.get("live_error_cdf", -1) >= 0]
        pit_p = [r["live_power_cdf"] for r in recs.values() if r.get("live_power_cdf", -1) >= 0]
        flags = 0
        for r in recs.values():
            flags |= int(r.get("flags", 0))
        lat = [r["latency_ms"] for r in recs.values() if "latency_ms" in r]
        res["status"] = {"messages": status.messages, "ticks": len(recs), "flags_seen": flags,
                         "live_error_pit_mean": float(np.mean(pit_e)) if pit_e else None,
                         "live_power_pit_mean": float(np.mean(pit_p)) if pit_p else None,
                         "live_error_inside_90": float(np.mean([(0.05 <= u <= 0.95) for u in pit_e])) if pit_e else None,
                         "live_power_inside_90": float(np.mean([(0.05 <= u <= 0.95) for u in pit_p])) if pit_p else None,
                         "latency_ms_median": float(np.median(lat)) if lat else None,
                         "latency_ms_max": float(np.max(lat)) if lat else None}
    return res


def _nanmax(v):
    import numpy as np
    a = np.asarray(v, float)
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else None


def _f(v):
    return None if v is None or not math.isfinite(float(v)) else float(v)


def _ratio_max(w, e):
    import numpy as np
    ok = e > 0
    return float(np.max(w[ok] / e[ok])) if np.any(ok) else None


def _stats(d) -> dict:
    from .propagate_cli import statistics
    return statistics(d)


def _versions() -> dict:
    import matplotlib
    import numpy
    import scipy
    from . import __version__
    return {"sls_uq_monitor": __version__, "python": sys.version.split()[0], "numpy": numpy.__version__,
            "scipy": scipy.__version__, "matplotlib": matplotlib.__version__}


def _json_default(o):
    import numpy as np
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


# --- Markdown ---------------------------------------------------------------------------------------------
def markdown_report(r: dict, tab) -> str:
    from . import paper_reference as ref
    from .table1 import protocol_text

    g = r["table1"]["ground_truth"]
    pt = r["per_tick_w1"]["summary"]
    cov = r["coverage"]
    L = [f"# Offline comparison: {r['scenario']} ({r['noise']} noise)", "",
         f"Bag: `{r['bag']}` — {r['run']['ticks']} ticks recorded; software {r['run']['software_version']} "
         f"(recorded at git {str(r['run']['recorded_git_commit'])[:10]}, {r['run']['recorded_at_utc']}); "
         f"report by git {str(r['git_commit'])[:10]} in {r['wall_s']:.1f} s"
         + (" (--quick)" if r["settings"]["quick"] else "") + ".", "",
         "## Live run", "",
         f"- final laser power {r['run']['final_power_w']:.4f} W, final tracking error "
         f"{r['run']['final_error_c']:.4f} °C",
         f"- offline prediction ({r['monitor_method']['method']}, {r['offline_runtime_ms']:.1f} ms for "
         f"{r['run']['iterations']} iterations): last tick error mean "
         f"{r['last_tick']['error']['mean']:.4f} °C, std {r['last_tick']['error']['std']:.4f} °C; power mean "
         f"{r['last_tick']['power']['mean']:.4f} W, std {r['last_tick']['power']['std']:.4f} W",
         "- recorded values inside the offline central intervals (fraction of ticks; one realisation, "
         "correlated over ticks, and the live plant is the grid simulator while the prediction uses the "
         "reduced control model — a rough calibration check):", "",
         "| quantity | 50 % | 90 % | 99 % | mean PIT |", "|---|---:|---:|---:|---:|"]
    for q in ("error", "power"):
        c = cov[q]
        L.append(f"| {q} | {100 * c['0.5']:.0f} % | {100 * c['0.9']:.0f} % | {100 * c['0.99']:.0f} % | "
                 f"{c['pit_mean']:.2f} |")
    L += ["", "## Monitor distributions against Monte Carlo, per tick", "",
          f"W1 of the offline reproduction of the monitor ({r['monitor_method']}) to "
          f"{r['per_tick_w1']['mc_samples']:,} plain MC runs, every tick: error max {pt['error_max']:.2e} °C "
          f"(median {pt['error_median']:.2e}), power max {pt['power_max']:.2e} W (median {pt['power_median']:.2e}); "
          f"the largest ratio to the MC's own expected sampling error is {_fmt_ratio(pt['error_max_ratio_to_expected'])} "
          f"(error) and {_fmt_ratio(pt['power_max_ratio_to_expected'])} (power): the differences are the MC's "
          "sampling noise when that ratio stays near 1–2.", ""]
    mon = r["monitor"]
    if mon["present"]:
        L.append(f"Recorded monitor topics: {', '.join(mon['topics'])}. Recorded distributions against their "
                 "offline reproduction (same method and options; the monitor's twin merges old noise sources, "
                 "bounded by its truncation bound):")
        L.append("")
        for q in ("error", "power"):
            if q in mon:
                m = mon[q]
                L.append(f"- {q}: {m['messages']} messages, {m['ticks_matched']} ticks matched; max |Δmean| "
                         f"{_fmt_opt(m['max_abs_mean_diff'])}, max |Δstd| {_fmt_opt(m['max_abs_std_diff'])}, "
                         f"max |Δquantile| {_fmt_opt(m['max_abs_quantile_diff'])}, max truncation bound "
                         f"{_fmt_opt(m['max_truncation_bound'])}" + ("" if m["decoded"] else " (layout not decoded)"))
        if "status" in mon:
            st = mon["status"]
            L.append(f"- status: {st['ticks']} ticks; live values inside the monitor's own 90 % interval: error "
                     f"{_fmt_pct(st['live_error_inside_90'])}, power {_fmt_pct(st['live_power_inside_90'])}; "
                     f"flags seen {st['flags_seen']}; latency median {_fmt_opt(st['latency_ms_median'])} ms, "
                     f"max {_fmt_opt(st['latency_ms_max'])} ms")
    else:
        L.append("The bag has no /sls/uq/* topics (recorded without the monitor): the monitor's outputs are "
                 "reproduced offline only.")
    L += ["", f"## Table 1 ({r['noise']} noise): accuracy and run time", "",
          "**Protocol.** " + protocol_text(tab.truth), "",
          f"Ground-truth cross-check: W1(exact at tol {g['tolerance']:.0e}, {g['mc_samples']:,}-run MC) = "
          f"{g['w1_error_vs_mc']:.2e} °C, expected MC sampling error {g['expected_error_mc_w1']:.2e} °C "
          f"(1.29σ/√m = {g['gaussian_error_mc_w1']:.2e}) → {'agree' if g['agrees'] else 'DISAGREE'}.", "",
          r["table1_markdown"], "",
          f"Paper: {ref.CITATION}; its own reading: {ref.PAPER_SPEEDUP_TEXT}."]
    if r["noise"] in ref.PAPER_EQUAL_ACCURACY:
        pe = ref.PAPER_EQUAL_ACCURACY[r["noise"]]
        L.append(f"For {r['noise']} noise the paper's Laplace N = {pe['laplace_size']} (W1 {pe['laplace_w1']}, "
                 f"{pe['laplace_ms']} ms) matches MC with {pe['mc_samples']:,} samples ({pe['mc_ms']} ms): "
                 f"{pe['mc_ms'] / pe['laplace_ms']:.0f}×.")
    L += ["", "## Figures", ""]
    captions = {"error_history": "Tracking error over the iterations, without and with noise; distribution at iteration 100",
                "live_vs_offline": "Recorded live run against the offline prediction's bands",
                "statistics_error": "Per-iteration statistics of the tracking error (exact vs MC)",
                "statistics_power": "Per-iteration statistics of the laser power (exact vs MC)",
                "evolution_heatmap": "Distribution evolution (pdf per iteration)",
                "evolution_3d": "Distribution evolution, 3-D view",
                "accuracy_runtime": "W1 and run time against size / samples, ours and the paper's",
                "steady_state_histograms": "Steady-state distributions per method over the truth",
                "per_tick_w1": "Per-tick W1 of the monitor's method to MC",
                "calibration": "Calibration-parameter uncertainty (FLIR equation, raw = 59000)"}
    for k, rel in r["figures"].items():
        L += [f"### {captions.get(k, k)}", "", f"![{captions.get(k, k)}]({rel})", ""]
    for note in r["notes"]:
        L.append(f"- Note: {note}")
    m, v = r["machine"], r["versions"]
    L += ["", "## Machine and versions", "",
          f"- CPU: {m['cpu']}, {m['cores']} cores; {m['platform']}",
          f"- Python {v['python']}, numpy {v['numpy']}, scipy {v['scipy']}, matplotlib {v['matplotlib']}, "
          f"sls_uq_monitor {v['sls_uq_monitor']}",
          f"- settings: {r['settings']}", ""]
    return "\n".join(L)


def _fmt_opt(x):
    return "-" if x is None else f"{x:.3g}"


def _fmt_pct(x):
    return "-" if x is None else f"{100 * x:.0f} %"


def _fmt_ratio(x):
    return "-" if x is None else f"{x:.2f}"


def main(args) -> int:
    try:
        report = run_compare(args.bag, repeats=args.repeats, sizes=args.sizes, samples=args.samples,
                             truth_samples=args.truth_samples, quick=args.quick, out=args.out,
                             figures=not args.no_figures, progress=not args.no_progress)
    except CompareError as exc:
        print(f"sls-uq compare: {exc}", file=sys.stderr)
        return 2
    if args.json:
        json.dump(report, sys.stdout, default=_json_default)
        print()
        return 0
    print(f"{report['scenario']} ({report['noise']} noise), {report['run']['ticks']} ticks: report {report['report']}")
    g = report["table1"]["ground_truth"]
    print(f"ground truth: W1(exact, {g['mc_samples']:,}-run MC) = {g['w1_error_vs_mc']:.2e} degC, "
          f"expected {g['expected_error_mc_w1']:.2e} -> {'agree' if g['agrees'] else 'DISAGREE'}")
    print(report["table1_markdown"])
    return 0
