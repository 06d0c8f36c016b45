"""A run's output folder: the manifest of finished files, the lock that keeps two runs out of one folder, and the
clean-up of what a killed run left behind.

Every file is written atomically (``cumuliform.atomic``), so a killed run leaves complete files and hidden temp
files, never a torn output. The manifest says which files are finished: a file counts only if it is listed with
its SHA-256 and still has those bytes, so a rerun recomputes what is missing, damaged or was renamed into place
after the manifest last saw it. The manifest also records what made the files (the scene, the render settings,
the frame format version): a rerun into a folder made from anything else is refused with a message naming the
difference, and ``overwrite`` replaces that folder's files instead (docs/reproduction.md, section 6).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Mapping
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cumuliform.atomic import atomic_output, file_lock, save_json

MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1
LOCK_NAME = ".cumuliform.lock"
TEMP_FILE = re.compile(r"^\..+\.[0-9a-f]{12}\.tmp(\.[A-Za-z0-9]+)?$")
"""The names ``cumuliform.atomic`` gives its temp files: ``.NAME.<12 hex>.tmp`` plus an optional suffix."""


class OutputFolderError(ValueError):
    """The output folder holds another run's files, or another run is writing to it."""


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def sweep_temp_files(folder: Path) -> list[Path]:
    """Remove the temp files a killed writer left under ``folder`` (only names of ``cumuliform.atomic``'s pattern);
    returns them. Safe only while this run holds the folder's lock."""
    removed = []
    for path in folder.rglob(".*"):
        if path.is_file() and TEMP_FILE.match(path.name):
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


class OutputLock:
    """An exclusive lock on an output folder for the life of a run (``atomic.file_lock``: a killed run never leaves
    the folder locked)."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / LOCK_NAME
        self._held = ExitStack()

    def __enter__(self) -> "OutputLock":
        try:
            fd = self._held.enter_context(file_lock(self.path, wait=False))
        except BlockingIOError:
            with open(self.path, "rb") as f:
                holder = f.read(64).decode(errors="replace").strip() or "another process"
            raise OutputFolderError(f"{self.path.parent}: another cumuliform run (pid {holder}) is writing to this "
                                    "folder; wait for it or choose another --out") from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        return self

    def __exit__(self, *exc: object) -> None:
        self._held.close()


@dataclass
class Manifest:
    """Finished files of one output folder, by path relative to it: {"sha256", "bytes", "options"}.

    ``made_from``: what made them ({"scene": ..., "render": ..., "frame_format": ...}); ``options``: per file, the
    settings of its kind that change its bytes but not the scene's (e.g. OpenVDB half floats)."""

    folder: Path
    made_from: dict[str, Any]
    files: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def path(self) -> Path:
        return self.folder / MANIFEST_NAME

    @classmethod
    def open(cls, folder: Path, made_from: Mapping[str, Any], overwrite: bool = False) -> "Manifest":
        """The folder's manifest for a run made from ``made_from``: the existing one if it matches, a new empty one
        if there is none. One from another scene, other render settings or another frame format is an
        ``OutputFolderError``; with ``overwrite`` its files are deleted and a new manifest begins."""
        made_from = json.loads(json.dumps(made_from))  # the form it takes on disk: lists, not tuples
        path = folder / MANIFEST_NAME
        if not path.exists():
            return cls(folder, made_from)
        try:
            stored = json.loads(path.read_text())
            old_from, old_files = stored["made_from"], stored["files"]
            if stored.get("manifest_version") != MANIFEST_VERSION or not isinstance(old_files, dict):
                raise ValueError(f"manifest_version {stored.get('manifest_version')!r}")
        except (ValueError, KeyError, TypeError) as error:
            if overwrite:
                return cls(folder, made_from)
            raise OutputFolderError(f"{path}: not a cumuliform manifest ({error}); delete it, or rerun with "
                                    "--overwrite to start this folder afresh") from None
        if old_from == made_from:
            return cls(folder, made_from, {} if overwrite else old_files)
        if not overwrite:
            difference = describe_difference(old_from, made_from)
            raise OutputFolderError(f"{folder} holds the output of another run ({difference}); rerun with "
                                    "--overwrite to replace it, or choose another --out")
        for name in old_files:
            (folder / name).unlink(missing_ok=True)
        path.unlink()
        return cls(folder, made_from)

    def finished(self, name: str, options: str = "") -> bool:
        """Whether ``name`` is listed with these options and the file on disk still has the listed bytes."""
        entry = self.files.get(name)
        if entry is None or entry.get("options", "") != options:
            return False
        path = self.folder / name
        try:
            return path.stat().st_size == entry["bytes"] and sha256_file(path) == entry["sha256"]
        except OSError:
            return False

    def record(self, name: str, data: bytes, options: str = "") -> None:
        self.files[name] = {"sha256": sha256_bytes(data), "bytes": len(data), "options": options}

    def record_file(self, name: str, options: str = "") -> None:
        """List a file already written into the folder (hashed as it streams: a PLY cache can be 100 MB)."""
        path = self.folder / name
        self.files[name] = {"sha256": sha256_file(path), "bytes": path.stat().st_size, "options": options}

    def write_file(self, name: str, data: bytes, options: str = "") -> None:
        """Write ``data`` to ``name`` atomically and list it (for files computed elsewhere, e.g. a Dask worker)."""
        with atomic_output(self.folder / name) as f:
            f.write(data)
        self.record(name, data, options)

    def save(self) -> None:
        save_json({"manifest_version": MANIFEST_VERSION, "made_from": self.made_from,
                   "files": dict(sorted(self.files.items()))}, self.path)


def describe_difference(old: Mapping[str, Any], new: Mapping[str, Any]) -> str:
    """A short account of how two ``made_from`` records differ, e.g. "render settings: view 'side' -> 'above'"."""
    parts = []
    if old.get("frame_format") != new.get("frame_format"):
        parts.append(f"frame format version {old.get('frame_format')} -> {new.get('frame_format')} (another "
                     "cumuliform version)")
    for key, what in (("scene", "scene"), ("render", "render settings")):
        changes = _changed_keys(old.get(key), new.get(key))
        if changes:
            parts.append(f"{what}: {', '.join(changes[:3])}{', ...' if len(changes) > 3 else ''}")
    return "; ".join(parts) or "other settings"


def _changed_keys(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        changes = []
        for key in sorted(set(old) | set(new), key=str):
            changes += _changed_keys(old.get(key), new.get(key), f"{prefix}{key}.")
        return changes
    if old == new:
        return []
    return [f"{prefix.rstrip('.')} {old!r} -> {new!r}"]
