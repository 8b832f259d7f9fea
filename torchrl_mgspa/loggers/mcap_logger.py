"""MCAPLogger: a torchrl :class:`~torchrl.record.loggers.Logger` that writes one crash-safe MCAP file.

torchrl has no MCAP logger, so this one is written here on top of the ``mcap`` package's ``Writer``
(JSON messages, JSON-schema schemas). What we add by hand and why:

* a flush (``Writer.flush()``, which closes the current chunk) at every episode record, because with
  the default 1 MiB chunk a killed process would lose the whole run;
* monotonic ``log_time`` (Foxglove and the readers need it; the wall clock can step backwards);
* SIGTERM/SIGINT handlers and an ``atexit`` hook that ``finish()`` the file (summary + footer).
"""

from __future__ import annotations

import atexit
import base64
import datetime as _dt
import json
import math
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torchrl.record.loggers.common import Logger

from torchrl_mgspa.loggers.schemas import (
    EPISODE_SCHEMA,
    UPDATE_SCHEMA,
    schema_for_topic,
    specialise_schema,
    validate_record,
)

__all__ = ["MCAPLogger", "EPISODE_TOPICS", "collect_versions"]

#: topics accepted by :meth:`MCAPLogger.log_episode`
EPISODE_TOPICS = ("/train/episode", "/eval/episode")

_EPISODE_KEYS = frozenset(EPISODE_SCHEMA["properties"])
_UPDATE_KEYS = frozenset(UPDATE_SCHEMA["properties"])
_COMPRESSIONS = ("zstd", "lz4", "none")
_VERSION_PACKAGES = ("torch", "torchrl", "tensordict", "mpe2", "pettingzoo", "vmas", "numpy", "mcap", "torchrl_mgspa")


def collect_versions() -> dict[str, str]:
    """Versions of python and of the packages a run depends on ("not installed" where absent)."""
    from importlib import metadata

    out = {"python": sys.version.split()[0]}
    for name in _VERSION_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _json_default(obj: Any) -> Any:
    if isinstance(obj, Tensor):
        obj = obj.detach().cpu()
        return obj.item() if obj.numel() == 1 else obj.tolist()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (Path, _dt.datetime)):
        return str(obj)
    raise TypeError(f"cannot JSON-encode a value of type {type(obj).__name__}: {obj!r}")


