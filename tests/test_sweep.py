"""`sls-uq sweep` (issue #13 item 4): the per-point figures against independent references, a
2-worker Dask LocalCluster writing the serial run's table bit for bit -- also when one of its
worker processes is killed mid-sweep --, --resume after an interruption, the CLI's errors."""
import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from scipy import signal as sps

from sls_uq_monitor import analysis, cli, sweep
from sls_uq_monitor.scenario import load_scenario


def settings(name="paper-gaussian", iterations=60, runs=200, prob=0.9):
    s = load_scenario(name)
    return sweep.Settings(s.yaml_text, s.name, iterations, runs, 1.0, prob)


def small_grid():
    """8 points x 2 seeds: 2 Kp x 2 noises x 2 true-plant gains."""
    return [sweep.Point(kp, 0.05, 5e-5, noise, gf, 1.0) for kp in (0.05, 0.1) for noise in ("gaussian", "laplace:0,0.35")
            for gf in (0.9, 1.1)], (1, 2)


@pytest.fixture(scope="module")
def serial_table(tmp_path_factory):
    """The small grid's table from an uninterrupted serial run (bytes)."""
    out = tmp_path_factory.mktemp("serial")
    sweep.sweep(settings(), *small_grid(), out)
    return (out / sweep.TABLE).read_bytes()


#: `sls-uq sweep` options giving ``settings()`` and ``small_grid()``
SMALL_ARGV = ["--kp", "0.05,0.1", "--noise", "gaussian", "laplace:0,0.35", "--gain-factor", "0.9,1.1", "--seeds", "2",
              "--runs", "200", "--iterations", "60", "--no-figures", "--no-progress"]


def test_true_plant_is_the_zero_order_hold_of_the_scaled_first_order_system():
    model = load_scenario("paper-gaussian").control_model()
    same = sweep.true_plant(model, 1.0, 1.0)
    assert (same.a, same.b) == (model.a, model.b)   # factors 1: the model itself, bit for bit
    p = sweep.true_plant(model, 1.2, 0.7)
    K, tau = 1.2 * model.gain, 0.7 * model.time_constant
    ad, bd, *_ = sps.cont2discrete(tuple(np.array(m) for m in ([[-1 / tau]], [[K / tau]], [[1.0]], [[0.0]])),
                                     model.dt, method="zoh")
    assert p.a == pytest.approx(ad[0, 0], rel=1e-12) and p.b == pytest.approx(bd[0, 0], rel=1e-12)
    assert (p.offset, p.x0) == (model.offset, model.x0) and "gain x1.2, tau x0.7" in p.origin


def test_closed_loop_on_the_unperturbed_plant_is_analysis_simulate():
    sc = load_scenario("paper-uniform")
    noise = analysis.sample_noise(sc, 300, seed=5, iterations=80)
    e, p = analysis.simulate(sc, noise, model=sweep.true_plant(sc.control_model(), 1.0, 1.0))
    e_ref, p_ref = analysis.simulate(sc, noise)
    assert np.array_equal(e, e_ref) and np.array_equal(p, p_ref)


def test_settling_tick_definition():
    assert sweep.settling_tick([0.1, 0.95, 0.5, 0.91, 0.99], 0.9) == 3
    assert sweep.settling_tick([0.95, 0.96], 0.9) == 0
    assert sweep.settling_tick([0.95, 0.5], 0.9) == -1


