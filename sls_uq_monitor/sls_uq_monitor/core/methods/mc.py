"""The ``mc`` evaluator: Monte Carlo replay of the expression graph (algorithm: ``core.mc``)."""
from __future__ import annotations

from dataclasses import dataclass

from .. import mc as _mc
from ..result import Provenance, SampleDist, stamp
from . import Method, MethodOptions, register
from ._checks import check_chunk, check_samples, mc_error_estimate


@dataclass(frozen=True)
class McOptions(MethodOptions):
    """``samples`` per source, RNG ``seed``, ``chunk`` samples per chunk."""
    samples: int = 100_000
    seed: int = 0
    chunk: int = _mc.DEFAULT_CHUNK

    def __post_init__(self):
        object.__setattr__(self, "samples", check_samples(self.samples))
        object.__setattr__(self, "chunk", check_chunk(self.chunk))


def evaluate(x, options: McOptions):
    m = options.samples
    d = SampleDist(_mc.sample_graph([x], m, seed=options.seed, chunk=options.chunk)[0])
    return stamp(d, Provenance("mc", "mc", options, mc_error_estimate(d, m),
                               info={"samples": m, "seed": options.seed}))


register(Method("mc", McOptions, evaluate, rank=2,
                summary="Monte Carlo with --samples runs (seeded), the baseline"))
