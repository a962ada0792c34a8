"""The exact method against independent analytic references (sls_uq_monitor.core)."""
import math

import numpy as np
import pytest
from scipy import special, stats

from sls_uq_monitor import core as uq


def w1_cdf(cdf_a, cdf_b, lo, hi, n=200001):
    """Independent W1 = integral |F_a - F_b| on a fine grid (trapezoid)."""
    g = np.linspace(lo, hi, n)
    return float(np.trapezoid(np.abs(np.asarray(cdf_a(g)) - np.asarray(cdf_b(g))), g))


def irwin_hall_cdf(x, n):
    x = np.asarray(x, dtype=float)
    out = np.zeros_like(x)
    for k in range(n + 1):
        out += (-1) ** k * math.comb(n, k) * np.clip(x - k, 0.0, None) ** n
    return np.clip(out / math.factorial(n), 0.0, 1.0)


def test_sum_of_normals_is_the_analytic_normal():
    rng = np.random.default_rng(1)
    mus = rng.normal(size=7)
    sds = rng.uniform(0.1, 2.0, size=7)
    coefs = rng.normal(size=7)
    v = 3.0
    for m, s, c in zip(mus, sds, coefs):
        v = v + c * uq.source(stats.norm(m, s))
    mu = 3.0 + float(coefs @ mus)
    sd = math.sqrt(float(np.sum((coefs * sds) ** 2)))
    d = uq.evaluate(v)
    assert d.mean() == pytest.approx(mu, abs=1e-12)
    assert d.std() == pytest.approx(sd, rel=1e-12)
    x = np.linspace(mu - 5 * sd, mu + 5 * sd, 101)
    np.testing.assert_allclose(d.cdf(x), stats.norm(mu, sd).cdf(x), atol=1e-12)
    np.testing.assert_allclose(d.quantile([0.01, 0.5, 0.99]), stats.norm(mu, sd).ppf([0.01, 0.5, 0.99]),
                               rtol=1e-10)
    assert d.kurtosis() == pytest.approx(3.0)
    assert d.skewness() == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("n", [2, 3, 5, 12])
def test_irwin_hall(n):
    s = uq.source(stats.uniform(0, 1))
    for _ in range(n - 1):
        s = s + uq.source(stats.uniform(0, 1))
    d = uq.evaluate(s)
    sd = math.sqrt(n / 12)
    assert d.std() == pytest.approx(sd, rel=1e-12)
    assert d.kurtosis() == pytest.approx(3 - 6 / (5 * n), rel=1e-12)
    w1 = w1_cdf(d.cdf, lambda g: irwin_hall_cdf(g, n), 0, n)
    assert w1 <= 1e-5 * sd
    g = np.linspace(0, n, 2001)
    assert np.max(np.abs(d.cdf(g) - irwin_hall_cdf(g, n))) < 1e-5
    assert d.error_estimate <= 1e-5 * sd
    assert d.quantile(0.5) == pytest.approx(n / 2, abs=1e-6)


def test_normal_plus_uniform_closed_form_and_interval():
    # X = N(0, s^2) + U(-R, R): F(x) = s/(2R) [Psi((x+R)/s) - Psi((x-R)/s)], Psi(z) = z Phi(z) + phi(z)
    s, R = 0.3, 1.2
    v = uq.source(stats.norm(0, s)) + uq.source(stats.uniform(-R, 2 * R))

    def psi(z):
        return z * special.ndtr(z) + np.exp(-0.5 * z * z) / math.sqrt(2 * math.pi)

    def ref(x):
        return s / (2 * R) * (psi((x + R) / s) - psi((x - R) / s))

    d = uq.evaluate(v)
    sd = math.sqrt(s * s + R * R / 3)
    assert w1_cdf(d.cdf, ref, -R - 8 * s, R + 8 * s) <= 1e-5 * sd
    lo, hi = d.interval(0.9)
    assert ref(np.array(hi)) - ref(np.array(lo)) == pytest.approx(0.9, abs=1e-7)
    # pdf integrates to one and matches the derivative of the reference
    g = np.linspace(-R - 8 * s, R + 8 * s, 20001)
    assert np.trapezoid(d.pdf(g), g) == pytest.approx(1.0, abs=1e-6)
    fref = (special.ndtr((g + R) / s) - special.ndtr((g - R) / s)) / (2 * R)
    assert np.max(np.abs(d.pdf(g) - fref)) < 1e-5


