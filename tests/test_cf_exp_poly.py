"""The closed-form cf of a Student t of odd df in the form's kernel (``sources.ScipySource.exp_poly``,
``cf_kernels.exp_poly_phi``) against independent references: scipy's Bessel-K closed form of the
t's cf (the source's own ``_closed_cf``, ``special.kve``) per term, and the former path (the
source's interpolated cf table), which it must match within that table's stated error bound."""
import math

import numpy as np
import pytest
from scipy import special, stats

from sls_uq_monitor import core as uq
from sls_uq_monitor.core import affine_law
from sls_uq_monitor.core.sources import make_source


def _bessel_cf(nu, x):
    """phi of a standard t(nu) at x = sqrt(nu) |u| (Hurst 1995), written out with scipy's kve."""
    x = np.maximum(np.abs(np.asarray(x, dtype=float)), 1e-300)
    lg = (np.log(special.kve(0.5 * nu, x)) - x + 0.5 * nu * np.log(x) - special.gammaln(0.5 * nu)
          - (0.5 * nu - 1.0) * math.log(2.0))
    return np.where(x < 1e-12, 1.0, np.exp(lg))


@pytest.mark.parametrize("nu", [3, 5, 7, 9, 41])
def test_exp_poly_is_the_bessel_closed_form(nu):
    src = make_source(stats.t(nu, 0.2, 0.7))
    beta, p = src.exp_poly()
    assert beta == pytest.approx(math.sqrt(nu - 2.0), rel=1e-15)   # sqrt(nu) scale / sigma
    s = np.linspace(0.0, 40.0, 4001)
    x = beta * s
    mine = np.exp(-x) * np.polyval(p[::-1], x)
    ref = _bessel_cf(nu, math.sqrt(nu) * s * src._scale / src.sigma)
    np.testing.assert_allclose(mine, ref, rtol=2e-13, atol=1e-300)
    np.testing.assert_allclose(mine, src._closed_cf(s).real, rtol=2e-13, atol=1e-300)


def test_exp_poly_only_where_the_closed_form_holds():
    for d in (stats.t(4, 0, 1), stats.t(5.5, 0, 1), stats.t(43, 0, 1), stats.logistic(0, 1), stats.norm()):
        assert make_source(d).exp_poly() is None
        if d.dist.name not in ("norm",):
            assert make_source(d).cf_table().exp_poly is None
    assert make_source(stats.t(5, 1.0, 2.0)).cf_table().exp_poly is not None


def _form(nu, coefs, extra=()):
    """An affine form of t(nu) sources (one shared group) with the given coefficients, plus
    optional other terms."""
    sources = [uq.source(stats.t(nu, 0.0, 0.5)) for _ in coefs]
    v = sum((a * s for a, s in zip(coefs, sources)), 0.3)
    for e in extra:
        v = v + e
    return v


def _cf_of(v):
    c, ids, coef, at = affine_law._terms_at(v)
    return affine_law._CharFunction(c, ids, coef, None, at)


@pytest.mark.parametrize("nu", [5, 7])
def test_form_phi_matches_the_product_of_closed_forms_and_the_former_table_within_its_bound(nu):
    rng = np.random.default_rng(3)
    coefs = rng.normal(0.0, 0.3, 150) * np.exp(-0.03 * np.arange(150))   # signs mixed, decaying
    extra = (uq.source(stats.norm(0, 0.2)), uq.source(stats.uniform(-0.1, 0.2)))
    v = _form(nu, coefs, extra)
    cf = _cf_of(v)
    tab = cf.groups[0][0]
    assert tab.exp_poly is not None and len(cf.groups) == 1
    t = np.linspace(-25.0, 25.0, 1201)
    new = cf(t)
    # reference: e^{ict} times each term's own closed form (scipy's Bessel form), in numpy
    c, ids, coef, at = affine_law._terms_at(v)
    ref = np.exp(1j * c * t)
    for i, a in zip(ids.tolist(), coef.tolist()):
        ref = ref * _term_cf(i, a, t)
    np.testing.assert_allclose(new, ref, rtol=0, atol=1e-13)
    # the former path: the same form from the interpolated table, within its stated bound
    tab.exp_poly, saved = None, tab.exp_poly
    try:
        old_cf = _cf_of(v)
        old = old_cf(t)
    finally:
        tab.exp_poly = saved
    assert np.abs(old - new).max() <= old_cf.table_error
    assert cf.table_error < old_cf.table_error / 1000      # rounding only, no interpolation bound


def _term_cf(i, a, t):
    from sls_uq_monitor.core.sources import REGISTRY
    src = REGISTRY.sources[i]
    if src.kind == "t":
        return src._closed_cf(a * t)      # scipy's Bessel-K form, not the table, not exp_poly
    return src.cf(a * t)


def test_form_phi_far_tail_underflows_cleanly():
    # many large terms far out: the polynomial product overflows 1e250 and is moved into a log
    coefs = np.full(300, 1.0)
    v = _form(5, coefs)
    cf = _cf_of(v)
    t = np.array([0.0, 0.01, 0.5, 3.0, 50.0, 400.0])
    out = cf(t)
    assert np.all(np.isfinite(out))
    beta, p = cf.groups[0][0].exp_poly
    c, ids, coef, at = affine_law._terms_at(v)
    a = float(coef[0])
    x = beta * a * np.abs(t)
    log_ref = 300 * (-x + np.log(np.polyval(p[::-1], x)))
    with np.errstate(divide="ignore"):
        log_new = np.log(np.abs(out))
    small = log_ref > -700
    np.testing.assert_allclose(log_new[small], log_ref[small], rtol=1e-12, atol=1e-12)
    assert np.all(out[~small] == 0.0)


def test_law_of_a_t_form_agrees_with_the_former_table_path_within_its_error():
    rng = np.random.default_rng(5)
    coefs = rng.normal(0.0, 0.2, 120)
    v = _form(5, coefs, (uq.source(stats.norm(0, 0.1)),))
    d_new = uq.evaluate(v, "exact")
    tab = _cf_of(v).groups[0][0]
    tab.exp_poly, saved = None, tab.exp_poly
    try:
        d_old = uq.evaluate(v, "exact")
    finally:
        tab.exp_poly = saved
    x = np.linspace(d_new.quantile(0.001), d_new.quantile(0.999), 101)
    assert np.abs(d_new.cdf(x) - d_old.cdf(x)).max() <= d_old.numeric_error
    assert d_new.numeric_error < d_old.numeric_error
    # the moments come from the cumulants: the same bits
    assert d_new.mean() == d_old.mean() and d_new.std() == d_old.std()


@pytest.mark.parametrize("nu", [3, 5, 41])
def test_source_cf_of_an_odd_df_t_is_the_closed_form(nu):
    # Source.cf gives what the forms' kernel uses (not the table's interpolation), and a t of
    # even df keeps its table
    src = make_source(stats.t(nu, 0.2, 0.4))
    t = np.concatenate((np.linspace(-30.0, 30.0, 601), [0.0, 1e-9, 800.0]))
    np.testing.assert_allclose(src.cf(t), src._closed_cf(t), rtol=0, atol=1e-13)
    assert src.cf(np.array([0.0]))[0] == 1.0 and src.cf(np.array([800.0]))[0] == 0.0
    even = make_source(stats.t(4, 0.0, 0.4))
    assert even.cf_table().exp_poly is None
    np.testing.assert_array_equal(even.cf(t), even.cf_table()(t))
