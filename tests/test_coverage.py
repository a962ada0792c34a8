"""Calibration of the monitor's bands on the loop they predict (issue #12): live error AND live power
inside the twin's central 90 % band on 90 % of ticks, below its median on 50 %, pooled over seeds.

* the twin against its own model as the plant, 200 seeds x 1500 ticks (vectorised over seeds):
  pooled figures within a few binomial standard errors -- any error in the twin's distributions
  (a biased mean, a wrong spread) shows;
* the grid plant (coverage_check, the loop the live graph runs): a short pooled run; with the
  physics-derived model's 1-std power bias the live power lay below the predicted median on 16 %
  of ticks (issue #12's measurement over 1500 live ticks), far outside the bounds asserted here.
  The full 8 seeds x 1500 ticks figures are in the README."""
import numpy as np
import pytest

from sls_pid_controller.pid import PidState
from sls_uq_monitor import coverage_check
from sls_uq_monitor.analysis import load_scenario, loop_step


@pytest.mark.parametrize("name", ["paper-gaussian", "paper-uniform"])
def test_twin_bands_are_calibrated_over_many_seeds(name):
    sc = load_scenario(name)
    ticks, seeds = 1500, 200
    bands = coverage_check.predicted_bands(sc, ticks)
    model, terms = sc.control_model(), sc.assumed_error_terms()
    rng = np.random.default_rng(7)
    x, state = np.full(seeds, model.x0), PidState()
    inside = below = 0
    for k in range(ticks):
        noise = sum(t.distribution.rvs(size=seeds, random_state=rng) for t in terms)
        x, state, e, p = loop_step(model, sc.pid, x, state, noise)
        b = bands[k]
        inside += np.array([np.sum((e >= b[0]) & (e <= b[2])), np.sum((p >= b[3]) & (p <= b[5]))])
        below += np.array([np.sum(e < b[1]), np.sum(p < b[4])])
    n = ticks * seeds
    # binomial standard errors over 3e5 ticks: 0.05 % / 0.09 %; power ticks are correlated within a
    # seed (std of one run's below-median share ~0.05, so ~0.4 % over 200 seeds): allow 1 %
    assert np.all(np.abs(inside / n - 0.90) < 0.01), inside / n
    assert np.all(np.abs(below / n - 0.50) < 0.015), below / n


def test_grid_plant_power_is_not_biased_against_the_bands():
    sc = load_scenario("paper-gaussian").with_overrides(iterations=300)
    res = coverage_check.coverage(sc, seeds=(1, 2), ticks=300)
    assert 0.85 < res.error_inside < 0.95 and 0.40 < res.error_below_median < 0.60, res
    assert 0.80 < res.power_inside < 0.97 and 0.30 < res.power_below_median < 0.70, res


def test_cli_rejects_bad_input(capsys):
    assert coverage_check.main(["--noise", "nosuch", "--no-progress"]) == 2
    assert "unknown noise distribution" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        coverage_check.main(["--seeds", "0"])
