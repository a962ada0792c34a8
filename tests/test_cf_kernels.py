"""The compiled kernels of the exact method (``core.cf_kernels``) against independent references:
the characteristic function of an affine form over every source kind (closed forms, cf tables
with their sign/conjugation rule and what happens beyond a table's end) against the product of
each scipy distribution's own cf written out here, the cf bound against |phi|, and the COS
result's quantile against an analytic distribution."""
import math

import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import core as uq
from sls_uq_monitor.core import affine_law


def _raw_cf(dist, t):
    """phi_X(t) of a frozen scipy distribution X, from its textbook closed form."""
    name = dist.dist.name
    args, loc, scale = dist.dist._parse_args(*dist.args, **dist.kwds)
    if name == "norm":
        return np.exp(1j * loc * t - 0.5 * (scale * t) ** 2)
    if name == "uniform":
        return np.exp(1j * t * (loc + scale / 2)) * np.sinc(t * scale / 2 / math.pi)
    if name == "laplace":
        return np.exp(1j * loc * t) / (1 + (scale * t) ** 2)
    if name == "gamma":
        return np.exp(1j * loc * t) * (1 - 1j * scale * t) ** (-args[0])
    if name == "logistic":
        x = math.pi * scale * t
        with np.errstate(invalid="ignore", over="ignore"):
            r = np.where(x == 0, 1.0, x / np.sinh(np.where(x == 0, 1.0, x)))
        return np.exp(1j * loc * t) * r
    raise AssertionError(name)


#: (distribution, coefficients): every kind the cf kernels treat differently; the gamma is
#: asymmetric (its cf is complex: the conjugation rule matters) and reaches beyond its table's
#: end (s_max = 32, direct closed form there); the logistic's table ends where |phi| < 1e-15
#: (0 beyond)
_TERMS = [
    (stats.norm(0.1, 0.3), [0.7, -0.2]),
    (stats.uniform(-1.0, 2.0), [1.1, -0.9, 0.004, -0.003, 0.02]),
    (stats.laplace(0.2, 0.4), [0.8, -0.05]),
    (stats.gamma(3.0, loc=-1.0, scale=0.5), [2.0, -1.5, 0.03, -0.01]),
    (stats.logistic(0.0, 0.3), [2.0, -0.4, 0.02]),
]


def _form():
    v = 0.25
    ref_terms = []
    for dist, coefs in _TERMS:
        for k in coefs:
            v = v + k * uq.source(dist)
            ref_terms.append((dist, k))
    return v, ref_terms


def _reference(ref_terms, t):
    out = np.exp(1j * 0.25 * t)
    for dist, k in ref_terms:
        out = out * _raw_cf(dist, k * t)
    return out


def test_affine_form_cf_matches_the_product_of_the_sources_own_cfs():
    v, ref_terms = _form()
    c, ids, coef = affine_law.terms(v)
    cf = affine_law._CharFunction(c, ids, coef)
    for tab, a, _, _ in cf.groups:      # both tables' ends are reached (gamma: direct, logistic: 0)
        assert float(np.max(np.abs(a))) * 40.0 > tab.s_max
    assert sorted(tab.direct is None for tab, _, _, _ in cf.groups) == [False, True]
    t = np.concatenate((np.linspace(-40.0, 40.0, 801), [0.0, 1e-9, -1e-9]))
    ref = _reference(ref_terms, t)
    tol = cf.table_error + 1e-12
    for part in (t, t[t > 0], t[np.abs(t) < 2.0], t[:7]):     # the series' split depends on max |t|
        got = cf(part)
        assert np.max(np.abs(got - _reference(ref_terms, part))) <= tol
    # phi(-t) = conj phi(t) exactly (the same operations on conjugates), phi(0) = 1
    ts = np.linspace(0.0, 40.0, 401)
    got = cf(np.concatenate((-ts, ts)))
    assert np.array_equal(got[:401], np.conj(got[401:]))
    assert got[0] == 1.0
    assert np.max(np.abs(ref)) > 0.99 and cf.table_error < 1e-8     # neither check is vacuous
    # the shape of t is kept
    assert cf(t[:10].reshape(2, 5)).shape == (2, 5)


def test_cf_bound_is_above_the_cf_and_non_increasing():
    v, ref_terms = _form()
    c, ids, coef = affine_law.terms(v)
    cf = affine_law._CharFunction(c, ids, coef)
    t = np.linspace(0.01, 60.0, 3000)
    b = cf.bound(t)
    ref = np.abs(_reference(ref_terms, t))
    assert np.all(b >= ref * (1 - 1e-9))
    assert np.all(np.diff(b) <= 0.0)
    assert b[0] > 0.9 and b[-1] < 1e-3           # tight enough to cut the series
    assert float(cf.bound(1.0)) == pytest.approx(float(cf.bound(np.array([1.0]))[0]), rel=0, abs=0)


