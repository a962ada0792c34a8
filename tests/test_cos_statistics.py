"""The COS laws' statistics on the monitor's path against their reference paths, bit for bit: the
table's FFT (numpy's pocketfft ufunc called directly vs np.fft.rfft), the scalar cdf (compiled vs
the former Python rule), a clipped COS law's moment nodes and mode (compiled vs the Python rule,
``result.CLIPPED_MODE_COMPILED = False``), the monitor's quantiles (levels checked once vs
``d.quantile``), and the fused terms pass of ``affine_law.affine_distribution``
(``DENSE_TERMS = False``: the general path) on random forms and on the paper-uniform twin."""
import math

import numpy as np
import pytest
from scipy import stats

from conftest import count_calls
from sls_uq_monitor import core as uq
from sls_uq_monitor.core import affine_law
from sls_uq_monitor.core import cf_kernels as ck
from sls_uq_monitor.core import cos as cos_mod
from sls_uq_monitor.core import result as result_mod
from sls_uq_monitor.core.cos import CosDist
from sls_uq_monitor.core.result import ClippedDist
from sls_uq_monitor.monitor.summary import Finite, exceedance, quantiles, summarize

LEVELS = np.concatenate((np.arange(1, 20) / 20, [0.025, 0.975]))


def _cdf_scalar_reference(d, x):
    """``CosDist.cdf``'s scalar rule as the Python statements it was before it was compiled."""
    xg, F, f, _, h = d._table()
    if x != x:
        return math.nan
    if x <= d.a:
        return 0.0
    if x >= d.b:
        return 1.0
    pos = (x - d.a) / h
    i = min(max(int(math.floor(pos)), 0), F.shape[0] - 2)
    t = pos - i
    t2 = t * t
    t3 = t2 * t
    v = ((2 * t3 - 3 * t2 + 1) * float(F[i]) + (t3 - 2 * t2 + t) * h * float(f[i])
         + (-2 * t3 + 3 * t2) * float(F[i + 1]) + (t3 - t2) * h * float(f[i + 1]))
    return min(max(v, 0.0), 1.0)


def _laws():
    """COS laws of Gaussian + uniform forms: a dominant uniform plus a narrow rest (the loop's
    error), a few uniforms, a uniform plus a Gaussian, a triangle."""
    rng = np.random.default_rng(4)
    out = []
    u = [uq.source(stats.uniform(-1, 2)) for _ in range(40)]
    g = [uq.source(stats.norm(0, 1)) for _ in range(5)]
    out.append(1.5 * u[0] + sum((float(c) * s for c, s in zip(rng.uniform(0.01, 0.03, 30), u[1:31])), 0.0)
               + 0.05 * g[0])
    out.append(u[0] + 0.7 * u[1] - 0.3 * u[2])
    out.append(0.2 + u[3] + 0.4 * g[1])
    out.append(u[4] + u[5])
    out.append(2.0 * u[6] - 0.01 * g[2] + 0.002 * g[3])
    laws = []
    for v in out:
        d = uq.evaluate(v, "exact", fallback=None)
        assert type(d) is CosDist
        laws.append(d)
    return laws


@pytest.fixture(scope="module")
def laws():
    return _laws()


def test_rfft_is_numpys(laws):
    rng = np.random.default_rng(0)
    for n in (512, 1024, 2048, 4096, 8192, 2 ** 17):
        z = rng.normal(size=n) * np.exp(rng.uniform(-30, 3, n))
        assert np.array_equal(cos_mod._rfft(z), np.fft.rfft(z))
    for d in laws:
        K = d.Fk.size
        M = 256
        while M < 4 * K:
            M *= 2
        z = ck.cos_table_input(d.Fk, d.b - d.a, M)
        assert np.array_equal(cos_mod._rfft(z), np.fft.rfft(z))


