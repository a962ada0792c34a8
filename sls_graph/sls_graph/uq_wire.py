"""The ``/sls/uq/*`` wire format: what the uq_monitor publishes in ``std_msgs/Float64MultiArray``.

Pure Python (no rclpy, no numpy): ``encode_*`` give ``(label, data)`` for a message's
``layout.dim[0].label`` and ``data``; ``decode``/``decode_many`` read any message-like object with
``.layout.dim[0].label`` and ``.data`` -- rclpy messages and rosbags-deserialised ones alike.

``/sls/uq/error``, ``/sls/uq/power`` (layout ``sls_uq_dist_v1``): label =
``"sls_uq_dist_v1:" + ",".join(dist_labels(quantile_count))``, ``size = stride =`` number of
elements, ``data_offset = 0``. Elements, in order (units: degC for the error, W for the power):

====  =====================  ===========================================================
idx   name                   meaning
====  =====================  ===========================================================
0     tick                   control tick k (stamp = k * dt)
1     stamp_sec              the tick's stamp, seconds part (sim time)
2     stamp_nanosec          the tick's stamp, nanoseconds part
3     mean                   mean
4     std                    standard deviation
5     skewness               skewness (0 for a point mass)
6     kurtosis               Pearson kurtosis (3 = Gaussian; 3 for a point mass)
7     mode                   mode of the density
8     mass_lower             probability mass at the lower clamp (power: P(P = p_min)); 0 for E
9     mass_upper             probability mass at the upper clamp (power: P(P = p_max)); 0 for E
10    error_estimate         the method's estimated W1 error of this distribution (exact: COS
                             numerical + linearisation estimate; mc: 1.29 std/sqrt(m); ttr: -1)
11    truncation_bound       W1 bound from the twin's merging of old sources (``twin``)
12..  q<p>                   quantiles at p = i/(quantile_count+1), i = 1..quantile_count (default
                             19: p = 0.05, 0.10, ..., 0.95); the label names each, e.g. ``q0.05``
====  =====================  ===========================================================

``/sls/uq/status`` (layout ``sls_uq_status_v2``), label ``"sls_uq_status_v2:" + names``:

 0 tick, 1 stamp_sec, 2 stamp_nanosec, 3 flags (bit mask below), 4 missed_ticks (ticks advanced
 without a frame just before this one), 5 error_mean, 6 error_std, 7 error_skewness,
 8 error_kurtosis, 9 error_mode, 10 error_ci95_lo, 11 error_ci95_hi, 12 power_mean, 13 power_std,
 14 power_skewness, 15 power_kurtosis, 16 power_mode, 17 power_ci95_lo, 18 power_ci95_hi,
 19 live_error (setpoint - the controller's measured temperature of this tick, degC; 0 if not
 available), 20 live_error_cdf (F_E(live_error) in the predicted distribution; -1 if not
 available), 21 live_power (the controller's command for this tick, W; 0 if not available),
 22 live_power_cdf (-1 if not available), 23 p_error_exceeds (P(|E| > error_limit)),
 24 latency_ms (wall time from the frame's arrival to the distributions being published),
 25 truncation_bound_error, 26 truncation_bound_power, 27 error_estimate_error,
 28 error_estimate_power, 29 tracked_sources (sources in the twin's state: bounded),
 30 innovation (the controller's measured temperature minus the model's prediction from the
 commanded powers, degC; 0 if not available, ``sls_uq_monitor.noise_check``), 31 innovation_pit
 (its value of the assumed noise cdf; -1 if not available), 32 noise_check (the noise check's
 score: >= 1 the assumed noise is rejected). Layout v1 (older bags) has fields 0..29.

Flags: 1 BAD_FRAME, 2 DUPLICATE_FRAME, 4 OUT_OF_ORDER_FRAME, 8 MISSED_FRAMES, 16 NO_MEASUREMENT,
32 BAD_MEASUREMENT (non-finite), 64 NO_POWER, 128 BAD_POWER (missing/non-finite effort[0]),
256 ERROR_LIMIT (P(|E| > error_limit) > error_exceedance_warn), 512 POWER_INTERVAL_LIMIT (95 %
interval of P wider than power_interval_warn), 1024 NONFINITE_OUTPUT (a computed value was not
finite and was replaced by 0; -1 for a cdf), 2048 STALE_CONTROLLER_MESSAGE (a controller message
for an older tick, or a repeated one, arrived and was ignored), 4096 BAD_STAMP (a frame or controller
message with an implausible stamp arrived and was rejected: negative, off the tick grid, beyond the
monitor's sim time by more than one control period, or -- without a sim clock -- more than
``sls_graph.stamps.MAX_STAMP_JUMP_TICKS`` periods past the latest frame; also set, with
MISSED_FRAMES, on a frame after a clock-confirmed gap longer than that bound, for which the twin
was advanced only that many ticks; see ``sls_graph.stamps.stamp_problem``), 8192 NOISE_INCONSISTENT
(the innovations reject the assumed measurement noise: noise_check >= 1).
"""
from __future__ import annotations

from functools import lru_cache

DIST_VERSION = "sls_uq_dist_v1"
STATUS_VERSION = "sls_uq_status_v2"
#: Layouts ``decode`` reads: v1 statuses (bags recorded before the innovations) lack the last three fields.
VERSIONS = (DIST_VERSION, STATUS_VERSION, "sls_uq_status_v1")

