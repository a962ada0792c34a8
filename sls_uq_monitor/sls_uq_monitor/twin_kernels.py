"""Compiled kernels of the monitor's twin (``twin.DistributionalTwin``), no ROS.

:func:`gaussian_form`: what the exact method needs of a form whose live terms are all Gaussian
(``core.affine_law``: a ``NormalDist`` of the variance), in one pass over its coefficients instead
of the core's four calls (used terms, kind flags, squares, error estimate): ~8 us of a monitor
tick's ~30 us per value. The same sums in the same order (numpy's pairwise sum of the squares,
``cf_kernels.np_sum``; the error estimate's dot product by BLAS as numpy's), so the same bits.
"""
from __future__ import annotations

import numpy as np

from .core.cf_kernels import np_sum
from .kernel_cache import njit


@njit(cache=True)
def gaussian_form(a, var, kind, err, is_gauss):
    """For coefficients ``a`` over sources with variances ``var``, kind codes ``kind`` and W1 error
    units ``err`` (the registry's columns at the form's ids): (live terms -- a_j != 0, var_j > 0
    -- all of a kind in ``is_gauss``, how many, the sum of their squared coefficients as
    ``affine_law._affine_dist`` sums them, sum |a_j| err_j over a_j != 0 as
    ``UncertainValue.error_estimate``); (False, 0, 0, 0) at the first non-Gaussian live term."""
    n = a.shape[0]
    sq = np.empty(n)
    x = np.empty(n)
    y = np.empty(n)
    m = 0
    k = 0
    for j in range(n):
        aj = a[j]
        if aj != 0.0:
            x[k] = abs(aj)
            y[k] = err[j]
            k += 1
            if var[j] > 0.0:
                if not is_gauss[kind[j]]:
                    return False, 0, 0.0, 0.0
                sq[m] = aj * aj
                m += 1
    return True, m, np_sum(sq[:m]), np.dot(x[:k], y[:k])
