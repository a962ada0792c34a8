"""`sls-uq bag info BAG [--json]` and `sls-uq bag repair BAG`: inspect or repair a recorded bag.

Exit status: 0 ok; 1 the bag cannot be read (the message names the file and the problem);
`info` returns 4 for a damaged bag: truncated or killed recording, a damaged chunk (CRC, compression,
framing or message index wrong: its messages are lost), a damaged summary or data section (it still
reports what is readable, and for each damaged chunk its time range and the messages lost per topic).
`repair` returns 0 when the bag is (now) proper; what was lost is printed.
"""
from __future__ import annotations

import argparse
import json
import sys


def configure_parser(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bag_command", metavar="ACTION", required=True)
    p = sub.add_parser("info", help="topics, types, message counts, duration and the stored scenario",
                       description="Show a bag's topics (type, count, QoS), message count, start/end/duration "
                       "(log time), the stored scenario and software provenance, and check every chunk (CRC when "
                       "stored, decompression, framing, message and chunk indexes vs the summary). A damaged "
                       "bag (no metadata.yaml, truncated .mcap, damaged chunk or summary) is reported with what is "
                       "readable, each damaged chunk's time range and messages lost, and exit status 4.")
    p.add_argument("bag", help="bag folder (or its .mcap file)")
    p.add_argument("--json", action="store_true", help="machine-readable output (one JSON object)")
    p.add_argument("--scenario", action="store_true", help="also print the stored scenario YAML")
    r = sub.add_parser("repair", help="rebuild metadata.yaml and a clean .mcap from what is readable",
                       description="Make a damaged bag (recorder killed: no metadata.yaml, .mcap without "
                       "summary/footer, a truncated .mcap, damaged chunks or summary) a proper bag with every "
                       "intact chunk's messages, and print what was lost (chunks, time ranges, messages per "
                       "topic). The old .mcap is kept as <name>.mcap.damaged.")
    r.add_argument("bag", help="bag folder (or its .mcap file)")
    r.add_argument("--json", action="store_true", help="machine-readable output")
    r.add_argument("--no-backup", action="store_true", help="delete the damaged .mcap instead of keeping it")


def _fmt_time(ns):
    import datetime
    if ns is None:
        return "-"
    return datetime.datetime.fromtimestamp(ns * 1e-9, tz=datetime.timezone.utc).isoformat(timespec="milliseconds")


def main(args) -> int:
    import warnings

    from .bag import BagError, info, repair
    warnings.simplefilter("ignore", UserWarning)   # damage is reported in the output instead
    try:
        if args.bag_command == "info":
            data = info(args.bag)
            if args.json:
                out = dict(data)
                if not args.scenario:
                    out["scenario_yaml"] = data["scenario_yaml"]   # JSON always carries it
                print(json.dumps(out, indent=2))
            else:
                print(f"Bag:            {data['path']}  ({data['storage_file']})")
                print(f"Complete:       {'yes' if data['complete'] else 'NO'}")
                for p in data["problems"]:
                    print(f"  problem: {p}")
                integ = data["integrity"]
                total = integ["chunks_total"]
                crcs = (f"chunk CRCs checked: {integ['chunk_crcs']}" if integ["chunk_crcs"] else
                        "no chunk CRCs stored (written before CRCs or by another writer): structure checked")
                print(f"Chunks:         {integ['chunks_read']} intact"
                      + (f" of {total}" if total is not None else "") + f"; {crcs}")
                if integ["lost"]:
                    print("Lost:           " + ", ".join(f"{t} {n}" for t, n in sorted(integ["lost"].items())))
                print(f"Messages:       {data['message_count']}")
                print(f"Start / end:    {_fmt_time(data['start_ns'])} / {_fmt_time(data['end_ns'])}")
                print(f"Duration:       {data['duration_s']:.3f} s")
                print(f"Scenario:       {data['scenario'] or '-'}")
                print(f"Software:       {data['software_version'] or '-'} (git {data['git_commit'] or '-'})")
                print("Topics:")
                width = max((len(t["name"]) for t in data["topics"]), default=10)
                for t in data["topics"]:
                    q = t["qos"][0] if t["qos"] else {}
                    print(f"  {t['name']:<{width}}  {t['type']:<38} {t['count']:>8}  "
                          f"{q.get('reliability', '-')}/{q.get('durability', '-')}")
                if args.scenario and data["scenario_yaml"]:
                    print("Scenario YAML:")
                    print(data["scenario_yaml"])
            return 0 if data["complete"] else 4
        if args.bag_command == "repair":
            result = repair(args.bag, keep_backup=not args.no_backup)
            if args.json:
                print(json.dumps(result, indent=2))
            elif result["repaired"]:
                print(f"repaired {args.bag}: {result['messages']} messages on {result['topics']} topics kept")
                for p in result["problems"]:
                    print(f"  was: {p}")
                if result["damaged_chunks"]:
                    print(f"lost {len(result['damaged_chunks'])} damaged chunk(s):")
                    for d in result["damaged_chunks"]:
                        print(f"  {d['description']}")
                print("lost messages: " + (", ".join(f"{t} {n}" for t, n in sorted(result["lost"].items()))
                                           if result["lost"] else "none known" if result["damaged_chunks"] or
                                           any("truncated" in p or "missing" in p for p in result["problems"])
                                           else "none"))
            else:
                print(f"{args.bag} is complete: nothing to repair ({result['messages']} messages)")
            return 0
    except BagError as exc:
        print(f"sls-uq bag {args.bag_command}: {exc}", file=sys.stderr)
        return 1
    return 2
