"""Uncertain values: eager affine forms over independent sources plus a recorded expression graph.

An :class:`UncertainValue` ``v`` carries

* its affine form ``v = c + sum_j a_j Z_j`` over the standardised sources ``Z_j`` of the registry
  (``sources.REGISTRY``), stored as a float ``_c``, a dense coefficient vector ``_a`` and the id
  ``_o`` of the source ``_a[0]`` belongs to (``_a[i]`` multiplies source ``_o + i``). Coefficient
  arrays are never mutated, so values can share them;
* the operation that produced it (``_op``, ``_args``): the expression graph that the ``mc`` and
  ``ttr`` evaluators replay with samples / Dirac mixtures.

Linear operations (``+ - * /`` with constants, ``+ -`` between uncertain values, ``@`` with a
constant matrix on arrays) act exactly on the affine form, so ``x - x`` is exactly 0 and all
covariances are right. Nonlinear operations are *statistically linearised* (documented in
:func:`_linearise_unary`, :func:`_mul_uncertain` and :func:`_clip`): the result is replaced by
``alpha + beta * v + sigma_r * R`` where ``R`` is a new independent (Gaussian) residual source and
``alpha, beta, sigma_r`` match the exact mean, covariance and variance. The residual source also
carries the sensitivity of later results to the approximation: the estimated W1 error of a result
is ``sum_r |a_r| * err_unit_r`` over the approximation sources in its form.
"""
from __future__ import annotations

import bisect
import math
import numbers

import numpy as np

from . import sources as _sources
from .sources import REGISTRY

_EMPTY = np.zeros(0)
_np_clip = np.clip
_new_obj = object.__new__
_INF = math.inf
#: W1 error bound per unit coefficient of a Gaussian residual source (coupling argument:
#: E|g(v) - alpha - beta v| + E|sigma_r R| <= sigma_r (1 + sqrt(2/pi))).
RESIDUAL_ERR_UNIT = 1.0 + math.sqrt(2.0 / math.pi)
#: A clip whose (Gaussian-approximated) expected excess E|clip(v) - v| is below this fraction of
#: std(v) is propagated as the identity plus a phantom error source; otherwise it is linearised.
CLIP_SKIP_REL = 1e-7

_BOOL_MSG = ("an uncertain value has no single truth value: use np.clip / np.maximum / "
             "np.minimum instead of Python comparisons and 'if', or evaluate it first "
             "(uq.evaluate(x).cdf(0) gives P(x <= 0))")


def _check_const(k, what="constant"):
    """Plain-number operand -> float; NaN/inf -> ValueError."""
    if isinstance(k, bool):
        k = float(k)
    try:
        f = float(k)
    except (TypeError, ValueError):
        raise TypeError(f"unsupported operand type {type(k).__name__} for an uncertain value")
    if not -_INF < f < _INF:
        raise ValueError(f"{what} must be finite, got {f!r}")
    return f


_NOARG = object()   # marks an absent second graph argument


def _new(c, a, o, op, args):
    """Generic constructor (rare paths); the hot operators inline the same steps."""
    r = _new_obj(UncertainValue)
    r._c = c
    r._a = a
    r._o = o
    r._op = op
    n = len(args)
    r._p = args[0]
    r._q = _NOARG if n == 1 else (args[1] if n == 2 else args[1:])
    return r


def _set_args(r, op, *args):
    r._op = op
    r._p = args[0]
    n = len(args)
    r._q = _NOARG if n == 1 else (args[1] if n == 2 else args[1:])


def _lin2(a1, o1, s1, a2, o2, s2):
    """s1*a1 + s2*a2 for coefficient vectors at offsets o1, o2 -> (array, offset)."""
    n1 = a1.shape[0]
    n2 = a2.shape[0]
    if n2 == 0:
        return (a1 if s1 == 1.0 else a1 * s1), o1
    if n1 == 0:
        return (a2 if s2 == 1.0 else a2 * s2), o2
    e1 = o1 + n1
    e2 = o2 + n2
    if o1 <= o2 and e2 <= e1:       # a2's range inside a1's (e.g. state + new source)
        r = a1.copy() if s1 == 1.0 else a1 * s1
        if s2 == 1.0:
            r[o2 - o1:e2 - o1] += a2
        else:
            r[o2 - o1:e2 - o1] += a2 * s2
        return r, o1
    if o2 <= o1 and e1 <= e2:
        r = a2.copy() if s2 == 1.0 else a2 * s2
        if s1 == 1.0:
            r[o1 - o2:e1 - o2] += a1
        else:
            r[o1 - o2:e1 - o2] += a1 * s1
        return r, o2
    o = o1 if o1 < o2 else o2
    r = np.zeros((e1 if e1 > e2 else e2) - o)
    if s1 == 1.0:
        r[o1 - o:e1 - o] = a1
    else:
        np.multiply(a1, s1, out=r[o1 - o:e1 - o])
    if s2 == 1.0:
        r[o2 - o:e2 - o] += a2
    else:
        r[o2 - o:e2 - o] += a2 * s2
    return r, o


#: Coefficient vectors cover whole blocks of source ids (offset and length are multiples of
#: BLOCK), so values built in the same stretch of a loop have identical layouts and combine
#: with a single numpy operation (no re-alignment).
BLOCK = 128


def _append_source(a, o, src_id, coef):
    """Coefficient vector a (offset o) extended to include source src_id with coefficient."""
    n = a.shape[0]
    if n == 0:
        o = src_id - src_id % BLOCK
        r = np.zeros(BLOCK)
        r[src_id - o] = coef
        return r, o
    if src_id < o + n:
        r = a.copy()
        r[src_id - o] = coef
        return r, o
    end = src_id + 1
    end = end + (-end) % BLOCK
    r = np.zeros(end - o)
    r[:n] = a
    r[src_id - o] = coef
    return r, o


def _as_operand(other):
    """Classify the other operand: ('u', UV) / ('k', float) / ('arr', ndarray) / None."""
    t = type(other)
    if t is UncertainValue:
        return 0
    if t is float or t is int:
        return 1
    if isinstance(other, UncertainArray):
        return 3
    if isinstance(other, np.ndarray):
        return 1 if other.ndim == 0 else 2
    if isinstance(other, (numbers.Real, np.generic)):
        return 1
    return -1


