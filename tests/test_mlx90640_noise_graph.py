"""noise: mlx90640 in the live graph (separate processes): the run completes, the controller's
measurement carries the run's emissivity offset, and the recorded monitor is reproduced offline
(``analysis.propagate`` with the monitor's options, as `sls-uq compare` does) in every tick."""
import math
import subprocess
import sys

import numpy as np
import pytest

from helpers import REPO
from sls_graph.geometry import specimen_roi_mask
from sls_graph.topics import EEPROM_TOPIC, RAW_TOPIC
from sls_uq_monitor import bag as bags
from sls_pid_controller.pid import PidState, pid_step
from sls_thermal_plant.camera_model import CameraConfig, ThermalCamera
from sls_thermal_plant.plant_model import HeatBedPlant
from sls_uq_monitor import compare
from sls_uq_monitor.analysis import propagate
from sls_uq_monitor.bag import open_run

TICKS = 60


@pytest.fixture(scope="module")
def mlx_bag(tmp_path_factory):
    bag = tmp_path_factory.mktemp("mlx") / "run"
    proc = subprocess.run([sys.executable, "-m", "sls_uq_monitor", "run", "--config", "mlx90640",
                           "--iterations", str(TICKS), "--bag", str(bag), "--no-progress"],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return bag


def test_the_run_measures_through_the_sensor(mlx_bag):
    run = open_run(mlx_bag)
    sc = run.scenario
    assert sc.camera.noise == "mlx90640" and run.n_ticks == TICKS
    assert sum(1 for _ in bags.iter_raw(mlx_bag, [RAW_TOPIC])) == TICKS
    assert sum(1 for _ in bags.iter_raw(mlx_bag, [EEPROM_TOPIC])) == 1
    # the live graph is the pure models' loop (grid plant, the run's ADC-level camera -- camera seed 1's
    # emissivity and reflected temperature -- and the PID): the same measurements and powers up to
    # ADC words flipped by the float32 field on the wire (one word moves the ROI mean by <= 0.27/108 degC)
    plant = HeatBedPlant(sc.plant)
    cam, ideal = ThermalCamera(sc.camera, plant.n), ThermalCamera(CameraConfig(noise="none"), plant.n)
    roi = specimen_roi_mask(plant.specimen)
    state, measured, powers, offsets = PidState(), [], [], []
    for k in range(TICKS):
        m_k = float(cam.frame(plant.field, k)[roi].mean())
        offsets.append(m_k - float(ideal.true_image(plant.field)[roi].mean()))
        p_k, _, state = pid_step(sc.pid, state, m_k)
        measured.append(m_k)
        powers.append(float(p_k))
        plant.step(float(p_k), sc.dt)
    assert np.max(np.abs(run.measured - measured)) < 0.01, np.max(np.abs(run.measured - measured))
    assert np.max(np.abs(run.power - powers)) < 0.01
    # the per-run offset: measured minus the noise-free ROI mean, over the last 30 ticks, is the
    # emissivity / reflected-temperature term's value for this run's draw within the fit error, the
    # dithered rounding's bias bound, the T-dependence over the transient (|T - T_op| < 1.5 degC) and
    # 4 std of the per-tick terms' mean
    m = sc.sensor_error_model()
    eps, tr = sc.camera.sensor.run_draw(sc.camera.seed)
    offset = m.d0 + m.emissivity_slope * (eps - 0.95) + m.reflected_slope * (tr - sc.camera.sensor.nominal_tr())
    d = np.array(offsets[30:])
    tick_std = math.hypot(m.quantisation_std, m.pixel_noise_std)
    tol = m.fit_error + 0.021 * m.mean_step + 1.5 * m.temperature_slope + 4 * tick_std / math.sqrt(d.size)
    assert abs(d.mean() - offset) < tol, (d.mean(), offset, tol)
    assert abs(offset) > 0.1                       # (seed 1 draws eps 0.9551: +0.46 degC)


def test_the_recorded_monitor_is_reproduced_offline(mlx_bag):
    run = open_run(mlx_bag)
    scenario = run.scenario
    offline = propagate(scenario, **compare.monitor_options(scenario))
    res = compare._compare_monitor(run, offline, scenario)
    for name in ("error", "power"):
        r = res[name]
        assert r["ticks_matched"] == TICKS
        assert r["max_abs_quantile_diff"] <= 1e-9, r
        assert r["max_abs_mean_diff"] <= 1e-9 and r["max_abs_std_diff"] <= 1e-9, r
    assert np.all(np.isfinite(run.power))


def test_sls_uq_compare_reproduces_the_run(mlx_bag, tmp_path):
    # the CLI end to end (--quick: 200 000 MC runs, ~15 s): the recorded monitor is reproduced
    # exactly, and the offline distributions agree with plain Monte Carlo of the same sources
    # (per-run ones drawn once per MC run) within 2x the MC's own W1 sampling error at every tick
    # (measured: ratio <= 1.22)
    import json
    proc = subprocess.run([sys.executable, "-m", "sls_uq_monitor", "compare", str(mlx_bag), "--quick", "--no-figures",
                           "--no-progress", "--json", "--out", str(tmp_path / "report")],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    for name in ("error", "power"):
        m = rep["monitor"][name]
        assert m["ticks_matched"] == TICKS and m["max_abs_quantile_diff"] <= 1e-9, m
        assert rep["per_tick_w1"]["summary"][f"{name}_max_ratio_to_expected"] < 2.0, rep["per_tick_w1"]["summary"]
    assert rep["table1"]["ground_truth"]["agrees"] and rep["table1"]["ground_truth"]["power_agrees"]


def test_the_per_run_offset_is_no_noise_alarm(mlx_bag):
    """The run's emissivity offset (+0.46 degC, a per-run term) is shared by every innovation: the
    monitor's noise check tests it against the per-run range and the rest as per-tick noise, so
    the live run raises no noise alarm (counting every term as per-tick noise alarmed at tick 42)."""
    from sls_graph import uq_wire
    from sls_graph.topics import UQ_STATUS_TOPIC
    flags = open_run(mlx_bag).uq_field(UQ_STATUS_TOPIC, "flags").astype(int)
    assert flags.size == TICKS and not np.any(flags & uq_wire.NOISE_INCONSISTENT)
