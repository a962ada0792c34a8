"""The camera's measurement-noise model, in one place: what the simulated MLX90640 adds to a frame,
and what that does to the controller's measurement (the mean of the frame's ROI pixels).

Everything that needs the noise takes it from here: the camera draws frames with it
(:meth:`MeasurementNoise.frame`), the monitor's twin and the offline analysis build the core's
sources from :meth:`MeasurementNoise.roi_error_terms`, and plain Monte Carlo draws from the same
terms (:meth:`MeasurementNoise.sample_roi_error`). A new noise model is a change to this module only.

Model of one frame (degC), pixel (r, c):

    measured[r, c] = round_q( true[r, c] + eps_t + n[r, c] )

* ``eps_t`` -- the per-frame error (the paper's eq. 1): one draw per frame shared by every pixel,
  from ``frame_error`` (the paper's N(0, 0.5^2) or U[-1.5, 1.5], or any scipy.stats distribution);
* ``n[r, c] ~ N(0, pixel_std^2)`` -- independent per-pixel noise (the sensor's NETD), optional;
* ``round_q`` -- rounding to a multiple of ``quantization`` (off when 0).

What the controller sees is the mean over its ``n_roi`` ROI pixels, so the error of its
measurement is the sum of these independent terms (``roi_error_terms``):

1. ``eps_t`` itself;
2. the ROI mean of the pixel noise: N(0, pixel_std^2 / n_roi), exact;
3. the ROI mean of the rounding errors. Rounding is modelled as additive noise independent of the
   signal, U(-q/2, q/2) per pixel and independent between pixels (Widrow's quantisation model; it
   holds when a pixel's value before rounding spreads over a few steps q, e.g. with pixel noise of
   std >= q/2). Their mean, an Irwin-Hall law, is replaced by the normal law of the same variance
   q^2 / (12 n_roi); the W1 error of that replacement is at most 0.375 q / n_roi
   (``quantization_w1_bound``: Stein's-method bound W1 <= E|U|^3 / (sigma^2 sqrt(n)) for a
   normalised sum of n iid terms, with E|U|^3 / sigma^3 = 3 sqrt(3) / 4 for a uniform U).

Pure numpy/scipy, no ROS.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

#: Named per-frame noise presets: the paper's two cases. Parameters: gaussian [sigma], uniform
#: [half_width].
NOISE_PRESETS = {
    "gaussian": (0.5,),   # eps ~ N(0, 0.5^2) degC (paper: N(0, 0.5), std 0.5)
    "uniform": (1.5,),    # eps ~ U[-1.5, 1.5] degC (paper)
}

#: What the camera's ``noise`` parameter accepts (for parameter descriptions and help texts).
NOISE_NAMES = ("none", *NOISE_PRESETS, "mlx90640", "<any continuous scipy.stats distribution name>",
               "a mixture 'w1*name1[:p,...] + w2*name2[:p,...]' (e.g. 0.7*norm:-0.21,0.4 + 0.3*norm:0.49,0.3)")
#: What ``noise_parameters`` holds for each kind of name.
NOISE_PARAMETERS_HELP = ("gaussian [sigma]; uniform [half_width]; scipy names: [shapes..., loc, scale] (degC); "
                         "a mixture: [] (its components carry theirs)")
#: A '+' between two mixture terms (not the sign of an exponent, as in 1e+3).
_MIXTURE_PLUS = re.compile(r"(?<![eE])\+")

#: E|U|^3 / sigma^3 of a uniform U (for the Irwin-Hall -> normal W1 bound).
_UNIFORM_THIRD_ABS = 3.0 * math.sqrt(3.0) / 4.0


def frame_error_distribution(name: str, parameters=()):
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
    if is_mixture_spec(name):
        if params:
            raise ValueError(f"a mixture noise ({name!r}) takes no noise_parameters: its components carry "
                             f"theirs (got {list(params)})")
        return mixture_distribution(name)
    if name == "mlx90640":
        raise ValueError("noise 'mlx90640' is the camera's ADC-level sensor model (its emissivity, reflected "
                         "temperature, pixel noise and rounding), not a per-frame distribution")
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


def is_mixture_spec(spec: str) -> bool:
    """A mixture spec has weighted terms ``w*name...`` (a distribution name never holds '*')."""
    return "*" in str(spec)


def mixture_distribution(spec: str):
    """The :class:`~sls_thermal_plant.mixture.Mixture` of ``'w1*name1[:p,...] + w2*name2[:p,...]'``:
    each component a noise spec of :func:`parse_noise_spec` (``gaussian:0.4``, ``norm:-0.2,0.4``,
    ``laplace:0,0.3``, ...), each weight > 0; weights are normalised to sum 1. ValueError naming the
    bad term otherwise."""
    from .mixture import Mixture

    weights, components = [], []
    for i, term in enumerate(_MIXTURE_PLUS.split(str(spec))):
        w, star, comp = term.partition("*")
        where = f"mixture {spec!r}, term {i + 1} ({term.strip()!r})"
        if not star or not comp.strip():
            raise ValueError(f"{where}: expected weight*name[:p1,...], e.g. 0.7*norm:0,0.4")
        try:
            weight = float(w)
        except ValueError:
            raise ValueError(f"{where}: the weight {w.strip()!r} is not a number") from None
        if not (math.isfinite(weight) and weight > 0):
            raise ValueError(f"{where}: the weight must be finite and > 0, got {weight}")
        if is_mixture_spec(comp):
            raise ValueError(f"{where}: a component cannot be a mixture itself")
        try:
            dist = frame_error_distribution(*parse_noise_spec(comp))
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
        if dist is None:
            raise ValueError(f"{where}: 'none' cannot be a component")
        weights.append(weight)
        components.append(dist)
    return Mixture(weights, components)


def parse_noise_spec(spec: str) -> tuple[str, tuple[float, ...]]:
    """``name[:p1,p2,...]`` -> (name, parameters), the command-line form of the camera's ``noise`` /
    ``noise_parameters`` (same parameter convention), e.g. ``gaussian:0.75``, ``uniform:1.5``,
    ``norm:0.5,0.5`` (loc 0.5, scale 0.5), ``laplace:0,0.35``; a bare name keeps its defaults. A
    mixture ``0.7*norm:-0.21,0.4 + 0.3*norm:0.49,0.3`` (:func:`mixture_distribution`) is its own
    name, with no parameters. The spec is checked by building its distribution: ValueError naming
    the problem."""
    if is_mixture_spec(spec):
        name = " + ".join(t.strip() for t in _MIXTURE_PLUS.split(str(spec).strip()))
        mixture_distribution(name)
        return name, ()
    name, _, rest = str(spec).strip().partition(":")
    name = name.strip()
    if not name:
        raise ValueError(f"noise spec {spec!r}: expected name[:p1,p2,...], e.g. gaussian:0.5 or laplace:0,0.35")
    try:
        params = tuple(float(v) for v in rest.split(",")) if rest.strip() else ()
    except ValueError:
        raise ValueError(f"noise spec {spec!r}: parameters must be numbers separated by commas") from None
    if name == "mlx90640":   # the sensor model: its parameters are the camera's mlx_* / adc_* ones
        if params:
            raise ValueError(f"noise spec {spec!r}: mlx90640 takes no parameters (set the camera's mlx_* / adc_*)")
        return name, params
    frame_error_distribution(name, params)
    return name, params


def format_noise_spec(name: str, parameters=()) -> str:
    """The inverse of :func:`parse_noise_spec`."""
    params = ",".join(f"{float(v):g}" for v in parameters)
    return f"{name}:{params}" if params else name


def quantization_w1_bound(quantization: float, roi_pixels: int) -> float:
    """W1 bound (degC) of replacing the ROI mean of ``roi_pixels`` iid U(-q/2, q/2) rounding errors
    by the normal law of the same variance (module docstring, term 3)."""
    if quantization <= 0:
        return 0.0
    sigma = quantization / math.sqrt(12.0 * roi_pixels)
    return _UNIFORM_THIRD_ABS * sigma / math.sqrt(roi_pixels)


class RunToken:
    """Identity of one run's draw of a per-run error term (see :class:`ErrorTerm`)."""

    __slots__ = ("__weakref__",)


