"""The batch's far-tail skip (``batch_kernels.Z_FAR``, used by ``forward``): a clip bound whose
tail lies beyond Z_FAR Gaussian stds of the rest (after the exact uniform terms' reach) gets zero
corner sums, where the Mills bounds make the true ones < 1e-16 of the quantities they enter.
Checked against scipy's normal tail (Gaussian forms) and the unskipped corner sums."""
import math

import numpy as np
import pytest
from scipy import stats

from sls_uq_monitor import batch_kernels as bk


def _moments(at, s, R, k4, zfar):
    """(P, E_+, E_+^2, Edgeworth term) at |t| = at of one form through _bound_moments."""
    m = len(R)
    fR = np.zeros((1, bk.KMAX))
    fR[0, :m] = R
    ps = np.empty(bk.KMAX + 3)
    nb = np.zeros(1, dtype=np.int64)
    _, mhi = bk._bound_moments(0, 0.0, -math.inf, at, np.array([s]), fR, np.array([m], dtype=np.int64),
                               np.array([k4]), nb, np.empty((1, 2)), np.empty((1, 2, 4)), ps, zfar)
    return np.array(mhi)


def _gauss_tail(z, s):
    q, ph = stats.norm.sf(z), stats.norm.pdf(z)
    return np.array([q, s * (ph - z * q), s * s * ((1 + z * z) * q - z * ph)])


@pytest.mark.parametrize("m", [0, 1, 2, 3])
@pytest.mark.parametrize("z", [bk.Z_FAR + 1e-9, 9.0, 12.0, 30.0])
def test_far_tail_is_skipped_within_its_bound(m, z):
    rng = np.random.default_rng(10 * m + int(z))
    R = np.sort(rng.uniform(0.05, 1.0, m))[::-1]
    s = rng.uniform(0.05, 1.0)
    k4 = 0.0 if m == 0 else 1.2 * float(np.sum((R * R / 3.0) ** 2))
    at = float(R.sum()) + z * s
    skipped = _moments(at, s, R, k4, bk.Z_FAR)
    assert np.all(skipped == 0.0)
    full = _moments(at, s, R, k4, math.inf)    # the corner sums themselves
    scale = np.array([1.0, s, s * s])
    assert np.all(np.abs(full[:3]) <= 1e-16 * scale)
    # the Edgeworth term: k4 / 24 |f''(t)| <= k4 / 24 (z^2 - 1) phi(z) / s^3
    assert abs(full[3]) <= k4 / 24.0 * (z * z - 1.0) * stats.norm.pdf(z) / s ** 3 * (1 + 1e-9) + 1e-300
    if m == 0:   # and the normal tail itself (the bound's reference)
        assert np.all(np.abs(_gauss_tail(z, s)) <= 1e-16 * scale)


@pytest.mark.parametrize("m", [0, 2])
def test_near_tail_is_not_skipped(m):
    """Inside Z_FAR the corner sums are computed: equal to the unskipped ones, and for a Gaussian
    form to scipy's tail moments."""
    R = np.array([0.7, 0.3])[:m]
    s = 0.4
    at = float(R.sum()) + (bk.Z_FAR - 0.1) * s
    got = _moments(at, s, R, 0.0, bk.Z_FAR)
    assert np.array_equal(got, _moments(at, s, R, 0.0, math.inf))
    assert got[0] > 0.0
    if m == 0:
        ref = _gauss_tail(at / s, s)
        assert got[:3] == pytest.approx(ref, rel=1e-9, abs=0)
