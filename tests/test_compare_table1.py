"""table1: the ground truth agrees with plain MC within the MC's own sampling error; sampling-theory
and speed-up helpers. No ROS, no timing assertions."""

import numpy as np
import pytest

from sls_uq_monitor import core as uq
from sls_uq_monitor import paper_reference as ref
from sls_uq_monitor import table1
from sls_uq_monitor.scenario import load_scenario


@pytest.mark.parametrize("name", ["paper-gaussian", "paper-uniform"])
def test_ground_truth_cross_check(name):
    sc = load_scenario(name)
    truth = table1.ground_truth(sc, mc_samples=300_000)
    assert truth.tolerance == pytest.approx(table1.default_tolerance() / 100)
    assert truth.mc_error.size == 300_000
    if name == "paper-gaussian":
        assert truth.agrees and not truth.fallback_reason, truth.to_dict()
        assert truth.w1_error_vs_mc <= 2 * truth.expected_error_mc_w1 and truth.method == "exact"
    else:
        # uniform noise, identified model: the exact method's clamp linearisation drifts by W1 ~4e-3
        # (README); when that exceeds the MC's sampling error the MC sample is the truth, said so
        assert truth.w1_error_vs_mc <= 5e-3, truth.to_dict()
        assert truth.agrees == (not truth.fallback_reason)
        if truth.fallback_reason:
            assert truth.method == "mc (300000 samples)" and "the MC sample is the truth" in truth.fallback_reason
            assert truth.error.std() == pytest.approx(np.std(truth.mc_error))
    # the paper's reported spreads: error std ~0.5 (Gaussian) / ~0.9 (uniform) degC
    assert truth.sigma == pytest.approx(ref.PAPER_FACTS["error_std_c"][sc.camera.noise], rel=0.1)


def test_expected_mc_w1_is_sampling_theory():
    from scipy import stats
    d = uq.evaluate(uq.source(stats.norm(0.3, 0.5)), method="exact")
    assert table1.expected_mc_w1(d, 10_000) == pytest.approx(table1.gaussian_mc_w1(0.5, 10_000), rel=0.01)
    rng = np.random.default_rng(3)
    w = [uq.wasserstein(d, rng.normal(0.3, 0.5, 4000)) for _ in range(40)]
    assert np.mean(w) == pytest.approx(table1.gaussian_mc_w1(0.5, 4000), rel=0.15)


def _row(method, n, w1, ms):
    r = table1.Row(method, n, deterministic=method != "mc")
    r.w1, r.runtime_s = [w1], [ms / 1e3]
    return r


def test_speedup_rules():
    mc = [_row("mc", 1000, 0.02, 10.0), _row("mc", 4000, 0.01, 40.0), _row("mc", 16000, 0.005, 160.0)]
    mid = table1.speedup(mc + [_row("ttr", 32, 0.01, 4.0)], _row("ttr", 32, 0.01, 4.0))
    assert mid["bound"] == "equal" and mid["ratio"] == pytest.approx(10.0)
    between = table1.speedup(mc, _row("exact", None, 0.0075, 1.0))
    assert between["bound"] == "equal" and 40.0 < between["ratio"] < 160.0
    best = table1.speedup(mc, _row("exact", None, 1e-9, 2.0))
    assert best["bound"] == "lower" and best["ratio"] == pytest.approx(80.0)
    worst = table1.speedup(mc, _row("ttr", 4, 0.1, 5.0))
    assert worst["bound"] == "upper" and worst["ratio"] == pytest.approx(2.0)


def test_paper_reference_is_the_published_table():
    assert len(ref.TABLE1) == 26
    assert ref.lookup("gaussian", "laplace", 32)["w1_mean"] == 0.0058
    assert ref.lookup("uniform", "mc", 32000)["runtime_ms_mean"] == 1040.454
    assert "Sensitivity Analysis of the Laser Power Control System" in ref.CITATION
    assert [r["size_or_samples"] for r in ref.table1("uniform", "mc")] == list(table1.SAMPLES)
