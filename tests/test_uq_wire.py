"""The /sls/uq/* wire format (sls_graph.uq_wire): encode -> decode round trips for every field,
flags, foreign messages, and no rclpy behind it."""
import subprocess
import sys
from types import SimpleNamespace

import pytest

from sls_graph import uq_wire as W


def message(label, data):
    """A message-like object as rosbags deserialises it (no rclpy)."""
    return SimpleNamespace(layout=SimpleNamespace(dim=[SimpleNamespace(label=label)], data_offset=0), data=data)


def dist_stats(seed):
    return {k: seed + i + 0.25 for i, k in enumerate(W.DIST_STATS)}


@pytest.mark.parametrize("count", [1, 19, 199])
def test_dist_round_trip_keeps_every_field(count):
    stats = dist_stats(1.0)
    quantiles = [-3.0 + 0.01 * i for i in range(count)]
    stamp = 12 * 10**9 + 250_000_000
    label, data = W.encode_dist(48, stamp, stats, quantiles)
    assert label.startswith("sls_uq_dist_v1:") and len(data) == len(W.DIST_HEADER) + count
    rec = W.decode(message(label, data))
    assert list(rec) == W.dist_labels(count)
    assert (rec["tick"], rec["stamp_sec"], rec["stamp_nanosec"]) == (48.0, 12.0, 250_000_000.0)
    assert {k: rec[k] for k in W.DIST_STATS} == stats
    levels = W.quantile_levels(count)
    assert [rec[f"q{p:.6g}"] for p in levels] == quantiles
    assert levels[0] == pytest.approx(1 / (count + 1)) and levels[-1] == pytest.approx(count / (count + 1))


def test_the_default_quantile_labels_are_the_documented_ones():
    names = W.dist_labels(19)[len(W.DIST_HEADER):]
    assert names[0] == "q0.05" and names[9] == "q0.5" and names[-1] == "q0.95"


def test_status_round_trip_keeps_every_field():
    row = {k: float(i) * 1.5 for i, k in enumerate(W.STATUS_FIELDS)}
    row["flags"] = W.BAD_FRAME | W.MISSED_FRAMES
    label, data = W.encode_status(row)
    assert label == W.STATUS_LABEL and len(data) == len(W.STATUS_FIELDS) == 33
    rec = W.decode(message(label, data))
    assert list(rec) == list(W.STATUS_FIELDS) and rec == row
    assert W.flag_names(rec["flags"]) == ["BAD_FRAME", "MISSED_FRAMES"]


def test_status_v1_of_older_bags_still_decodes():
    names = W.STATUS_FIELDS[:30]   # before the innovation fields
    rec = W.decode(message("sls_uq_status_v1:" + ",".join(names), [float(i) for i in range(30)]))
    assert list(rec) == list(names) and rec["tracked_sources"] == 29.0


def test_flag_bits_are_distinct_powers_of_two_with_names():
    bits = list(W.FLAG_NAMES)
    assert bits == [1 << i for i in range(14)]
    assert all(getattr(W, name) == bit for bit, name in W.FLAG_NAMES.items())
    assert W.flag_names(0) == [] and W.flag_names(sum(bits)) == list(W.FLAG_NAMES.values())
    assert W.flag_names(16384.0) == []   # unknown bits are not named


def test_decode_many_joins_ticks_and_counts_what_it_skips():
    msgs = [message(*W.encode_dist(k, k * 250_000_000, dist_stats(k), [0.0])) for k in range(3)]
    msgs += [message("other_v1:a,b", [1.0, 2.0]), message("sls_uq_status_v1:flags", [0.0]),
             SimpleNamespace(layout=SimpleNamespace(dim=[]), data=[1.0]), SimpleNamespace(data=[])]
    out = W.decode_many(msgs)
    assert out["_skipped"] == 4
    assert sorted(k for k in out if k != "_skipped") == [0, 1, 2]
    assert out[2]["mean"] == dist_stats(2)["mean"]
    assert "_skipped" not in W.decode_many(msgs[:3])
    with pytest.raises(W.WireError):
        W.decode(msgs[3])


def test_decode_reads_rclpy_messages_too():
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    label, data = W.encode_status({k: 2.0 for k in W.STATUS_FIELDS})
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(data), stride=len(data))]
    msg.data = data
    assert W.decode(msg) == {k: 2.0 for k in W.STATUS_FIELDS}


def test_the_wire_module_imports_without_rclpy_or_numpy():
    code = "import sys; import sls_graph.uq_wire; print([m for m in ('rclpy', 'numpy') if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
