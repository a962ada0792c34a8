"""`sls-uq noise estimate BAG`: estimate the measurement noise of a recorded run from its innovations.

The innovation of tick k is the controller's measured ROI temperature minus the identified control
model's prediction of the true ROI temperature from the powers commanded before it
(``noise_check.InnovationTracker``). With a right model it is one draw of the whole ROI measurement
error: the camera's per-frame noise eps_t plus, when the scenario has them, the ROI mean of the
per-pixel noise and of the rounding errors (``measurement_noise.roi_error_terms``), plus the model's
own error (< 0.01 degC on the paper's grid plant). The estimate is of that sum.

Source (``--source``, default auto): the bag's ``/sls/uq/status`` ``innovation`` field (status
layout v2) when recorded, else recomputed from the recorded measured temperatures and powers with
the stored scenario's control model, the way the monitor does it (a tick without a power advances
on the safe power). Both routes are computed and compared: when the monitor missed controller
messages (a loaded machine: it subscribed late and had no power for the first ticks) it predicted
on the safe power and its innovations are off by up to ~0.6 degC for ~100 ticks after -- enough to
hide a uniform law --, so when the bag records the whole loop and the two disagree, the recomputed
ones are used and a warning says why. Ticks without a measurement are skipped.

Fits: candidate scipy.stats families (``FAMILIES`` and the camera's configured one) by maximum
likelihood (``rv_continuous.fit``), ranked by AIC = 2 k - 2 log L. The chosen family ("best") is
the one with the fewest parameters among those within ``AIC_TIE`` of the lowest AIC (Burnham &
Anderson: a difference below 2 is no real support for the richer model; a family with a free shape,
e.g. gennorm or t, nests the Gaussian and beats it by AIC on ~16 % of Gaussian samples by chance).
Goodness of fit: the Kolmogorov-Smirnov test against the fitted law (its p-value treats the fitted
parameters as known: optimistic) and, for the families ``scipy.stats.anderson`` knows (norm,
logistic), the Anderson-Darling test with its own p-value for estimated parameters (interpolated
in scipy's tables, so clipped to their range: norm 0.01-0.15, logistic 0.005-0.25).

The snippet gives the chosen law in the convention of the monitor's ``noise_model`` /
``noise_model_parameters`` (that of the camera's ``noise`` / ``noise_parameters``): gaussian
[sigma] / uniform [half_width] when the mean is consistent with 0 (the 95 % interval of the
innovations' mean holds 0), else scipy names with [shapes..., loc, scale] (a shifted uniform is
written as trapezoid [0, 1, loc, scale], which is U[loc, loc + scale], because the name 'uniform'
is the zero-mean preset). When the scenario has other ROI error terms, the monitor adds them to
the per-frame noise itself, so the snippet's per-frame law is the fitted one with its scale shrunk
to the variance left after them (a variance match; the shape is not deconvolved).

Exit status: 0 done; 2 a bad argument, a bag that cannot be read, or fewer than
``MIN_INNOVATIONS`` innovations.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from pathlib import Path

import numpy as np

#: the candidate families fitted to every run (plus the camera's configured family)
FAMILIES = ("norm", "uniform", "laplace", "logistic", "t", "gennorm")
#: scipy.stats.anderson's distributions among the candidates (it estimates their parameters itself)
ANDERSON = ("norm", "logistic")
MIN_INNOVATIONS = 20
AIC_TIE = 2.0
BOOTSTRAP_RESAMPLES = 2000
AGREE = 1e-6     # degC: the two routes to the innovations agree to ~1e-12 when they saw the same loop
PRESET_FAMILY = {"gaussian": "norm", "uniform": "uniform"}


class NoiseEstimateError(ValueError):
    """The estimate cannot be made (the message names why)."""


def configure_parser(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="noise_command", metavar="ACTION", required=True)
    p = sub.add_parser("estimate", help="fit the measurement noise of a recorded run from its innovations",
                       description="Estimate the measurement noise from a recorded run's innovations (measured ROI "
                       "temperature minus the control model's prediction from the commanded powers): the bag's "
                       "status 'innovation' field, or recomputed from the measured temperatures and powers for "
                       "bags without it. Fits scipy.stats families by maximum likelihood, ranks them by AIC, tests "
                       "the fit (Kolmogorov-Smirnov, Anderson-Darling) and prints a scenario snippet with the "
                       "chosen law for the monitor (noise_model / noise_model_parameters).")
    p.add_argument("bag", help="bag folder (or its .mcap file) recorded with `sls-uq run`")
    p.add_argument("--from-tick", type=int, default=0, metavar="N",
                   help="leave out the ticks before N (a start-up part; default: %(default)s)")
    p.add_argument("--source", choices=("auto", "status", "recompute"), default="auto",
                   help="where the innovations come from: status = the monitor's published ones, recompute = from "
                        "the recorded measured temperatures and powers; auto (default) = the status's unless the "
                        "bag has no such field or they disagree with the recorded loop (the monitor missed messages)")
    p.add_argument("--family", action="append", default=[], metavar="NAME",
                   help="also fit this scipy.stats family (repeatable)")
    p.add_argument("--figure", type=Path, metavar="PNG",
                   help="write a QQ-plot against the best fit and a histogram with the best two densities")
    p.add_argument("--snippet", type=Path, metavar="FILE", help="write the scenario snippet (YAML) to FILE")
    p.add_argument("--json", action="store_true", help="machine-readable output (one JSON object)")


# -- innovations ---------------------------------------------------------------------------------
def recorded_innovations(run):
    """Per-tick innovations from the status (NaN where the monitor had no measurement), or None for a
    bag whose status layout has no innovation field (v1) or without a status."""
    from sls_graph import uq_wire
    from sls_graph.topics import UQ_STATUS_TOPIC

    rows = run.uq.get(UQ_STATUS_TOPIC, {})
    if not rows or not any("innovation" in r for r in rows.values()):
        return None
    no_measurement = uq_wire.BAD_FRAME | uq_wire.NO_MEASUREMENT | uq_wire.BAD_MEASUREMENT
    out = np.full(run.n_ticks, np.nan)
    for k, row in rows.items():
        # the status writes 0 when there is no innovation: its flags tell
        if 0 <= k < run.n_ticks and "innovation" in row and not int(row["flags"]) & no_measurement:
            out[k] = row["innovation"]
    return out


def loop_innovations(model, measured, power, safe_power: float):
    """Innovations of a loop record: per tick, ``measured`` minus the model's prediction from the
    powers before it (NaN where ``measured`` is NaN); a NaN power advances on ``safe_power``, as the
    monitor does for a tick without a command."""
    from .noise_check import InnovationTracker

    tracker = InnovationTracker(model)
    out = np.full(len(measured), np.nan)
    for k, (m, p) in enumerate(zip(measured, power)):
        if math.isfinite(m):
            out[k] = tracker.innovation(m)
        tracker.advance(p if math.isfinite(p) else safe_power)
    return out


def recomputed_innovations(run, model=None):
    """Per-tick innovations from the recorded measured temperatures and powers with the stored
    scenario's control model, as the monitor computes them (NaN where no measurement)."""
    return loop_innovations(model if model is not None else run.scenario.control_model(), run.measured, run.power,
                            run.scenario.safe_power)


