"""Shared test set-up.

Each pytest process gets its own ROS domain and keeps discovery on this host, so concurrent test
runs (and anything else on the machine) cannot talk to each other's graphs; the workers of one
pytest-xdist run (`make test`) get consecutive domains, so they never share one either."""
import os
import random

import pytest

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
if "SLS_TEST_KEEP_DOMAIN" not in os.environ:
    # Fast DDS supports domain ids 0..232 with default ports; stay in the well-tested 1..101.
    _workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    _worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:])
    _run = os.environ.get("PYTEST_XDIST_TESTRUNUID", str(os.getpid()))
    os.environ["ROS_DOMAIN_ID"] = str(random.Random(_run).randint(1, 101 - _workers + 1) + _worker)

#: Files whose module fixtures record long graph runs or large Monte Carlo references: scheduled
#: first, so that under `--dist loadfile` the two workers finish close together (a stale entry
#: costs only balance).
SLOW_FIRST = ("test_noise_estimate.py", "test_monitor_twin.py", "test_analysis_propagate.py",
              "test_mlx90640_noise.py", "test_compare_report.py", "test_monitor_graph.py",
              "test_mlx90640_noise_graph.py", "test_measurement_noise.py", "test_bag_record.py",
              "test_noise_check_graph.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))   # stable: file order kept


@pytest.fixture(scope="module")
def params():
    """The shipped MLX90640's calibration parameters (its EEPROM), for the mlx90640 test files."""
    from sls_thermal_plant import mlx90640 as mlx
    return mlx.extract_parameters(mlx.load_eeprom())


@pytest.fixture(scope="module")
def frames():
    """The shipped MLX90640's two raw subpage frames."""
    from sls_thermal_plant import mlx90640 as mlx
    return mlx.load_frames()


@pytest.fixture(scope="module")
def ros_context():
    """rclpy initialised for the module's tests, shut down after them."""
    import rclpy
    rclpy.init()
    yield
    rclpy.try_shutdown()


def w1_to_sorted_samples(result, sorted_samples, levels=20001):
    """W1 between a continuous result and an empirical distribution given by its sorted samples:
    the integral of |Q_result(u) - Q_samples(u)| over u, with Q_result linearly interpolated from
    ``levels`` quantiles (checked against scipy.stats.wasserstein_distance in the tests)."""
    import numpy as np
    sorted_samples = np.asarray(sorted_samples, dtype=float)
    m = sorted_samples.size
    u = (np.arange(levels) + 0.5) / levels
    q = np.asarray(result.quantile(u), dtype=float)
    qi = np.interp((np.arange(m) + 0.5) / m, u, q)
    return float(np.mean(np.abs(sorted_samples - qi)))


def count_calls(monkeypatch, module, name) -> list:
    """Replace ``module.name`` by a wrapper that appends to the returned list on every call (to
    assert which path a computation took)."""
    calls = []
    orig = getattr(module, name)

    def spy(*args, **kwargs):
        calls.append(1)
        return orig(*args, **kwargs)
    monkeypatch.setattr(module, name, spy)
    return calls
