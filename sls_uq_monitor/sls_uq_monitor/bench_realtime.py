"""Benchmark of the whole graph in real time: does the monitor keep up with the camera?

``python -m sls_uq_monitor.bench_realtime [--rate 64] [--ticks 1280] [--noise SPEC ...] [--json]``

Runs ``sls-uq run --realtime`` (every node its own process, Fast DDS, recorded) once per noise and
reads the bag back: ticks the controller answered, frames in the bag, monitor statuses (a frame
the monitor missed or dropped leaves its tick without one), and the monitor's own latency per
tick (frame arrival to both distributions published, ``latency_ms`` of its status) as p50 / p99.
In real time nothing waits for the monitor: a process stalled longer than its 64-frame queue
(:data:`sls_graph.qos.REALTIME_SENSOR_DEPTH`) loses frames, so the figures depend on the machine's
load -- run it on a quiet machine and read them with the machine description printed. Timing never
enters the tests (``tests/test_runner*.py`` check the real-time run's accounting itself)."""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

from sls_thermal_plant.measurement_noise import parse_noise_spec

from .bench_families import camera_spec, families
from .monitor_bench import machine

#: the families run by default (bench_families' names; every family there with ``--noise all``)
DEFAULT_FAMILIES = ("norm", "uniform", "laplace", "logistic", "t(5)", "triang(0.3)", "truncnorm(-1,2)")


def family_specs(every: bool = False) -> list[str]:
    """Camera noise specs of bench_families' families (mean 0, std 0.5): :data:`DEFAULT_FAMILIES`
    and the mixture, or (``every``) all of them."""
    fam = families()
    chosen = list(fam) if every else [*DEFAULT_FAMILIES, next(n for n in fam if n.startswith("mixture"))]
    return [camera_spec(fam[n]) for n in chosen]


def run_one(noise: str, rate: float, ticks: int, config: str, directory: str) -> dict:
    """One real-time run with ``noise``, its accounting and the monitor's latency from the bag."""
    from .bag.run import open_run
    from .runner import run

    bag = os.path.join(directory, f"run-{len(os.listdir(directory))}")
    load = os.getloadavg()[0]          # (before this run: the graph itself loads the machine)
    t0 = time.monotonic()
    res = run(config=config, iterations=ticks, noise=noise, realtime=True, control_rate=rate, bag=bag,
              progress=False)
    wall = time.monotonic() - t0
    recorded = open_run(bag)
    status = recorded.uq.get("/sls/uq/status", {})
    timed = sorted((tick, r["latency_ms"]) for tick, r in status.items() if "latency_ms" in r)
    lat = np.array([ms for _, ms in timed], float)
    counts = {t: recorded.topics[t].count for t in ("/sls/camera/image", "/sls/laser/power", "/sls/uq/status")
              if t in recorded.topics}
    return {"noise": noise, "ticks": ticks, "answered": res.ticks, "unanswered": len(res.unanswered_ticks),
            "missing": len(res.missing_ticks), "monitor_missing": len(res.monitor_missing_ticks),
            "monitor_missing_ticks": res.monitor_missing_ticks[:20], "bag_counts": counts,
            "latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
            "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
            "latency_ms_max": float(lat.max()) if lat.size else None,
            # which tick: a start-up cost (tick 0) reads differently from a stall mid-run
            "latency_max_tick": int(timed[int(lat.argmax())][0]) if lat.size else None, "wall_s": round(wall, 1),
            "load_before": load}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sls_uq_monitor.bench_realtime",
                                description="Run the whole graph in real time per noise and report whether the "
                                            "monitor published a status for every tick, and its latency.")
    p.add_argument("--rate", type=float, default=64.0,
                   help="control rate = camera refresh rate, Hz (an MLX90640 rate; default: %(default)s)")
    p.add_argument("--ticks", type=int, default=1280, help="ticks per run (default: %(default)s, 20 s at 64 Hz)")
    p.add_argument("--noise", nargs="+", metavar="SPEC",
                   help="camera noise specs as `sls-uq run --noise` takes them, or 'all' for every family of "
                        "bench_families (default: normal, uniform, Laplace, logistic, t(5), triangular, truncated "
                        "normal and the bimodal mixture, each mean 0 std 0.5)")
    p.add_argument("--config", default="paper-gaussian", help="scenario (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    a = p.parse_args(argv)
    if a.ticks < 2:
        p.error("--ticks must be at least 2")
    if a.noise is None or a.noise == ["all"]:
        a.noise = family_specs(every=a.noise is not None)
    for spec in a.noise:   # every spec checked before the first run starts
        try:
            parse_noise_spec(spec)
        except ValueError as exc:
            p.error(f"--noise {spec!r}: {exc}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-realtime-") as tmp:
        for spec in a.noise:
            try:
                rows.append(run_one(spec, a.rate, a.ticks, a.config, tmp))
            except (ValueError, RuntimeError) as exc:
                print(f"bench_realtime: noise {spec!r}: {exc}", file=sys.stderr)
                return 1
            if not a.json:
                r = rows[-1]
                lat = ("-" if r["latency_ms_p50"] is None
                       else f"{r['latency_ms_p50']:.1f} / {r['latency_ms_p99']:.1f} ms (max {r['latency_ms_max']:.1f} at "
                          f"tick {r['latency_max_tick']})")
                print(f"{spec}: answered {r['answered']}/{r['ticks']}, monitor statuses {r['ticks'] - r['monitor_missing']}"
                      f"/{r['ticks']}, bag {r['bag_counts']}, monitor latency p50 / p99 {lat}, load "
                      f"{r['load_before']:.1f}, {r['wall_s']} s", flush=True)
    if a.json:
        print(json.dumps({"machine": machine(), "rate_hz": a.rate, "runs": rows}, indent=1))
    else:
        print(f"{a.rate:g} Hz, {a.ticks} ticks per run, {a.config}; {machine()}")
    return 0 if all(r["monitor_missing"] == 0 and r["unanswered"] == 0 and r["missing"] == 0 for r in rows) else 2


if __name__ == "__main__":
    sys.exit(main())
