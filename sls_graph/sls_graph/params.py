"""Parameter declaration with descriptors and start-up validation that names the bad parameter."""
from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass
from typing import Any, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.parameter import Parameter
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
    """Declare ``params`` with descriptors and return their values; StartupError on a bad one.

    Before each declaration, the values the command line gives the parameter (``--params-file``
    sections and ``-p [node:]name:=value`` rules, see ``set_command_line``) are checked against
    the parameter's type: rcl keeps a ``-p`` value of another type next to the file's value and
    rclpy then reads the file's, so ``-p pid_controller:kp:=abc`` would otherwise be ignored."""
    values = {}
    who = node.get_name()
    for p in params:
        check_command_line_override(node, p)
        desc = ParameterDescriptor(description=p.description, read_only=p.read_only,
                                   additional_constraints=p.additional_constraints)
        if p.low is not None and isinstance(p.default, bool) is False:
            if isinstance(p.default, int):
                desc.integer_range = [IntegerRange(from_value=int(p.low), to_value=int(p.high), step=1)]
            elif isinstance(p.default, float):
                desc.floating_point_range = [FloatingPointRange(from_value=float(p.low), to_value=float(p.high),
                                                                step=0.0)]
        # an empty tuple default declares a double array that is empty unless given: rclpy would type a
        # plain [] as a byte array and then refuse a double array from the params file
        empty_doubles = isinstance(p.default, tuple) and not p.default
        try:
            value = node.declare_parameter(p.name, Parameter.Type.DOUBLE_ARRAY if empty_doubles else p.default,
                                           desc).value
            # an empty YAML list arrives as "not set" (None): it means an empty array here
            values[p.name] = [] if value is None and isinstance(p.default, (list, tuple)) else value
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


# --------------------------------------------------------------------------------------------
# Command line: ``--ros-args`` parameter sources, their checks, and the nodes' --help text.

_COMMAND_LINE: list[str] | None = None  # argv of the node process (set by sls_graph.node.run_node)


def set_command_line(argv) -> None:
    """Make ``argv`` the command line whose parameter sources ``declare`` checks (None: none)."""
    global _COMMAND_LINE
    _COMMAND_LINE = None if argv is None else [str(a) for a in argv]
    _FILE_CACHE.clear()


def ros_args(argv) -> list[str]:
    """The arguments inside ``--ros-args`` sections of ``argv`` (up to ``--`` or the next section)."""
    out, inside = [], False
    argv = list(argv or [])
    for a in (argv if argv[:1] == ["--ros-args"] else argv[1:]):
        if a == "--ros-args":
            inside = True
        elif a == "--" and inside:
            inside = False
        elif inside:
            out.append(a)
    return out


def help_requested(argv) -> bool:
    """``-h``/``--help`` among the arguments before the first ``--ros-args``."""
    for a in list(argv or [])[1:]:
        if a == "--ros-args":
            return False
        if a in ("-h", "--help"):
            return True
    return False


def parameter_sources(argv) -> list[tuple[str, Any]]:
    """The parameter sources of ``argv``'s ``--ros-args``, in order: ``("file", path)`` and
    ``("rule", (node or None, name, value text, rule text))``."""
    args, out, i = ros_args(argv), [], 0
    while i < len(args):
        a = args[i]
        if a == "--params-file" and i + 1 < len(args):
            out.append(("file", args[i + 1]))
            i += 2
            continue
        rule = None
        if a in ("-p", "--param") and i + 1 < len(args):
            rule, i = args[i + 1], i + 2
        else:
            i += 1
        if rule is not None and ":=" in rule:
            lhs, text = rule.split(":=", 1)
            node, _, name = lhs.rpartition(":")
            out.append(("rule", (node or None, name, text, rule)))
    return out


_TRUE = {"y", "Y", "yes", "Yes", "YES", "true", "True", "TRUE", "on", "On", "ON"}
_FALSE = {"n", "N", "no", "No", "NO", "false", "False", "FALSE", "off", "Off", "OFF"}


def _rcl_scalar(text: str):
    """A plain YAML scalar typed as rcl's parameter parser types it: bool, integer, double, string."""
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    if text == "":
        return None
    try:
        return int(text, 0) if "_" not in text else text
    except ValueError:
        pass
    try:
        return float(text) if "_" not in text else text
    except ValueError:
        pass
    low = text.lower()
    if low in (".inf", "+.inf"):
        return math.inf
    if low == "-.inf":
        return -math.inf
    if low == ".nan":
        return math.nan
    return text


