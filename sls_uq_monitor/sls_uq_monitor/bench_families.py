"""Benchmark: the exact loop analysis with any measurement-noise family (``python -m
sls_uq_monitor.bench_families [--iterations N] [--samples M]``).

For each family of the per-frame error (shifted and scaled to mean 0, std 0.5 degC) on the
paper-gaussian scenario: the time of ``analysis.propagate(sc, method="exact", noise=...)`` over
200 iterations (warm: the source's cf table is built once per distinct distribution and then
shared; its one-time cost is printed separately), the ratio to the Gaussian's time measured in
the same run, and the W1 distance of the error and the power to an M = 10^6-sample Monte Carlo
of the same loop, divided by the Monte Carlo's own sampling error: the largest over every
iteration (``--stride S``: every S-th and the last) and the last iteration's.
The sampling error is measured, not assumed: the mean W1 between disjoint pairs of the
sample's 8 independent parts, / sqrt(2) / sqrt(8) (``_sampling_error``; the usual 1/sqrt(m)
scaling), i.e. the expected W1 of the 10^6-sample MC to the truth: a ratio ~1 is agreement.
Then the empirical source: time to build and evaluate a
10^5-value source, and W1 of its smoothed distribution to the true (bimodal) distribution for
the improved Sheather-Jones and Silverman bandwidths, over the sampling error of 10^5 values.

``--null R``: what the largest W1/se over the iterations reaches by chance. For each family, R
pairs of independent Monte Carlo runs of the loop (``--null-samples`` each): W1 between the
pair over sqrt(2) x their sampling error, every iteration. Both samples are of the true law, so
this is the W1/se statistic of a method without bias (asymptotically the same law, jointly over
the iterations: sqrt(m)(F_a - F_b) / sqrt(2) is a Brownian bridge in F, as sqrt(m)(F_m - F) is,
whatever m). Printed: per family the null's largest ratio over the iterations (median and largest
over the R pairs) and, pooled over every family and pair, its 50 / 90 / 95 % quantiles: a family
whose max lies above the pooled 95 % quantile is flagged at a 5 % false-alarm rate per family.
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
from scipy import stats

from . import analysis
from . import core as uq


def _std05(family, *shapes):
    """``family(*shapes)`` shifted and scaled to mean 0, std 0.5."""
    d0 = family(*shapes)
    m, s = float(d0.mean()), float(d0.std())
    k = 0.5 / s
    return family(*shapes, loc=-m * k, scale=k)


def families() -> dict:
    """name -> frozen distribution (or core.mixture) with mean 0 and std 0.5."""
    return {
        "norm": _std05(stats.norm),
        "uniform": _std05(stats.uniform),
        "laplace": _std05(stats.laplace),
        "logistic": _std05(stats.logistic),
        "triang(0.3)": _std05(stats.triang, 0.3),
        "t(5)": _std05(stats.t, 5),
        "lognorm(0.5)": _std05(stats.lognorm, 0.5),
        "gamma(3)": _std05(stats.gamma, 3.0),
        "beta(2,5)": _std05(stats.beta, 2.0, 5.0),
        "gennorm(1.5)": _std05(stats.gennorm, 1.5),
        "truncnorm(-1,2)": _std05(stats.truncnorm, -1.0, 2.0),
        "weibull_min(1.5)": _std05(stats.weibull_min, 1.5),
        # var = 0.3^2 + 0.4^2 = 0.25: std 0.5
        "mixture 0.5 N(-0.4,0.3) + 0.5 N(0.4,0.3)": uq.mixture(
            [0.5, 0.5], [stats.norm(-0.4, 0.3), stats.norm(0.4, 0.3)]),
    }


def camera_spec(dist) -> str:
    """The camera's noise spec (``sls-uq run --noise``) of a :func:`families` entry: a frozen scipy
    law as ``name:shapes...,loc,scale`` at full precision (``uniform`` by its half-width, the
    camera's convention for that name), a mixture as ``w*spec + w*spec``."""
    if hasattr(dist, "weights"):
        return " + ".join(f"{float(w)!r}*{camera_spec(c)}" for w, c in zip(dist.weights, dist.components))
    name, n = dist.dist.name, dist.dist.numargs
    shapes, rest = dist.args[:n], dist.args[n:]     # loc and scale may be positional or keywords
    loc = float(rest[0] if len(rest) > 0 else dist.kwds.get("loc", 0.0))
    scale = float(rest[1] if len(rest) > 1 else dist.kwds.get("scale", 1.0))
    if name == "uniform":
        if loc != -scale / 2:
            raise ValueError(f"uniform({loc}, {scale}) is not centred: the camera's 'uniform' is symmetric")
        return f"uniform:{scale / 2!r}"
    return f"{name}:" + ",".join(repr(float(v)) for v in (*shapes, loc, scale))


def w1_sorted(result, sorted_samples) -> float:
    """W1 between a result and the empirical distribution of ``sorted_samples``: the mean of
    |x_(i) - Q((i + 1/2) / m)| (the quantile coupling, exact for an empirical distribution up to
    the midpoint rule inside each 1/m level)."""
    m = sorted_samples.size
    q = np.asarray(result.quantile((np.arange(m) + 0.5) / m), dtype=float)
    return float(np.mean(np.abs(sorted_samples - q)))


def monte_carlo_last(sc, noise, samples, iterations, seed=20261215, chunk=125_000):
    """(error, power) at the last iteration of a ``samples``-run Monte Carlo of the loop."""
    err, pw = monte_carlo(sc, noise, samples, iterations, [iterations - 1], seed, chunk)
    return err[0].astype(float), pw[0].astype(float)


def monte_carlo(sc, noise, samples, iterations, keep, seed=20261215, chunk=125_000):
    """(error, power) of a ``samples``-run Monte Carlo of the loop at the iterations ``keep``,
    each (len(keep), samples) in float32 (its rounding, ~1e-7 of the values, is far below the
    sampling error) so that every iteration of 10^6 runs fits in memory."""
    keep = list(keep)
    err = np.empty((len(keep), samples), dtype=np.float32)
    pw = np.empty((len(keep), samples), dtype=np.float32)
    for i, j in enumerate(range(0, samples, chunk)):
        n = min(chunk, samples - j)
        e, p = analysis.simulate(sc, analysis.sample_noise(sc, n, seed=seed + i, noise=noise,
                                                           iterations=iterations))
        err[:, j:j + n] = e[keep]
        pw[:, j:j + n] = p[keep]
    return err, pw


def _sampling_error(x, parts=8) -> float:
    """The Monte Carlo's sampling error in W1, measured: the mean W1 between disjoint pairs of
    its ``parts`` independent parts of m / parts samples (E W1 between two such parts ~ sqrt(2)
    E W1(m / parts samples, truth)), scaled to m samples by sqrt(1 / parts); averaging the pairs
    keeps the estimate's own noise at ~10 %. (Equal-size parts: W1 is the mean distance of their
    order statistics.)"""
    n = x.size // parts
    ws = [_w1_equal_size(x[(2 * i) * n:(2 * i + 1) * n], x[(2 * i + 1) * n:(2 * i + 2) * n]) for i in range(parts // 2)]
    return float(np.mean(ws)) / np.sqrt(2.0) / np.sqrt(parts)


def _w1_equal_size(x, y) -> float:
    """W1 between two samples of equal size: the mean distance of their order statistics."""
    return float(np.mean(np.abs(np.sort(x) - np.sort(y))))


def null_ratios(sc, noise, samples, iterations, reps, seed):
    """(reps, 2, iterations) W1/se of independent Monte Carlo pairs (module docstring, ``--null``):
    [:, 0] the error's, [:, 1] the power's."""
    out = np.empty((reps, 2, iterations))
    keep = range(iterations)
    for r in range(reps):
        a = monte_carlo(sc, noise, samples, iterations, keep, seed=seed + 2 * r * 1000)
        b = monte_carlo(sc, noise, samples, iterations, keep, seed=seed + (2 * r + 1) * 1000)
        for q in range(2):
            for k in range(iterations):
                xa, xb = a[q][k].astype(float), b[q][k].astype(float)
                se = 0.5 * (_sampling_error(xa) + _sampling_error(xb))
                out[r, q, k] = _w1_equal_size(xa, xb) / (np.sqrt(2.0) * se)
        del a, b
    return out


def run_null(iterations=200, reps=4, samples=10**5, observed=None):
    """The ``--null`` table (module docstring); ``observed``: rows of :func:`run` to flag."""
    sc = analysis.load_scenario("paper-gaussian")
    print(f"# null: W1/se of {reps} pairs of independent {samples:.0e}-sample Monte Carlo runs per family "
          f"(both of the true law), max over the {iterations} iterations: median (largest) over the pairs")
    print(f"{'family':44s} {'null max err':>14s} {'null max pow':>14s} {'null k=last err':>16s} {'pow':>6s}")
    pooled = []
    for index, (name, dist) in enumerate(families().items()):
        z = null_ratios(sc, dist, samples, iterations, reps, seed=7_000_000 + 100_000 * index)
        mx = z.max(axis=2)
        pooled.append(mx)
        print(f"{name:44s} {np.median(mx[:, 0]):7.2f} ({mx[:, 0].max():4.2f}) {np.median(mx[:, 1]):7.2f} "
              f"({mx[:, 1].max():4.2f}) {np.median(z[:, 0, -1]):16.2f} {np.median(z[:, 1, -1]):6.2f}", flush=True)
    allmax = np.concatenate(pooled).ravel()
    q50, q90, q95 = np.quantile(allmax, [0.5, 0.9, 0.95])
    print(f"# pooled null of the max over {iterations} iterations ({allmax.size} values: every family, pair, "
          f"error and power): 50 % {q50:.2f}, 90 % {q90:.2f}, 95 % {q95:.2f}")
    if observed:
        flagged = []
        for name, _, max_err, max_pow, *_ in observed:
            outputs = [what for what, v in (("error", max_err), ("power", max_pow)) if v > q95]
            if outputs:
                flagged.append(f"{name} ({' and '.join(outputs)})")
        print(f"# above the null's 95 % quantile (bias at a 5 % false-alarm rate per family and output): "
              f"{', '.join(flagged) or 'none'}")
    return q50, q90, q95


def _timed(fn, repeat):
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _w1_ratio(result, mc):
    """W1(result, mc) / the sampling error of mc (a float32 sample of one iteration)."""
    x = mc.astype(float)
    se = _sampling_error(x)
    x.sort()
    return w1_sorted(result, x) / se, se


def run(iterations=200, samples=10**6, repeat=5, stride=1, times_only=False):
    sc = analysis.load_scenario("paper-gaussian")
    print("# bench_families: exact loop analysis per measurement-noise family (paper-gaussian loop)")
    print(f"# machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs (load average {os.getloadavg()[0]:.1f}); python "
          f"{platform.python_version()}, numpy {np.__version__}")
    print(f"# {iterations} iterations; time = best of {repeat} warm runs (all families timed first, "
          f"round-robin); table = extra time of the first run (the source's cf table, once per "
          f"distinct distribution)")
    keep = sorted(set(range(0, iterations, stride)) | {iterations - 1})
    what = "every iteration" if stride == 1 else f"every {stride}th iteration and the last ({len(keep)})"
    print(f"# W1/se: W1(exact, {samples:.0e}-sample MC) / MC sampling error (measured: W1 between its parts); "
          f"max over {what}, and at k = {iterations - 1}")
    print(f"# laws = time to evaluate every iteration's error and power law of the timed analysis "
          f"({2 * iterations} laws, once; what a per-iteration table or plot costs)")
    print("# vs norm: the time over the Gaussian's, which takes the compiled single run, and over the "
          "Gaussian's own tape (traced='tape', timed in the same round-robin), the path the other families take")
    print(f"{'family':44s} {'time':>9s} {'vs norm':>8s} {'vs tape':>8s} {'table':>8s}" + ("" if times_only else
          f" {'laws':>8s} {'max err':>8s} {'max pow':>8s} {'last err':>8s} {'last pow':>8s} {'se err':>9s} {'se pow':>9s}"))
    fams = list(families().items())
    # all timings first, round-robin over the families (best of `repeat`), so that a change of
    # the machine's load during the long Monte Carlo part shifts no ratio
    first, warm, results = {}, {name: np.inf for name, _ in fams}, {}
    for name, dist in fams:
        t0 = time.perf_counter()
        analysis.propagate(sc, method="exact", noise=dist, iterations=iterations)
        first[name] = time.perf_counter() - t0
    gauss = fams[0][1]
    analysis.propagate(sc, method="exact", noise=gauss, iterations=iterations, traced="tape")
    tape_time = np.inf
    for _ in range(repeat):
        for name, dist in fams:
            t, results[name] = _timed(lambda d=dist: analysis.propagate(sc, method="exact", noise=d,
                                                                        iterations=iterations), 1)
            warm[name] = min(warm[name], t)
        tape_time = min(tape_time, _timed(lambda: analysis.propagate(sc, method="exact", noise=gauss,
                                                                     iterations=iterations, traced="tape"), 1)[0])
    gauss_time = warm[fams[0][0]]
    print(f"# the Gaussian's tape: {tape_time * 1e3:.1f} ms")
    rows = []
    for index, (name, dist) in enumerate(fams):
        res = results[name]
        if times_only:
            w = warm[name]
            print(f"{name:44s} {w * 1e3:7.1f}ms {w / gauss_time:7.2f}x {w / tape_time:7.2f}x "
                  f"{max(first[name] - w, 0) * 1e3:6.0f}ms", flush=True)
            continue
        t0 = time.perf_counter()
        for k in range(iterations):
            res.error[k], res.power[k]
        laws = time.perf_counter() - t0
        # independent Monte Carlo streams per family (a shared seed would share its flukes)
        e_mc, p_mc = monte_carlo(sc, dist, samples, iterations, keep, seed=20261215 + 1000 * index)
        ratios = []
        for row, k in enumerate(keep):
            r_e, se_e = _w1_ratio(res.error[k], e_mc[row])
            r_p, se_p = _w1_ratio(res.power[k], p_mc[row])
            ratios.append((r_e, r_p, k))
        del e_mc, p_mc
        worst_e = max(ratios, key=lambda r: r[0])
        worst_p = max(ratios, key=lambda r: r[1])
        w = warm[name]
        rows.append((name, w, worst_e[0], worst_p[1], ratios[-1][0], ratios[-1][1]))
        print(f"{name:44s} {w * 1e3:7.1f}ms {w / gauss_time:7.2f}x {w / tape_time:7.2f}x "
              f"{max(first[name] - w, 0) * 1e3:6.0f}ms "
              f"{laws:7.2f}s "
              f"{worst_e[0]:8.2f} {worst_p[1]:8.2f} {ratios[-1][0]:8.2f} {ratios[-1][1]:8.2f} "
              f"{se_e:9.2e} {se_p:9.2e}   (max at k = {worst_e[2]} / {worst_p[2]})", flush=True)
    _empirical()
    return rows


def _empirical(n=10**5):
    mix = uq.mixture([0.5, 0.5], [stats.norm(-1.0, 0.25), stats.norm(1.0, 0.25)])
    x = mix.rvs(size=n, random_state=7)

    def build_and_evaluate():
        d = uq.evaluate(uq.source(x))
        d.quantile(np.linspace(0.001, 0.999, 999))
        d.cdf(0.3)
        return d

    t, d = _timed(build_and_evaluate, 5)
    truth = np.asarray(mix.ppf((np.arange(200_000) + 0.5) / 200_000))
    w_isj = uq.wasserstein(d, truth)
    w_silv = uq.wasserstein(uq.evaluate(uq.source(x, bandwidth="silverman")), truth)
    se = float(np.mean([stats.wasserstein_distance(mix.rvs(size=n, random_state=100 + i), truth)
                        for i in range(4)]))
    print(f"# empirical source of {n} values (bimodal 0.5 N(-1, 0.25^2) + 0.5 N(1, 0.25^2)): "
          f"build + evaluate (999 quantiles, a cdf) {t * 1e3:.1f} ms (best of 5)")
    print(f"#   W1 to the true mixture / sampling error of {n} values ({se:.2e}): "
          f"improved Sheather-Jones {w_isj / se:.2f}, Silverman {w_silv / se:.2f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--iterations", type=int, default=200, help="loop iterations analysed (default 200)")
    ap.add_argument("--samples", type=int, default=10**6,
                    help="samples of the Monte Carlo reference per family (default 10^6)")
    ap.add_argument("--repeat", type=int, default=5,
                    help="warm timed runs per family, the best one counts (default 5)")
    ap.add_argument("--stride", type=int, default=1,
                    help="compare with the Monte Carlo at every STRIDE-th iteration (and the last)")
    ap.add_argument("--null", type=int, default=0, metavar="R",
                    help="also measure the chance level of the max W1/se: R pairs of independent Monte Carlo "
                         "runs per family (default 0: off; see the module docstring)")
    ap.add_argument("--null-samples", type=int, default=10**5,
                    help="samples per Monte Carlo run of the null (default 10^5; the statistic's law does "
                         "not depend on it)")
    ap.add_argument("--null-only", action="store_true", help="only the null table (no timings, no W1 rows)")
    ap.add_argument("--times-only", action="store_true",
                    help="only the timings (no Monte Carlo, no W1 columns, no laws column)")
    a = ap.parse_args(argv)
    for name in ("iterations", "samples", "repeat", "stride", "null_samples"):
        if getattr(a, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1")
    if a.null < 0:
        ap.error("--null must be >= 0")
    rows = None if a.null_only else run(a.iterations, a.samples, a.repeat, a.stride, a.times_only)
    if a.null or a.null_only:
        run_null(a.iterations, max(a.null, 1), a.null_samples, rows)


if __name__ == "__main__":
    main()
