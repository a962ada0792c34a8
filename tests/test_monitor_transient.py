"""Issue #14 item 6: the tracking-error diagnostic separates the designed start-up transient from
a fault (rules in ``sls_uq_monitor.monitor.health``)."""
from helpers import GAUSSIAN_YAML
from monitor_helpers import run_live_graph
from rclpy.parameter import Parameter
from sls_uq_monitor.monitor.health import ERROR, OK, TRACKING_WINDOW, WARN, Health
from sls_uq_monitor.monitor.ticks import COUNTERS

LIMITS = {"error_limit": 2.5, "error_exceedance_warn": 0.05, "error_exceedance_error": 0.25,
          "power_interval_warn": 0.5, "power_interval_error": 1.0, "problem_hold_ticks": 20}
COUNTS = dict.fromkeys(COUNTERS, 0)
NAME = "uq_monitor: tracking error"


def tracking_levels(rows):
    """The tracking-error status a fresh Health grades for every status row, in tick order."""
    h = Health(LIMITS)
    out = []
    for row in rows:
        s = next(x for x in h.statuses(row, int(row["tick"]), COUNTS) if x.name == NAME)
        out.append((int(row["tick"]), s.level, s.message))
    return out


def row(tick, mean, live, std=0.5, cdf=0.5):
    keys = ("error_ci95_lo", "error_ci95_hi", "power_mean", "power_std")
    return {**dict.fromkeys(keys, 0.0), "tick": tick, "error_mean": mean, "error_std": std, "live_error": live,
            "live_error_cdf": cdf, "p_error_exceeds": 0.5 if abs(mean) > 2.0 else 0.0, "power_ci95_lo": 1.0,
            "power_ci95_hi": 1.1, "tracked_sources": 3}


def test_the_start_up_transient_on_its_nominal_trajectory_is_ok():
    rows = [row(k, 2.6 * 0.8 ** k, 2.6 * 0.8 ** k + (0.4 if k % 2 else -0.4)) for k in range(30)]
    out = tracking_levels(rows)
    assert all(level == OK for _, level, _ in out), out
    assert out[0][2].startswith("start-up transient (expected): P(|E - E_nom| > 2.5 degC) = 0.00 %")
    assert out[-1][2].startswith("tracking as expected:")


def test_a_live_error_off_the_nominal_warns_then_errors():
    rows = [row(k, 0.0, 4.0) for k in range(TRACKING_WINDOW)]
    levels = [level for _, level, _ in tracking_levels(rows)]
    assert levels[0] == OK and levels[1] == WARN and levels[-1] == ERROR   # 1/20 within 5 %, 2/20 above
    assert tracking_levels(rows)[-1][2].startswith("tracking error off the nominal:")
    # a tick without a measured temperature is not counted; a repeated row counts once
    h = Health(LIMITS)
    for _ in range(5):
        h.statuses(row(3, 0.0, 4.0), 3, COUNTS)
    assert h.statuses(row(4, 0.0, 9.0, cdf=-1.0), 4, COUNTS)[0].level == OK


def test_a_predicted_spread_beyond_the_limit_is_still_an_error():
    [(_, level, message)] = tracking_levels([row(0, 0.0, 0.0, std=2.5)])
    assert level == ERROR and "P(|E - E_nom| > 2.5 degC) = 31.73 %" in message


def test_a_normal_live_run_raises_no_tracking_warning_at_any_tick(ros_context):
    _, probe, _ = run_live_graph(60, seed=3)
    assert len(probe.status) >= 60
    out = tracking_levels(probe.status)
    assert [t for t, level, _ in out if level != OK] == [], [x for x in out if x[1] != OK][:3]
    assert out[0][2].startswith("start-up transient (expected)")
    published = [s for s in probe.monitor_statuses() if s.name == NAME]
    assert published and all(s.level == b"\x00" for s in published), {s.message for s in published}


def test_a_plant_that_cannot_reach_the_setpoint_still_raises_the_tracking_error(ros_context, tmp_path):
    # the plant absorbs a third of the power the monitor's model assumes and its bed heater holds
    # 5 degC less: the power saturates at p_max and the error grows to ~6 degC, off the nominal
    # trajectory (which the monitor, built from the unchanged scenario, still predicts)
    weak = tmp_path / "weak_plant.yaml"
    weak.write_text(GAUSSIAN_YAML.read_text().replace("absorptivity: 0.49", "absorptivity: 0.15", 1)
                    .replace("heater_temperature: 164.25", "heater_temperature: 159.0", 1))
    assert weak.read_text() != GAUSSIAN_YAML.read_text()
    _, probe, _ = run_live_graph(
        60, seed=3, yaml=weak, monitor_overrides=[Parameter("scenario_file", value=str(GAUSSIAN_YAML))])
    out = tracking_levels(probe.status)
    assert out[-1][1] == ERROR, out[-1]
    published = [s for s in probe.monitor_statuses() if s.name == NAME]
    assert any(s.level == b"\x02" for s in published)


def test_camera_noise_far_above_the_assumption_warns_after_the_transient(ros_context, tmp_path):
    # the camera's noise std is 1.5 degC, three times the 0.5 degC the monitor assumes
    noisy = tmp_path / "noisy_camera.yaml"
    noisy.write_text(GAUSSIAN_YAML.read_text().replace("noise_parameters: [0.5]", "noise_parameters: [1.5]", 1))
    assert noisy.read_text() != GAUSSIAN_YAML.read_text()
    _, probe, _ = run_live_graph(
        200, seed=7, yaml=noisy, monitor_overrides=[Parameter("scenario_file", value=str(GAUSSIAN_YAML))])
    out = tracking_levels(probe.status)
    late = [level for tick, level, _ in out if tick >= 60]   # well after the start-up transient
    assert sum(level >= WARN for level in late) > len(late) // 4, out[-1]
