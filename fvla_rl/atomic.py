"""Crash-safe file writes and writer locks: every file a commit or a checkpoint writes goes through here.

A write goes to a temporary file in the same directory, is flushed and fsynced, then renamed over
the target (``os.replace`` is atomic on POSIX), and the directory is fsynced so the rename itself
survives a power cut. A ``kill -9`` at any instant leaves either the old or the new file, never a
truncated one.

A writer lock (:func:`lock_file`) is an exclusive ``flock`` on a file of the directory it guards (an
episode store, a run directory, a cache being built). The kernel releases it when the holder's file is
closed or its process ends, so a killed writer never leaves a stale lock; the holder writes a note (its
pid) into the file for the message of whoever is refused next. Readers never take it.

A leaf module: it imports nothing from fvla_rl, so every package may use it (docs/architecture.md).
"""

from __future__ import annotations

import fcntl
import json
import os
import secrets
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Callable, Iterator


def fsync_dir(path: str | os.PathLike) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _open_temp(path: Path) -> tuple[Path, int]:
    """A new file beside ``path``, opened for writing, with the permissions ``open(path, "wb")`` would give it (the
    umask's, not ``mkstemp``'s 0600: a store or model directory on a shared disk is read by other users)."""
    while True:
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            return tmp, os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:  # another writer's temporary file of the same name: draw another
            continue


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(f)`` on a temporary binary file beside ``path``, then rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp, fd = _open_temp(path)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    return atomic_write(path, lambda f: f.write(data))


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int = 1) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=indent) + "\n")


class LockHeld(Exception):
    """The lock file ``path`` is held by another writer; ``holder``: the note it wrote there ('' if none)."""

    def __init__(self, path: Path, holder: str):
        super().__init__(f"{path} is locked by {holder or 'another process'}")
        self.path, self.holder = path, holder


def lock_file(path: str | os.PathLike, *, wait: bool = False, note: str | None = None) -> IO[bytes]:
    """Hold an exclusive ``flock`` on ``path`` (created if missing) until the returned file is closed.

    ``wait=False``: a lock held by another open file raises :class:`LockHeld` with that holder's note;
    ``wait=True``: block until it is released. ``note`` (e.g. ``f"{os.getpid()}\\n"``) replaces the file's text
    once the lock is ours. Opening the file raises ``OSError`` where it cannot be created (a read-only disk)."""
    path = Path(path)
    f = open(path, "a+b", buffering=0)
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().decode(errors="replace").strip()
        f.close()
        raise LockHeld(path, holder) from None
    except BaseException:
        f.close()
        raise
    if note is not None:
        f.truncate(0)
        f.write(note.encode())
    return f


@contextmanager
def locked(path: str | os.PathLike, *, wait: bool = True, note: str | None = None) -> Iterator[IO[bytes]]:
    """:func:`lock_file` for the duration of a ``with`` block (waiting for the lock by default)."""
    f = lock_file(path, wait=wait, note=note)
    try:
        yield f
    finally:
        f.close()
