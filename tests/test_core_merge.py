"""core.merge: aggregating sources into cumulant-matched ones with a W1 bound (the twin's merge)."""
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import core as uq
from sls_uq_monitor.core import merge
from sls_uq_monitor.core.arrays import UncertainArray


def _aggregate(k3, k4):
    total = 0.0
    for c, dist in merge.aggregate_components(k3, k4):
        total = total + (uq.source(dist) - float(dist.mean())) * (c / float(dist.std()))
    return total


@pytest.mark.parametrize("k3, k4", [(0.0, 0.0), (0.0, -0.6), (0.0, -1.2), (0.0, 1.5), (0.5, 1.0),
                                    (-0.8, 2.0)])
def test_aggregate_cumulants_match(k3, k4):
    k = _aggregate(k3, k4).cumulants()
    np.testing.assert_allclose(k, (0.0, 1.0, k3, k4), atol=1e-12)


def _state(dists, rng):
    """Three state values over independent sources (like the twin's x, integral, prev_error)."""
    srcs = [uq.source(d) for d in dists]
    handles = {int(s.source_ids()[0]): s for s in srcs}
    W = rng.normal(size=(3, len(srcs)))
    vals = []
    for j in range(3):
        acc = 0.5 * j
        for w, s in zip(W[j], srcs):
            acc = acc + w * s
        vals.append(acc)
    return vals, handles


def _cov(vals):
    return UncertainArray(np.array(vals, dtype=object)).cov()


def test_merged_state_keeps_the_exact_covariance_and_means():
    rng = np.random.default_rng(1)
    dists = [stats.uniform(-1, 2), stats.norm(0, 0.5), stats.laplace(0, 0.3)] * 10
    vals, handles = _state(dists, rng)
    keep = sorted(handles)[-6:]
    res = merge.merge_state(vals, keep, handles, {})
    np.testing.assert_allclose(_cov(res.values), _cov(vals), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose([v.mean() for v in res.values], [v.mean() for v in vals], rtol=1e-13)
    for old, v in zip(vals, res.values):      # kept sources keep their exact coefficients
        _, f_new = v.coefficients()
        _, f_old = old.coefficients()
        for sid in keep:
            assert f_new[sid] == pytest.approx(f_old[sid], rel=1e-13)
    assert res.trunc_ids and len(res.trunc_ids) == 3


def test_gaussian_merge_is_exact():
    rng = np.random.default_rng(2)
    vals, handles = _state([stats.norm(0, 1)] * 12, rng)
    res = merge.merge_state(vals, [], handles, {})
    assert res.trunc_ids == set() and res.carry_ids == set()
    for old, new in zip(vals, res.values):
        assert merge.error_contribution(new, res.trunc_ids) == 0.0
        d_old, d_new = uq.evaluate(old), uq.evaluate(new)
        assert uq.wasserstein(d_old, d_new) < 1e-9 * d_old.std()


def test_phantom_bound_propagates_and_bounds_w1():
    rng = np.random.default_rng(3)
    vals, handles = _state([stats.uniform(-1, 2)] * 8, rng)
    res = merge.merge_state(vals, [], handles, {})
    for old, new in zip(vals, res.values):
        bound = merge.error_contribution(new, res.trunc_ids)
        assert bound == pytest.approx(math.sqrt(2.0) * old.std(), rel=1e-12)   # nothing kept
        y = 2.0 * new - 1.0                               # the loop carries the phantom along
        assert merge.error_contribution(y, res.trunc_ids) == pytest.approx(2.0 * bound, rel=1e-14)
        assert uq.wasserstein(uq.evaluate(old), uq.evaluate(new)) <= bound
    assert merge.error_contribution(1.5, res.trunc_ids) == 0.0
    # a second merge folds the first merge's bound into its own phantoms (triangle inequality)
    again = merge.merge_state(res.values, [], {}, {}, res.trunc_ids)
    for first, second in zip(res.values, again.values):
        assert merge.error_contribution(second, again.trunc_ids) >= \
            merge.error_contribution(first, res.trunc_ids)


def test_phantoms_add_zero_variance_error_carriers():
    x = uq.source(stats.norm(0, 1))
    ph = merge.phantom(0.25, "test")
    y = merge.with_phantoms(x, [ph])
    assert y.var() == x.var() and y.mean() == x.mean()
    assert y.error_estimate() == pytest.approx(0.25)
    assert merge.error_contribution(3.0 * y, {ph.sid}) == pytest.approx(0.75)


_RELEASE_SCRIPT = """
import numpy as np
from scipy import stats
from sls_uq_monitor import core as uq
from sls_uq_monitor.core import merge
from sls_uq_monitor.core.forms import release_sources
from sls_uq_monitor.core.sources import REGISTRY, ReleasedSourceError
from sls_uq_monitor.core.value import lincomb_single_sources

srcs = [uq.source(stats.uniform(0, 1)) for _ in range(4200)]
ids = [int(s.source_ids()[0]) for s in srcs]
old = lincomb_single_sources(0.0, tuple(srcs), np.ones(len(srcs)), ids,
                             [s.form()[1][i - s.form()[2]] for s, i in zip(srcs, ids)])
sd = old.std()
(new,) = merge.merge_state([old], [], {}, {}).values
del srcs
release_sources(ids)             # enough to compact the registry past them
assert REGISTRY.base > min(ids), REGISTRY.base
assert abs(new.std() - sd) <= 1e-12 * sd and abs(uq.evaluate(new).std() - sd) <= 1e-3 * sd
try:
    uq.evaluate(old)
except ReleasedSourceError:
    print("released")
"""


def test_released_sources_raise():
    """A value over sources released after a merge is no longer evaluable: ReleasedSourceError,
    not a wrong distribution (in a fresh process: the registry compacts once the released ids
    are the bulk of it)."""
    out = subprocess.run([sys.executable, "-c", _RELEASE_SCRIPT], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "released"
