"""Benchmark of `sls-uq mlx90640` by the exact method (issue #15), measured side by side in one run.

The exact method as the CLI runs it: conditioned on the uncertain emissivity (4 strata,
``core.condition``); the unconditioned exact method's times (before conditioning) in the same run.

    python -m sls_uq_monitor.bench_mlx90640 [--repeats 3] [--case quant-emissivity] [--json]
    python -m sls_uq_monitor.bench_mlx90640 --profile 25 [--case quant-emissivity]

Per case (the shipped device and frames; ``quant-emissivity``: every pixel word x read as
x + U(-0.5, 0.5) and emissivity U[0.93, 0.97], the issue's case; ``quant-aux-emissivity``: the
auxiliary words quantised too; ``quant``: quantisation only -- slow, see the README): the exact
method for one pixel (400) by the per-pixel path (the conversion on the core's values, then
``uq.evaluate``), all pixels by the per-pixel path (once: seconds) and all pixels by the
all-pixel evaluator (``pixel_batch``), wall times (median of ``repeats`` after a warm-up, the
per-pixel all-pixel run once; for the batch also its median process CPU time: on 2 shared cores the
wall time also counts the other processes' turns), the ratio, and
the largest relative differences of the two all-pixel results (mean, std, the 101 quantiles of the CLI); the same for the batch with the
core's COS-grid quadrature in every linearisation (``rule="core"``) instead of the product rule
where the core's series converges by 512 terms (the default, ``pixel_batch``). The issue's targets (<= 10 ms for one
pixel, <= 50 ms for all 768) are printed next to the figures, not asserted (tests never time).
``--profile N``: instead, where the time of the CLI's all-pixel batch goes -- cProfile's N
largest entries by own time and by cumulative time over ``repeats`` batches after a warm-up (the
profiler's overhead inflates the many small Python calls, not the compiled kernels').
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np

from .table1 import machine

TARGETS = {"one_pixel_ms": 10.0, "all_pixels_ms": 50.0}
CASES = {"quant-emissivity": dict(quant=True, aux=False, emissivity=(0.93, 0.97)),
         "quant-aux-emissivity": dict(quant=True, aux=True, emissivity=(0.93, 0.97)),
         "quant": dict(quant=True, aux=False, emissivity=(0.95, 0.95))}
LEVELS = (np.arange(101) + 0.5) / 101


def _per_pixel(params, frames, pixels, case, options, condition=False):
    from sls_thermal_plant.mlx90640_pixels import pixel_temperatures

    from . import core as uq
    from .mlx90640_cli import Inputs, _pixels_read, conditioned_sources

    src = Inputs(frames, _pixels_read(params, frames, pixels, None), case["emissivity"], None, case["quant"],
                 case["aux"], "uq")
    vals = pixel_temperatures(params, src.frames, pixels, src.emissivity, src.tr)
    nodes = tuple(conditioned_sources(src)) if condition else ()
    if nodes:       # (as the CLI: the exact method conditioned on the emissivity)
        options = uq.options_for("exact", strata=options.strata, condition_on=nodes)
    out = []
    for v in vals:
        d = uq.evaluate_with(v, options)
        out.append((d.mean(), d.std(), np.asarray(d.quantile(LEVELS)), d.method))
    return out


def _batch(params, frames, pixels, case, options, rule="gauss", condition=False):
    from . import pixel_batch

    laws, fall = pixel_batch.evaluate_pixels(params, frames, pixels, case["emissivity"], None, case["quant"],
                                             case["aux"], options, LEVELS, rule=rule, condition=condition)
    if fall:
        raise RuntimeError(f"{len(fall)} pixel(s) left to the per-pixel path")
    return [(d.mean(), d.std(), d.quantile(LEVELS), d.method) for d in laws]


def _rel(got, ref):
    """Largest relative differences of (mean, std, quantiles) over the pixels."""
    d = np.array([[abs(g[0] / r[0] - 1), abs(g[1] / r[1] - 1), float(np.max(np.abs(g[2] / r[2] - 1)))]
                  for g, r in zip(got, ref, strict=True)])
    return {"mean": float(d[:, 0].max()), "std": float(d[:, 1].max()), "quantiles": float(d[:, 2].max())}


def _timed(fn, repeats, cpu=None):
    """Median wall time of ``repeats`` calls after a warm-up (and, into ``cpu``, the median
    process CPU time: on 2 shared cores the wall time also counts other processes' turns)."""
    out = fn()
    ts, cs = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    if cpu is not None:
        cpu.append(statistics.median(cs))
    return statistics.median(ts), out


def run(cases, repeats=3):
    from sls_thermal_plant import mlx90640 as mlx

    from . import core as uq
    from .mlx90640_cli import _measured_pixels

    params = mlx.extract_parameters(mlx.load_eeprom())
    frames = mlx.load_frames()
    pixels = _measured_pixels(frames, None)
    options = uq.options_for("exact")
    res = {"machine": machine(), "targets": TARGETS, "cases": []}
    for name in cases:
        case = CASES[name]
        row = {"case": name, "pixels": len(pixels)}
        # the CLI's exact method (conditioned on the emissivity where uncertain), then the
        # unconditioned exact method (the figures before conditioning), measured in the same run
        for tag, cond in (("", True), ("unconditioned_", False)):
            one_s, _ = _timed(lambda c=case, k=cond: _per_pixel(params, frames, [400], c, options, k), repeats)
            cpu = []
            all_b, got = _timed(lambda c=case, k=cond: _batch(params, frames, pixels, c, options, condition=k),
                                repeats, cpu)
            one_b, _ = _timed(lambda c=case, k=cond: _batch(params, frames, [400], c, options, condition=k), repeats,
                              cpu)
            row.update({f"{tag}one_pixel_per_pixel_ms": one_s * 1e3, f"{tag}one_pixel_batch_ms": one_b * 1e3,
                        f"{tag}one_pixel_batch_cpu_ms": cpu[1] * 1e3,
                        f"{tag}all_pixels_batch_ms": all_b * 1e3, f"{tag}all_pixels_batch_cpu_ms": cpu[0] * 1e3,
                        f"{tag}methods": sorted({g[3] for g in got})})
            if cond:
                t0 = time.perf_counter()
                ref = _per_pixel(params, frames, pixels, case, options, True)
                all_pp = time.perf_counter() - t0
                row.update({"all_pixels_per_pixel_ms": all_pp * 1e3, "ratio_per_pixel_to_batch": all_pp / all_b,
                            "max_rel_diff": _rel(got, ref)})
                row["methods"] = sorted({r[3] for r in ref} | set(row["methods"]))
        all_g, _ = _timed(lambda c=case: _batch(params, frames, pixels, c, options, "core"), max(1, repeats // 2))
        row["unconditioned_all_pixels_batch_grid_rule_ms"] = all_g * 1e3
        res["cases"].append(row)
    return res


def report(res):
    m = res["machine"]
    lines = [f"machine: {m['cpu']}, {m['cores']} cores, python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}",
             f"targets (issue #15): one pixel <= {TARGETS['one_pixel_ms']:g} ms, all 768 <= "
             f"{TARGETS['all_pixels_ms']:g} ms (reported, not asserted)"]
    for c in res["cases"]:
        d = c["max_rel_diff"]
        lines += [f"{c['case']} ({c['pixels']} pixels; {', '.join(c['methods'])}):",
                  f"  one pixel:  per-pixel path {c['one_pixel_per_pixel_ms']:8.1f} ms   batch {c['one_pixel_batch_ms']:8.1f} ms"
                  f" (CPU {c['one_pixel_batch_cpu_ms']:.1f} ms)",
                  f"  all pixels: per-pixel path {c['all_pixels_per_pixel_ms']:8.0f} ms   batch {c['all_pixels_batch_ms']:8.0f} ms"
                  f" (CPU {c['all_pixels_batch_cpu_ms']:.0f} ms)   ratio {c['ratio_per_pixel_to_batch']:.1f}x",
                  f"  batch vs per-pixel, largest relative difference: mean {d['mean']:.1e}, std {d['std']:.1e}, "
                  f"quantiles {d['quantiles']:.1e}",
                  f"  unconditioned ({', '.join(c['unconditioned_methods'])}): one pixel per-pixel path "
                  f"{c['unconditioned_one_pixel_per_pixel_ms']:.1f} ms, batch {c['unconditioned_one_pixel_batch_ms']:.1f} ms;"
                  f" all pixels batch {c['unconditioned_all_pixels_batch_ms']:.0f} ms "
                  f"(CPU {c['unconditioned_all_pixels_batch_cpu_ms']:.0f} ms), with the core's grid rule in every step "
                  f"{c['unconditioned_all_pixels_batch_grid_rule_ms']:.0f} ms"]
    return "\n".join(lines)


def profile(case_name, repeats, top):
    """cProfile of the conditioned all-pixel batch (the CLI's case): the ``top`` largest entries
    by own time and by cumulative time, as text."""
    import cProfile
    import io
    import pstats

    from sls_thermal_plant import mlx90640 as mlx

    from . import core as uq
    from .mlx90640_cli import _measured_pixels

    params = mlx.extract_parameters(mlx.load_eeprom())
    frames = mlx.load_frames()
    pixels = _measured_pixels(frames, None)
    options = uq.options_for("exact")
    case = CASES[case_name]
    _batch(params, frames, pixels, case, options, condition=True)       # (warm-up: kernels loaded)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(repeats):
        _batch(params, frames, pixels, case, options, condition=True)
    prof.disable()
    out = io.StringIO()
    out.write(f"{case_name}, {len(pixels)} pixels, conditioned; {repeats} batches (times: totals over them)\n")
    for key in ("tottime", "cumulative"):
        pstats.Stats(prof, stream=out).strip_dirs().sort_stats(key).print_stats(top)
    return out.getvalue()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sls_uq_monitor.bench_mlx90640", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--case", action="append", choices=sorted(CASES),
                   help="case(s) to run (default: quant-emissivity and quant-aux-emissivity)")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats after a warm-up (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    p.add_argument("--profile", type=int, metavar="N",
                   help="instead: cProfile's N largest entries for the all-pixel batch of the (first) case")
    a = p.parse_args(argv)
    if a.repeats < 1:
        p.error("--repeats must be >= 1")
    if a.profile is not None:
        if a.profile < 1:
            p.error("--profile must be >= 1")
        print(profile((a.case or ["quant-emissivity"])[0], a.repeats, a.profile))
        return 0
    res = run(a.case or ["quant-emissivity", "quant-aux-emissivity"], a.repeats)
    print(json.dumps(res) if a.json else report(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
