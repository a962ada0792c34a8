"""The SLS loop's graph contract, shared by every node, the recorder, replay and compare.

Modules (importing this package imports none of them; only ``qos``, ``params`` and ``node``
import rclpy):

* ``topics``   -- every topic: name, message type, QoS kind (``TOPICS``); ``topic:count`` parsing
* ``qos``      -- the QoS profiles behind the kinds
* ``params``   -- parameter declaration with descriptors, ``StartupError``, ``params_file_from_argv``
* ``node``     -- ``run_node`` and publishers/subscriptions made from the topic table
* ``stamps``   -- stamp <-> ns, tick <-> stamp
* ``image``    -- ``sensor_msgs/Image`` <-> numpy (``image_from_array``, ``decode_frame``, ``FrameError``)
* ``geometry`` -- the MLX90640 layout and rates, the print job's specimen and pixel footprints
* ``uq_wire``  -- the ``/sls/uq/*`` wire format (pure Python)
"""

__version__ = "0.1.0"
