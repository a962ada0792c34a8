"""`recorder` node: records the graph's topics to a rosbag2 bag with MCAP storage.

``ros2 run sls_uq_monitor recorder --ros-args -p bag:=bags/run1 -p scenario_file:=paper.yaml``

* Subscribes at start-up to every topic of the graph's table (``sls_graph.topics.TOPICS``, with
  its message types and QoS kinds) that ``topics`` selects, so a launcher can count these subscriptions in the plant's
  ``wait_for_subscribers`` (:func:`startup_topics` lists them). Other selected topics are
  discovered from the graph (polled every ``discovery_period`` s) with the type they are published
  with; if the graph shows another type or incompatible QoS than the table assumed, the
  subscription is re-created to match the publishers (best effort / transient local like rosbag2).
* Subscriptions are raw (``raw=True``): the CDR bytes are written as received, header stamps stay in
  the messages, with a deep queue (``queue_depth``) so nothing is dropped when the recorder lags.
* Re-deliveries are not written twice. A re-created subscription matches the transient-local
  publishers again and they deliver their history a second time. A message is such a re-delivery
  when a message already written on the same topic has the same DDS sample identity -- the
  publisher's source timestamp and publication sequence number (rmw message info) -- and the same
  serialized bytes (so the same header stamp). It is dropped, counted per topic in custom_data
  ``dedup.<topic>`` (metadata.yaml, written at close; only topics with a dropped copy), and logged
  once per topic. A re-publication by the publisher itself (the plant re-sending tick k after
  ``resend_timeout``, the camera's identical frame) is a new sample (new sequence number and
  source timestamp): it is kept, even with the same stamp and bytes. Without sample identity
  (source timestamp 0) nothing is dropped. The identities of the last ``dedup_window`` messages
  per topic are kept.
* Log time = the wall-clock (system, ns since the epoch) time the recorder received the message,
  kept non-decreasing, so the file order is the log-time order. Sim time is in ``/clock`` and in
  each message's header stamp.
* ``offered_qos_profiles`` of every topic = the publishers' QoS as the graph reports them.
* Chunks of ``chunk_size`` bytes, and at least every ``flush_interval`` s, go to the OS: a SIGKILL
  loses only the pending chunk; `sls-uq bag repair` makes such a bag proper again.
* custom_data: scenario YAML (``scenario_file``, else the ``--params-file`` of the command line),
  software version, git commit, bag format, the shared parameters.
* SIGINT/SIGTERM: what is still queued is written first (until nothing arrived for 0.5 s, at most
  10 s: a recorder that lags the graph keeps the tail), then the bag is closed properly (summary,
  metadata.yaml), exit 0. No space left on
  device: the bag is closed with everything up to the last complete chunk, a clear error is
  printed, exit status 3. A bad parameter: exit 2.
"""
from __future__ import annotations

import hashlib
import os
import re
import sys
import time
from collections import OrderedDict
from pathlib import Path

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from sls_graph.node import run_node
from sls_graph.params import Param, StartupError, declare, params_file_from_argv, shared_params
from sls_graph.qos import qos_of_kind
from sls_graph.topics import CLOCK_TOPIC, DIAGNOSTICS_TOPIC, TOPICS, message_class

from .bag import DEFAULT_CHUNK_SIZE, BagError, BagSpaceError, BagWriter, provenance, qos_to_dict

DEFAULT_TOPICS = [CLOCK_TOPIC, DIAGNOSTICS_TOPIC, "/sls/**"]
EXIT_NO_SPACE = 3
_standalone = [False]   # main() sets it: the recorder then shuts rclpy down itself on ENOSPC


