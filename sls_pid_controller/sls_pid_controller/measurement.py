"""The controller's measurement: a documented statistic of a camera frame's region of interest.

Measured temperature T_k = arithmetic mean of the frame's pixels inside the ROI (the pixels whose
footprint touches the tensile specimen, ``sls_graph.geometry.specimen_roi_mask``). With a
per-frame error eps_t on every pixel, T_k = (true ROI mean) + eps_t, the paper's eq. 1.

``frame_temperature`` checks a decoded frame (``sls_graph.image.decode_frame``) before anything
reaches the integrator and raises ``sls_graph.image.FrameError`` naming the problem. Pure numpy, no ROS.
"""
from __future__ import annotations

import numpy as np

from sls_graph.geometry import specimen_roi_mask
from sls_graph.image import FrameError


def default_roi() -> np.ndarray:
    return specimen_roi_mask()


#: The MLX90640's object-temperature range (degC, data sheet): a pixel outside it is no measurement
#: (and a huge finite value would overflow the PID's integral).
SENSOR_RANGE_C = (-40.0, 300.0)


def frame_temperature(pixels: np.ndarray, roi: np.ndarray) -> float:
    """Mean of the ROI pixels (degC); FrameError if any of them is NaN, infinite or outside the
    sensor's range."""
    values = pixels[roi]
    bad = ~np.isfinite(values)
    if bad.any():
        raise FrameError(f"{int(bad.sum())} of {values.size} ROI pixels are NaN or infinite")
    lo, hi = SENSOR_RANGE_C
    out = (values < lo) | (values > hi)
    if out.any():
        raise FrameError(f"{int(out.sum())} of {values.size} ROI pixels lie outside the MLX90640's range "
                         f"[{lo:g}, {hi:g}] degC")
    return float(values.mean())
