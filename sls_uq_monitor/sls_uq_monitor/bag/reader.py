"""Opening and reading bags: :func:`open_bag` -> :class:`Bag`, :func:`iter_raw` (CDR bytes),
:func:`read_messages` (deserialised), :func:`deserialize`, the shared :func:`typestore`.

A bag is a directory ``<bag>/`` holding ``metadata.yaml`` (rosbag2 version 9, storage ``mcap``)
and ``<bag>/<name>.mcap``, the layout `ros2 bag record -s mcap` of Jazzy produces.

:func:`open_bag` checks the folder (metadata.yaml present and parseable, storage mcap, the .mcap
complete, the bag's scenario format version) and raises :class:`BagError` naming the file and the
problem. With ``recover=True`` a damaged bag is opened anyway and :func:`read_messages` yields every
message before the damage (a sequential MCAP record reader, no summary needed); without it, reading
raises :class:`BagDamagedError` at the damage, after yielding what came before.

Messages are returned in file order, which is log-time order for bags of our recorder (it writes
log time = receive time, non-decreasing). Deserialised messages are rosbags' Jazzy typestore
dataclasses (no rclpy needed); :func:`iter_raw` gives the CDR bytes for rclpy or replay.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Iterator, NamedTuple

import yaml

from .errors import BagDamagedError, BagError
from .provenance import BAG_FORMAT, read_record

if TYPE_CHECKING:
    from .integrity import Integrity

_MCAP_MAGIC = b"\x89MCAP0\r\n"
_ROSBAG2_MAX_VERSION = 9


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
        return scan_topics(self)[0]


# --- typestore ------------------------------------------------------------------------------------
_TYPESTORE = None


def typestore():
    """rosbags' Jazzy typestore (shared; types found in bags are registered into it)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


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
    else:
        from .integrity import read_summary
        try:
            summary = read_summary(mcap)
        except OSError as exc:
            raise BagError(mcap, f"cannot read: {exc.strerror or exc}") from exc
        if summary.problems:
            problems.append(BagDamagedError(mcap, f"{mcap.name}: summary section damaged: "
                                            + "; ".join(summary.problems),
                                            "the chunks are read without it with recover=True; "
                                            f"`sls-uq bag repair {path}` rewrites the summary"))
    custom = {}
    if metadata is not None:
        custom = {str(k): str(v) for k, v in (metadata.get("custom_data") or {}).items()}
    else:
        custom = read_record(mcap)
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
        from ..scenario import SCENARIO_FORMAT_VERSION
        if str(version) != str(SCENARIO_FORMAT_VERSION):
            raise BagError(where, f"the stored scenario has scenario_version {version}; this software reads "
                           f"scenario_version {SCENARIO_FORMAT_VERSION}")


# --- reading --------------------------------------------------------------------------------------
def _key(err):
    damage = getattr(err, "damage", None)
    return ("chunk", damage[0].offset) if damage else str(err)


def _note(bag: Bag, err: BagDamagedError, stacklevel: int = 4):
    if not any(_key(p) == _key(err) for p in bag.problems):
        bag.problems.append(err)
        warnings.warn(str(err), stacklevel=stacklevel)


_SHOW = 5   # damaged chunks described in an error message


def damage_error(bag: Bag, damage: list, *, truncated: str | None = None, lost: dict | None = None,
                 read: int | None = None) -> BagDamagedError:
    """The :class:`BagDamagedError` for damaged chunks (:class:`~.integrity.ChunkDamage`) of ``bag``:
    names the .mcap, every damaged chunk with its byte and time range and what it held, the total
    lost per topic. ``err.damage`` is the list, ``err.lost`` {topic: messages}."""
    name = bag.mcap_path.name
    parts = []
    if truncated:
        parts.append(truncated)
    if damage:
        shown = "; ".join(d.describe() for d in damage[:_SHOW])
        if len(damage) > _SHOW:
            shown += f"; ... and {len(damage) - _SHOW} more (`sls-uq bag info {bag.path}` lists them all)"
        parts.append(f"{len(damage)} damaged chunk(s): {shown}")
    if lost is None:
        lost = {}
        for d in damage:
            for t, n in d.lost.items():
                lost[t] = lost.get(t, 0) + n
    if len(damage) > 1:
        parts.append("lost in total: " + (", ".join(f"{t} {n}" for t, n in sorted(lost.items())) if lost
                                          else "unknown"))
    if read is not None:
        parts.append(f"{read} intact message(s) readable")
    err = BagDamagedError(bag.mcap_path, f"{name} is corrupt: " + " | ".join(parts) if damage else
                          f"{name} {truncated}; messages before it were read",
                          ("recover=True (--recover) reads every intact chunk; " if damage else "")
                          + f"`sls-uq bag repair {bag.path}` keeps what is readable")
    err.damage, err.lost = list(damage), dict(lost)
    return err


