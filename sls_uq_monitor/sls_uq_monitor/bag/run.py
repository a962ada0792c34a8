"""One tick-joined view of a recorded run: ``open_run(path) -> RecordedRun``.

Every per-tick message of the graph is joined to its control tick ``k = round(stamp * control
rate)`` (stamp = the message's header stamp in s); the monitor's ``/sls/uq/*`` messages carry their
tick in their ``tick`` field. ``scenario`` is the stored scenario YAML with the shared parameters
the recorder stored as it ran (``param.control_rate_hz``, ``param.iterations``) where they differ
(a graph started with ``-p control_rate_hz:=64`` over a 4 Hz file). The view gives, per
tick k = 0 … n_ticks - 1 (NaN where a tick has no message):

* ``power`` (W, /sls/laser/power ``effort[0]``), ``measured`` (°C, the controller's measured
  temperature), ``error`` (setpoint - measured), ``roi_temperature`` (°C, the plant's true ROI
  temperature, when recorded);
* ``frames`` (n_ticks × 24 × 32 float °C, /sls/camera/image), read on first use (or at once with
  ``open_run(path, frames=True)``);
* ``uq[topic][k] = {field: value}`` for /sls/uq/error, /sls/uq/power, /sls/uq/status (decoded by
  ``sls_graph.uq_wire.decode``) and ``uq_field(topic, field)`` as a per-tick array;
* ``counts[topic]``: messages, distinct ticks, duplicates (a re-sent tick: the first message is
  kept, the others are counted, never double-counted), conflicting duplicates (same tick, other
  value) and undecodable messages.

A tick past the scenario's ``iterations`` stays in ``uq`` and the counts but not in the arrays.
Errors are :class:`RunError` (a :class:`BagError`) naming the bag and what is missing.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import yaml

from sls_graph import uq_wire
from sls_graph.image import decode_frame
from sls_graph.topics import IMAGE_TOPIC, MEASURED_TOPIC, POWER_TOPIC, ROI_TOPIC, UQ_TOPICS

from .errors import BagError
from .reader import deserialize, ensure_type, iter_raw, open_bag, typestore

LOOP_TOPICS = (POWER_TOPIC, MEASURED_TOPIC)
RECORDED_SHARED = ("control_rate_hz", "iterations")    # custom_data 'param.<name>' the view applies


class RunError(BagError):
    """The bag cannot give the view asked for (no scenario, a topic without messages, ...)."""


def tick_of(stamp, rate_hz: float) -> int:
    """The control tick of a header stamp (builtin_interfaces/Time, or ns since the sim epoch)."""
    seconds = stamp * 1e-9 if isinstance(stamp, (int, np.integer)) else stamp.sec + stamp.nanosec * 1e-9
    return int(round(seconds * rate_hz))


@dataclass
class TopicCount:
    """What was read on one per-tick topic."""

    messages: int = 0       # messages on the topic
    ticks: int = 0          # distinct ticks among them
    duplicates: int = 0     # further messages for a tick already seen (the first one is kept)
    conflicting: int = 0    # duplicates whose value differs from the kept one
    undecodable: int = 0    # messages that do not give the topic's per-tick value


def _power(msg):
    if not len(msg.effort):
        raise ValueError("no effort[0]")
    return float(msg.effort[0])


def _temperature(msg):
    return float(msg.temperature)


def _frame(msg):
    return decode_frame(msg.encoding, msg.height, msg.width, msg.step, msg.is_bigendian, msg.data)


def _no_frame(_msg):
    return True          # the first pass only counts the frames and their ticks


# topic -> the per-tick value of one of its messages
_VALUES = {POWER_TOPIC: _power, MEASURED_TOPIC: _temperature, ROI_TOPIC: _temperature,
           **{t: uq_wire.decode for t in UQ_TOPICS}}


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return bool(np.array_equal(a, b, equal_nan=True))


class RecordedRun:
    """A recorded run joined by tick; see the module docstring. Build it with :func:`open_run`."""

    def __init__(self, bag, scenario, require=LOOP_TOPICS, frames=False, recover=False):
        self.bag = bag
        self.recover = bool(recover)
        self.path = bag.path
        self.scenario = scenario
        self.rate_hz = float(scenario.control_rate_hz)
        self.setpoint = float(scenario.pid.setpoint)
        self.topics = {t.name: t for t in bag.topics()}
        missing = [t for t in require if not self.has(t)]
        if missing:
            raise RunError(self.path, f"the bag has no messages on {', '.join(missing)} (needed for the live "
                           f"run; topics present: {', '.join(sorted(self.topics)) or 'none'})")
        self.counts: dict[str, TopicCount] = {}
        self._values: dict[str, dict] = {}
        readers = {t: f for t, f in _VALUES.items() if t in self.topics}
        if self.has(IMAGE_TOPIC):
            readers[IMAGE_TOPIC] = _frame if frames else _no_frame
        self._read(readers)
        self.uq = {t: self._values[t] for t in UQ_TOPICS if t in self.topics}
        power, measured = self._values.get(POWER_TOPIC, {}), self._values.get(MEASURED_TOPIC, {})
        #: ticks with both a power and a measured temperature (the closed loop's ticks), sorted
        self.ticks = np.array(sorted(set(power) & set(measured)), dtype=int)
        if POWER_TOPIC in require and MEASURED_TOPIC in require and not self.ticks.size:
            raise RunError(self.path, "no tick has both a power and a measured temperature")
        last = max((max(v) for v in self._values.values() if v), default=-1)
        self.n_ticks = min(last + 1, int(scenario.iterations))
        self._frames = None if not frames else self._array(IMAGE_TOPIC)

    # -- reading
    def _read(self, readers: dict):
        """One pass over the bag: per topic, {tick: value} (first message kept) and its counts."""
        store = typestore()
        for t in readers:
            self.counts[t] = TopicCount()
            self._values[t] = {}
        known = set()
        for raw in iter_raw(self.bag, list(readers), recover=self.recover):
            count, values = self.counts[raw.topic], self._values[raw.topic]
            count.messages += 1
            try:
                if raw.msgtype not in known:
                    ensure_type(store, self.bag, raw.msgtype)
                    known.add(raw.msgtype)
                msg = deserialize(raw.data, raw.msgtype, store)
                value = readers[raw.topic](msg)
                k = (int(round(value["tick"])) if raw.topic in UQ_TOPICS
                     else tick_of(msg.header.stamp, self.rate_hz))
            except Exception:   # serde errors, missing fields, a frame of the wrong shape, ...
                count.undecodable += 1
                continue
            if k in values:
                count.duplicates += 1
                count.conflicting += not _same(values[k], value)
            else:
                values[k] = value
                count.ticks += 1

    def _array(self, topic) -> np.ndarray:
        if not self.has(topic):
            raise RunError(self.path, f"the bag has no messages on {topic} (topics present: "
                           f"{', '.join(sorted(self.topics)) or 'none'})")
        values = self._values[topic]
        shape = np.shape(next(iter(values.values()))) if values else ()
        out = np.full((self.n_ticks, *shape), np.nan)
        for k, v in values.items():
            if 0 <= k < self.n_ticks:
                out[k] = v
        return out

    @property
    def problems(self) -> list[str]:
        """What is damaged in the bag (empty for an intact bag); only with ``recover=True``."""
        return [str(p) for p in self.bag.problems]

    def has(self, topic: str) -> bool:
        """True if the bag holds messages on ``topic``."""
        t = self.topics.get(topic)
        return t is not None and t.count > 0

    # -- per-tick arrays
    @property
    def power(self) -> np.ndarray:
        return self._array(POWER_TOPIC)

    @property
    def measured(self) -> np.ndarray:
        return self._array(MEASURED_TOPIC)

    @property
    def error(self) -> np.ndarray:
        """Tracking error setpoint - measured temperature (°C)."""
        return self.setpoint - self.measured

    @property
    def roi_temperature(self) -> np.ndarray:
        return self._array(ROI_TOPIC)

    @property
    def frames(self) -> np.ndarray:
        """(n_ticks, 24, 32) camera frames in °C, NaN for ticks without a frame; read on first use."""
        if self._frames is None:
            if self.has(IMAGE_TOPIC):
                self._read({IMAGE_TOPIC: _frame})
            self._frames = self._array(IMAGE_TOPIC)
        return self._frames

    def uq_field(self, topic: str, field: str) -> np.ndarray:
        """``field`` of the monitor's ``topic`` per tick (NaN where not recorded)."""
        if topic not in self.uq:
            raise RunError(self.path, f"the bag has no {topic} (recorded without the monitor?)")
        return np.array([self.uq[topic].get(k, {}).get(field, math.nan) for k in range(self.n_ticks)], float)

    def tick_of(self, stamp) -> int:
        return tick_of(stamp, self.rate_hz)