def test_long_sum_of_uniforms_w1_below_1e5_std():
    """10^4 uniform terms with random coefficients vs the Edgeworth expansion to O(1/n^2).

    For a symmetric sum with standardised cumulants l4 = k4/k2^2, l6 = k6/k2^3 (uniform:
    k4/k2^2 = -6/5, k6/k2^3 = 48/7 per term) the cdf is
    Phi(z) - phi(z) [l4/24 He3 + l6/720 He5 + l4^2/1152 He7] + O(n^-2) with n = 10^4, i.e. a
    reference error ~1e-8 std, far below the 1e-5 std being tested.
    """
    rng = np.random.default_rng(7)
    a = rng.uniform(0.5, 1.5, size=10_000)
    srcs = uq.source(stats.uniform(-1, 2), shape=a.size)
    # built through the public operators (sum of scaled sources)
    v = 0.0
    for coef, s in zip(a, srcs):
        v = v + coef * s
    k2 = float(np.sum(a ** 2)) / 3.0
    sd = math.sqrt(k2)
    l4 = float(np.sum(a ** 4)) * (-2 / 15) / k2 ** 2
    l6 = float(np.sum(a ** 6)) * (16 / 63) / k2 ** 3

    def ref(x):
        z = x / sd
        he3 = z ** 3 - 3 * z
        he5 = z ** 5 - 10 * z ** 3 + 15 * z
        he7 = z ** 7 - 21 * z ** 5 + 105 * z ** 3 - 105 * z
        phi = np.exp(-0.5 * z * z) / math.sqrt(2 * math.pi)
        return special.ndtr(z) - phi * (l4 / 24 * he3 + l6 / 720 * he5 + l4 * l4 / 1152 * he7)

    d = uq.evaluate(v)
    assert d.kurtosis() == pytest.approx(3 + l4, rel=1e-9)
    w1 = w1_cdf(d.cdf, ref, -10 * sd, 10 * sd)
    assert w1 <= 1e-5 * sd
    assert d.error_estimate <= 1e-5 * sd
    # and the Gaussian alone is measurably worse (the test can see kurtosis effects)
    assert w1_cdf(lambda x: special.ndtr(x / sd), ref, -10 * sd, 10 * sd) > 10 * w1


def test_tighter_tolerance_uses_more_terms_and_agrees():
    v = uq.source(stats.uniform(0, 1)) + 0.7 * uq.source(stats.uniform(0, 1)) \
        + 0.2 * uq.source(stats.laplace(0, 1))
    d1 = uq.evaluate(v, tolerance=1e-4)
    d2 = uq.evaluate(v, tolerance=1e-9)
    assert d2.info["cos_terms"] > d1.info["cos_terms"]
    assert uq.wasserstein(d1, d2) <= 2e-4 * d2.std()
    assert d2.error_estimate <= 1e-9 * d2.std() * 1.01


def test_mixture_of_source_types_against_monte_carlo():
    m = 10 ** 6
    v = (0.5 * uq.source(stats.laplace(1, 0.4)) - 0.3 * uq.source(stats.expon(scale=2))
         + uq.source(stats.beta(2, 5)) + 0.2 * uq.source(stats.t(df=7)) + uq.source(stats.logistic(0, 0.2)))
    d = uq.evaluate(v)
    mc = uq.evaluate(v, method="mc", samples=m, seed=3)
    sd = d.std()
    assert mc.mean() == pytest.approx(d.mean(), abs=5 * sd / math.sqrt(m))
    assert uq.wasserstein(d, mc) <= 4 * 1.29 * sd / math.sqrt(m)
    # skewness of the expon term is visible and exact from cumulants
    ref_k3 = 0.5 ** 3 * 0 + (-0.3 * 2) ** 3 * 2 + stats.beta(2, 5).stats("s") * stats.beta(2, 5).std() ** 3
    assert d.skewness() * sd ** 3 == pytest.approx(float(ref_k3), rel=1e-6)


