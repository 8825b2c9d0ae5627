"""Checks a keyed demo rig against the fixture.  python check_keys.py KEYED.blend FIXTURE.json MAP.json

FIXTURE: {"fps", "parents": {node: parent|null}, "frames": [{"t_ms", "q": {node: [w,x,y,z]}, "ypr": {node: [y,p,r]}}]}
Checks: every key sits at fn = t/(1000/fps); the evaluated pose of every mapped bone at every frame
matches the fixture (native: A·G·Aᵀ·B_rest; thesis: Euler XYZ from the signed columns) within 0.01°;
no channel jumps more than 20° between keys (the fixture moves ≤ 3°/frame except its wrapped yaw and
its gimbal flip, which the Euler filter must remove).
"""
import json
import math
import sys

import bpy

# bpy as a module: python SCRIPT ARGS; the blender binary: blender -b --python SCRIPT -- ARGS
ARGS = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
from mathutils import Euler

sys.path.insert(0, __import__("os").path.dirname(__file__))
import rigcheck  # noqa: E402

blend, fixture, mapping = ARGS[0:4]
bpy.ops.wm.open_mainfile(filepath=blend)
fx = rigcheck.load(fixture)
doc = rigcheck.load(mapping)
arm = bpy.data.objects["DemoRig"]
thesis = "format" not in doc
if thesis:
    entries = {}
    for sou, mpus in doc.items():
        for mpu, e in mpus.items():
            entries["%s_%d" % (sou, 0 if mpu == "MPU1" else 1)] = e
else:
    entries = {n: e for n, e in doc["nodes"].items()}
bones = {n: (e["target"] if thesis else e["bone"]) for n, e in entries.items()}
fps = fx["fps"]
frames = fx["frames"]

# 1. keys: times and continuity
fcs = rigcheck.fcurves(arm)
assert fcs, "no fcurves"
worst_jump, worst_t = 0.0, 0.0
for fc in fcs:
    kp = fc.keyframe_points
    assert len(kp) == len(frames), (fc.data_path, len(kp), len(frames))
    for k, key in enumerate(kp):
        worst_t = max(worst_t, abs(key.co[0] - frames[k]["t_ms"] / (1000.0 / fps)))
        if k and "euler" in fc.data_path:
            worst_jump = max(worst_jump, math.degrees(abs(key.co[1] - kp[k - 1].co[1])))
print("max key time error %.2e frames, max Euler step between keys %.3f deg" % (worst_t, worst_jump))
assert worst_t < 1e-3, worst_t
assert worst_jump < 20.0, worst_jump

# 2. evaluated pose at each frame. Thesis mapping: the channels take the node's ZYX angles continued
# continuously through wraps and gimbal flips (ZYX here is Blender's 'XYZ' order: X=roll, Y=pitch, Z=yaw).
from mathutils import Quaternion  # noqa: E402
zyx, prev = [], {}
for fr in frames:
    cur = {}
    for node, q in fr["q"].items():
        if node not in prev:
            y, p, r = (math.radians(v) for v in fr["ypr"][node])
            prev[node] = Euler((r, p, y), "XYZ")
        e = Quaternion(q).to_euler("XYZ", prev[node])
        prev[node] = e
        cur[node] = (math.degrees(e.z), math.degrees(e.y), math.degrees(e.x))
    zyx.append(cur)
worst = 0.0
for k, fr in enumerate(frames):
    f = fr["t_ms"] / (1000.0 / fps)
    bpy.context.scene.frame_set(int(math.floor(f)), subframe=f - math.floor(f))
    bpy.context.view_layer.update()
    if thesis:
        for node, e in entries.items():
            vals = []
            for axis in "XYZ":
                s = "".join(e[axis].split())
                sign = 1.0 if s[0] == "+" else -1.0
                src = "%s_%d" % (node.split("_")[0], int(s[-1]) - 1)
                vals.append(sign * math.radians(zyx[k][src][("yaw", "pitch", "roll").index(s[1:-1])]))
            exp = Euler(vals, "XYZ").to_matrix()
            got = arm.pose.bones[bones[node]].matrix_basis.to_3x3()
            worst = max(worst, rigcheck.angle_deg(got, exp))
    else:
        worst = max(worst, rigcheck.pose_errors(arm, bones, fx["parents"], fr["q"]))
print("max pose error %.5f deg over %d frames (%s mapping)" % (worst, len(frames), "thesis" if thesis else "native"))
assert worst < 0.01, worst
print("OK")
