"""Every topic of the graph: name, message type and QoS kind, in one table. Pure Python: the
message class is imported only when asked for (``Topic.msg_class``).

QoS kinds (profiles in ``sls_graph.qos``):

* ``"sensor"``: the camera image and the temperature field -- in lockstep like ``"command"``, in
  real time the sensor-data convention (best effort, keep last 5);
* ``"command"``: everything else -- reliable, transient local, keep last 1000.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass

SENSOR = "sensor"
COMMAND = "command"
QOS_KINDS = (SENSOR, COMMAND)

CLOCK_TOPIC = "/clock"
FIELD_TOPIC = "/sls/plant/temperature_field"
ROI_TOPIC = "/sls/plant/roi_temperature"
IMAGE_TOPIC = "/sls/camera/image"
RAW_TOPIC = "/sls/camera/raw"
EEPROM_TOPIC = "/sls/camera/eeprom"
MEASURED_TOPIC = "/sls/controller/measured_temperature"
POWER_TOPIC = "/sls/laser/power"
DIAGNOSTICS_TOPIC = "/diagnostics"
UQ_ERROR_TOPIC = "/sls/uq/error"
UQ_POWER_TOPIC = "/sls/uq/power"
UQ_STATUS_TOPIC = "/sls/uq/status"
UQ_TOPICS = (UQ_ERROR_TOPIC, UQ_POWER_TOPIC, UQ_STATUS_TOPIC)


def message_class(msgtype: str):
    """The Python class of a ROS message type written ``pkg/msg/Name``."""
    pkg, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


@dataclass(frozen=True)
class Topic:
    name: str
    msgtype: str      # e.g. "sensor_msgs/msg/Image"
    qos: str          # a QoS kind: "sensor" or "command"

    def __post_init__(self):
        if self.qos not in QOS_KINDS:
            raise ValueError(f"topic {self.name}: QoS kind must be one of {QOS_KINDS} (got {self.qos!r})")

    @property
    def msg_class(self):
        return message_class(self.msgtype)


#: The graph's topics, in the order the README's table lists them.
TOPICS = {t.name: t for t in (
    Topic(CLOCK_TOPIC, "rosgraph_msgs/msg/Clock", COMMAND),
    Topic(FIELD_TOPIC, "sensor_msgs/msg/Image", SENSOR),
    Topic(ROI_TOPIC, "sensor_msgs/msg/Temperature", COMMAND),
    Topic(IMAGE_TOPIC, "sensor_msgs/msg/Image", SENSOR),
    Topic(RAW_TOPIC, "sensor_msgs/msg/Image", SENSOR),
    Topic(EEPROM_TOPIC, "sensor_msgs/msg/Image", COMMAND),
    Topic(MEASURED_TOPIC, "sensor_msgs/msg/Temperature", COMMAND),
    Topic(POWER_TOPIC, "sensor_msgs/msg/JointState", COMMAND),
    Topic(UQ_ERROR_TOPIC, "std_msgs/msg/Float64MultiArray", COMMAND),
    Topic(UQ_POWER_TOPIC, "std_msgs/msg/Float64MultiArray", COMMAND),
    Topic(UQ_STATUS_TOPIC, "std_msgs/msg/Float64MultiArray", COMMAND),
    Topic(DIAGNOSTICS_TOPIC, "diagnostic_msgs/msg/DiagnosticArray", COMMAND),
)}


def parse_topic_counts(entries, what: str, form: str = "'/topic:count'") -> list[tuple[str, int]]:
    """``['/topic:count', ...]`` -> ``[(topic, count), ...]``; otherwise ValueError "<what> <entry>
    must look like <form>", ``what`` naming the source (e.g. "parameter 'wait_for_subscribers' entry")."""
    out = []
    for e in entries:
        topic, sep, count = str(e).rpartition(":")
        if not sep or not topic.startswith("/") or not count.isdigit():
            raise ValueError(f"{what} {e!r} must look like {form}")
        out.append((topic, int(count)))
    return out


def format_topic_counts(counts) -> list[str]:
    """``{topic: count}`` or ``[(topic, count)]`` -> ``['/topic:count', ...]``."""
    items = counts.items() if hasattr(counts, "items") else counts
    return [f"{topic}:{int(n)}" for topic, n in items]