def test_kurtosis_uniform_and_normal():
    assert uq.evaluate(uq.source(stats.uniform(-1.5, 3))).kurtosis() == pytest.approx(1.8)
    assert uq.evaluate(uq.source(stats.norm(0, 0.5))).kurtosis() == pytest.approx(3.0)
    u = uq.source(stats.uniform(-1.5, 3))
    assert u.kurtosis() == pytest.approx(1.8)
    assert (2 * u + 1).kurtosis() == pytest.approx(1.8)


def test_clip_keeps_exact_masses_at_the_bounds():
    s, R = 0.4, 1.0
    v = uq.source(stats.norm(0, s)) + uq.source(stats.uniform(-R, 2 * R))
    base = uq.evaluate(v)
    c = np.clip(v, -0.8, 0.5)
    d = uq.evaluate(c)
    assert d.mass_lo == pytest.approx(float(base.cdf(-0.8)), abs=1e-12)
    assert d.mass_hi == pytest.approx(1 - float(base.cdf(0.5)), abs=1e-12)
    assert 0.05 < d.mass_lo < 0.5 and 0.05 < d.mass_hi < 0.5
    assert float(d.cdf(-0.8)) - float(d.cdf_left(-0.8)) == pytest.approx(d.mass_lo, abs=1e-12)
    assert float(d.cdf(0.5)) == 1.0
    assert float(d.cdf(0.49999)) == pytest.approx(float(base.cdf(0.49999)), abs=1e-12)
    assert d.info["clip_mass_lo"] == d.mass_lo
    # moments of the mixed distribution vs 10^6-sample MC
    m = 10 ** 6
    mc = uq.evaluate(c, method="mc", samples=m, seed=1)
    assert d.mean() == pytest.approx(mc.mean(), abs=5 * d.std() / math.sqrt(m))
    assert d.std() == pytest.approx(mc.std(), rel=5e-3)
    assert uq.wasserstein(d, mc) <= 4 * 1.29 * d.std() / math.sqrt(m)
    # one-sided forms and scalar maps of a clip keep the masses
    d2 = uq.evaluate(2.0 * np.maximum(v, 0.0) + 1.0)
    assert float(d2.cdf(1.0)) == pytest.approx(float(base.cdf(0.0)), abs=1e-12)
    d3 = uq.evaluate(np.minimum(v, 0.5))
    assert float(d3.cdf(0.5)) == 1.0
    assert float(d3.cdf_left(0.5)) == pytest.approx(float(base.cdf(0.5)), abs=1e-12)


@pytest.mark.parametrize("mu, lo, hi", [(2.0, 0.0, 2.3), (2.25, 0.0, 2.3), (2.4, 0.0, 2.3), (0.05, 0.0, 2.3)])
@pytest.mark.parametrize("sources", [1, 2], ids=["one source", "two sources"])
def test_moments_of_a_clipped_normal_are_the_quadrature_of_its_law(mu, lo, hi, sources):
    """clip(N(mu, 0.06^2), lo, hi) -- the loop's clamped power: mean, std, skewness and kurtosis
    against scipy's adaptive quadrature (a grid is first-order at the kinks: it was 1e-5 off)."""
    from scipy import integrate
    sd = 0.06
    parts = [uq.source(stats.norm(0, sd / math.sqrt(sources))) for _ in range(sources)]
    d = uq.evaluate(np.clip(mu + sum(parts[1:], parts[0]), lo, hi))

    def moment(g):
        f = lambda x: g(np.clip(x, lo, hi)) * stats.norm.pdf(x, mu, sd)  # noqa: E731
        return integrate.quad(f, mu - 14 * sd, mu + 14 * sd, points=[lo, hi], limit=400, epsabs=1e-17,
                              epsrel=1e-13)[0]
    m = moment(lambda y: y)
    var = moment(lambda y: (y - m) ** 2)
    ref = (m, math.sqrt(var), moment(lambda y: (y - m) ** 3) / var ** 1.5, moment(lambda y: (y - m) ** 4) / var ** 2)
    got = (d.mean(), d.std(), d.skewness(), d.kurtosis())
    assert got[:2] == pytest.approx(ref[:2], rel=1e-11, abs=1e-14)
    assert got[2:] == pytest.approx(ref[2:], rel=1e-8, abs=1e-9)


