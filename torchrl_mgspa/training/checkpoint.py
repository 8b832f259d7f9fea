"""Atomic, checksummed checkpoints that cannot run code: a crash while writing never corrupts the
latest good checkpoint, a corrupted file is refused, and loading never unpickles anything but plain data.

A checkpoint is one ``torch.save`` file written to a temporary name in the same directory, fsynced,
then ``os.replace``d over the target (atomic on POSIX). It holds only tensors and plain Python data
(dicts, lists, tuples, strings, numbers: the RNG states are stored as lists), so it is read with
``torch.load(weights_only=True)`` and a file that needs anything more is refused.

Every file :func:`atomic_torch_save` writes is sealed with a sha256 of its own bytes, kept in the zip
archive's comment field (a torch file is a zip archive; torch and :mod:`zipfile` read it as before).
torch's reader ignores local headers, alignment padding and CRC fields, and a tensor's stored
storage can hold bytes that no loaded view reads, so a digest of the loaded content would miss a
flipped byte there; a digest of the file's bytes misses none. Checkpoints must carry the seal; a
weights file or adversary snapshot is checked when it has one (those written before format 3 have
none).

The replay buffer, when saved, goes to its own directory ``buffer-G`` (a new generation G at every
checkpoint, with the same write-then-rename discipline, ``meta.json`` giving its length, cursor and
digest). The checkpoint names the generation it belongs to with that length, cursor and digest, and
older generations are removed only after the checkpoint that replaces them is written, so a kill
between the two writes leaves the previous pair intact and loadable.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import pickle
import random
import struct
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "CHECKPOINT_FORMAT", "atomic_replace_dir", "atomic_torch_save", "atomic_write_text", "capture_rng", "check_finite", "content_digest", "dump_buffer",
    "is_network_entry", "load_buffer", "load_checkpoint", "load_weights", "restore_rng", "safe_torch_load", "save_weights",
    "write_checkpoint", "WEIGHTS_FILE",
]

#: bumped whenever the checkpoint layout changes; older files are refused with a clear message.
#: 2: plain-data RNG states (weights_only), a content digest, buffer generations.
#: 3: the content digest replaced by a seal over the file's bytes.
CHECKPOINT_FORMAT = 3

# The seal: the zip end-of-central-directory record's comment, b"<_SEAL_PREFIX><64 hex digits>", where
# the digits are the sha256 of every byte before the comment-length field. zipfile and torch locate
# the end record by scanning back from the end, so a comment leaves the archive readable.
_SEAL_PREFIX = b"torchrl_mgspa-sha256:"
_SEAL_LEN = len(_SEAL_PREFIX) + 64
_EOCD_SIG, _EOCD_SIZE = b"PK\x05\x06", 22


def _digest_into(h, obj: Any) -> None:
    """Feeds a canonical encoding of ``obj`` (tensors and plain data) to the hash ``h``."""
    if torch.is_tensor(obj):
        t = obj.detach().cpu().contiguous().reshape(-1)
        h.update(b"T" + str(t.dtype).encode() + b":" + repr(tuple(obj.shape)).encode() + b":")
        if t.numel():
            h.update(t.view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, dict):
        items = sorted(obj.items(), key=lambda kv: (type(kv[0]).__name__, repr(kv[0])))
        h.update(b"D" + str(len(items)).encode() + b":")
        for k, v in items:
            _digest_into(h, k)
            _digest_into(h, v)
    elif isinstance(obj, (list, tuple)):
        h.update((b"L" if isinstance(obj, list) else b"U") + str(len(obj)).encode() + b":")
        for v in obj:
            _digest_into(h, v)
    elif isinstance(obj, bool) or obj is None:
        h.update(b"B" + repr(obj).encode() + b";")
    elif isinstance(obj, int):
        h.update(b"I" + str(obj).encode() + b";")
    elif isinstance(obj, float):
        h.update(b"F" + struct.pack("<d", obj))
    elif isinstance(obj, str):
        b = obj.encode("utf-8", "surrogatepass")
        h.update(b"S" + str(len(b)).encode() + b":" + b)
    elif isinstance(obj, (bytes, bytearray)):
        h.update(b"Y" + str(len(obj)).encode() + b":" + bytes(obj))
    elif isinstance(obj, torch.dtype):
        h.update(b"P" + str(obj).encode() + b";")
    else:
        raise TypeError(f"cannot digest a value of type {type(obj).__name__}")


def content_digest(obj: Any) -> str:
    """sha256 of a canonical encoding of nested tensors and plain data (independent of the file format:
    the same values give the same digest whether they come from memory, a torch file or a memmap)."""
    h = hashlib.sha256()
    _digest_into(h, obj)
    return h.hexdigest()


def _seal(data: bytes) -> bytes:
    """``data`` (a torch file without a zip comment) with the seal as its comment."""
    if data[-_EOCD_SIZE:-_EOCD_SIZE + 4] != _EOCD_SIG or data[-2:] != b"\0\0":
        raise RuntimeError("torch.save wrote an archive whose end record is not last")  # torch's layout changed
    body = data[:-2]
    return body + struct.pack("<H", _SEAL_LEN) + _SEAL_PREFIX + hashlib.sha256(body).hexdigest().encode()


def _check_seal(data: bytes, path: Path, what: str, *, required: bool) -> None:
    """Refuses ``data`` whose seal does not match its bytes, or that has none when one is ``required``."""
    body, comment_len, seal = data[:-_SEAL_LEN - 2], data[-_SEAL_LEN - 2:-_SEAL_LEN], data[-_SEAL_LEN:]
    if not seal.startswith(_SEAL_PREFIX) or comment_len != struct.pack("<H", _SEAL_LEN):
        if _SEAL_PREFIX in data[-2 * _SEAL_LEN:]:  # a damaged seal is never taken for none
            raise ValueError(f"{what} {path} is corrupted (its checksum is damaged); refused")
        if required:
            raise ValueError(f"{what} {path} is not a torchrl_mgspa {what} of this format (it carries no "
                             "checksum: a foreign, truncated or older file); refused")
        return
    if hashlib.sha256(body).hexdigest().encode() != seal[len(_SEAL_PREFIX):]:
        raise ValueError(f"{what} {path} is corrupted (its bytes do not match its checksum); refused")


def safe_torch_load(path: str | Path, what: str, *, require_seal: bool = False) -> Any:
    """``torch.load(weights_only=True)`` of a file whose seal is checked first; a ValueError in one
    line names a file it refuses.

    A file holding objects other than tensors and plain data (a crafted pickle, or a checkpoint of an
    older format that pickled numpy objects) is refused without running any of it. The bytes checked
    against the seal are the bytes loaded, so the file cannot change in between.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{what} {path} does not exist")
    data = path.read_bytes()
    _check_seal(data, path, what, required=require_seal)
    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        if "weights only" in str(err).lower() or "weights_only" in str(err).lower():
            raise ValueError(f"{what} {path} is not a torchrl_mgspa {what}: it holds objects other than tensors "
                             "and plain data, refused (loading them could run code)") from None
        raise ValueError(f"{what} {path} is truncated or not a torchrl_mgspa {what} (UnpicklingError)") from None
    except Exception as err:  # torch raises several types for truncated or foreign files
        raise ValueError(f"{what} {path} is truncated or not a torchrl_mgspa {what} ({type(err).__name__})") from None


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
    """``torch.save`` to ``path`` atomically (temp file in the same directory + fsync + rename),
    sealed with the sha256 of its bytes (see the module docstring)."""
    path = Path(path)
    buf = io.BytesIO()
    torch.save(obj, buf)
    sealed = _seal(buf.getvalue())
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(sealed)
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


