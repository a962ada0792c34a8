"""The expression graph: its op table and its traversal, shared by everything that replays it.

Every :class:`~.value.UncertainValue` records the operation that produced it (``_op``) and its
arguments (``_args``: value operands first, then constants). :data:`OPS` is the one table of
those operations: op -> (number of value operands, numpy-level function of the operands and the
constants). The sample-based evaluators (``mc`` on sample arrays, ``ttr`` on Dirac-mixture atoms)
replay the graph through it; only the two ops that are not elementwise functions of their
operands are evaluator-specific: ``src`` (a source: sampled / its atoms) and ``lincomb`` (a
weighted sum with a :class:`~.value.LincombArgs` first argument, folded term by term).
"""
from __future__ import annotations

import numpy as np

#: The unary functions values support (``np.<name>`` and a few methods), by ufunc name.
UNARY = {
    "exp": np.exp, "log": np.log, "sqrt": np.sqrt, "absolute": np.abs, "square": np.square,
    "reciprocal": lambda x: 1.0 / x, "log1p": np.log1p, "expm1": np.expm1, "exp2": np.exp2,
    "log2": np.log2, "log10": np.log10, "sin": np.sin, "cos": np.cos, "tan": np.tan,
    "tanh": np.tanh, "sinh": np.sinh, "cosh": np.cosh, "arctan": np.arctan, "cbrt": np.cbrt,
}


def unary_function(name, param=None):
    if name == "power":
        p = param
        return lambda x: np.power(x, p)
    return UNARY[name]


def _unary(x, name, param=None):
    return unary_function(name, param)(x)


#: op -> (number of value operands, function(operands..., constants...)). Value operands may be
#: arrays or plain floats (a constant argument of a binary node).
OPS = {
    "addc": (1, lambda x, k: x + k),
    "mulc": (1, lambda x, k: x * k),
    "divc": (1, lambda x, k: x / k),
    "rsubc": (1, lambda x, k: k - x),
    "neg": (1, lambda x: -x),
    "rdivc": (1, lambda x, k: k / x),
    "powc": (1, lambda x, p: x ** p),
    "clip": (1, lambda x, lo, hi: np.clip(x, lo, hi)),
    "unary": (1, _unary),
    "add": (2, np.add),
    "sub": (2, np.subtract),
    "mul": (2, np.multiply),
    "div": (2, np.true_divide),
}
#: Ops each replaying evaluator implements itself (see the module docstring).
SPECIAL_OPS = ("src", "lincomb")
#: A value made by the traced replay of a loop (``sls_uq_monitor.traced``): its affine form
#: only, no graph to replay.
TRACED_OP = "traced"


def topological(roots, stop=None):
    """Nodes reachable from ``roots`` in dependency order and the number of consumers of each
    (so evaluators can free intermediate values after their last use). ``stop(node)`` true:
    the node is included but its arguments are not visited (already-known values)."""
    from .value import UncertainValue
    order = []
    seen = set()
    consumers = {}
    stack = [(r, False) for r in roots if type(r) is UncertainValue]
    while stack:
        node, done = stack.pop()
        nid = id(node)
        if done:
            order.append(node)
            continue
        if nid in seen:
            continue
        seen.add(nid)
        if node._op == TRACED_OP:
            raise TypeError("a value of the traced exact analysis carries its affine form only, no "
                            "expression graph: evaluate it with method='exact', or run "
                            "analysis.propagate(..., traced=False) for the sample evaluators")
        stack.append((node, True))
        if stop is not None and stop(node):
            continue
        for arg in node._args:
            if type(arg) is UncertainValue:
                consumers[id(arg)] = consumers.get(id(arg), 0) + 1
                if id(arg) not in seen:
                    stack.append((arg, False))
    return order, consumers
