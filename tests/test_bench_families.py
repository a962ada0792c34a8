"""The chance level of bench_families' W1/se statistic (``--null``): independent Monte Carlo pairs
of the same loop give ratios ~1 (the sqrt(2) of two samples and the measured sampling error)."""
import numpy as np

from sls_uq_monitor import analysis
from sls_uq_monitor.bench_families import families, null_ratios


def test_null_ratios_are_about_one_without_bias():
    sc = analysis.load_scenario("paper-gaussian")
    z = null_ratios(sc, families()["laplace"], 20_000, 30, 1, seed=11)
    assert z.shape == (1, 2, 30)
    late = z[0, :, 5:]            # the loop's noise has spread by then (k = 0 is nearly deterministic)
    assert np.all(np.isfinite(late)) and np.all(late > 0)
    # mean of 2 x 25 correlated ratios: E = 1 (asymptotically); its spread over seeds is ~0.1.
    # Without the sqrt(2) of a two-sample W1 it would be ~1.41, without the 1/sqrt(parts) ~2.8.
    assert 0.75 < float(late.mean()) < 1.25


def test_camera_spec_of_every_family_is_the_same_distribution():
    # the spec `sls-uq run --noise` takes (bench_realtime runs the graph with them): the camera's
    # distribution from it has the family's cdf at its own quantiles (a lost shape, loc or scale, or
    # uniform read as (loc, scale) instead of the half-width, moves them by >= 1e-3)
    from sls_thermal_plant.measurement_noise import frame_error_distribution, parse_noise_spec
    from sls_uq_monitor.bench_families import camera_spec

    levels = np.array([0.01, 0.2, 0.5, 0.8, 0.99])
    for name, dist in families().items():
        spec = camera_spec(dist)
        got = frame_error_distribution(*parse_noise_spec(spec))
        assert np.allclose(got.cdf(np.asarray(dist.ppf(levels))), levels, rtol=0, atol=1e-12), (name, spec)
        assert abs(float(got.mean())) < 1e-12 and abs(float(got.std()) - 0.5) < 1e-12, (name, spec)
