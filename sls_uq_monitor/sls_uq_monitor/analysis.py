"""Loop analysis: the control model + PID over a scenario's iterations, on any evaluator.

``loop_step`` is the single definition of one closed-loop tick used everywhere: on floats (the
nominal run), on numpy sample arrays (``simulate``, plain Monte Carlo), and on the core's
uncertain values (``propagate`` and the online monitor). Pure Python, no ROS.
"""
from __future__ import annotations

import time
import weakref
from dataclasses import dataclass, field
from collections.abc import Sequence
from typing import Any, Callable

import numpy as np

from sls_pid_controller.pid import PidConfig, PidState, pid_step
from sls_thermal_plant.control_model import ControlModel
from sls_thermal_plant.measurement_noise import sample_error_terms

from . import core as uq
from .core.forms import SourceLease, release_dead
from .core.sources import REGISTRY
from .scenario import Scenario, load_scenario  # noqa: F401  (re-exported: analysis.load_scenario)


def loop_step(model: ControlModel, pid: PidConfig, x: Any, state: PidState, noise: Any):
    """One tick: measure (model output + measurement error), control, advance the plant.

    Returns ``(x_next, state_next, error, power)``; works on floats, arrays and uncertain values."""
    measured = model.output(x) + noise
    power, error, state = pid_step(pid, state, measured)
    return model.step(x, power), state, error, power


