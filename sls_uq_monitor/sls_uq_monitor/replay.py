"""`replay`: play a recorded bag back into a live graph on its recorded clock.

``ros2 run sls_uq_monitor replay BAG [options]`` or ``sls-uq replay BAG [options]``.

Timed playback (default): messages are published as raw CDR bytes in log-time order, message i at
``start + (log_time_i - log_time_first - start_offset) / rate`` wall seconds, including the bag's
``/clock`` (sim time; give consumers ``use_sim_time:=true``) unless it is excluded. Publishers use
the recorded publishers' QoS (reliability, durability) with a deep queue.

Lockstep playback (``--lockstep``): re-runs a node on recorded inputs deterministically. After
each message of the trigger topic (``--trigger``, default ``/sls/camera/image``) the player waits
until the live graph answers on ``--answer`` (default ``/sls/laser/power``) with the same header
stamp, then goes on; timing and ``--rate`` are ignored. If no answer comes within
``--answer-timeout`` wall seconds the trigger is published again (as the plant does), at most
``--max-resends`` times. The answer topic's recorded messages are not played (the live node
produces them). Feeding the recorded camera frames to a fresh ``pid_controller`` this way
reproduces the recorded ``/sls/laser/power`` floats exactly::

    ros2 run sls_pid_controller pid_controller --ros-args --params-file paper_gaussian.yaml
    ros2 run sls_uq_monitor replay bags/run1 --lockstep --topics /clock /sls/camera/image

Before publishing, the player waits for the ``--wait-for TOPIC:COUNT`` conditions (subscriptions
on the played, remapped topic; in lockstep by default: trigger:1), then ``--delay`` seconds so that
DDS endpoints match.
"""
from __future__ import annotations

import argparse
import sys
import time

from sls_graph.stamps import stamp_to_ns
from sls_graph.topics import IMAGE_TOPIC, POWER_TOPIC, TOPICS, message_class, parse_topic_counts

DEFAULT_TRIGGER = IMAGE_TOPIC
DEFAULT_ANSWER = POWER_TOPIC


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.description = (__doc__ or "").split("\n\n")[0] + (
        " Timed playback by default; --lockstep re-runs a node on recorded inputs deterministically.")
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = "\n\n".join((__doc__ or "").split("\n\n")[2:])
    parser.add_argument("bag", help="bag folder (rosbag2 with MCAP storage); every chunk is checked before "
                        "playing and a damaged bag is refused (exit 1, naming the damaged chunks, their time range "
                        "and the messages lost); --recover plays its intact chunks")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="playback speed factor on the recorded log time (2 = twice as fast); "
                        "0 = as fast as possible (default 1)")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC", default=None,
                        help="play only these topics (names, '*' within a level, '**' any depth); default: all")
    parser.add_argument("--exclude", nargs="+", metavar="TOPIC", default=[],
                        help="do not play these topics (same patterns), e.g. --exclude /clock")
    parser.add_argument("--remap", action="append", default=[], metavar="OLD:=NEW",
                        help="publish topic OLD as NEW (repeatable)")
    parser.add_argument("--start-offset", type=float, default=0.0, metavar="S",
                        help="skip the first S seconds of the bag (log time)")
    parser.add_argument("--loop", action="store_true", help="start again from the beginning at the end")
    parser.add_argument("--lockstep", action="store_true",
                        help="after each --trigger message wait for the live --answer with the same header "
                        "stamp (ignores --rate); messages are played in sim-time order (header stamp, /clock "
                        "time), not in logged order; the recorded --answer messages are not played")
    parser.add_argument("--trigger", default=DEFAULT_TRIGGER, help=f"lockstep trigger topic (default {DEFAULT_TRIGGER})")
    parser.add_argument("--answer", default=DEFAULT_ANSWER, help=f"lockstep answer topic (default {DEFAULT_ANSWER})")
    parser.add_argument("--answer-timeout", type=float, default=1.0, metavar="S",
                        help="lockstep: wall seconds without an answer before the trigger is published again "
                        "(default 1)")
    parser.add_argument("--max-resends", type=int, default=30,
                        help="lockstep: give up (exit 1) after this many re-sends of one trigger (default 30)")
    parser.add_argument("--wait-for", action="append", default=[], metavar="TOPIC:COUNT",
                        help="before publishing, wait until TOPIC has COUNT subscriptions (repeatable; "
                        "lockstep default: TRIGGER:1)")
    parser.add_argument("--wait-timeout", type=float, default=60.0, metavar="S",
                        help="give up (exit 1) if the --wait-for conditions do not hold within S seconds")
    parser.add_argument("--delay", type=float, default=0.3, metavar="S",
                        help="wall seconds to wait after the conditions hold (default 0.3)")
    parser.add_argument("--recover", action="store_true",
                        help="play a damaged bag: every intact chunk (a damaged chunk is skipped with a warning; "
                        "a truncated bag up to its last complete chunk)")
    parser.add_argument("--quiet", action="store_true", help="no progress output")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="replay")
    configure_parser(parser)
    return parser.parse_args(argv)