def _span(ticks) -> str:
    ticks = np.asarray(ticks)
    return f"tick {ticks[0]}" if ticks.size == 1 else f"{ticks.size} ticks in {ticks[0]}-{ticks[-1]}"


def innovations_of(run, from_tick: int = 0, source: str = "auto"):
    """(ticks, innovations, source text, warnings) of a recorded run from ``from_tick`` on.

    ``source``: 'status' the monitor's published innovations (status layout v2); 'recompute' from the
    recorded measured temperatures and powers; 'auto' the status's unless the bag records the whole
    loop (a power and a measured temperature at every tick) and the two disagree (> ``AGREE`` degC)
    somewhere: then the monitor missed controller messages and predicted on the safe power, and its
    innovations are off for the plant's time constants after -- the recomputed ones are used."""
    from sls_graph import uq_wire
    from sls_graph.topics import UQ_STATUS_TOPIC

    notes = []
    status = None if source == "recompute" else recorded_innovations(run)
    if source == "status" and status is None:
        raise NoiseEstimateError(f"{run.path}: the bag has no /sls/uq/status innovation field (status layout v1 or "
                                 "no monitor): use --source recompute")
    recomputed = None if source == "status" else recomputed_innovations(run)
    if status is None:
        per_tick = recomputed
        text = ("recomputed from the recorded measured temperatures and powers with the stored scenario's control "
                "model (" + ("--source recompute" if source == "recompute" else
                             "the bag has no /sls/uq/status innovation field") + ")")
    else:
        per_tick, text = status, "the bag's /sls/uq/status 'innovation' field (status layout v2)"
        if recomputed is not None:
            both = np.isfinite(status) & np.isfinite(recomputed)
            off = np.nonzero(both & (np.abs(np.where(both, status - recomputed, 0.0)) > AGREE))[0]
            complete = bool(np.all(np.isfinite(run.power)) and np.all(np.isfinite(run.measured)))
            if off.size and complete:
                flags = run.uq_field(UQ_STATUS_TOPIC, "flags")
                lacking = np.nonzero(np.isnan(flags) | (np.nan_to_num(flags).astype(int) & (
                    uq_wire.NO_POWER | uq_wire.BAD_POWER | uq_wire.NO_MEASUREMENT | uq_wire.BAD_MEASUREMENT)
                    != 0))[0]
                worst = float(np.max(np.abs(status[off] - recomputed[off])))
                notes.append(f"the monitor's innovations differ from the recomputed ones at {_span(off)} (by up to "
                             f"{worst:.3g} degC): it lacked the controller's messages at {_span(lacking)} and predicted "
                             "on the safe power there; the bag records the whole loop, so the recomputed innovations "
                             "are used (--source status to use the monitor's anyway)")
                per_tick = recomputed
                text = ("recomputed from the recorded measured temperatures and powers with the stored scenario's "
                        "control model (the status's innovations disagree with the recorded loop)")
            elif off.size:
                notes.append(f"the monitor's innovations differ from the recomputed ones at {_span(off)}, but the bag "
                             "does not record a power and a measurement at every tick: the monitor's are used")
            else:
                missing = int(np.sum(np.isfinite(recomputed) & ~np.isfinite(status)))
                text += f"; recomputed from the recorded loop they agree within {AGREE:g} degC"
                if missing:
                    text += f" (the status lacks {missing} of the recorded measurements)"
    ticks = np.nonzero(np.isfinite(per_tick))[0]
    ticks = ticks[ticks >= from_tick]
    return ticks, per_tick[ticks], text, notes


