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

Methods (see :func:`evaluate`; the registry is ``methods``, one module per method: name ->
options dataclass -> evaluate): ``exact`` (affine forms with dependence tracking + COS
characteristic-function inversion; module ``exact``), ``ttr`` (the paper's Laplace-style Dirac
mixture; module ``ttr``), ``mc`` (Monte Carlo graph replay; module ``mc``).
:func:`method_names`, :func:`options_for` and :func:`option_names` give every user of the core
its method choices, defaults and option mapping.

Modules: ``value`` (the value type and its inlined linear arithmetic), ``forms`` (coefficient
algebra of affine forms), ``linearise`` (unary functions, products, quotients), ``clip``,
``ufuncs`` (numpy dispatch), ``arrays`` (:class:`UncertainArray`), ``graph`` (the expression
graph's op table and traversal), ``sources`` (sources and their registry), ``merge`` (aggregating
sources into cumulant-matched ones), ``exact``, ``ttr``, ``mc`` (the algorithms), ``methods``
(the evaluator registry), ``result`` (distribution results and their :class:`Provenance`),
``cos`` (the COS density result), ``distance`` (:func:`wasserstein`).
No ROS imports.
"""
from __future__ import annotations

import inspect
import math

import numpy as np

from .value import UncertainValue, new_source  # first: the value type's modules import it
from . import methods as _methods
from .arrays import UncertainArray
from .methods import ttr as _ttr_method
from .distance import wasserstein
from .result import Distribution, PointMass, Provenance, SampleDist, stamp
from .sources import Mixture, mixture

__all__ = ["source", "mixture", "Mixture", "evaluate", "wasserstein", "cumulants", "moments", "is_uncertain",
           "UncertainValue", "UncertainArray", "Distribution", "SampleDist", "Provenance", "METHODS",
           "method_names", "option_names", "options_for", "option_default", "evaluate_with"]

METHODS = _methods.method_names()
TTR_MODES = _ttr_method.MODES
method_names = _methods.method_names
option_names = _methods.option_names
options_for = _methods.options_for
option_default = _methods.default


def source(spec, *, shape=None, bandwidth=None, name=None):
    """A new independent source of uncertainty.

    ``spec``: a frozen continuous ``scipy.stats`` distribution (finite mean and variance, > 0
    variance), a :func:`mixture` of such distributions (``uq.source(uq.mixture([0.3, 0.7],
    [stats.norm(-1, 0.3), stats.laplace(1, 0.5)]))``) or a 1-D array of at least 2 finite samples
    (empirical source; smoothed with a variance-preserving Gaussian kernel, bandwidth by the
    improved Sheather-Jones rule unless ``bandwidth`` is given, see ``sources``).
    ``shape``: an :class:`UncertainArray` of that many independent draws.
    """
    return new_source(spec, bandwidth=bandwidth, name=name, shape=shape)


def is_uncertain(x):
    return isinstance(x, (UncertainValue, UncertainArray))


def evaluate(x, method="exact", **options):
    """Distribution of an uncertain value (a :class:`Distribution`).

    Parameters
    ----------
    method : one of :data:`METHODS` ("exact" | "ttr" | "mc"; the registry ``core.methods``)
    tolerance : exact only. Target numerical W1 error of the COS inversion relative to the
        result's std (default 1e-6); tighter tolerance -> more cosine terms.
    max_error, fallback, fallback_samples : exact only. If the estimated W1 error from
        nonlinear approximations exceeds ``max_error * std`` and ``fallback == "mc"``, the value
        is evaluated by Monte Carlo with ``fallback_samples`` samples (seed ``seed``) instead;
        the result's ``method`` is then ``"mc (fallback from exact)"`` and its ``provenance``
        says requested "exact", method "mc" and why (``info`` records the exact estimate).
        ``fallback=None`` always returns the exact-method result.
    condition_on, strata : exact only. None (default), "auto" or source values of ``x``: the law
        is the mixture over ``strata`` equal-probability strata of each such source, the graph
        replayed per stratum (``core.condition``); the label says so, e.g. "exact (conditioned
        on 1 source, 4 strata)".
    size : ttr only. Number of atoms N, a power of two in 4..256.
    ttr_mode : ttr only. "independent" (paper, default) or "tracked" (see ``core.ttr``).
    samples, seed, chunk : mc only. Samples per source, RNG seed, samples per chunk.

    The keywords and their defaults are those of the methods' options (``core.methods``);
    keywords of another method than ``method`` are ignored, unknown ones are a TypeError. The
    result's :attr:`Distribution.provenance` records the method used, the validated options and
    the error estimate. An :class:`UncertainArray` gives an object ndarray of results (same
    shape); a plain number gives a point mass.
    """
    if method not in _methods.method_names():
        raise ValueError(f"evaluate: unknown method={method!r}; choose one of {_methods.method_names()}")
    opts = _methods.options_for(method, **options)
    return _evaluate(x, _methods.get(method), opts)


evaluate.__signature__ = inspect.Signature(
    [inspect.Parameter("x", inspect.Parameter.POSITIONAL_OR_KEYWORD),
     inspect.Parameter("method", inspect.Parameter.POSITIONAL_OR_KEYWORD, default="exact")] +
    [inspect.Parameter(k, inspect.Parameter.KEYWORD_ONLY, default=v)
     for k, v in _methods.option_defaults().items()])


def evaluate_with(x, options):
    """:func:`evaluate` with options already validated by :func:`options_for` (the method is the
    one the options belong to): for callers that evaluate many values with the same options."""
    return _evaluate(x, _methods.method_of(options), options)


def _evaluate(x, method, opts):
    if isinstance(x, UncertainArray):
        out = np.empty(x.shape, dtype=object)
        for idx in np.ndindex(*x.shape):
            out[idx] = _evaluate(x[idx], method, opts)
        return out
    if not isinstance(x, UncertainValue):
        if isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool):
            f = float(x)
            if not math.isfinite(f):
                raise ValueError(f"evaluate: value must be finite, got {f!r}")
            return stamp(PointMass(f), Provenance(method.name, method.name, opts, 0.0))
        raise TypeError(f"evaluate: expected an uncertain value, an UncertainArray or a number, "
                        f"got {type(x).__name__}")
    return method.evaluate(x, opts)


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
