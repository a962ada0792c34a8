"""The traced exact analysis (``traced``) against the core's value objects (``traced=False``).

Both run the same loop_step. The default path replays the tracer's tape (``traced.propagate_tape``):
every operation of the tick with the value objects' own float operations, coefficient layout and
clip plans (``core.clip.clip_plan``), so its results are the objects' bit for bit; asserted
within the issue's 1e-12 for every noise family (measured max |diff| over every statistic and
iteration: 0 for each below). The composed rows (``traced="rows"``: a tick as a few array
products) agree only to rounding, which tips bound-based decisions of the exact method for
families whose clips need quadrature (measured up to 6e-5, truncnorm: ``bench_traced
--paths-only``); asserted here for the paper's closed-form noises only (measured ~3e-14).
"""
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import analysis, traced
from sls_uq_monitor import core as uq
from sls_uq_monitor.bench_families import families
from sls_thermal_plant.measurement_noise import ErrorTerm

TOL = 1e-12
OPTS = uq.options_for("exact", fallback=None).params()
QS = (0.01, 0.1, 0.3, 0.5, 0.9, 0.99)


def _stats(d, points):
    out = [d.mean(), d.std()] + [float(d.quantile(q)) for q in QS]
    return np.array(out + [float(d.cdf(x)) for x in points])


def max_diff(a, b, n):
    worst = 0.0
    for k in range(n):
        for pa, pb, pts in ((a.error[k], b.error[k], (-1.0, 0.0, 0.7)),
                            (a.power[k], b.power[k], (0.0, 0.5, 1.5, 2.25))):
            worst = max(worst, float(np.max(np.abs(_stats(pa, pts) - _stats(pb, pts)))))
    return worst


def both(sc, terms, n):
    t = traced.propagate_tape(sc, OPTS, terms, n)
    o = analysis.propagate_objects(sc, "exact", OPTS, terms, n)
    return t, o


@pytest.mark.parametrize("name", ["paper-gaussian", "paper-uniform"])
def test_paper_noises_every_iteration(name):
    sc = analysis.load_scenario(name)
    res = analysis.propagate(sc)
    assert res.options["evaluator"] == "traced (tape)"
    ref = analysis.propagate(sc, traced=False)
    assert ref.options["evaluator"] == "objects"
    rows = analysis.propagate(sc, traced="rows")
    assert rows.options["evaluator"] == "traced (composed rows)"
    d, d_rows = max_diff(res, ref, sc.iterations), max_diff(rows, ref, sc.iterations)
    print(f"{name}: max |traced - objects| = {d:.3g} (tape), {d_rows:.3g} (composed rows)")
    assert d <= TOL and d_rows <= TOL
    # the results are the core's: full API, clipped law with the point mass at the clamp
    p = res.power[sc.iterations - 1]
    assert p.provenance.method == "exact"
    assert 0.0 < 1.0 - float(p.cdf(2.3 - 1e-9)) < 0.05
    assert math.isclose(res.error[5].interval(0.9)[0], ref.error[5].interval(0.9)[0], abs_tol=TOL)


def check_against_objects(sc, terms, n, label):
    """Traced (tape) vs objects within TOL; the object path itself is reproducible exactly."""
    t, o = both(sc, terms, n)
    again = analysis.propagate_objects(sc, "exact", OPTS, terms, n)
    d, spread = max_diff(t, o, n), max_diff(again, o, n)
    print(f"{label}: max |traced - objects| {d:.3g}, objects run to run {spread:.3g}")
    assert spread == 0.0 and d <= TOL
    return t


FAMILIES = families()   # mean 0, std 0.5: norm, uniform, laplace, logistic, t(5), skewed, bounded, a mixture


@pytest.mark.parametrize("name", list(FAMILIES))
def test_every_family(name):
    sc = analysis.load_scenario("paper-gaussian")
    res = analysis.propagate(sc, noise=FAMILIES[name], iterations=40)
    assert res.options["evaluator"] == "traced (tape)"
    ref = analysis.propagate(sc, noise=FAMILIES[name], iterations=40, traced=False)
    assert max_diff(res, ref, 40) <= TOL
    check_against_objects(sc, sc.measurement_error_terms(FAMILIES[name]), 40, name)


@pytest.mark.parametrize("dist", [stats.laplace(0, 0.35), stats.logistic(0, 0.3)], ids=["laplace", "logistic"])
def test_other_families(dist):
    sc = analysis.load_scenario("paper-gaussian")
    res = analysis.propagate(sc, noise=dist, iterations=60)
    assert res.options["evaluator"] == "traced (tape)"
    check_against_objects(sc, sc.measurement_error_terms(dist), 60, dist.dist.name)


