"""Heat-bed thermal plant (paper eq. 4/5 on a grid), its reduced-order control model, and the
MLX90640 thermal-camera model, with their ROS 2 nodes."""

__version__ = "0.1.0"
