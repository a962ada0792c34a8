"""Calibration uncertainty: the paper's FLIR raw-to-temperature equation with uncertain parameters.

    T = B / ln(F + R / ((raw - J0) / (J1 tau eps tau_E) - [ (1-eps) R / (eps (e^{B/T_refl} - F))
                                                        + (1-tau) R / (eps tau (e^{B/T_atm} - F))
                                                        + (1-tau_E) R / (eps tau tau_E (e^{B/T_E} - F)) ])) - 273.15

(the paper prints eps*exp(B/T_refl) - F; the standard FLIR form, used here, is eps*(exp(B/T_refl) - F)).
T_refl and T_E are given in degC and converted to kelvin; T_atm is in kelvin (paper_facts.md).
Each term R/(e^{B/T} - F) is evaluated as R e^{-B/T} / (1 - F e^{-B/T}), so a huge B/T gives the
mathematical limit 0 instead of overflowing to inf/NaN. The same function runs on floats, numpy
sample arrays (Monte Carlo) and the core's uncertain values. Pure Python, no ROS.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

KELVIN = 273.15

#: name -> (nominal, half width of the uniform uncertainty, unit); the paper's values and ranges.
PARAMETERS = {
    "R": (16556.0, 0.05, "-"),
    "B": (1428.0, 0.05, "K"),
    "F": (1.0, 0.05, "-"),
    "J1": (22.5916, 0.00005, "counts"),
    "J0": (89.796, 0.0005, "counts"),
    "emissivity": (1.0, 0.05, "-"),
    "tau": (1.0, 0.05, "-"),
    "tau_E": (1.0, 0.05, "-"),
    "T_atm": (295.0, 0.005, "K"),
    "T_refl": (0.0, 0.05, "degC"),
    "T_E": (20.0, 0.05, "degC"),
}


def _planck_term(R, B, F, T_kelvin):
    """R / (exp(B/T) - F), written so that exp never overflows (limit 0 for B/T -> inf)."""
    q = np.exp(-B / T_kelvin)
    return R * q / (1.0 - F * q)


def flir_temperature(raw, R, B, F, J1, J0, emissivity, tau, tau_E, T_atm, T_refl, T_E):
    """Calibrated temperature (degC) of a raw reading; every argument may be uncertain."""
    eps = emissivity
    reflected = (1.0 - eps) * _planck_term(R, B, F, T_refl + KELVIN) / eps
    atmosphere = (1.0 - tau) * _planck_term(R, B, F, T_atm) / (eps * tau)
    optics = (1.0 - tau_E) * _planck_term(R, B, F, T_E + KELVIN) / (eps * tau * tau_E)
    signal = (raw - J0) / (J1 * tau * eps * tau_E) - (reflected + atmosphere + optics)
    return B / np.log(F + R / signal) - KELVIN


def nominal_temperature(raw: float = 59000.0) -> float:
    return float(flir_temperature(float(raw), **{k: v[0] for k, v in PARAMETERS.items()}))


def _check_raw(raw):
    if not np.isfinite(raw) or raw <= PARAMETERS["J0"][0]:
        raise ValueError(f"raw reading must be a finite count above J0 = {PARAMETERS['J0'][0]} (got {raw})")


def sample_parameters(samples: int, seed: int = 0) -> dict:
    """Independent uniform draws of every parameter (shape (samples,))."""
    rng = np.random.default_rng(seed)
    return {k: rng.uniform(v - h, v + h, samples) for k, (v, h, _) in PARAMETERS.items()}


def monte_carlo(raw: float = 59000.0, samples: int = 10**6, seed: int = 0) -> np.ndarray:
    """``samples`` calibrated temperatures with the parameters drawn uniformly (vectorised)."""
    _check_raw(raw)
    with np.errstate(over="ignore"):
        return flir_temperature(float(raw), **sample_parameters(samples, seed))


#: ``method="auto"`` evaluates by ``qmc`` when the value depends on at most this many sources
#: (randomised QMC beats the exact method's linearisation and MC on a few sources), else ``exact``.
AUTO_QMC_MAX_SOURCES = 16


def uncertain_temperature(raw: float = 59000.0):
    """The calibrated temperature as a core value over the uniform parameter sources."""
    from scipy import stats

    from . import core as uq

    _check_raw(raw)
    params = {k: uq.source(stats.uniform(v - h, 2 * h)) for k, (v, h, _) in PARAMETERS.items()}
    return flir_temperature(float(raw), **params)


def auto_method(value) -> str:
    """The method ``auto`` picks for ``value``: ``qmc`` for a few sources, ``exact`` otherwise."""
    from .core.methods.qmc import graph_sources
    return "qmc" if len(graph_sources(value)) <= AUTO_QMC_MAX_SOURCES else "exact"


def calibrate_distribution(raw: float = 59000.0, method: str = "auto", **options):
    """The calibrated temperature's distribution from the core: ``method`` "auto" (default:
    ``qmc`` over the 11 parameter sources, see :func:`auto_method`) or any core method. The
    result's ``provenance`` names the method that actually produced it (a fallback of ``exact``
    to Monte Carlo reads "mc (fallback from exact)")."""
    from . import core as uq

    value = uncertain_temperature(raw)
    if method == "auto":
        method = auto_method(value)
    return uq.evaluate(value, method=method, **options)


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--raw", type=float, default=59000.0, help="raw camera reading (counts; default: %(default)s)")
    from . import core as uq

    p.add_argument("--method", choices=("auto",) + uq.METHODS, default="auto",
                   help=f"core method for the distribution; auto: qmc when the value has at most "
                        f"{AUTO_QMC_MAX_SOURCES} sources (here 11), else exact (default: %(default)s)")
    p.add_argument("--size", type=int, default=uq.option_default("ttr", "size"),
                   help="ttr representation size (default: %(default)s)")
    p.add_argument("--samples", type=int, default=uq.option_default("mc", "samples"),
                   help="samples of --method mc (default: %(default)s)")
    p.add_argument("--points", type=int, default=uq.option_default("qmc", "points"),
                   help="Sobol points per randomisation of --method qmc (default: %(default)s)")
    p.add_argument("--nodes", type=int, default=uq.option_default("qmc", "nodes"),
                   help="cells of the integrated source of --method qmc (default: %(default)s)")
    p.add_argument("--replicates", type=int, default=uq.option_default("qmc", "replicates"),
                   help="independent randomisations of --method qmc (default: %(default)s)")
    p.add_argument("--mc-samples", type=int, default=10**6,
                   help="samples of the reference Monte Carlo it is compared with (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed (default: %(default)s)")
    p.add_argument("--quantiles", type=int, default=101,
                   help="number Q of quantiles reported, at levels (i + 0.5)/Q (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="machine-readable output on stdout")


def main(args) -> int:
    from . import core as uq

    try:
        _check_raw(args.raw)
        if args.quantiles < 1 or args.mc_samples < 2:
            raise ValueError("--quantiles must be >= 1 and --mc-samples >= 2")
        value = uncertain_temperature(args.raw)
        method = auto_method(value) if args.method == "auto" else args.method
        given = {"size": args.size, "samples": args.samples, "points": args.points,
                 "nodes": args.nodes, "replicates": args.replicates}
        if method in ("mc", "qmc"):
            given["seed"] = args.seed   # (the exact method's fallback keeps its own seed)
        options = uq.options_for(method, **given)
        t0 = time.perf_counter()
        dist = uq.evaluate_with(value, options)
        levels = (np.arange(args.quantiles) + 0.5) / args.quantiles
        quantiles = np.atleast_1d(dist.quantile(levels))
        runtime = time.perf_counter() - t0
        t1 = time.perf_counter()
        mc = monte_carlo(args.raw, args.mc_samples, args.seed + 1)
        mc_runtime = time.perf_counter() - t1
    except (ValueError, TypeError) as exc:
        print(f"sls-uq calibration: {exc}", file=sys.stderr)
        return 2
    lo99, hi99 = np.quantile(mc, [0.005, 0.995])
    prov = dist.provenance
    out = {
        "raw": args.raw, "method": prov.label, "requested": args.method, "nominal": nominal_temperature(args.raw),
        "unit": "degC",
        "provenance": {"method": prov.method, "requested": prov.requested, "label": prov.label,
                       "error_estimate": prov.error_estimate, "fallback_reason": prov.fallback_reason,
                       "options": options.params(), "info": dict(prov.info)},
        "mean": float(dist.mean()), "std": float(dist.std()), "skewness": float(dist.skewness()),
        "kurtosis": float(dist.kurtosis()), "interval99": [float(v) for v in dist.interval(0.99)],
        "quantiles": {"levels": levels.tolist(), "values": [float(v) for v in quantiles]},
        "runtime_ms": runtime * 1e3,
        "monte_carlo": {"samples": args.mc_samples, "mean": float(mc.mean()), "std": float(mc.std()),
                        "interval99": [float(lo99), float(hi99)], "runtime_ms": mc_runtime * 1e3,
                        "w1_to_method": float(uq.wasserstein(dist, mc)),
                        "w1_sampling_error": float(1.29 * mc.std() / np.sqrt(args.mc_samples))},
        "parameters": {k: {"nominal": v, "half_width": h, "unit": u} for k, (v, h, u) in PARAMETERS.items()},
    }
    if args.json:
        from .compare import _json_default
        print(json.dumps(out, default=_json_default))
        return 0
    m = out["monte_carlo"]
    print(f"raw {args.raw:g}: nominal {out['nominal']:.2f} degC")
    print(f"  {out['method']}: mean {out['mean']:.2f}, std {out['std']:.2f}, 99 % in "
          f"[{out['interval99'][0]:.1f}, {out['interval99'][1]:.1f}] degC ({out['runtime_ms']:.1f} ms)"
          + (f"; estimated W1 error {prov.error_estimate:.2g} degC" if prov.error_estimate is not None else ""))
    if prov.fallback_reason:
        print(f"  (asked for {prov.requested}: {prov.fallback_reason})")
    print(f"  MC {args.mc_samples:g}: mean {m['mean']:.2f}, std {m['std']:.2f}, 99 % in "
          f"[{m['interval99'][0]:.1f}, {m['interval99'][1]:.1f}] degC ({m['runtime_ms']:.0f} ms); "
          f"W1(method, MC) = {m['w1_to_method']:.3f} degC")
    return 0
