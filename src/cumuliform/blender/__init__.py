"""The Blender add-on, shipped inside the package: ``cumuliform blender-addon --out cumuliform_blender.zip``.

The add-on (``cumuliform_blender/``, package data; its modules import ``bpy`` and run only inside Blender, except
``plan``) adds a panel to Blender's 3D viewport: choose a preset or a scene file and a step range, and it runs
``cumuliform run ... --export vdb`` in a background process with its progress in the panel, then imports the
run's OpenVDB sequence as one Volume object (frame k = frame k of cumuliform's video, at its frame rate), with a
volume material of cumuliform's optical constants, and the sun, sky and camera of cumuliform's own picture, all
read from the run's exports/scene.json (``cumuliform.export.dcc``).

The zip also holds ``config.json``: the Python interpreter that made it (the add-on runs cumuliform with it, so
Blender's own Python needs nothing installed) and the preset names for the panel.
"""

from __future__ import annotations

import json
import os
import sys
import zipfile
from pathlib import Path

__all__ = ["ADDON_FOLDER", "ADDON_NAME", "write_addon_zip"]

ADDON_NAME = "cumuliform_blender"
ADDON_FOLDER = Path(__file__).resolve().parent / ADDON_NAME
"""The add-on's own folder (Blender can also load it from there: copy or link it into Blender's add-ons folder)."""


def addon_config(python: str | None = None) -> dict:
    """What the add-on needs to know about this installation of cumuliform."""
    from cumuliform import __version__
    from cumuliform.scene import preset_names

    return {"python": python or sys.executable, "cumuliform_version": __version__, "presets": list(preset_names())}


def write_addon_zip(out: str | os.PathLike[str], python: str | None = None) -> Path:
    """The add-on as a zip Blender installs (Edit > Preferences > Add-ons > Install), atomically; ``python``: the
    interpreter it runs cumuliform with (default: this one)."""
    from cumuliform.atomic import atomic_output

    target = Path(out)
    if target.suffix != ".zip":
        raise ValueError(f"the add-on file {target} must end in .zip")
    sources = sorted(p for p in ADDON_FOLDER.glob("*.py"))
    with atomic_output(target) as f, zipfile.ZipFile(f, "w", zipfile.ZIP_DEFLATED) as archive:
        for source in sources:
            member = zipfile.ZipInfo(f"{ADDON_NAME}/{source.name}", date_time=(1980, 1, 1, 0, 0, 0))
            member.compress_type = zipfile.ZIP_DEFLATED
            archive.writestr(member, source.read_bytes())
        member = zipfile.ZipInfo(f"{ADDON_NAME}/config.json", date_time=(1980, 1, 1, 0, 0, 0))
        archive.writestr(member, json.dumps(addon_config(python), indent=2))
    return target
