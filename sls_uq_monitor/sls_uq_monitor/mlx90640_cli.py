"""`sls-uq mlx90640`: the MLX90640 conversion (``sls_thermal_plant.mlx90640``) of a device's EEPROM
and raw subpage frames, with the uncertainties of the reading: ADC quantisation of the pixel words
(``--adc-quantisation``: each word x read as x + U(-0.5, 0.5), independently per pixel and subpage
frame, as in Signaloid's demo of this conversion), of the auxiliary words
(``--adc-quantisation-aux``: VBE, PTAT, VDD, gain and the two compensation-pixel words of each
frame, the same way), a uniform emissivity (``--emissivity A,B``) and reflected temperature
(``--reflected-temperature A,B``). The distribution of a pixel's temperature comes from the
core (``--method``: its registry, e.g. exact / ttr / mc); ``--json`` gives the keys of
`sls-uq calibration --json` (``nominal``, ``method``, ``mean``, ``std``, ``quantiles``) for one
pixel, or a list of them with ``--all``. ``method`` is the method that produced the numbers (the
result's provenance: "mc (fallback from exact)" when the exact method fell back to Monte Carlo).
The Monte Carlo reference (``--mc-samples``) runs the same conversion on numpy sample arrays.
``--method exact`` conditions on the uncertain emissivity and reflected temperature (``--strata``
equal-probability strata each, ``core.condition``: the linearised 1 / emissivity was most of the
exact method's W1 to Monte Carlo), ``method`` then "exact (conditioned on 1 source, 4 strata)".
``--all --method exact`` with an uncertain input evaluates every pixel at once (``pixel_batch``,
``--evaluator batch``, the default: the exact method's numbers to the per-pixel path's own
rounding, ``method`` "exact (pixel batch)", ``evaluator`` "pixel batch"); pixels it leaves to the
per-pixel path (the exact method's Monte Carlo fallback) and ``--evaluator per-pixel`` say so.
Pure Python, no ROS.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

#: auxiliary words the conversion reads (frame word index: what)
AUX_WORDS = {768: "VBE (0x0700)", 776: "compensation pixel subpage 0 (0x0708)", 778: "gain (0x070A)",
             800: "PTAT (0x0720)", 808: "compensation pixel subpage 1 (0x0728)", 810: "VDD (0x072A)"}
DEFAULT_PIXEL = 400        # the pixel of Signaloid's demo
METHOD_BATCH = "exact (pixel batch)"     # the label of pixel_batch's results (pixel_batch.METHOD_LABEL)


def parse_pixel(text: str) -> int:
    """'N' (0..767, index = row * 32 + column) or 'row,col' -> pixel index."""
    parts = [t.strip() for t in str(text).split(",")]
    try:
        vals = [int(t) for t in parts]
    except ValueError:
        raise ValueError(f"--pixel must be an index 0..767 or 'row,col', got {text!r}") from None
    if len(vals) == 1:
        p = vals[0]
    elif len(vals) == 2:
        r, c = vals
        if not (0 <= r < 24 and 0 <= c < 32):
            raise ValueError(f"--pixel {text!r}: row must be 0..23 and column 0..31")
        p = r * 32 + c
    else:
        raise ValueError(f"--pixel must be an index 0..767 or 'row,col', got {text!r}")
    if not 0 <= p < 768:
        raise ValueError(f"--pixel must be an index 0..767, got {p}")
    return p


def parse_range(text, what: str, low=-np.inf, high=np.inf):
    """'v' -> (v, v); 'A,B' -> (A, B) with A < B (uniform on [A, B]); within [low, high]."""
    parts = [t.strip() for t in str(text).split(",")]
    try:
        vals = [float(t) for t in parts]
    except ValueError:
        raise ValueError(f"{what} must be a number or 'A,B', got {text!r}") from None
    if len(vals) not in (1, 2) or not all(np.isfinite(vals)):
        raise ValueError(f"{what} must be a finite number or 'A,B', got {text!r}")
    a, b = (vals[0], vals[0]) if len(vals) == 1 else vals
    if b < a or (len(vals) == 2 and a == b):
        raise ValueError(f"{what} 'A,B' needs A < B, got {text!r}")
    if a < low or b > high:
        raise ValueError(f"{what} must lie in [{low:g}, {high:g}], got {text!r}")
    return a, b


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.description = (
        "The MLX90640 conversion of a device's EEPROM and raw subpage frames, with the uncertainties of\n"
        "the reading (ADC quantisation of the pixel and auxiliary words, emissivity, reflected\n"
        "temperature) propagated by the core. --json has the keys of 'sls-uq calibration --json'\n"
        "(nominal, method, mean, std, quantiles {levels, values}); 'method' is the method that produced\n"
        "the numbers, e.g. 'mc (fallback from exact)'.")
    p.epilog = ("examples:\n"
                "  sls-uq mlx90640 --adc-quantisation --emissivity 0.93,0.97          # pixel 400, exact\n"
                "  sls-uq mlx90640 --pixel 12,16 --adc-quantisation --method mc --json\n"
                "  sls-uq mlx90640 --all --eeprom ee.csv --frame frames.csv --json\n"
                "bad input (EEPROM word, frame length, word out of range, option) exits 2 naming it.")
    p.add_argument("--eeprom", metavar="FILE", help="file of the device's 832 EEPROM words (integers 0..65535, "
                   "comma/space separated; default: the shipped device, sls_thermal_plant/data/mlx90640)")
    p.add_argument("--frame", "--frames", dest="frames", metavar="FILE",
                   help="file of raw subpage frames, one per line, 834 words each (768 pixels, 64 auxiliary, "
                   "control register 1, subpage number); a pixel is read from the frame of its subpage "
                   "(default: the shipped device's two frames)")
    p.add_argument("--pixel", default=str(DEFAULT_PIXEL), metavar="N|ROW,COL",
                   help="pixel index 0..767 (row * 32 + column) or 'row,col' (default: %(default)s); with --all, "
                   "the pixel of --figure")
    p.add_argument("--all", action="store_true", help="every pixel the frames measure: a table (a JSON list with --json)")
    p.add_argument("--emissivity", default="0.95", metavar="E|A,B",
                   help="emissivity: a value, or 'A,B' for uniform on [A, B] (default: %(default)s)")
    p.add_argument("--reflected-temperature", default=None, metavar="T|A,B",
                   help="reflected temperature (degC): a value, or 'A,B' for uniform on [A, B] (default: each "
                   "frame's Ta - 8 degC, the manufacturer's open-air value)")
    p.add_argument("--adc-quantisation", action="store_true",
                   help="read each pixel word x as x + U(-0.5, 0.5), independently per pixel and subpage frame")
    p.add_argument("--adc-quantisation-aux", action="store_true",
                   help="the same for the auxiliary words of each frame: " + ", ".join(AUX_WORDS.values()))
    p.add_argument("--pattern", choices=("chess", "interleaved"), default=None,
                   help="reading pattern (default: control register 1 bit 12)")
    from . import core as uq

    p.add_argument("--method", choices=uq.METHODS, default=uq.METHODS[0],
                   help="core method for the distribution (default: %(default)s; the exact method falls back to "
                   "Monte Carlo when its error estimate is too large, and --json's 'method' then says so)")
    p.add_argument("--size", type=int, default=uq.option_default("ttr", "size"),
                   help="ttr representation size (default: %(default)s)")
    p.add_argument("--samples", type=int, default=uq.option_default("mc", "samples"),
                   help="samples of --method mc (default: %(default)s)")
    p.add_argument("--mc-samples", type=int, default=None,
                   help="samples of the reference Monte Carlo of the same conversion (numpy sample arrays); "
                   "0 = none (default: 100000 for one pixel, 0 with --all)")
    p.add_argument("--seed", type=int, default=0, help="seed (default: %(default)s)")
    p.add_argument("--quantiles", type=int, default=101,
                   help="number Q of quantiles reported, at levels (i + 0.5)/Q (default: %(default)s)")
    p.add_argument("--figure", metavar="PNG",
                   help="write a figure of the pixel's distribution beside its Monte Carlo histogram")
    p.add_argument("--strata", type=int, default=uq.option_default("exact", "strata"),
                   help="--method exact: conditioned on the uncertain emissivity and reflected temperature, each "
                   "split into this many equal-probability strata (the mixture of the strata's exact laws; "
                   "'method' then says 'conditioned on N source(s), M strata'); 0: the unconditioned exact "
                   "method (default: %(default)s)")
    p.add_argument("--evaluator", choices=("batch", "per-pixel"), default="batch",
                   help="with --all and --method exact: 'batch' evaluates every pixel at once (the exact method's "
                   "numbers, to rounding; its 'method' label is 'exact (pixel batch)'), 'per-pixel' one pixel at a "
                   "time (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="machine-readable output on stdout")


# --------------------------------------------------------------------------------------------
# inputs: floats (nominal), the core's sources, or Monte Carlo sample arrays
# --------------------------------------------------------------------------------------------

_UNIFORM_LAWS: dict = {}


def uniform_law(lo, hi):
    """U(lo, hi) as one frozen scipy object per range: a new one costs ~1.5 ms here, and the core
    shares the immutable Source made from it -- each draw is still its own registry source."""
    from scipy import stats

    key = (float(lo), float(hi))
    law = _UNIFORM_LAWS.get(key)
    if law is None:
        if len(_UNIFORM_LAWS) >= 64:
            _UNIFORM_LAWS.clear()
        law = _UNIFORM_LAWS[key] = stats.uniform(key[0], key[1] - key[0])
    return law


class Inputs:
    """The words of every frame, the emissivity and the reflected temperature, as floats, as the
    core's sources or as sample arrays (``kind``: "nominal" | "uq" | "mc")."""

    def __init__(self, frames, pixels_read, emissivity, tr, quant, quant_aux, kind, rng=None, m=0):
        from . import core as uq

        def draw(lo, hi):
            if kind == "uq":
                return uq.source(uniform_law(lo, hi))
            return rng.uniform(lo, hi, m)

        self.frames = []
        for k, f in enumerate(frames):
            words = [float(w) for w in f]
            if kind != "nominal":
                if quant:
                    for p in pixels_read.get(k, ()):
                        words[p] = words[p] + draw(-0.5, 0.5)
                if quant_aux:
                    for i in AUX_WORDS:
                        words[i] = words[i] + draw(-0.5, 0.5)
            self.frames.append(words)

        def value(rng_):
            a, b = rng_
            if kind == "nominal" or a == b:
                return 0.5 * (a + b)
            return draw(a, b)
        self.emissivity = value(emissivity)
        self.tr = None if tr is None else value(tr)


