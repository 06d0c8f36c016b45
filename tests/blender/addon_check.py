"""Inside Blender: install cumuliform's add-on, run a scene through its operator, render, and report.

blender -b --factory-startup --python addon_check.py -- ADDON.zip SCENE.toml OUT_DIR RESULT_PREFIX FIRST LAST EVERY
PYTHON_WITH_BPY addon_check.py ADDON.zip SCENE.toml OUT_DIR RESULT_PREFIX FIRST LAST EVERY   (the bpy module)

Renders the last frame with Cycles (RESULT_PREFIX_cloud.png), the same without the volume (_empty.png) and with
motion blur (_blur.png), and prints one line "CUMULIFORM_JSON {...}": what the add-on made (objects, grids, the
file Blender loads at each frame, camera, sun, frame rate, velocity settings). The test judges; this measures.
"""

import json
import math
import os
import sys

import bpy

args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
addon_zip, scene_file, out_dir, prefix = args[:4]
first, last, every = (int(a) for a in args[4:7])

bpy.ops.wm.read_factory_settings(use_empty=True)
for obj in list(bpy.data.objects):
    bpy.data.objects.remove(obj, do_unlink=True)
bpy.ops.preferences.addon_install(filepath=os.path.abspath(addon_zip), overwrite=True)
bpy.ops.preferences.addon_enable(module="cumuliform_blender")

settings = bpy.context.scene.cumuliform
settings.source = "FILE"
settings.scene_file = os.path.abspath(scene_file)
settings.out_dir = os.path.abspath(out_dir)
settings.first_step, settings.last_step, settings.every = first, last, every
settings.velocity = True
settings.temperature = True
settings.ground = True
result = bpy.ops.cumuliform.run()

scene = bpy.context.scene
volumes = [o for o in scene.objects if o.type == "VOLUME"]
report = {"operator": sorted(result), "status": settings.status, "blender": bpy.app.version_string,
          "objects": sorted((o.type, o.name) for o in scene.objects), "fps": scene.render.fps,
          "fps_base": scene.render.fps_base, "frame_range": [scene.frame_start, scene.frame_end],
          "resolution": [scene.render.resolution_x, scene.render.resolution_y]}
if volumes:
    volume = volumes[0]
    data = volume.data
    report["volume"] = {"is_sequence": data.is_sequence, "frame_start": data.frame_start,
                        "frame_duration": data.frame_duration, "velocity_grid": data.velocity_grid,
                        "velocity_unit": data.velocity_unit, "velocity_scale": data.velocity_scale,
                        "materials": [m.name for m in data.materials]}
    files = {}
    for frame in range(scene.frame_start, scene.frame_end + 1):
        scene.frame_set(frame)
        evaluated = volume.evaluated_get(bpy.context.evaluated_depsgraph_get())
        evaluated.data.grids.load()
        files[frame] = {"file": os.path.basename(evaluated.data.grids.frame_filepath),
                        "grids": sorted(g.name for g in evaluated.data.grids)}
    report["frames"] = files
    nodes = data.materials[0].node_tree.nodes
    principled = next(n for n in nodes if n.bl_idname == "ShaderNodeVolumePrincipled")
    report["material"] = {"density": principled.inputs["Density"].default_value,
                          "density_attribute": principled.inputs["Density Attribute"].default_value,
                          "temperature_attribute": principled.inputs["Temperature Attribute"].default_value}
camera = scene.camera
report["camera"] = {"location": list(camera.matrix_world.translation),
                    "forward": list(camera.matrix_world.to_3x3() @ __import__("mathutils").Vector((0, 0, -1))),
                    "fov_y_deg": math.degrees(camera.data.angle_y), "sensor_fit": camera.data.sensor_fit}
sun = next(o for o in scene.objects if o.type == "LIGHT")
report["sun"] = {"toward": list(sun.matrix_world.to_3x3() @ __import__("mathutils").Vector((0, 0, 1))),
                 "energy": sun.data.energy}

if volumes:
    scene.frame_set(scene.frame_end)
    for obj in scene.objects:  # the comparison is of the cloud alone: no ground in the pictures
        if obj.type == "MESH":
            obj.hide_render = True
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 16
    scene.cycles.use_denoising = False
    scene.cycles.volume_bounces = 2
    scene.view_settings.view_transform = "Standard"
    scene.render.image_settings.file_format = "PNG"
    for name, hidden, blur in (("cloud", False, False), ("empty", True, False), ("blur", False, True)):
        volumes[0].hide_render = hidden
        scene.render.use_motion_blur = blur
        scene.render.motion_blur_shutter = 1.0
        scene.render.filepath = os.path.abspath(f"{prefix}_{name}.png")
        bpy.ops.render.render(write_still=True)
# Import run on the same run with a ground: its plane's material is a diffuse surface of the ground's albedo
if volumes:
    run_scene_file = os.path.join(os.path.abspath(out_dir), os.path.splitext(os.path.basename(scene_file))[0],
                                  "exports", "scene.json")
    with open(run_scene_file) as f:
        described = json.load(f)
    described["ground"] = {"albedo": [0.1, 0.2, 0.3]}
    with_ground = os.path.join(os.path.dirname(run_scene_file), "with_ground.json")
    with open(with_ground, "w") as f:
        json.dump(described, f)
    before = set(bpy.data.objects)
    bpy.ops.cumuliform.import_run(filepath=with_ground)
    made = {o.type: o for o in set(bpy.data.objects) - before}
    ground = made["MESH"]
    nodes = ground.data.materials[0].node_tree.nodes
    report["ground"] = {"z": [v.co.z for v in ground.data.vertices], "nodes": sorted(n.bl_idname for n in nodes),
                        "colour": list(next(n for n in nodes if n.bl_idname == "ShaderNodeBsdfDiffuse")
                                       .inputs["Color"].default_value)[:3]}
    report["world_nodes"] = sorted(n.bl_idname for n in bpy.context.scene.world.node_tree.nodes)
print("CUMULIFORM_JSON " + json.dumps(report))
