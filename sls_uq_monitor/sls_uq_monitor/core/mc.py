"""The ``mc`` method: Monte Carlo replay of the expression graph on sample arrays.

Every source is sampled once per chunk (``samples`` draws in total, shared by every node that
uses it, so dependence is exact); every node of the recorded graph -- including the nonlinear
ones, exactly as written (``np.clip``, ``np.exp``, products, ...) -- is applied to whole arrays.
Samples are processed in chunks (default 2**16) and intermediate arrays are freed after their
last use, so 10**6 samples of a 200-iteration loop need only a few MB. Reproducible for a given
``seed`` and ``chunk``. Floating-point overflow gives the IEEE limits (exp -> inf, 1/inf -> 0).
"""
from __future__ import annotations

import numpy as np

from .graph import topological

DEFAULT_CHUNK = 2 ** 16


def _apply(node, vals, n, rng):
    op = node._op
    args = node._args

    def v(i):
        a = args[i]
        return vals[id(a)] if type(a) is type(node) else a

    if op == "src":
        src = args[0]
        return src.mu + src.sigma * src.sample(rng, n)
    if op == "addc":
        return v(0) + args[1]
    if op == "mulc":
        return v(0) * args[1]
    if op == "divc":
        return v(0) / args[1]
    if op == "rsubc":
        return args[1] - v(0)
    if op == "neg":
        return -v(0)
    if op == "add":
        return v(0) + v(1)
    if op == "sub":
        return v(0) - v(1)
    if op == "mul":
        return v(0) * v(1)
    if op == "div":
        return v(0) / v(1)
    if op == "rdivc":
        return args[1] / v(0)
    if op == "powc":
        return np.ones(n) if args[1] == 0 else v(0) ** args[1]
    if op == "clip":
        return np.clip(v(0), args[1], args[2])
    if op == "lincomb":   # c + sum w_i v_i, folded term by term
        spec = args[0]
        acc = v(1) * spec.w[0] + spec.c
        for i in range(1, len(spec.w)):
            acc += v(i + 1) * spec.w[i]
        return acc
    if op == "unary":
        from .affine import unary_function
        fn = unary_function(args[1], args[2] if len(args) > 2 else None)
        return fn(v(0))
    raise RuntimeError(f"mc: unknown graph operation {op!r}")  # pragma: no cover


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
