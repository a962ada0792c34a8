"""Unit tests of the pure models against analytic references."""
import math

import numpy as np
import pytest
from scipy import stats

from sls_graph.geometry import TensileSpecimen, overlap_matrix, specimen_roi_mask
from sls_pid_controller.pid import PidConfig, PidState, pid_step
from sls_thermal_plant.camera_model import CameraConfig, ThermalCamera
from sls_thermal_plant.measurement_noise import frame_error_distribution
from sls_thermal_plant.control_model import ControlModel
from sls_thermal_plant.plant_model import HeatBedPlant, PlantParams
from sls_thermal_plant.scan_path import HatchPath


# --- geometry -------------------------------------------------------------------------------
def test_specimen_area_matches_its_dimensions():
    s = TensileSpecimen()
    taper = (s.total_length - 2 * s.grip_length - s.gauge_length) / 2
    expected = 2 * s.grip_length * s.grip_width + s.gauge_length * s.gauge_width \
        + 2 * taper * (s.grip_width + s.gauge_width) / 2
    assert s.area_mm2() == pytest.approx(expected, rel=1e-6)


def test_hatch_path_covers_the_layer_at_the_scan_speed():
    s = TensileSpecimen()
    path = HatchPath(s, hatch_mm=0.175, speed_mm_s=450.0)
    n_lines = int(s.total_length / 0.175)
    # hatch lines sweep the area once; the joins between lines add one hatch distance each
    assert path.layer_length_mm == pytest.approx(s.area_mm2() / 0.175 + (n_lines - 1) * 0.175, rel=2e-3)
    t = np.linspace(0, path.layer_time_s, 20001, endpoint=False)  # the next layer starts over
    x, y = path.position(t)
    outside = np.abs(y - s.centre[1]) - s.half_width(x)
    assert outside.max() < 0.5 * 0.175  # only the joins at the outline's corners cut a hair outside
    step = np.hypot(np.diff(x), np.diff(y))
    assert step.max() == pytest.approx(450.0 * (t[1] - t[0]), rel=1e-6)  # never faster than the scan speed


def test_overlap_matrix_averages_exactly():
    out_edges = np.array([0.0, 2.5, 7.0, 9.0])
    in_edges = np.linspace(0, 9, 10)
    f = np.arange(9.0)  # piecewise constant on unit cells
    W = overlap_matrix(out_edges, in_edges)
    assert W.sum(axis=1) == pytest.approx(np.ones(3))
    assert W @ f == pytest.approx([(0 + 1 + 0.5 * 2) / 2.5, (0.5 * 2 + 3 + 4 + 5 + 6) / 4.5, (7 + 8) / 2])


def test_roi_mask_covers_the_specimen():
    mask = specimen_roi_mask()
    assert mask.shape == (24, 32)
    assert mask[:, 0].any() and mask[:, -1].any()     # the specimen spans the print area
    assert not mask[0].any() and not mask[-1].any()    # and is narrow in y
    assert 90 <= mask.sum() <= 130


# --- plant ----------------------------------------------------------------------------------
def test_laser_deposits_the_energy_of_eq5():
    plant = HeatBedPlant()
    p = plant.params
    q = plant._deposit(0.0, 0.25, 2.0)  # J/m^2
    cell_area = (p.cell_mm * 1e-3) ** 2
    expected = p.absorptivity * p.depth_fraction * 2.0 * 0.25
    assert q.sum() * cell_area == pytest.approx(expected, rel=1e-9)
    # eq. 5 integrated over z in [0, d]: compare with numerical quadrature of its z-profile
    from scipy.integrate import quad
    dp = p.penetration_depth
    zint, _ = quad(lambda z: math.exp(-2 * z ** 2 / dp ** 2), 0, p.layer_depth)
    assert p.depth_fraction == pytest.approx(zint / dp, rel=1e-10)


def test_uniform_field_relaxes_exponentially_to_the_heater_temperature():
    plant = HeatBedPlant()
    p = plant.params
    for _ in range(8):
        plant.step(0.0, 0.25)
    expected = p.heater_temperature + (p.initial_temperature - p.heater_temperature) * math.exp(-2.0 / p.time_constant)
    assert plant.field == pytest.approx(np.full_like(plant.field, expected), abs=1e-12)


