"""Builds the demo rig: a humanoid armature with Mixamo bone names in the T-pose and one box per bone,
skinned to it, plus an orthographic front camera; saves it as a .blend.

    blender -b --python make_demo_rig.py -- OUT.blend
    python make_demo_rig.py OUT.blend            (bpy as a module)

Geometry follows the 12-node body (crates/mocap-body/bodies/human12.json) mapped to Blender axes
(body x forward → −Y, y left → +X, z up → +Z): the figure faces −Y (Blender's front view), its left is
+X, the pelvis joint is the armature's origin, and the armature object stands at z = 0.98 so the feet
touch the ground.
"""
import sys

import bpy
from mathutils import Vector

P = "mixamorig:"
# name, head, tail, parent, box width, box depth (armature space, m)
BONES = [
    ("Hips", (0, 0, 0.00), (0, 0, 0.10), None, 0.30, 0.18),
    ("Spine", (0, 0, 0.10), (0, 0, 0.17), "Hips", 0.28, 0.17),
    ("Spine1", (0, 0, 0.17), (0, 0, 0.25), "Spine", 0.28, 0.17),
    ("Spine2", (0, 0, 0.25), (0, 0, 0.50), "Spine1", 0.34, 0.19),
    ("Neck", (0, 0, 0.50), (0, 0, 0.60), "Spine2", 0.08, 0.08),
    ("Head", (0, 0, 0.60), (0, 0, 0.80), "Neck", 0.17, 0.20),
    ("HeadTop_End", (0, 0, 0.80), (0, 0, 0.85), "Head", 0, 0),
    ("LeftShoulder", (0.04, 0, 0.45), (0.18, 0, 0.47), "Spine2", 0.07, 0.07),
    ("LeftArm", (0.18, 0, 0.47), (0.48, 0, 0.47), "LeftShoulder", 0.08, 0.08),
    ("LeftForeArm", (0.48, 0, 0.47), (0.75, 0, 0.47), "LeftArm", 0.07, 0.07),
    ("LeftHand", (0.75, 0, 0.47), (0.85, 0, 0.47), "LeftForeArm", 0.08, 0.04),
    ("RightShoulder", (-0.04, 0, 0.45), (-0.18, 0, 0.47), "Spine2", 0.07, 0.07),
    ("RightArm", (-0.18, 0, 0.47), (-0.48, 0, 0.47), "RightShoulder", 0.08, 0.08),
    ("RightForeArm", (-0.48, 0, 0.47), (-0.75, 0, 0.47), "RightArm", 0.07, 0.07),
    ("RightHand", (-0.75, 0, 0.47), (-0.85, 0, 0.47), "RightForeArm", 0.08, 0.04),
    ("LeftUpLeg", (0.10, 0, -0.05), (0.10, 0, -0.50), "Hips", 0.12, 0.12),
    ("LeftLeg", (0.10, 0, -0.50), (0.10, 0, -0.93), "LeftUpLeg", 0.10, 0.10),
    ("LeftFoot", (0.10, 0, -0.93), (0.10, -0.13, -0.98), "LeftLeg", 0.09, 0.05),
    ("LeftToeBase", (0.10, -0.13, -0.98), (0.10, -0.20, -0.98), "LeftFoot", 0.09, 0.03),
    ("RightUpLeg", (-0.10, 0, -0.05), (-0.10, 0, -0.50), "Hips", 0.12, 0.12),
    ("RightLeg", (-0.10, 0, -0.50), (-0.10, 0, -0.93), "RightUpLeg", 0.10, 0.10),
    ("RightFoot", (-0.10, 0, -0.93), (-0.10, -0.13, -0.98), "RightLeg", 0.09, 0.05),
    ("RightToeBase", (-0.10, -0.13, -0.98), (-0.10, -0.20, -0.98), "RightFoot", 0.09, 0.03),
]


def build():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    data = bpy.data.armatures.new("DemoRig")
    arm = bpy.data.objects.new("DemoRig", data)
    arm.location = (0, 0, 0.98)
    scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    for name, head, tail, parent, _w, _d in BONES:
        eb = data.edit_bones.new(P + name)
        eb.head, eb.tail, eb.roll = Vector(head), Vector(tail), 0.0
        if parent:
            eb.parent = data.edit_bones[P + parent]
            eb.use_connect = Vector(head) == Vector(data.edit_bones[P + parent].tail)
    bpy.ops.object.mode_set(mode="OBJECT")

    verts, faces, groups = [], [], []
    for name, _h, _t, _p, w, d in BONES:
        if w == 0:
            continue
        b = data.bones[P + name]
        m = b.matrix_local
        base = len(verts)
        for y in (0.0, b.length):
            for x, z in ((-w / 2, -d / 2), (w / 2, -d / 2), (w / 2, d / 2), (-w / 2, d / 2)):
                verts.append(m @ Vector((x, y, z)))
        for f in ((0, 1, 2, 3), (7, 6, 5, 4), (0, 4, 5, 1), (1, 5, 6, 2), (2, 6, 7, 3), (3, 7, 4, 0)):
            faces.append(tuple(base + i for i in f))
        groups.append((P + name, list(range(base, base + 8))))
    mesh = bpy.data.meshes.new("DemoBody")
    mesh.from_pydata([tuple(v) for v in verts], [], faces)
    mesh.update()
    body = bpy.data.objects.new("DemoBody", mesh)
    scene.collection.objects.link(body)
    body.parent = arm
    for g, idx in groups:
        vg = body.vertex_groups.new(name=g)
        vg.add(idx, 1.0, "REPLACE")
    mod = body.modifiers.new("Armature", "ARMATURE")
    mod.object = arm

    cam_data = bpy.data.cameras.new("Camera")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = 2.6
    cam = bpy.data.objects.new("Camera", cam_data)
    cam.location = (0, -6, 1.05)
    cam.rotation_euler = (1.5707963267948966, 0, 0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    if scene.world is None:
        scene.world = bpy.data.worlds.new("World")
    scene.world.color = (0.92, 0.93, 0.95)
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "STUDIO"
    scene.display.shading.color_type = "SINGLE"
    scene.display.shading.single_color = (0.85, 0.55, 0.35)
    scene.render.resolution_x, scene.render.resolution_y = 480, 600
    scene.render.resolution_percentage = 100
    scene.render.fps = 60
    return arm


def main():
    argv = sys.argv
    args = argv[argv.index("--") + 1:] if "--" in argv else (argv[1:] if not bpy.app.binary_path else [])
    if len(args) != 1 or not args[0].endswith(".blend"):
        raise SystemExit("usage: blender -b --python make_demo_rig.py -- OUT.blend | python make_demo_rig.py OUT.blend")
    build()
    bpy.ops.wm.save_as_mainfile(filepath=bpy.path.abspath(args[0]) if args[0].startswith("//") else __import__("os").path.abspath(args[0]))
    print("demo rig saved to %s" % args[0])


if __name__ == "__main__":
    main()