# -- fits ----------------------------------------------------------------------------------------
def _param_names(dist) -> list[str]:
    shapes = [s.strip() for s in dist.shapes.split(",")] if dist.shapes else []
    return [*shapes, "loc", "scale"]


def fit_family(x: np.ndarray, name: str) -> dict:
    """Maximum-likelihood fit of the scipy.stats family ``name`` with its KS (and AD) test."""
    from scipy import stats

    dist = getattr(stats, name, None)
    if not isinstance(dist, stats.rv_continuous):
        raise NoiseEstimateError(f"unknown family '{name}': use the name of a continuous scipy.stats distribution")
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")   # optimiser chatter of the shape families
        try:
            params = tuple(float(v) for v in dist.fit(x))
            frozen = dist(*params)
            loglik = float(np.sum(frozen.logpdf(x)))
            ks = stats.kstest(x, frozen.cdf)
            var = float(frozen.var())
        except Exception as exc:   # a family that cannot be fitted to these data is reported, not fatal
            return {"family": name, "error": f"fit failed: {exc}", "aic": math.inf}
        ad = stats.anderson(x, name, method="interpolate") if name in ANDERSON else None
    k = len(params)
    out = {"family": name, "parameters": dict(zip(_param_names(dist), params)), "k": k,
           "log_likelihood": loglik, "aic": 2 * k - 2 * loglik if math.isfinite(loglik) else math.inf,
           "std": math.sqrt(var) if math.isfinite(var) and var >= 0 else math.inf,
           "ks_statistic": float(ks.statistic), "ks_pvalue": float(ks.pvalue)}
    if ad is not None:
        out["ad_statistic"], out["ad_pvalue"] = float(ad.statistic), float(ad.pvalue)
    limit = _LIMITS.get(name)
    if limit and out["parameters"][limit[0]] > limit[1]:
        out["note"] = limit[2]
    return out


