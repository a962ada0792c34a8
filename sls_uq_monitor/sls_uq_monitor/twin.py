"""The distributional twin of the live loop: the control model + PID on the core's uncertain values.

``DistributionalTwin(scenario)`` starts from the scenario's initial state (plant state ``x0``,
fresh PID memory). ``advance()`` runs ONE closed-loop tick with ``analysis.loop_step`` -- the same
function the live nodes' models and the offline Monte Carlo run -- on new, independent
measurement-noise sources, one per per-tick term of the camera's noise model
(``Scenario.assumed_error_terms``: the per-frame error eps_t the monitor assumes -- its
``noise_model``, by default the camera's -- and when configured the ROI mean of the per-pixel noise
and of the rounding), exactly as ``analysis.propagate`` does; a per-run term
(``ErrorTerm.per_run``: the emissivity / reflected temperature of ``noise: mlx90640``) is ONE
source per run (``reset`` starts a run), added at every tick and never merged, so the twin keeps
its correlation across ticks (the PID cannot remove such an offset; only many runs show its
spread). Cost: a per-run source is the run's oldest id, so the coefficient vectors (dense by id)
span every id created since the run began -- a per-tick cost that grows with the run's length
(~5.1 ids per tick), unlike per-tick-only noise. Measured (scenario mlx90640, 2 shared cores): span
1536 / 6144 / 15232 at ticks 300 / 1200 / 3000; ~2 ms per tick over ticks 1-300, ~12 ms at
1500-1700, ~45 ms at 2400-3000 (mostly the clamp's statistics over the span). Fine for runs of a
few thousand ticks; re-homing a per-run source to a new id at a merge is not implemented. It returns the
tick's tracking error E_k and laser power P_k as uncertain values; ``evaluate`` turns them into distributions with the chosen method
(``exact`` default, ``ttr``, ``mc``).

Bounded cost (a tick's cost must not grow with the run's length)
-----------------------------------------------------------------
The closed loop is stable (spectral radius 0.97 per tick for the paper's scenario), so the weight
of an old noise draw in today's state decays geometrically. Every ``merge_every`` ticks the twin
keeps the newest ``window`` noise sources exactly and replaces everything older -- old noise
sources, the clip linearisation's residual and phantom sources, and the aggregates of the previous
merge -- by a few new independent aggregate sources:

* the core's ``merge.merge_state`` does it: the state's merged part is written as uncorrelated
  components (SVD), its Gaussian part replaced exactly, its non-Gaussian components by
  cumulant-matched aggregates (``merge.aggregate_components``), the state's covariance exact;
* **error bound** (W1, rigorous, see ``core.merge``): the merge adds zero-variance *phantom*
  sources whose coefficients the loop propagates like the state, so ``truncation_bound(y)`` (sum
  over the twin's truncation phantoms of |coefficient| * error unit) bounds the merging's effect
  on y at any later tick; the approximation errors of merged clip phantoms / residuals are
  carried by separate phantoms (``approximation_carry``), so the core's own ``error_estimate``
  of a result stays an upper estimate.
* With Gaussian noise the merge is exact (bound 0), so the default window is small there (16);
  otherwise it is 256 (bound ~5e-4 degC on the paper-uniform error).

Memory: the twin releases (``core.forms.release_sources``) every registry source it created that
its state no longer uses, one merge after merging it away -- so the registry's live sources, and its
storage, stay bounded over an arbitrarily long run. Values returned by ``advance()`` stay evaluable
until the merge after next (at least ``merge_every`` ticks); evaluating an older one raises
``sources.ReleasedSourceError`` instead of giving a wrong distribution.

Evaluators (``evaluator=``, what ran in ``self.evaluator``)
-------------------------------------------------------
* ``compiled`` (default, method ``exact``): the ``traced`` evaluator's programs, each tick ONE
  compiled call (``batch_kernels.single_run``, the compiled analysis' kernel, started from the
  registers' rows): the tick's outputs composed as small matrices times the registers' rows,
  every clip by the core's closed form (``clip.clip_plan``'s closed branch), its new sources
  registered after the call in the tape's order. Equal to the tape to rounding (every
  distribution statistic <= 1e-12, measured <= 2.3e-13; the error bounds, sums of far-tail
  estimates, <= 1e-9 of the std: ``tests/test_twin_compiled.py``). A tick outside that closed
  form -- a noise that is not one new normal / uniform source per term (per-run terms, Laplace,
  empirical ...), a state over other source kinds, a clip the core would integrate by
  quadrature -- runs on the tape, and ``self.evaluator`` says how many did and why (``compiled
  (tape on 80 of 150 ticks: a noise that is not normal or uniform)``). The latest tick's error
  and power, when all their live terms are Gaussian, get their law in closed form from one
  compiled pass over the form (``twin_kernels.gaussian_form``): the core's result objects and
  provenance, bit for bit.
* ``traced`` (method ``exact``; the reference and fallback of ``compiled``): the loop's step functions (``analysis.loop_step``, and
  :func:`bad_frame_step` for a bad frame) are traced ONCE on ``traced.Lin`` tracers (the same
  trace ``analysis.propagate`` uses); every tick replays the tracer's *tape* on the registers'
  affine forms (``traced.replay_tape``): the value objects' own float operations in their order,
  their coefficient layout, each clip through ``core.clip.clip_plan`` with its new source
  registered at the same point -- so the twin's forms, merges and every published statistic are
  the object twin's bit for bit (``tests/test_twin_traced.py``), without building an expression
  graph. Three programs: the first good tick (no previous error yet), later good ticks, a bad
  frame. The noise sources (per-tick and per-run), the window / merge (``core.merge``, on values
  made from the forms) and the release of merged-away sources are the object twin's.
  Its values carry their form only (graph op ``traced``): the ``mc`` / ``ttr`` methods cannot
  replay them.
* ``objects``: ``loop_step`` on the core's value objects every tick. Used for the methods that
  replay the expression graph (``ttr``, ``mc``, the exact method's ``fallback='mc'``) and when the
  loop cannot be traced; ``self.evaluator`` then says ``'objects (traced fallback: <reason>)'``.

Measured (``python -m sls_uq_monitor.monitor_bench``, the evaluators in one run): the traced
tick itself is ~1.25x cheaper than the objects' (its clips' linearisation and the new sources are
the same work), the compiled one ~1.5x cheaper than the traced (paper-gaussian: advance() p50
240 vs 376 us, load ~4; the rest is the noise source, the registry and Python around the call).

Pure Python, no ROS.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sls_pid_controller.pid import PidState

from . import analysis
from . import core as uq
from . import traced as _traced
from .core import clip as _clip
from .core.affine_law import IS_GAUSS, READS_TABLE
from .core.forms import BLOCK, release_sources
from .core.graph import TRACED_OP
from .core.merge import error_contribution, merge_state
from .core.linearise import RESIDUAL_ERR_UNIT
from .core.result import ClippedDist, NormalDist, Provenance, stamp
from .core.sources import KIND_CODES, REGISTRY, ResidualSource, group_source
from .core.value import from_form
from .scenario import Scenario

#: The twin's own defaults for the core's evaluation options (where the method has the option):
#: never the (slow) Monte Carlo fallback online -- the exact estimate is reported instead -- and
#: fewer Monte Carlo samples per tick than an offline evaluation.
ONLINE_DEFAULTS = {"fallback": None, "samples": 10_000}
#: The core's methods a tick can afford (qmc replays the graph ~10^6 times: for few-source values offline).
ONLINE_METHODS = tuple(m for m in uq.METHODS if m != "qmc")
DEFAULT_WINDOW_GAUSSIAN = 16
DEFAULT_WINDOW = 256
DEFAULT_MERGE_EVERY = 64
_REGISTERS = 3   # x, PidState.integral, PidState.prev_error: the loop's state between ticks


#: The twin's evaluators: ``compiled`` runs the loop's traced program as one compiled call per
#: tick where its closed form applies, else the tape; ``traced`` replays the traced tape on the
#: affine forms (both method exact only); ``objects`` runs ``loop_step`` on the core's value objects.
EVALUATORS = ("compiled", "traced", "objects")


def _gaussian(terms) -> bool:
    """Every error term normal (the twin's Gaussian window, its closed-form laws)."""
    return all(getattr(getattr(t.distribution, "dist", None), "name", "") == "norm" for t in terms)


_KERNELS: list = []


def _kernels():
    """(``batch_kernels``, ``twin_kernels``), imported on first use (numba's import: a twin of
    another method never pays it), then returned from here (an import statement in a function
    costs ~4 us per call, several per tick)."""
    if not _KERNELS:
        from . import batch_kernels, twin_kernels
        _KERNELS.extend((batch_kernels, twin_kernels))
    return _KERNELS


def bad_frame_step(model, pid, x, state, noise, safe_power):
    """The controller's rule for a frame it cannot use (``advance(bad_frame=True)``): it commands
    ``safe_power`` and keeps its PID memory; the error is what a good frame would have shown.
    Same signature as ``analysis.loop_step`` (plus the power), so the tracer records it too."""
    error = pid.setpoint - (model.output(x) + noise)
    return model.step(x, safe_power), state, error, safe_power


def _as_form(v):
    """A number or an uncertain value's affine form (c, a, o)."""
    return v.form() if type(v) is uq.UncertainValue else v


def _value(v):
    """A number or form (c, a, o) as the twin returns it: a number or an UncertainValue that
    carries the form only (graph op ``traced``)."""
    return from_form(*v, TRACED_OP, (None,)) if type(v) is tuple else v


def _output_deps(prog):
    """Per output of a traced Program, the bit mask of the tick's input symbols (registers 0..R-1,
    the noise R) it depends on, through the clips too (structurally: the tape gives a form for an
    output iff one of these inputs is a form)."""
    inputs = prog.R + 1
    clip_deps = {}

    def deps(lin):
        m = 0
        for sym in lin.terms:
            m |= (1 << sym) if sym < inputs else clip_deps[sym]
        return m
    for sym, lin, _, _ in prog.clips:
        clip_deps[sym] = deps(lin)
    return tuple(deps(lin) for lin in prog.outputs)


#: the noise kinds the compiled tick takes (its kernel draws a new normal or uniform column)
_NOISE_KINDS = (KIND_CODES["norm"], KIND_CODES["uniform"])
#: the kinds its closed form covers (its kernel reads a column's variance and uniform flag only)
_COMPILED_KINDS = np.zeros(16, dtype=bool)
_COMPILED_KINDS[list(_NOISE_KINDS) + [KIND_CODES["residual"], KIND_CODES["phantom"]]] = True


class TwinError(ValueError):
    """The scenario cannot be handled by the twin; ``parameter`` names the culprit."""

    def __init__(self, parameter: str, message: str):
        super().__init__(message)
        self.parameter = parameter


@dataclass
class TickValues:
    tick: int
    error: object   # UncertainValue (or float without noise)
    power: object


def _build_tables(lo: int, hi: int) -> None:
    """The cf tables of the sources lo..hi-1 (a merge's aggregates) that the exact method reads
    from one, built now -- in the merge, after the tick's outputs are published -- instead of in
    the next tick's first law: a gamma aggregate's table and its cumulant series took ~25 ms there,
    the p99 of a 1000-tick run."""
    for g in _groups(lo, hi, READS_TABLE):
        group_source(g).cf_table()


def _groups(lo: int, hi: int, mask) -> set:
    """The source groups of the sources lo..hi-1 whose kind ``mask`` (indexed by kind code) selects."""
    kinds = np.asarray(REGISTRY.kind[lo:hi])
    return set(np.asarray(REGISTRY.grp[lo:hi])[mask[kinds]].tolist())


def _prepare_noise_terms(terms) -> None:
    """Check that the core can propagate every term (finite mean and variance) and build now, at
    start-up, what every tick's source of a term's law shares (one Source object per law): its cf
    table and quadrature nodes. Built in the first ticks' laws and clamps instead, they took ~0.4 s
    (a Weibull's table) and ~50 ms (a mixture's nodes): a 64 Hz run's first 25 frames."""
    for term in terms:
        try:
            probe = uq.source(term.distribution)
        except (ValueError, TypeError) as exc:
            raise TwinError("noise", f"the measurement noise ({term.what}) cannot be propagated: {exc}") from exc
        ids = probe.source_ids()
        lo, hi = min(ids), max(ids) + 1
        _build_tables(lo, hi)
        for g in _groups(lo, hi, ~IS_GAUSS):
            group_source(g).nodes()
        release_sources(ids)


class DistributionalTwin:
    """See the module docstring."""

    def __init__(self, scenario: Scenario, method: str = "exact", window: int = 0,
                 merge_every: int = DEFAULT_MERGE_EVERY, noise_terms=None, evaluator: str = "compiled",
                 **options):
        """``options``: the core's evaluation options (``core.evaluate`` keywords, e.g. size,
        samples, seed, tolerance); those of other methods are ignored, defaults are the core's
        except ``ONLINE_DEFAULTS``. With ``mc``, tick k uses seed ``seed + k``. ``noise_terms``:
        the measurement error terms the twin assumes (default: the scenario's
        ``assumed_error_terms``, i.e. the monitor's noise_model or else the camera's noise).
        ``evaluator``: ``traced`` (default) or ``objects`` (module docstring); what runs is in
        ``self.evaluator`` (``'objects (traced fallback: <reason>)'`` when the trace cannot be used)."""
        if evaluator not in EVALUATORS:
            raise TwinError("evaluator", f"evaluator must be one of {', '.join(EVALUATORS)} (got {evaluator!r})")
        if method not in ONLINE_METHODS:
            raise TwinError("method", f"method must be one of {', '.join(ONLINE_METHODS)} (got {method!r})")
        try:
            self.options = uq.options_for(method, **{**ONLINE_DEFAULTS, **options})
        except (TypeError, ValueError) as exc:
            bad = next((k for k in options if k in str(exc)), "method")
            raise TwinError(bad, str(exc)) from exc
        if merge_every < 1:
            raise TwinError("merge_every", f"merge_every must be >= 1 (got {merge_every})")
        self.scenario = scenario
        self.model = scenario.control_model()
        self.pid = scenario.pid
        self.method = method
        try:
            self.noise_terms = tuple(scenario.assumed_error_terms() if noise_terms is None else noise_terms)
        except ValueError as exc:
            raise TwinError("noise_model", str(exc)) from exc
        gaussian = _gaussian(self.noise_terms)
        self.window = int(window) if window else (DEFAULT_WINDOW_GAUSSIAN if gaussian else DEFAULT_WINDOW)
        if self.window < 1:
            raise TwinError("window", f"window must be >= 1 (got {window})")
        self.merge_every = int(merge_every)
        _prepare_noise_terms(self.noise_terms)
        self._label, self._programs, self._compiled = self._trace(evaluator)
        # the exact method's plain options (no conditioning, no Monte Carlo fallback): the latest
        # tick's Gaussian values get their law in closed form (evaluate)
        self._closed_form = (evaluator == "compiled" and self._compiled is not None
                             and self.options.params().get("condition_on", 0) is None)
        self._gaussian_noise = gaussian   # (other noise: no tick's law is Gaussian, none is tried)
        self.reset()

    def _trace(self, evaluator):
        """(label, programs, compiled): the traced tick programs (first good tick, later good
        ticks, bad frame) as ``traced.tape_program`` tuples, or None with the reason the value
        objects run instead; for ``compiled`` also each program's ``single_run`` arrays, its power
        clip's bounds and :func:`_output_deps` (None with the reason when it cannot be compiled)."""
        if evaluator == "objects":
            return "objects", None, None
        if self.method != "exact":
            return f"objects (traced fallback: method {self.method!r} replays the expression graph)", None, None
        if self.options.params().get("fallback") is not None:
            return "objects (traced fallback: fallback='mc' needs the expression graph)", None, None
        from .analysis import loop_step
        safe = self.scenario.safe_power
        try:
            progs = (_traced.trace_tick(self.model, self.pid, loop_step, state_symbols=False),
                     _traced.trace_tick(self.model, self.pid, loop_step),
                     _traced.trace_tick(self.model, self.pid,
                                        lambda m, p, x, st, n: bad_frame_step(m, p, x, st, n, safe)))
        except _traced.TraceError as exc:
            return f"objects (traced fallback: {exc})", None, None
        tapes = tuple(_traced.tape_program(p) for p in progs)
        if evaluator == "traced":
            return "traced", tapes, None
        compiled = []
        for p in progs:
            arrs, bounds = _traced.program_arrays(p)
            if arrs is None:
                return "traced (compiled fallback: a clip's input reads a clip's output)", tapes, None
            compiled.append((arrs, bounds, _output_deps(p)))
        return "compiled", tapes, tuple(compiled)

    @property
    def evaluator(self) -> str:
        """What runs the ticks: ``compiled``, ``traced`` (the tape), ``objects``, with the fallback
        and its reason when one ran -- for ``compiled``, how many ticks the tape ran and why the
        last of them did (e.g. ``compiled (tape on 3 of 500 ticks: a noise that is not normal or
        uniform)``)."""
        if self._compiled is None or not self.tape_ticks:
            return self._label
        return (f"compiled (tape on {self.tape_ticks} of {self.tape_ticks + self.compiled_ticks} ticks: "
                f"{self.fallback_reason})")

    # ------------------------------------------------------------------------------------------
    def reset(self):
        self.tick = 0                 # ticks advanced so far (the next advance is tick `self.tick`)
        self._x = self.model.x0
        self._state = PidState()
        # traced evaluator: the registers (plant state, PID integral, previous error), each a
        # number or the exact method's affine form (c, a, o)
        self._regs = [self.model.x0, 0.0, 0.0]
        self._pid_fresh = True    # no good frame yet: PidState() memory (no previous error)
        self._noise_ids: list[int] = []        # exact per-tick noise sources, oldest first
        # a new run: per-run terms (ErrorTerm.per_run) get new draws, one source each for the run,
        # shared by every tick and never merged (a merged copy would lose its correlation with the
        # ticks still to come)
        self._run_terms = tuple(t.next_run() for t in self.noise_terms)
        self._run_ids: list[int] = []
        self._handles: dict[int, object] = {}  # source id -> its uncertain value (mu + sigma Z)
        self._kept_info: dict[int, tuple] = {}  # source id -> merge cache (h - mu node, ...)
        self._trunc_ids: set[int] = set()      # phantoms carrying the truncation bound
        self._carry_ids: set[int] = set()      # phantoms carrying merged approximation errors
        self._prev_trunc_ids: set[int] = set()  # ... of the merge before
        self._prev_carry_ids: set[int] = set()
        self._owned: list[int] = []            # registry ids created by this twin, not yet released
        self._to_release: list[int] = []       # ids merged away at the latest merge (see _merge)
        self.merges = 0
        self._latest = (None, None)   # the latest tick's (error, power) and its power's clip parts
        self._clip_parts = None
        self.compiled_ticks = 0   # ticks the compiled evaluator ran, and those it left to the tape
        self.tape_ticks = 0
        self.fallback_reason = None
        REGISTRY.align()   # the same bits whatever this process computed before (SourceRegistry.align)

    def advance(self, merge: bool = True, bad_frame: bool = False) -> TickValues:
        """One closed-loop tick on a new noise source; returns the tick's (error, power).

        ``bad_frame=True`` mirrors what the controller does with a frame it cannot use: it
        commands ``safe_power`` and leaves its PID memory untouched, so the twin advances the plant
        on that constant power and keeps its PID state; the returned error is still the error a
        good frame would have shown (setpoint minus the noisy measurement), the power the constant.

        Then merges old sources when due (every ``merge_every`` ticks). ``merge=False`` leaves a
        due merge to :meth:`merge_if_due`, so an online user can publish the tick's distributions
        first and do the merge (~1 ms) off the latency path; the next ``advance`` merges anyway
        if it was not done, so the state stays bounded."""
        self.merge_if_due()   # one left over by advance(merge=False)
        reg = REGISTRY
        n0 = reg.n
        sources = analysis.noise_sources(self._run_terms)
        sids = []
        for term, v in zip(self._run_terms, sources):
            sid = int(v.source_ids()[0])
            sids.append(sid)
            if not term.per_run:
                self._noise_ids.append(sid)
            elif sid in self._handles:
                continue                       # the run's source, already tracked
            else:
                self._run_ids.append(sid)
            self._handles[sid] = v
        noise = analysis.total(sources)
        # (the clips' remainders independent of the tick's noise: the merges and the compiled laws
        # take independent sources and the per-tick cost stays flat; README "exact" says what
        # that costs a heavy-tailed noise's power band)
        with _clip.independent_remainders():
            if self._programs is not None:
                self._clip_parts = None
                error, power = self._advance_traced(noise, sids, bad_frame)
                self._latest = (error, power)
            elif bad_frame:
                self._x, self._state, error, power = bad_frame_step(self.model, self.pid, self._x, self._state,
                                                                    noise, self.scenario.safe_power)
            else:
                self._x, self._state, error, power = analysis.loop_step(self.model, self.pid, self._x,
                                                                        self._state, noise)
        self._owned.extend(range(n0, reg.n))
        out = TickValues(self.tick, error, power)
        self.tick += 1
        if merge:
            self.merge_if_due()
        return out

    def _advance_traced(self, noise, sids, bad_frame):
        """One tick through the traced program: compiled (:meth:`_advance_compiled`) where it
        applies, else its tape (``traced.replay_tape``) on the registers' affine forms -- the
        objects' operations, clip plans and new sources in the same order, so the same bits --
        without building the expression graph."""
        which = 2 if bad_frame else (0 if self._pid_fresh else 1)
        if self._compiled is not None:
            out = self._advance_compiled(which, sids)
            if out is not None:
                self.compiled_ticks += 1
                if not bad_frame:
                    self._pid_fresh = False
                return out
            self.tape_ticks += 1
        tape, outs, power_in, bounds = self._programs[which]
        symbols = {0: self._regs[0], 1: self._regs[1], 2: self._regs[2], _REGISTERS: _as_form(noise)}
        vals = _traced.replay_tape(tape, symbols)
        if not bad_frame:
            self._pid_fresh = False
        self._regs = [vals[i] for i in outs[:_REGISTERS]]
        error, power = vals[outs[_REGISTERS]], vals[outs[_REGISTERS + 1]]
        error = _value(error)
        if power_in is not None and type(power) is tuple and type(vals[power_in]) is tuple:
            # a clip node over the unclamped form, as np.clip makes: its exact law keeps the clamp's masses
            inner = _value(vals[power_in])
            power = from_form(*power, "clip", (inner,) + bounds)
            self._clip_parts = (power, inner) + bounds
        else:
            power = _value(power)
        return error, power

    def _advance_compiled(self, which, sids):
        """One tick of program ``which`` in ONE compiled call (``batch_kernels.single_run`` from
        the registers' rows: the analysis' kernel, its clips the core's closed form) and its new
        sources registered after it, in the tape's order (a residual as ``clip.plan_sources``
        makes it, a phantom as ``add_phantom``). Equal to the tape to rounding (every published
        statistic <= 1e-12, ``tests/test_twin_compiled.py``). None (nothing registered, the tape
        runs the tick; ``self.fallback_reason`` says why) where it does not apply: a per-run or
        non-normal/uniform noise, a form over other source kinds, a register below the registry's
        dense range, or a clip outside the closed form."""
        reg = REGISTRY
        nt = len(sids)
        nid = reg.n - nt     # the tick's noise sources: the newest ids, in term order
        if sids != list(range(nid, reg.n)):
            self.fallback_reason = "a per-run noise source"
            return None
        handles = self._handles
        mu = np.empty(nt)
        sd = np.empty(nt)
        unif = np.empty(nt)
        kinds = reg.kind[nid:reg.n]
        for t, sid in enumerate(sids):
            if kinds[t] not in _NOISE_KINDS:
                self.fallback_reason = "a noise that is not normal or uniform"
                return None
            cn, an, on = handles[sid].form()
            mu[t], sd[t], unif[t] = cn, an[sid - on], kinds[t] == _NOISE_KINDS[1]
        regs = self._regs
        o = nid - nid % BLOCK
        mask = 1 << _REGISTERS        # the inputs that are forms: the noise, registers below
        for i in range(_REGISTERS):
            r = regs[i]
            if type(r) is tuple:
                mask |= 1 << i
                if r[2] < o:
                    o = r[2]
        if o < reg.base:
            self.fallback_reason = "a state below the registry's dense range"
            return None
        # (every id the rows span, used or not: a released one of another kind is a fallback too)
        if not _COMPILED_KINDS[reg.kind[o:nid]].all():
            self.fallback_reason = "a state over sources other than normal, uniform or a clip's"
            return None
        arrs, bounds, deps = self._compiled[which]
        m0 = nid - o
        reg0 = np.zeros((_REGISTERS, m0))
        reg_c = np.empty(_REGISTERS)
        for i in range(_REGISTERS):
            r = regs[i]
            if type(r) is tuple:
                j = r[2] - o
                w = min(r[1].shape[0], m0 - j)   # (beyond: the block's zeros past the noise)
                reg0[i, j:j + w] = r[1][:w]
                reg_c[i] = r[0]
            else:
                reg_c[i] = r
        cap = m0 + nt + arrs[4].shape[0]    # at most one new source per clip
        wk = cap + (-cap) % BLOCK
        rows = np.empty(3 * wk)
        consts = np.empty(3)
        cols = np.empty(2, dtype=np.int64)
        code = np.empty(cap, dtype=np.int64)
        col_err = np.empty(cap)
        reg_out = np.zeros((_REGISTERS, wk))
        reg_c_out = np.empty(_REGISTERS)
        ncol, _, fail = _kernels()[0].single_run(
            1, mu, sd, unif, *arrs, *arrs, rows[:wk], consts[0:1], rows[wk:2 * wk], consts[1:2],
            rows[2 * wk:], consts[2:3], cols[0:1], cols[1:2], code, col_err, BLOCK,
            reg0, reg_c, reg.var[o:nid], reg.unif[o:nid], reg_out, reg_c_out)
        if fail:
            self.fallback_reason = "a clip's form leaves the core's closed form"
            return None
        for col in range(m0 + nt, ncol):
            err = float(col_err[col])
            sid = reg.add(ResidualSource(RESIDUAL_ERR_UNIT + err, "clip")) if code[col] == -1 else reg.add_phantom(err)
            assert sid == o + col, "the compiled tick's new sources out of the registry's order"
        self._regs = [(float(reg_c_out[i]), reg_out[i], o) if deps[i] & mask else float(reg_c_out[i])
                      for i in range(_REGISTERS)]
        E, P, PI = rows[:wk], rows[wk:2 * wk], rows[2 * wk:]
        error = _value((float(consts[0]), E, o)) if deps[_REGISTERS] & mask else float(consts[0])
        if not deps[_REGISTERS + 1] & mask:
            return error, float(consts[1])
        if bounds is None:
            return error, _value((float(consts[1]), P, o))
        # a clip node over the unclamped form, as np.clip makes: its exact law keeps the clamp's masses
        inner = _value((float(consts[2]), PI, o))
        power = from_form(float(consts[1]), P, o, "clip", (inner,) + bounds)
        self._clip_parts = (power, inner) + bounds
        return error, power

    def _register(self, i):
        """Register i (0 x, 1 integral, 2 previous error) of the traced state as a value."""
        return _value(self._regs[i])

    @property
    def x(self):
        """The plant state (a number or an uncertain value)."""
        return self._x if self._programs is None else self._register(0)

    @property
    def state(self) -> PidState:
        """The PID memory."""
        if self._programs is None:
            return self._state
        if self._pid_fresh:
            return PidState()
        return PidState(integral=self._register(1), prev_error=self._register(2))

    def set_noise_terms(self, terms) -> None:
        """Assume other measurement error terms from the next tick on (e.g. a noise learned from the
        innovations). Sources already drawn keep their law; the merge window counts ticks as before."""
        terms = tuple(terms)
        _prepare_noise_terms(terms)
        self.noise_terms = terms
        self._gaussian_noise = _gaussian(terms)
        # per-run terms among them start their draw now (the current run's sources stay in the state)
        self._run_terms = tuple(t.next_run() for t in terms)

    def _per_tick(self) -> int:
        """Fresh noise sources per tick (per-run terms excluded)."""
        return sum(1 for t in self.noise_terms if not t.per_run)

    def _merge_due(self) -> bool:
        per_tick = self._per_tick()
        return bool(per_tick) and len(self._noise_ids) >= (self.window + self.merge_every) * per_tick

    def merge_if_due(self) -> bool:
        """Merge old sources if ``merge_every`` ticks have passed since the last merge (see the
        module docstring). Returns whether it merged."""
        if not self._merge_due():
            return False
        self._merge(len(self._noise_ids) - self.window * self._per_tick())
        return True

    def evaluate(self, value):
        """The distribution of a tick's value with the twin's method and options (a seeded
        method's seed advances with the tick). The latest tick's error and power, when their live
        terms are all Gaussian, in closed form here (:meth:`_normal_law`), else by ``core.evaluate``."""
        if self._closed_form and self._gaussian_noise and (value is self._latest[0] or value is self._latest[1]):
            d = self._normal_law(value)
            if d is not None:
                return d
        return uq.evaluate_with(value, self.options.reseeded(self.tick))

    def _normal_law(self, value):
        """The exact method's result for the latest tick's error or power (a clip of a traced form)
        whose live terms are all Gaussian and at least two: what ``core.evaluate`` returns for it
        (``core.exact.evaluate_exact``: the form's ``NormalDist``, for the power clipped; the same
        provenance and details), from one compiled pass over the form (``twin_kernels.gaussian_form``:
        the same sums, so the same bits, ``tests/test_twin_compiled.py``) instead of the core's
        general path; None otherwise."""
        if type(value) is not uq.UncertainValue:
            return None
        parts = self._clip_parts
        clipped = parts is not None and value is parts[0]
        c, a, o = (parts[1] if clipped else value).form()
        n = a.shape[0]
        reg = REGISTRY
        if n == 0 or o < reg.base:
            return None
        ok, m, s2, approx = _kernels()[1].gaussian_form(a, reg.var[o:o + n], reg.kind[o:o + n], reg.err[o:o + n],
                                                          IS_GAUSS)
        if not ok or m < 2:    # (one term: the core's single-source law)
            return None
        d = base = NormalDist(c, math.sqrt(s2))
        base.numeric_error = 0.0
        base.details["cos_terms"] = 0
        if clipped:
            d = ClippedDist(base, parts[2], parts[3])
            d.numeric_error = 0.0
            d.details.update(base.details)
            d.details["clip_mass_lo"] = d.mass_lo
            d.details["clip_mass_hi"] = d.mass_hi
        d.details["tolerance"] = self.options.tolerance
        d.details["approximation_error"] = approx
        d.details["numeric_error"] = 0.0
        return stamp(d, Provenance("exact", "exact", self.options, float(0.0 + approx), info=d.details))

    # ------------------------------------------------------------------------------------------
    def state_values(self):
        st = self.state
        return [v for v in (self.x, st.integral, st.prev_error) if uq.is_uncertain(v)]

    def tracked_sources(self) -> int:
        """Number of sources with a non-zero coefficient in the twin's state (bounded)."""
        if self._programs is not None:   # the registers' forms directly (no values built)
            forms = [r for r in (self._regs[:1] if self._pid_fresh else self._regs) if type(r) is tuple]
        else:
            forms = [v.form() for v in self.state_values()]
        if not forms:
            return 0
        o0, a0 = forms[0][2], forms[0][1]
        if all(o == o0 and a.shape == a0.shape for _, a, o in forms):   # usual layout
            used = a0 != 0.0
            for _, a, _ in forms[1:]:
                used |= a != 0.0
            return int(np.count_nonzero(used))
        return int(np.unique(np.concatenate([o + np.flatnonzero(a) for _, a, o in forms])).size)

    def coefficient_span(self) -> int:
        """Length of the state's coefficient vectors (what a tick's arithmetic costs)."""
        vals = self.state_values()
        if not vals:
            return 0
        forms = [v.form() for v in vals]
        lo = min(o for _, _, o in forms)
        hi = max(o + a.shape[0] for _, a, o in forms)
        return hi - lo

    def truncation_bound(self, value) -> float:
        """W1 bound on ``value``'s distribution from the merges so far (module docstring)."""
        if not uq.is_uncertain(value):
            return 0.0
        # a value computed just before the latest merge carries the previous merge's phantoms
        return error_contribution(value, self._trunc_ids | self._prev_trunc_ids)

    def approximation_carry(self, value) -> float:
        if not uq.is_uncertain(value):
            return 0.0
        return error_contribution(value, self._carry_ids | self._prev_carry_ids)

    # ------------------------------------------------------------------------------------------
    def _merge(self, n_old_noise: int):
        """Keep the newest noise sources exactly; merge everything else (``core.merge``) and
        release what the state no longer uses one merge later."""
        reg = REGISTRY
        n0 = reg.n
        st = self.state
        slots = [("x", self.x), ("integral", st.integral), ("prev_error", st.prev_error)]
        live = [(name, v) for name, v in slots if uq.is_uncertain(v)]
        if not live:
            return
        fresh_kept = self._noise_ids[n_old_noise:]
        keep = fresh_kept + self._run_ids      # the run's per-run sources: always exact
        dropped = self._noise_ids[:n_old_noise]
        keep_set = set(keep)
        res = merge_state([v for _, v in live], keep, self._handles, self._kept_info, self._trunc_ids)
        if self._programs is not None:
            self._set_registers([name for name, _ in live], res.values)
        else:
            for (name, _), val in zip(live, res.values):
                if name == "x":
                    self._x = val
                elif name == "integral":
                    self._state = PidState(integral=val, prev_error=self._state.prev_error)
                else:
                    self._state = PidState(integral=self._state.integral, prev_error=val)
        # release what was merged away: the dropped noise handles now, the registry slots of
        # everything this twin created that the new state no longer uses one merge later (values
        # returned by advance() before the previous merge are then no longer evaluable)
        for sid in dropped:
            self._handles.pop(sid, None)
            self._kept_info.pop(sid, None)
        release_sources(self._to_release)
        self._to_release = [sid for sid in self._owned if sid not in keep_set]
        self._owned = list(keep) + list(range(n0, reg.n))
        self._noise_ids = list(fresh_kept)
        self._prev_trunc_ids, self._prev_carry_ids = self._trunc_ids, self._carry_ids
        self._trunc_ids = res.trunc_ids
        self._carry_ids = res.carry_ids
        self.merges += 1
        _build_tables(n0, reg.n)

    def _set_registers(self, names, values):
        """The traced state's registers from the merged values."""
        index = {"x": 0, "integral": 1, "prev_error": 2}
        for n, v in zip(names, values):
            self._regs[index[n]] = _as_form(v)
