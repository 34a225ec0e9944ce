"""Run inside Blender (``blender -b --factory-startup --python blender_import.py -- IN.bvh
OUT.json [START_FRAME]``): import a BVH with Blender's own importer (at START_FRAME, default
1) and write the armature's bone heads (world coordinates, Blender's Z-up axes) at every
frame of its action, and the action's frame range, as JSON."""

import builtins
import json
import sys

import bpy

# Debian's Blender 3.4 importer opens files with mode "rU", which Python 3.11 rejects.
_open = builtins.open
builtins.open = lambda f, mode="r", *a, **k: _open(f, mode.replace("U", ""), *a, **k)

args = sys.argv[sys.argv.index("--") + 1 :]
path, out = args[:2]
start = int(args[2]) if len(args) > 2 else 1
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_anim.bvh(
    filepath=path,
    frame_start=start,
    global_scale=1.0,
    rotate_mode="NATIVE",
    axis_forward="-Z",
    axis_up="Y",
    use_fps_scale=False,
)
arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
action = arm.animation_data.action
first, last = (int(v) for v in action.frame_range)
scene = bpy.context.scene
frames = {}
for f in range(first, last + 1):
    scene.frame_set(f)
    frames[f - first] = {pb.name: list(arm.matrix_world @ pb.head) for pb in arm.pose.bones}
result = {"bones": [b.name for b in arm.data.bones], "frames": frames, "range": [first, last]}
json.dump(result, _open(out, "w"))
