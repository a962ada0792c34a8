"""All pixels of the MLX90640 conversion by the exact method at once: a vectorised evaluator.

The per-pixel path (``mlx90640_pixels.pixel_temperatures`` on the core's uncertain values, then
``uq.evaluate`` per pixel) spends its time in the exact method's statistical linearisations: each
nonlinear step of a pixel (``** 0.25``, a reciprocal, a product, the range clips) computes the
exact law of that pixel's affine form (COS inversion, ``core.affine_law``) to integrate over it,
and the final law is one more COS inversion -- ~6 COS inversions per pixel, each a few hundred us
of Python and small numpy calls.

Here the conversion (``sls_thermal_plant.mlx90640._to_core``: the same code, ONE model) runs once
on :class:`Forms`: an array of affine forms, one row per pixel, over columns that are sources --
a pixel's own (its word's quantisation, the residual of each of its nonlinear steps: one column
for all pixels, a different source in every row) or shared (emissivity, reflected temperature,
auxiliary words and what the frame-level quantities the core computes from them, e.g. the
residual of 1/emissivity). Every nonlinear step is linearised for all rows at once with the
core's rules: the product's exact second-order moments (``core.linearise._mul_uncertain``), the
clip's closed form for Gaussian + uniform forms (``traced_batch.form_stats`` / ``clip_closed``, the
core's closed branch vectorised; when every row's tails underflow, the kept value or the bound
directly), and the unary functions' statistical linearisation (``_linearise_unary``: E g, Cov(g, v)
/ Var v and the residual variance) by a quadrature over the exact law of each row's form:

* ``rule="core"``: the core's own nodes -- the source's nodes for one source, Gauss-Hermite-type
  nodes for a Gaussian form, otherwise the COS density grid (>= 4097 points) with the same
  interval, number of terms, trim and grid as ``affine_law._cos`` / ``CosDist._quad``;
* ``rule="gauss"`` (default): where the core's COS series of the form converges by 512 terms (its
  characteristic-function bound meets the target there: a smooth density), a tensor-product rule
  instead -- Gauss-Legendre per uniform term (at most 3), Gauss-Hermite for the Gaussian rest,
  6 x 6 x 4 nodes; the conversion's steps are analytic on each form's narrow range, so it gives
  E g to rounding and Var g, Cov(g, v) to ~1e-11, the core's grid those to ~1e-9 (tests); fewer
  nodes per term where a bound (:func:`_fewest_nodes`) keeps the moments within 1e-11 std of the
  6 x 6 x 4 rule's (the CLI's conditioned case: 5 x 5 x 3 for ``** 0.25``, 3 x 3 x 2 for the
  reciprocals; batch with / without: <= 3e-13 relative). Elsewhere
  (e.g. quantisation alone: a uniform plus tiny residuals, 32768 COS terms) the core's rule: there
  the core's grid is off by ~2e-6 in Var g and Cov(g, v) (a near-box density's ringing, clipped
  at 0) and the product rule is not, so using it would change the numbers by ~1e-6 in std.

Then each row's law is the exact method's: the COS density of its form at the options' tolerance,
``CosDist``'s cdf table and quantile inversion, vectorised over rows -- the table on the cells its
W1 bound needs (:func:`table_cells`: the cubic Hermite cells' W1 error <= 5 % of the COS target;
the core's ``CosDist`` always takes >= 4 cells per COS term, the conditioned pixels' series 1),
so the batch's quantiles may differ from the core's by the two tables' errors (tested: within
1e-9 relative or the two tables' pointwise cdf bounds over the density; measured <= 1.2e-9
relative, 7 pixels unconditioned and all 768 conditioned, bench).

Agreement with the per-pixel exact path (tests/test_mlx90640_batch.py): mean to <= 1e-9
relative (measured ~4e-14), quantiles as above, std to <= 3e-9 (measured <= 1.5e-9 over all 768
pixels): the product rule and the core's COS grid compute the linearisations' moments to ~1e-9
in std (with the core's grid in every step, ``rule="core"``, the batch agrees to ~6e-11). Both
compute Var g centred (``E (g - E g)^2``: ``E g^2 - (E g)^2`` cancelled ~8 digits in the
conversion's reciprocals), so the per-pixel std moves by only ~3e-11 when its pixel word moves by
1-3 ulp (a test shows it). Cost: the 4097-point grid and its DCT per step and pixel
(``rule="core"``) keep the batch at ~0.5 s for 768 pixels; the product rule needs ~150 nodes and no
transform (bench: ``python -m sls_uq_monitor.bench_mlx90640``). With it, 768 pixels took ~45 ms on
the faster machine of the README's older figures (~11 ms the conversion, ~10 ms the final laws' COS
coefficients, ~18 ms their cdf tables and the quantile inversion, the rest bookkeeping), ~90 ms
CPU on this one (2 slow shared cores), ~67 ms with the kernels (``pixel_kernels``: the cdf table
and inversion, the moments); most of the remaining cost is memory traffic, hence the row blocks.

Conditioned (``evaluate_pixels(..., condition=True)``, the CLI's exact method: ``core.condition``
on the uncertain emissivity / reflected temperature): ONE conversion for all frames whose rows are
the pixels once per frame and stratum combination (:func:`stacked_temperatures`: block (f, k) of
the rows sees frame f and stratum k's emissivity, a new uniform source, in the slot columns the blocks
share, :class:`_AuxRows`; every step by the core's product rule,
``rule="product"``, as the core's conditioned path does; the blocks' product-rule groups, which
differ only in their stratum's columns, share one call), and each pixel's law is the mixture's:
one COS series of the summed characteristic function (:func:`mixture_series`, the vectorised
``core.condition.mixture_law``). Its series equal the per-pixel conditioned exact path's to
<= 4e-12 relative; its quantiles differ by the tables' bounds (above; measured <= 8e-11 relative
over all 768 pixels, bench).
Its cost (768 pixels, 4 strata; CPU time on 2 shared cores): ~30 ms at load ~2.5 (issue #15's
session; ~9 % less than before it, old / new alternated batch by batch in one process: the
mixture's cf as its real part and modulus, no complex array, no skip pass when nothing is
skipped, the trim in place; ``pixel_kernels.mixture_cf``'s offset tables by strides). The shares
(phases timed, load ~2.5): ~1/3 the conversion of 3072 rows x 11 columns
(``pixel_kernels.rule_linearise`` ~3/10 of it; the rest ~50 vectorised steps' numpy and Python
work; the frame's auxiliary quantities once per frame, ``mlx90640._Aux.with_emissivity`` per
stratum), ~3/10 the cdf tables (1024 cells, real FFTs of length 2048, ~2/5 of it, and
``pixel_kernels.table_quantiles`` ~2/5), ~1/4 the mixture's series (4 cfs per COS term and 1024
terms: the strata's tiny residuals no longer smooth the law's kinks; ``mixture_cf`` ~2/3 of it),
the rest bookkeeping. Page faults add 3-8 ms in some processes: the fresh (rows x terms) arrays
(~6 MB a frame) when glibc has returned their pages to the system (~2.5 us a fault here; a
process either has ~2000 a batch or ~0, old code and new alike). One pixel (~3 ms CPU) is the
Python work on 4 rows.
The loops numpy cannot fuse are numba kernels (``pixel_kernels``).

What is not vectorised raises :class:`NotBatchable` (other source kinds than uniform / Gaussian, a
clip outside the closed form, non-finite moments, a one-source residual form): the caller then
uses the per-pixel path and says so; pixels whose approximation error exceeds ``max_error`` (the
exact method's Monte Carlo fallback) are left to the per-pixel path too.
Pure (no ROS).
"""
from __future__ import annotations

import math

import numpy as np
from scipy import fft as _fft

from .core import affine_law as _al
from .core import clip as _clip
from .core.graph import unary_function
from .core import linearise as _lin
from .core.linearise import RESIDUAL_ERR_UNIT
from .core.result import check_quantile_levels
from .core.sources import REGISTRY
from . import pixel_kernels as _pk

__all__ = ["Forms", "Space", "NotBatchable", "laws", "batch_temperatures"]

_SQRT3 = math.sqrt(3.0)
_UNIFORM, _NORM, _RESID = 1, 0, 8


class NotBatchable(ValueError):
    """A step this evaluator does not vectorise (the per-pixel path must be used)."""


# ------------------------------------------------------------------------------ columns -----
class Space:
    """The columns (sources) of a batch of P rows. Column j: ``kind`` (the core's kind code),
    ``var`` (1 for a real standardised source, 0 for a phantom that only carries an error),
    ``k3``/``k4`` (standardised cumulants), ``err`` (W1 error per unit coefficient, per row or
    scalar), ``node_src`` (a Source whose standardised quadrature nodes serve a one-source form),
    ``shared`` (registry id of a source shared by every row, else None: a source per row)."""

    def __init__(self, rows, rule="gauss", max_terms=None):
        self.rows = rows
        self.rule = rule
        self.max_terms = max_terms
        self.kind, self.var, self.k3, self.k4, self.err, self.node_src, self.shared = ([] for _ in range(7))
        self._by_id = {}
        self._slot_cols, self._slotted = [], set()       # (_AuxRows' slot columns, their sources)
        self._arrays = {}

    def add(self, kind, var, k3, k4, err, node_src=None, shared=None):
        self.kind.append(int(kind))
        self.var.append(float(var))
        self.k3.append(float(k3))
        self.k4.append(float(k4))
        self.err.append(err)
        self.node_src.append(node_src)
        self.shared.append(shared)
        return len(self.kind) - 1

    def own(self, src):
        """A column of independent copies of ``src`` (a core Source), one per row."""
        return self.add(src.kind_code, src.var_weight, src.k3, src.k4, src.err_unit, src)

    def registry(self, sid):
        """The column of registry source ``sid`` (shared by every row)."""
        j = self._by_id.get(sid)
        if j is None:
            if sid in self._slotted:
                raise NotBatchable("a block's source is also shared by every row")
            j = self._by_id[sid] = self.add(REGISTRY.kind[sid], REGISTRY.var[sid], REGISTRY.k3[sid],
                                            REGISTRY.k4[sid], float(REGISTRY.err[sid]),
                                            REGISTRY.sources[sid], shared=sid)
        return j

    def slot(self, s, sid, rows):
        """Slot column s (``_AuxRows``: the s-th source of each block's own quantities), holding
        registry source ``sid`` for the rows ``rows`` (a slice: one block)."""
        if sid in self._by_id:
            raise NotBatchable("a block's source is also shared by every row")
        self._slotted.add(sid)
        slots = self._slot_cols
        if s == len(slots):
            err = np.full(self.rows, float(REGISTRY.err[sid]))
            slots.append(self.add(REGISTRY.kind[sid], REGISTRY.var[sid], REGISTRY.k3[sid], REGISTRY.k4[sid], err,
                                  REGISTRY.sources[sid], shared=sid))
        j = slots[s]
        self.err[j][rows] = float(REGISTRY.err[sid])
        return j

    def residual(self, err=RESIDUAL_ERR_UNIT):
        return self.add(_RESID, 1.0, 0.0, 0.0, err)

    def phantom(self, err):
        return self.add(-1, 0.0, 0.0, 0.0, err)

    def arrays(self, n):
        """(var, k3, k4, kind) of the first n columns (cached: columns are only appended, and a
        conversion asks for them ~200 times; callers do not write to them)."""
        out = self._arrays.get(n)
        if out is None:
            out = self._arrays[n] = (np.array(self.var[:n]), np.array(self.k3[:n]), np.array(self.k4[:n]),
                                     np.array(self.kind[:n], dtype=np.int64))
        return out

    def err_matrix(self, n):
        return np.column_stack([np.broadcast_to(np.asarray(e, dtype=float), (self.rows,))
                                for e in self.err[:n]]) if n else np.zeros((self.rows, 0))


