"""Scenarios: one ROS 2 parameter file configures every node and the offline analysis.

``load_scenario('paper-gaussian')`` (or 'paper-uniform', or a path to such a YAML) reads the
same file the nodes get with ``--params-file`` and builds the pure models from it, so the live
graph, the monitor's twin and the offline analysis cannot disagree on a parameter. Pure Python.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, fields
from functools import lru_cache
from pathlib import Path

import numpy as np
import yaml

from sls_graph.geometry import control_period
from sls_pid_controller.measurement import default_roi
from sls_pid_controller.pid import PidConfig
from sls_thermal_plant.camera_model import CameraConfig
from sls_thermal_plant.control_model import ControlModel
from sls_thermal_plant.measurement_noise import ErrorTerm, MeasurementNoise, frame_error_distribution
from sls_thermal_plant.mlx90640_noise import NAME as MLX_NOISE, from_camera_parameters
from sls_thermal_plant.model_identification import load_identified
from sls_thermal_plant.plant_model import PlantParams

#: PyYAML's libyaml-based safe loader where the wheel has libyaml (it does on the registry's wheels):
#: the same documents as ``yaml.safe_load``, ~10x faster (a scenario: ~9 -> ~1 ms of every
#: ``load_scenario`` and ``with_overrides``, i.e. most of ``analysis.propagate('paper-uniform')``).
_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _load_yaml(text: str):
    return yaml.load(text, Loader=_SAFE_LOADER)

#: The uq_monitor's noise_model that learns the noise from the innovations (monitor.node).
LEARNED = "learned"

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
SCENARIO_FORMAT_VERSION = 1
NODES = ("thermal_plant", "thermal_camera", "pid_controller", "uq_monitor", "recorder")


@lru_cache(maxsize=1)
def roi_pixel_count() -> int:
    """Pixels the controller averages (its region of interest)."""
    return int(np.count_nonzero(default_roi()))


def scenario_names() -> list[str]:
    return sorted(p.stem.replace("_", "-") for p in SCENARIO_DIR.glob("*.yaml"))


def scenario_path(name_or_path) -> Path:
    """The YAML file of a scenario name ('paper-gaussian') or an existing path."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.is_file():
            raise FileNotFoundError(f"scenario file {p} does not exist")
        return p
    candidate = SCENARIO_DIR / (str(name_or_path).replace("-", "_") + ".yaml")
    if not candidate.is_file():
        raise ValueError(f"unknown scenario '{name_or_path}': use one of {', '.join(scenario_names())} "
                         "or the path of a scenario YAML")
    return candidate