class UncertainValue:
    """A scalar uncertain value (see the module docstring).

    Cheap statistics of the (possibly linearised) affine form, without any distribution
    computation: :meth:`mean`, :meth:`var`, :meth:`std`, :meth:`skewness`, :meth:`kurtosis`,
    :meth:`cumulants`. For the full distribution use ``uq.evaluate(value, method=...)``.
    """
    # _p, _q: the graph arguments (one UncertainValue or constant each; _q is _NOARG for unary
    # nodes and a tuple of the remaining arguments for nodes with more than two). Storing them
    # in slots instead of a tuple halves the garbage-collector-tracked allocations per op.
    __slots__ = ("_c", "_a", "_o", "_op", "_p", "_q", "__weakref__")

    @property
    def _args(self):
        q = self._q
        if q is _NOARG:
            return (self._p,)
        if type(q) is tuple:
            return (self._p,) + q
        return (self._p, q)
    __array_priority__ = 1000
    shape = ()
    ndim = 0

    # ------------------------------------------------------------------ linear arithmetic ----
    def __add__(self, other):
        t = type(other)
        if t is UncertainValue:
            a1 = self._a
            a2 = other._a
            if self._o == other._o and a1.shape[0] == a2.shape[0]:
                r = _new_obj(UncertainValue)
                r._c = self._c + other._c
                r._a = a1 + a2
                r._o = self._o
                r._op = "add"
                r._p = self
                r._q = other
                return r
            a, o = _lin2(a1, self._o, 1.0, a2, other._o, 1.0)
            r = _new_obj(UncertainValue)
            r._c = self._c + other._c
            r._a = a
            r._o = o
            r._op = "add"
            r._p = self
            r._q = other
            return r
        if t is float or t is int:
            if not -_INF < other < _INF:
                _check_const(other)
            r = _new_obj(UncertainValue)
            r._c = self._c + other
            r._a = self._a
            r._o = self._o
            r._op = "addc"
            r._p = self
            r._q = other
            return r
        return self._dispatch("add", other, False)

    def __radd__(self, other):
        t = type(other)
        if t is float or t is int:
            if not -_INF < other < _INF:
                _check_const(other)
            r = _new_obj(UncertainValue)
            r._c = self._c + other
            r._a = self._a
            r._o = self._o
            r._op = "addc"
            r._p = self
            r._q = other
            return r
        return self._dispatch("add", other, True)

    def __sub__(self, other):
        t = type(other)
        if t is UncertainValue:
            a1 = self._a
            a2 = other._a
            if self._o == other._o and a1.shape[0] == a2.shape[0]:
                r = _new_obj(UncertainValue)
                r._c = self._c - other._c
                r._a = a1 - a2
                r._o = self._o
                r._op = "sub"
                r._p = self
                r._q = other
                return r
            a, o = _lin2(a1, self._o, 1.0, a2, other._o, -1.0)
            r = _new_obj(UncertainValue)
            r._c = self._c - other._c
            r._a = a
            r._o = o
            r._op = "sub"
            r._p = self
            r._q = other
            return r
        if t is float or t is int:
            if not -_INF < other < _INF:
                _check_const(other)
            r = _new_obj(UncertainValue)
            r._c = self._c - other
            r._a = self._a
            r._o = self._o
            r._op = "addc"
            r._p = self
            r._q = -other
            return r
        return self._dispatch("sub", other, False)

    def __rsub__(self, other):
        t = type(other)
        if t is float or t is int:
            if not -_INF < other < _INF:
                _check_const(other)
            r = _new_obj(UncertainValue)
            r._c = other - self._c
            r._a = -self._a
            r._o = self._o
            r._op = "rsubc"
            r._p = self
            r._q = other
            return r
        return self._dispatch("sub", other, True)

    def __mul__(self, other):
        t = type(other)
        if t is float or t is int:
            if not -_INF < other < _INF:
                _check_const(other)
            r = _new_obj(UncertainValue)
            r._c = self._c * other
            r._a = self._a * other
            r._o = self._o
            r._op = "mulc"
            r._p = self
            r._q = other
            return r
        if t is UncertainValue:
            return _mul_uncertain(self, other)
        return self._dispatch("mul", other, False)

    def __rmul__(self, other):
        t = type(other)
        if t is float or t is int:
            if not -_INF < other < _INF:
                _check_const(other)
            r = _new_obj(UncertainValue)
            r._c = self._c * other
            r._a = self._a * other
            r._o = self._o
            r._op = "mulc"
            r._p = self
            r._q = other
            return r
        return self._dispatch("mul", other, True)

    def __truediv__(self, other):
        t = type(other)
        if t is float or t is int:
            if not -_INF < other < _INF:
                _check_const(other)
            if other == 0:
                raise ZeroDivisionError("division of an uncertain value by zero")
            k = 1.0 / other
            r = _new_obj(UncertainValue)
            r._c = self._c * k
            r._a = self._a * k
            r._o = self._o
            r._op = "divc"
            r._p = self
            r._q = other
            return r
        if t is UncertainValue:
            return _div_uncertain(self, other)
        return self._dispatch("div", other, False)

    def __rtruediv__(self, other):
        t = type(other)
        if t is float or t is int or _as_operand(other) == 1:
            k = _check_const(other)
            r = _linearise_unary(self, "reciprocal")
            # k / x  ==  k * (1/x): record as one node for the sample evaluators
            out = r * k
            _set_args(out, "rdivc", self, k)
            return out
        return self._dispatch("div", other, True)

    def __neg__(self):
        return _new(-self._c, -self._a, self._o, "neg", (self,))

    def __pos__(self):
        return self

    def __pow__(self, p):
        kind = _as_operand(p)
        if kind == 1:
            p = _check_const(p, "exponent")
            if p == 1.0:
                return self
            if p == 0.0:
                return _new(1.0, _EMPTY, 0, "powc", (self, p))
            out = _linearise_unary(self, "power", p)
            return out
        if kind == 0:
            # x ** y = exp(y * log x)   (x > 0)
            return np.exp(p * np.log(self))
        return self._dispatch("pow", p, False)

    def __rpow__(self, base):
        k = _check_const(base, "base")
        if k <= 0:
            raise ValueError(f"base of a power with an uncertain exponent must be > 0, got {k}")
        return np.exp(self * math.log(k))

    def _dispatch(self, name, other, reflected):
        kind = _as_operand(other)
        if kind == 1:
            k = _check_const(other)
            ops = {"add": (UncertainValue.__add__, UncertainValue.__radd__),
                   "sub": (UncertainValue.__sub__, UncertainValue.__rsub__),
                   "mul": (UncertainValue.__mul__, UncertainValue.__rmul__),
                   "div": (UncertainValue.__truediv__, UncertainValue.__rtruediv__),
                   "pow": (UncertainValue.__pow__, None)}[name]
            return ops[1](self, k) if reflected else ops[0](self, k)
        if kind in (2, 3):
            arr = other if kind == 3 else UncertainArray(np.asarray(other, dtype=object))
            mine = UncertainArray(np.array(self, dtype=object).reshape(()))
            fn = {"add": np.add, "sub": np.subtract, "mul": np.multiply, "div": np.true_divide,
                  "pow": np.power}[name]
            return fn(arr, mine) if reflected else fn(mine, arr)
        return NotImplemented

    # -------------------------------------------------------------------- numpy protocol ----
    def __array_ufunc__(self, ufunc, method, *inputs, **kwargs):
        if method != "__call__":
            return NotImplemented
        out = kwargs.pop("out", None)
        if out is not None and not (isinstance(out, tuple) and all(o is None for o in out)):
            raise TypeError(f"np.{ufunc.__name__}: out= is not supported for uncertain values")
        if kwargs:
            kwargs.pop("casting", None)
            kwargs.pop("dtype", None)
        if any(isinstance(x, (np.ndarray, UncertainArray)) and np.ndim(x) > 0 for x in inputs):
            return UncertainArray._apply_ufunc(ufunc, inputs)
        return _scalar_ufunc(ufunc, inputs)

    def __array_function__(self, func, types, args, kwargs):
        # np.clip is by far the most frequent numpy function on a value (once per control
        # tick); this protocol is ~3x cheaper than numpy's default path to the .clip method.
        if func is _np_clip:
            if kwargs.get("out") is not None:
                raise TypeError("np.clip: out= is not supported for uncertain values")
            a = args[0] if args else kwargs.get("a")
            if a is self and len(args) >= 1:
                lo = args[1] if len(args) > 1 else kwargs.get("a_min", kwargs.get("min"))
                hi = args[2] if len(args) > 2 else kwargs.get("a_max", kwargs.get("max"))
                return _clip(self, lo, hi)
        impl = getattr(func, "_implementation", None)
        if impl is None:
            return NotImplemented
        return impl(*args, **kwargs)

    def clip(self, lo=None, hi=None, out=None, **kwargs):
        """``np.clip(x, lo, hi)`` (numpy calls this method)."""
        if out is not None:
            raise TypeError("np.clip: out= is not supported for uncertain values")
        return _clip(self, lo, hi)

    # elementwise methods numpy calls on object arrays
    def exp(self):
        return _linearise_unary(self, "exp")

    def log(self):
        return _linearise_unary(self, "log")

    def sqrt(self):
        return _linearise_unary(self, "sqrt")

    def __abs__(self):
        return _linearise_unary(self, "absolute")

    # ---------------------------------------------------------------- truthiness guards -----
    def __bool__(self):
        raise TypeError(_BOOL_MSG)

    def _cmp(self, other):
        raise TypeError("comparing uncertain values is not defined: " + _BOOL_MSG)

    __lt__ = __le__ = __gt__ = __ge__ = _cmp

    def __eq__(self, other):
        raise TypeError("'==' on an uncertain value is not defined: " + _BOOL_MSG)

    def __ne__(self, other):
        raise TypeError("'!=' on an uncertain value is not defined: " + _BOOL_MSG)

    __hash__ = object.__hash__

    def __float__(self):
        raise TypeError("an uncertain value is not a float: use uq.evaluate(x).mean() (or "
                        "x.mean()) for a number, and np.exp/np.log/... instead of math.*")

    __int__ = __index__ = __complex__ = __float__

    # ----------------------------------------------------------------- cheap statistics -----
    def cumulants(self):
        """First four cumulants (kappa_1..kappa_4) of the affine form -- exact for linear
        expressions, from the linearisation otherwise. Cost: a few dot products."""
        a = self._a
        n = a.shape[0]
        if n == 0:
            return (self._c, 0.0, 0.0, 0.0)
        o = self._o
        a2 = a * a
        var = REGISTRY.var[o:o + n]
        k2 = float(a2 @ var)
        a3 = a2 * a
        k3 = float(a3 @ REGISTRY.k3[o:o + n])
        k4 = float((a3 * a) @ REGISTRY.k4[o:o + n])
        return (self._c, k2, k3, k4)

    def mean(self):
        return self._c

    def var(self):
        a = self._a
        n = a.shape[0]
        if n == 0:
            return 0.0
        return float((a * a) @ REGISTRY.var[self._o:self._o + n])

    def std(self):
        return math.sqrt(self.var())

    def skewness(self):
        _, k2, k3, _ = self.cumulants()
        return k3 / k2 ** 1.5 if k2 > 0 else 0.0

    def kurtosis(self):
        """Pearson kurtosis (3 for a Gaussian)."""
        _, k2, _, k4 = self.cumulants()
        return 3.0 + k4 / (k2 * k2) if k2 > 0 else 3.0

    def error_estimate(self):
        """Estimated W1 error of the affine form due to nonlinear approximations."""
        a = self._a
        n = a.shape[0]
        if n == 0:
            return 0.0
        return float(np.abs(a) @ REGISTRY.err[self._o:self._o + n])

    def coefficients(self):
        """(constant, {source_id: coefficient}) of the affine form, zero terms dropped."""
        nz = np.nonzero(self._a)[0]
        return self._c, {int(self._o + i): float(self._a[i]) for i in nz}

    def __repr__(self):
        return (f"<UncertainValue mean={self._c:.6g} std={self.std():.6g} "
                f"terms={int(np.count_nonzero(self._a))} op={self._op}>")


