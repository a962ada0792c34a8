"""The evaluator registry (core.methods) and the results' provenance record."""
import dataclasses
import inspect
import math

import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import core as uq
from sls_uq_monitor.core import methods

#: core.evaluate's keywords and defaults before the registry existed (its public signature)
_SIGNATURE = {"size": 32, "ttr_mode": "independent", "samples": 100_000, "seed": 0,
              "tolerance": 1e-6, "max_error": 0.05, "fallback": "mc", "fallback_samples": 1_000_000,
              "chunk": 2 ** 16, "points": 2 ** 11, "nodes": 32, "replicates": 16,   # + qmc's (issue 11)
              "condition_on": None, "strata": 4}                                   # + exact's conditioning (#15)


def test_method_names_and_public_signature():
    assert uq.METHODS == uq.method_names() == ("exact", "ttr", "mc", "qmc")
    sig = inspect.signature(uq.evaluate)
    params = dict(sig.parameters)
    assert list(params)[:2] == ["x", "method"] and params["method"].default == "exact"
    kw = {k: p.default for k, p in params.items() if p.kind is inspect.Parameter.KEYWORD_ONLY}
    assert kw == _SIGNATURE
    assert set(uq.option_names()) == set(_SIGNATURE)
    assert uq.option_default("ttr", "size") == 32 and uq.option_default("mc", "samples") == 100_000


def test_options_validation_and_keywords():
    x = uq.source(stats.norm(0, 1))
    with pytest.raises(TypeError, match="unexpected keyword argument 'sizes'"):
        uq.evaluate(x, "ttr", sizes=8)
    assert uq.evaluate(x, "exact", size=8).method == "exact"      # another method's keyword: ignored
    with pytest.raises(ValueError, match="unknown method"):
        uq.evaluate(x, "laplace")
    with pytest.raises(ValueError, match="size must be a power of two"):
        uq.options_for("ttr", size=12)
    with pytest.raises(TypeError, match="tolerance must be a number"):
        uq.options_for("exact", tolerance="1e-6")
    with pytest.raises(ValueError, match="samples must be a positive integer"):
        uq.options_for("mc", samples=0)
    o = uq.options_for("mc", samples=2000.0, size=4)
    assert o.samples == 2000 and isinstance(o.samples, int)
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.samples = 3
    assert o.reseeded(5).seed == 5 and uq.options_for("ttr").reseeded(5) == uq.options_for("ttr")
    assert uq.options_for("exact", fallback=None).reseeded(5).seed == 0    # seed unused: unchanged
    assert uq.options_for("exact").reseeded(5).seed == 5
    assert uq.options_for("mc", samples=2000) is uq.options_for("mc", samples=2000)   # immutable, shared
    d = uq.evaluate_with(uq.source(stats.uniform(0, 1)), uq.options_for("ttr", size=8))
    assert d.method == "ttr" and d.provenance.options.size == 8


def test_options_from_params():
    section = {"method": "ttr", "size": "16", "samples": 50, "seed": 3, "tolerance": 1e-4, "window": 9}
    assert methods.get("ttr").options.from_params(section) == uq.options_for("ttr", size=16)
    mc = methods.get("mc").options.from_params(section)
    assert (mc.samples, mc.seed) == (50, 3)
    ex = methods.get("exact").options.from_params(section)
    assert ex.tolerance == 1e-4 and ex.seed == 3