def test_lateral_diffusion_spreads_a_blob_like_the_heat_kernel():
    # no losses: a Gaussian blob's variance grows by 2*alpha*t per axis (analytic heat kernel)
    p = PlantParams(h_top=1e-9, h_cake=0.0, heater_temperature=0.0, initial_temperature=0.0, substeps=200,
                    conductivity=2.0)
    plant = HeatBedPlant(p)
    c = (np.arange(plant.n) + 0.5) * p.cell_mm
    X, Y = np.meshgrid(c, c)
    s0 = 3.0  # mm
    plant.field[:] = np.exp(-((X - 45) ** 2 + (Y - 45) ** 2) / (2 * s0 ** 2))
    t = 4.0
    for _ in range(4):
        plant.step(0.0, t / 4)
    w = plant.field / plant.field.sum()
    var_x = float((w * (X - 45) ** 2).sum())
    expected = s0 ** 2 + 2 * plant.alpha * 1e6 * t  # mm^2
    assert var_x == pytest.approx(expected, rel=0.01)
    assert var_x - s0 ** 2 > 0.5  # the test would see a missing diffusion term


def test_plant_never_applies_more_than_the_laser_limit():
    a, b = HeatBedPlant(), HeatBedPlant()
    a.step(50.0, 0.25)
    b.step(2.3, 0.25)
    assert np.array_equal(a.field, b.field)
    with pytest.raises(ValueError, match="finite"):
        a.step(float("nan"), 0.25)


@pytest.mark.parametrize("kwargs, match", [
    ({"density": -1.0}, "density"), ({"absorptivity": 1.5}, "absorptivity"), ({"cell_mm": 0.7}, "cell_mm"),
    ({"substeps": 0}, "substeps"), ({"h_top": 0.0, "h_cake": 0.0}, "h_top"),
])
def test_plant_rejects_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PlantParams(**kwargs)


# --- camera ---------------------------------------------------------------------------------
def test_camera_pixel_means_of_a_step_field():
    cam = ThermalCamera(CameraConfig(noise="none"), 90)
    field = np.where(np.arange(90) < 44, 100.0, 200.0)[None, :].repeat(90, axis=0)  # step at x = 44 mm
    img = cam.true_image(field)
    width = 90 / 32  # pixel 15 spans [42.1875, 45] mm
    left = (44 - 15 * width) / width
    assert img[:, 15] == pytest.approx(np.full(24, 100 * left + 200 * (1 - left)), abs=1e-9)
    assert np.all(img[:, :15] == pytest.approx(100.0)) and np.all(img[:, 16:] == pytest.approx(200.0))


def test_camera_image_rows_run_from_the_top():
    cam = ThermalCamera(CameraConfig(noise="none"), 90)
    field = np.zeros((90, 90))
    field[-10:] = 1.0  # top 10 mm of the print area (rows are y from the bottom)
    img = cam.true_image(field)
    assert img[0].min() == pytest.approx(1.0) and img[-1].max() == 0.0


@pytest.mark.parametrize("name, params, dist", [
    ("gaussian", (), stats.norm(0, 0.5)), ("uniform", (), stats.uniform(-1.5, 3.0)),
    ("laplace", (0.0, 0.3), stats.laplace(0.0, 0.3)),
])
def test_frame_error_follows_the_configured_distribution(name, params, dist):
    cam = ThermalCamera(CameraConfig(noise=name, noise_parameters=params, seed=7), 90)
    eps = np.array([cam.frame_error(k) for k in range(4000)])
    assert stats.kstest(eps, dist.cdf).pvalue > 1e-3
    assert cam.frame_error(123) == ThermalCamera(CameraConfig(noise=name, noise_parameters=params, seed=7), 90) \
        .frame_error(123)


def test_frames_are_reproducible_and_seed_dependent():
    field = np.full((90, 90), 165.0)
    a = ThermalCamera(CameraConfig(seed=1, pixel_noise_std=0.1, quantization=0.01), 90)
    b = ThermalCamera(CameraConfig(seed=1, pixel_noise_std=0.1, quantization=0.01), 90)
    c = ThermalCamera(CameraConfig(seed=2, pixel_noise_std=0.1, quantization=0.01), 90)
    fa = a.frame(field, 5)
    assert fa.dtype == np.float32 and fa.shape == (24, 32)
    assert np.array_equal(fa, b.frame(field, 5))
    assert not np.array_equal(fa, c.frame(field, 5))
    assert np.allclose(np.round(fa.astype(float) / 0.01) * 0.01, fa, atol=1e-4)
    residual = fa - fa.mean()
    assert 0.07 < residual.std() < 0.13  # per-pixel noise 0.1 degC


