"""A run's provenance: the bag's ``custom_data`` (scenario YAML, software version, git commit, ...)
and its copy inside the .mcap, an MCAP Metadata record named ``sls_uq`` written right after the
file header, so it survives a kill that leaves no metadata.yaml."""
from __future__ import annotations

import subprocess
import time
from pathlib import Path

import yaml

BAG_FORMAT = "1"                 # custom_data['sls_uq_bag_format']
PROVENANCE_RECORD = "sls_uq"     # name of the MCAP Metadata record holding custom_data
_METADATA_OPCODE = 0x0C          # MCAP record type "Metadata"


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
    from .. import __version__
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


def write_record(bio, custom_data: dict) -> None:
    """Write ``custom_data`` (str -> str) to the open .mcap ``bio`` as the ``sls_uq`` Metadata record."""
    from io import BytesIO

    from rosbags.rosbag2.storage_mcap import write_record as write_mcap_record
    from rosbags.rosbag2.storage_mcap import write_string, write_uint32
    rec = BytesIO()
    write_string(rec, PROVENANCE_RECORD)
    sub = BytesIO()
    for k, v in custom_data.items():
        write_string(sub, k)
        write_string(sub, v)
    write_uint32(rec, sub.tell())
    rec.write(sub.getbuffer())
    write_mcap_record(bio, _METADATA_OPCODE, rec)


def read_record(mcap: Path) -> dict:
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
