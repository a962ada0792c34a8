"""The controller's measurement: a documented statistic of a camera frame's region of interest.

Measured temperature T_k = arithmetic mean of the frame's pixels inside the ROI (the pixels whose
footprint touches the tensile specimen, ``sls_thermal_plant.geometry.specimen_roi_mask``). With a
per-frame error eps_t on every pixel, T_k = (true ROI mean) + eps_t, the paper's eq. 1.

``frame_temperature`` checks a frame before anything reaches the integrator and raises
``FrameError`` naming the problem. Pure numpy, no ROS.
"""
from __future__ import annotations

import numpy as np

from sls_thermal_plant.geometry import CAMERA_COLS, CAMERA_ROWS, specimen_roi_mask

_DTYPES = {"32FC1": 4, "64FC1": 8}


class FrameError(ValueError):
    """A frame that must not reach the controller, with the reason."""


def default_roi() -> np.ndarray:
    return specimen_roi_mask()


def decode_frame(encoding: str, height: int, width: int, step: int, is_bigendian: int, data) -> np.ndarray:
    """The frame's pixels as a (24, 32) float64 array; FrameError if it is not a valid MLX90640 frame."""
    if encoding not in _DTYPES:
        raise FrameError(f"encoding '{encoding}' is not supported (expected 32FC1, degC)")
    if (height, width) != (CAMERA_ROWS, CAMERA_COLS):
        raise FrameError(f"frame is {height}x{width}, expected {CAMERA_ROWS}x{CAMERA_COLS} (MLX90640)")
    size = _DTYPES[encoding]
    if step != width * size:
        raise FrameError(f"row step {step} bytes does not match width {width} x {size} bytes")
    if len(data) != height * step:
        raise FrameError(f"frame carries {len(data)} bytes, expected {height * step}")
    dtype = np.dtype(("<" if not is_bigendian else ">") + ("f4" if size == 4 else "f8"))
    return np.frombuffer(bytes(data), dtype=dtype).reshape(height, width).astype(np.float64)


def frame_temperature(pixels: np.ndarray, roi: np.ndarray) -> float:
    """Mean of the ROI pixels (degC); FrameError if any of them is NaN or infinite."""
    values = pixels[roi]
    bad = ~np.isfinite(values)
    if bad.any():
        raise FrameError(f"{int(bad.sum())} of {values.size} ROI pixels are NaN or infinite")
    return float(values.mean())