def _from_node(node):
    import yaml
    if isinstance(node, yaml.ScalarNode):
        return node.value if node.style in ("'", '"', "|", ">") else _rcl_scalar(node.value)
    if isinstance(node, yaml.SequenceNode):
        return [_from_node(n) for n in node.value]
    if isinstance(node, yaml.MappingNode):
        return {str(k.value): _from_node(v) for k, v in node.value}
    return None


def _load_yaml(text: str):
    """YAML text with scalars typed the way rcl types parameter values (e.g. 1e-3 is a double)."""
    import yaml
    node = yaml.compose(text, Loader=yaml.SafeLoader)
    return None if node is None else _from_node(node)


_FILE_CACHE: dict[str, Any] = {}


def read_params_file(path: str) -> Any:
    """The parsed YAML of a ``--params-file``; StartupError naming the file and the problem."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as exc:
        raise StartupError(f"cannot read params file {path}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise StartupError(f"cannot read params file {path}: not UTF-8 text ({exc.reason})") from exc
    import yaml
    try:
        data = _load_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or _reason(exc)
        raise StartupError(f"cannot parse params file {path}: {problem}{where}") from exc
    if data is not None and not isinstance(data, dict):
        raise StartupError(f"cannot parse params file {path}: expected a mapping of node names to "
                           f"'ros__parameters' sections, got a {type(data).__name__}")
    return data


def check_params_files(argv) -> None:
    """Every ``--params-file`` of ``argv`` is readable and parses; StartupError otherwise."""
    for kind, path in parameter_sources(argv):
        if kind == "file":
            read_params_file(path)


def _file_sections(data, prefix=""):
    """(node key, flat parameters) of each ``ros__parameters`` section of a params file."""
    if not isinstance(data, dict):
        return
    for key, sub in data.items():
        if key == "ros__parameters":
            flat = {}
            _flatten(sub, "", flat)
            yield prefix or "/**", flat
        elif isinstance(sub, dict):
            yield from _file_sections(sub, f"{prefix}/{str(key).strip('/')}")


def _flatten(d, prefix, out):
    if isinstance(d, dict):
        for k, v in d.items():
            if isinstance(v, dict):
                _flatten(v, f"{prefix}{k}.", out)
            else:
                out[f"{prefix}{k}"] = v


def _node_matches(pattern: str | None, node) -> bool:
    if pattern is None or pattern.strip("/") in ("**", "*"):
        return True
    pattern = pattern.strip("/")
    return pattern in (node.get_name(), node.get_fully_qualified_name().strip("/"))


def type_name(value) -> str:
    """The ROS 2 parameter type name of a Python value (as YAML/rcl would type it)."""
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "double"
    if isinstance(value, str):
        return "string"
    if isinstance(value, (bytes, bytearray)):
        return "byte array"
    if isinstance(value, tuple) and not value:
        return "double array"   # a Param default: an empty double array (see declare)
    if isinstance(value, (list, tuple)):
        kinds = {type_name(v) for v in value}
        if any(isinstance(v, (list, tuple)) for v in value):
            return "nested array"
        if not kinds:
            return "array"
        return f"{kinds.pop()} array" if len(kinds) == 1 else "mixed array"
    if value is None:
        return "empty value"
    return type(value).__name__


def _compatible(value, default) -> bool:
    got, want = type_name(value), type_name(default)
    return got == want or (got == "array" and want.endswith("array")) or (want == "array" and got.endswith(" array"))


def check_command_line_override(node, p: Param) -> None:
    """StartupError when a command-line source gives ``p`` a value of another type than its default."""
    if _COMMAND_LINE is None:
        return
    who = node.get_name()
    for kind, src in parameter_sources(_COMMAND_LINE):
        if kind == "file":
            if src not in _FILE_CACHE:
                try:
                    _FILE_CACHE[src] = read_params_file(src)
                except StartupError:
                    _FILE_CACHE[src] = None  # reported before rclpy.init
            data = _FILE_CACHE[src]
            for key, flat in _file_sections(data):
                if p.name in flat and _node_matches(key, node) and not _compatible(flat[p.name], p.default):
                    raise StartupError(
                        f"{who}: parameter '{p.name}' in params file {src} (section '{key.strip('/')}') is "
                        f"{_describe(flat[p.name])}, expected {_article(type_name(p.default))} "
                        f"(like the default {p.default!r})")
        else:
            pattern, name, text, rule = src
            if name != p.name or not _node_matches(pattern, node):
                continue
            try:
                value = _load_yaml(text)
            except Exception:  # rcl already rejected what it cannot parse
                continue
            if not _compatible(value, p.default):
                raise StartupError(
                    f"{who}: parameter '{p.name}' on the command line (-p {rule}) is {_describe(value)}, "
                    f"expected {_article(type_name(p.default))} (like the default {p.default!r})")


def undeclared_overrides(node) -> list[str]:
    """Command-line parameter values addressed to this node by name (``-p NODE:NAME:=VALUE`` or a
    ``NODE:`` params-file section) for parameters it does not declare: rcl ignores them silently,
    so a misspelt name would go unnoticed."""
    if _COMMAND_LINE is None:
        return []
    out = []
    for kind, src in parameter_sources(_COMMAND_LINE):
        if kind == "file":
            data = _FILE_CACHE.get(src)
            for key, flat in _file_sections(data):
                if key != "/**" and _node_matches(key, node):
                    out += [f"'{name}' (params file {src}, section '{key.strip('/')}')"
                            for name in flat if not node.has_parameter(name)]
        else:
            pattern, name, _text, rule = src
            if pattern is not None and pattern.strip("/") not in ("**", "*") and _node_matches(pattern, node) \
                    and not node.has_parameter(name):
                out.append(f"'{name}' (-p {rule})")
    return out


def _article(name: str) -> str:
    return ("an " if name[0] in "aeiou" else "a ") + name


def _describe(value) -> str:
    return f"{_article(type_name(value))} ({value!r})"


def _fmt_number(x) -> str:
    if isinstance(x, float) and math.isfinite(x) and x == int(x) and abs(x) < 1e5:
        return f"{x:.1f}"
    return f"{x:g}" if isinstance(x, float) else str(x)


def format_params_help(executable: str, node_name: str, params: Sequence[Param], description: str = "") -> str:
    """The --help text of a node executable: usage, its parameters (type, default, range, read-only)."""
    lines = [f"usage: {executable} [-h] [--ros-args [--params-file FILE] [-p {node_name}:NAME:=VALUE ...]"
             f" [-r FROM:=TO ...]]", ""]
    if description:
        lines += [textwrap.fill(" ".join(description.split()), 96), ""]
    lines += [
        "options:",
        "  -h, --help            show this help message and exit (before --ros-args)",
        "  --ros-args ...        ROS arguments, handled by rcl:",
        "      --params-file FILE        a ROS 2 parameter file, e.g. a scenario YAML with a",
        f"                                '{node_name}:' and/or '/**:' section of 'ros__parameters'",
        f"      -p {node_name}:NAME:=VALUE",
        "                                override one parameter (a YAML value whose type matches the",
        "                                parameter's: 0.2 or 1.0 for a double, not 1)",
        "      -r __node:=NEW_NAME       remap the node name",
        "",
        "A parameter of the wrong type or out of its range, or an unreadable or unparsable params",
        "file, stops the node with exit status 2 and a one-line message naming it.",
        "",
        f"parameters of {node_name} (NAME  type  default  [range]):",
    ]
    for p in params:
        rng = ""
        if p.low is not None and not isinstance(p.default, (bool, str, list)):
            rng = f"  [{_fmt_number(p.low)}, {_fmt_number(p.high)}]"
        if p.additional_constraints:
            rng += f"  ({p.additional_constraints})"
        default = _fmt_number(p.default) if isinstance(p.default, float) else repr(list(p.default)) \
            if isinstance(p.default, tuple) else repr(p.default)
        ro = "" if p.read_only else "  (changeable at run time)"
        lines.append(f"  {p.name}  {type_name(p.default)}  default {default}{rng}{ro}")
        lines += textwrap.wrap(p.description, 92, initial_indent="      ", subsequent_indent="      ")
    return "\n".join(lines) + "\n"