# ------------------------------------------------------------------------------ sources -----
def new_source(spec, bandwidth=None, name=None, shape=None):
    """An independent source (see ``core.source``)."""
    if shape is not None:
        shp = (shape,) if isinstance(shape, int) else tuple(shape)
        n = int(np.prod(shp)) if shp else 1
        elems = [new_source(spec, bandwidth=bandwidth, name=name) for _ in range(n)]
        arr = np.empty(n, dtype=object)
        arr[:] = elems
        return UncertainArray(arr.reshape(shp))
    src = _sources.make_source(spec, bandwidth=bandwidth, name=name)
    sid = REGISTRY.add(src)
    if src.heavy:
        _HEAVY_IDS.append(sid)
    if src.kind not in ("norm", "uniform", "residual", "phantom"):
        _OTHER_IDS.append(sid)
    coef, o = _append_source(_EMPTY, 0, sid, src.sigma)
    return _new(src.mu, coef, o, "src", (src,))


_HEAVY_IDS: list = []    # ids of sources whose tails may be heavier than Gaussian (sorted)
_OTHER_IDS: list = []    # ids of real sources other than norm / uniform / residual (sorted)


def _involves_other(o, n):
    if not _OTHER_IDS or _OTHER_IDS[-1] < o:
        return False
    i = bisect.bisect_left(_OTHER_IDS, o)
    return i < len(_OTHER_IDS) and _OTHER_IDS[i] < o + n


def _involves_heavy(o, n):
    if not _HEAVY_IDS or _HEAVY_IDS[-1] < o:
        return False
    i = bisect.bisect_left(_HEAVY_IDS, o)
    return i < len(_HEAVY_IDS) and _HEAVY_IDS[i] < o + n


def release_sources(ids):
    """Release the sources ``ids`` (no live value uses them any more): see
    ``sources.SourceRegistry.release``. Also forgets them in the heavy / other id indexes."""
    ids = np.asarray(ids, dtype=np.int64)
    if ids.size == 0:
        return
    REGISTRY.release(ids)
    lo = int(ids.min())
    for lst in (_HEAVY_IDS, _OTHER_IDS):
        if lst and lst[-1] >= lo:
            gone = set(ids.tolist())
            lst[:] = [i for i in lst if i not in gone]


def _new_residual(sigma_r, what):
    src = _sources.ResidualSource(RESIDUAL_ERR_UNIT, what)
    return REGISTRY.add(src)


class LincombArgs:
    """First graph argument of a ``lincomb`` node (not a value): its constant and weights."""
    __slots__ = ("c", "w")

    def __init__(self, c, w):
        self.c = c
        self.w = w