def test_clipped_value_propagates_with_statistical_linearisation():
    m = 10 ** 6
    v = uq.source(stats.norm(0, 1))
    w = np.clip(v, -0.5, 2.0) + 0.5 * uq.source(stats.uniform(-1, 2))
    d = uq.evaluate(w)
    mc = uq.evaluate(w, method="mc", samples=m, seed=2)
    # mean and variance are exact by construction of the linearisation
    assert d.mean() == pytest.approx(mc.mean(), abs=5 * d.std() / math.sqrt(m))
    assert d.var() == pytest.approx(mc.var(), rel=5e-3)
    # the distribution is approximate; the estimate must cover the true error
    true_w1 = uq.wasserstein(d, mc)
    assert d.error_estimate >= true_w1 - 4 * 1.29 * d.std() / math.sqrt(m)
    assert d.error_estimate < 2 * d.std()


def test_inactive_clip_is_cheap_identity_with_tiny_error():
    v = 10.0 + uq.source(stats.norm(0, 1))
    c = np.clip(v, 0.0, 20.0)
    assert c.mean() == 10.0 and c.std() == pytest.approx(1.0)
    d = uq.evaluate(c + 0.0 * v + 1.0 - 1.0 + c * 0.0)
    assert d.error_estimate < 1e-12
    e = c - v                      # exactly the clip's (negligible) effect
    assert e.std() == 0.0


def test_products_exp_log_against_monte_carlo():
    m = 10 ** 6
    x = uq.source(stats.norm(2.0, 0.2))
    y = uq.source(stats.uniform(1.0, 0.5))
    z = x * y + 0.3 * np.exp(0.5 * x) - np.log(y) + np.sqrt(y) / x
    d = uq.evaluate(z, fallback=None)
    assert d.method == "exact"
    mc = uq.evaluate(z, method="mc", samples=m, seed=5)
    sd = mc.std()
    mc_err = 4 * 1.29 * sd / math.sqrt(m)
    assert d.mean() == pytest.approx(mc.mean(), abs=1e-3 * sd + 5 * sd / math.sqrt(m))
    assert d.std() == pytest.approx(sd, rel=2e-2)
    assert uq.wasserstein(d, mc) <= d.error_estimate + mc_err
    assert d.error_estimate < 0.5 * sd   # a conservative coupling bound
    # the product alone has exact mean and variance
    p = uq.evaluate(x * y, fallback=None)
    assert p.method == "exact"
    pm = uq.evaluate(x * y, method="mc", samples=m, seed=6)
    ex, vx = 2.0, 0.04
    ey, vy = 1.25, 0.25 / 12
    assert p.mean() == pytest.approx(ex * ey, rel=1e-12)
    assert p.var() == pytest.approx((vx + ex ** 2) * (vy + ey ** 2) - (ex * ey) ** 2, rel=1e-9)
    assert p.var() == pytest.approx(pm.var(), rel=1e-2)
    assert (x * x).mean() == pytest.approx(4.04, rel=1e-12)
    assert (x * x).var() == pytest.approx(4 * 4 * 0.04 + 2 * 0.04 ** 2, rel=1e-9)


