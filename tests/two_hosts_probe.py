"""A probe node for tests/test_two_hosts.py, run inside one network namespace (`ip netns exec`).

Prints one line per received message on stdout, flushed: ``<wall time s> <topic> <payload>``, where
the payload is the commanded power (W) for /sls/laser/power, the ROI temperature (degC) for
/sls/plant/roi_temperature, the flag bit mask for /sls/uq/status, and ``<level> <message>`` of
the monitor's "camera frames" status for /diagnostics. Prints ``ready`` once it is spinning.

Usage: python two_hosts_probe.py TOPIC [TOPIC ...]"""
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.qos import QoSProfile, ReliabilityPolicy


def main(topics):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState, Temperature
    from std_msgs.msg import Float64MultiArray

    def out(topic, payload):
        print(f"{time.time():.6f} {topic} {payload}", flush=True)

    handlers = {
        "/sls/laser/power": (JointState, lambda m: out("/sls/laser/power", m.effort[0] if m.effort else "nan")),
        "/sls/plant/roi_temperature": (Temperature, lambda m: out("/sls/plant/roi_temperature", m.temperature)),
        "/sls/uq/status": (Float64MultiArray, lambda m: out("/sls/uq/status", int(m.data[3]) if len(m.data) > 3 else -1)),
        "/diagnostics": (DiagnosticArray, lambda m: [
            out("/diagnostics", f"{s.level[0] if isinstance(s.level, bytes) else s.level} {s.message}")
            for s in m.status if s.name.endswith("camera frames")]),
    }
    rclpy.init(args=["--ros-args", "-r", "__node:=two_hosts_probe"])
    node = rclpy.create_node("two_hosts_probe")
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)   # volatile: only new messages
    for topic in topics:
        msg_class, cb = handlers[topic]
        node.create_subscription(msg_class, topic, cb, qos)
    print("ready", flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    main(sys.argv[1:])