def lincomb_single_sources(c, values, weights, ids, unit, consts=None):
    """``c + sum_i weights[i] * values[i]`` as ONE graph node, for values that each depend on a
    single distinct source: ``values[i]`` (a tuple) has coefficient ``unit[i]`` on source
    ``ids[i]`` and constant ``consts[i]`` (default: read from the values).

    The same exact affine form as that sum written with ``+`` and ``*`` (up to rounding of the
    constant), built in O(n) numpy instead of 2n graph nodes and coefficient vectors; the sample
    evaluators fold the sum term by term. Zero weights are dropped (weights: 1-D float array)."""
    w = np.asarray(weights, dtype=float)
    if consts is None:
        consts = np.fromiter((v._c for v in values), dtype=float, count=len(values))
    nz = np.flatnonzero(w)
    if nz.size == 0:
        return float(c)
    vals = values
    sid = np.asarray(ids, dtype=np.int64)
    unit = np.asarray(unit, dtype=float)
    if nz.size < w.size:
        vals = tuple(values[i] for i in nz.tolist())
        w, sid, unit, consts = w[nz], sid[nz], unit[nz], consts[nz]
    const = float(c) + float(w @ consts)
    lo = int(sid.min()) // BLOCK * BLOCK
    hi = int(sid.max()) // BLOCK * BLOCK + BLOCK
    coef = np.zeros(hi - lo)
    coef[sid - lo] = w * unit
    r = _new_obj(UncertainValue)
    r._c = const
    r._a = coef
    r._o = lo
    r._op = "lincomb"
    r._p = LincombArgs(float(c), w)
    r._q = vals
    return r


# --------------------------------------------------------------------------- nonlinear ------
_UNARY = {
    "exp": np.exp, "log": np.log, "sqrt": np.sqrt, "absolute": np.abs, "square": np.square,
    "reciprocal": lambda x: 1.0 / x, "log1p": np.log1p, "expm1": np.expm1, "exp2": np.exp2,
    "log2": np.log2, "log10": np.log10, "sin": np.sin, "cos": np.cos, "tan": np.tan,
    "tanh": np.tanh, "sinh": np.sinh, "cosh": np.cosh, "arctan": np.arctan, "cbrt": np.cbrt,
}
_DOMAIN_POS = {"log": True, "log2": True, "log10": True}
_DOMAIN_NONNEG = {"sqrt": True}


def unary_function(name, param=None):
    if name == "power":
        p = param
        return lambda x: np.power(x, p)
    return _UNARY[name]


def _linearise_unary(x, name, param=None):
    """Statistical linearisation of g(x) for a unary function g.

    The exact moments E[g(v)], E[g(v)(v - mu)] and E[g(v)^2] are computed by quadrature over the
    *exact* distribution of the affine form v (its source's quantile nodes for a single source,
    Gauss-Hermite-type nodes for a Gaussian form, the COS density grid otherwise). The result is
    ``E[g] + beta (v - mu) + sigma_r R`` with ``beta = Cov(g, v) / Var(v)`` and an independent
    Gaussian residual ``R`` whose variance makes Var exact. The approximation's W1 error is
    estimated by ``(1 + sqrt(2/pi)) sigma_r`` (a coupling bound). Non-finite moments (e.g. 1/x
    with mass near 0) give a result whose error estimate is infinite, so ``evaluate`` falls back
    to Monte Carlo.
    """
    fn = unary_function(name, param)
    args = (x, name) if param is None else (x, name, param)
    op = "unary"
    a = x._a
    n = a.shape[0]
    if n == 0 or not a.any():
        with np.errstate(all="ignore"):
            val = float(fn(np.float64(x._c)))
        return _new(val, _EMPTY, 0, op, args)
    from . import exact as _exact
    nodes, w = _exact.quadrature_nodes(x)
    mu = x._c
    var = x.var()
    with np.errstate(all="ignore"):
        g = fn(nodes)
    if name in _DOMAIN_POS or name in _DOMAIN_NONNEG or name in ("reciprocal", "power"):
        bad = ~np.isfinite(g)
        if np.any(bad & (w > 1e-14)):
            eg = math.nan
        else:
            g = np.where(bad, 0.0, g)
            eg = None
    else:
        eg = None
    with np.errstate(all="ignore"):
        if eg is None:
            eg = float(g @ w)
            egv = float((g * (nodes - mu)) @ w)
            eg2 = float((g * g) @ w)
        else:
            egv = eg2 = math.nan
    finite = math.isfinite(eg) and math.isfinite(egv) and math.isfinite(eg2)
    if not finite:
        # no usable linearisation: constant + phantom with infinite error -> MC fallback
        pid = REGISTRY.add(_sources.PhantomSource(math.inf, f"{name}: non-finite moments"))
        coef, o = _append_source(a * 0.0, x._o, pid, 1.0)
        return _new(eg if math.isfinite(eg) else 0.0, coef, o, op, args)
    beta = egv / var if var > 0 else 0.0
    var_g = max(eg2 - eg * eg, 0.0)
    res_var = var_g - beta * beta * var
    scale = max(abs(eg), math.sqrt(var_g), 1e-300)
    if res_var <= (1e-13 * scale) ** 2:
        return _new(eg, a * beta, x._o, op, args)
    sid = _new_residual(math.sqrt(res_var), name)
    coef, o = _append_source(a * beta, x._o, sid, math.sqrt(res_var))
    return _new(eg, coef, o, op, args)


def _mul_uncertain(x, y):
    """Product of two uncertain values: exact second-order statistical linearisation.

    With standardised independent sources (E Z = 0, E Z^2 = 1, E Z^3 = g_j, E Z^4 = 3 + k_j),
    x = cx + X, y = cy + Y, the mean, the covariance with every source and the variance of x*y
    are computed exactly:  E[xy] = cx cy + sum a_j b_j;  Cov(xy, Z_j) = cx b_j + cy a_j +
    a_j b_j g_j;  E[X^2 Y^2] = (sum a^2)(sum b^2) + 2 (sum ab)^2 + sum a^2 b^2 k_j.
    The remaining variance goes to an independent Gaussian residual source.
    """
    ax, ay = x._a, y._a
    if ax.shape[0] == 0 or not ax.any():
        out = y * x._c
        _set_args(out, "mul", x, y)
        return out
    if ay.shape[0] == 0 or not ay.any():
        out = x * y._c
        _set_args(out, "mul", x, y)
        return out
    # align
    o = min(x._o, y._o)
    e = max(x._o + ax.shape[0], y._o + ay.shape[0])
    A = np.zeros(e - o)
    B = np.zeros(e - o)
    A[x._o - o:x._o - o + ax.shape[0]] = ax
    B[y._o - o:y._o - o + ay.shape[0]] = ay
    var = REGISTRY.var[o:e]
    g3 = REGISTRY.k3[o:e]
    k4 = REGISTRY.k4[o:e]
    cx, cy = x._c, y._c
    AB = A * B * var
    sab = float(AB.sum())
    saa = float((A * A) @ var)
    sbb = float((B * B) @ var)
    mean = cx * cy + sab
    beta = cx * B + cy * A + A * B * g3
    ex2y = float((A * A * B) @ g3)
    exy2 = float((A * B * B) @ g3)
    ex2y2 = saa * sbb + 2 * sab * sab + float((AB * A * B) @ k4)
    second = (cx * cy) ** 2 + cx * cx * sbb + cy * cy * saa + ex2y2 + 4 * cx * cy * sab \
        + 2 * cx * exy2 + 2 * cy * ex2y
    var_xy = max(second - mean * mean, 0.0)
    lin_var = float((beta * beta) @ var)
    res_var = var_xy - lin_var
    scale = max(abs(mean), math.sqrt(var_xy), 1e-300)
    if res_var <= (1e-13 * scale) ** 2:
        return _new(mean, beta, o, "mul", (x, y))
    sid = _new_residual(math.sqrt(res_var), "product")
    coef, o2 = _append_source(beta, o, sid, math.sqrt(res_var))
    return _new(mean, coef, o2, "mul", (x, y))


