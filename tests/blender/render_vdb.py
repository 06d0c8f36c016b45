"""Run inside Blender: import an OpenVDB file, give it a Principled Volume, render with Cycles on the CPU.

blender -b --factory-startup --python render_vdb.py -- FILE.vdb OUT.png
PYTHON_WITH_BPY render_vdb.py FILE.vdb OUT.png   (the bpy module)
Prints one JSON line: the grids Blender found and the bounding box of the volume object.
"""

import json
import os
import sys

import bpy

args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
vdb_path, out_path = args[:2]
scene = bpy.context.scene
for obj in list(scene.objects):
    bpy.data.objects.remove(obj, do_unlink=True)

directory, name = os.path.split(os.path.abspath(vdb_path))
bpy.ops.object.volume_import(filepath=os.path.abspath(vdb_path), directory=directory, files=[{"name": name}])
volume = bpy.context.selected_objects[0]
volume.data.grids.load()
grids = [g.name for g in volume.data.grids]

material = bpy.data.materials.new("cloud")
material.use_nodes = True
nodes = material.node_tree.nodes
nodes.clear()
principled = nodes.new("ShaderNodeVolumePrincipled")
principled.inputs["Density"].default_value = 20.0  # the grid holds cloud water in kg/kg (~1e-3)
output = nodes.new("ShaderNodeOutputMaterial")
material.node_tree.links.new(principled.outputs["Volume"], output.inputs["Volume"])
volume.data.materials.append(material)

corners = [volume.matrix_world @ __import__("mathutils").Vector(c) for c in volume.bound_box]
lo = [min(c[i] for c in corners) for i in range(3)]
hi = [max(c[i] for c in corners) for i in range(3)]
centre = [(a + b) / 2 for a, b in zip(lo, hi)]
size = max(b - a for a, b in zip(lo, hi))

camera_data = bpy.data.cameras.new("camera")
camera_data.clip_end = 100 * size
camera = bpy.data.objects.new("camera", camera_data)
scene.collection.objects.link(camera)
camera.location = (centre[0], centre[1] - 2.5 * size, centre[2])
camera.rotation_euler = (1.5708, 0.0, 0.0)
scene.camera = camera
sun_data = bpy.data.lights.new("sun", type="SUN")
sun_data.energy = 5.0
sun = bpy.data.objects.new("sun", sun_data)
sun.rotation_euler = (0.6, 0.2, 0.5)
scene.collection.objects.link(sun)

scene.render.engine = "CYCLES"
scene.cycles.device = "CPU"
scene.cycles.samples = 4
scene.cycles.use_denoising = False
scene.cycles.volume_bounces = 1
scene.render.resolution_x, scene.render.resolution_y = 80, 60
scene.render.resolution_percentage = 100
scene.view_settings.view_transform = "Standard"
scene.world = bpy.data.worlds.new("world")
scene.world.color = (0.0, 0.0, 0.0)
scene.render.filepath = os.path.abspath(out_path)
bpy.ops.render.render(write_still=True)
print("CUMULIFORM_JSON " + json.dumps({"grids": grids, "lo": lo, "hi": hi}))
