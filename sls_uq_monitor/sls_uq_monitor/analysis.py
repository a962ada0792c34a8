"""Loop analysis: the control model + PID over a scenario's iterations, on any evaluator.

``loop_step`` is the single definition of one closed-loop tick used everywhere: on floats (the
nominal run), on numpy sample arrays (``simulate``, plain Monte Carlo), and on the core's
uncertain values (``propagate`` and the online monitor). Pure Python, no ROS.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from sls_pid_controller.pid import PidConfig, PidState, pid_step
from sls_thermal_plant.control_model import ControlModel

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


def simulate(scenario: Scenario, noise_samples) -> tuple[np.ndarray, np.ndarray]:
    """Monte Carlo with noise the caller chooses: ``noise_samples`` of shape (iterations, m) is the
    measurement error of each tick and run. Returns (error, power), each of that shape."""
    noise = np.asarray(noise_samples, dtype=float)
    if noise.ndim != 2:
        raise ValueError(f"noise_samples must have shape (iterations, m), got {noise.shape}")
    if not np.all(np.isfinite(noise)):
        raise ValueError("noise_samples contains NaN or infinite values")
    model = scenario.control_model()
    x = np.full(noise.shape[1], model.x0)
    state = PidState()
    error = np.empty_like(noise)
    power = np.empty_like(noise)
    for k in range(noise.shape[0]):
        x, state, error[k], power[k] = loop_step(model, scenario.pid, x, state, noise[k])
    return error, power


def sample_noise(scenario: Scenario, samples: int, seed: int = 0, noise=None, iterations: int | None = None):
    """(iterations, samples) draws of the scenario's measurement error (or ``noise``)."""
    dist = scenario.noise if noise is None else noise
    n = iterations or scenario.iterations
    if dist is None:
        return np.zeros((n, samples))
    return dist.rvs(size=(n, samples), random_state=np.random.default_rng(seed))
