"""Bags on disk: write, open, read, inspect and repair rosbag2 bags with MCAP storage. Pure Python.

A bag is a directory ``<bag>/`` holding ``metadata.yaml`` (rosbag2 version 9, storage ``mcap``)
and ``<bag>/<name>.mcap``, the layout `ros2 bag record -s mcap` of Jazzy produces. It is written
with `rosbags` and readable by `ros2 bag info/play`, rosbags' Reader, the `mcap` library with
`mcap_ros2`'s DecoderFactory and `rclpy.serialization.deserialize_message`.

What this module adds to a plain `rosbags.rosbag2.Writer`:

* **Small chunks, flushed.** rosbags keeps ~1 MiB per chunk in memory; :class:`BagWriter` closes a
  chunk every ``chunk_size`` bytes or whenever :meth:`BagWriter.flush` is called (the recorder does
  so on a timer) and flushes it to the OS, so a SIGKILL loses at most the pending chunk.
* **The run's provenance inside the .mcap.** ``custom_data`` (scenario YAML, software version,
  git commit, ...) goes into metadata.yaml *and* into an MCAP Metadata record named ``sls_uq``
  written right after the file header, so it survives a kill that leaves no metadata.yaml.
* **Disk full.** :class:`BagWriter` keeps a small reserve file in the bag folder. On ENOSPC it cuts
  the .mcap back to the end of its last complete chunk, deletes the reserve and finishes the bag
  properly (summary, footer, metadata.yaml); it then raises :class:`BagSpaceError`.
* **Robust reading.** :func:`open_bag` checks the folder (metadata.yaml present and parseable,
  storage mcap, the .mcap complete, the bag's scenario format version) and raises
  :class:`BagError` naming the file and the problem. With ``recover=True`` a damaged bag is opened
  anyway and :func:`read_messages` yields every message before the damage (a sequential MCAP record
  reader, no summary needed); without it, reading raises :class:`BagDamagedError` at the damage,
  after yielding what came before.
* :func:`info` (topics, types, counts, duration, stored scenario) and :func:`repair` (rebuilds
  metadata.yaml and a clean .mcap from what is readable, e.g. after a SIGKILL).

Messages are returned in file order, which is log-time order for bags of our recorder (it writes
log time = receive time, non-decreasing). Deserialised messages are rosbags' Jazzy typestore
dataclasses (no rclpy needed); :func:`iter_raw` gives the CDR bytes for rclpy or replay.
"""
from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple

import yaml

BAG_FORMAT = "1"                 # custom_data['sls_uq_bag_format']
PROVENANCE_RECORD = "sls_uq"     # name of the MCAP Metadata record holding custom_data
DEFAULT_CHUNK_SIZE = 64 * 1024   # bytes of uncompressed records per chunk
RESERVE_NAME = ".space_reserve"
RESERVE_BYTES = 1 << 20
_MCAP_MAGIC = b"\x89MCAP0\r\n"
_ROSBAG2_MAX_VERSION = 9


# --- errors -----------------------------------------------------------------------------------
class BagError(Exception):
    """A bag cannot be used as asked. ``path`` is the file concerned, ``problem`` what is wrong."""

    def __init__(self, path, problem: str, hint: str = ""):
        self.path = Path(path)
        self.problem = problem
        self.hint = hint
        super().__init__(f"{self.path}: {problem}" + (f" ({hint})" if hint else ""))


class BagDamagedError(BagError):
    """The bag is damaged (incomplete or corrupt); what precedes the damage is readable."""


class BagSpaceError(BagError):
    """No space left on device while recording; the bag was closed with what was written."""


# --- records ------------------------------------------------------------------------------------
class RawMessage(NamedTuple):
    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes


class Message(NamedTuple):
    topic: str
    msgtype: str
    log_time_ns: int
    msg: object


@dataclass
class TopicInfo:
    name: str
    msgtype: str
    count: int
    offered_qos_profiles: list = field(default_factory=list)   # v9 dicts
    serialization_format: str = "cdr"
    type_description_hash: str = ""


