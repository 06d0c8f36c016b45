"""The add-on's plain-Python part (no bpy, no cumuliform): the command it runs, the progress it reads, the frame
mapping it sets up, the camera and sun orientations. Importable outside Blender, so cumuliform's tests check it.

Frames: Blender frame k (1, 2, ...) is frame k of cumuliform's video, which shows simulation step ``steps[k-1]``
from the file ``NAME.<step>.vdb``. Blender's volume sequence loads, at frame k, the file whose number is
``k - frame_start + 1 + frame_offset``; with ``frame_start`` 1 the offset is ``steps[k-1] - k``: one constant when
every step was rendered, else a value per frame (keyframed, constant interpolation).
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field

CONFIG_NAME = "config.json"
"""Beside this module in the zip: the Python that has cumuliform (``python``) and the preset names."""

_TQDM = re.compile(r"(?P<phase>[A-Za-z][\w ]*?):\s+(?P<percent>\d+)%\|[^|]*\|\s*(?P<done>\d+)/(?P<total>\d+)")


def read_config(folder: str) -> dict:
    """The config.json written beside the add-on when it was packed (empty when missing)."""
    try:
        with open(os.path.join(folder, CONFIG_NAME), encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}


def run_command(python: str, scene: str, out: str, first_step: int, last_step: int, every: int,
                grids: Sequence[str], half: bool, overwrite: bool) -> list[str]:
    """The cumuliform command line of a run for Blender: the OpenVDB sequence (density and ``grids``) and its
    scene.json; steps ``first_step``..``last_step`` (-1: the scene's own), every ``every``-th."""
    command = [python, "-m", "cumuliform.cli", "run", scene, "--out", out, "--export", "vdb", "--no-gif"]
    if first_step >= 0 or last_step >= 0:
        command += ["--frames", f"{first_step if first_step >= 0 else ''}:{last_step if last_step >= 0 else ''}"]
    if every >= 1:
        command += ["--every", str(every)]
    if grids:
        command += ["--vdb-grids", ",".join(grids)]
    if half:
        command.append("--half")
    if overwrite:
        command.append("--overwrite")
    return command


@dataclass
class Progress:
    """The latest progress a run reported: phase ("primitive", "genealogy", "render"), done and total."""

    phase: str = "starting"
    done: int = 0
    total: int = 0

    @property
    def fraction(self) -> float:
        """Of the whole run, roughly: the simulation first (a tenth), then the frames."""
        share = self.done / self.total if self.total else 0.0
        return 0.1 * share if self.phase != "render" else 0.1 + 0.9 * share

    def text(self) -> str:
        return f"{self.phase} {self.done}/{self.total}" if self.total else self.phase


def parse_progress(text: str, progress: Progress) -> Progress:
    """The progress after ``text`` (cumuliform's progress bars, as they write to a pipe: updates separated by
    carriage returns)."""
    for chunk in re.split(r"[\r\n]", text):
        match = _TQDM.search(chunk)
        if match:
            progress = Progress(match["phase"].strip(), int(match["done"]), int(match["total"]))
    return progress


@dataclass
class BackgroundRun:
    """A cumuliform run in another process; its output is read on threads, so Blender never waits on a pipe."""

    command: list[str]
    progress: Progress = field(default_factory=Progress)
    lines: list[str] = field(default_factory=list)
    _process: subprocess.Popen | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def start(self) -> "BackgroundRun":
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONHOME", "PYTHONPATH")}  # not Blender's
        self._process = subprocess.Popen(self.command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
        for stream in (self._process.stdout, self._process.stderr):
            threading.Thread(target=self._read, args=(stream,), daemon=True).start()
        return self

    def _read(self, stream) -> None:
        for raw in iter(lambda: stream.read1(4096), b""):
            text = raw.decode("utf-8", "replace")
            with self._lock:
                self.progress = parse_progress(text, self.progress)
                self.lines += [line for line in re.split(r"[\r\n]", text) if line.strip() and not _TQDM.search(line)]

    def poll(self) -> int | None:
        """The exit status once finished, else None."""
        return None if self._process is None else self._process.poll()

    def wait(self) -> int:
        return self._process.wait()

    def cancel(self) -> None:
        if self._process is not None and self._process.poll() is None:
            self._process.terminate()

    def error(self) -> str:
        """The run's one-line error, or its last words."""
        with self._lock:
            errors = [line for line in self.lines if "error:" in line]
            return (errors or self.lines or ["cumuliform stopped without a message"])[-1].strip()


def frame_offsets(steps: Sequence[int]) -> list[int]:
    """Blender's volume ``frame_offset`` at frames 1, 2, ... so that frame k loads the file of ``steps[k-1]``."""
    return [int(step) - k for k, step in enumerate(steps, start=1)]


def step_spacing(steps: Sequence[int]) -> int:
    """Steps between consecutive frames (the commonest spacing; 1 for a single frame)."""
    gaps = [b - a for a, b in zip(steps, steps[1:])]
    return max(set(gaps), key=gaps.count) if gaps else 1


def _sub(a, b):
    return [x - y for x, y in zip(a, b)]


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _unit(a):
    n = math.sqrt(sum(x * x for x in a))
    return [x / n for x in a]


def look_at_columns(position, target, up) -> list[list[float]]:
    """The 4x4 world matrix (rows of a column-vector matrix, Blender's convention) of a camera at ``position``
    looking at ``target`` with ``up`` toward the top of the picture: Blender's cameras look along local -z, +y up
    (cumuliform's pinhole, render/camera.py, in Blender's terms)."""
    forward = _unit(_sub(target, position))
    right = _unit(_cross(forward, up))
    true_up = _cross(right, forward)
    back = [-x for x in forward]
    return [[right[i], true_up[i], back[i], position[i]] for i in range(3)] + [[0.0, 0.0, 0.0, 1.0]]


def sun_columns(direction) -> list[list[float]]:
    """The world matrix of a sun lamp (which shines along its local -z) whose light comes from ``direction``."""
    d = _unit(direction)
    up = [0.0, 0.0, 1.0] if abs(d[2]) < 0.999 else [0.0, 1.0, 0.0]
    return look_at_columns([0.0, 0.0, 0.0], [-x for x in d], up)
