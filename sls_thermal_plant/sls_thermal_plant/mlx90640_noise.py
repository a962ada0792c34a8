"""Measurement noise derived from the MLX90640 itself (scenario option ``noise: mlx90640``). Pure
numpy/scipy, no ROS.

The camera (``mlx90640_camera.AdcCamera``) renders the scene at the ADC level with the scene's TRUE
emissivity eps and reflected temperature Tr, drawn ONCE per run from the ranges the user assumes
(:meth:`Mlx90640Noise.run_draw`, seeded by the camera seed), adds the pixel noise of the refresh
rate's NETD in ADC counts and rounds every word; the conversion (``mlx90640``) then uses the
NOMINAL emissivity / reflected temperature. The controller's measurement is the ROI mean of that
conversion, so its error has four independent parts (:meth:`Mlx90640Noise.roi_error_terms`):

* emissivity and reflected temperature -- PER-RUN terms (``ErrorTerm.per_run``), one draw shared by
  every tick: delta(eps, Tr) = ROI mean of conversion(render(T; eps, Tr); eps_n, Tr_n) - T. It is a
  function of the true temperature T; it is evaluated by running the conversion code itself
  (``mlx90640._to_core`` on the words ``mlx90640_camera.pixel_words`` renders, every ROI pixel) at
  the loop's steady state, where the PID holds the MEASURED temperature at the setpoint, i.e. at
  the true T solving T + delta(T) = setpoint (fixed point), on a Gauss-Legendre grid of (eps, Tr).
  delta is then replaced by its least-squares (L2 over the uniform ranges) affine fit
  d0 + c_e (eps - eps_n) + c_r (Tr - Tr_n): two independent uniform terms, exact in the core. The fit's
  largest residual on a fine grid (``Mlx90640ErrorModel.fit_error``) is reported; the T-dependence
  the operating point leaves out is dDelta/dT (T - T_op) (``temperature_slope``, measured with the
  same code), which only the transient sees.
* quantisation and pixel noise -- PER-TICK terms, fresh every frame: pixel i's word is
  round(x_i + n_i), n_i ~ N(0, sigma_i^2) counts (sigma_i = NETD / sensitivity at 25 degC, as the
  camera draws it); through the conversion's slope s_i (degC per count at the operating words,
  ``quantisation_step``) the ROI mean gets N(0, sum s_i^2 sigma_i^2 / n^2) from the noise and, by
  Widrow's model (rounding error U(-1/2, 1/2) count, independent of the signal), the normal law of
  variance sum s_i^2 / (12 n^2) from the rounding. Widrow's model needs the dither (here sigma_i
  ~0.38 count at 8 Hz) to spread a word over a few counts; at this sigma the rounding error's first
  Fourier mode is exp(-2 pi^2 sigma^2) ~ 6 % of uniform's, so the variance is right to a few % and
  a per-pixel bias of at most exp(-2 pi^2 sigma^2) / pi ~ 0.02 count remains (constant over a
  run's steady ticks; averaging over the ROI's pixels shrinks it).
"""
from __future__ import annotations

import dataclasses
import math
from functools import lru_cache

import numpy as np
from scipy import stats

from . import mlx90640 as mlx
from .measurement_noise import ErrorTerm
from .mlx90640_camera import AdcCamera, AdcCameraConfig, _forward, _pixel_setup, pixel_words

__all__ = ["NAME", "Mlx90640Noise", "Mlx90640ErrorModel"]

#: The camera's ``noise`` value that selects this model.
NAME = "mlx90640"
_RUN_STREAM = 90641          # rng stream of the per-run draws: default_rng([seed, 90641])


@dataclasses.dataclass(frozen=True)
class Mlx90640ErrorModel:
    """The ROI measurement error's terms and how they were derived (see the module docstring)."""

    terms: tuple                 # ErrorTerm, per-run ones first
    operating_temperature: float  # true ROI temperature (degC) of the linearisation, eps = eps_n
    d0: float                    # delta at (eps_n, Tr_n), degC (rounding-free words)
    emissivity_slope: float      # c_e, degC per unit emissivity
    reflected_slope: float       # c_r, degC per degC
    fit_error: float             # max |delta - affine fit| on a 41 x 11 grid over the ranges, degC
    temperature_slope: float     # max over the ranges of |d delta / d T| (dimensionless)
    quantisation_std: float      # std of the ROI mean's rounding term, degC
    pixel_noise_std: float       # std of the ROI mean's pixel-noise term, degC
    mean_step: float             # mean conversion slope over the ROI, degC per count
    mean_noise_counts: float     # mean pixel-noise std over the ROI, counts