def conditioned_sources(inputs):
    """The sources the exact method conditions on in this conversion (``core.condition``): the
    emissivity and the reflected temperature where uncertain (``Inputs`` of kind "uq"): the steps
    1 / emissivity, its product with the pixel signal and (Tr + 273.15)^4 are curved over their
    ranges (on pixel 400 the core's automatic rule picks the emissivity too)."""
    return [v for v in (inputs.emissivity, inputs.tr) if getattr(v, "_op", None) == "src"]


def _pixels_read(params, frames, pixels, pattern):
    """frame index -> the pixel words the conversion of ``pixels`` reads (the pixel, or the
    neighbours of a broken / outlier pixel)."""
    from sls_thermal_plant import mlx90640 as mlx
    from sls_thermal_plant.mlx90640_pixels import frame_for_pixel

    bad = set(params.brokenPixels) | set(params.outlierPixels)
    out = {}
    for p in pixels:
        k = frame_for_pixel(frames, p, pattern)
        ctrl, _ = mlx.validate_frame(frames[k])
        used = mlx._bad_neighbours(params, p, mlx._mode(ctrl, pattern)) if p in bad else [p]
        out.setdefault(k, set()).update(used)
    return out


def _load(args):
    from sls_thermal_plant import mlx90640 as mlx

    params = mlx.extract_parameters(mlx.load_eeprom(args.eeprom))
    frames = mlx.load_frames(args.frames)
    if not frames:
        raise ValueError(f"--frame {args.frames}: no frames in the file")
    for k, f in enumerate(frames):
        try:
            mlx.validate_frame([int(w) for w in f])      # (plain ints: the message shows the word as read)
        except mlx.Mlx90640Error as exc:
            raise ValueError(f"--frame {args.frames or 'shipped'}: frame {k} (line {k + 1}): {exc}") from None
    return params, frames


