"""TTR and Monte Carlo methods, W1, dependence tracking and the closed loop (sls_uq_monitor.core)."""
import math

import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import core as uq


def test_ttr_variance_ratio_and_mean_for_a_gaussian():
    z = uq.source(stats.norm(1.0, 2.0))
    for N, ratio in ((8, 0.958), (32, 0.995)):
        d = uq.evaluate(z, method="ttr", size=N)
        assert d.size == N
        assert d.mean() == pytest.approx(1.0, abs=1e-9)
        assert d.var() / 4.0 == pytest.approx(ratio, abs=1.5e-3)


@pytest.mark.parametrize("N", [64, 128])
def test_ttr_quantisation_floor(N):
    z = uq.source(stats.norm(0, 1))
    d = uq.evaluate(z, method="ttr", size=N)
    w1 = uq.wasserstein(d, uq.evaluate(z))
    assert w1 == pytest.approx(1.25 / N, rel=0.15)


def test_ttr_uniform_atoms_are_cell_midpoints():
    u = uq.source(stats.uniform(0, 1))
    d = uq.evaluate(u, method="ttr", size=16)
    x, w = d.atoms()
    np.testing.assert_allclose(x, (np.arange(16) + 0.5) / 16, atol=1e-12)
    np.testing.assert_allclose(w, 1 / 16, atol=1e-12)


def test_ttr_independent_vs_tracked():
    x = uq.source(stats.norm(0, 1))
    d_ind = uq.evaluate(x - x, method="ttr", size=32)
    assert d_ind.var() == pytest.approx(2 * 0.995, rel=0.02)     # the paper's independence
    d_tr = uq.evaluate(x - x, method="ttr", size=32, ttr_mode="tracked")
    assert d_tr.var() == 0.0
    y = uq.source(stats.uniform(-1, 2))
    v = np.clip(2 * x + y, -1.0, 3.0)
    ref = uq.evaluate(v)
    for mode in ("independent", "tracked"):
        d = uq.evaluate(v, method="ttr", size=64, ttr_mode=mode)
        assert d.size == 64
        assert uq.wasserstein(d, ref) < 3 * 1.25 * ref.std() / 64 + 0.01
        assert d.cdf(-1.0) == pytest.approx(ref.cdf(-1.0), abs=0.02)


def test_mc_dependence_seed_and_chunks():
    x = uq.source(stats.norm(0, 1))
    y = uq.source(stats.uniform(-1, 2))
    assert uq.evaluate(x - x, method="mc", samples=1000).std() == 0.0
    a = uq.evaluate(x + y * x, method="mc", samples=50000, seed=9)
    b = uq.evaluate(x + y * x, method="mc", samples=50000, seed=9)
    np.testing.assert_array_equal(a.samples, b.samples)
    c = uq.evaluate(x + y * x, method="mc", samples=50000, seed=10)
    assert not np.array_equal(a.samples, c.samples)
    small = uq.evaluate(x + 2 * y, method="mc", samples=100_000, seed=1, chunk=4096)
    assert small.var() == pytest.approx(1 + 4 / 3, rel=0.02)
    assert a.error_estimate == pytest.approx(1.29 * a.std() / math.sqrt(50000))


def test_wasserstein_matches_scipy():
    rng = np.random.default_rng(0)
    s1 = rng.normal(size=3000)
    s2 = rng.uniform(-1, 2, size=2000)
    assert uq.wasserstein(s1, s2) == pytest.approx(stats.wasserstein_distance(s1, s2), rel=1e-12)
    x = uq.source(stats.norm(0, 1))
    t = uq.evaluate(x, method="ttr", size=16)
    ta, tw = t.atoms()
    assert uq.wasserstein(t, s1) == pytest.approx(stats.wasserstein_distance(ta, s1, tw), rel=1e-12)
    # continuous vs samples: against scipy with a 10^6-point quantile discretisation of N(0,1)
    q = stats.norm.ppf((np.arange(10 ** 6) + 0.5) / 10 ** 6)
    w_ref = stats.wasserstein_distance(q, s1)
    assert uq.wasserstein(uq.evaluate(x), s1) == pytest.approx(w_ref, abs=2e-5)
    # continuous vs continuous: shifted normals are their shift apart
    y = x + 0.3
    assert uq.wasserstein(uq.evaluate(x), uq.evaluate(y)) == pytest.approx(0.3, rel=1e-6)