@pytest.mark.parametrize("kwargs, match", [
    ({"refresh_rate_hz": 3.0}, "refresh_rate_hz"), ({"noise": "nonsense"}, "unknown noise"),
    ({"noise": "gaussian", "noise_parameters": (-1.0,)}, "sigma"), ({"pixel_noise_std": -0.1}, "pixel_noise_std"),
    ({"noise": "norm", "noise_parameters": (0.0, 0.5, 1.0, 2.0)}, "rejects"),
])
def test_camera_rejects_bad_configuration(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CameraConfig(**kwargs)


def test_measurement_noise_none_and_presets():
    assert frame_error_distribution("none") is None
    assert frame_error_distribution("gaussian").std() == pytest.approx(0.5)
    assert frame_error_distribution("uniform").support() == pytest.approx((-1.5, 1.5))


# --- PID --------------------------------------------------------------------------------------
def test_pid_matches_a_hand_computed_sequence():
    cfg = PidConfig(dt=0.25)
    s = PidState()
    p0, e0, s = pid_step(cfg, s, 165.0)
    assert e0 == 2.5 and p0 == pytest.approx(0.1 * 2.5 + 0.05 * 2.5 * 0.25)
    p1, e1, s = pid_step(cfg, s, 165.5)
    assert p1 == pytest.approx(0.1 * 2.0 + 0.05 * (2.5 + 2.0) * 0.25 + 5e-5 * (2.0 - 2.5) / 0.25)


def test_pid_never_leaves_the_clamp_and_does_not_wind_up():
    cfg = PidConfig(dt=0.25)
    s = PidState()
    for _ in range(400):  # long saturation at the top: a cold measurement
        p, _, s = pid_step(cfg, s, 20.0)
        assert 0.0 <= p <= 2.3
    assert cfg.ki * s.integral <= 2.3 + 1e-9  # back-calculation keeps the integral at the limit
    p, _, s = pid_step(cfg, s, 168.0)  # the error changes sign: output leaves saturation at once
    assert p < 2.3
    for m in (1e9, -1e9, 1e300):
        p, _, _ = pid_step(cfg, PidState(), m)
        assert 0.0 <= p <= 2.3


def test_pid_runs_unchanged_on_sample_arrays():
    cfg = PidConfig(dt=0.25)
    rng = np.random.default_rng(0)
    meas = 165 + rng.normal(0, 3, size=(30, 5))
    s_arr = PidState()
    out = []
    for k in range(30):
        p, _, s_arr = pid_step(cfg, s_arr, meas[k])
        out.append(p)
    for j in range(5):
        s = PidState()
        for k in range(30):
            p, _, s = pid_step(cfg, s, float(meas[k, j]))
            assert p == out[k][j]


@pytest.mark.parametrize("kwargs, match", [
    ({"kp": -0.1}, "kp"), ({"ki": -1.0}, "ki"), ({"p_max": 0.0}, "p_max"), ({"dt": 0.0}, "dt"),
    ({"kd": float("nan")}, "kd"), ({"p_min": -1.0}, "p_min"),
])
def test_pid_rejects_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PidConfig(**kwargs)


# --- the loop ---------------------------------------------------------------------------------
def _grid_loop(iterations=200, dt=0.25):
    """Nominal closed loop on the grid simulator (noise off)."""
    plant = HeatBedPlant()
    cam = ThermalCamera(CameraConfig(noise="none"), plant.n)
    roi = specimen_roi_mask()
    cfg, s = PidConfig(dt=dt), PidState()
    temps, errors, powers = [], [], []
    for _ in range(iterations):
        y = float(cam.true_image(plant.field)[roi].mean())
        p, e, s = pid_step(cfg, s, y)
        temps.append(y), errors.append(e), powers.append(float(p))
        plant.step(float(p), dt)
    return np.array(temps), np.array(errors), np.array(powers)


@pytest.fixture(scope="module")
def grid_run():
    return _grid_loop()


def test_control_model_tracks_the_grid_simulator_within_0p1_degC(grid_run):
    temps, _, powers = grid_run
    model = ControlModel.from_plant(PlantParams(), 0.25)
    x, cfg, s = model.x0, PidConfig(dt=0.25), PidState()
    predicted = []
    for _ in range(200):
        y = model.output(x)
        predicted.append(y)
        p, _, s = pid_step(cfg, s, y)
        x = model.step(x, p)
    assert np.max(np.abs(np.array(predicted) - temps)) < 0.1


def test_nominal_grid_loop_reproduces_the_paper(grid_run):
    _, errors, powers = grid_run
    assert errors[0] == pytest.approx(2.5, abs=0.2)
    assert abs(errors[150]) < 0.1
    assert np.all((powers >= 0) & (powers <= 2.3))
    assert 0 < powers[0] <= 0.3
    assert powers[199] == pytest.approx(2.0, abs=0.15)


def test_models_and_analysis_import_without_ros():
    import subprocess
    import sys
    code = ("import sys; import sls_thermal_plant.plant_model, sls_thermal_plant.camera_model, "
            "sls_thermal_plant.control_model, sls_pid_controller.pid, sls_pid_controller.measurement, "
            "sls_uq_monitor.analysis; print('rclpy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
