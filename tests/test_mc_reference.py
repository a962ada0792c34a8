"""The exact loop analysis and the monitor's twin against one high-sample Monte Carlo reference of
the same step functions, at every iteration.

The reference (2*10^6 runs of ``analysis.simulate`` per paper scenario, ~3.2 GB) is a module
fixture parametrized by the scenario, so pytest runs every test of one scenario on it before
building the next: each reference is simulated once per test session (it was once per test when
these tests lived in two files: four simulations)."""
import numpy as np
import pytest
from scipy import stats

from conftest import w1_to_sorted_samples
from sls_uq_monitor.analysis import load_scenario, propagate, sample_noise, simulate
from sls_uq_monitor.twin import DistributionalTwin

BUILT = []      # the references built in this process (checked below: once per scenario)


@pytest.fixture(scope="module", params=["paper-gaussian", "paper-uniform"])
def reference(request):
    """``(name, scenario, error, power)``: float32 arrays of shape (200, m), each row sorted.
    2*10^6 rather than 10^6 samples: the reference's own W1 to the truth (~1.29*sigma/sqrt(m),
    0.8e-3 for uniform noise) must stay well below the 2e-3 the tests allow at each of 200
    iterations."""
    name = request.param
    m, chunk = 2 * 10**6, 250_000
    sc = load_scenario(name)
    err = np.empty((sc.iterations, m), dtype=np.float32)
    pw = np.empty_like(err)
    for i, j in enumerate(range(0, m, chunk)):
        e, p = simulate(sc, sample_noise(sc, chunk, seed=20261213 + i))
        err[:, j:j + chunk], pw[:, j:j + chunk] = e, p
    err.sort(axis=1)
    pw.sort(axis=1)
    BUILT.append(name)
    yield name, sc, err, pw
    del err, pw


def w1_to_samples(dist, samples, bins=200_000):
    """W1 = integral |F - F_m| dx between a result and an m-sample ECDF, on a uniform grid.

    The ECDF is exact at the grid points (bincount of the samples); between grid points the
    integrand is bounded, so the grid error is at most 2 * spacing (here ~1e-4 std)."""
    lo = min(float(samples.min()), float(dist.quantile(1e-9)))
    hi = max(float(samples.max()), float(dist.quantile(1 - 1e-9)))
    h = (hi - lo) / bins
    idx = np.minimum(((samples - lo) / h).astype(np.int64), bins - 1)
    ecdf = np.concatenate(([0.0], np.cumsum(np.bincount(idx, minlength=bins)) / samples.size))
    grid = lo + h * np.arange(bins + 1)
    F = np.asarray(dist.cdf(grid), float)
    d = np.abs(F - ecdf)
    # expected W1 of an m-sample ECDF to the (twin's) distribution itself: the reference's own noise
    s = np.sqrt(F * (1 - F) * 2 / (np.pi * samples.size))
    return float(h * (d[:-1] + d[1:]).sum() / 2), float(h * (s[:-1] + s[1:]).sum() / 2)


def test_exact_matches_high_sample_monte_carlo_at_every_iteration(reference):
    name, sc, err, pw = reference
    res = propagate(sc, method="exact")
    assert len(res.error) == len(res.power) == 200
    # the 2*10^6-sample reference is itself ~1.29*sigma/sqrt(m) = 4.6e-4 / 7.9e-4 from the truth
    w_err = [w1_to_sorted_samples(res.error[k], err[k]) for k in range(200)]
    w_pow = [w1_to_sorted_samples(res.power[k], pw[k]) for k in range(200)]
    sigma = sc.noise.std()
    floor = 1.29 * sigma / np.sqrt(err.shape[1])     # the reference's own W1 to the truth
    if name == "paper-gaussian":
        assert max(w_err) <= 2e-3, (int(np.argmax(w_err)), max(w_err))
        assert max(w_pow) <= 2e-3
        # and the agreement is what sampling theory allows, not merely under the bound
        assert np.mean(w_err[100:]) < 1.5 * floor
    else:
        # the clamp's statistical linearisation drifts once the upper clamp holds mass (~0.4 % at
        # steady state with the identified model; README, core.clip): W1 4.4e-3 degC / 2.6e-3 W at
        # tick 199 measured. Before that (the first ~60 ticks) it is at the sampling floor.
        assert max(w_err) <= 5e-3, (int(np.argmax(w_err)), max(w_err))
        assert max(w_pow) <= 3e-3
        assert np.mean(w_err[:50]) < 1.5 * floor
        # the result's own error estimate covers the drift (it is an upper estimate)
        for k in (100, 150, 199):
            assert w_err[k] <= res.error[k].error_estimate + 3 * floor
            assert w_pow[k] <= res.power[k].error_estimate + 3 * floor


