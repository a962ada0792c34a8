"""PID laser-power controller (paper eq. 6) with clamp and anti-windup, and its ROS 2 node."""

__version__ = "0.1.0"
