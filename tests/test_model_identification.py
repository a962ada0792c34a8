"""The reduced control model identified from the grid simulator (model_identification): it matches
the grid plant's closed loop, the shipped file is what identification gives, and a model for
other plant parameters is never used silently."""
import contextlib
import dataclasses
import io
import json
import os

import numpy as np
import pytest

from sls_pid_controller.pid import PidState, pid_step
from sls_thermal_plant import model_identification as ident
from sls_thermal_plant.control_model import ControlModel
from sls_uq_monitor import cli
from sls_uq_monitor.analysis import load_scenario, propagate


@pytest.fixture(scope="module")
def fresh():
    return ident.identify(load_scenario("paper-gaussian").plant)


def _grid_nominal_power(scenario):
    """The nominal closed loop on the grid simulator itself (noise off)."""
    from sls_thermal_plant.camera_model import CameraConfig, ThermalCamera
    from sls_graph.geometry import specimen_roi_mask
    from sls_thermal_plant.plant_model import HeatBedPlant
    plant = HeatBedPlant(scenario.plant)
    cam = ThermalCamera(CameraConfig(noise="none"), plant.n)
    roi = specimen_roi_mask(plant.specimen)
    state, out = PidState(), []
    for _ in range(scenario.iterations):
        p, _, state = pid_step(scenario.pid, state, float(cam.true_image(plant.field)[roi].mean()))
        out.append(float(p))
        plant.step(float(p), scenario.dt)
    return np.array(out)


def test_identified_model_follows_the_grid_power_within_a_tenth_of_its_std():
    """Issue #12's target: the nominal power trajectory within 0.1 x the power's std of the grid at
    every tick (the physics-derived model: 1 std off at steady state)."""
    sc = load_scenario("paper-gaussian")
    grid = _grid_nominal_power(sc)
    identified = sc.control_model()
    x, state, model_power = identified.x0, PidState(), []
    for _ in range(sc.iterations):
        p, _, state = pid_step(sc.pid, state, identified.output(x))
        model_power.append(float(p))
        x = identified.step(x, p)
    std = propagate(sc).power[sc.iterations - 1].std()
    assert np.max(np.abs(np.array(model_power) - grid)) <= 0.1 * std
    physics = ControlModel.from_plant(sc.plant, sc.dt)
    x, state, last = physics.x0, PidState(), None
    for _ in range(sc.iterations):
        last, _, state = pid_step(sc.pid, state, physics.output(x))
        x = physics.step(x, last)
    assert abs(float(last) - grid[-1]) > 0.5 * std   # what the identification fixes


def test_shipped_model_is_what_identification_gives(fresh):
    shipped = ident.load_identified(load_scenario("paper-gaussian").plant)
    assert shipped.fingerprint == fresh.fingerprint
    assert shipped.gain == pytest.approx(fresh.gain, rel=1e-12)
    assert shipped.time_constant == pytest.approx(fresh.time_constant, rel=1e-12)
    assert fresh.order == 1
    assert fresh.orders["1"]["validation_rms"] < ident.NEGLIGIBLE_RMS


def test_other_plant_parameters_need_their_own_model(tmp_path, monkeypatch):
    sc = load_scenario("paper-gaussian").with_overrides(thermal_plant={"absorptivity": 0.45})
    with pytest.raises(ident.StaleModelError, match="sls-uq model identify"):
        sc.control_model()
    monkeypatch.setenv("SLS_UQ_MODEL_PATH", str(tmp_path))
    out = io.StringIO()
    yaml = tmp_path / "other.yaml"
    yaml.write_text(sc.yaml_text)
    with contextlib.redirect_stdout(out):
        assert cli.main(["model", "identify", "--config", str(yaml), "--out", str(tmp_path), "--json"]) == 0
    exported = json.loads(out.getvalue())
    model = sc.control_model()
    assert exported["origin"] == model.origin == f"identified {ident.fingerprint(sc.plant)}"
    base = load_scenario("paper-gaussian").control_model()
    # the plant is linear in the power: the gain scales with the absorptivity, the time constant stays
    # (up to the fit's weighting of the unscaled initial transient)
    assert model.gain == pytest.approx(base.gain * 0.45 / 0.49, rel=2e-3)
    assert model.time_constant == pytest.approx(base.time_constant, rel=1e-4)


def test_a_model_file_rewritten_is_read_again(tmp_path, monkeypatch):
    # load_identified caches a file's contents per (mtime, size): a re-identified model is the new one
    # and so is the scenario's control model (cached per identified model) and the analysis's program
    sc = load_scenario("paper-gaussian")
    plant = sc.plant
    shipped = ident.load_identified(plant)
    before = sc.control_model()
    power = propagate(sc, iterations=20).power[19].mean()
    monkeypatch.setenv("SLS_UQ_MODEL_PATH", str(tmp_path))
    path = ident.save(shipped, tmp_path)
    assert ident.load_identified(plant) == shipped
    assert sc.control_model() is sc.control_model() and sc.control_model() == before
    changed = dataclasses.replace(shipped, gain=shipped.gain * 1.5)
    os.utime(ident.save(changed, tmp_path), ns=(path.stat().st_mtime_ns + 10**9,) * 2)
    assert ident.load_identified(plant).gain == shipped.gain * 1.5
    assert sc.control_model().gain == before.gain * 1.5
    # the analysis of the scenario object used before runs the new model, as a freshly loaded one does
    after = propagate(sc, iterations=20).power[19].mean()
    assert after == propagate(load_scenario("paper-gaussian"), iterations=20).power[19].mean()
    assert abs(after - power) > 0.01


def test_fingerprint_ignores_int_vs_float_and_follows_every_parameter():
    sc = load_scenario("paper-gaussian")
    same = sc.with_overrides(thermal_plant={"h_top": 20})
    assert ident.fingerprint(same.plant) == ident.fingerprint(sc.plant)
    assert ident.fingerprint(sc.with_overrides(thermal_plant={"h_top": 20.5}).plant) != ident.fingerprint(sc.plant)


def test_model_rates_are_the_zero_order_hold_of_one_continuous_model():
    sc = load_scenario("paper-gaussian")
    fast = sc.with_overrides(control_rate_hz=64.0).control_model()
    slow = sc.control_model()
    assert fast.a ** 16 == pytest.approx(slow.a, rel=1e-12)
    assert fast.b / (1 - fast.a) == pytest.approx(slow.b / (1 - slow.a), rel=1e-12)
