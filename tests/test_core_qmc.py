"""The core's qmc method on values with a known law (analytic, or the exact method where it is
exact) and with point masses; its options."""
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import core as uq
from sls_uq_monitor.core.methods.qmc import CellMixture


def _w1_to_law(d, ppf, n=200_001):
    """W1 of a result to a law given by its quantile function (midpoint rule in the level)."""
    q = (np.arange(n) + 0.5) / n
    return float(np.mean(np.abs(np.asarray(d.quantile(q)) - ppf(q))))


def test_one_source_through_exp_is_the_loguniform_law():
    # exp(U(0, 2)) is loguniform on [1, e^2]: only the cells' interpolation error remains
    d = uq.evaluate(np.exp(uq.source(stats.uniform(0.0, 2.0))), "qmc")
    law = stats.loguniform(1.0, np.exp(2.0))
    w1 = _w1_to_law(d, law.ppf)
    assert d.info["estimator"] == "smoothed" and d.info["random_error"] == 0.0
    assert w1 < 1e-3 * law.std() and w1 <= 2 * d.error_estimate, (w1, d.error_estimate)
    # the cells' linear interpolation of a convex function: the trapezoid rule's O(K^-2) bias
    assert abs(d.mean() - law.mean()) <= 2 * d.error_estimate and d.std() == pytest.approx(law.std(), rel=1e-3)


def test_affine_value_led_by_a_normal_uses_the_plain_estimator():
    # the exact method is exact for an affine value: the reference
    x = 2.0 * uq.source(stats.norm(0, 1)) + 0.5 * uq.source(stats.uniform(-1, 2)) + 3.0
    d = uq.evaluate(x, "qmc", points=2 ** 8)
    ref = uq.evaluate(x, "exact")
    assert d.info["estimator"] == "plain" and d.info["evaluations"] == 16 * 2 ** 8 * 32
    w1 = uq.wasserstein(d, ref)
    assert w1 <= 3 * d.error_estimate, (w1, d.error_estimate)
    assert d.error_estimate < 0.5 * 1.29 * ref.std() / np.sqrt(d.info["evaluations"])   # beats MC


def test_clipped_value_keeps_its_point_masses():
    u, e = uq.source(stats.uniform(-1, 2)), uq.source(stats.norm(0, 1))
    x = np.clip(u + 0.3 * e, -0.8, 0.9)
    d = uq.evaluate(x, "qmc")
    assert d.info["estimator"] == "plain"                  # a clip: no cells across its kinks
    rng = np.random.default_rng(11)
    a = np.clip(rng.uniform(-1, 1, 10**6) + 0.3 * rng.standard_normal(10**6), -0.8, 0.9)
    b = np.clip(rng.uniform(-1, 1, 10**6) + 0.3 * rng.standard_normal(10**6), -0.8, 0.9)
    assert uq.wasserstein(d, a) <= 3 * uq.wasserstein(a, b)
    lo_mass = d.cdf(-0.8) - d.cdf_left(-0.8)
    hi_mass = d.cdf(0.9) - d.cdf_left(0.9)
    se = np.sqrt(0.25 / 10**6)
    assert lo_mass == pytest.approx(np.mean(a == -0.8), abs=4 * se)
    assert hi_mass == pytest.approx(np.mean(a == 0.9), abs=4 * se)
    assert d.quantile(0.0) == -0.8 and d.quantile(1.0) == 0.9


def test_cell_mixture_is_a_mixture_of_uniforms():
    d = CellMixture([0.0, 2.0, 5.0], [1.0, 4.0, 5.0], [1.0, 2.0, 1.0])   # U(0,1), U(2,4), atom at 5
    assert d.cdf(0.5) == pytest.approx(0.125) and d.cdf(3.0) == pytest.approx(0.5)
    assert d.cdf_left(5.0) == pytest.approx(0.75) and d.cdf(5.0) == 1.0
    assert d.quantile(0.5) == pytest.approx(3.0) and d.quantile(0.9) == 5.0
    mix = np.concatenate([np.linspace(0, 1, 100001), np.linspace(2, 4, 200001), np.full(100001, 5.0)])
    assert d.mean() == pytest.approx((0.5 + 2 * 3 + 5) / 4)
    assert d.std() == pytest.approx(mix.std(), rel=1e-4)
    assert d.skewness() == pytest.approx(stats.skew(mix), rel=1e-3)
    assert d.pdf(3.0) == pytest.approx(0.25) and list(d.jumps()) == [5.0]


def test_options_are_validated():
    with pytest.raises(ValueError, match="points must be a power of two"):
        uq.options_for("qmc", points=1000)
    with pytest.raises(ValueError, match="nodes must be an even integer"):
        uq.options_for("qmc", nodes=7)
    with pytest.raises(ValueError, match="replicates must be an integer"):
        uq.options_for("qmc", replicates=1)



def test_a_value_not_finite_at_some_points_is_an_error():
    # in a subprocess: building log(U(-1, 1)) registers a residual source with an infinite error
    # unit, which makes the exact method of every later value in the process fall back to MC
    # (a core bug outside this method, reported)
    code = ("import numpy as np; from scipy import stats; from sls_uq_monitor import core as uq\n"
            "try:\n"
            "    uq.evaluate(np.log(uq.source(stats.uniform(-1, 2))), 'qmc', points=4, nodes=2, replicates=2)\n"
            "except ValueError as e:\n"
            "    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "method 'qmc': the value is not finite at" in out.stdout, (out.stdout, out.stderr)
