"""What every node of the graph shares: parameter declaration with descriptors, start-up
validation that names the bad parameter, QoS profiles, and a main() wrapper with clean shutdown."""
from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import (
    InvalidParameterTypeException,
    InvalidParameterValueException,
    ParameterException,
)
from rclpy.executors import ExternalShutdownException
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

from .camera_model import control_period  # noqa: F401,E402  (re-exported for the nodes)

# Shared by every node (the scenario's `/**` section).
SHARED_PARAMS = ("control_rate_hz", "lockstep", "iterations", "scenario", "scenario_version")


class StartupError(Exception):
    """A parameter is invalid: the node must exit non-zero with this message."""


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    read_only: bool = True
    additional_constraints: str = ""


def declare(node, params: Sequence[Param]) -> dict:
    """Declare ``params`` with descriptors and return their values; StartupError on a bad one."""
    values = {}
    who = node.get_name()
    for p in params:
        desc = ParameterDescriptor(description=p.description, read_only=p.read_only,
                                   additional_constraints=p.additional_constraints)
        if p.low is not None and isinstance(p.default, bool) is False:
            if isinstance(p.default, int):
                desc.integer_range = [IntegerRange(from_value=int(p.low), to_value=int(p.high), step=1)]
            elif isinstance(p.default, float):
                desc.floating_point_range = [FloatingPointRange(from_value=float(p.low), to_value=float(p.high),
                                                                step=0.0)]
        try:
            values[p.name] = node.declare_parameter(p.name, p.default, desc).value
        except InvalidParameterValueException as exc:
            allowed = f"[{p.low}, {p.high}]" if p.low is not None else p.additional_constraints
            raise StartupError(f"{who}: parameter '{p.name}' has an invalid value ({_reason(exc)}); allowed: {allowed}"
                               ) from exc
        except InvalidParameterTypeException as exc:
            raise StartupError(f"{who}: parameter '{p.name}' must be of type {type(p.default).__name__}"
                               f" (like the default {p.default!r}): {_reason(exc)}") from exc
        except ParameterException as exc:
            raise StartupError(f"{who}: parameter '{p.name}': {_reason(exc)}") from exc
    return values


def _reason(exc: Exception) -> str:
    return " ".join(str(exc).split())


def shared_params() -> list[Param]:
    return [
        Param("control_rate_hz", 4.0, "Control rate = camera refresh rate (Hz); one of the MLX90640 rates",
              0.5, 64.0, additional_constraints="one of 0.5, 1, 2, 4, 8, 16, 32, 64"),
        Param("lockstep", True, "Lockstep: the plant advances one period only after the controller answered"),
        Param("iterations", 0, "Control ticks to run; 0 = run until stopped", 0, 10**9),
        Param("scenario", "custom", "Name of the scenario this configuration belongs to"),
        Param("scenario_version", 1, "Version of the scenario file format", 1, 1000),
    ]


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


def stamp_to_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int, msg_stamp):
    msg_stamp.sec, msg_stamp.nanosec = divmod(int(ns), 1_000_000_000)
    return msg_stamp


def params_file_from_argv(argv) -> str | None:
    """The ``--params-file`` given on a node's command line, if any."""
    argv = list(argv or [])
    for i, a in enumerate(argv):
        if a == "--params-file" and i + 1 < len(argv):
            return argv[i + 1]
    return None


def run_node(factory: Callable[[], Any], args=None, on_exit: Callable[[Any], int | None] | None = None) -> int:
    """Create the node, spin it, shut down cleanly; returns the exit status.

    A StartupError exits with status 2. ``on_exit(node)`` runs before the node is destroyed
    (e.g. to close a file) and may return a non-zero status."""
    rclpy.init(args=args if args is not None else sys.argv)
    node = None
    status = 0
    try:
        node = factory()
        rclpy.spin(node)
    except StartupError as exc:
        print(f"[FATAL] {exc}", file=sys.stderr)
        status = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
        # SIGINT/SIGTERM while the node was starting: the context is already shut down
    finally:
        if node is not None:
            if on_exit is not None:
                status = on_exit(node) or status
            try:
                node.destroy_node()
            except Exception:  # already gone while shutting down
                pass
        if rclpy.ok():
            rclpy.try_shutdown()
    return status
