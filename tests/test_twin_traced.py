"""The monitor's twin through the traced loop (``evaluator='traced'``) against the twin on the
core's value objects (``evaluator='objects'``): every statistic the monitor publishes
(``monitor.summary.summarize``, the truncation bound included), every tick, through merges,
bad frames and a switch of the assumed noise.

The traced twin replays the tracer's tape of ``loop_step`` on the exact method's affine forms
with the value objects' own float operations, coefficient layout and clip plans
(``traced.replay_tape``), so both twins compute the same bits: the asserted tolerance is the
issue's 1e-12 (relative; a location statistic relative to max(|value|, std), a shape statistic
or probability to max(|value|, 1)); measured max difference 0 for every noise below.
"""
import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import analysis
from sls_uq_monitor import core as uq
from sls_uq_monitor.monitor.summary import Finite, summarize
from sls_uq_monitor.scenario import load_scenario
from sls_uq_monitor.twin import DistributionalTwin, TwinError

TOL = 1e-12
#: the committed bag was recorded on another CPU (see the test that reads it)
BAG_TOL = 1e-10
LEVELS = np.concatenate((np.arange(1, 20) / 20, [0.025, 0.975]))
#: summarize's scalar statistics; those in LOCATION are in the value's unit (degC / W)
SCALARS = ("mean", "std", "skewness", "kurtosis", "mode", "mass_lower", "mass_upper", "error_estimate",
           "truncation_bound")
LOCATION = {"mean", "std", "mode", "error_estimate", "truncation_bound"}
BAD = {0, 1, 40, 41, 77}   # from tick 0: the plant state a number while the error is uncertain


def _run(scenario, evaluator, ticks, noise_terms=None, switch=None, dists=None, **kw):
    """Per tick, per output (error, power): the published statistics as (names, values); each
    tick's two distributions appended to ``dists`` when given."""
    twin = DistributionalTwin(scenario, evaluator=evaluator, noise_terms=noise_terms, **kw)
    rows = []
    for k in range(ticks):
        if switch is not None and k == switch[0]:
            twin.set_noise_terms(switch[1])
        tv = twin.advance(merge=False, bad_frame=k in BAD)
        per = []
        for v in (tv.error, tv.power):
            s = summarize(twin.evaluate(v), LEVELS, twin.truncation_bound(v), Finite())
            d = s["dist"]
            if dists is not None:
                dists.append(d)
            names = list(SCALARS) + [f"q{j}" for j in range(len(s["quantiles"]))] + ["ci_lo", "ci_hi"] + \
                ["cdf_0", "cdf_1", "carry"]
            vals = [s[n] for n in SCALARS] + list(s["quantiles"]) + list(s["ci95"]) + \
                [float(d.cdf(0.0)), float(d.cdf(1.0)), twin.approximation_carry(v)]
            per.append((names, np.array(vals, dtype=float)))
        per.append((["tracked_sources"], np.array([twin.tracked_sources()], dtype=float)))
        rows.append(per)
        del tv
        twin.merge_if_due()
    return twin, rows


def _worst(a, b):
    """Largest relative difference (module docstring) over every statistic and tick."""
    worst, where = 0.0, None
    for k, (ra, rb) in enumerate(zip(a, b)):
        std = [rb[0][1][1], rb[1][1][1]]
        for out, ((names, va), (_, vb)) in enumerate(zip(ra, rb)):
            for n, x, y in zip(names, va, vb):
                loc = n in LOCATION or n.startswith("q") or n.startswith("ci") or n == "carry"
                scale = max(abs(y), std[out] if loc and out < 2 else 1.0, 1e-300)
                r = abs(x - y) / scale
                if r > worst:
                    worst, where = r, (k, out, n, x, y)
    return worst, where


def _check(scenario, ticks, noise_terms=None, switch=None, **kw):
    t, rt = _run(scenario, "traced", ticks, noise_terms, switch, **kw)
    o, ro = _run(scenario, "objects", ticks, noise_terms, switch, **kw)
    assert t.evaluator == "traced" and o.evaluator == "objects"
    assert t.merges == o.merges and t.merges >= 3
    worst, where = _worst(rt, ro)
    print(f"max relative difference traced vs objects over {ticks} ticks: {worst:.3g} ({where})")
    assert worst <= TOL, where
    return t


@pytest.mark.parametrize("name", ["paper-gaussian", "paper-uniform"])
def test_paper_noises_every_tick(name):
    # the default windows (16 / 256), so the uniform run's merges keep its full window
    _check(load_scenario(name), 460 if name == "paper-uniform" else 260)


def test_laplace_noise():
    sc = load_scenario("paper-gaussian")
    terms = sc.measurement_error_terms(stats.laplace(0.0, 0.3536))
    _check(sc, 120, noise_terms=terms, window=24, merge_every=16)


