"""Figures of the offline comparison (matplotlib, Agg backend, PNG). Each function takes plain
arrays / core results / a :class:`table1.Table1` and writes one titled PNG with labelled axes
(units), returning its path. Used by `sls-uq compare`; no ROS.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

STAT_KEYS = ("mean", "std", "skewness", "kurtosis", "mode", "ci95")
STAT_TITLES = {"mean": "mean", "std": "standard deviation", "skewness": "skewness",
               "kurtosis": "kurtosis (Pearson; Gaussian = 3)", "mode": "mode", "ci95": "95 % central interval"}
UNITS = {"error": "°C", "power": "W"}
NAMES = {"error": "tracking error E = T* − T_meas", "power": "laser power P"}
DPI = 110
DIRAC = 1.25    # Dirac-mixture floor constant (see table1)


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    plt.rcParams.update({"font.size": 9, "axes.titlesize": 10, "figure.titlesize": 12,
                         "axes.grid": True, "grid.alpha": 0.3})
    return plt


def _save(fig, path):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    import matplotlib.pyplot as plt
    plt.close(fig)
    return path


# --- per-iteration statistics ------------------------------------------------------------------
def stats_from_results(results) -> dict:
    """Per-iteration statistics (arrays) of a sequence of core results."""
    out = {k: [] for k in ("mean", "std", "skewness", "kurtosis", "mode", "ci95_low", "ci95_high")}
    for d in results:
        lo, hi = d.interval(0.95)
        sd = float(d.std())
        out["mean"].append(float(d.mean()))
        out["std"].append(sd)
        out["skewness"].append(float(d.skewness()) if sd > 0 else math.nan)
        out["kurtosis"].append(float(d.kurtosis()) if sd > 0 else math.nan)
        out["mode"].append(float(d.mode()))
        out["ci95_low"].append(float(lo))
        out["ci95_high"].append(float(hi))
    return {k: np.asarray(v, float) for k, v in out.items()}


def stats_from_samples(x, bins: int = 200) -> dict:
    """Per-iteration statistics of MC paths ``x`` (iterations, m); mode = peak of a histogram."""
    from scipy import stats

    x = np.asarray(x, float)
    sd = x.std(axis=1, ddof=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        skew = np.where(sd > 0, stats.skew(x, axis=1), np.nan)
        kurt = np.where(sd > 0, stats.kurtosis(x, axis=1, fisher=False), np.nan)
    lo, hi = np.quantile(x, [0.025, 0.975], axis=1)
    mode = np.empty(x.shape[0])
    for k in range(x.shape[0]):
        if sd[k] > 0:
            h, e = np.histogram(x[k], bins=bins)
            i = int(np.argmax(h))
            mode[k] = 0.5 * (e[i] + e[i + 1])
        else:
            mode[k] = x[k, 0]
    return {"mean": x.mean(axis=1), "std": sd, "skewness": skew, "kurtosis": kurt, "mode": mode,
            "ci95_low": lo, "ci95_high": hi}


# --- figures ---------------------------------------------------------------------------------------
def error_history(path, nominal_error, results, mc_error=None, at: int = 100, live_error=None,
                  title_extra: str = ""):
    """The paper's error-history figure: (a) without noise, the nominal tracking error; (b) with
    noise, nominal + the exact method's 50/90/99 % bands + a few MC paths (+ the live run);
    (c) the distribution at iteration ``at``: exact pdf over the MC histogram."""
    plt = _plt()
    n = len(results)
    k = np.arange(n)
    at = min(at, n - 1)
    q = np.array([np.atleast_1d(d.quantile([0.005, 0.05, 0.25, 0.5, 0.75, 0.95, 0.995])) for d in results])
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.6), gridspec_kw={"width_ratios": [1, 1.4, 0.9]})
    ax[0].plot(k, nominal_error, color="k", lw=1.6)
    ax[0].axhline(0, color="grey", lw=0.8)
    ax[0].set(title="(a) without measurement noise", xlabel="control iteration k", ylabel="tracking error E (°C)")
    if mc_error is not None:
        for j in range(min(5, mc_error.shape[1])):
            ax[1].plot(k, mc_error[:, j], color="tab:grey", lw=0.5, alpha=0.6,
                       label="MC sample paths" if j == 0 else None)
    ax[1].fill_between(k, q[:, 0], q[:, 6], color="tab:blue", alpha=0.15, label="99 % (exact)")
    ax[1].fill_between(k, q[:, 1], q[:, 5], color="tab:blue", alpha=0.25, label="90 % (exact)")
    ax[1].fill_between(k, q[:, 2], q[:, 4], color="tab:blue", alpha=0.35, label="50 % (exact)")
    ax[1].plot(k, [d.mean() for d in results], color="tab:blue", lw=1.2, label="mean (exact)")
    ax[1].plot(k, nominal_error, color="k", lw=1.2, ls="--", label="nominal (no noise)")
    if live_error is not None:
        ax[1].plot(np.arange(len(live_error)), live_error, color="tab:red", lw=0.8, marker=".", ms=2,
                   label="live run (recorded)")
    ax[1].axvline(at, color="tab:orange", lw=0.8, ls=":")
    ax[1].set(title="(b) with measurement noise", xlabel="control iteration k", ylabel="tracking error E (°C)")
    ax[1].legend(fontsize=7, loc="upper right", ncol=2)
    d = results[at]
    lo, hi = (float(v) for v in np.atleast_1d(d.quantile([0.0005, 0.9995])))
    x = np.linspace(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo), 400)
    if mc_error is not None:
        ax[2].hist(mc_error[at], bins=80, range=(x[0], x[-1]), density=True, color="tab:grey", alpha=0.5,
                   label=f"MC ({mc_error.shape[1]:,} runs)")
    ax[2].plot(x, d.pdf(x), color="tab:blue", lw=1.5, label="exact pdf")
    ax[2].set(title=f"(c) distribution at iteration {at}", xlabel="tracking error E (°C)",
              ylabel="probability density (1/°C)")
    ax[2].legend(fontsize=7)
    fig.suptitle("Tracking error over the control iterations" + title_extra)
    fig.tight_layout()
    return _save(fig, path)


def statistics_panels(path, quantity: str, exact: dict, mc: dict | None = None, paper: dict | None = None,
                      title_extra: str = "", mc_label: str = "MC"):
    """Six panels: mean, std, skewness, kurtosis, mode, 95 % interval over the iterations."""
    plt = _plt()
    unit = UNITS[quantity]
    fig, axes = plt.subplots(2, 3, figsize=(14, 7), sharex=True)
    k = np.arange(len(exact["mean"]))
    for ax, key in zip(axes.ravel(), STAT_KEYS):
        if key == "ci95":
            ax.fill_between(k, exact["ci95_low"], exact["ci95_high"], color="tab:blue", alpha=0.3, label="exact")
            if mc is not None:
                ax.plot(k, mc["ci95_low"], color="tab:red", lw=0.8, ls="--", label=mc_label)
                ax.plot(k, mc["ci95_high"], color="tab:red", lw=0.8, ls="--")
        else:
            ax.plot(k, exact[key], color="tab:blue", lw=1.4, label="exact")
            if mc is not None:
                ax.plot(k, mc[key], color="tab:red", lw=0.8, ls="--", label=mc_label)
        if paper and key in paper:
            ax.axhline(paper[key], color="tab:green", lw=0.9, ls=":", label="paper (steady state)")
        ylab = {"skewness": "skewness (–)", "kurtosis": "kurtosis (–)"}.get(key, f"{key} ({unit})")
        if key == "ci95":
            ylab = f"interval bounds ({unit})"
        ax.set(title=STAT_TITLES[key], ylabel=ylab)
        ax.legend(fontsize=7)
    for ax in axes[1]:
        ax.set_xlabel("control iteration k")
    fig.suptitle(f"Per-iteration statistics of the {NAMES[quantity]}" + title_extra)
    fig.tight_layout()
    return _save(fig, path)


def _pdf_matrix(results, lo, hi, points=200):
    y = np.linspace(lo, hi, points)
    Z = np.array([np.clip(np.asarray(d.pdf(y), float), 0, None) if d.std() > 0 else np.zeros(points)
                  for d in results])
    return y, Z


def _range(results, start=1):
    qs = np.array([np.atleast_1d(d.quantile([0.001, 0.999])) for d in results[start:]])
    lo, hi = float(qs[:, 0].min()), float(qs[:, 1].max())
    pad = 0.05 * (hi - lo)
    return lo - pad, hi + pad


def evolution_heatmap(path, error_results, power_results, title_extra: str = ""):
    """2-D heat map of the pdf per iteration, for the error and the power."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(14, 4.8))
    for ax, quantity, res in zip(axes, ("error", "power"), (error_results, power_results)):
        lo, hi = _range(res)
        y, Z = _pdf_matrix(res, lo, hi)
        vmax = np.quantile(Z[Z > 0], 0.995) if np.any(Z > 0) else 1.0
        im = ax.imshow(Z.T, origin="lower", aspect="auto", extent=(0, len(res) - 1, lo, hi), cmap="viridis",
                       vmin=0, vmax=vmax)
        ax.set(title=f"pdf of the {NAMES[quantity]}", xlabel="control iteration k",
               ylabel=f"{quantity} ({UNITS[quantity]})")
        ax.grid(False)
        fig.colorbar(im, ax=ax, label=f"probability density (1/{UNITS[quantity]})")
    fig.suptitle("Distribution evolution over the iterations (exact method)" + title_extra)
    fig.tight_layout()
    return _save(fig, path)


