"""Inside Blender (the bpy module; Debian's Blender 3.4 is built without USD): import a cumuliform USD stage.

PYTHON_WITH_BPY usd_import.py STAGE.usda
Prints "CUMULIFORM_JSON {...}": the objects Blender made, and for the volume its sequence settings and, at every
time code of the stage, the file it loads and the grids in it.
"""

import json
import os
import sys

import bpy

args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.wm.usd_import(filepath=os.path.abspath(args[0]))
scene = bpy.context.scene
report = {"objects": sorted((o.type, o.name) for o in scene.objects), "frames": {},
          "frame_range": [scene.frame_start, scene.frame_end]}
volume = next((o for o in scene.objects if o.type == "VOLUME"), None)
if volume is not None:
    data = volume.data
    report["volume"] = {"is_sequence": data.is_sequence, "frame_start": data.frame_start,
                        "frame_duration": data.frame_duration}
    for frame in range(scene.frame_start, scene.frame_end + 1):
        scene.frame_set(frame)
        evaluated = volume.evaluated_get(bpy.context.evaluated_depsgraph_get())
        evaluated.data.grids.load()
        report["frames"][frame] = {"file": os.path.basename(evaluated.data.grids.frame_filepath),
                                   "grids": sorted(g.name for g in evaluated.data.grids)}
print("CUMULIFORM_JSON " + json.dumps(report))
