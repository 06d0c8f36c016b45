"""The add-on's panel, settings and operators (bpy)."""

from __future__ import annotations

import os
import re

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from . import plan, scene_setup

ADDON = __package__
CONFIG = plan.read_config(os.path.dirname(__file__))
TIMER_S = 0.25


def _presets(self, context):
    return [(name, name, f"cumuliform's preset {name}") for name in CONFIG.get("presets", [])] or [
        ("fig6", "fig6", "cumuliform's preset fig6")]


class CumuliformPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON

    python: StringProperty(
        name="Python with cumuliform", subtype="FILE_PATH", default=CONFIG.get("python", ""),
        description="The Python interpreter of the environment cumuliform is installed in (set when the add-on "
                    "was made with 'cumuliform blender-addon')")

    def draw(self, context):
        self.layout.prop(self, "python")


class CumuliformSettings(bpy.types.PropertyGroup):
    source: EnumProperty(name="Scene", items=[("PRESET", "Preset", "One of cumuliform's presets (the paper's "
                                                                   "figures)"),
                                              ("FILE", "Scene file", "A cumuliform scene file (.toml)")])
    preset: EnumProperty(name="Preset", items=_presets)
    scene_file: StringProperty(name="Scene file", subtype="FILE_PATH", description="A cumuliform scene (.toml)")
    out_dir: StringProperty(name="Output folder", subtype="DIR_PATH", default="//cumuliform",
                            description="Where the run goes (a folder per scene); // is the .blend file's folder")
    first_step: IntProperty(name="First step", default=-1, min=-1,
                            description="First simulation step to export (-1: the scene's own start)")
    last_step: IntProperty(name="Last step", default=-1, min=-1,
                           description="Last simulation step to export (-1: the scene's last)")
    every: IntProperty(name="Every", default=1, min=1,
                       description="Export every N-th step (1: every step, a smooth sequence)")
    velocity: BoolProperty(name="Velocity (motion blur)", default=True,
                           description="Export the vel grid, for Cycles' volume motion blur")
    temperature: BoolProperty(name="Temperature", default=False, description="Export the temperature grid (K)")
    level: BoolProperty(name="Level", default=False, description="Export the recursion level grid")
    half: BoolProperty(name="Half floats", default=False, description="Store the grids as half floats")
    overwrite: BoolProperty(name="Overwrite", default=False,
                            description="Redo a run whose folder holds another run's files")
    ground: BoolProperty(name="Ground plane", default=True, description="Add cumuliform's ground at z = 0")
    status: StringProperty(name="Status", default="")
    progress: FloatProperty(name="Progress", default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    running: BoolProperty(default=False)


def _scene_argument(settings) -> tuple[str, str]:
    """(the scene argument of cumuliform run, the run's folder name)."""
    if settings.source == "PRESET":
        return settings.preset, settings.preset
    path = bpy.path.abspath(settings.scene_file)
    return path, os.path.splitext(os.path.basename(path))[0]


def _out_dir(settings, name: str) -> str:
    base = settings.out_dir
    if base.startswith("//") and not bpy.data.filepath:
        base = os.path.join(bpy.app.tempdir or os.path.expanduser("~"), "cumuliform")
    return os.path.join(bpy.path.abspath(base), re.sub(r"[^\w.-]", "_", name))


def _command(context) -> tuple[list[str], str]:
    settings = context.scene.cumuliform
    python = context.preferences.addons[ADDON].preferences.python or CONFIG.get("python", "")
    if not python or not os.path.exists(python):
        raise scene_setup.SceneFileError("set the Python with cumuliform in the add-on's preferences (Edit > "
                                         "Preferences > Add-ons > cumuliform clouds)")
    scene, name = _scene_argument(settings)
    if settings.source == "FILE" and not os.path.isfile(scene):
        raise scene_setup.SceneFileError(f"scene file {scene!r} does not exist")
    out = _out_dir(settings, name)
    grids = [g for g, on in (("velocity", settings.velocity), ("temperature", settings.temperature),
                             ("level", settings.level)) if on]
    return plan.run_command(python, scene, out, settings.first_step, settings.last_step, settings.every, grids,
                            settings.half, settings.overwrite), out


def _import(context, out: str) -> dict:
    made = scene_setup.import_run(os.path.join(out, "exports", "scene.json"), ground=context.scene.cumuliform.ground)
    context.scene.cumuliform.status = f"imported {made['frames']} frames from {out}"
    return made


class CUMULIFORM_OT_run(bpy.types.Operator):
    """Run cumuliform on the scene in a background process, then import its cloud, sun and camera"""

    bl_idname = "cumuliform.run"
    bl_label = "Simulate and import"

    _run = None
    _timer = None
    _out = ""

    def execute(self, context):
        try:
            command, self._out = _command(context)
        except scene_setup.SceneFileError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        settings = context.scene.cumuliform
        settings.status, settings.progress = "starting: " + " ".join(command[3:]), 0.0
        self._run = plan.BackgroundRun(command).start()
        if bpy.app.background:  # no event loop to drive a modal operator: wait here, printing the progress
            return self._finish(context, self._run.wait(), progress_lines=True)
        settings.running = True
        wm = context.window_manager
        wm.progress_begin(0.0, 1.0)
        self._timer = wm.event_timer_add(TIMER_S, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        settings = context.scene.cumuliform
        if event.type == "ESC":
            self._run.cancel()
            self._stop(context)
            settings.status = "cancelled"
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        progress = self._run.progress
        settings.progress, settings.status = progress.fraction, progress.text()
        context.window_manager.progress_update(progress.fraction)
        for area in context.screen.areas:
            area.tag_redraw()
        code = self._run.poll()
        if code is None:
            return {"PASS_THROUGH"}
        self._stop(context)
        return self._finish(context, code)

    def _stop(self, context) -> None:
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.scene.cumuliform.running = False

    def _finish(self, context, code: int, progress_lines: bool = False):
        settings = context.scene.cumuliform
        if progress_lines:
            print(f"cumuliform: {self._run.progress.text()}, exit status {code}")
        if code != 0:
            settings.status = self._run.error()
            self.report({"ERROR"}, settings.status)
            return {"CANCELLED"}
        settings.progress = 1.0
        try:
            _import(context, self._out)
        except scene_setup.SceneFileError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        self.report({"INFO"}, settings.status)
        return {"FINISHED"}


class CUMULIFORM_OT_import(bpy.types.Operator):
    """Import a finished cumuliform run (its exports/scene.json): the cloud, its material, the sun and the camera"""

    bl_idname = "cumuliform.import_run"
    bl_label = "Import run"

    filepath: StringProperty(subtype="FILE_PATH")
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        try:
            made = scene_setup.import_run(self.filepath, ground=context.scene.cumuliform.ground)
        except scene_setup.SceneFileError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        self.report({"INFO"}, f"imported {made['frames']} frames")
        return {"FINISHED"}


class CUMULIFORM_PT_panel(bpy.types.Panel):
    bl_label = "cumuliform"
    bl_idname = "CUMULIFORM_PT_panel"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Cumuliform"

    def draw(self, context):
        settings = context.scene.cumuliform
        layout = self.layout
        layout.prop(settings, "source", expand=True)
        layout.prop(settings, "preset" if settings.source == "PRESET" else "scene_file")
        layout.prop(settings, "out_dir")
        row = layout.row(align=True)
        row.prop(settings, "first_step")
        row.prop(settings, "last_step")
        layout.prop(settings, "every")
        column = layout.column(heading="Grids")
        for name in ("velocity", "temperature", "level", "half"):
            column.prop(settings, name)
        layout.prop(settings, "ground")
        layout.prop(settings, "overwrite")
        row = layout.row()
        row.enabled = not settings.running
        row.operator(CUMULIFORM_OT_run.bl_idname, icon="PLAY")
        layout.operator(CUMULIFORM_OT_import.bl_idname, icon="IMPORT")
        if settings.running or settings.status:
            layout.prop(settings, "progress", text=settings.status or "progress", slider=True)


CLASSES = (CumuliformPreferences, CumuliformSettings, CUMULIFORM_OT_run, CUMULIFORM_OT_import, CUMULIFORM_PT_panel)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.cumuliform = PointerProperty(type=CumuliformSettings)


def unregister():
    del bpy.types.Scene.cumuliform
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