# ------------------------------------------------------------------------------- forms ------
def _pad(A, n):
    if A.shape[1] == n:
        return A
    out = np.zeros((A.shape[0], n))      # (np.pad's generality costs ~30 us a call, ~80 calls per frame)
    out[:, :A.shape[1]] = A
    return out


def _const(x, rows):
    a = np.asarray(x, dtype=float)
    if a.ndim not in (0, 1) or (a.ndim == 1 and a.shape[0] != rows):
        raise NotBatchable(f"constant of shape {a.shape} for {rows} rows")
    return a


def _is_core_value(v):
    return hasattr(v, "form") and hasattr(v, "_o")


def _shared_terms(space, value):
    """(constant, columns, coefficients) of a core uncertain value in ``space`` (its sources'
    registry columns, shared by every row)."""
    c, a, o = value.form()
    nz = np.flatnonzero(a)
    return float(c), [space.registry(int(o + i)) for i in nz], a[nz]


class Forms:
    """Affine forms ``c[i] + sum_j A[i, j] Z_ij`` of the rows i over the columns of ``space``
    (``Z_ij`` = the shared source of column j, or row i's own copy of it). Supports the
    arithmetic and the numpy functions the conversion uses, with plain numbers, per-row arrays,
    core uncertain values (shared by every row) and other Forms of the same space."""
    __array_priority__ = 2000

    def __init__(self, space, c, A):
        self.space, self.c, self.A = space, c, A

    # --- operands -------------------------------------------------------------------------
    def _lift(self, other):
        """other as Forms of this space, or None for a constant (returned as an array)."""
        if isinstance(other, Forms):
            return other
        if _is_core_value(other):        # a core UncertainValue: shared
            c, cols, a = _shared_terms(self.space, other)
            A = np.zeros((self.space.rows, len(self.space.kind)))
            A[:, cols] = a
            return Forms(self.space, np.full(self.space.rows, c), A)
        return None

    def _new(self, c, A):
        return Forms(self.space, c, A)

    def _aligned(self, other):
        n = max(self.A.shape[1], other.A.shape[1])
        return _pad(self.A, n), _pad(other.A, n)

    def __add__(self, other):
        o = self._lift(other)
        if o is None:
            k = _const(other, self.space.rows)
            return self._new(self.c + k, self.A)
        a, b = self._aligned(o)
        return self._new(self.c + o.c, a + b)

    __radd__ = __add__

    def __sub__(self, other):
        o = self._lift(other)
        if o is None:
            return self._new(self.c - _const(other, self.space.rows), self.A)
        a, b = self._aligned(o)
        return self._new(self.c - o.c, a - b)

    def __rsub__(self, other):
        o = self._lift(other)
        if o is None:
            return self._new(_const(other, self.space.rows) - self.c, -self.A)
        return o - self

    def __neg__(self):
        return self._new(-self.c, -self.A)

    def __mul__(self, other):
        o = self._lift(other)
        if o is None:
            k = _const(other, self.space.rows)
            return self._new(self.c * k, self.A * (k[:, None] if k.ndim else k))
        return _mul(self, o)

    __rmul__ = __mul__

    def __truediv__(self, other):
        o = self._lift(other)
        if o is None:
            k = _const(other, self.space.rows)
            if np.any(k == 0):
                raise ZeroDivisionError("division of an uncertain value by zero")
            inv = 1.0 / k
            return self._new(self.c * inv, self.A * (inv[:, None] if inv.ndim else inv))
        return _div(self, o)

    def __rtruediv__(self, other):
        o = self._lift(other)
        if o is None:
            k = _const(other, self.space.rows)
            r = _unary(self, "reciprocal")
            return r * k
        return _div(o, self)

    def __pow__(self, p):
        if isinstance(p, Forms) or hasattr(p, "_o"):
            raise NotBatchable("uncertain exponent")
        p = float(p)
        if p == 1.0:
            return self
        if p == 0.0:
            return self._new(np.ones(self.space.rows), np.zeros((self.space.rows, 0)))
        return _unary(self, "power", p)

    def __array_ufunc__(self, ufunc, method, *inputs, **kwargs):
        if method != "__call__" or kwargs or len(inputs) != 2:
            return NotImplemented
        x, y = inputs
        if ufunc is np.maximum or ufunc is np.minimum:
            if isinstance(x, Forms) and not isinstance(y, Forms):
                v, k = x, y
            elif isinstance(y, Forms) and not isinstance(x, Forms):
                v, k = y, x
            else:
                raise NotBatchable(f"np.{ufunc.__name__} of two uncertain values")
            k = float(k)
            return _clip_forms(v, k, None) if ufunc is np.maximum else _clip_forms(v, None, k)
        ops = {np.add: "__add__", np.subtract: "__sub__", np.multiply: "__mul__", np.true_divide: "__truediv__"}
        if ufunc in ops and isinstance(x, Forms):
            return getattr(x, ops[ufunc])(y)
        if ufunc in ops and isinstance(y, Forms):
            return getattr(y, "__r" + ops[ufunc][2:])(x)
        return NotImplemented

    # --- statistics -----------------------------------------------------------------------
    def var(self):
        n = self.A.shape[1]
        v = self.space.arrays(n)[0]
        return (self.A * self.A) @ v

    def approximation_error(self):
        """sum_j |A_ij| err_ij (the core's ``error_estimate``)."""
        n = self.A.shape[1]
        return np.abs(self.A * self.space.err_matrix(n)).sum(axis=1)


# ---------------------------------------------------------------------- nonlinear steps -----
def _mul(x, y):
    """core.linearise._mul_uncertain, for every row (exact mean, covariances and variance)."""
    sp = x.space
    A, B = x._aligned(y)
    var, g3, k4, _ = sp.arrays(A.shape[1])
    cx, cy = x.c, y.c
    rows = cx.size
    beta, mean, var_xy, res_var = np.empty(A.shape), np.empty(rows), np.empty(rows), np.empty(rows)
    const = np.empty(rows, dtype=bool)
    _pk.product_moments(np.ascontiguousarray(A), np.ascontiguousarray(B), var, g3, k4, np.ascontiguousarray(cx),
                        np.ascontiguousarray(cy), beta, mean, var_xy, res_var, const)
    scale = np.maximum(np.maximum(np.abs(mean), np.sqrt(var_xy)), 1e-300)
    res = ~const & (res_var > (1e-13 * scale) ** 2)
    return _with_residual(sp, mean, beta, np.where(res, np.sqrt(np.where(res, res_var, 0.0)), 0.0))


def _with_residual(sp, c, A, sigma, err=RESIDUAL_ERR_UNIT):
    if not np.any(sigma > 0):
        return Forms(sp, c, A)
    j = sp.residual(err)
    A = _pad(A, j + 1)
    A[:, j] = sigma
    return Forms(sp, c, A)


def _div(x, y):
    """core.linearise._div_uncertain: x * (1 / y), the reciprocal linearised."""
    yk = ~y.A.any(axis=1)
    if yk.all():
        return x / y.c
    if yk.any():
        raise NotBatchable("division by a form that is constant in some rows only")
    return _mul(x, _unary(y, "reciprocal"))


def _row_groups(A, var, kind):
    """Rows grouped by the sources their forms use (the core's ``terms``: non-zero coefficients on
    real sources): [(rows, cols)]. Rows that use the same uniform sources and some Gaussian ones
    share a group whose cols are all the Gaussian columns any of them uses: a zero Gaussian term
    changes no sum (its variance, its cf factor and its tail are exactly those of no term); rows
    of a single real term keep their exact columns (the core's one-source branch)."""
    used = (A != 0.0) & (var > 0.0)[None, :]
    if (used == used[:1]).all():       # (the usual case: every row went through the same steps)
        return [(np.arange(A.shape[0]), np.flatnonzero(used[0]))] if A.shape[0] else []
    gauss = _al.IS_GAUSS[kind]
    ng = used[:, gauss].sum(axis=1)
    single = used.sum(axis=1) <= 1
    key = np.concatenate([used & (~gauss[None, :] | single[:, None]), (ng > 0)[:, None], single[:, None]], axis=1)
    packed = np.ascontiguousarray(np.packbits(key, axis=1))
    keys, first, inv = np.unique(packed.view(np.dtype((np.void, packed.shape[1]))).reshape(-1),
                                 return_index=True, return_inverse=True)
    inv = np.asarray(inv).reshape(-1)
    out = []
    for g in range(keys.shape[0]):
        idx = np.flatnonzero(inv == g)
        cols = np.flatnonzero(used[idx].any(axis=0))
        out.append((idx, cols))
    return out


def _groups(x, merge=False):
    """_row_groups of x; ``merge`` with ``rule="product"``: the groups whose columns differ but whose kinds
    agree column by column (the conditioned strata as blocks of rows: each block its own
    stratum's sources) merged, each as (rows, cols per row (rows x n)): the product rule's nodes
    depend on a row's coefficients and their kinds only, so one call serves them all (the same
    numbers, row by row, as a call per group)."""
    n = x.A.shape[1]
    var, _, _, kind = x.space.arrays(n)
    if merge and x.space.rule == "product" and x.A.shape[0]:
        # (the usual stacked case directly: every row uses as many columns, of the same kinds in
        # the same order -- the merge below, without _row_groups' keys and a group per block)
        cols = np.empty(x.A.shape, dtype=np.int64)
        m, same = _pk.shared_column_layout(np.ascontiguousarray(x.A), var > 0.0, kind, cols)
        if m and _product_eligible(kind[cols[0, :m]]):
            return [(np.arange(x.A.shape[0]), cols[0, :m].copy() if same else np.ascontiguousarray(cols[:, :m]))]
    groups = _row_groups(x.A, var, kind)
    if not merge or x.space.rule != "product" or len(groups) < 2:
        return groups
    by_kinds = {}
    for idx, cols in groups:
        by_kinds.setdefault(kind[cols].tobytes(), []).append((idx, cols))
    out = []
    for same in by_kinds.values():
        if len(same) == 1 or not _product_eligible(kind[same[0][1]]):
            out.extend(same)
            continue
        out.append((np.concatenate([i for i, _ in same]),
                    np.concatenate([np.broadcast_to(cols, (i.size, cols.size)) for i, cols in same])))
    return out


def _product_eligible(k):
    """Whether a form of the column kinds ``k`` takes the product rule (``_quadrature``)."""
    return bool(np.all(_al.IS_SUBGAUSS[k]) and np.sum(k == _UNIFORM) <= GAUSS_MAX_UNIFORMS and k.size > 1
                and not np.all(_al.IS_GAUSS[k]))


def _merged(x, idx, cols, kind):
    """_quadrature's product rule for a merged group (rows ``idx``, columns ``cols[i]`` per row)."""
    A = x.A if idx.size == x.A.shape[0] and np.array_equal(idx, np.arange(idx.size)) else x.A[idx]
    yield idx, _product_rule(x.c[idx], np.take_along_axis(A, cols, axis=1), kind[cols[0]])


