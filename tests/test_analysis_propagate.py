"""Loop analysis with the core against high-sample Monte Carlo of the same step functions."""
import numpy as np
import pytest
from scipy import stats

from conftest import w1_to_sorted_samples
from sls_uq_monitor import core as uq
from sls_uq_monitor.analysis import load_scenario, propagate, sample_noise, simulate
from sls_uq_monitor.calibration import monte_carlo, nominal_temperature
from sls_uq_monitor.scenario import scenario_path


def test_fast_w1_helper_agrees_with_scipy():
    sc = load_scenario("paper-uniform")
    res = propagate(sc, iterations=30)
    err, _ = simulate(sc, sample_noise(sc, 200_000, seed=1, iterations=30))
    x = np.sort(err[29])
    reference = stats.wasserstein_distance(x, res.error[29].quantile((np.arange(200_000) + 0.5) / 200_000))
    assert w1_to_sorted_samples(res.error[29], x) == pytest.approx(reference, rel=0.02, abs=2e-5)


@pytest.mark.parametrize("name", ["paper-gaussian", "paper-uniform"])
def test_exact_matches_high_sample_monte_carlo_at_every_iteration(name, mc_reference):
    sc, err, pw = mc_reference(name)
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


def test_moments_agree_with_monte_carlo(mc_reference):
    sc, err, pw = mc_reference("paper-uniform")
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


def test_mc_and_ttr_methods_and_noise_override():
    sc = load_scenario("paper-gaussian")
    mc = propagate(sc, method="mc", samples=4000, seed=3, iterations=50)
    assert len(mc.error) == 50 and mc.error[49].std() == pytest.approx(0.5, rel=0.06)
    again = propagate(sc, method="mc", samples=4000, seed=3, iterations=50)
    assert again.power[49].mean() == mc.power[49].mean()  # seeded
    exact = propagate(sc, iterations=50).error[49]
    for mode in ("independent", "tracked"):  # the paper's assumption and source tracking
        ttr = propagate(sc, method="ttr", size=32, iterations=50, ttr_mode=mode).error[49]
        assert ttr.mean() == pytest.approx(exact.mean(), abs=1e-4)
        # a 32-atom mixture sits at the quantisation floor ~1.25 sigma / N, not above it
        assert uq.wasserstein(ttr, exact) == pytest.approx(1.25 * 0.5 / 32, rel=0.15)
    lap = propagate(sc, noise=stats.laplace(0, 0.3), iterations=20)
    assert lap.error[19].kurtosis() == pytest.approx(6.0, abs=0.3)  # a Laplace dominates the error


@pytest.mark.parametrize("kwargs, match", [
    ({"method": "magic"}, "method"), ({"method": "mc", "samples": -5}, "samples"),
    ({"iterations": 0}, "iterations"),
])
def test_propagate_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        propagate("paper-gaussian", **kwargs)


def test_unknown_scenario_names_the_choices():
    with pytest.raises(ValueError, match="paper-gaussian"):
        scenario_path("paper-banana")


def test_calibration_nominal_and_monte_carlo_match_the_paper():
    assert nominal_temperature(59000) == pytest.approx(442.79, abs=0.01)
    x = monte_carlo(59000, 10**6, seed=4)
    assert np.all(np.isfinite(x))
    assert x.mean() == pytest.approx(443.5, abs=0.1)
    assert x.std() == pytest.approx(14.9, abs=0.1)
    lo, hi = np.quantile(x, [0.005, 0.995])
    assert 405 < lo < 415 and 475 < hi < 486


def test_calibration_exp_overflow_is_the_limit_not_nan():
    from sls_uq_monitor.calibration import PARAMETERS, flir_temperature
    p = {k: v[0] for k, v in PARAMETERS.items()}
    p.update(emissivity=0.97, T_refl=-273.14)  # B/T_refl ~ 1.4e5: exp overflows in the naive form
    with np.errstate(over="raise"):
        t = flir_temperature(59000.0, **p)
    p["T_refl"] = -273.15 + 1e-9  # 1 nK: B/T ~ 1e12
    assert np.isfinite(t) and np.isfinite(flir_temperature(59000.0, **p))


def test_calibration_core_distribution_matches_monte_carlo():
    from sls_uq_monitor.calibration import calibrate_distribution
    d = calibrate_distribution(59000)      # auto: qmc (exact falls back to MC here, see test_calibration)
    assert d.method == "qmc"
    x = monte_carlo(59000, 10**6, seed=5)
    assert d.mean() == pytest.approx(x.mean(), abs=0.05)
    assert d.std() == pytest.approx(x.std(), rel=0.01)
    assert uq.wasserstein(d, x) < 0.1  # degC, for a std of 14.9