def evolution_3d(path, error_results, power_results, step: int = 10, title_extra: str = ""):
    """3-D view (as the paper's appendix): pdf curves stacked along the iterations."""
    plt = _plt()
    fig = plt.figure(figsize=(14, 5.6))
    for i, (quantity, res) in enumerate((("error", error_results), ("power", power_results))):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        lo, hi = _range(res)
        y, Z = _pdf_matrix(res, lo, hi, 300)
        cap = np.quantile(Z[Z > 0], 0.995) if np.any(Z > 0) else 1.0
        ks = list(range(1, len(res), step)) + [len(res) - 1]
        cmap = plt.get_cmap("viridis")
        for j, k in enumerate(ks):
            ax.plot(np.full_like(y, k), y, np.minimum(Z[k], cap), color=cmap(j / max(1, len(ks) - 1)), lw=1.0)
        ax.set_xlabel("control iteration k")
        ax.set_ylabel(f"{quantity} ({UNITS[quantity]})")
        ax.set_zlabel(f"pdf (1/{UNITS[quantity]})")
        ax.set_title(f"pdf of the {NAMES[quantity]}")
        ax.view_init(elev=25, azim=-60)
    fig.suptitle("Distribution evolution, 3-D view (exact method)" + title_extra)
    fig.subplots_adjust(left=0.02, right=0.98, wspace=0.08)
    return _save(fig, path)


