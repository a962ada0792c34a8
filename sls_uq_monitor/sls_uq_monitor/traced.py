"""Traced exact analysis: ``analysis.loop_step`` run ONCE on tracer values, the recorded program
replayed on arrays (no ROS).

Tracing. ``loop_step`` (the control model and the PID, unchanged) runs on :class:`Lin` tracers:
affine expressions over a few *symbols* -- the loop's registers at the start of a tick (plant
state and every field of the PID state), the tick's measurement noise and the outputs of the
clips met so far. Constants that may differ between gain sets (Kp, Ki, Kd, the setpoint) are
:class:`Param` arrays with one entry per set, so one trace serves a whole batch. ``np.clip``,
``np.maximum`` / ``np.minimum`` with a constant record a clip (a new symbol); any other nonlinear
operation, a product of two uncertain values or a Python ``if`` on one raises :class:`TraceError`
(the caller then falls back to the core's value objects, and says so). The first tick is traced
separately (the PID has no previous error yet); every later tick runs the same program.

Exact analysis (``analysis.propagate(method="exact")``, by default :func:`propagate_tape`): the
tracer's *tape* -- every operation in the order the loop ran it (``Tracer.tape``) -- replayed
each tick by :func:`replay_tape` on numbers and the exact method's affine forms with the value
objects' own float operations and coefficient layout (forms of different layouts are added by
the core's own value arithmetic), each clip through ``clip_plan`` / ``apply_clip_plan`` (its new
source registered at the same point), the tick's noise from ``analysis.noise_sources`` as in the
object path. The forms, and so every result, are the objects' bit for bit for every noise
(``tests/test_traced.py``), without building their expression graph. The monitor's twin
(``twin.DistributionalTwin``) runs the same tape tick by tick.

Compiled single run (:func:`propagate_compiled`, ``analysis.propagate``'s default where it
applies): for a noise of one new normal or uniform source per term and tick
(``traced_batch._noise_model``) the traced program's ``n`` ticks run in ONE compiled pass
(``batch_kernels.single_run``) on dense coefficient rows over the run's sources -- each tick's
outputs composed as a small matrix times the registers' rows -- every clip by the core's closed
form through the batch's own compiled kernels (``batch_kernels._clip`` / ``_corners`` /
``_select``: ``clip.clip_plan``'s closed branch, its plan kinds and error units), its new sources
registered afterwards in one block (``SourceRegistry.add_block``, in the tape's order). Equal to
the tape to rounding (every statistic <= 1e-12, measured ~3e-14: ``tests/test_traced_compiled.py``);
where a clip would leave the closed form (quadrature, more than the core's 3 exact uniform terms)
it raises :class:`NotCompiled` before registering anything and the tape runs, labelled. The trace
is cached per (loop_step, model, PID values).

Composed rows (:func:`propagate_traced`, ``traced="rows"``): the same forms as dense
coefficient rows -- every register one row, one tick a few array operations -- each clip through
``clip.clip_plan`` on the composed form. Equal to the objects only to rounding, and the exact
method takes decisions from bounds on those coefficients (how many COS terms, whether a clip's
residual passes its threshold), so for noises whose clips need quadrature results can differ by
far more than rounding (measured up to 6e-5, ``bench_traced --paths-only``); ~3e-14 for the
paper's noises. It is ~1.1-1.35x faster than the tape where the clips have closed forms (a few
matrix products against the tape's ~27 elementwise operations per tick) and no faster where they
need quadrature (which dominates): not the default, since only the tape is exact for every
noise. A noise over sources seen before (a per-run term shared by every tick) is more
coefficients on those sources in both.

The results are the core's: ``error[k]`` / ``power[k]`` are ``core.evaluate`` results of
``UncertainValue`` objects that carry the form only (graph op ``traced``; power: a ``clip`` node
over the unclamped form, so its exact law keeps the point masses at the clamp): the sample
evaluators cannot replay them.

Batched over gain sets: :func:`propagate_gains` (``traced_batch``).
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time

import numpy as np

from sls_pid_controller.pid import PidState

from . import core as uq
from .core import clip as _clip
from .core.forms import BLOCK, lin_comb
from .core.graph import TRACED_OP
from .core.linearise import RESIDUAL_ERR_UNIT
from .core.sources import KIND_CODES, LAZY_RESIDUAL, REGISTRY
from .core.value import from_form

_INF = math.inf
#: Dense rows reach back at most this many source ids for a noise source created before the run.
MAX_BACK = 8192


class TraceError(TypeError):
    """The loop uses an operation the tracer cannot record (the caller falls back)."""


# ------------------------------------------------------------------------------ tracers -----
class Param:
    """A constant with one value per gain set (shape (m,)): arithmetic with numbers and Params;
    comparisons answer only when every set agrees."""
    __slots__ = ("v",)
    __array_ufunc__ = None      # ndarray op Param -> Param's reflected op

    def __init__(self, v):
        self.v = np.asarray(v, dtype=float)

    @staticmethod
    def _val(o):
        if type(o) is Param:
            return o.v
        if isinstance(o, (int, float, np.floating, np.integer)) and not isinstance(o, bool):
            return float(o)
        return None

    def _bin(self, o, fn):
        ov = Param._val(o)
        if ov is None:
            return NotImplemented
        return Param(fn(self.v, ov))

    def __add__(self, o):
        return self._bin(o, lambda a, b: a + b)

    def __radd__(self, o):
        return self._bin(o, lambda a, b: b + a)

    def __sub__(self, o):
        return self._bin(o, lambda a, b: a - b)

    def __rsub__(self, o):
        return self._bin(o, lambda a, b: b - a)

    def __mul__(self, o):
        return self._bin(o, lambda a, b: a * b)

    def __rmul__(self, o):
        return self._bin(o, lambda a, b: b * a)

    def __truediv__(self, o):
        return self._bin(o, lambda a, b: a / b)

    def __rtruediv__(self, o):
        return self._bin(o, lambda a, b: b / a)

    def __neg__(self):
        return Param(-self.v)

    def _cmp(self, o, fn):
        ov = Param._val(o)
        if ov is None:
            return NotImplemented
        r = fn(self.v, ov)
        if r.all():
            return True
        if not r.any():
            return False
        raise TraceError("a comparison of a PID constant differs between gain sets")

    def __gt__(self, o):
        return self._cmp(o, np.greater)

    def __ge__(self, o):
        return self._cmp(o, np.greater_equal)

    def __lt__(self, o):
        return self._cmp(o, np.less)

    def __le__(self, o):
        return self._cmp(o, np.less_equal)

    def __bool__(self):
        return self._cmp(0.0, np.not_equal)

    def __float__(self):
        if self.v.size == 1:
            return float(self.v[0])
        raise TraceError("a PID constant that differs between gain sets was used as a float")


def _const(o):
    """A number or Param -> its value (float or (m,) array); None for anything else."""
    return Param._val(o)


class Lin:
    """A traced value: ``const + sum_s terms[s] * symbol_s`` (coefficients: floats or (m,)
    arrays). Created by :class:`Tracer`; arithmetic is exact symbolic algebra on affine
    expressions (and one entry on the tracer's tape), clips become new symbols of the tracer."""
    __slots__ = ("const", "terms", "tr", "i")

    def __init__(self, tr, const, terms, op=None):
        self.tr = tr
        self.const = const
        self.terms = terms
        # the operation that made it, on the tracer's tape (see :func:`replay_tape`)
        self.i = tr.record(op) if op is not None else -1

    # affine arithmetic
    def _add(self, o, sign):
        if type(o) is Lin:
            t = dict(self.terms)
            for s, c in o.terms.items():
                t[s] = t[s] + c * sign if s in t else c * sign
            return Lin(self.tr, self.const + o.const * sign, t, ("add" if sign > 0 else "sub", self.i, o.i))
        k = _const(o)
        if k is None:
            return NotImplemented
        return Lin(self.tr, self.const + k * sign, self.terms, ("addc" if sign > 0 else "subc", self.i, k))

    def __add__(self, o):
        return self._add(o, 1.0)

    __radd__ = __add__

    def __sub__(self, o):
        return self._add(o, -1.0)

    def __rsub__(self, o):
        k = _const(o)
        if k is None:
            return NotImplemented
        return Lin(self.tr, k - self.const, {s: -c for s, c in self.terms.items()}, ("rsubc", self.i, k))

    def __neg__(self):
        return Lin(self.tr, -self.const, {s: -c for s, c in self.terms.items()}, ("neg", self.i))

    def __pos__(self):
        return self

    def __mul__(self, o):
        k = _const(o)
        if k is None:
            if type(o) is Lin:
                raise TraceError("product of two uncertain values (not affine)")
            return NotImplemented
        return Lin(self.tr, self.const * k, {s: c * k for s, c in self.terms.items()}, ("mulc", self.i, k))

    __rmul__ = __mul__

    def __truediv__(self, o):
        k = _const(o)
        if k is None:
            if type(o) is Lin:
                raise TraceError("division by an uncertain value (not affine)")
            return NotImplemented
        return Lin(self.tr, self.const / k, {s: c / k for s, c in self.terms.items()}, ("divc", self.i, k))

    def __rtruediv__(self, o):
        raise TraceError("division by an uncertain value (not affine)")

    def __pow__(self, o):
        raise TraceError("power of an uncertain value (not affine)")

    def __bool__(self):
        raise TraceError("Python truth value of an uncertain value")

    def _cmp(self, o):
        raise TraceError("comparison of an uncertain value")

    __lt__ = __le__ = __gt__ = __ge__ = _cmp
    __hash__ = object.__hash__

    def __float__(self):
        raise TraceError("an uncertain value was used as a float")

    # numpy: clip / maximum / minimum with constant bounds
    def clip(self, lo=None, hi=None, out=None, **kwargs):
        if out is not None:
            raise TraceError("np.clip with out=")
        return self.tr.clip(self, lo, hi)

    def __array_function__(self, func, types, args, kwargs):
        if func is np.clip and args and args[0] is self and not kwargs.get("out"):
            lo = args[1] if len(args) > 1 else kwargs.get("a_min", kwargs.get("min"))
            hi = args[2] if len(args) > 2 else kwargs.get("a_max", kwargs.get("max"))
            return self.tr.clip(self, lo, hi)
        raise TraceError(f"numpy function {getattr(func, '__name__', func)} on an uncertain value")

    def __array_ufunc__(self, ufunc, method, *inputs, **kwargs):
        if method != "__call__" or kwargs.get("out") is not None:
            raise TraceError(f"np.{ufunc.__name__}.{method} on an uncertain value")
        name = ufunc.__name__
        if name in ("maximum", "minimum", "fmax", "fmin") and len(inputs) == 2:
            x, y = inputs
            if type(x) is not Lin:
                x, y = y, x
            if type(y) is Lin:
                raise TraceError(f"np.{name} of two uncertain values")
            if name in ("maximum", "fmax"):
                return self.tr.clip(x, y, None)
            return self.tr.clip(x, None, y)
        if name == "clip" and len(inputs) == 3 and inputs[0] is self:
            return self.tr.clip(self, inputs[1], inputs[2])
        binary = {"add": lambda a, b: a + b, "subtract": lambda a, b: a - b,
                  "multiply": lambda a, b: a * b, "true_divide": lambda a, b: a / b}
        if name in binary and len(inputs) == 2:
            a, b = inputs
            a = Param(a) if isinstance(a, np.ndarray) else a
            b = Param(b) if isinstance(b, np.ndarray) else b
            return binary[name](a, b)
        if name == "negative":
            return -self
        raise TraceError(f"np.{name} on an uncertain value (not traced)")


class Tracer:
    """Symbols of one traced tick: registers 0..R-1, the noise R, then the clips."""

    def __init__(self, n_registers):
        self.R = n_registers
        self.n_symbols = n_registers + 1
        self.clips = []          # (symbol, input Lin, lo, hi)
        # every operation in the order the loop ran it (the value objects' order): (kind, args)
        self.tape = []

    def record(self, op):
        self.tape.append(op)
        return len(self.tape) - 1

    def symbol(self, s):
        return Lin(self, 0.0, {s: 1.0}, ("sym", s))

    def clip(self, x, lo, hi):
        if type(x) is not Lin:
            raise TraceError("clip of a non-traced value")
        raw = (lo, hi)
        lo = -_INF if lo is None else _const(lo)
        hi = _INF if hi is None else _const(hi)
        if lo is None or hi is None:
            raise TraceError("clip with uncertain bounds")
        if not x.terms:    # a constant: clipped exactly
            return Lin(self, np.minimum(np.maximum(x.const, lo), hi), {}, ("clip", x.i) + raw)
        s = self.n_symbols
        self.n_symbols += 1
        self.clips.append((s, x, lo, hi))
        return Lin(self, 0.0, {s: 1.0}, ("clip", x.i) + raw)


@dataclasses.dataclass
class Program:
    """One traced tick: the clips in order and the outputs (next registers, error, power)."""
    R: int
    clips: list
    outputs: list            # Lin per output: registers 0..R-1, error, power
    n_symbols: int
    tape: list = dataclasses.field(default_factory=list)   # Tracer.tape (replay_tape)


def _flatten_state(state):
    return [getattr(state, f.name) for f in dataclasses.fields(state)]


def _as_lin(tr, v):
    if type(v) is Lin:
        return v
    k = _const(v)
    if k is None:
        raise TraceError(f"loop output of type {type(v).__name__}")
    return Lin(tr, k, {}, ("const", k))


def trace_tick(model, pid, step, x_symbol=True, state_symbols=True):
    """Trace one tick of ``step(model, pid, x, state, noise)`` -> Program. Registers are symbols
    (``x_symbol`` / ``state_symbols``) or the initial values (``model.x0`` / a fresh PidState,
    whose ``prev_error`` is None)."""
    names = [f.name for f in dataclasses.fields(PidState)]
    tr = Tracer(1 + len(names))
    x = tr.symbol(0) if x_symbol else model.x0
    state = PidState(**{n: tr.symbol(1 + i) for i, n in enumerate(names)}) if state_symbols else PidState()
    x1, state1, e, p = step(model, pid, x, state, tr.symbol(tr.R))
    regs = [x1] + _flatten_state(state1)
    outputs = [_as_lin(tr, v) for v in regs + [e, p]]
    return Program(tr.R, tr.clips, outputs, tr.n_symbols, tr.tape)


def trace_loop(model, pid, loop_step=None):
    """Trace the first and a general tick of ``loop_step`` -> (first Program, general Program).
    ``pid``: the PidConfig (its fields may be :class:`Param`)."""
    if loop_step is None:
        from .analysis import loop_step
    return [trace_tick(model, pid, loop_step, x_symbol=False, state_symbols=False),
            trace_tick(model, pid, loop_step)]


# ------------------------------------------------------------------------- tape replay -----
def _form_add(x, y, sign):
    """x + sign*y on numbers / forms (c, a, o), as ``UncertainValue.__add__`` / ``__sub__`` /
    ``__radd__`` / ``__rsub__`` compute them (the same float operations in the same order)."""
    fx, fy = type(x) is tuple, type(y) is tuple
    if fx and fy:
        (cx, ax, ox), (cy, ay, oy) = x, y
        c = cx + cy if sign > 0 else cx - cy
        if ox == oy and ax.shape[0] == ay.shape[0]:   # the core's fast path: the same layout
            return c, (ax + ay if sign > 0 else ax - ay), ox
        # other layouts: the core's own combination (its layout rule), as UncertainValue.__add__
        a, o = lin_comb(ax, ox, 1.0, ay, oy, 1.0 if sign > 0 else -1.0)
        return c, a, o
    if fx:
        return (x[0] + y if sign > 0 else x[0] - y), x[1], x[2]
    if fy:
        if sign > 0:
            return y[0] + x, y[1], y[2]
        return x - y[0], -y[1], y[2]
    return x + y if sign > 0 else x - y


def replay_tape(tape, symbols):
    """Run a tracer's tape on numbers and the exact method's affine forms ``(c, a, o)`` (``a``
    over source ids o, o+1, ...): every operation as the core's value objects do it -- the same
    float operations in the same order, the same coefficient layout (the core's own addition for
    forms of different layouts), each
    clip through ``clip.clip_plan`` / ``clip.apply_clip_plan`` (its new source registered at the
    same point) -- so the forms are bit for bit the objects' forms, without building their graph.
    ``symbols``: symbol -> number or form. Returns the value of every tape entry."""
    vals = []
    for op in tape:
        kind = op[0]
        if kind == "sym":
            v = symbols[op[1]]
        elif kind == "const":
            v = op[1]
        else:
            x = vals[op[1]]
            if kind == "add" or kind == "sub":
                v = _form_add(x, vals[op[2]], 1.0 if kind == "add" else -1.0)
            elif kind == "addc":
                v = (x[0] + op[2], x[1], x[2]) if type(x) is tuple else x + op[2]
            elif kind == "subc":
                v = (x[0] - op[2], x[1], x[2]) if type(x) is tuple else x - op[2]
            elif kind == "rsubc":
                v = (op[2] - x[0], -x[1], x[2]) if type(x) is tuple else op[2] - x
            elif kind == "neg":
                v = (-x[0], -x[1], x[2]) if type(x) is tuple else -x
            elif kind == "mulc":
                k = op[2]
                v = (x[0] * k, x[1] * k, x[2]) if type(x) is tuple else x * k
            elif kind == "divc":
                if type(x) is tuple:
                    k = 1.0 / op[2]          # the core multiplies by the reciprocal
                    v = (x[0] * k, x[1] * k, x[2])
                else:
                    v = x / op[2]
            elif kind == "clip":
                lo_f, hi_f = _clip.clip_bounds(op[2], op[3])
                if type(x) is tuple:
                    plan = _clip.clip_plan(x[0], x[1], x[2], lo_f, hi_f)
                    u = _clip.apply_clip_plan(plan, (None, lo_f, hi_f))
                    v = u.form()
                else:
                    v = float(min(max(x, lo_f), hi_f))
            else:
                raise TraceError(f"unknown tape operation {kind!r}")
        vals.append(v)
    return vals


# ------------------------------------------------------------------------ exact replay -----
def _scalar(v):
    """A traced coefficient (float or 1-element array) as a float (the single-set replay)."""
    return float(v) if not isinstance(v, np.ndarray) else float(v.reshape(-1)[0])


def _width(base):
    """Columns of a dense row at ``base``: up to the registry's next id, rounded up to a block
    (the core's layout)."""
    w = REGISTRY.n - base
    return w + (-w) % BLOCK


class UnsupportedNoise(TraceError):
    """A tick's noise uses a source older than the rows' base (``offset``: its block)."""

    def __init__(self, msg, offset):
        super().__init__(msg)
        self.offset = offset


def _matrices(prog):
    """A program's linear maps as float arrays (single set): per distinct clip input its weights
    over the symbols and constant; the outputs' weight matrix and constants."""
    def vec(lin):
        w = np.zeros(prog.n_symbols)
        for s, c in lin.terms.items():
            w[s] = _scalar(c)
        return w, _scalar(lin.const)
    inputs, index = [], {}
    clips = []
    for s, lin, lo, hi in prog.clips:
        if id(lin) not in index:
            index[id(lin)] = len(inputs)
            inputs.append(vec(lin))
        clips.append((s, index[id(lin)], _scalar(lo), _scalar(hi)))
    outs = [vec(lin) for lin in prog.outputs]
    W = np.array([w for w, _ in outs])
    C = np.array([c for _, c in outs])
    # the power output as a clip symbol (weight 1, constant 0): its exact law is the clipped one
    power_clip = None
    wp, cp = outs[prog.R + 1]
    nz = np.flatnonzero(wp)
    if cp == 0.0 and nz.size == 1 and wp[nz[0]] == 1.0:
        power_clip = next((i for i, cl in enumerate(clips) if cl[0] == nz[0]), None)
    return inputs, clips, W, C, power_clip


def replay_tick(prog, reg, reg_c, base, nv):
    """One tick of a program (``_matrices``) on the exact method's forms: registers ``reg``
    (rows dense at ``base``) and ``reg_c`` (constants), the tick's noise ``nv``. Each clip is
    linearised by ``clip.clip_plan`` (its new source registered as the object path does).
    Returns (output rows, output constants, the power clip's (c, row, lo, hi) or None)."""
    inputs, clips, W, C, power_clip = prog
    R = reg_c.shape[0]
    width = _width(base)
    spare = width + BLOCK * (1 + 3 * len(clips) // BLOCK)   # room for the clips' new sources (<= 3 each)
    S = np.zeros((W.shape[1], spare))
    consts = np.zeros(W.shape[1])
    S[:R, :reg.shape[1]] = reg
    consts[:R] = reg_c
    consts[R], S[R, :width] = _noise_row(nv, base, width)
    seen = {}
    for s, j, lo, hi in clips:
        if j not in seen:
            w, c0 = inputs[j]
            w_now = _width(base)
            seen[j] = (c0 + float(w @ consts), w @ S[:, :w_now])
        c, row = seen[j]
        plan = _clip.clip_plan(c, row, base, lo, hi)
        consts[s] = _apply_plan(plan, base, S[s])
    width = _width(base)
    vals = W @ S[:, :width]
    cs = C + W @ consts
    pc = None
    if power_clip is not None:
        c, row = seen[clips[power_clip][1]]
        pc = (c, row, clips[power_clip][2], clips[power_clip][3])
    return vals, cs, pc


def replay_exact(model, pid, terms, n, noise_sources=None, base=None):
    """Replay the traced loop for ``n`` ticks on the exact method's affine forms.

    Returns per tick ``(error (c, row), power (c, row), power clip (c, row, lo, hi) or None)``
    and the base source id of the rows. Raises TraceError when tracing or the noise is not
    supported."""
    if noise_sources is None:
        from .analysis import noise_sources
    from .analysis import total
    progs = [_matrices(p) for p in trace_loop(model, pid)]
    R = 1 + len(dataclasses.fields(PidState))
    if base is None:
        base = REGISTRY.n - REGISTRY.n % BLOCK
    reg = np.zeros((R, 0))
    reg_c = np.zeros(R)
    out = []
    for k in range(n):
        nv = total(noise_sources(terms))
        vals, cs, pc = replay_tick(progs[0 if k == 0 else 1], reg, reg_c, base, nv)
        out.append(((float(cs[R]), vals[R]), (float(cs[R + 1]), vals[R + 1]), pc))
        reg, reg_c = vals[:R], cs[:R]
    return out, base


def _noise_row(nv, base, width):
    """(const, dense row of ``width``) of one tick's noise (an UncertainValue or a number)."""
    row = np.zeros(width)
    if not isinstance(nv, uq.UncertainValue):
        return float(nv), row
    c, a, o = nv.form()
    if o < base and np.any(a[:base - o]):
        first = o + int(np.flatnonzero(a[:base - o])[0])
        raise UnsupportedNoise(f"a tick's noise involves source {first}, created before the analysis",
                               first - first % BLOCK)
    if o < base:
        a, o = a[base - o:], base
    row[o - base:o - base + a.shape[0]] = a
    return c, row


def _apply_plan(plan, base, row):
    """Write a clip plan's coefficients into ``row`` (dense at ``base``, zeros, long enough),
    registering its new source if any; returns the constant."""
    kind = plan[0]
    if kind == "value":
        row[:plan[2].shape[0]] = plan[2]
        return plan[1]
    if kind == "bound":
        row[REGISTRY.add_phantom(plan[2]) - base] = 1.0
        return plan[1]
    row[:plan[2].shape[0]] = plan[2]
    if kind == "phantom":
        row[REGISTRY.add_phantom(plan[4]) - base] = 1.0
    else:
        for sid, k in _clip.plan_sources(plan):
            row[sid - base] = k
    return plan[1]


def _value(c, row, base, op=TRACED_OP, args=(None,)):
    return from_form(c, row, base, op, args)


def tape_program(prog):
    """A traced tick for :func:`replay_tape`: (tape, output tape indices, the power clip's input
    index or None, its (lo, hi) bounds as floats)."""
    outs = [lin.i for lin in prog.outputs]
    op = prog.tape[outs[-1]]
    if op[0] == "clip":
        return prog.tape, outs, op[1], _clip.clip_bounds(op[2], op[3])
    return prog.tape, outs, None, None


def _tape_value(v):
    """A tape result (number or form) as the Propagation's value (a number or an UncertainValue
    that carries its form only)."""
    return from_form(*v, TRACED_OP, (None,)) if type(v) is tuple else v


def replay_tape_run(model, pid, terms, n, noise_sources=None, loop_step=None):
    """``n`` ticks of the loop by its tape (:func:`replay_tape`): the first tick's program (fresh
    PID memory) then the general one, each tick's noise from ``analysis.noise_sources`` as the
    object path makes it -- so every form, and every source registered on the way (noise, clip
    phantoms / residuals), is the value objects' bit for bit. Returns per tick (error value,
    power value); power as a ``clip`` node over its unclamped form when the loop clips it last
    (its exact law keeps the point masses at the clamp, as ``np.clip`` on the objects)."""
    from . import analysis
    noise_sources = analysis.noise_sources if noise_sources is None else noise_sources
    step = analysis.loop_step if loop_step is None else loop_step
    progs = [tape_program(trace_tick(model, pid, step, state_symbols=False)),
             tape_program(trace_tick(model, pid, step))]
    R = 1 + len(dataclasses.fields(PidState))
    regs = [model.x0] + [0.0] * (R - 1)     # the first program reads only x (PidState() inside)
    out = []
    for k in range(n):
        nv = analysis.total(noise_sources(terms))
        tape, outs, power_in, bounds = progs[0 if k == 0 else 1]
        symbols = dict(enumerate(regs))
        symbols[R] = nv.form() if type(nv) is uq.UncertainValue else nv
        vals = replay_tape(tape, symbols)
        regs = [vals[i] for i in outs[:R]]
        error, power = vals[outs[R]], vals[outs[R + 1]]
        if power_in is not None and type(power) is tuple and type(vals[power_in]) is tuple:
            power = from_form(*power, "clip", (_tape_value(vals[power_in]),) + bounds)
        else:
            power = _tape_value(power)
        out.append((_tape_value(error), power))
    return out


def propagate_tape(scenario, method_options, terms, n, pid=None):
    """The exact method's Propagation through the tracer's tape (:func:`replay_tape_run`): the
    value objects' forms and sources bit for bit, so their results bit for bit, without building
    the expression graph. TraceError when the loop cannot be traced."""
    from .analysis import LazyResults, Propagation
    t0 = time.perf_counter()
    model = scenario.control_model()
    pid = scenario.pid if pid is None else pid
    REGISTRY.align()   # the same bits whatever this process computed before (SourceRegistry.align)
    ticks = replay_tape_run(model, pid, terms, n)
    errors, powers = [t[0] for t in ticks], [t[1] for t in ticks]

    def evaluator(values):
        return lambda k: uq.evaluate(values[k], method="exact", **method_options)

    res = Propagation(scenario, "exact", LazyResults(n, evaluator(errors)), LazyResults(n, evaluator(powers)),
                      0.0, {}, (errors, powers))
    res.error[n - 1].cdf(0.0), res.power[n - 1].cdf(0.0)
    res.runtime_s = time.perf_counter() - t0
    return res


def propagate_traced(scenario, method_options, terms, n, pid=None):
    """The exact method's Propagation through the traced program (see the module docstring).
    ``method_options``: keyword arguments of ``core.evaluate``. TraceError when unsupported."""
    from .analysis import LazyResults, Propagation
    t0 = time.perf_counter()
    model = scenario.control_model()
    pid = scenario.pid if pid is None else pid
    REGISTRY.align()   # the same bits whatever this process computed before (SourceRegistry.align)
    try:
        ticks, base = replay_exact(model, pid, terms, n)
    except UnsupportedNoise as exc:
        # a per-run source shared by every tick, created before the run: rows from its block on
        # (again, with new sources), unless that is a long way back
        if REGISTRY.n - exc.offset > MAX_BACK:
            raise
        ticks, base = replay_exact(model, pid, terms, n, base=exc.offset)

    def err_value(k):
        c, row = ticks[k][0]
        return _value(c, row, base)

    def pow_value(k):
        (c, row), pc = ticks[k][1], ticks[k][2]
        if pc is None:
            return _value(c, row, base)
        ci, ri, lo, hi = pc
        return _value(c, row, base, "clip", (_value(ci, ri, base), lo, hi))

    evals = [LazyResults(n, err_value), LazyResults(n, pow_value)]

    def evaluator(values):
        return lambda k: uq.evaluate(values[k], method="exact", **method_options)

    res = Propagation(scenario, "exact", LazyResults(n, evaluator(evals[0])),
                      LazyResults(n, evaluator(evals[1])), 0.0, {}, tuple(evals))
    res.error[n - 1].cdf(0.0), res.power[n - 1].cdf(0.0)
    res.runtime_s = time.perf_counter() - t0
    return res


# ------------------------------------------------------------------- the compiled single run -----
class NotCompiled(Exception):
    """The compiled single run does not reproduce this analysis (the reason): the tape runs it."""


#: Traced programs as the compiled run's arrays, by (loop_step, repr(model), repr(pid)): the trace
#: is a function of exactly these (``trace_loop`` runs ``loop_step`` on the frozen model and PID
#: config; repr keeps every float's bits, -0.0 included). Oldest entry dropped beyond _PROGRAMS_MAX.
_PROGRAMS: dict = {}
_PROGRAMS_MAX = 32
#: (loop_step, model, pid, entry) of the last lookup, when model and pid are frozen dataclasses:
#: the same objects again hit without their repr (~25 us a call)
_LAST_PROGRAM: list = []


def program_arrays(prog):
    """One traced Program as ``batch_kernels.single_run``'s arrays (W, C, win, c0, csym, cin, lo,
    hi, pc) and its power clip's bounds (lo, hi) or None; (None, None) where a clip's input reads
    a clip's output (single_run's clip inputs read only the registers and the noise)."""
    inputs, clips, W, C, power_clip = _matrices(prog)
    if any(np.any(w[prog.R + 1:]) for w, _ in inputs):
        return None, None
    arrs = (np.ascontiguousarray(W), np.ascontiguousarray(C),
            np.array([w for w, _ in inputs]).reshape(len(inputs), W.shape[1]),
            np.array([c for _, c in inputs], dtype=float),
            np.array([cl[0] for cl in clips], dtype=np.int64), np.array([cl[1] for cl in clips], dtype=np.int64),
            np.array([cl[2] for cl in clips], dtype=float), np.array([cl[3] for cl in clips], dtype=float),
            -1 if power_clip is None else int(power_clip))
    bounds = None if power_clip is None else (clips[power_clip][2], clips[power_clip][3])
    return arrs, bounds


def _frozen(obj) -> bool:
    return getattr(getattr(type(obj), "__dataclass_params__", None), "frozen", False)


def _program_arrays(model, pid, loop_step):
    """(first, general) program as ``batch_kernels.single_run``'s arrays (W, C, win, c0, csym,
    cin, lo, hi, pc) and each one's power clip bounds (lo, hi) or None -- arrays None where a clip's
    input reads a clip's output; cached (``_PROGRAMS``)."""
    last = _LAST_PROGRAM
    if last and last[0] is loop_step and last[1] is model and last[2] is pid:
        return last[3]   # the same frozen objects as the last call (Scenario.control_model's)
    key = (loop_step, repr(model), repr(pid))
    hit = _PROGRAMS.get(key)
    if hit is None:
        out = [program_arrays(prog) for prog in trace_loop(model, pid, loop_step)]
        if any(arrs is None for arrs, _ in out):
            out = [(None, None), (None, None)]
        if len(_PROGRAMS) >= _PROGRAMS_MAX:
            del _PROGRAMS[next(iter(_PROGRAMS))]
        hit = _PROGRAMS[key] = out
    if _frozen(model) and _frozen(pid):
        _LAST_PROGRAM[:] = (loop_step, model, pid, hit)
    return hit


#: Row buffers of earlier compiled runs (E, P and PI of one run in one array): a run's rows are
#: ~2 MB for 200 ticks, and fresh pages cost more than the kernel (measured: 0.7 ms kernel, +1.1
#: ms page faults). A buffer is reused only when nothing else refers to it (every row view of a
#: Propagation holds its base), so no live result ever sees its rows overwritten.
_BUFFERS: list = []
_BUFFERS_MAX = 4


def _row_buffer(size):
    """A float array of at least ``size`` no live object refers to (from ``_BUFFERS`` if one is
    free, else new)."""
    for i in range(len(_BUFFERS)):
        # references: the list's and getrefcount's argument only
        if _BUFFERS[i].shape[0] >= size and sys.getrefcount(_BUFFERS[i]) == 2:
            return _BUFFERS[i]
    buf = np.empty(size)
    if len(_BUFFERS) >= _BUFFERS_MAX:
        _BUFFERS.pop(0)
    _BUFFERS.append(buf)
    return buf


#: The compiled run's noise by error terms (``_compiled_noise``); the terms are kept as keys, so
#: an equal key is the same distribution objects. Oldest entry dropped beyond _NOISE_MAX.
_NOISE: dict = {}
_NOISE_MAX = 32


def _compiled_noise(terms):
    """(per term (mean, std, is_uniform), the registry rows of the run's kinds of source, their
    Source objects) when every term is one new normal or uniform source per tick
    (``traced_batch._noise_model``, which probes ``analysis.noise_sources``), else None. The rows
    and objects are those of the probe's sources, kept as data (the probe's ids go with its
    analysis): row j < len(terms) a noise source of term j, then a clip residual, a phantom;
    cached per terms."""
    try:
        key = tuple(terms)
        hit = _NOISE.get(key)
    except TypeError:           # (a sample array's term is not hashable)
        key, hit = None, None
    if hit is not None:
        return hit
    from .traced_batch import _noise_model
    noise = _noise_model(terms) if terms else None
    if not noise:
        return None
    sids = [t[3] for t in noise]
    # per kind: var, k3, k4, err, kind, slo, shi, unif, grp (as SourceRegistry.add / add_phantom)
    extra = ((1.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (KIND_CODES["residual"], KIND_CODES["phantom"]),
             (-_INF, 0.0), (_INF, 0.0), (0.0, 0.0), (-1, -1))
    rows = tuple(np.array([col[s] for s in sids] + list(more))
                 for col, more in zip((REGISTRY.var, REGISTRY.k3, REGISTRY.k4, REGISTRY.err, REGISTRY.kind,
                                       REGISTRY.slo, REGISTRY.shi, REGISTRY.unif, REGISTRY.grp), extra))
    objs = np.array([REGISTRY.sources[s] for s in sids] + [LAZY_RESIDUAL, None], dtype=object)
    hit = ([t[:3] for t in noise], rows, objs)
    if key is not None:
        if len(_NOISE) >= _NOISE_MAX:
            del _NOISE[next(iter(_NOISE))]
        _NOISE[key] = hit
    return hit


def _register_block(ncol, code, col_err, rows, objs):
    """Register the compiled run's ``ncol`` new sources in one block (``SourceRegistry.add_block``)
    in the run's order: a noise column as the source ``analysis.noise_sources`` makes for its
    term, a clip residual as ``clip.plan_sources`` makes it (ResidualSource(err_unit, "clip"), its
    object made on first access), a phantom as ``add_phantom`` (``rows`` and ``objs`` of
    ``_compiled_noise``). Returns the first id."""
    code = code[:ncol]
    nt = rows[0].shape[0] - 2
    idx = np.where(code >= 0, code, nt - 1 - code)        # noise terms, then residual (-1), phantom (-2)
    columns = [r[idx] for r in rows]
    # err: the kernel's for the clips' sources (a residual's beyond its unit, added as clip_plan)
    err = col_err[:ncol]
    columns[3] = np.where(code >= 0, columns[3], np.where(code == -1, RESIDUAL_ERR_UNIT + err, err))
    return REGISTRY.add_block(columns, objs[idx].tolist())


def propagate_compiled(scenario, method_options, terms, n, pid=None):
    """The exact method's Propagation by ONE compiled pass (``batch_kernels.single_run``): the
    traced program's ticks on dense coefficient rows over the run's sources, every clip by the
    core's closed form through the batch's own compiled kernels, the new sources registered in
    one block afterwards. The forms are the tape's to rounding (every statistic within 1e-12,
    ``tests/test_traced_compiled.py``). NotCompiled (nothing registered for the run) where it
    does not apply: a noise that is not one new normal or uniform source per term and tick
    (``traced_batch._noise_model``), or a tick whose clip the core would not linearise in closed
    form; TraceError when the loop cannot be traced."""
    from . import analysis
    from . import batch_kernels as _k
    from .core.forms import BLOCK as _B
    t0 = time.perf_counter()
    model = scenario.control_model()
    pid = scenario.pid if pid is None else pid
    compiled_noise = _compiled_noise(terms)
    if compiled_noise is None:
        raise NotCompiled("the noise is not one new normal or uniform source per term and tick")
    noise, noise_rows, noise_objs = compiled_noise
    (p0, b0), (p1, b1) = _program_arrays(model, pid, analysis.loop_step)
    if p0 is None:
        raise NotCompiled("a clip's input reads a clip's output")
    # every tick at most its noise terms and one source per clip: rows packed, a block each
    per_tick = len(noise) + max(p0[4].shape[0], p1[4].shape[0])
    w = per_tick * np.arange(1, n + 1)
    size = int((w + (-w) % _B).sum())
    rows = _row_buffer(3 * size)
    E, P, PI = rows[:size], rows[size:2 * size], rows[2 * size:3 * size]
    Ec, Pc, PIc = np.empty(n), np.empty(n), np.empty(n)
    off, width = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
    code = np.empty(n * per_tick, dtype=np.int64)
    col_err = np.empty(n * per_tick)
    mu = np.array([t[0] for t in noise], dtype=float)
    sd = np.array([t[1] for t in noise], dtype=float)
    unif = np.array([1.0 if t[2] else 0.0 for t in noise])
    R = p1[0].shape[0] - 2
    # from fresh registers: no columns before the run's, the last registers not kept
    start = (np.zeros((R, 0)), np.zeros(R), np.zeros(0), np.zeros(0), np.zeros((R, 0)), np.zeros(R))
    ncol, tick, fail = _k.single_run(n, mu, sd, unif, *p0, *p1, E, Ec, P, Pc, PI, PIc, off, width, code, col_err,
                                     _B, *start)
    if fail:
        raise NotCompiled(f"tick {tick}: a clip's form leaves the core's closed form")
    REGISTRY.align()   # the run's sources from a block start, as the tape's (SourceRegistry.align)
    base = _register_block(ncol, code, col_err, noise_rows, noise_objs)

    def cols(k):
        w = int(width[k])
        return slice(int(off[k]), int(off[k]) + w + (-w) % _B)

    def err_value(k):
        return _value(Ec[k], E[cols(k)], base)

    def pow_value(k):
        bounds = b0 if k == 0 else b1
        row = P[cols(k)]
        if bounds is None:
            return _value(Pc[k], row, base)
        return _value(Pc[k], row, base, "clip", (_value(PIc[k], PI[cols(k)], base),) + bounds)

    evals = [analysis.LazyResults(n, err_value), analysis.LazyResults(n, pow_value)]

    def evaluator(values):
        return lambda k: uq.evaluate(values[k], method="exact", **method_options)

    res = analysis.Propagation(scenario, "exact", analysis.LazyResults(n, evaluator(evals[0])),
                               analysis.LazyResults(n, evaluator(evals[1])), 0.0, {}, tuple(evals))
    res.error[n - 1].cdf(0.0), res.power[n - 1].cdf(0.0)
    res.runtime_s = time.perf_counter() - t0
    return res
