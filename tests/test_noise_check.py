"""Innovations and the online check of the assumed measurement noise (sls_uq_monitor.noise_check),
through the pure models (no ROS): the identified model predicts the grid plant's ROI temperature
to a few mK, so innovations are the measurement noise; the check raises no alarm at nominal over
10^5 ticks and detects a wrong noise within the stated number of ticks, over many seeds."""
import numpy as np
import pytest
from scipy import stats

from sls_graph.geometry import specimen_roi_mask
from sls_pid_controller.pid import PidState, pid_step
from sls_thermal_plant.camera_model import CameraConfig, ThermalCamera
from sls_thermal_plant.measurement_noise import frame_error_distribution, parse_noise_spec
from sls_thermal_plant.plant_model import HeatBedPlant
from sls_uq_monitor.analysis import load_scenario
from sls_uq_monitor.noise_check import (
    MODEL_ERROR,
    STATISTICS,
    THRESHOLDS,
    InnovationTracker,
    NoiseCheck,
    NoiseLaw,
    cusum_paths,
)

GAUSS = stats.norm(0, 0.5)
UNIF = stats.uniform(-1.5, 3.0)


def first_alarm(innovations, law) -> int | None:
    """The first tick (0-based) at which any statistic reaches its threshold, or None."""
    s = cusum_paths(NoiseLaw.from_scipy(law, "").pit(innovations)) / THRESHOLDS
    hit = np.nonzero(s.max(axis=1) >= 1.0)[0]
    return int(hit[0]) if hit.size else None


def test_identified_model_predicts_the_grid_plant_so_innovations_are_the_noise():
    """Noise-free closed loop on the grid simulator (the camera's true ROI mean as the measurement):
    the innovation is the model's own error; it stays below the check's allowance MODEL_ERROR
    (0.01 degC; measured 0.0079; noise std: 0.5)."""
    sc = load_scenario("paper-gaussian")
    plant = HeatBedPlant(sc.plant)
    cam = ThermalCamera(CameraConfig(noise="none"), plant.n)
    roi = specimen_roi_mask(plant.specimen)
    tracker = InnovationTracker(sc.control_model())
    state, worst = PidState(), 0.0
    for k in range(600):
        measured = float(cam.true_image(plant.field)[roi].mean())
        assert tracker.tick == k
        worst = max(worst, abs(tracker.innovation(measured)))
        p, _, state = pid_step(sc.pid, state, measured)
        plant.step(float(p), sc.dt)
        tracker.advance(float(p))
    assert worst < MODEL_ERROR, worst


def test_tracker_skips_missed_ticks_on_the_last_power():
    model = load_scenario("paper-gaussian").control_model()
    a, b = InnovationTracker(model), InnovationTracker(model)
    a.advance(1.0)
    a.skip_to(5, fallback_power=0.0)
    for _ in range(5):
        b.advance(1.0)
    assert a.tick == b.tick == 5 and a.prediction() == b.prediction()
    c = InnovationTracker(model)
    c.skip_to(3, fallback_power=0.0)       # no power seen yet: the fallback (the safe power)
    assert c.prediction() == pytest.approx(model.output(model.x0 * model.a**3))


