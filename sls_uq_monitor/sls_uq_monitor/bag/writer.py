"""Writing bags: :class:`BagWriter`, a rosbag2/MCAP writer on top of `rosbags.rosbag2.Writer`, and
:func:`write_bag` for a whole bag at once.

What :class:`BagWriter` adds to a plain `rosbags.rosbag2.Writer`:

* **Small chunks, flushed.** rosbags keeps ~1 MiB per chunk in memory; :class:`BagWriter` closes a
  chunk every ``chunk_size`` bytes or whenever :meth:`BagWriter.flush` is called (the recorder does
  so on a timer) and flushes it to the OS, so a SIGKILL loses at most the pending chunk.
* **The run's provenance inside the .mcap.** ``custom_data`` goes into metadata.yaml *and* into
  the ``sls_uq`` MCAP Metadata record (see :mod:`.provenance`).
* **CRCs.** Every chunk carries the CRC32 of its uncompressed records (``uncompressed_crc``), DataEnd
  the data section's CRC and the Footer the summary's (rosbags alone writes 0 = none); the reader
  checks them (:mod:`.integrity`). Sealing re-reads the file once at close (~1 ms per MB).
* **Disk full.** :class:`BagWriter` keeps a small reserve file in the bag folder. On ENOSPC it cuts
  the .mcap back to the end of its last complete chunk, deletes the reserve and finishes the bag
  properly (summary, footer, metadata.yaml); it then raises :class:`BagSpaceError`.
"""
from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path
from typing import Iterable

from .errors import BagError, BagSpaceError
from .provenance import write_record
from .reader import typestore

DEFAULT_CHUNK_SIZE = 64 * 1024   # bytes of uncompressed records per chunk
RESERVE_NAME = ".space_reserve"
RESERVE_BYTES = 1 << 20


# --- QoS --------------------------------------------------------------------------------------------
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
            self._storage.close_chunk = (lambda st=self._storage, close=self._storage.close_chunk:
                                         _close_chunk_with_crc(st, close))
            self.mcap_path = Path(self._storage.path)
            write_record(self._storage.bio, self.custom_data)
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

    def set_custom_data(self, key: str, value) -> None:
        """Add or change a custom_data entry of metadata.yaml (written at ``close``); the copy in
        the .mcap's provenance record keeps the values given at open."""
        self.custom_data[str(key)] = str(value)
        self._writer.set_custom_data(str(key), str(value))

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
            _seal(self.mcap_path)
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
            _seal(self.mcap_path)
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


def _close_chunk_with_crc(st, close_chunk) -> None:
    """rosbags' McapWriter.close_chunk, then the chunk's uncompressed_crc patched in (rosbags writes
    0). The CRC field stands at byte 33 of the Chunk record (opcode, length, start, end, size)."""
    import struct
    import zlib
    crc = zlib.crc32(st.chunk.bio.getvalue())
    start = st.bio.tell()
    close_chunk()
    end = st.bio.tell()
    st.bio.seek(start + 33)
    st.bio.write(struct.pack("<I", crc))
    st.bio.seek(end)


def _seal(mcap_path) -> None:
    """Write the data-section CRC (DataEnd) and the summary CRC (Footer) into a finished .mcap."""
    import struct
    import zlib

    from .integrity import MAGIC, OP_DATAEND, OP_FOOTER
    with open(mcap_path, "r+b") as f:
        size = f.seek(0, 2)
        f.seek(size - 8 - 29)
        tail = f.read(29 + 8)
        if tail[0] != OP_FOOTER or tail[-8:] != MAGIC:
            return
        summary_start = struct.unpack_from("<Q", tail, 9)[0]
        f.seek(summary_start - 13)
        de = f.read(13)
        if summary_start < 21 or de[0] != OP_DATAEND or struct.unpack_from("<Q", de, 1)[0] != 4:
            return

        def crc(a, b):
            f.seek(a)
            value = 0
            while a < b:
                block = f.read(min(1 << 22, b - a))
                value = zlib.crc32(block, value)
                a += len(block)
            return value
        data_crc = crc(0, summary_start - 13)
        summary_crc = crc(summary_start, size - 8 - 4)
        f.seek(summary_start - 4)
        f.write(struct.pack("<I", data_crc))
        f.seek(size - 8 - 4)
        f.write(struct.pack("<I", summary_crc))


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

