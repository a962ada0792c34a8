"""`sls-uq noise estimate BAG` (sls_uq_monitor.noise_cli): on recorded 2000-tick runs of the whole
graph with the paper's two noises it recovers the camera's std within 5 % and picks the true family,
and its snippet, fed back through load_scenario, makes the monitor assume that noise; both routes
to the innovations (the status field; recomputed from measured + power, what a v1 bag rebuilt from a
recorded one gets) agree; the fits are the analytic maximum-likelihood ones; the other ROI error
terms are taken out of the snippet's law; bad input is a clear exit 2."""
import dataclasses
import json
import math
import re
import subprocess
import sys

import numpy as np
import pytest
import yaml
from scipy import stats

from helpers import GAUSSIAN_YAML, REPO
from sls_graph import uq_wire
from sls_graph.topics import MEASURED_TOPIC, POWER_TOPIC, UQ_STATUS_TOPIC
from sls_uq_monitor import bag as bags
from sls_uq_monitor.bag import BagWriter
from sls_uq_monitor.bag.reader import deserialize, iter_raw, open_bag, typestore
from sls_uq_monitor import cli, noise_cli
from sls_uq_monitor.scenario import load_scenario, roi_pixel_count

TICKS = 2000
CAMERA_STD = {"paper-gaussian": 0.5, "paper-uniform": 1.5 / math.sqrt(3.0)}
FAMILY = {"paper-gaussian": ("norm", "gaussian"), "paper-uniform": ("uniform", "uniform")}


