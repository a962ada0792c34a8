"""The ``exact`` evaluator: dependence-tracking affine forms + characteristic-function (COS)
inversion (algorithm: ``core.exact``), optionally conditioned on a few sources (``core.condition``:
equal-probability strata, the graph replayed per stratum, the mixture's law), with an optional
Monte Carlo fallback."""
from __future__ import annotations

import math
from dataclasses import dataclass

from .. import condition as _condition
from .. import exact as _exact
from .. import mc as _mc
from ..result import Provenance, SampleDist, stamp
from . import Method, MethodOptions, register
from ._checks import check_chunk, check_samples, check_tolerance, mc_error_estimate


@dataclass(frozen=True)
class ExactOptions(MethodOptions):
    """``tolerance``: target numerical W1 error of the COS inversion relative to the result's
    std (tighter -> more cosine terms). If the estimated W1 error from nonlinear approximations
    exceeds ``max_error * std`` and ``fallback == "mc"``, the value is evaluated by Monte Carlo
    with ``fallback_samples`` samples (``seed``, ``chunk``) instead; ``fallback=None`` always
    returns the exact-method result. ``condition_on``: None (default), ``"auto"`` or source values
    of ``x``: the value's law is the mixture over ``strata`` equal-probability strata of each
    such source (``core.condition``; "auto" picks the source whose wide range drives the largest
    linearisation residuals, or none); the label then says so ("exact (conditioned on 1 source,
    4 strata)")."""
    tolerance: float = 1e-6
    max_error: float = 0.05
    fallback: str | None = "mc"
    fallback_samples: int = 1_000_000
    seed: int = 0
    chunk: int = _mc.DEFAULT_CHUNK
    condition_on: object = None
    strata: int = 4

    def __post_init__(self):
        c = self.condition_on
        if not (c is None or (isinstance(c, str) and c == "auto") or isinstance(c, (list, tuple))
                or hasattr(c, "source_ids")):
            raise ValueError(f"evaluate: condition_on must be None, 'auto' or source values, got {c!r}")
        if isinstance(c, list):
            object.__setattr__(self, "condition_on", tuple(c))
        k = self.strata
        if isinstance(k, bool) or not isinstance(k, int) or not 2 <= k <= 64:
            raise ValueError(f"evaluate: strata must be an integer in 2..64, got strata={k!r}")
        object.__setattr__(self, "tolerance", check_tolerance(self.tolerance))
        if self.fallback not in (None, "mc"):
            raise ValueError(f"evaluate: fallback must be None or 'mc', got fallback={self.fallback!r}")
        if not (isinstance(self.max_error, (int, float)) and self.max_error > 0):
            raise ValueError(f"evaluate: max_error must be > 0, got max_error={self.max_error!r}")
        object.__setattr__(self, "fallback_samples", check_samples(self.fallback_samples,
                                                                   "fallback_samples"))
        object.__setattr__(self, "chunk", check_chunk(self.chunk))

    def reseeded(self, offset: int):
        """The seed only drives the Monte Carlo fallback: without one the options are unchanged."""
        return self if self.fallback is None else super().reseeded(offset)


def evaluate(x, options: ExactOptions):
    nodes = _condition.resolve(x, options.condition_on) if options.condition_on is not None else []
    if nodes:
        d, err, approx = _condition.evaluate_conditioned(x, nodes, options.strata, options.tolerance)
    else:
        d, err, approx = _exact.evaluate_exact(x, options.tolerance)
    if options.fallback == "mc" and (not math.isfinite(approx) or
                                     approx > options.max_error * max(d.std(), 1e-300)):
        m = options.fallback_samples
        s = _mc.sample_graph([x], m, seed=options.seed, chunk=options.chunk)[0]
        fb = SampleDist(s)
        reason = (f"estimated W1 error of the nonlinear approximations {approx:.3g} exceeds "
                  f"max_error * std = {options.max_error:g} * {d.std():.3g}")
        return stamp(fb, Provenance("mc", "exact", options, mc_error_estimate(fb, m), reason,
                                    {"exact_error_estimate": err, "samples": m,
                                     "seed": options.seed}))
    return stamp(d, Provenance("exact", "exact", options, err, info=d.details))


register(Method("exact", ExactOptions, evaluate, rank=0,
                summary="dependence-tracking affine forms + characteristic functions (COS)"))
