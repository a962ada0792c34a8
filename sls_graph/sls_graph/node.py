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
