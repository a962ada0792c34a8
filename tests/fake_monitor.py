"""A stand-in for uq_monitor in runner tests: subscribes like the monitor and publishes a status for
every camera frame except the ticks in $SLS_FAKE_SKIP_TICKS ("3,7"), each after
$SLS_FAKE_DELAY_S wall seconds (a slow monitor)."""
import os
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from sls_graph import uq_wire
from sls_graph.geometry import control_period
from sls_graph.node import create_publisher, create_subscription
from sls_graph.params import declare, shared_params
from sls_graph.stamps import stamp_to_ns, tick_of_stamp
from sls_graph.topics import IMAGE_TOPIC, MEASURED_TOPIC, POWER_TOPIC, UQ_STATUS_TOPIC


def main():
    skip = {int(k) for k in os.environ.get("SLS_FAKE_SKIP_TICKS", "").split(",") if k.strip()}
    delay = float(os.environ.get("SLS_FAKE_DELAY_S", "0"))
    rclpy.init(args=sys.argv)
    node = rclpy.create_node("uq_monitor")
    shared = declare(node, shared_params())
    dt = control_period(shared["control_rate_hz"])
    pub = create_publisher(node, UQ_STATUS_TOPIC)

    def on_frame(img):
        tick = tick_of_stamp(stamp_to_ns(img.header.stamp), dt)
        if tick in skip:
            return
        time.sleep(delay)
        row = dict.fromkeys(uq_wire.STATUS_FIELDS, 0.0)
        row["tick"] = tick
        label, data = uq_wire.encode_status(row)
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(label=label, size=len(data), stride=len(data))]
        msg.data = data
        pub.publish(msg)

    create_subscription(node, IMAGE_TOPIC, on_frame, shared["lockstep"])
    create_subscription(node, POWER_TOPIC, lambda m: None)
    create_subscription(node, MEASURED_TOPIC, lambda m: None)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
