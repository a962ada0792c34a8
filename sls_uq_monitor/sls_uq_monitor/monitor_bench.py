"""Benchmark of the monitor's per-tick work (twin advance + both distributions + the published
statistics), without ROS: latency p50/p99 over many ticks and memory growth (resident set size).

``python -m sls_uq_monitor.monitor_bench [--config paper-gaussian] [--ticks 10000] [--json]``

Prints absolute times with a machine description. (The real-time 64 Hz graph run is not part of
this module yet.) Timing never enters the tests.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from .scenario import load_scenario
from .twin import DistributionalTwin


def machine() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def bench(config="paper-gaussian", ticks=10_000, method="exact", quantiles=19, window=0) -> dict:
    scenario = load_scenario(config)
    twin = DistributionalTwin(scenario, method=method, window=window)
    levels = np.concatenate((np.arange(1, quantiles + 1) / (quantiles + 1), [0.025, 0.975]))
    lat = np.empty(ticks)
    mem = []
    for k in range(ticks):
        t0 = time.perf_counter()
        tv = twin.advance()
        for v in (tv.error, tv.power):
            d = twin.evaluate(v)
            d.quantile(levels), d.mean(), d.std(), d.skewness(), d.kurtosis(), d.mode(), d.cdf(0.0)
            twin.truncation_bound(v)
        lat[k] = time.perf_counter() - t0
        if k % max(1, ticks // 10) == 0:
            mem.append(_rss())
    half = lat[ticks // 10:]   # after the start-up transient
    return {"config": config, "method": method, "ticks": ticks, "window": twin.window,
            "latency_ms_p50": float(np.percentile(half, 50) * 1e3),
            "latency_ms_p99": float(np.percentile(half, 99) * 1e3),
            "latency_ms_max": float(half.max() * 1e3),
            "rss_mb": [round(m / 2**20, 1) for m in mem],
            "tracked_sources_final": twin.tracked_sources(), "merges": twin.merges, "machine": machine()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="paper-gaussian")
    p.add_argument("--ticks", type=int, default=10_000)
    p.add_argument("--method", default="exact", choices=("exact", "ttr", "mc"))
    p.add_argument("--window", type=int, default=0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    r = bench(a.config, a.ticks, a.method, window=a.window)
    if a.json:
        print(json.dumps(r, indent=2))
    else:
        print(f"{r['config']} ({r['method']}, window {r['window']}): {r['ticks']} ticks, per-tick latency "
              f"p50 {r['latency_ms_p50']:.3f} ms, p99 {r['latency_ms_p99']:.3f} ms, max {r['latency_ms_max']:.2f} ms; "
              f"RSS {r['rss_mb']} MB; {r['machine']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