@pytest.mark.parametrize("method", uq.METHODS)
def test_provenance_is_the_record_of_how_a_result_was_made(method):
    x = np.clip(uq.source(stats.uniform(-1, 2)) + 0.3 * uq.source(stats.norm(0, 1)), -0.8, 0.9)
    d = uq.evaluate(x, method, samples=4000, size=16)
    p = d.provenance
    assert isinstance(p, uq.Provenance)
    assert p.method == p.requested == method == d.method
    assert p.options == uq.options_for(method, samples=4000, size=16)
    assert d.error_estimate == p.error_estimate and d.info == p.info
    assert p.fallback_reason is None
    with pytest.raises(AttributeError):
        d.method = "other"
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.method = "other"
    with pytest.raises(TypeError):
        d.info["x"] = 1
    if method == "mc":
        assert p.error_estimate == pytest.approx(1.29 * d.std() / math.sqrt(4000))
    if method == "ttr":
        assert p.error_estimate is None and p.info["size"] == 16
    if method == "exact":
        assert p.info["clip_mass_lo"] == d.mass_lo
    if method == "qmc":
        assert p.info["sources"] == 2 and 0 < p.error_estimate < 1.29 * d.std() / math.sqrt(p.info["evaluations"])
    pm = uq.evaluate(2.5, method)
    assert pm.provenance.method == method and pm.error_estimate == 0.0
    assert uq.SampleDist(np.arange(3.0)).provenance is None   # built directly: no record


def test_fallback_provenance_names_the_method_used_and_why():
    x = uq.source(stats.norm(0, 1))
    d = uq.evaluate(np.exp(2.0 * x) * x, fallback_samples=20000)
    p = d.provenance
    assert (p.requested, p.method) == ("exact", "mc")
    assert d.method == p.label == "mc (fallback from exact)"
    assert "max_error" in p.fallback_reason and p.options.fallback_samples == 20000
    assert p.info["samples"] == 20000 and p.info["exact_error_estimate"] > 0


def test_a_new_evaluator_is_one_registration():
    @dataclasses.dataclass(frozen=True)
    class MeanOptions(methods.MethodOptions):
        seed: int = 0

    def evaluate(x, options):
        return uq.stamp(uq.PointMass(x.mean()), uq.Provenance("mean", "mean", options, None))

    methods.register(methods.Method("mean", MeanOptions, evaluate, rank=9))
    try:
        assert uq.method_names() == ("exact", "ttr", "mc", "qmc", "mean")
        d = uq.evaluate(uq.source(stats.norm(2, 1)), "mean")
        assert d.method == "mean" and d.mean() == 2.0
        bad = dataclasses.make_dataclass("BadOptions", [("seed", int, 1)], bases=(methods.MethodOptions,),
                                         frozen=True)
        with pytest.raises(ValueError, match="differs"):    # one default per evaluate keyword
            methods.register(methods.Method("bad", bad, evaluate))
    finally:
        methods.unregister("mean")
    assert uq.method_names() == uq.METHODS


def test_a_source_with_an_infinite_error_unit_does_not_poison_later_values():
    """A log of a value reaching 0 leaves a residual whose error unit is infinite; values that do not
    use it keep a finite error estimate (it was 0 * inf = NaN for every later value covering its id,
    so they all fell back to Monte Carlo for the rest of the process)."""
    import numpy as np
    from scipy import stats

    from sls_uq_monitor import core as uq
    with np.errstate(all="ignore"):
        bad = np.log(uq.source(stats.uniform(-1, 2)))
    assert not np.isfinite(bad.error_estimate()) or bad.error_estimate() > 0
    d = uq.evaluate(uq.source(stats.norm(0, 1)), "exact", fallback="mc")
    assert d.method == "exact" and d.provenance.error_estimate == 0.0


def test_earlier_non_gaussian_sources_do_not_change_later_results():
    """Forms are block-aligned, so a new form's id range also covers older sources it does not use;
    whether those are heavy-tailed or 'other' kinds must not change how the form is evaluated
    (it did: 9e-8 degC in the quantiles of a Gaussian analysis after a Laplace one, which broke the
    exact offline reproduction of recorded runs in a long test session)."""
    import numpy as np
    from scipy import stats

    from sls_uq_monitor import analysis
    sc = analysis.load_scenario("paper-gaussian").with_overrides(
        thermal_camera={"pixel_noise_std": 0.2, "quantization": 0.1}, iterations=60)

    def quantiles():
        r = analysis.propagate(sc)
        return np.array([r.error[k].quantile([0.05, 0.5, 0.95]) for k in range(0, 60, 6)])
    before = quantiles()
    analysis.propagate(analysis.load_scenario("paper-gaussian"), noise=stats.laplace(0, 0.35), iterations=30)
    assert np.array_equal(quantiles(), before)


