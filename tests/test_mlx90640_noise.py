"""noise: mlx90640 -- the measurement uncertainty derived from the sensor (issue 15 item 3)."""
import math

import numpy as np
import pytest
from scipy import stats

from sls_pid_controller.measurement import default_roi
from sls_thermal_plant.measurement_noise import ErrorTerm
from sls_thermal_plant.mlx90640_camera import AdcCamera
from sls_thermal_plant.mlx90640_noise import Mlx90640Noise
from sls_uq_monitor import analysis, coverage_check
from sls_uq_monitor.scenario import load_scenario
from sls_uq_monitor.twin import DistributionalTwin


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("mlx90640")


@pytest.fixture(scope="module")
def model(scenario):
    return scenario.sensor_error_model()


def _ids(values):
    return [int(v.source_ids()[0]) for v in values]


def test_the_terms_derived_from_the_sensor(scenario, model):
    terms = scenario.assumed_error_terms()
    assert [t.per_run for t in terms] == [True, True, False, False]
    assert "emissivity" in terms[0].what and "reflected" in terms[1].what
    assert "pixel noise" in terms[2].what and "rounding" in terms[3].what
    # the emissivity's offset: ~ (eps / eps_n - 1) (T^4 - Tr^4) / (4 T^3) at 166 degC (Stefan-Boltzmann
    # with a reflected 17 degC): 93.5 degC per unit eps; the conversion's slope is 5.6 % steeper (its
    # KsTo term, the same factor on the reflected temperature's slope): within 8 %
    t, tr = 166.0 + 273.15, 17.04 + 273.15
    analytic = (t ** 4 - tr ** 4) / (4 * t ** 3) / 0.95
    assert model.emissivity_slope == pytest.approx(analytic, rel=0.08)
    # the reflected temperature's: (1 - eps) / eps (Tr / T)^3
    assert model.reflected_slope == pytest.approx(0.05 / 0.95 * (tr / t) ** 3, rel=0.08)
    assert abs(model.d0) < 0.01 and model.fit_error < 0.05
    assert model.operating_temperature == pytest.approx(166.0, abs=0.01)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_terms_match_the_adc_camera_and_its_conversion(scenario, model, seed):
    # the real device path (render at the run's true eps / Tr, NETD noise, rounding, conversion with
    # the nominal ones) at the run's steady state: its ROI-mean error over 300 frames has the per-run
    # term's offset (within the fit error, the T-slope over the offset and 4 sampling std) and the
    # per-tick terms' std (within 4 std of a 300-sample std, ~16 %)
    sensor = scenario.camera.sensor
    eps, tr = sensor.run_draw(seed)
    offset = model.d0 + model.emissivity_slope * (eps - 0.95) + model.reflected_slope * (tr - sensor.nominal_tr())
    t = 166.0 - offset
    cam = AdcCamera(sensor.adc_config(eps, tr, seed))
    roi = default_roi()
    err = np.array([cam.frame(np.full((24, 32), t), k)[1][roi].mean() - t for k in range(300)])
    tick_std = math.hypot(model.quantisation_std, model.pixel_noise_std)
    tol = model.fit_error + 0.021 * model.mean_step + 4 * tick_std / math.sqrt(300)
    assert abs(err.mean() - offset) < tol, (err.mean(), offset, tol)
    assert err.std(ddof=1) == pytest.approx(tick_std, rel=4 / math.sqrt(2 * 300))


def test_a_per_run_term_is_one_source_per_run(scenario):
    terms = scenario.assumed_error_terms()
    a, b = _ids(analysis.noise_sources(terms)), _ids(analysis.noise_sources(terms))
    assert a[:2] == b[:2] and len(set(a[2:]) | set(b[2:])) == 4     # shared per run, fresh per tick
    again = scenario.assumed_error_terms()                          # a new run: new draws
    assert not set(_ids(analysis.noise_sources(again))) & set(a)
    nxt = tuple(t.next_run() for t in terms)
    assert nxt[2] is terms[2] and _ids(analysis.noise_sources(nxt))[0] != a[0]


