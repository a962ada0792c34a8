"""Benchmark of the monitor's per-tick work (twin advance + both distributions + the published
statistics), without ROS: latency p50/p99 over many ticks and memory growth (resident set size).

``python -m sls_uq_monitor.monitor_bench [--config paper-gaussian] [--ticks 10000] [--repeat 3] [--json]``

Runs the twin's evaluators one after the other in the same process, their repeats interleaved
(``--evaluator all``, the default: ``compiled``, one compiled call per tick where the closed form
applies, else the tape; ``traced``, the loop's traced tape on the affine forms; ``objects``,
loop_step on the core's value objects; their outputs are equal, ``tests/test_twin_compiled.py``,
``tests/test_twin_traced.py``) and prints their figures side by side, with where a tick's time
goes (the twin's tick; the exact distributions, ``core.evaluate``; the published statistics).
Absolute times with a machine description. (The real-time 64 Hz check runs the graph:
``python -m sls_uq_monitor.bench_realtime``.) Timing never enters the tests.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
from threadpoolctl import threadpool_limits

from sls_graph.uq_wire import encode_dist
from sls_thermal_plant.measurement_noise import format_noise_spec, parse_noise_spec

from .monitor.summary import Finite, exceedance, summarize
from .scenario import load_scenario
from .twin import EVALUATORS, ONLINE_METHODS, DistributionalTwin
from .warm_kernels import freeze_startup_heap, load_core_kernels, load_twin_kernels


def machine() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


#: the clocks a run can time with: wall (what the node's latency is) or this thread's CPU time
#: (the work alone: on a shared machine another job's time slices fall into wall-clock ticks)
CLOCKS = {"wall": time.perf_counter, "cpu": time.thread_time}


def bench(config="paper-gaussian", ticks=10_000, method="exact", quantiles=19, window=0, noise=None,
          evaluator="compiled", clock="wall") -> dict:
    """The monitor node's per-frame work without ROS. Latency = what the node reports: the twin's
    tick, both distributions and every published statistic; then, as the node does after
    publishing, the tick's values are dropped and a due merge runs ("housekeeping"). The work
    per tick is the sum of both. ``noise``: a noise spec (``measurement_noise.parse_noise_spec``)
    replacing the camera's per-frame error, which the twin then assumes. ``evaluator``: the twin's
    (``twin.EVALUATORS``); the result's ``evaluator`` is what ran (a fallback says so). ``clock``:
    a key of :data:`CLOCKS` (``cpu``: every figure is this thread's CPU time, not latency)."""
    load_core_kernels()   # as the node does at start-up: no kernel loads lazily inside a timed tick
    load_twin_kernels()
    scenario = load_scenario(config)
    if noise is not None:
        name, params = parse_noise_spec(noise)
        scenario = scenario.with_overrides(thermal_camera={"noise": name, "noise_parameters": list(params)})
    twin = DistributionalTwin(scenario, method=method, window=window, evaluator=evaluator)
    freeze_startup_heap()   # (as the node, once started)
    levels = np.concatenate((np.arange(1, quantiles + 1) / (quantiles + 1), [0.025, 0.975]))
    lat = np.empty(ticks)
    work = np.empty(ticks)
    parts = np.empty((ticks, 3))    # the twin's tick, the distributions, the statistics
    merge_ms = []
    mem = []
    clock = CLOCKS[clock]
    for k in range(ticks):
        t0 = clock()
        tv = twin.advance(merge=False)
        twin.tracked_sources()
        ta = clock()
        te = ts = 0.0
        finite = Finite()
        for v in (tv.error, tv.power):   # as the node's _predict (without the publishing)
            tb = clock()
            d = twin.evaluate(v)
            tc = clock()
            st = summarize(d, levels, twin.truncation_bound(v), finite)
            encode_dist(k, 0, st, st["quantiles"])
            if v is tv.error:
                exceedance(d, 2.5)
            te += tc - tb
            ts += clock() - tc
        t1 = clock()
        parts[k] = ta - t0, te, ts
        del tv, v, d
        t2 = clock()
        if twin.merge_if_due():
            merge_ms.append((clock() - t2) * 1e3)
        t3 = clock()
        lat[k] = t1 - t0
        work[k] = t3 - t0
        if k % max(1, ticks // 10) == 0:
            mem.append(_rss())
    after = slice(ticks // 10, None)   # after the start-up transient
    ms = lambda a, q: float(np.percentile(a[after], q) * 1e3)  # noqa: E731
    return {"config": config, "noise": format_noise_spec(scenario.camera.noise, scenario.camera.noise_parameters),
            "method": method, "evaluator": twin.evaluator, "clock": "wall" if clock is time.perf_counter else "cpu",
            "ticks": ticks, "window": twin.window,
            "merge_every": twin.merge_every,
            "latency_ms_p50": ms(lat, 50), "latency_ms_p99": ms(lat, 99),
            "latency_ms_max": float(lat[after].max() * 1e3),
            "work_ms_p50": ms(work, 50), "work_ms_p99": ms(work, 99),
            "tick_ms_p50": ms(parts[:, 0], 50), "distributions_ms_p50": ms(parts[:, 1], 50),
            "statistics_ms_p50": ms(parts[:, 2], 50), "tick_ms_p99": ms(parts[:, 0], 99),
            "distributions_ms_p99": ms(parts[:, 1], 99), "statistics_ms_p99": ms(parts[:, 2], 99),
            "merge_ms_mean": float(np.mean(merge_ms)) if merge_ms else 0.0,
            "rss_mb": [round(m / 2**20, 1) for m in mem],
            "tracked_sources_final": twin.tracked_sources(), "merges": twin.merges, "machine": machine()}


def _median_run(runs):
    """One run's record with every timing figure replaced by its median over ``runs`` (and the
    p99s' range over the runs as ``latency_ms_p99_range``)."""
    out = dict(runs[0])
    for key, v in out.items():
        if key.endswith(("_p50", "_p99", "_max", "_mean")) and isinstance(v, float):
            out[key] = float(np.median([r[key] for r in runs]))
    p99 = [r["latency_ms_p99"] for r in runs]
    out["repeats"] = len(runs)
    out["latency_ms_p99_range"] = [min(p99), max(p99)]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Benchmark of the uq_monitor's per-tick work without ROS: "
                                "latency percentiles, merge cost and memory over a long run.")
    p.add_argument("--config", default="paper-gaussian",
                   help="scenario name (paper-gaussian, paper-uniform) or scenario YAML path (default: %(default)s)")
    p.add_argument("--ticks", type=int, default=10_000, help="control ticks to run (default: %(default)s)")
    p.add_argument("--method", default=ONLINE_METHODS[0], choices=ONLINE_METHODS,
                   help="the twin's evaluation method (default: %(default)s)")
    p.add_argument("--window", type=int, default=0,
                   help="noise sources kept exactly before merging (0 = the twin's default for the noise)")
    p.add_argument("--noise", default=None, metavar="SPEC",
                   help="the camera's per-frame noise (and so the twin's), SPEC as `sls-uq run --noise` "
                        "(e.g. laplace:0,0.3536, t:5,0,0.3873, a mixture 0.5*norm:-0.3,0.4 + 0.5*norm:0.3,0.4); "
                        "default: the scenario's")
    p.add_argument("--evaluator", default="all", choices=("all",) + EVALUATORS,
                   help="the twin's evaluator(s), run one after the other in this process (default: %(default)s)")
    p.add_argument("--repeat", type=int, default=1,
                   help="runs per evaluator (fresh twin each); the figures printed are the medians over the "
                        "runs, the shared machine's noise shows in their spread (default: %(default)s)")
    p.add_argument("--clock", default="wall", choices=tuple(CLOCKS),
                   help="wall: latency as the node sees it; cpu: this thread's CPU time per tick (the work "
                        "without other jobs' time slices on a shared machine; not a latency) (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    a = p.parse_args(argv)
    if a.noise is not None:
        try:
            parse_noise_spec(a.noise)
        except ValueError as exc:
            p.error(f"argument --noise: {exc}")
    evaluators = EVALUATORS if a.evaluator == "all" else (a.evaluator,)
    if a.repeat < 1:
        p.error("argument --repeat: must be >= 1")
    with threadpool_limits(limits=1, user_api="blas"):   # as the uq_monitor node runs
        # the evaluators' repeats interleaved: a shared machine's slow minutes fall on all of them
        raw = [[bench(a.config, a.ticks, a.method, window=a.window, noise=a.noise, evaluator=e, clock=a.clock)
                for e in evaluators] for _ in range(a.repeat)]
        runs = [_median_run([rep[i] for rep in raw]) for i in range(len(evaluators))]
    if a.json:
        print(json.dumps(runs if len(runs) > 1 else runs[0], indent=2))
        return 0
    r = runs[0]
    print(f"{r['config']}, noise {r['noise']} ({r['method']}, window {r['window']}, merge every {r['merge_every']}), "
          f"{r['ticks']} ticks; {r['machine']}" + ("; CPU time per tick (not latency)" if a.clock == "cpu" else ""))
    for r in runs:
        what = "CPU time" if r["clock"] == "cpu" else "latency"
        print(f"  {r['evaluator']:>8}: per-tick {what} p50 {r['latency_ms_p50']:.3f} ms, p99 {r['latency_ms_p99']:.3f} ms, "
              f"max {r['latency_ms_max']:.2f} ms (p50 of the twin's tick {r['tick_ms_p50']:.3f}, distributions "
              f"{r['distributions_ms_p50']:.3f}, statistics {r['statistics_ms_p50']:.3f}; p99 {r['tick_ms_p99']:.3f}, "
              f"{r['distributions_ms_p99']:.3f}, {r['statistics_ms_p99']:.3f}); work incl. merges p50 "
              f"{r['work_ms_p50']:.3f}, p99 {r['work_ms_p99']:.3f} ms (merge {r['merge_ms_mean']:.2f} ms); "
              f"RSS {r['rss_mb']} MB" + (f"; medians of {r['repeats']} runs (latency p99 from "
                                         f"{r['latency_ms_p99_range'][0]:.3f} to {r['latency_ms_p99_range'][1]:.3f})"
                                         if r["repeats"] > 1 else ""))
    t = runs[0]
    for o in runs[1:]:
        print(f"  {o['evaluator']} / {t['evaluator']}: latency p50 {o['latency_ms_p50'] / t['latency_ms_p50']:.2f}x, "
              f"p99 {o['latency_ms_p99'] / t['latency_ms_p99']:.2f}x; the twin's tick "
              f"{o['tick_ms_p50'] / t['tick_ms_p50']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