@pytest.fixture(scope="module")
def bag_dir(tmp_path_factory):
    """The two paper runs of the graph, 2000 ticks each, recorded once for the module."""
    root = tmp_path_factory.mktemp("noise_estimate")
    out = {}
    for config in CAMERA_STD:
        bag = root / config
        proc = subprocess.run([sys.executable, "-m", "sls_uq_monitor", "run", "--config", config, "--iterations",
                               str(TICKS), "--bag", str(bag), "--no-progress"],
                              cwd=REPO, capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        out[config] = bag
    return out


def estimate_json(capsys, *argv):
    assert cli.main(["noise", "estimate", *map(str, argv), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def fed_back(tmp_path, config, snippet):
    """The scenario with the snippet's uq_monitor parameters merged in, loaded from a file."""
    doc = yaml.safe_load(GAUSSIAN_YAML.read_text() if config == "paper-gaussian" else
                         GAUSSIAN_YAML.with_name("paper_uniform.yaml").read_text())
    doc["uq_monitor"]["ros__parameters"].update(yaml.safe_load(snippet)["uq_monitor"]["ros__parameters"])
    path = tmp_path / "fed_back.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return load_scenario(path)


@pytest.mark.parametrize("config", list(CAMERA_STD))
def test_estimate_recovers_the_camera_noise(bag_dir, config, capsys, tmp_path):
    out = estimate_json(capsys, bag_dir[config], "--figure", tmp_path / "qq.png", "--snippet", tmp_path / "s.yaml")
    family, preset = FAMILY[config]
    # the monitor's innovations, unless it missed controller messages (a loaded machine) -- then recomputed
    assert ("status layout v2" in out["source"]) != bool(out["warnings"]), (out["source"], out["warnings"])
    inn = out["innovations"]
    assert inn["count"] >= 0.9 * TICKS       # (the status of the last ticks can be lost under load)
    # the innovations' std and the chosen law's std within 5 % of the camera's
    assert inn["std"] == pytest.approx(CAMERA_STD[config], rel=0.05)
    assert out["best"]["std"] == pytest.approx(CAMERA_STD[config], rel=0.05)
    # the true family has the lowest AIC and is the chosen one
    assert out["fits"][0]["family"] == family, [(f["family"], f["aic"]) for f in out["fits"]]
    assert out["best"]["family"] == family and out["best"]["name"] == preset
    assert out["best"]["spec"].startswith(preset + ":")
    assert [f["aic"] for f in out["fits"]] == sorted(f["aic"] for f in out["fits"])
    assert {"norm", "uniform", "laplace", "logistic", "t", "gennorm"} <= {f["family"] for f in out["fits"]}
    # independent reference for the figures: the sample moments and scipy's t interval
    x = noise_cli.innovations_of(bags.open_run(bag_dir[config]))[1]
    assert inn["mean"] == pytest.approx(np.mean(x), abs=1e-12) and inn["std"] == pytest.approx(np.std(x, ddof=1))
    lo, hi = stats.t.interval(0.95, x.size - 1, loc=np.mean(x), scale=stats.sem(x))
    assert inn["mean_ci95"] == pytest.approx([lo, hi])
    assert inn["std_ci95"][0] < inn["std"] < inn["std_ci95"][1]
    # the snippet, fed back, makes the monitor assume a noise of that std
    assert (tmp_path / "s.yaml").read_text() == out["snippet"]
    sc = fed_back(tmp_path, config, out["snippet"])
    assert sc.assumed_noise()[0] == preset
    assumed = math.sqrt(sum(t.distribution.var() for t in sc.assumed_error_terms()))
    assert assumed == pytest.approx(out["best"]["std"], rel=1e-5)
    assert assumed == pytest.approx(CAMERA_STD[config], rel=0.05)
    png = (tmp_path / "qq.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def rewrite_bag(src_path, dst, status=None):
    """A copy of a recorded run's power, measured temperature and status (each status message's
    (label, data) passed through ``status(tick, label, data)`` when given) with its scenario."""
    src = open_bag(src_path)
    store = typestore()
    topics = {t.name: t for t in src.topics()}
    wanted = (POWER_TOPIC, MEASURED_TOPIC, UQ_STATUS_TOPIC)
    with BagWriter(dst, src.custom_data, reserve_bytes=0) as w:
        for name in wanted:
            w.add_topic(name, topics[name].msgtype)
        for raw in iter_raw(src, wanted):
            data = raw.data
            if raw.topic == UQ_STATUS_TOPIC and status is not None:
                msg = deserialize(raw.data, raw.msgtype, store)
                label, values = status(int(msg.data[0]), msg.layout.dim[0].label, np.array(msg.data, float))
                dim = dataclasses.replace(msg.layout.dim[0], label=label, size=len(values), stride=len(values))
                msg = dataclasses.replace(msg, layout=dataclasses.replace(msg.layout, dim=[dim]), data=values)
                data = bytes(store.serialize_cdr(msg, raw.msgtype))
            w.write(raw.topic, raw.log_time_ns, data)
    return dst


def as_v1(tick, label, data):
    """The v1 status layout (fields 0..29): what bags recorded before the innovations hold."""
    return "sls_uq_status_v1:" + ",".join(uq_wire.STATUS_FIELDS[:30]), data[:30]


def monitor_view(run):
    """(measured, power) per tick as the monitor saw them, from its status: its measurement where it
    had one; its power, NaN (-> the safe power) where it had none, the last one on ticks without a
    status (the tracker skips those on the last power)."""
    rows = run.uq[UQ_STATUS_TOPIC]
    no_measurement = uq_wire.BAD_FRAME | uq_wire.NO_MEASUREMENT | uq_wire.BAD_MEASUREMENT
    measured, power = np.full(run.n_ticks, np.nan), np.full(run.n_ticks, np.nan)
    last = math.nan
    for k in range(run.n_ticks):
        row = rows.get(k)
        if row is None:
            power[k] = last
            continue
        flags = int(row["flags"])
        if not flags & no_measurement:
            measured[k] = run.setpoint - row["live_error"]
        power[k] = math.nan if flags & (uq_wire.NO_POWER | uq_wire.BAD_POWER) else row["live_power"]
        last = power[k] if math.isfinite(power[k]) else run.scenario.safe_power
    return measured, power


def test_both_routes_to_the_innovations_agree(bag_dir, capsys, tmp_path):
    """The status field and the innovations recomputed from measured + power (what a v1 bag gets)
    agree to 1e-9 degC given the same loop: recomputed from what the monitor saw (its status), on
    every tick; from the bag's record wherever the monitor saw the same (all ticks unless it missed
    messages under load)."""
    for path in bag_dir.values():
        run = bags.open_run(path)
        recorded = noise_cli.recorded_innovations(run)
        model = run.scenario.control_model()
        seen = noise_cli.loop_innovations(model, *monitor_view(run), run.scenario.safe_power)
        has = np.isfinite(recorded)
        assert has.sum() >= 0.9 * TICKS and np.array_equal(has, np.isfinite(seen))
        assert np.max(np.abs(recorded[has] - seen[has])) < 1e-9
        measured, power = monitor_view(run)
        same = np.cumprod(np.isclose(measured, run.measured, rtol=0, atol=1e-12) & (power == run.power)) > 0
        recomputed = noise_cli.recomputed_innovations(run)
        assert np.max(np.abs(recorded[same] - recomputed[same]), initial=0.0) < 1e-9
        assert np.all(np.isfinite(recomputed))       # the bag records the whole loop
    # a v1 bag: the same run with its status re-encoded in layout v1 (no innovation field) -> recomputed
    v1 = rewrite_bag(bag_dir["paper-uniform"], tmp_path / "v1", as_v1)
    run = bags.open_run(v1)
    assert "innovation" not in run.uq[UQ_STATUS_TOPIC][5] and noise_cli.recorded_innovations(run) is None
    ticks, x, source, notes = noise_cli.innovations_of(run, from_tick=100)
    assert "recomputed" in source and "no /sls/uq/status innovation field" in source and not notes
    assert ticks[0] == 100 and x.size == TICKS - 100
    via_v1 = estimate_json(capsys, v1, "--from-tick", 100)
    assert "recomputed" in via_v1["source"] and via_v1["innovations"]["count"] == TICKS - 100
    assert via_v1["innovations"]["mean"] == pytest.approx(np.mean(x), abs=1e-12)
    assert via_v1["best"]["family"] == "uniform"
    forced = estimate_json(capsys, bag_dir["paper-uniform"], "--source", "recompute", "--from-tick", 100)
    assert "--source recompute" in forced["source"] and forced["innovations"] == via_v1["innovations"]
    assert cli.main(["noise", "estimate", str(v1), "--source", "status"]) == 2
    assert "no /sls/uq/status innovation field" in capsys.readouterr().err


def test_a_monitor_that_missed_the_start_is_told_and_not_used(bag_dir, capsys, tmp_path):
    """The monitor without the controller's first 21 powers (what a loaded machine did to one run:
    it subscribed late) predicts on the safe power, so its innovations are off for a few hundred
    ticks and hide the uniform law; the estimate sees the disagreement with the recorded loop, says
    so and uses the recomputed innovations."""
    src = bags.open_run(bag_dir["paper-uniform"])
    measured, power = monitor_view(src)
    power[:21] = math.nan
    late = noise_cli.loop_innovations(src.scenario.control_model(), measured, power, src.scenario.safe_power)
    fields = uq_wire.STATUS_FIELDS

    def missed_start(tick, label, data):
        data = data.copy()
        if tick < 21:
            data[fields.index("flags")] = int(data[fields.index("flags")]) | uq_wire.NO_POWER
            data[fields.index("live_power")] = 0.0
        if math.isfinite(late[tick]):
            data[fields.index("innovation")] = late[tick]
        return label, data

    bad = rewrite_bag(bag_dir["paper-uniform"], tmp_path / "late", missed_start)
    out = estimate_json(capsys, bad)
    assert "disagree with the recorded loop" in out["source"]
    (warning,) = out["warnings"]
    assert "lacked the controller's messages at 21 ticks in 0-20" in warning and "by up to 0.6" in warning
    assert out["best"]["family"] == "uniform" and out["innovations"]["count"] == TICKS
    forced = estimate_json(capsys, bad, "--source", "status")
    assert "status layout v2" in forced["source"] and forced["warnings"] == []
    assert forced["best"]["family"] != "uniform"      # what the monitor's innovations would have told


def test_text_output_states_source_terms_and_snippet(bag_dir, capsys):
    assert cli.main(["noise", "estimate", str(bag_dir["paper-gaussian"]), "--from-tick", "50"]) == 0
    text = capsys.readouterr().out
    assert re.search(r": \d{4} innovations, ticks 50-\d{4}, source: (the bag's /sls/uq/status|recomputed)", text)
    assert "per-frame noise eps_t (the camera's: gaussian:0.5)" in text
    assert "optimistic" in text and "noise_model: gaussian" in text


@pytest.mark.parametrize("name", ["norm", "uniform", "laplace"])
def test_fits_are_the_analytic_maximum_likelihood_ones(name):
    rng = np.random.default_rng(3)
    x = getattr(stats, name)(0.2, 0.7).rvs(size=3000, random_state=rng)
    fit = noise_cli.fit_family(x, name)
    p = fit["parameters"]
    # closed-form MLEs: mean / population std; min / range; median / mean absolute deviation
    expected = {"norm": (np.mean(x), np.std(x)), "uniform": (x.min(), np.ptp(x)),
                "laplace": (np.median(x), np.mean(np.abs(x - np.median(x))))}[name]
    assert (p["loc"], p["scale"]) == pytest.approx(expected, rel=1e-4, abs=1e-6)
    loglik = getattr(stats, name).logpdf(x, *expected).sum()
    assert fit["log_likelihood"] == pytest.approx(loglik, rel=1e-6)
    assert fit["aic"] == pytest.approx(4 - 2 * loglik, rel=1e-6)
    ks = stats.kstest(x, getattr(stats, name)(*expected).cdf)
    assert fit["ks_statistic"] == pytest.approx(ks.statistic, rel=1e-3)


def test_the_choice_rule_over_many_samples():
    """A family with a free shape (t, gennorm) nests the Gaussian / Laplace law, so by AIC alone it wins
    on ~16 % of such samples (likelihood-ratio > 2: P(chi2_1 > 2) = 0.157); the rule (fewest parameters
    within 2 of the lowest AIC) then still picks the true family, except when the ratio > 4 (~5 %)."""
    sc = load_scenario("paper-gaussian")
    first, chosen = [], []
    for seed in range(30):
        x = stats.norm(0.0, 0.5).rvs(size=1000, random_state=np.random.default_rng(seed))
        out = noise_cli.estimate(x, sc)
        first.append(out["fits"][0]["family"])
        chosen.append(out["best"]["family"])
    assert 1 <= sum(f != "norm" for f in first) <= 10, first
    assert chosen.count("norm") >= 26, chosen
    laplace = []
    for seed in range(15):
        x = stats.laplace(0.0, 0.35).rvs(size=2000, random_state=np.random.default_rng(100 + seed))
        best = noise_cli.estimate(x, sc)["best"]
        laplace.append(best["family"])
        if best["family"] == "laplace":
            loc, scale = best["parameters"]
            assert best["name"] == "laplace" and best["spec"] == f"laplace:{loc:g},{scale:g}"
            # MLE scale = mean |x - median|: std b / sqrt(n); loc = median: std b / sqrt(n) too; 4 std
            assert scale == pytest.approx(0.35, abs=4 * 0.35 / math.sqrt(2000)) and abs(loc) < 4 * 0.35 / math.sqrt(2000)
    assert laplace.count("laplace") >= 12, laplace


def test_a_shifted_mean_is_kept():
    sc = load_scenario("paper-gaussian")
    x = stats.norm(0.3, 0.5).rvs(size=2000, random_state=np.random.default_rng(2))
    out = noise_cli.estimate(x, sc)
    assert out["best"]["name"] == "norm"
    loc, scale = out["best"]["parameters"]
    assert loc == pytest.approx(np.mean(x), abs=1e-5) and scale == pytest.approx(np.std(x), rel=1e-5)
    u = stats.uniform(0.2, 3.0).rvs(size=2000, random_state=np.random.default_rng(2))
    best = noise_cli.estimate(u, sc)["best"]
    assert best["name"] == "trapezoid"    # U[loc, loc + scale] under a name the monitor reads as scipy's
    law = stats.trapezoid(*best["parameters"])
    assert law.mean() == pytest.approx((u.min() + u.max()) / 2, abs=1e-5)
    assert law.std() == pytest.approx(np.ptp(u) / math.sqrt(12), rel=1e-5)


def test_other_roi_error_terms_are_taken_out_of_the_snippet(tmp_path):
    """With pixel noise and rounding the innovations are their sum with eps_t; the monitor adds them
    itself, so the snippet's per-frame law fed back gives the innovations' total variance."""
    sc = load_scenario("paper-gaussian").with_overrides(thermal_camera={"pixel_noise_std": 3.0,
                                                                        "quantization": 1.0})
    n = roi_pixel_count()
    others = 9.0 / n + 1.0 / (12 * n)
    rng = np.random.default_rng(11)
    x = rng.normal(0, 0.5, 4000) + rng.normal(0, math.sqrt(others), 4000)
    out = noise_cli.estimate(x, sc)
    assert sum(t["std"] ** 2 for t in out["other_error_terms"]) == pytest.approx(others, rel=1e-9)
    assert out["best"]["total_std"] == pytest.approx(np.std(x), rel=1e-4)
    sigma = out["best"]["parameters"][0]
    assert sigma == pytest.approx(math.sqrt(np.var(x) - others), rel=1e-4)
    doc = yaml.safe_load(sc.yaml_text)
    doc["uq_monitor"]["ros__parameters"].update(yaml.safe_load(out["snippet"])["uq_monitor"]["ros__parameters"])
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(doc))
    assumed = sum(t.distribution.var() for t in load_scenario(path).assumed_error_terms())
    assert math.sqrt(assumed) == pytest.approx(np.std(x), rel=1e-4)


def run_cli(*argv):
    return subprocess.run([sys.executable, "-m", "sls_uq_monitor", "noise", *map(str, argv)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_bad_input_is_exit_2_naming_the_problem(bag_dir, tmp_path, capsys):
    missing = run_cli("estimate", tmp_path / "nothing-here")
    assert missing.returncode == 2 and "nothing-here" in missing.stderr, missing.stderr
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "corrupt.mcap").write_bytes(b"not an mcap file" * 64)
    assert cli.main(["noise", "estimate", str(corrupt)]) == 2
    assert "corrupt" in capsys.readouterr().err
    assert cli.main(["noise", "estimate", str(bag_dir["paper-gaussian"]), "--from-tick", "1990"]) == 2
    err = capsys.readouterr().err
    assert "only 10 innovations from tick 1990 on (at least 20" in err
    assert cli.main(["noise", "estimate", str(bag_dir["paper-gaussian"]), "--from-tick", "-3"]) == 2
    assert "--from-tick" in capsys.readouterr().err
    unknown = run_cli("estimate", bag_dir["paper-gaussian"], "--bogus")
    assert unknown.returncode == 2 and "unrecognized arguments: --bogus" in unknown.stderr
    assert "sls-uq noise estimate" in unknown.stderr
    no_action = run_cli()
    assert no_action.returncode == 2 and "required: ACTION" in no_action.stderr
    with pytest.raises(noise_cli.NoiseEstimateError, match="unknown family 'nope'"):
        noise_cli.fit_family(np.zeros(30), "nope")
