"""Distribution-propagation core: arithmetic on uncertain values and three evaluators.

    import numpy as np
    from scipy import stats
    from sls_uq_monitor import core as uq

    e = uq.source(stats.norm(0, 0.5))         # independent source (any continuous scipy.stats
    u = uq.source(stats.uniform(-1.5, 3.0))   # frozen distribution, or a 1-D sample array)
    y = 0.1 * (167.5 - (165.0 + e)) + 0.5 * u
    z = np.clip(y, 0.0, 2.3)
    d = uq.evaluate(z, method="exact")        # or method="ttr", size=32 / method="mc", samples=...
    d.mean(); d.std(); d.skewness(); d.kurtosis(); d.quantile(0.5); d.cdf(0.3); d.interval(0.95)
    uq.wasserstein(d, other)                  # 1-Wasserstein; other: a result or 1-D samples

Uncertain values (:class:`UncertainValue`) support ``+ - * /`` with constants and each other,
unary minus, ``**``, numpy ufuncs (``np.exp, np.log, np.sqrt, np.abs, np.clip, np.maximum,
np.minimum``, ...) and, as :class:`UncertainArray`, shapes, indexing and ``@`` with constant
matrices. Cheap exact-form statistics without a distribution: ``x.mean() x.std() x.var()
x.skewness() x.kurtosis() x.cumulants()`` (the affine form's cumulants; use
:func:`cumulants` / :func:`moments` for many values at once).

Methods (see :func:`evaluate`): ``exact`` (affine forms with dependence tracking + COS
characteristic-function inversion; modules ``affine``, ``exact``), ``ttr`` (the paper's
Laplace-style Dirac mixture; module ``ttr``), ``mc`` (Monte Carlo graph replay; module ``mc``).
No ROS imports.
"""
from __future__ import annotations

import math

import numpy as np

from .value import UncertainValue, new_source  # first: the value type's modules import it
from . import exact as _exact
from . import mc as _mc
from . import ttr as _ttr
from .arrays import UncertainArray
from .clip import CLIP_SKIP_REL
from .linearise import RESIDUAL_ERR_UNIT
from .result import (AffineMapDist, AffineSourceDist, ClippedDist, CosDist, DiracMixture,
                     Distribution, FoldedDist, MonotoneDist, NormalDist, PointMass, SampleDist,
                     wasserstein)
from .sources import REGISTRY

__all__ = ["source", "evaluate", "wasserstein", "cumulants", "moments", "is_uncertain",
           "UncertainValue", "UncertainArray", "Distribution", "METHODS"]

METHODS = ("exact", "ttr", "mc")
TTR_MODES = ("independent", "tracked")


def source(spec, *, shape=None, bandwidth=None, name=None):
    """A new independent source of uncertainty.

    ``spec``: a frozen continuous ``scipy.stats`` distribution (finite mean and variance, > 0
    variance) or a 1-D array of at least 2 finite samples (empirical source; smoothed with a
    variance-preserving Gaussian kernel, Silverman bandwidth unless ``bandwidth`` is given, see
    ``sources``). ``shape``: an :class:`UncertainArray` of that many independent draws.
    """
    return new_source(spec, bandwidth=bandwidth, name=name, shape=shape)


def is_uncertain(x):
    return isinstance(x, (UncertainValue, UncertainArray))


def _check_tolerance(tolerance):
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float, np.floating)):
        raise TypeError(f"evaluate: tolerance must be a number, got {tolerance!r}")
    tol = float(tolerance)
    if not (math.isfinite(tol) and 1e-14 <= tol <= 0.1):
        raise ValueError(f"evaluate: tolerance must lie in [1e-14, 0.1], got tolerance={tolerance!r}")
    return tol


def _check_samples(samples):
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)):
        if isinstance(samples, float) and samples.is_integer() and samples > 0:
            samples = int(samples)
        else:
            raise ValueError(f"evaluate: samples must be a positive integer, got samples={samples!r}")
    if samples < 1:
        raise ValueError(f"evaluate: samples must be a positive integer, got samples={samples!r}")
    return int(samples)


