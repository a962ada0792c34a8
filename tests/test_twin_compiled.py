"""The monitor's twin with the compiled tick (``evaluator='compiled'``, the default) against the
tape (``evaluator='traced'``, itself the value objects' bits: ``test_twin_traced.py``): every
statistic the monitor publishes, every tick, through merges, bad frames, fallbacks to the tape and
a switch of the assumed noise.

The compiled tick composes each tick's outputs as small matrices times the registers' rows
(``batch_kernels.single_run``) where the tape runs the objects' elementwise operations, so the
forms agree to rounding only: distribution statistics within the issue's 1e-12 (a location
statistic relative to max(|value|, std), a shape statistic or probability to max(|value|, 1);
measured <= 7e-14). The error bounds (``error_estimate``, ``truncation_bound``, the carried
approximation error) sum the err units of the clips' phantoms, tail expectations far out in a
Gaussian tail (E(D - t)_+ at t up to ~35 std) whose relative sensitivity to the form's constant
is ~(t / std)^2: they agree to BOUND_TOL relative to max(|value|, std) (measured <= 3e-11), far below any use of a
W1 bound. The one exception is the mode of a flat-topped law (the paper-uniform error's first
ticks: one uniform term of 5.2 degC dominating): ``result.mode_on_grid`` takes the run of grid cells
within MODE_PLATEAU_REL of the maximum density, and where the COS series' ripple splits that run the
last bits pick one end of the plateau or the other (measured: 1 tick of 460, 1.08 vs 4.06 degC);
there both values are asserted to be modes of the law (its density within 2 * MODE_PLATEAU_REL of
its maximum at each). Where the tape runs a tick instead (a noise or state outside the compiled closed form)
the results are the tape's bits and the label says how many ticks and why.
"""
import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor.core.result import MODE_PLATEAU_REL
from sls_uq_monitor.core.sources import REGISTRY
from sls_uq_monitor.scenario import load_scenario
from sls_uq_monitor.twin import DistributionalTwin
from test_twin_traced import LEVELS, _run

TOL = 1e-12
BOUND_TOL = 1e-9
SWITCH_TOL = 1e-10
ERR_UNIT_TOL = 1e-6
BOUNDS = {"error_estimate", "truncation_bound", "carry"}
LOCATION = {"mean", "std", "mode"}


def _is_mode(d, x):
    """x is a mode of the law d: its density there within 2 * MODE_PLATEAU_REL of the maximum."""
    lo, hi = d.bounds()
    peak = float(np.max(d.pdf(np.linspace(lo, hi, 8193))))
    return float(d.pdf(np.array([x]))[0]) >= (1.0 - 2.0 * MODE_PLATEAU_REL) * peak


def _worst(a, b, dists=None):
    """(largest difference of a distribution statistic, of an error bound) between two _run's
    rows, each with where it is (module docstring); tracked_sources must be equal. A mode that
    differs is checked as a plateau's (module docstring) on ``dists`` (a's laws) and counted."""
    worst = {False: (0.0, None), True: (0.0, None)}
    plateaus = 0
    for k, (ra, rb) in enumerate(zip(a, b)):
        std = [rb[0][1][1], rb[1][1][1]]
        assert ra[2][1][0] == rb[2][1][0], (k, "tracked_sources")
        for out, ((names, va), (_, vb)) in enumerate(zip(ra[:2], rb[:2])):
            for n, x, y in zip(names, va, vb):
                bound = n in BOUNDS
                loc = n in LOCATION or n.startswith("q") or n.startswith("ci")
                scale = max(abs(y), std[out] if loc or bound else 1.0, 1e-300)
                r = abs(x - y) / scale
                if n == "mode" and r > TOL and dists is not None:
                    d = dists[2 * k + out]
                    assert _is_mode(d, x) and _is_mode(d, y), (k, out, x, y)
                    plateaus += 1
                    continue
                if r > worst[bound][0]:
                    worst[bound] = (r, (k, out, n, x, y))
    return worst[False], worst[True], plateaus


def _check(scenario, ticks, noise_terms=None, switch=None, tol=TOL, **kw):
    dists = []
    c, rc = _run(scenario, "compiled", ticks, noise_terms, switch, dists=dists, **kw)
    t, rt = _run(scenario, "traced", ticks, noise_terms, switch, **kw)
    assert t.evaluator == "traced"
    assert c.merges == t.merges and c.merges >= 3
    assert c.compiled_ticks + c.tape_ticks == ticks
    (stat, where), (bound, bwhere), plateaus = _worst(rc, rt, dists)
    print(f"compiled vs tape over {ticks} ticks: statistics {stat:.3g} ({where}), bounds {bound:.3g} ({bwhere}), "
          f"{plateaus} plateau modes; {c.evaluator}")
    assert stat <= tol, where
    assert plateaus <= 2
    assert bound <= BOUND_TOL, bwhere
    return c, stat


@pytest.mark.parametrize("name", ["paper-gaussian", "paper-uniform"])
def test_paper_noises_every_tick_compiled(name):
    # the default windows (16 / 256), so the uniform run's merges keep its full window
    c, stat = _check(load_scenario(name), 460 if name == "paper-uniform" else 260)
    assert c.evaluator == "compiled" and c.tape_ticks == 0
    assert stat > 0.0    # the compiled tick is really what ran (its rounding is not the tape's)


def test_a_noise_outside_the_closed_form_runs_on_the_tape_and_says_so():
    sc = load_scenario("paper-gaussian")
    terms = sc.measurement_error_terms(stats.laplace(0.0, 0.3536))
    c, stat = _check(sc, 60, noise_terms=terms, window=12, merge_every=12)
    assert c.compiled_ticks == 0 and stat == 0.0     # the tape's own bits
    assert c.evaluator == "compiled (tape on 60 of 60 ticks: a noise that is not normal or uniform)"


