"""A stand-in for pid_controller in runner tests: answers every camera frame with a constant power
command stamped like the frame, except the ticks in $SLS_FAKE_SKIP_TICKS ("5,39")."""
import os
import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from sensor_msgs.msg import JointState

from sls_graph.geometry import control_period
from sls_graph.node import create_publisher, create_subscription
from sls_graph.params import declare, shared_params
from sls_graph.stamps import stamp_to_ns, tick_of_stamp
from sls_graph.topics import IMAGE_TOPIC, POWER_TOPIC


def main():
    skip = {int(k) for k in os.environ.get("SLS_FAKE_SKIP_TICKS", "").split(",") if k.strip()}
    rclpy.init(args=sys.argv)
    node = rclpy.create_node("pid_controller")
    shared = declare(node, shared_params())
    dt = control_period(shared["control_rate_hz"])
    pub = create_publisher(node, POWER_TOPIC)

    def on_frame(img):
        if tick_of_stamp(stamp_to_ns(img.header.stamp), dt) in skip:
            return
        msg = JointState()
        msg.header.stamp = img.header.stamp
        msg.name = ["laser"]
        msg.effort = [1.0]
        pub.publish(msg)

    create_subscription(node, IMAGE_TOPIC, on_frame, shared["lockstep"])
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
