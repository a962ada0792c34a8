"""Node start-up and shutdown, and publishers/subscriptions made from the topic table."""
from __future__ import annotations

import os
import re
import sys
from typing import Any, Callable, Sequence

import rclpy
from rclpy.executors import ExternalShutdownException

from . import params as _params
from .params import Param, StartupError
from .qos import topic_qos
from .topics import TOPICS


def create_publisher(node, topic: str, lockstep: bool = True):
    """A publisher on ``topic`` with the table's message type and QoS."""
    return node.create_publisher(TOPICS[topic].msg_class, topic, topic_qos(topic, lockstep))


def create_subscription(node, topic: str, callback, lockstep: bool = True):
    """A subscription to ``topic`` with the table's message type and QoS."""
    return node.create_subscription(TOPICS[topic].msg_class, topic, callback, topic_qos(topic, lockstep))


def run_guarded(body: Callable[[], None], failure=((), 1, "[ERROR]"),
                finish: Callable[[int], int] | None = None) -> int:
    """Run ``body()`` in the initialised rclpy context, shut down cleanly; returns the exit status.

    ``failure = (exception classes, status, prefix)``: such an exception prints "<prefix> <it>" on
    stderr and gives that status. Ctrl-C and SIGTERM give 0. ``finish(status)`` runs before the
    context is shut down and returns the final status."""
    kinds, code, prefix = failure
    status = 0
    try:
        body()
    except kinds as exc:
        print(f"{prefix} {exc}", file=sys.stderr)
        status = code
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
        # SIGINT/SIGTERM while starting or running: the context is already shut down
    finally:
        if finish is not None:
            status = finish(status)
        if rclpy.ok():
            rclpy.try_shutdown()
    return status


def _init_error(exc: Exception) -> str:
    """rcl's start-up error as one line: which file or argument, and what is wrong with it."""
    text = " ".join(str(exc).split())
    m = re.search(r"Couldn't parse params file: '--params-file (.*?)'\. Error: (.*?)(?:, at /\S+)*$", text)
    if m:
        return f"cannot parse params file {m.group(1)}: {m.group(2).rstrip(' ,.')}"
    text = re.sub(r"(, at /\S+:\d+)+", "", text)
    text = text.removeprefix("failed to initialize rcl: ")
    return f"invalid --ros-args: {text}"


def node_help(name: str, executable: str, params: Sequence[Param], doc: str = "") -> str:
    """The --help text of a node executable: its summary (``doc``'s first paragraph) and parameters."""
    summary = doc.strip().split("\n\n")[0] if doc else ""
    return _params.format_params_help(executable, name, list(params), summary)


DRAIN_IDLE_S = 0.5     # run_node(drain=...): stop once nothing new arrived for this long ...
DRAIN_MAX_S = 10.0     # ... or after this long in all


def _spin_until_signal(node, drain: Callable[[Any], int]) -> None:
    """Spin until SIGINT/SIGTERM, then keep taking what is still queued (``drain(node)`` counts what
    the node has taken) until it is idle: a recorder stopped while it lags the graph keeps the tail."""
    import signal
    import time
    stop = []
    previous = {s: signal.signal(s, lambda *_: stop.append(True)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        while not stop and rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.1)
        t0 = last = time.monotonic()
        count = drain(node)
        while rclpy.ok() and time.monotonic() - last < DRAIN_IDLE_S and time.monotonic() - t0 < DRAIN_MAX_S:
            rclpy.spin_once(node, timeout_sec=0.05)
            if (now := drain(node)) != count:
                count, last = now, time.monotonic()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run_node(factory: Callable[[], Any], args=None, on_exit: Callable[[Any], int | None] | None = None, *,
             name: str, params: Sequence[Param], drain: Callable[[Any], int] | None = None) -> int:
    """Create the node, spin it, shut down cleanly; returns the exit status.

    ``args`` is the process's argv (default ``sys.argv``; ``args[0]`` is the program). ``-h`` /
    ``--help`` before ``--ros-args`` prints the node ``name``'s parameters ``params`` (what it
    declares) and returns 0 without creating a context. An unreadable or unparsable
    ``--params-file``, invalid ROS arguments, or a StartupError (a bad parameter, including a
    command-line value of the wrong type) print one "[FATAL] <node>: ..." line and return 2.
    ``on_exit(node)`` runs before the node is destroyed (e.g. to close a file) and may return a
    non-zero status. ``drain(node)`` (a count of what the node has taken, e.g. messages written):
    on SIGINT/SIGTERM the node first takes what is still queued until the count stays unchanged for
    ``DRAIN_IDLE_S`` (at most ``DRAIN_MAX_S``), then exits as above."""
    argv = [str(a) for a in (args if args is not None else sys.argv)]
    executable = os.path.basename(argv[0]) if argv else getattr(factory, "__name__", "node")
    who = name
    if _params.help_requested(argv):
        module = sys.modules.get(getattr(factory, "__module__", ""))
        sys.stdout.write(node_help(name, executable, params, getattr(module, "__doc__", None) or ""))
        return 0
    try:
        _params.check_params_files(argv)
        if drain is None:
            rclpy.init(args=argv)
        else:   # the signals are ours: rclpy's handler would shut the context down at once
            from rclpy.signals import SignalHandlerOptions
            rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except StartupError as exc:
        print(f"[FATAL] {who}: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # rclpy's RCLError and friends: rcl rejected the ROS arguments
        if type(exc).__module__.startswith("rclpy"):
            print(f"[FATAL] {who}: {_init_error(exc)}", file=sys.stderr)
            return 2
        raise
    _params.set_command_line(argv)
    nodes = []

    def body():
        nodes.append(factory())
        for what in _params.undeclared_overrides(nodes[0]):
            nodes[0].get_logger().warning(f"no parameter {what}: ignored (see {executable} --help)")
        if drain is None:
            rclpy.spin(nodes[0])
        else:
            _spin_until_signal(nodes[0], drain)

    def finish(status: int) -> int:
        _params.set_command_line(None)
        if nodes:
            if on_exit is not None:
                status = on_exit(nodes[0]) or status
            try:
                nodes[0].destroy_node()
            except Exception:  # already gone while shutting down
                pass
        return status

    return run_guarded(body, ((StartupError,), 2, "[FATAL]"), finish)
