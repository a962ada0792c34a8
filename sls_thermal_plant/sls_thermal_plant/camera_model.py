"""Simulated MLX90640 thermal camera: samples the temperature field into 24 x 32 pixels and adds
the configured measurement uncertainty. Pure numpy/scipy, no ROS.

Measurement model of one frame (all degC):

    pixel[r, c] = mean of the field over the pixel's footprint        (area-weighted, exact)
                  + eps_t                                               per-frame error (paper's eq. 1)
                  + n[r, c]      n ~ N(0, pixel_noise_std^2) iid        optional per-pixel noise (NETD)
    then rounded to a multiple of ``quantization`` when it is > 0.

Noise is drawn from ``numpy.random.default_rng([seed, tick])``: a frame depends only on the seed,
the tick and the field, so a run is reproducible and a re-sent frame is identical.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

from sls_graph.geometry import CAMERA_COLS, CAMERA_ROWS, MLX90640_RATES_HZ, PRINT_AREA_MM, overlap_matrix, pixel_edges

#: Named noise presets: the paper's two cases. Parameters: gaussian [sigma], uniform [half_width].
NOISE_PRESETS = {
    "gaussian": (0.5,),   # eps ~ N(0, 0.5^2) degC (paper: N(0, 0.5), std 0.5)
    "uniform": (1.5,),    # eps ~ U[-1.5, 1.5] degC (paper)
}


def measurement_noise(name: str, parameters=()):
    """The per-frame measurement error eps_t as a frozen scipy.stats distribution, or None.

    ``name``: 'none', 'gaussian' (parameters [sigma], default 0.5), 'uniform' (parameters
    [half_width], default 1.5), or the name of any continuous scipy.stats distribution, whose
    parameters (shapes..., loc, scale) are passed positionally. Raises ValueError naming the
    problem otherwise."""
    params = tuple(float(v) for v in parameters)
    if any(not math.isfinite(v) for v in params):
        raise ValueError(f"noise parameters must be finite, got {list(params)}")
    if name == "none":
        return None
    if name == "gaussian":
        (sigma,) = params or NOISE_PRESETS["gaussian"]
        if sigma <= 0:
            raise ValueError(f"gaussian noise needs sigma > 0, got {sigma}")
        return stats.norm(0.0, sigma)
    if name == "uniform":
        (half,) = params or NOISE_PRESETS["uniform"]
        if half <= 0:
            raise ValueError(f"uniform noise needs half_width > 0, got {half}")
        return stats.uniform(-half, 2 * half)
    dist = getattr(stats, name, None)
    if not isinstance(dist, stats.rv_continuous):
        raise ValueError(f"unknown noise distribution '{name}': use none, gaussian, uniform or the name "
                         "of a continuous scipy.stats distribution (e.g. norm, uniform, laplace, t)")
    try:
        frozen = dist(*params)
        sd = float(frozen.std())
    except Exception as exc:  # scipy raises assorted errors for wrong argument counts
        raise ValueError(f"noise distribution '{name}' rejects parameters {list(params)}: {exc}") from exc
    if not (math.isfinite(sd) and sd > 0):
        raise ValueError(f"noise distribution '{name}{list(params)}' must have a finite, positive std (got {sd})")
    return frozen


@dataclass(frozen=True)
class CameraConfig:
    refresh_rate_hz: float = 4.0
    noise: str = "gaussian"
    noise_parameters: tuple = ()
    pixel_noise_std: float = 0.0   # degC; the MLX90640's NETD is ~0.1 K rms at 1 Hz
    quantization: float = 0.0      # degC; 0 = output floats unrounded
    seed: int = 0

    def __post_init__(self):
        if self.refresh_rate_hz not in MLX90640_RATES_HZ:
            raise ValueError(f"camera parameter 'refresh_rate_hz' must be one of the MLX90640 rates "
                             f"{list(MLX90640_RATES_HZ)} Hz (got {self.refresh_rate_hz})")
        for name in ("pixel_noise_std", "quantization"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"camera parameter '{name}' must be >= 0 (got {v})")
        if int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"camera parameter 'seed' must be an integer >= 0 (got {self.seed})")
        measurement_noise(self.noise, self.noise_parameters)  # raises on a bad name/parameters

    @property
    def period(self) -> float:
        return 1.0 / self.refresh_rate_hz

    @property
    def noise_distribution(self):
        return measurement_noise(self.noise, self.noise_parameters)


class ThermalCamera:
    """Maps a (n, n) field on the print area (rows = y from the bottom) to a 24 x 32 frame."""

    def __init__(self, config: CameraConfig, field_cells: int):
        self.config = config
        self._noise = config.noise_distribution
        cell_edges = np.linspace(0.0, PRINT_AREA_MM, field_cells + 1)
        y_top_down, x_edges = pixel_edges(CAMERA_ROWS, CAMERA_COLS)
        self._wy = overlap_matrix(y_top_down[::-1], cell_edges)[::-1]  # image row 0 = top
        self._wx = overlap_matrix(x_edges, cell_edges)

    def true_image(self, field: np.ndarray) -> np.ndarray:
        """Noise-free 24 x 32 image: the field averaged over each pixel's footprint."""
        return self._wy @ field @ self._wx.T

    def frame_error(self, tick: int) -> float:
        """The per-frame error eps_t of frame ``tick`` (0 when noise is off)."""
        return self._draws(tick)[0]

    def _draws(self, tick: int):
        rng = np.random.default_rng([self.config.seed, int(tick)])
        eps = 0.0 if self._noise is None else float(self._noise.rvs(random_state=rng))
        pixel = (rng.normal(0.0, self.config.pixel_noise_std, (CAMERA_ROWS, CAMERA_COLS))
                 if self.config.pixel_noise_std > 0 else 0.0)
        return eps, pixel

    def frame(self, field: np.ndarray, tick: int) -> np.ndarray:
        """The measured frame (float32, degC) for control tick ``tick``."""
        eps, pixel = self._draws(tick)
        img = self.true_image(field) + eps + pixel
        q = self.config.quantization
        if q > 0:
            img = np.round(img / q) * q
        return img.astype(np.float32)
