"""An analysis's registry sources live exactly as long as something can read them.

Every ``analysis.propagate`` registers ~800 sources (noise, clip residuals and phantoms); before
``core.forms.SourceLease`` they stayed registered for the process's life (+65 MB per 1000
analyses). Now the Propagation and its values hold a lease, and the next analysis releases the
sources of every lease nothing holds any more."""
import gc

import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import analysis
from sls_uq_monitor import core as uq
from sls_uq_monitor.core import forms
from sls_uq_monitor.core.sources import _MIN_CAPACITY, REGISTRY, ReleasedSourceError, SourceRegistry

PATHS = [True, "tape", False]     # compiled, tape, value objects


@pytest.fixture(scope="module")
def scenario():
    return analysis.load_scenario("paper-uniform")


def _settle():
    gc.collect()
    analysis.release_unused_sources()


def _released(i):
    try:
        return REGISTRY.sources[i] is None
    except ReleasedSourceError:     # its slot reclaimed already
        return True


def _stats(d):
    """Every statistic a result offers, as plain values (compared exactly)."""
    return [d.mean(), d.std(), d.skewness(), d.kurtosis(), d.mode(), d.quantile(0.3), d.quantile(0.99),
            d.cdf(-0.5), d.interval(0.9), list(d.sample(5, np.random.default_rng(1))), d.error_estimate]


_LOOP = """
import gc, json, sys
from sls_uq_monitor import analysis
from sls_uq_monitor.core.sources import REGISTRY
traced = json.loads(sys.argv[1])
sc = analysis.load_scenario("paper-uniform")
out = []
for i in range(9):
    r = analysis.propagate(sc, traced=traced)
    r.error[199].quantile(0.3)
    per_call = r.sources.stop - r.sources.first
    del r
    gc.collect()
    analysis.release_unused_sources()
    out.append((REGISTRY.live_count(), REGISTRY.stored_count(), per_call))
print(json.dumps(out))
"""


@pytest.mark.parametrize("traced", PATHS)
def test_repeated_analyses_keep_the_registry_bounded(traced):
    # in a fresh process: the registry's storage also depends on what else a process keeps
    import json
    import subprocess
    import sys
    proc = subprocess.run([sys.executable, "-c", _LOOP, json.dumps(traced)], capture_output=True, text=True,
                          timeout=600, check=True)
    counts = json.loads(proc.stdout)
    # each analysis registered ~800 sources (noise, clip residuals and phantoms) ...
    assert all(per_call > 700 for _, _, per_call in counts)
    # ... and all of them are released again: nothing live is left, the storage is flat
    assert [live for live, _, _ in counts] == [counts[0][0]] * len(counts) and counts[0][0] < 10
    assert max(stored for _, stored, _ in counts) <= 2 * _MIN_CAPACITY


@pytest.mark.parametrize("traced", PATHS)
def test_results_and_values_outlive_their_propagation(scenario, traced):
    r = analysis.propagate(scenario, traced=traced)
    d, p = r.error[150], r.power[199]
    ref = _stats(d) + _stats(p)
    ids1 = range(r.sources.first, r.sources.stop)
    del r
    r2 = analysis.propagate(scenario, traced=traced)
    v = r2.values[1][120]
    w = v * 2.0 + 1.0
    ref_v = _stats(uq.evaluate(v, fallback=None)) + _stats(uq.evaluate(w, fallback=None))
    ids = v.source_ids()
    del r2
    for _ in range(10):                # enough released to compact the registry past both
        analysis.propagate(scenario, traced=traced)
    _settle()
    assert all(_released(i) for i in ids1)   # the first analysis's sources were released ...
    assert _stats(d) + _stats(p) == ref      # ... and its results did not need them
    # the second one's are kept by its value (moved to the registry's overflow or not)
    assert all(REGISTRY.sources[int(i)] is not None or REGISTRY.kind[int(i)] == 9 for i in ids)
    assert _stats(uq.evaluate(v, fallback=None)) + _stats(uq.evaluate(w, fallback=None)) == ref_v
    del v, w
    _settle()
    assert all(_released(int(i)) for i in ids)


def test_a_live_propagation_makes_its_values_later(scenario):
    """The compiled analysis makes its values on first access: they are still readable after
    other analyses released theirs."""
    r = analysis.propagate(scenario)
    assert r.options["evaluator"] == "traced (compiled)"
    for _ in range(10):
        analysis.propagate(scenario)
    _settle()
    fresh = analysis.propagate(scenario)
    for k in (3, 77, 160):
        assert _stats(r.error[k]) == _stats(fresh.error[k])
        assert _stats(r.power[k]) == _stats(fresh.power[k])


def test_a_failed_analysis_releases_what_it_registered(scenario):
    _settle()
    live0 = REGISTRY.live_count()
    with pytest.raises(ValueError, match="tolerance"):
        analysis.propagate(scenario, traced=False, tolerance=-1.0)
    _settle()
    assert REGISTRY.live_count() <= live0


def test_a_lease_keeps_the_ids_it_is_told_to_keep():
    lease = forms.SourceLease()
    vals = [uq.source(stats.norm(0, 1)) for _ in range(300)]
    kept = int(vals[150].source_ids()[0])
    lease.close()
    assert lease.stop - lease.first == 300
    del lease
    gc.collect()
    assert forms.release_dead(keep=[kept]) == 300
    assert REGISTRY.sources[kept] is not None
    assert all(_released(int(v.source_ids()[0])) for i, v in enumerate(vals) if i != 150)
    assert uq.evaluate(vals[150]).std() == pytest.approx(1.0, rel=1e-12)
    forms.release_sources([kept])


def test_release_range_is_release_by_ids():
    a, b = SourceRegistry(capacity=256), SourceRegistry(capacity=256)
    for reg in (a, b):
        reg.add_block((np.arange(1000.0), 0.0, 0.0, 0.0, 0, 0.0, 0.0, 0.0, -1), [None] * 1000)
        reg.release(np.arange(100, 200))
    a.release_range(50, 900)
    b.release(np.arange(50, 900))
    for reg in (a, b):
        reg.add_block((1.0, 0.0, 0.0, 0.0, 0, 0.0, 0.0, 0.0, -1), [None] * 5000)
    assert (a.base, a.live_count(), a.stored_count()) == (b.base, b.live_count(), b.stored_count())
    assert np.array_equal(np.asarray(a.var), np.asarray(b.var))


def test_compaction_leaves_never_used_slots_zero():
    """Forms cover whole blocks of ids, so their sums read a little past the last id: those slots
    must read 0 (never a stale err of inf or var of an earlier source) after the registry reused
    its arrays."""
    reg = SourceRegistry()
    for _ in range(6):
        first = reg.n
        reg.add_block((2.0, 1.0, 1.0, np.inf, 9, 0.0, 0.0, 0.0, -1), [None] * 1500)
        reg.release_range(first, reg.n)
    reg.add_block((1.0, 0.0, 0.0, 0.0, 0, 0.0, 0.0, 0.0, -1), [None] * 3)
    past = slice(reg.n, reg.n + 1000)
    assert not np.any(reg.var[past]) and not np.any(reg.err[past]) and not np.any(reg.kind[past])