def test_final_monotone_functions_are_exact():
    x = uq.source(stats.norm(0.3, 0.25))
    d = uq.evaluate(np.exp(x))
    ref = stats.lognorm(s=0.25, scale=math.exp(0.3))
    q = np.linspace(0.5, 3.0, 101)
    np.testing.assert_allclose(d.cdf(q), ref.cdf(q), atol=1e-10)
    assert d.mean() == pytest.approx(ref.mean(), rel=1e-6)
    assert d.std() == pytest.approx(ref.std(), rel=1e-5)
    u = uq.source(stats.uniform(1, 1))
    dl = uq.evaluate(np.log(u))
    y = np.linspace(0.01, 0.68, 50)
    np.testing.assert_allclose(dl.cdf(y), np.exp(y) - 1, atol=1e-10)
    da = uq.evaluate(np.abs(x))
    np.testing.assert_allclose(da.cdf(np.array([0.2, 0.5])),
                               stats.norm(0.3, 0.25).cdf([0.2, 0.5]) - stats.norm(0.3, 0.25).cdf([-0.2, -0.5]),
                               atol=1e-10)


def test_fallback_to_monte_carlo_when_linearisation_error_is_large():
    x = uq.source(stats.norm(0, 1))
    z = np.exp(2.0 * x) * x
    d = uq.evaluate(z, fallback_samples=20000)
    assert d.method == "mc (fallback from exact)"
    d2 = uq.evaluate(z, fallback=None)
    assert d2.method == "exact" and d2.error_estimate > 0.01 * d2.std()


def test_empirical_source():
    rng = np.random.default_rng(11)
    data = rng.gamma(3.0, 1.0, size=4000)
    e = uq.source(data)
    assert e.mean() == pytest.approx(data.mean())
    assert e.std() == pytest.approx(data.std())
    v = e + uq.source(stats.norm(0, 0.5))
    d = uq.evaluate(v)
    mc = uq.evaluate(v, method="mc", samples=10 ** 6, seed=4)
    assert uq.wasserstein(d, mc) <= 4 * 1.29 * d.std() / 1000
    assert d.skewness() == pytest.approx(mc.skewness(), abs=0.02)


def _loop_like_form(seed=3, n_small=400):
    """One dominant uniform term plus many small uniform and a few Gaussian terms: the shape of
    the closed loop's tracking error (the case the cf series, bound and interval are built for)."""
    rng = np.random.default_rng(seed)
    coef = np.concatenate(([1.0], rng.uniform(0.001, 0.03, n_small), [0.05, 0.02]))
    srcs = [uq.source(stats.uniform(-1, 2)) for _ in range(n_small + 1)] + \
        [uq.source(stats.norm(0, 1)) for _ in range(2)]
    v = 0.0
    for c, s in zip(coef, srcs):
        v = v + c * s
    return v, coef[:n_small + 1], coef[n_small + 1:]


def test_char_function_series_and_bound_against_direct_products():
    """The cf (series for the small terms, explicit sines for the rest) equals the direct product
    of sincs to 1e-10 relative, and the cheap bound is never below |phi|."""
    from sls_uq_monitor.core import affine_law
    v, cu, cg = _loop_like_form()
    c, ids, coef = affine_law.terms(v)
    cf = affine_law._CharFunction(c, ids, coef)
    t = np.linspace(0.0, 400.0, 4001)
    direct = (np.exp(1j * c * t) * np.exp(-0.5 * float(cg @ cg) * t * t)
              * np.prod(np.sinc(np.outer(cu, t) / math.pi), axis=0))   # c U[-1, 1]: sinc(c t)
    for part in (t[:40], t[40:600], t[600:]):      # the series is chosen per chunk of frequencies
        ref = direct[np.searchsorted(t, part)]
        got = cf(part)
        assert np.max(np.abs(got - ref)) <= 1e-12 + 1e-10 * np.max(np.abs(ref))
        pos = part > 0
        assert np.all(cf.bound(part[pos]) >= np.abs(ref[pos]) * (1 - 1e-9))
    b = cf.bound(t[1:])
    assert np.all(np.diff(b) <= 1e-300)          # non-increasing (the tail estimate relies on it)