def test_mixture_noise():
    sc = analysis.load_scenario("paper-gaussian")
    mix = uq.mixture([0.3, 0.7], [stats.norm(-0.6, 0.3), stats.laplace(0.25, 0.4)])
    assert analysis.propagate(sc, noise=mix, iterations=5).options["evaluator"] == "traced (tape)"
    check_against_objects(sc, sc.measurement_error_terms(mix), 40, "mixture")


def test_sample_array_noise():
    # a learned noise: a read-only sample array (bimodal), one empirical source per tick
    rng = np.random.default_rng(4)
    samples = np.concatenate((rng.normal(-0.5, 0.2, 1500), rng.normal(0.6, 0.3, 1000)))
    samples.flags.writeable = False
    sc = analysis.load_scenario("paper-gaussian")
    terms = (ErrorTerm("learned", samples), ErrorTerm("pixel", stats.norm(0, 0.05)))
    check_against_objects(sc, terms, 40, "samples")


def test_mlx90640_per_run_terms():
    """Emissivity and reflected temperature: one source each per run, shared by every tick.
    Each ``propagate`` call is a new run (``assumed_error_terms``), so both paths start alike."""
    sc = analysis.load_scenario("mlx90640")
    res = analysis.propagate(sc, iterations=60)
    assert res.options["evaluator"] == "traced (tape)"
    ref = analysis.propagate(sc, iterations=60, traced=False)
    d = max_diff(res, ref, 60)
    print(f"mlx90640: max |traced - objects| {d:.3g}")
    assert d <= TOL
    assert sum(t.per_run for t in sc.assumed_error_terms()) == 2   # the case this test is about


@pytest.mark.parametrize("path", ["tape", "rows"])
def test_noise_with_a_source_shared_by_every_tick(monkeypatch, path):
    """A per-run term (emissivity-like: ONE source used by every tick) next to the per-tick
    noise: the replay takes the tick's noise as whatever form it is, old sources included."""
    sc = analysis.load_scenario("paper-uniform")
    terms = sc.assumed_error_terms()
    real = analysis.noise_sources
    run_traced = traced.propagate_tape if path == "tape" else traced.propagate_traced

    def run(fn, created_before):
        shared = [uq.source(stats.norm(0, 0.3))] if created_before else []

        def noise_sources(ts):
            if not shared:
                shared.append(uq.source(stats.norm(0, 0.3)))
            return real(ts) + [0.5 * shared[0]]
        monkeypatch.setattr(analysis, "noise_sources", noise_sources)
        try:
            return fn(), int(shared[0].source_ids()[0])
        finally:
            monkeypatch.setattr(analysis, "noise_sources", real)

    for before in (False, True):
        t, sid = run(lambda: run_traced(sc, OPTS, terms, 50), before)
        o, _ = run(lambda: analysis.propagate_objects(sc, "exact", OPTS, terms, 50), before)
        assert max_diff(t, o, 50) <= TOL
        # one source, its dependence kept across the run (the integrator has summed 50 draws of it)
        c, coefs = t.values[0][49].coefficients()
        assert sid in coefs and abs(coefs[sid]) > 1e-3


def test_untraceable_loop_falls_back_labelled(monkeypatch):
    sc = analysis.load_scenario("paper-gaussian")
    real = analysis.loop_step

    def squared_step(model, pid, x, state, noise):   # a product of two uncertain values
        x1, st, e, p = real(model, pid, x, state, noise)
        return x1, st, e, p * (1.0 + 0.0 * e * e)
    monkeypatch.setattr(analysis, "loop_step", squared_step)
    for path in (True, "rows"):
        res = analysis.propagate(sc, iterations=5, traced=path)
        assert res.options["evaluator"].startswith("objects (traced fallback: product of two uncertain")
        assert res.power[4].std() > 0
    monkeypatch.setattr(analysis, "loop_step", real)
    assert analysis.propagate(sc, iterations=3, traced="tape").options["evaluator"] == "traced (tape)"
    with pytest.raises(ValueError, match="traced must be True, False, 'tape' or 'rows'"):
        analysis.propagate(sc, iterations=5, traced="numba")


def test_tracer_rejects_nonaffine_operations():
    tr = traced.Tracer(1)
    x = tr.symbol(0)
    for bad in (lambda: x * x, lambda: np.exp(x), lambda: bool(x), lambda: x < 1.0, lambda: 1.0 / x):
        with pytest.raises(traced.TraceError):
            bad()
    y = np.clip(2.0 * x + 1.0, 0.0, 3.0)
    assert tr.clips[0][1].terms == {0: 2.0} and tr.clips[0][1].const == 1.0
    assert y.terms == {2: 1.0}