def _div_uncertain(x, y):
    """x / y = x * (1/y): reciprocal linearised (see _linearise_unary), then the product."""
    ay = y._a
    if ay.shape[0] == 0 or not ay.any():
        if y._c == 0:
            raise ZeroDivisionError("division by an uncertain value that is exactly 0")
        out = x * (1.0 / y._c)
        _set_args(out, "div", x, y)
        return out
    r = _linearise_unary(y, "reciprocal")
    out = _mul_uncertain(x, r) if type(x) is UncertainValue else r * x
    _set_args(out, "div", x, y)
    return out


def _gauss_excess(z):
    """E[(Z - z)+] for a standard normal Z."""
    if z > 38:
        return 0.0
    return math.exp(-0.5 * z * z) / 2.5066282746310002 - z * 0.5 * math.erfc(z / 1.4142135623730951)


def _h_excess(z):
    """H(z) = integral_z^inf E[(Z - u)+] du = ((1 + z^2) Phi(-z) - z phi(z)) / 2."""
    if z > 38:
        return 0.0
    return 0.5 * ((1 + z * z) * 0.5 * math.erfc(z / 1.4142135623730951)
                  - z * math.exp(-0.5 * z * z) / 2.5066282746310002)


def _uniform_gauss_excess(a, o, n, var, tl, th):
    """Expected excess E[(v - mu - th)+] + E[(mu - tl - v)+] approximating v - mu as its largest
    uniform term (exact, half-width R) plus a Gaussian with the remaining variance: closed form
    (s^2 / 2R) [H((t - R)/s) - H((t + R)/s)]. Tails of forms dominated by a few uniform terms
    are far lighter than the Gaussian approximation of equal variance says."""
    au = np.abs(a) * REGISTRY.unif[o:o + n]
    i = int(np.argmax(au))
    a1 = float(au[i])
    if a1 <= 0.0:
        return math.inf
    R = 1.7320508075688772 * a1
    s2 = var - a1 * a1
    out = 0.0
    for t in (tl, th):
        if not math.isfinite(t):
            continue
        if s2 <= 1e-24 * var:
            out += max(R - t, 0.0) ** 2 / (4 * R)
        else:
            s = math.sqrt(s2)
            out += s2 / (2 * R) * (_h_excess((t - R) / s) - _h_excess((t + R) / s))
    return out


#: Closed-form clip moments for forms made of Gaussian and uniform sources only: the ``m`` largest
#: uniform terms (at most CLIP_EXACT_UNIFORMS) are integrated exactly and the rest is replaced by a
#: Gaussian of the same variance. Accepted when the leading Edgeworth estimate of that
#: replacement's effect on the tail moments, ``|kappa_4(rest)| / (48 R_1 s_rest^2)`` (``R_1`` the
#: largest uniform half-width, which bounds the smoothed tail function's curvature by 1/(2 R_1)),
#: is below CLIP_CLOSED_REL * std(v); otherwise quadrature over the exact COS distribution is
#: used. The error carried by the clip (3x, for mean, slope and residual std) is the leading
#: Edgeworth correction at the actual bounds, ``|kappa_4(rest)| / 24 * |d^4/dt^4 E(D - t)_+|``
#: (``_edgeworth``): an estimate, not a rigorous bound (Goldstein's W1 bound sum E|X|^3 / s^2 would
#: be ~100x larger for the paper's loop).
CLIP_EXACT_UNIFORMS = 3
CLIP_CLOSED_REL = 1e-3
_SQRT2PI = 2.5066282746310002
_SQRT3 = 1.7320508075688772
_E3_UNIF = 3.0 * _SQRT3 / 4.0        # E|a U|^3 / |a|^3 for a standardised uniform U
_ERFC = math.erfc
_EXP = math.exp


def _psi(z, nmax):
    """[E (Z - z)_+^n for n = 0..nmax], Z standard normal (recurrence from Stein's identity)."""
    q = 0.5 * _ERFC(z * 0.7071067811865476)
    ph = _EXP(-0.5 * z * z) / _SQRT2PI if z * z < 1400.0 else 0.0
    out = [q, ph - z * q]
    for n in range(2, nmax + 1):
        out.append((n - 1) * out[n - 2] - z * out[n - 1])
    return out


#: Memo of tail moments and Edgeworth terms: the clips of one value (the PID's clamp and the two
#: sides of its anti-windup excess) need the same few tails; cleared when it grows past 64 keys.
_TAIL_MEMO: dict = {}


def _tail_moments(t, s, R):
    """(P(D > t), E(D - t)_+, E(D - t)_+^2) for D = sum_i R_i U_i + s Z (U_i uniform on [-1, 1]).

    Memoised. For t < 0 (the tail holding most of the mass) from the memo of -t when present,
    by the symmetry of D: (D - t)_+ = (D - t) + (t - D)_+ and t - D ~ D + t."""
    key = (t, s, R)
    memo = _TAIL_MEMO
    hit = memo.get(key)
    if hit is not None:
        return hit
    if len(memo) >= 64:
        memo.clear()
    mirror = memo.get((-t, s, R)) if t < 0.0 and (s > 0.0 or R) else None
    if mirror is not None:
        p, e1, e2 = mirror
        var_d = s * s + sum(r * r for r in R) / 3.0
        out = (1.0 - p, e1 - t, max(var_d + t * t - e2, 0.0))
    else:
        out = _tail_moments_direct(t, s, R)
    memo[key] = out
    return out


def _tail_moments_direct(t, s, R):
    """_tail_moments computed: each uniform is a central difference of the next-order Gaussian
    partial moment."""
    m = len(R)
    if m == 0:
        if s <= 0.0:
            return (1.0 if t < 0 else 0.0, max(-t, 0.0), max(-t, 0.0) ** 2)
        p = _psi(t / s, 2)
        return p[0], s * p[1], s * s * p[2]
    # sum over the 2^m corners: sign * Psi_{k+m}(t + sum eps_i R_i) / prod(2 R_i)
    acc = [0.0, 0.0, 0.0]
    fact = (1.0, 1.0, 2.0, 6.0, 24.0, 120.0)
    den = 1.0
    for r in R:
        den *= 2.0 * r
    for mask in range(1 << m):
        shift = t
        sign = 1.0
        for i in range(m):
            if mask >> i & 1:
                shift += R[i]
                sign = -sign
            else:
                shift -= R[i]
        if s > 0.0:
            p = _psi(shift / s, m + 2)
            for k in range(3):
                n = k + m
                acc[k] += sign * s ** n * p[n] / fact[n]
        else:
            y = max(-shift, 0.0)
            for k in range(3):
                n = k + m
                acc[k] += sign * y ** n / fact[n]
    return acc[0] / den, acc[1] / den, 2.0 * acc[2] / den