def test_monte_carlo_draws_a_per_run_term_once_per_run(scenario, model):
    terms = scenario.assumed_error_terms()
    s = analysis.sample_noise(scenario, 40000, seed=3, iterations=3)
    tick_var = sum(t.distribution.var() for t in terms if not t.per_run)
    run_var = sum(t.distribution.var() for t in terms if t.per_run)
    # rows of one column differ by the per-tick terms only; a row has the per-run spread
    n = s.shape[1]
    assert np.var(s[1] - s[0]) == pytest.approx(2 * tick_var, rel=5 * math.sqrt(2 / n))
    assert np.var(s[2]) == pytest.approx(run_var + tick_var, rel=5 * math.sqrt(2 / n))
    assert np.corrcoef(s[0], s[2])[0, 1] == pytest.approx(run_var / (run_var + tick_var), abs=0.01)


def test_exact_propagation_matches_monte_carlo_of_the_same_terms(scenario):
    ex = analysis.propagate(scenario)
    mc = analysis.propagate(scenario, method="mc", samples=100_000, seed=5)
    # (the power's law at tick 0 is checked by its moments only: runs near eps = 0.96 start at the
    # setpoint, ~0.7 % of them command 0 W, and the exact method linearises that clamp)
    for k in (0, 40, 199):
        for what, a, b in (("error", ex.error[k], mc.error[k]), ("power", ex.power[k], mc.power[k])):
            se = b.std() / math.sqrt(100_000)
            assert abs(a.mean() - b.mean()) < 4 * se
            assert a.std() == pytest.approx(b.std(), rel=4 / math.sqrt(2 * 100_000) * 1.5)
            if k or what == "error":
                assert stats.kstest(b.samples, lambda x, a=a: np.asarray(a.cdf(x))).pvalue > 1e-3, (what, k)


def test_the_sharing_is_what_carries_the_emissivity_into_the_power(scenario):
    terms = scenario.assumed_error_terms()
    shared = DistributionalTwin(scenario, noise_terms=terms)
    indep = DistributionalTwin(scenario, noise_terms=coverage_check.independent_terms(terms))
    for _ in range(199):
        shared.advance(), indep.advance()
    vs, vi = shared.advance(), indep.advance()
    # a run's offset shifts its steady power by -1/gain per degC (std 0.57 degC -> ~0.36 W); fresh
    # per-tick draws average out in the integrator
    assert shared.evaluate(vs.power).std() == pytest.approx(0.57 / 1.582, rel=0.05)
    assert indep.evaluate(vi.power).std() < 0.3 * shared.evaluate(vs.power).std()


def test_the_twin_keeps_the_per_run_sources_exact_through_merges(scenario):
    n = 120
    ref = analysis.propagate(scenario, iterations=n)
    twin = DistributionalTwin(scenario, window=8, merge_every=8)
    for _ in range(n):
        v = twin.advance()
    assert twin.merges >= 10
    run_ids = set(twin._run_ids)
    assert len(run_ids) == 2 and run_ids <= set(int(i) for i in v.power.source_ids())
    for got, want in ((v.error, ref.error[n - 1]), (v.power, ref.power[n - 1])):
        bound = twin.truncation_bound(got) + 1e-9
        d = twin.evaluate(got)
        assert abs(d.mean() - want.mean()) < bound + 1e-9
        assert abs(d.std() - want.std()) < 2 * bound + 1e-7
        assert abs(d.quantile(0.9) - want.quantile(0.9)) < 2 * bound + 1e-6


def test_calibration_across_runs_catches_a_twin_that_ignores_the_sharing(scenario):
    # 60 runs of the pure grid-plant loop (60 ticks each: the power is still settling, and its spread
    # across runs is the emissivity's); the shared twin's last-tick PIT values are uniform, the
    # twin drawing the emissivity afresh every tick is rejected. Measured: shared KS p 0.079 (error) /
    # 0.13 (power), pooled coverage 83 % / 83 % (these 60 seeds' emissivities lie in the central 90 %
    # of the range in 80 % of the runs: the pooled figure's sampling error is the draws', ~4 % here);
    # independent KS p 3e-6 / 2e-10, power coverage 33 %
    sc = scenario.with_overrides(iterations=60)
    live = coverage_check.live_runs(sc, range(1, 61), 60)
    good = coverage_check.across_runs(sc, 60, live=live)
    bad = coverage_check.across_runs(sc, 60, independent=True, live=live)
    assert good.error_pit_ks_p >= 0.01 and good.power_pit_ks_p >= 0.01, good
    assert 0.80 <= good.power_inside <= 0.98 and 0.80 <= good.error_inside <= 0.98, good
    assert bad.power_pit_ks_p < 1e-4, bad
    # the runs' emissivities are the seeded draws, spread over the assumed range
    assert min(good.emissivity) >= 0.94 and max(good.emissivity) <= 0.96
    assert stats.kstest(good.emissivity, stats.uniform(0.94, 0.02).cdf).pvalue > 1e-3


