"""Identification of the reduced control model from the grid simulator itself.

The physics-derived first-order model (``ControlModel.from_plant``) drops the lateral conduction
out of the ROI: it needs 2.003 W at the paper's steady state where the grid plant needs 2.067 W, a
bias of one standard deviation of the power under the paper's noise. So the model the twin and the
analysis use is identified from the simulator:

1. the grid plant (``plant_model.HeatBedPlant``, the scenario's parameters) is driven from its
   initial state by a seeded random multilevel power sequence (levels uniform on [0, p_max], each
   held 1-8 control periods: rich in every frequency the loop excites), ``TICKS`` periods of
   ``DT`` s; the output is the noise-free ROI mean y (what the controller measures without noise);
2. ARX models x[k+1] = sum_i a_i x[k-i] + sum_i b_i P[k-i] (x = y - T_heater) of orders 1..3 are
   fitted by least squares (``numpy.linalg.lstsq``) on the first two thirds and validated by a
   free-run simulation on the last third; the order is the smallest whose validation RMS error is
   within 10 % of the best or below ``NEGLIGIBLE_RMS`` (100x below the paper's 0.5 degC noise);
3. the first-order fit is stored in continuous time (static gain K = b / (1 - a) in degC/W, time
   constant tau = -DT / ln a), so any control period dt gets its exact zero-order-hold
   discretisation a = exp(-dt / tau), b = K (1 - a).

The result is a small JSON file per plant-parameter set, named by a fingerprint of the plant
parameters, the camera geometry and this protocol (``fingerprint``); ``load_identified`` finds it
and refuses a missing one (``StaleModelError``: regenerate with ``sls-uq model identify``) — a model
identified for other parameters is never used silently. The shipped files are in ``models/``;
``SLS_UQ_MODEL_PATH`` (directories separated by ':') is searched first.

Pure numpy, no ROS.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import stat
from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from pathlib import Path

import numpy as np

from sls_graph.geometry import specimen_roi_mask

from .camera_model import CameraConfig, ThermalCamera
from .plant_model import HeatBedPlant, PlantParams

#: Identification protocol (bump PROTOCOL when any of these changes: stored models become stale).
PROTOCOL = 1
DT = 0.25            # s, control period of the identification run
TICKS = 1200         # control periods simulated
SEED = 0             # seed of the excitation
MAX_ORDER = 3
NEGLIGIBLE_RMS = 0.005   # degC
MODEL_DIR = Path(__file__).resolve().parent / "models"


class StaleModelError(ValueError):
    """No identified control model for these plant parameters."""


class IdentificationError(ValueError):
    """The grid simulator's response cannot be captured by the supported model."""


@dataclass(frozen=True)
class IdentifiedModel:
    """A first-order continuous-time model identified from the grid (module docstring)."""

    gain: float              # degC/W, static gain K
    time_constant: float     # s, tau
    fingerprint: str
    protocol: int
    dt_identified: float
    orders: dict             # order -> {"fit_rms": degC, "validation_rms": degC}
    order: int
    plant: dict              # the plant parameters it was identified for

    def as_dict(self) -> dict:
        return asdict(self)


@lru_cache(maxsize=64)   # every analysis asks (~0.1 ms a hash); PlantParams is frozen
def fingerprint(params: PlantParams) -> str:
    """Hash of what the identified model depends on: every plant parameter, the camera's ROI and
    the identification protocol."""
    h = hashlib.sha256()
    h.update(json.dumps(_plant_dict(params), sort_keys=True).encode())
    h.update(np.ascontiguousarray(specimen_roi_mask(), dtype=np.uint8).tobytes())
    h.update(f"protocol={PROTOCOL} dt={DT} ticks={TICKS} seed={SEED}".encode())
    return h.hexdigest()[:16]


def _plant_dict(params: PlantParams) -> dict:
    """The parameters as JSON numbers; 20 and 20.0 (YAML may give either) are the same value."""
    return {f.name: (int(v) if f.type == "int" else float(v))
            for f in fields(PlantParams) for v in [getattr(params, f.name)]}


