"""The compiled COS law of Gaussian + uniform forms (``cf_kernels.cos_law_closed``) against the
Python loop of ``affine_law._cos`` (``COMPILED_LOOP = False``): every CosDist field bit for bit;
the compiled interval (``cf_kernels.cos_interval``, now used by both) against the former Python
statements."""
import math

import numpy as np
import pytest
from scipy import stats

from conftest import count_calls
from sls_uq_monitor import core as uq
from sls_uq_monitor.core import affine_law
from sls_uq_monitor.core import cf_kernels as ck
from sls_uq_monitor.core.cos import CosDist


def _both(c, ids, coef, tol):
    """(compiled, Python) laws of one form."""
    assert affine_law.COMPILED_LOOP
    new = affine_law._affine_dist(c, ids, coef, tol)
    affine_law.COMPILED_LOOP = False
    try:
        old = affine_law._affine_dist(c, ids, coef, tol)
    finally:
        affine_law.COMPILED_LOOP = True
    return new, old


def _assert_same(new, old):
    assert type(new) is type(old) is CosDist
    assert new.a == old.a and new.b == old.b
    assert new.Fk.size == old.Fk.size
    assert np.array_equal(new.Fk, old.Fk)
    assert new.numeric_error == old.numeric_error
    assert new.details == old.details
    assert new._mom == old._mom
    x = np.linspace(new.a, new.b, 33)
    assert np.array_equal(new.cdf(x), old.cdf(x))


@pytest.fixture(scope="module")
def pools():
    return _pools()


def _pools():
    """Registry ids of 600 uniform and 600 Gaussian sources (mixed locations and scales)."""
    rng = np.random.default_rng(7)
    ids = {}
    for name, make in (("u", lambda lo, s: stats.uniform(lo, s)), ("g", lambda lo, s: stats.norm(lo, s))):
        got = []
        for lo, s in zip(rng.normal(size=600), np.exp(rng.uniform(-3, 2, 600))):
            _, i, _ = affine_law.terms(uq.source(make(float(lo), float(s))))
            got.append(int(i[0]))
        ids[name] = np.array(got)
    return ids


def _form(rng, pools, n_u, n_g, scale_u=None, scale_g=None):
    iu = rng.choice(pools["u"], n_u, replace=False)
    ig = rng.choice(pools["g"], n_g, replace=False)
    cu = rng.choice([-1, 1], n_u) * (np.exp(rng.uniform(-8, 1, n_u)) if scale_u is None else scale_u)
    cg = rng.choice([-1, 1], n_g) * (np.exp(rng.uniform(-8, 1, n_g)) if scale_g is None else scale_g)
    ids = np.concatenate((iu, ig))
    coef = np.concatenate((cu, cg)).astype(float)
    order = rng.permutation(ids.size)
    return float(rng.normal() * 3), ids[order], coef[order]


def test_np_abs_is_numpys_complex_absolute():
    """|phi| decides K and the trimmed Fk: the compiled one must be numpy's (not libm's hypot)."""
    rng = np.random.default_rng(3)
    n = 200000
    z = (rng.normal(size=n) * np.exp(rng.uniform(-40, 5, n))
         + 1j * rng.normal(size=n) * np.exp(rng.uniform(-40, 5, n)))
    z = np.concatenate((z, np.exp(1j * rng.uniform(-9, 9, n)) * np.exp(rng.uniform(-700, 0, n)),
                        rng.normal(size=1000) + 0j, 1j * rng.normal(size=1000),
                        [0j, complex(0.0, -0.0), complex(math.inf, math.nan), complex(math.nan, 1.0),
                         complex(1e300, 1e300), complex(5e-324, 5e-324)]))
    got = ck.abs_values(z)
    ref = np.abs(z)
    assert np.array_equal(got, ref, equal_nan=True)
    # (libm's hypot differs from numpy's on part of these: the comparison can fail)
    hyp = np.array([math.hypot(v.real, v.imag) for v in z[:20000].tolist()])
    assert np.count_nonzero(hyp != ref[:20000]) > 0


@pytest.mark.parametrize("seed", range(8))
def test_random_gaussian_uniform_forms_bit_for_bit(pools, seed):
    rng = np.random.default_rng(100 + seed)
    sizes = [(1, 1), (2, 0), (3, 1), (1, 5), (20, 20), (200, 200), (600, 0), (300, 300),
             (5, 595), (int(rng.integers(1, 600)), int(rng.integers(0, 600)))]
    for n_u, n_g in sizes:
        for tol in (1e-6, 1e-7, 1e-10):
            c, ids, coef = _form(rng, pools, n_u, n_g)
            new, old = _both(c, ids, coef, tol)
            _assert_same(new, old)


def test_near_degenerate_forms_bit_for_bit(pools):
    rng = np.random.default_rng(11)
    cases = []
    # one dominant uniform plus a narrow rest (the loop's error), with and without Gaussian terms
    for n_rest, n_g in ((400, 2), (50, 0), (1, 0), (1, 1), (0, 3), (0, 400)):
        c, ids, coef = _form(rng, pools, 1 + n_rest, n_g, scale_u=np.concatenate(
            ([1.0], rng.uniform(1e-4, 0.03, n_rest))), scale_g=rng.uniform(1e-3, 0.05, n_g))
        cases.append((c, ids, coef))
    # all tiny coefficients; two equal uniforms (a triangle: slow decay); a uniform and a tiny one
    cases.append(_form(rng, pools, 100, 100, scale_u=1e-9, scale_g=1e-10))
    cases.append(_form(rng, pools, 2, 0, scale_u=np.array([1.0, 1.0])))
    cases.append(_form(rng, pools, 2, 0, scale_u=np.array([1.0, 1e-7])))
    cases.append(_form(rng, pools, 1, 1, scale_u=np.array([1.0]), scale_g=np.array([1e-9])))
    k_max = 0
    for c, ids, coef in cases:
        for tol in (1e-6, 1e-7, 1e-10, 1e-12):
            new, old = _both(c, ids, coef, tol)
            _assert_same(new, old)
            k_max = max(k_max, new.details["cos_terms"])
    assert k_max == affine_law.K_MAX      # (some case runs the loop to its end)