def test_dependence_tracking_and_covariance():
    x = uq.source(stats.norm(1, 2))
    y = uq.source(stats.uniform(0, 3))
    assert (x - x).std() == 0.0
    assert uq.evaluate(x - x).std() == 0.0 and uq.evaluate(x - x).mean() == 0.0
    assert (x + x).coefficients() == (2 * x).coefficients()
    arr = uq.UncertainArray([x + y, x - y, 3 * x])
    cov = arr.cov()
    vx, vy = 4.0, 9 / 12
    np.testing.assert_allclose(cov, [[vx + vy, vx - vy, 3 * vx], [vx - vy, vx + vy, 3 * vx],
                                     [3 * vx, 3 * vx, 9 * vx]], rtol=1e-12)


def test_state_vector_arrays():
    x = uq.source(stats.norm(0, 1), shape=2)
    assert x.shape == (2,)
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    b = np.array([1.0, 2.0])
    for _ in range(5):
        x = A @ x + b
    assert isinstance(x, uq.UncertainArray) and x.shape == (2,)
    P = np.eye(2)
    for _ in range(5):
        P = A @ P @ A.T
    np.testing.assert_allclose(x.cov(), P, rtol=1e-12)
    e = x[0] - x[1]
    assert e.var() == pytest.approx(P[0, 0] + P[1, 1] - 2 * P[0, 1], rel=1e-12)
    y = np.clip(x, -1.0, 10.0) * 2.0 + np.exp(0.01 * x)
    assert y.shape == (2,)
    ds = uq.evaluate(x)
    assert ds.shape == (2,) and ds[1].std() == pytest.approx(math.sqrt(P[1, 1]))
    z = x @ np.array([1.0, -1.0])
    assert z.var() == pytest.approx(e.var(), rel=1e-12)


def _loop(noise, n):
    a, b, dt = 0.8825, 0.2929, 0.25
    x, integral, prev = 2.5, 0.0, None
    for _ in range(n):
        measured = x + 162.5 + uq.source(noise)
        error = 167.5 - measured
        integral = integral + error * dt
        derivative = 0.0 if prev is None else (error - prev) / dt
        u = 0.1 * error + 0.05 * integral + 5e-5 * derivative
        power = np.clip(u, 0.0, 2.3)
        integral = integral + (power - u) * (dt / (0.05 * dt))
        prev = error
        x = a * x + b * power
    return error, power


@pytest.mark.parametrize("noise", [stats.norm(0, 0.5), stats.uniform(-1.5, 3.0)])
def test_closed_loop_exact_vs_monte_carlo(noise):
    err, power = _loop(noise, 60)
    d = uq.evaluate(err)
    m = 200_000
    mc = uq.evaluate(err, method="mc", samples=m, seed=0)
    sd = d.std()
    assert d.error_estimate < 1e-5
    assert abs(d.mean() - mc.mean()) < 5 * sd / math.sqrt(m)
    assert uq.wasserstein(d, mc) < 4 * 1.29 * sd / math.sqrt(m)
    dp = uq.evaluate(power)
    mp = uq.evaluate(power, method="mc", samples=m, seed=0)
    assert dp.std() == pytest.approx(mp.std(), rel=0.01)
    assert power.std() == pytest.approx(dp.std(), rel=1e-6)
    # cheap per-iteration statistics
    mom = uq.moments([err, power, 1.0])
    assert mom[0, 1] == pytest.approx(sd) and mom[2, 1] == 0.0


def test_bool_and_comparisons_raise_with_advice():
    x = uq.source(stats.norm(0, 1))
    with pytest.raises(TypeError, match="np.clip"):
        bool(x)
    with pytest.raises(TypeError, match="np.clip"):
        if x > 0:
            pass
    with pytest.raises(TypeError):
        float(x)
    assert np.clip(x, -1, 1)._op == "clip"      # numpy 2 dispatches np.clip to the value
    assert np.maximum(x, 0.0)._op == "clip"
    assert np.maximum(0.0, x)._op == "clip"


