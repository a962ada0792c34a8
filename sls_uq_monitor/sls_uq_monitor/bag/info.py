"""`sls-uq bag info`: a bag's summary (topics, counts, QoS, duration, stored scenario, problems)."""
from __future__ import annotations

from .reader import check_bag, open_bag, scan_topics


def info(bag) -> dict:
    """Summary of a bag (JSON-serialisable): topics (type, count, QoS), message count, start, end and
    duration (log time), stored scenario and provenance, completeness and problems, and ``integrity``:
    every chunk read and checked (:mod:`.integrity`), the damaged ones with time range and the
    messages lost per topic. Works on a damaged bag (what is readable is counted)."""
    bag = open_bag(bag, recover=True)
    integ = check_bag(bag)
    start = end = None
    if bag.metadata is not None and bag.complete:
        topics = bag.topics()
        start = int(bag.metadata["starting_time"]["nanoseconds_since_epoch"])
        end = start + int(bag.metadata["duration"]["nanoseconds"])
        if not topics or sum(t.count for t in topics) == 0:
            start = end = None
    else:
        topics, start, end = scan_topics(bag)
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
        "integrity": integ.as_dict(),
    }