@dataclasses.dataclass(frozen=True)
class Mlx90640Noise:
    """The sensor's uncertainties as the user assumes them. ``emissivity_range``: the true eps is
    U[lo, hi] per run; ``emissivity``: the nominal eps the conversion uses. ``reflected_temperature``:
    the nominal Tr (degC) the conversion uses, None = Ta - 8 (the conversion's default);
    ``reflected_half_width``: the true Tr is U[Tr_n - h, Tr_n + h] per run (0 = exactly Tr_n).
    ``ta`` / ``vdd`` / ``pattern`` / ``netd`` (None = the datasheet figure at the device's rate)
    / ``image_rate_hz``: the ADC-level camera's (``AdcCameraConfig``)."""

    emissivity_range: tuple = (0.94, 0.96)
    emissivity: float = 0.95
    reflected_temperature: float | None = None
    reflected_half_width: float = 0.0
    ta: float | None = 25.0
    vdd: float | None = 3.3
    pattern: str = "chess"
    netd: float | None = None
    image_rate_hz: float = 4.0
    #: (eps, Tr) to use instead of the seeded draw (a calibration experiment's stratified draws)
    run_override: tuple | None = None

    def __post_init__(self):
        rng = tuple(float(v) for v in self.emissivity_range)
        object.__setattr__(self, "emissivity_range", rng)
        if len(rng) != 2 or not (0.0 < rng[0] < rng[1] <= 1.0):
            raise ValueError(f"camera parameter 'mlx_emissivity_range' must be [low, high] with 0 < low < high <= 1 "
                             f"(got {list(self.emissivity_range)})")
        if not rng[0] <= self.emissivity <= rng[1]:
            raise ValueError(f"camera parameter 'adc_conversion_emissivity' ({self.emissivity}) must lie in "
                             f"mlx_emissivity_range {list(rng)}")
        h = self.reflected_half_width
        if not (math.isfinite(h) and 0.0 <= h <= 100.0):
            raise ValueError(f"camera parameter 'mlx_reflected_half_width' must lie in [0, 100] degC (got {h})")
        tr = self.reflected_temperature
        if tr is not None and not (math.isfinite(tr) and -100.0 < tr < 400.0):
            raise ValueError(f"camera parameter 'mlx_reflected_temperature' must be a temperature in "
                             f"(-100, 400) degC (got {tr})")
        try:
            self.adc_config(self.emissivity, self.nominal_tr())   # the camera's own checks
        except mlx.Mlx90640Error as exc:
            raise ValueError(f"noise mlx90640 (adc_* parameters): {exc}") from exc

    # -- the camera ------------------------------------------------------------------------------
    def nominal_tr(self) -> float:
        """The nominal reflected temperature (degC): the parameter, or Ta - 8 of the device's frames."""
        if self.reflected_temperature is not None:
            return float(self.reflected_temperature)
        return _nominal_camera(self.ta, self.vdd, self.pattern).ta - mlx.TA_SHIFT

    def run_draw(self, seed: int) -> tuple[float, float]:
        """(true emissivity, true reflected temperature degC) of the run of camera ``seed``."""
        if self.run_override is not None:
            return tuple(float(v) for v in self.run_override)
        rng = np.random.default_rng([int(seed), _RUN_STREAM])
        lo, hi = self.emissivity_range
        eps = float(rng.uniform(lo, hi))
        tr = self.nominal_tr() + float(rng.uniform(-1.0, 1.0)) * self.reflected_half_width
        return eps, tr

    def adc_config(self, emissivity: float, tr: float, seed: int = 0) -> AdcCameraConfig:
        """The ADC-level camera seeing a scene of ``emissivity`` / ``tr``, converting with the nominal."""
        return AdcCameraConfig(image_rate_hz=self.image_rate_hz, ta=self.ta, vdd=self.vdd, emissivity=emissivity,
                               tr=tr, conversion_emissivity=self.emissivity, conversion_tr=self.nominal_tr(),
                               pattern=self.pattern, netd=self.netd, seed=int(seed))

    def camera(self, seed: int, eeprom=None) -> AdcCamera:
        """The run's ADC-level camera: the scene's eps / Tr of :meth:`run_draw`, pixel noise seeded by ``seed``."""
        eps, tr = self.run_draw(seed)
        return AdcCamera(self.adc_config(eps, tr, seed), eeprom)

    # -- what the controller's measurement gets from it -----------------------------------------
    def roi_error_terms(self, roi: np.ndarray, setpoint: float) -> tuple[ErrorTerm, ...]:
        """The independent terms of the ROI mean's error (module docstring); ``roi``: the
        controller's (24, 32) boolean mask, ``setpoint``: the measured temperature the PID holds.
        Every call is a new run: its per-run terms are new draws (``ErrorTerm.next_run``)."""
        return tuple(t.next_run() for t in self.error_model(roi, setpoint).terms)

    def error_model(self, roi: np.ndarray, setpoint: float) -> Mlx90640ErrorModel:
        roi = np.asarray(roi, dtype=bool)
        return _error_model(self, roi.tobytes(), roi.shape, float(setpoint))


