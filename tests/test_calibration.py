"""The FLIR calibration example (11 uniform parameters through exp / log / division): the core's
qmc method against high-sample Monte Carlo, its error estimate, and honest method labels."""
import argparse
import json

import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import calibration as cal
from sls_uq_monitor import core as uq
from sls_uq_monitor import table1


@pytest.fixture(scope="module")
def mc_pair():
    """Two independent 10^6-sample Monte Carlo sets of the calibrated temperature."""
    return cal.monte_carlo(59000, 10**6, seed=5), cal.monte_carlo(59000, 10**6, seed=6)


@pytest.fixture(scope="module")
def auto():
    return cal.calibrate_distribution(59000)


def test_auto_picks_qmc_for_the_few_calibration_sources(auto):
    p = auto.provenance
    assert (p.method, p.requested, p.fallback_reason) == ("qmc", "qmc", None)
    assert auto.method == "qmc" and p.info["sources"] == 11 and p.info["evaluations"] == 2 ** 20
    assert cal.auto_method(cal.uncertain_temperature(59000)) == "qmc"
    many = sum(uq.source(stats.uniform(0, 1)) for _ in range(cal.AUTO_QMC_MAX_SOURCES + 1))
    assert cal.auto_method(many) == "exact"


def test_qmc_matches_monte_carlo_within_its_sampling_error(auto, mc_pair):
    # sampling error of a 10^6-sample MC: W1 between two independent ones (measured 0.015-0.023
    # degC, std 14.9 degC); qmc's own error is ~0.004 degC, so W1(qmc, MC) is MC's error alone
    a, b = mc_pair
    floor = uq.wasserstein(a, b)
    w1 = uq.wasserstein(auto, a)
    assert w1 <= 3 * floor, (w1, floor)
    assert w1 <= 0.05, w1                                     # degC (measured 0.014)
    se = a.std() / np.sqrt(a.size)
    assert auto.mean() == pytest.approx(a.mean(), abs=4 * se)
    assert auto.std() == pytest.approx(a.std(), rel=3e-3)
    assert auto.skewness() == pytest.approx(stats.skew(a), abs=5 * np.sqrt(6 / a.size))   # 0.11
    assert auto.error_estimate < 0.5 * floor


def test_the_exact_linearisation_is_what_qmc_replaces(mc_pair):
    # documented, not a target: the exact method alone (no fallback) is far off here (W1 ~0.36
    # degC = ~20x the MC floor, skewness 0 instead of 0.11); asked for exact, the core falls back
    # to Monte Carlo and says so
    a, b = mc_pair
    ex = cal.calibrate_distribution(59000, "exact", fallback=None)
    assert ex.method == "exact" and uq.wasserstein(ex, a) > 5 * uq.wasserstein(a, b)
    fb = cal.calibrate_distribution(59000, "exact", fallback_samples=20_000)
    assert fb.method == "mc (fallback from exact)" and fb.provenance.method == "mc"
    assert fb.provenance.requested == "exact" and "max_error" in fb.provenance.fallback_reason


def test_qmc_error_estimate_is_the_spread_between_independent_runs():
    # two runs with independent scramblings differ by ~sqrt(2) x the estimated W1 error each
    x = cal.uncertain_temperature(59000)
    for points in (2 ** 10, 2 ** 13):
        d1 = uq.evaluate(x, "qmc", points=points, seed=1)
        d2 = uq.evaluate(x, "qmc", points=points, seed=2)
        ratio = uq.wasserstein(d1, d2) / (np.sqrt(2) * np.sqrt(d1.error_estimate * d2.error_estimate))
        assert 0.4 < ratio < 2.5, (points, ratio)            # measured 0.8-1.0


def test_qmc_error_falls_faster_than_monte_carlo():
    # estimated W1 error against MC's expected sampling error at the same number of function
    # evaluations (sqrt(2/(pi m)) int sqrt(F(1-F)) dx): qmc is already ~3x better at 1.6e4
    # evaluations and the gap widens with m (~4.5x at 2.6e5): a faster rate, not a constant
    x = cal.uncertain_temperature(59000)
    gain = []
    for points in (2 ** 10, 2 ** 14):
        d = uq.evaluate(x, "qmc", points=points)
        m = d.provenance.info["evaluations"]
        gain.append(table1.expected_mc_w1(d, m) / d.error_estimate)
    assert gain[0] > 2 and gain[1] > 1.2 * gain[0], gain


def _run(capsys, *argv):
    p = argparse.ArgumentParser()
    cal.configure_parser(p)
    assert cal.main(p.parse_args(list(argv) + ["--json", "--mc-samples", "2000", "--quantiles", "5"])) == 0
    return json.loads(capsys.readouterr().out)


def test_json_names_the_method_that_produced_the_numbers(capsys):
    out = _run(capsys, "--points", "256", "--replicates", "4")
    assert out["requested"] == "auto" and out["method"] == out["provenance"]["label"] == "qmc"
    assert out["provenance"]["method"] == "qmc" and out["provenance"]["options"]["points"] == 256
    assert out["provenance"]["error_estimate"] > 0
    out = _run(capsys, "--method", "exact")     # falls back to MC: never labelled "exact"
    assert out["requested"] == "exact" and out["provenance"]["method"] == "mc"
    assert out["method"] == out["provenance"]["label"] == "mc (fallback from exact)"
    assert "max_error" in out["provenance"]["fallback_reason"]
    out = _run(capsys, "--method", "mc", "--samples", "3000", "--seed", "4")
    assert out["method"] == out["provenance"]["method"] == "mc"
    assert out["provenance"]["info"] == {"samples": 3000, "seed": 4}


def test_report_text_names_the_fallback(capsys):
    p = argparse.ArgumentParser()
    cal.configure_parser(p)
    assert cal.main(p.parse_args(["--method", "exact", "--mc-samples", "2000"])) == 0
    text = capsys.readouterr().out
    assert "mc (fallback from exact): mean" in text and "asked for exact" in text
    assert "  exact:" not in text
