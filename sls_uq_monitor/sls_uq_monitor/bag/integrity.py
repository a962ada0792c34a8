"""Integrity of a bag's .mcap, checked on read: :func:`read_summary` (cheap, at open),
:func:`scan` (every chunk, in file order: what the reader reads) and :func:`check` (a whole-file
verdict for ``bag info``, ``bag repair`` and ``replay``).

What is checked, per chunk (``scan``):

* the chunk record's framing (opcode, length, header fields consistent with the compressed size);
* decompression (zstd/lz4) to exactly the stated ``uncompressed_size``;
* the chunk's ``uncompressed_crc`` (CRC32 of the decompressed records) when the writer stored one
  (non-zero; our :class:`BagWriter` does since bag-integrity, rosbags alone and older bags store 0);
* the records inside: exact framing, known channels, log times inside the chunk's time range;
* the message index records after the chunk: (log time, offset) of every message per channel;
* the summary's chunk index for the chunk (offset, length, time range, sizes), when the summary is
  usable.

Over the file (``check``): the data-section CRC in DataEnd and the summary CRC in the Footer (when
non-zero), the summary's framing and self-consistency (statistics vs chunk indexes), every chunk the
summary lists was found, and the statistics' message counts per channel vs what the chunks hold.

A damaged region that breaks the record framing is skipped: reading resumes at the next chunk the
summary lists, or (no usable summary) at the next byte sequence that parses as a chunk header. A
damaged chunk is reported with its byte range, log-time range (from the summary's chunk index if
usable, else its own header if plausible, else the neighbours' times) and the messages per topic it
held (from its message index records or the summary's), see :class:`ChunkDamage`.

Without CRCs (bags written before this check, or by other writers) a flipped byte inside a message
payload that still decompresses and frames cleanly cannot be detected: the structural checks above
are all there is.
"""
from __future__ import annotations

import datetime
import mmap
import os
import struct
import zlib
from dataclasses import dataclass, field
from io import BytesIO

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MSGIDX, OP_CHUNKIDX = range(1, 9)
OP_ATTACH, OP_ATTIDX, OP_STATS, OP_METADATA, OP_METAIDX, OP_SUMOFF, OP_DATAEND = range(9, 16)
_DATA_OPS = {OP_HEADER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MSGIDX, OP_ATTACH, OP_METADATA,
             OP_DATAEND}
_SUMMARY_OPS = {OP_SCHEMA, OP_CHANNEL, OP_CHUNKIDX, OP_ATTIDX, OP_STATS, OP_METAIDX, OP_SUMOFF}
_FOOTER_LEN = 1 + 8 + 20
_CHUNK_FIXED = 8 + 8 + 8 + 4 + 4 + 8       # chunk body without the compression string and data
_CLOCK = "/clock"


class RawRecord:
    """One message of a chunk: channel id, log time (ns), CDR bytes (a memoryview into the chunk)."""

    __slots__ = ("channel_id", "data", "log_time")

    def __init__(self, channel_id, log_time, data):
        self.channel_id, self.log_time, self.data = channel_id, log_time, data


def fmt_utc(ns) -> str:
    if ns is None:
        return "?"
    return datetime.datetime.fromtimestamp(ns * 1e-9, tz=datetime.timezone.utc).strftime("%H:%M:%S.%f")[:-3]