@lru_cache(maxsize=8)
def _nominal_camera(ta, vdd, pattern):
    return AdcCamera(AdcCameraConfig(ta=ta, vdd=vdd, pattern=pattern, netd=0.0))


class _RoiConversion:
    """delta(T, eps, Tr) and the per-pixel slopes over the ROI's pixels, by the conversion's own code."""

    def __init__(self, noise: Mlx90640Noise, roi: np.ndarray):
        cam = _nominal_camera(noise.ta, noise.vdd, noise.pattern)
        self.params, self.noise = cam.params, noise
        self.frames = cam._aux     # the two subpage frames' auxiliary words (Ta, Vdd, CP, gain)
        mode = 1 if noise.pattern == "chess" else 0
        roi_pixels = np.flatnonzero(roi.reshape(-1))
        sub = mlx.pixel_subpage(roi_pixels, mode)
        self.parts = [roi_pixels[sub == s] for s in (0, 1)]
        self.n = roi_pixels.size
        tr_n = noise.nominal_tr()
        self._aux_n = [mlx._Aux(self.params, np.asarray(f, dtype=float), int(f[mlx._W_CTRL]), s, mode,
                                noise.emissivity, tr_n) for s, f in enumerate(self.frames)]

    def words(self, t, eps, tr):
        return [pixel_words(self.params, self.frames[s], np.full(p.size, t), eps, tr, pixels=p)[0]
                for s, p in enumerate(self.parts)]

    def delta(self, t, eps, tr):
        """ROI mean of conversion(render(t; eps, tr); nominal) - t (degC), rounding-free words."""
        total = 0.0
        for s, (p, x) in enumerate(zip(self.parts, self.words(t, eps, tr))):
            total += float(np.sum(_forward(self.params, self._aux_n[s], x, _pixel_setup(self.params, p)) - t))
        return total / self.n

    def operating_t(self, setpoint, eps, tr):
        """True ROI temperature at which the measured one is the setpoint (fixed point)."""
        t = setpoint
        for _ in range(6):   # |d delta / dT| ~ 0.01: each step gains two decades
            t = setpoint - self.delta(t, eps, tr)
        return t

    def slopes(self, t, eps, tr):
        """Per ROI pixel: (conversion slope degC/count at the operating words, noise std counts)."""
        cam = AdcCamera(self.noise.adc_config(eps, tr))
        mode = 1 if self.noise.pattern == "chess" else 0
        steps, counts = [], []
        for s, (p, x) in enumerate(zip(self.parts, self.words(t, eps, tr))):
            consts = _pixel_setup(self.params, p)
            steps.append(np.abs(_forward(self.params, self._aux_n[s], x + 0.5, consts)
                                - _forward(self.params, self._aux_n[s], x - 0.5, consts)))
            own = np.flatnonzero(mlx.pixel_subpage(np.arange(mlx.PIXELS), mode) == s)
            nc = cam.noise_counts(s)
            counts.append(np.zeros(p.size) if nc is None else np.asarray(nc)[np.searchsorted(own, p)])
        return np.concatenate(steps), np.concatenate(counts)


