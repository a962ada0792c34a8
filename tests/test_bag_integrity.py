"""Integrity on read (issue #14 item 2): damaged chunks and a damaged summary are detected by
`bag info` (exit 4), the reader (BagDamagedError naming the chunk and its time range; recover reads
every intact chunk), open_run and replay (refuse; recover when asked); `bag repair` keeps exactly the
intact chunks' messages and says what was lost; a good bag raises no false alarm.

Bags: copies of the committed example, and the example rewritten with the writer (CRCs; without
compression, so that a flipped payload byte is found by the CRC alone)."""
import json
import os
import random
import shutil
import struct
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from sls_uq_monitor.bag.run import POWER_TOPIC

from sls_uq_monitor import bag as bags

EXAMPLE = Path(__file__).resolve().parents[1] / "bags" / "example"
REPO = EXAMPLE.parents[1]


def _sls_uq(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "sls_uq_monitor", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def _msgs(path, recover=False):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [(m.topic, m.log_time_ns, m.data) for m in bags.iter_raw(bags.open_bag(path, recover=True),
                                                                        recover=recover)]


def _chunk_indexes(mcap):
    from mcap.reader import make_reader
    with open(mcap, "rb") as f:
        return list(make_reader(f).get_summary().chunk_indexes)


def _in_chunk(msgs, ci):
    return [m for m in msgs if ci.message_start_time <= m[1] <= ci.message_end_time]


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    """(example messages, rewritten bag folder (CRCs, uncompressed), its messages)."""
    base = tmp_path_factory.mktemp("integrity")
    ex = _msgs(EXAMPLE)
    src = bags.open_bag(EXAMPLE)
    topics = {t.name: (t.msgtype, t.offered_qos_profiles) for t in src.topics()}
    crc = base / "crc"
    bags.write_bag(crc, ex, topics, src.custom_data, compress=False, chunk_size=16384)
    return ex, crc, _msgs(crc)


@pytest.fixture(scope="module")
def legacy(originals, tmp_path_factory):
    """The example's messages written by plain rosbags, which stores no CRCs (as bags made before
    the project's writer stored them, the committed example's first recordings among them)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    ex = originals[0]
    path = tmp_path_factory.mktemp("legacy") / "legacy"
    store = get_typestore(Stores.ROS2_JAZZY)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {t.name: w.add_connection(t.name, t.msgtype, typestore=store) for t in bags.open_bag(EXAMPLE).topics()}
        for topic, ts, data in ex:
            w.write(conns[topic], ts, data)
    return path


@pytest.fixture
def crc_bag(originals, tmp_path):
    _, crc, msgs = originals
    path = tmp_path / "crc"
    shutil.copytree(crc, path)
    return path, msgs


@pytest.fixture
def example_copy(tmp_path):
    path = tmp_path / "example"
    shutil.copytree(EXAMPLE, path)
    return path


def _flip_payload(path, chunk_no):
    """Flip one byte in the last message payload of chunk ``chunk_no`` (uncompressed chunk): nothing
    but the chunk's CRC can tell."""
    mcap = path / f"{path.name}.mcap"
    ci = _chunk_indexes(mcap)[chunk_no]
    at = ci.chunk_start_offset + ci.chunk_length - 8          # inside the chunk's last record
    with open(mcap, "r+b") as f:
        f.seek(at)
        b = f.read(1)
        f.seek(at)
        f.write(bytes([b[0] ^ 0xFF]))
    return ci


def _random_middle(path, n=4096, seed=1):
    """The issue's measurement: n random bytes into the middle of the .mcap."""
    mcap = path / f"{path.name}.mcap"
    size = os.path.getsize(mcap)
    with open(mcap, "r+b") as f:
        f.seek(size // 2)
        f.write(random.Random(seed).randbytes(n))


# --- a good bag: no false alarm ---------------------------------------------------------------------
def test_good_bags_no_false_alarm(originals, legacy):
    ex, crc, msgs = originals
    assert msgs == ex                                          # the rewrite holds the example exactly
    assert _msgs(legacy) == ex
    for path, with_crc in ((EXAMPLE, True), (crc, True), (legacy, False)):
        r = _sls_uq("bag", "info", str(path), "--json")
        assert r.returncode == 0, r.stderr
        integ = json.loads(r.stdout)["integrity"]
        assert integ["ok"] and not integ["damaged_chunks"] and integ["lost"] == {}
        assert integ["chunks_read"] == integ["chunks_total"] == len(_chunk_indexes(path / f"{path.name}.mcap"))
        assert (integ["chunk_crcs"] == integ["chunks_total"]) == with_crc and integ["summary_crc"] == with_crc
        res = bags.repair(path) if path == crc else {"repaired": False}
        assert not res["repaired"]
    run = bags.open_run(crc)
    assert run.n_ticks == 200 and not run.problems


# --- a damaged chunk ------------------------------------------------------------------------------
def test_flipped_payload_byte_found_by_the_chunk_crc(crc_bag):
    path, msgs = crc_bag
    ci = _flip_payload(path, 20)
    lost = _in_chunk(msgs, ci)
    r = _sls_uq("bag", "info", str(path))
    assert r.returncode == 4, r.stdout + r.stderr
    assert "CRC mismatch" in r.stdout and "chunk 21 of" in r.stdout
    r = _sls_uq("bag", "info", str(path), "--json")
    integ = json.loads(r.stdout)["integrity"]
    (d,) = integ["damaged_chunks"]
    assert (d["chunk"], d["start_ns"], d["end_ns"]) == (20, ci.message_start_time, ci.message_end_time)
    expect = {}
    for t, _, _ in lost:
        expect[t] = expect.get(t, 0) + 1
    assert integ["lost"] == expect == d["lost"]
    b = bags.open_bag(path)
    with pytest.raises(bags.BagDamagedError) as err:
        list(bags.iter_raw(b))
    text = str(err.value)
    assert str(path / "crc.mcap") in text and "chunk 21 of" in text and "CRC mismatch" in text
    assert "log time" in text and "bag time" in text and "sim time" in text
    assert err.value.damage[0].start_ns == ci.message_start_time and err.value.lost == expect
    recovered = _msgs(path, recover=True)
    assert recovered == [m for m in msgs if m not in lost] and len(recovered) == len(msgs) - len(lost)


def test_issue_measurement_random_bytes_in_the_example(example_copy, originals):
    ex = originals[0]
    path = example_copy
    _random_middle(path)
    r = _sls_uq("bag", "info", str(path), "--json")
    assert r.returncode == 4
    integ = json.loads(r.stdout)["integrity"]
    assert integ["damaged_chunks"] and not integ["ok"]
    lost_n = sum(integ["lost"].values())
    assert lost_n > 0 and POWER_TOPIC in integ["lost"]
    with pytest.raises(bags.BagDamagedError, match="corrupt"):
        list(bags.iter_raw(path))
    recovered = _msgs(path, recover=True)
    assert len(recovered) == len(ex) - lost_n and set(recovered) <= set(ex)


def test_open_run_refuses_and_recovers(crc_bag):
    path, msgs = crc_bag
    ci = _flip_payload(path, 20)
    with pytest.raises(bags.BagDamagedError) as err:
        bags.open_run(path)
    assert "chunk 21 of" in str(err.value) and "lost" in str(err.value)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = bags.open_run(path, recover=True)
    assert run.problems and "chunk 21 of" in run.problems[0]
    lost_power = [m for m in _in_chunk(msgs, ci) if m[0] == POWER_TOPIC]
    assert lost_power, "chunk 21 should hold a power command"
    assert run.counts[POWER_TOPIC].messages == 200 - len(lost_power)
    assert np.isnan(run.power).sum() == len(lost_power)


def test_replay_refuses_a_damaged_bag(crc_bag):
    path, msgs = crc_bag
    lost = _in_chunk(msgs, _flip_payload(path, 20))
    r = _sls_uq("replay", str(path), "--rate", "0", "--quiet", timeout=180)
    assert r.returncode == 1, r.stdout + r.stderr
    assert str(path) in r.stderr and "chunk 21 of" in r.stderr and "lost" in r.stderr
    assert "log time" in r.stderr
    r = _sls_uq("replay", str(path), "--rate", "0", "--recover", timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "[WARN] replay --recover" in r.stdout and "chunk 21 of" in r.stdout
    assert f"{len(msgs) - len(lost)} messages from" in r.stdout


def test_repair_keeps_exactly_the_intact_chunks(crc_bag):
    path, msgs = crc_bag
    ci = _flip_payload(path, 20)
    ci2 = _flip_payload(path, 40)
    lost = _in_chunk(msgs, ci) + _in_chunk(msgs, ci2)
    r = _sls_uq("bag", "repair", str(path))
    assert r.returncode == 0, r.stderr
    assert "lost 2 damaged chunk(s)" in r.stdout and "chunk 21 of" in r.stdout and "chunk 41 of" in r.stdout
    assert "lost messages:" in r.stdout and f"{POWER_TOPIC} " in r.stdout
    assert (path / "crc.mcap.damaged").exists()
    fixed = bags.open_bag(path)
    assert fixed.complete
    assert _msgs(path) == [m for m in msgs if m not in lost]
    integ = bags.check_bag(fixed)
    assert integ.ok and integ.crc_chunks == integ.chunks_total
    assert "repair_lost" in fixed.custom_data
    from rosbags.rosbag2 import Reader
    with Reader(path) as reader:
        assert reader.message_count == len(msgs) - len(lost)


# --- a damaged summary ------------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["crc", "example"])
def test_damaged_summary_only(which, crc_bag, example_copy):
    path, msgs = crc_bag if which == "crc" else (example_copy, _msgs(example_copy))
    mcap = path / f"{path.name}.mcap"
    with open(mcap, "rb") as f:                    # Footer: opcode, length, summary_start, ...; magic
        f.seek(-8 - 29, 2)
        summary_start = struct.unpack_from("<Q", f.read(29), 9)[0]
    size = os.path.getsize(mcap)
    with open(mcap, "r+b") as f:                   # 64 random bytes amid the summary's chunk indexes
        f.seek(summary_start + (size - summary_start) // 2)
        f.write(random.Random(3).randbytes(64))
    with pytest.raises(bags.BagDamagedError, match="summary"):
        bags.open_bag(path)
    r = _sls_uq("bag", "info", str(path), "--json")
    assert r.returncode == 4
    data = json.loads(r.stdout)
    assert data["integrity"]["summary_problems"] and not data["integrity"]["damaged_chunks"]
    assert _msgs(path, recover=True) == msgs                   # the data is intact
    res = bags.repair(path)
    assert res["repaired"] and res["lost"] == {} and not res["damaged_chunks"]
    assert bags.open_bag(path).complete and _msgs(path) == msgs
    assert bags.check_bag(path).ok


def test_compare_refuses_a_damaged_bag(crc_bag):
    from sls_uq_monitor.compare import CompareError, load_bag
    path, _ = crc_bag
    _flip_payload(path, 20)
    with pytest.raises(CompareError) as err:
        load_bag(path)
    assert str(path) in str(err.value) and "chunk 21 of" in str(err.value) and "lost" in str(err.value)


def test_killed_recording_with_a_damaged_chunk_reads_past_it(crc_bag):
    """No summary, no metadata.yaml (recorder killed) and a damaged chunk in the middle: the damaged
    chunk is skipped (found again by the next chunk header), reading ends at the cut, as before."""
    path, msgs = crc_bag
    mcap = path / "crc.mcap"
    cis = _chunk_indexes(mcap)
    ci = _flip_payload(path, 20)
    cut = cis[60]
    os.truncate(mcap, cut.chunk_start_offset + cut.chunk_length // 2)       # in the middle of chunk 61
    (path / "metadata.yaml").unlink()
    with pytest.raises(bags.BagDamagedError, match="metadata.yaml"):
        bags.open_bag(path)
    b = bags.open_bag(path, recover=True)
    with pytest.raises(bags.BagDamagedError) as err:
        list(bags.iter_raw(b, recover=False))
    assert "CRC mismatch" in str(err.value) and "truncated" in str(err.value)
    expect = [m for m in msgs if m[1] < cut.message_start_time and m not in _in_chunk(msgs, ci)]
    assert _msgs(path, recover=True) == expect
    r = _sls_uq("bag", "info", str(path))
    assert r.returncode == 4 and "CRC mismatch" in r.stdout and "truncated" in r.stdout
    res = bags.repair(path)
    assert res["repaired"] and len(res["damaged_chunks"]) == 1
    assert _msgs(path) == expect and bags.check_bag(path).ok
