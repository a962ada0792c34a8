"""`sls-uq bag repair`: rebuild a damaged bag (recorder killed, truncated or corrupt .mcap, damaged
chunks, damaged summary) from every intact chunk, and say what was lost."""
from __future__ import annotations

import os
import shutil

import yaml

from .reader import channel_qos, check_bag, ensure_type, open_bag, records, typestore
from .writer import RESERVE_NAME, BagWriter


def repair(bag, *, keep_backup: bool = True) -> dict:
    """Make ``bag`` a proper bag from every intact chunk (each checked, see :mod:`.integrity`): a
    clean .mcap (chunk, data and summary CRCs, summary, footer) and metadata.yaml with the stored
    provenance. The old .mcap is kept as ``<name>.mcap.damaged`` (unless keep_backup=False). An
    intact bag is left alone. Returns {'repaired', 'messages', 'topics', 'problems', 'lost' (topic ->
    messages lost, where the summary or the chunks' indexes give them), 'damaged_chunks' (each with
    its byte and time range and what it held)}."""
    bag = open_bag(bag, recover=True, check_version=False)
    integ = check_bag(bag)
    lost = {"lost": integ.lost, "damaged_chunks": [d.as_dict() for d in integ.damage]}
    if bag.complete:
        return {"repaired": False, "messages": sum(t.count for t in bag.topics()), "topics": len(bag.topics()),
                "problems": [], **lost}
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
        for schema, ch, rec in records(bag, recover=True):
            if ch.topic not in seen:
                qos = channel_qos(ch)
                msgtype = schema.name if schema else ""
                store = typestore()
                try:
                    ensure_type(store, bag, msgtype)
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
        if integ.lost:
            meta["rosbag2_bagfile_information"]["custom_data"]["repair_lost"] = ", ".join(
                f"{t} {k}" for t, k in sorted(integ.lost.items()))
        mtmp = bag.path / "metadata.yaml.tmp"
        mtmp.write_text(yaml.safe_dump(meta, sort_keys=False))
        os.replace(mtmp, bag.path / "metadata.yaml")
        try:
            (bag.path / RESERVE_NAME).unlink()
        except FileNotFoundError:
            pass
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {"repaired": True, "messages": n, "topics": len(seen), "problems": problems, **lost}