_PROBE = """
from scipy import stats
from sls_uq_monitor import analysis
r = analysis.propagate('paper-gaussian', noise=stats.uniform(-1.5, 3), iterations=120)
print(repr([float(v) for v in r.power[119].interval(0.95)] + [float(r.error[119].quantile(0.3))]))
"""


def test_exact_results_do_not_depend_on_what_the_process_evaluated_before():
    """Results once depended, in the last bits, on the process's history: on which tails an earlier
    analysis had left in the clip's memo, and on where in its id block the analysis's first source
    fell (numpy's and BLAS's sums group terms by position; ``SourceRegistry.align``): a sweep's rows
    then depended on which worker ran which task first."""
    import subprocess
    import sys

    from scipy import stats

    from sls_uq_monitor import analysis
    env = {**__import__("os").environ, "OPENBLAS_NUM_THREADS": "1"}
    fresh = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env, check=True)
    from threadpoolctl import threadpool_limits
    with threadpool_limits(1):   # BLAS sums in one thread's order, like the fresh process's
        for noise in (None, stats.laplace(0, 0.35), stats.logistic(0, 0.3)):
            analysis.propagate("paper-uniform", noise=noise, iterations=120).power[119].std()
        keep = [uq.source(stats.norm(0, 1)) for _ in range(5)]   # the next id mid-block
        out = {}
        exec(_PROBE.replace("print(", "out['v'] = ("), {"out": out})
    assert out["v"] == fresh.stdout.strip() and keep


def test_a_law_in_use_keeps_its_one_source_object_past_the_prototype_cache():
    """The prototype cache keeps the 128 latest laws; a law pushed out of it while its sources are
    still alive (registry rows, the compiled run's cached noise) must come back as the same Source
    object, hence the same group number. A second object made the compiled run's sources (cached
    probe) and the tape's differ in their ``grp`` column for one law (seen once in a full test run)."""
    from scipy import stats

    from sls_uq_monitor.core import sources
    law = stats.norm(0.0, 0.123456)
    kept = uq.source(law)
    src = sources.REGISTRY.sources[int(kept.source_ids()[0])]
    group = sources.group_of(src)
    for i in range(sources._CACHE_MAX + 5):       # push the law out of both caches
        uq.source(stats.norm(0.0, 1.0 + 1e-3 * i))
    key = sources._proto_key(law)
    assert key not in sources._PROTOTYPES
    again = uq.source(stats.norm(0.0, 0.123456))   # an equal law, a new frozen object
    src2 = sources.REGISTRY.sources[int(again.source_ids()[0])]
    assert src2 is src and sources.group_of(src2) == group
    assert int(sources.REGISTRY.grp[int(again.source_ids()[0])]) == group


def test_a_clip_residual_by_the_fast_path_is_the_residual_source_registered():
    """``SourceRegistry.add_residual`` (its object made on first access) writes the row ``add`` of a
    ResidualSource writes, and the object it makes later is that source."""
    from sls_uq_monitor.core import sources
    reg = sources.REGISTRY
    a = reg.add(sources.ResidualSource(0.37, "clip"))
    b = reg.add_residual(0.37)
    for name in ("var", "k3", "k4", "err", "kind", "slo", "shi", "unif", "grp"):
        assert getattr(reg, name)[a] == getattr(reg, name)[b], name
    src = reg.sources[b]
    assert isinstance(src, sources.ResidualSource) and src.err_unit == 0.37 and reg.sources[b] is src
