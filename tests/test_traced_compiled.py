"""The compiled single run (``traced.propagate_compiled``, ``analysis.propagate``'s default where it
applies) against the tape (``traced.propagate_tape``, itself the value objects' bit for bit:
test_traced.py).

The compiled run keeps the forms as dense rows and composes each tick (other float operations in
another order), so it equals the tape to rounding: asserted <= 1e-12 on every statistic of every
iteration (measured ~3e-14); the provenance error estimates to 1e-11 absolute and the registered
sources' err_units to 1e-9 relative (check_compiled_is_tape: a cancellation amplifies rounding
there); the
registered sources' kinds and other parameters equal, in the tape's order. Where it does not
apply it raises NotCompiled before registering anything, and ``propagate`` runs the tape, labelled.
"""
import dataclasses

import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import analysis, traced
from sls_uq_monitor import core as uq
from sls_uq_monitor.core import sources as _sources
from sls_uq_monitor.core.sources import REGISTRY

from test_traced import _stats, max_diff

TOL = 1e-12
ERR_RTOL = 1e-9
EST_TOL = 1e-11
SAT_STD_RTOL = 1e-5
OPTS = uq.options_for("exact", fallback=None).params()


def _run(fn, sc, terms, n):
    """(Propagation, first id, columns of the sources it registered)."""
    REGISTRY.align()
    first = REGISTRY.n
    res = fn(sc, OPTS, terms, n)
    ids = slice(first, REGISTRY.n)
    cols = {name: np.asarray(getattr(REGISTRY, name)[ids]) for name in _sources._COLUMNS}
    return res, first, cols


def _error_estimates(res, n):
    return np.array([[(d.error_estimate or 0.0) for d in (res.error[k], res.power[k])] for k in range(n)])


def _power_diffs(a, b, n):
    """|a - b| of test_traced's statistics of every iteration's power (rows: iterations; column
    1 the std)."""
    pts = (0.0, 0.5, 1.5, 2.25)
    return np.array([np.abs(_stats(a.power[k], pts) - _stats(b.power[k], pts)) for k in range(n)])


def check_compiled_is_tape(sc, n, terms=None, saturated=False):
    """Compiled == tape: every statistic of every iteration, error estimates, registered sources.
    ``saturated``: the power's std where nearly all its mass sits at the clamp is checked
    separately (test_saturated_power_std_is_ill_conditioned)."""
    terms = sc.assumed_error_terms() if terms is None else terms
    comp, _, cc = _run(traced.propagate_compiled, sc, terms, n)
    tape, _, ct = _run(traced.propagate_tape, sc, terms, n)
    if saturated:
        pd = _power_diffs(comp, tape, n)
        err_d = max(float(np.max(np.abs(_stats(comp.error[k], (-1.0, 0.0, 0.7)) - _stats(tape.error[k], (-1.0, 0.0, 0.7)))))
                    for k in range(n))
        assert max(err_d, float(np.delete(pd, 1, axis=1).max())) <= TOL
        std_t = np.array([tape.power[k].std() for k in range(n)])
        assert np.all(pd[:, 1] <= TOL + SAT_STD_RTOL * std_t)
    else:
        d = max_diff(comp, tape, n)
        assert d <= TOL, d
    # The error estimates sum |coefficient| * err_unit; the residual sigma of a barely active clip
    # is the root of a difference that cancels to ~1e-7 of its terms (res_var in clip_plan), so
    # the forms' rounding moves it ~3e-8 relative (the tape's own arithmetic has that rounding
    # too): measured max |difference| 1.8e-12 (a tick whose estimate that residual dominates:
    # 3e-8 of it), asserted <= EST_TOL absolute (a phantom's or residual's err_unit that is
    # wrong or missing moves them by 1e-9 and up).
    est_c, est_t = _error_estimates(comp, n), _error_estimates(tape, n)
    assert np.max(np.abs(est_c - est_t)) <= EST_TOL
    # the same sources in the same order: noise, then each clip's phantom / residual (the compiled
    # run's block follows its noise probe's sources and an alignment)
    m = ct["kind"].shape[0]
    for name in ("kind", "var", "k3", "k4", "unif", "grp", "slo", "shi"):
        assert np.array_equal(cc[name][-m:], ct[name]), name
    # (phantoms' err_units deep in a tail, ~1e-232, move most: measured 2.4e-10 relative)
    assert np.allclose(cc["err"][-m:], ct["err"], rtol=ERR_RTOL, atol=0.0)
    return comp, tape, ct