def _edgeworth(t, s, R, k4):
    """|kappa_4 / 24 * d^4/dt^4 E(D - t)_+|: the leading Edgeworth correction to the excess when the
    non-exact part of D (fourth cumulant -k4) is replaced by a Gaussian of std s. Even in t (D is
    symmetric), memoised."""
    t = abs(t)
    key = ("edgeworth", t, s, R, k4)
    hit = _TAIL_MEMO.get(key)
    if hit is None:
        if len(_TAIL_MEMO) >= 64:
            _TAIL_MEMO.clear()
        hit = _TAIL_MEMO[key] = _edgeworth_direct(t, s, R, k4)
    return hit


def _edgeworth_direct(t, s, R, k4):
    m = len(R)
    if s <= 0.0 or m == 0:
        return 0.0
    den = 1.0
    for r in R:
        den *= 2.0 * r
    acc = 0.0
    for mask in range(1 << m):
        shift = t
        sign = 1.0
        for i in range(m):
            if mask >> i & 1:
                shift += R[i]
                sign = -sign
            else:
                shift -= R[i]
        z = shift / s
        if m == 3:
            g = 0.5 * _ERFC(z * 0.7071067811865476)
        else:
            ph = _EXP(-0.5 * z * z) / _SQRT2PI if z * z < 1400.0 else 0.0
            g = ph / s if m == 2 else z * ph / (s * s)
        acc += sign * g
    return k4 / 24.0 * abs(acc / den)


_CLIP_CACHE = [None, 0, None]   # last (coefficient array, offset, form statistics)


def _form_stats(a, o, n):
    """(var, uniform half-widths kept exactly, Gaussian rest std, W1 bound) of a form of Gaussian
    and uniform sources, or None when the closed form does not apply / is not accurate enough."""
    c = _CLIP_CACHE
    if c[0] is a and c[1] == o:
        return c[2]
    reg = REGISTRY
    a2 = a * a
    var = float(a2 @ reg.var[o:o + n])
    if _involves_other(o, n):
        st = (var, None, 0.0, _INF, 0.0)
    else:
        au2 = a2 * reg.unif[o:o + n]
        vu = float(au2.sum())
        if vu <= 0.0:
            st = (var, (), math.sqrt(var), 0.0, 0.0)
        else:
            k = CLIP_EXACT_UNIFORMS
            t2 = np.sort(au2)[:-k - 1:-1]     # the k largest, descending (a full sort of ~1e3
            t2 = t2[t2 > 0.0].tolist()         # floats is ~10x faster than argpartition)
            s4 = 1.2 * float(au2 @ au2)        # |kappa_4| of all uniform terms
            target = CLIP_CLOSED_REL * math.sqrt(var)
            R1 = _SQRT3 * math.sqrt(t2[0])
            st = (var, None, 0.0, _INF, 0.0)
            for m in range(1, len(t2) + 1):     # fewest exact terms meeting the target
                ex = t2[:m]
                rest2 = max(var - sum(ex), 0.0)
                k4 = max(s4 - 1.2 * sum(v * v for v in ex), 0.0)
                if k4 <= 1e-15 * s4:
                    bound = 0.0
                else:   # leading Edgeworth term: |kappa_4(rest)| sup|h''''| / 24
                    bound = k4 / (48.0 * R1 * rest2) if rest2 > 0.0 else _INF
                if bound <= target or m == len(t2):
                    R = tuple(_SQRT3 * math.sqrt(v) for v in ex)
                    st = (var, R, math.sqrt(rest2), bound, k4)
                    break
    c[0], c[1], c[2] = a, o, st
    return st


def _clip(x, lo, hi):
    """np.clip of an uncertain value.

    * ``evaluate`` of the clipped value (or of a scalar affine map of it) gives its exact
      distribution: the affine form's continuous part between the bounds plus the masses
      F(lo) at lo and 1 - F(hi) at hi.
    * For further propagation the clip is statistically linearised. Fast path: when the
      expected excess E|clip(v) - v| is below ``CLIP_SKIP_REL * std(v)`` the clip is the
      identity plus a zero-variance *phantom* source that carries that excess as its error (and
      when E|clip(v) - bound| is that small, the constant bound plus such a phantom). Otherwise
      alpha, beta and the residual variance are the exact mean, covariance and variance: in
      closed form for Gaussian forms; for Gaussian + uniform forms with the largest uniform terms
      exact and the rest Gaussian (``CLIP_CLOSED_REL``; its W1 bound joins the residual's error);
      otherwise by quadrature over the exact distribution of v, as for smooth unary functions.
      Excess estimates for forms with other (e.g. heavy-tailed) sources come from the exact
      distribution.
    """
    if type(x) is not UncertainValue:
        raise TypeError("clip: expected an uncertain value")
    if type(lo) is float and -_INF < lo < _INF:
        lo_f = lo
    else:
        lo_f = -_INF if lo is None else _check_const(lo, "clip lower bound")
    if type(hi) is float and -_INF < hi < _INF:
        hi_f = hi
    else:
        hi_f = _INF if hi is None else _check_const(hi, "clip upper bound")
    if lo_f > hi_f:
        raise ValueError(f"clip: lower bound {lo_f} is above upper bound {hi_f}")
    args = (x, lo_f, hi_f)
    a = x._a
    n = a.shape[0]
    c = x._c
    if n == 0:
        return _new(min(max(c, lo_f), hi_f), _EMPTY, 0, "clip", args)
    o = x._o
    var, R, s_rest, bound, k4_rest = _form_stats(a, o, n)
    if var <= 0.0:
        val = min(max(c, lo_f), hi_f)
        return _new(val, a * (1.0 if lo_f < c < hi_f else 0.0), o, "clip", args)
    sd = math.sqrt(var)
    if R is not None and bound <= CLIP_CLOSED_REL * sd:
        tl = lo_f - c
        th = hi_f - c
        # upper excess U = (D - th)+, lower L = (tl - D)+ (D = v - c is symmetric)
        pu, eu, eu2 = _tail_moments(th, s_rest, R) if th < _INF else (0.0, 0.0, 0.0)
        pl, el, el2 = _tail_moments(-tl, s_rest, R) if tl > -_INF else (0.0, 0.0, 0.0)
        skip = CLIP_SKIP_REL * sd
        if k4_rest > 0.0:   # error estimate of the Gaussian replacement at these bounds
            bound = (_edgeworth(th, s_rest, R, k4_rest) if th < _INF else 0.0) + \
                (_edgeworth(-tl, s_rest, R, k4_rest) if tl > -_INF else 0.0)
        if el + eu <= skip:
            pid = REGISTRY.add_phantom(el + eu + bound)
            if pid < o + n:
                r = a.copy()
                r[pid - o] = 1.0
            else:
                r, o = _append_source(a, o, pid, 1.0)
            return _new(c, r, o, "clip", args)
        # all mass beyond one bound: the constant bound (|clip(v) - lo| <= (v - lo)+ and
        # |clip(v) - hi| <= (hi - v)+)
        for bnd, t_mirror in ((lo_f, tl), (hi_f, -th)):
            if -_INF < bnd < _INF:
                other = _tail_moments(t_mirror, s_rest, R)[1]
                if other <= skip:
                    pid = REGISTRY.add_phantom(other + bound)
                    r, o2 = _append_source(_EMPTY, 0, pid, 1.0)
                    return _new(bnd, r, o2, "clip", args)
        mu_ = eu2 + th * eu if th < _INF else 0.0            # E[D U]
        ml_ = -(el2 - tl * el) if tl > -_INF else 0.0         # E[D L]
        eg = c + el - eu
        beta = 1.0 + (ml_ - mu_) / var
        res_var = el2 + eu2 - (el - eu) ** 2 - (ml_ - mu_) ** 2 / var
        var_g = beta * beta * var + max(res_var, 0.0)
        if res_var <= (1e-13 * max(abs(eg), math.sqrt(var_g), 1e-300)) ** 2 and bound == 0.0:
            return _new(eg, a * beta, o, "clip", args)
        sr = math.sqrt(max(res_var, 0.0))
        if sr <= 0.0:
            pid = REGISTRY.add_phantom(3.0 * bound)
            coef, o2 = _append_source(a * beta, o, pid, 1.0)
            return _new(eg, coef, o2, "clip", args)
        # moment errors of the Gaussian replacement: |d alpha| + |d beta| sd + |d sigma| ~ bound
        src = _sources.ResidualSource(RESIDUAL_ERR_UNIT + 3.0 * bound / sr, "clip")
        sid = REGISTRY.add(src)
        coef, o2 = _append_source(a * beta, o, sid, sr)
        return _new(eg, coef, o2, "clip", args)
    heavy = _involves_heavy(o, n)
    if not heavy:
        zl = (c - lo_f) / sd
        zh = (hi_f - c) / sd
        excess = _gauss_excess(zl) + _gauss_excess(zh)
        if excess > CLIP_SKIP_REL:
            excess = _uniform_gauss_excess(a, o, n, var, c - lo_f, hi_f - c) / sd
        if excess <= CLIP_SKIP_REL:
            pid = REGISTRY.add_phantom(excess * sd)
            if pid < o + n:
                r = a.copy()
                r[pid - o] = 1.0
            else:
                r, o = _append_source(a, o, pid, 1.0)
            return _new(c, r, o, "clip", args)
    from . import exact as _exact
    nodes, w = _exact.quadrature_nodes(x)
    excess_exact = float(((np.maximum(lo_f - nodes, 0.0) + np.maximum(nodes - hi_f, 0.0))) @ w)
    if excess_exact <= CLIP_SKIP_REL * sd:
        pid = REGISTRY.add_phantom(excess_exact)
        coef, o2 = _append_source(a, o, pid, 1.0)
        return _new(c, coef, o2, "clip", args)
    g = np.clip(nodes, lo_f, hi_f)
    eg = float(g @ w)
    egv = float((g * (nodes - c)) @ w)
    eg2 = float((g * g) @ w)
    beta = egv / var
    var_g = max(eg2 - eg * eg, 0.0)
    res_var = var_g - beta * beta * var
    if res_var <= (1e-13 * max(abs(eg), math.sqrt(var_g), 1e-300)) ** 2:
        return _new(eg, a * beta, o, "clip", args)
    sid = _new_residual(math.sqrt(res_var), "clip")
    coef, o2 = _append_source(a * beta, o, sid, math.sqrt(res_var))
    return _new(eg, coef, o2, "clip", args)


