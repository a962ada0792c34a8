"""Reduced-order linear control model of the heat-bed plant, for the controller's view of it.

The controlled quantity is the mean temperature y of the camera's region of interest (ROI: the
pixels whose footprint touches the specimen). Every point the laser heats lies inside the ROI, so
integrating the plant equation (``plant_model``) over the ROI footprint (area S) gives

    rho*c*d * dy/dt = A*eta*P / S - h*(y - T_heater) - (lateral conduction out of the ROI)

eta = ``PlantParams.depth_fraction``. Dropping the small lateral leakage leaves a first-order
system; with the power held over a control period dt (zero-order hold) it is exactly

    x_{k+1} = a x_k + b P_k,    y_k = x_k + T_heater,    x = y - T_heater
    a = exp(-dt/tau),  b = K (1 - a),  tau = rho*c*d / h,  K = A*eta / (h*S)  [degC/W]

The state-space form is (A, B, C, D) = ([[a]], [[b]], [[1]], [[0]]) with output offset T_heater.

That derivation (``from_plant``) explains the model's form but its gain misses the lateral
leakage (2.5 %): the model the loop analysis and the monitor use has the same form with K and tau
identified from the grid simulator (``from_identified``, ``model_identification``).
``tests/test_model_identification.py`` checks the identified model's closed-loop power against
the grid simulator's.

``step`` is pure arithmetic, so it runs unchanged on floats, numpy sample arrays and the
uncertainty core's values.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sls_graph.geometry import CAMERA_COLS, CAMERA_ROWS, PRINT_AREA_MM, TensileSpecimen, specimen_roi_mask

from .plant_model import PlantParams


@dataclass(frozen=True)
class ControlModel:
    a: float            # state transition per control period
    b: float            # degC per W of laser power held over one period
    offset: float       # degC, output offset (the heater temperature)
    x0: float           # degC, initial state (initial ROI temperature - offset)
    dt: float           # s, control period
    gain: float         # degC/W, static gain K
    time_constant: float  # s, tau
    origin: str = "physics"  # how a and b were obtained: "physics" or "identified <fingerprint>"

    @classmethod
    def from_plant(cls, params: PlantParams, dt: float, roi_mask: np.ndarray | None = None,
                   specimen: TensileSpecimen | None = None) -> "ControlModel":
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"control period must be > 0 s, got {dt}")
        mask = specimen_roi_mask(specimen) if roi_mask is None else roi_mask
        pixel_area = (PRINT_AREA_MM / CAMERA_ROWS) * (PRINT_AREA_MM / CAMERA_COLS) * 1e-6  # m^2
        area = float(np.count_nonzero(mask)) * pixel_area
        if area <= 0:
            raise ValueError("the region of interest is empty")
        tau = params.time_constant
        gain = params.absorptivity * params.depth_fraction / (params.h_loss * area)
        a = math.exp(-dt / tau)
        return cls(a=a, b=gain * (1 - a), offset=params.heater_temperature,
                   x0=params.initial_temperature - params.heater_temperature, dt=dt, gain=gain,
                   time_constant=tau)

    @classmethod
    def from_identified(cls, identified, params: PlantParams, dt: float) -> "ControlModel":
        """The zero-order-hold discretisation at ``dt`` of a model identified from the grid
        simulator (``model_identification``): a = exp(-dt/tau), b = K (1 - a)."""
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"control period must be > 0 s, got {dt}")
        a = math.exp(-dt / identified.time_constant)
        return cls(a=a, b=identified.gain * (1 - a), offset=params.heater_temperature,
                   x0=params.initial_temperature - params.heater_temperature, dt=dt, gain=identified.gain,
                   time_constant=identified.time_constant, origin=f"identified {identified.fingerprint}")

    def output(self, x: Any) -> Any:
        """Controlled temperature (degC) of state x."""
        return x + self.offset

    def step(self, x: Any, power: Any) -> Any:
        """State after one control period with ``power`` W held over it."""
        return self.a * x + self.b * power

    def as_dict(self) -> dict:
        """The model as the exported JSON (``sls-uq model --json``) describes it."""
        return {
            "description": "x[k+1] = A x[k] + B u[k]; y[k] = C x[k] + D u[k] + y_offset",
            "state": ["x: ROI mean temperature minus heater temperature (degC)"],
            "input": ["u: laser power held over the control period (W)"],
            "output": ["y: ROI mean temperature (degC), the controller's measured quantity without noise"],
            "A": [[self.a]], "B": [[self.b]], "C": [[1.0]], "D": [[0.0]],
            "y_offset": self.offset, "x0": [self.x0], "dt": self.dt,
            "static_gain_degC_per_W": self.gain, "time_constant_s": self.time_constant,
            "origin": self.origin,
        }
