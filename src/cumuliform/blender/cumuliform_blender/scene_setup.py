"""Build a Blender scene from a cumuliform run's exports/scene.json: the OpenVDB sequence as one Volume object
with its material, the sun, the sky, the ground and the camera of cumuliform's own picture, the frame rate and the
frame range. Everything comes from the run's files; nothing about the view is computed here.

Works in Blender 3.4 and later (also as the ``bpy`` module).
"""

from __future__ import annotations

import json
import math
import os

import bpy
from mathutils import Matrix

from . import plan

FORMAT = "cumuliform scene"
VERSION = 1


class SceneFileError(ValueError):
    """A scene.json this add-on cannot use (one line, shown in Blender's status bar)."""


def read_scene(path: str) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            scene = json.load(f)
    except (OSError, ValueError) as error:
        raise SceneFileError(f"{path}: not a readable cumuliform scene file ({error})") from None
    if not isinstance(scene, dict) or scene.get("format") != FORMAT or scene.get("version") != VERSION:
        raise SceneFileError(f"{path}: not a cumuliform scene file of version {VERSION} (update the add-on with "
                             "'cumuliform blender-addon')")
    if not scene.get("frames"):
        raise SceneFileError(f"{path}: the run has no frames")
    return scene


def _constant_keys(target, prop: str, values: list, frames: list[int]) -> None:
    """``target.prop`` set at every frame, held until the next (constant interpolation); one value if they agree."""
    if all(v == values[0] for v in values):
        setattr(target, prop, values[0])
        return
    edit = bpy.context.preferences.edit
    before = edit.keyframe_new_interpolation_type
    edit.keyframe_new_interpolation_type = "CONSTANT"
    try:
        for frame, value in zip(frames, values):
            setattr(target, prop, value)
            target.keyframe_insert(prop, frame=frame)
    finally:
        edit.keyframe_new_interpolation_type = before


def _volume(scene: dict, folder: str, name: str):
    frames = scene["frames"]
    first = os.path.join(folder, frames[0]["file"])
    directory, file_name = os.path.split(first)
    for missing in (f["file"] for f in frames if not os.path.exists(os.path.join(folder, f["file"]))):
        raise SceneFileError(f"{os.path.join(folder, missing)} is missing: rerun cumuliform for this scene")
    bpy.ops.object.select_all(action="DESELECT")
    bpy.ops.object.volume_import(filepath=first, directory=directory + os.sep, files=[{"name": file_name}])
    obj = bpy.context.selected_objects[0]
    obj.name = name
    volume = obj.data
    volume.name = name
    volume.render.clipping = 0.0  # Blender skips voxels under 0.001 by default: most of a cloud, in kg/kg
    if scene.get("velocity"):  # while the first file is loaded: Blender accepts only the name of a grid it has seen
        volume.grids.load()
        volume.velocity_grid = scene["velocity"]["grid"]
        volume.velocity_unit = "FRAME"  # metres a frame: one frame of the video spans dt x the steps between frames
        volume.velocity_scale = float(scene["dt_s"]) * plan.step_spacing([f["step"] for f in frames])
    volume.is_sequence = True
    volume.frame_start = 1
    volume.frame_duration = len(frames)
    volume.sequence_mode = "CLIP"
    _constant_keys(volume, "frame_offset", plan.frame_offsets([f["step"] for f in frames]),
                   list(range(1, len(frames) + 1)))
    obj.data.materials.append(_material(scene, name))
    return obj