def test_loop_like_form_against_monte_carlo_and_interval():
    """The narrow sub-Gaussian interval loses no mass: W1 to 10^6 exact samples of the same form
    within their sampling error, numeric error estimate tiny, few cosine terms."""
    v, cu, cg = _loop_like_form(seed=5)
    d = uq.evaluate(v)
    rng = np.random.default_rng(11)
    m = 10 ** 6
    samples = np.zeros(m)
    for c in cu:
        samples += c * rng.uniform(-1.0, 1.0, m)
    for c in cg:
        samples += c * rng.standard_normal(m)
    sd = d.std()
    assert sd == pytest.approx(samples.std(), rel=5e-3)
    assert uq.wasserstein(d, samples) <= 3 * 1.29 * sd / math.sqrt(m)
    assert d.error_estimate <= 1e-6 * sd
    lo, hi = d.info["cos_interval"]
    assert hi - lo < 0.6 * 2 * float(np.sum(cu))    # well inside the support
    assert d.info["cos_terms"] <= 256


def test_quantile_inverts_the_cdf():
    """quantile(q) is the inverse of cdf to 1e-12 for a COS distribution, also in the tails and
    at 0 and 1."""
    v, _, _ = _loop_like_form(seed=9, n_small=50)
    d = uq.evaluate(v)
    q = np.concatenate(([0.0, 1e-9, 1e-4], np.linspace(0.01, 0.99, 99), [1 - 1e-4, 1.0]))
    x = d.quantile(q)
    assert np.all(np.diff(x) >= 0)
    inner = (q > 0) & (q < 1)
    assert np.max(np.abs(d.cdf(x[inner]) - q[inner])) <= 1e-12
    lo, hi = d.bounds()
    assert lo <= x[0] and x[-1] <= hi


# ---------------------------------------------------------------------------------------------
# conditioning on a source (core.condition): strata, replay, the mixture's law
# ---------------------------------------------------------------------------------------------

def _mixed_cdf(lo, hi, nodes, weights, inner_cdf, n=4001):
    """F(y) = sum_i w_i P(rest <= y - h(s_i)), an independent quadrature over the conditioned
    source, tabulated on n points of [lo, hi] and interpolated (F is C1: error ~1e-9)."""
    g = np.linspace(lo, hi, n)
    F = np.zeros(n)
    for h, w in zip(nodes, weights):
        F += w * inner_cdf(g - h)
    return lambda y: np.interp(y, g, F)


def _reciprocal_case():
    e = uq.source(stats.uniform(0.5, 1.0))                 # 1/e: a factor 3 over the range
    w = uq.source(stats.uniform(-0.1, 0.2))
    v = w + 1.0 / e
    m = 20000                                              # midpoint rule in e (Lipschitz integrand)
    es = 0.5 + (np.arange(m) + 0.5) / m

    ref = _mixed_cdf(1 / 1.5 - 0.1, 2.1, 1.0 / es, np.full(m, 1.0 / m), lambda t: np.clip((t + 0.1) / 0.2, 0.0, 1.0))
    return e, v, ref