def nominal(scenario: Scenario, iterations: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free (error, power) over the iterations, on the control model."""
    n = iterations or scenario.iterations
    err, pw = simulate(scenario, np.zeros((n, 1)))
    return err[:, 0], pw[:, 0]


def simulate(scenario: Scenario, noise_samples, chunk: int = 32768, model: ControlModel | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """Monte Carlo with noise the caller chooses: ``noise_samples`` of shape (iterations, m) is the
    measurement error of each tick and run. Returns (error, power), each of that shape. ``model``:
    the plant the loop runs on (default: the scenario's control model; a sweep's perturbed plant).

    Runs are independent, so they are simulated ``chunk`` columns at a time (cache-friendly)."""
    noise = np.asarray(noise_samples, dtype=float)
    if noise.ndim != 2:
        raise ValueError(f"noise_samples must have shape (iterations, m), got {noise.shape}")
    if not np.all(np.isfinite(noise)):
        raise ValueError("noise_samples contains NaN or infinite values")
    model = scenario.control_model() if model is None else model
    error = np.empty_like(noise)
    power = np.empty_like(noise)
    for j in range(0, noise.shape[1], chunk):
        cols = slice(j, j + chunk)
        x = np.full(noise[:, cols].shape[1], model.x0)
        state = PidState()
        for k in range(noise.shape[0]):
            x, state, error[k, cols], power[k, cols] = loop_step(model, scenario.pid, x, state, noise[k, cols])
    return error, power


def sample_noise(scenario: Scenario, samples: int, seed: int = 0, noise=None, iterations: int | None = None):
    """(iterations, samples) Monte Carlo draws of the error of the controller's measurement: every
    term of the noise the monitor assumes (``Scenario.assumed_error_terms``: the camera's noise model
    unless the scenario's uq_monitor section sets noise_model; ``noise``, a frozen scipy.stats
    distribution, replaces the camera's per-frame error eps_t instead). Column j is run j: a per-run
    term (``ErrorTerm.per_run``, e.g. the emissivity of ``noise: mlx90640``) is drawn once per column
    and shared by its rows (``measurement_noise.sample_error_terms``). ``seed``: anything
    ``numpy.random.default_rng`` takes, a Generator included (its stream then continues)."""
    n = iterations or scenario.iterations
    terms = scenario.assumed_error_terms() if noise is None else scenario.measurement_error_terms(noise)
    return sample_error_terms(terms, np.random.default_rng(seed), n, samples)


#: per-run sources by the run token of their term (``ErrorTerm.run``): alive while the term is
_RUN_SOURCES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def noise_sources(terms) -> list:
    """One tick's measurement error on the core, one uncertain value per error term
    (``Scenario.measurement_error_terms``): a new independent source for a per-tick term; for a
    per-run term (``ErrorTerm.per_run``) the ONE source of its run, created on the first call and
    returned again by every later call with the same term (its ``run`` token), so every tick of the
    run shares it (the core keeps the correlation; ``ErrorTerm.next_run`` starts a new run)."""
    from . import core as uq
    out = []
    for term in terms:
        if term.per_run:
            src = _RUN_SOURCES.get(term.run)
            if src is None:
                src = _RUN_SOURCES[term.run] = uq.source(term.distribution)
            out.append(src)
        else:
            out.append(uq.source(term.distribution))
    return out


def total(values):
    """Sum of uncertain values (0.0 for none), left to right."""
    out = values[0] if values else 0.0
    for v in values[1:]:
        out = out + v
    return out


class LazyResults(Sequence):
    """Per-iteration results, evaluated on first access (a run has 2 x iterations of them)."""

    def __init__(self, count: int, make: Callable[[int], Any]):
        self._make = make
        self._cache: dict[int, Any] = {}
        self._count = count

    def __len__(self):
        return self._count

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(self._count))]
        if k < 0:
            k += self._count
        if not 0 <= k < self._count:
            raise IndexError(f"iteration {k} out of range 0..{self._count - 1}")
        if k not in self._cache:
            self._cache[k] = self._make(k)
        return self._cache[k]


@dataclass
class Propagation:
    """What ``propagate`` returns: ``error[k]`` and ``power[k]`` are the core's results (mean, std,
    quantile, cdf, ...) of the tracking error (degC) and laser power (W) at iteration k."""

    scenario: Scenario
    method: str
    error: Sequence
    power: Sequence
    runtime_s: float
    options: dict = field(default_factory=dict)
    values: tuple | None = None  # (error values, power values) of the core, for method exact/ttr
    #: the registry sources of the analysis (``core.forms.SourceLease``): released once neither
    #: this object nor any of its values is left (``hold_sources``)
    sources: Any = None

    def __len__(self):
        return len(self.error)


def release_unused_sources() -> int:
    """Release the registry sources of every analysis no object refers to any more
    (``core.forms.release_dead``), except a per-run source whose run is still alive (a later
    analysis with the same error terms shares it, ``noise_sources``). Returns the count.
    ``propagate`` calls it first: a process analysing again and again keeps a bounded registry."""
    keep = [int(i) for v in list(_RUN_SOURCES.values()) for i in v.source_ids()]
    return release_dead(keep)


def _hold(v, lease):
    if type(v) is uq.UncertainValue:
        v._lease = lease
    return v


def hold_sources(res: Propagation, lease: SourceLease) -> Propagation:
    """Let the Propagation and each of its values (made now or on first access) hold ``lease``,
    so the analysis's sources stay registered exactly as long as something can read them."""
    res.sources = lease
    for seq in res.values or ():
        if isinstance(seq, LazyResults):
            make = seq._make
            seq._make = lambda k, make=make: _hold(make(k), lease)
            for v in seq._cache.values():
                _hold(v, lease)
        else:
            for v in seq:
                _hold(v, lease)
    return res


def propagate(scenario: Scenario | str, method: str = "exact", size: int = uq.option_default("ttr", "size"),
              samples: int = uq.option_default("mc", "samples"), seed: int = uq.option_default("mc", "seed"),
              noise=None, iterations: int | None = None, traced: bool | str = True, **core_options) -> Propagation:
    """Run the control model + PID over the scenario's iterations with the core.

    ``method``: 'exact' (dependence-tracking affine forms, distribution by characteristic
    functions), 'ttr' (the paper's Laplace-style Dirac mixtures of ``size`` atoms) or 'mc'
    (``samples`` Monte Carlo runs, seeded). The measurement error of each tick is the noise the
    monitor assumes (``Scenario.assumed_error_terms``: the camera's noise model -- per-frame error,
    ROI mean of the pixel noise and of the rounding -- with the uq_monitor's noise_model as the
    per-frame error when the scenario sets one); ``noise``, any frozen scipy.stats distribution,
    replaces the camera's per-frame error instead. Extra keyword arguments go to ``core.evaluate``
    (for 'exact' its Monte Carlo fallback is off unless ``fallback='mc'`` is passed).
    ``runtime_s`` covers building the loop and evaluating the last iteration's distributions.

    ``traced`` (method 'exact' only): ``'tape'`` runs ``loop_step`` once on
    tracers and replays the tracer's tape of operations on the exact method's affine forms every
    tick (``traced.propagate_tape``: the value objects' float operations, layout and clip plans,
    so their results bit for bit, without the expression graph); True (default) runs the traced
    program in one compiled pass (``traced.propagate_compiled``: the tape's results within
    1e-12) when the noise is one new normal or uniform source per term and tick and every clip
    has the core's closed form, else the tape (``'traced (tape; not compiled: <reason>)'``);
    ``'rows'`` replays the tick
    composed into a few array products (``traced.propagate_traced``: equal to rounding, which
    can tip the exact method's bound-based decisions for noises whose clips need quadrature);
    False runs ``loop_step`` on the core's value objects every tick. When the loop is something
    the tracer does not handle, the object path runs instead and ``options['evaluator']`` says so
    (``'objects (traced fallback: <reason>)'``); otherwise it is ``'traced (compiled)'``, ``'traced (tape)'``,
    ``'traced (composed rows)'`` or ``'objects'``."""
    if isinstance(scenario, str):
        scenario = load_scenario(scenario)
    if method not in uq.METHODS:
        raise ValueError(f"unknown method {method!r}: use one of {', '.join(uq.METHODS)}")
    if traced not in (True, False, "tape", "rows"):
        raise ValueError(f"traced must be True, False, 'tape' or 'rows', got {traced!r}")
    n = scenario.iterations if iterations is None else iterations
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"iterations must be an integer >= 1, got {iterations!r}")
    terms = scenario.assumed_error_terms() if noise is None else scenario.measurement_error_terms(noise)
    options = {"size": size, "samples": samples, "seed": seed, **core_options}
    t0 = time.perf_counter()
    release_unused_sources()
    lease = SourceLease()
    try:
        return hold_sources(_propagate(scenario, method, options, terms, n, traced, noise, t0), lease.close())
    finally:
        if lease.stop is None:      # the analysis failed: its sources go with the lease
            lease.close()