def evaluate(x, method="exact", *, size=32, ttr_mode="independent", samples=100_000, seed=0,
             tolerance=1e-6, max_error=0.05, fallback="mc", fallback_samples=1_000_000,
             chunk=_mc.DEFAULT_CHUNK):
    """Distribution of an uncertain value (a :class:`Distribution`).

    Parameters
    ----------
    method : "exact" | "ttr" | "mc"
    tolerance : exact only. Target numerical W1 error of the COS inversion relative to the
        result's std (default 1e-6); tighter tolerance -> more cosine terms.
    max_error, fallback, fallback_samples : exact only. If the estimated W1 error from
        nonlinear approximations exceeds ``max_error * std`` and ``fallback == "mc"``, the value
        is evaluated by Monte Carlo with ``fallback_samples`` samples (seed ``seed``) instead;
        the result's ``method`` is then ``"mc (fallback from exact)"`` and ``info`` records the
        exact estimate. ``fallback=None`` always returns the exact-method result.
    size : ttr only. Number of atoms N, a power of two in 4..256.
    ttr_mode : ttr only. "independent" (paper, default) or "tracked" (see ``core.ttr``).
    samples, seed, chunk : mc only. Samples per source, RNG seed, samples per chunk.

    An :class:`UncertainArray` gives an object ndarray of results (same shape); a plain number
    gives a point mass.
    """
    if method not in METHODS:
        raise ValueError(f"evaluate: unknown method={method!r}; choose one of {METHODS}")
    if isinstance(x, UncertainArray):
        out = np.empty(x.shape, dtype=object)
        for idx in np.ndindex(*x.shape):
            out[idx] = evaluate(x._data[idx], method, size=size, ttr_mode=ttr_mode,
                                samples=samples, seed=seed, tolerance=tolerance,
                                max_error=max_error, fallback=fallback,
                                fallback_samples=fallback_samples, chunk=chunk)
        return out
    if not isinstance(x, UncertainValue):
        if isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool):
            f = float(x)
            if not math.isfinite(f):
                raise ValueError(f"evaluate: value must be finite, got {f!r}")
            d = PointMass(f)
            d.method = method
            d.error_estimate = 0.0
            return d
        raise TypeError(f"evaluate: expected an uncertain value, an UncertainArray or a number, "
                        f"got {type(x).__name__}")
    if method == "exact":
        tol = _check_tolerance(tolerance)
        if fallback not in (None, "mc"):
            raise ValueError(f"evaluate: fallback must be None or 'mc', got fallback={fallback!r}")
        if not (isinstance(max_error, (int, float)) and max_error > 0):
            raise ValueError(f"evaluate: max_error must be > 0, got max_error={max_error!r}")
        d = _exact.evaluate_exact(x, tol)
        approx = d.approximation_error
        if fallback == "mc" and (not math.isfinite(approx) or
                                 approx > max_error * max(d.std(), 1e-300)):
            m = _check_samples(fallback_samples)
            s = _mc.sample_graph([x], m, seed=seed, chunk=chunk)[0]
            fb = SampleDist(s)
            fb.method = "mc (fallback from exact)"
            fb.error_estimate = 1.29 * fb.std() / math.sqrt(m)
            fb.info = {"exact_error_estimate": d.error_estimate, "samples": m, "seed": seed}
            return fb
        return d
    if method == "ttr":
        N = _ttr.check_size(size)
        if ttr_mode not in TTR_MODES:
            raise ValueError(f"evaluate: ttr_mode must be one of {TTR_MODES}, got "
                             f"ttr_mode={ttr_mode!r}")
        if ttr_mode == "independent":
            ax, aw = _ttr.evaluate_independent(x, N)
        else:
            ax, aw = _ttr.evaluate_tracked(x, N)
        d = DiracMixture(ax, aw)
        d.method = "ttr"
        d.error_estimate = None
        d.info = {"size": N, "ttr_mode": ttr_mode}
        return d
    m = _check_samples(samples)
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"evaluate: chunk must be a positive integer, got chunk={chunk!r}")
    s = _mc.sample_graph([x], m, seed=seed, chunk=int(chunk))[0]
    d = SampleDist(s)
    d.method = "mc"
    d.error_estimate = 1.29 * d.std() / math.sqrt(m)   # Gaussian-case E[W1] of m samples
    d.info = {"samples": m, "seed": seed}
    return d


def cumulants(values):
    """(k1, k2, k3, k4) arrays of the affine forms of a sequence of uncertain values / floats:
    the cheap per-iteration statistics (no distribution computation)."""
    out = np.zeros((len(values), 4))
    for i, v in enumerate(values):
        if isinstance(v, UncertainValue):
            out[i] = v.cumulants()
        else:
            out[i] = (float(v), 0.0, 0.0, 0.0)
    return out


def moments(values):
    """Per-value mean, std, skewness, Pearson kurtosis (columns) from :func:`cumulants`."""
    k = cumulants(values)
    sd = np.sqrt(k[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        skew = np.where(k[:, 1] > 0, k[:, 2] / np.maximum(k[:, 1], 1e-300) ** 1.5, 0.0)
        kurt = np.where(k[:, 1] > 0, 3.0 + k[:, 3] / np.maximum(k[:, 1], 1e-300) ** 2, 3.0)
    return np.column_stack((k[:, 0], sd, skew, kurt))
