"""Camera frames and temperature fields as ``sensor_msgs/Image`` (encoding 32FC1, degC) and back.

``decode_frame`` checks an MLX90640 frame before anything uses it and raises ``FrameError``
naming the problem. Pure numpy at import: ``sensor_msgs`` is imported by ``image_from_array``."""
from __future__ import annotations

import numpy as np

from .geometry import CAMERA_COLS, CAMERA_ROWS
from .stamps import ns_to_stamp

_DTYPES = {"32FC1": 4, "64FC1": 8}


class FrameError(ValueError):
    """A frame that must not reach the controller, with the reason."""


#: Encodings ``image_from_array`` writes: numpy little-endian dtype of each.
ENCODINGS = {"32FC1": "<f4", "mono16": "<u2"}


def image_from_array(arr: np.ndarray, stamp_ns: int, frame_id: str, encoding: str = "32FC1"):
    """A ``sensor_msgs/Image`` (little endian) of the 2-D array ``arr``, stamped ``stamp_ns``:
    32FC1 (temperatures, degC) or mono16 (the MLX90640's raw 16-bit words)."""
    from sensor_msgs.msg import Image

    msg = Image()
    ns_to_stamp(stamp_ns, msg.header.stamp)
    msg.header.frame_id = frame_id
    a = np.ascontiguousarray(arr, dtype=ENCODINGS[encoding])
    msg.height, msg.width = a.shape
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = a.itemsize * a.shape[1]
    msg.data = a.tobytes()
    return msg


def decode_frame(encoding: str, height: int, width: int, step: int, is_bigendian: int, data) -> np.ndarray:
    """The frame's pixels as a (24, 32) float64 array; FrameError if it is not a valid MLX90640 frame."""
    if encoding not in _DTYPES:
        raise FrameError(f"encoding '{encoding}' is not supported (expected 32FC1, degC)")
    if (height, width) != (CAMERA_ROWS, CAMERA_COLS):
        raise FrameError(f"frame is {height}x{width}, expected {CAMERA_ROWS}x{CAMERA_COLS} (MLX90640)")
    size = _DTYPES[encoding]
    if step != width * size:
        raise FrameError(f"row step {step} bytes does not match width {width} x {size} bytes")
    if len(data) != height * step:
        raise FrameError(f"frame carries {len(data)} bytes, expected {height * step}")
    dtype = np.dtype(("<" if not is_bigendian else ">") + ("f4" if size == 4 else "f8"))
    return np.frombuffer(bytes(data), dtype=dtype).reshape(height, width).astype(np.float64)


def decode_image(msg) -> np.ndarray:
    """``decode_frame`` of an Image message (rclpy or rosbags-deserialised)."""
    return decode_frame(msg.encoding, msg.height, msg.width, msg.step, msg.is_bigendian, msg.data)