@dataclass
class ChunkDamage:
    """A damaged chunk (or an unreadable byte range) and what it held, as far as known."""

    number: int | None            # 0-based position among the file's chunks (None: unknown)
    total: int | None             # chunks in the file (summary), None if unknown
    offset: int                   # first damaged byte
    end: int                      # end of the damaged range (exclusive)
    problem: str
    start_ns: int | None = None   # log-time range of the messages it held
    end_ns: int | None = None
    time_source: str = ""         # 'summary', 'chunk header', 'neighbours' or ''
    lost: dict = field(default_factory=dict)   # topic -> messages lost (when an index gives them)
    sim_before: float | None = None            # last /clock (s) read before / first after the damage
    sim_after: float | None = None
    bag_start_ns: int | None = None

    @property
    def lost_total(self) -> int | None:
        return sum(self.lost.values()) if self.lost else None

    def describe(self) -> str:
        what = (f"chunk {self.number + 1}" + (f" of {self.total}" if self.total else "")
                if self.number is not None else "a region")
        text = f"{what} (bytes {self.offset}..{self.end}) is corrupt: {self.problem}"
        if self.start_ns is not None:
            rel, end_ns = "", self.end_ns if self.end_ns is not None else self.start_ns
            if self.bag_start_ns is not None:
                rel = (f", bag time {(self.start_ns - self.bag_start_ns) * 1e-9:.3f}.."
                       f"{(end_ns - self.bag_start_ns) * 1e-9:.3f} s")
            approx = " (between the neighbouring chunks)" if self.time_source == "neighbours" else ""
            text += f"; log time {fmt_utc(self.start_ns)}..{fmt_utc(end_ns)} UTC{rel}{approx}"
        if self.sim_before is not None or self.sim_after is not None:
            a = f"{self.sim_before:.3f}" if self.sim_before is not None else "?"
            b = f"{self.sim_after:.3f}" if self.sim_after is not None else "?"
            text += f", sim time between {a} s and {b} s"
        if self.lost:
            text += (f"; lost {self.lost_total} message(s): "
                     + ", ".join(f"{t} {n}" for t, n in sorted(self.lost.items())))
        else:
            text += "; messages lost: unknown (no readable index)"
        return text

    def as_dict(self) -> dict:
        return {"chunk": self.number, "chunks": self.total, "offset": self.offset, "end": self.end,
                "problem": self.problem, "start_ns": self.start_ns, "end_ns": self.end_ns,
                "bag_time_s": (None if self.start_ns is None or self.bag_start_ns is None else
                               [(t - self.bag_start_ns) * 1e-9 for t in (self.start_ns, self.end_ns or self.start_ns)]),
                "sim_time_s": [self.sim_before, self.sim_after], "time_source": self.time_source,
                "lost": dict(self.lost), "description": self.describe()}


@dataclass
class Summary:
    """The summary section as read from the footer; ``problems`` empty if it is usable."""

    summary_start: int | None = None
    crc_checked: bool = False
    chunk_indexes: list = field(default_factory=list)   # mcap ChunkIndex, in file order
    statistics: object | None = None
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    problems: list = field(default_factory=list)

    @property
    def usable(self) -> bool:
        return self.summary_start is not None and not self.problems


def _open_map(path):
    f = open(path, "rb")
    size = os.fstat(f.fileno()).st_size
    mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
    return f, mm, size


def _parse(cls, buf, *args):
    from mcap.data_stream import ReadDataStream
    stream = ReadDataStream(BytesIO(bytes(buf)))
    rec = cls.read(stream, *args)
    if stream.count != len(buf):
        raise ValueError(f"{cls.__name__} record is {len(buf)} bytes, its fields {stream.count}")
    return rec


def _definition(op, body, schemas: dict, channels: dict) -> bool:
    """Parse a Schema or Channel record into ``schemas``/``channels`` (by id); False for other records."""
    from mcap.records import Channel, Schema
    if op not in (OP_SCHEMA, OP_CHANNEL):
        return False
    rec = _parse(Schema if op == OP_SCHEMA else Channel, body)
    (schemas if op == OP_SCHEMA else channels)[rec.id] = rec
    return True


