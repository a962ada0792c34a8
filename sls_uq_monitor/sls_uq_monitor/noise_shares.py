"""What each measurement-error term contributes to the tracking error and the laser power: exact
variance shares from the core's affine forms. Pure Python, no ROS.

The loop is run as ``analysis.propagate`` runs it (``analysis.loop_step`` on ``analysis.noise_sources``
of ``Scenario.assumed_error_terms``), recording which core sources each term created (one per
tick, or ONE per run for a per-run term). The terms' sources are independent, so the variance of a
tick's error / power is the sum over sources of coefficient^2 x variance: grouping the sources by
term gives each term's exact share; what no term owns is the clip linearisation's residual
(``linearisation`` below; 0 while the power clamp is inactive).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sls_pid_controller.pid import PidState

from . import analysis
from .core.sources import REGISTRY
from .scenario import Scenario


@dataclass
class Share:
    what: str
    per_run: bool
    error_var: float     # degC^2, at the tick
    power_var: float     # W^2
    error_share: float   # of the error's variance
    power_share: float

    def as_dict(self) -> dict:
        return dict(vars(self))


def _term_vars(value, groups) -> tuple[list[float], float]:
    c, a, o = value.form()
    v = a * a * np.asarray(REGISTRY.var[o:o + a.shape[0]])
    total = float(v.sum())
    out = []
    for ids in groups:
        idx = np.asarray(sorted(ids), dtype=np.int64) - o
        idx = idx[(idx >= 0) & (idx < a.shape[0])]
        out.append(float(v[idx].sum()))
    return out, total


def noise_shares(scenario: Scenario, tick: int | None = None) -> tuple[list[Share], dict]:
    """Per term of ``scenario.assumed_error_terms()`` its variance share of tick ``tick`` (default:
    the last of the scenario's iterations) of the error and power, and a dict of the totals
    (``error_var``, ``power_var``, ``linearisation_error_var``, ``linearisation_power_var``, ``tick``)."""
    n = scenario.iterations if tick is None else tick + 1
    if n < 1:
        raise ValueError(f"tick must be >= 0 (got {tick})")
    terms = scenario.assumed_error_terms()
    model = scenario.control_model()
    x, state = model.x0, PidState()
    groups = [set() for _ in terms]
    e = p = 0.0
    for _ in range(n):
        sources = analysis.noise_sources(terms)
        for g, v in zip(groups, sources):
            g.add(int(v.source_ids()[0]))
        x, state, e, p = analysis.loop_step(model, scenario.pid, x, state, analysis.total(sources))
    ev, etot = _term_vars(e, groups) if hasattr(e, "form") else ([0.0] * len(terms), 0.0)
    pv, ptot = _term_vars(p, groups) if hasattr(p, "form") else ([0.0] * len(terms), 0.0)
    shares = [Share(t.what, t.per_run, a, b, a / etot if etot else 0.0, b / ptot if ptot else 0.0)
              for t, a, b in zip(terms, ev, pv)]
    totals = {"tick": n - 1, "error_var": etot, "power_var": ptot,
              "linearisation_error_var": max(etot - sum(ev), 0.0), "linearisation_power_var": max(ptot - sum(pv), 0.0)}
    return shares, totals


def format_shares(shares, totals) -> str:
    lines = [f"noise contributions at tick {totals['tick']} (exact variance shares; error std "
             f"{totals['error_var'] ** 0.5:.4g} degC, power std {totals['power_var'] ** 0.5:.4g} W):"]
    for s in shares:
        kind = "per run " if s.per_run else "per tick"
        lines.append(f"  {kind} {100 * s.error_share:6.2f} % of error var ({s.error_var ** 0.5:.3g} degC std), "
                     f"{100 * s.power_share:6.2f} % of power var ({s.power_var ** 0.5:.3g} W std): {s.what}")
    if (totals["linearisation_error_var"] > 1e-6 * totals["error_var"]
            or totals["linearisation_power_var"] > 1e-6 * totals["power_var"]):
        lines.append(f"  clip linearisation residual: {totals['linearisation_error_var']:.3g} degC^2, "
                     f"{totals['linearisation_power_var']:.3g} W^2")
    return "\n".join(lines)