def test_plain_numbers_mix_in():
    x = uq.source(stats.norm(0, 1))
    for v in (0.0 + x, x * 0.5, np.float64(2.0) * x, x / 2, 1 - x, -x, x ** 2, 2.0 ** x, x + np.int64(1)):
        assert isinstance(v, uq.UncertainValue)
    assert (np.float64(2.0) * x).std() == pytest.approx(2.0)
    assert (x * np.array(3.0)).std() == pytest.approx(3.0)


def test_bad_input():
    x = uq.source(stats.norm(0, 1))
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError):
            x + bad
        with pytest.raises(ValueError):
            x * bad
        with pytest.raises(ValueError):
            np.clip(x, bad, 1.0)
    with pytest.raises(ValueError, match="variance"):
        uq.source(stats.norm(0, 0))
    with pytest.raises(ValueError, match="variance|mean"):
        uq.source(stats.cauchy())
    with pytest.raises(ValueError, match="at least 2"):
        uq.source(np.array([1.0]))
    with pytest.raises(ValueError, match="finite"):
        uq.source(np.array([1.0, np.nan, 2.0]))
    with pytest.raises(ValueError, match="spread"):
        uq.source(np.array([2.0, 2.0, 2.0]))
    with pytest.raises(TypeError):
        uq.source("normal")
    with pytest.raises(TypeError):
        uq.source(stats.poisson(3))
    with pytest.raises(ValueError, match="size"):
        uq.evaluate(x, method="ttr", size=12)
    with pytest.raises(ValueError, match="size"):
        uq.evaluate(x, method="ttr", size=512)
    with pytest.raises(ValueError, match="samples"):
        uq.evaluate(x, method="mc", samples=-5)
    with pytest.raises(ValueError, match="samples"):
        uq.evaluate(x, method="mc", samples=0)
    with pytest.raises(ValueError, match="method"):
        uq.evaluate(x, method="laplace")
    with pytest.raises(ValueError, match="ttr_mode"):
        uq.evaluate(x, method="ttr", ttr_mode="dependent")
    with pytest.raises(ValueError, match="tolerance"):
        uq.evaluate(x, tolerance=0.0)
    with pytest.raises(ValueError):
        uq.evaluate(x).quantile(1.5)
    with pytest.raises(ValueError):
        uq.evaluate(x).sample(-1)
    with pytest.raises(ValueError):
        np.clip(x, 2.0, 1.0)


def test_result_interface_all_methods():
    x = uq.source(stats.norm(0, 0.5))
    u = uq.source(stats.uniform(-1.5, 3.0))
    z = np.clip(0.1 * (167.5 - (165.0 + x)) + 0.5 * u, 0.0, 2.3)
    rng = np.random.default_rng(0)
    for method, kw in (("exact", {}), ("ttr", {"size": 32}), ("mc", {"samples": 20000})):
        d = uq.evaluate(z, method=method, **kw)
        assert d.method.startswith(method)
        for f in (d.mean, d.std, d.var, d.skewness, d.kurtosis, d.mode):
            assert np.isfinite(f())
        assert 0.0 <= d.quantile(0.3) <= 2.3
        assert 0 <= float(d.cdf(0.5)) <= 1
        assert np.all(np.asarray(d.pdf(np.array([0.2, 0.5]))) >= 0)
        lo, hi = d.interval(0.9)
        assert lo <= hi
        s = d.sample(1000, rng)
        assert s.shape == (1000,) and np.all((s >= 0) & (s <= 2.3))
        dens, edges = d.histogram(20)
        assert dens.shape == (20,) and edges.shape == (21,)
        assert np.sum(dens * np.diff(edges)) == pytest.approx(1.0, abs=1e-6)
    ex = uq.evaluate(z)
    assert ex.mass_lo == pytest.approx(float(uq.evaluate(z, method="mc", samples=10 ** 6).cdf(0.0)),
                                       abs=3e-3)


