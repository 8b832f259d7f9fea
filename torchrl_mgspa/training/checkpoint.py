"""Atomic checkpoints: a crash while writing never corrupts the latest good checkpoint.

A checkpoint is one ``torch.save`` file written to a temporary name in the same directory, fsynced,
then ``os.replace``d over the target (atomic on POSIX). The replay buffer, when saved, goes to its own
directory with the same write-then-rename discipline, and the checkpoint names the buffer directory it
belongs to, so a kill between the two writes leaves the previous pair intact.
"""

from __future__ import annotations

import io
import os
import random
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "CHECKPOINT_FORMAT", "atomic_replace_dir", "atomic_torch_save", "capture_rng", "dump_buffer", "load_buffer",
    "load_checkpoint", "load_weights", "restore_rng", "save_weights", "WEIGHTS_FILE",
]

#: bumped whenever the checkpoint layout changes; older files are refused with a clear message.
CHECKPOINT_FORMAT = 1


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to ``path`` atomically (temp file in the same directory + fsync + rename)."""
    path = Path(path)
    buf = io.BytesIO()
    torch.save(obj, buf)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(buf.getbuffer())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def atomic_replace_dir(tmp_dir: Path, final_dir: Path) -> None:
    """Moves a fully written ``tmp_dir`` to ``final_dir``, removing what was there before."""
    old = final_dir.with_name(final_dir.name + ".old")
    if old.exists():
        shutil.rmtree(old)
    if final_dir.exists():
        os.replace(final_dir, old)
    os.replace(tmp_dir, final_dir)
    _fsync_dir(final_dir.parent)
    if old.exists():
        shutil.rmtree(old)


def load_checkpoint(path: str | Path, *, expected: dict[str, Any] | None = None) -> dict[str, Any]:
    """Loads a checkpoint written by the trainer, refusing truncated, foreign or mismatched files.

    Args:
        path: the checkpoint file.
        expected: config entries that must match (e.g. ``{"algo": "rmaac", "scenario": "cn"}``).

    Raises:
        ValueError: with a one-line message naming the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises several types for truncated or foreign files
        raise ValueError(f"checkpoint {path} is truncated or not a torchrl_mgspa checkpoint ({type(err).__name__})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT or "config" not in ckpt:
        raise ValueError(f"checkpoint {path} is not a torchrl_mgspa checkpoint of format {CHECKPOINT_FORMAT}")
    for key, value in (expected or {}).items():
        have = ckpt["config"].get(key)
        if have != value:
            raise ValueError(f"checkpoint {path} was trained with {key}={have!r}, but {key}={value!r} was asked for")
    return ckpt


def capture_rng() -> dict[str, Any]:
    """The state of every global RNG the training loop draws from."""
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def restore_rng(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def dump_buffer(buffer, directory: Path) -> None:
    """Writes the FILLED part of a replay buffer (plus the writer's cursor) to ``directory``.

    torchrl's ``ReplayBuffer.dumps`` writes the whole preallocated storage (about 0.8 GB for a 1e6
    CN buffer holding 300 frames), so the used prefix is memory-mapped instead.
    """
    import json

    directory = Path(directory)
    directory.mkdir(parents=True)
    n = len(buffer)
    if n:
        buffer.storage.get(torch.arange(n)).memmap(directory / "data")
    cursor = int(getattr(buffer._writer, "_cursor", n))
    (directory / "meta.json").write_text(json.dumps({"len": n, "cursor": cursor}))


def load_buffer(buffer, directory: Path) -> None:
    """Refills an EMPTY buffer from :func:`dump_buffer`'s directory, cursor included."""
    import json

    from tensordict import TensorDict

    directory = Path(directory)
    try:
        meta = json.loads((directory / "meta.json").read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"replay buffer {directory} is missing or truncated ({err})") from None
    if meta["len"]:
        data = TensorDict.load_memmap(directory / "data")
        if data.shape[0] != meta["len"]:
            raise ValueError(f"replay buffer {directory} holds {data.shape[0]} transitions, its metadata says {meta['len']}")
        buffer.extend(data.clone())
    buffer._writer._cursor = meta["cursor"]


#: the file of :func:`save_weights` in a weights directory (beside the run's ``config.json``)
WEIGHTS_FILE = "weights.pt"
WEIGHTS_FORMAT = "torchrl_mgspa.weights/1"


def save_weights(loss: torch.nn.Module, directory: str | Path, *, config: Any, episodes_trained: int) -> Path:
    """Writes a trained run's networks as plain tensors: ``directory/weights.pt`` and ``config.json``.

    Only what a test of the run needs is kept: the actors, the critics and the state adversaries
    (the loss's online parameters and buffers), not the target copies, optimiser states or replay
    buffer. The file holds only a dict of strings, numbers and tensors, so
    ``torch.load(..., weights_only=True)`` reads it and no code can run from it (unlike a
    checkpoint, which also holds RNG states).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().clone() for k, v in loss.state_dict().items()
             if torch.is_tensor(v) and not k.startswith("target_")}
    atomic_torch_save({"format": WEIGHTS_FORMAT, "episodes_trained": int(episodes_trained), "loss": state},
                      directory / WEIGHTS_FILE)
    tmp = directory / ".config.json.tmp"
    tmp.write_text(config.to_json())
    os.replace(tmp, directory / "config.json")
    return directory / WEIGHTS_FILE


def load_weights(path: str | Path) -> dict[str, Any]:
    """Reads :func:`save_weights`' file with ``weights_only=True``; a ValueError names a bad file."""
    path = Path(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated, foreign, or holding objects weights_only refuses
        raise ValueError(f"weights file {path} is truncated or not a torchrl_mgspa weights file ({type(err).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != WEIGHTS_FORMAT or not isinstance(data.get("loss"), dict):
        raise ValueError(f"weights file {path} is not a torchrl_mgspa weights file of format {WEIGHTS_FORMAT}")
    return data