@dataclass
class Bag:
    """An opened bag. ``complete`` is False for a bag opened with recover=True despite problems."""

    path: Path                         # the bag folder
    mcap_path: Path
    metadata: dict | None              # 'rosbag2_bagfile_information' of metadata.yaml, or None
    custom_data: dict
    problems: list = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return not self.problems

    @property
    def scenario_yaml(self) -> str | None:
        return self.custom_data.get("scenario_yaml")

    @property
    def software_version(self) -> str | None:
        return self.custom_data.get("software_version")

    @property
    def git_commit(self) -> str | None:
        return self.custom_data.get("git_commit")

    def topics(self) -> list[TopicInfo]:
        """Topics from metadata.yaml, or (no metadata) by reading what is readable."""
        if self.metadata is not None:
            out = []
            for t in self.metadata.get("topics_with_message_count") or []:
                tm = t["topic_metadata"]
                qos = tm.get("offered_qos_profiles") or []
                if isinstance(qos, str):
                    qos = yaml.safe_load(qos) or []
                out.append(TopicInfo(tm["name"], tm["type"], int(t.get("message_count", 0)), qos,
                                     tm.get("serialization_format", "cdr"), tm.get("type_description_hash", "")))
            return out
        return _scan_topics(self)


# --- provenance -----------------------------------------------------------------------------------
def git_commit(start: Path | str | None = None) -> str:
    """`git rev-parse HEAD` of the source tree this module lives in, else 'unknown'."""
    where = Path(start) if start else Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True,
                             timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    commit = out.stdout.strip()
    return commit if out.returncode == 0 and len(commit) == 40 else "unknown"