class _ProductRule:
    """The tensor-product rule for E g(v) over rows of forms v = c + sum_u a_u sqrt3 U_u (U_u
    uniform on [-1, 1]) + s Z: Gauss-Legendre per uniform term, Gauss-Hermite for the Gaussian
    rest (``core.linearise``'s nodes, as its one-form ``_product_nodes``); exact for polynomials of
    degree < 2 n per term. The conversion's steps are analytic on each form's narrow range, so it
    converges to machine precision with few nodes (unlike the COS density grid it needs no 4097
    points and no DCT). Evaluated by ``pixel_kernels.rule_linearise`` (nodes, g and moments per
    row); ``w``: the weights."""

    def __init__(self, c, R, s, x1, xg, w):
        self.c, self.R, self.s, self.x1, self.xg, self.w = c, R, s, x1, xg, w

    def nodes(self):
        """(rows x n) the nodes (as the kernel forms them: a test's view)."""
        out = np.empty((self.c.size, self.w.size))
        scratch = np.empty((3, max(self.w.size, self.x1.size, self.xg.size)))
        for r in range(self.c.size):
            _pk._rule_nodes(self.c[r], self.R[r], self.s[r], self.x1, self.xg, out[r], scratch)
        return out


def _product_rule(c, coef, k):
    """The :class:`_ProductRule` of rows (c, coef) over columns of kinds ``k``."""
    u = k == _UNIFORM
    R = np.ascontiguousarray(np.abs(coef[:, u]) * _SQRT3)
    g = ~u
    s = np.sqrt(np.einsum("ij,ij->i", coef[:, g], coef[:, g])) if g.any() else np.zeros(c.size)
    gauss = bool(np.any(s > 0))
    key = (R.shape[1], gauss)
    hit = _RULE_WEIGHTS.get(key)      # (recomputed when the 1-D rules are other objects: a test's)
    if hit is None or hit[0] is not _lin.PRODUCT_LEGENDRE or hit[1] is not _lin.PRODUCT_HERMITE:
        if len(_RULE_WEIGHTS) >= 16:
            _RULE_WEIGHTS.clear()
        hit = _RULE_WEIGHTS[key] = (_lin.PRODUCT_LEGENDRE, _lin.PRODUCT_HERMITE,
                                    _lin.product_rule_weights(R.shape[1], gauss))
    return _ProductRule(np.ascontiguousarray(c), R, s, _lin.PRODUCT_LEGENDRE[0], _lin.PRODUCT_HERMITE[0] if gauss else _NO_NODES, hit[2])


#: the tensor weights per (uniform terms, Gaussian part, the 1-D rules) (the same for every row)
_RULE_WEIGHTS: dict = {}
_NO_NODES = np.empty(0)

#: the fewer-node product rule (:func:`_fewest_nodes`): each step's mean, linear coefficient and
#: variance within FEWER_NODES_REL of its std (its variance within 2 FEWER_NODES_REL) of the core's
#: rule's, by a bound; 0: always the core's rule
FEWER_NODES_REL = 1e-11
#: |g_n| <= |g(c)| / c^n (the Taylor coefficients at c) and the first-derivative ratio
#: kappa = |g_1| c / |g(c)| of the functions the bound covers (1 / v, v ** 0.25)
_KAPPA = {_pk.RECIPROCAL: 1.0, _pk.FOURTH_ROOT: 0.25}
#: (h^2)'s coefficients, h = g - g(c): |e_n| <= (n - 1) |g(c)|^2 / c^n <= _SQ_C _SQ_T^n |g(c)|^2 / c^n
#: (_SQ_C = max_n (n - 1) / _SQ_T^n, computed in ``pixel_kernels.rule_nodes_needed``)
_SQ_T = 1.1
_GAUSS_RULES: dict = {}


def _gauss_rule(kind, n):
    """The n-point Gauss-Legendre (kind "u": weights / 2) or Gauss-Hermite (kind "g": weights
    normalised) rule, cached."""
    hit = _GAUSS_RULES.get((kind, n))
    if hit is None:
        if kind == "u":
            x, w = np.polynomial.legendre.leggauss(n)
            hit = (x, w / 2.0)
        else:
            x, w = np.polynomial.hermite_e.hermegauss(n)
            hit = (x, w / w.sum())
        hit = _GAUSS_RULES[(kind, n)] = hit
    return hit


def _fewest_nodes(rule, code):
    """(x1, xg, w) of the fewest Gauss nodes per uniform term (n_u) and for the Gaussian rest (n_g),
    at most the core's (6, 4), whose moments provably stay within FEWER_NODES_REL of the core's
    rule's for every row of ``rule`` (a :class:`_ProductRule` of the core's nodes); else the core's.

    Bound (both rules have positive weights summing to 1 and agree on every monomial
    prod_d x_d^e_d with e_d < 2 n_d in each direction d): with v = c + delta, delta = sum_d r_d x_d,
    a_d = r_d max|x_d| / c (the core's rule's largest nodes), rho = sum_d a_d < 1, and g's Taylor
    coefficients |g_n| <= G / c^n (G = |g(c)|; 1 / v and v ** 0.25), the two rules' E g differ by
    <= 2 G P, P = sum_d u_d^(2 n_d) / (1 - rho), u_d = a_d / (1 - rho + a_d) (the multinomial
    expansion summed over the monomials either rule misses); E g delta by <= 2 G c P; Var g
    (= E h^2 - (E h)^2, h = g - g(c), |E h| <= G rho / (1 - rho)) by <= 2 _SQ_C G^2 P(_SQ_T a)
    + 4 G^2 rho / (1 - rho) P. The core's rule's std of g is >= L0 = G lambda kappa',
    lambda = sd(v) / c, kappa' = kappa - rho / (1 - rho) (Cauchy-Schwarz on its E g delta, of
    which the first Taylor term is exact). Required: 2 G P <= eps L0 lambda (the linear
    coefficient; the mean's 2 G P <= eps L0 follows) and the Var g bound <= 2 eps L0^2, i.e.
    P(_SQ_T a) <= eps lambda^2 min(kappa' / 2, 2 kappa'^2 / (2 _SQ_C + 4 rho / (1 - rho))), half
    of it for the uniform terms (<= nu u_max^(2 n_u) / (1 - rho)), half for the Gaussian rest.
    The core's rule is kept for other functions, c <= 0, _SQ_T rho > 0.5 or kappa' <= 0."""
    nu_a, ng_a = _lin.PRODUCT_LEGENDRE[0].size, _lin.PRODUCT_HERMITE[0].size
    full = (rule.x1, rule.xg, rule.w)
    kappa = _KAPPA.get(code)
    if kappa is None or FEWER_NODES_REL <= 0.0 or rule.c.size == 0:
        return full
    nu, gauss = rule.R.shape[1], rule.xg.size > 0
    n_u, n_g = _pk.rule_nodes_needed(rule.c, rule.R, rule.s if gauss else np.zeros(rule.c.size),
                                     float(np.max(np.abs(_lin.PRODUCT_LEGENDRE[0]))),
                                     float(np.max(np.abs(_lin.PRODUCT_HERMITE[0]))) if gauss else 0.0,
                                     kappa, FEWER_NODES_REL, _SQ_T, nu_a, ng_a)
    if n_u < 0:
        return full
    n_g = n_g if gauss else ng_a
    if n_u >= nu_a and n_g >= ng_a:
        return full
    key = ("fewer", nu, n_u, n_g if gauss else 0)
    hit = _RULE_WEIGHTS.get(key)
    if hit is None:
        x1, w1 = _gauss_rule("u", n_u)
        w = np.ones(1)
        for _ in range(nu):
            w = np.multiply.outer(w, w1).ravel()
        xg = _NO_NODES
        if gauss:
            xg, wg = _gauss_rule("g", n_g)
            w = np.multiply.outer(w, wg).ravel()
        if len(_RULE_WEIGHTS) >= 16:
            _RULE_WEIGHTS.clear()
        hit = _RULE_WEIGHTS[key] = (x1, xg, w)
    return hit


#: the functions the compiled product rule evaluates: (name, param) -> (code, p)
_RULE_FUNCTIONS = {("reciprocal", None): (_pk.RECIPROCAL, 0.0), ("power", 0.25): (_pk.FOURTH_ROOT, 0.25)}


def _rule_function(name, param):
    hit = _RULE_FUNCTIONS.get((name, param))
    if hit is None and name == "power":
        hit = (_pk.POWER, float(param))
    if hit is None:
        raise NotBatchable(f"{name}: the compiled product rule has no such function")
    return hit


def _unary(x, name, param=None):
    """core.linearise._linearise_unary, every row: E g, Cov(g, v) / Var v and the residual
    variance by quadrature over the exact law of each row's form."""
    fn = _FAST.get((name, param)) or unary_function(name, param)
    sp = x.space
    rows = sp.rows
    n = x.A.shape[1]
    _, _, _, kind = sp.arrays(n)
    var = x.var()
    eg, egv, var_g = np.zeros(rows), np.zeros(rows), np.zeros(rows)
    guard = name in ("log", "log2", "log10", "sqrt", "reciprocal", "power")
    for idx, cols in _groups(x, merge=True):
        c = x.c[idx]
        if cols.size == 0:
            with np.errstate(all="ignore"):
                eg[idx] = fn(c)
            continue
        for sub, nodes, *w in (_quadrature(x, idx, cols, kind) if cols.ndim == 1 else _merged(x, idx, cols, kind)):
            if isinstance(nodes, _ProductRule):
                m = [np.empty(sub.size) for _ in range(3)]
                code, p = _rule_function(name, param)
                if not _pk.rule_linearise(nodes.c, nodes.R, nodes.s, *_fewest_nodes(nodes, code), code, p, guard, *m):
                    raise NotBatchable(f"{name}: non-finite moments")
                eg[sub], egv[sub], var_g[sub] = m
                continue
            w = w[0]
            mu = x.c[sub]
            with np.errstate(all="ignore"):
                g = fn(nodes)
            if guard:
                bad = ~np.isfinite(g)
                if bad.any():        # (rare: the checks only then)
                    if np.any(bad & (w > 1e-14)):
                        raise NotBatchable(f"{name}: non-finite moments")
                    g = np.where(bad, 0.0, g)
            # the core's dot products (a stacked matmul: the same BLAS dot per row, bit for bit)
            w3 = np.ascontiguousarray(w)[:, :, None]
            eg[sub] = np.matmul(g[:, None, :], w3)[:, 0, 0]
            egv[sub] = np.matmul((g * (nodes - mu[:, None]))[:, None, :], w3)[:, 0, 0]
            d = g - eg[sub][:, None]
            var_g[sub] = np.matmul((d * d)[:, None, :], w3)[:, 0, 0]
    with np.errstate(all="ignore"):
        beta = np.where(var > 0, egv / np.where(var > 0, var, 1.0), 0.0)
    var_g = np.maximum(var_g, 0.0)
    res_var = var_g - beta * beta * var
    scale = np.maximum(np.maximum(np.abs(eg), np.sqrt(var_g)), 1e-300)
    res = res_var > (1e-13 * scale) ** 2
    return _with_residual(sp, eg, x.A * beta[:, None], np.where(res, np.sqrt(np.where(res, res_var, 0.0)), 0.0))