def excitation(p_max: float, ticks: int = TICKS, seed: int = SEED) -> np.ndarray:
    """Random multilevel power sequence: levels uniform on [0, p_max], each held 1-8 periods."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < ticks:
        out += [float(rng.uniform(0.0, p_max))] * int(rng.integers(1, 9))
    return np.array(out[:ticks])


def grid_response(params: PlantParams, powers: np.ndarray, dt: float = DT) -> np.ndarray:
    """Noise-free ROI mean temperature (degC) before each power and after the last one."""
    plant = HeatBedPlant(params)
    camera = ThermalCamera(CameraConfig(noise="none"), plant.n)
    roi = specimen_roi_mask(plant.specimen)
    ys = []
    for p in powers:
        ys.append(float(camera.true_image(plant.field)[roi].mean()))
        plant.step(float(p), dt)
    ys.append(float(camera.true_image(plant.field)[roi].mean()))
    return np.array(ys)


def _arx_fit(x, u, n, start, stop):
    """Least-squares ARX(n, n) on steps k = start..stop-1 (predicting x[k+1])."""
    rows = [[x[k - i] for i in range(n)] + [u[k - i] for i in range(n)] for k in range(max(start, n - 1), stop)]
    target = [x[k + 1] for k in range(max(start, n - 1), stop)]
    theta, *_ = np.linalg.lstsq(np.array(rows), np.array(target), rcond=None)
    resid = np.array(target) - np.array(rows) @ theta
    return theta[:n], theta[n:], float(np.sqrt(np.mean(resid ** 2)))


def _free_run(a, b, x, u, start, stop):
    """Simulate x[start+1..stop] from the measured history before ``start`` (inputs measured)."""
    n = len(a)
    sim = list(x[:start + 1])
    for k in range(start, stop):
        sim.append(sum(a[i] * sim[k - i] for i in range(n)) + sum(b[i] * u[k - i] for i in range(n)))
    return float(np.sqrt(np.mean((np.array(sim[start + 1:]) - x[start + 1:stop + 1]) ** 2)))


def identify(params: PlantParams, ticks: int = TICKS, seed: int = SEED) -> IdentifiedModel:
    """Identify the control model of ``params`` from the grid simulator (module docstring)."""
    u = excitation(params.laser_p_max, ticks, seed)
    x = grid_response(params, u) - params.heater_temperature
    split = 2 * ticks // 3
    orders = {}
    fits = {}
    for n in range(1, MAX_ORDER + 1):
        a, b, rms = _arx_fit(x, u, n, 0, split)
        orders[n] = {"fit_rms": rms, "validation_rms": _free_run(a, b, x, u, split, ticks)}
        fits[n] = (a, b)
    best = min(v["validation_rms"] for v in orders.values())
    order = next(n for n in sorted(orders)
                 if orders[n]["validation_rms"] <= max(1.1 * best, NEGLIGIBLE_RMS))
    if order != 1:
        raise IdentificationError(
            f"the grid simulator needs a control model of order {order} (validation RMS "
            f"{orders[order]['validation_rms']:.2g} degC vs {orders[1]['validation_rms']:.2g} for order 1); "
            "the twin supports first-order models only")
    a, b, _ = _arx_fit(x, u, 1, 0, ticks)          # the chosen order on all the data
    a1, b1 = float(a[0]), float(b[0])
    if not 0.0 < a1 < 1.0 or b1 <= 0.0:
        raise IdentificationError(f"identified model is not a stable, positive-gain first-order system "
                                  f"(a={a1}, b={b1})")
    return IdentifiedModel(gain=b1 / (1.0 - a1), time_constant=-DT / math.log(a1), fingerprint=fingerprint(params),
                           protocol=PROTOCOL, dt_identified=DT,
                           orders={str(k): v for k, v in orders.items()}, order=order,
                           plant=_plant_dict(params))


def model_path(params: PlantParams, directory: Path | str = MODEL_DIR) -> Path:
    return Path(directory) / f"control_model_{fingerprint(params)}.json"


def save(model: IdentifiedModel, directory: Path | str = MODEL_DIR) -> Path:
    path = Path(directory) / f"control_model_{model.fingerprint}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(model.as_dict(), indent=1) + "\n")
    return path


def _search_dirs() -> list[str]:
    """SLS_UQ_MODEL_PATH's directories, then the package's, as plain strings: every analysis
    looks the model up (pathlib's parsing was ~60 us of a ~2 ms analysis)."""
    return [p for p in os.environ.get("SLS_UQ_MODEL_PATH", "").split(":") if p] + [_MODEL_DIR_STR]


_MODEL_DIR_STR = str(MODEL_DIR)


def search_path() -> list[Path]:
    return [Path(p) for p in _search_dirs()]


@lru_cache(maxsize=16)
def _read_model(path: str, mtime_ns: int, size: int) -> IdentifiedModel:
    """The model file's contents, read once per version of the file (keyed by its modification
    time and size: a re-identified model is read again); every analysis loads it (~0.3 ms)."""
    return IdentifiedModel(**json.loads(Path(path).read_text()))


def load_identified(params: PlantParams) -> IdentifiedModel:
    """The identified model for ``params``; StaleModelError if none was identified for them."""
    fp = fingerprint(params)
    for directory in _search_dirs():
        path = os.path.join(directory, f"control_model_{fp}.json")
        try:
            st = os.stat(path)
        except OSError:
            continue
        if stat.S_ISREG(st.st_mode):
            model = _read_model(path, st.st_mtime_ns, st.st_size)
            if model.fingerprint != fp or model.protocol != PROTOCOL:
                raise StaleModelError(f"{path}: identified for other plant parameters or protocol; "
                                      "regenerate it with `sls-uq model identify --config <scenario>`")
            return model
    raise StaleModelError(
        f"no control model identified for these plant parameters (fingerprint {fp}, "
        f"searched {', '.join(str(p) for p in search_path())}): the reduced model must be identified from "
        "the grid simulator first: `sls-uq model identify --config <scenario>` (about 10 s)")
