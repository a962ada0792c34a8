"""The monitor's distributional twin (pure, no ROS): agreement with high-sample Monte Carlo of the
same model at every tick, and bounded cost over a long run."""
import math

import numpy as np
import pytest

from sls_pid_controller.pid import PidState
from sls_uq_monitor import analysis
from sls_uq_monitor import core as uq
from sls_uq_monitor.scenario import load_scenario
from sls_uq_monitor.twin import DistributionalTwin, TwinError


@pytest.mark.parametrize("name", ["paper-gaussian", "paper-uniform"])
def test_twin_cost_stays_bounded_over_a_long_run(name):
    scenario = load_scenario(name)
    twin = DistributionalTwin(scenario, merge_every=64)
    ticks = 5000 if name == "paper-gaussian" else 1500
    sizes, spans, bounds = [], [], []
    for k in range(ticks):
        tick = twin.advance()
        if k % 50 == 49:
            sizes.append(twin.tracked_sources())
            spans.append(twin.coefficient_span())
            bounds.append(max(twin.truncation_bound(tick.error), twin.truncation_bound(tick.power)))
    # per tick: one noise source, the power clip's residual and the anti-windup's two maxima
    # (np.maximum(u - p_max, 0): residual; np.maximum(p_min - u, 0): constant + phantom)
    per_tick = 4
    limit = (twin.window + twin.merge_every) * per_tick + 32
    print(f"{name}: window {twin.window}, tracked sources max {max(sizes)}, span max {max(spans)}, "
          f"truncation bound max {max(bounds):.2e}, merges {twin.merges}")
    assert twin.merges >= ticks // twin.merge_every - (twin.window // twin.merge_every) - 2
    assert max(sizes) <= limit
    assert max(sizes[len(sizes) // 2:]) <= limit          # flat, not growing
    assert max(spans[len(spans) // 2:]) <= 2 * limit + 256  # block-aligned vectors
    if name == "paper-gaussian":
        assert max(bounds) == 0.0          # Gaussian merges are exact
    else:
        assert 0 < max(bounds) < 2e-3      # sqrt(2 Var) of the merged non-Gaussian tail
    # the twin still answers sensibly after many merges: steady-state error ~ noise
    d = twin.evaluate(tick.error)
    assert abs(d.mean()) < 0.2 and d.std() == pytest.approx(scenario.noise.std(), rel=0.05)


def test_merged_twin_agrees_with_unmerged_twin():
    """Merging every few ticks (aggressively) changes the distribution by less than its bound."""
    scenario = load_scenario("paper-uniform")
    a = DistributionalTwin(scenario, window=40, merge_every=8)
    b = DistributionalTwin(scenario, window=10**5)
    for _ in range(160):
        ta, tb = a.advance(), b.advance()
    assert a.merges > 10 and b.merges == 0
    for va, vb in ((ta.error, tb.error), (ta.power, tb.power)):
        da, db = a.evaluate(va), b.evaluate(vb)
        assert da.std() == pytest.approx(db.std(), rel=1e-6)   # covariance is exact (up to the clip linearisation)
        w = uq.wasserstein(da, db)
        assert w <= a.truncation_bound(va) + 1e-6
    assert a.truncation_bound(ta.error) > 0


def test_a_merge_builds_its_aggregates_cf_tables():
    # a merge's new gamma aggregate reads its cf from a table: built in the merge (off the tick's
    # latency path), so the next tick's laws find it ready -- and the laws equal a fresh build's
    from scipy import stats
    from sls_uq_monitor.core.sources import KIND_CODES, REGISTRY, group_source

    scenario = load_scenario("paper-gaussian")
    terms = scenario.measurement_error_terms(stats.gamma(3.0, loc=-0.8660254037844388, scale=0.2886751345948129))
    twin = DistributionalTwin(scenario, noise_terms=terms, window=16, merge_every=8)
    seen = set()        # groups whose tables the ticks' laws have built
    while twin.merges == 0:
        n0 = REGISTRY.n
        tick = twin.advance()
        if twin.merges == 0:
            twin.evaluate(tick.error)
            seen |= {int(g) for g in REGISTRY.grp[:REGISTRY.n]}
    groups = {int(g) for g, k in zip(REGISTRY.grp[n0:REGISTRY.n], REGISTRY.kind[n0:REGISTRY.n])
              if k not in [KIND_CODES[n] for n in ("norm", "uniform", "laplace", "residual", "phantom")]} - seen
    assert groups, "the merge made no aggregate read from a table"
    for g in groups:
        assert "_cf_tab" in vars(group_source(g))
    tick = twin.advance()
    d = twin.evaluate(tick.error)
    for g in groups:
        del vars(group_source(g))["_cf_tab"]
    again = twin.evaluate(tick.error)
    assert float(d.std()) == float(again.std()) and float(d.quantile(0.9)) == float(again.quantile(0.9))


@pytest.mark.parametrize("law", ["weibull", "mixture"])
def test_the_twin_builds_its_noise_laws_table_and_nodes_at_start_up(law):
    # every tick's noise source of one law shares one Source object: its cf table (~0.4 s for a
    # Weibull) and quadrature nodes (~50 ms for a mixture) are built by the constructor, not in
    # the first ticks' laws and clamps (a 64 Hz run's first frames). Parameters no other test uses:
    # the shared object is new here.
    from scipy import stats
    from sls_thermal_plant.mixture import Mixture
    from sls_uq_monitor.core.sources import make_source

    dist = (stats.weibull_min(1.37, loc=-0.6, scale=0.7) if law == "weibull"
            else Mixture([0.3, 0.7], [stats.norm(-0.61, 0.2), stats.norm(0.26, 0.33)]))
    src = make_source(dist)
    # (a scipy law's nodes come with its Source; a mixture of normals has its cf in closed form)
    built = (lambda: "_cf_tab" in vars(src)) if law == "weibull" else (lambda: src._nodes is not None)
    assert not built()
    scenario = load_scenario("paper-gaussian")
    DistributionalTwin(scenario, noise_terms=scenario.measurement_error_terms(dist))
    assert built()

def test_aggregate_components_match_cumulants():
    from sls_uq_monitor.core.merge import aggregate_components
    for k3, k4 in [(0.0, 0.0), (0.0, -0.3), (0.0, 0.8), (0.4, 0.5), (-0.3, 0.9)]:
        parts = aggregate_components(k3, k4)
        c2 = sum(c * c for c, _ in parts)
        c3 = sum(c ** 3 * float(d.stats(moments="s")) for c, d in parts)
        c4 = sum(c ** 4 * float(d.stats(moments="k")) for c, d in parts)
        assert c2 == pytest.approx(1.0)
        assert c3 == pytest.approx(k3, abs=1e-9)
        assert c4 == pytest.approx(k4, abs=1e-9)


def test_scenarios_the_twin_cannot_handle_name_the_parameter():
    base = load_scenario("paper-gaussian")
    with pytest.raises(TwinError) as e:
        DistributionalTwin(base, merge_every=0)
    assert e.value.parameter == "merge_every"
    with pytest.raises(TwinError) as e:
        DistributionalTwin(base, method="laplace")
    assert e.value.parameter == "method"


def test_pixel_noise_and_quantisation_add_their_roi_averages():
    scenario = load_scenario("paper-gaussian").with_overrides(thermal_camera={"pixel_noise_std": 2.0,
                                                                              "quantization": 0.5})
    twin = DistributionalTwin(scenario)
    from sls_uq_monitor.scenario import roi_pixel_count
    d = twin.evaluate(twin.advance().error)
    n = roi_pixel_count()
    assert d.std() == pytest.approx(np.sqrt(0.25 + 4.0 / n + 0.25 / (12 * n)), rel=1e-9)


@pytest.mark.parametrize("method", ["ttr", "mc"])
def test_other_methods_run_on_the_bounded_twin(method):
    scenario = load_scenario("paper-gaussian")
    twin = DistributionalTwin(scenario, method=method, window=16, merge_every=16, samples=20000)
    ref = DistributionalTwin(scenario)
    for _ in range(120):
        t, r = twin.advance(), ref.advance()
    assert twin.merges >= 5
    d, dr = twin.evaluate(t.error), ref.evaluate(r.error)
    if method == "mc":
        assert d.mean() == pytest.approx(dr.mean(), abs=0.02)
        assert d.std() == pytest.approx(dr.std(), rel=0.05)
    else:   # the paper's TTR assumes independence between operands: only roughly right in a loop
        assert np.isfinite(d.mean()) and d.mean() == pytest.approx(dr.mean(), abs=0.2)
        assert d.std() == pytest.approx(dr.std(), rel=0.3)


@pytest.mark.parametrize("name", ["paper-gaussian", "paper-uniform"])
def test_source_registry_stays_bounded_over_a_long_run(name):
    """The twin releases what it merged away: the registry's live sources (and its storage)
    do not grow with the run's length (a count, not a timing)."""
    from sls_uq_monitor.core import sources as S
    reg = S.REGISTRY
    twin = DistributionalTwin(load_scenario(name))
    live0 = reg.live_count()
    n0 = reg.n
    live = []
    ticks = 2000 if name == "paper-gaussian" else 1200
    for k in range(ticks):
        tick = twin.advance()
        if k % 100 == 99:
            live.append(reg.live_count() - live0)
            # storage follows the live sources (other tests' values may pin some), not n
            assert reg.stored_count() <= 32 * reg.live_count() + 2048
    assert reg.n - n0 > 2 * ticks                      # sources keep being created ...
    per_tick = 3
    cap = 3 * (twin.window + 2 * twin.merge_every) * per_tick
    assert max(live) <= cap                            # ... but few stay live
    assert max(live[len(live) // 2:]) <= max(live[:len(live) // 2]) + 64
    d = twin.evaluate(tick.error)                      # the current values still evaluate
    assert np.isfinite(d.quantile(0.5)) and d.std() > 0


def test_bad_frame_tick_mirrors_the_controllers_safe_power():
    """A bad frame: the controller commands safe_power and keeps its PID memory; the twin does the
    same, and its later distributions match Monte Carlo of that loop (W1 within sampling error)."""
    scenario = load_scenario("paper-uniform")
    twin = DistributionalTwin(scenario)
    bad = {40, 41, 90}
    out = [twin.advance(bad_frame=k in bad) for k in range(120)]
    assert uq.evaluate(out[40].power).mean() == scenario.safe_power
    # Monte Carlo of the same rule on the same step functions
    m = 300_000
    noise = analysis.sample_noise(scenario, m, seed=3, iterations=120)
    model, pid = scenario.control_model(), scenario.pid
    x, state = np.full(m, model.x0), PidState()
    err, pw = np.empty((120, m)), np.empty((120, m))
    for k in range(120):
        if k in bad:
            err[k] = pid.setpoint - (model.output(x) + noise[k])
            pw[k] = scenario.safe_power
            x = model.step(x, pw[k])
        else:
            x, state, err[k], pw[k] = analysis.loop_step(model, pid, x, state, noise[k])
    for k in (42, 60, 91, 119):
        for v, s in ((out[k].error, err[k]), (out[k].power, pw[k])):
            d = twin.evaluate(v)   # (+2e-4: the clamp linearisation's small bias near p_max)
            assert uq.wasserstein(d, s) <= 4 * 1.29 * d.std() / math.sqrt(m) + 2e-4
    # ignoring the bad frames would be visibly wrong (the test can see the rule)
    plain = DistributionalTwin(scenario)
    ref = [plain.advance() for _ in range(120)]
    for k in (42, 91):
        d = plain.evaluate(ref[k].error)
        assert uq.wasserstein(d, err[k]) > 5 * (4 * 1.29 * d.std() / math.sqrt(m) + 2e-4)