def test_scalar_cdf_is_the_former_python_rule(laws):
    rng = np.random.default_rng(1)
    n_inside = 0
    for d in laws:
        xg = d._table()[0]
        xs = np.concatenate((rng.uniform(d.a - 0.1, d.b + 0.1, 3000), xg, xg[:-1] + 0.5 * (xg[1] - xg[0]),
                             [d.a, d.b, np.nextafter(d.a, 1e9), np.nextafter(d.b, -1e9), -np.inf, np.inf]))
        for x in xs.tolist() + [math.nan]:
            got = d.cdf(x)
            ref = _cdf_scalar_reference(d, x)
            assert type(got) is np.float64
            assert (got == ref and math.copysign(1, got) == math.copysign(1, ref)) or (math.isnan(got) and math.isnan(ref))
            n_inside += 0.0 < ref < 1.0
        # the array path (the vectorised Hermite) agrees with the scalar one to rounding
        arr = d.cdf(xs[:3000])
        assert np.allclose(arr, [d.cdf(x) for x in xs[:3000].tolist()], rtol=0, atol=1e-15)
    assert n_inside > 5000


def _clip_cases(d):
    """(lo, hi) pairs: inside, one-sided, outside the interval, the atoms dominating, empty."""
    q = d.quantile(np.array([0.001, 0.05, 0.3, 0.5, 0.7, 0.95, 0.999]))
    return [(float(q[1]), float(q[5])), (float(q[0]), math.inf), (-math.inf, float(q[6])),
            (d.a - 1.0, d.b + 1.0), (float(q[2]), float(q[4])), (float(q[3]), float(q[3]) + 1e-9),
            (float(q[4]), float(q[4])), (d.a, d.b), (float(q[3]) - 1e-3 * d.std(), float(q[3]) + 1e-3 * d.std()),
            (d.b + 0.5, d.b + 1.0)]


def test_clipped_nodes_are_density_nodes_plus_atoms(laws):
    for d in laws:
        for lo, hi in _clip_cases(d):
            c = ClippedDist(d, lo, hi)
            x, w = d.density_nodes(c.lo, c.hi)
            ref = ck.atoms_and_nodes(x, w, c.lo, c.hi, c.mass_lo, c.mass_hi)
            got = d.clipped_nodes(c.lo, c.hi, c.mass_lo, c.mass_hi)
            assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])
            assert np.array_equal(np.asarray(c._moments()), np.asarray(result_mod._moments_from_nodes(*ref)),
                                  equal_nan=True)


def test_clipped_mode_compiled_is_the_python_rule(monkeypatch, laws):
    atoms = 0
    for d in laws:
        for lo, hi in _clip_cases(d):
            new = ClippedDist(d, lo, hi).mode()
            monkeypatch.setattr(result_mod, "CLIPPED_MODE_COMPILED", False)
            old = ClippedDist(d, lo, hi).mode()
            monkeypatch.setattr(result_mod, "CLIPPED_MODE_COMPILED", True)
            assert type(new) is float and new == old
            atoms += new in (lo, hi)
    assert atoms >= 5       # (cases where an atom is the mode are covered)


def test_monitor_quantiles_are_the_laws(laws):
    for d in laws:
        for lv in (LEVELS, np.array([0.5]), np.linspace(0, 1, 11)):
            assert np.array_equal(quantiles(d, lv), d.quantile(lv))
            for lo, hi in _clip_cases(d):
                c = ClippedDist(d, lo, hi)
                assert np.array_equal(quantiles(c, lv), c.quantile(lv))
        with pytest.raises(ValueError):
            quantiles(d, np.array([0.5, 1.5]))
        assert np.array_equal(quantiles(d, LEVELS.reshape(3, 7)), d.quantile(LEVELS.reshape(3, 7)))


def _fields(d):
    base = d.base if type(d) is ClippedDist else d
    out = [type(d), type(base), d.method, d.error_estimate, dict(d.info), d.mean(), d.std(), d.skewness(),
           d.kurtosis(), d.mode(), d.quantile(LEVELS).tolist()]
    if type(base) is CosDist:
        out += [base.a, base.b, base.Fk.tolist(), base._mom]
    return out


