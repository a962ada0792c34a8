"""The COS method's result: a density recovered on [a, b] from Fourier-cosine coefficients of
the characteristic function (Fang & Oosterlee 2008), tabulated by fast cosine/sine transforms
and interpolated by cubic Hermite cells (:class:`CosDist`; the coefficients come from ``exact``).
"""
from __future__ import annotations

import math

import numpy as np

from .result import MODE_PLATEAU_REL, Distribution, check_quantile_levels, kernels, mode_on_grid

try:   # numpy's pocketfft ufunc behind np.fft.rfft (even lengths): see _rfft
    from numpy.fft._pocketfft_umath import rfft_n_even as _RFFT_EVEN
except ImportError:    # pragma: no cover (another numpy layout: its public rfft)
    _RFFT_EVEN = None


def _rfft(z):
    """np.fft.rfft of a float array of even length: the ufunc it calls, called directly (the same
    routine and arguments, so the same bits, ``tests/test_cos_statistics.py``; the wrapper's
    argument handling cost as much as the transform of the monitor's tables)."""
    if _RFFT_EVEN is None:
        return np.fft.rfft(z)
    return _RFFT_EVEN(z, 1, out=np.empty(z.size // 2 + 1, dtype=complex))


def _dct1_dst1(X, S):
    """(DCT-I of X, DST-I of S) as scipy's type-1 transforms (X: M + 1 values, S: M - 1 or
    None) in one real FFT of length 2M: the even extension of X transforms to the real
    DCT(X), the odd extension of S to -i DST(S) (one numpy call instead of two scipy ones,
    whose dispatch cost more than the transforms here)."""
    M = X.size - 1
    z = np.empty(2 * M)
    z[:M + 1] = X
    z[M + 1:] = X[M - 1:0:-1]
    if S is not None:
        z[1:M] += S
        z[M + 1:] -= S[::-1]
    y = np.fft.rfft(z)
    return np.ascontiguousarray(y.real), (None if S is None else -y.imag[1:M])


def _hermite(x0, h, y, dy, x):
    pos = (x - x0) / h
    n = y.shape[0]
    i = np.clip(np.floor(pos).astype(np.int64), 0, n - 2)
    t = pos - i
    t2 = t * t
    t3 = t2 * t
    return ((2 * t3 - 3 * t2 + 1) * y[i] + (t3 - 2 * t2 + t) * h * dy[i]
            + (-2 * t3 + 3 * t2) * y[i + 1] + (t3 - t2) * h * dy[i + 1])


class CosDist(Distribution):
    """Density recovered by the COS method on [a, b] from cosine coefficients ``Fk``.

    Exact cumulants are supplied (the affine form's); cdf, pdf and quantiles come from the
    series, tabulated on a uniform grid by fast cosine/sine transforms and evaluated in between
    by cubic Hermite interpolation with the exact derivative.
    """

    def __init__(self, a, b, Fk, cumulants):
        super().__init__()
        self.a = float(a)
        self.b = float(b)
        self.Fk = np.asarray(Fk, dtype=float)
        k1, k2, k3, k4 = cumulants
        self._mom = (k1, k2, k3 / k2 ** 1.5 if k2 > 0 else 0.0,
                     3.0 + k4 / (k2 * k2) if k2 > 0 else 3.0)
        self._tab = None
        self._fp = None
        self._quad_nodes = None

    def _table(self):
        if self._tab is None:
            K = self.Fk.size
            # cubic Hermite on M >= 4K cells: interpolation error ~(pi/4)^4/384 of the highest
            # term's amplitude (measured: W1 < 2e-9 std for the paper's loop), far below the
            # COS tolerances used
            M = 256
            while M < 4 * K:
                M *= 2
            L = self.b - self.a
            # one compiled pass before and after the FFT (the numpy version of the same
            # operations, ~12 calls on small arrays, cost more than the transform)
            kern = kernels()
            x, F, f = kern.cos_table_output(_rfft(kern.cos_table_input(self.Fk, L, M)), float(self.Fk[0]),
                                       self.a, self.b, M, L)
            self._tab = (x, F, f, None, L / M)
        return self._tab

    def _cos_terms(self, M):
        X = np.zeros(M + 1)
        X[:self.Fk.size] = 0.5 * self.Fk
        return X

    def _density_grid(self, M):
        """The cosine series' density at the M + 1 points a + (b - a) j / M (a type-1 DCT)."""
        return _dct1_dst1(self._cos_terms(M), None)[0]

    def _deriv_table(self):
        """The density's derivative on the table's grid (only the pdf's interpolation needs it)."""
        if self._fp is None:
            x, F, f, _, h = self._table()
            K = self.Fk.size
            M = x.size - 1
            L = self.b - self.a
            k = np.arange(1, K, dtype=float)
            S2 = np.zeros(M - 1)
            S2[:K - 1] = -0.5 * self.Fk[1:] * (k * math.pi / L)
            self._fp = np.concatenate(([0.0], _dct1_dst1(np.zeros(M + 1), S2)[1], [0.0]))
        return self._fp

    def cdf(self, x):
        xg, F, f, _, h = self._table()
        if type(x) is float:   # scalar fast path (the monitor asks a few per tick): same formula, compiled
            return np.float64(kernels().cubic_cdf(x, self.a, self.b, F, f, h))
        x = np.asarray(x, dtype=float)
        v = np.minimum(np.maximum(_hermite(self.a, h, F, f, x), 0.0), 1.0)
        return np.where(x <= self.a, 0.0, np.where(x >= self.b, 1.0, v))

    def pdf(self, x):
        xg, F, f, _, h = self._table()
        fp = self._deriv_table()
        x = np.asarray(x, dtype=float)
        v = np.maximum(_hermite(self.a, h, f, fp, x), 0.0)
        return np.where((x < self.a) | (x > self.b), 0.0, v)

    def quantile(self, q):
        q = check_quantile_levels(q)
        x = self.quantiles_checked(np.ascontiguousarray(q.reshape(-1)))
        return x.reshape(q.shape) if q.ndim else x[0]

    def quantiles_checked(self, q):
        """The quantiles at ``q``, a contiguous 1-D float array of levels already checked
        (``check_quantile_levels``; the monitor checks its levels once)."""
        xg, F, f, _, h = self._table()
        # invert the cdf's cubic Hermite piece in the bracketing cell: linear start, 3 Newton
        # steps (compiled: ~30 numpy calls on a few levels cost far more than the arithmetic)
        return kernels().cubic_quantile(q, xg, F, f, h)

    def bounds(self):
        return (self.a, self.b)

    def mode(self):
        xg, _, f, _, _ = self._table()
        return mode_on_grid(xg, f)

    def _quad(self):
        """Nodes and weights for E[g(X)]: the density on a grid of >= 4096 cells (trapezoid;
        finer than the interpolation table, for the linearisation of kinked g such as clip)."""
        if self._quad_nodes is None:
            K = self.Fk.size
            M = 4096
            while M < 8 * K:
                M *= 2
            w = np.maximum(self._density_grid(M), 0.0)
            w[0] *= 0.5
            w[-1] *= 0.5
            x = self.a + ((self.b - self.a) / M) * np.arange(M + 1.0)
            self._quad_nodes = (x, w / w.sum())
        return self._quad_nodes

    def density_nodes(self, u, v):
        """Gauss-Legendre nodes and weights of the interpolated density on [u, v] (within
        [a, b]), 2 per table cell, cells split at u and v: integrals of y^j against the density
        whose integral is ``cdf`` (the moments of a clipped part): exact for the mass and mean,
        relative error O(h^4) ~ 1e-9 for the higher moments (h = cell / std ~ 5e-3)."""
        xg, F, f, _, h = self._table()
        u, v = max(u, self.a), min(v, self.b)
        if not v > u:
            return np.zeros(0), np.zeros(0)
        i0 = min(int((u - self.a) / h), F.size - 2)
        i1 = min(max(int(math.ceil((v - self.a) / h)), i0 + 1), F.size - 1)
        return kernels().cubic_density_nodes(xg, F, f, h, i0, i1, u, v, _GL_X, _GL_W)

    def clipped_nodes(self, lo, hi, mass_lo, mass_hi):
        """The nodes and weights of clip(X, lo, hi) (``result.ClippedDist``'s moments): those of
        :meth:`density_nodes` on [lo, hi] and the atoms (lo, mass_lo), (hi, mass_hi), the points
        with a finite node and positive weight, weights divided by their sum (one compiled call,
        ``cf_kernels.clipped_cubic_nodes``)."""
        xg, F, f, _, h = self._table()
        return kernels().clipped_cubic_nodes(xg, F, f, h, self.a, self.b, lo, hi, mass_lo, mass_hi, _GL_X, _GL_W)

    def clipped_mode(self, lo, hi, mass_lo, mass_hi):
        """``ClippedDist.mode`` of clip(X, lo, hi) (its rule, compiled: ``cf_kernels.clipped_cubic_mode``)."""
        xg, F, f, _, h = self._table()
        return float(kernels().clipped_cubic_mode(xg, F, f, h, self.a, self.b, lo, hi, mass_lo, mass_hi, self.std(),
                                                  MODE_PLATEAU_REL))


_GL_X, _GL_W = np.polynomial.legendre.leggauss(2)
