"""Bags on disk: rosbag2 bags with MCAP storage, pure Python (no rclpy). Written with `rosbags`,
readable by `ros2 bag info/play`, rosbags' Reader, `mcap` + `mcap_ros2` and rclpy.

errors (BagError and kin), writer (BagWriter, write_bag), reader (open_bag, iter_raw,
read_messages, deserialize, check_bag, require_intact), integrity (chunk CRCs, indexes, summary:
what is checked on read), provenance (custom_data and its copy in the .mcap), info, repair,
run (open_run: a recorded run joined by control tick).
"""
from .errors import BagDamagedError, BagError, BagSpaceError
from .info import info
from .integrity import ChunkDamage, Integrity
from .provenance import BAG_FORMAT, PROVENANCE_RECORD, git_commit, provenance
from .reader import (Bag, Message, RawMessage, TopicInfo, check_bag, deserialize, iter_raw, open_bag, read_messages,
                     require_intact, typestore)
from .repair import repair
from .run import RecordedRun, RunError, TopicCount, open_run
from .writer import DEFAULT_CHUNK_SIZE, RESERVE_BYTES, RESERVE_NAME, BagWriter, qos_from_dict, qos_to_dict, write_bag

__all__ = ["BAG_FORMAT", "DEFAULT_CHUNK_SIZE", "PROVENANCE_RECORD", "RESERVE_BYTES", "RESERVE_NAME", "Bag",
           "BagDamagedError", "BagError", "BagSpaceError", "BagWriter", "ChunkDamage", "Integrity", "Message",
           "RawMessage", "RecordedRun", "RunError", "TopicCount", "TopicInfo", "check_bag", "deserialize",
           "git_commit", "info", "iter_raw", "open_bag", "open_run", "provenance", "qos_from_dict", "qos_to_dict",
           "read_messages", "repair", "require_intact", "typestore", "write_bag"]