def accuracy_runtime(path, tables):
    """W1 and run time against size / samples (log axes): ours (exact, ttr, mc) and the paper's."""
    from . import paper_reference as ref

    plt = _plt()
    fig, axes = plt.subplots(len(tables), 2, figsize=(13, 4.4 * len(tables)), squeeze=False)
    for row_axes, tab in zip(axes, tables):
        noise = tab.truth.noise
        mc = [r for r in tab.rows if r.method == "mc"]
        ex = next(r for r in tab.rows if r.method == "exact")
        a0, a1 = row_axes
        floor = 1e-8
        styles = {"independent": ("tab:purple", "o-", "ours: ttr independent (N)"),
                  "tracked": ("tab:brown", "D-", "ours: ttr tracked (N)")}
        for mode, (color, fmt, lab) in styles.items():
            ttr = [r for r in tab.rows if r.method == "ttr" and r.mode == mode]
            if not ttr:
                continue
            a0.plot([r.n for r in ttr], [max(r.w1_mean, floor) for r in ttr], fmt, color=color, label=lab)
            a1.plot([r.n for r in ttr], [r.ms_mean for r in ttr], fmt, color=color, label=lab)
        ttr = [r for r in tab.rows if r.method == "ttr"]
        if ttr:
            ns = sorted({r.n for r in ttr})
            a0.plot(ns, [DIRAC * tab.truth.sigma / n for n in ns], ":", color="grey",
                    label="Dirac floor 1.25σ/N")
        if mc:
            a0.errorbar([r.n for r in mc], [r.w1_mean for r in mc], yerr=[r.w1_std for r in mc], fmt="s-",
                        color="tab:red", ms=4, capsize=2, label="ours: mc (m samples)")
            a0.plot([r.n for r in mc], [r.theory_w1 for r in mc], "--", color="tab:red", lw=0.8,
                    label="MC sampling theory")
            a1.errorbar([r.n for r in mc], [r.ms_mean for r in mc], yerr=[r.ms_std for r in mc], fmt="s-",
                        color="tab:red", ms=4, capsize=2, label="ours: mc")
        a0.axhline(max(ex.w1_mean, floor), color="tab:blue", lw=1.4,
                   label=f"ours: exact (W1 {ex.w1_mean:.1e}" + (", drawn at 1e-8)" if ex.w1_mean < floor else ")"))
        a1.axhline(ex.ms_mean, color="tab:blue", lw=1.4, label=f"ours: exact ({ex.ms_mean:.1f} ms)")
        if noise in ref.NOISES:
            for core, color, marker in (("laplace", "tab:green", "^"), ("mc", "tab:orange", "v")):
                pr = ref.table1(noise, core)
                lab = "paper: Laplace (N)" if core == "laplace" else "paper: MC (m)"
                a0.plot([p["size_or_samples"] for p in pr], [p["w1_mean"] for p in pr], marker + ":",
                        color=color, label=lab)
                a1.plot([p["size_or_samples"] for p in pr], [p["runtime_ms_mean"] for p in pr], marker + ":",
                        color=color, label=lab)
        for a in (a0, a1):
            a.set_xscale("log")
            a.set_yscale("log")
            a.set_xlabel("representation size N (ttr, Laplace) / samples m (MC)")
            a.legend(fontsize=7, ncol=2)
        a0.set(ylabel="W1 to ground truth (°C)", title=f"{noise} noise: accuracy of the steady-state error")
        a1.set(ylabel="run time of 200 iterations (ms)", title=f"{noise} noise: run time")
    fig.suptitle("Accuracy and run time against size / samples (ours vs the paper's Table 1)")
    fig.tight_layout()
    return _save(fig, path)


