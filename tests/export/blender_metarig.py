"""Run inside Blender (``blender -b --factory-startup --python blender_metarig.py -- OUT.glb
[--apose DEGREES]``): Blender's own human meta-rig (the rigify add-on), skinned to a mesh of
one box per deform bone (each box weighted fully to its bone), exported as GLB by Blender's
glTF exporter. ``--apose``: the arms turned down by DEGREES about each shoulder, in edit mode,
before the mesh is made (an A-pose rest)."""

import sys
from math import radians

import bpy
from mathutils import Matrix

args = sys.argv[sys.argv.index("--") + 1 :]
out = args[0]
apose = float(args[args.index("--apose") + 1]) if "--apose" in args else 0.0

bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.preferences.addon_enable(module="rigify")
bpy.ops.object.armature_human_metarig_add()
arm = bpy.context.active_object
arm.name = arm.data.name = "metarig"

bpy.ops.object.mode_set(mode="EDIT")
bones = arm.data.edit_bones
if apose:
    for side, sign in (("L", 1.0), ("R", -1.0)):
        top = bones[f"upper_arm.{side}"]
        pivot = top.head.copy()
        turn = (
            Matrix.Translation(pivot)
            @ Matrix.Rotation(radians(-sign * apose), 4, "Y")
            @ Matrix.Translation(-pivot)
        )
        for b in [top, *top.children_recursive]:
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
