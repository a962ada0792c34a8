"""The paper's PID laser-power controller (its eq. 6), as pure step functions.

Discretisation (control period ``dt``, tick k):

    E_k = setpoint - T_k                                 tracking error, degC
    I_k = I_{k-1} + E_k * dt                             backward-Euler integral, degC*s
    D_k = (E_k - E_{k-1}) / dt   (D_0 = 0: no derivative kick on the first frame)
    u_k = Kp*E_k + Ki*I_k + Kd*D_k                       unclamped command, W
    P_k = clip(u_k, p_min, p_max)                        commanded laser power, W
    X_k = (max(u_k, p_max) - p_max) - (p_min - min(u_k, p_min))   excess over the clamp (= u_k - P_k)
    I_k <- I_k - X_k * dt / (Ki * T_t)                   back-calculation anti-windup

Anti-windup is back-calculation (Astrom & Hagglund, *Advanced PID Control*, 2006, sec. 3.5) with
tracking time ``T_t`` (default: one control period, which removes the whole excess in one tick).
It is written with ``np.clip``/``np.maximum`` only, so the same step runs unchanged on floats, on
numpy sample arrays (Monte Carlo) and on the uncertainty core's values: no Python ``if`` ever
looks at a value that may be uncertain. The excess X_k is computed from u_k alone rather than as
u_k - P_k: an evaluator that treats operands as independent (the paper's Laplace-style TTR) would
otherwise turn the difference of two almost equal values into spurious noise. Both of its terms
clamp u_k itself (not u_k - p_max), so the core linearises three clamps of one value and shares
their tail statistics; on floats each term is exactly 0 inside the clamp.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

#: The paper's gains and setpoint (eq. 6 and the text below it).
PAPER_KP = 0.1        # W/degC
PAPER_KI = 0.05       # W/(degC*s)
PAPER_KD = 5e-5       # W*s/degC
PAPER_SETPOINT = 167.5  # degC
LASER_P_MAX = 2.3     # W, the 2.3 W diode laser of the paper's printer


@dataclass(frozen=True)
class PidConfig:
    """Gains, limits and timing of the controller. Validated on construction."""

    kp: float = PAPER_KP
    ki: float = PAPER_KI
    kd: float = PAPER_KD
    setpoint: float = PAPER_SETPOINT
    p_min: float = 0.0
    p_max: float = LASER_P_MAX
    dt: float = 0.25
    tracking_time: float | None = None  # s; None = one control period

    def __post_init__(self):
        for name in ("kp", "ki", "kd", "setpoint", "p_min", "p_max", "dt"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"pid parameter '{name}' must be a finite number, got {value!r}")
        for name in ("kp", "ki", "kd"):
            if getattr(self, name) < 0:
                raise ValueError(f"pid parameter '{name}' must be >= 0 (got {getattr(self, name)})")
        if self.p_min < 0:
            raise ValueError(f"pid parameter 'p_min' must be >= 0 W (got {self.p_min})")
        if self.p_max <= self.p_min:
            raise ValueError(f"pid parameter 'p_max' must be > p_min = {self.p_min} W (got {self.p_max})")
        if self.dt <= 0:
            raise ValueError(f"pid parameter 'dt' must be > 0 s (got {self.dt})")
        if self.tracking_time is not None and not (math.isfinite(self.tracking_time) and self.tracking_time > 0):
            raise ValueError(f"pid parameter 'tracking_time' must be > 0 s (got {self.tracking_time})")

    @property
    def effective_tracking_time(self) -> float:
        return self.dt if self.tracking_time is None else self.tracking_time


@dataclass(frozen=True)
class PidState:
    """Controller memory between ticks. ``prev_error`` is None before the first frame."""

    integral: Any = 0.0
    prev_error: Any = None


def pid_step(cfg: PidConfig, state: PidState, measured: Any) -> tuple[Any, Any, PidState]:
    """One control tick. Returns ``(power, error, new_state)``.

    ``measured`` is the measured temperature (degC): a float, a numpy array of samples, or an
    uncertain value of the core; the result has the same kind.
    """
    error = cfg.setpoint - measured
    integral = state.integral + error * cfg.dt
    derivative = 0.0 if state.prev_error is None else (error - state.prev_error) / cfg.dt
    unclamped = cfg.kp * error + cfg.ki * integral + cfg.kd * derivative
    power = np.clip(unclamped, cfg.p_min, cfg.p_max)
    if cfg.ki > 0:
        excess = (np.maximum(unclamped, cfg.p_max) - cfg.p_max) - (cfg.p_min - np.minimum(unclamped, cfg.p_min))
        integral = integral - excess * (cfg.dt / (cfg.ki * cfg.effective_tracking_time))
    return power, error, replace(state, integral=integral, prev_error=error)
