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


def w1_to_samples(dist, samples, bins=200_000):
    """W1 = integral |F - F_m| dx between a result and an m-sample ECDF, on a uniform grid.

    The ECDF is exact at the grid points (bincount of the samples); between grid points the
    integrand is bounded, so the grid error is at most 2 * spacing (here ~1e-4 std)."""
    lo = min(float(samples.min()), float(dist.quantile(1e-9)))
    hi = max(float(samples.max()), float(dist.quantile(1 - 1e-9)))
    h = (hi - lo) / bins
    idx = np.minimum(((samples - lo) / h).astype(np.int64), bins - 1)
    ecdf = np.concatenate(([0.0], np.cumsum(np.bincount(idx, minlength=bins)) / samples.size))
    grid = lo + h * np.arange(bins + 1)
    F = np.asarray(dist.cdf(grid), float)
    d = np.abs(F - ecdf)
    # expected W1 of an m-sample ECDF to the (twin's) distribution itself: the reference's own noise
    s = np.sqrt(F * (1 - F) * 2 / (np.pi * samples.size))
    return float(h * (d[:-1] + d[1:]).sum() / 2), float(h * (s[:-1] + s[1:]).sum() / 2)


@pytest.mark.parametrize("name", ["paper-gaussian", "paper-uniform"])
def test_twin_matches_monte_carlo_at_every_tick(name, mc_reference):
    scenario, err_mc, pw_mc = mc_reference(name)  # 2*10^6 runs of analysis.simulate (conftest)
    twin = DistributionalTwin(scenario)
    w_err, w_pw, n_err, n_pw = [], [], [], []
    for k in range(scenario.iterations):
        tick = twin.advance()
        assert tick.tick == k
        w, n = w1_to_samples(twin.evaluate(tick.error), err_mc[k].astype(float))
        w_err.append(w), n_err.append(n)
        w, n = w1_to_samples(twin.evaluate(tick.power), pw_mc[k].astype(float))
        w_pw.append(w), n_pw.append(n)
    w_err, w_pw = np.array(w_err), np.array(w_pw)
    ratio_err, ratio_pw = w_err.sum() / sum(n_err), w_pw.sum() / sum(n_pw)
    print(f"{name}: W1 error max {w_err.max():.2e} mean {w_err.mean():.2e} (MC's own expected "
          f"{np.mean(n_err):.2e}, ratio {ratio_err:.3f}); power max {w_pw.max():.2e} mean {w_pw.mean():.2e} "
          f"(ratio {ratio_pw:.3f}); ticks above 2e-3: {(w_err > 2e-3).sum()}")
    # The distance is the reference's own sampling error: on average what an m-sample ECDF of the
    # twin's distribution would show (a biased twin would give a ratio > 1). With 2*10^6 runs that
    # error (mean ~0.7e-3 for uniform noise) stays below 2e-3 at every tick; with 10^6 it would
    # exceed it at ~1 % of ticks by chance alone.
    if name == "paper-gaussian":
        assert 0.85 < ratio_err < 1.15 and 0.85 < ratio_pw < 1.15
        assert w_err.max() <= 2e-3 and w_pw.max() <= 2e-3
    else:
        # Known approximation: with the identified model ~0.4 % of the uniform case's power mass
        # lies at p_max from tick ~60 on, and the exact method linearises the clamp where it
        # propagates it (core.clip), a drift that grows to W1 4.4e-3 degC / 2.6e-3 W at tick 199
        # (a Monte Carlo of the linearised loop drifts the same way). Before the clamp holds mass
        # the twin is at the reference's own sampling error; after, within the drift's bound.
        clamp = np.array([np.mean(pw_mc[k] >= scenario.pid.p_max - 1e-6) for k in range(scenario.iterations)])
        free = np.nonzero(np.cumsum(clamp > 1e-4) == 0)[0]       # ticks before the clamp first holds 1e-4
        assert free.size >= 30, free.size
        assert 0.85 < w_err[free].sum() / np.sum(np.array(n_err)[free]) < 1.15
        assert 0.85 < w_pw[free].sum() / np.sum(np.array(n_pw)[free]) < 1.15
        assert w_err.max() <= 5e-3 and w_pw.max() <= 3e-3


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