def steady_state_histograms(path, table, labels=None):
    """Each method's steady-state error distribution over the truth's pdf."""
    plt = _plt()
    rows = [r for r in table.rows if r.dist is not None]
    if labels:
        rows = [r for r in rows if r.label in labels]
    cols = min(4, len(rows))
    nrows = math.ceil(len(rows) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(3.6 * cols, 3.0 * nrows), squeeze=False, sharex=True)
    truth = table.truth.error
    lo, hi = (float(v) for v in np.atleast_1d(truth.quantile([0.0005, 0.9995])))
    for r in rows:   # widen to every atom / sample so nothing is cut off
        if r.method in ("ttr", "mc"):
            pts = r.dist.atoms()[0] if r.method == "ttr" else r.dist.samples
            lo, hi = min(lo, float(np.min(pts))), max(hi, float(np.max(pts)))
    pad = 0.08 * (hi - lo)
    x = np.linspace(lo - pad, hi + pad, 600)
    f = truth.pdf(x)
    for ax, r in zip(axes.ravel(), rows):
        d = r.dist
        if r.method == "mc":
            ax.hist(d.samples, bins=60 if r.n >= 2048 else 30, range=(x[0], x[-1]), density=True,
                    color="tab:red", alpha=0.45, label="MC samples")
        elif r.method == "ttr":
            ax_x, ax_w = d.atoms()
            width = (x[-1] - x[0]) / 60
            ax.hist(ax_x, bins=60, range=(x[0], x[-1]), weights=ax_w / width, color="tab:purple", alpha=0.5,
                    label="atoms (weight / bin)")
        else:
            ax.plot(x, d.pdf(x), color="tab:blue", lw=2.5, alpha=0.6, label="exact pdf")
        ax.plot(x, f, color="k", lw=1.0, label="ground truth")
        ax.set_title(f"{r.label}: W1 {r.w1_mean:.1e} °C", fontsize=9)
        ax.set_xlabel("tracking error E (°C)")
        ax.set_ylabel("density (1/°C)")
        ax.tick_params(labelbottom=True)
        ax.legend(fontsize=6)
    for ax in axes.ravel()[len(rows):]:
        ax.set_visible(False)
    fig.suptitle(f"Steady-state (last iteration) tracking-error distribution per method, {table.truth.noise} noise")
    fig.tight_layout()
    return _save(fig, path)