def _measured_pixels(frames, pattern):
    from sls_thermal_plant import mlx90640 as mlx

    mine = np.zeros(768, bool)
    for f in frames:
        ctrl, sub = mlx.validate_frame(f)
        mine |= mlx.pixel_subpage(np.arange(768), mlx._mode(ctrl, pattern)) == sub
    return [int(p) for p in np.flatnonzero(mine)]


def main(args) -> int:
    try:
        return _main(args)
    except (ValueError, TypeError, OSError, ArithmeticError) as exc:
        print(f"sls-uq mlx90640: {exc}", file=sys.stderr)
        return 2


def _main(args) -> int:
    from sls_thermal_plant.mlx90640_pixels import pixel_temperatures

    from . import core as uq

    emissivity = parse_range(args.emissivity, "--emissivity", 1e-3, 1.0)
    tr = None if args.reflected_temperature is None else parse_range(
        args.reflected_temperature, "--reflected-temperature", -273.0, 1000.0)
    if args.quantiles < 1:
        raise ValueError("--quantiles must be >= 1")
    mc_samples = args.mc_samples if args.mc_samples is not None else (0 if args.all else 100_000)
    if mc_samples < 0 or mc_samples == 1:
        raise ValueError(f"--mc-samples must be 0 or >= 2, got {mc_samples}")
    if args.figure and mc_samples == 0:
        mc_samples = 100_000
    params, frames = _load(args)
    pixel = parse_pixel(args.pixel)
    pixels = _measured_pixels(frames, args.pattern) if args.all else [pixel]
    if args.figure and pixel not in pixels:
        pixels = pixels + [pixel]
    read = _pixels_read(params, frames, pixels, args.pattern)
    flags = (args.adc_quantisation, args.adc_quantisation_aux)

    nominal = Inputs(frames, read, emissivity, tr, *flags, "nominal")
    nominal_t = pixel_temperatures(params, nominal.frames, pixels, nominal.emissivity, nominal.tr, pattern=args.pattern)
    if args.strata < 0 or args.strata == 1 or args.strata > 64:
        raise ValueError(f"--strata must be 0 (no conditioning) or 2..64, got {args.strata}")
    given = {"size": args.size, "samples": args.samples}
    if args.method == "mc":
        given["seed"] = args.seed
    condition = args.method == "exact" and args.strata > 0
    if condition:
        given["strata"] = args.strata
    options = uq.options_for(args.method, **given)
    levels = (np.arange(args.quantiles) + 0.5) / args.quantiles
    t0 = time.perf_counter()
    uncertain = args.adc_quantisation or args.adc_quantisation_aux or emissivity[0] < emissivity[1] or (
        tr is not None and tr[0] < tr[1])
    dists, evaluator = None, "per pixel"
    # (a Monte Carlo reference of every pixel compares with the core's result objects: per pixel)
    if args.all and args.method == "exact" and uncertain and args.evaluator == "batch" and (
            args.figure or not mc_samples):
        dists, evaluator = _batch(params, frames, pixels, emissivity, tr, flags, options, levels, args.pattern,
                                  condition)
        if dists is not None and args.figure:
            dists[pixels.index(pixel)] = None      # the figure's pixel: the core's result (pdf, W1)
    if dists is None or any(d is None for d in dists):
        todo = [i for i in range(len(pixels)) if dists is None or dists[i] is None]
        sub = [pixels[i] for i in todo]
        src = Inputs(frames, _pixels_read(params, frames, sub, args.pattern), emissivity, tr, *flags, "uq")
        values = pixel_temperatures(params, src.frames, sub, src.emissivity, src.tr, pattern=args.pattern)
        dists = dists or [None] * len(pixels)
        nodes = tuple(conditioned_sources(src)) if condition else ()
        opts = uq.options_for(args.method, **given, condition_on=nodes) if nodes else options
        for i, v in zip(todo, values, strict=True):
            dists[i] = uq.evaluate_with(v, opts)
    runtime = time.perf_counter() - t0
    records = []
    for p, t_nom, d in zip(pixels, nominal_t, dists, strict=True):
        prov = d.provenance
        q = np.atleast_1d(d.quantile(levels))
        records.append({
            "pixel": p, "row": p // 32, "column": p % 32, "unit": "degC", "nominal": float(t_nom),
            "method": d.method, "requested": prov.requested, "fallback_reason": prov.fallback_reason,
            "mean": float(d.mean()), "std": float(d.std()),
            "interval99": [float(v) for v in d.interval(0.99)] if d.std() > 0 else [float(d.mean())] * 2,
            "quantiles": {"levels": levels.tolist(), "values": [float(v) for v in q]},
        })
    mc = {}
    if mc_samples:
        mc_pixels = [pixel] if (args.figure and args.all) else pixels
        rng = np.random.default_rng(args.seed + 1)
        for p in mc_pixels:
            t1 = time.perf_counter()
            s = Inputs(frames, _pixels_read(params, frames, [p], args.pattern), emissivity, tr, *flags, "mc",
                       rng=rng, m=mc_samples)
            x = np.broadcast_to(pixel_temperatures(params, s.frames, [p], s.emissivity, s.tr,
                                                   pattern=args.pattern)[0], (mc_samples,))
            mc[p] = (np.asarray(x, dtype=float), time.perf_counter() - t1)
        for r, d in zip(records, dists, strict=True):
            if r["pixel"] in mc:
                x, rt = mc[r["pixel"]]
                r["monte_carlo"] = {
                    "samples": mc_samples, "mean": float(x.mean()), "std": float(x.std()), "runtime_ms": rt * 1e3,
                    "w1_to_method": float(uq.wasserstein(d, x)) if d.std() > 0 else float(np.mean(np.abs(x - d.mean()))),
                    # W1 of an m-sample empirical law to its own law, ~1.29 std / sqrt(m) (calibration's figure)
                    "w1_sampling_error": float(1.29 * x.std() / np.sqrt(mc_samples))}
    inputs = {"eeprom": args.eeprom or "shipped", "frames": args.frames or "shipped",
              "emissivity": list(emissivity), "reflected_temperature": None if tr is None else list(tr),
              "adc_quantisation": args.adc_quantisation, "adc_quantisation_aux": args.adc_quantisation_aux,
              "pattern": args.pattern}
    if args.figure:
        k = pixels.index(pixel)
        _figure(args.figure, records[k], dists[k], mc[pixel][0])
    if not args.all:
        records = [r for r in records if r["pixel"] == pixel]
    for r in records:
        r["inputs"] = inputs
        r["evaluator"] = evaluator if r["method"].startswith(METHOD_BATCH[:-1]) else "per pixel"
        r["runtime_ms"] = runtime * 1e3 / len(pixels)
    if args.json:
        print(json.dumps(records if args.all else records[0]))
        return 0
    if args.all:
        print(f"{'pixel':>5} {'row':>3} {'col':>3} {'nominal':>9} {'mean':>9} {'std':>7} {'q0.05':>9} "
              f"{'q0.95':>9}  method")
        for r, d in zip(records, dists, strict=True):
            lo, hi = np.atleast_1d(d.quantile([0.05, 0.95]))
            print(f"{r['pixel']:5d} {r['row']:3d} {r['column']:3d} {r['nominal']:9.3f} {r['mean']:9.3f} "
                  f"{r['std']:7.4f} {lo:9.3f} {hi:9.3f}  {r['method']}")
        print(f"# {len(records)} pixels, {runtime * 1e3:.0f} ms ({runtime * 1e3 / len(records):.2f} ms per pixel; "
              f"{evaluator})")
        return 0
    r = records[0]
    print(f"pixel {r['pixel']} (row {r['row']}, column {r['column']}): nominal {r['nominal']:.4f} degC")
    print(f"  {r['method']}: mean {r['mean']:.4f}, std {r['std']:.4f}, 99 % in "
          f"[{r['interval99'][0]:.3f}, {r['interval99'][1]:.3f}] degC ({r['runtime_ms']:.1f} ms)")
    if "monte_carlo" in r:
        m = r["monte_carlo"]
        print(f"  MC {m['samples']:g}: mean {m['mean']:.4f}, std {m['std']:.4f} degC ({m['runtime_ms']:.0f} ms); "
              f"W1(method, MC) = {m['w1_to_method']:.2e} degC (MC sampling error ~{m['w1_sampling_error']:.1e})")
    return 0