#: a code change moves these figures by far more (1e-9 and up); a CPU's rounding by ~1e-15
GUARD_RTOL = 1e-13
GUARD = ("from sls_uq_monitor import analysis; r=analysis.propagate({name!r}{extra}); "
         "print(repr(float(r.error[199].quantile(0.3))), repr(r.power[199].std()))")


@pytest.mark.parametrize("name,q,s", [("paper-uniform", -0.6059034773318243, 0.10910122313795255),
                                      ("paper-gaussian", -0.27612095211155685, 0.06392975525318215)])
def test_bitwise_guard(name, q, s):
    """The traced (tape) path gives the object path's numbers bit for bit (fresh processes, one
    machine), and both are the pinned values of the object path. The pins were taken on an
    Intel Xeon; numpy picks its SIMD kernels (AVX-512 / AVX2) by CPU, whose reductions round
    differently in the last bits, so across CPUs the pins hold to GUARD_RTOL (measured on an AMD
    EPYC: 5.2e-15 relative on the uniform power std, 1.1e-15 on the Gaussian's; quantiles equal)."""
    out = {}
    for extra in (", traced=False", ""):
        r = subprocess.run([sys.executable, "-c", GUARD.format(name=name, extra=extra)],
                           capture_output=True, text=True, check=True)
        out[extra] = [float(v) for v in r.stdout.split()]
    assert out[""] == out[", traced=False"]
    assert out[", traced=False"] == pytest.approx([q, s], rel=GUARD_RTOL, abs=0.0)


# ------------------------------------------------------------------ batched over gain sets -----
from sls_uq_monitor import traced_batch  # noqa: E402

GAINS = np.array([[0.1, 0.05, 5e-5], [0.2, 0.08, 1e-3], [0.05, 0.02, 0.0], [0.3, 0.2, 0.01]])


def _clipped_normal_moments(mu, sd, lo, hi):
    """Mean and std of clip(N(mu, sd^2), lo, hi) by scipy quadrature (independent reference)."""
    from scipy import integrate
    pts = [lo, hi]
    m1 = integrate.quad(lambda x: np.clip(x, lo, hi) * stats.norm.pdf(x, mu, sd), mu - 14 * sd, mu + 14 * sd,
                        points=pts, limit=200, epsabs=1e-15)[0]
    m2 = integrate.quad(lambda x: np.clip(x, lo, hi) ** 2 * stats.norm.pdf(x, mu, sd), mu - 14 * sd, mu + 14 * sd,
                        points=pts, limit=200, epsabs=1e-15)[0]
    return m1, math.sqrt(max(m2 - m1 * m1, 0.0))


def test_batch_results_are_per_set_propagations():
    sc = analysis.load_scenario("paper-uniform")
    b = analysis.propagate_gains(sc, GAINS[:2], iterations=60)
    for i in range(2):
        sci = b.scenario_for(i)
        assert (sci.pid.kp, sci.pid.ki, sci.pid.kd) == tuple(GAINS[i])
        ref = analysis.propagate(sci, iterations=60, traced=False)
        assert max_diff(b.propagation(i), ref, 60) <= TOL


def test_batch_summaries_gaussian_exact():
    """Gaussian noise: the closed-form summaries are the exact results' (<= 1e-12), and the
    results' clipped-power moments are scipy's quadrature of the clipped normal (the core's
    ClippedDist(NormalDist) moments came from a grid, first-order at the kinks: 3e-4 W off)."""
    sc = analysis.load_scenario("paper-gaussian")
    b = traced_batch.propagate_gains(sc, GAINS)
    assert list(b.method) == ["closed form"] * len(GAINS)
    s = b.summaries
    worst = {}
    for i in range(len(GAINS)):
        res = b.propagation(i)
        for k in range(0, sc.iterations, 7):
            e, p = res.error[k], res.power[k]
            vals = {"error_mean": e.mean(), "error_std": e.std(),
                    "p_error_within": float(e.cdf(1.0)) - float(e.cdf(-1.0)),
                    "power_q025": float(p.quantile(0.025)), "power_q975": float(p.quantile(0.975)),
                    "clamp_mass": p.mass_lo + p.mass_hi}
            vals["power_mean"], vals["power_std"] = p.mean(), p.std()
            for name, v in vals.items():
                worst[name] = max(worst.get(name, 0.0), abs(s[name][i, k] - v))
            ref = _clipped_normal_moments(p.base.mean(), p.base.std(), p.lo, p.hi)
            worst["quadrature"] = max(worst.get("quadrature", 0.0), *np.abs(np.subtract(ref, (p.mean(), p.std()))))
    print("gaussian batch vs exact:", {k: f"{v:.2g}" for k, v in worst.items()})
    for name, v in worst.items():
        assert v <= TOL, name


