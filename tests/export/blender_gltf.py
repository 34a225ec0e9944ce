"""Run inside Blender (``blender -b --factory-startup --python blender_gltf.py -- IN.glb
OUT.json FPS``): import a GLB with Blender's own glTF importer into a scene at FPS frames a
second, and write, per armature, its bone names, its action's name and frame range, and the
posed bone heads (world coordinates, Blender's Z-up axes) at every frame of that range, as
JSON."""

import json
import sys
import warnings
from typing import Any

import bpy
import numpy

# Debian's Blender 3.4 glTF add-on uses np.bool, which Debian's numpy (>= 1.24) no longer has.
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    if not hasattr(numpy, "bool"):
        setattr(numpy, "bool", bool)  # noqa: B010

args = sys.argv[sys.argv.index("--") + 1 :]
path, out, fps = args[0], args[1], float(args[2])
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.fps, scene.render.fps_base = round(fps), round(fps) / fps
bpy.ops.import_scene.gltf(filepath=path)
result: dict[str, Any] = {
    "armatures": {},
    "meshes": [o.name for o in bpy.data.objects if o.type == "MESH"],
}
for arm in (o for o in bpy.data.objects if o.type == "ARMATURE"):
    action = arm.animation_data.action if arm.animation_data else None
    entry: dict[str, Any] = {
        "bones": [b.name for b in arm.data.bones],
        "action": None,
        "range": None,
        "frames": {},
        "extras": {k: arm[k] for k in ("person", "first_frame") if k in arm},
    }
    if action is not None:
        first, last = (round(v) for v in action.frame_range)
        entry.update(action=action.name, range=[first, last])
        for f in range(first, last + 1):
            scene.frame_set(f)
            entry["frames"][f] = {
                pb.name: list(arm.matrix_world @ pb.head) for pb in arm.pose.bones
            }
    result["armatures"][arm.name] = entry
with open(out, "w") as fh:
    json.dump(result, fh)
