"""The laser's scan path over the print job: a serpentine hatch over each tensile-specimen layer.

Coordinates as in ``sls_graph.geometry`` (mm on the print area, x along the specimen, y up).
Pure numpy, no ROS.
"""
from __future__ import annotations

import numpy as np

from sls_graph.geometry import TensileSpecimen


class HatchPath:
    """A serpentine hatch over one specimen layer, repeated layer after layer.

    Hatch lines run along y (across the specimen), spaced ``hatch`` mm apart along x; consecutive
    lines are joined by a short move along the outline, so the path is continuous and the laser
    moves at the scan speed the whole time (galvo jump and recoating times are not modelled).
    """

    def __init__(self, specimen: TensileSpecimen, hatch_mm: float = 0.175, speed_mm_s: float = 450.0):
        if hatch_mm <= 0 or speed_mm_s <= 0:
            raise ValueError("hatch distance and scan speed must be > 0")
        self.specimen = specimen
        self.speed = speed_mm_s
        x0 = specimen.centre[0] - specimen.total_length / 2
        xs = x0 + hatch_mm / 2 + hatch_mm * np.arange(int(specimen.total_length / hatch_mm))
        hw = specimen.half_width(xs)
        keep = hw > 0
        xs, hw = xs[keep], hw[keep]
        yc = specimen.centre[1]
        # Vertices of the serpentine: each line goes from one edge to the other, alternating.
        starts = np.where(np.arange(xs.size) % 2 == 0, yc - hw, yc + hw)
        ends = np.where(np.arange(xs.size) % 2 == 0, yc + hw, yc - hw)
        vx = np.repeat(xs, 2)
        vy = np.column_stack([starts, ends]).ravel()
        self._vx, self._vy = vx, vy
        seg = np.hypot(np.diff(vx), np.diff(vy))
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])
        self.layer_length_mm = float(self._cum[-1])

    @property
    def layer_time_s(self) -> float:
        return self.layer_length_mm / self.speed

    def position(self, t):
        """Laser spot centre (x, y) in mm at time(s) t in s since the first layer started."""
        s = np.mod(np.asarray(t, dtype=float) * self.speed, self.layer_length_mm)
        i = np.minimum(np.maximum(np.searchsorted(self._cum, s, side="right") - 1, 0), self._cum.size - 2)
        f = (s - self._cum[i]) / np.maximum(self._cum[i + 1] - self._cum[i], 1e-15)
        return (self._vx[i] + f * (self._vx[i + 1] - self._vx[i]),
                self._vy[i] + f * (self._vy[i + 1] - self._vy[i]))
