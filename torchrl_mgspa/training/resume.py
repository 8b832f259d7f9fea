"""Trimming a run's MCAP log back to a checkpoint, so a resumed run logs every episode exactly once.

A run killed after its last checkpoint has already logged (and flushed) the episodes it played since.
The resumed run plays them again from the checkpoint, so before it writes, the segment that was open
at the checkpoint is rewritten with only the messages it held then (the checkpoint stores the count
per topic), and segments started after it are removed: they hold nothing from before the checkpoint.

mcap has no truncate-in-place, so the segment is copied record by record into a temporary file that
then replaces it atomically (a crash here leaves the untrimmed segment, never a broken one).
"""

from __future__ import annotations

import os
import re
import struct
import tempfile
from pathlib import Path

import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

__all__ = ["trim_log_to"]

_SEGMENT = re.compile(r"^log(?:-(\d+))?\.mcap$")


def _segment_index(path: Path) -> int | None:
    m = _SEGMENT.match(path.name)
    if m is None:
        return None
    return int(m.group(1) or 0)


def trim_log_to(path: Path, counts: dict[str, int]) -> None:
    """Keeps the first ``counts[topic]`` messages of each topic in segment ``path``; drops later segments.

    Metadata records (config, versions) are kept; the end-status metadata of a closed file is not,
    since the run goes on.
    """
    path = Path(path)
    index = _segment_index(path)
    if index is None:
        raise ValueError(f"{path} is not a run log segment (log.mcap or log-NNN.mcap)")
    later = [o for o in path.parent.glob("log*.mcap") if (_segment_index(o) or 0) > index]
    if not path.exists():
        if any(counts.values()):
            raise ValueError(f"log segment {path} that the checkpoint continues is missing; refused (the "
                             "resumed log would lack the episodes it held)")
        for other in later:
            other.unlink()
        return
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as out, open(path, "rb") as src:
            writer = Writer(out, compression=CompressionType.ZSTD)
            writer.start(profile="", library="torchrl_mgspa")
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            topics: dict[int, str] = {}
            kept: dict[str, int] = {}
            try:
                for rec in StreamReader(src).records:
                    if isinstance(rec, Schema) and rec.id not in schema_ids:
                        schema_ids[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
                    elif isinstance(rec, Channel) and rec.id not in channel_ids:
                        channel_ids[rec.id] = writer.register_channel(
                            rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0), rec.metadata)
                        topics[rec.id] = rec.topic
                    elif isinstance(rec, Message):
                        topic = topics.get(rec.channel_id)
                        if topic is None or kept.get(topic, 0) >= counts.get(topic, 0):
                            continue
                        kept[topic] = kept.get(topic, 0) + 1
                        writer.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data,
                                           rec.publish_time, rec.sequence)
                    elif isinstance(rec, Metadata) and rec.name != "run_end":
                        writer.add_metadata(rec.name, dict(rec.metadata))
            except (McapError, EOFError, struct.error, ValueError, zstandard.ZstdError):
                # A killed run's segment ends anywhere (mid-record, mid-chunk, mid-compressed frame):
                # everything complete before the cut was read, which is all the checkpoint needs.
                pass
            missing = {t: (n, kept.get(t, 0)) for t, n in counts.items() if kept.get(t, 0) < n}
            if missing:
                raise ValueError(f"log segment {path} holds fewer messages than its checkpoint recorded: {missing}")
            writer.finish()
        os.replace(tmp, path)
        for other in later:  # removed only once the trimmed segment is in place
            other.unlink()
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