def _remaps(items) -> dict:
    out = {}
    for item in items:
        old, sep, new = item.partition(":=")
        if not sep or not old.startswith("/") or not new.startswith("/"):
            raise ValueError(f"--remap {item!r} must look like /old:=/new")
        out[old] = new
    return out


def _stamp_ns(data: bytes, msgtype: str, store) -> int | None:
    from .bag import deserialize
    msg = deserialize(data, msgtype, store)
    header = getattr(msg, "header", None)
    if header is None:
        return None
    return stamp_to_ns(header.stamp)


def _sim_time_ns(data: bytes, msgtype: str, store) -> int | None:
    """The sim time a message belongs to: its header stamp, or a /clock message's time."""
    if msgtype == "rosgraph_msgs/msg/Clock":
        from .bag import deserialize
        return stamp_to_ns(deserialize(data, msgtype, store).clock)
    return _stamp_ns(data, msgtype, store)


def _in_sim_time_order(messages, store) -> list:
    """The messages ordered by sim time (stable: same-time messages keep their logged order; one
    without a stamp stays behind the message logged before it). A recorder whose subscription
    matched a transient-local publisher late logs that publisher's history after newer messages
    of other topics; lockstep replay must still send tick k's frame after tick k-1's."""
    keyed, last = [], -1
    for m in messages:
        t = _sim_time_ns(m.data, m.msgtype, store)
        last = last if t is None else t
        keyed.append((last, m))
    keyed.sort(key=lambda km: km[0])
    return [m for _, m in keyed]


def _qos_for(profiles: list):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    rel = ReliabilityPolicy.RELIABLE
    dur = DurabilityPolicy.VOLATILE
    if profiles:
        if any(str(p.get("reliability", "")).lower() == "best_effort" for p in profiles):
            rel = ReliabilityPolicy.BEST_EFFORT
        if all(str(p.get("durability", "")).lower() == "transient_local" for p in profiles):
            dur = DurabilityPolicy.TRANSIENT_LOCAL
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=rel, durability=dur)


class ReplayError(RuntimeError):
    pass


