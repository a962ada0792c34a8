"""The one measurement-noise model (sls_thermal_plant.measurement_noise): the camera's frames, the
twin's and the analysis' sources and the Monte Carlo draws all come from it, and what it says
about the ROI mean matches what the camera's frames actually do."""
import math

import numpy as np
import pytest
from scipy import stats

from sls_pid_controller.measurement import default_roi
from sls_thermal_plant.camera_model import CameraConfig, ThermalCamera
from sls_thermal_plant.measurement_noise import MeasurementNoise, quantization_w1_bound
from sls_uq_monitor.analysis import load_scenario, propagate, sample_noise
from sls_uq_monitor.scenario import roi_pixel_count


def _roi_errors(config: CameraConfig, frames: int) -> np.ndarray:
    """ROI mean of the camera's frames minus the noise-free ROI mean, for frames 0..frames-1 of a
    smooth, non-uniform field (so the rounding errors of the pixels differ)."""
    y, x = np.mgrid[0:90, 0:90] + 0.5
    field = 165.0 + 0.8 * np.sin(x / 7.0) + 0.5 * np.cos(y / 5.0) + 0.01 * x
    cam = ThermalCamera(config, 90)
    roi = default_roi()
    true = cam.true_image(field)[roi].mean()
    return np.array([cam.frame(field, k)[roi].astype(float).mean() - true for k in range(frames)])


def test_roi_error_variance_of_real_frames_matches_the_model_terms():
    """Pixel noise std 0.25 and rounding to 0.5 degC (the rounding is 25 % of the variance): the
    variance of the real frames' ROI-mean error over 4000 frames matches the model's terms within
    4 standard errors of a sample variance (2.2 %); leaving the rounding term out would be 25 % off."""
    cfg = CameraConfig(noise="none", pixel_noise_std=0.25, quantization=0.5, seed=3)
    err = _roi_errors(cfg, 4000)
    terms = cfg.noise_model.roi_error_terms(roi_pixel_count())
    model_var = sum(t.distribution.var() for t in terms)
    assert len(terms) == 2
    rel_se = math.sqrt(2.0 / err.size)
    assert abs(err.var() / model_var - 1.0) <= 4 * rel_se
    assert abs(err.mean()) <= 4 * math.sqrt(model_var / err.size)
    # (no KS test: the mean of rounded pixels lies on a lattice of step q / n_roi)


def test_per_frame_error_is_shared_by_every_pixel():
    cfg = CameraConfig(noise="uniform", noise_parameters=(1.5,), seed=5)
    err = _roi_errors(cfg, 2000)
    cam = ThermalCamera(cfg, 90)
    assert np.allclose(err, [cam.frame_error(k) for k in range(2000)], atol=2e-4)   # float32 frames
    assert stats.kstest(err, stats.uniform(-1.5, 3.0).cdf).pvalue > 1e-3


def test_sources_and_draws_come_from_the_same_terms():
    sc = load_scenario("paper-gaussian").with_overrides(
        iterations=30, thermal_camera={"pixel_noise_std": 0.3, "quantization": 0.2})
    terms = sc.measurement_error_terms()
    n = roi_pixel_count()
    stds = [t.distribution.std() for t in terms]
    assert stds == pytest.approx([0.5, 0.3 / math.sqrt(n), 0.2 / math.sqrt(12 * n)], rel=1e-12)
    draws = sample_noise(sc, 200_000, seed=4)
    assert draws.shape == (30, 200_000)
    assert draws.std() == pytest.approx(math.sqrt(sum(s * s for s in stds)), rel=0.005)
    exact = propagate(sc, "exact")
    # the first tick's error is setpoint - (T0 + noise): its std is the terms' total std
    assert exact.error[0].std() == pytest.approx(math.sqrt(sum(s * s for s in stds)), rel=1e-9)
    # replacing the per-frame error keeps the other terms
    lap = sc.measurement_error_terms(stats.laplace(0, 0.3))
    assert [t.distribution.std() for t in lap][1:] == pytest.approx(stds[1:], rel=1e-12)
    assert lap[0].distribution.dist.name == "laplace"


def test_quantisation_bound_covers_the_irwin_hall_to_normal_replacement():
    """W1 between the mean of n iid U(-q/2, q/2) (its cdf by characteristic-function inversion,
    an independent numerical reference) and the model's normal is below the stated bound."""
    q = 1.0
    for n in (2, 12, roi_pixel_count()):
        s = q * math.sqrt(n / 12)
        # (801 x 40001 points: within 3e-5 relative of a 2001 x 100001 grid, at 1/10 of its cost)
        xs = np.linspace(-8 * s, 8 * s, 801)
        t = np.linspace(1e-9, 60 / s, 40001)
        phi = np.sinc(t * q / (2 * np.pi)) ** n
        cdf_sum = 0.5 + np.trapezoid(np.sin(np.outer(xs, t)) * phi / t, t, axis=1) / np.pi
        w1_mean = np.trapezoid(np.abs(cdf_sum - stats.norm(0, s).cdf(xs)), xs) / n
        assert 0 < w1_mean <= quantization_w1_bound(q, n)


def test_bad_parameters_name_the_parameter():
    with pytest.raises(ValueError, match="'pixel_noise_std'"):
        MeasurementNoise.from_parameters("gaussian", (), -1.0, 0.0)
    with pytest.raises(ValueError, match="'quantization'"):
        MeasurementNoise.from_parameters("gaussian", (), 0.0, math.nan)
    with pytest.raises(ValueError, match="unknown noise distribution 'gauss'"):
        MeasurementNoise.from_parameters("gauss")
    with pytest.raises(ValueError, match="region of interest"):
        MeasurementNoise.from_parameters("gaussian").roi_error_terms(0)
    assert MeasurementNoise.from_parameters("none").roi_error_terms(10) == ()