def _batch(params, frames, pixels, emissivity, tr, flags, options, levels, pattern, condition):
    """The laws of ``pixels`` by the all-pixel evaluator (``pixel_batch``: the exact method's
    numbers, every pixel at once), or (None, reason) when it does not apply; None entries are
    pixels it leaves to the per-pixel path (the exact method's Monte Carlo fallback)."""
    from . import pixel_batch

    try:
        # (a step whose COS series needs more than 4096 terms -- quantisation alone -- is no faster
        # batched: the per-pixel path then)
        laws, fall = pixel_batch.evaluate_pixels(params, frames, pixels, emissivity, tr, *flags, options, levels,
                                                 pattern=pattern, max_terms=4096, condition=condition)
    except pixel_batch.NotBatchable as exc:
        return None, f"per pixel (pixel batch not applicable: {exc})"
    return laws, ("pixel batch" if not fall else f"pixel batch, {len(fall)} pixel(s) per pixel")


def _figure(path, record, dist, samples):
    from .figures import _plt

    if not dist.std() > 0:
        raise ValueError("--figure: the pixel's temperature is not uncertain (no --adc-quantisation*, --emissivity "
                         "A,B or --reflected-temperature A,B): nothing to plot")
    plt = _plt()
    lo, hi = np.quantile(samples, [0.0005, 0.9995])
    pad = 0.05 * (hi - lo)
    x = np.linspace(lo - pad, hi + pad, 400)
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5), sharex=True, sharey=True)
    a.plot(x, np.asarray(dist.pdf(x), dtype=float), color="C0")
    a.set_title(f"{record['method']}")
    b.hist(samples, bins=120, range=(lo - pad, hi + pad), density=True, color="C1", alpha=0.7)
    b.plot(x, np.asarray(dist.pdf(x), dtype=float), color="C0", lw=0.8, label=record["method"])
    b.set_title(f"Monte Carlo, {samples.size:g} samples")
    b.legend(loc="upper right")
    for ax in (a, b):
        ax.set_xlabel("To (degC)")
    a.set_ylabel("density")
    fig.suptitle(f"MLX90640 pixel {record['pixel']} (row {record['row']}, column {record['column']})")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
