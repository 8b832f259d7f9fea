"""MCAP logging: :class:`MCAPLogger` (a torchrl ``Logger``), the channel schemas, record builders,
trajectory decoding for Foxglove, and :func:`read_mcap` (behind ``mgspa inspect``). See docs/logging.md.

Names are imported lazily (PEP 562) so that reading a log (``mgspa inspect``) does not import torch
and torchrl, which cost seconds on a small CPU machine.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "MCAPLogger": "mcap_logger",
    "EPISODE_TOPICS": "mcap_logger",
    "collect_versions": "mcap_logger",
    "get_logger": "factory",
    "LOGGER_TYPES": "factory",
    "read_mcap": "reader",
    "RunLog": "reader",
    "SegmentInfo": "reader",
    "NotMCAPError": "reader",
    "find_segments": "reader",
    "episode_record": "records",
    "episode_record_from_tensordict": "records",
    "episode_records_from_tensordict": "records",
    "update_record": "records",
    "SCHEMA_REGISTRY": "schemas",
    "TOPIC_SCHEMAS": "schemas",
    "schema_for_topic": "schemas",
    "permissive_schema": "schemas",
    "validate_record": "schemas",
    "specialise_schema": "schemas",
    "SUPPORTED_SCENARIOS": "trajectory",
    "decode_positions": "trajectory",
    "trajectory_record": "trajectory",
    "trajectory_record_from_tensordict": "trajectory",
    "scene_update": "trajectory",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'torchrl_mgspa.loggers' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"torchrl_mgspa.loggers.{mod}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)


if TYPE_CHECKING:  # for type checkers and IDEs
    from torchrl_mgspa.loggers.factory import LOGGER_TYPES, get_logger
    from torchrl_mgspa.loggers.mcap_logger import EPISODE_TOPICS, MCAPLogger, collect_versions
    from torchrl_mgspa.loggers.reader import NotMCAPError, RunLog, SegmentInfo, find_segments, read_mcap
    from torchrl_mgspa.loggers.records import (episode_record, episode_record_from_tensordict,
                                               episode_records_from_tensordict, update_record)
    from torchrl_mgspa.loggers.schemas import (
        SCHEMA_REGISTRY,
        TOPIC_SCHEMAS,
        permissive_schema,
        schema_for_topic,
        specialise_schema,
        validate_record,
    )
    from torchrl_mgspa.loggers.trajectory import (
        SUPPORTED_SCENARIOS,
        decode_positions,
        scene_update,
        trajectory_record,
        trajectory_record_from_tensordict,
    )
