"""The uq_monitor node, split by job (only ``node`` imports rclpy):

* ``ticks``   -- tick bookkeeping: pending ticks waiting for the controller's messages, early
  messages, missed / duplicate / out-of-order frame accounting, the status flags and counters;
* ``summary`` -- a tick's predicted distributions as the numbers the wire format carries;
* ``health``  -- the /diagnostics rules: levels and messages from the statistics, problem hold;
* ``node``    -- ``UqMonitorNode``: parameters, subscriptions, publishers (``uq_monitor`` executable).

The ``/sls/uq/*`` layouts are ``sls_graph.uq_wire``.
"""