#: shape parameters that ran off to their limit family (the fit is then that family with a spare parameter)
_LIMITS = {"t": ("df", 1e6, "df at its limit: the normal law"),
           "gennorm": ("beta", 1e3, "beta at its limit: the uniform law (scipy's gennorm cdf is inaccurate "
                                    "there: its KS figures are not meaningful)")}


def _other_terms(scenario):
    """The ROI error terms of the camera besides the per-frame noise (pixel noise, rounding)."""
    from .scenario import roi_pixel_count
    return scenario.measurement_noise.with_frame_error(None).roi_error_terms(roi_pixel_count())


def _g(v: float) -> float:
    return float(f"{v:.6g}")   # what format_noise_spec writes: spec and snippet agree


def monitor_noise(fit: dict, mean_ci, other_var: float = 0.0):
    """(name, parameters, note) of a fitted family in the monitor's noise_model convention, its scale
    shrunk to leave room for ``other_var`` (degC^2, the other ROI error terms)."""
    family, p = fit["family"], dict(fit["parameters"])
    notes = []
    if other_var > 0:
        var = fit["std"] ** 2
        if not math.isfinite(var):
            notes.append("the fitted law has no finite variance: the other error terms are not removed")
        elif var <= other_var:
            raise NoiseEstimateError(f"the innovations' variance {var:.4g} degC^2 is not above that of the camera's "
                                     f"other error terms {other_var:.4g} degC^2: no per-frame noise is left to fit")
        else:
            shrink = math.sqrt((var - other_var) / var)
            p["loc"] += p["scale"] * (1 - shrink) / 2 if family == "uniform" else 0.0   # uniform: keep the centre
            p["scale"] *= shrink
            notes.append(f"scale x {shrink:.4f}: the variance left after the other ROI error terms "
                         f"({other_var:.4g} degC^2)")
    centred = mean_ci[0] <= 0.0 <= mean_ci[1]
    if family == "norm" and centred:
        return "gaussian", (_g(p["scale"]),), notes + ["mean consistent with 0: the zero-mean preset"]
    if family == "uniform":
        if centred:
            return "uniform", (_g(p["scale"] / 2),), notes + ["mean consistent with 0: the zero-mean preset"]
        return "trapezoid", (0.0, 1.0, _g(p["loc"]), _g(p["scale"])), \
            notes + ["a shifted uniform as trapezoid [0, 1, loc, scale] = U[loc, loc + scale]"]
    return family, tuple(_g(v) for v in p.values()), notes


def snippet_yaml(name: str, parameters, describe: str) -> str:
    import yaml
    body = yaml.safe_dump({"uq_monitor": {"ros__parameters": {"noise_model": name,
                                                               "noise_model_parameters": list(parameters)}}},
                          sort_keys=False, default_flow_style=None)
    spec = _spec(name, parameters)
    return (f"# {describe}\n# merge into the scenario YAML; the camera's form: thermal_camera: noise: {name}, "
            f"noise_parameters: {list(parameters)}; command line: --monitor-noise {spec}\n{body}")


def _spec(name, parameters) -> str:
    from sls_thermal_plant.measurement_noise import format_noise_spec
    return format_noise_spec(name, parameters)


