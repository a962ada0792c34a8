"""Compile the compiled (numba) kernels into numba's cache: ``python -m sls_uq_monitor.warm_kernels``
(``make setup`` runs it once per build).

A kernel compiles on its first call in any process that finds no cache entry for it: ~10-20 s
for a module on two slow cores. Inside a live graph that stall falls into the monitor's first
ticks and outlasts its wait for the controller's answer (the tick is published without the
measurement); loading them from the cache costs ~1 s too, so the monitor loads its own at start-up
(:func:`load_core_kernels`). Running the real code paths once here -- every source kind of the exact method,
a clipped law, the paper's loops, the batched gain sets, the all-pixel MLX90640 batch -- leaves
later processes only the cache load (~1 s, before their first tick's evaluation)."""
from __future__ import annotations

import contextlib
import io
import time

import numpy as np
from scipy import stats


def load_core_kernels() -> None:
    """Call every kernel of the exact method's laws once (every source kind, a clipped law), so
    this process has them compiled or loaded from the cache: the monitor does it at start-up,
    before its first tick (~1 s with a warm cache)."""
    from . import core as uq
    from .core import affine_law

    terms = [uq.source(d) for d in (stats.norm(0, 0.3), stats.uniform(-1, 2), stats.laplace(0, 0.3),
                                    stats.t(5, 0, 0.3), stats.gamma(3, scale=0.2), stats.logistic(0, 0.2))]
    v = sum(terms[1:5], terms[0])
    # (the cf kernels compile per number of source groups: 3 here, then 1, 1 and 2 -- a twin's merge
    # adds an aggregate's group to the noise's; a form without Gaussian terms has a bounded support)
    # (terms[0] + terms[1]: a Gaussian + uniform form, whose COS loop is one compiled call; so are
    # the forms of Laplace terms and tables never skipped beyond their end: (table groups, bound
    # groups) = (1, 1) .. (2, 3) below -- a t or logistic noise's twin with its Laplace aggregates)
    for value in (v, np.clip(v, -0.5, 0.5), terms[1] + terms[2], terms[0] + terms[3], terms[3] + terms[4],
                  terms[0] + terms[1], terms[0] + terms[2] + terms[3], terms[3] + terms[5],
                  terms[2] + terms[3] + terms[5]):
        d = uq.evaluate(value, "exact")
        d.quantile(np.array([0.05, 0.5, 0.95])), d.cdf(0.0), d.mode(), d.std()
    affine_law.load_group_kernels(terms[0] + terms[2] + terms[4])


def load_twin_kernels() -> None:
    """Load the twin's compiled kernels (its tick, ``batch_kernels.single_run``; its closed-form
    Gaussian laws, ``twin_kernels``) by three ticks of a paper-gaussian twin, their values
    evaluated: the monitor does it at start-up with :func:`load_core_kernels` (the twin's dozen
    sources stay registered)."""
    from .scenario import load_scenario
    from .twin import DistributionalTwin

    twin = DistributionalTwin(load_scenario("paper-gaussian"))
    for _ in range(3):
        tv = twin.advance()
        twin.evaluate(tv.error).std(), twin.evaluate(tv.power).std()


def freeze_startup_heap() -> None:
    """Collect, then move every object alive now into the collector's permanent generation
    (``gc.freeze``): the monitor calls it once its kernels and twin are loaded. Start-up leaves
    ~150 000 tracked objects (numba's compiled kernels, scipy, the scenario) that every full
    collection during the run would traverse again: measured 0.17-0.24 s per full collection
    with them (loaded machine), 0.2 ms after the freeze -- a stall of ~10 ticks at 64 Hz
    whenever the run's allocations trigger one."""
    import gc

    gc.collect()
    gc.freeze()


def main() -> None:
    from . import analysis
    from .cli import main as cli_main

    t0 = time.perf_counter()
    load_core_kernels()
    load_twin_kernels()
    for name in ("paper-gaussian", "paper-uniform"):
        res = analysis.propagate(name, iterations=120)   # the compiled single run (batch_kernels.single_run)
        res.error[119].quantile(0.5), res.power[119].quantile(0.5)
        analysis.propagate_gains(name, [[0.1, 0.05, 5e-5], [0.12, 0.04, 5e-5]], iterations=20)
    with contextlib.redirect_stdout(io.StringIO()):
        if cli_main(["mlx90640", "--all", "--method", "exact", "--emissivity", "0.93,0.97",
                     "--adc-quantisation", "--json"]) != 0:
            raise SystemExit("warm_kernels: sls-uq mlx90640 --all failed")
    print(f"numba kernels compiled / loaded from their cache ({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