@pytest.mark.parametrize("tolerance", [1e-6, 1e-10])
def test_cos_quantile_matches_the_triangular_sum_of_two_uniforms(tolerance):
    """U1 + U2 (U[0, 1]) is triangular on [0, 2]: its quantile in closed form."""
    v = uq.source(stats.uniform(0, 1)) + uq.source(stats.uniform(0, 1))
    d = affine_law.affine_distribution(v, tolerance)
    q = np.array([0.0, 1e-6, 0.01, 0.1, 0.3, 0.5, 0.7, 0.9, 0.99, 1.0 - 1e-6, 1.0])
    exact = stats.triang(0.5, 0, 2).ppf(q)
    got = d.quantile(q)
    assert got.shape == q.shape
    # the quantile error is the cdf error over the density (which vanishes at 0 and 2)
    assert np.max(np.abs(got - exact)[2:-2]) <= 50 * tolerance
    assert np.all(np.diff(got) >= 0)
    # the inversion of the tabulated cdf itself: cdf(quantile(q)) = q
    assert np.max(np.abs(d.cdf(got[1:-1]) - q[1:-1])) <= 1e-12
    assert d.quantile(0.3) == got[4] and np.ndim(d.quantile(0.3)) == 0
    assert d.quantile(q.reshape(1, -1)).shape == (1, q.size)


def test_cos_table_is_the_cosine_series_and_its_integral():
    """The COS table (``cf_kernels.cos_table_input`` / ``cos_table_output`` around one real FFT)
    against the series written out term by term: density f(x) = F_0 / 2 + sum_k F_k cos(k pi u),
    cdf F(x) = F_0 (x - a) / 2 + sum_k F_k L sin(k pi u) / (k pi) (u = (x - a) / L), clamped to
    [0, 1] and made non-decreasing; a uniform + Laplace sum (an asymmetric law: both the cosine
    and the sine parts matter)."""
    v = 0.7 * uq.source(stats.uniform(-1.0, 2.0)) + uq.source(stats.laplace(0.2, 0.3)) \
        + 0.4 * uq.source(stats.gamma(3.0))
    d = affine_law.affine_distribution(v, 1e-8)
    x, F, f, _, h = d._table()
    a, b, Fk = d.a, d.b, d.Fk
    L = b - a
    assert x.size >= 4 * Fk.size and x[0] == a and x[-1] == b and h == pytest.approx(L / (x.size - 1))
    u = (x - a) / L
    k = np.arange(1, Fk.size)
    dens = 0.5 * Fk[0] + np.cos(np.pi * np.outer(u, k)) @ Fk[1:]
    cdf = 0.5 * Fk[0] * (x - a) + np.sin(np.pi * np.outer(u, k)) @ (Fk[1:] * L / (k * np.pi))
    cdf[0], cdf[-1] = 0.0, 1.0
    cdf = np.maximum.accumulate(np.clip(cdf, 0.0, 1.0))
    assert np.max(np.abs(f - dens)) <= 1e-12 * np.max(np.abs(dens))
    assert np.max(np.abs(F - cdf)) <= 1e-13
    assert np.all(np.diff(F) >= 0) and F[0] == 0.0 and F[-1] == 1.0
    # and the law it tabulates is the form's: mean and variance of the density on the grid
    w = f * h
    w[[0, -1]] *= 0.5
    assert float(w @ x) == pytest.approx(v.mean(), abs=1e-7)
    assert float(w @ (x - v.mean()) ** 2) == pytest.approx(v.var(), rel=1e-6)