def estimate(x, scenario, extra_families=(), source: str = "", from_tick: int = 0) -> dict:
    """The whole estimate of innovations ``x`` for ``scenario`` (the recorded run's): the JSON object."""
    from scipy import stats
    from sls_thermal_plant.measurement_noise import frame_error_distribution

    x = np.asarray(x, float)
    n = x.size
    if n < MIN_INNOVATIONS:
        raise NoiseEstimateError(f"only {n} innovations from tick {from_tick} on (at least {MIN_INNOVATIONS} are "
                                 "needed): a longer run, or a smaller --from-tick")
    mean, sd = float(x.mean()), float(x.std(ddof=1))
    half = float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    boot = stats.bootstrap((x,), lambda a, axis: np.std(a, ddof=1, axis=axis), n_resamples=BOOTSTRAP_RESAMPLES,
                           confidence_level=0.95, method="BCa", random_state=np.random.default_rng(0))
    lag1 = float(np.corrcoef(x[:-1], x[1:])[0, 1])

    camera = PRESET_FAMILY.get(scenario.camera.noise, scenario.camera.noise)
    families = list(dict.fromkeys([*FAMILIES, *([camera] if camera != "none" else []), *extra_families]))
    fits = sorted((fit_family(x, f) for f in families), key=lambda f: f["aic"])
    best_aic = fits[0]["aic"]
    if not math.isfinite(best_aic):
        raise NoiseEstimateError("no candidate family could be fitted to the innovations")
    for f in fits:
        f["delta_aic"] = f["aic"] - best_aic
    close = [f for f in fits if f["delta_aic"] <= AIC_TIE]
    chosen = min(close, key=lambda f: (f["k"], f["aic"]))

    others = _other_terms(scenario)
    other_var = float(sum(t.distribution.var() for t in others))
    name, params, notes = monitor_noise(chosen, (mean - half, mean + half), other_var)
    frame = frame_error_distribution(name, params)   # checks the snippet's law builds
    terms = [f"the per-frame noise eps_t (the camera's: {_spec(scenario.camera.noise, scenario.camera.noise_parameters)})",
             *(t.what for t in others), "the control model's own error (< 0.01 degC on the paper's grid plant)"]
    describe = (f"per-frame measurement noise estimated from {n} innovations by `sls-uq noise estimate`: "
                f"{chosen['family']} (the fewest parameters within {AIC_TIE:g} of the lowest AIC)"
                + (f"; {'; '.join(notes)}" if notes else ""))
    return {
        "source": source,
        "from_tick": int(from_tick),
        "estimates": "the ROI measurement error: " + " + ".join(terms),
        "innovations": {"count": n, "mean": mean, "std": sd, "mean_ci95": [mean - half, mean + half],
                        "mean_ci95_method": "t interval", "std_ci95": [float(v) for v in boot.confidence_interval],
                        "std_ci95_method": f"bootstrap BCa, {BOOTSTRAP_RESAMPLES} resamples",
                        "lag1_autocorrelation": lag1, "min": float(x.min()), "max": float(x.max())},
        "fits": fits,
        "best": {"family": chosen["family"], "name": name, "parameters": list(params), "spec": _spec(name, params),
                 "fitted_parameters": chosen["parameters"], "std": float(frame.std()),
                 "total_std": math.sqrt(float(frame.var()) + other_var), "notes": notes,
                 "rule": f"fewest parameters among the families within {AIC_TIE:g} of the lowest AIC"},
        "other_error_terms": [{"what": t.what, "std": float(t.distribution.std())} for t in others],
        "snippet": snippet_yaml(name, params, describe),
    }