def topic_matcher(patterns):
    """Predicate for topic selection: exact names, '*' (within one name level) and '**' (any depth,
    e.g. '/sls/**')."""
    regexes = []
    for p in patterns:
        p = str(p).strip()
        if not p:
            continue
        rx = ""
        i = 0
        while i < len(p):
            if p.startswith("**", i):
                rx += ".*"
                i += 2
            elif p[i] == "*":
                rx += "[^/]*"
                i += 1
            elif p[i] == "?":
                rx += "[^/]"
                i += 1
            else:
                rx += re.escape(p[i])
                i += 1
        regexes.append(re.compile(rx + r"\Z"))
    return lambda topic: any(r.match(topic) for r in regexes)


def startup_topics(patterns=None) -> list[str]:
    """The topics the recorder subscribes to as soon as it starts (for wait_for_subscribers)."""
    match = topic_matcher(patterns if patterns is not None else DEFAULT_TOPICS)
    return [t for t in TOPICS if match(t)]


def default_bag_path() -> str:
    return os.path.join("bags", time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()))


def recorder_param_list() -> list[Param]:
    """The recorder's parameters (besides the shared ones)."""
    return [
        Param("bag", "", "Output bag folder (must not exist); empty = bags/<UTC timestamp>"),
        Param("topics", list(DEFAULT_TOPICS), "Topics to record: names, '*' within a level, '**' any depth"),
        Param("scenario_file", "", "Scenario YAML whose text is stored in the bag (custom_data); "
              "empty = the --params-file of the command line, if any"),
        Param("chunk_size", DEFAULT_CHUNK_SIZE, "Bytes per MCAP chunk before it is written out "
              "(what a SIGKILL can lose at most)", 1024, 64 * 1024 * 1024),
        Param("flush_interval", 0.25, "Wall seconds after which a pending chunk is written out anyway",
              0.01, 3600.0),
        Param("queue_depth", 1000, "Depth of each subscription's queue (keep last)", 1, 100000),
        Param("discovery_period", 0.2, "Wall seconds between graph polls for new topics/publishers",
              0.01, 60.0),
        Param("compress", True, "zstd chunk compression (MCAP storage compression)"),
        Param("dedup_window", 20000, "Messages per topic whose sample identity is kept to drop "
              "re-delivered copies (after a re-subscription)", 1, 10**7),
    ]