def test_ttr_memo_gives_identical_results_per_iteration():
    x = uq.source(stats.norm(0, 1))
    vals = []
    v = 0.0
    for _ in range(5):
        v = 0.5 * v + uq.source(stats.uniform(-1, 2)) + 0.1 * x
        vals.append(v)
    first = [uq.evaluate(v, method="ttr", size=16) for v in vals]
    again = uq.evaluate(vals[-1], method="ttr", size=16)
    np.testing.assert_array_equal(first[-1].atoms()[0], again.atoms()[0])
    assert uq.evaluate(vals[2], method="ttr", size=32).size == 32


def test_registry_release_compacts_and_keeps_live_sources():
    """Released sources are reclaimed (bounded storage); ids are never reused; a live source
    left among released ones stays readable; a released id looked up individually raises."""
    from sls_uq_monitor.core import sources as S
    reg = S.SourceRegistry()
    src = S.make_source(stats.uniform(0, 1))
    pinned = reg.add(src)                      # stays live for the whole run
    recent = []
    for k in range(20_000):
        recent.append(reg.add(src) if k % 3 else reg.add_phantom(0.5))
        if len(recent) > 300:
            reg.release(recent[:100])
            del recent[:100]
    assert reg.n == 20_001 and reg.live_count() == 1 + len(recent)
    assert reg.stored_count() <= 2 * S._MIN_CAPACITY and reg.base > 10_000
    assert reg.var[pinned] == 1.0 and reg.unif[pinned] == 1.0 and reg.sources[pinned] is src
    assert np.array_equal(reg.k4[np.array([pinned, recent[-1]])], [-1.2, reg.k4[recent[-1]]])
    lo = reg.base - 256
    assert np.array_equal(reg.var[lo:reg.base], np.zeros(256))   # block padding over released ids
    with pytest.raises(S.ReleasedSourceError):
        reg.var[np.array([pinned + 1])]
    with pytest.raises(S.ReleasedSourceError):
        reg.sources[pinned + 1]
    reg.release([pinned])
    assert reg.live_count() == len(recent)


def test_lincomb_node_is_the_sum_for_every_method():
    """value.lincomb_single_sources (the twin's merge) is c + sum w_i v_i: the same exact form as
    the operator sum, the same TTR atoms (folded in the same order) and Monte Carlo samples of
    the same law."""
    from sls_uq_monitor.core import value as core_value
    rng = np.random.default_rng(2)
    dists = [stats.uniform(-1, 2), stats.norm(0.5, 2.0), stats.laplace(0, 1)] * 3
    vals = [uq.source(d) for d in dists]
    w = rng.normal(size=len(vals))
    w[4] = 0.0                                    # zero weights are dropped
    ids = [v._o + int(np.flatnonzero(v._a)[0]) for v in vals]
    unit = [float(v._a[i - v._o]) for v, i in zip(vals, ids)]
    lc = core_value.lincomb_single_sources(1.5, tuple(vals), w, ids, unit)
    ref = 1.5
    for wi, v in zip(w, vals):
        if wi != 0.0:
            ref = ref + wi * v
    assert lc._op == "lincomb" and len(lc._args) == 1 + np.count_nonzero(w)
    assert lc.mean() == pytest.approx(ref.mean(), abs=1e-12)
    c1, f1 = lc.coefficients()
    c2, f2 = ref.coefficients()
    assert f1.keys() == f2.keys() and all(f1[k] == pytest.approx(f2[k], rel=1e-14) for k in f1)
    a = uq.evaluate(lc, "ttr", size=16)
    b = uq.evaluate(ref, "ttr", size=16)
    np.testing.assert_allclose(np.sort(a.atoms()[0]), np.sort(b.atoms()[0]), rtol=1e-12, atol=1e-12)
    m = 200_000
    s1 = uq.evaluate(lc, "mc", samples=m, seed=4)
    s2 = uq.evaluate(ref, "mc", samples=m, seed=5)
    assert uq.wasserstein(s1, s2) <= 4 * 1.29 * ref.std() * math.sqrt(2.0 / m)
    assert uq.wasserstein(uq.evaluate(lc), s1) <= 4 * 1.29 * ref.std() / math.sqrt(m)