MIXTURE = "0.7*norm:-0.21,0.4 + 0.3*norm:0.49,0.3"   # bimodal, mean 0


def test_a_mixture_spec_is_the_weighted_law_of_its_components():
    from sls_thermal_plant.measurement_noise import format_noise_spec, frame_error_distribution, parse_noise_spec
    name, params = parse_noise_spec("0.7*norm:-0.21,0.4+0.3*norm:0.49,0.3")
    assert (name, params) == (MIXTURE, ()) and format_noise_spec(name, params) == MIXTURE
    d = frame_error_distribution(name)
    x = np.linspace(-2.0, 2.0, 41)
    ref = 0.7 * stats.norm(-0.21, 0.4).cdf(x) + 0.3 * stats.norm(0.49, 0.3).cdf(x)
    assert np.allclose(d.cdf(x), ref, rtol=0, atol=1e-15)
    assert d.mean() == pytest.approx(0.7 * -0.21 + 0.3 * 0.49, abs=1e-15)
    second = 0.7 * (0.4**2 + 0.21**2) + 0.3 * (0.3**2 + 0.49**2)
    assert d.std() == pytest.approx(math.sqrt(second - d.mean() ** 2), rel=1e-12)
    assert parse_noise_spec("2*gaussian:0.5 + 2*uniform:1.5")[0] == "2*gaussian:0.5 + 2*uniform:1.5"
    assert frame_error_distribution("2*gaussian:0.5 + 2*uniform:1.5").weights.tolist() == [0.5, 0.5]


def test_the_camera_draws_a_mixture_noise_from_its_law():
    cfg = CameraConfig(noise="0.5*norm:-0.6,0.2 + 0.5*norm:0.6,0.2", noise_parameters=(), seed=7)
    err = _roi_errors(cfg, 3000)
    mix = cfg.noise_model.roi_error_terms(roi_pixel_count())[0].distribution
    assert stats.kstest(err, mix.cdf).pvalue > 1e-3
    # ... and a single normal of the same mean and std is rejected (the draws are bimodal)
    assert stats.kstest(err, stats.norm(mix.mean(), mix.std()).cdf).pvalue < 1e-3


def test_the_exact_loop_with_a_mixture_noise_matches_monte_carlo():
    """60 ticks of the paper's loop under the mixture noise: W1 of the exact error and power to a
    2e5-sample MC within 3 x its sampling error (1.3 sigma / sqrt(m)) at every 10th tick."""
    from sls_uq_monitor import core as uq
    sc = load_scenario("paper-gaussian").with_overrides(iterations=60,
                                                        thermal_camera={"noise": MIXTURE, "noise_parameters": []})
    exact = propagate(sc, "exact")
    m = 200_000
    mc = propagate(sc, "mc", samples=m, seed=11)
    for k in range(0, 60, 10):
        for a, b in ((exact.error[k], mc.error[k]), (exact.power[k], mc.power[k])):
            assert uq.wasserstein(a, b) <= 3 * 1.3 * b.std() / math.sqrt(m)


@pytest.mark.parametrize("spec, problem", [
    ("0.7*norm:0,0.4 + 0.3", "term 2 ('0.3'): expected weight*name"),
    ("0.7*norm + x*laplace", "the weight 'x' is not a number"),
    ("0.7*norm + -1*laplace", "the weight must be finite and > 0"),
    ("0.5*foo:1 + 0.5*norm", "unknown noise distribution 'foo'"),
    ("0.5*t:1 + 0.5*norm", "must have a finite, positive std"),
    ("1*none", "'none' cannot be a component"),
    ("0.5*norm:nan + 0.5*norm", "finite"),
])
def test_a_bad_mixture_spec_names_the_term_and_the_problem(spec, problem):
    from sls_thermal_plant.measurement_noise import parse_noise_spec
    with pytest.raises(ValueError, match="mixture .*" + problem.replace("(", r"\(").replace(")", r"\)")
                       .replace("*", r"\*").replace("+", r"\+")):
        parse_noise_spec(spec)


def test_a_per_frame_noise_the_camera_cannot_draw_from_is_refused_by_name():
    sc = load_scenario("paper-gaussian")
    with pytest.raises(TypeError, match="per-frame noise must be a frozen scipy.stats distribution or a mixture.*ndarray"):
        propagate(sc, noise=np.zeros(100), iterations=5)


def test_assumed_terms_are_built_once_per_scenario_and_noise():
    # Scenario.assumed_error_terms memoises per (noise, parameters) on the scenario object: the
    # same immutable terms as a fresh build, other noises and other scenarios their own
    from sls_uq_monitor.scenario import load_scenario, roi_pixel_count
    from sls_thermal_plant.measurement_noise import frame_error_distribution
    sc = load_scenario("paper-uniform")
    terms = sc.assumed_error_terms()
    assert sc.assumed_error_terms() is terms
    fresh = sc.measurement_noise.with_frame_error(frame_error_distribution("uniform", (1.5,)), "uniform") \
        .roi_error_terms(roi_pixel_count())
    assert [(t.what, t.distribution.mean(), t.distribution.std()) for t in terms] == \
        [(t.what, t.distribution.mean(), t.distribution.std()) for t in fresh]
    other = sc.assumed_error_terms("gaussian", (0.3,))
    assert other is not terms and other[0].distribution.std() == 0.3
    assert sc.assumed_error_terms("gaussian", (0.3,)) is other
    changed = sc.with_overrides(thermal_camera={"noise_parameters": [1.0]})
    assert changed.assumed_error_terms()[0].distribution.std() == pytest.approx(1.0 / 3 ** 0.5, rel=1e-12)
