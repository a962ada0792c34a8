"""The ``ttr`` evaluator: the paper's fixed-size Dirac-mixture representation (algorithm:
``core.ttr``)."""
from __future__ import annotations

from dataclasses import dataclass

from .. import ttr as _ttr
from ..result import DiracMixture, Provenance, stamp
from . import Method, MethodOptions, register

MODES = ("independent", "tracked")


@dataclass(frozen=True)
class TtrOptions(MethodOptions):
    """``size``: number of atoms N, a power of two in 4..256; ``ttr_mode``: "independent" (the
    paper's pairwise arithmetic, default) or "tracked" (see ``core.ttr``)."""
    size: int = 32
    ttr_mode: str = "independent"

    def __post_init__(self):
        object.__setattr__(self, "size", _ttr.check_size(self.size))
        if self.ttr_mode not in MODES:
            raise ValueError(f"evaluate: ttr_mode must be one of {MODES}, got "
                             f"ttr_mode={self.ttr_mode!r}")


def evaluate(x, options: TtrOptions):
    N = options.size
    if options.ttr_mode == "independent":
        ax, aw = _ttr.evaluate_independent(x, N)
    else:
        ax, aw = _ttr.evaluate_tracked(x, N)
    return stamp(DiracMixture(ax, aw), Provenance("ttr", "ttr", options, None,
                                                  info={"size": N, "ttr_mode": options.ttr_mode}))


register(Method("ttr", TtrOptions, evaluate, rank=1,
                summary="the paper's Laplace-style Dirac mixture of --size atoms (TTR)"))