def read_summary(path, mm=None, size=None) -> Summary:
    """The summary section of a finished .mcap (footer at the end), checked for framing, CRC (when
    stored) and self-consistency. No footer: ``Summary()`` (summary_start None, no problems)."""
    from mcap.records import ChunkIndex, Footer, Statistics
    own = mm is None
    if own:
        f, mm, size = _open_map(path)
    try:
        out = Summary()
        if size < 8 + _FOOTER_LEN + 8 or mm[size - 8:size] != MAGIC or mm[size - 8 - _FOOTER_LEN] != OP_FOOTER:
            return out
        try:
            footer = _parse(Footer, mm[size - 8 - 20:size - 8])
        except Exception as exc:
            out.summary_start = size - 8 - _FOOTER_LEN
            out.problems.append(f"footer unreadable ({exc})")
            return out
        foot_at = size - 8 - _FOOTER_LEN
        start = footer.summary_start or foot_at
        out.summary_start = start
        if not 8 <= start <= foot_at or not (footer.summary_offset_start == 0
                                             or start <= footer.summary_offset_start <= foot_at):
            out.problems.append(f"footer points outside the file (summary_start {footer.summary_start}, "
                                f"summary_offset_start {footer.summary_offset_start})")
            out.summary_start = None
            return out
        if footer.summary_crc:
            crc = zlib.crc32(mm[start:size - 8 - 4])
            out.crc_checked = True
            if crc != footer.summary_crc:
                out.problems.append(f"summary CRC mismatch (stored {footer.summary_crc:#010x}, computed {crc:#010x})")
        pos = start
        while pos < foot_at:
            if pos + 9 > foot_at:
                out.problems.append(f"summary record at byte {pos} runs into the footer")
                break
            op = mm[pos]
            (length,) = struct.unpack_from("<Q", mm, pos + 1)
            if op not in _SUMMARY_OPS or pos + 9 + length > foot_at:
                out.problems.append(f"summary section unreadable at byte {pos} (opcode {op:#04x}, length {length})")
                break
            body = mm[pos + 9:pos + 9 + length]
            try:
                if op == OP_CHUNKIDX:
                    out.chunk_indexes.append(_parse(ChunkIndex, body))
                elif op == OP_STATS:
                    out.statistics = _parse(Statistics, body)
                else:
                    _definition(op, body, out.schemas, out.channels)
            except Exception as exc:
                out.problems.append(f"summary record at byte {pos} (opcode {op:#04x}) unreadable ({exc})")
                break
            pos += 9 + length
        prev_end = 8
        for ci in out.chunk_indexes:
            if (ci.chunk_start_offset < prev_end or ci.chunk_start_offset + ci.chunk_length > start
                    or ci.message_start_time > ci.message_end_time
                    or any(not ci.chunk_start_offset < o < start for o in ci.message_index_offsets.values())):
                out.problems.append(f"summary chunk index for byte {ci.chunk_start_offset} is inconsistent")
                break
            prev_end = ci.chunk_start_offset + ci.chunk_length
        st = out.statistics
        if st is not None:
            if st.chunk_count != len(out.chunk_indexes):
                out.problems.append(f"summary statistics list {st.chunk_count} chunks, the chunk index "
                                    f"{len(out.chunk_indexes)}")
            if st.message_count != sum(st.channel_message_counts.values()):
                out.problems.append(f"summary statistics: {st.message_count} messages but the per-channel "
                                    f"counts sum to {sum(st.channel_message_counts.values())}")
            if out.channels and not set(st.channel_message_counts) <= set(out.channels):
                out.problems.append("summary statistics count messages of channels the summary does not list")
        return out
    finally:
        if own:
            if size:
                mm.close()
            f.close()


def _chunk_header(mm, pos, size):
    """(length, start, end, uncompressed_size, crc, compression, data_start, data_len) of a chunk
    record at ``pos`` if its header is self-consistent, else None."""
    if pos + 9 + _CHUNK_FIXED > size or mm[pos] != OP_CHUNK:
        return None
    length, start, end, usize, crc, clen = struct.unpack_from("<QQQQII", mm, pos + 1)
    if clen > 16 or pos + 41 + clen + 8 > size:
        return None
    try:
        comp = bytes(mm[pos + 41:pos + 41 + clen]).decode("ascii")
    except UnicodeDecodeError:
        return None
    if comp not in ("", "zstd", "lz4"):
        return None
    (dlen,) = struct.unpack_from("<Q", mm, pos + 41 + clen)
    if length != _CHUNK_FIXED + clen + dlen or pos + 9 + length > size or start > end:
        return None
    if comp == "" and dlen != usize:
        return None
    return length, start, end, usize, crc, comp, pos + 41 + clen + 8, dlen


def _decompress(data, comp, usize):
    if comp == "zstd":
        import zstandard
        out = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
    elif comp == "lz4":
        import lz4.frame
        out = lz4.frame.decompress(data)
    else:
        out = bytes(data)
    if len(out) != usize:
        raise ValueError(f"decompressed to {len(out)} bytes, the chunk says {usize}")
    return out