def atomic_write_text(path: str | Path, text: str) -> None:
    """Writes ``text`` to ``path`` through a temporary file and a rename: a crash leaves the old file
    or the new one, never a torn one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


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


def check_finite(state: dict[str, Any], what: str) -> None:
    """Refuses a state dict holding NaN or infinite floating-point entries (one line naming one)."""
    bad = [k for k, v in state.items()
           if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise ValueError(f"{what} holds non-finite weights ({len(bad)} entries, e.g. {bad[0]}); refused")


def write_checkpoint(state: dict[str, Any], path: str | Path) -> None:
    """Writes a checkpoint dict atomically, sealed with the sha256 of the file's bytes."""
    atomic_torch_save(state, path)


def load_checkpoint(path: str | Path, *, expected: dict[str, Any] | None = None) -> dict[str, Any]:
    """Loads a checkpoint written by the trainer, refusing truncated, corrupted, foreign, unsafe or
    mismatched files.

    The file is read with ``torch.load(weights_only=True)`` (no code can run from it) and its content
    bytes are checked against the seal they carry first.

    Args:
        path: the checkpoint file.
        expected: config entries that must match (e.g. ``{"algo": "rmaac", "scenario": "cn"}``).

    Raises:
        ValueError: with a one-line message naming the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist")
    ckpt = safe_torch_load(path, "checkpoint", require_seal=True)
    if not isinstance(ckpt, dict) or "config" not in ckpt or not isinstance(ckpt.get("format"), int):
        raise ValueError(f"checkpoint {path} is not a torchrl_mgspa checkpoint of format {CHECKPOINT_FORMAT}")
    if ckpt["format"] != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {path} is of format {ckpt['format']}; this version reads format {CHECKPOINT_FORMAT}")
    if not isinstance(ckpt["config"], dict):
        raise ValueError(f"checkpoint {path} is not a torchrl_mgspa checkpoint of format {CHECKPOINT_FORMAT}")
    for key, value in (expected or {}).items():
        have = ckpt["config"].get(key)
        if have != value:
            raise ValueError(f"checkpoint {path} was trained with {key}={have!r}, but {key}={value!r} was asked for")
    return ckpt


def capture_rng() -> dict[str, Any]:
    """The state of every global RNG the training loop draws from, as tensors and plain data."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy": [str(name), [int(k) for k in keys], int(pos), int(has_gauss), float(cached)],
        "python": [int(version), list(internal), gauss_next],
    }


