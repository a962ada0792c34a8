"""numpy ufuncs on scalar uncertain values: name -> the value operation (linear arithmetic,
statistical linearisation in ``linearise``, clip in ``clip``)."""
from __future__ import annotations

from .clip import _clip
from .graph import UNARY as _UNARY
from .linearise import _linearise_unary
from .value import UncertainValue, _as_operand, _check_const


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