def _message_indexes(mm, pos, limit):
    """The message index records from ``pos`` on: ({channel: [(log_time, offset), ...]}, end)."""
    out = {}
    while pos + 9 <= limit and mm[pos] == OP_MSGIDX:
        (length,) = struct.unpack_from("<Q", mm, pos + 1)
        if length < 6 or pos + 9 + length > limit:
            break
        cid, n = struct.unpack_from("<HI", mm, pos + 9)
        if n % 16 or 6 + n != length:
            break
        out[cid] = list(struct.iter_unpack("<QQ", mm[pos + 15:pos + 15 + n]))
        pos += 9 + length
    return out, pos


class Scan:
    """Reads a .mcap chunk by chunk, checking each (see the module doc). Iterate :meth:`chunks`."""

    def __init__(self, path):
        self.path = path
        self._f, self.mm, self.size = _open_map(path)
        self.summary = read_summary(path, self.mm, self.size) if self.size else Summary()
        self.schemas: dict = {}
        self.channels: dict = {}
        self.damage: list[ChunkDamage] = []
        self.file_problems: list[str] = []      # damage outside chunks (data-section CRC, stray bytes)
        self.counts: dict[int, int] = {}         # channel id -> messages read
        self.chunks_read = 0
        self.truncated = False
        self.truncated_at = None
        self.crc_chunks = 0
        self.finished = False                    # the walk reached the end of the data section
        self._last_clock = None

    def close(self):
        if self.size:
            self.mm.close()
        self._f.close()

    # -- helpers
    def topic(self, cid) -> str:
        ch = self.channels.get(cid) or self.summary.channels.get(cid)
        return ch.topic if ch is not None else f"channel {cid}"

    def _bag_start(self):
        st = self.summary.statistics if self.summary.usable else None
        if st is not None and st.message_count:
            return st.message_start_time
        ci = self.summary.chunk_indexes if self.summary.usable else []
        return ci[0].message_start_time if ci else getattr(self, "_first_ns", None)

    def _clock(self, cid, data):
        ch = self.channels.get(cid)
        if ch is not None and ch.topic == _CLOCK and len(data) >= 12:
            sec, nsec = struct.unpack_from("<iI", data, 4)
            return sec + nsec * 1e-9
        return None

    def _lost_from_index(self, idx: dict) -> dict:
        return {self.topic(cid): len(v) for cid, v in idx.items() if v}

    def _damage(self, offset, end, problem, *, header=None, index=None, msgidx=None) -> ChunkDamage:
        indexes = self.summary.chunk_indexes if self.summary.usable else []
        number = total = None
        if indexes:
            total = len(indexes)
            for i, ci in enumerate(indexes):
                if ci.chunk_start_offset >= offset:
                    number = i
                    break
        elif header is not None:
            number = self.chunks_read + len(self.damage)
        d = ChunkDamage(number, total, offset, end, problem, bag_start_ns=self._bag_start(),
                        sim_before=self._last_clock)
        if index is not None:
            d.start_ns, d.end_ns, d.time_source = index.message_start_time, index.message_end_time, "summary"
            if not msgidx:
                msgidx, _ = self._index_records(index)
        elif header is not None and header[1] <= header[2] and (self._prev_end is None or header[1] >= self._prev_end):
            d.start_ns, d.end_ns, d.time_source = header[1], header[2], "chunk header"
        elif self._prev_end is not None:
            d.start_ns, d.end_ns, d.time_source = self._prev_end, None, "neighbours"
        if msgidx:
            d.lost = self._lost_from_index(msgidx)
        return d

    def _index_records(self, ci):
        out = {}
        for cid, off in ci.message_index_offsets.items():
            got, _ = _message_indexes(self.mm, off, self.size)
            if cid in got:
                out[cid] = got[cid]
        return out, None

    # -- the walk
    def chunks(self):
        """Yield ('chunk', [RawRecord, ...]) per intact chunk and ('damage', ChunkDamage) per damaged
        chunk or region, in file order; top-level messages come as ('chunk', [record])."""
        mm, size = self.mm, self.size
        if size < 8 or mm[:8] != MAGIC:
            raise ValueError("not an MCAP file (bad magic at the start)")
        summ = self.summary
        data_end = summ.summary_start if summ.summary_start is not None else size
        by_offset = {ci.chunk_start_offset: ci for ci in summ.chunk_indexes} if summ.usable else {}
        seen_offsets = set()
        self._prev_end = None
        pending = None     # damage waiting for the next intact chunk's start time
        pos = 8
        while pos < data_end:
            if pos + 9 > data_end:
                self._truncated(pos, "last record incomplete")
                break
            op = mm[pos]
            (length,) = struct.unpack_from("<Q", mm, pos + 1)
            rec_end = pos + 9 + length
            header = _chunk_header(mm, pos, data_end) if op == OP_CHUNK else None
            if op not in _DATA_OPS or rec_end > data_end or (op == OP_CHUNK and header is None):
                nxt = self._resync(pos, data_end, by_offset)
                if nxt is None and rec_end > size and op in _DATA_OPS and summ.summary_start is None:
                    self._truncated(pos, "last record incomplete")   # no chunk after it: the file was cut
                    break
                if nxt is None:
                    nxt = data_end
                d = self._damage_region(pos, nxt, op, length, by_offset, seen_offsets)
                for x in d:
                    pending = self._emit_pending(pending, None)
                    yield "damage", x
                    pending = x
                pos = nxt
                continue
            if op == OP_CHUNK:
                seen_offsets.add(pos)
                idx, after = _message_indexes(mm, rec_end, data_end)
                ci = by_offset.get(pos)
                msgs, problem = self._read_chunk(pos, header, idx, ci)
                if problem is None:
                    if pending is not None:
                        pending = self._emit_pending(pending, header[1])
                    if by_offset and ci is None:
                        self.file_problems.append(f"the chunk at byte {pos} is not in the summary's chunk index")
                    self.chunks_read += 1
                    self._prev_end = header[2]
                    if not hasattr(self, "_first_ns") and msgs:
                        self._first_ns = header[1]
                    yield "chunk", msgs
                else:
                    d = self._damage(pos, after, problem, header=header, index=ci, msgidx=idx)
                    pending = self._emit_pending(pending, None)
                    self.damage.append(d)
                    yield "damage", d
                    pending = d
                pos = after
                continue
            body = mm[pos + 9:rec_end]
            try:
                if _definition(op, body, self.schemas, self.channels):
                    pass
                elif op == OP_MESSAGE:
                    cid, _seq, log_time = struct.unpack_from("<HIQ", body, 0)
                    if cid not in self.channels:
                        raise ValueError(f"message for unknown channel {cid}")
                    self.counts[cid] = self.counts.get(cid, 0) + 1
                    yield "chunk", [RawRecord(cid, log_time, body[22:])]
                elif op == OP_DATAEND:
                    (crc,) = struct.unpack_from("<I", body, 0)
                    if crc:
                        got = 0
                        for a in range(0, pos, 1 << 24):
                            got = zlib.crc32(mm[a:min(pos, a + (1 << 24))], got)
                        if got != crc:
                            self.file_problems.append(f"data section CRC mismatch (stored {crc:#010x}, "
                                                      f"computed {got:#010x})")
                    pos = rec_end
                    break
            except Exception as exc:
                d = self._damage(pos, rec_end, f"record (opcode {op:#04x}) unreadable: {exc}")
                self.damage.append(d)
                yield "damage", d
            pos = rec_end
        else:
            if summ.summary_start is None and not self.truncated:
                self._truncated(pos, "no summary or footer")
        self._emit_pending(pending, None)
        missed = [ci for off, ci in by_offset.items() if off not in seen_offsets
                  and not any(d.offset <= off < d.end for d in self.damage)]
        for ci in missed:
            d = self._damage(ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length,
                             "listed in the summary but not found in the data section", index=ci)
            self.damage.append(d)
            yield "damage", d
        self.finished = True

    def _emit_pending(self, pending, next_start):
        if pending is not None and pending.time_source == "neighbours" and pending.end_ns is None:
            pending.end_ns = next_start if next_start is not None else pending.start_ns

    def _truncated(self, pos, why):
        self.truncated = True
        self.truncated_at = pos
        self.truncated_why = why

    def _read_chunk(self, pos, header, idx, ci):
        """(messages, None) for an intact chunk, (None, problem) for a damaged one."""
        length, start, end, usize, crc, comp, dstart, dlen = header
        self.crc_chunks += bool(crc)
        disagrees = ci is not None and (ci.chunk_length != 9 + length or ci.message_start_time != start
                                        or ci.message_end_time != end or ci.uncompressed_size != usize
                                        or ci.compressed_size != dlen or ci.compression != comp)
        if disagrees and self.summary.crc_checked:     # the summary is proven good: the chunk is not
            return None, "its header disagrees with the summary's chunk index"
        try:
            data = _decompress(self.mm[dstart:dstart + dlen], comp, usize)
        except Exception as exc:
            return None, f"{comp or 'data'} unreadable ({type(exc).__name__}: {exc})"
        if crc:
            got = zlib.crc32(data)
            if got != crc:
                return None, f"CRC mismatch (stored {crc:#010x}, computed {got:#010x})"
        view = memoryview(data)
        msgs, found, p, n = [], {}, 0, len(data)
        new_schemas, new_channels = {}, {}
        try:
            while p < n:
                if p + 9 > n:
                    raise ValueError("record cut at the end of the chunk")
                op = data[p]
                (rl,) = struct.unpack_from("<Q", data, p + 1)
                q = p + 9 + rl
                if q > n:
                    raise ValueError(f"record at chunk offset {p} overruns the chunk")
                if op == OP_MESSAGE:
                    cid, _seq, log_time = struct.unpack_from("<HIQ", data, p + 9)
                    if cid not in self.channels and cid not in new_channels:
                        raise ValueError(f"message for unknown channel {cid}")
                    if not start <= log_time <= end:
                        raise ValueError(f"message log time {log_time} outside the chunk's {start}..{end}")
                    msgs.append(RawRecord(cid, log_time, view[p + 9 + 22:q]))
                    found.setdefault(cid, []).append((log_time, p))
                elif not _definition(op, data[p + 9:q], new_schemas, new_channels):
                    raise ValueError(f"unexpected record opcode {op:#04x} at chunk offset {p}")
                p = q
        except (ValueError, struct.error) as exc:
            return None, f"its records are corrupt ({exc})"
        if idx and {c: sorted(v) for c, v in idx.items() if v} != {c: sorted(v) for c, v in found.items()}:
            if not crc:
                return None, "its messages disagree with its message index"
            self.file_problems.append(f"the message index of the chunk at byte {pos} is damaged (the chunk's CRC "
                                      "is good: its messages are read)")
        if disagrees:     # the chunk checks out by itself; the summary (without a CRC) is what is wrong
            self.file_problems.append(f"the summary's chunk index for byte {pos} disagrees with the chunk "
                                      "(the chunk itself is intact)")
        if ci is not None and idx and set(ci.message_index_offsets) != set(idx):
            self.file_problems.append(f"summary chunk index for byte {pos} lists other channels than the "
                                      "chunk's message index")
        self.schemas.update(new_schemas)
        self.channels.update(new_channels)
        for cid, v in found.items():
            self.counts[cid] = self.counts.get(cid, 0) + len(v)
        for m in msgs:
            s = self._clock(m.channel_id, m.data)
            if s is not None:
                self._last_clock = s
        for d in self.damage:
            if d.sim_after is None and d.end <= pos:
                first = next((self._clock(m.channel_id, m.data) for m in msgs
                              if self._clock(m.channel_id, m.data) is not None), None)
                d.sim_after = first
        return msgs, None

    def _resync(self, pos, limit, by_offset):
        """Offset of the next chunk after damage at ``pos``: from the summary, else by its header."""
        if by_offset:
            later = [o for o in by_offset if o > pos]
            return min(later) if later else None
        q = pos + 1
        while True:
            q = self.mm.find(bytes([OP_CHUNK]), q, limit)
            if q < 0:
                return None
            if _chunk_header(self.mm, q, limit) is not None:
                return q
            q += 1

    def _damage_region(self, pos, nxt, op, length, by_offset, seen):
        """ChunkDamage entries for the unreadable bytes pos..nxt (one per chunk the summary lists in
        it, or one for the region)."""
        inside = [ci for o, ci in sorted(by_offset.items()) if pos <= o < nxt or
                  (o < pos < o + ci.chunk_length and o not in seen)]
        out = []
        for ci in inside:
            seen.add(ci.chunk_start_offset)
            out.append(self._damage(ci.chunk_start_offset, min(nxt, max(pos, ci.chunk_start_offset + ci.chunk_length)),
                                    f"record framing broken at byte {pos}", index=ci))
        if not out and by_offset:
            self.file_problems.append(f"bytes {pos}..{nxt} between chunks (message index records) are unreadable; "
                                      "no chunk is in them")
            return out
        if not out:
            out.append(self._damage(pos, nxt, f"unreadable bytes (opcode {op:#04x}, length {length}) up to "
                                    + ("the next chunk" if nxt < self.size else "the end")))
        self.damage.extend(out)
        return out


