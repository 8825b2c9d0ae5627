"""Mapping files (native and the thesis's link file) and applying node rotations to pose bones.

The same rules as `mocap-export` (exporter/src/mapping.rs): a native entry sets the bone's rotation to
M·R·Mᵀ (R the node's rotation relative to its parent, M body frame → bone rest frame, `"rest"` meaning
M = B_restᵀ·A); a thesis entry sets Euler XYZ channels from signed ZYX angles (yaw1 … roll2).
Euler values stay continuous (`to_euler(order, previous)`), quaternions keep their hemisphere.
"""
import json
import math

NATIVE_FORMAT = "mocap-export-mapping/1"
ARMATURE_FROM_BODY = ((0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
MODES = ("QUATERNION", "XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


class MappingError(ValueError):
    pass


def zyx_degrees(q):
    """(yaw, pitch, roll) in degrees of a w-first quaternion, R = Rz·Ry·Rx (mocap_body::rotation)."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - x * z))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return math.degrees(yaw), math.degrees(pitch), math.degrees(roll)


def parse(doc):
    """A mapping document (dict) → (entries, armature name or None, armature_from_body)."""
    if not isinstance(doc, dict):
        raise MappingError("$: must be a JSON object")
    entries, seen = [], {}
    if "format" in doc:
        if doc["format"] != NATIVE_FORMAT:
            raise MappingError("$.format: must be %r" % NATIVE_FORMAT)
        nodes = doc.get("nodes")
        if not isinstance(nodes, dict):
            raise MappingError("$.nodes: must be an object")
        for node, e in nodes.items():
            p = "$.nodes.%s" % node
            if not isinstance(e, dict) or not isinstance(e.get("bone"), str) or not e["bone"]:
                raise MappingError("%s.bone: missing or not a string" % p)
            mode = e.get("rotation_mode", "QUATERNION")
            if mode not in MODES:
                raise MappingError("%s.rotation_mode: %r is not one of %s" % (p, mode, MODES))
            axes = e.get("axes", "rest")
            entries.append({"path": p, "node": node, "bone": e["bone"], "kind": "quat", "mode": mode, "axes": axes})
        arm, a = doc.get("armature"), doc.get("armature_from_body", ARMATURE_FROM_BODY)
    else:
        for sou, mpus in doc.items():
            if not isinstance(mpus, dict):
                raise MappingError("$.%s: must be an object with MPU1/MPU2" % sou)
            for mpu, e in mpus.items():
                p = "$.%s.%s" % (sou, mpu)
                if mpu not in ("MPU1", "MPU2"):
                    raise MappingError("%s: unknown key (expected MPU1 or MPU2)" % p)
                if not isinstance(e, dict) or not isinstance(e.get("target"), str):
                    raise MappingError("%s.target: missing or not a string" % p)
                chans = []
                for axis in "XYZ":
                    s = "".join(str(e.get(axis, "")).split())
                    if not s or s[0] not in "+-":
                        raise MappingError("%s.%s: bad sign in %r" % (p, axis, e.get(axis)))
                    name, k = s[1:-1], s[-1:]
                    if name not in ("yaw", "pitch", "roll") or k not in ("1", "2"):
                        raise MappingError("%s.%s: bad angle name in %r" % (p, axis, e.get(axis)))
                    chans.append((1.0 if s[0] == "+" else -1.0, "%s_%d" % (sou, int(k) - 1),
                                  ("yaw", "pitch", "roll").index(name)))
                node = "%s_%d" % (sou, 0 if mpu == "MPU1" else 1)
                entries.append({"path": p, "node": node, "bone": e["target"], "kind": "euler", "mode": "XYZ",
                                "channels": chans})
        arm, a = None, ARMATURE_FROM_BODY
    for e in entries:
        if e["bone"] in seen:
            raise MappingError("%s: duplicate target: bone %r is already driven by %s" % (e["path"], e["bone"], seen[e["bone"]]))
        seen[e["bone"]] = e["path"]
    return entries, arm, a


def load(path):
    with open(path, encoding="utf-8") as f:
        return parse(json.load(f))


class Driver:
    """Applies frames of node rotations to an armature's pose bones."""

    def __init__(self, arm, entries, a_from_body):
        from mathutils import Matrix

        self.arm = arm
        self.entries = [e for e in entries if e["bone"] in arm.pose.bones]
        self.missing = [e["bone"] for e in entries if e["bone"] not in arm.pose.bones]
        a = Matrix(a_from_body)
        for e in self.entries:
            pb = arm.pose.bones[e["bone"]]
            pb.rotation_mode = e["mode"]
            if e["kind"] == "quat":
                m = pb.bone.matrix_local.to_3x3().transposed() @ a if e["axes"] == "rest" else Matrix(e["axes"])
                e["qm"] = m.to_quaternion()

    def apply(self, joints, frame=None):
        """joints: {node: (w, x, y, z)}. Sets each mapped bone; with `frame`, also inserts keyframes."""
        from mathutils import Euler, Quaternion

        euler_cache = {}
        done = 0
        for e in self.entries:
            pb = self.arm.pose.bones[e["bone"]]
            if e["kind"] == "quat":
                q = joints.get(e["node"])
                if q is None:
                    continue
                r = e["qm"] @ Quaternion(q) @ e["qm"].conjugated()
                if e["mode"] == "QUATERNION":
                    if r.dot(pb.rotation_quaternion) < 0.0:
                        r.negate()
                    pb.rotation_quaternion = r
                    prop = "rotation_quaternion"
                else:
                    pb.rotation_euler = r.to_euler(e["mode"], pb.rotation_euler)
                    prop = "rotation_euler"
            else:
                vals = []
                for sign, node, k in e["channels"]:
                    if node not in joints:
                        break
                    if node not in euler_cache:
                        euler_cache[node] = zyx_degrees(joints[node])
                    vals.append(sign * math.radians(euler_cache[node][k]))
                if len(vals) != 3:
                    continue
                pb.rotation_euler = Euler(vals, "XYZ").to_matrix().to_euler("XYZ", pb.rotation_euler)
                prop = "rotation_euler"
            if frame is not None:
                pb.keyframe_insert(prop, frame=frame, group=pb.name)
            done += 1
        return done
