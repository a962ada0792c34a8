"""`sls-uq tune` (issue #13 item 3): the objective and constraints computed from the exact
distributions agree with a Monte Carlo of the same gains; the command runs end to end (JSON,
params file that the scenario loader and the controller node accept, figure); bad options exit 2
naming the option; one live run of the graph with the tuned params file."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import cli, core as uq
from sls_uq_monitor.analysis import load_scenario, sample_noise, simulate
from sls_uq_monitor.tune import (Criteria, GainSummary, evaluate_gain_sets, pooled_interval, settling,
                                 tuned_params_yaml, with_gains)

# a gain set near what tune chooses for paper-gaussian: clamp mass ~1e-3 at its peak, settles ~tick 90
GAINS = (0.0141496, 0.0571521, 7.10185e-06)


def test_settling_tick_and_interpolated_crossing():
    p = [0.1, 0.5, 0.95, 0.85, 0.92, 0.95]
    s, crossing = settling(p, 0.9)
    assert s == 4 and crossing == pytest.approx(3 + (0.9 - 0.85) / (0.92 - 0.85), abs=1e-12)
    assert settling([0.95, 0.91], 0.9) == (0, 0.0)
    assert settling([0.95, 0.89], 0.9) == (None, math.inf)
    assert settling([0.5, 0.9], 0.9) == (1, 1.0)     # reaching the probability exactly counts


def test_pooled_interval_is_the_mixture_quantile():
    """Against 4e6 pooled samples (quantile sampling error ~1e-3 here) and, for equal components,
    the component's own quantile; a clipped component's atom is found as its point."""
    a, b = uq.evaluate(uq.source(stats.norm(0, 1))), uq.evaluate(uq.source(stats.norm(3, 0.5)))
    lo, hi = pooled_interval([a, b], 0.95)
    rng = np.random.default_rng(3)
    x = np.concatenate((rng.normal(0, 1, 2_000_000), rng.normal(3, 0.5, 2_000_000)))
    ref = np.quantile(x, [0.025, 0.975])
    assert lo == pytest.approx(ref[0], abs=5e-3) and hi == pytest.approx(ref[1], abs=5e-3)
    assert pooled_interval([a, a], 0.9) == pytest.approx(stats.norm.ppf([0.05, 0.95]), abs=1e-6)
    c = uq.evaluate(np.clip(uq.source(stats.norm(0, 1)), -5.0, 1.0))   # 15.9 % at 1.0
    assert pooled_interval([c], 0.95)[1] == pytest.approx(1.0, abs=1e-9)


@pytest.fixture(scope="module")
def gaussian_case():
    """The exact summary of GAINS (with bands) and a 2e5-run Monte Carlo of the same loop (float32)."""
    sc = load_scenario("paper-gaussian")
    summary = evaluate_gain_sets(sc, [GAINS], settle_within=1.0, steady_ticks=20, bands=True)[0]
    scg = with_gains(sc, *GAINS)
    rng = np.random.default_rng(11)
    err, pw = [], []
    for _ in range(8):
        e, p = simulate(scg, sample_noise(scg, 25_000, seed=rng))
        err.append(e.astype(np.float32))
        pw.append(p.astype(np.float32))
    return sc, summary, np.concatenate(err, axis=1), np.concatenate(pw, axis=1)


def test_objective_and_constraints_agree_with_monte_carlo(gaussian_case):
    sc, s, err, pw = gaussian_case
    m = err.shape[1]
    assert isinstance(s, GainSummary) and s.gains == GAINS
    # P(|E_k| <= 1) at every tick within 4.5 binomial standard errors (a floor of 1/m for p ~ 0)
    p_mc = np.mean(np.abs(err) <= 1.0, axis=1)
    se = np.sqrt(np.maximum(p_mc * (1 - p_mc), 1.0 / m) / m)
    assert np.all(np.abs(s.p_within - p_mc) <= 4.5 * se), np.max(np.abs(s.p_within - p_mc) / se)
    # hence the same interpolated crossing within its sampling error (se of P over the slope there)
    k, crossing = settling(s.p_within, 0.9)
    k_mc, crossing_mc = settling(p_mc, 0.9)
    slope = s.p_within[k] - s.p_within[k - 1]
    assert 60 < k < 150 and abs(crossing - crossing_mc) <= 4.5 * se[k] / slope, (crossing, crossing_mc)
    # steady-state band (pooled over the last 20 ticks): batch means over the 8 MC batches
    band_b = [np.diff(np.quantile(pw[-20:, j::8], [0.025, 0.975]))[0] for j in range(8)]
    band_mc = np.diff(np.quantile(pw[-20:], [0.025, 0.975]))[0]
    band_se = np.std(band_b, ddof=1) / math.sqrt(8)
    assert abs(s.steady_band - band_mc) <= 4 * band_se + 2e-4, (s.steady_band, band_mc, band_se)
    # the per-tick 90 % bands: the MC fraction inside each is 0.90 within 4.5 standard errors plus
    # the exact method's clamp linearisation (measured: 4.2e-3 for the power at tick 132, after the
    # clamp's peak mass; a wrong level would be off by >= 0.05)
    for name, x, slack in (("error", err, 2e-3), ("power", pw, 5e-3)):
        b = s.bands90[name]
        inside = np.mean((x >= b[:, :1]) & (x <= b[:, 1:]), axis=1)
        dev = np.abs(inside - 0.9)
        assert np.all(dev <= 4.5 * math.sqrt(0.09 / m) + slack), (name, np.argmax(dev), dev.max())


def test_clamp_mass_is_the_clipped_results_atoms(gaussian_case):
    """Clamp mass = P(P <= p_min) + P(P >= p_max) from the clipped power's atoms. Where no earlier
    tick has clamped (the power's law is exact there) it agrees with MC within 4.5 standard errors;
    later the exact method's statistical linearisation keeps the tail Gaussian while the
    anti-windup thins it, so its clamp mass is conservative (measured ~2x MC's at the peak)."""
    sc, s, err, pw = gaussian_case
    m = pw.shape[1]
    mc = np.mean((pw <= sc.pid.p_min) | (pw >= sc.pid.p_max), axis=1)
    se = np.sqrt(np.maximum(mc, 1.0 / m) / m)
    first = int(np.argmax(s.clamp_mass > 1e-5))
    assert first > 0 and np.abs(s.clamp_mass[first] - mc[first]) <= 4.5 * se[first]
    assert np.all(s.clamp_mass >= mc - 4.5 * se)

    # both atoms, at tick 0 (one noise draw, nothing clamped before): against the analytic law
    sc2 = load_scenario("paper-gaussian").with_overrides(pid_controller={"p_min": 0.2, "p_max": 0.3,
                                                                                     "safe_power": 0.2})
    d = evaluate_gain_sets(sc2, [(0.1, 0.05, 5e-5)], steady_ticks=1)[0]
    # P_0 = Kp E_0 + Ki E_0 dt, E_0 = 2.5 - eps, eps ~ N(0, 0.5^2)
    g = 0.1 + 0.05 * 0.25
    e0 = 167.5 - load_scenario("paper-gaussian").control_model().output(
        load_scenario("paper-gaussian").control_model().x0)
    u = stats.norm(g * e0, g * 0.5)
    assert d.clamp_mass[0] == pytest.approx(u.cdf(0.2) + u.sf(0.3), abs=1e-9)


def _run(argv, capsys):
    code = cli.main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_tiny_tuning_run_end_to_end(tmp_path, capsys, ros_context):
    """A 2 x 2 grid (Kd fixed) on a 120-tick horizon: JSON, params file, figure; the params file loads
    as a scenario and as the controller node's parameters with exactly the chosen gains."""
    code, out, err = _run(["tune", "--iterations", "120", "--grid", "2", "--kp", "0.014,0.03", "--ki", "0.057,0.07",
                           "--kd", "7e-6,7e-6", "--refine-evals", "3", "--verify-samples", "20000",
                           "--out", str(tmp_path), "--json", "--no-progress"], capsys)
    assert code == 0, err
    r = json.loads(out)
    for key in ("kp", "ki", "kd", "params_file", "objective", "constraints", "evaluated", "seconds",
                "scenario_gains", "chosen", "monte_carlo", "figure"):
        assert key in r, key
    assert r["evaluated"] >= 5 and r["feasible"] and r["monte_carlo"]["agrees"]
    assert r["monte_carlo"]["samples"] == 20000
    own, chosen = r["scenario_gains"], r["chosen"]
    assert (r["kp"], r["ki"], r["kd"]) == (chosen["kp"], chosen["ki"], chosen["kd"]) != (0.1, 0.05, 5e-5)
    assert chosen["settling_tick"] < own["settling_tick"]
    assert chosen["steady_band"] <= r["constraints"]["steady_band_max_W"] == pytest.approx(own["steady_band"])
    assert chosen["max_clamp_mass"] <= 1e-3
    sc = load_scenario(r["params_file"])
    assert (sc.pid.kp, sc.pid.ki, sc.pid.kd) == (r["kp"], r["ki"], r["kd"])
    assert sc.iterations == 120 and sc.name == "paper-gaussian-tuned"
    text = open(r["params_file"]).read()
    assert text.startswith("# Tuned by `sls-uq tune") and "W/degC" in text     # header, comments kept
    with open(r["figure"], "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"

    from sls_pid_controller.controller_node import PidControllerNode
    node = PidControllerNode(cli_args=["--ros-args", "--params-file", r["params_file"]])
    try:
        assert (node.cfg.kp, node.cfg.ki, node.cfg.kd) == (r["kp"], r["ki"], r["kd"])
        assert node.iterations == 120
    finally:
        node.destroy_node()


def test_infeasible_objective_exits_1_and_says_why(tmp_path, capsys):
    """Uniform +-1.5 degC noise: P(|E| <= 1) <= 2/3 for any gains, so P >= 0.9 is never reached."""
    code, out, err = _run(["tune", "--config", "paper-uniform", "--iterations", "60", "--grid", "1",
                           "--refine-evals", "0", "--verify-samples", "0", "--no-figure", "--out", str(tmp_path),
                           "--no-progress"], capsys)
    assert code == 1
    assert "no analysed gain set meets" in err and "measurement noise" in err
    assert not list(tmp_path.glob("*.yaml"))


def test_params_yaml_keeps_tiny_and_zero_gains_doubles(tmp_path):
    """Gains are written without exponents and with a '.', so both PyYAML and rcl read doubles."""
    sc = load_scenario("paper-uniform")
    from sls_uq_monitor.scenario import scenario_path
    text = tuned_params_yaml(sc, scenario_path("paper-uniform").read_text(), (0.0, 1.5e-7, 12.0), ["x"])
    assert "kp: 0.0 " in text and "ki: 0.00000015 " in text and "kd: 12.0 " in text
    from sls_uq_monitor.scenario import parse_scenario
    back = parse_scenario(text)
    assert (back.pid.kp, back.pid.ki, back.pid.kd) == (0.0, 1.5e-7, 12.0) and back.iterations == 200


@pytest.mark.parametrize("argv, option", [
    (["--bogus"], "--bogus"),
    (["--kp", "0.2,0.1"], "--kp"),
    (["--ki", "nan,1"], "--ki"),
    (["--kd", "-1,1"], "--kd"),
    (["--kp", "0.1"], "--kp"),
    (["--grid", "-3"], "--grid"),
    (["--settle-probability", "1.5"], "--settle-probability"),
    (["--settle-within", "-1"], "--settle-within"),
    (["--max-clamp-mass", "nan"], "--max-clamp-mass"),
    (["--max-band", "0"], "--max-band"),
    (["--verify-samples", "-5"], "--verify-samples"),
    (["--iterations", "abc"], "--iterations"),
])
def test_bad_options_exit_2_naming_the_option(argv, option, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["tune", *argv])
    assert exc.value.code == 2
    assert option in capsys.readouterr().err


def test_help_explains_every_option():
    parser = cli.build_parser().subcommands["tune"]
    text = parser.format_help()
    for action in parser._actions:
        for opt in action.option_strings:
            assert opt in text
        assert action.help and len(action.help) > 10, action.option_strings
    assert "settling tick" in text and "clamp mass" in text


def test_criteria_band_limit():
    assert Criteria().band_limit(0.25) == 0.25
    assert Criteria(band_tolerance=1.2).band_limit(0.25) == pytest.approx(0.3)
    assert Criteria(max_band=0.1, band_tolerance=5).band_limit(0.25) == 0.1


@pytest.mark.slow
def test_verify_live_run_lies_in_the_predicted_bands(tmp_path):
    """The one live-graph test, `sls-uq tune` in its own process (the runner initialises rclpy):
    tune on a 60-tick horizon (grid 1: the scenario's gains, so the set is known feasible), then
    run the graph with the params file and check the recorded bag against the predicted bands."""
    proc = subprocess.run([sys.executable, "-m", "sls_uq_monitor", "tune", "--iterations", "60", "--grid", "1",
                           "--refine-evals", "0", "--settle-within", "1.5", "--settle-probability", "0.6",
                           "--steady-ticks", "10", "--verify-samples", "0", "--verify-live", "--no-figure",
                           "--out", str(tmp_path), "--json", "--no-progress"],
                          capture_output=True, text=True, timeout=300)
    code, r = proc.returncode, json.loads(proc.stdout)
    live = r["live"]
    assert "error" not in live, live
    assert live["live_ticks"] == 60
    assert code == 0 and live["ok"], live
    assert 0.75 <= live["error_fraction_in_band"] <= 1.0 and 0.75 <= live["power_fraction_in_band"] <= 1.0


def test_screening_is_the_exact_figures_for_gaussian_noise():
    """The grid's batched screening vs the exact per-set analysis (paper-gaussian, 3 sets, 80 ticks):
    per-tick P(|E| <= 1), 95 % power band and clamp mass equal to 1e-12; the screened steady band
    bounds the exact pooled band from above."""
    from sls_uq_monitor.tune import screen_gain_sets
    sc = load_scenario("paper-gaussian").with_overrides(iterations=80)
    gains = [(0.1, 0.05, 5e-5), (0.03, 0.06, 1e-5), (0.3, 0.1, 1e-3)]
    screened = screen_gain_sets(sc, gains)
    exact = evaluate_gain_sets(sc, gains)
    for a, b in zip(screened, exact):
        assert a.method.startswith("screened: closed form") and b.method == "exact"
        assert np.max(np.abs(a.p_within - b.p_within)) <= 1e-12
        assert np.max(np.abs(a.power_band95 - b.power_band95)) <= 1e-12
        assert np.max(np.abs(a.clamp_mass - b.clamp_mass)) <= 1e-12
        assert b.steady_band <= a.steady_band + 1e-12