@dataclass
class Integrity:
    """The verdict of :func:`check` on a whole .mcap."""

    path: str
    chunks_read: int = 0
    chunks_total: int | None = None
    crc_chunks: int = 0                     # chunks whose header carries a CRC (0: no CRCs stored)
    summary_crc: bool = False
    damage: list = field(default_factory=list)
    summary_problems: list = field(default_factory=list)
    file_problems: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)     # topic -> messages read
    expected: dict = field(default_factory=dict)   # topic -> messages per the summary statistics
    truncated: bool = False
    truncated_at: int | None = None

    @property
    def ok(self) -> bool:
        return not (self.damage or self.summary_problems or self.file_problems or self.truncated)

    @property
    def lost(self) -> dict:
        """topic -> messages lost: the statistics minus what was read (or the damaged chunks' indexes)."""
        if self.expected:
            return {t: n - self.counts.get(t, 0) for t, n in self.expected.items() if n > self.counts.get(t, 0)}
        out = {}
        for d in self.damage:
            for t, n in d.lost.items():
                out[t] = out.get(t, 0) + n
        return out

    def problems(self) -> list[str]:
        out = []
        if self.truncated:
            out.append(f"{os.path.basename(self.path)} ends at byte {self.truncated_at} before its footer "
                       "(truncated: last record incomplete)")
        out += [d.describe() for d in self.damage]
        out += [f"summary section damaged: {p} (the data section is read without it)" for p in self.summary_problems]
        out += self.file_problems
        return out

    def as_dict(self) -> dict:
        return {"ok": self.ok, "chunks_read": self.chunks_read, "chunks_total": self.chunks_total,
                "chunk_crcs": self.crc_chunks, "summary_crc": self.summary_crc,
                "damaged_chunks": [d.as_dict() for d in self.damage], "summary_problems": list(self.summary_problems),
                "file_problems": list(self.file_problems), "lost": self.lost, "truncated": self.truncated}


