"""Imports a BVH with Blender's default options and compares world joint positions with the expected
forward kinematics.   python check_bvh.py FILE.bvh EXPECTED.json
EXPECTED: {"names": [...joint names, DFS order...], "heads": [[[x,y,z] per joint] per frame],
           "ends": {leaf name: [[x,y,z] per frame]}} in Blender coordinates."""
import json
import sys

import bpy

# bpy as a module: python SCRIPT ARGS; the blender binary: blender -b --python SCRIPT -- ARGS
ARGS = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]

path, expected = ARGS[0:3]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_anim.bvh(filepath=path)
arm = [o for o in bpy.data.objects if o.type == "ARMATURE"][0]
ex = json.load(open(expected))
scene = bpy.context.scene
worst = 0.0
for k, heads in enumerate(ex["heads"]):
    scene.frame_set(1 + k)
    bpy.context.view_layer.update()
    mw = arm.matrix_world
    for name, h in zip(ex["names"], heads):
        got = mw @ arm.pose.bones[name].head
        worst = max(worst, max(abs(got[i] - h[i]) for i in range(3)))
    for name, ends in ex["ends"].items():
        got = mw @ arm.pose.bones[name].tail
        worst = max(worst, max(abs(got[i] - ends[k][i]) for i in range(3)))
print("max joint position error %.2e over %d frames, %d joints" % (worst, len(ex["heads"]), len(ex["names"])))
assert worst < 1e-4, worst
print("OK")
