"""mode() of the exact method's results: the peak of a smooth density, one peak of a bimodal one,
and the centre of a flat top (core.result.mode_on_grid)."""
import numpy as np
import pytest
from scipy import optimize, stats

from sls_uq_monitor import analysis
from sls_uq_monitor import core as uq


def test_mode_of_a_skewed_density_is_its_peak():
    a, b = uq.source(stats.gamma(3, scale=0.5)), uq.source(stats.gamma(3, scale=0.5))
    one = uq.evaluate(a, "exact")          # one source: scipy's density on a grid
    two = uq.evaluate(a + b, "exact")      # a COS series: gamma(6, 0.5), mode 5 * 0.5
    assert one.mode() == pytest.approx(1.0, abs=1e-3 * one.std())
    assert two.mode() == pytest.approx(2.5, abs=1e-3 * two.std())


def test_mode_of_a_bimodal_density_is_the_higher_peak_not_the_valley():
    m = uq.source(uq.mixture([0.6, 0.4], [stats.norm(-1, 0.3), stats.norm(1, 0.3)]))
    n = uq.source(stats.norm(0, 0.05))
    d = uq.evaluate(m + n, "exact")
    s = float(np.hypot(0.3, 0.05))
    peak = optimize.minimize_scalar(lambda x: -(0.6 * stats.norm.pdf(x, -1, s) + 0.4 * stats.norm.pdf(x, 1, s)),
                                    bracket=(-1.2, -0.8), tol=1e-10).x
    assert d.mode() == pytest.approx(peak, abs=1e-3 * s)


@pytest.mark.parametrize("half", [1.5, 0.2])
def test_mode_of_a_flat_top_is_its_centre(half):
    # uniform + a narrow Gaussian: the density is flat to ~1e-16 over most of the support, so
    # an argmax is decided by rounding; the centre of the plateau is the symmetric law's centre
    u, n = uq.source(stats.uniform(2.0 - half, 2 * half)), uq.source(stats.norm(0, 0.05))
    d = uq.evaluate(u + n, "exact")
    assert d.mode() == pytest.approx(2.0, abs=1e-3 * d.std())


def test_the_loops_error_under_uniform_noise_reports_its_plateaus_centre():
    # the monitor publishes the mode: under the paper's uniform noise the error's density is a
    # plateau ~3 degC wide whose ripple used to move the argmax from one end to the other
    # (k = 199: +0.86 degC with the median at -0.006)
    res = analysis.propagate("paper-uniform", iterations=200)
    for k in (3, 50, 199):
        d = res.error[k]
        assert d.mode() == pytest.approx(float(d.quantile(0.5)), abs=1e-3 * d.std()), k


def test_mode_on_grid_rule_on_constructed_tables():
    """The compiled mode rule on tables whose answer is known exactly: a parabola sampled on a coarse
    grid (a one-cell run: the vertex through three exact samples), a flat top (the centre of its
    run), a plateau reaching the grid's end (no crossing beyond it) and a non-positive table."""
    from sls_uq_monitor.core.result import mode_on_grid
    x = np.linspace(-1.0, 1.0, 21)                       # h = 0.1
    assert mode_on_grid(x, 1.0 - (x - 0.337) ** 2) == pytest.approx(0.337, abs=1e-12)
    f = np.where((x > -0.45) & (x < 0.05), 1.0, 0.0)     # cells -0.4 .. 0.0 at the top
    assert mode_on_grid(x, f) == pytest.approx(-0.2, abs=1e-12)
    g = np.where(x > 0.65, 2.0, 0.5)                     # 0.7 .. 1.0: the run's right end is the grid's
    left = 0.7 - 0.1 * (2.0 - 0.999 * 2.0) / (2.0 - 0.5)
    assert mode_on_grid(x, g) == pytest.approx(0.5 * (left + 1.0), abs=1e-12)
    assert mode_on_grid(x, -np.ones(21)) == x[0]