@pytest.mark.parametrize("reference", ["paper-uniform"], indirect=True)
def test_moments_agree_with_monte_carlo(reference):
    _, sc, err, pw = reference
    res = propagate(sc)
    for k in (0, 10, 199):
        e = err[k]
        # at 199 the clamp linearisation's drift (4.3e-3 degC measured, see the test above) adds to MC's 4 sigma
        drift = 5e-3 if k == 199 else 0.0
        assert res.error[k].mean() == pytest.approx(e.mean(), abs=4 * e.std() / np.sqrt(e.size) + drift)
        assert res.error[k].std() == pytest.approx(e.std(), rel=3e-3)
        assert res.error[k].kurtosis() == pytest.approx(stats.kurtosis(e, fisher=False), abs=0.01)
        assert res.power[k].std() == pytest.approx(pw[k].std(), rel=3e-3)
    assert res.error[0].kurtosis() == pytest.approx(1.8, abs=1e-6)  # a uniform, exactly


def test_twin_matches_monte_carlo_at_every_tick(reference):
    name, scenario, err_mc, pw_mc = reference
    twin = DistributionalTwin(scenario)
    w_err, w_pw, n_err, n_pw = [], [], [], []
    for k in range(scenario.iterations):
        tick = twin.advance()
        assert tick.tick == k
        w, n = w1_to_samples(twin.evaluate(tick.error), err_mc[k].astype(float))
        w_err.append(w), n_err.append(n)
        w, n = w1_to_samples(twin.evaluate(tick.power), pw_mc[k].astype(float))
        w_pw.append(w), n_pw.append(n)
    w_err, w_pw = np.array(w_err), np.array(w_pw)
    ratio_err, ratio_pw = w_err.sum() / sum(n_err), w_pw.sum() / sum(n_pw)
    print(f"{name}: W1 error max {w_err.max():.2e} mean {w_err.mean():.2e} (MC's own expected "
          f"{np.mean(n_err):.2e}, ratio {ratio_err:.3f}); power max {w_pw.max():.2e} mean {w_pw.mean():.2e} "
          f"(ratio {ratio_pw:.3f}); ticks above 2e-3: {(w_err > 2e-3).sum()}")
    # The distance is the reference's own sampling error: on average what an m-sample ECDF of the
    # twin's distribution would show (a biased twin would give a ratio > 1). With 2*10^6 runs that
    # error (mean ~0.7e-3 for uniform noise) stays below 2e-3 at every tick; with 10^6 it would
    # exceed it at ~1 % of ticks by chance alone.
    if name == "paper-gaussian":
        assert 0.85 < ratio_err < 1.15 and 0.85 < ratio_pw < 1.15
        assert w_err.max() <= 2e-3 and w_pw.max() <= 2e-3
    else:
        # Known approximation: with the identified model ~0.4 % of the uniform case's power mass
        # lies at p_max from tick ~60 on, and the exact method linearises the clamp where it
        # propagates it (core.clip), a drift that grows to W1 4.4e-3 degC / 2.6e-3 W at tick 199
        # (a Monte Carlo of the linearised loop drifts the same way). Before the clamp holds mass
        # the twin is at the reference's own sampling error; after, within the drift's bound.
        clamp = np.array([np.mean(pw_mc[k] >= scenario.pid.p_max - 1e-6) for k in range(scenario.iterations)])
        free = np.nonzero(np.cumsum(clamp > 1e-4) == 0)[0]       # ticks before the clamp first holds 1e-4
        assert free.size >= 30, free.size
        assert 0.85 < w_err[free].sum() / np.sum(np.array(n_err)[free]) < 1.15
        assert 0.85 < w_pw[free].sum() / np.sum(np.array(n_pw)[free]) < 1.15
        assert w_err.max() <= 5e-3 and w_pw.max() <= 3e-3


def test_each_reference_was_simulated_once():
    """(Runs last in this module: every reference test has run by then.)"""
    assert sorted(BUILT) == sorted(set(BUILT)), BUILT