def test_paper_loop_laws_bit_for_bit():
    """The paper's uniform loop's error and power laws (uniform, Gaussian residual and
    zero-variance terms) at several iterations, through evaluate."""
    from sls_uq_monitor import analysis
    res = analysis.propagate("paper-uniform", iterations=60, traced=False)
    for k in (1, 5, 20, 59):
        for uv in (res.values[0][k], res.values[1][k]):
            c, ids, coef = affine_law.terms(uv)
            new, old = _both(c, ids, coef, 1e-6)
            _assert_same(new, old)
            affine_law.COMPILED_LOOP = False
            try:
                d_old = uq.evaluate(uv, fallback=None)
            finally:
                affine_law.COMPILED_LOOP = True
            d_new = uq.evaluate(uv, fallback=None)
            assert d_new.method == d_old.method
            assert d_new.error_estimate == d_old.error_estimate
            assert d_new.quantile(0.3) == d_old.quantile(0.3) and d_new.cdf(0.0) == d_old.cdf(0.0)


def test_other_kinds_leave_the_closed_law(pools, monkeypatch):
    """A Laplace or cf-table term: not the Gaussian + uniform law's one call (``cos_law_closed``;
    such a form's loop alone may be compiled: tests/test_cos_compiled_tables.py)."""
    lap = uq.source(stats.laplace(0, 0.3))
    t5 = uq.source(stats.t(5, 0, 0.3))
    u = uq.source(stats.uniform(-1, 2))
    calls = count_calls(monkeypatch, ck, "cos_law_closed")
    uq.evaluate(u + lap, "exact")
    uq.evaluate(u + t5, "exact")
    assert not calls
    uq.evaluate(u + uq.source(stats.norm(0, 0.3)), "exact")
    assert calls


def _half_width_reference(w, k2, L):
    best = L * math.sqrt(k2)
    whole, rest = 0.0, k2
    for r in w[:-4:-1].tolist():
        whole += r
        rest = max(rest - r * r / 3.0, 0.0)
        best = min(best, whole + L * math.sqrt(rest))
    return best


def _interval_reference(k1, k2, k4, tolerance, w, all_subgauss, slo, shi):
    """The Python statements ``_cos`` computed its interval with before ``cos_interval``."""
    sd = math.sqrt(k2)
    L = 10.0 if tolerance >= 1e-9 else 12.0
    half = L * math.sqrt(k2 + math.sqrt(abs(k4)))
    if all_subgauss:
        half = min(half, _half_width_reference(w, k2, L))
    a, b = k1 - half, k1 + half
    a, b = max(a, slo), min(b, shi)
    width = b - a
    target = tolerance * sd
    return a, b, width, target, 1e-5 * target / width


def test_cos_interval_is_the_former_python_statements():
    rng = np.random.default_rng(5)
    n_diff = 0
    for _ in range(3000):
        n = int(rng.integers(0, 8))
        w = np.sort(np.exp(rng.uniform(-6, 2, n)))
        k2 = float(w @ w / 3.0 + rng.choice([1e-12, 1.0]) * rng.exponential())
        k4 = float(-rng.exponential() * k2 * k2)
        tol = float(rng.choice([1e-6, 1e-7, 1e-10]))
        k1 = float(rng.normal())
        slo, shi = (-math.inf, math.inf) if rng.uniform() < 0.5 else (k1 - rng.exponential(), k1 + rng.exponential())
        sub = bool(rng.uniform() < 0.8)
        got = ck.cos_interval(k1, k2, k4, tol, w, sub, slo, shi)
        ref = _interval_reference(k1, k2, k4, tol, w, sub, slo, shi)
        assert got == ref
        assert affine_law._subgaussian_half_width(w, k2, 12.0) == _half_width_reference(w, k2, 12.0)
        n_diff += got[1] != k1 + 10.0 * math.sqrt(k2 + math.sqrt(abs(k4)))
    assert n_diff > 100      # (the sub-Gaussian width and the support cut are exercised)


def test_forms_whose_error_is_the_parseval_estimate(pools, monkeypatch):
    """Few uniform terms of spread widths: forms where the Parseval estimate on the computed |phi|
    (not the bound's tail) gives numeric_error, so |phi|'s bits and the doubling loop decide; the
    Python loop's estimates are recorded to check the comparison covers them."""
    seen = []
    orig = ck.parseval_half

    def record(mag, K):
        v = orig(mag, K)
        seen.append(v)
        return v
    monkeypatch.setattr(ck, "parseval_half", record)   # (the Python loop looks it up per call)
    rng = np.random.default_rng(21)
    n_parseval = 0
    for _ in range(150):
        c, ids, coef = _form(rng, pools, int(rng.integers(2, 9)), int(rng.integers(0, 2)))
        for tol in (1e-6, 1e-10):
            seen.clear()
            new, old = _both(c, ids, coef, tol)
            _assert_same(new, old)
            n_parseval += bool(seen) and (old.b - old.a) * math.sqrt(seen[-1]) == old.numeric_error
    assert n_parseval >= 10
