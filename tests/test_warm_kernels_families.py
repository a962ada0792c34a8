"""The monitor's start-up load (``warm_kernels.load_core_kernels`` / ``load_twin_kernels``) covers
every compiled kernel signature a twin's tick uses with a non-paper noise: no kernel is compiled
(or loaded from numba's cache, ~1 s) inside a tick. numba compiles a kernel per argument types --
for the cf kernels per number of source groups -- so a form shape not warmed would stall a tick
for seconds (the compile) or ~0.1 s (the cache load)."""
import importlib

import numba
import numpy as np
import pytest

from sls_uq_monitor.kernel_cache import KERNEL_SOURCES
from sls_uq_monitor.monitor.summary import Finite, summarize
from sls_uq_monitor.scenario import load_scenario
from sls_uq_monitor.twin import DistributionalTwin
from sls_uq_monitor.warm_kernels import load_core_kernels, load_twin_kernels


def _signatures():
    """Compiled signatures per kernel of every kernel module (kernel_cache.KERNEL_SOURCES)."""
    out = {}
    for rel in KERNEL_SOURCES:
        mod = importlib.import_module("sls_uq_monitor." + rel[:-3].replace("/", "."))
        for name, obj in vars(mod).items():
            if isinstance(obj, numba.core.registry.CPUDispatcher):
                out[(mod.__name__, name)] = len(obj.signatures)
    return out


@pytest.mark.parametrize("noise,params", [("t", [5.0, 0.0, 0.3873]), ("laplace", [0.0, 0.3536]),
                                          ("logistic", [0.0, 0.2757]), ("gamma", [3.0, -0.866, 0.2887]),
                                          ("triang", [0.3, -1.0342, 2.3867])])
def test_no_kernel_compiled_inside_a_tick(noise, params):
    load_core_kernels()
    load_twin_kernels()
    sc = load_scenario("paper-gaussian").with_overrides(
        thermal_camera={"noise": noise, "noise_parameters": params})
    twin = DistributionalTwin(sc, method="exact", evaluator="compiled")
    levels = np.arange(1, 20) / 20
    before = _signatures()
    for _ in range(400):       # past window + merge_every (256 + 64): merges, aggregates in the forms
        tv = twin.advance(merge=False)
        for v in (tv.error, tv.power):
            summarize(twin.evaluate(v), levels, twin.truncation_bound(v), Finite())
        twin.merge_if_due()
    assert twin.merges > 0
    new = {k: (before.get(k, 0), n) for k, n in _signatures().items() if n != before.get(k, 0)}
    assert not new, f"kernels compiled or loaded inside the ticks: {new}"
