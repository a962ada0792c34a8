"""The ``mc`` method: Monte Carlo replay of the expression graph on sample arrays.

Every source is sampled once per chunk (``samples`` draws in total, shared by every node that
uses it, so dependence is exact); every node of the recorded graph -- including the nonlinear
ones, exactly as written (``np.clip``, ``np.exp``, products, ...) -- is applied to whole arrays
through the graph's op table (``graph.OPS``).
Samples are processed in chunks (default 2**16) and intermediate arrays are freed after their
last use, so 10**6 samples of a 200-iteration loop need only a few MB. Reproducible for a given
``seed`` and ``chunk``. Floating-point overflow gives the IEEE limits (exp -> inf, 1/inf -> 0).
"""
from __future__ import annotations

import numpy as np

from .graph import OPS as _OPS
from .graph import topological

DEFAULT_CHUNK = 2 ** 16


def _apply(node, vals, n, rng):
    op = node._op
    args = node._args
    if op == "src":
        src = args[0]
        return src.mu + src.sigma * src.sample(rng, n)
    if op == "lincomb":   # c + sum w_i v_i, folded term by term
        spec = args[0]
        tp = type(node)
        acc = (vals[id(args[1])] if type(args[1]) is tp else args[1]) * spec.w[0] + spec.c
        for i in range(1, len(spec.w)):
            a = args[i + 1]
            acc += (vals[id(a)] if type(a) is tp else a) * spec.w[i]
        return acc
    entry = _OPS.get(op)
    if entry is None:  # pragma: no cover
        raise RuntimeError(f"mc: unknown graph operation {op!r}")
    arity, fn = entry
    tp = type(node)
    operands = [vals[id(a)] if type(a) is tp else a for a in args[:arity]]
    return fn(*operands, *args[arity:])


def sample_graph(roots, samples, seed=0, chunk=DEFAULT_CHUNK):
    """Samples (one array of length ``samples`` per root) of the uncertain values ``roots``."""
    order, consumers = topological(roots)
    rng = np.random.default_rng(seed)
    root_ids = {id(r) for r in roots}
    outs = [np.empty(samples) for _ in roots]
    with np.errstate(all="ignore"):
        for start in range(0, samples, chunk):
            n = min(chunk, samples - start)
            vals = {}
            remaining = dict(consumers)
            for node in order:
                vals[id(node)] = _apply(node, vals, n, rng)
                for arg in node._args:
                    if type(arg) is type(node):
                        k = id(arg)
                        remaining[k] -= 1
                        if remaining[k] == 0 and k not in root_ids:
                            vals.pop(k, None)
            for i, r in enumerate(roots):
                outs[i][start:start + n] = vals[id(r)]
    return outs