def provenance(scenario_yaml: str | None = None, scenario_file: str | None = None, **extra) -> dict:
    """custom_data for a bag: bag format, software version, git commit, scenario (text and name)."""
    from . import __version__
    data = {"sls_uq_bag_format": BAG_FORMAT, "software_version": __version__, "git_commit": git_commit(),
            "recorded_at_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if scenario_yaml is not None:
        data["scenario_yaml"] = scenario_yaml
        try:
            shared = (yaml.safe_load(scenario_yaml) or {}).get("/**", {}).get("ros__parameters", {})
            data["scenario"] = str(shared.get("scenario", "custom"))
            data["scenario_version"] = str(shared.get("scenario_version", 1))
        except (yaml.YAMLError, AttributeError):
            pass
    if scenario_file:
        data["scenario_file"] = str(scenario_file)
    data.update({k: str(v) for k, v in extra.items()})
    return data


# --- QoS ------------------------------------------------------------------------------------------
def qos_from_dict(d: dict):
    """rosbags Qos from a metadata v9 dict."""
    from rosbags.rosbag2.metadata import parse_qos
    return parse_qos([d])[0]


def qos_to_dict(profile) -> dict:
    """Metadata v9 dict of an rclpy QoSProfile (or a dict, returned as is)."""
    if isinstance(profile, dict):
        return profile

    def dur(d):
        ns = d.nanoseconds if hasattr(d, "nanoseconds") else int(d)
        sec, nsec = divmod(int(ns), 1_000_000_000)
        return {"sec": sec, "nsec": nsec}

    def name(enum_value):
        return enum_value.name.lower()

    return {"history": name(profile.history), "depth": int(profile.depth),
            "reliability": name(profile.reliability), "durability": name(profile.durability),
            "deadline": dur(profile.deadline), "lifespan": dur(profile.lifespan),
            "liveliness": name(profile.liveliness),
            "liveliness_lease_duration": dur(profile.liveliness_lease_duration),
            "avoid_ros_namespace_conventions": bool(profile.avoid_ros_namespace_conventions)}


_TYPESTORE = None


def typestore():
    """rosbags' Jazzy typestore (shared; types found in bags are registered into it)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


# --- writing --------------------------------------------------------------------------------------
class BagWriter:
    """rosbag2/MCAP writer with small flushed chunks, provenance in the .mcap and ENOSPC handling.

    ``add_topic(topic, msgtype, qos)`` then ``write(topic, log_time_ns, cdr_bytes)``; ``flush()``
    closes the pending chunk and hands it to the OS; ``close()`` finishes the bag (summary, footer,
    metadata.yaml). ``write``/``flush`` raise :class:`BagSpaceError` on ENOSPC after closing the bag
    with everything up to the last complete chunk; later calls are ignored.
    """

    def __init__(self, path, custom_data: dict | None = None, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 compress: bool = True, reserve_bytes: int = RESERVE_BYTES):
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
        from rosbags.rosbag2.errors import WriterError
        self.path = Path(path)
        self.chunk_size = int(chunk_size)
        self.custom_data = {str(k): str(v) for k, v in (custom_data or {}).items()}
        try:
            self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        except WriterError as exc:
            raise BagError(self.path, str(exc).replace(f"{self.path} ", "")) from exc
        if compress:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        for k, v in self.custom_data.items():
            self._writer.set_custom_data(k, v)
        self._reserve = self.path / RESERVE_NAME
        try:
            self._writer.open()
            self._storage = self._writer.storage
            self.mcap_path = Path(self._storage.path)
            self._write_provenance_record()
            self._storage.bio.flush()
            if reserve_bytes:
                with open(self._reserve, "wb") as f:
                    f.write(b"\0" * int(reserve_bytes))
                    f.flush()
                    os.fsync(f.fileno())
        except OSError as exc:
            self._cleanup_failed_open()
            raise BagError(self.path, f"cannot create the bag: {exc.strerror or exc}") from exc
        self._connections: dict[str, object] = {}
        self._pending: dict[int, int] = {}          # connection id -> messages in the pending chunk
        self._good_offset = self._storage.bio.tell()  # end of the last complete chunk on disk
        self._committed_min = None
        self._committed_max = None
        self._pending_min = None
        self._pending_max = None
        self.closed = False
        self.failed: BagSpaceError | None = None

    # -- set-up
    def _write_provenance_record(self):
        from io import BytesIO

        from rosbags.rosbag2.storage_mcap import write_record, write_string, write_uint32
        rec = BytesIO()
        write_string(rec, PROVENANCE_RECORD)
        sub = BytesIO()
        for k, v in self.custom_data.items():
            write_string(sub, k)
            write_string(sub, v)
        write_uint32(rec, sub.tell())
        rec.write(sub.getbuffer())
        write_record(self._storage.bio, 0x0C, rec)

    def _cleanup_failed_open(self):
        try:
            self._writer.abort()
        except Exception:
            pass
        shutil.rmtree(self.path, ignore_errors=True)

    @property
    def topics(self) -> list[str]:
        return list(self._connections)

    def has_topic(self, topic: str) -> bool:
        return topic in self._connections

    def add_topic(self, topic: str, msgtype: str, offered_qos_profiles: Iterable = (), *,
                  msgdef: str | None = None, rihs01: str | None = None):
        """Register ``topic`` (type 'pkg/msg/Name'); QoS as rclpy QoSProfiles or v9 dicts."""
        if self.closed:
            return None
        qos = [qos_from_dict(qos_to_dict(q)) for q in offered_qos_profiles]
        kwargs = {"msgdef": msgdef, "rihs01": rihs01} if msgdef and rihs01 else {"typestore": typestore()}
        conn = self._writer.add_connection(topic, msgtype, offered_qos_profiles=qos, **kwargs)
        self._connections[topic] = conn
        return conn

    # -- writing
    def write(self, topic: str, log_time_ns: int, data: bytes):
        if self.closed:
            return
        conn = self._connections[topic]
        ts = int(log_time_ns)
        # rosbags closes a chunk itself beyond 1 MiB; we close it earlier, in flush().
        try:
            self._writer.write(conn, ts, data)
        except OSError as exc:
            if exc.errno == errno.ENOSPC:
                self._on_no_space(exc)
            raise
        self._pending[conn.id] = self._pending.get(conn.id, 0) + 1
        self._pending_min = ts if self._pending_min is None else min(ts, self._pending_min)
        self._pending_max = ts if self._pending_max is None else max(ts, self._pending_max)
        if self._storage.chunk.bio.tell() >= self.chunk_size:
            self.flush()

    def flush(self):
        """Close the pending chunk and write it to the OS (survives a SIGKILL of this process)."""
        if self.closed:
            return
        try:
            if self._storage.chunk.bio.tell():
                self._storage.close_chunk()
            self._storage.bio.flush()
        except OSError as exc:
            if exc.errno == errno.ENOSPC:
                self._on_no_space(exc)
            raise
        self._commit_pending()

    def _commit_pending(self):
        self._good_offset = self._storage.bio.tell()
        if self._pending_min is not None:
            self._committed_min = (self._pending_min if self._committed_min is None
                                   else min(self._committed_min, self._pending_min))
            self._committed_max = (self._pending_max if self._committed_max is None
                                   else max(self._committed_max, self._pending_max))
        self._pending.clear()
        self._pending_min = self._pending_max = None

    def _on_no_space(self, exc: OSError):
        """Drop the chunk that did not fit, free the reserve, finish the bag, raise BagSpaceError."""
        from collections import defaultdict
        from io import BytesIO

        from rosbags.rosbag2.storage_mcap import PendingChunk
        st, w = self._storage, self._writer
        lost = sum(self._pending.values())
        # forget the chunk that did not make it to disk
        for cid, n in self._pending.items():
            w.counts[cid] -= n
            st.channel_stats[cid] -= n
        st.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))
        if len(st.chunks) and self._good_offset < _chunk_index_end(st.chunks[-1]):
            st.chunks.pop()   # its chunk record was cut off
        lo = self._committed_min if self._committed_min is not None else 0
        hi = self._committed_max if self._committed_max is not None else 0
        w.min_timestamp = st.message_start_time = lo if self._committed_min is not None else 2**63 - 1
        w.max_timestamp = st.message_end_time = hi
        try:
            st.bio.close()
        except OSError:
            pass
        try:
            self._reserve.unlink()
        except OSError:
            pass
        problem = (f"no space left on device while writing {self.mcap_path.name}; recording stopped, "
                   f"the last {lost} message(s) not yet on disk were dropped")
        try:
            os.truncate(self.mcap_path, self._good_offset)
            st.bio = open(self.mcap_path, "r+b")
            st.bio.seek(self._good_offset)
            w.close()
            self.closed = True
            problem += "; the bag was closed with everything written before"
        except OSError as exc2:
            self.closed = True
            problem += (f"; finishing the bag failed too ({exc2.strerror or exc2}): the .mcap ends at its last "
                        f"complete chunk, run `sls-uq bag repair {self.path}` when space is available")
        self.failed = BagSpaceError(self.mcap_path, problem)
        raise self.failed from exc

    def close(self):
        """Finish the bag: pending chunk, summary and footer, metadata.yaml; remove the reserve."""
        if self.closed:
            return
        try:
            self._reserve.unlink()
        except FileNotFoundError:
            pass
        try:
            self.flush()
            self._writer.close()
        except OSError as exc:
            if exc.errno == errno.ENOSPC and not self.closed:
                self._on_no_space(exc)
            raise
        self.closed = True

    def abort(self):
        """Stop without summary or metadata.yaml (the .mcap stays recoverable up to its last chunk)."""
        if not self.closed:
            self.closed = True
            self._writer.abort()

    def counts(self) -> dict[str, int]:
        return {t: self._writer.counts[c.id] for t, c in self._connections.items()}

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        elif not self.closed:
            try:
                self.close()   # keep what was recorded: a bag is worth more closed than aborted
            except Exception:
                self.abort()
        return False


def _chunk_index_end(chunk_index_bio) -> int:
    """End offset (chunk record + message indexes) of a rosbags pending ChunkIndex record."""
    import struct
    buf = chunk_index_bio.getvalue()
    chunk_start, chunk_len = struct.unpack_from("<QQ", buf, 16)
    n = struct.unpack_from("<I", buf, 32)[0]
    (index_len,) = struct.unpack_from("<Q", buf, 36 + n)
    return chunk_start + chunk_len + index_len


def write_bag(path, messages: Iterable, topics: dict, custom_data: dict | None = None, **kwargs) -> Path:
    """Write a bag from ``messages`` = iterable of (topic, log_time_ns, cdr_bytes); ``topics`` maps
    topic -> msgtype or (msgtype, [qos dicts]). Returns the bag folder."""
    with BagWriter(path, custom_data, **kwargs) as w:
        for topic, spec in topics.items():
            msgtype, qos = (spec, []) if isinstance(spec, str) else spec
            w.add_topic(topic, msgtype, qos)
        for topic, ts, data in messages:
            w.write(topic, ts, data)
    return Path(path)


# --- opening --------------------------------------------------------------------------------------
def _find_mcap(path: Path, metadata: dict | None) -> Path:
    if metadata is not None:
        files = metadata.get("relative_file_paths") or []
        if len(files) != 1:
            raise BagError(path / "metadata.yaml", f"expected exactly one storage file, found {files!r}")
        return path / files[0]
    found = sorted(path.glob("*.mcap"))
    if not found:
        raise BagError(path, "not a bag: neither metadata.yaml nor an .mcap file in this folder")
    if len(found) > 1:
        raise BagError(path, f"several .mcap files and no metadata.yaml: {[p.name for p in found]}")
    return found[0]


def _mcap_is_complete(mcap: Path) -> str | None:
    """None if ``mcap`` starts and ends like a finished MCAP file, else what is wrong."""
    try:
        size = mcap.stat().st_size
        with open(mcap, "rb") as f:
            head = f.read(8)
            if head != _MCAP_MAGIC:
                return "not an MCAP file (bad magic at the start)"
            if size < 8 + 29 + 8:
                return f"truncated: only {size} bytes"
            f.seek(size - 37)
            tail = f.read(37)
    except OSError as exc:
        return f"cannot read: {exc.strerror or exc}"
    if tail[-8:] != _MCAP_MAGIC or tail[0] != 0x02:
        return ("truncated or incomplete: no MCAP footer at the end (the recorder was killed or the file was "
                "cut)")
    return None


def open_bag(path, *, recover: bool = False, check_version: bool = True) -> Bag | None:
    """Open the bag folder ``path`` (or its .mcap file). Raises :class:`BagError` naming the file and
    the problem; with ``recover=True`` damage (missing metadata.yaml, incomplete .mcap) is recorded
    in ``Bag.problems`` instead and reading stops at the damage."""
    if isinstance(path, Bag):
        return path
    path = Path(path)
    if path.is_file() and path.suffix == ".mcap":
        path = path.parent
    if not path.exists():
        raise BagError(path, "no such bag (the folder does not exist)")
    if not path.is_dir():
        raise BagError(path, "not a bag folder")
    problems = []
    meta_path = path / "metadata.yaml"
    metadata = None
    if meta_path.is_file():
        try:
            doc = yaml.safe_load(meta_path.read_text())
            metadata = doc["rosbag2_bagfile_information"]
            if not isinstance(metadata, dict):
                raise TypeError
        except (yaml.YAMLError, KeyError, TypeError) as exc:
            raise BagError(meta_path, f"not a rosbag2 metadata file ({type(exc).__name__}: {exc})",
                           f"`sls-uq bag repair {path}` rebuilds it from the .mcap") from exc
        version = metadata.get("version")
        if not isinstance(version, int) or not 1 <= version <= _ROSBAG2_MAX_VERSION:
            raise BagError(meta_path, f"rosbag2 metadata version {version!r} is not supported "
                           f"(this software reads versions up to {_ROSBAG2_MAX_VERSION})")
        storage = metadata.get("storage_identifier")
        if storage != "mcap":
            raise BagError(meta_path, f"storage '{storage}' is not supported: only MCAP bags are read")
        if metadata.get("compression_mode"):
            raise BagError(meta_path, f"file/message compression '{metadata.get('compression_mode')}' is not "
                           "supported (use MCAP chunk compression)")
    else:
        problems.append(BagDamagedError(meta_path, "metadata.yaml is missing: the recording did not finish "
                                        "(recorder killed?)",
                                        f"messages up to the last complete chunk are readable with recover=True; "
                                        f"`sls-uq bag repair {path}` makes it a proper bag"))
    mcap = _find_mcap(path, metadata)
    if not mcap.is_file():
        raise BagError(mcap, "storage file listed in metadata.yaml is missing")
    wrong = _mcap_is_complete(mcap)
    if wrong:
        if wrong.startswith("not an MCAP") or wrong.startswith("cannot read"):
            raise BagError(mcap, wrong)
        problems.append(BagDamagedError(mcap, wrong, f"messages before the damage are readable with recover=True; "
                                        f"`sls-uq bag repair {path}` rebuilds a proper bag"))
    custom = {}
    if metadata is not None:
        custom = {str(k): str(v) for k, v in (metadata.get("custom_data") or {}).items()}
    else:
        custom = _read_provenance(mcap)
    bag = Bag(path=path, mcap_path=mcap, metadata=metadata, custom_data=custom, problems=problems)
    if check_version:
        _check_versions(bag)
    if problems and not recover:
        raise problems[0]
    return bag


def _check_versions(bag: Bag):
    where = bag.path / "metadata.yaml" if bag.metadata is not None else bag.mcap_path
    fmt = bag.custom_data.get("sls_uq_bag_format")
    if fmt is not None and fmt != BAG_FORMAT:
        raise BagError(where, f"bag format {fmt} is not supported (this software reads format {BAG_FORMAT})")
    version = bag.custom_data.get("scenario_version")
    if version is not None:
        from .scenario import SCENARIO_FORMAT_VERSION
        if str(version) != str(SCENARIO_FORMAT_VERSION):
            raise BagError(where, f"the stored scenario has scenario_version {version}; this software reads "
                           f"scenario_version {SCENARIO_FORMAT_VERSION}")


def _read_provenance(mcap: Path) -> dict:
    """custom_data from the ``sls_uq`` Metadata record at the start of the .mcap (or {})."""
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader
    try:
        with open(mcap, "rb") as f:
            for i, rec in enumerate(StreamReader(f, validate_crcs=False).records):
                if isinstance(rec, Metadata) and rec.name == PROVENANCE_RECORD:
                    return dict(rec.metadata)
                if i > 4:   # it follows the header; do not scan the file
                    break
    except Exception:
        pass
    return {}


# --- reading --------------------------------------------------------------------------------------
def _records(bag: Bag, *, recover: bool):
    """Yield (schema, channel, mcap Message) in file order. On damage: stop (recover) or raise."""
    from mcap.records import Channel, Footer, Message, Schema
    from mcap.stream_reader import StreamReader
    schemas, channels = {}, {}
    f = open(bag.mcap_path, "rb")
    try:
        reader = StreamReader(f, validate_crcs=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        raise ValueError(f"message for unknown channel {rec.channel_id}")
                    yield schemas.get(ch.schema_id), ch, rec
                elif isinstance(rec, Footer):
                    return
        except GeneratorExit:
            raise
        except Exception as exc:  # EndOfFile, McapError, CRC, zstd, struct errors: the file ends or is corrupt
            offset = f.tell()
            at_end = type(exc).__name__ == "EndOfFile" or offset >= os.fstat(f.fileno()).st_size
            kind = (f"ends at byte {offset} before its footer (truncated: last record incomplete)" if at_end
                    else f"is corrupt near byte {offset} ({type(exc).__name__}: {exc})")
            err = BagDamagedError(bag.mcap_path, f"{bag.mcap_path.name} {kind}; messages before it were read",
                                  f"`sls-uq bag repair {bag.path}` keeps what is readable")
            if recover:
                if not any(str(p) == str(err) for p in bag.problems):
                    bag.problems.append(err)
                warnings.warn(str(err), stacklevel=3)
                return
            raise err from exc
    finally:
        f.close()


def iter_raw(bag, topics: Iterable[str] | None = None, *, recover: bool | None = None) -> Iterator[RawMessage]:
    """(topic, msgtype, log_time_ns, cdr bytes) for every readable message, in file order.

    ``bag`` is a path or a :class:`Bag`. ``recover`` (default: True if the Bag was opened with
    problems) stops silently at damage instead of raising :class:`BagDamagedError`."""
    if not isinstance(bag, Bag):
        bag = open_bag(bag, recover=bool(recover))
    if recover is None:
        recover = not bag.complete
    wanted = set(topics) if topics is not None else None
    for schema, ch, rec in _records(bag, recover=recover):
        if wanted is not None and ch.topic not in wanted:
            continue
        yield RawMessage(ch.topic, schema.name if schema else "", rec.log_time, bytes(rec.data))


def read_messages(bag, topics: Iterable[str] | None = None, *,
                  recover: bool | None = None) -> Iterator[Message]:
    """(topic, msgtype, log_time_ns, message) with messages deserialised by rosbags' Jazzy
    typestore (dataclasses, e.g. ``msg.header.stamp.sec``, ``msg.effort``); see :func:`iter_raw`."""
    if not isinstance(bag, Bag):
        bag = open_bag(bag, recover=bool(recover))
    store = typestore()
    known = set()
    for raw in iter_raw(bag, topics, recover=recover):
        if raw.msgtype not in known:
            _ensure_type(store, bag, raw.msgtype)
            known.add(raw.msgtype)
        yield Message(raw.topic, raw.msgtype, raw.log_time_ns, deserialize(raw.data, raw.msgtype, store))


def deserialize(data: bytes, msgtype: str, store=None):
    """CDR bytes -> rosbags message. Like ``Typestore.deserialize_cdr`` but tolerant of trailing
    bytes after the message (rclpy's serialize_message can leave some; rclpy and mcap_ros2 ignore them)."""
    from rosbags.serde import SerdeError
    store = store or typestore()
    if len(data) < 4 or bytes(data[:2]) not in (b"\x00\x00", b"\x00\x01"):
        raise SerdeError(f"invalid or unsupported CDR encapsulation for {msgtype!r}")
    msgdef = store.get_msgdef(msgtype)
    func = msgdef.deserialize_cdr_le if data[1] else msgdef.deserialize_cdr_be
    try:
        message, _pos = func(memoryview(data)[4:], 0, msgdef.cls, store)
    except Exception as exc:
        raise SerdeError(f"could not deserialize {msgtype!r}: {exc}") from exc
    return message


def _ensure_type(store, bag: Bag, msgtype: str):
    if msgtype in store.fielddefs:
        return
    from mcap.records import Schema
    from mcap.stream_reader import StreamReader
    from rosbags.typesys import get_types_from_msg
    with open(bag.mcap_path, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Schema) and rec.name == msgtype:
                    store.register(_types_from_msgdef(rec.data.decode(), msgtype, get_types_from_msg))
                    return
        except Exception:
            pass
    raise BagError(bag.mcap_path, f"message type {msgtype} is unknown and its definition is not in the bag")


def _types_from_msgdef(text: str, msgtype: str, get_types_from_msg) -> dict:
    """Types of a ros2msg schema (main definition + '=====\\nMSG: pkg/Name' dependencies)."""
    types = {}
    parts = text.split("=" * 80 + "\n")
    types.update(get_types_from_msg(parts[0], msgtype))
    for part in parts[1:]:
        head, _, body = part.partition("\n")
        if head.startswith("MSG: "):
            name = head[5:].strip()
            if "/msg/" not in name:
                name = name.replace("/", "/msg/")
            types.update(get_types_from_msg(body, name))
    return types


def _scan_topics(bag: Bag) -> list[TopicInfo]:
    counts: dict[str, TopicInfo] = {}
    for schema, ch, _rec in _records(bag, recover=True):
        t = counts.get(ch.topic)
        if t is None:
            qos = ch.metadata.get("offered_qos_profiles", "")
            qos = (yaml.safe_load(qos) if qos else []) or []
            t = counts[ch.topic] = TopicInfo(ch.topic, schema.name if schema else "", 0, qos,
                                             ch.message_encoding)
        t.count += 1
    return list(counts.values())


# --- info and repair ------------------------------------------------------------------------------
def info(bag) -> dict:
    """Summary of a bag (JSON-serialisable): topics (type, count, QoS), message count, start, end and
    duration (log time), stored scenario and provenance, completeness and problems. Works on a damaged
    bag (what is readable is counted)."""
    bag = open_bag(bag, recover=True)
    start = end = None
    if bag.metadata is not None and bag.complete:
        topics = bag.topics()
        start = int(bag.metadata["starting_time"]["nanoseconds_since_epoch"])
        end = start + int(bag.metadata["duration"]["nanoseconds"])
        if not topics or sum(t.count for t in topics) == 0:
            start = end = None
    else:
        counts: dict[str, TopicInfo] = {}
        for schema, ch, rec in _records(bag, recover=True):
            t = counts.get(ch.topic)
            if t is None:
                qos = ch.metadata.get("offered_qos_profiles", "")
                t = counts[ch.topic] = TopicInfo(ch.topic, schema.name if schema else "", 0,
                                                 (yaml.safe_load(qos) if qos else []) or [], ch.message_encoding)
            t.count += 1
            start = rec.log_time if start is None else min(start, rec.log_time)
            end = rec.log_time if end is None else max(end, rec.log_time)
        topics = list(counts.values())
    scenario = None
    if bag.scenario_yaml:
        scenario = bag.custom_data.get("scenario", "custom")
    return {
        "path": str(bag.path),
        "storage_file": bag.mcap_path.name,
        "complete": bag.complete,
        "problems": [str(p) for p in bag.problems],
        "message_count": sum(t.count for t in topics),
        "start_ns": start, "end_ns": end,
        "duration_s": (end - start) * 1e-9 if start is not None else 0.0,
        "topics": [{"name": t.name, "type": t.msgtype, "count": t.count,
                    "qos": [{k: q.get(k) for k in ("reliability", "durability", "history", "depth")}
                            for q in t.offered_qos_profiles]} for t in topics],
        "scenario": scenario,
        "scenario_yaml": bag.scenario_yaml,
        "software_version": bag.software_version,
        "git_commit": bag.git_commit,
        "custom_data_keys": sorted(bag.custom_data),
    }


def repair(bag, *, keep_backup: bool = True) -> dict:
    """Make ``bag`` a proper bag from what is readable: a clean .mcap (summary, footer) and
    metadata.yaml with the stored provenance. The old .mcap is kept as ``<name>.mcap.damaged``
    (unless keep_backup=False). A complete bag is left alone. Returns {'repaired', 'messages',
    'topics', 'problems'}."""
    bag = open_bag(bag, recover=True, check_version=False)
    if bag.complete:
        return {"repaired": False, "messages": sum(t.count for t in bag.topics()), "topics": len(bag.topics()),
                "problems": []}
    problems = [str(p) for p in bag.problems]
    work = bag.path.parent / f".{bag.path.name}.repair-{os.getpid()}"
    tmp = work / bag.path.name
    if work.exists():
        shutil.rmtree(work)
    work.mkdir()
    n = 0
    seen = {}
    try:
        writer = BagWriter(tmp, bag.custom_data, reserve_bytes=0)
        for schema, ch, rec in _records(bag, recover=True):
            if ch.topic not in seen:
                qos = ch.metadata.get("offered_qos_profiles", "")
                qos = (yaml.safe_load(qos) if qos else []) or []
                msgtype = schema.name if schema else ""
                store = typestore()
                try:
                    _ensure_type(store, bag, msgtype)
                    writer.add_topic(ch.topic, msgtype, qos)
                except Exception:
                    writer.add_topic(ch.topic, msgtype, qos, msgdef=schema.data.decode(),
                                     rihs01="RIHS01_" + "0" * 64)
                seen[ch.topic] = True
            writer.write(ch.topic, rec.log_time, bytes(rec.data))
            n += 1
        writer.close()
        problems = [str(p) for p in bag.problems]   # including damage found while reading
        new_mcap = tmp / f"{tmp.name}.mcap"
        target = bag.path / f"{bag.path.name}.mcap"
        if keep_backup:
            os.replace(bag.mcap_path, bag.mcap_path.with_name(bag.mcap_path.name + ".damaged"))
        elif bag.mcap_path.exists():
            bag.mcap_path.unlink()
        os.replace(new_mcap, target)
        meta = yaml.safe_load((tmp / "metadata.yaml").read_text())
        meta["rosbag2_bagfile_information"]["relative_file_paths"] = [target.name]
        for entry in meta["rosbag2_bagfile_information"]["files"]:
            entry["path"] = target.name
        if meta["rosbag2_bagfile_information"].get("custom_data") is None:
            meta["rosbag2_bagfile_information"]["custom_data"] = {}
        meta["rosbag2_bagfile_information"]["custom_data"]["repaired"] = "; ".join(problems)
        mtmp = bag.path / "metadata.yaml.tmp"
        mtmp.write_text(yaml.safe_dump(meta, sort_keys=False))
        os.replace(mtmp, bag.path / "metadata.yaml")
        try:
            (bag.path / RESERVE_NAME).unlink()
        except FileNotFoundError:
            pass
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {"repaired": True, "messages": n, "topics": len(seen), "problems": problems}


def to_json(obj) -> str:
    return json.dumps(obj, indent=2, sort_keys=False)
