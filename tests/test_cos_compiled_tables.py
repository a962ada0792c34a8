"""The compiled COS loop (``cf_kernels.cos_loop_closed``) for forms with Laplace terms and cf-table
groups none of whose factors is skipped beyond its table (tables that end where |phi| < 1e-15, the
t's closed form), against the Python loop of ``affine_law._cos`` (``COMPILED_LOOP = False``):
every CosDist field bit for bit; forms whose table has a direct continuation beyond its end, or
ends early (a numerical table), keep the Python loop."""
import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import core as uq
from sls_uq_monitor.core import affine_law
from sls_uq_monitor.core import cf_kernels as ck

from conftest import count_calls
from test_cos_compiled import _assert_same, _both


def _ids(dists):
    return np.array([int(affine_law.terms(uq.source(d))[1][0]) for d in dists])


@pytest.fixture(scope="module")
def pools():
    rng = np.random.default_rng(17)
    make = {"lap": lambda: stats.laplace(0, 0.3), "t5": lambda: stats.t(5, 0, 0.4),
            "t7": lambda: stats.t(7, 0.1, 0.3), "logi": lambda: stats.logistic(0, 0.2),
            "t4": lambda: stats.t(4, 0, 0.3), "g": lambda: stats.norm(0, 0.5),
            "u": lambda: stats.uniform(-0.5, 1.0), "gam": lambda: stats.gamma(3, scale=0.2),
            "beta": lambda: stats.beta(2, 5)}
    out = {k: _ids([f() for _ in range(300)]) for k, f in make.items()}
    out["rng"] = rng
    return out


def _form(pools, rng, counts):
    ids, coef = [], []
    for k, n in counts.items():
        ids.append(rng.choice(pools[k], n, replace=False))
        coef.append(rng.choice([-1, 1], n) * np.exp(rng.uniform(-7, 0.5, n)))
    order = rng.permutation(sum(counts.values()))
    return float(rng.normal()), np.concatenate(ids)[order], np.concatenate(coef).astype(float)[order]


@pytest.mark.parametrize("counts", [{"lap": 2, "g": 1}, {"lap": 200, "g": 30}, {"t5": 250, "lap": 2, "g": 5},
                                    {"t5": 3}, {"t7": 40, "t5": 40, "u": 20}, {"logi": 100, "g": 3},
                                    {"t4": 120, "lap": 5}, {"lap": 50, "u": 50}])
def test_compiled_loop_for_laplace_and_table_forms_bit_for_bit(pools, monkeypatch, counts):
    rng = np.random.default_rng(len(str(counts)))
    calls = count_calls(monkeypatch, ck, "cos_loop_closed")
    for _ in range(3):
        c, ids, coef = _form(pools, rng, counts)
        for tol in (1e-6, 1e-7, 1e-10):
            calls.clear()
            new, old = _both(c, ids, coef, tol)
            assert calls               # the compiled loop ran (for ``new``; not for ``old``)
            _assert_same(new, old)


@pytest.mark.parametrize("counts", [{"gam": 20, "g": 1}, {"beta": 30, "lap": 3}])
def test_tables_with_a_continuation_or_an_early_end_keep_the_python_loop(pools, monkeypatch, counts):
    rng = np.random.default_rng(3)
    calls = count_calls(monkeypatch, ck, "cos_loop_closed")
    c, ids, coef = _form(pools, rng, counts)
    new, old = _both(c, ids, coef, 1e-6)
    assert not calls
    _assert_same(new, old)


def test_monitor_laws_bit_for_bit():
    """A t(5) and a Laplace twin's error and power laws (their forms: the noise's group, merged
    aggregates, residuals) through evaluate, compiled loop against Python loop."""
    from sls_uq_monitor.scenario import load_scenario
    from sls_uq_monitor.twin import DistributionalTwin
    for noise, params in (("t", [5, 0, 0.3873]), ("laplace", [0, 0.3536])):
        sc = load_scenario("paper-gaussian").with_overrides(
            thermal_camera={"noise": noise, "noise_parameters": params})
        twin = DistributionalTwin(sc, method="exact", evaluator="compiled")
        for k in range(150):
            tv = twin.advance()
            if k % 37 == 36:
                for uv in (tv.error, tv.power):
                    c, ids, coef = affine_law.terms(uv)
                    new, old = _both(c, ids, coef, 1e-6)
                    _assert_same(new, old)
