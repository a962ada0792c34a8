"""Sources of every family for the exact method: characteristic functions against scipy's
numerical integration, cdf and moments, mixtures, empirical sources, and the exact loop analysis
against Monte Carlo with its sampling error accounted for."""
import math

import numpy as np
import pytest
from scipy import integrate, stats

from sls_uq_monitor import analysis
from sls_uq_monitor import core as uq
from sls_uq_monitor.bench_families import families
from sls_uq_monitor.core.sources import EmpiricalSource, isj_bandwidth, make_source

FAMILIES = families()
NAMES = list(FAMILIES)


def _cf_reference(dist, mu, sigma, s):
    """phi_Z(s) of Z = (X - mu) / sigma by scipy's oscillatory quadrature (QAWO) of the pdf over
    the support cut at the 1e-13 quantiles (the mass cut off moves phi by <= 2e-13)."""
    lo, hi = (float(b) for b in dist.support())
    lo = lo if math.isfinite(lo) else float(dist.ppf(1e-13))
    hi = hi if math.isfinite(hi) else float(dist.isf(1e-13))
    u = s / sigma
    kw = dict(limit=2000, epsabs=1e-13, epsrel=1e-12)
    re = integrate.quad(dist.pdf, lo, hi, weight="cos", wvar=u, **kw)[0]
    im = integrate.quad(dist.pdf, lo, hi, weight="sin", wvar=u, **kw)[0]
    return (re + 1j * im) * np.exp(-1j * u * mu)


@pytest.mark.parametrize("name", [n for n in NAMES if not n.startswith("mixture")])
def test_cf_matches_scipy_integration_within_the_stated_bound(name):
    dist = FAMILIES[name]
    src = make_source(dist)
    assert src.mu == pytest.approx(0.0, abs=1e-12) and src.sigma == pytest.approx(0.5, rel=1e-12)
    err = src.cf_table().error if src.kind not in ("norm", "uniform", "laplace") else 0.0
    assert err < 1e-9      # the bound the exact method adds to its COS error
    for s in (0.05, 0.7, 2.3, 6.1, 13.7, 29.9):
        ref = _cf_reference(dist, 0.0, 0.5, s)
        got = complex(src.cf(np.array([s]))[0])
        assert abs(got - ref) <= err + 2e-11, (s, got, ref)
        assert abs(complex(src.cf(np.array([-s]))[0]) - np.conj(ref)) <= err + 2e-11


@pytest.mark.parametrize("name", ["logistic", "t(5)", "triang(0.3)", "gamma(3)"])
def test_table_interpolation_error_is_within_its_bound_between_grid_points(name):
    src = make_source(FAMILIES[name])
    tab = src.cf_table()
    mid = (np.arange(0, tab.M, 7) + 0.5) * tab.ds      # cell midpoints: the worst place
    dev = np.abs(tab(mid) - src._closed_cf(mid))
    assert dev.max() <= tab.error
    # and the bound is not vacuous: within 1e3 of what is seen
    assert tab.error < 1e3 * max(dev.max(), 1e-13)


def test_numerical_table_value_error_estimate_covers_a_finer_rule():
    src = make_source(FAMILIES["weibull_min(1.5)"])
    tab = src.cf_table()
    s = np.linspace(0.0, tab.s_max, 97)
    ref = np.array([_cf_reference(src.dist, src.mu, src.sigma, v) for v in s])
    assert np.abs(tab(s) - ref).max() <= tab.error + 2e-11


@pytest.mark.parametrize("name", NAMES)
def test_cdf_moments_and_single_source_result(name):
    dist = FAMILIES[name]
    x = uq.source(dist)
    m, v, sk, ku = (float(np.asarray(q)) for q in dist.stats(moments="mvsk"))
    assert x.mean() == pytest.approx(m, abs=1e-12)
    assert x.std() == pytest.approx(math.sqrt(v), rel=1e-12)
    assert x.skewness() == pytest.approx(sk, abs=1e-9)
    assert x.kurtosis() == pytest.approx(3.0 + ku, abs=1e-9)
    d = uq.evaluate(x)
    pts = np.asarray(dist.ppf([0.01, 0.2, 0.5, 0.8, 0.99]), dtype=float)
    assert np.allclose(d.cdf(pts), dist.cdf(pts), atol=1e-12)
    assert np.allclose(d.quantile([0.01, 0.5, 0.99]), dist.ppf([0.01, 0.5, 0.99]), atol=1e-9)


