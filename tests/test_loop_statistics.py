"""The paper's loop figures (paper_facts.md), on the control model with the same step functions."""
import numpy as np
import pytest

from sls_uq_monitor.analysis import load_scenario, nominal, sample_noise, simulate


@pytest.fixture(scope="module", params=["paper-gaussian", "paper-uniform"])
def mc(request):
    sc = load_scenario(request.param)
    m = 20000
    err, pw = simulate(sc, sample_noise(sc, m, seed=11))
    return sc, err, pw, m


def test_nominal_loop_reproduces_the_paper():
    err, pw = nominal(load_scenario("paper-gaussian"))
    assert len(err) == 200
    assert err[0] == pytest.approx(2.5, abs=0.2)
    assert abs(err[150]) < 0.1
    assert np.all((pw >= 0) & (pw <= 2.3))
    assert pw[199] == pytest.approx(2.0, abs=0.15)


def test_error_spread_equals_the_noise_spread(mc):
    sc, err, _, m = mc
    noise_std = sc.noise.std()
    # std of a 20000-sample std estimate is ~ std/sqrt(2m) = 0.5 %: the 10 % band is the paper's claim
    assert err[199].std() == pytest.approx(noise_std, rel=0.10)
    assert abs(np.mean(err[199])) < 5 * noise_std / np.sqrt(m) + 0.01


def test_power_spread_matches_the_paper():
    stds = {}
    for name in ("paper-gaussian", "paper-uniform"):
        sc = load_scenario(name)
        _, pw = simulate(sc, sample_noise(sc, 20000, seed=3))
        stds[name] = pw[199].std()
        assert np.all((pw >= 0) & (pw <= 2.3))
    assert 0.04 <= stds["paper-gaussian"] <= 0.08
    assert 1.6 <= stds["paper-uniform"] / stds["paper-gaussian"] <= 1.8


def test_simulate_rejects_bad_noise():
    sc = load_scenario("paper-gaussian")
    with pytest.raises(ValueError, match="shape"):
        simulate(sc, np.zeros(10))
    with pytest.raises(ValueError, match="NaN"):
        simulate(sc, np.full((5, 3), np.nan))
