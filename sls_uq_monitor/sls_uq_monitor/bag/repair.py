"""`sls-uq bag repair`: rebuild a damaged bag (recorder killed, truncated or corrupt .mcap) from
what is readable."""
from __future__ import annotations

import os
import shutil

import yaml

from .reader import channel_qos, ensure_type, open_bag, records, typestore
from .writer import RESERVE_NAME, BagWriter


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

