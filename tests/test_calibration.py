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
    assert auto.method == "qmc" and p.info["sources"] == 11 and p.info["evaluations"] == 16 * 2048 * 33
    assert p.info["estimator"] == "smoothed" and p.info["integrated_source"].startswith("uniform")
    assert cal.auto_method(cal.uncertain_temperature(59000)) == "qmc"
    many = sum(uq.source(stats.uniform(0, 1)) for _ in range(cal.AUTO_QMC_MAX_SOURCES + 1))
    assert cal.auto_method(many) == "exact"


def test_qmc_matches_monte_carlo_within_its_sampling_error(auto, mc_pair):
    # sampling error of a 10^6-sample MC: W1 between two independent ones (measured 0.015-0.025
    # degC, std 14.9 degC); qmc's own error is ~0.0012 degC, so W1(qmc, MC) is MC's error alone
    a, b = mc_pair
    floor = uq.wasserstein(a, b)
    w1 = uq.wasserstein(auto, a)
    assert w1 <= 3 * floor, (w1, floor)
    assert w1 <= 0.05, w1                                     # degC (measured 0.018)
    se = a.std() / np.sqrt(a.size)
    assert auto.mean() == pytest.approx(a.mean(), abs=4 * se)
    assert auto.std() == pytest.approx(a.std(), rel=3e-3)
    assert auto.skewness() == pytest.approx(stats.skew(a), abs=5 * np.sqrt(6 / a.size))   # 0.11
    assert auto.error_estimate < 0.2 * floor                  # measured 0.0012 vs 0.025
    assert auto.kurtosis() == pytest.approx(stats.kurtosis(a, fisher=False), abs=5 * np.sqrt(24 / a.size))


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
    # two runs with independent scramblings (same cells) differ by ~sqrt(2) x the random part of
    # the estimate each
    x = cal.uncertain_temperature(59000)
    for points in (2 ** 6, 2 ** 9):
        d1 = uq.evaluate(x, "qmc", points=points, seed=1)
        d2 = uq.evaluate(x, "qmc", points=points, seed=2)
        r1, r2 = d1.info["random_error"], d2.info["random_error"]
        ratio = uq.wasserstein(d1, d2) / (np.sqrt(2) * np.sqrt(r1 * r2))
        assert 0.4 < ratio < 2.5, (points, ratio)            # measured 0.7-1.1
        assert d1.error_estimate == pytest.approx(r1 + d1.info["interpolation_error"])


def test_qmc_interpolation_error_estimate_is_the_cell_bias():
    # same outer points, K = 8 vs 64 cells along the integrated source: their W1 is the
    # difference of the interpolation biases (O(K^-2), estimated from K vs K/2)
    x = cal.uncertain_temperature(59000)
    d8, d64 = (uq.evaluate(x, "qmc", points=2 ** 8, nodes=k) for k in (8, 64))
    want = d8.info["interpolation_error"] - d64.info["interpolation_error"]
    assert uq.wasserstein(d8, d64) == pytest.approx(want, rel=0.5)
    assert d8.info["interpolation_error"] == pytest.approx(64 * d64.info["interpolation_error"], rel=0.3)


def test_qmc_error_falls_faster_than_monte_carlo():
    # MC's error falls 4x for 16x evaluations; qmc's random part ~16x (m^-1), so its gain over
    # MC at the same number of evaluations (MC: sqrt(2/(pi m)) int sqrt(F(1-F)) dx) grows with m
    x = cal.uncertain_temperature(59000)
    d = [uq.evaluate(x, "qmc", points=p) for p in (2 ** 6, 2 ** 10)]
    assert d[0].info["random_error"] > 8 * d[1].info["random_error"], [v.info["random_error"] for v in d]
    gain = [table1.expected_mc_w1(v, v.info["evaluations"]) / v.error_estimate for v in d]
    assert gain[0] > 2 and gain[1] > 2 * gain[0], gain      # measured 3.7 and 11.5


def _run(capsys, *argv):
    p = argparse.ArgumentParser()
    cal.configure_parser(p)
    assert cal.main(p.parse_args(list(argv) + ["--json", "--mc-samples", "2000", "--quantiles", "5"])) == 0
    return json.loads(capsys.readouterr().out)


def test_json_names_the_method_that_produced_the_numbers(capsys):
    out = _run(capsys, "--points", "64", "--replicates", "4")
    assert out["requested"] == "auto" and out["method"] == out["provenance"]["label"] == "qmc"
    assert out["provenance"]["method"] == "qmc" and out["provenance"]["options"]["points"] == 64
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