def play(options: argparse.Namespace, *, executor=None, node=None, log=print) -> dict:
    """Play the bag per ``options`` (see :func:`configure_parser`). rclpy must be initialised.

    ``executor``: spin these other nodes too while playing (in-process graphs, tests). Returns
    {'published': {topic: n}, 'answers': n, 'resends': n, 'loops': n}."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from .bag import check_bag, iter_raw, open_bag, require_intact, typestore
    from .bag.reader import damage_error
    from .recorder import topic_matcher

    if options.rate < 0:
        raise ValueError("--rate must be >= 0")
    remap = _remaps(options.remap)
    bag = open_bag(options.bag, recover=options.recover)
    if not options.recover:
        require_intact(bag)   # refuse a damaged bag before anything is published
    else:
        integ = check_bag(bag)
        if integ.damage:
            log(f"[WARN] replay --recover: {damage_error(bag, integ.damage, lost=integ.lost or None)}; "
                "playing every intact chunk")
    topics = {t.name: t for t in bag.topics()}
    select = topic_matcher(options.topics) if options.topics else (lambda _t: True)
    exclude = topic_matcher(options.exclude) if options.exclude else (lambda _t: False)
    played = [t for t in topics if select(t) and not exclude(t)
              and not (options.lockstep and t == options.answer)]
    if not played:
        raise ReplayError(f"{bag.path}: no recorded topic selected (bag has {sorted(topics)})")
    if options.lockstep and options.trigger not in played:
        raise ReplayError(f"--lockstep: trigger topic {options.trigger} is not played from {bag.path}")

    own_node = node is None
    node = node or Node("replay")
    ex = executor or SingleThreadedExecutor()
    ex.add_node(node)
    store = typestore()
    pubs = {}
    for t in played:
        info = topics[t]
        try:
            cls = message_class(info.msgtype)
        except (ImportError, AttributeError, ValueError):
            log(f"[WARN] not playing {t}: message type {info.msgtype} is not available")
            continue
        pubs[t] = node.create_publisher(cls, remap.get(t, t), _qos_for(info.offered_qos_profiles))

    answers = {}
    if options.lockstep:
        answer_type = topics[options.answer].msgtype if options.answer in topics else \
            (TOPICS[options.answer].msgtype if options.answer in TOPICS else "")
        if not answer_type:
            raise ReplayError(f"--lockstep: type of answer topic {options.answer} unknown (not in the bag)")
        from sls_graph.qos import command_qos

        def on_answer(data, _type=answer_type):
            s = _stamp_ns(data, _type, store)
            if s is not None:
                answers[s] = answers.get(s, 0) + 1
        node.create_subscription(message_class(answer_type), options.answer, on_answer, command_qos(), raw=True)

    stats = {"published": {}, "answers": 0, "resends": 0, "loops": 0}
    try:
        conditions = parse_topic_counts(options.wait_for, "--wait-for", "/topic:count")
        if options.lockstep and not options.wait_for:
            conditions = [(remap.get(options.trigger, options.trigger), 1)]
        deadline = time.monotonic() + options.wait_timeout
        while not all(node.count_subscribers(t) >= c for t, c in conditions):
            if time.monotonic() > deadline:
                raise ReplayError(f"subscribers did not appear within {options.wait_timeout} s: "
                                  + ", ".join(f"{t} has {node.count_subscribers(t)}/{c}" for t, c in conditions))
            ex.spin_once(timeout_sec=0.05)
        _spin_for(ex, options.delay)

        while True:
            first = None
            wall0 = time.monotonic()
            messages = iter_raw(bag, list(pubs), recover=options.recover or None)
            if options.lockstep:
                messages = _in_sim_time_order(messages, store)
            for m in messages:
                if first is None:
                    first = m.log_time_ns
                rel = (m.log_time_ns - first) * 1e-9 - options.start_offset
                if rel < 0:
                    continue
                if not options.lockstep and options.rate > 0:
                    due = wall0 + rel / options.rate
                    while True:
                        left = due - time.monotonic()
                        if left <= 0:
                            break
                        ex.spin_once(timeout_sec=min(left, 0.05))
                pubs[m.topic].publish(m.data)
                stats["published"][m.topic] = stats["published"].get(m.topic, 0) + 1
                if options.lockstep and m.topic == options.trigger:
                    stamp = _stamp_ns(m.data, m.msgtype, store)
                    if stamp is None:
                        raise ReplayError(f"--lockstep: trigger {options.trigger} messages have no header stamp")
                    _await_answer(ex, pubs[m.topic], m.data, stamp, answers, options, stats)
                else:
                    ex.spin_once(timeout_sec=0)
            stats["loops"] += 1
            if not options.loop:
                break
        _spin_for(ex, 0.05)
    finally:
        ex.remove_node(node)
        if own_node:
            node.destroy_node()
    stats["answers"] = sum(answers.values())
    if not options.quiet:
        log(f"replay: {sum(stats['published'].values())} messages from {bag.path} "
            f"({', '.join(f'{t} {n}' for t, n in stats['published'].items())})"
            + (f"; {stats['answers']} answers, {stats['resends']} re-sends" if options.lockstep else ""))
    return stats


def _spin_for(ex, seconds: float):
    end = time.monotonic() + seconds
    while True:
        left = end - time.monotonic()
        if left <= 0:
            return
        ex.spin_once(timeout_sec=min(left, 0.05))


def _await_answer(ex, pub, data, stamp, answers, options, stats):
    resends = 0
    sent_at = time.monotonic()
    while stamp not in answers:
        ex.spin_once(timeout_sec=0.05)
        if stamp in answers:
            break
        if time.monotonic() - sent_at > options.answer_timeout:
            if resends >= options.max_resends:
                raise ReplayError(f"--lockstep: no answer on {options.answer} for the trigger stamped "
                                  f"{stamp} ns after {resends} re-sends")
            resends += 1
            stats["resends"] += 1
            pub.publish(data)
            sent_at = time.monotonic()


def main(args=None) -> int:
    """`sls-uq replay` (args = parsed Namespace) or `ros2 run sls_uq_monitor replay` (argv)."""
    import rclpy
    from rclpy.utilities import remove_ros_args

    from sls_graph.node import run_guarded

    from .bag import BagError

    standalone = not isinstance(args, argparse.Namespace)
    argv = sys.argv if args is None else (args if standalone else None)
    if standalone:
        options = parse_args(remove_ros_args(list(argv))[1:] if args is None else remove_ros_args(list(argv)))
        ros_argv = list(argv) if args is None else ["replay", *argv]
    else:
        options = args
        ros_argv = None
    rclpy.init(args=ros_argv)
    status = run_guarded(lambda: play(options), ((BagError, ReplayError, ValueError), 1, "[ERROR] replay:"))
    if standalone and args is None:
        raise SystemExit(status)
    return status


if __name__ == "__main__":
    main()