class RecorderNode(Node):
    """See the module docstring. ``counts()`` = messages written per topic; ``close()`` finishes the bag."""

    def __init__(self, **kwargs):
        super().__init__("recorder", **kwargs)
        shared = declare(self, shared_params())
        v = declare(self, recorder_param_list())
        self.lockstep = shared["lockstep"]
        self.queue_depth = v["queue_depth"]
        self.match = topic_matcher(v["topics"])
        if not any(str(t).strip() for t in v["topics"]):
            raise StartupError("recorder: parameter 'topics' selects no topic")
        bag = v["bag"] or default_bag_path()
        if os.path.exists(bag):
            raise StartupError(f"recorder: parameter 'bag': {bag} exists already; choose a new folder")
        scenario_file = v["scenario_file"] or params_file_from_argv(kwargs.get("cli_args")) \
            or params_file_from_argv(sys.argv)
        scenario_text = None
        if scenario_file:
            try:
                scenario_text = Path(scenario_file).read_text()
            except OSError as exc:
                raise StartupError(f"recorder: parameter 'scenario_file': cannot read {scenario_file}: "
                                   f"{exc.strerror or exc}") from exc
        custom = provenance(scenario_text, scenario_file or None,
                                  **{f"param.{k}": shared[k] for k in shared})
        Path(bag).parent.mkdir(parents=True, exist_ok=True)
        try:
            self.writer = BagWriter(bag, custom, chunk_size=v["chunk_size"], compress=v["compress"])
        except BagError as exc:
            raise StartupError(f"recorder: parameter 'bag': {exc}") from exc
        self.bag_path = Path(bag)
        self.failed: BagSpaceError | None = None
        self._last_log_time = 0
        self._subs: dict[str, tuple] = {}     # topic -> (subscription, msgtype, reliability, durability)
        self._counts: dict[str, int] = {}
        self.dedup_window = v["dedup_window"]
        self._seen: dict[str, OrderedDict] = {}   # topic -> sample identities written (bounded)
        self._dropped: dict[str, int] = {}         # topic -> re-delivered copies dropped
        for topic in TOPICS.values():
            if self.match(topic.name):
                base = qos_of_kind(topic.qos, self.lockstep)
                self._subscribe(topic.name, topic.msgtype, base.reliability, DurabilityPolicy.VOLATILE)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(v["flush_interval"], self._on_flush, clock=steady)
        self.create_timer(v["discovery_period"], self._on_discovery, clock=steady)
        self.get_logger().info(f"recording to {self.bag_path} ({len(self._subs)} topics at start-up; "
                               f"selection {list(v['topics'])})")

    # -- subscriptions
    def _subscribe(self, topic, msgtype, reliability, durability):
        try:
            cls = message_class(msgtype)
        except (ImportError, AttributeError, ValueError):
            self.get_logger().warning(f"not recording {topic}: message type {msgtype} is not available")
            self._subs[topic] = (None, msgtype, reliability, durability)
            return
        old = self._subs.get(topic)
        if old and old[0] is not None:
            self.destroy_subscription(old[0])
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.queue_depth,
                         reliability=reliability, durability=durability)
        def on_message(data, info, t=topic):
            self._on_message(t, data, info)

        sub = self.create_subscription(cls, topic, on_message, qos, raw=True)
        self._subs[topic] = (sub, msgtype, reliability, durability)

    def _on_discovery(self):
        if self.failed is not None:
            return
        try:
            names_types = self.get_topic_names_and_types()
        except Exception:   # context shutting down
            return
        for topic, types in names_types:
            if not self.match(topic) or not types:
                continue
            pubs = self.get_publishers_info_by_topic(topic)
            if not pubs:
                if topic not in self._subs and topic not in TOPICS:
                    continue
                if topic in self._subs:
                    continue
            msgtype = pubs[0].topic_type if pubs else types[0]
            rel = (ReliabilityPolicy.BEST_EFFORT if any(p.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for p in pubs)
                   else ReliabilityPolicy.RELIABLE)
            dur = (DurabilityPolicy.TRANSIENT_LOCAL if pubs and all(p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                                             for p in pubs) else DurabilityPolicy.VOLATILE)
            cur = self._subs.get(topic)
            if cur is None:
                self.get_logger().info(f"recording {topic} ({msgtype}), discovered in the graph")
                self._subscribe(topic, msgtype, rel, dur)
            elif (cur[1], cur[2], cur[3]) != (msgtype, rel, dur) and pubs:
                if self._counts.get(topic) and cur[1] != msgtype:
                    self.get_logger().warning(f"{topic} is now published as {msgtype} (recorded as {cur[1]}): "
                                              "ignored", throttle_duration_sec=10.0)
                    continue
                if cur[1] == msgtype and cur[2] == ReliabilityPolicy.BEST_EFFORT and rel == ReliabilityPolicy.RELIABLE \
                        and cur[3] == dur:
                    continue   # a best-effort subscription already receives reliable publishers
                self.get_logger().info(f"re-subscribing {topic} to match its publishers "
                                       f"({msgtype}, {rel.name.lower()}, {dur.name.lower()})")
                self._subscribe(topic, msgtype, rel, dur)

    # -- writing
    def _redelivered(self, topic: str, data: bytes, info) -> bool:
        """True for a copy of a sample already written on ``topic`` (see the module docstring);
        otherwise remembers the sample."""
        source = (info or {}).get("source_timestamp") or 0
        if not source:
            return False
        key = (source, (info or {}).get("publication_sequence_number"), len(data),
               hashlib.blake2b(data, digest_size=16).digest())
        seen = self._seen.setdefault(topic, OrderedDict())
        if key in seen:
            return True
        seen[key] = None
        if len(seen) > self.dedup_window:
            seen.popitem(last=False)
        return False

    def _on_message(self, topic: str, data: bytes, info=None):
        if self.failed is not None or self.writer.closed:
            return
        if self._redelivered(topic, data, info):
            n = self._dropped[topic] = self._dropped.get(topic, 0) + 1
            if n == 1:
                self.get_logger().info(f"{topic}: dropping copies of messages already recorded, re-delivered "
                                       f"by its publishers' history after re-subscribing (counted in "
                                       f"custom_data dedup.{topic})")
            return
        now = time.time_ns()
        if now < self._last_log_time:
            now = self._last_log_time   # keep file order == log-time order across clock steps
        self._last_log_time = now
        try:
            if not self.writer.has_topic(topic):
                self._add_connection(topic)
            self.writer.write(topic, now, data)
        except BagSpaceError as exc:
            self._fail(exc)
            return
        self._counts[topic] = self._counts.get(topic, 0) + 1

    def _add_connection(self, topic):
        msgtype = self._subs[topic][1]
        try:
            pubs = [p for p in self.get_publishers_info_by_topic(topic) if p.topic_type == msgtype]
        except Exception:
            pubs = []
        if pubs:
            profiles = [qos_to_dict(p.qos_profile) for p in pubs]
        else:
            profiles = [qos_to_dict(self._subs[topic][0].qos_profile)]
        self.writer.add_topic(topic, msgtype, profiles)

    def _on_flush(self):
        if self.failed is not None or self.writer.closed:
            return
        try:
            self.writer.flush()
        except BagSpaceError as exc:
            self._fail(exc)

    def _fail(self, exc):
        self.failed = exc
        self.get_logger().error(f"{exc}")
        if _standalone[0]:   # stand-alone process: stop spinning, main() exits non-zero
            rclpy.try_shutdown(context=self.context)

    # -- public
    def counts(self) -> dict[str, int]:
        return dict(self._counts)

    def dropped(self) -> dict[str, int]:
        """Re-delivered copies dropped per topic (custom_data ``dedup.<topic>``)."""
        return dict(self._dropped)

    def _store_dedup_counts(self):
        for topic, n in sorted(self._dropped.items()):
            self.writer.set_custom_data(f"dedup.{topic}", n)
        if self._dropped:
            self.get_logger().info("dropped re-delivered copies: " + ", ".join(
                f"{t} {n}" for t, n in sorted(self._dropped.items())))

    def close(self):
        """Finish the bag (idempotent)."""
        if not self.writer.closed:
            self._store_dedup_counts()
            try:
                self.writer.close()
            except BagSpaceError as exc:
                self.failed = exc
                self.get_logger().error(str(exc))
                return
            self.get_logger().info(f"bag closed: {self.bag_path} "
                                   f"({sum(self._counts.values())} messages, {len(self._counts)} topics)")

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def make_recorder_node(**kwargs) -> RecorderNode:
    """Build the recorder node (kwargs as for rclpy Node: cli_args, parameter_overrides, ...)."""
    return RecorderNode(**kwargs)



def _close(node) -> int | None:
    """Close the bag whatever happened; the exit status if that or the recording failed."""
    status = None
    try:
        node.close()
    except Exception as exc:   # never leave without trying to keep the bag
        print(f"[ERROR] recorder: closing the bag failed: {exc}", file=sys.stderr)
        status = 1
    if node.failed is not None:
        print(f"[FATAL] recorder: {node.failed}", file=sys.stderr)
        status = EXIT_NO_SPACE
    return status


def main(args=None):
    """Entry point of `ros2 run sls_uq_monitor recorder`."""
    _standalone[0] = True
    # drain: a recorder that lags the graph when it is stopped still writes what it was sent
    raise SystemExit(run_node(RecorderNode, args, on_exit=_close, name="recorder",
                              params=shared_params() + recorder_param_list(),
                              drain=lambda node: sum(node.counts().values()) + sum(node.dropped().values())))


if __name__ == "__main__":
    main()