#: the conversion's ``** 0.25`` at the COS grid's nodes as two square roots (as the product rule's
#: kernel, ``pixel_kernels.FOURTH_ROOT``): within an ulp of np.power's (both ~correctly rounded: the
#: moments move by ~1e-16 relative), ~8x cheaper
_FAST = {("power", 0.25): lambda x: np.sqrt(np.sqrt(x))}

_QUAD_BUDGET = 2 ** 16      # nodes x rows per COS-grid quadrature chunk (cache-sized arrays)
_TABLE_BUDGET = 2 ** 17      # cells x rows per quantile table chunk (measured: ~12 % faster than 2^16)


def _quadrature(x, idx, cols, kind):
    """Yields (rows, nodes, weights) for the rows ``idx`` whose forms use exactly ``cols``:
    ``affine_law._quadrature_nodes`` for every row."""
    sp = x.space
    coef = x.A[np.ix_(idx, cols)]
    c = x.c[idx]
    k = kind[cols]
    if sp.rule in ("gauss", "product") and _product_eligible(k):
        # the product rule where the core's COS series converges by GAUSS_MAX_TERMS terms (a
        # smooth density: its 4097-point grid then integrates to rounding, as the product rule does),
        # or everywhere (``rule="product"``: the core's rule in its conditioned path)
        ok = np.ones(idx.size, dtype=bool) if sp.rule == "product" else \
            _cos(c, coef, k, x.space.arrays(x.A.shape[1])[2][cols], 1e-7, probe=GAUSS_MAX_TERMS)
        if ok.any():
            yield idx[ok], _product_rule(c[ok], coef[ok], k)
        if ok.all():
            return
        idx, coef, c = idx[~ok], coef[~ok], c[~ok]
    if cols.size == 1:
        if sp.node_src[int(cols[0])] is None:
            raise NotBatchable("a one-source form of a residual")
        z, w = sp.node_src[int(cols[0])].nodes()
        yield idx, c[:, None] + coef[:, :1] * z[None, :], np.broadcast_to(w, (idx.size, w.size))
        return
    if np.all(_al.IS_GAUSS[k]):
        s = np.sqrt(np.einsum("ij,ij->i", coef, coef))
        yield idx, c[:, None] + s[:, None] * _al.NORMAL_Z[None, :], np.broadcast_to(_al.NORMAL_W, (idx.size, _al.NORMAL_W.size))
        return
    k4s = x.space.arrays(x.A.shape[1])[2][cols]
    if sp.max_terms is not None and not np.all(_cos(c, coef, k, k4s, 1e-7, probe=sp.max_terms)):
        # (then the core's series and grid are long -- 32768 terms, 262145 nodes for quantisation
        # alone -- and the batch is no faster than the per-pixel path)
        raise NotBatchable(f"a form whose cf bound does not meet the COS target by {sp.max_terms} terms")
    for b0 in range(0, idx.size, _COS_ROWS):      # (row blocks: a slowly decaying cf needs 32768 terms)
        blk = slice(b0, b0 + _COS_ROWS)
        yield from _grid_nodes(idx[blk], *_cos(c[blk], coef[blk], k, k4s, 1e-7))


_COS_ROWS = 64