def test_sum_of_two_sources_matches_numerical_convolution():
    # the COS path of the exact method over two numerically tabulated sources
    a, b = FAMILIES["beta(2,5)"], FAMILIES["weibull_min(1.5)"]
    d = uq.evaluate(uq.source(a) + 0.7 * uq.source(b))
    for y in (-0.8, -0.2, 0.0, 0.4, 1.1):
        ref = integrate.quad(lambda x, y=y: a.pdf(x) * b.cdf((y - x) / 0.7), *a.support(), epsabs=1e-12)[0]
        assert float(d.cdf(y)) == pytest.approx(ref, abs=1e-7)


# ---- mixtures ------------------------------------------------------------------------------
def test_mixture_cf_cdf_ppf_moments_and_sampling():
    comps = [stats.norm(-1.0, 0.3), stats.laplace(0.5, 0.4), stats.gamma(3.0, loc=1.0, scale=0.2)]
    w = np.array([0.2, 0.5, 0.3])
    mix = uq.mixture(w, comps)
    src = make_source(mix)
    # moments against numerical integration of the mixture pdf (exact mean: 0.53)
    lo, hi = -40.0, 40.0          # (mass outside < 1e-40)
    pdf = mix.pdf
    m1 = integrate.quad(lambda x: x * pdf(x), lo, hi, points=[-1, 0.5, 1], limit=500)[0]
    m2 = integrate.quad(lambda x: (x - m1) ** 2 * pdf(x), lo, hi, points=[-1, 0.5, 1], limit=500)[0]
    m3 = integrate.quad(lambda x: (x - m1) ** 3 * pdf(x), lo, hi, points=[-1, 0.5, 1], limit=500)[0]
    assert src.mu == pytest.approx(m1, abs=1e-9)
    assert src.sigma == pytest.approx(math.sqrt(m2), rel=1e-9)
    assert src.k3 == pytest.approx(m3 / m2 ** 1.5, abs=1e-8)
    # cf of Z against the components' scipy integration
    for s in (0.3, 1.9, 7.0, 20.0):
        ref = sum(wi * _cf_reference(c, src.mu, src.sigma, s) for wi, c in zip(w, comps))
        assert abs(complex(src.cf(np.array([s]))[0]) - ref) <= src.cf_table().error + 2e-11
    # cdf / quantile
    x = np.array([-1.5, -0.3, 0.5, 1.4, 2.5])
    assert np.allclose(mix.cdf(x), sum(wi * c.cdf(x) for wi, c in zip(w, comps)), atol=1e-15)
    q = np.array([1e-6, 0.05, 0.5, 0.93, 1 - 1e-6])
    assert np.allclose(mix.cdf(mix.ppf(q)), q, rtol=1e-10, atol=1e-15)
    d = uq.evaluate(uq.source(mix))
    assert np.allclose(d.cdf(x), mix.cdf(x), atol=1e-12)
    # sampling: mean and the Kolmogorov distance at the sampling level
    smp = mix.rvs(size=200_000, random_state=5)
    assert smp.mean() == pytest.approx(src.mu, abs=4 * src.sigma / math.sqrt(smp.size))
    assert stats.kstest(smp, mix.cdf).pvalue > 1e-3


@pytest.mark.parametrize("weights, comps, match", [
    ([0.5, -0.5], [stats.norm(), stats.norm()], "weights"),
    ([0.5, float("nan")], [stats.norm(), stats.norm()], "weights"),
    ([1.0], [stats.norm(), stats.norm()], "as many weights"),
    ([1.0], [stats.cauchy()], "component 0"),
])
def test_mixture_rejects_bad_specs(weights, comps, match):
    with pytest.raises(ValueError, match=match):
        uq.mixture(weights, comps)