def test_per_run_sources_run_on_the_tape():
    sc = load_scenario("mlx90640")
    c, stat = _check(sc, 64, window=16, merge_every=16)
    # the first tick compiled (the run's sources are new then), every later one on the tape
    assert c.compiled_ticks == 1 and stat <= TOL
    assert c.evaluator == "compiled (tape on 63 of 64 ticks: a per-run noise source)"


def test_switching_to_a_noise_outside_the_closed_form_mid_run():
    """Uniform noise compiled, then Laplace noise: its sources make the state leave the closed
    form, so the tape runs from the switch on (and after the merges too: the state's aggregates).
    The tape then continues from the compiled ticks' state, equal to the tape's to rounding; its
    quadrature clips (Laplace) amplify that rounding more than closed forms do: SWITCH_TOL
    (measured 5.9e-12, the power's kurtosis)."""
    sc = load_scenario("paper-uniform")
    laplace = sc.measurement_error_terms(stats.laplace(0.0, 0.3536))
    c, _ = _check(sc, 150, switch=(70, laplace), window=32, merge_every=16, tol=SWITCH_TOL)
    assert c.compiled_ticks == 70 and c.tape_ticks == 80
    assert "tape on 80 of 150 ticks" in c.evaluator


def test_the_compiled_tick_registers_the_tapes_sources():
    """The sources a tick creates (noise, clip residuals and phantoms): the same ids, kinds and
    err units, in the same order, as the tape. An err unit is an error estimate: far tail
    expectations and the Edgeworth term's 4th-difference stencil over the uniform corners (sums
    of terms of alternating sign) amplify the forms' rounding, so ERR_UNIT_TOL (measured 3.6e-8,
    a phantom's 6.6e-4 degC)."""
    sc = load_scenario("paper-uniform")
    got = {}
    for ev in ("compiled", "traced"):
        twin = DistributionalTwin(sc, evaluator=ev, window=24, merge_every=16)
        rec = []
        for k in range(90):
            n0 = REGISTRY.n
            twin.advance(bad_frame=k in (3, 50))
            rec.append([(i - n0, int(REGISTRY.kind[i]), float(REGISTRY.err[i]),
                         type(REGISTRY.sources[i]).__name__) for i in range(n0, REGISTRY.n)])
        got[ev] = rec
    kinds = [[r[:2] + r[3:] for r in tick] for tick in got["compiled"]]
    assert kinds == [[r[:2] + r[3:] for r in tick] for tick in got["traced"]]
    assert {r[1] for tick in got["compiled"] for r in tick} >= {1, 8, 9}   # uniform noise, residuals, phantoms
    err_c = np.array([r[2] for tick in got["compiled"] for r in tick])
    err_t = np.array([r[2] for tick in got["traced"] for r in tick])
    # (err units below 1e-12 -- tails ~30 std out, the farthest the most sensitive -- to 1e-12 absolute)
    diff = np.abs(err_c - err_t) / np.maximum(np.abs(err_t), 1e-12)
    i = int(diff.argmax())
    print(f"err units: max relative difference {diff.max():.3g} ({err_c[i]!r} vs {err_t[i]!r}, kind "
          f"{[r[1] for tick in got['traced'] for r in tick][i]})")
    assert diff.max() <= ERR_UNIT_TOL


@pytest.mark.parametrize("name", ["paper-gaussian", "paper-uniform"])
def test_the_closed_form_gaussian_laws_are_the_cores(name):
    """The compiled twin's closed-form law of a tick's Gaussian error / power (``_normal_law``) is
    bit for bit the result ``core.evaluate`` gives for the same value: its kind, parameters,
    provenance (error estimate, details) and so every statistic. With uniform noise (non-Gaussian
    terms) the core evaluates them all."""
    from sls_uq_monitor import core as uq
    from sls_uq_monitor.core.result import ClippedDist, NormalDist

    twin = DistributionalTwin(load_scenario(name))
    closed = 0
    for k in range(150):
        tv = twin.advance(merge=False, bad_frame=k in (0, 40, 41))
        for v in (tv.error, tv.power):
            got, want = twin.evaluate(v), uq.evaluate_with(v, twin.options)
            assert type(got) is type(want)
            if twin._normal_law(v) is not None:
                closed += 1
            for d in (got, want):
                assert d.provenance.method == "exact" and d.provenance.requested == "exact"
            assert got.provenance == want.provenance, (k, got.provenance, want.provenance)
            base_g, base_w = (got.base, want.base) if type(got) is ClippedDist else (got, want)
            if type(base_g) is NormalDist:
                assert (base_g.mu, base_g.sigma) == (base_w.mu, base_w.sigma)
            assert list(got.quantile(LEVELS)) == list(want.quantile(LEVELS))
            assert (got.mean(), got.std(), got.skewness(), got.kurtosis(), got.mode()) == \
                (want.mean(), want.std(), want.skewness(), want.kurtosis(), want.mode())
        twin.merge_if_due()
    if name == "paper-gaussian":
        assert closed >= 2 * 150 - 10     # all but the first tick's single-source error and the bad frames' powers
    else:
        assert closed == 0


def test_two_noise_terms_per_tick():
    """A normal and a uniform term per tick (e.g. the camera's error and a rounding term): two new
    columns per tick in the compiled tick, in the terms' order."""
    sc = load_scenario("paper-gaussian")
    terms = tuple(sc.measurement_error_terms(stats.norm(0.05, 0.3))) + \
        tuple(sc.measurement_error_terms(stats.uniform(-0.4, 0.8)))
    c, _ = _check(sc, 100, noise_terms=terms, window=24, merge_every=16)
    assert c.evaluator == "compiled" and c.tape_ticks == 0
