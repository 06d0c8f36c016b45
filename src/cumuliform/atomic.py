"""Atomic output files: a killed run leaves either the old file or the complete new one, never a torn one."""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

try:
    import fcntl
except ImportError:  # no POSIX locks (Windows): file_lock locks nothing there
    fcntl = None


def _reserve_temp(target: Path, suffix: str = "") -> Path:
    """A fresh hidden temp file beside ``target`` (same file system, so the rename is atomic), created empty.

    O_EXCL reserves the name; os.open honours the umask, unlike mkstemp, so outputs get ordinary permissions.
    """
    while True:
        temp = target.with_name(f".{target.name}.{secrets.token_hex(6)}.tmp{suffix}")
        try:
            fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return temp


def _fsync_directory(directory: Path) -> None:
    """Make the rename itself durable; not possible (nor needed) on every platform, so best effort."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str | None = None) -> Iterator[Path]:
    """Yield a temp *path* beside ``path`` that replaces it only if the block finishes without an exception.

    For writers that take a file name, not a file object (OpenEXR, ffmpeg, USD). The temp file exists (empty)
    when the block starts, named ``.NAME.<random>.tmp`` + ``suffix`` (default: ``path``'s own suffix, so tools
    that pick the format from the extension see the right one). Afterwards it is fsynced and renamed over
    ``path``; on any exception (KeyboardInterrupt included) it is removed and ``path`` is untouched. Parent
    directories are created.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    temp = _reserve_temp(target, target.suffix if suffix is None else suffix)
    try:
        yield temp
        with open(temp, "rb+") as done:
            os.fsync(done.fileno())
        os.replace(temp, target)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    _fsync_directory(target.parent)


@contextmanager
def file_lock(path: str | os.PathLike[str], wait: bool = True) -> Iterator[int]:
    """Hold an exclusive OS lock on ``path`` (created, with its folder, if missing) for the block; yields its file
    descriptor. The system drops the lock when the process dies, SIGKILL included, so a killed process never
    leaves it held. ``wait=False``: BlockingIOError at once where another process holds it. Without POSIX locks
    (Windows) nothing is locked. The lock file stays afterwards (removing it would race with the next holder)."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(target, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        yield fd
    finally:
        os.close(fd)


@contextmanager
def atomic_output(path: str | os.PathLike[str]) -> Iterator[BinaryIO]:
    """Yield a binary file that replaces ``path`` only when the block finishes without an exception.

    Parent directories are created. On any exception (KeyboardInterrupt included) the temp file is removed
    and ``path`` is untouched.
    """
    with atomic_path(path, suffix="") as temp, open(temp, "wb") as f:
        yield f
        f.flush()


def save_figure(fig, path: str | os.PathLike[str], dpi: int = 100) -> Path:
    """Save a matplotlib figure as PNG atomically; returns the path."""
    with atomic_output(path) as f:
        fig.savefig(f, format="png", dpi=dpi, bbox_inches="tight")
    return Path(path)


def save_json(data: object, path: str | os.PathLike[str]) -> Path:
    """Write ``data`` as indented JSON atomically; returns the path."""
    import json

    with atomic_output(path) as f:
        f.write(json.dumps(data, indent=2).encode())
    return Path(path)
