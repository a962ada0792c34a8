"""Arrays of uncertain values: :class:`UncertainArray` (shapes, indexing, broadcasting
ufuncs, ``@`` with constant matrices, the covariance matrix of the affine forms)."""
from __future__ import annotations

import numpy as np

from .clip import _clip
from .sources import REGISTRY
from .ufuncs import _scalar_ufunc
from .value import _BOOL_MSG, UncertainValue, reject_out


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
        reject_out(ufunc, kwargs)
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