def test_mixture_rejects_non_scipy_components():
    with pytest.raises(TypeError, match="component 1"):
        uq.mixture([0.5, 0.5], [stats.norm(), 3.0])


# ---- empirical sources ---------------------------------------------------------------------
def test_isj_bandwidth_matches_the_normal_reference_on_normal_data():
    # for normal data the AMISE-optimal bandwidth is (4 / 3n)^(1/5) sigma; ISJ estimates it
    # without assuming normality, so it must land near it
    z = np.random.default_rng(1).standard_normal(50_000)
    h_opt = (4.0 / (3.0 * z.size)) ** 0.2
    assert isj_bandwidth(z) == pytest.approx(h_opt, rel=0.15)


def test_empirical_bandwidth_respects_multimodal_data():
    mix = uq.mixture([0.5, 0.5], [stats.norm(-1.0, 0.25), stats.norm(1.0, 0.25)])
    n = 100_000
    x = mix.rvs(size=n, random_state=11)
    truth = np.asarray(mix.ppf((np.arange(200_000) + 0.5) / 200_000))
    # the data's own distance to the truth (what smoothing cannot beat), and the sampling error
    # of n values measured on independent draws
    w_raw = stats.wasserstein_distance(x, truth)
    se = float(np.mean([stats.wasserstein_distance(mix.rvs(size=n, random_state=50 + i), truth)
                        for i in range(4)]))
    w_isj = uq.wasserstein(uq.evaluate(uq.source(x)), truth)
    w_silverman = uq.wasserstein(uq.evaluate(uq.source(x, bandwidth="silverman")), truth)
    assert w_isj <= 1.1 * w_raw and w_isj <= 2.0 * se
    assert w_silverman >= 3.0 * se     # the old default oversmooths (the 7x)


def test_binned_empirical_grid_matches_the_exact_kernel_sums():
    x = np.random.default_rng(2).gamma(2.0, size=30_000)      # grid path (> 8192 values)
    src = EmpiricalSource(x)
    assert src._grid is not None
    pts = np.linspace(-2.0, 4.0, 41)
    d = np.subtract.outer(pts, src.points) / src.h
    exact_cdf = stats.norm.cdf(d).mean(axis=1)
    exact_pdf = (stats.norm.pdf(d) / src.h).mean(axis=1)
    exact_pe = (src.points * stats.norm.cdf(d) - src.h * stats.norm.pdf(d)).mean(axis=1)
    assert np.abs(src.cdf(pts) - exact_cdf).max() < 2e-7
    assert np.abs(src.pdf(pts) - exact_pdf).max() < 1e-4 * exact_pdf.max()
    assert np.abs(src.partial_expectation(pts) - exact_pe).max() < 2e-6
    assert np.allclose(src.cdf(src.ppf_z(np.array([-2.0, 0.0, 1.5]))),
                       stats.norm.cdf([-2.0, 0.0, 1.5]), atol=1e-6)


def test_empirical_cf_table_within_its_bound_of_the_exact_kernel_sum():
    x = np.random.default_rng(4).laplace(size=20_000)          # binned (> 8192 values)
    src = EmpiricalSource(x)
    tab = src.cf_table()
    s = np.linspace(0.0, tab.s_max, 301)
    exact = np.exp(1j * np.multiply.outer(s, src.points)).mean(axis=1) * np.exp(-0.5 * src.h ** 2 * s * s)
    assert np.abs(tab(s) - exact).max() <= tab.error
    assert tab.error < 1e-4
    # and in a COS sum: the cdf of x1 + x2 against the exact kernel smoothing's Monte Carlo
    d = uq.evaluate(uq.source(x) + uq.source(x))
    rng = np.random.default_rng(9)
    smp = src.sample(rng, 400_000) + src.sample(rng, 400_000)
    for y in (-1.0, 0.0, 0.7):
        assert float(d.cdf(y * src.sigma + 2 * src.mu)) == pytest.approx(
            np.mean(smp <= y), abs=4 * math.sqrt(0.25 / smp.size))


