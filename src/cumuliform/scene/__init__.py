"""Scene files (TOML, checked): everything one hybrid simulation needs, and the paper's figures as presets.

A scene file has the tables ``[scene]``, ``[map]``, ``[atmosphere]``, ``[mapping]``, ``[primitive]``, ``[render]``
and ``[paper]``; every key has a default, so an empty file is a valid scene. ``docs/scenes.md`` is the reference of
every key and every limit; ``reference_markdown()`` generates it from the declarations and a test keeps it current.

Public API::

    scene = load_scene("fig6")                # a preset name, or a path to a .toml file
    scene = load_scene("my_scene.toml")
    density = scene.density_map()             # float64 (ny, nx), map[iy, ix], values in [0, 1]
    list_presets()                            # [Scene, ...] of the paper's figures, sorted by figure
    text = scene_to_toml(scene)               # a complete scene file: load(write(s)) == s
    preset_text("fig8")                       # the preset's own file, with its comments

The package, by job:

* ``schema``: the tables. ``MapSpec``, ``PaperReference`` and ``Scene`` here, ``AtmosphereParams``,
  ``MappingParams``, ``PrimitiveParams`` and ``RenderParams`` in their stage modules, each declared once with
  ``cumuliform.declare`` (keys, defaults, meanings, units, allowed values, rules); ``Scene``'s rules are the
  checks across tables. The stage modules never import this package.
* ``reading``: file reading, TOML parse errors, the file's shape (pydantic models generated from the
  declarations), preset lookup, and ``SceneError``: one line naming file, [table] key, value and what is allowed.
* ``writing``: the TOML writer and the Markdown reference, both from the declarations' descriptions.

Adding a table: declare its dataclass (``class SkyParams(Declared, table="sky")`` with ``key`` fields) and add one
line to ``Scene``: ``sky: SkyParams = table(SkyParams)``. Reading, writing, the docs and the checks follow.

Seeds: ``[scene] seed`` is the master seed (the run seeds the vapour generation from it); ``[map] seed`` and
``[mapping] seed`` default to it, and ``[primitive] seed`` keeps the primitive's default so that every scene
shares one cached primitive set.
"""

from cumuliform.scene.reading import (
    SceneError, list_presets, load_scene, parse_scene, preset_names, preset_path, preset_text,
)
from cumuliform.scene.schema import MAP_KINDS, TABLES, MapSpec, PaperReference, Scene
from cumuliform.scene.writing import EXAMPLE_SCENE, reference_markdown, scene_to_toml

__all__ = [
    "EXAMPLE_SCENE", "MAP_KINDS", "MapSpec", "PaperReference", "Scene", "SceneError", "TABLES", "list_presets",
    "load_scene", "parse_scene", "preset_names", "preset_path", "preset_text", "reference_markdown", "scene_to_toml",
]