def _sanitize(obj: Any) -> Any:
    """Replace non-finite floats with None (JSON has no NaN/inf); convert tensors/arrays first."""
    if isinstance(obj, (Tensor, np.ndarray, np.generic)):
        obj = _json_default(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _sanitize(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_sanitize(v) for v in obj]
    return obj


def _dumps(obj: Any) -> bytes:
    try:
        return json.dumps(obj, allow_nan=False, default=_json_default, separators=(",", ":")).encode()
    except ValueError:  # a NaN/inf somewhere: take the slow path only then
        return json.dumps(_sanitize(obj), allow_nan=False, default=_json_default, separators=(",", ":")).encode()


def _to_container(cfg: Any) -> dict[str, Any]:
    """A plain dict from a dict, a dataclass or an OmegaConf config."""
    import dataclasses

    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return dataclasses.asdict(cfg)
    if hasattr(cfg, "_content") and type(cfg).__module__.startswith("omegaconf"):
        from omegaconf import OmegaConf

        return OmegaConf.to_container(cfg, resolve=True)
    if isinstance(cfg, Mapping):
        return dict(cfg)
    raise ValueError(f"cfg must be a dict, a dataclass instance or an OmegaConf config; got {type(cfg).__name__}")


class MCAPLogger(Logger):
    """A torchrl ``Logger`` writing a crash-safe MCAP file (JSON messages with JSON schemas).

    The file is ``{log_dir}/{exp_name}/log.mcap``. If that file exists (a resumed run), the next free
    segment ``log-001.mcap``, ``log-002.mcap``, ... is written instead: nothing is ever overwritten,
    and :func:`~torchrl_mgspa.loggers.read_mcap` reads a run directory's segments as one run.

    **What the training loop calls** (everything else is optional):

    * ``log_config(cfg)`` once at start: the run config (dict, dataclass or OmegaConf) as MCAP
      metadata ``"config"``. Versions (python, torch, torchrl, tensordict, mpe2, ...) are written as
      metadata ``"versions"`` automatically.
    * ``log_episode(record, topic="/train/episode")`` after every finished episode (``topic=
      "/eval/episode"`` for evaluation episodes). ``record`` follows
      :data:`~torchrl_mgspa.loggers.schemas.EPISODE_SCHEMA`; build it with
      :func:`~torchrl_mgspa.loggers.episode_record` or
      :func:`~torchrl_mgspa.loggers.episode_record_from_tensordict`. **This flushes**: once it returns,
      the episode survives a SIGKILL.
    * ``log_update(record)`` after every update round (:data:`~torchrl_mgspa.loggers.schemas.UPDATE_SCHEMA`,
      build it with :func:`~torchrl_mgspa.loggers.update_record`). Flushed at the next episode
      record or every ``flush_every`` records.
    * ``log_trajectory(record)`` per env step of an evaluation episode, only when trajectories are
      requested (off by default in training); build ``record`` with
      :func:`~torchrl_mgspa.loggers.trajectory_record`. Writes ``/eval/trajectory`` (plottable
      positions) and ``/eval/scene`` (``foxglove.SceneUpdate``).
    * ``log_record(topic, record)`` for any other topic, e.g. ``"/rmaq/episode"`` (the tabular RMAQ
      learner; its schema requires only ``"episode"``). Unknown topics get a permissive schema.
      ``flush=True`` forces a flush (use it at RMAQ episode boundaries).
    * ``flush()`` to force everything written so far to the OS (survives SIGKILL).
    * ``finish()`` at the end (or use the logger as a context manager). ``finish()`` also runs on
      SIGTERM/SIGINT (then the previous handler runs: default SIGTERM still terminates, SIGINT still
      raises ``KeyboardInterrupt``), on an exception leaving the ``with`` block, and at interpreter
      exit (``atexit``). After ``finish()`` every log call raises ``RuntimeError``.

    The torchrl methods ``log_scalar`` (topic ``/scalar/<name>``), ``log_metrics``,
    ``log_histogram`` (``/histogram/<name>``), ``log_hparams`` (metadata ``"hparams"`` + ``/hparams``)
    and ``log_video`` (``/video/<name>``, one ``foxglove.RawImage`` per frame) work as in torchrl.

    Args:
        exp_name: experiment name (the run directory under ``log_dir``).
        log_dir: parent directory of the run directory.

    Keyword Args:
        path: write exactly this file instead (must not exist).
        flush_every: flush after this many non-episode records (episode records always flush).
            Default 64.
        compression: ``"zstd"`` (default), ``"lz4"`` or ``"none"``.
        chunk_size: MCAP chunk size in bytes (a chunk is also closed at every flush). Default 1 MiB.
        fsync: also ``os.fsync`` at each flush (survives power loss, not only process death).
            Default ``False``: a flushed chunk is in the OS page cache, which outlives the process.
        handle_signals: install SIGTERM/SIGINT handlers that finish the file (main thread only).
            Default ``True``.
        validate: validate every record with ``jsonschema`` before writing (slow; for tests).
        clock: nanosecond clock for ``log_time`` (default ``time.time_ns``, so Foxglove shows dates).
            ``log_time`` is made strictly increasing whatever the clock does.

    Examples:
        >>> with MCAPLogger("demo", "/tmp/runs") as logger:  # doctest: +SKIP
        ...     logger.log_config({"algo": "rmaac", "eps": 0.1})
        ...     logger.log_episode(episode_record(episode=0, frames=25, rewards={"agent_0": -3.0},
        ...                                       groups={"agent": ["agent_0"]}))
        ...     logger.log_update(update_record(update=0, frames=25, losses={"loss_actor": 0.1}))
    """

    def __init__(
        self,
        exp_name: str,
        log_dir: str | os.PathLike,
        *,
        path: str | os.PathLike | None = None,
        flush_every: int = 64,
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        fsync: bool = False,
        handle_signals: bool = True,
        validate: bool = False,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        if not isinstance(flush_every, int) or flush_every < 1:
            raise ValueError(f"flush_every must be a positive int; got {flush_every!r}")
        if compression not in _COMPRESSIONS:
            raise ValueError(f"compression must be one of {_COMPRESSIONS}; got {compression!r}")
        if not isinstance(chunk_size, int) or chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive int; got {chunk_size!r}")
        self._path_arg = path
        self._flush_every = flush_every
        self._compression = compression
        self._chunk_size = chunk_size
        self._fsync = fsync
        self._handle_signals = handle_signals
        self._validate = validate
        self._clock = clock
        self._lock = threading.RLock()
        self._writing = False
        self._pending_signal: int | None = None
        self._prev_handlers: dict[int, Any] = {}
        self._closed = False
        self._last_time = 0
        self._since_flush = 0
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self._t0 = time.monotonic()
        super().__init__(exp_name=exp_name, log_dir=str(log_dir))

    # ------------------------------------------------------------------ setup
    def _segment_path(self) -> tuple[Path, int]:
        if self._path_arg is not None:
            p = Path(self._path_arg)
            if p.exists():
                raise ValueError(f"path {str(p)!r} exists; MCAPLogger never overwrites a log")
            return p, 0
        run_dir = Path(self.log_dir) / self.exp_name
        p = run_dir / "log.mcap"
        seg = 0
        while p.exists():
            seg += 1
            p = run_dir / f"log-{seg:03d}.mcap"
        return p, seg

    def _create_experiment(self):
        from mcap.writer import CompressionType, Writer

        self.path, self.segment = self._segment_path()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "xb")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        self._writer = Writer(self._file, chunk_size=self._chunk_size, compression=comp[self._compression])
        from torchrl_mgspa import __version__ as mgspa_version

        self._writer.start(profile="", library=f"torchrl_mgspa {mgspa_version}")
        self._writer.add_metadata(
            "run",
            {
                "exp_name": str(self.exp_name),
                "segment": str(self.segment),
                "created": _dt.datetime.now(_dt.timezone.utc).isoformat(),
                "host": socket.gethostname(),
                "pid": str(os.getpid()),
                "argv": json.dumps(sys.argv),
            },
        )
        self._writer.add_metadata("versions", collect_versions())
        self._writer.flush()
        if self._handle_signals:
            self._install_signal_handlers()
        atexit.register(self._atexit_finish)
        return self._writer

    # ------------------------------------------------------- crash handling
    def _install_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return  # signal.signal only works in the main thread; atexit/finish still apply
        for sig in (signal.SIGTERM, signal.SIGINT):
            prev = signal.getsignal(sig)
            if prev == signal.SIG_IGN:
                # An ignored signal (e.g. SIGINT of a background job) must stay harmless: finishing the
                # log on it would leave a run that goes on training without a log.
                continue
            self._prev_handlers[sig] = prev
            signal.signal(sig, self._on_signal)

    def _restore_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig, prev in self._prev_handlers.items():
            # Only undo our own handler: someone may have installed theirs on top of ours.
            if signal.getsignal(sig) == self._on_signal:
                signal.signal(sig, prev if prev is not None else signal.SIG_DFL)
        self._prev_handlers = {}

    def _on_signal(self, signum: int, frame: Any) -> None:
        if self._writing:
            # The signal interrupted a write: finishing now could interleave records. Defer to
            # the end of that write (see _end_write).
            self._pending_signal = signum
            return
        self._handle_signal(signum, frame)

    def _handle_signal(self, signum: int, frame: Any) -> None:
        prev = self._prev_handlers.get(signum, signal.SIG_DFL)
        self.finish(status=f"signal {signal.Signals(signum).name}")
        if callable(prev):
            prev(signum, frame)  # e.g. SIGINT's default_int_handler raises KeyboardInterrupt
        elif prev == signal.SIG_IGN:
            return
        else:  # SIG_DFL (or unknown C handler): re-deliver with the default action
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)

    def _atexit_finish(self) -> None:
        self.finish(status="atexit")

    def __enter__(self) -> MCAPLogger:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.finish()
        else:
            self.finish(status=f"exception {exc_type.__name__}: {exc}"[:500])

    # ----------------------------------------------------------- low level
    def _now(self) -> int:
        t = int(self._clock())
        if t <= self._last_time:  # clock stepped back or did not advance: keep log_time increasing
            t = self._last_time + 1
        self._last_time = t
        return t

    def _channel(self, topic: str, record: Any) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            # The schema is specialised to the topic's first record (agent, group and loss names
            # become properties): Foxglove's JSON-schema parser rejects open-ended maps.
            schema = specialise_schema(schema_for_topic(topic), json.loads(record))
            sid = self._writer.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            cid = self._writer.register_channel(topic, "json", sid)
            self._channels[topic] = cid
        return cid

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{self!r} is finished; no more records can be written")

    def _write(self, topic: str, record: Any, *, flush: bool = False) -> None:
        self._check_open()
        if self._validate:
            validate_record(_sanitize(record), topic)
        data = _dumps(record)
        with self._lock:
            self._check_open()  # again under the lock: another thread may have finished meanwhile
            self._writing = True
            try:
                t = self._now()
                # sequence: the message's number on its channel in this file (1, 2, ...), so gaps show
                seq = self.counts.get(topic, 0) + 1
                self._writer.add_message(self._channel(topic, data), log_time=t, data=data, publish_time=t,
                                         sequence=seq & 0xFFFFFFFF)
                self.counts[topic] = seq
                self._since_flush += 1
                if flush or self._since_flush >= self._flush_every:
                    self._flush_locked()
            finally:
                self._writing = False
        self._end_write()

    def _end_write(self) -> None:
        if self._pending_signal is not None:
            signum, self._pending_signal = self._pending_signal, None
            self._handle_signal(signum, None)

    def _flush_locked(self) -> None:
        self._writer.flush()  # closes the current chunk and flushes the Python buffer
        if self._fsync:
            os.fsync(self._file.fileno())
        self._since_flush = 0

    def _wall_time(self) -> float:
        return time.monotonic() - self._t0

    # ------------------------------------------------------- project API
    def log_episode(self, record: Mapping[str, Any], *, topic: str = "/train/episode", flush: bool = True) -> None:
        """Write one finished episode and flush (the episode then survives a SIGKILL).

        Args:
            record: an :data:`EPISODE_SCHEMA` record (see :func:`episode_record`); ``wall_time`` is
                filled in if absent.
            topic: ``"/train/episode"`` or ``"/eval/episode"``.
            flush: ``False`` defers the flush to the caller, for episodes that end together (a
                vectorised env's batch): flush once after the last of them.
        """
        if topic not in EPISODE_TOPICS:
            raise ValueError(f"topic must be one of {EPISODE_TOPICS}; got {topic!r} (use log_record for others)")
        record = self._checked(record, _EPISODE_KEYS, ("episode", "frames", "reward", "team_reward"), "episode")
        self._write(topic, record, flush=flush)

    def log_update(self, record: Mapping[str, Any]) -> None:
        """Write one update round (:data:`UPDATE_SCHEMA`, see :func:`update_record`) on ``/train/update``."""
        record = self._checked(record, _UPDATE_KEYS, ("update", "frames", "losses"), "update")
        self._write("/train/update", record)

    def log_trajectory(self, record: Mapping[str, Any], *, scene: bool = True) -> None:
        """Write one step of an evaluation trajectory on ``/eval/trajectory`` (+ ``/eval/scene``).

        Args:
            record: a :data:`TRAJECTORY_SCHEMA` record (see :func:`trajectory_record`).
            scene: also write the ``foxglove.SceneUpdate`` for Foxglove's 3D panel.
        """
        from torchrl_mgspa.loggers.trajectory import scene_update

        self._write("/eval/trajectory", record)
        if scene:
            self._write("/eval/scene", scene_update(record, timestamp_ns=self._last_time))

    def log_record(self, topic: str, record: Mapping[str, Any], *, flush: bool = False) -> None:
        """Write ``record`` (a JSON-serialisable dict) on ``topic``; unknown topics get a permissive schema."""
        if not isinstance(record, Mapping):
            raise ValueError(f"record must be a dict; got {type(record).__name__}")
        schema_for_topic(topic)  # validates the topic name
        self._write(topic, dict(record), flush=flush)

    def log_config(self, cfg: Any) -> None:
        """Store the run config (dict / dataclass / OmegaConf) as MCAP metadata ``"config"`` (key ``json``)."""
        self._add_metadata("config", {"json": _dumps(_to_container(cfg)).decode()})

    def _add_metadata(self, name: str, data: dict[str, str]) -> None:
        with self._lock:
            self._check_open()
            self._writing = True
            try:
                self._writer.add_metadata(name, data)
                self._flush_locked()
            finally:
                self._writing = False
        self._end_write()

    def _checked(self, record: Mapping[str, Any], allowed: frozenset, required: tuple, what: str) -> dict:
        # A cheap structural check on every record (full jsonschema validation only with validate=True).
        if not isinstance(record, Mapping):
            raise ValueError(f"{what} record must be a dict; got {type(record).__name__}")
        missing = [k for k in required if k not in record]
        if missing:
            raise ValueError(f"{what} record is missing {missing}; required keys are {list(required)}")
        unknown = set(record) - allowed
        if unknown:
            raise ValueError(f"{what} record has unknown keys {sorted(unknown)}; allowed: {sorted(allowed)} "
                             "(put free-form fields under 'extra')")
        out = dict(record)
        out.setdefault("wall_time", self._wall_time())
        return out

    def flush(self, timeout: float | None = None) -> None:
        """Close the current chunk and hand everything written so far to the OS."""
        del timeout
        if self._closed:
            return
        with self._lock:
            self._flush_locked()

    def finish(self, status: str = "finished") -> None:
        """Write the summary and footer and close the file (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writing = True  # a signal arriving now waits until the footer is written
            try:
                self._writer.add_metadata(
                    "run_end",
                    {"status": status, "wall_time": f"{self._wall_time():.3f}",
                     "counts": json.dumps(self.counts, sort_keys=True)},
                )
                self._writer.finish()
                self._file.flush()
                if self._fsync:
                    os.fsync(self._file.fileno())
            finally:
                self._file.close()
                self._restore_signal_handlers()
                atexit.unregister(self._atexit_finish)
                self._service_shutdown = True
                self._writing = False
        if self._pending_signal is not None:
            # Deferred during finish(): our handler is gone now, so re-deliver the signal to the
            # previous one (default SIGTERM terminates, SIGINT raises KeyboardInterrupt, ...).
            signum, self._pending_signal = self._pending_signal, None
            os.kill(os.getpid(), signum)

    def shutdown(self, timeout: float | None = None) -> None:
        """torchrl's name for :meth:`finish`."""
        del timeout
        self.finish()

    @property
    def closed(self) -> bool:
        """Whether :meth:`finish` has run."""
        return self._closed

    def _checkpoint_state(self) -> dict[str, Any]:
        return {"path": str(self.path), "segment": self.segment, "counts": dict(self.counts)}

    # --------------------------------------------------- torchrl Logger API
    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        """Write ``{"name", "value", "step"}`` on ``/scalar/<name>`` (one channel per name, plottable)."""
        if isinstance(value, Tensor):
            value = value.detach().cpu()
            if value.numel() != 1:
                raise ValueError(f"log_scalar value must be a single number; got a tensor of shape {tuple(value.shape)}")
            value = value.item()
        self._write(f"/scalar/{str(name).lstrip('/')}", {"name": str(name), "value": float(value),
                                                          "step": None if step is None else int(step)})

    def log_hparams(self, cfg: Any) -> None:
        """Store hyper-parameters as metadata ``"hparams"`` and as one ``/hparams`` message."""
        cont = _to_container(cfg)
        self._add_metadata("hparams", {"json": _dumps(cont).decode()})
        self._write("/hparams", {"hparams": cont})

    def log_histogram(self, name: str, data: Sequence, **kwargs) -> None:
        """Write a histogram of ``data`` on ``/histogram/<name>``.

        Keyword Args:
            step (int, optional): the step.
            bins (int): number of bins (default 10; torchrl/tensorboard's string bins are not supported).
        """
        step = kwargs.pop("step", None)
        bins = kwargs.pop("bins", 10)
        if not isinstance(bins, int) or bins < 1:
            raise ValueError(f"bins must be a positive int; got {bins!r}")
        if isinstance(data, Tensor):
            arr = data.detach().cpu().double().flatten().numpy()
        else:
            arr = np.asarray(data, dtype=np.float64).ravel()
        finite = arr[np.isfinite(arr)]
        counts, edges = np.histogram(finite, bins=bins) if finite.size else (np.zeros(bins, int), np.linspace(0, 1, bins + 1))
        rec = {
            "name": str(name),
            "step": None if step is None else int(step),
            "count": int(arr.size),
            "min": float(finite.min()) if finite.size else None,
            "max": float(finite.max()) if finite.size else None,
            "mean": float(finite.mean()) if finite.size else None,
            "std": float(finite.std()) if finite.size else None,
            "bin_edges": edges.tolist(),
            "counts": [int(c) for c in counts],
        }
        self._write(f"/histogram/{str(name).lstrip('/')}", rec)

    def log_video(self, name: str, video: Tensor, step: int | None = None, **kwargs) -> None:
        """Write each frame as a ``foxglove.RawImage`` on ``/video/<name>`` (viewable in Foxglove's Image panel).

        Args:
            name: video name.
            video: ``(T, C, H, W)`` or ``(N, T, C, H, W)`` with ``C`` in {1, 3}; ``uint8``, or float in
                [0, 1]. ``N`` videos get ``frame_id`` ``"<name>/<n>"``.
            step: accepted for torchrl parity; frames are ordered by ``log_time`` instead.

        Keyword Args:
            fps (int): spacing of the frames' header ``timestamp`` (default 30). ``log_time`` stays the
                logger's monotonic clock.
        """
        del step
        fps = kwargs.pop("fps", 30)
        video = torch.as_tensor(video).detach().cpu()
        if video.dim() == 4:
            video = video.unsqueeze(0)
        if video.dim() != 5 or video.shape[2] not in (1, 3):
            raise ValueError(f"video must have shape (T, C, H, W) or (N, T, C, H, W) with C in {{1, 3}}; got {tuple(video.shape)}")
        if video.dtype != torch.uint8:
            video = (video.float().clamp(0, 1) * 255).round().to(torch.uint8)
        n, t_len, c, h, w = video.shape
        frames = video.permute(0, 1, 3, 4, 2).contiguous().numpy()  # N, T, H, W, C
        # on log_time's clock (wall-clock ns), also when the video is the logger's first message
        t0 = max(self._last_time, int(self._clock()))
        for i in range(n):
            for t in range(t_len):
                ts = t0 + int(t * 1e9 / fps)
                self._write(f"/video/{str(name).lstrip('/')}", {
                    "timestamp": {"sec": ts // 1_000_000_000, "nsec": ts % 1_000_000_000},
                    "frame_id": f"{name}/{i}",
                    "width": int(w),
                    "height": int(h),
                    "encoding": "rgb8" if c == 3 else "mono8",
                    "step": int(w * c),
                    "data": base64.b64encode(frames[i, t].tobytes()).decode("ascii"),
                })
        self.flush()

    def __repr__(self) -> str:
        state = "finished" if getattr(self, "_closed", False) else "open"
        return f"MCAPLogger(exp_name={self.exp_name!r}, path={str(getattr(self, 'path', None))!r}, {state})"
