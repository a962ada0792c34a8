"""The ``exact`` method: the exact distribution of an uncertain value.

The value's affine form gets its law from ``affine_law`` (characteristic functions, COS
inversion to a stated tolerance); a last clip, monotone function or ``abs`` on top of it is
applied exactly to that law (``_structure`` peels scalar affine maps off the graph to find it).
"""
from __future__ import annotations

import math

from .affine_law import affine_distribution, approximation_error
from .result import AffineMapDist, ClippedDist, FoldedDist, MonotoneDist, _MONO


def _structure(uv):
    """Peel scalar affine maps off the top of the graph: (inner node, s, t) with
    value = s * inner + t, stopping at a clip / monotone unary / abs node."""
    s, t = 1.0, 0.0
    node = uv
    while True:
        op = node._op
        args = node._args
        if op == "addc":
            t += s * args[1]
            node = args[0]
        elif op == "mulc":
            s *= args[1]
            node = args[0]
        elif op == "divc":
            s /= args[1]
            node = args[0]
        elif op == "neg":
            s = -s
            node = args[0]
        elif op == "rsubc":
            t += s * args[1]
            s = -s
            node = args[0]
        else:
            return node, s, t


def evaluate_exact(uv, tolerance=1e-6):
    """Exact-method distribution of an uncertain value.

    If the value is (a scalar affine map of) ``clip``, ``np.maximum/np.minimum`` with a constant,
    a monotone function (exp, log, sqrt, ...) or ``abs`` of an uncertain value, that last step is
    applied exactly to the distribution of its argument (clip keeps the exact point masses at
    the bounds). Otherwise the distribution of the affine form is returned.

    Returns ``(distribution, error_estimate, approximation_error)``: the estimated W1 error is the
    numerical COS error plus the approximation error of earlier nonlinear steps (the method
    module ``methods.exact`` records both in the result's provenance).
    """
    node, s, t = _structure(uv)
    op = node._op
    dist = None
    approx_from = uv
    if s != 0.0:
        if op == "clip":
            inner, lo, hi = node._args
            if type(inner).__name__ == "UncertainValue":
                base = affine_distribution(inner, tolerance)
                dist = ClippedDist(base, lo, hi)
                dist.numeric_error = base.numeric_error
                approx_from = inner
                dist.details.update(base.details)
                dist.details["clip_mass_lo"] = dist.mass_lo
                dist.details["clip_mass_hi"] = dist.mass_hi
        elif op == "unary" and node._args[1] in _MONO:
            inner = node._args[0]
            base = affine_distribution(inner, tolerance)
            dom = _MONO[node._args[1]][3]
            if not math.isfinite(dom) or float(base.cdf(dom)) <= 1e-15:
                dist = MonotoneDist(base, node._args[1])
                dist.numeric_error = base.numeric_error
                dist.details.update(base.details)
                approx_from = inner
        elif op == "unary" and node._args[1] == "absolute":
            inner = node._args[0]
            base = affine_distribution(inner, tolerance)
            dist = FoldedDist(base)
            dist.numeric_error = base.numeric_error
            dist.details.update(base.details)
            approx_from = inner
    if dist is None:
        dist = affine_distribution(uv, tolerance)
    # (plus the derived terms the law took as independent Gaussians: affine_law.DERIVED_JOINT_MAX)
    approx = approximation_error(approx_from) + dist.details.get("derived_independent_error", 0.0)
    if approx_from is not uv and (s != 1.0 or t != 0.0):
        num = dist.numeric_error
        details = dist.details
        dist = AffineMapDist(dist, s, t)
        dist.details = details
        dist.numeric_error = num * abs(s)
        approx *= abs(s)
    dist.details["tolerance"] = tolerance
    dist.details["approximation_error"] = approx
    dist.details["numeric_error"] = dist.numeric_error
    return dist, float(dist.numeric_error + approx), approx
