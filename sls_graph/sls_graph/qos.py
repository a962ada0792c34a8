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


#: Real time: frames a subscriber may have queued (not yet taken) before the oldest is dropped --
#: one second at the camera's fastest refresh rate (64 Hz), so a process that two shared cores
#: stall for a few hundred ms loses nothing (the sensor-data profile's 5 lost 12-20 frames per
#: 1280-tick 64 Hz run here).
REALTIME_SENSOR_DEPTH = 64


def sensor_qos(lockstep: bool) -> QoSProfile:
    """Camera/field QoS. Real time: the sensor-data convention (best effort, volatile) with a
    history of ``REALTIME_SENSOR_DEPTH``. Lockstep: like ``command_qos``, so no frame is lost and a
    run is deterministic."""
    if not lockstep:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=REALTIME_SENSOR_DEPTH,
                          reliability=qos_profile_sensor_data.reliability,
                          durability=qos_profile_sensor_data.durability)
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
