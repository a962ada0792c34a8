"""Parameter declaration with descriptors and start-up validation that names the bad parameter."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import (
    InvalidParameterTypeException,
    InvalidParameterValueException,
    ParameterException,
)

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


def params_file_from_argv(argv) -> str | None:
    """The ``--params-file`` given on a node's command line, if any."""
    argv = list(argv or [])
    for i, a in enumerate(argv):
        if a == "--params-file" and i + 1 < len(argv):
            return argv[i + 1]
    return None
