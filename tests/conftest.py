"""Shared test set-up.

Each pytest process gets its own ROS domain and keeps discovery on this host, so concurrent test
runs (and anything else on the machine) cannot talk to each other's graphs."""
import os
import random

import pytest

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
if "SLS_TEST_KEEP_DOMAIN" not in os.environ:
    # Fast DDS supports domain ids 0..232 with default ports; stay in the well-tested 1..101.
    os.environ["ROS_DOMAIN_ID"] = str(random.Random(os.getpid()).randint(1, 101))


@pytest.fixture(scope="module")
def ros_context():
    """rclpy initialised for the module's tests, shut down after them."""
    import rclpy
    rclpy.init()
    yield
    rclpy.try_shutdown()
