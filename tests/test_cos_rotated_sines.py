"""The COS chunks' explicit sinc factors by rotated sines (``cf_kernels.closed_phi`` with a
frequency step ``dt``: e^{i m theta_j} rotated from frequency to frequency, anchored by direct
cos / sin every ``ROTATE_SPAN`` frequencies) against direct sines (``dt = 0``, the former path):
the characteristic function within (explicit terms) x ROTATE_SPAN ulp absolute (|phi| <= 1;
measured ~1e-14), and the laws built from it -- COS
coefficients, cdf, quantiles -- against the same laws' coefficients recomputed from direct
sines, to far below the truncation tolerance the laws report."""
import math

import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import core as uq
from sls_uq_monitor.core import affine_law
from sls_uq_monitor.core import cf_kernels as ck
from sls_uq_monitor.core.cos import CosDist

SPAN = ck.ROTATE_SPAN
EPS = np.finfo(float).eps


def _split(w, t, series_x=affine_law._SERIES_X):
    """(series half-widths, explicit ones) as ``form_phi`` splits them for the frequencies t."""
    n = int(np.searchsorted(w, series_x / t.max(), side="right"))
    return w[:n], w[n:]


def _phi(t, w, dt, c=0.3, s2=1e-4, lap=None):
    ws, wx = _split(w, t)
    lap = np.zeros(0) if lap is None else lap
    return ck.closed_phi(t, c, s2, ws, affine_law._SERIES_C, wx, lap, dt), wx.size


@pytest.mark.parametrize("seed", range(4))
def test_rotated_phi_is_the_direct_phi(seed):
    """Chunks as the COS loop makes them (k pi / width for k0 <= k < k1, and prefixes of them),
    forms of a dominant uniform plus many small ones: the same phi within (explicit terms) x
    ROTATE_SPAN ulp, t = 0 exactly 1, every chunk with explicit terms over several anchors."""
    rng = np.random.default_rng(20 + seed)
    w = np.sort(np.concatenate(([rng.uniform(0.5, 2.0)], rng.uniform(1e-3, 0.03, 300))))
    width = 2.0 * (w[-1] + 10.0 * math.sqrt(np.sum(w[:-1] ** 2) / 3.0))
    dt = math.pi / width
    spans = 0
    worst = 0.0
    for k0, k1 in ((0, 64), (64, 128), (0, 128), (128, 256), (0, 1024), (4096, 8192)):
        t = np.arange(k0, k1, dtype=float) * math.pi / width     # (as chunk_log_bound makes them)
        for sub in (slice(None), slice(0, (k1 - k0) // 3)):
            tt = np.ascontiguousarray(t[sub])
            new, nx = _phi(tt, w, dt)
            old, _ = _phi(tt, w, 0.0)
            assert nx >= 1
            spans = max(spans, tt.size // SPAN)
            # each sine within ~SPAN ulp of |e^{i m theta}| = 1, each factor sin(y) / y then within
            # ~SPAN ulp (sin y ~ y carries the error relatively at small y): nx of them
            assert np.max(np.abs(new - old)) <= nx * SPAN * EPS
            worst = max(worst, float(np.max(np.abs(new - old))))
            if k0 == 0:
                assert new[0] == old[0] == 1.0
    assert spans >= 8       # (rotations over many anchors' spans)
    assert worst <= 1e-13   # (measured: ~1e-14)


def test_rotated_sines_with_gaps_and_laplace_terms():
    """Frequencies that do not step by one (a chunk's needed subset need not be contiguous in
    general: every such step re-anchors) and Laplace factors alongside: the same phi."""
    rng = np.random.default_rng(5)
    w = np.sort(np.concatenate(([1.5], rng.uniform(0.01, 0.02, 80))))
    width = 4.6
    dt = math.pi / width
    k = np.unique(rng.integers(0, 400, 150)).astype(float)
    t = k * math.pi / width
    lap = rng.uniform(0.001, 0.01, 20)
    new, nx = _phi(t, w, dt, lap=lap)
    old, _ = _phi(t, w, 0.0, lap=lap)
    assert nx > 10
    assert np.max(np.abs(new - old)) <= nx * SPAN * EPS


def _law_with_direct_sines(d, cum):
    """The same law (interval, number of terms) with its COS coefficients from direct sines:
    phi by ``_CharFunction`` at the law's frequencies (``dt = 0``), the coefficients as
    ``cos_coefficients`` makes them, trimmed to the law's length."""
    c, ids, coef = cum
    cf = affine_law._CharFunction(c, ids, coef)
    width = d.b - d.a
    K = d.details["cos_terms"]
    t = np.arange(K, dtype=float) * math.pi / width
    phi = cf._phi(np.ascontiguousarray(t), 0.0)
    Fk = ck.cos_coefficients(phi, np.abs(phi), width, d.a)[:d.Fk.size]
    ref = CosDist(d.a, d.b, np.concatenate((Fk, np.zeros(d.Fk.size - Fk.size))), (0.0, 1.0, 0.0, 0.0))
    return ref


def test_laws_against_direct_sines():
    """The paper's uniform loop's error and power laws, and laws with many explicit sinc terms:
    COS coefficients within 1e-13 of the direct sines', cdf and quantiles within 1e-12 of the
    std -- far below the laws' own truncation tolerance (1e-6 of the std)."""
    from sls_uq_monitor import analysis
    res = analysis.propagate("paper-uniform", iterations=120, traced=False)
    values = [res.values[0][k] for k in (3, 40, 119)] + [res.values[1][k] for k in (3, 40, 119)]
    rng = np.random.default_rng(8)
    u = [uq.source(stats.uniform(-1, 2)) for _ in range(60)]
    values.append(sum((float(c) * s for c, s in zip(rng.uniform(0.005, 0.05, 60), u)), 0.0))
    values.append(1.5 * u[0] + sum((float(c) * s for c, s in zip(rng.uniform(0.005, 0.02, 59), u[1:])), 0.0))
    n_explicit = 0
    for uv in values:
        c, ids, coef = affine_law.terms(uv)
        d = affine_law.affine_distribution(uv, 1e-6)
        if type(d) is not CosDist:      # (the power's first iterations: one source)
            continue
        ref = _law_with_direct_sines(d, (c, ids, coef))
        width = d.b - d.a
        w = np.sort(np.sqrt(3.0) * np.abs(coef[affine_law.REGISTRY.kind[ids] == 1]))
        n_explicit += _split(w, np.array([d.Fk.size * math.pi / width]))[1].size
        assert np.max(np.abs(d.Fk - ref.Fk)) <= 1e-13 * (2.0 / width)
        x = np.linspace(d.a, d.b, 101)
        assert np.max(np.abs(d.cdf(x) - ref.cdf(x))) <= 1e-12
        q = np.linspace(0.01, 0.99, 21)
        assert np.max(np.abs(d.quantile(q) - ref.quantile(q))) <= 1e-12 * d.std()
        assert d.numeric_error <= 1e-6 * d.std()
    assert n_explicit > 40     # (the comparison covers laws with many explicit factors)