def _maximum(x, y):
    kx, ky = _as_operand(x), _as_operand(y)
    if kx == 0 and ky == 0:
        return y + _clip(x - y, 0.0, None)
    if kx == 0:
        return _clip(x, y, None)
    return _clip(y, x, None)


def _minimum(x, y):
    kx, ky = _as_operand(x), _as_operand(y)
    if kx == 0 and ky == 0:
        return y + _clip(x - y, None, 0.0)
    if kx == 0:
        return _clip(x, None, y)
    return _clip(y, None, x)


_BINARY = {
    "add": lambda x, y: x + y, "subtract": lambda x, y: x - y, "multiply": lambda x, y: x * y,
    "true_divide": lambda x, y: x / y, "divide": lambda x, y: x / y,
    "power": lambda x, y: x ** y, "maximum": _maximum, "minimum": _minimum,
    "fmax": _maximum, "fmin": _minimum,
}


def _scalar_ufunc(ufunc, inputs):
    name = ufunc.__name__
    if name == "clip" and len(inputs) == 3:
        x, lo, hi = inputs
        if type(x) is not UncertainValue:
            raise TypeError("np.clip with uncertain bounds is not supported; clip an uncertain "
                            "value between constant bounds")
        lo = None if lo is None else lo
        return _clip(x, lo, hi)
    if len(inputs) == 1:
        x = inputs[0]
        if name == "negative":
            return -x
        if name == "positive":
            return x
        if name in _UNARY:
            return _linearise_unary(x, name)
        raise TypeError(f"np.{name} is not supported on uncertain values")
    if len(inputs) == 2:
        x, y = inputs
        if name in _BINARY:
            if name in ("maximum", "minimum", "fmax", "fmin"):
                return _BINARY[name](x, y)
            # numpy scalars -> floats so that the fast paths apply
            if not isinstance(x, UncertainValue):
                x = _check_const(x)
            if not isinstance(y, UncertainValue):
                y = _check_const(y)
            return _BINARY[name](x, y)
        raise TypeError(f"np.{name} is not supported on uncertain values")
    raise TypeError(f"np.{name} is not supported on uncertain values")


