"""Run inside Blender, never imported by the runtime (``fbx.py`` runs it):

    blender -b --factory-startup --python-exit-code 3 --python blender_fbx.py -- IN.glb OUT.fbx FPS

Imports the GLB with Blender's own glTF add-on at the clip's frame rate, then writes every
armature and mesh with Blender's own FBX exporter: the animation baked on every frame of the
scene's range (no curve simplification), no leaf bones, Y up and −Z forward (the exporter's
defaults, what Unity and Unreal read), "FBX All" scaling (the file's unit is the metre: a
1.7 m person is 1.7 m in Blender, Unity and Unreal, with no scale on the objects). Prints one
line ``xnect-fbx: {...}`` (JSON: the armatures and the frame range) at the end.
"""

import json
import sys
import warnings

import bpy
import numpy

# Debian's Blender 3.4 glTF add-on uses np.bool, which Debian's numpy (>= 1.24) no longer has.
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    if not hasattr(numpy, "bool"):
        setattr(numpy, "bool", bool)  # noqa: B010 (for mypy: numpy 2 has a bool)

args = sys.argv[sys.argv.index("--") + 1 :]
src, dst, fps = args[0], args[1], float(args[2])

bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.fps = max(1, round(fps))
scene.render.fps_base = scene.render.fps / fps  # 29.97: fps 30, base 1.001
bpy.ops.import_scene.gltf(filepath=src)

armatures = [o for o in bpy.data.objects if o.type == "ARMATURE"]
if not armatures:
    raise SystemExit(f"xnect-fbx: {src} holds no armature")
ranges = [o.animation_data.action.frame_range for o in armatures
          if o.animation_data is not None and o.animation_data.action is not None]  # fmt: skip
if ranges:  # the bake covers the scene's range: every person's frames
    scene.frame_start = int(min(r[0] for r in ranges))
    scene.frame_end = round(max(r[1] for r in ranges))

bpy.ops.export_scene.fbx(
    filepath=dst,
    object_types={"ARMATURE", "MESH"},
    apply_unit_scale=True,
    apply_scale_options="FBX_SCALE_ALL",
    axis_forward="-Z",
    axis_up="Y",
    add_leaf_bones=False,
    primary_bone_axis="Y",
    secondary_bone_axis="X",
    mesh_smooth_type="FACE",
    bake_anim=True,
    bake_anim_use_all_bones=True,
    bake_anim_use_nla_strips=False,
    bake_anim_use_all_actions=False,
    bake_anim_force_startend_keying=True,
    bake_anim_step=1.0,
    bake_anim_simplify_factor=0.0,
    path_mode="COPY",
    embed_textures=True,
)
summary = {
    "armatures": sorted(o.name for o in armatures),
    "bones": {o.name: len(o.data.bones) for o in armatures},
    "frames": [scene.frame_start, scene.frame_end],
}
print("xnect-fbx: " + json.dumps(summary), flush=True)
