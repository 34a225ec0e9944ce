"""Run inside Blender (``blender -b --factory-startup --python blender_metarig.py -- OUT.glb
[--arms-down DEGREES] [--bones FILE.json]``): Blender's own human meta-rig (the rigify
add-on), skinned to a mesh of one box per deform bone (each box weighted fully to its bone),
exported as GLB by Blender's glTF exporter. ``--arms-down``: the arms turned down by DEGREES
(up where negative) about each shoulder, in edit mode, before the mesh is made (the
meta-rig's arms are about 28° down). ``--bones FILE.json``: instead of the meta-rig, an
armature of the bones the file lists (``[name, parent or null, head, tail, roll]``, Blender
axes, metres and radians)."""

import json
import sys
from math import radians

import bpy
from mathutils import Matrix

args = sys.argv[sys.argv.index("--") + 1 :]
out = args[0]
down = float(args[args.index("--arms-down") + 1]) if "--arms-down" in args else 0.0

bpy.ops.wm.read_factory_settings(use_empty=True)
if "--bones" in args:
    with open(args[args.index("--bones") + 1]) as fh:
        listed = json.load(fh)
    arm = bpy.data.objects.new("armature", bpy.data.armatures.new("armature"))
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    for name, parent, head, tail, roll in listed:
        bone = arm.data.edit_bones.new(name)
        bone.head, bone.tail, bone.roll = head, tail, roll
        if parent is not None:
            bone.parent = arm.data.edit_bones[parent]
else:
    bpy.ops.preferences.addon_enable(module="rigify")
    bpy.ops.object.armature_human_metarig_add()
    arm = bpy.context.active_object
    arm.name = arm.data.name = "metarig"
    bpy.ops.object.mode_set(mode="EDIT")
bones = arm.data.edit_bones
if down:
    for side, sign in (("L", 1.0), ("R", -1.0)):
        top = bones[f"upper_arm.{side}"]
        pivot = top.head.copy()
        turn = (
            Matrix.Translation(pivot)
            @ Matrix.Rotation(radians(sign * down), 4, "Y")
            @ Matrix.Translation(-pivot)
        )
        chain = [top, *top.children_recursive]
        for b in chain:  # connected heads would follow their parent's tail, turned twice
            b.use_connect = False
        for b in chain:
            b.transform(turn)
boxes = [(b.name, b.head.copy(), b.tail.copy()) for b in bones if b.use_deform]
bpy.ops.object.mode_set(mode="OBJECT")

verts: list[tuple[float, float, float]] = []
faces: list[tuple[int, int, int, int]] = []
groups: list[tuple[str, list[int]]] = []
cube = [(i, j, k) for i in (0, 1) for j in (-1, 1) for k in (-1, 1)]
quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
for name, head, tail in boxes:
    axis = tail - head
    side = axis.orthogonal().normalized() * max(axis.length * 0.15, 0.005)
    other = axis.normalized().cross(side)
    start = len(verts)
    for i, j, k in cube:
        p = head + axis * i + side * j + other * k
        verts.append((p.x, p.y, p.z))
    faces += [tuple(start + q for q in quad) for quad in quads]
    groups.append((name, list(range(start, start + 8))))
mesh = bpy.data.meshes.new("body")
mesh.from_pydata(verts, [], faces)
body = bpy.data.objects.new("body", mesh)
bpy.context.scene.collection.objects.link(body)
for name, idx in groups:
    body.vertex_groups.new(name=name).add(idx, 1.0, "REPLACE")
body.parent = arm
body.modifiers.new("Armature", "ARMATURE").object = arm

bpy.ops.export_scene.gltf(filepath=out, export_format="GLB", export_animations=False)
print("metarig bones:", len(arm.data.bones), "boxes:", len(boxes), "verts:", len(verts))