# ------------------------------------------------------------------------------ arrays ------
class UncertainArray:
    """A numpy-shaped array of uncertain values (an object ndarray of :class:`UncertainValue`
    and plain floats). Supports shape, indexing, iteration, ``+ - * / **`` and ufuncs
    (elementwise, broadcasting) and ``@`` with constant matrices (both sides)."""
    __array_priority__ = 1001

    def __init__(self, data):
        arr = np.asarray(data, dtype=object) if not isinstance(data, np.ndarray) else data
        if arr.dtype != object:
            arr = arr.astype(object)
        self._data = arr

    @property
    def shape(self):
        return self._data.shape

    @property
    def ndim(self):
        return self._data.ndim

    @property
    def size(self):
        return self._data.size

    def __len__(self):
        return len(self._data)

    def __iter__(self):
        for i in range(len(self._data)):
            yield self[i]

    def __getitem__(self, idx):
        r = self._data[idx]
        if isinstance(r, np.ndarray):
            return UncertainArray(r)
        return r

    def tolist(self):
        return self._data.tolist()

    def as_object_array(self):
        return self._data

    def reshape(self, *shape):
        return UncertainArray(self._data.reshape(*shape))

    @property
    def T(self):
        return UncertainArray(self._data.T)

    def sum(self, axis=None):
        r = self._data.sum(axis=axis)
        return UncertainArray(r) if isinstance(r, np.ndarray) else r

    def mean(self, axis=None):
        """Mean of the elements (an uncertain value), NOT a statistic: use uq.evaluate."""
        r = self.sum(axis=axis)
        n = self._data.size if axis is None else self._data.shape[axis]
        return r / n

    @staticmethod
    def _unwrap(x):
        if isinstance(x, UncertainArray):
            return x._data
        if isinstance(x, UncertainValue):
            a = np.empty((), dtype=object)
            a[()] = x
            return a
        return x

    @staticmethod
    def _apply_ufunc(ufunc, inputs):
        name = ufunc.__name__
        if name == "matmul":
            x, y = (UncertainArray._unwrap(v) for v in inputs)
            x = np.asarray(x)
            y = np.asarray(y)
            for v in (x, y):
                if v.dtype != object and not np.all(np.isfinite(v)):
                    raise ValueError("matmul: constant matrix must be finite")
            r = _obj_matmul(x, y)
            return UncertainArray(r) if isinstance(r, np.ndarray) and r.ndim else (
                r[()] if isinstance(r, np.ndarray) else r)
        arrs = [np.asarray(UncertainArray._unwrap(v), dtype=object) if isinstance(
            v, (UncertainArray, UncertainValue, np.ndarray)) else v for v in inputs]
        shapes = [np.shape(v) for v in arrs]
        shape = np.broadcast_shapes(*shapes)
        bs = [np.broadcast_to(np.asarray(v, dtype=object), shape) for v in arrs]
        out = np.empty(shape, dtype=object)
        for idx in np.ndindex(*shape):
            elems = [b[idx] for b in bs]
            if any(isinstance(e, UncertainValue) for e in elems):
                out[idx] = _scalar_ufunc(ufunc, elems)
            else:
                out[idx] = ufunc(*[float(e) if e is not None else None for e in elems])
        return UncertainArray(out)

    def __array_ufunc__(self, ufunc, method, *inputs, **kwargs):
        if method != "__call__":
            return NotImplemented
        out = kwargs.pop("out", None)
        if out is not None and not (isinstance(out, tuple) and all(o is None for o in out)):
            raise TypeError(f"np.{ufunc.__name__}: out= is not supported for uncertain values")
        return UncertainArray._apply_ufunc(ufunc, inputs)

    def clip(self, lo=None, hi=None, out=None, **kwargs):
        if out is not None:
            raise TypeError("np.clip: out= is not supported for uncertain values")
        lo_a = np.broadcast_to(np.asarray(lo if lo is not None else -np.inf, dtype=float),
                               self.shape)
        hi_a = np.broadcast_to(np.asarray(hi if hi is not None else np.inf, dtype=float),
                               self.shape)
        out_arr = np.empty(self.shape, dtype=object)
        for idx in np.ndindex(*self.shape):
            e = self._data[idx]
            lo_v = None if not np.isfinite(lo_a[idx]) else float(lo_a[idx])
            hi_v = None if not np.isfinite(hi_a[idx]) else float(hi_a[idx])
            if isinstance(e, UncertainValue):
                out_arr[idx] = _clip(e, lo_v, hi_v)
            else:
                out_arr[idx] = float(np.clip(e, lo_a[idx], hi_a[idx]))
        return UncertainArray(out_arr)

    def _bin(self, other, ufunc, reflected=False):
        return ufunc(other, self) if reflected else ufunc(self, other)

    def __add__(self, o): return UncertainArray._apply_ufunc(np.add, (self, o))
    def __radd__(self, o): return UncertainArray._apply_ufunc(np.add, (o, self))
    def __sub__(self, o): return UncertainArray._apply_ufunc(np.subtract, (self, o))
    def __rsub__(self, o): return UncertainArray._apply_ufunc(np.subtract, (o, self))
    def __mul__(self, o): return UncertainArray._apply_ufunc(np.multiply, (self, o))
    def __rmul__(self, o): return UncertainArray._apply_ufunc(np.multiply, (o, self))
    def __truediv__(self, o): return UncertainArray._apply_ufunc(np.true_divide, (self, o))
    def __rtruediv__(self, o): return UncertainArray._apply_ufunc(np.true_divide, (o, self))
    def __pow__(self, o): return UncertainArray._apply_ufunc(np.power, (self, o))
    def __neg__(self): return UncertainArray._apply_ufunc(np.negative, (self,))
    def __pos__(self): return self
    def __matmul__(self, o): return UncertainArray._apply_ufunc(np.matmul, (self, o))
    def __rmatmul__(self, o): return UncertainArray._apply_ufunc(np.matmul, (o, self))

    def __bool__(self):
        raise TypeError(_BOOL_MSG)

    def _cmp(self, other):
        raise TypeError("comparing uncertain values is not defined: " + _BOOL_MSG)

    __lt__ = __le__ = __gt__ = __ge__ = __eq__ = __ne__ = _cmp
    __hash__ = object.__hash__

    def means(self):
        return np.vectorize(lambda e: e.mean() if isinstance(e, UncertainValue) else float(e),
                            otypes=[float])(self._data)

    def stds(self):
        return np.vectorize(lambda e: e.std() if isinstance(e, UncertainValue) else 0.0,
                            otypes=[float])(self._data)

    def cov(self):
        """Covariance matrix of a 1-D array of uncertain values (exact for the affine forms)."""
        flat = self._data.reshape(-1)
        vals = [e for e in flat]
        n = len(vals)
        los = [e._o for e in vals if isinstance(e, UncertainValue) and e._a.shape[0]]
        if not los:
            return np.zeros((n, n))
        o = min(los)
        e_ = max(e._o + e._a.shape[0] for e in vals if isinstance(e, UncertainValue)
                 and e._a.shape[0])
        M = np.zeros((n, e_ - o))
        for i, v in enumerate(vals):
            if isinstance(v, UncertainValue) and v._a.shape[0]:
                M[i, v._o - o:v._o - o + v._a.shape[0]] = v._a
        return (M * REGISTRY.var[o:e_]) @ M.T

    def __repr__(self):
        return f"<UncertainArray shape={self.shape}>"


def _obj_matmul(x, y):
    """Matrix product where one side holds uncertain values: sums of scalar products."""
    x = np.asarray(x, dtype=object)
    y = np.asarray(y, dtype=object)
    vec_x = x.ndim == 1
    vec_y = y.ndim == 1
    X = x.reshape(1, -1) if vec_x else x
    Y = y.reshape(-1, 1) if vec_y else y
    if X.ndim != 2 or Y.ndim != 2 or X.shape[1] != Y.shape[0]:
        raise ValueError(f"matmul: shapes {x.shape} and {y.shape} are not aligned")
    out = np.empty((X.shape[0], Y.shape[1]), dtype=object)
    for i in range(X.shape[0]):
        for j in range(Y.shape[1]):
            acc = 0.0
            first = True
            for k in range(X.shape[1]):
                xi, yk = X[i, k], Y[k, j]
                if not isinstance(xi, UncertainValue):
                    xi = float(xi)
                    if xi == 0.0:
                        continue
                if not isinstance(yk, UncertainValue):
                    yk = float(yk)
                    if yk == 0.0:
                        continue
                term = xi * yk
                acc = term if first else acc + term
                first = False
            out[i, j] = acc
    if vec_x and vec_y:
        return out[0, 0]
    if vec_x:
        return out[0]
    if vec_y:
        return out[:, 0]
    return out
