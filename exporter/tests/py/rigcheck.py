"""Helpers shared by the Blender-side checks: forward kinematics of relative rotations and the pose a
mapped demo-rig bone must have (independent of the exporter's M·R·Mᵀ formula: compares armature-space
bone orientations with A·G·Aᵀ·B_rest)."""
import json
import math

from mathutils import Matrix, Quaternion

A = Matrix(((0, 1, 0), (-1, 0, 0), (0, 0, 1)))


def load(path):
    with open(path) as f:
        return json.load(f)


def world(parents, rel):
    """parents: {node: parent or None}; rel: {node: (w,x,y,z)} → {node: Matrix 3x3 world rotation}."""
    out = {}

    def g(n):
        if n not in out:
            r = Quaternion(rel[n]).to_matrix()
            p = parents[n]
            out[n] = r if p is None else g(p) @ r
        return out[n]

    for n in rel:
        g(n)
    return out


def angle_deg(m1, m2):
    d = (m1.transposed() @ m2).to_quaternion()
    return math.degrees(2 * math.acos(min(1.0, abs(d.w))))


def pose_errors(arm, mapping_nodes, parents, rel):
    """Max angle (°) between each mapped bone's armature-space orientation and A·G·Aᵀ·B_rest."""
    g = world(parents, rel)
    worst = 0.0
    for node, bone in mapping_nodes.items():
        pb = arm.pose.bones[bone]
        exp = A @ g[node] @ A.transposed() @ pb.bone.matrix_local.to_3x3()
        worst = max(worst, angle_deg(pb.matrix.to_3x3(), exp))
    return worst


def fcurves(arm):
    act = arm.animation_data.action
    try:
        import bpy
        if bpy.app.version >= (4, 4, 0):
            slot = arm.animation_data.action_slot
            return list(act.layers[0].strips[0].channelbag(slot).fcurves)
    except (AttributeError, IndexError):
        pass
    return list(act.fcurves)