@pytest.mark.parametrize("name,noise,prob", [("paper-gaussian", "gaussian", 0.9), ("paper-uniform", "uniform", 0.6)])
def test_prediction_agrees_with_a_large_monte_carlo_of_the_same_loop(name, noise, prob):
    """With both factors 1 the realisation is plain Monte Carlo of the predicted loop: each figure
    agrees within 5 sampling standard deviations (runs = 25 000; the power mean also within the
    exact method's documented clamp-linearisation drift, 2.3e-3 W under uniform noise)."""
    runs = 25_000
    st = settings(name, iterations=200, runs=runs, prob=prob)
    pred = sweep.predict(st, 0.1, 0.05, 5e-5, noise)
    f = pred["figures"]
    assert f["pred_method"] == "exact" and pred["bands"].shape == (200, 4)
    real = sweep.realise(st, sweep.Point(0.1, 0.05, 5e-5, noise, 1.0, 1.0), 7, pred)
    cov_sd = math.sqrt(0.9 * 0.1 / runs)
    for key in ("error_in_band", "power_in_band", "error_in_band_last", "power_in_band_last"):
        assert abs(real[key] - 0.9) <= 5 * cov_sd, key
    assert abs(real["settling_tick"] - f["pred_settling_tick"]) <= 2 and f["pred_settling_tick"] > 0
    assert abs(real["error_std"] - f["pred_error_std"]) <= 5 * f["pred_error_std"] / math.sqrt(2 * runs)
    p_sd = f["pred_power_band"] / 3.92    # ~ the last tick's power std
    assert abs(real["power_mean"] - f["pred_power_mean"]) <= 5 * p_sd / math.sqrt(runs) + 2.3e-3
    assert abs(real["power_band"] - f["pred_power_band"]) <= 5 * 2.5 * p_sd / math.sqrt(runs)
    assert abs(real["clamp_share"] - f["pred_clamp_mass"]) <= 5 * math.sqrt(f["pred_clamp_mass"] / runs)


def test_a_prediction_does_not_depend_on_what_its_process_computed_before():
    """A row cannot depend on the order a worker ran its tasks in (the core's memoised clip tails
    once made the third call's bands differ from the first's in the last bits)."""
    st = settings(iterations=100)
    first = sweep.predict(st, 0.1, 0.05, 5e-5, "uniform")
    sweep.predict(st, 0.1, 0.05, 5e-5, "laplace:0,0.35")
    again = sweep.predict(st, 0.1, 0.05, 5e-5, "uniform")
    assert first["figures"] == again["figures"] and np.array_equal(first["bands"], again["bands"])


def test_resume_after_an_interruption_gives_the_uninterrupted_table(tmp_path, serial_table):
    st = settings()
    points, seeds = small_grid()

    class Stop(Exception):
        pass

    def stop_after_three(done, total):
        if done == 3:
            raise Stop

    with pytest.raises(Stop):
        sweep.sweep(st, points, seeds, tmp_path / "cut", callback=stop_after_three)
    table = tmp_path / "cut" / sweep.TABLE
    assert len(sweep.read_table(table)) == 3 * len(seeds)   # written as they finished
    with open(table, "a") as f:
        f.write("0.1,0.05,5e-05,gaussian,1.1,1.0,1,exa")   # a torn last line (killed mid-write)
    res = sweep.sweep(st, points, seeds, tmp_path / "cut", resume=True)
    assert (res["resumed_points"], res["computed_points"]) == (3, len(points) - 3)
    assert table.read_bytes() == serial_table
    assert res["rows"] == len(points) * len(seeds) == len(sweep.read_table(table))
    with pytest.raises(ValueError, match="--resume"):
        sweep.sweep(settings(runs=300), points, seeds, tmp_path / "cut", resume=True)


@pytest.mark.slow
def test_a_2_worker_cluster_writes_the_serial_table_even_when_a_worker_is_killed(tmp_path, serial_table):
    import logging

    from distributed import Client, LocalCluster
    st = settings()
    points, seeds = small_grid()
    serial = serial_table
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        sweep.sweep(st, points, seeds, tmp_path / "cluster", client=client)
        assert (tmp_path / "cluster" / sweep.TABLE).read_bytes() == serial

        killed = []

        def kill_a_busy_worker(done, total):
            if done == 1 and not killed:   # mid-sweep: the other 7 points are queued or running
                busy = [w for w, keys in client.processing().items() if keys] or list(client.processing())
                pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
                os.kill(pid, signal.SIGKILL)
                killed.append(busy[0])

        res = sweep.sweep(st, points, seeds, tmp_path / "killed", client=client, callback=kill_a_busy_worker)
        assert killed and killed[0] not in client.scheduler_info()["workers"]   # it really was lost
        assert res["rows"] == len(points) * len(seeds)
        assert (tmp_path / "killed" / sweep.TABLE).read_bytes() == serial


