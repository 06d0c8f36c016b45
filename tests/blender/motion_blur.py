"""Inside Blender: render an OpenVDB blob whose vel grid moves it along +x, with and without motion blur.

blender -b --factory-startup --python motion_blur.py -- FILE.vdb OUT_PREFIX
PYTHON_WITH_BPY motion_blur.py FILE.vdb OUT_PREFIX

The camera looks along +y at the blob from the side (x to the right, z up in the picture), orthographic, one metre
a pixel; the vel grid is read as metres a frame (velocity_unit FRAME, scale 1), the shutter is one frame. Writes
OUT_PREFIX_sharp.png and OUT_PREFIX_blur.png and prints "CUMULIFORM_JSON {...}" with the grids Blender found.
"""

import json
import os
import sys

import bpy

args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
vdb_path, prefix = args[:2]
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
directory, name = os.path.split(os.path.abspath(vdb_path))
bpy.ops.object.volume_import(filepath=os.path.abspath(vdb_path), directory=directory + os.sep,
                             files=[{"name": name}])
volume = bpy.context.selected_objects[0]
volume.data.grids.load()
grids = sorted(g.name for g in volume.data.grids)
volume.data.render.clipping = 0.0  # Blender's default skips voxels under 0.001
volume.data.velocity_grid = "vel"
volume.data.velocity_unit = "FRAME"
volume.data.velocity_scale = 1.0

material = bpy.data.materials.new("cloud")
material.use_nodes = True
nodes = material.node_tree.nodes
nodes.clear()
principled = nodes.new("ShaderNodeVolumePrincipled")
principled.inputs["Density"].default_value = 100.0
principled.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)  # black smoke: a clean silhouette
output = nodes.new("ShaderNodeOutputMaterial")
material.node_tree.links.new(principled.outputs["Volume"], output.inputs["Volume"])
volume.data.materials.append(material)

camera_data = bpy.data.cameras.new("camera")
camera_data.type = "ORTHO"
camera_data.ortho_scale = 120.0
camera_data.clip_end = 10000.0
camera = bpy.data.objects.new("camera", camera_data)
scene.collection.objects.link(camera)
camera.location = (0.0, -1000.0, 0.0)
camera.rotation_euler = (1.5707963267948966, 0.0, 0.0)
scene.camera = camera
scene.world = bpy.data.worlds.new("world")
scene.world.use_nodes = True
scene.world.node_tree.nodes["Background"].inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
scene.world.node_tree.nodes["Background"].inputs["Strength"].default_value = 1.0

scene.render.engine = "CYCLES"
scene.cycles.device = "CPU"
scene.cycles.samples = 32
scene.cycles.use_denoising = False
scene.render.resolution_x, scene.render.resolution_y = 120, 60
scene.render.resolution_percentage = 100
scene.view_settings.view_transform = "Standard"
scene.render.image_settings.file_format = "PNG"
scene.render.image_settings.color_depth = "16"  # a faint shadow, measured: no 8-bit steps
scene.frame_set(1)
for blur in (False, True):
    scene.render.use_motion_blur = blur
    scene.render.motion_blur_shutter = 1.0
    scene.render.filepath = os.path.abspath(f"{prefix}_{'blur' if blur else 'sharp'}.png")
    bpy.ops.render.render(write_still=True)
print("CUMULIFORM_JSON " + json.dumps({"grids": grids, "blender": bpy.app.version_string}))