def _material(scene: dict, name: str):
    """A Principled Volume with cumuliform's optical constants: the density grid holds cloud water (kg/kg), times
    ``extinction_per_qc`` it is the extinction per metre; colour = single-scattering albedo, so scattering is
    albedo x extinction and absorption the rest. Extra grids are wired in, neutral until an artist changes them:
    ``temperature`` as the temperature attribute (blackbody intensity 0), ``level`` through a colour ramp that
    starts and ends at the albedo."""
    look = scene["material"]
    material = _node_material(f"{name} cloud")
    nodes, links = material.node_tree.nodes, material.node_tree.links
    principled = nodes.new("ShaderNodeVolumePrincipled")
    principled.location = (0, 0)
    principled.inputs["Density"].default_value = float(look["extinction_per_qc"])
    principled.inputs["Density Attribute"].default_value = look["density_grid"]
    albedo = float(look["albedo"])
    principled.inputs["Color"].default_value = (albedo, albedo, albedo, 1.0)
    principled.inputs["Absorption Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    principled.inputs["Anisotropy"].default_value = float(look.get("phase_g", 0.0))
    if "temperature" in scene["grids"]:
        principled.inputs["Temperature Attribute"].default_value = "temperature"
        principled.inputs["Blackbody Intensity"].default_value = 0.0
    if "level" in scene["grids"]:
        attribute = nodes.new("ShaderNodeAttribute")
        attribute.attribute_name = "level"
        attribute.location = (-600, 100)
        ramp = nodes.new("ShaderNodeValToRGB")
        ramp.location = (-350, 100)
        for element in ramp.color_ramp.elements:
            element.color = (albedo, albedo, albedo, 1.0)
        scale = nodes.new("ShaderNodeMath")  # levels 1..16 to the ramp's 0..1
        scale.operation = "DIVIDE"
        scale.inputs[1].default_value = 16.0
        scale.location = (-450, 300)
        links.new(attribute.outputs["Fac"], scale.inputs[0])
        links.new(scale.outputs["Value"], ramp.inputs["Fac"])
        links.new(ramp.outputs["Color"], principled.inputs["Color"])
    output = nodes.new("ShaderNodeOutputMaterial")
    output.location = (300, 0)
    links.new(principled.outputs["Volume"], output.inputs["Volume"])
    return material


def _node_material(name: str):
    """A new material with an empty node tree (Blender fills a new one with a copy of the active object's)."""
    material = bpy.data.materials.new(name)
    material.use_nodes = True
    material.node_tree.nodes.clear()
    return material


def _sun(scene: dict, name: str):
    frames = scene["frames"]
    sun = frames[0]["sun"]
    data = bpy.data.lights.new(f"{name} sun", type="SUN")
    data.energy = float(sun["strength"])  # irradiance, as cumuliform's: a white surface facing it has strength / pi
    data.color = tuple(sun["colour"])
    data.angle = math.radians(0.53)
    obj = bpy.data.objects.new(f"{name} sun", data)
    bpy.context.scene.collection.objects.link(obj)
    matrices = [Matrix(plan.sun_columns(f["sun"]["direction"])) for f in frames]
    _keyed_matrix(obj, matrices)
    return obj


def _keyed_matrix(obj, matrices: list) -> None:
    if all(m == matrices[0] for m in matrices):
        obj.matrix_world = matrices[0]
        return
    for frame, matrix in enumerate(matrices, start=1):
        obj.matrix_world = matrix
        obj.keyframe_insert("location", frame=frame)
        obj.keyframe_insert("rotation_euler", frame=frame)


def _camera(scene: dict, name: str):
    frames = scene["frames"]
    view = frames[0]["camera"]
    data = bpy.data.cameras.new(f"{name} camera")
    data.sensor_fit = "VERTICAL"
    data.angle_y = math.radians(float(view["fov_deg"]))
    extent = math.sqrt(sum((n * float(scene["grid"]["voxel_size"])) ** 2 for n in scene["grid"]["shape_xyz"]))
    data.clip_start = 1.0
    data.clip_end = 100.0 * extent  # the field is kilometres across; Blender's default ends at 100 m
    obj = bpy.data.objects.new(f"{name} camera", data)
    bpy.context.scene.collection.objects.link(obj)
    _keyed_matrix(obj, [Matrix(plan.look_at_columns(f["camera"]["position"], f["camera"]["target"],
                                                    f["camera"]["up"])) for f in frames])
    _constant_keys(data, "angle_y", [math.radians(float(f["camera"]["fov_deg"])) for f in frames],
                   list(range(1, len(frames) + 1)))
    return obj


def _world(scene: dict, name: str):
    world = bpy.data.worlds.new(f"{name} sky")
    world.use_nodes = True
    nodes = world.node_tree.nodes
    nodes.clear()
    background = nodes.new("ShaderNodeBackground")
    background.inputs["Color"].default_value = (*scene["sky"]["colour"], 1.0)
    background.inputs["Strength"].default_value = float(scene["sky"]["strength"])
    world.node_tree.links.new(background.outputs["Background"], nodes.new("ShaderNodeOutputWorld").inputs["Surface"])
    return world


def _ground(scene: dict, name: str):
    """A Lambertian plane at z = 0 under the whole field, as cumuliform's ground."""
    size = 100.0 * float(scene["grid"]["voxel_size"]) * max(scene["grid"]["shape_xyz"])
    mesh = bpy.data.meshes.new(f"{name} ground")
    h = size / 2
    mesh.from_pydata([(-h, -h, 0.0), (h, -h, 0.0), (h, h, 0.0), (-h, h, 0.0)], [], [(0, 1, 2, 3)])
    material = _node_material(f"{name} ground")
    nodes = material.node_tree.nodes
    diffuse = nodes.new("ShaderNodeBsdfDiffuse")  # Lambertian, as cumuliform's ground
    diffuse.inputs["Color"].default_value = (*scene["ground"]["albedo"], 1.0)
    material.node_tree.links.new(diffuse.outputs["BSDF"], nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    mesh.materials.append(material)
    obj = bpy.data.objects.new(f"{name} ground", mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def import_run(scene_file: str, ground: bool = True) -> dict:
    """Set up the current Blender scene for a run; returns what was made (object names, frames)."""
    scene = read_scene(scene_file)
    folder = os.path.dirname(os.path.abspath(scene_file))
    name = scene["scene"]
    volume = _volume(scene, folder, name)
    sun = _sun(scene, name)
    camera = _camera(scene, name)
    target = bpy.context.scene
    target.camera = camera
    target.world = _world(scene, name)
    made = {"volume": volume.name, "sun": sun.name, "camera": camera.name}
    if ground and scene.get("ground"):
        made["ground"] = _ground(scene, name).name
    view = scene["frames"][0]["camera"]
    target.render.resolution_x, target.render.resolution_y = int(view["width"]), int(view["height"])
    target.render.resolution_percentage = 100
    target.render.pixel_aspect_x = target.render.pixel_aspect_y = 1.0
    target.render.fps, target.render.fps_base = int(scene["fps"]), 1.0
    target.frame_start, target.frame_end = 1, len(scene["frames"])
    target.frame_set(len(scene["frames"]))
    target.render.engine = "CYCLES"
    target.cycles.volume_bounces = max(target.cycles.volume_bounces, 8)  # clouds are white by multiple scattering
    target.view_settings.exposure = math.log2(float(scene["exposure"]))
    made["frames"] = len(scene["frames"])
    return made