def records(bag: Bag, *, recover: bool):
    """Yield (schema, channel, record with .log_time/.data) of every intact chunk in file order, each
    chunk checked first (:mod:`.integrity`: CRC, decompression, framing, message and chunk indexes).

    A damaged chunk: without ``recover`` the rest of the file is checked (nothing more is yielded)
    and :class:`BagDamagedError` names every damaged chunk, its time range and what is lost; with
    ``recover`` it is skipped (noted in ``bag.problems``, warned) and reading goes on. A truncated
    file (recorder killed) ends the messages at its last complete chunk, as before."""
    from .integrity import Scan
    try:
        sc = Scan(bag.mcap_path)
    except OSError as exc:
        raise BagError(bag.mcap_path, f"cannot read: {exc.strerror or exc}") from exc
    try:
        try:
            walk = sc.chunks()
            for kind, item in walk:
                if kind == "chunk":
                    for rec in item:
                        ch = sc.channels[rec.channel_id]
                        yield sc.schemas.get(ch.schema_id), ch, rec
                elif not recover:
                    for _ in walk:     # the whole picture: every damaged chunk, times, what is lost
                        pass
                    raise damage_error(bag, sc.damage, truncated=_truncated_text(sc))
                else:
                    _note(bag, damage_error(bag, [item]))
        except ValueError as exc:
            if "bad magic" in str(exc):
                raise BagError(bag.mcap_path, str(exc)) from exc
            raise
        if sc.truncated:
            err = damage_error(bag, [], truncated=_truncated_text(sc))
            if not recover:
                raise err
            _note(bag, err)
        for p in sc.file_problems:
            _note(bag, BagDamagedError(bag.mcap_path, f"{bag.mcap_path.name}: {p}",
                                       f"the messages are intact; `sls-uq bag repair {bag.path}` rewrites the file"))
    finally:
        sc.close()


def check_bag(bag) -> Integrity:
    """Check every chunk of ``bag`` (a path or :class:`Bag`, see :func:`.integrity.check`); damage
    found is added to ``bag.problems``. Returns the :class:`~.integrity.Integrity` (``.bag`` = the Bag)."""
    from .integrity import check
    if not isinstance(bag, Bag):
        bag = open_bag(bag, recover=True)
    try:
        integ = check(bag.mcap_path)
    except OSError as exc:
        raise BagError(bag.mcap_path, f"cannot read: {exc.strerror or exc}") from exc
    known = {str(p) for p in bag.problems}
    known_chunks = {_key(p) for p in bag.problems}
    if integ.truncated and not any("truncated" in k for k in known):
        bag.problems.append(damage_error(bag, [], truncated=_truncated_text(integ)))
    for d in integ.damage:
        err = damage_error(bag, [d])
        if _key(err) not in known_chunks:
            bag.problems.append(err)
        else:   # found while reading: replace by the complete description (times after the damage)
            bag.problems[:] = [err if _key(p) == _key(err) else p for p in bag.problems]
    for p in integ.file_problems + ([] if any("summary section" in k for k in known) else
                                    [f"summary section damaged: {p}" for p in integ.summary_problems]):
        bag.problems.append(BagDamagedError(bag.mcap_path, f"{bag.mcap_path.name}: {p}",
                                            f"`sls-uq bag repair {bag.path}` rewrites the file"))
    integ.bag = bag
    return integ


def require_intact(bag) -> Integrity:
    """:func:`check_bag`, raising :class:`BagDamagedError` (every damaged chunk, time range, what is
    lost) if anything is damaged: what replay does before it plays a bag."""
    integ = check_bag(bag)
    bag = integ.bag
    if integ.damage:
        raise damage_error(bag, integ.damage, truncated=_truncated_text(integ), lost=integ.lost or None,
                           read=sum(integ.counts.values()))
    if bag.problems:
        raise bag.problems[0]
    return integ


def _truncated_text(sc) -> str | None:
    if not sc.truncated:
        return None
    return f"ends at byte {sc.truncated_at} before its footer (truncated: last record incomplete)"


def iter_raw(bag, topics: Iterable[str] | None = None, *, recover: bool | None = None) -> Iterator[RawMessage]:
    """(topic, msgtype, log_time_ns, cdr bytes) for every readable message, in file order.

    ``bag`` is a path or a :class:`Bag`. ``recover`` (default: True if the Bag was opened with
    problems) stops silently at damage instead of raising :class:`BagDamagedError`."""
    if not isinstance(bag, Bag):
        bag = open_bag(bag, recover=bool(recover))
    if recover is None:
        recover = not bag.complete
    wanted = set(topics) if topics is not None else None
    for schema, ch, rec in records(bag, recover=recover):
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
            ensure_type(store, bag, raw.msgtype)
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


def ensure_type(store, bag: Bag, msgtype: str):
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


def channel_qos(channel) -> list:
    """The offered QoS profiles (metadata v9 dicts) stored with an MCAP channel of a rosbag2 bag."""
    qos = channel.metadata.get("offered_qos_profiles", "")
    return (yaml.safe_load(qos) if qos else []) or []


def scan_topics(bag: Bag) -> tuple[list[TopicInfo], int | None, int | None]:
    """Topics counted by reading what is readable, and the first and last log time (ns; None if none)."""
    counts: dict[str, TopicInfo] = {}
    start = end = None
    for schema, ch, rec in records(bag, recover=True):
        t = counts.get(ch.topic)
        if t is None:
            t = counts[ch.topic] = TopicInfo(ch.topic, schema.name if schema else "", 0, channel_qos(ch),
                                             ch.message_encoding)
        t.count += 1
        start = rec.log_time if start is None else min(start, rec.log_time)
        end = rec.log_time if end is None else max(end, rec.log_time)
    return list(counts.values()), start, end
