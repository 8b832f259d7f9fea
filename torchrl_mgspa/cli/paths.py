"""Output paths of the subcommands, checked before any work starts (one line, exit status 2).

Every flag that names something the command will write (``train --out``, ``eval --log``, ``rmaq --out``,
``inspect --csv/--plot``, ``bench --out/--results-md``) goes through :func:`check_file` or
:func:`check_dir` first, so an unwritable path is ``mgspa: error: --log: cannot write /proc/x.mcap: No
such file or directory`` within a second instead of a traceback after the start-up (or the training).

Permission bits alone cannot tell (root passes ``os.access`` everywhere, even where the kernel refuses
the write: ``/proc``, a read-only mount), so the check creates and removes one probe file in the
directory the output would be written into, or, when that directory does not exist yet, in its nearest
existing ancestor (where the command's ``mkdir(parents=True)`` would start). Nothing else is created.
"""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

__all__ = ["check_dir", "check_file"]


def _error(flag: str, path: Path, reason: str, hint: str = ""):
    from torchrl_mgspa.cli import CLIError

    return CLIError(f"{flag}: cannot write {path}: {reason}{'; ' + hint if hint else ''}")


def _nearest_existing(path: Path) -> Path:
    p = path
    while not os.path.lexists(p):
        parent = p.parent
        if parent == p:
            break
        p = parent
    return p


def _probe(flag: str, target: Path, where: Path, hint: str = "") -> None:
    """Creates and removes one file in directory ``where`` (``target`` is what the message names)."""
    if not where.is_dir():
        # an ancestor is a regular file (or a dangling link): nothing can be created below it
        raise _error(flag, target, f"{os.strerror(errno.ENOTDIR)} ({where} is not a directory)", hint)
    try:
        fd, name = tempfile.mkstemp(prefix=".mgspa-write-test-", dir=where)
    except OSError as err:
        raise _error(flag, target, err.strerror or str(err), hint) from None
    os.close(fd)
    try:
        os.unlink(name)
    except OSError:
        pass


def check_file(flag: str, path: str | os.PathLike, *, overwrite: bool = True, parents: bool = True) -> Path:
    """Raises :class:`~torchrl_mgspa.cli.CLIError` (``FLAG: cannot write PATH: why``) unless the file
    ``path`` can be written: not a directory, not below a regular file, in a writable directory.
    ``parents``: the writer creates missing directories (else a missing directory is refused);
    ``overwrite=False``: an existing file is refused too (a log is never overwritten). Returns the path."""
    p = Path(path)
    if str(path) == "":
        raise _error(flag, p, "empty path")
    if p.is_dir():
        raise _error(flag, p, os.strerror(errno.EISDIR))
    if os.path.lexists(p):
        if not overwrite:
            raise _error(flag, p, "the file exists (a log is never overwritten; give a new name)")
        try:
            with open(p, "ab"):  # opened for writing, nothing written
                pass
        except OSError as err:
            raise _error(flag, p, err.strerror or str(err)) from None
        return p
    parent = p.parent if str(p.parent) else Path(".")
    if not parents and not os.path.lexists(parent):
        raise _error(flag, p, f"the directory {parent} does not exist")
    _probe(flag, p, _nearest_existing(parent))
    return p


def check_dir(flag: str, path: str | os.PathLike, *, hint: str = "") -> Path:
    """Raises :class:`~torchrl_mgspa.cli.CLIError` unless files can be created in the directory
    ``path`` (which may not exist yet: then in its nearest existing ancestor). ``hint`` ends the
    message. Returns the path."""
    p = Path(path)
    if str(path) == "":
        raise _error(flag, p, "empty path")
    if os.path.lexists(p) and not p.is_dir():
        raise _error(flag, p, f"{os.strerror(errno.ENOTDIR)} (it is a file)", hint)
    _probe(flag, p, p if p.is_dir() else _nearest_existing(p), hint)
    return p