def live_vs_offline(path, error_results, power_results, live_error, live_power, coverage: dict | None = None):
    """The recorded live run over the offline prediction's 50/90 % bands, error and power."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(14, 4.6))
    for ax, quantity, res, live in zip(axes, ("error", "power"), (error_results, power_results),
                                       (live_error, live_power)):
        n = len(res)
        k = np.arange(n)
        q = np.array([np.atleast_1d(d.quantile([0.05, 0.25, 0.5, 0.75, 0.95])) for d in res])
        ax.fill_between(k, q[:, 0], q[:, 4], color="tab:blue", alpha=0.2, label="90 % (offline)")
        ax.fill_between(k, q[:, 1], q[:, 3], color="tab:blue", alpha=0.35, label="50 % (offline)")
        ax.plot(k, q[:, 2], color="tab:blue", lw=1.0, label="median (offline)")
        kk = np.arange(len(live))
        ax.plot(kk, live, color="tab:red", lw=0.7, marker=".", ms=2.5, label="live run (recorded)")
        t = f"{NAMES[quantity]}"
        if coverage and quantity in coverage:
            t += f" — {100 * coverage[quantity]['0.9']:.0f} % of ticks inside the 90 % band"
        ax.set(title=t, xlabel="control iteration k", ylabel=f"{quantity} ({UNITS[quantity]})")
        ax.legend(fontsize=7)
    fig.suptitle("Recorded live run against the offline prediction")
    fig.tight_layout()
    return _save(fig, path)


def per_tick_w1(path, w1_error, w1_power, expected_error=None, expected_power=None, method="exact",
                samples=None):
    """W1 of the offline (monitor-method) distributions to MC, per tick."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    for ax, quantity, w, e in zip(axes, ("error", "power"), (w1_error, w1_power), (expected_error, expected_power)):
        k = np.arange(len(w))
        ax.semilogy(k, np.maximum(w, 1e-12), color="tab:blue", lw=1, label=f"W1({method}, MC)")
        if e is not None:
            ax.semilogy(k, np.maximum(e, 1e-12), color="tab:red", lw=0.8, ls="--",
                        label="MC's expected sampling error")
        ax.set(title=f"{NAMES[quantity]}", xlabel="control iteration k", ylabel=f"W1 ({UNITS[quantity]})")
        ax.legend(fontsize=7)
    fig.suptitle(f"Per-tick W1 of the monitor's method ({method}) to Monte Carlo"
                 + (f" ({samples:,} runs)" if samples else ""))
    fig.tight_layout()
    return _save(fig, path)


def calibration(path, raw: float = 59000.0, mc_samples: int = 200_000):
    """The calibration-uncertainty distribution (sls_uq_monitor.calibration); None if unavailable."""
    import importlib.util
    if importlib.util.find_spec("sls_uq_monitor.calibration") is None:
        return None
    from . import calibration as cal
    plt = _plt()
    d = cal.calibrate_distribution(raw)      # method "auto" (qmc over the 11 parameter sources)
    s = cal.monte_carlo(raw, mc_samples, seed=1)
    s = s[np.isfinite(s)]
    lo, hi = np.quantile(s, [0.0005, 0.9995])
    x = np.linspace(lo, hi, 500)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.hist(s, bins=120, range=(lo, hi), density=True, color="tab:grey", alpha=0.5,
            label=f"MC ({s.size:,} parameter draws)")
    ax.plot(x, d.pdf(x), color="tab:blue", lw=1.5, label=f"core method {d.method}")   # the one used
    t0 = cal.nominal_temperature(raw)
    ax.axvline(t0, color="k", ls="--", lw=1, label=f"nominal parameters: {t0:.2f} °C")
    a, b = d.interval(0.99)
    ax.axvspan(a, b, color="tab:blue", alpha=0.08, label=f"99 % interval {a:.0f}–{b:.0f} °C")
    ax.set(xlabel="calibrated temperature T_calib (°C)", ylabel="probability density (1/°C)",
           title=f"Calibration-parameter uncertainty at raw = {raw:.0f}: mean {d.mean():.1f} °C, std {d.std():.1f} °C")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)
