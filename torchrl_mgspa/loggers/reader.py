"""Read MCAP logs back, clean or truncated, one file or a run directory of segments.

One sequential pass with ``mcap``'s ``StreamReader`` (chunks emitted whole and broken up here, with
CRCs checked) serves both cases: a cleanly finished file ends with its footer, a file cut short by a
crash ends with a truncated record, which is where reading stops. Everything before it (every chunk
closed by a flush) is recovered. For a clean file the summary's statistics are checked against what
was read (``SegmentInfo.summary_consistent``).
"""

from __future__ import annotations

import json
import os
import re
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["read_mcap", "RunLog", "SegmentInfo", "NotMCAPError", "find_segments"]

_MAGIC = b"\x89MCAP0\r\n"


class NotMCAPError(ValueError):
    """The file is not an MCAP file (bad magic, or too short to hold a header)."""


@dataclass
class SegmentInfo:
    """What was read from one MCAP file."""

    path: str
    clean_close: bool
    bytes_total: int
    bytes_read: int
    messages: int
    error: str | None = None
    summary_consistent: bool | None = None
    first_log_time: int | None = None
    last_log_time: int | None = None
    segment_index: int | None = None


@dataclass
class RunLog:
    """A run: the messages of one or more MCAP segments, in order.

    Attributes:
        segments: per-file read report, in run order.
        messages: topic -> list of ``(log_time_ns, record)`` in log-time order.
        metadata: metadata name -> list of dicts (one per segment that wrote it), in order.
        schemas: topic -> the JSON schema registered for it.
    """

    segments: list[SegmentInfo] = field(default_factory=list)
    messages: dict[str, list[tuple[int, Any]]] = field(default_factory=dict)
    metadata: dict[str, list[dict[str, str]]] = field(default_factory=dict)
    schemas: dict[str, dict[str, Any]] = field(default_factory=dict)
    undecodable: int = 0

    @property
    def clean_close(self) -> bool:
        """True if every segment ended with its footer."""
        return bool(self.segments) and all(s.clean_close for s in self.segments)

    @property
    def channels(self) -> dict[str, int]:
        """topic -> number of messages read."""
        return {t: len(m) for t, m in sorted(self.messages.items())}

    def records(self, topic: str) -> list[Any]:
        """The decoded records of ``topic`` in order (empty if none)."""
        return [r for _, r in self.messages.get(topic, [])]

    def log_times(self, topic: str) -> list[int]:
        return [t for t, _ in self.messages.get(topic, [])]

    @property
    def episodes(self) -> list[dict[str, Any]]:
        """``/train/episode`` records."""
        return self.records("/train/episode")

    def _json_meta(self, name: str) -> Any:
        entries = self.metadata.get(name)
        if not entries:
            return None
        data = entries[-1]
        return json.loads(data["json"]) if "json" in data else dict(data)

    @property
    def config(self) -> dict[str, Any] | None:
        """The run config (metadata ``"config"``, else ``"hparams"``) of the LAST segment that wrote one."""
        cfg = self._json_meta("config")
        return cfg if cfg is not None else self._json_meta("hparams")

    @property
    def versions(self) -> dict[str, str] | None:
        e = self.metadata.get("versions")
        return dict(e[-1]) if e else None

    @property
    def end_status(self) -> str | None:
        """``run_end`` status of the last segment (``"finished"``, ``"signal SIGTERM"``, ...), None if it crashed."""
        if not self.segments or not self.segments[-1].clean_close:
            return None
        e = self.metadata.get("run_end")
        return e[-1].get("status") if e else None

    @property
    def duration_s(self) -> float:
        times = [t for s in self.segments for t in (s.first_log_time, s.last_log_time) if t is not None]
        return (max(times) - min(times)) / 1e9 if times else 0.0

    @property
    def bytes_total(self) -> int:
        return sum(s.bytes_total for s in self.segments)

    @property
    def bytes_read(self) -> int:
        return sum(s.bytes_read for s in self.segments)

    @property
    def message_count(self) -> int:
        return sum(len(m) for m in self.messages.values())


def find_segments(run_dir: str | os.PathLike) -> list[Path]:
    """The ``log*.mcap`` files of a run directory (unordered; :func:`read_mcap` orders them)."""
    paths = sorted(Path(run_dir).glob("log*.mcap"))
    if not paths:
        raise ValueError(f"run directory {str(run_dir)!r} has no log*.mcap files")
    return paths


