"""The ``ttr`` method: TTR, Laplace's "Telescoping Torques Representation" -- the fixed-size
Dirac-mixture representation of distributions in the Laplace architecture the paper uses
(Tsoutsouras et al. 2022) -- reimplemented in software.

A distribution is represented by N = 2**n atoms built by *recursive splitting at the
conditional mean*: the first level splits the distribution at its mean into the parts below and
above, each represented by its conditional mean and mass; every part is split again at its own
conditional mean, n times. For a continuous source this uses its cdf and partial expectation
``E[Z; Z <= x]`` (closed forms for the normal, uniform and Laplace, quadrature otherwise); for a
weighted point set the same on the sorted points with cumulative sums. The mean is preserved
exactly, the variance slightly under-estimated (0.958 at N = 8, 0.995 at N = 32 for a Gaussian),
and no N-atom mixture is closer than about 1.25 sigma / N to a Gaussian in W1.

Modes (``ttr_mode``):

* ``"independent"`` (default, reproduces the paper): the expression graph is replayed with
  mixtures; every binary operation between two uncertain operands forms the N**2 pairwise
  results with product weights, *assuming the operands independent*, and reduces them back to
  N atoms by the same splitting. Operations with constants and unary functions act on the atoms.
  Dependence is ignored, so e.g. ``x - x`` is not 0 (variance 2 var(x)). Beware: in the
  closed loop with back-calculation anti-windup (``integral += (clip(u) - u) * k``) the
  independence assumption turns the (almost always zero) anti-windup term into a large random
  one and the error distribution drifts far from the truth (W1 ~ 2 degC at N = 32 for the
  paper's Gaussian case); without that term it stays at the quantisation floor. Node results
  are memoised, so evaluating every iteration of a loop in turn costs about one evaluation.
* ``"tracked"``: source tracking. The affine form of the result (computed exactly, as in the
  ``exact`` method, with its statistical linearisations) is evaluated as a sum of independent
  terms ``a_j T_j`` where ``T_j`` is the N-atom TTR of source j (all Gaussian terms merged into
  one), convolving pairwise and reducing to N after each step; a final clip / monotone function
  is applied to the atoms. Dependence is exact; only the quantisation remains.
"""
from __future__ import annotations

import math
import weakref

import numpy as np

from .graph import OPS as _OPS
from .graph import topological, unary_function
from .sources import REGISTRY, ResidualSource

ALLOWED_SIZES = (4, 8, 16, 32, 64, 128, 256)
_STD_NORMAL = ResidualSource(0.0, "std normal")


def check_size(size):
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or int(size) not in \
            ALLOWED_SIZES:
        raise ValueError(f"ttr: size must be a power of two between 4 and 256 "
                         f"({', '.join(map(str, ALLOWED_SIZES))}), got size={size!r}")
    return int(size)


def source_atoms(src, N):
    """Standardised TTR atoms and weights of a source (cached)."""
    cache = src._ttr
    if N in cache:
        return cache[N]
    levels = int(round(math.log2(N)))
    lo = src.lo if math.isfinite(src.lo) else -math.inf
    hi = src.hi if math.isfinite(src.hi) else math.inf
    bounds = np.array([lo, hi], dtype=float)

    def cdf(x):
        x = np.asarray(x, dtype=float)
        with np.errstate(invalid="ignore"):
            F = np.asarray(src.cdf(np.where(np.isfinite(x), x, 0.0)), dtype=float)
        return np.where(x == -np.inf, 0.0, np.where(x == np.inf, 1.0, F))

    def pe(x):
        x = np.asarray(x, dtype=float)
        P = np.asarray(src.partial_expectation(np.where(np.isfinite(x), x, 0.0)), dtype=float)
        return np.where(np.isinf(x), 0.0, P)

    for _ in range(levels):
        F = cdf(bounds)
        P = pe(bounds)
        dF = np.diff(F)
        m = np.diff(P) / np.where(dF > 0, dF, 1.0)
        mid = np.where(dF > 0, m, np.where(np.isfinite(bounds[:-1]), bounds[:-1], bounds[1:]))
        nb = np.empty(bounds.size + mid.size)
        nb[0::2] = bounds
        nb[1::2] = mid
        bounds = nb
    F = cdf(bounds)
    P = pe(bounds)
    w = np.diff(F)
    x = np.diff(P) / np.where(w > 0, w, 1.0)
    x = np.where(w > 0, x, 0.0)
    w = w / w.sum()
    # exact mean 0 (quadrature round-off)
    x = x - float(x @ w)
    cache[N] = (x, w)
    return cache[N]


def reduce(x, w, N):
    """Recursive conditional-mean splitting of weighted points down to N atoms."""
    if x.size <= N and x.size == N:
        return x, w
    order = np.argsort(x, kind="stable")
    x = x[order]
    w = w[order]
    W = np.concatenate(([0.0], np.cumsum(w)))
    WX = np.concatenate(([0.0], np.cumsum(w * x)))
    idx = np.array([0, x.size])
    levels = int(round(math.log2(N)))
    n = x.size
    for _ in range(levels):
        i0 = idx[:-1]
        i1 = idx[1:]
        mass = W[i1] - W[i0]
        safe = np.where(mass > 0, mass, 1.0)
        mean = (WX[i1] - WX[i0]) / safe
        s = np.searchsorted(x, mean, side="left")
        s = np.minimum(np.maximum(s, i0), i1)
        s = np.where(mass > 0, s, i0)
        nb = np.empty(idx.size + s.size, dtype=np.int64)
        nb[0::2] = idx
        nb[1::2] = s
        idx = nb
    i0 = idx[:-1]
    i1 = idx[1:]
    mass = W[i1] - W[i0]
    safe = np.where(mass > 0, mass, 1.0)
    atoms = np.where(mass > 0, (WX[i1] - WX[i0]) / safe, x[np.minimum(i0, n - 1)])
    return atoms, mass / mass.sum()