def test_mixture_noise():
    sc = load_scenario("paper-gaussian")
    mix = uq.mixture([0.3, 0.7], [stats.norm(-0.6, 0.3), stats.laplace(0.25, 0.4)])
    _check(sc, 110, noise_terms=sc.measurement_error_terms(mix), window=24, merge_every=16)


def test_mlx90640_per_run_sources():
    sc = load_scenario("mlx90640")
    twin = _check(sc, 120, window=16, merge_every=16)
    assert len(twin._run_ids) == 2    # emissivity, reflected temperature: one source each, kept exactly


def test_switching_the_assumed_noise_mid_run():
    sc = load_scenario("paper-uniform")
    learned = sc.measurement_error_terms(stats.norm(0.1, 0.8))
    _check(sc, 150, switch=(70, learned), window=32, merge_every=16)


def test_evaluator_labels_and_fallbacks(monkeypatch):
    sc = load_scenario("paper-gaussian")
    assert DistributionalTwin(sc).evaluator == "compiled"     # the default (test_twin_compiled.py)
    assert DistributionalTwin(sc, evaluator="traced").evaluator == "traced"
    assert DistributionalTwin(sc, evaluator="objects").evaluator == "objects"
    ttr = DistributionalTwin(sc, method="ttr")
    assert ttr.evaluator.startswith("objects (traced fallback: method 'ttr'")
    assert np.isfinite(ttr.evaluate(ttr.advance().error).std())
    mc = DistributionalTwin(sc, fallback="mc")
    assert mc.evaluator == "objects (traced fallback: fallback='mc' needs the expression graph)"
    with pytest.raises(TwinError) as e:
        DistributionalTwin(sc, evaluator="numba")
    assert e.value.parameter == "evaluator"
    real = analysis.loop_step

    def squared_step(model, pid, x, state, noise):   # a product of two uncertain values
        x1, st, e, p = real(model, pid, x, state, noise)
        return x1, st, e, p * (1.0 + 0.0 * e * e)
    monkeypatch.setattr(analysis, "loop_step", squared_step)
    twin = DistributionalTwin(sc)
    assert twin.evaluator.startswith("objects (traced fallback: product of two uncertain")
    assert twin.evaluate(twin.advance().power).std() > 0


def test_traced_values_carry_the_form_only():
    """The traced twin's values are the exact method's: a sample evaluator cannot replay them
    (it says so), which is why other methods run on the value objects."""
    twin = DistributionalTwin(load_scenario("paper-gaussian"))
    tv = twin.advance()
    with pytest.raises(TypeError, match="affine form only"):
        uq.evaluate(tv.error, method="mc", samples=100)


def test_the_example_bags_recorded_monitor_outputs_are_reproduced():
    """bags/example (200 ticks of the whole graph, recorded with the monitor's object twin): the
    twin (its default evaluator, compiled) gives every recorded statistic of /sls/uq/error and /sls/uq/power to <=
    BAG_TOL (measured: identical on the recording CPU, an Intel Xeon; 9.8e-12 on an AMD EPYC,
    where numpy's SIMD kernels round reductions differently and the quantile inversions and
    200 ticks of feedback carry those last bits on)."""
    from pathlib import Path

    from sls_uq_monitor.compare import load_bag
    run, _ = load_bag(Path(__file__).resolve().parents[1] / "bags" / "example")
    sc = run.scenario
    recs = {t: run.uq[t] for t in ("/sls/uq/error", "/sls/uq/power")}
    assert all(len(r) == sc.iterations for r in recs.values())
    twin = DistributionalTwin(sc)
    assert twin.evaluator == "compiled"
    worst = 0.0
    for k in range(sc.iterations):
        tv = twin.advance(merge=False)
        for v, topic in ((tv.error, "/sls/uq/error"), (tv.power, "/sls/uq/power")):
            rec = recs[topic][k]
            qk = sorted((float(key[1:]), key) for key in rec if key.startswith("q") and key[1:].replace(".", "").isdigit())
            s = summarize(twin.evaluate(v), np.array([q for q, _ in qk] + [0.025, 0.975]),
                          twin.truncation_bound(v), Finite())
            pairs = [(n, rec[n], s[n]) for n in SCALARS] + [("q", rec[key], q) for (_, key), q in zip(qk, s["quantiles"])]
            assert len(pairs) > 20
            for n, want, got in pairs:
                loc = n in LOCATION or n == "q"
                worst = max(worst, abs(got - want) / max(abs(want), s["std"] if loc else 1.0, 1e-300))
        twin.merge_if_due()
    assert worst <= BAG_TOL, worst