@dataclass(frozen=True)
class Scenario:
    """Everything the analysis needs from a scenario file."""

    name: str
    yaml_text: str
    params: dict            # node name -> its parameters (shared '/**' values merged in)
    iterations: int
    control_rate_hz: float
    lockstep: bool
    plant: PlantParams
    camera: CameraConfig
    pid: PidConfig
    safe_power: float

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate_hz

    @property
    def noise(self):
        """The per-frame measurement error eps_t (frozen scipy.stats distribution) or None."""
        return self.camera.noise_distribution

    @property
    def measurement_noise(self) -> MeasurementNoise:
        """The camera's whole noise model (per-frame error, pixel noise, quantisation)."""
        return self.camera.noise_model

    def measurement_error_terms(self, frame_error=None) -> tuple[ErrorTerm, ...]:
        """The independent terms of the error of the controller's measurement (the ROI mean), one
        draw of each per tick; ``frame_error`` (a frozen scipy.stats distribution) replaces the
        camera's per-frame error eps_t."""
        if frame_error is None and self.camera.sensor is not None:
            return self.sensor_error_terms()
        noise = self.measurement_noise if frame_error is None else \
            self.measurement_noise.with_frame_error(frame_error)
        return noise.roi_error_terms(roi_pixel_count())

    def sensor_error_terms(self) -> tuple[ErrorTerm, ...]:
        """With the camera's ``noise: mlx90640``: the terms derived from the sensor
        (``mlx90640_noise``: emissivity and reflected temperature per run, pixel noise and ADC
        rounding per tick, at the setpoint), plus any degC-level pixel noise / rounding configured.
        Every call is a new run (new per-run draws)."""
        if self.camera.sensor is None:
            raise ValueError("noise mlx90640 needs the camera's noise to be mlx90640 (thermal_camera: noise)")
        return (self.camera.sensor.roi_error_terms(default_roi(), self.pid.setpoint)
                + self.measurement_noise.roi_error_terms(roi_pixel_count()))

    def sensor_error_model(self):
        """How the sensor's terms were derived (``mlx90640_noise.Mlx90640ErrorModel``), or None."""
        if self.camera.sensor is None:
            return None
        return self.camera.sensor.error_model(default_roi(), self.pid.setpoint)

    def assumed_noise(self, name: str | None = None, parameters=()) -> tuple[str, tuple[float, ...]]:
        """The per-frame noise the monitor assumes, as (name, parameters): ``name`` if given, else the
        uq_monitor section's ``noise_model`` / ``noise_model_parameters``, else the camera's own (also
        for ``noise_model: learned`` until the monitor has learned one: ``noise_check.LEARNED``)."""
        if name is None:
            p = self.node_params("uq_monitor")
            name, parameters = str(p.get("noise_model", "") or ""), tuple(p.get("noise_model_parameters", ()) or ())
        if not name or name == LEARNED:   # a learned noise starts from the camera's
            return self.camera.noise, tuple(self.camera.noise_parameters)
        return name, tuple(float(v) for v in parameters)

    def assumed_error_terms(self, name: str | None = None, parameters=()) -> tuple[ErrorTerm, ...]:
        """The terms of the measurement error the monitor's twin propagates: the camera's pixel noise
        and rounding with the assumed per-frame error (``assumed_noise``); ValueError naming the
        bad noise."""
        name, parameters = self.assumed_noise(name, parameters)
        if name == MLX_NOISE:
            return self.sensor_error_terms()   # per-run draws: new ones on every call
        # the terms are immutable and per tick: built once per scenario object (~1-2 ms of frozen
        # scipy laws, about a third of a compiled loop analysis)
        memo = self.__dict__.setdefault("_assumed_terms", {})
        key = (name, parameters)
        if key not in memo:
            frame_error = frame_error_distribution(name, parameters)
            terms = self.measurement_noise.with_frame_error(frame_error, name).roi_error_terms(roi_pixel_count())
            if any(t.per_run for t in terms):
                return terms
            memo[key] = terms
        return memo[key]

    def control_model(self) -> ControlModel:
        """The reduced model the loop analysis and the monitor's twin run: the one identified from
        the grid simulator for this scenario's plant (``model_identification``; its closed-loop
        power matches the grid's). StaleModelError (a ValueError naming the command that
        regenerates it) when the plant parameters differ from those it was identified for."""
        identified = load_identified(self.plant)
        # one ControlModel per identified model (a new file version is a new object): the same
        # frozen object on every call, so the traced program's cache hits by identity
        hit = self.__dict__.get("_control_model")
        if hit is None or hit[0] is not identified:
            hit = self.__dict__["_control_model"] = (
                identified, ControlModel.from_identified(identified, self.plant, self.dt))
        return hit[1]

    def node_params(self, node: str) -> dict:
        return dict(self.params.get(node, {}))

    def with_overrides(self, **changes) -> "Scenario":
        """A copy with shared or per-node parameters changed, e.g. ``iterations=50`` or
        ``thermal_camera={'seed': 3}``."""
        doc = _load_yaml(self.yaml_text)
        for key, value in changes.items():
            if isinstance(value, dict):
                doc.setdefault(key, {}).setdefault("ros__parameters", {}).update(value)
            else:
                doc.setdefault("/**", {}).setdefault("ros__parameters", {})[key] = value
        return parse_scenario(yaml.safe_dump(doc, sort_keys=False), self.name)


def _section(doc: dict, key: str) -> dict:
    block = doc.get(key) or {}
    if not isinstance(block, dict) or not isinstance(block.get("ros__parameters", {}), dict):
        raise ValueError(f"scenario section '{key}' must hold a 'ros__parameters' mapping")
    return dict(block.get("ros__parameters") or {})


