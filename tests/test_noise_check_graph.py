"""Issue #12 end to end, each through a recorded `sls-uq run` of the whole graph (grid plant, every node
its own process), read back from the bag:

* no bias: a noise-free camera, the monitor assuming the paper's noise -- from tick 20 on the live
  power and error stay within 0.1 predicted std of the predicted mean (the twin's identified model
  matches the grid plant);
* a wrong noise is told: the camera's noise std is 1.5 x the assumed one, or biased by +0.5 degC --
  the status's noise_check passes 1 (flag NOISE_INCONSISTENT) within 200 ticks and /diagnostics
  says so in a "measurement noise" status a person can act on; the innovations are the camera's
  noise. (Uniform noise assumed Gaussian takes ~230-370 ticks: tests/test_noise_check.py, 100 seeds.)
* noise_model 'learned' switches after learn_ticks innovations (in-process graph)."""
import subprocess
import sys

import numpy as np
import pytest

from helpers import REPO
from sls_graph import uq_wire
from sls_graph.topics import DIAGNOSTICS_TOPIC, UQ_STATUS_TOPIC
from sls_uq_monitor import bag as bags
from sls_uq_monitor.bag.reader import deserialize, iter_raw


def record(tmp_path, *args, ticks=200):
    bag = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "sls_uq_monitor", "run", "--config", "paper-gaussian",
                           "--iterations", str(ticks), "--bag", str(bag), "--no-progress", *args],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return bags.open_run(bag)


@pytest.mark.parametrize("assumed", ["gaussian:0.5", "uniform:1.5"])
def test_noise_free_run_follows_the_predicted_mean(tmp_path, assumed):
    run = record(tmp_path, "--noise", "none", "--monitor-noise", assumed)
    err, pw = (run.uq_field(UQ_STATUS_TOPIC, f) for f in ("error_mean", "power_mean"))
    err_sd, pw_sd = (run.uq_field(UQ_STATUS_TOPIC, f) for f in ("error_std", "power_std"))
    k = np.arange(20, run.n_ticks)
    assert np.all(np.isfinite(run.power[k])) and np.all(np.isfinite(err[k]))
    dev_p = np.abs(run.power[k] - pw[k]) / pw_sd[k]
    dev_e = np.abs(run.error[k] - err[k]) / err_sd[k]
    assert dev_p.max() <= 0.1, (int(k[np.argmax(dev_p)]), dev_p.max())
    assert dev_e.max() <= 0.1, (int(k[np.argmax(dev_e)]), dev_e.max())


@pytest.mark.parametrize("camera, departure, figures, innovation_mean, innovation_std", [
    ("gaussian:0.75", "noisier than assumed", "innovations std 0.7", 0.0, 0.75),
    ("norm:0.5,0.5", "biased high", "innovations mean +0.", 0.5, 0.5)])
def test_wrong_noise_is_reported_within_200_ticks(tmp_path, camera, departure, figures, innovation_mean,
                                                  innovation_std):
    run = record(tmp_path, "--noise", camera, "--monitor-noise", "gaussian:0.5")
    score = run.uq_field(UQ_STATUS_TOPIC, "noise_check")
    flags = run.uq_field(UQ_STATUS_TOPIC, "flags").astype(int)
    alarmed = np.nonzero(score >= 1.0)[0]
    assert alarmed.size and alarmed[0] < 200, score.max()
    assert np.all(flags[alarmed] & uq_wire.NOISE_INCONSISTENT)
    assert not np.any(flags[: alarmed[0]] & uq_wire.NOISE_INCONSISTENT)
    # the innovations are the camera's noise, not the assumed N(0, 0.5^2)
    innov = run.uq_field(UQ_STATUS_TOPIC, "innovation")
    assert np.std(innov) == pytest.approx(innovation_std, rel=0.15)
    assert abs(np.mean(innov) - innovation_mean) < 4 * innovation_std / np.sqrt(innov.size)
    pit = run.uq_field(UQ_STATUS_TOPIC, "innovation_pit")
    assert np.all((pit >= 0) & (pit <= 1))
    messages = []
    for m in iter_raw(run.bag, [DIAGNOSTICS_TOPIC]):
        arr = deserialize(m.data, m.msgtype)
        messages += [(s.level, s.message) for s in arr.status if s.name == "uq_monitor: measurement noise"]
    alarms = [text for level, text in messages if level >= 1]
    assert messages and messages[0][0] == 0 and alarms, messages[:3]
    assert "measurement noise inconsistent with the model after" in alarms[0]
    assert f"({departure}): {figures}" in alarms[0] and "vs assumed" in alarms[0]


def test_learned_noise_replaces_the_assumption_after_learn_ticks(ros_context):
    """noise_model 'learned': the camera's noise until learn_ticks innovations have arrived, then
    their empirical law, said in the measurement-noise diagnostic; the loop keeps being tracked."""
    from rclpy.parameter import Parameter

    from monitor_helpers import run_live_graph
    monitor, probe, _ = run_live_graph(45, monitor_overrides=[Parameter("noise_model", value="learned"),
                                                                Parameter("learn_ticks", value=20)])
    statuses = {int(s["tick"]): s for s in probe.status}
    assert sorted(statuses) == list(range(45))
    assert monitor.learning is None                    # switched
    (term,) = monitor.twin.noise_terms
    assert term.what.startswith("learned from 20 innovations up to tick 19")
    innov = np.array([statuses[k]["innovation"] for k in range(20)])
    assert np.array_equal(np.sort(term.distribution), np.sort(innov))
    texts = [s.message for s in probe.monitor_statuses() if s.name == "uq_monitor: measurement noise"]
    assert any("learned from 20 innovations" in t for t in texts), texts[-3:]
    # the twin's predicted error spread now follows the learned noise's (the error is mostly this tick's noise)
    assert statuses[44]["error_std"] == pytest.approx(np.std(innov, ddof=1), rel=0.35)
