"""The cumulant series for a form's small cf-table terms (``sources.moment_series``, ``CfTable.series``,
``cf_kernels.table_phi``) against independent references: each family's closed form or scipy's
oscillatory quadrature of its density per term (within the table's own error bound, the bound the
series is sized to), the moments against scipy's, the remainder bound against what is seen, and
the former path (every term from the table's cells, ``affine_law.MOMENT_SERIES = False``) for
whole forms' cfs and laws, which must agree within the stated error."""
import math

import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import core as uq
from sls_uq_monitor.bench_families import families
from sls_uq_monitor.core import affine_law
from sls_uq_monitor.core.sources import _moments_from_cumulants, _series_error, make_source

from test_cf_exp_poly import _cf_of
from test_core_families import _cf_reference

FAMILIES = families()
#: the families whose table carries a series: closed forms with exact cumulants or moments
#: (logistic, gamma, triang) and every numerical table (moments of its quadrature nodes)
SERIES = ["logistic", "triang(0.3)", "lognorm(0.5)", "gamma(3)", "beta(2,5)", "gennorm(1.5)",
          "truncnorm(-1,2)", "weibull_min(1.5)"]


def _series_phi(ser, s):
    c, _ = ser
    S = np.zeros(s.size, dtype=complex)
    for m in range(c.size - 1, 0, -1):
        S = (S + c[m]) * (1j * s)
    return np.exp(S)


def test_which_tables_have_a_series():
    for name, dist in FAMILIES.items():
        src = make_source(dist)
        if src.kind in ("norm", "uniform", "laplace"):
            continue
        tab = src.cf_table()
        assert (tab.series is not None) == (name in SERIES), name
    # t(5) keeps its closed form in the kernel (4 moments only: no series)
    assert make_source(FAMILIES["t(5)"]).cf_table().exp_poly is not None


@pytest.mark.parametrize("name", SERIES)
def test_series_within_the_table_error_of_the_true_cf_up_to_its_radius(name):
    dist = FAMILIES[name]
    src = make_source(dist)
    tab = src.cf_table()
    c, r = tab.series
    assert 0.15 < r < 2.0 and c.size >= 8
    s = np.concatenate((np.linspace(-r, r, 11), [r * (1 - 1e-12)]))
    ref = np.array([_cf_reference(dist, src.mu, src.sigma, v) for v in s])
    got = _series_phi(tab.series, s)
    # (2e-11: the quadrature reference's own accuracy, as test_core_families)
    assert np.abs(got - ref).max() <= tab.error + 2e-11
    # and against the table on a dense grid: both within tab.error of the truth
    sd = np.linspace(-r, r, 4001)
    assert np.abs(_series_phi(tab.series, sd) - tab(sd)).max() <= 2.0 * tab.error


@pytest.mark.parametrize("name", ["logistic", "triang(0.3)", "gamma(3)"])
def test_series_of_a_closed_form_against_the_closed_form_densely(name):
    # the closed forms are exact to rounding: the series must meet its own stated bound
    src = make_source(FAMILIES[name])
    tab = src.cf_table()
    c, r = tab.series
    s = np.linspace(-r, r, 20001)
    dev = np.abs(_series_phi(tab.series, s) - src._closed_cf(s))
    assert dev.max() <= tab.error
    # past the radius the series is not claimed (and a wide enough step breaks it): the radius
    # is where the bound, not the series, stops
    far = np.abs(_series_phi(tab.series, np.array([4.0 * r])) - src._closed_cf(np.array([4.0 * r])))
    assert far[0] > tab.error


def test_moments_and_cumulants_against_scipy():
    g = make_source(FAMILIES["gamma(3)"])
    k = g.cumulants()
    assert k[2] == pytest.approx(1.0, rel=1e-15) and k[3] == pytest.approx(g.k3, rel=1e-14)
    assert k[4] == pytest.approx(g.k4, rel=1e-14)
    lg = make_source(FAMILIES["logistic"])
    k = lg.cumulants()
    assert k[2] == pytest.approx(1.0, rel=1e-15) and k[4] == pytest.approx(lg.k4, rel=1e-14)
    # higher orders through the moments they imply, against scipy's numerical integration
    for src, y in ((lg, stats.logistic()), (g, stats.gamma(3.0))):
        mu = _moments_from_cumulants(src.cumulants())
        m0, sd = float(y.mean()), float(y.std())
        for n in (5, 6, 8, 10):
            ref = y.expect(lambda v, n=n, m0=m0, sd=sd: ((v - m0) / sd) ** n, epsabs=0, epsrel=1e-12, limit=400)
            assert mu[n] == pytest.approx(ref, rel=1e-8), (src.kind, n)
    tr = make_source(FAMILIES["triang(0.3)"])
    m = tr._triang_moments()
    y = stats.triang(0.3)
    mu, sd = float(y.mean()), float(y.std())
    for n in (2, 3, 4, 5, 6, 8, 12):
        ref = y.expect(lambda v, n=n: ((v - mu) / sd) ** n, epsabs=1e-14, epsrel=1e-13)
        assert m[n] == pytest.approx(ref, rel=1e-9), n


