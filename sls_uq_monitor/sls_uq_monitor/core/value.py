"""Uncertain values: eager affine forms over independent sources plus a recorded expression graph.

An :class:`UncertainValue` ``v`` carries

* its affine form ``v = c + sum_j a_j Z_j`` over the standardised sources ``Z_j`` of the registry
  (``sources.REGISTRY``), stored as a float ``_c``, a dense coefficient vector ``_a`` and the id
  ``_o`` of the source ``_a[0]`` belongs to (``_a[i]`` multiplies source ``_o + i``; the vector
  algebra is in ``forms``). Coefficient arrays are never mutated, so values can share them;
* the operation that produced it (``_op``, ``_args``): the expression graph that the ``mc`` and
  ``ttr`` evaluators replay with samples / Dirac mixtures (op table in ``graph``).

Linear operations (``+ - * /`` with constants, ``+ -`` between uncertain values) act exactly on
the affine form, so ``x - x`` is exactly 0 and all covariances are right; they are written out
inline here on purpose (the hot path of every control tick). Nonlinear operations are
*statistically linearised* (``linearise``: unary functions, products, quotients; ``clip``: clip,
maximum, minimum); numpy ufuncs are dispatched by ``ufuncs``; arrays of values are ``arrays``.
Outside the core, a value's form is read with :meth:`UncertainValue.form` and
:meth:`UncertainValue.source_ids`; values are built by ``new_source``,
``lincomb_single_sources`` and ``merge``.
"""
from __future__ import annotations

import math
import numbers

import numpy as np

from .forms import BLOCK as _BLOCK
from .forms import _EMPTY, _append_source, lin_comb, add_source
from .result import kernels
from .sources import KIND_CODES, REGISTRY, make_source

_DERIVED_KIND = KIND_CODES["derived"]

_np_clip = np.clip
_new_obj = object.__new__
_INF = math.inf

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
        raise TypeError(f"unsupported operand type {type(k).__name__} for an uncertain value") from None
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


def from_form(c, a, o, op, args):
    """A value with the affine form ``c + sum_i a[i] Z_(o + i)`` (``a``: a float array that is
    never modified afterwards) recorded as graph node ``op`` with arguments ``args`` -- for
    evaluators that compute forms themselves (the traced replay of a loop)."""
    return _new(float(c), a, int(o), op, tuple(args))


def _set_args(r, op, *args):
    r._op = op
    r._p = args[0]
    n = len(args)
    r._q = _NOARG if n == 1 else (args[1] if n == 2 else args[1:])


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


def reject_out(ufunc, kwargs) -> None:
    """Drop an empty ``out=`` from a ufunc call's keywords; TypeError for a real one (results are
    new values, never written into arrays)."""
    out = kwargs.pop("out", None)
    if out is not None and not (isinstance(out, tuple) and all(o is None for o in out)):
        raise TypeError(f"np.{ufunc.__name__}: out= is not supported for uncertain values")


class UncertainValue:
    """A scalar uncertain value (see the module docstring).

    Cheap statistics of the (possibly linearised) affine form, without any distribution
    computation: :meth:`mean`, :meth:`var`, :meth:`std`, :meth:`skewness`, :meth:`kurtosis`,
    :meth:`cumulants`. For the full distribution use ``uq.evaluate(value, method=...)``.
    """
    # _p, _q: the graph arguments (one UncertainValue or constant each; _q is _NOARG for unary
    # nodes and a tuple of the remaining arguments for nodes with more than two). Storing them
    # in slots instead of a tuple halves the garbage-collector-tracked allocations per op.
    # _lease: the ``forms.SourceLease`` of the analysis that made the value (only on the values
    # an analysis hands out; a value built from them reaches it through its graph arguments).
    __slots__ = ("_c", "_a", "_o", "_op", "_p", "_q", "_lease", "__weakref__")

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
            a, o = lin_comb(a1, self._o, 1.0, a2, other._o, 1.0)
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
            a, o = lin_comb(a1, self._o, 1.0, a2, other._o, -1.0)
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
        reject_out(ufunc, kwargs)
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
        if (REGISTRY.kind[o:o + n] == _DERIVED_KIND).any():   # (a source and its derived terms: not a sum)
            from .affine_law import derived_cross_cumulants
            d3, d4 = derived_cross_cumulants(o + np.arange(n), a)
            k3, k4 = k3 + d3, k4 + d4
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
        # only the sources the form uses: a zero coefficient on a source with an infinite error unit
        # (a log of a value reaching 0, say) must not turn every later estimate into 0 * inf = NaN
        # (selected in one compiled pass; the dot stays numpy's)
        x, y = kernels().used_abs(np.ascontiguousarray(a, dtype=float), REGISTRY.err[self._o:self._o + n])
        return float(x @ y)

    def form(self):
        """The affine form ``c + sum_i a[i] Z_(o + i)`` as ``(c, a, o)`` (public read access;
        ``a`` is shared between values: never modify it). Per-source data (var, k3, k4, err,
        kind, ...) are the columns of ``sources.REGISTRY`` indexed by id."""
        return self._c, self._a, self._o

    def source_ids(self):
        """Ids of the sources the form has a non-zero coefficient on (ascending)."""
        return self._o + np.flatnonzero(self._a)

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
    src = make_source(spec, bandwidth=bandwidth, name=name)
    sid = add_source(src)
    coef, o = _append_source(_EMPTY, 0, sid, src.sigma)
    return _new(src.mu, coef, o, "src", (src,))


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
    lo = int(sid.min()) // _BLOCK * _BLOCK
    hi = int(sid.max()) // _BLOCK * _BLOCK + _BLOCK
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


# The operations the value type dispatches to live in their own modules; they import this one,
# so they are bound here, after the class exists.
from .arrays import UncertainArray  # noqa: E402
from .clip import _clip  # noqa: E402
from .linearise import _div_uncertain, _linearise_unary, _mul_uncertain  # noqa: E402
from .ufuncs import _scalar_ufunc  # noqa: E402