def _grid_nodes(idx, a, b, Fk, Kt):
    """CosDist._quad for rows: the COS density on >= 4096 cells (>= 8 Kt), trapezoid weights."""
    M = np.full(idx.size, 4096)
    while np.any(M < 8 * Kt):
        M = np.where(M < 8 * Kt, 2 * M, M)
    for m in np.unique(M):
        rows = np.flatnonzero(M == m)
        step = max(1, _QUAD_BUDGET // (int(m) + 1))
        for s0 in range(0, rows.size, step):
            r = rows[s0:s0 + step]
            X = np.zeros((r.size, int(m) + 1))
            kk = min(Fk.shape[1], int(m) + 1)
            X[:, :kk] = 0.5 * Fk[r, :kk]
            wq = np.maximum(_fft.dct(X, type=1, axis=1), 0.0)
            wq[:, 0] *= 0.5
            wq[:, -1] *= 0.5
            nodes = a[r, None] + ((b[r] - a[r]) / m)[:, None] * np.arange(m + 1.0)[None, :]
            yield idx[r], nodes, wq / wq.sum(axis=1, keepdims=True)


#: the product rule (``rule="gauss"``, ``rule="product"``): :class:`_ProductRule`, for
#: forms of at most GAUSS_MAX_UNIFORMS uniform terms (``rule="gauss"``: where the core's COS series
#: converges by GAUSS_MAX_TERMS terms; ``rule="product"``: wherever, as the core's conditioned path)
GAUSS_MAX_UNIFORMS = _lin.PRODUCT_MAX_UNIFORMS
GAUSS_MAX_TERMS = 512
GAUSS_NODES = _lin.PRODUCT_NODES


def _product_rule_nodes(c, a, b, nu, ng):
    """(nodes, weights) of the product rule for one form c + a sqrt3 U + b Z with nu x ng nodes
    (a test's reference and its default)."""
    xl, wl = np.polynomial.legendre.leggauss(nu)
    xh, wh = np.polynomial.hermite_e.hermegauss(ng)
    x = c + a * _SQRT3 * xl[:, None] + b * xh[None, :]
    return x.ravel(), ((wl / 2.0)[:, None] * (wh / wh.sum())[None, :]).ravel()


def _clip_forms(x, lo, hi):
    """core.clip.clip_plan's closed form (Gaussian + uniform forms) for every row
    (``traced_batch.form_stats`` / ``clip_closed``)."""
    from . import traced_batch as tb

    sp = x.space
    n = x.A.shape[1]
    var_c, _, _, kind = sp.arrays(n)
    used = (x.A != 0.0) & (var_c > 0.0)
    if np.any(used & ~(_al.IS_GAUSS[kind] | (kind == _UNIFORM))[None, :]):
        raise NotBatchable("clip of a form with other sources than Gaussian and uniform")
    lo_f, hi_f = _clip.clip_bounds(lo, hi)
    var = x.var()
    flat = var <= 0.0
    # a form without a real source (a constant plus phantoms): the clipped constant, the
    # coefficients kept inside the bounds (the core's var <= 0 branch)
    eg = np.minimum(np.maximum(x.c, lo_f), hi_f)
    beta = np.where((lo_f < x.c) & (x.c < hi_f), 1.0, 0.0)
    sr = np.zeros(x.c.size)
    perr = np.zeros(x.c.size)
    live = np.flatnonzero(~flat)
    # (the usual case, no flat row: the whole arrays, no row selection)
    A, v, c = (x.A, var, x.c) if live.size == flat.size else (x.A[live], var[live], x.c[live])
    if live.size:
        # far from both bounds, or wholly beyond one (by the uniform half-widths + 40 std): the
        # closed form's tail moments and Edgeworth terms underflow to exactly 0 there, so the core
        # keeps the value (a phantom of error 0) or takes the bound: no need to compute them
        margin = (np.abs(A) @ (kind == _UNIFORM).astype(float)) * _SQRT3 + 40.0 * np.sqrt(v)
        d_lo, d_hi = c - lo_f, hi_f - c
        inside = (d_lo > margin) & (d_hi > margin)
        below, above = d_lo < -margin, (d_hi < -margin) & (d_lo > margin)
        if np.all(inside | below | above):
            eg[live] = np.where(inside, c, np.where(below, lo_f, hi_f))
            beta[live] = np.where(inside, 1.0, 0.0)
            return Forms(sp, eg, x.A * beta[:, None])
        au2 = (A * A) * (kind == _UNIFORM)[None, :] * var_c[None, :]
        mexact, R, s_rest, bound, k4 = tb.form_stats(v, au2)
        if np.any(bound > _clip.CLIP_CLOSED_REL * np.sqrt(v)):
            raise NotBatchable("clip outside the closed form (the core would use quadrature)")
        tails = tb._Tails(mexact, R, s_rest, k4)
        e, b, s, _ = tb.clip_closed(c, v, tails, bound.copy(), lo_f, hi_f)
        eg[live], beta[live], sr[live] = e, b, s
        # the error the clip carries (only the error estimate reads it), as clip_plan: the
        # identity -> a phantom with the excess + the Edgeworth estimate, all mass beyond a
        # bound -> the other side's excess + it, a linearised clip -> its residual's unit
        tl, th = lo_f - c, hi_f - c
        lf, hf = np.isfinite(tl), np.isfinite(th)
        z = np.zeros(c.size)
        eu = tails.moments(("+", float(hi_f)), np.where(hf, th, np.inf))[1] if hf.any() else z
        el = tails.moments(("-", float(lo_f)), np.where(lf, -tl, np.inf))[1] if lf.any() else z
        eb = bound
        if np.any(k4 > 0.0):
            eb = np.where(k4 > 0.0, np.where(hf, tails.edgeworth(np.where(hf, th, 0.0)), 0.0)
                          + np.where(lf, tails.edgeworth(np.where(lf, -tl, 0.0)), 0.0), bound)
        skip = _clip.CLIP_SKIP_REL * np.sqrt(v)
        ident = el + eu <= skip
        err = np.where(ident, el + eu + eb, 3.0 * eb)
        decided = ident.copy()
        for sign, bk, fin, t_m in (("+", lo_f, lf, np.where(lf, tl, 0.0)), ("-", hi_f, hf, np.where(hf, -th, 0.0))):
            if fin.any():
                other = tails.moments((sign, float(bk)), np.where(fin, t_m, np.inf))[1]
                at = ~decided & fin & (other <= skip)
                err = np.where(at, other + eb, err)
                decided |= at
        perr[live] = np.where(s > 0, 0.0, err)
        res_unit = np.where(s > 0, RESIDUAL_ERR_UNIT + 3.0 * eb / np.where(s > 0, s, 1.0), RESIDUAL_ERR_UNIT)
        unit = np.full(x.c.size, RESIDUAL_ERR_UNIT)
        unit[live] = res_unit
    out = _with_residual(sp, eg, x.A * beta[:, None], sr, unit if live.size else RESIDUAL_ERR_UNIT)
    if live.size and np.any(perr > 0):
        j = sp.phantom(perr)
        out.A = _pad(out.A, j + 1)
        out.A[:, j] = np.where((sr > 0) | flat, 0.0, 1.0)
    return out


# ------------------------------------------------------------------------------- the law -----
def _cos(c, coef, kinds, k4s, tolerance, probe=None):
    """affine_law._cos for rows of forms of uniform and Gaussian terms: (a, b, Fk (rows, K),
    Kt (rows,)) -- the interval, the cosine coefficients (zero beyond each row's Kt) and their
    count after the core's trim. ``probe=K``: only whether each row's cf bound meets the target
    at K terms (then the core takes at most K terms: its series has converged by K)."""
    if not np.all(_al.IS_SUBGAUSS[kinds]):
        raise NotBatchable("a law of other sources than Gaussian and uniform")
    rows = c.size
    k2 = np.einsum("ij,ij->i", coef, coef)
    c2 = coef * coef
    k4 = (c2 * c2) @ k4s                  # (not coef ** 4: pow is ~10x slower than two multiplies)
    sd = np.sqrt(k2)
    L = 10.0 if tolerance >= 1e-9 else 12.0
    g = _al.IS_GAUSS[kinds]
    s2 = np.einsum("ij,ij->i", coef[:, g], coef[:, g]) if g.any() else np.zeros(rows)
    W = np.sort(np.abs(coef[:, kinds == _UNIFORM]) * _SQRT3, axis=1)       # ascending
    nu = W.shape[1]
    half = _half_width(k2, k4, W, L)
    a, b = c - half, c + half
    if not g.any():
        sup = W.sum(axis=1)
        a, b = np.maximum(a, c - sup), np.minimum(b, c + sup)
    width = b - a
    target = tolerance * sd
    skip = 1e-5 * target / width
    logW = np.log(W)

    def bound(t, r):       # _CharFunction.bound for t > 0 (rows r x frequencies)
        log_b = -0.5 * s2[r, None] * t * t
        lt = np.log(t)
        for i in range(nu):
            w = W[r, i:i + 1]
            small = w * t <= _al.SINC_SWITCH
            log_b = log_b - np.where(small, t * t / 6.0 * w * w, logW[r, i:i + 1] + lt)
        return np.exp(log_b)

    def tail(K, r):
        t = (K * math.pi / width[r])[:, None]
        return width[r] * bound(t, r)[:, 0] * math.sqrt(2.0 / (math.pi ** 2 * (K - 1)))

    def chunk(r, k0, k1):
        # phi(t) = exp(i c t) rho(t) with rho real (the sources are symmetric): rho is kept, the
        # phase goes into the cosine coefficients below as cos(t (c - a))
        kk = np.arange(k0, k1, dtype=float)
        t = kk[None, :] * (math.pi / width[r])[:, None]
        rho = np.exp(-0.5 * s2[r, None] * t * t)
        pw = math.pi / width[r]
        for i in range(nu):
            y = W[r, i:i + 1] * t
            sinc = np.ones_like(y)       # sin(y) / y, 1 at y = 0
            np.divide(_multiples(W[r, i] * pw, k0, k1, "sin"), y, out=sinc, where=y != 0.0)
            rho *= sinc
        mag = np.abs(rho)
        _skip_below_bound(rho, mag, k0, pw, r, skip, bound)
        return rho, mag

    all_rows = np.arange(rows)
    if probe is not None:
        return tail(probe, all_rows) <= target
    phis, Kfin = _doubled_series(rows, chunk, tail, width, target)
    Kmax = int(Kfin.max())
    Fk = np.zeros((rows, Kmax))
    Kt = np.zeros(rows, dtype=np.int64)
    for K, parts in phis.items():
        for r, phi, _ in parts:
            m = np.abs(phi)
            tiny = 1e-16 * m[:, :1]
            big = m > tiny
            last = np.where(big.any(axis=1), K - np.argmax(big[:, ::-1], axis=1), 1)
            kt = np.maximum(16, last)
            F = (2.0 / width[r])[:, None] * phi * _multiples((c[r] - a[r]) * (math.pi / width[r]), 0, K, "cos")
            F[:, 0] = 2.0 / width[r]
            F = np.where(np.arange(K)[None, :] < kt[:, None], F, 0.0)
            Fk[r, :K] = F
            Kt[r] = kt
    return a, b, Fk, Kt


def _half_width(k2, k4, W, L):
    """affine_law._cos's COS half-width for rows of uniform + Gaussian forms (cumulants k2, k4,
    uniform half-widths W ascending): L sqrt(k2 + sqrt|k4|), or less by _subgaussian_half_width
    (the 0..3 largest uniform half-widths whole, the rest by its std)."""
    best, whole, rest = L * np.sqrt(k2), np.zeros(k2.size), k2.copy()
    nu = W.shape[1]
    for i in range(1, min(3, nu) + 1):
        r = W[:, nu - i]
        whole = whole + r
        rest = np.maximum(rest - r * r / 3.0, 0.0)
        best = np.minimum(best, whole + L * np.sqrt(rest))
    return np.minimum(L * np.sqrt(k2 + np.sqrt(np.abs(k4))), best)


def _skip_below_bound(phi, mag, k0, pw, r, skip, bound, mark=False):
    """The core's skip rule, in place: phi = 0 and |phi| := the cf bound B where B <= skip (rows
    ``r`` x frequencies t = k pw, k = k0, k0 + 1, ...). |phi| <= B, so only where |phi| <= skip can
    that happen: the bound is computed there only (t = 0, where phi = 1, never). ``mark``: |phi| :=
    -B instead (the Parseval sums square it; ``pixel_kernels.series_trim`` reads a skipped phi as 0)."""
    low = mag <= skip[r, None]
    if k0 == 0:
        low[:, 0] = False
    if low.any():
        ri, ki = np.nonzero(low)
        B = bound(((k0 + ki).astype(float) * pw[ri])[:, None], r[ri])[:, 0]
        off = B <= skip[r[ri]]
        phi[ri[off], ki[off]] = 0.0
        mag[ri[off], ki[off]] = -B[off] if mark else B[off]


def _doubled_series(rows, chunk, tail, width, target):
    """affine_law._cos's choice of the number of terms, for rows: start where the cf bound's tail
    (``tail(K, rows)``) meets ``target`` (else K_MIN), then double until the Parseval estimate of
    the last half of the computed terms (``chunk(rows, k0, k1)`` -> (phi, |phi|)) or the tail
    does, at most K_MAX. Returns ({K: [(rows, phi, |phi|)]}, K per row)."""
    K0 = np.full(rows, _al.K_MIN)
    K = _al.K_MIN
    pend = np.arange(rows)
    while K < _al.K_START_MAX and pend.size:
        pend = pend[tail(K, pend) > target[pend]]
        K *= 2
        K0[pend] = K
    if pend.size:
        K0[pend[tail(_al.K_START_MAX, pend) > target[pend]]] = _al.K_MIN
    Kfin = np.zeros(rows, dtype=np.int64)
    phis = {}
    for k_start in np.unique(K0):
        r = np.flatnonzero(K0 == k_start)
        K = int(k_start)
        phi, mag = chunk(r, 0, K)
        while r.size:
            kk = np.arange(K // 2, K, dtype=float)
            half = mag[:, K // 2:]
            err = width[r] * np.sqrt(np.einsum("ij,ij,j->i", half, half, 2.0 / (kk * math.pi) ** 2))
            err = np.minimum(err, tail(K, r))
            done = (err <= target[r]) | (K >= _al.K_MAX)
            if done.all():       # (the usual case: no copies of the (rows x K) arrays)
                phis.setdefault(K, []).append((r, phi, mag))
                Kfin[r] = K
                break
            if done.any():
                phis.setdefault(K, []).append((r[done], phi[done], mag[done]))
                Kfin[r[done]] = K
            r, phi, mag = r[~done], phi[~done], mag[~done]
            if r.size:
                p2, m2 = chunk(r, K, 2 * K)
                phi = np.concatenate((phi, p2), axis=1)
                mag = np.concatenate((mag, m2), axis=1)
                K *= 2
    return phis, Kfin


_TRIG_STEP = 16
_COS_LAW_ROWS = 128
#: rows per conditioned mixture series (a frame's 384 pixels in one call: its Python work, ~1 ms a call,
#: paid once per frame; measured ~5 % faster than blocks of 128, the same numbers bit for bit)
_MIXTURE_ROWS = 512


def _multiples(theta, k0, k1, part):
    """cos and / or sin of k theta for k = k0 .. k1 - 1 (rows x (k1 - k0)) by angle addition from
    those of 16 small and (k1 - k0) / 16 large multiples: a few ulp like direct cos / sin calls,
    but two multiplies and an add per value instead of a transcendental call (the COS
    coefficients' main cost). ``part``: "cos", "sin" or "both" ((cos, sin))."""
    n0 = k0 // _TRIG_STEP
    x_lo = theta[:, None] * np.arange(_TRIG_STEP, dtype=float)[None, :]
    x_hi = theta[:, None] * (np.arange(n0, -(-k1 // _TRIG_STEP), dtype=float) * _TRIG_STEP)[None, :]
    cl, sl = np.cos(x_lo)[:, None, :], np.sin(x_lo)[:, None, :]
    ch, sh = np.cos(x_hi)[:, :, None], np.sin(x_hi)[:, :, None]
    off = k0 - n0 * _TRIG_STEP
    rows = theta.size

    def product(p, q, u, v, sign):      # p q + sign u v (numpy's complex product's parts)
        dst = p * q
        tmp = u * v
        dst = dst + tmp if sign > 0 else dst - tmp
        return dst.reshape(rows, -1)[:, off:off + k1 - k0]

    cos = product(ch, cl, sh, sl, -1) if part != "sin" else None
    sin = product(ch, sl, sh, cl, +1) if part != "cos" else None
    return (cos, sin) if part == "both" else (cos if part == "cos" else sin)


# ------------------------------------------------------------- conditioned (mixture) laws -----
def row_terms(c, A, var, kind, k4):
    """The law-relevant summary of rows of affine forms over uniform and Gaussian columns: (c, s2
    (the Gaussian variance), W (rows, uniform half-widths, ascending; 0 = no term), k2, k4)."""
    used = (A != 0.0) & (var > 0.0)[None, :]
    if np.any(used & ~_al.IS_SUBGAUSS[kind][None, :]):
        raise NotBatchable("a law of other sources than Gaussian and uniform")
    g = _al.IS_GAUSS[kind]
    Ag = A[:, g]
    s2 = np.einsum("ij,ij->i", Ag, Ag)
    W = np.sort(np.abs(A[:, kind == _UNIFORM]) * _SQRT3, axis=1)
    A2 = A * A * np.where(var > 0.0, 1.0, 0.0)[None, :]
    return c, s2, W, A2.sum(axis=1), (A2 * A2) @ k4


def mixture_series(comps, weights, tolerance):
    """``core.condition.mixture_law`` for rows: the COS series of the mixture over the components
    ``comps`` (one :func:`row_terms` per component, the same rows) with ``weights``: (mean, std,
    a, b, Fk, Kt) -- the components' cumulants mixed, the union of their intervals, the mixture's
    cf sum_j w_j phi_j, its terms doubled until the Parseval estimate (or the bound sum_j w_j B_j)
    meets ``tolerance * std``, trimmed as the core trims."""
    from .core import condition as _cond

    w = np.asarray(weights, dtype=float)
    C = np.array([p[0] for p in comps])                  # (components, rows)
    K2 = np.array([p[3] for p in comps])
    mean = w @ C
    d = C - mean[None, :]
    c2 = w @ (K2 + d * d)
    sd = np.sqrt(c2)
    rows = mean.size
    L = 10.0 if tolerance >= 1e-9 else 12.0
    # the components stacked (the intervals', the bound's and the kernel's inputs): Gaussian
    # variances, uniform half-widths (ascending, padded with zeros in front: no term, no width)
    J = len(comps)
    S2 = np.array([p[1] for p in comps])
    nu = max(p[2].shape[1] for p in comps)
    Wst = np.zeros((J, rows, nu))
    for j, p in enumerate(comps):
        Wst[j, :, nu - p[2].shape[1]:] = p[2]
    # each component's interval (affine_law._cos's rule), all at once; their union
    half = _half_width(K2.ravel(), np.array([p[4] for p in comps]).ravel(), Wst.reshape(J * rows, nu),
                       L).reshape(J, rows)
    a, b = C - half, C + half
    sup = Wst.sum(axis=2)
    bounded = S2 == 0.0
    lo = np.where(bounded, np.maximum(a, C - sup), a).min(axis=0)
    hi = np.where(bounded, np.minimum(b, C + sup), b).max(axis=0)
    width = hi - lo
    target = tolerance * sd
    skip = 1e-5 * target / width
    pw_all = math.pi / width
    theta = (C - lo[None, :]) * pw_all[None, :]       # phase angles (c_j - a) pi / width
    with np.errstate(divide="ignore"):
        logW = np.log(Wst)

    def bound(t, r):           # sum_j w_j B_j(t) (rows r x frequencies t > 0), every component at once
        t = t[None]
        log_b = -0.5 * S2[:, r, None] * t * t
        lt = np.log(t)
        for i in range(nu):    # (a padded zero takes the first branch: exactly 0)
            x = Wst[:, r, i, None]
            log_b = log_b - np.where(x * t <= _al.SINC_SWITCH, t * t / 6.0 * x * x, logW[:, r, i, None] + lt)
        e = np.exp(log_b)
        out = w[0] * e[0]
        for j in range(1, w.size):
            out = out + w[j] * e[j]
        return out

    # the bound at every power-of-two K the search for the first K asks for (K_MIN..K_START_MAX;
    # a doubling beyond, rare, calls bound itself), all rows in one call (a call per K and row
    # set cost ~0.1 ms each for a single pixel)
    ks = 2 ** np.arange(int(math.log2(_al.K_MIN)), int(math.log2(_al.K_START_MAX)) + 1)
    at_k = bound(ks[None, :] * (math.pi / width)[:, None], np.arange(rows))

    def tail(K, r):
        j = int(np.searchsorted(ks, K))
        b = at_k[r, j] if j < ks.size and ks[j] == K else bound((K * math.pi / width[r])[:, None], r)[:, 0]
        return _cond.tail_bound(b, K, width[r])

    def chunk(r, k0, k1):      # Re of sum_j w_j phi_j(t) exp(-i t a), its modulus (-the bound where skipped)
        re_phi = np.empty((r.size, k1 - k0))
        mag = np.empty((r.size, k1 - k0))
        if _pk.mixture_cf(w, np.ascontiguousarray(theta[:, r]), np.ascontiguousarray(Wst[:, r]),
                          np.ascontiguousarray(S2[:, r]), pw_all[r], k0, k1, skip[r], re_phi, mag):
            _skip_below_bound(re_phi, mag, k0, pw_all[r], r, skip, bound, mark=True)
        return re_phi, mag

    out_Fk, Kfin = _doubled_series(rows, chunk, tail, width, target)
    (K, parts), *more = out_Fk.items()
    if not more and len(parts) == 1 and parts[0][0].size == rows:   # (the usual case: all rows at one K)
        _, re_phi, mag = parts[0]              # (trimmed in place: no new array)
        return mean, sd, lo, hi, re_phi, _pk.series_trim(re_phi, mag, 2.0 / width, K, re_phi)
    Kt = np.zeros(rows, dtype=np.int64)
    Fk = np.zeros((rows, int(Kfin.max())))
    for K, parts in out_Fk.items():
        for r, re_phi, mag in parts:
            Kt[r] = _pk.series_trim(re_phi, mag, 2.0 / width[r], K, re_phi)
            Fk[r, :K] = re_phi
    return mean, sd, lo, hi, Fk, Kt


#: the share of the COS target (W1 <= tolerance * std) the cdf table's interpolation may add
#: (:func:`table_cells`)
TABLE_W1_SHARE = 0.05


def table_cells(a, b, Fk, Kt, std, tolerance):
    """Cells M per row of the cdf table and their error bound: the fewest (a table size, 2^j or
    3 2^j, >= 256 and >= the row's terms, at most the core's ``CosDist`` table of >= 4 cells per
    term) whose cubic Hermite interpolation H keeps the table's W1 distance to the series' own
    cdf F within TABLE_W1_SHARE of the COS target ``tolerance * std``. Bound: on a cell of width
    h = L / M the Hermite cubic through the exact F and f = F' errs by f'''(xi) / 24 (x - x_j)^2
    (x - x_j+1)^2, so its integral over the cell is <= h^5 / 720 max_cell |f'''|; a cell's max |g|
    is <= its mean |g| + its integral of |g'|, hence W1 = int |H - F| <= h^4 / 720 (int |f'''| +
    h int |f^(4)|) <= h^4 / 720 sqrt(L) (||f'''||_2 + h ||f^(4)||_2) (Cauchy-Schwarz), and by
    Parseval on [a, b] ||f^(n)||_2^2 = L / 2 sum_k Fk_k^2 (k pi / L)^(2 n). (The former bound,
    L h^4 / 384 sum_k |Fk_k| (k pi / L)^3 -- the sup of |H - F| times L --, is ~20x larger on the
    conditioned pixels: 1536-2048 cells where 1024 now meet the same W1 share.) The batch's
    quantiles then differ from the core's (always >= 4 cells per term) by the two tables' errors
    (tests/test_mlx90640_batch.py). Returns (M, the W1 bound at M)."""
    L = b - a
    s6, s8 = np.empty(L.size), np.empty(L.size)
    _pk.derivative_square_sums(Fk, s6, s8)
    w = math.pi / L
    n3 = np.sqrt(0.5 * L * s6) * w ** 3          # ||f'''||_2
    n4 = np.sqrt(0.5 * L * s8) * w ** 4          # ||f^(4)||_2
    core = _power_of_two_at_least(4 * Kt)
    limit = TABLE_W1_SHARE * tolerance * std

    def bound(m):
        h = L / m
        return h ** 4 / 720.0 * np.sqrt(L) * (n3 + h * n4)

    # the fewest table sizes from the row's terms up (fewer cells would alias the series)
    M = np.minimum(_table_size_at_least(Kt), core)
    while True:
        more = (M < core) & (bound(M) > limit)
        if not more.any():
            break
        M = np.where(more, np.minimum(_table_size_at_least(M + 1), core), M)
    return M, bound(M)


def _power_of_two_at_least(x):
    """The least power of two >= x and >= 256 (CosDist's smallest table), per element (int64)."""
    e = np.ceil(np.log2(np.maximum(np.asarray(x, dtype=float), 256.0)))
    return (2 ** np.minimum(e, 62)).astype(np.int64)


def _table_size_at_least(x):
    """The least M = 2^j or 3 2^j >= x and >= 256, per element (int64): the table's real FFT has
    length 2 M, and pocketfft's radix-3 pass makes 3 2^j cheaper than the next 2^j (measured: a
    length-3072 rfft ~12 us, 4096 ~17 us, 2048 ~7.6 us)."""
    p = _power_of_two_at_least(x)
    three = 3 * (p // 4)                 # (3 2^j between p / 2 and p)
    return np.where((three >= np.maximum(np.asarray(x, dtype=float), 256.0)) & (three >= 256), three, p)


class RowLaws:
    """The exact method's law of every row's affine form (COS density at ``tolerance``):
    mean, std and quantiles as ``CosDist`` computes them (cdf table, cubic Hermite inversion with
    3 Newton steps), the table on the cells its error bound needs (:func:`table_cells`)."""

    def __init__(self, c, coef, kinds, k4s, tolerance):
        # (in row blocks: cache-sized temporaries, ~2x faster than one pass over 384 rows)
        parts = [_cos(c[i:i + _COS_LAW_ROWS], coef[i:i + _COS_LAW_ROWS], kinds, k4s, tolerance)
                 for i in range(0, c.size, _COS_LAW_ROWS)]
        self._set(c, np.sqrt(np.einsum("ij,ij->i", coef, coef)), parts, tolerance)

    @classmethod
    def of_series(cls, mean, std, parts, tolerance):
        """Laws from COS series already computed: ``parts`` [(a, b, Fk, Kt)] of consecutive rows."""
        out = cls.__new__(cls)
        out._set(mean, std, parts, tolerance)
        return out

    def _set(self, mean, std, parts, tolerance):
        self.mean, self.std = np.array(mean, dtype=float), np.asarray(std, dtype=float)
        if len(parts) == 1:          # (no copies)
            self.a, self.b, self.Fk, self.Kt = parts[0]
        else:
            kmax = max(p[2].shape[1] for p in parts)
            self.a, self.b, self.Kt = (np.concatenate([p[j] for p in parts]) for j in (0, 1, 3))
            self.Fk = np.concatenate([_pad(p[2], kmax) for p in parts])
        self.M, self.table_bound = table_cells(self.a, self.b, self.Fk, self.Kt, self.std, tolerance)

    def _table(self, m, r, buf):
        """The real FFT behind CosDist._table for rows r (all with M = m): (Z, h) -- the density on
        the grid x_j = a + j h is Re Z_j, the cdf j / m - Im Z_j (``pixel_kernels.table_quantiles``).
        ``buf``: (z, Z) work arrays of at least r.size rows, reused across row chunks (fresh
        ~1 MB temporaries cost page faults comparable to the arithmetic)."""
        n = r.size
        L = self.b[r] - self.a[r]
        K = min(self.Fk.shape[1], m)       # (the rows' coefficients beyond their own count are 0)
        # one real FFT of length 2m gives both of the core's transforms (half their work): z = the
        # even extension of the density's coefficients A_k (DCT-I, the real part) + the odd
        # extension of the cdf's sine coefficients B_k = A_k L / (k pi) (DST-I, minus the imaginary part)
        z, Z = buf[0][:n], buf[1][:n]
        _pk.table_input(self.Fk, r, L, m, K, z)      # (z[K:2m-K+1] stays 0)
        np.fft.rfft(z, axis=1, out=Z)
        return Z, L / m

    def quantile(self, q):
        """(rows, len(q)) quantiles (CosDist.quantile per row), per row chunk: its table's real FFT
        (:meth:`_table`), then the table, the cells bracketing q and the cubic Hermite inversion
        (``pixel_kernels.table_quantiles``)."""
        q = np.atleast_1d(np.asarray(q, dtype=float))
        out = np.empty((self.mean.size, q.size))
        for m in np.unique(self.M):
            m = int(m)
            rows = np.flatnonzero(self.M == m)
            step = min(rows.size, max(1, _TABLE_BUDGET // (m + 1)))      # (rows per chunk: cache-sized tables)
            buf = (np.zeros((step, 2 * m)), np.empty((step, m + 1), dtype=complex))
            res = np.empty((step, q.size))
            for s0 in range(0, rows.size, step):
                r = rows[s0:s0 + step]
                Z, h = self._table(m, r, buf)
                _pk.table_quantiles(Z, q, self.a[r], h, res[:r.size])
                out[r] = res[:r.size]
        return out


class Laws:
    """The exact method's law of each row of a :class:`Forms` (its affine form: the conversion's
    last step is a ``** 0.25`` or a mean of such, which the exact method does not apply exactly):
    ``mean``, ``std`` (rows,) and :meth:`quantile`. Rows are grouped by the sources their forms
    use (a step whose residual vanishes in some rows leaves a zero coefficient there)."""

    def __init__(self, x, tolerance=1e-6):
        n = x.A.shape[1]
        _, _, k4, kind = x.space.arrays(n)
        self.mean = x.c.copy()
        self.std = np.sqrt(x.var())
        self.groups = []
        for idx, cols in _groups(x):
            if cols.size < 2 or np.all(_al.IS_GAUSS[kind[cols]]):
                raise NotBatchable("a law of one source or of Gaussian sources only (closed form in the core)")
            self.groups.append((idx, RowLaws(x.c[idx], x.A[np.ix_(idx, cols)], kind[cols], k4[cols], tolerance)))

    def quantile(self, q):
        q = np.atleast_1d(np.asarray(q, dtype=float))
        out = np.empty((self.mean.size, q.size))
        for idx, law in self.groups:
            out[idx] = law.quantile(q)
        return out


def laws(x, tolerance=1e-6):
    """:class:`Laws` of the rows of ``x``."""
    return Laws(x, tolerance)


# --------------------------------------------------------------------------- conversion -----
#: the blocks' own sources in shared columns (:class:`_AuxRows`); False: a column per source (a test's reference)
SHARED_SLOTS = True


class _AuxRows:
    """Frames' auxiliary quantities (``mlx90640._Aux``, computed by the core on its uncertain
    values: the same numbers as the per-pixel path) seen by the rows of a batch: the rows of
    ``blocks[k]`` (a slice) see ``auxes[k]`` (the conditioned strata, the frames).

    A quantity that differs between blocks puts each block's sources (its stratum's emissivity,
    the residual of its 1 / emissivity, a frame's quantised words) in columns the blocks share:
    the s-th source a block's quantities use (in the order they are met, the same in every
    block: one code computed them) goes to slot column s. Rows of different blocks are never
    combined (every step works row by row; a pixel's strata are mixed as separate components and
    a broken pixel is corrected from its own block's rows), so a column only has to mean one
    source within a block. The conversion's matrices then have the columns one block uses
    (2 x 4 strata: 11 instead of 21), not all blocks' side by side, mostly zeros. The slots need
    sources of the same kind and cumulants in every block, and no block source may also be in a
    quantity common to all blocks; else (``SHARED_SLOTS`` False too) a column per source."""

    def __init__(self, auxes, space, blocks):
        self.mode = auxes[0].mode        # (one reading pattern: stacked_temperatures' callers group by it)
        names = ("kgain", "dta", "dv", "inv_em", "pix_os_cp", "cp_alpha", "ta_r", "ta", "vdd")
        kinds = {}
        for name in names:
            vals = [getattr(x, name) for x in auxes]
            v = vals[0]
            # (the same value in every block: the same object, or equal plain numbers -- each
            # stratum's _Aux computes its own floats for the quantities that do not depend on it)
            if all(u is v for u in vals) or all(isinstance(u, float) and u == v for u in vals):
                kinds[name] = "same"
            elif all(isinstance(u, float) for u in vals):
                kinds[name] = "floats"
            else:
                kinds[name] = "blocks"
        slots = self._slots(auxes, names, kinds) if SHARED_SLOTS and len(blocks) > 1 else None
        for name in names:
            vals = [getattr(x, name) for x in auxes]
            v = vals[0]
            if kinds[name] == "same":
                if _is_core_value(v):
                    v = Forms(space, np.zeros(space.rows), np.zeros((space.rows, 0)))._lift(v)
            elif kinds[name] == "floats":     # (plain numbers per block: per row)
                v = np.empty(space.rows)
                for blk, u in zip(blocks, vals):
                    v[blk] = u
            else:       # per block: each block's rows its value's terms
                terms = [self._terms(space, u, k, blocks, slots) if _is_core_value(u)
                         else (float(u), [], np.zeros(0)) for k, u in enumerate(vals)]
                c, A = np.empty(space.rows), np.zeros((space.rows, len(space.kind)))
                for blk, (c0, cols, a) in zip(blocks, terms):
                    c[blk] = c0
                    A[blk, cols] = a
                v = Forms(space, c, A)
            setattr(self, name, v)

    @staticmethod
    def _slots(auxes, names, kinds):
        """{(block, registry id): slot} for the sources of the per-block quantities, or None
        where they cannot share columns (class docstring)."""
        common, slots, count = set(), {}, [0] * len(auxes)
        for name in names:           # (in the order __init__ creates the columns)
            for k, x in enumerate(auxes[:1] if kinds[name] == "same" else auxes):
                u = getattr(x, name)
                if not _is_core_value(u):
                    continue
                _, a, o = u.form()
                sids = (o + a.nonzero()[0]).tolist()      # (source_ids' flatnonzero: ~5x the cost)
                if kinds[name] == "same":
                    common.update(sids)
                    continue
                for sid in sids:
                    if (k, sid) not in slots:
                        slots[(k, sid)] = count[k]      # (a block's slots in order: s after s - 1)
                        count[k] += 1
        if not slots or common.intersection(sid for _, sid in slots):
            return None
        # every slot's sources alike (kind, variance, cumulants): one gather per field
        ids = np.array([sid for _, sid in slots], dtype=np.int64)
        at = np.array(list(slots.values()), dtype=np.int64)
        first = np.zeros(max(count), dtype=np.int64)
        first[at[::-1]] = ids[::-1]          # (the first source met in each slot)
        for col in (REGISTRY.kind, REGISTRY.var, REGISTRY.k3, REGISTRY.k4):
            if not np.array_equal(col[ids], col[first[at]]):
                return None
        return slots

    @staticmethod
    def _terms(space, u, k, blocks, slots):
        """(constant, columns, coefficients) of block k's value ``u``: its sources' slot columns
        (:meth:`_slots`), or their own registry columns (``slots`` None)."""
        if slots is None:
            return _shared_terms(space, u)
        c, a, o = u.form()
        nz = np.flatnonzero(a)
        return float(c), [space.slot(slots[(k, int(o + i))], int(o + i), blocks[k]) for i in nz], a[nz]


def batch_temperatures(params, frame_words, quant_src, pixels, emissivity, tr, *, pattern=None, rule="gauss",
                       max_terms=None, combos=None):
    """To (degC) of ``pixels`` (all measured in the one subpage frame ``frame_words``: 834 words,
    floats or core uncertain values for the auxiliary words) as :class:`Forms`, one row per
    pixel: each pixel word read as word + ``quant_src`` (a core Source, one independent copy per
    pixel; None: no quantisation). ``emissivity`` / ``tr``: floats or core uncertain values;
    ``combos``: instead, [(emissivity, tr)] (the conditioned strata): one block of rows per
    combination, block k = the pixels with ``combos[k]`` (each block's forms use its own
    stratum's sources). One frame of :func:`stacked_temperatures`."""
    combos = [(emissivity, tr)] if combos is None else list(combos)
    return stacked_temperatures(params, [(frame_words, pixels)], quant_src, combos, pattern=pattern, rule=rule,
                                max_terms=max_terms)


def stacked_temperatures(params, parts, quant_src, combos, *, pattern=None, rule="gauss", max_terms=None):
    """:func:`batch_temperatures` of several frames in ONE conversion: ``parts`` [(frame_words,
    pixels)], ``combos`` [(emissivity, tr)]; block (f, k) of the rows = part f's pixels with
    combination k (frame-major), its rows ``T.blocks[f][k]`` (a slice). A conversion's Python work
    (~50 vectorised steps, the strata's ``_Aux`` on the core's values) is paid once, not per
    frame and stratum; every row's numbers are its own frame's and stratum's (the steps work
    row by row; per-block quantities are per-row constants or per-block forms). Runs
    ``mlx90640._Aux`` once per frame and combination and ``mlx90640._to_core`` once."""
    from sls_thermal_plant import mlx90640 as mlx

    auxes, blocks, words, pix_all = [], [], [], []
    start = 0
    for frame_words, pixels in parts:
        ctrl, sub = mlx.validate_frame(frame_words)
        mode = mlx._mode(ctrl, pattern)
        pix = np.asarray(pixels, dtype=np.int64)
        if np.any(mlx.pixel_subpage(pix, mode) != sub):
            raise mlx.Mlx90640Error(f"pixels not measured in subpage {sub}")
        w = np.array([float(frame_words[int(p)]) for p in pix])
        if quant_src is not None and np.any(np.abs(w + quant_src.mu - 32767.5) < 10.0 * quant_src.sigma):
            raise mlx.Mlx90640Error("an uncertain frame word reaches the two's-complement wrap-around at 32767.5")
        # (the frame's quantities once, only those of the emissivity / Tr per combination)
        first = mlx._Aux(params, frame_words, ctrl, sub, mode, *combos[0])
        auxes += [first] + [first.with_emissivity(em, t) for em, t in combos[1:]]
        blocks.append([slice(start + k * pix.size, start + (k + 1) * pix.size) for k in range(len(combos))])
        start += pix.size * len(combos)
        words.append(np.tile(w - np.where(w > 32767.5, 65536.0, 0.0), len(combos)))
        pix_all.append(np.tile(pix, len(combos)))
    space = Space(start, rule, max_terms)
    aux = _AuxRows(auxes, space, [b for bs in blocks for b in bs])
    c = np.concatenate(words)
    pix = np.concatenate(pix_all)
    if quant_src is None:
        raw = c
    else:
        j = space.own(quant_src)
        A = np.zeros((space.rows, j + 1))
        A[:, j] = quant_src.sigma
        raw = Forms(space, c + quant_src.mu, A)
    il = ((pix // mlx.COLUMNS) % 2).astype(float)
    conv = np.array([0.0, -1.0, 0.0, 1.0])[pix % 4] * (1.0 - 2.0 * il)
    T = mlx._to_core(params, aux, raw, params.alpha[pix], params.offset[pix], params.kta[pix], params.kv[pix],
                     il, conv)
    T.blocks = blocks
    return T


# ------------------------------------------------------------------------------ the tool -----
from .mlx90640_cli import METHOD_BATCH as METHOD_LABEL  # noqa: E402  (one label, the CLI's)


class _Provenance:
    def __init__(self, requested, fallback_reason=None):
        self.requested, self.fallback_reason = requested, fallback_reason


class _LevelTable:
    """The quantiles Q (pixels, levels) of every pixel at the sorted ``levels``; :meth:`at` gives
    the columns of asked levels (None if one is not tabulated). Every pixel's law is asked the
    same levels (the CLI, the benchmark): those columns are picked once per set of levels (cached
    by the levels' bytes), so 768 pixels x 101 levels cost no per-level Python work; the levels are
    checked (``check_quantile_levels``: a ValueError outside [0, 1]) when first asked, not per pixel."""

    def __init__(self, levels, Q):
        self.levels, self.Q = levels, Q
        self._cache = {}

    def at(self, qa):
        key = qa.tobytes()
        sub = self._cache.get(key, False)
        if sub is False:
            check_quantile_levels(qa)
            j = np.minimum(np.searchsorted(self.levels, qa), self.levels.size - 1)
            sub = self.Q[:, j] if np.array_equal(self.levels[j], qa) else None
            if len(self._cache) > 16:
                self._cache.clear()
            self._cache[key] = sub
        return sub


class PixelLaw:
    """One pixel's law from a batch: the exact method's mean, std and quantiles (precomputed at
    the levels the caller named; other levels computed on demand for this row). Light: 768 of
    them per batch, each asked its mean, std and quantiles (``__slots__``, one provenance object
    for the batch, mean / std from Python floats: ~2 us a pixel less than numpy scalars)."""
    __slots__ = ("_laws", "_row", "_table", "method", "provenance", "_mean", "_std")

    def __init__(self, laws, row, table, label=METHOD_LABEL, provenance=None, mean=None, std=None):
        self._laws, self._row, self._table = laws, row, table     # table: a _LevelTable
        self.method = label
        self.provenance = _Provenance("exact") if provenance is None else provenance
        self._mean = float(laws.mean[row]) if mean is None else mean
        self._std = float(laws.std[row]) if std is None else std

    def mean(self):
        return self._mean

    def std(self):
        return self._std

    def quantile(self, q):
        qa = np.asarray(q, dtype=float)
        flat = qa.reshape(-1)
        sub = self._table.at(flat)      # (it checks the levels)
        if sub is None:
            out = self._laws.row(self._row).quantile(flat)[0]
        else:
            out = sub[self._row].copy()       # (a copy: the caller may change it)
        return out if qa.ndim else float(out[0])

    def interval(self, p):
        return (self.quantile((1 - p) / 2), self.quantile((1 + p) / 2))


def _law_rows(c, A, var, kind, k4, tolerance):
    """RowLaws of rows (c, A) over columns (var, kind, k4), grouped by the columns used."""
    out = []
    for idx, cols in _row_groups(A, var, kind):
        if cols.size < 2 or np.all(_al.IS_GAUSS[kind[cols]]):
            raise NotBatchable("a law of one source or of Gaussian sources only (closed form in the core)")
        out.append((idx, RowLaws(c[idx], A[np.ix_(idx, cols)], kind[cols], k4[cols], tolerance)))
    return out


class _Collected:
    """mean / std per row and the quantile tables of every row of several frames' batches."""

    def __init__(self, n):
        self.mean = np.zeros(n)
        self.std = np.zeros(n)
        self.parts = []          # (rows of this collection, [(idx, RowLaws)])

    def add(self, rows, c, A, var, kind, k4, tolerance):
        self.mean[rows] = c
        self.std[rows] = np.sqrt((A * A) @ var)
        self.parts.append((rows, _law_rows(c, A, var, kind, k4, tolerance)))

    def add_series(self, rows, mean, std, parts, tolerance):
        """Rows whose COS series are already computed (the conditioned mixtures): ``parts``
        [(a, b, Fk, Kt)] of consecutive rows."""
        self.mean[rows] = mean
        self.std[rows] = std
        self.parts.append((rows, [(np.arange(rows.size), RowLaws.of_series(mean, std, parts, tolerance))]))

    def quantiles(self, q):
        out = np.empty((self.mean.size, q.size))
        for rows, groups in self.parts:
            for idx, law in groups:
                out[rows[idx]] = law.quantile(q)
        return out

    def row(self, i):
        for rows, groups in self.parts:
            for idx, law in groups:
                hit = np.flatnonzero(rows[idx] == i)
                if hit.size:
                    one = RowLaws.__new__(RowLaws)
                    j = int(hit[0])
                    one.mean, one.std = law.mean[j:j + 1], law.std[j:j + 1]
                    one.a, one.b, one.Fk, one.Kt, one.M, one.table_bound = (
                        law.a[j:j + 1], law.b[j:j + 1], law.Fk[j:j + 1], law.Kt[j:j + 1], law.M[j:j + 1],
                        law.table_bound[j:j + 1])
                    return one
        raise KeyError(i)


def _quantisation_dist():
    """U(-0.5, 0.5): a word's quantisation (each pixel's copy is its own column)."""
    from .mlx90640_cli import uniform_law
    return uniform_law(-0.5, 0.5)


def _row_selection(rows_px, mine, bad, index):
    """(position of each pixel in ``rows_px``, the rows of ``mine``'s measured pixels, their output
    indices): the same in every block of a frame."""
    pos = {p: i for i, p in enumerate(rows_px)}
    good = [p for p in mine if p not in bad]
    return pos, np.array([pos[p] for p in good], dtype=np.int64), np.array([index[p] for p in good], dtype=np.int64)


def _frame_rows(T, sel, nbs, index, rows):
    """The output rows of one block ``rows`` (a slice: a frame's pixels ``rows_px`` with one
    combination) of a stacked batch ``T`` (:func:`stacked_temperatures`), over the columns they
    use: [(output indices, c, A, var, kind, k4, err)] -- the measured pixels' own rows, and per
    broken / outlier pixel the mean of its neighbours' conversions (mlx90640's correction: shared
    sources add up, each neighbour's own sources -- its word, its steps' residuals -- stay
    apart). ``sel``: :func:`_row_selection` of the frame."""
    n = T.A.shape[1]
    cached = getattr(T, "_columns", None)     # (the blocks of a stacked batch share them)
    if cached is None or cached[0] != n:
        var, _, k4, kind = T.space.arrays(n)
        cached = T._columns = (n, var, k4, kind, T.space.err_matrix(n),
                               np.array([s is not None for s in T.space.shared[:n]], dtype=bool))
    _, var, k4, kind, err, shared = cached
    pos, r_good, out_good = sel
    cols = np.flatnonzero((T.A[rows] != 0.0).any(axis=0))
    T = Forms(T.space, T.c[rows], T.A[rows][:, cols])
    var, k4, kind, err, shared = var[cols], k4[cols], kind[cols], err[rows][:, cols], shared[cols]
    out = []
    if r_good.size:
        out.append((out_good, T.c[r_good], T.A[r_good], var, kind, k4, err[r_good]))
    own = ~shared
    for p, nb in nbs.items():
        r = [pos[j] for j in nb]
        total = 0.0
        for i in r:
            total = total + T.c[i]
        inv = 1.0 / len(nb)
        A1 = np.concatenate([T.A[r][:, shared].sum(axis=0) * inv] + [T.A[i, own] * inv for i in r])[None, :]
        e1 = np.concatenate([err[r[0], shared]] + [err[i, own] for i in r])[None, :]
        out.append((np.array([index[p]]), np.array([total * inv]), A1,
                    *(np.concatenate([a[shared]] + [a[own]] * len(r)) for a in (var, kind, k4)), e1))
    return out


def evaluate_pixels(params, frames, pixels, emissivity, tr, quant, quant_aux, options, levels, pattern=None,
                    rule="gauss", max_terms=None, condition=False):
    """The exact method's law of each of ``pixels`` (the CLI's inputs: ``emissivity`` / ``tr``
    (lo, hi) ranges or None, ``quant`` / ``quant_aux`` flags, ``options`` the exact method's),
    computed per frame on :class:`Forms` rows. Returns (laws, per_pixel): one :class:`PixelLaw`
    per pixel (None where the per-pixel path must be used: an approximation error above
    ``options.max_error`` with the Monte Carlo fallback on) and the indices of those pixels.
    ``condition``: the exact method conditioned on the uncertain emissivity / reflected temperature
    (:func:`conditioned_sources`, ``options.strata`` strata each; ``core.condition``): the
    conversion runs once per stratum combination, each pixel's law is the mixture's
    (:func:`mixture_series`). Raises :class:`NotBatchable` when a step is not vectorised."""

    from sls_thermal_plant import mlx90640 as mlx

    from .core import condition as _cond
    from .core.sources import make_source
    from .mlx90640_cli import Inputs, conditioned_sources

    src = Inputs(frames, {}, emissivity, tr, False, quant_aux, "uq")
    qsrc = make_source(_quantisation_dist()) if quant else None
    nodes = conditioned_sources(src) if condition else []
    combos, weights = [(src.emissivity, src.tr)], np.ones(1)
    if nodes:
        parts = {id(n): _cond.stratum_sources(n, options.strata) for n in nodes}
        combos, weights = [()], [1.0]
        for v in (src.emissivity, src.tr):
            alt = parts.get(id(v), [v])
            combos = [c + (a,) for c in combos for a in alt]
            weights = [w / len(alt) for w in weights for _ in alt]
        weights = np.array(weights)
    bad = set(params.brokenPixels) | set(params.outlierPixels)
    index = {p: i for i, p in enumerate(pixels)}
    col = _Collected(len(pixels))
    approx = np.zeros(len(pixels))
    info = [(mlx.validate_frame(f)[1], mlx._mode(mlx.validate_frame(f)[0], pattern)) for f in src.frames]
    # each pixel from the first frame of its subpage (mlx90640_pixels.pixel_temperatures)
    # (whole arrays: a Python call per pixel and frame cost ~3 ms of the 768-pixel batch)
    pix = np.asarray(pixels, dtype=np.int64)
    first = np.full(pix.size, -1)
    for i, (sub, mode) in reversed(list(enumerate(info))):
        first[mlx.pixel_subpage(pix, mode) == sub] = i
    if np.any(first < 0):
        raise mlx.Mlx90640Error(f"pixel {int(pix[np.argmax(first < 0)])} is not measured in the given frame(s)")
    jobs = []
    for k, f in enumerate(src.frames):
        mode = info[k][1]
        mine = pix[first == k].tolist()
        if not mine:
            continue
        nbs = {p: mlx._bad_neighbours(params, p, mode) for p in mine if p in bad}
        rows_px = sorted({p for p in mine if p not in bad} | {j for v in nbs.values() for j in v})
        jobs.append((f, mode, nbs, rows_px, _row_selection(rows_px, mine, bad, index)))
    # (conditioned: the core's product rule in every step, linearise.product_rule_steps) ONE
    # conversion of every frame and stratum combination (frames of one reading pattern), its
    # blocks of rows per frame and combination
    stacked = []
    for mode in dict.fromkeys(j[1] for j in jobs):
        mine_jobs = [j for j in jobs if j[1] == mode]
        T = stacked_temperatures(params, [(j[0], j[3]) for j in mine_jobs], qsrc, combos, pattern=pattern,
                                 rule="product" if nodes else rule, max_terms=max_terms)
        stacked += [(T, fb, j) for fb, j in zip(T.blocks, mine_jobs)]
    for T, frame_blocks, (_, _, nbs, _, sel) in stacked:
        per_combo = [_frame_rows(T, sel, nbs, index, blk) for blk in frame_blocks]
        if not nodes:
            for out, c, A, var, kind, k4, err in per_combo[0]:
                col.add(out, c, A, var, kind, k4, options.tolerance)
                approx[out] = np.abs(A * err).sum(axis=1)
            continue
        for g in range(len(per_combo[0])):          # (the same output rows in every combination)
            out = per_combo[0][g][0]
            comps = [row_terms(*pc[g][1:6]) for pc in per_combo]
            blocks = [mixture_series([tuple(v[i:i + _MIXTURE_ROWS] for v in cp) for cp in comps], weights,
                                     options.tolerance) for i in range(0, out.size, _MIXTURE_ROWS)]
            col.add_series(out, np.concatenate([b[0] for b in blocks]), np.concatenate([b[1] for b in blocks]),
                           [b[2:] for b in blocks], options.tolerance)
            approx[out] = sum(w * np.abs(pc[g][2] * pc[g][6]).sum(axis=1) for w, pc in zip(weights, per_combo))
    fall = []
    if options.fallback == "mc":
        fall = [i for i in range(len(pixels))
                if not math.isfinite(approx[i]) or approx[i] > options.max_error * max(col.std[i], 1e-300)]
    lv = np.unique(np.concatenate([np.asarray(levels, dtype=float), [0.005, 0.995, 0.05, 0.95]]))
    Q = col.quantiles(lv)
    table = _LevelTable(lv, Q)
    fall_set = set(fall)
    label = METHOD_LABEL if not nodes else f"{METHOD_LABEL[:-1]}, {_cond.describe(nodes, options.strata)})"
    prov, means, stds = _Provenance("exact"), col.mean.tolist(), col.std.tolist()
    laws = [None if i in fall_set else PixelLaw(col, i, table, label, prov, means[i], stds[i])
            for i in range(len(pixels))]
    return laws, fall