# -- figure --------------------------------------------------------------------------------------
def figure(path, x, result: dict) -> Path:
    """QQ-plot of the innovations against the chosen fit; histogram with the densities of the best two."""
    from scipy import stats

    from .figures import _plt, _save
    plt = _plt()
    x = np.sort(np.asarray(x, float))
    fits = [f for f in result["fits"] if "parameters" in f]
    chosen = next(f for f in fits if f["family"] == result["best"]["family"])
    shown = [chosen, *[f for f in fits if f is not chosen][:1]]
    laws = [getattr(stats, f["family"])(*f["parameters"].values()) for f in shown]
    fig, (ax_qq, ax_h) = plt.subplots(1, 2, figsize=(10, 4.2))
    q = laws[0].ppf((np.arange(1, x.size + 1) - 0.5) / x.size)
    ax_qq.plot(q, x, ".", ms=2.5, label="innovations")
    lo, hi = float(min(q.min(), x.min())), float(max(q.max(), x.max()))
    ax_qq.plot([lo, hi], [lo, hi], "k--", lw=1, label="y = x")
    ax_qq.set(xlabel=f"quantile of the fitted {chosen['family']} (°C)", ylabel="innovation quantile (°C)",
              title=f"QQ-plot against the best fit ({chosen['family']})")
    ax_qq.legend()
    ax_h.hist(x, bins=min(80, max(10, x.size // 25)), density=True, alpha=0.45, label=f"innovations (n = {x.size})")
    grid = np.linspace(x[0] - 0.1 * (x[-1] - x[0]), x[-1] + 0.1 * (x[-1] - x[0]), 600)
    for f, law, style in zip(shown, laws, ("-", "--")):   # dashed: the second may lie on the first
        with np.errstate(all="ignore"):   # gennorm at a huge shape overflows to a density of 0 outside
            density = law.pdf(grid)
        ax_h.plot(grid, density, style, lw=1.5, label=f"{f['family']} (AIC {f['aic']:.1f})")
    ax_h.set(xlabel="innovation (°C)", ylabel="density (1/°C)", title="histogram and the best two fits")
    ax_h.legend()
    fig.suptitle(f"measurement noise from the innovations: mean {result['innovations']['mean']:+.3f} °C, "
                 f"std {result['innovations']['std']:.3f} °C")
    fig.tight_layout()
    return _save(fig, path)


# -- command -------------------------------------------------------------------------------------
def _table(fits) -> list[str]:
    lines = [f"  {'family':<10} {'parameters':<44} {'log L':>10} {'AIC':>10} {'dAIC':>8} {'KS D':>7} {'KS p':>8}"
             f" {'AD p':>6}"]
    for f in fits:
        if "parameters" not in f:
            lines.append(f"  {f['family']:<10} {f['error']}")
            continue
        params = ", ".join(f"{k} {v:.4g}" for k, v in f["parameters"].items())
        ad = f"{f['ad_pvalue']:.3g}" if "ad_pvalue" in f else "-"
        lines.append(f"  {f['family']:<10} {params:<44} {f['log_likelihood']:10.2f} {f['aic']:10.2f} "
                     f"{f['delta_aic']:8.2f} {f['ks_statistic']:7.4f} {f['ks_pvalue']:8.3g} {ad:>6}"
                     + (f"  ({f['note']})" if "note" in f else ""))
    return lines


def run_estimate(args) -> dict:
    from .bag import BagError, open_run

    if args.from_tick < 0:
        raise NoiseEstimateError(f"--from-tick must be >= 0 (got {args.from_tick})")
    try:
        run = open_run(args.bag)
        ticks, x, source, notes = innovations_of(run, args.from_tick, args.source)
    except BagError as exc:
        raise NoiseEstimateError(str(exc)) from None
    result = estimate(x, run.scenario, args.family, source, args.from_tick)
    result["warnings"] = notes
    result["bag"] = str(args.bag)
    result["ticks"] = [int(ticks[0]), int(ticks[-1])]
    if args.figure:
        result["figure"] = str(figure(args.figure, x, result))
    if args.snippet:
        args.snippet.parent.mkdir(parents=True, exist_ok=True)
        args.snippet.write_text(result["snippet"])
        result["snippet_file"] = str(args.snippet)
    return result


def _finite(obj):
    """JSON has no inf/nan (a family that failed to fit has AIC inf): null instead."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def main(args) -> int:
    try:
        result = run_estimate(args)
    except (NoiseEstimateError, ValueError, OSError) as exc:
        print(f"sls-uq noise {args.noise_command}: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(_finite(result), indent=2))
        return 0
    inn, best = result["innovations"], result["best"]
    for note in result["warnings"]:
        print(f"sls-uq noise estimate: warning: {note}", file=sys.stderr)
    print(f"{result['bag']}: {inn['count']} innovations, ticks {result['ticks'][0]}-{result['ticks'][1]}, "
          f"source: {result['source']}")
    print(f"They estimate {result['estimates']}.")
    print(f"  mean {inn['mean']:+.4f} degC (95 % t interval {inn['mean_ci95'][0]:+.4f} .. {inn['mean_ci95'][1]:+.4f}),"
          f" std {inn['std']:.4f} degC (95 % bootstrap BCa {inn['std_ci95'][0]:.4f} .. {inn['std_ci95'][1]:.4f}),"
          f" lag-1 autocorrelation {inn['lag1_autocorrelation']:+.3f}")
    print("Maximum-likelihood fits, by AIC (KS p-values treat the fitted parameters as known: optimistic; AD p "
          "from scipy.stats.anderson accounts for the estimation, norm/logistic only, clipped to its tables' range "
          "(norm 0.01-0.15, logistic 0.005-0.25)):")
    print("\n".join(_table(result["fits"])))
    print(f"Best: {best['family']} ({best['rule']}) -> {best['spec']}, std {best['std']:.4f} degC"
          + (f"; {'; '.join(best['notes'])}" if best["notes"] else ""))
    print("Scenario snippet:")
    print(result["snippet"].rstrip())
    for key, what in (("snippet_file", "snippet"), ("figure", "figure")):
        if key in result:
            print(f"{what}: {result[key]}")
    return 0