def _with(sc, **pid):
    return dataclasses.replace(sc, pid=dataclasses.replace(sc.pid, **pid))


@pytest.mark.parametrize("name", ["paper-gaussian", "paper-uniform"])
def test_paper_noises_every_iteration(name):
    sc = analysis.load_scenario(name)
    res = analysis.propagate(sc)
    assert res.options["evaluator"] == "traced (compiled)"
    comp, tape, cols = check_compiled_is_tape(sc, sc.iterations)
    # the run registers noise, residual and phantom sources (every path of the plan is exercised)
    kinds = set(cols["kind"].tolist())
    assert {8, 9} <= kinds and (1 if name == "paper-uniform" else 0) in kinds
    p = comp.power[sc.iterations - 1]
    assert p.provenance.method == "exact" and 0.0 < 1.0 - float(p.cdf(2.3 - 1e-9)) < 0.05


@pytest.mark.parametrize("n", [1, 2, 200])
@pytest.mark.parametrize("gains", [dict(kp=0.2, ki=0.0, kd=1e-3),                 # no integral action
                                   dict(kp=0.3, ki=0.2, kd=0.01),
                                   dict(kp=0.1, ki=0.05, kd=5e-5, setpoint=200.0)])   # clamp saturated
def test_gain_sets_and_lengths(gains, n):
    for name in ("paper-gaussian", "paper-uniform"):
        sc = _with(analysis.load_scenario(name), **gains)
        comp, _, cols = check_compiled_is_tape(sc, n, saturated="setpoint" in gains)
        if "setpoint" in gains and n == 200:
            # saturated: the power sits at p_max with all its mass ("bound" plans: phantoms only)
            assert comp.power[n - 1].mean() == pytest.approx(2.3, abs=1e-6)


def test_saturated_power_std_is_ill_conditioned():
    """Where all but 1e-8 of the power's mass sits at p_max (setpoint 200, tick 2) the core's
    clipped law's std (1.8e-6 W) moves by 5.6e-12 (3e-6 of it) when its input's constant moves by
    ONE ulp: the tape's own result is that sensitive, so no path that is not bit for bit the tape
    can match this statistic to 1e-12. SAT_STD_RTOL (1e-5 of the std) covers it."""
    from sls_uq_monitor.core.value import from_form
    sc = _with(analysis.load_scenario("paper-gaussian"), setpoint=200.0)
    tape = traced.propagate_tape(sc, OPTS, sc.assumed_error_terms(), 3)
    p = tape.values[1][2]
    c, a, o = p._p.form()
    cp, ap, op = p.form()
    stds = []
    for x in (c, np.nextafter(c, -np.inf)):
        v = from_form(cp, ap, op, "clip", (from_form(x, a, o, "traced", (None,)),) + tuple(p._q))
        stds.append(uq.evaluate(v, "exact", **OPTS).std())
    assert stds[0] == tape.power[2].std()
    assert 1e-12 < abs(stds[1] - stds[0]) <= SAT_STD_RTOL * stds[0]


def test_two_noise_terms():
    """A tick's noise of two terms (normal + uniform): two new sources per tick, in order."""
    from sls_thermal_plant.measurement_noise import ErrorTerm
    sc = analysis.load_scenario("paper-gaussian")
    terms = (ErrorTerm("frame", stats.uniform(-1.0, 2.0)), ErrorTerm("pixel", stats.norm(0.1, 0.2)))
    check_compiled_is_tape(sc, 60, terms)


