"""Heat-bed thermal plant: the paper's heat-transfer equation (eq. 4) with its Gaussian laser
source (eq. 5), discretised on a grid over the 90 mm x 90 mm print area. Pure numpy, no ROS.

Model. The top powder layer of thickness ``layer_depth`` is one cell thick (its temperature is
uniform in z over that depth); eq. 4 integrated over the layer gives, per unit area,

    rho*c*d * dT/dt = k*d * (d2T/dx2 + d2T/dy2) + q_laser(x, y, t) - h * (T - T_heater)

where ``q_laser`` is eq. 5 integrated over z in [0, d] (the surface is z = 0, z0 = 0), and
``h = h_top + h_cake`` collects the losses: convection plus linearised radiation from the surface
into the chamber, and conduction into the powder cake below; both sinks are held at
``heater_temperature`` by the printer's IR and bed heaters. The edges of the print area are
insulated. The equation is linear, has no phase change, and the laser follows the hatch path of
``scan_path.HatchPath``.

Discretisation: finite volumes of ``cell_mm`` on a side, operator splitting per sub-step: the
laser energy of the sub-step is deposited (eq. 5 integrated exactly over each cell with erf),
then an explicit 5-point diffusion step (stable: the sub-step is checked against dx^2/(4*alpha)),
then the exact exponential decay of the loss term. The laser power is held constant over a
control period (zero-order hold), as the controller commands it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from scipy.special import erf

from sls_graph.geometry import PRINT_AREA_MM, TensileSpecimen

from .scan_path import HatchPath


@dataclass(frozen=True)
class PlantParams:
    """Physical and numerical parameters of the plant, SI units unless the name says otherwise.

    The material values are order-of-magnitude figures for a PA12 powder bed near its process
    temperature; replace them with your powder's data. They are chosen, with the loss
    coefficients, so that the loop reproduces the paper's operating point (setpoint 167.5 degC
    reached with ~2 W; see ``control_model``)."""

    density: float = 450.0             # kg/m^3, PA12 powder bulk density (PA2200 data sheet: 0.45 g/cm^3)
    heat_capacity: float = 2200.0      # J/(kg*K), PA12 near 165 degC, below the melting peak (DSC order of magnitude)
    conductivity: float = 0.1          # W/(m*K), loose PA12 powder bed (literature: 0.08-0.12)
    absorptivity: float = 0.49         # -, PA12 powder at the 445 nm diode-laser wavelength (estimate)
    beam_radius: float = 0.15e-3       # m, 1/e^2 radius w of the 2.3 W diode laser's spot (eq. 5)
    penetration_depth: float = 0.2e-3  # m, optical penetration depth d_p of eq. 5 (about two powder layers)
    layer_depth: float = 1.0e-3        # m, thermally active depth d (~10 layers; eq. 5 integrated over it)
    h_top: float = 20.0                # W/(m^2*K), convection + linearised radiation (4*eps*sigma*T^3 ~ 17 at 440 K)
    h_cake: float = 145.0              # W/(m^2*K), conduction into the powder cake below (k / ~0.7 mm)
    heater_temperature: float = 164.25  # degC, surface temperature the IR/bed heaters hold with the laser off
    initial_temperature: float = 165.0  # degC, surface temperature when the loop starts (paper: E0 = 2.5 degC)
    layer_height_mm: float = 0.1       # mm, layer height (paper: 100 um); bookkeeping of the layer count
    hatch_mm: float = 0.175            # mm, hatch distance (paper)
    scan_speed_mm_s: float = 450.0     # mm/s, scan speed (paper)
    cell_mm: float = 1.0               # mm, grid cell size
    substeps: int = 10                 # sub-steps per control period
    path_step_mm: float = 0.05         # mm, spacing of the laser positions integrated along the path
    laser_p_max: float = 2.3           # W, the diode laser's limit: the plant never applies more

    def __post_init__(self):
        positive = ("density", "heat_capacity", "conductivity", "beam_radius", "penetration_depth",
                    "layer_depth", "hatch_mm", "scan_speed_mm_s", "cell_mm", "path_step_mm", "laser_p_max",
                    "layer_height_mm")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (int, float)) and not math.isfinite(v):
                raise ValueError(f"plant parameter '{f.name}' must be finite, got {v!r}")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"plant parameter '{name}' must be > 0 (got {getattr(self, name)})")
        for name in ("h_top", "h_cake"):
            if getattr(self, name) < 0:
                raise ValueError(f"plant parameter '{name}' must be >= 0 (got {getattr(self, name)})")
        if self.h_top + self.h_cake <= 0:
            raise ValueError("plant parameters 'h_top' + 'h_cake' must be > 0: without losses there is no steady state")
        if not 0 < self.absorptivity <= 1:
            raise ValueError(f"plant parameter 'absorptivity' must be in (0, 1] (got {self.absorptivity})")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError(f"plant parameter 'substeps' must be an integer >= 1 (got {self.substeps})")
        n = PRINT_AREA_MM / self.cell_mm
        if abs(n - round(n)) > 1e-9:
            raise ValueError(f"plant parameter 'cell_mm' must divide {PRINT_AREA_MM} mm (got {self.cell_mm})")

    @property
    def h_loss(self) -> float:
        return self.h_top + self.h_cake

    @property
    def areal_heat_capacity(self) -> float:
        """rho*c*d, J/(m^2*K)."""
        return self.density * self.heat_capacity * self.layer_depth

    @property
    def time_constant(self) -> float:
        """rho*c*d / h, s: how fast the layer relaxes to the heater temperature."""
        return self.areal_heat_capacity / self.h_loss

    @property
    def depth_fraction(self) -> float:
        """Fraction of A*P that eq. 5 deposits in z in [0, d]: its z-integral over the layer.

        Eq. 5 integrates over x, y to (2AP/(pi w^2 d_p)) * (pi w^2 / 2) = AP/d_p per unit depth;
        times the integral of exp(-2 z^2/d_p^2) from 0 to d = d_p*sqrt(pi/8)*erf(sqrt(2)*d/d_p).
        (As printed, eq. 5 is not normalised: over the half-space it delivers sqrt(pi/8) ~ 0.63 of AP.)"""
        return math.sqrt(math.pi / 8) * math.erf(math.sqrt(2) * self.layer_depth / self.penetration_depth)


#: a spot's 4 cell edges around its cell index i0 (cells i0 - 1, i0, i0 + 1)
_EDGE_OFFSETS = np.array([-1, 0, 1, 2])


class HeatBedPlant:
    """The grid simulator. ``step(power, dt)`` advances one control period."""

    def __init__(self, params: PlantParams | None = None, specimen: TensileSpecimen | None = None):
        self.params = p = params or PlantParams()
        self.specimen = specimen or TensileSpecimen()
        self.path = HatchPath(self.specimen, p.hatch_mm, p.scan_speed_mm_s)
        self.n = int(round(PRINT_AREA_MM / p.cell_mm))
        self.edges_mm = np.linspace(0.0, PRINT_AREA_MM, self.n + 1)
        # For the laser deposit the outer edges reach to infinity: the part of a spot beyond an
        # insulated edge is mirrored back into the edge cell, so no laser energy is lost.
        self._deposit_edges = self.edges_mm.copy()
        self._deposit_edges[[0, -1]] = [-np.inf, np.inf]
        self.alpha = p.conductivity / (p.density * p.heat_capacity)  # m^2/s
        # flat field index offsets of a spot's 3 x 3 cells from its first one
        self._cell_offsets = np.arange(3)[:, None] * self.n + np.arange(3)[None, :]
        self.reset()

    def reset(self):
        self.time = 0.0
        # field[iy, ix]: row iy is y in [edges[iy], edges[iy+1]] (bottom row first), column ix is x.
        self.field = np.full((self.n, self.n), self.params.initial_temperature, dtype=float)
        self._padded = np.empty((self.n + 2, self.n + 2))

    @property
    def layer_index(self) -> int:
        return int(self.time // self.path.layer_time_s)

    def _cell_weights(self, centre_mm: np.ndarray):
        """Fraction of a Gaussian spot (1/e^2 radius w) falling in each of 3 cells around it."""
        w_mm = self.params.beam_radius * 1e3
        c = self.params.cell_mm
        i0 = np.minimum(np.maximum(np.floor(centre_mm / c).astype(int), 1), self.n - 2)
        # the 4 edges of the 3 cells: a cell's upper edge is the next one's lower edge, so erf is
        # evaluated once per edge (the same numbers as per cell side)
        edge = self._deposit_edges[i0[:, None] + _EDGE_OFFSETS] - centre_mm[:, None]
        # exp(-2 x^2 / w^2) is a Gaussian with standard deviation w/2.
        e = erf(math.sqrt(2) * edge / w_mm)
        return i0 - 1, 0.5 * (e[:, 1:] - e[:, :-1])

    def _deposit(self, t0: float, t1: float, power: float) -> np.ndarray:
        """Energy per unit area (J/m^2) eq. 5 deposits in each cell while the laser runs t0..t1."""
        p = self.params
        length = (t1 - t0) * p.scan_speed_mm_s
        npts = max(1, int(math.ceil(length / p.path_step_mm)))
        ts = t0 + (np.arange(npts) + 0.5) * (t1 - t0) / npts
        x, y = self.path.position(ts)
        energy_per_point = p.absorptivity * p.depth_fraction * power * (t1 - t0) / npts  # J
        i, w = self._cell_weights(np.concatenate((x, y)))    # x and y in one call
        ix, iy, wx, wy = i[:npts], i[npts:], w[:npts], w[npts:]
        # each point's 3 x 3 cells, summed in the points' order (bincount adds its weights in input
        # order, as np.add.at does, at a fraction of the cost)
        cells = (iy * self.n + ix)[:, None, None] + self._cell_offsets
        e = energy_per_point * wy[:, :, None] * wx[:, None, :]
        q = np.bincount(cells.ravel(), weights=e.ravel(), minlength=self.n * self.n)
        return q.reshape(self.n, self.n) / (p.cell_mm * 1e-3) ** 2

    def _laplacian(self, T: np.ndarray) -> np.ndarray:
        """5-point sum of the neighbours minus 4 T, insulated edges (a missing neighbour is the cell
        itself: zero normal gradient). The edge-padded copy is built in a reused buffer (np.pad
        took ~70 % of the diffusion step's time); same operands, same order, same numbers."""
        P = self._padded
        P[1:-1, 1:-1] = T
        P[0, 1:-1], P[-1, 1:-1] = T[0], T[-1]
        P[1:-1, 0], P[1:-1, -1] = T[:, 0], T[:, -1]
        return P[:-2, 1:-1] + P[2:, 1:-1] + P[1:-1, :-2] + P[1:-1, 2:] - 4 * T

    def step(self, power: float, dt: float) -> np.ndarray:
        """Advance by ``dt`` s with laser power ``power`` W (clamped to the laser's [0, laser_p_max]).

        Returns the new temperature field (degC), rows = y from the bottom."""
        p = self.params
        if not math.isfinite(power):
            raise ValueError(f"laser power must be finite, got {power!r}")
        if dt <= 0:
            raise ValueError(f"time step must be > 0 s, got {dt}")
        power = min(max(float(power), 0.0), p.laser_p_max)
        h = dt / p.substeps
        dx = p.cell_mm * 1e-3
        if self.alpha * h / dx ** 2 > 0.25:
            raise ValueError(f"diffusion sub-step {h} s is unstable on {p.cell_mm} mm cells: raise 'substeps'")
        decay = math.exp(-h / p.time_constant)
        Th = p.heater_temperature
        T = self.field
        for s in range(p.substeps):
            t0 = self.time + s * h
            if power > 0:
                T += self._deposit(t0, t0 + h, power) / p.areal_heat_capacity
            lap = self._laplacian(T)
            T += (self.alpha * h / dx ** 2) * lap
            T -= Th
            T *= decay
            T += Th
        self.time += dt
        return T