def test_conditioning_on_a_curved_uniform_source_converges_to_the_exact_law():
    e, v, ref = _reciprocal_case()
    lo, hi = 1 / 1.5 - 0.1, 2.0 + 0.1
    plain = uq.evaluate(v, "exact", fallback=None)
    w1 = {k: w1_cdf(uq.evaluate(v, "exact", fallback=None, condition_on=[e], strata=k).cdf, ref, lo, hi)
          for k in (4, 8, 16)}
    w1_plain = w1_cdf(plain.cdf, ref, lo, hi)
    # measured: unconditioned 7.3e-2; 4 / 8 / 16 strata 4.5e-3 / 6.5e-4 / 6.4e-5 (std 0.29)
    assert w1[4] < w1_plain / 10
    assert w1[8] < w1[4] / 3 and w1[16] < w1[8] / 3
    d = uq.evaluate(v, "exact", fallback=None, condition_on="auto", strata=8)
    assert d.method == "exact (conditioned on 1 source, 8 strata)"
    assert d.info["conditioned_on"] == [e._args[0].describe()]
    assert d.error_estimate >= w1[8]                       # the stated bound holds
    # moments: the mixture's cumulants from the strata's (exact affine forms) vs the reference
    g = np.linspace(lo, hi, 400001)
    pdf = np.gradient(ref(g), g)
    mean = np.trapezoid(g * pdf, g)
    assert d.mean() == pytest.approx(mean, abs=2e-4)
    assert d.std() == pytest.approx(math.sqrt(np.trapezoid((g - mean) ** 2 * pdf, g)), rel=2e-3)


def test_conditioning_on_a_normal_source_uses_truncated_normal_strata():
    z = uq.source(stats.norm(0.0, 1.0))
    u = uq.source(stats.uniform(-0.5, 1.0))
    v = np.exp(0.5 * z) + u
    x, wh = np.polynomial.hermite_e.hermegauss(200)           # E over z by Gauss-Hermite
    lo, hi = -0.5, 12.0
    ref = _mixed_cdf(lo, hi, np.exp(0.5 * x), wh / wh.sum(), lambda t: np.clip(t + 0.5, 0.0, 1.0), n=20001)
    plain = uq.evaluate(v, "exact", fallback=None)
    d = uq.evaluate(v, "exact", fallback=None, condition_on=[z], strata=8)
    # measured: unconditioned 1.1e-1, 8 truncated-normal strata 7.3e-3
    assert w1_cdf(d.cdf, ref, lo, hi) < w1_cdf(plain.cdf, ref, lo, hi) / 5
    assert d.info["components"] == 8


def test_mixture_cumulants_are_the_mixture_s():
    from sls_uq_monitor.core.condition import mixture_cumulants
    comps = [stats.norm(1.0, 0.5), stats.uniform(-1.0, 3.0), stats.gamma(2.0, 0.0, 0.7)]
    w = np.array([0.2, 0.5, 0.3])
    cums = []
    for c in comps:
        m, v, s, k = (float(t) for t in c.stats("mvsk"))
        cums.append((m, v, s * v ** 1.5, k * v * v))
    got = mixture_cumulants(cums, w)
    raw = [sum(wi * c.moment(n) for wi, c in zip(w, comps)) for n in range(1, 5)]
    m = raw[0]
    c2 = raw[1] - m * m
    c3 = raw[2] - 3 * m * raw[1] + 2 * m ** 3
    c4 = raw[3] - 4 * m * raw[2] + 6 * m * m * raw[1] - 3 * m ** 4
    assert np.allclose(got, (m, c2, c3, c4 - 3 * c2 * c2), rtol=1e-12, atol=1e-12)


def test_replay_without_replacement_is_the_value_and_fresh_sources_keep_the_law():
    from sls_uq_monitor.core import condition as cond
    e, v, _ = _reciprocal_case()
    assert cond.replay(v, {}) is v
    _, srcs = cond._source_nodes(v)
    r = cond.replay(v, {n: cond.fresh(n) for n in srcs})
    assert r is not v and set(r.source_ids().tolist()).isdisjoint(v.source_ids().tolist())
    assert r.mean() == pytest.approx(v.mean(), rel=1e-14) and r.std() == pytest.approx(v.std(), rel=1e-12)