def test_batch_summaries_uniform_close_to_exact():
    """Uniform noise: the closed form keeps the largest uniform terms exact and the rest Gaussian
    (the core's clip closed form): an approximation of the exact (COS) results. Measured worst
    deviations over the iterations: P(|E| <= 1) 1.3e-4, clamp mass 1.8e-4, 95 % bounds 7e-4 W,
    power mean/std 2e-5; asserted with ~2x margin. Error moments are exact."""
    sc = analysis.load_scenario("paper-uniform")
    b = traced_batch.propagate_gains(sc, GAINS)
    assert all(str(m).startswith("closed form") for m in b.method)
    tol = {"error_mean": TOL, "error_std": TOL, "p_error_within": 3e-4, "clamp_mass": 4e-4,
           "power_q025": 1.5e-3, "power_q975": 1.5e-3, "power_mean": 4e-5, "power_std": 4e-5}
    for i in range(len(GAINS)):
        ex = traced_batch._exact_summaries(b.propagation(i), sc.iterations)
        for name, t in tol.items():
            assert np.max(np.abs(b.summaries[name][i] - ex[name])) <= t, (i, name)


def test_batch_other_noise_per_set_labelled():
    sc = analysis.load_scenario("paper-gaussian")
    b = traced_batch.propagate_gains(sc, GAINS[:2], iterations=20, noise=stats.laplace(0, 0.35))
    assert all(m.startswith("exact per set (the noise is not") for m in b.method)
    ex = traced_batch._exact_summaries(b.propagation(1), 20)
    assert np.array_equal(b.summaries["power_std"][1], ex["power_std"])


def test_batch_setpoints_and_validation():
    sc = analysis.load_scenario("paper-gaussian")
    b = traced_batch.propagate_gains(sc, GAINS[:2], setpoints=[160.0, 170.0], iterations=30)
    ref = analysis.propagate(b.scenario_for(0), iterations=30)
    assert b.scenario_for(0).pid.setpoint == 160.0
    assert abs(b.summaries["error_mean"][0, 29] - ref.error[29].mean()) <= TOL
    with pytest.raises(ValueError, match="'ki' must be >= 0"):
        traced_batch.propagate_gains(sc, [[0.1, -0.1, 0.0]])
    with pytest.raises(ValueError, match=r"shape \(m, 3\)"):
        traced_batch.propagate_gains(sc, [0.1, 0.1, 0.0])


def test_traced_values_name_their_limit():
    res = analysis.propagate("paper-gaussian", iterations=5)
    v = res.values[1][4]
    assert uq.evaluate(v, fallback=None).std() == pytest.approx(res.power[4].std(), abs=0.0)
    with pytest.raises(TypeError, match="traced exact analysis carries its affine form only"):
        uq.evaluate(v, method="mc", samples=100)


def test_batch_mixed_integral_action():
    """Sets with Ki = 0 trace to another program (no anti-windup): batched separately."""
    sc = analysis.load_scenario("paper-gaussian")
    g = np.array([[0.1, 0.05, 5e-5], [0.3, 0.0, 0.0]])
    b = traced_batch.propagate_gains(sc, g, iterations=40)
    assert list(b.method) == ["closed form", "closed form"]
    for i in range(2):
        res = b.propagation(i)
        assert abs(b.summaries["error_std"][i, 39] - res.error[39].std()) <= TOL
        assert abs(b.summaries["p_error_within"][i, 39] - (float(res.error[39].cdf(1.0)) - float(res.error[39].cdf(-1.0)))) <= TOL


def test_mc_fallback_option_uses_the_object_path():
    res = analysis.propagate("paper-gaussian", iterations=5, fallback="mc", fallback_samples=2000)
    assert res.options["evaluator"] == "objects (fallback='mc' needs the expression graph)"
    assert res.power[4].std() > 0


def test_batch_settle_band_is_a_parameter():
    """P(|E| <= within) for another band than 1 degC, against the per-set exact results."""
    sc = analysis.load_scenario("paper-gaussian")
    b = traced_batch.propagate_gains(sc, GAINS[:2], iterations=60, within=1.5)
    assert b.within == 1.5
    for i in range(2):
        res = b.propagation(i)
        for k in (0, 30, 59):
            ref = float(res.error[k].cdf(1.5)) - float(res.error[k].cdf_left(-1.5))
            assert abs(b.summaries["p_error_within"][i, k] - ref) <= TOL
    with pytest.raises(ValueError, match="within"):
        traced_batch.propagate_gains(sc, GAINS[:1], within=0.0)