def open_run(path, *, require=LOOP_TOPICS, frames: bool = False, recover: bool = False) -> RecordedRun:
    """The tick-joined view of the bag at ``path``. Raises :class:`BagError` if the bag cannot be
    opened, :class:`BagDamagedError` (naming every damaged chunk, its time range and the messages
    lost) if a chunk is damaged (``recover=True``: the intact chunks are used, ``run.problems`` says
    what is missing), :class:`RunError` if it stores no (valid) scenario, has no messages on a topic of
    ``require`` (default: the power and the measured temperature) or no tick with both of them."""
    from ..scenario import parse_scenario

    bag = open_bag(path, recover=recover)
    if not bag.scenario_yaml:
        raise RunError(bag.path, "the bag stores no scenario (custom_data 'scenario_yaml' is missing); "
                       "record it with `sls-uq run` or the project's recorder")
    try:
        scenario = parse_scenario(bag.scenario_yaml, default_name=bag.custom_data.get("scenario", "custom"))
        scenario = _as_recorded(scenario, bag.custom_data)
    except (ValueError, TypeError, KeyError, yaml.YAMLError) as exc:
        raise RunError(bag.path, f"the stored scenario is invalid: {exc}") from exc
    return RecordedRun(bag, scenario, tuple(require), frames, recover)


def _as_recorded(scenario, custom_data: dict):
    """``scenario`` with the recorded shared parameters (custom_data ``param.*``) where they differ."""
    changes = {}
    for key in RECORDED_SHARED:
        text = custom_data.get(f"param.{key}")
        if text is not None and yaml.safe_load(text) != getattr(scenario, key):
            changes[key] = yaml.safe_load(text)
    return scenario.with_overrides(**changes) if changes else scenario