def _same(x, y):
    assert len(x) == len(y)
    for a, b in zip(x, y):
        if isinstance(a, float) and math.isnan(a):
            assert isinstance(b, float) and math.isnan(b)
        else:
            assert a == b


def _both(monkeypatch, value, **options):
    new = uq.evaluate(value, "exact", **options)
    monkeypatch.setattr(affine_law, "DENSE_TERMS", False)
    monkeypatch.setattr(result_mod, "CLIPPED_MODE_COMPILED", False)
    old = uq.evaluate(value, "exact", **options)
    monkeypatch.setattr(affine_law, "DENSE_TERMS", True)
    monkeypatch.setattr(result_mod, "CLIPPED_MODE_COMPILED", True)
    return new, old


def test_dense_terms_pass_is_the_general_path(monkeypatch):
    rng = np.random.default_rng(9)
    kinds = [lambda: stats.uniform(rng.normal(), np.exp(rng.uniform(-2, 1))),
             lambda: stats.norm(rng.normal(), np.exp(rng.uniform(-2, 1))),
             lambda: stats.laplace(0, 0.3), lambda: stats.t(5, 0, 0.4)]
    seen = set()
    calls = count_calls(monkeypatch, ck, "dense_terms")
    for case in range(60):
        n = int(rng.integers(1, 40))
        allowed = (0,) if case % 5 == 0 else (0, 1) if case % 5 < 4 else (0, 1, 2, 3)
        if case % 7 == 0:
            allowed = (1,)
        picks = rng.choice(allowed, n)
        srcs = [uq.source(kinds[int(k)]()) for k in picks]
        coef = rng.choice([-1, 1], n) * np.exp(rng.uniform(-6, 1, n))
        coef[rng.uniform(size=n) < 0.1] = 0.0       # (zero coefficients: not terms)
        v = 0.3
        for cj, s in zip(coef.tolist(), srcs):
            v = v + cj * s
        if not uq.is_uncertain(v):
            continue
        lo = float(rng.normal()) - 1.0
        for value in (v, np.clip(v, lo, lo + float(rng.exponential()) + 0.1)):
            new, old = _both(monkeypatch, value, fallback=None)
            _same(_fields(new), _fields(old))
            base = new.base if type(new) is ClippedDist else new
            seen.add(type(base).__name__)
    assert {"CosDist", "NormalDist", "AffineSourceDist"} <= seen
    assert len(calls) >= 100          # (the fused pass ran: the forms lie in the dense range)


def test_paper_uniform_twin_statistics_are_the_reference_paths(monkeypatch):
    """The monitor's per-tick statistics of the paper-uniform twin with every fast path (fused
    terms pass, compiled clipped mode, monitor quantiles) against the reference paths."""
    from sls_uq_monitor.scenario import load_scenario
    from sls_uq_monitor.twin import DistributionalTwin
    twin = DistributionalTwin(load_scenario("paper-uniform"), method="exact", evaluator="compiled")
    n_cos = 0
    for k in range(140):
        tv = twin.advance()
        if k % 9 and k < 130:
            continue
        for v in (tv.error, tv.power):
            rows = []
            for fast in (True, False):
                monkeypatch.setattr(affine_law, "DENSE_TERMS", fast)
                monkeypatch.setattr(result_mod, "CLIPPED_MODE_COMPILED", fast)
                d = twin.evaluate(v)
                st = summarize(d, LEVELS, twin.truncation_bound(v), Finite())
                st.pop("dist")
                rows.append((st, exceedance(d, 2.5), float(d.cdf(0.5)), _fields(d)))
                if not fast:
                    # the reference of the monitor's quantiles: the law's own
                    assert st["quantiles"] == d.quantile(LEVELS[:-2]).tolist()
            assert rows[0][:3] == rows[1][:3]
            _same(rows[0][3], rows[1][3])
            n_cos += type(d.base if type(d) is ClippedDist else d) is CosDist
    assert n_cos >= 20