def test_bad_parameters_are_named(scenario):
    with pytest.raises(ValueError, match="mlx_emissivity_range"):
        scenario.with_overrides(thermal_camera={"mlx_emissivity_range": [0.97, 0.93]})
    with pytest.raises(ValueError, match="adc_conversion_emissivity"):
        scenario.with_overrides(thermal_camera={"adc_conversion_emissivity": 0.9})
    with pytest.raises(ValueError, match="noise_parameters"):
        scenario.with_overrides(thermal_camera={"noise_parameters": [0.5]})
    with pytest.raises(ValueError, match="mlx_reflected_half_width"):
        scenario.with_overrides(thermal_camera={"mlx_reflected_half_width": -1.0})
    with pytest.raises(ValueError, match="mlx90640"):
        load_scenario("paper-gaussian").assumed_error_terms("mlx90640")
    assert Mlx90640Noise().run_draw(7) == Mlx90640Noise().run_draw(7) != Mlx90640Noise().run_draw(8)
    per_tick = ErrorTerm("x", stats.norm())
    assert per_tick.next_run() is per_tick and per_tick.run is None


def test_the_variance_shares_against_monte_carlo_of_each_term_alone(scenario):
    # each term's exact share at the last tick vs the variance of 40 000 MC runs of the loop with
    # that term alone (the loop is linear away from the clamps): within 5 std of a sample variance
    from sls_thermal_plant.measurement_noise import sample_error_terms
    from sls_uq_monitor.noise_shares import noise_shares
    shares, totals = noise_shares(scenario)
    assert totals["tick"] == scenario.iterations - 1
    # (the clamps' linearisation residual is what no term owns: ~3e-12 here)
    assert totals["linearisation_error_var"] < 1e-6 * totals["error_var"]
    for k in ("error", "power"):
        assert sum(getattr(s, f"{k}_var") for s in shares) + totals[f"linearisation_{k}_var"] == \
            pytest.approx(totals[f"{k}_var"], rel=1e-12)
    n = 40_000
    for j, term in enumerate(scenario.assumed_error_terms()):
        noise = sample_error_terms([term], np.random.default_rng(j), scenario.iterations, n)
        e, p = analysis.simulate(scenario, noise)
        for got, want in ((np.var(e[-1]), shares[j].error_var), (np.var(p[-1]), shares[j].power_var)):
            assert got == pytest.approx(want, rel=5 * math.sqrt(2 / n), abs=1e-12), (term.what, got, want)
    # what the report says: the emissivity dominates the power, the per-tick terms the error
    assert shares[0].power_share > 0.95 and shares[2].error_share + shares[3].error_share > 0.85


def test_propagate_reports_the_contributions(scenario, capsys):
    import json
    from sls_uq_monitor.cli import main
    assert main(["propagate", "--config", "mlx90640", "--json", "--quantiles", "5"]) == 0
    out = json.loads(capsys.readouterr().out)
    terms = out["noise_contributions"]["terms"]
    assert [t["per_run"] for t in terms] == [True, True, False, False]
    assert sum(t["power_share"] for t in terms) == pytest.approx(1.0, abs=1e-9)
    assert main(["propagate", "--config", "mlx90640", "--quantiles", "5"]) == 0
    assert "noise contributions at tick 199" in capsys.readouterr().out
    assert main(["propagate", "--config", "paper-gaussian", "--json", "--quantiles", "5"]) == 0
    assert "noise_contributions" not in json.loads(capsys.readouterr().out)   # one term: nothing to split
