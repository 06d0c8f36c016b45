"""The page's "Render animation": the normal ``cumuliform run`` of the scene on screen, in a child process.

A child process, not a thread of the server: the run keeps its own Numba threads and memory, the preview stays
responsive while it renders (the two share the cores), and a run that fails or is cancelled cannot take the server
with it. The scene is saved into the output folder first (``scene.toml``, and its map picture), so the folder says
what made it and the same command reruns it. Progress comes from the run's manifest, which lists each frame once
its files are complete (``cumuliform.outputs``): frames done of the frames the scene renders.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

from cumuliform.export.images import PngOutput
from cumuliform.outputs import MANIFEST_NAME

__all__ = ["RESULT_FILES", "RenderJob"]

RESULT_FILES = ("animation.mp4", "animation.gif", "contact_sheet.png")
"""What a finished run offers the page, by name in its output folder."""


class RenderJob:
    """One ``cumuliform run SCENE --out FOLDER`` and what the page says about it."""

    def __init__(self, scene_file: Path, out: Path, scene_tables: dict[str, Any], steps: list[int],
                 overwrite: bool = False) -> None:
        self.out = out
        self.steps = steps
        self._scene = json.loads(json.dumps(scene_tables))  # as the manifest stores it
        self.command = [sys.executable, "-m", "cumuliform.cli", "run", str(scene_file), "--out", str(out),
                        "--quiet", *(["--overwrite"] if overwrite else [])]
        self.log = out / ".preview-run.log"
        self.cancelled = False
        with open(self.log, "wb") as log:
            self.process = subprocess.Popen(self.command, stdin=subprocess.DEVNULL, stdout=log,
                                            stderr=subprocess.STDOUT)

    @property
    def shown_command(self) -> str:
        """The command as a person would type it."""
        return " ".join(["cumuliform", *self.command[3:]])

    def frames_done(self) -> int:
        """Frames of this scene the run's manifest lists as finished (0 before it lists any of this scene's)."""
        try:
            manifest = json.loads((self.out / MANIFEST_NAME).read_text())
            if manifest["made_from"]["scene"] != self._scene:
                return 0
            files = manifest["files"]
        except (OSError, ValueError, KeyError, TypeError):
            return 0
        return sum(PngOutput.path(step) in files for step in self.steps)

    def status(self) -> dict[str, Any]:
        """{"state": running | done | failed | cancelled, "phase", "done", "total", "error", "files", "command"}."""
        code = self.process.poll()
        done, total = self.frames_done(), len(self.steps)
        if code is None:
            state = "running"
            phase = "simulating" if done == 0 else ("rendering frames" if done < total else "writing the video")
        else:
            state = "done" if code == 0 else ("cancelled" if self.cancelled else "failed")
            phase = state
        error = None
        if state == "failed":
            lines = [line for line in self.log.read_text(errors="replace").splitlines() if line.strip()]
            errors = [line for line in lines if line.startswith("cumuliform: error:")]
            error = (errors or lines or [f"cumuliform run exited with status {code}"])[-1]
        files = [name for name in RESULT_FILES if (self.out / name).is_file()] if state == "done" else []
        return {"state": state, "phase": phase, "done": done, "total": total, "error": error, "files": files,
                "out": str(self.out), "command": self.shown_command}

    def cancel(self) -> None:
        """Stop the run (it resumes from its finished frames when started again)."""
        if self.process.poll() is None:
            self.cancelled = True
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
