"""Validation helpers shared by the method modules' options (not a method)."""
from __future__ import annotations

import math

import numpy as np


def check_tolerance(tolerance):
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float, np.floating)):
        raise TypeError(f"evaluate: tolerance must be a number, got {tolerance!r}")
    tol = float(tolerance)
    if not (math.isfinite(tol) and 1e-14 <= tol <= 0.1):
        raise ValueError(f"evaluate: tolerance must lie in [1e-14, 0.1], got tolerance={tolerance!r}")
    return tol


def check_samples(samples, what="samples"):
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)):
        if isinstance(samples, float) and samples.is_integer() and samples > 0:
            samples = int(samples)
        else:
            raise ValueError(f"evaluate: {what} must be a positive integer, got {what}={samples!r}")
    if samples < 1:
        raise ValueError(f"evaluate: {what} must be a positive integer, got {what}={samples!r}")
    return int(samples)


def check_chunk(chunk):
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"evaluate: chunk must be a positive integer, got chunk={chunk!r}")
    return int(chunk)


def mc_error_estimate(dist, samples):
    """Gaussian-case E[W1] of ``samples`` Monte Carlo samples: 1.29 std / sqrt(m)."""
    return 1.29 * dist.std() / math.sqrt(samples)
