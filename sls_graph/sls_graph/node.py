"""Node start-up and shutdown, and publishers/subscriptions made from the topic table."""
from __future__ import annotations

import sys
from typing import Any, Callable

import rclpy
from rclpy.executors import ExternalShutdownException

from .params import StartupError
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


def run_node(factory: Callable[[], Any], args=None, on_exit: Callable[[Any], int | None] | None = None) -> int:
    """Create the node, spin it, shut down cleanly; returns the exit status.

    A StartupError exits with status 2. ``on_exit(node)`` runs before the node is destroyed
    (e.g. to close a file) and may return a non-zero status."""
    rclpy.init(args=args if args is not None else sys.argv)
    nodes = []

    def body():
        nodes.append(factory())
        rclpy.spin(nodes[0])

    def finish(status: int) -> int:
        if nodes:
            if on_exit is not None:
                status = on_exit(nodes[0]) or status
            try:
                nodes[0].destroy_node()
            except Exception:  # already gone while shutting down
                pass
        return status

    return run_guarded(body, ((StartupError,), 2, "[FATAL]"), finish)