def parse_scenario(text: str, default_name: str = "custom") -> Scenario:
    try:
        doc = _load_yaml(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"scenario is not valid YAML: {exc}") from exc
    if not isinstance(doc, dict):
        raise ValueError("scenario must be a YAML mapping of node names to 'ros__parameters'")
    shared = _section(doc, "/**")
    unknown = set(doc) - set(NODES) - {"/**"}
    if unknown:
        raise ValueError(f"scenario has sections for unknown nodes {sorted(unknown)}; known: {list(NODES)}")
    params = {node: {**shared, **_section(doc, node)} for node in NODES}
    version = shared.get("scenario_version", SCENARIO_FORMAT_VERSION)
    if version != SCENARIO_FORMAT_VERSION:
        raise ValueError(f"scenario_version {version} is not supported (this software reads version "
                         f"{SCENARIO_FORMAT_VERSION})")
    rate = float(shared.get("control_rate_hz", 4.0))
    control_period(rate)  # ValueError naming 'control_rate_hz' unless it is an MLX90640 rate
    iterations = shared.get("iterations", 200)
    if not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"scenario parameter 'iterations' must be an integer >= 1 (got {iterations!r})")

    def pick(node, cls, rename=None):
        rename = rename or {}
        names = {f.name for f in fields(cls)}
        out = {}
        for key, value in params[node].items():
            key = rename.get(key, key)
            if key in names:
                out[key] = value
        return out

    plant = PlantParams(**pick("thermal_plant", PlantParams))
    cam = params["thermal_camera"]
    mlx_noise = cam.get("noise", "gaussian") == MLX_NOISE
    camera = CameraConfig(refresh_rate_hz=rate, noise=cam.get("noise", "gaussian"),
                          noise_parameters=tuple(cam.get("noise_parameters", ())),
                          pixel_noise_std=float(cam.get("pixel_noise_std", 0.0)),
                          quantization=float(cam.get("quantization", 0.0)), seed=int(cam.get("seed", 0)),
                          sensor=from_camera_parameters(cam, rate) if mlx_noise else None)
    ctl = params["pid_controller"]
    pid_kwargs = pick("pid_controller", PidConfig)
    pid_kwargs.pop("dt", None)
    if not pid_kwargs.get("tracking_time"):
        pid_kwargs["tracking_time"] = None
    pid = PidConfig(dt=1.0 / rate, **pid_kwargs)
    safe_power = float(ctl.get("safe_power", 0.0))
    if not (math.isfinite(safe_power) and pid.p_min <= safe_power <= pid.p_max):
        raise ValueError(f"pid_controller parameter 'safe_power' must lie in [p_min, p_max] (got {safe_power})")
    scenario = Scenario(name=str(shared.get("scenario", default_name)), yaml_text=text, params=params,
                        iterations=iterations, control_rate_hz=rate, lockstep=bool(shared.get("lockstep", True)),
                        plant=plant, camera=camera, pid=pid, safe_power=safe_power)
    if params["uq_monitor"].get("noise_model"):
        try:
            scenario.assumed_error_terms()
        except ValueError as exc:
            raise ValueError(f"uq_monitor parameter 'noise_model' / 'noise_model_parameters': {exc}") from None
    return scenario


def load_scenario(name_or_path) -> Scenario:
    """Load a scenario by name ('paper-gaussian', 'paper-uniform') or from a YAML path.

    The file is parsed once per version (its modification time and size): while it is unchanged
    the same Scenario comes back, with the noise terms and control model it built already (a
    frozen dataclass; its ``params`` are read, never written, by this package). So
    ``analysis.propagate('paper-uniform')`` by name costs what a loaded scenario's call does."""
    path = scenario_path(name_or_path)
    st = path.stat()
    return _parse_file(os.path.abspath(path), st.st_mtime_ns, st.st_size, path.stem.replace("_", "-"))


@lru_cache(maxsize=32)
def _parse_file(path: str, mtime_ns: int, size: int, default_name: str) -> Scenario:
    return parse_scenario(Path(path).read_text(), default_name)
