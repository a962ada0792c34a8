"""Benchmark of the monitor's per-tick work (twin advance + both distributions + the published
statistics), without ROS: latency p50/p99 over many ticks and memory growth (resident set size).

``python -m sls_uq_monitor.monitor_bench [--config paper-gaussian] [--ticks 10000] [--json]``

Prints absolute times with a machine description. (The real-time 64 Hz check is a graph run:
``sls-uq run --realtime --control-rate 64``, see the README.) Timing never enters the tests.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
from threadpoolctl import threadpool_limits

from sls_thermal_plant.measurement_noise import format_noise_spec, parse_noise_spec

from .scenario import load_scenario
from .twin import ONLINE_METHODS, DistributionalTwin


def machine() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def bench(config="paper-gaussian", ticks=10_000, method="exact", quantiles=19, window=0, noise=None) -> dict:
    """The monitor node's per-frame work without ROS. Latency = what the node reports: the twin's
    tick, both distributions and every published statistic; then, as the node does after
    publishing, the tick's values are dropped and a due merge runs ("housekeeping"). The work
    per tick is the sum of both. ``noise``: a noise spec (``measurement_noise.parse_noise_spec``)
    replacing the camera's per-frame error, which the twin then assumes."""
    scenario = load_scenario(config)
    if noise is not None:
        name, params = parse_noise_spec(noise)
        scenario = scenario.with_overrides(thermal_camera={"noise": name, "noise_parameters": list(params)})
    twin = DistributionalTwin(scenario, method=method, window=window)
    levels = np.concatenate((np.arange(1, quantiles + 1) / (quantiles + 1), [0.025, 0.975]))
    lat = np.empty(ticks)
    work = np.empty(ticks)
    merge_ms = []
    mem = []
    for k in range(ticks):
        t0 = time.perf_counter()
        tv = twin.advance(merge=False)
        twin.tracked_sources()
        for v in (tv.error, tv.power):
            d = twin.evaluate(v)
            d.quantile(levels), d.mean(), d.std(), d.skewness(), d.kurtosis(), d.mode(), d.cdf(0.0)
            twin.truncation_bound(v)
        t1 = time.perf_counter()
        del tv, v, d
        t2 = time.perf_counter()
        if twin.merge_if_due():
            merge_ms.append((time.perf_counter() - t2) * 1e3)
        t3 = time.perf_counter()
        lat[k] = t1 - t0
        work[k] = t3 - t0
        if k % max(1, ticks // 10) == 0:
            mem.append(_rss())
    after = slice(ticks // 10, None)   # after the start-up transient
    ms = lambda a, q: float(np.percentile(a[after], q) * 1e3)  # noqa: E731
    return {"config": config, "noise": format_noise_spec(scenario.camera.noise, scenario.camera.noise_parameters),
            "method": method, "ticks": ticks, "window": twin.window,
            "merge_every": twin.merge_every,
            "latency_ms_p50": ms(lat, 50), "latency_ms_p99": ms(lat, 99),
            "latency_ms_max": float(lat[after].max() * 1e3),
            "work_ms_p50": ms(work, 50), "work_ms_p99": ms(work, 99),
            "merge_ms_mean": float(np.mean(merge_ms)) if merge_ms else 0.0,
            "rss_mb": [round(m / 2**20, 1) for m in mem],
            "tracked_sources_final": twin.tracked_sources(), "merges": twin.merges, "machine": machine()}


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
    p.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    a = p.parse_args(argv)
    if a.noise is not None:
        try:
            parse_noise_spec(a.noise)
        except ValueError as exc:
            p.error(f"argument --noise: {exc}")
    with threadpool_limits(limits=1, user_api="blas"):   # as the uq_monitor node runs
        r = bench(a.config, a.ticks, a.method, window=a.window, noise=a.noise)
    if a.json:
        print(json.dumps(r, indent=2))
    else:
        print(f"{r['config']}, noise {r['noise']} ({r['method']}, window {r['window']}, merge every {r['merge_every']}): "
              f"{r['ticks']} ticks, per-tick latency p50 {r['latency_ms_p50']:.3f} ms, "
              f"p99 {r['latency_ms_p99']:.3f} ms, max {r['latency_ms_max']:.2f} ms; work incl. merges "
              f"p50 {r['work_ms_p50']:.3f} ms, p99 {r['work_ms_p99']:.3f} ms (merge {r['merge_ms_mean']:.2f} ms "
              f"every {r['merge_every']} ticks); RSS {r['rss_mb']} MB; {r['machine']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
