"""One noise model end to end: a recorded multi-process run whose camera adds per-pixel noise and
rounds its pixels is reproduced offline (``analysis.propagate`` with the monitor's options, as
`sls-uq compare` does) to <= 1e-12 in every published quantile, mean and std of every tick.
(On the main before the noise model was unified, the offline side left the pixel noise out:
6e-4 degC off in the error quantiles.)"""
import subprocess
import sys

import pytest

from helpers import GAUSSIAN_YAML, REPO
from sls_uq_monitor import compare
from sls_uq_monitor.analysis import propagate
from sls_uq_monitor.bag import open_run

TICKS = 150


@pytest.fixture(scope="module")
def noisy_pixel_bag(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("noise")
    yaml = tmp / "pixel_noise.yaml"
    text = GAUSSIAN_YAML.read_text()
    for old, new in (("pixel_noise_std: 0.0 ", "pixel_noise_std: 0.2 "), ("quantization: 0.0 ", "quantization: 0.1 ")):
        assert old in text
        text = text.replace(old, new)
    yaml.write_text(text)
    bag = tmp / "run"
    proc = subprocess.run([sys.executable, "-m", "sls_uq_monitor", "run", "--config", str(yaml),
                           "--iterations", str(TICKS), "--bag", str(bag), "--no-progress"],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return bag


def test_offline_reproduction_matches_the_recorded_monitor(noisy_pixel_bag):
    run = open_run(noisy_pixel_bag)
    scenario = run.scenario
    assert scenario.camera.pixel_noise_std == 0.2 and scenario.camera.quantization == 0.1
    assert len(scenario.measurement_error_terms()) == 3
    offline = propagate(scenario, **compare.monitor_options(scenario))
    res = compare._compare_monitor(run, offline, scenario)
    for name in ("error", "power"):
        r = res[name]
        assert r["ticks_matched"] == TICKS
        assert r["max_abs_quantile_diff"] <= 1e-12, r
        assert r["max_abs_mean_diff"] <= 1e-12 and r["max_abs_std_diff"] <= 1e-12, r