def restore_rng(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))


def _buffer_digest(data) -> str:
    """Digest of a tensordict of transitions: its leaves in sorted key order."""
    leaves = {"/".join(k) if isinstance(k, tuple) else k: v
              for k, v in data.items(include_nested=True, leaves_only=True)}
    return content_digest({"shape": list(data.shape), "leaves": leaves})


def dump_buffer(buffer, directory: Path) -> dict[str, Any]:
    """Writes the FILLED part of a replay buffer (plus the writer's cursor) to ``directory``.

    torchrl's ``ReplayBuffer.dumps`` writes the whole preallocated storage (about 0.8 GB for a 1e6
    CN buffer holding 300 frames), so the used prefix is memory-mapped instead. Returns the metadata
    (``len``, ``cursor``, ``sha256`` of the content) that is also written to ``meta.json``, for the
    checkpoint to name.
    """
    directory = Path(directory)
    directory.mkdir(parents=True)
    n = len(buffer)
    digest = None
    if n:
        data = buffer.storage.get(torch.arange(n))
        digest = _buffer_digest(data)
        data.memmap(directory / "data")
    cursor = int(getattr(buffer._writer, "_cursor", n))
    meta = {"len": n, "cursor": cursor, "sha256": digest}
    (directory / "meta.json").write_text(json.dumps(meta))
    return meta


def load_buffer(buffer, directory: Path, *, expected: dict[str, Any] | None = None) -> None:
    """Refills an EMPTY buffer from :func:`dump_buffer`'s directory, cursor included.

    ``expected`` (the checkpoint's record of the buffer: ``len``, ``cursor``, ``sha256``) must match
    the directory's metadata and content; a truncated, corrupted or foreign buffer is refused.
    """
    from tensordict import TensorDict

    directory = Path(directory)
    try:
        meta = json.loads((directory / "meta.json").read_text())
        n, cursor = int(meta["len"]), int(meta["cursor"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"replay buffer {directory} is missing or truncated ({err})") from None
    if expected is not None:
        for key in ("len", "cursor", "sha256"):
            if meta.get(key) != expected.get(key):
                raise ValueError(f"replay buffer {directory} does not belong to its checkpoint ({key} "
                                 f"{meta.get(key)!r}, the checkpoint says {expected.get(key)!r}); refused")
    if n:
        try:
            data = TensorDict.load_memmap(directory / "data")
            shape_ok = data.shape[0] == n
            digest = _buffer_digest(data) if shape_ok else None
        except Exception as err:  # a truncated memmap or a damaged meta file of tensordict's
            raise ValueError(f"replay buffer {directory} is truncated or corrupted ({type(err).__name__})") from None
        if not shape_ok:
            raise ValueError(f"replay buffer {directory} holds {data.shape[0]} transitions, its metadata says {n}")
        if digest != meta.get("sha256"):
            raise ValueError(f"replay buffer {directory} is corrupted (its content does not match its checksum); refused")
        buffer.extend(data.clone())
    buffer._writer._cursor = cursor


#: the file of :func:`save_weights` in a weights directory (beside the run's ``config.json``)
WEIGHTS_FILE = "weights.pt"
WEIGHTS_FORMAT = "torchrl_mgspa.weights/1"


def is_network_entry(key: str) -> bool:
    """Whether a loss's state-dict entry is part of a trained network that a weights file keeps: not
    a target copy (rebuilt from the online networks) and not a value estimator's hyperparameter
    buffer such as ``_value_estimator.estimators.<group>.gamma`` (rebuilt from the config)."""
    return not key.startswith(("target_", "_value_estimator."))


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
             if torch.is_tensor(v) and is_network_entry(k)}
    atomic_torch_save({"format": WEIGHTS_FORMAT, "episodes_trained": int(episodes_trained), "loss": state},
                      directory / WEIGHTS_FILE)
    tmp = directory / ".config.json.tmp"
    tmp.write_text(config.to_json())
    os.replace(tmp, directory / "config.json")
    return directory / WEIGHTS_FILE


def load_weights(path: str | Path) -> dict[str, Any]:
    """Reads :func:`save_weights`' file with ``weights_only=True``; a ValueError names a bad file."""
    path = Path(path)
    data = safe_torch_load(path, "weights file")
    if not isinstance(data, dict) or data.get("format") != WEIGHTS_FORMAT or not isinstance(data.get("loss"), dict):
        raise ValueError(f"weights file {path} is not a torchrl_mgspa weights file of format {WEIGHTS_FORMAT}")
    return data