def _propagate(scenario, method, options, terms, n, traced, noise, t0):
    """``propagate``'s work on validated arguments (``options``: size, samples, seed and the
    core's keyword arguments)."""
    samples, seed = options["samples"], options["seed"]
    core_options = {k: v for k, v in options.items() if k not in ("size", "samples", "seed")}
    if method == "mc":
        if not isinstance(samples, int) or samples < 1:
            raise ValueError(f"samples must be an integer >= 1, got {samples!r}")
        err, pw = simulate(scenario, sample_noise(scenario, samples, seed, noise, n))
        runtime = time.perf_counter() - t0
        return Propagation(scenario, method, LazyResults(n, lambda k: uq.SampleDist(err[k])),
                           LazyResults(n, lambda k: uq.SampleDist(pw[k])), runtime, options)
    # The loop's clip at p_max is active at steady state (~0.3 % of the mass for uniform noise);
    # the core's conservative bound on its linearisation error would switch to Monte Carlo.
    # Keep the exact method's answer and let ``result.error_estimate`` report that bound.
    opts = uq.options_for(method, **{"size": options["size"], "fallback": None, **core_options}).params()
    evaluator_label = "objects"
    if method == "exact" and traced and opts.get("fallback") is not None:
        # the Monte Carlo fallback replays the expression graph, which traced values do not carry
        evaluator_label = "objects (fallback='mc' needs the expression graph)"
    elif method == "exact" and traced:
        from . import traced as _traced
        # by default the compiled single run where it applies (the tape's results within 1e-12,
        # one compiled pass), else the tape (bit for bit the objects' for every noise), saying
        # why; the composed rows are off by up to 6e-5 where the clips need quadrature
        # (bench_traced, per noise, every path; README)
        run, label = ((_traced.propagate_traced, "traced (composed rows)") if traced == "rows"
                      else (_traced.propagate_tape, "traced (tape)"))
        try:
            if traced is True:
                try:
                    res = _traced.propagate_compiled(scenario, opts, terms, n)
                    label = "traced (compiled)"
                except _traced.NotCompiled as exc:
                    res = run(scenario, opts, terms, n)
                    label = f"traced (tape; not compiled: {exc})"
            else:
                res = run(scenario, opts, terms, n)
        except _traced.TraceError as exc:
            evaluator_label = f"objects (traced fallback: {exc})"   # runtime_s includes the attempt
        else:
            res.options = {**options, "evaluator": label}
            res.runtime_s = time.perf_counter() - t0
            return res
    options["evaluator"] = evaluator_label
    res = propagate_objects(scenario, method, opts, terms, n)
    res.options = options
    res.runtime_s = time.perf_counter() - t0
    return res


def propagate_gains(scenario: Scenario | str, gains, setpoints=None, iterations: int | None = None, noise=None,
                    within: float = 1.0):
    """The exact analysis for every gain set of ``gains`` ((m, 3): Kp, Ki, Kd) in one call:
    ``traced_batch.propagate_gains`` (per-set results on demand, per-iteration summaries;
    ``within``: the band of the summary P(|E| <= within))."""
    from .traced_batch import propagate_gains as _batched
    return _batched(scenario, gains, setpoints=setpoints, iterations=iterations, noise=noise, within=within)


def propagate_objects(scenario: Scenario, method: str, opts: dict, terms, n: int) -> Propagation:
    """``loop_step`` on the core's value objects for ``n`` ticks with the measurement-error
    ``terms`` (``propagate``'s object path; ``opts``: keyword arguments of ``core.evaluate``)."""
    t0 = time.perf_counter()
    model = scenario.control_model()
    x, state = model.x0, PidState()
    errors, powers = [], []
    REGISTRY.align()   # the same bits whatever this process computed before (SourceRegistry.align)
    for _ in range(n):
        x, state, e, p = loop_step(model, scenario.pid, x, state, total(noise_sources(terms)))
        errors.append(e)
        powers.append(p)

    def evaluator(values):
        def make(k):
            return uq.evaluate(values[k], method=method, **opts)
        return make

    res = Propagation(scenario, method, LazyResults(n, evaluator(errors)), LazyResults(n, evaluator(powers)),
                      0.0, {"evaluator": "objects"}, (errors, powers))
    res.error[n - 1].cdf(0.0), res.power[n - 1].cdf(0.0)  # the distribution itself, not just moments
    res.runtime_s = time.perf_counter() - t0
    return res