def test_a_sweep_killed_mid_run_resumes_to_the_uninterrupted_table(tmp_path, serial_table, capsys):
    """SIGKILL of the whole `sls-uq sweep` process group while it writes, then --resume."""
    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "sls_uq_monitor", "sweep", "--serial", *SMALL_ARGV, "--out", str(out)],
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    table = out / sweep.TABLE
    deadline = time.monotonic() + 120   # only bounds a stuck test
    while proc.poll() is None and time.monotonic() < deadline:
        if table.exists() and len(sweep.read_table(table)) >= 4:   # two points written
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(sweep.read_table(table))
    assert 4 <= done < 16, "the kill should have landed mid-sweep"
    assert cli.main(["sweep", "--serial", *SMALL_ARGV, "--out", str(out), "--resume", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["resumed_points"] == done // 2 and summary["rows"] == 16
    assert table.read_bytes() == serial_table


# --- command line ----------------------------------------------------------------------------------
def run_cli(capsys, *argv):
    rc = cli.main(["sweep", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.mark.parametrize("argv,option", [
    (["--noise", "nosuchnoise"], "--noise"), (["--noise", "none"], "--noise"), (["--kp", ""], "--kp"),
    (["--ki", "nan"], "--ki"), (["--kd", "0.1,,0.2"], "--kd"), (["--kp", "-0.1"], "--kp"),
    (["--kp", "0:1:0"], "--kp"), (["--gain-factor", "0"], "--gain-factor"), (["--tau-factor", "inf"], "--tau-factor"),
    (["--seeds", "0"], "--seeds"), (["--runs", "1"], "--runs"), (["--settle-prob", "1"], "--settle-prob"),
    (["--seeds", "nan"], "--seeds"), (["--config", "nosuch"], "nosuch"), (["--serial", "--scheduler", "x"], "--serial"),
])
def test_bad_options_exit_2_naming_the_option(capsys, tmp_path, argv, option):
    try:
        rc = cli.main(["sweep", "--out", str(tmp_path), *argv])
    except SystemExit as exc:   # argparse's own type errors
        rc = exc.code
    assert rc == 2
    assert option in capsys.readouterr().err
    assert not (tmp_path / sweep.TABLE).exists()


def test_help_explains_every_option():
    p = cli.build_parser().subcommands["sweep"]
    for action in p._actions:
        assert action.help and len(action.help) > 10, action.option_strings
    text = p.format_help()
    assert "start:stop:n" in text and "--scheduler" in text and "--resume" in text


def test_cli_serial_json_parquet_and_figures(capsys, tmp_path):
    import pyarrow.parquet as pq
    out = tmp_path / "o"
    rc, stdout, _ = run_cli(capsys, "--serial", "--kp", "0.05:0.1:2", "--noise", "gaussian:0.5", "--gain-factor",
                            "0.9", "--seeds", "2", "--runs", "50", "--iterations", "40", "--out", str(out),
                            "--format", "parquet", "--json", "--no-progress")
    assert rc == 0
    summary = json.loads(stdout)
    assert (summary["points"], summary["rows"], summary["mode"], summary["workers"]) == (2, 4, "serial", 1)
    assert summary["seconds"] > 0 and summary["settings"]["runs"] == 50
    rows = sweep.read_table(summary["outputs"]["table"])
    assert [r["kp"] for r in rows] == [0.05, 0.05, 0.1, 0.1] and {r["noise"] for r in rows} == {"gaussian:0.5"}
    table = pq.read_table(summary["outputs"]["parquet"]).to_pylist()
    assert table == rows
    assert all(os.path.getsize(f) > 10_000 for f in summary["outputs"]["figures"])
