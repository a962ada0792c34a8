"""`thermal_camera` node: the simulated MLX90640.

Subscribes to the plant's temperature field and publishes, for every field, one 24 x 32 frame
(`sensor_msgs/Image`, encoding 32FC1, degC, row 0 = top of the print area) stamped with the
field's tick. The frame's noise is drawn from (seed, tick), so a re-sent field gives an identical
frame and a run is reproducible.

With ``adc_level`` the camera is the ADC-level device (``mlx90640_camera``): it publishes the
device's 832 EEPROM words once at start-up (``/sls/camera/eeprom``, `sensor_msgs/Image` mono16,
1 x 832, stamp 0, transient local; file parameter ``eeprom_file``, default the shipped device,
validated at start-up either way), and each tick's scene (the true image plus the configured ``noise``) is rendered
into the two raw subpage frames the device measures during the tick (subpage 0 then 1, the
device at twice the control rate), published on ``/sls/camera/raw`` (`sensor_msgs/Image` mono16,
2 x 834: row k = the k-th subpage frame, little-endian uint16 words, stamp = the tick's), and
``/sls/camera/image`` is their conversion with the device's calibration.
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
from sls_graph.topics import EEPROM_TOPIC, FIELD_TOPIC, IMAGE_TOPIC, RAW_TOPIC

from .camera_model import CameraConfig, ThermalCamera
from . import mlx90640 as mlx
from .measurement_noise import NOISE_NAMES, NOISE_PARAMETERS_HELP
from .mlx90640_camera import AdcCamera, AdcCameraConfig
from .mlx90640_noise import NAME as MLX_NOISE, from_camera_parameters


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
        Param("eeprom_file", "", "File of the device's 832 EEPROM words (integers, comma/space separated; "
              "published once on /sls/camera/eeprom); empty = the shipped device "
              "(sls_thermal_plant/data/mlx90640/eeprom-words.csv)"),
        Param("adc_level", False, "ADC-level camera: render each tick's scene into the device's two raw "
              "subpage frames (published on /sls/camera/raw) and publish their conversion as the image; "
              "false = the degC model alone (no raw frames)"),
        Param("adc_pattern", "chess", "ADC level: reading pattern of the subpages (control register bit 12)",
              additional_constraints="chess | interleaved"),
        Param("adc_ta", 25.0, "ADC level: the sensor's ambient temperature Ta (degC) the frames encode",
              -40.0, 85.0),
        Param("adc_vdd", 3.3, "ADC level: the supply voltage Vdd (V) the frames encode", 3.0, 3.6),
        Param("adc_emissivity", 0.95, "ADC level: the scene's emissivity used to render the raw frames "
              "(reflected temperature Ta - 8 degC)", 0.01, 1.0),
        Param("adc_conversion_emissivity", 0.95, "ADC level: the emissivity the conversion assumes "
              "(reflected temperature Ta - 8 degC)", 0.01, 1.0),
        Param("adc_netd", -1.0, "ADC level: pixel noise (K rms at a 25 degC scene, applied in ADC counts); "
              "-1 = the datasheet figure at the device's refresh rate (0.1 K x sqrt(rate / 1 Hz), rate = "
              "2 x control rate), 0 = off", -1.0, 10.0),
        Param("mlx_emissivity_range", [0.94, 0.96], "noise mlx90640: the scene's true emissivity is drawn once per "
              "run, uniformly from [low, high] (seeded); the conversion uses adc_conversion_emissivity"),
        Param("mlx_reflected_temperature", -300.0, "noise mlx90640: the reflected temperature the conversion "
              "assumes (degC); below -273.15 = Ta - 8 degC", -300.0, 400.0),
        Param("mlx_reflected_half_width", 0.0, "noise mlx90640: the scene's true reflected temperature is drawn "
              "once per run from U[Tr - h, Tr + h] (degC)", 0.0, 100.0),
    ]


class ThermalCameraNode(Node):
    def __init__(self, **kwargs):
        super().__init__("thermal_camera", **kwargs)
        shared = declare(self, shared_params())
        values = declare(self, camera_param_list())
        try:
            self.dt = control_period(shared["control_rate_hz"])
            mlx_noise = values["noise"] == MLX_NOISE
            sensor = from_camera_parameters(values, shared["control_rate_hz"]) if mlx_noise else None
            self.config = CameraConfig(refresh_rate_hz=shared["control_rate_hz"], noise=values["noise"],
                                       noise_parameters=() if mlx_noise else tuple(values["noise_parameters"]),
                                       pixel_noise_std=values["pixel_noise_std"],
                                       quantization=values["quantization"], seed=values["seed"], sensor=sensor)
        except (ValueError, mlx.Mlx90640Error) as exc:
            raise StartupError(f"thermal_camera: {exc}") from exc
        self.frame_id = values["frame_id"]
        self._camera = None
        # noise mlx90640: the ThermalCamera itself is the run's ADC-level device (true eps / Tr drawn
        # from the seed, converted with the nominal ones); the conversion runs HERE, so the controller
        # keeps its degC contract (/sls/camera/image) and its frame checks for every noise model, as
        # with a device whose host (e.g. the MCU driving it over I2C) runs the vendor's conversion. The
        # raw words and EEPROM are published too, for a consumer that converts them itself.
        if mlx_noise:
            if values["eeprom_file"]:
                raise StartupError("thermal_camera: noise mlx90640 renders the shipped device; parameter "
                                   "'eeprom_file' must be empty")
            self._eeprom, self._adc = mlx.load_eeprom(), None
        else:
            self._adc = self._make_adc(values, shared["control_rate_hz"])
        self.image_pub = create_publisher(self, IMAGE_TOPIC, shared["lockstep"])
        # always created (the graph contract lists them); messages only with adc_level, so the
        # default graph's bags are what they were
        self.raw_pub = create_publisher(self, RAW_TOPIC, shared["lockstep"])
        self.eeprom_pub = create_publisher(self, EEPROM_TOPIC, shared["lockstep"])
        if self._adc is not None or mlx_noise:
            self.eeprom_pub.publish(self._words_msg(self._eeprom, 0, 1))
        create_subscription(self, FIELD_TOPIC, self._on_field, shared["lockstep"])
        if mlx_noise:
            eps, tr = self.config.sensor.run_draw(self.config.seed)
            self.get_logger().info(f"noise mlx90640: this run's scene has emissivity {eps:.5f}, reflected "
                                   f"temperature {tr:.3f} degC (conversion: {self.config.sensor.emissivity}, "
                                   f"{self.config.sensor.nominal_tr():.3f} degC)")
        adc = "on (noise mlx90640)" if mlx_noise else "off" if self._adc is None else (
            f"on (Ta {self._adc.ta:.2f} degC, Vdd {self._adc.vdd:.3f} V, NETD {self._adc.config.netd_k:.3g} K)")
        self.get_logger().info(f"camera ready: {self.config.refresh_rate_hz} Hz, noise {self.config.noise}"
                               f"{list(self.config.noise_parameters)}, seed {self.config.seed}, ADC level {adc}")

    def _make_adc(self, values, rate):
        path = values["eeprom_file"] or None
        try:
            self._eeprom = mlx.load_eeprom(path)
            mlx.extract_parameters(self._eeprom)   # validates every word (names the bad one)
        except mlx.Mlx90640Error as exc:
            raise StartupError(f"thermal_camera: parameter 'eeprom_file' ({path or 'shipped device'}): {exc}") from exc
        if not values["adc_level"]:
            return None
        if values["adc_pattern"] not in ("chess", "interleaved"):
            raise StartupError(f"thermal_camera: parameter 'adc_pattern' must be 'chess' or 'interleaved' "
                               f"(got {values['adc_pattern']!r})")
        if values["adc_netd"] < 0 and values["adc_netd"] != -1.0:
            raise StartupError(f"thermal_camera: parameter 'adc_netd' must be -1 (datasheet) or >= 0 "
                               f"(got {values['adc_netd']})")
        try:
            cfg = AdcCameraConfig(image_rate_hz=rate, ta=values["adc_ta"], vdd=values["adc_vdd"],
                                  emissivity=values["adc_emissivity"],
                                  conversion_emissivity=values["adc_conversion_emissivity"],
                                  pattern=values["adc_pattern"],
                                  netd=None if values["adc_netd"] < 0 else values["adc_netd"], seed=values["seed"])
            return AdcCamera(cfg, self._eeprom)
        except mlx.Mlx90640Error as exc:
            raise StartupError(f"thermal_camera: ADC level (adc_* parameters, control_rate_hz {rate}): {exc}") from exc

    def _words_msg(self, words, stamp_ns, rows):
        """A mono16 Image of ``words`` in ``rows`` rows."""
        return image_from_array(np.asarray(words).reshape(rows, -1), stamp_ns, self.frame_id, "mono16")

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
        tick = tick_of_stamp(ns, self.dt)
        if self.config.noise == MLX_NOISE:
            try:
                frame, raw = self._camera.frame_and_raw(field, tick)
            except mlx.Mlx90640Error as exc:
                self.get_logger().error(f"tick {tick}: ADC-level camera: {exc}", throttle_duration_sec=1.0)
                frame = np.full((mlx.ROWS, mlx.COLUMNS), np.nan)
            else:
                self.raw_pub.publish(self._words_msg(raw, ns, 2))
            self.image_pub.publish(image_from_array(frame, ns, self.frame_id))
            return
        frame = self._camera.frame(field, tick)
        if self._adc is not None:
            try:
                raw, frame = self._adc.frame(frame, tick)
            except mlx.Mlx90640Error as exc:
                # a scene the device cannot encode: a NaN frame, which the controller rejects
                self.get_logger().error(f"tick {tick}: ADC-level camera: {exc}", throttle_duration_sec=1.0)
                frame = np.full(frame.shape, np.nan)
            else:
                self.raw_pub.publish(self._words_msg(raw, ns, 2))
        self.image_pub.publish(image_from_array(frame, ns, self.frame_id))


def main(args=None):
    raise SystemExit(run_node(ThermalCameraNode, args, name="thermal_camera",
                              params=shared_params() + camera_param_list()))


if __name__ == "__main__":
    main()