def test_online_check_and_vectorised_paths_agree():
    rng = np.random.default_rng(3)
    innov = rng.normal(0, 0.6, 400)
    check = NoiseCheck(NoiseLaw.from_scipy(GAUSS, "gaussian:0.5"))
    for v in innov:
        check.update(v)
    assert np.allclose(check.s, cusum_paths(check.law.pit(innov))[-1], rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("law", [GAUSS, UNIF], ids=["gaussian", "uniform"])
def test_no_alarm_at_nominal_over_1e5_ticks(law):
    """Ten runs of 10^5 ticks each, innovations = the assumed noise plus the model's worst error on
    the grid plant (0.008 degC, held as a constant bias): no statistic reaches its threshold."""
    for seed in range(10):
        innov = law.rvs(size=100_000, random_state=np.random.default_rng(seed)) + 0.008
        assert first_alarm(innov, law) is None, seed


def delays(truth, law, seeds=100, ticks=1500):
    out = []
    for seed in range(seeds):
        t = first_alarm(truth.rvs(size=ticks, random_state=np.random.default_rng(1000 + seed)), law)
        out.append(np.inf if t is None else t + 1)
    return np.array(out)


def test_detects_a_wrong_noise_within_the_stated_ticks():
    """Issue #12: a std x 1.5 or a bias of +0.5 degC within 200 ticks, uniform noise assumed Gaussian
    of the same std within 1500 ticks (100 seeds each). The std case is a random delay: median ~77,
    95 % ~150 ticks (module docstring); asserted: 95 % of the seeds within 200."""
    scale = delays(stats.norm(0, 0.75), GAUSS)
    assert np.quantile(scale, 0.95) <= 200 and np.median(scale) < 120, np.quantile(scale, [0.5, 0.95])
    bias = delays(stats.norm(0.5, 0.5), GAUSS)
    assert bias.max() <= 200, bias.max()
    shape = delays(stats.uniform(-0.5 * 3**0.5, 3**0.5), GAUSS)    # std 0.5, assumed N(0, 0.5^2)
    assert shape.max() <= 1500, shape.max()
    heavy = delays(stats.laplace(0, 0.5 / 2**0.5), GAUSS)
    assert heavy.max() <= 1500


def test_verdict_names_the_departure_with_figures():
    check = NoiseCheck(NoiseLaw.from_scipy(GAUSS, "gaussian:0.5"))
    rng = np.random.default_rng(0)
    for v in rng.normal(0, 0.5, 300):
        check.update(v)
    ok = check.verdict()
    assert ok.level == 0 and ok.message.startswith("consistent with the assumed noise: gaussian:0.5")
    for v in rng.normal(0, 0.75, 300):
        check.update(v)
    bad = check.verdict()
    assert bad.level >= 1 and check.first_alarm is not None and 300 < check.first_alarm <= 500
    assert bad.message.startswith(f"measurement noise inconsistent with the model after {check.first_alarm} ticks "
                                  "(noisier than assumed): innovations std 0.")
    assert "vs assumed 0.50 degC" in bad.message
    assert dict(bad.values)["checked_ticks"] == 600
    assert NoiseCheck(None).verdict().message.startswith("not checked")


def test_noise_law_of_several_terms_is_their_convolution():
    """Per-frame N(0, 0.5^2) + the ROI mean of pixel noise: the law the check uses is the exact sum."""
    sc = load_scenario("paper-gaussian").with_overrides(thermal_camera={"pixel_noise_std": 1.0})
    terms = sc.assumed_error_terms()
    assert len(terms) == 2
    law = NoiseLaw.from_terms(terms, "test")
    ref = stats.norm(0, np.sqrt(sum(t.distribution.var() for t in terms)))
    x = np.linspace(-2, 2, 41)
    assert np.max(np.abs(law.cdf(x) - ref.cdf(x))) < 1e-6
    assert law.std == pytest.approx(ref.std(), rel=1e-9) and law.kurtosis == pytest.approx(3.0, abs=1e-6)


def test_statistics_table_is_consistent():
    assert len(STATISTICS) == len(THRESHOLDS) == cusum_paths(np.array([0.5])).shape[1]


@pytest.mark.parametrize("spec, name, params", [("gaussian:0.75", "gaussian", (0.75,)), ("uniform", "uniform", ()),
                                                ("norm:0.5,0.5", "norm", (0.5, 0.5)),
                                                ("laplace:0,0.35", "laplace", (0.0, 0.35))])
def test_noise_specs(spec, name, params):
    assert parse_noise_spec(spec) == (name, params)
    assert frame_error_distribution(name, params) is not None


@pytest.mark.parametrize("spec, words", [("", "expected name"), ("gaussian:abc", "must be numbers"),
                                         ("nosuch:1", "unknown noise distribution"),
                                         ("gaussian:-1", "sigma > 0"), ("cauchy", "finite, positive std")])
def test_bad_noise_specs_name_the_problem(spec, words):
    with pytest.raises(ValueError, match=words):
        parse_noise_spec(spec)


def test_monitor_noise_in_the_scenario_changes_only_the_assumption():
    sc = load_scenario("paper-gaussian")
    assumed = sc.with_overrides(uq_monitor={"noise_model": "uniform", "noise_model_parameters": [1.5]})
    assert assumed.camera == sc.camera
    (term,) = assumed.assumed_error_terms()
    assert term.distribution.std() == pytest.approx(UNIF.std())
    assert sc.assumed_noise() == ("gaussian", (0.5,))
    with pytest.raises(ValueError, match="noise_model"):
        sc.with_overrides(uq_monitor={"noise_model": "nosuch"})


def _mlx_check():
    from sls_uq_monitor.noise_check import noise_check_for
    return noise_check_for(load_scenario("mlx90640").assumed_error_terms(), "mlx90640")


def _recursive_residuals(nu):
    k = np.arange(1, nu.size)
    return (nu[1:] - np.cumsum(nu)[:-1] / k) * np.sqrt(k / (k + 1.0))


def test_a_per_run_offset_is_checked_apart_from_the_per_tick_noise():
    """noise: mlx90640: innovations = one per-run offset (emissivity, reflected temperature) + per-tick
    noise (std 0.012 degC). Offsets drawn from the per-run law: the recursive residuals and the
    running mean raise no alarm over 40 runs x 3000 ticks, while the same innovations taken as
    draws of the sum of every term alarm in every run; the online check equals the vectorised one."""
    check = _mlx_check()
    law, offsets = check.law, check.offset_law
    assert check.offset_range[0] < -0.9 and check.offset_range[1] > 0.9   # emissivity +-0.01 x 98.7 degC
    from sls_uq_monitor.noise_check import NoiseLaw
    terms = load_scenario("mlx90640").assumed_error_terms()
    as_one = NoiseLaw.from_terms(terms, "every term per tick")
    rng = np.random.default_rng(12)
    lo, hi = offsets.quantile(0.001), offsets.quantile(0.999)
    for run in range(40):
        d = float(rng.uniform(lo, hi)) if run >= 2 else (lo, hi)[run]
        nu = d + rng.normal(0.0, law.std, 3000)
        assert np.max(cusum_paths(law.pit(_recursive_residuals(nu))) / THRESHOLDS) < 1.0
        if run < 5:
            assert np.max(cusum_paths(as_one.pit(nu[:200])) / THRESHOLDS) >= 1.0
        if run < 4:   # the online check (offset range included): offsets from the 0.1 % to the 99.9 % quantile
            online = _mlx_check()
            for x in nu[:400]:
                online.update(float(x))
            assert online.score() < 1.0 and online.verdict().level == 0
            ref = cusum_paths(law.pit(_recursive_residuals(nu[:400])))[-1]
            assert np.allclose(online.s, ref, rtol=1e-12, atol=1e-12)


def test_a_per_run_offset_outside_its_range_or_noisier_ticks_are_reported():
    check = _mlx_check()
    rng = np.random.default_rng(5)
    for x in 1.3 + rng.normal(0.0, check.law.std, 50):   # emissivity 0.963, outside U[0.94, 0.96]
        check.update(float(x))
    v = check.verdict()
    assert v.level >= 1 and "(offset outside the per-run range): innovations mean +1.30 degC outside" in v.message
    delays = []
    for run in range(20):                                 # per-tick noise twice the sensor's
        check = _mlx_check()
        for x in 0.3 + rng.normal(0.0, 2 * check.law.std, 400):
            check.update(float(x))
        delays.append(check.first_alarm or 10**9)
        if run == 0:
            assert "(noisier than assumed): innovations less the run's offset std 0.02" in check.verdict().message
    assert np.percentile(delays, 95) <= 150, delays
