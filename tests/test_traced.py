"""The traced exact analysis (``traced``) against the core's value objects (``traced=False``).

Both run the same loop_step. The tape (``traced.propagate_tape``, ``traced="tape"``; propagate's
default where the compiled single run does not apply, test_traced_compiled.py) replays the tracer's tape:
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
#: propagate's label where the compiled single run does not apply (test_traced_compiled.py)
NOT_COMPILED = "traced (tape; not compiled: the noise is not one new normal or uniform source per term and tick)"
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
    res = analysis.propagate(sc, traced="tape")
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
    assert res.options["evaluator"] == ("traced (compiled)" if name in ("norm", "uniform") else NOT_COMPILED)
    ref = analysis.propagate(sc, noise=FAMILIES[name], iterations=40, traced=False)
    assert max_diff(res, ref, 40) <= TOL
    check_against_objects(sc, sc.measurement_error_terms(FAMILIES[name]), 40, name)


@pytest.mark.parametrize("dist", [stats.laplace(0, 0.35), stats.logistic(0, 0.3)], ids=["laplace", "logistic"])
def test_other_families(dist):
    sc = analysis.load_scenario("paper-gaussian")
    res = analysis.propagate(sc, noise=dist, iterations=60)
    assert res.options["evaluator"] == NOT_COMPILED
    check_against_objects(sc, sc.measurement_error_terms(dist), 60, dist.dist.name)


def test_mixture_noise():
    sc = analysis.load_scenario("paper-gaussian")
    mix = uq.mixture([0.3, 0.7], [stats.norm(-0.6, 0.3), stats.laplace(0.25, 0.4)])
    assert analysis.propagate(sc, noise=mix, iterations=5).options["evaluator"] == NOT_COMPILED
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
    assert res.options["evaluator"] == NOT_COMPILED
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
    for extra in (", traced=False", ", traced='tape'", ""):
        r = subprocess.run([sys.executable, "-c", GUARD.format(name=name, extra=extra)],
                           capture_output=True, text=True, check=True)
        out[extra] = [float(v) for v in r.stdout.split()]
    assert out[", traced='tape'"] == out[", traced=False"]
    assert out[", traced=False"] == pytest.approx([q, s], rel=GUARD_RTOL, abs=0.0)
    # the default (the compiled single run) equals them to rounding (test_traced_compiled)
    assert out[""] == pytest.approx(out[", traced=False"], rel=0.0, abs=1e-12)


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


# ----------------------------------------------- the batch's compiled kernels (batch_kernels) -----
from sls_uq_monitor import batch_kernels as bk  # noqa: E402
from sls_uq_monitor.core import clip as core_clip  # noqa: E402


def _tail_cases(rng, count=60, mmax=3):
    """(t, s, R) with 0..mmax uniform half-widths, s = 0 included, t of either sign and +inf."""
    out = []
    for i in range(count):
        m = i % (mmax + 1)
        R = np.sort(rng.uniform(0.05, 1.0, m))[::-1]
        s = 0.0 if i % 7 == 3 else rng.uniform(0.05, 1.0)
        scale = R.sum() + 3 * s
        out.append((float(rng.choice([rng.uniform(-1.2, 1.2) * scale, 0.0, np.inf], p=[0.9, 0.05, 0.05])), s, R))
    return out


def test_kernel_tail_moments_are_the_cores():
    """The kernels' corner sums (tail moments, P(D > t) alone, Edgeworth term) against the core's
    scalar closed forms (core.clip._tail_moments / _edgeworth_direct, written for its 0..3 exact
    uniform terms); t < 0 through the symmetry, as the core. More terms: the next test."""
    rng = np.random.default_rng(5)
    cases = _tail_cases(rng)
    n = len(cases)
    t = np.array([c[0] for c in cases])
    s = np.array([c[1] for c in cases])
    R = np.zeros((n, bk.KMAX))
    m = np.array([len(c[2]) for c in cases], dtype=np.int64)
    for i, c in enumerate(cases):
        R[i, :m[i]] = c[2]
    k4 = rng.uniform(0.0, 0.1, n)
    tails = traced_batch._Tails(m, R, s, k4)
    got = tails.moments(("+", 0.0), t)
    ps = np.empty(bk.KMAX + 3)
    prob = [bk._prob_density(float(ti) if np.isfinite(ti) else 0.0, s[i], R, i, int(m[i]), ps)[0] for i, ti in enumerate(t)]
    edge = tails.edgeworth(np.where(np.isfinite(t), t, 0.0))
    for i, (ti, si, Ri) in enumerate(cases):
        if not np.isfinite(ti):
            assert [g[i] for g in got] == [0.0, 0.0, 0.0]
            continue
        core_clip._TAIL_MEMO.clear()
        ref = core_clip._tail_moments(ti, si, tuple(float(r) for r in Ri))
        scale = (Ri.sum() + 9 * si) if (si > 0 or len(Ri)) else 1.0
        for g, r, sc in zip(got, ref, (1.0, scale, scale * scale)):
            assert abs(g[i] - r) <= 1e-11 * sc, (i, len(Ri), g[i], r)
        if si > 0 or len(Ri):
            assert abs(prob[i] - core_clip._tail_moments_direct(ti, si, tuple(Ri))[0]) <= 1e-11, i
        ref_e = core_clip._edgeworth_direct(abs(ti), si, tuple(float(r) for r in Ri), k4[i])
        assert abs(edge[i] - ref_e) <= 1e-11 * max(abs(ref_e), 1e-3), i


@pytest.mark.parametrize("R", [(0.9, 0.4), (0.8, 0.6, 0.5, 0.3, 0.2), (0.7, 0.6, 0.5, 0.45, 0.4, 0.3, 0.25, 0.2)])
def test_kernel_tail_moments_independent_reference(R):
    """E (D - t)_+, E (D - t)_+^2, P(D > t) and the Edgeworth term |d^4/dt^4 E (D - t)_+| = |f''(t)|
    for D = sum R_i U_i + 0.3 Z (U on [-1, 1]; 2, 5 and KMAX = 8 exact terms) against a numerical
    convolution of the densities on a fine grid (independent of the corner sums)."""
    from scipy.signal import fftconvolve
    h, s = 5e-4, 0.3
    half = sum(R) + 8 * s
    x = np.arange(-half, half + h / 2, h)
    dens = stats.norm.pdf(x, 0, s)
    for r in R:
        dens = fftconvolve(dens, np.where(np.abs(x) <= r, 1.0 / (2 * r), 0.0), "same") * h
    dens /= dens.sum() * h
    x = x - np.sum(x * dens) * h        # "same" convolutions shift the grid by h / 2 each
    t = np.array([-0.8, 0.0, 0.35, 1.1, 0.5 * sum(R)])
    Rm = np.zeros((t.size, bk.KMAX))
    Rm[:, :len(R)] = R
    tails = traced_batch._Tails(np.full(t.size, len(R)), Rm, np.full(t.size, s), np.zeros(t.size))
    p, e1, e2 = tails.moments(("+", 1.0), t)
    for i, ti in enumerate(t):
        w = np.clip(x - ti, 0.0, None)
        # the grid's error: P to about h * density (a half bin, 1.4e-4 seen), the moments 1e-7
        assert p[i] == pytest.approx(np.sum(dens[x > ti]) * h, abs=3e-4)
        assert e1[i] == pytest.approx(np.sum(w * dens) * h, abs=2e-7)
        assert e2[i] == pytest.approx(np.sum(w * w * dens) * h, abs=5e-7)
    # the Edgeworth term (k4 = 24): |f''(t)|, f'' by a central difference over 40 grid steps (its
    # error ~ H^2 / 12 |f^(4)|, ~1e-3 of max |f''|; the batch's first form for > 3 terms was off by far more)
    H = 40
    f2 = (dens[2 * H:] - 2 * dens[H:-H] + dens[:-2 * H]) / (H * h) ** 2
    edge = traced_batch._Tails(np.full(t.size, len(R)), Rm, np.full(t.size, s), np.full(t.size, 24.0)).edgeworth(t)
    for i, ti in enumerate(t):
        assert edge[i] == pytest.approx(abs(np.interp(ti, x[H:-H], f2)), abs=5e-3 * np.abs(f2).max())


def test_kernel_quantile_inverts_the_cdf():
    """The power quantile's Newton: F(q) = u to <= 1e-12 per set, from the Gaussian start and
    from a poor one (units of std), for 1..KMAX exact terms; 0 terms: the Gaussian quantile."""
    rng = np.random.default_rng(8)
    n = 40
    m = np.arange(n, dtype=np.int64) % (bk.KMAX + 1)
    R = np.where(np.arange(bk.KMAX)[None, :] < m[:, None], rng.uniform(0.05, 1.0, (n, bk.KMAX)), 0.0)
    s = rng.uniform(0.01, 0.8, n)
    sd = np.sqrt(s * s + (R * R).sum(axis=1) / 3.0)
    ps = np.empty(bk.KMAX + 3)
    z = stats.norm.ppf(0.975)
    for start in (np.nan, 3.5):
        for i in range(n):
            q, ok = bk._quantile(0.975, z, s[i], R, i, int(m[i]), sd[i], start, ps)
            assert ok
            assert abs(1.0 - bk._prob_density(q, s[i], R, i, int(m[i]), ps)[0] - 0.975) <= 1e-12
            if m[i] == 0:
                assert q == pytest.approx(z * s[i], rel=1e-14, abs=0)


def test_kernel_form_stats_is_the_cores():
    """form_stats (k = 3, the core's) against core.clip._form_stats of the same forms built from
    the core's own uniform and normal sources: the exact terms, rest std, bound and kappa_4."""
    rng = np.random.default_rng(9)
    for nu in (0, 1, 2, 3, 5, 40):
        ng = 2
        us = [uq.source(stats.uniform(-1.0, 2.0)) for _ in range(nu)]
        gs = [uq.source(stats.norm(0.0, 1.0)) for _ in range(ng)]
        cu, cg = rng.normal(size=nu) * rng.uniform(0.01, 1.0, nu), rng.normal(size=ng) * 0.3
        v = sum((c * u for c, u in zip(cu, us)), 0.0) + sum(c * g for c, g in zip(cg, gs))
        core_clip._CLIP_CACHE[0] = None
        var, R, s_rest, bound, k4 = core_clip._form_stats(v._a, v._o, v._a.shape[0])
        au2 = (cu * cu / 3.0)[None, :]                      # Var(c U) for U on [-1, 1]
        got = traced_batch.form_stats(np.array([var]), au2.reshape(1, nu))
        assert got[0][0] == len(R)
        assert np.allclose(got[1][0, :len(R)], R, rtol=1e-13, atol=0) and not got[1][0, len(R):].any()
        assert got[2][0] == pytest.approx(s_rest, rel=1e-12, abs=1e-300)
        assert got[3][0] == pytest.approx(bound, rel=1e-9, abs=1e-300)
        assert got[4][0] == pytest.approx(k4, rel=1e-9, abs=1e-300)


def test_kernel_advance_uniform_is_explicit_propagation():
    """_advance (one set's tick: old sources through the accumulated transition, folded every few
    ticks; top-k from thresholded candidates) against explicit numpy: U <- K U per tick plus the
    new sources, the error row and the next clip form's coefficients, their exact top-8 (sorted
    squares) and sums of fourth powers. Coefficient magnitudes jump between ticks so the
    candidates' threshold sometimes misses (the full ranking)."""
    rng = np.random.default_rng(11)
    sets, R, ticks = 5, 3, 40
    usd = np.array([0.866, 0.2])
    cap = ticks * usd.size
    for _set in range(sets):
        U, M = np.zeros((R, cap)), np.eye(R)
        Wn = rng.normal(size=(1, R))
        top_e, top_c, s4_c = np.zeros(bk.KMAX), np.zeros((1, bk.KMAX)), np.zeros(1)
        scratch = (np.empty((2, cap)), np.empty((R, cap)), np.empty(cap), np.empty((R, R)), np.empty((2, R)))
        ref = np.zeros((R, 0))
        n_old = ncol = 0
        for k in range(ticks):
            K = rng.normal(size=(R + 1, R)) * (0.6 if k % 9 else 3.0)
            kn = rng.normal(size=R + 1)
            err = np.concatenate((K[R] @ ref, kn[R] * usd))
            ref = np.concatenate((K[:R] @ ref, kn[:R, None] * usd[None, :]), axis=1)
            clip = Wn[0] @ ref
            n_old, ncol, s4_e = bk._advance(U, M, n_old, ncol, K, kn, usd, Wn, bk.KMAX, top_e, top_c, s4_c,
                                            (k + 1) % 4 == 0, *scratch)
            eff = np.concatenate((M @ U[:, :n_old], U[:, n_old:ncol]), axis=1)
            assert ncol == ref.shape[1]
            assert np.allclose(eff, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
            for row, top, s4 in ((err, top_e, s4_e), (clip, top_c[0], s4_c[0])):
                sq = np.sort(row * row)[::-1]
                want = np.zeros(bk.KMAX)
                want[:min(bk.KMAX, sq.size)] = sq[:bk.KMAX]
                assert np.allclose(top, want, rtol=1e-11, atol=0)
                assert s4 == pytest.approx((sq * sq).sum(), rel=1e-12, abs=0)


def test_batch_more_exact_uniform_terms_than_the_core():
    """A set whose clip form at tick 5 needs more than the core's 3 (and the previous batch's 5)
    exact uniform terms: closed form with up to KMAX, labelled, and still within the uniform
    closed form's bounds of the per-set exact (COS) results."""
    sc = analysis.load_scenario("paper-uniform")
    g = np.array([[0.05302535, 0.0989584, 0.00012297], [0.1, 0.05, 5e-5]])
    b = traced_batch.propagate_gains(sc, g, iterations=40)
    assert b.method[0] == f"closed form (some clips with up to {bk.KMAX} exact uniform terms)"
    assert b.method[1] == "closed form"
    tol = {"error_mean": TOL, "error_std": TOL, "p_error_within": 3e-4, "clamp_mass": 4e-4,
           "power_q025": 1.5e-3, "power_q975": 1.5e-3, "power_mean": 4e-5, "power_std": 4e-5}
    for i in range(2):
        ex = traced_batch._exact_summaries(b.propagation(i), 40)
        for name, t in tol.items():
            assert np.max(np.abs(b.summaries[name][i] - ex[name])) <= t, (i, name)