@dataclass(frozen=True)
class ErrorTerm:
    """One independent additive term of the ROI measurement error: what it models, its law.

    ``per_run=False`` (default): a new, independent draw every frame (tick). ``per_run=True``: ONE
    draw per run, shared by every tick of the run (e.g. the emissivity the scene really has): a
    systematic offset the PID cannot see. The term object then stands for one run's draw: its
    ``run`` token keys the draw (``analysis.noise_sources`` gives every call with the same token the
    same source); :meth:`next_run` is the same law for a new, independent run."""

    what: str
    distribution: object   # frozen scipy.stats distribution (or a sample array: empirical)
    per_run: bool = False
    run: object = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        if self.per_run and self.run is None:
            object.__setattr__(self, "run", RunToken())

    def next_run(self) -> "ErrorTerm":
        """This term for a new run: a per-run term gets a new draw, a per-tick term is itself."""
        return ErrorTerm(self.what, self.distribution, True) if self.per_run else self


@dataclass(frozen=True)
class MeasurementNoise:
    """The camera's noise (module docstring). ``frame_error`` is a frozen scipy.stats
    distribution or None; ``name`` says what it is (for logs and reports)."""

    frame_error: object = None
    pixel_std: float = 0.0       # degC; the MLX90640's NETD is ~0.1 K rms at 1 Hz
    quantization: float = 0.0    # degC; 0 = output floats unrounded
    name: str = field(default="none", compare=False)

    def __post_init__(self):
        for attr, parameter in (("pixel_std", "pixel_noise_std"), ("quantization", "quantization")):
            v = getattr(self, attr)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"camera parameter '{parameter}' must be a number >= 0 (got {v!r})")

    @classmethod
    def from_parameters(cls, noise: str = "gaussian", noise_parameters=(), pixel_noise_std: float = 0.0,
                        quantization: float = 0.0) -> "MeasurementNoise":
        """From the camera's ROS parameters (``noise``, ``noise_parameters``, ``pixel_noise_std``,
        ``quantization``); ValueError naming the bad one."""
        return cls(frame_error_distribution(noise, noise_parameters), float(pixel_noise_std),
                   float(quantization), name=str(noise))

    def with_frame_error(self, distribution, name: str | None = None) -> "MeasurementNoise":
        """The same camera with another per-frame error (a frozen scipy.stats distribution, a
        :class:`~sls_thermal_plant.mixture.Mixture`, or None). TypeError naming the problem otherwise:
        the camera draws frames from it (``rvs``)."""
        if distribution is not None and not (hasattr(distribution, "rvs") and hasattr(distribution, "dist")):
            raise TypeError(f"the per-frame noise must be a frozen scipy.stats distribution or a mixture "
                            f"(something the camera can draw from), got {type(distribution).__name__}")
        label = name or ("none" if distribution is None else getattr(distribution.dist, "name", "custom"))
        return MeasurementNoise(distribution, self.pixel_std, self.quantization, name=label)

    # -- the camera ----------------------------------------------------------------------------
    def frame(self, true_image: np.ndarray, seed: int, tick: int) -> np.ndarray:
        """The measured frame (float32, degC) of frame ``tick``, drawn from
        ``numpy.random.default_rng([seed, tick])``: a frame depends only on the seed, the tick and
        the field, so a run is reproducible and a re-sent frame identical."""
        eps, pixel = self.frame_draws(seed, tick, true_image.shape)
        img = true_image + eps + pixel
        q = self.quantization
        if q > 0:
            img = np.round(img / q) * q
        return img.astype(np.float32)

    def frame_draws(self, seed: int, tick: int, shape) -> tuple[float, object]:
        """(eps_t, per-pixel noise array or 0.0) of frame ``tick``."""
        rng = np.random.default_rng([seed, int(tick)])
        eps = 0.0 if self.frame_error is None else float(self.frame_error.rvs(random_state=rng))
        pixel = rng.normal(0.0, self.pixel_std, shape) if self.pixel_std > 0 else 0.0
        return eps, pixel

    # -- the controller's measurement ----------------------------------------------------------
    def roi_error_terms(self, roi_pixels: int) -> tuple[ErrorTerm, ...]:
        """The independent additive terms of the error of the ROI mean of ``roi_pixels`` pixels,
        one draw of each per frame (module docstring); empty without noise."""
        if roi_pixels < 1:
            raise ValueError(f"the region of interest must hold at least one pixel (got {roi_pixels})")
        terms = []
        if self.frame_error is not None:
            terms.append(ErrorTerm(f"per-frame error eps_t ({self.name})", self.frame_error))
        if self.pixel_std > 0:
            terms.append(ErrorTerm(f"ROI mean of per-pixel noise N(0, {self.pixel_std}^2)",
                                   stats.norm(0.0, self.pixel_std / math.sqrt(roi_pixels))))
        if self.quantization > 0:
            terms.append(ErrorTerm(f"ROI mean of rounding to {self.quantization} degC (normal approximation, "
                                   f"W1 <= {quantization_w1_bound(self.quantization, roi_pixels):.2g} degC)",
                                   stats.norm(0.0, self.quantization / math.sqrt(12.0 * roi_pixels))))
        return tuple(terms)

    def is_gaussian(self, roi_pixels: int) -> bool:
        """Whether every term of the ROI error is normal (then the twin's merges are exact)."""
        return all(getattr(t.distribution.dist, "name", "") == "norm" for t in self.roi_error_terms(roi_pixels))

    def sample_roi_error(self, rng: np.random.Generator, iterations: int, samples: int,
                         roi_pixels: int) -> np.ndarray:
        """(iterations, samples) Monte Carlo draws of the ROI measurement error, tick by tick
        (row k draws each term in order, so the first rows do not depend on ``iterations``)."""
        return sample_error_terms(self.roi_error_terms(roi_pixels), rng, iterations, samples)


def sample_error_terms(terms, rng: np.random.Generator, iterations: int, samples: int) -> np.ndarray:
    """(iterations, samples) Monte Carlo draws of the sum of ``terms`` (column j = run j): a per-run
    term (``ErrorTerm.per_run``) is drawn once per run, before the first row, and added to every
    row; the others are drawn row by row, each term in order (so the first rows do not depend on
    ``iterations``, and without per-run terms the stream is what it always was)."""
    out = np.zeros((iterations, samples))
    fixed = np.zeros(samples)
    for term in terms:
        if term.per_run:
            fixed += term.distribution.rvs(size=samples, random_state=rng)
    fresh = [t for t in terms if not t.per_run]
    for k in range(iterations):   # row by row: no (iterations, samples) temporaries
        out[k] += fixed
        for term in fresh:
            out[k] += term.distribution.rvs(size=samples, random_state=rng)
    return out
