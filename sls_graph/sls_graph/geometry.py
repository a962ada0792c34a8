"""What the simulator and the controller both assume about the camera and the print job.

The MLX90640's pixel layout and refresh rates (the control period is one frame), and the geometry
a frame is interpreted with: the tensile specimen on the print area, the camera pixel footprints
and the region of interest (the pixels that see the specimen).

Coordinates are millimetres on the 90 mm x 90 mm print area, x to the right (the specimen's long
axis), y up; the origin is the print area's lower-left corner. Pure numpy, no ROS.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

PRINT_AREA_MM = 90.0  # the printer's recommended print area is 90 mm x 90 mm (paper, sec. 4.1)

# The MLX90640's pixel array: 24 rows x 32 columns.
CAMERA_ROWS = 24
CAMERA_COLS = 32

#: The MLX90640's refresh rates (Hz), from its data sheet.
MLX90640_RATES_HZ = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)


def control_period(rate_hz: float) -> float:
    """Control period (s) for ``control_rate_hz``; ValueError unless it is an MLX90640 rate."""
    if rate_hz not in MLX90640_RATES_HZ:
        raise ValueError(f"parameter 'control_rate_hz' must be one of the MLX90640 refresh rates "
                         f"{list(MLX90640_RATES_HZ)} Hz (got {rate_hz})")
    return 1.0 / rate_hz


@dataclass(frozen=True)
class TensileSpecimen:
    """The paper's tensile specimen (its fig. 5): total length 90 mm, grips 27 mm x 13.5 mm,
    gauge 28.8 mm long and 5.4 mm wide. The grips and gauge are joined by straight tapers; the
    paper's "25 mm between shoulders" does not fit its other dimensions and is not used.
    The specimen is centred on the print area with its long axis along x."""

    total_length: float = 90.0
    grip_length: float = 27.0
    grip_width: float = 13.5
    gauge_length: float = 28.8
    gauge_width: float = 5.4
    centre: tuple[float, float] = (PRINT_AREA_MM / 2, PRINT_AREA_MM / 2)

    def half_width(self, x):
        """Half the specimen's width (mm) at abscissa x (mm); 0 outside the specimen."""
        u = np.abs(np.asarray(x, dtype=float) - self.centre[0])
        g = self.gauge_length / 2
        s = self.total_length / 2 - self.grip_length  # where the grip starts
        taper = (u - g) / max(s - g, 1e-12)
        w = np.where(u <= g, self.gauge_width / 2,
                     np.where(u >= s, self.grip_width / 2,
                              self.gauge_width / 2 + taper * (self.grip_width - self.gauge_width) / 2))
        return np.where(u <= self.total_length / 2, w, 0.0)

    def contains(self, x, y):
        return np.abs(np.asarray(y, dtype=float) - self.centre[1]) <= self.half_width(x)

    def area_mm2(self) -> float:
        xs = np.linspace(self.centre[0] - self.total_length / 2, self.centre[0] + self.total_length / 2, 90001)
        return float(np.trapezoid(2 * self.half_width(xs), xs))


def overlap_matrix(out_edges: np.ndarray, in_edges: np.ndarray) -> np.ndarray:
    """Matrix W with W[i, j] = fraction of output interval i covered by input interval j.

    Rows sum to 1 where the output interval lies within the input range, so ``W @ f`` averages
    a piecewise-constant function over each output interval exactly."""
    lo = np.maximum(out_edges[:-1, None], in_edges[None, :-1])
    hi = np.minimum(out_edges[1:, None], in_edges[None, 1:])
    return np.clip(hi - lo, 0.0, None) / np.diff(out_edges)[:, None]


def pixel_edges(rows: int = CAMERA_ROWS, cols: int = CAMERA_COLS, extent_mm: float = PRINT_AREA_MM):
    """Edges (mm) of the camera pixel footprints when the image covers the whole print area.

    Row 0 of the image is the top of the print area (largest y), as in an image."""
    y_edges_top_down = np.linspace(extent_mm, 0.0, rows + 1)
    x_edges = np.linspace(0.0, extent_mm, cols + 1)
    return y_edges_top_down, x_edges


@lru_cache(maxsize=16)
def specimen_roi_mask(specimen: TensileSpecimen | None = None, rows: int = CAMERA_ROWS,
                      cols: int = CAMERA_COLS, samples_per_pixel: int = 32) -> np.ndarray:
    """Boolean (rows, cols) mask of the camera pixels whose footprint touches the specimen.

    Every point the laser heats lies inside this region, so its mean temperature is what the
    laser power controls (see ``sls_thermal_plant.control_model``). Cached: the result is read-only."""
    specimen = specimen or TensileSpecimen()
    y_edges, x_edges = pixel_edges(rows, cols)
    f = (np.arange(samples_per_pixel) + 0.5) / samples_per_pixel
    ys = y_edges[:-1, None] + f[None, :] * np.diff(y_edges)[:, None]   # (rows, samples)
    xs = x_edges[:-1, None] + f[None, :] * np.diff(x_edges)[:, None]   # (cols, samples)
    inside = specimen.contains(xs[None, None, :, :], ys[:, :, None, None])  # (rows, s, cols, s)
    mask = inside.any(axis=(1, 3))
    mask.setflags(write=False)
    return mask
