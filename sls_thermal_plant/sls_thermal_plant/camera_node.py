"""`thermal_camera` node: the simulated MLX90640.

Subscribes to the plant's temperature field and publishes, for every field, one 24 x 32 frame
(`sensor_msgs/Image`, encoding 32FC1, degC, row 0 = top of the print area) stamped with the
field's tick. The frame's noise is drawn from (seed, tick), so a re-sent field gives an identical
frame and a run is reproducible.
"""
from __future__ import annotations

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import Image

from sls_graph.geometry import control_period
from sls_graph.image import image_from_array
from sls_graph.node import create_publisher, create_subscription, run_node
from sls_graph.params import Param, StartupError, declare, shared_params
from sls_graph.stamps import stamp_to_ns, tick_of_stamp
from sls_graph.topics import FIELD_TOPIC, IMAGE_TOPIC

from .camera_model import CameraConfig, ThermalCamera
from .measurement_noise import NOISE_NAMES, NOISE_PARAMETERS_HELP


def camera_param_list() -> list[Param]:
    return [
        Param("noise", "gaussian", "Per-frame measurement error eps_t: " + ", ".join(NOISE_NAMES),
              additional_constraints=" | ".join(NOISE_NAMES)),
        Param("noise_parameters", [0.5], "Noise parameters: " + NOISE_PARAMETERS_HELP),
        Param("pixel_noise_std", 0.0, "Independent per-pixel noise std (degC); 0 = off", 0.0, 100.0),
        Param("quantization", 0.0, "Output quantisation step (degC): each pixel rounded to a multiple of it; "
              "0 = off", 0.0, 100.0),
        Param("seed", 0, "Seed of the noise generator", 0, 2**31 - 1),
        Param("frame_id", "mlx90640_optical_frame", "frame_id of the published images"),
    ]


class ThermalCameraNode(Node):
    def __init__(self, **kwargs):
        super().__init__("thermal_camera", **kwargs)
        shared = declare(self, shared_params())
        values = declare(self, camera_param_list())
        try:
            self.dt = control_period(shared["control_rate_hz"])
            self.config = CameraConfig(refresh_rate_hz=shared["control_rate_hz"], noise=values["noise"],
                                       noise_parameters=tuple(values["noise_parameters"]),
                                       pixel_noise_std=values["pixel_noise_std"],
                                       quantization=values["quantization"], seed=values["seed"])
        except ValueError as exc:
            raise StartupError(f"thermal_camera: {exc}") from exc
        self.frame_id = values["frame_id"]
        self._camera = None
        self.image_pub = create_publisher(self, IMAGE_TOPIC, shared["lockstep"])
        create_subscription(self, FIELD_TOPIC, self._on_field, shared["lockstep"])
        self.get_logger().info(f"camera ready: {self.config.refresh_rate_hz} Hz, noise {self.config.noise}"
                               f"{list(self.config.noise_parameters)}, seed {self.config.seed}")

    def _on_field(self, msg: Image):
        if msg.encoding != "32FC1" or msg.height != msg.width or len(msg.data) != 4 * msg.height * msg.width:
            self.get_logger().error(f"ignored a malformed temperature field ({msg.encoding}, "
                                    f"{msg.height}x{msg.width}, {len(msg.data)} bytes)", throttle_duration_sec=1.0)
            return
        field = np.flipud(np.frombuffer(bytes(msg.data), dtype="<f4").reshape(msg.height, msg.width)).astype(float)
        if self._camera is None or self._camera_cells != msg.height:
            self._camera = ThermalCamera(self.config, msg.height)
            self._camera_cells = msg.height
        ns = stamp_to_ns(msg.header.stamp)
        self.image_pub.publish(image_from_array(self._camera.frame(field, tick_of_stamp(ns, self.dt)), ns,
                                                self.frame_id))


def main(args=None):
    raise SystemExit(run_node(ThermalCameraNode, args, name="thermal_camera",
                              params=shared_params() + camera_param_list()))


if __name__ == "__main__":
    main()