DIST_HEADER = ("tick", "stamp_sec", "stamp_nanosec", "mean", "std", "skewness", "kurtosis", "mode",
               "mass_lower", "mass_upper", "error_estimate", "truncation_bound")
#: The distribution statistics of a dist message (after tick and stamp), in order.
DIST_STATS = DIST_HEADER[3:]
STATUS_FIELDS = ("tick", "stamp_sec", "stamp_nanosec", "flags", "missed_ticks",
                 "error_mean", "error_std", "error_skewness", "error_kurtosis", "error_mode",
                 "error_ci95_lo", "error_ci95_hi",
                 "power_mean", "power_std", "power_skewness", "power_kurtosis", "power_mode",
                 "power_ci95_lo", "power_ci95_hi",
                 "live_error", "live_error_cdf", "live_power", "live_power_cdf", "p_error_exceeds",
                 "latency_ms", "truncation_bound_error", "truncation_bound_power",
                 "error_estimate_error", "error_estimate_power", "tracked_sources",
                 "innovation", "innovation_pit", "noise_check")
STATUS_LABEL = STATUS_VERSION + ":" + ",".join(STATUS_FIELDS)

BAD_FRAME = 1
DUPLICATE_FRAME = 2
OUT_OF_ORDER_FRAME = 4
MISSED_FRAMES = 8
NO_MEASUREMENT = 16
BAD_MEASUREMENT = 32
NO_POWER = 64
BAD_POWER = 128
ERROR_LIMIT = 256
POWER_INTERVAL_LIMIT = 512
NONFINITE_OUTPUT = 1024
STALE_CONTROLLER_MESSAGE = 2048
BAD_STAMP = 4096
NOISE_INCONSISTENT = 8192
FLAG_NAMES = {BAD_FRAME: "BAD_FRAME", DUPLICATE_FRAME: "DUPLICATE_FRAME", OUT_OF_ORDER_FRAME: "OUT_OF_ORDER_FRAME",
              MISSED_FRAMES: "MISSED_FRAMES", NO_MEASUREMENT: "NO_MEASUREMENT", BAD_MEASUREMENT: "BAD_MEASUREMENT",
              NO_POWER: "NO_POWER", BAD_POWER: "BAD_POWER", ERROR_LIMIT: "ERROR_LIMIT",
              POWER_INTERVAL_LIMIT: "POWER_INTERVAL_LIMIT", NONFINITE_OUTPUT: "NONFINITE_OUTPUT",
              STALE_CONTROLLER_MESSAGE: "STALE_CONTROLLER_MESSAGE", BAD_STAMP: "BAD_STAMP",
              NOISE_INCONSISTENT: "NOISE_INCONSISTENT"}


class WireError(ValueError):
    """A message that is not in one of the ``/sls/uq/*`` layouts."""


def flag_names(flags) -> list[str]:
    """The names of the bits set in ``flags``, in bit order."""
    return [name for bit, name in FLAG_NAMES.items() if int(flags) & bit]


def quantile_levels(count: int) -> list[float]:
    """The quantile levels p = i/(count+1), i = 1..count, of a dist message."""
    return [i / (count + 1) for i in range(1, count + 1)]


def dist_labels(count: int) -> list[str]:
    """The element names of a dist message with ``count`` quantiles."""
    return list(DIST_HEADER) + [f"q{p:.6g}" for p in quantile_levels(count)]


@lru_cache(maxsize=64)
def dist_label(count: int) -> str:
    # (cached: every dist message carries it, ~34 us to build at 101 quantiles)
    return DIST_VERSION + ":" + ",".join(dist_labels(count))


def _stamp_fields(stamp_ns: int) -> list[float]:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return [float(sec), float(nsec)]


def encode_dist(tick: int, stamp_ns: int, stats, quantiles) -> tuple[str, list[float]]:
    """A dist message's (label, data): ``stats`` maps each of ``DIST_STATS`` to its value,
    ``quantiles`` are the values at ``quantile_levels(len(quantiles))``."""
    quantiles = [float(q) for q in quantiles]
    data = [float(tick)] + _stamp_fields(stamp_ns) + [float(stats[k]) for k in DIST_STATS] + quantiles
    return dist_label(len(quantiles)), data


def encode_status(row) -> tuple[str, list[float]]:
    """A status message's (label, data): ``row`` maps each of ``STATUS_FIELDS`` to its value."""
    return STATUS_LABEL, [float(row[k]) for k in STATUS_FIELDS]


def decode(msg) -> dict:
    """A ``/sls/uq/*`` message -> {field name: value}, by its own label; WireError if its layout
    is not ``sls_uq_dist_v1`` or ``sls_uq_status_v1`` or it has no ``tick``."""
    dims = getattr(getattr(msg, "layout", None), "dim", None) or []
    label = dims[0].label if len(dims) else ""
    kind, _, names = label.partition(":")
    if kind not in VERSIONS or not names:
        raise WireError(f"not a /sls/uq/* message (layout label {label[:40]!r})")
    rec = dict(zip(names.split(","), (float(v) for v in msg.data)))
    if "tick" not in rec:
        raise WireError(f"{kind} message without a tick")
    return rec


def decode_many(msgs) -> dict:
    """Monitor messages -> {tick: {name: value}}; messages in another layout are skipped and
    counted in ``'_skipped'`` (present only when some were)."""
    out, skipped = {}, 0
    for msg in msgs:
        try:
            rec = decode(msg)
        except WireError:
            skipped += 1
            continue
        out[int(round(rec["tick"]))] = rec
    if skipped:
        out["_skipped"] = skipped
    return out
