"""Run inside Blender (``blender -b --factory-startup --python retarget_blender_pose.py --
IN.glb OUT.json FPS``): import a GLB with Blender's own glTF importer (the scene at FPS
frames per second) and write, as JSON, its armature's bone names, the bones its first
action's fcurves move, the numbers of keys its fcurves hold, that action's frame range, and
every bone's head (world coordinates, Blender's Z-up axes) at each frame of the range."""

import json
import sys
import warnings

import bpy
import numpy

# Debian's Blender 3.4 glTF importer uses np.bool, which Debian's numpy (>= 1.24) removed.
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    if not hasattr(numpy, "bool"):
        numpy.bool = bool

args = sys.argv[sys.argv.index("--") + 1 :]
path, out, fps = args[0], args[1], float(args[2])
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.fps, scene.render.fps_base = round(fps), round(fps) / fps
bpy.ops.import_scene.gltf(filepath=path)
arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
action = arm.animation_data.action if arm.animation_data else None
assert action is not None, "the armature has no action"
moved = sorted(
    {fc.data_path.split('"')[1] for fc in action.fcurves if fc.data_path.startswith("pose.bones")}
)
keys = sorted({len(fc.keyframe_points) for fc in action.fcurves})
first, last = (round(v) for v in action.frame_range)
frames = {}
for f in range(first, last + 1):
    scene.frame_set(f)
    frames[f - first] = {pb.name: list(arm.matrix_world @ pb.head) for pb in arm.pose.bones}
result = {
    "bones": [b.name for b in arm.data.bones],
    "action": action.name,
    "moved": moved,
    "keys": keys,
    "range": [first, last],
    "frames": frames,
}
with open(out, "w") as fh:
    json.dump(result, fh)
