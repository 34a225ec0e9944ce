"""Run inside Blender (``blender -b --factory-startup --python blender_fbx_import.py -- IN.fbx
OUT.json FPS``): import an FBX with Blender's own FBX importer (animation at frame 0 for the
file's time 0) into a scene at FPS frames a second, and write, per armature, its bone names,
its action's frame range and number of F-curves, the objects' scale, the rest pose's bone
heads, the posed bone heads (world coordinates, Blender's Z-up axes, metres) at every frame
of that range, and each mesh's height at the scene's first frame, as JSON."""

import json
import sys

import bpy

args = sys.argv[sys.argv.index("--") + 1 :]
path, out, fps = args[0], args[1], float(args[2])
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.fps, scene.render.fps_base = round(fps), round(fps) / fps
bpy.ops.import_scene.fbx(filepath=path, anim_offset=0.0)
result = {"armatures": {}, "meshes": [o.name for o in bpy.data.objects if o.type == "MESH"],
          "unit_scale": scene.unit_settings.scale_length}  # fmt: skip
for arm in (o for o in bpy.data.objects if o.type == "ARMATURE"):
    action = arm.animation_data.action if arm.animation_data else None
    entry = {
        "bones": [b.name for b in arm.data.bones],
        "scale": list(arm.matrix_world.to_scale()),
        "rest": {b.name: list(arm.matrix_world @ b.head_local) for b in arm.data.bones},
        "action": None if action is None else action.name,
        "fcurves": 0 if action is None else len(action.fcurves),
        "frames": {},
    }
    if action is not None:
        first, last = (round(v) for v in action.frame_range)
        entry["range"] = [first, last]
        for f in range(first, last + 1):
            scene.frame_set(f)
            entry["frames"][f] = {pb.name: list(arm.matrix_world @ pb.head)
                                  for pb in arm.pose.bones}  # fmt: skip
    result["armatures"][arm.name] = entry
scene.frame_set(scene.frame_start)
depsgraph = bpy.context.evaluated_depsgraph_get()
result["mesh_heights"] = {}  # each skinned mesh's height (top − bottom, metres) at the start
for o in (o for o in bpy.data.objects if o.type == "MESH"):
    ev = o.evaluated_get(depsgraph)
    zs = [(ev.matrix_world @ v.co).z for v in ev.data.vertices]
    result["mesh_heights"][o.name] = max(zs) - min(zs)
with open(out, "w") as fh:
    json.dump(result, fh)