@pytest.mark.parametrize("k3", [0.0, 0.37])
def test_split_tail_window_matches_the_gaussian_tail_moments_with_edgeworth_terms(k3):
    """``cf_kernels.split_tail_window`` (the clip split's window sums, ``clip._split_tail``)
    against the formulas written out with scipy: E (m + sZ)_+ = s phi(m/s) + m Phi(m/s),
    E (m + sZ)_+^2 = (m^2 + s^2) Phi + m s phi, plus the Edgeworth corrections in m (derivatives
    of those: d/dm f_n = n f_{n-1}), summed against the node weights; and the uncorrected f1
    against a quadrature of (m + sZ)_+ itself."""
    from scipy import special
    from sls_uq_monitor.core import cf_kernels
    rng = np.random.default_rng(5)
    n = 300
    y = np.sort(rng.normal(0.0, 1.0, n))
    w = rng.uniform(0.5, 1.5, n)
    w /= w.sum()
    xw = y * w
    t, s, k4 = 0.4, 0.3, -0.05
    c3, c4, c33 = k3 / 6.0, k4 / 24.0, k3 * k3 / 72.0
    e1 = np.array((-c3 / s ** 2, c4 / s ** 3, c33 / s ** 5))
    e2 = np.array((2.0 * c3 / s, -2.0 * c4 / s ** 2, -2.0 * c33 / s ** 4))
    i0, i1 = 40, 260
    got = cf_kernels.split_tail_window(w, xw, y, i0, i1, t, s, e1, e2)
    m = y[i0:i1] - t
    z = m / s
    ph, q = stats.norm.pdf(z), special.ndtr(z)
    f1 = s * ph + m * q
    f2 = (m * m + s * s) * q + m * s * ph
    # Edgeworth: -k3/6 f1''' + k4/24 f1'''' + k3^2/72 f1^(6) with f1' = Phi, f1'' = phi / s, ...
    he = lambda k: special.eval_hermitenorm(k, z)  # noqa: E731
    corr1 = ph * (-c3 / s ** 2 * he(1) + c4 / s ** 3 * he(2) + c33 / s ** 5 * he(4))
    corr2 = ph * (2 * c3 / s * he(0) - 2 * c4 / s ** 2 * he(1) - 2 * c33 / s ** 4 * he(3))
    ref = ((f1 + corr1) @ w[i0:i1], (f2 + corr2) @ w[i0:i1], (f1 + corr1) @ xw[i0:i1], np.abs(corr1) @ w[i0:i1])
    assert np.allclose(got, ref, rtol=1e-13, atol=1e-16)
    # the Gaussian part itself: E (m + sZ)_+ by the trapezoid rule on a fine grid in z
    zg = np.linspace(-10.0, 10.0, 40001)
    wg = stats.norm.pdf(zg) * (zg[1] - zg[0])
    direct = np.maximum(m[:, None] + s * zg[None, :], 0.0) @ wg
    assert np.max(np.abs(direct - f1)) <= 1e-8


def test_laplace_terms_log_magnitude_through_the_overflow_guard():
    """The Laplace factors of ``cf_kernels.closed_phi`` (prod_j 1 / (1 + a_j^2 t^2 / 2), summed
    as log1p of a running product that is moved into the log before it overflows) against
    -sum_j log1p(a_j^2 t^2 / 2) by math.fsum, at frequencies where that product passes 1e250
    (the guard) and where it stays small."""
    from sls_uq_monitor.core import cf_kernels
    rng = np.random.default_rng(9)
    lap = rng.uniform(0.5, 1.5, 300) * rng.choice([-1.0, 1.0], 300)
    t = np.array([0.0, 1e-3, 0.3, 1.0, 2.5, 3.0, 3.5])    # (1 + y)^300 ~ 1e30 .. 1e280
    phi = cf_kernels.closed_phi(t, 0.0, 0.0, np.zeros(0), affine_law._SERIES_C, np.zeros(0), lap, 0.0)
    ref = np.array([-math.fsum(math.log1p(0.5 * (a * tk) ** 2) for a in lap) for tk in t])
    assert ref[-1] < -250 * math.log(10) < ref[2]          # both regimes are exercised
    assert np.all(phi.imag == 0.0) and phi[0] == 1.0
    got = np.log(phi.real[1:])
    assert np.allclose(got, ref[1:], rtol=1e-13, atol=1e-15)   # (log of phi ~ 1: absolute)


def test_compiled_sum_is_numpys_sum_bit_for_bit():
    """``cf_kernels.np_sum`` (numpy's pairwise order, compiled: the COS loop's truncation estimate
    decides the term count, so it must keep numpy's bits) against np.sum itself: every size up to
    300 (the 8-accumulator leaves and their remainders) and sizes around the splits above 128."""
    from sls_uq_monitor.core import cf_kernels
    rng = np.random.default_rng(7)
    sizes = list(range(301)) + [383, 384, 385, 511, 512, 513, 1000, 4095, 4096, 8193, 40000]
    for n in sizes:
        a = rng.standard_normal(n) * 10.0 ** rng.uniform(-6, 6, n)   # wide magnitudes: order matters
        assert cf_kernels.np_sum(a) == np.sum(a), n
    # a different order does give other bits on such data (the check can fail)
    a = rng.standard_normal(1000) * 10.0 ** rng.uniform(-6, 6, 1000)
    assert any(math.fsum(a[:m]) != np.sum(a[:m]) or sum(a[:m].tolist()) != np.sum(a[:m]) for m in range(200, 1000, 50))