def _tape_bits(res, n):
    return np.array([[d.mean(), d.std(), float(d.quantile(0.3)), float(d.cdf(0.0))]
                     for k in range(n) for d in (res.error[k], res.power[k])])


@pytest.mark.parametrize("case", ["laplace", "uniform needs quadrature"])
def test_not_compiled_runs_the_tape_labelled(case):
    """Where the compiled run does not reproduce the core (a noise other than new normal /
    uniform sources; a clip whose form needs more than the core's 3 exact uniform terms, where the
    core integrates by quadrature), propagate runs the tape, says why, and its results are the
    tape's bit for bit (nothing was registered by the attempt)."""
    if case == "laplace":
        sc, noise, n = analysis.load_scenario("paper-gaussian"), stats.laplace(0, 0.4), 40
        reason = "the noise is not one new normal or uniform source per term and tick"
    else:
        sc = _with(analysis.load_scenario("paper-uniform"), kp=0.05302535, ki=0.0989584, kd=0.00012297)
        noise, n, reason = None, 40, "tick 3: a clip's form leaves the core's closed form"
    terms = sc.assumed_error_terms() if noise is None else sc.measurement_error_terms(noise)
    n_before = REGISTRY.n
    with pytest.raises(traced.NotCompiled, match=reason):
        traced.propagate_compiled(sc, OPTS, terms, n)
    if case != "laplace":   # only the noise probe's two sources per term
        assert REGISTRY.n - n_before == 2 * len(terms)
    res = analysis.propagate(sc, noise=noise, iterations=n)
    assert res.options["evaluator"] == f"traced (tape; not compiled: {reason})"
    ref = analysis.propagate(sc, noise=noise, iterations=n, traced="tape")
    assert ref.options["evaluator"] == "traced (tape)"
    assert np.array_equal(_tape_bits(res, n), _tape_bits(ref, n))


def test_trace_cache_keys_on_the_gains():
    """The cached trace is per (loop_step, model, PID values): other gains give another program."""
    sc = analysis.load_scenario("paper-gaussian")
    a = analysis.propagate(sc, iterations=30)
    b = analysis.propagate(_with(sc, kp=0.15), iterations=30)
    ref = analysis.propagate(_with(sc, kp=0.15), iterations=30, traced="tape")
    assert max_diff(b, ref, 30) <= TOL
    assert abs(a.power[29].std() - b.power[29].std()) > 1e-4


def test_block_registration_and_lazy_residuals():
    """SourceRegistry.add_block writes the columns as add / add_phantom would; a lazily
    registered clip residual is a ResidualSource with its err_unit on first access."""
    REGISTRY.align()
    ref_r = REGISTRY.add(_sources.ResidualSource(1.25, "clip"))
    ref_p = REGISTRY.add_phantom(0.5)
    src = _sources.make_source(stats.uniform(-1, 2))
    ref_u = REGISTRY.add(src)
    cols = [np.array([getattr(REGISTRY, name)[i] for i in (ref_r, ref_p, ref_u)], dtype=dt)
            for name, dt in zip(_sources._COLUMNS, _sources._DTYPES)]
    first = REGISTRY.add_block(cols, [_sources.LAZY_RESIDUAL, None, src])
    assert REGISTRY.n == first + 3
    for name in _sources._COLUMNS:
        col = getattr(REGISTRY, name)
        assert np.array_equal(np.asarray(col[first:first + 3]), np.asarray(col[ref_r:ref_r + 1].tolist()
                                                                             + [col[ref_p], col[ref_u]])), name
    r = REGISTRY.sources[first]
    assert type(r) is _sources.ResidualSource and r.err_unit == 1.25 and r.name == "clip"
    assert REGISTRY.sources[first] is r           # made once
    assert REGISTRY.sources[first + 1] is None and REGISTRY.sources[first + 2] is src