@lru_cache(maxsize=16)
def _error_model(noise: Mlx90640Noise, roi_bytes: bytes, shape, setpoint: float) -> Mlx90640ErrorModel:
    roi = np.frombuffer(roi_bytes, dtype=bool).reshape(shape)
    conv = _RoiConversion(noise, roi)
    lo, hi = noise.emissivity_range
    eps_n, tr_n, h = noise.emissivity, noise.nominal_tr(), noise.reflected_half_width
    # L2 projection onto affine functions under the uniform laws: Gauss-Legendre nodes
    ge, we = np.polynomial.legendre.leggauss(8)
    gr, wr = np.polynomial.legendre.leggauss(4) if h > 0 else (np.zeros(1), np.array([2.0]))
    rows, vals, wts = [], [], []
    for ue, we_ in zip(ge, we):
        eps = 0.5 * (lo + hi) + 0.5 * (hi - lo) * ue
        for ur, wr_ in zip(gr, wr):
            tr = tr_n + h * ur
            t = conv.operating_t(setpoint, eps, tr)
            rows.append((1.0, eps - eps_n, tr - tr_n))
            vals.append(setpoint - t)          # delta at the steady state
            wts.append(we_ * wr_)
    A, y, w = np.array(rows), np.array(vals), np.sqrt(np.array(wts))
    if h == 0:
        A = A[:, :2]
    coef = np.linalg.lstsq(A * w[:, None], y * w, rcond=None)[0]
    d0, ce = float(coef[0]), float(coef[1])
    cr = float(coef[2]) if h > 0 else 0.0
    # the fit's residual and the T-slope on a fine grid (the conversion run again)
    fit_err, t_slope = 0.0, 0.0
    for eps in np.linspace(lo, hi, 41):
        for tr in (np.linspace(tr_n - h, tr_n + h, 11) if h > 0 else [tr_n]):
            t = conv.operating_t(setpoint, eps, tr)
            d = setpoint - t
            fit_err = max(fit_err, abs(d - (d0 + ce * (eps - eps_n) + cr * (tr - tr_n))))
            if eps in (lo, hi):
                t_slope = max(t_slope, abs(conv.delta(t + 0.5, eps, tr) - conv.delta(t - 0.5, eps, tr)))
    t_op = conv.operating_t(setpoint, eps_n, tr_n)
    steps, counts = conv.slopes(t_op, eps_n, tr_n)
    n = conv.n
    q_std = float(np.sqrt(np.sum(steps ** 2) / 12.0) / n)
    n_std = float(np.sqrt(np.sum((steps * counts) ** 2)) / n)
    lo_d, hi_d = sorted((d0 + ce * (lo - eps_n), d0 + ce * (hi - eps_n)))
    terms = [ErrorTerm(f"emissivity U[{lo:g}, {hi:g}] (conversion {eps_n:g}), per run: "
                       f"{ce:+.4g} degC per unit eps (fit error <= {fit_err:.2g} degC)",
                       stats.uniform(lo_d, hi_d - lo_d), per_run=True)]
    if h > 0 and cr != 0.0:
        a = abs(cr) * h
        terms.append(ErrorTerm(f"reflected temperature U[{tr_n - h:g}, {tr_n + h:g}] degC (conversion {tr_n:g}), "
                               f"per run: {cr:+.4g} degC/degC", stats.uniform(-a, 2 * a), per_run=True))
    if n_std > 0:
        terms.append(ErrorTerm(f"ROI mean of pixel noise (NETD, {np.mean(counts):.3g} counts rms per pixel)",
                               stats.norm(0.0, n_std)))
    terms.append(ErrorTerm(f"ROI mean of ADC rounding ({np.mean(steps):.3g} degC per count; normal "
                           "approximation, Widrow)", stats.norm(0.0, q_std)))
    return Mlx90640ErrorModel(tuple(terms), float(t_op), d0, ce, cr, float(fit_err), float(t_slope), q_std, n_std,
                              float(np.mean(steps)), float(np.mean(counts)))


#: The camera parameters of this model (name -> default), beside the adc_* ones it shares.
PARAMETER_DEFAULTS = {"mlx_emissivity_range": [0.94, 0.96], "mlx_reflected_temperature": -300.0,
                      "mlx_reflected_half_width": 0.0}


def from_camera_parameters(values: dict, image_rate_hz: float) -> Mlx90640Noise:
    """The model from the camera's parameters (scenario section / node): mlx_emissivity_range,
    adc_conversion_emissivity (nominal eps), mlx_reflected_temperature (nominal Tr degC; below
    -273.15 = Ta - 8), mlx_reflected_half_width, adc_ta, adc_vdd, adc_pattern, adc_netd (-1 =
    datasheet). ValueError naming the bad parameter."""
    v = {**PARAMETER_DEFAULTS, "adc_conversion_emissivity": 0.95, "adc_ta": 25.0, "adc_vdd": 3.3,
         "adc_pattern": "chess", "adc_netd": -1.0, **values}
    tr = float(v["mlx_reflected_temperature"])
    netd = float(v["adc_netd"])
    if netd < 0 and netd != -1.0:
        raise ValueError(f"camera parameter 'adc_netd' must be -1 (datasheet) or >= 0 (got {netd})")
    try:
        rng = tuple(float(x) for x in v["mlx_emissivity_range"])
    except (TypeError, ValueError):
        raise ValueError(f"camera parameter 'mlx_emissivity_range' must be [low, high] "
                         f"(got {v['mlx_emissivity_range']!r})") from None
    return Mlx90640Noise(emissivity_range=rng, emissivity=float(v["adc_conversion_emissivity"]),
                         reflected_temperature=None if tr <= -273.15 else tr,
                         reflected_half_width=float(v["mlx_reflected_half_width"]), ta=float(v["adc_ta"]),
                         vdd=float(v["adc_vdd"]), pattern=str(v["adc_pattern"]), netd=None if netd < 0 else netd,
                         image_rate_hz=float(image_rate_hz))
