"""The QoS profiles behind the topic table's kinds (``sls_graph.topics``)."""
from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

from .topics import SENSOR, TOPICS

#: History kept by every lockstep publisher: a subscriber (a recorder in another process, say) may
#: fall this many ticks behind before anything is lost.
LOCKSTEP_DEPTH = 1000


def sensor_qos(lockstep: bool) -> QoSProfile:
    """Camera/field QoS. Real time: the sensor-data convention (best effort, keep last 5).
    Lockstep: like ``command_qos``, so no frame is lost and a run is deterministic."""
    if not lockstep:
        return qos_profile_sensor_data
    return command_qos()


def command_qos() -> QoSProfile:
    """Commands, lockstep frames and per-tick results: reliable, transient local, keep last 1000.

    Transient local lets a subscriber that matched late (DDS discovery can take seconds) still
    receive every message from the first tick on; volatile subscribers match it too."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=LOCKSTEP_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def qos_of_kind(kind: str, lockstep: bool) -> QoSProfile:
    """The profile of a QoS kind ("sensor" or "command")."""
    return sensor_qos(lockstep) if kind == SENSOR else command_qos()


def topic_qos(topic: str, lockstep: bool = True) -> QoSProfile:
    """The profile the graph uses on ``topic`` (a name of ``TOPICS``)."""
    return qos_of_kind(TOPICS[topic].qos, lockstep)
