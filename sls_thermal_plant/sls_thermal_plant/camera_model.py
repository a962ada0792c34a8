"""Simulated MLX90640 thermal camera: samples the temperature field into 24 x 32 pixels and adds
the configured measurement noise. Pure numpy/scipy, no ROS.

A pixel's noise-free value is the mean of the field over the pixel's footprint (area-weighted,
exact); the noise (per-frame error eps_t, per-pixel noise, quantisation) is the model of
``measurement_noise``, drawn from ``numpy.random.default_rng([seed, tick])``: a frame depends only
on the seed, the tick and the field, so a run is reproducible and a re-sent frame is identical.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sls_graph.geometry import CAMERA_COLS, CAMERA_ROWS, MLX90640_RATES_HZ, PRINT_AREA_MM, overlap_matrix, pixel_edges

from .measurement_noise import MeasurementNoise
from .mlx90640_noise import NAME as MLX_NOISE, Mlx90640Noise


@dataclass(frozen=True)
class CameraConfig:
    refresh_rate_hz: float = 4.0
    noise: str = "gaussian"
    noise_parameters: tuple = ()
    pixel_noise_std: float = 0.0   # degC; the MLX90640's NETD is ~0.1 K rms at 1 Hz
    quantization: float = 0.0      # degC; 0 = output floats unrounded
    seed: int = 0
    #: with noise 'mlx90640': the sensor's uncertainties (``mlx90640_noise``); None = its defaults
    sensor: Mlx90640Noise | None = None
    noise_model: MeasurementNoise = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.refresh_rate_hz not in MLX90640_RATES_HZ:
            raise ValueError(f"camera parameter 'refresh_rate_hz' must be one of the MLX90640 rates "
                             f"{list(MLX90640_RATES_HZ)} Hz (got {self.refresh_rate_hz})")
        if int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"camera parameter 'seed' must be an integer >= 0 (got {self.seed})")
        if self.noise == MLX_NOISE:
            # the noise comes from the ADC-level device (ThermalCamera.frame): no degC-level eps_t
            if self.noise_parameters:
                raise ValueError("camera parameter 'noise_parameters' must be empty with noise mlx90640 "
                                 "(its parameters are the mlx_* / adc_* ones)")
            if self.sensor is None:
                object.__setattr__(self, "sensor", Mlx90640Noise(image_rate_hz=self.refresh_rate_hz))
            if self.sensor.image_rate_hz != self.refresh_rate_hz:
                raise ValueError(f"noise mlx90640: the sensor's image rate {self.sensor.image_rate_hz} Hz differs "
                                 f"from the camera's {self.refresh_rate_hz} Hz")
            object.__setattr__(self, "noise_model", MeasurementNoise(None, self.pixel_noise_std, self.quantization,
                                                                     name=MLX_NOISE))
            return
        # raises ValueError naming a bad noise name or parameter
        object.__setattr__(self, "noise_model", MeasurementNoise.from_parameters(
            self.noise, self.noise_parameters, self.pixel_noise_std, self.quantization))

    @property
    def period(self) -> float:
        return 1.0 / self.refresh_rate_hz

    @property
    def noise_distribution(self):
        """The per-frame error eps_t (frozen scipy.stats distribution) or None."""
        return self.noise_model.frame_error


class ThermalCamera:
    """Maps a (n, n) field on the print area (rows = y from the bottom) to a 24 x 32 frame."""

    def __init__(self, config: CameraConfig, field_cells: int):
        self.config = config
        cell_edges = np.linspace(0.0, PRINT_AREA_MM, field_cells + 1)
        y_top_down, x_edges = pixel_edges(CAMERA_ROWS, CAMERA_COLS)
        self._wy = overlap_matrix(y_top_down[::-1], cell_edges)[::-1]  # image row 0 = top
        self._wx = overlap_matrix(x_edges, cell_edges)
        # noise mlx90640: the run's ADC-level device (true eps / Tr drawn once from the seed)
        self.adc = config.sensor.camera(config.seed) if config.noise == MLX_NOISE else None

    def true_image(self, field: np.ndarray) -> np.ndarray:
        """Noise-free 24 x 32 image: the field averaged over each pixel's footprint."""
        return self._wy @ field @ self._wx.T

    def frame_error(self, tick: int) -> float:
        """The per-frame error eps_t of frame ``tick`` (0 when noise is off)."""
        return self.config.noise_model.frame_draws(self.config.seed, tick, (CAMERA_ROWS, CAMERA_COLS))[0]

    def frame(self, field: np.ndarray, tick: int) -> np.ndarray:
        """The measured frame (float32, degC) for control tick ``tick``; with noise mlx90640 the
        conversion (nominal eps / Tr) of the raw subpage frames the run's device measures."""
        return self.frame_and_raw(field, tick)[0]

    def frame_and_raw(self, field: np.ndarray, tick: int):
        """(measured frame float32 degC, raw subpage frames (2, 834) or None without noise mlx90640)."""
        img = self.config.noise_model.frame(self.true_image(field), self.config.seed, tick)
        if self.adc is None:
            return img, None
        raw, converted = self.adc.frame(img, tick)
        return converted.astype(np.float32), raw