def _read_one(path: Path, run: RunLog, seg_meta: list[tuple[str, dict[str, str]]], *, allow_empty: bool = False
              ) -> tuple[SegmentInfo, list]:
    from mcap.exceptions import EndOfFile, InvalidMagic, McapError
    from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema, Statistics
    from mcap.stream_reader import StreamReader, breakup_chunk

    size = path.stat().st_size
    msgs: list[tuple[int, str, Any]] = []
    info = SegmentInfo(path=str(path), clean_close=False, bytes_total=size, bytes_read=0, messages=0)
    if size == 0 and allow_empty:
        # One segment of several: its process died before writing the header. The others still count.
        info.error = "empty file (the process died before writing the MCAP header)"
        return info, msgs
    with open(path, "rb") as f:
        head = f.read(len(_MAGIC))
        if head != _MAGIC:
            raise NotMCAPError(f"{path} is not an MCAP file (it does not start with the MCAP magic bytes)")
        f.seek(0)
        reader = StreamReader(f, emit_chunks=True, validate_crcs=True)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        stats: Statistics | None = None
        footer_seen = False

        def handle(rec) -> None:
            nonlocal stats
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None:
                    run.undecodable += 1
                    return
                try:
                    value = json.loads(rec.data)
                except ValueError:
                    run.undecodable += 1
                    return
                msgs.append((rec.log_time, ch.topic, value))
                if ch.topic not in run.schemas and ch.schema_id in schemas:
                    try:
                        run.schemas[ch.topic] = json.loads(schemas[ch.schema_id].data)
                    except ValueError:
                        pass
            elif isinstance(rec, Metadata):
                seg_meta.append((rec.name, dict(rec.metadata)))
            elif isinstance(rec, Statistics):
                stats = rec

        it: Iterator = iter(reader.records)
        while True:
            try:
                rec = next(it)
                if isinstance(rec, Chunk):
                    # Break the chunk up here (not inside the reader) so that a damaged last chunk
                    # is rejected as a whole and the bytes before it count as recovered.
                    inner = breakup_chunk(rec, validate_crc=True)
                    for r in inner:
                        handle(r)
                else:
                    handle(rec)
                    if isinstance(rec, Footer):
                        footer_seen = True
                info.bytes_read = f.tell()
            except StopIteration:
                info.clean_close = footer_seen
                info.bytes_read = f.tell()
                break
            except InvalidMagic as err:  # the leading magic was checked above: this is the trailing one
                info.error = f"bad trailing magic: {err}"
                break
            except EndOfFile:
                info.error = "truncated: file ends inside a record" if info.bytes_read < size else "truncated: no footer"
                break
            except (McapError, struct.error, ValueError, EOFError, Exception) as err:  # noqa: BLE001
                # zstandard.ZstdError, CRCValidationError, a short read, ...: the tail is damaged.
                info.error = f"truncated or damaged record at byte {info.bytes_read}: {type(err).__name__}: {err}"
                break
    info.messages = len(msgs)
    if msgs:
        info.first_log_time = min(m[0] for m in msgs)
        info.last_log_time = max(m[0] for m in msgs)
    if info.clean_close and stats is not None:
        info.summary_consistent = stats.message_count == info.messages
    for name, data in seg_meta:
        if name == "run" and "segment" in data:
            try:
                info.segment_index = int(data["segment"])
            except ValueError:
                pass
    return info, msgs


def _name_index(path: str) -> int:
    """Segment index from the file name (log.mcap -> 0, log-003.mcap -> 3), for files without metadata."""
    m = re.match(r"^log(?:-(\d+))?\.mcap$", Path(path).name)
    return int(m.group(1) or 0) if m else 0


def read_mcap(paths: str | os.PathLike | Sequence[str | os.PathLike]) -> RunLog:
    """Read an MCAP file, a run directory (its ``log*.mcap`` segments) or a list of files as ONE run.

    Segments are ordered by the segment index the logger stores in metadata ``"run"`` (else the one in
    the file name, ``log-003.mcap`` -> 3), then by their first log time, then by name. Truncated files are read up to their last complete chunk.

    Raises:
        NotMCAPError: a file is not MCAP (a ``ValueError``, so the CLI prints one line, exit 2).
        ValueError: a path does not exist, or a run directory holds no ``log*.mcap``.
    """
    if isinstance(paths, (str, os.PathLike)):
        p = Path(paths)
        if p.is_dir():
            files = find_segments(p)
        elif p.exists():
            files = [p]
        else:
            raise ValueError(f"no such file or directory: {str(p)!r}")
    else:
        files = []
        for x in paths:
            f = Path(x)
            if f.is_dir():
                files.extend(find_segments(f))
            elif f.is_file():
                files.append(f)
            else:
                raise ValueError(f"no such file or directory: {str(f)!r}")
        if not files:
            raise ValueError("paths is empty; give an MCAP file, a run directory or a list of files")
    run = RunLog()
    parts = []
    for f in files:
        seg_meta: list[tuple[str, dict[str, str]]] = []
        info, msgs = _read_one(f, run, seg_meta, allow_empty=len(files) > 1)
        parts.append((info, msgs, seg_meta))
    parts.sort(key=lambda x: (x[0].segment_index if x[0].segment_index is not None else _name_index(x[0].path),
                              x[0].first_log_time if x[0].first_log_time is not None else 0, x[0].path))
    for info, msgs, seg_meta in parts:
        run.segments.append(info)
        msgs.sort(key=lambda m: m[0])
        for t, topic, value in msgs:
            run.messages.setdefault(topic, []).append((t, value))
        for name, data in seg_meta:
            run.metadata.setdefault(name, []).append(data)
    return run
