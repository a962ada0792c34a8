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


def test_scenarios_are_read_as_yaml_safe_load_reads_them():
    """The scenario parser's libyaml loader (scenario._load_yaml) gives yaml.safe_load's documents,
    and malformed YAML is still a ValueError that says so."""
    import yaml
    from sls_uq_monitor import scenario as S
    assert S._SAFE_LOADER is (yaml.CSafeLoader if yaml.__with_libyaml__ else yaml.SafeLoader)
    texts = [scenario_path(name).read_text() for name in S.scenario_names()]
    texts.append("/**:\n  ros__parameters: {iterations: 0x1F, rate: 1e3, flag: yes, none: ~, s: '07'}\n")
    for text in texts:
        assert S._load_yaml(text) == yaml.safe_load(text)
    assert load_scenario("paper-uniform").with_overrides(iterations=7).iterations == 7
    with pytest.raises(ValueError, match="not valid YAML"):
        S.parse_scenario("/**: {ros__parameters: [unclosed\n")
    with pytest.raises(yaml.constructor.ConstructorError):     # still a safe loader: no Python objects
        S._load_yaml("x: !!python/object/apply:os.system ['true']\n")


def test_a_scenario_file_is_parsed_once_per_version(tmp_path):
    import os
    path = tmp_path / "mine.yaml"
    path.write_text(scenario_path("paper-gaussian").read_text())
    first = load_scenario(path)
    assert load_scenario(str(path)) is first and load_scenario("paper-gaussian") is load_scenario("paper-gaussian")
    assert first.name == load_scenario("paper-gaussian").name and first is not load_scenario("paper-gaussian")
    # rewritten (another modification time): read again, its new values
    path.write_text(path.read_text().replace("iterations: 200", "iterations: 17"))
    os.utime(path, ns=(path.stat().st_mtime_ns + 10**9,) * 2)
    again = load_scenario(path)
    assert again is not first and again.iterations == 17 and first.iterations == 200
    assert len(propagate(str(path)).error) == 17
    path.write_text("/**: {ros__parameters: [unclosed\n")     # a broken file is an error every time
    os.utime(path, ns=(path.stat().st_mtime_ns + 2 * 10**9,) * 2)
    for _ in range(2):
        with pytest.raises(ValueError, match="not valid YAML"):
            load_scenario(path)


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