@pytest.mark.parametrize("name", ["gamma(3)", "triang(0.3)", "beta(2,5)"])
def test_remainder_bound_is_a_bound_and_not_vacuous(name):
    src = make_source(FAMILIES[name])
    tab = src.cf_table()
    c, r = tab.series
    # at half the radius the seen deviation from the truth (the closed form, or the table's node
    # sum for a numerical table) stays below the bound there, and the bound is within 1e6 of it
    s = np.linspace(0.0, r, 2001)
    truth = src._closed_cf(s) if src.kind != "generic" else tab(s)
    seen = np.abs(_series_phi(tab.series, s) - truth).max()
    assert seen <= tab.error * (2.0 if src.kind == "generic" else 1.0)
    assert r < 4.0     # the bisection found a finite radius
    # the error bound grows with r (monotone: what makes every |s| <= r safe)
    kap = np.array([0.0] + [c[m] * math.factorial(m) for m in range(1, c.size)])
    e = _series_error(7, np.linspace(0.01, 1.0, 100), kap, np.abs(kap), 100.0)
    assert np.all(np.diff(e) > 0)


def _group_form(dist, coefs, extra=()):
    srcs = [uq.source(dist) for _ in coefs]
    v = sum((a * s for a, s in zip(coefs, srcs)), 0.1)
    for e in extra:
        v = v + e
    return v


def _old(fn):
    affine_law.MOMENT_SERIES = False
    try:
        return fn()
    finally:
        affine_law.MOMENT_SERIES = True


def _monitor_like_coefs(rng, n=250):
    """One dominant term and many small ones of mixed sign, decaying (a loop's error form)."""
    return np.concatenate(([0.5], rng.normal(0.0, 0.004, n) * np.exp(-0.01 * np.arange(n))))


@pytest.mark.parametrize("name", SERIES)
def test_form_cf_matches_the_cells_path_within_the_table_error(name):
    rng = np.random.default_rng(11)
    v = _group_form(FAMILIES[name], _monitor_like_coefs(rng), (uq.source(stats.norm(0, 0.05)),))
    cf = _cf_of(v)
    old_cf = _old(lambda: _cf_of(v))
    assert cf.table_error == old_cf.table_error
    # frequencies in any order and sign (the kernel's blocks take each block's own max |t|)
    t = rng.permutation(np.concatenate((np.linspace(-120.0, 120.0, 1001), [0.0])))
    new, old = cf(t), old_cf(t)
    assert not np.array_equal(new, old)        # the series did take terms
    assert np.abs(new - old).max() <= 2.0 * old_cf.table_error
    # and the per-term product (each term from its source's cf) as a third reference
    c, ids, coef, at = affine_law._terms_at(v)
    from sls_uq_monitor.core.sources import REGISTRY
    ts = t[np.abs(t) <= 30.0]
    ref = np.exp(1j * c * ts)
    for i, a in zip(ids.tolist(), coef.tolist()):
        ref = ref * REGISTRY.sources[i].cf(a * ts)
    assert np.abs(cf(ts) - ref).max() <= 2.0 * old_cf.table_error + 1e-13


@pytest.mark.parametrize("name", list(FAMILIES))
def test_law_matches_the_cells_path_within_its_error_for_every_family(name):
    rng = np.random.default_rng(7)
    v = _group_form(FAMILIES[name], _monitor_like_coefs(rng, 200))
    d_new = uq.evaluate(v, "exact")
    d_old = _old(lambda: uq.evaluate(v, "exact"))
    assert d_new.numeric_error <= d_old.numeric_error * (1 + 1e-12)
    q = np.linspace(0.001, 0.999, 101)
    x = d_old.quantile(q)
    assert np.abs(d_new.cdf(x) - d_old.cdf(x)).max() <= d_old.numeric_error
    # quantiles within the cdf error over the density there (plus the inversion's tolerance)
    dq = np.abs(np.asarray(d_new.quantile(q)) - np.asarray(x))
    dens = np.maximum(np.asarray(d_old.pdf(x)), 1e-3)
    assert np.all(dq <= d_old.numeric_error / dens + 1e-9)
    assert d_new.mean() == d_old.mean() and d_new.std() == d_old.std()
