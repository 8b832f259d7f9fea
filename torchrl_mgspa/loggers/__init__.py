"""MCAP logging: :class:`MCAPLogger` (a torchrl ``Logger``), the channel schemas, record builders,
trajectory decoding for Foxglove, and :func:`read_mcap` (behind ``mgspa inspect``). See docs/logging.md."""

from torchrl_mgspa.loggers.factory import LOGGER_TYPES, get_logger
from torchrl_mgspa.loggers.mcap_logger import EPISODE_TOPICS, MCAPLogger, collect_versions
from torchrl_mgspa.loggers.reader import NotMCAPError, RunLog, SegmentInfo, read_mcap
from torchrl_mgspa.loggers.records import episode_record, episode_record_from_tensordict, update_record
from torchrl_mgspa.loggers.schemas import SCHEMA_REGISTRY, TOPIC_SCHEMAS, schema_for_topic, validate_record
from torchrl_mgspa.loggers.trajectory import (
    SUPPORTED_SCENARIOS,
    decode_positions,
    scene_update,
    trajectory_record,
    trajectory_record_from_tensordict,
)

__all__ = [
    "MCAPLogger",
    "get_logger",
    "LOGGER_TYPES",
    "EPISODE_TOPICS",
    "collect_versions",
    "read_mcap",
    "RunLog",
    "SegmentInfo",
    "NotMCAPError",
    "episode_record",
    "episode_record_from_tensordict",
    "update_record",
    "SCHEMA_REGISTRY",
    "TOPIC_SCHEMAS",
    "schema_for_topic",
    "validate_record",
    "SUPPORTED_SCENARIOS",
    "decode_positions",
    "trajectory_record",
    "trajectory_record_from_tensordict",
    "scene_update",
]