def _binary(op, X, Y, N):
    (x, wx), (y, wy) = X, Y
    with np.errstate(all="ignore"):
        z = op(x[:, None], y[None, :]).reshape(-1)
    wz = (wx[:, None] * wy[None, :]).reshape(-1)
    return reduce(z, wz, N)


_MEMO: dict = {}          # (id(node), N) -> (weakref(node), atoms) of earlier evaluations
_MEMO_ATOMS = 4_000_000   # memory bound (number of stored atoms)


def _memo_get(node, N):
    hit = _MEMO.get((id(node), N))
    if hit is not None and hit[0]() is node:
        return hit[1]
    return None


def _memo_put(node, N, value):
    if len(_MEMO) * N > _MEMO_ATOMS:
        _MEMO.clear()
    try:
        _MEMO[(id(node), N)] = (weakref.ref(node), value)
    except TypeError:  # pragma: no cover
        pass


def evaluate_independent(root, N):
    """Replay the graph with N-atom mixtures (independence between operands). Node results are
    memoised (weakly, bounded), so evaluating every iteration of a loop in turn costs O(n)."""
    from .value import UncertainValue
    order, consumers = topological([root], stop=lambda n: _memo_get(n, N) is not None)
    vals = {}
    for node in order:
        hit = _memo_get(node, N)
        if hit is not None:
            vals[id(node)] = hit
            continue
        op = node._op
        args = node._args

        def v(i, args=args):   # bound now: v is called within this iteration only
            a = args[i]
            return vals[id(a)] if type(a) is UncertainValue else a

        with np.errstate(all="ignore"):
            if op == "src":
                src = args[0]
                zx, zw = source_atoms(src, N)
                r = (src.mu + src.sigma * zx, zw)
            elif op == "lincomb":   # c + sum w_i v_i: scaled terms added pairwise in order
                spec = args[0]
                r = float(spec.c)
                for i, w in enumerate(spec.w.tolist()):
                    X = v(i + 1)
                    term = (X[0] * w, X[1]) if isinstance(X, tuple) else float(X) * w
                    if isinstance(r, tuple) and isinstance(term, tuple):
                        r = _binary(np.add, r, term, N)
                    elif isinstance(r, tuple):
                        r = (r[0] + term, r[1])
                    elif isinstance(term, tuple):
                        r = (term[0] + r, term[1])
                    else:
                        r = r + term
            elif op in _OPS:
                arity, fn = _OPS[op]
                consts = args[arity:]
                if arity == 2:
                    X, Y = v(0), v(1)
                    if isinstance(X, tuple) and isinstance(Y, tuple):
                        r = _binary(fn, X, Y, N)
                    elif isinstance(X, tuple):
                        r = (fn(X[0], Y), X[1])
                    elif isinstance(Y, tuple):
                        r = (fn(X, Y[0]), Y[1])
                    else:
                        r = float(fn(X, Y))
                else:
                    X = v(0)
                    if isinstance(X, tuple):
                        r = (np.asarray(fn(X[0], *consts), dtype=float), X[1])
                    else:
                        r = float(fn(np.float64(X), *consts))
            else:  # pragma: no cover
                raise RuntimeError(f"ttr: unknown graph operation {op!r}")
        vals[id(node)] = r
        _memo_put(node, N, r)
    res = vals[id(root)]
    if not isinstance(res, tuple):
        return np.array([res]), np.array([1.0])
    return res


def evaluate_tracked(uv, N):
    from .affine_law import terms
    from .exact import _structure
    node, s, t = _structure(uv)
    final = None
    inner = uv
    if s != 0.0 and node._op == "clip":
        final = ("clip", node._args[1], node._args[2])
        inner = node._args[0]
    elif s != 0.0 and node._op == "unary" and len(node._args) == 2:
        final = ("unary", node._args[1])
        inner = node._args[0]
    c, ids, coef = terms(inner)
    kinds = REGISTRY.kind[ids]
    gauss = np.isin(kinds, (0, 8))
    x = np.array([c])
    w = np.array([1.0])
    parts = []
    if gauss.any():
        sd = math.sqrt(float(coef[gauss] @ coef[gauss]))
        zx, zw = source_atoms(_STD_NORMAL, N)
        parts.append((sd * zx, zw))
    for sid, a in zip(ids[~gauss], coef[~gauss]):
        zx, zw = source_atoms(REGISTRY.sources[int(sid)], N)
        parts.append((a * zx, zw))
    # combine the largest terms first (reduction error is then relative to the bulk)
    parts.sort(key=lambda p: -float(np.sqrt(p[1] @ (p[0] ** 2))))
    for px, pw in parts:
        z = (x[:, None] + px[None, :]).reshape(-1)
        wz = (w[:, None] * pw[None, :]).reshape(-1)
        x, w = reduce(z, wz, N) if z.size > N else (z, wz)
    if final is not None:
        if final[0] == "clip":
            x = np.clip(x, final[1], final[2])
        else:
            with np.errstate(all="ignore"):
                x = unary_function(final[1])(x)
        x = s * x + t
    return x, w