def test_condition_on_options_are_validated():
    e, v, _ = _reciprocal_case()
    other = uq.source(stats.uniform(0.0, 1.0))
    with pytest.raises(ValueError, match="strata must be an integer in 2..64"):
        uq.evaluate(v, "exact", condition_on=[e], strata=1)
    with pytest.raises(ValueError, match="does not depend on that source"):
        uq.evaluate(v, "exact", condition_on=[other])
    with pytest.raises(ValueError, match="source values"):
        uq.evaluate(v, "exact", condition_on=[1.0 / e])
    with pytest.raises(ValueError, match="condition_on must be"):
        uq.evaluate(v, "exact", condition_on="everything")
    lap = uq.source(stats.laplace(0.0, 1.0))
    with pytest.raises(ValueError, match="only uniform and normal"):
        uq.evaluate(np.exp(0.1 * lap) + e, "exact", condition_on=[lap])
    # no conditioning asked: the exact method as before (same numbers, plain label)
    assert uq.evaluate(v, "exact", fallback=None).method == "exact"


@pytest.mark.parametrize("M", [8, 256, 4096])
def test_cos_table_transforms_match_scipy_type1_dct_and_dst(M):
    """CosDist's density and cdf grids come from one real FFT (``cos._dct1_dst1``): equal to
    scipy's type-1 DCT and DST to rounding."""
    from scipy import fft
    from sls_uq_monitor.core.cos import _dct1_dst1
    rng = np.random.default_rng(M)
    X, S = rng.normal(size=M + 1), rng.normal(size=M - 1)
    c, s = _dct1_dst1(X, S)
    ref_c, ref_s = fft.dct(X, type=1), fft.dst(S, type=1)
    assert np.max(np.abs(c - ref_c)) <= 1e-14 * np.max(np.abs(ref_c))
    assert np.max(np.abs(s - ref_s)) <= 1e-14 * np.max(np.abs(ref_s))
    c_only, none = _dct1_dst1(X, None)       # (the density grid alone)
    assert none is None and np.max(np.abs(c_only - ref_c)) <= 1e-14 * np.max(np.abs(ref_c))


def test_form_terms_and_cumulants_from_the_dense_registry_slice_match_scipy():
    """The exact law reads a form's registry columns as a slice of the dense range
    (``affine_law._terms_at``): its terms are those of a lookup by id (phantoms and zero
    coefficients dropped), and the law's cumulants are the scipy laws' own, term by term."""
    from sls_uq_monitor.core import affine_law
    from sls_uq_monitor.core.sources import REGISTRY
    dists = [stats.uniform(-1.0, 2.0), stats.laplace(0.3, 0.7), stats.norm(0.0, 0.4), stats.t(6, 0, 0.5)]
    coefs = [0.8, -0.5, 0.3, 0.6]
    v = 1.25
    for d, a in zip(dists, coefs):
        v = v + a * uq.source(d)
    v = np.clip(v, -50.0, 50.0)     # a clip far from the mass: a phantom error source joins the form
    c, a, o = v.form()
    assert REGISTRY.var[o + np.flatnonzero(a)].min() == 0.0     # the phantom is in the form
    ids_ref = o + np.flatnonzero(a)
    ids_ref = ids_ref[REGISTRY.var[ids_ref] > 0]
    c2, ids, coef = affine_law.terms(v)
    assert c2 == c and np.array_equal(ids, ids_ref) and np.array_equal(coef, a[ids_ref - o])
    k = [1.25 + sum(a * d.mean() for d, a in zip(dists, coefs)),
         sum(a ** 2 * d.var() for d, a in zip(dists, coefs)),
         sum(a ** 3 * d.stats("s") * d.var() ** 1.5 for d, a in zip(dists, coefs)),
         sum(a ** 4 * d.stats("k") * d.var() ** 2 for d, a in zip(dists, coefs))]
    got = affine_law.affine_distribution(v)     # the law of the form itself (not of the clip)
    m, var, skew, kurt = got.mean(), got.var(), got.skewness(), got.kurtosis()
    assert m == pytest.approx(k[0], rel=1e-12, abs=1e-12) and var == pytest.approx(k[1], rel=1e-12)
    assert skew == pytest.approx(k[2] / k[1] ** 1.5, rel=1e-9, abs=1e-12)
    assert kurt == pytest.approx(3.0 + k[3] / k[1] ** 2, rel=1e-9)