# ---- the exact loop analysis against Monte Carlo ---------------------------------------------
ITER = 60
M = 150_000


@pytest.mark.parametrize("name", NAMES)
def test_exact_loop_analysis_matches_monte_carlo(name):
    dist = FAMILIES[name]
    sc = analysis.load_scenario("paper-gaussian")
    res = analysis.propagate(sc, method="exact", noise=dist, iterations=ITER)
    err, pw = analysis.simulate(sc, analysis.sample_noise(sc, M, seed=123, noise=dist, iterations=ITER))
    for k in (5, ITER - 1):
        for result, mc in ((res.error[k], err[k]), (res.power[k], pw[k])):
            mc = np.sort(mc)
            q = np.asarray(result.quantile((np.arange(M) + 0.5) / M), dtype=float)
            w1 = float(np.mean(np.abs(mc - q)))
            # sampling error: E W1(M samples, truth) ~ 1.3 sigma / sqrt(M) for a near-normal law
            se = 1.3 * float(mc.std()) / math.sqrt(M)
            assert w1 <= 3.0 * se, (k, w1, se)


# ---- the heavy-tailed families' power with an active clamp (issue #11) ------------------------
# At ITER = 60 the loop's clamp at p_max is not yet active. From k ~ 80 on it is (t(5): ~0.2 % of
# the mass beyond 2.3 W per tick), and the anti-windup feeds the clamp's excess back into the
# integral. The excess is a hockey stick of the tick's heavy-tailed noise Z_j: its statistical
# linearisation alpha + kappa Z_j + beta R + remainder needs the remainder's part that is a
# function of Z_j (E[rho | Z_j], a derived source of Z_j: clip._TailRemainders); with the whole
# remainder independent the power was 8.5 sampling errors of a 4e5-sample MC off at k = 140
# (t(5); Laplace 3-5 at k = 199), and the core's ``independent_remainders`` still gives that.
LONG_ITER = 141
LONG_M = 400_000


def _power_w1_over_se(sc, dist, k, seed):
    from sls_uq_monitor.bench_families import _w1_ratio
    res = analysis.propagate(sc, method="exact", noise=dist, iterations=k + 1)
    _, pw = analysis.simulate(sc, analysis.sample_noise(sc, LONG_M, seed=seed, noise=dist, iterations=k + 1))
    return _w1_ratio(res.power[k], pw[k])[0]   # sampling error measured from the MC's own parts


@pytest.mark.parametrize("name", ["t(5)", "laplace"])
def test_exact_power_with_an_active_clamp_matches_mc_without_anti_windup_feedback(name):
    # the clamp itself (linearised into the plant, exact in the final law with its point mass)
    # is not the bias: with the anti-windup's feedback off the power agrees with MC
    import dataclasses
    sc = analysis.load_scenario("paper-gaussian")
    sc = dataclasses.replace(sc, pid=dataclasses.replace(sc.pid, tracking_time=1e9))
    assert _power_w1_over_se(sc, FAMILIES[name], LONG_ITER - 1, seed=321) <= 3.0


@pytest.mark.parametrize("name, k", [("t(5)", LONG_ITER - 1), ("laplace", 199)])
def test_exact_power_with_anti_windup_matches_mc(name, k):
    sc = analysis.load_scenario("paper-gaussian")
    assert _power_w1_over_se(sc, FAMILIES[name], k, seed=321) <= 3.0


def test_independent_remainders_keep_the_bias_the_derived_sources_remove():
    # the same comparison with the remainder independent of the tick's noise: far outside
    # (so the test above measures what the derived sources do, not a lucky seed)
    from sls_uq_monitor.core import clip
    sc = analysis.load_scenario("paper-gaussian")
    with clip.independent_remainders():
        assert _power_w1_over_se(sc, FAMILIES["t(5)"], LONG_ITER - 1, seed=321) > 5.0