def check(path) -> Integrity:
    """Read every chunk of the .mcap at ``path`` and check it (see the module doc)."""
    sc = Scan(path)
    try:
        for _kind, _item in sc.chunks():
            pass
        res = Integrity(str(path), chunks_read=sc.chunks_read, damage=list(sc.damage),
                        summary_problems=list(sc.summary.problems), file_problems=list(sc.file_problems),
                        truncated=sc.truncated, summary_crc=sc.summary.crc_checked)
        res.counts = {}
        for cid, n in sc.counts.items():
            res.counts[sc.topic(cid)] = res.counts.get(sc.topic(cid), 0) + n
        summ = sc.summary
        if summ.usable:
            res.chunks_total = len(summ.chunk_indexes)
            st = summ.statistics
            if st is not None:
                for cid, n in st.channel_message_counts.items():
                    res.expected[sc.topic(cid)] = res.expected.get(sc.topic(cid), 0) + n
                res.expected = {t: n for t, n in res.expected.items() if n}
                if not res.damage and not res.truncated and res.expected != res.counts:
                    res.file_problems.append("the summary statistics count other messages per topic than the "
                                             f"chunks hold ({res.expected} vs {res.counts})")
        res.crc_chunks = sc.crc_chunks
        res.truncated_at = sc.truncated_at
        return res
    finally:
        sc.close()

