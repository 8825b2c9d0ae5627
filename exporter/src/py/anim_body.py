
# ---- keyframing code (mocap-export; exporter/src/py/anim_body.py) -------------------------------------
# Needs MOCAP (metadata) and MOCAP_BLOBS (base64 arrays) defined above. Works in Blender 3.4 … 5.x:
# fcurves are created through the legacy Action API up to 4.3 and through slots/layers/channelbags from
# 4.4 on (5.0 removed Action.fcurves).
import array
import base64
import math
import os
import sys

import bpy
from mathutils import Euler, Matrix, Quaternion

USAGE = ("usage: blender -b scene.blend --python anim.py [-- OPTIONS]  |  python anim.py [scene.blend] [OPTIONS]\n"
         "options: --render OUT.png|OUT.mp4  --render-frame F  --save OUT.blend  --armature NAME  --strict")


def _script_args():
    argv = sys.argv
    if "--" in argv:  # blender ... --python anim.py -- OPTIONS
        return argv[argv.index("--") + 1:]
    if not bpy.app.binary_path:  # bpy as a module: python anim.py [scene.blend] OPTIONS
        return argv[1:]
    return []  # Blender's text editor, or blender --python anim.py without options


def _options(args):
    o = {"scene": None, "render": MOCAP["render"], "render_frame": MOCAP["render_frame"], "save": None,
         "armature": MOCAP["armature"], "strict": False}
    i = 0
    while i < len(args):
        a = args[i]
        if a in ("--render", "--render-frame", "--save", "--armature"):
            if i + 1 >= len(args):
                raise SystemExit("mocap: %s needs a value\n%s" % (a, USAGE))
            key = a[2:].replace("-", "_")
            o[key] = float(args[i + 1]) if key == "render_frame" else args[i + 1]
            i += 2
            continue
        if a == "--strict":
            o["strict"] = True
        elif a in ("-h", "--help"):
            print(USAGE)
            raise SystemExit(0)
        elif a.endswith(".blend") and o["scene"] is None:
            o["scene"] = a
        else:
            raise SystemExit("mocap: unknown argument %r\n%s" % (a, USAGE))
        i += 1
    return o


def _blob(i, code):
    a = array.array(code)
    a.frombytes(base64.b64decode(MOCAP_BLOBS[i]))
    if sys.byteorder == "big":
        a.byteswap()
    return a


def _find_armature(name, bones):
    arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    if name:
        for o in arms:
            if o.name == name:
                return o, arms
        return None, arms
    best, score = None, -1
    for o in sorted(arms, key=lambda o: o.name):
        s = sum(1 for b in bones if b in o.pose.bones)
        if s > score:
            best, score = o, s
    return best, arms


def _channels(obj):
    """Something with .fcurves.new/find/remove for obj's action, plus a group getter."""
    ad = obj.animation_data or obj.animation_data_create()
    if ad.action is None:
        ad.action = bpy.data.actions.new(obj.name + "Action")
    act = ad.action
    if bpy.app.version < (4, 4, 0):
        return act.fcurves, (lambda name: name), True
    slot = ad.action_slot
    if slot is None:
        slot = act.slots.new(id_type="OBJECT", name=obj.name)
        ad.action_slot = slot
    layer = act.layers[0] if len(act.layers) else act.layers.new("Layer")
    strip = layer.strips[0] if len(layer.strips) else layer.strips.new(type="KEYFRAME")
    bag = strip.channelbag(slot, ensure=True)

    def group(name):
        for g in bag.groups:
            if g.name == name:
                return g
        return bag.groups.new(name)

    return bag.fcurves, group, False


def _write_fcurve(fcurves, group, legacy, path, index, gname, frames, values):
    old = fcurves.find(path, index=index)
    if old is not None:
        fcurves.remove(old)
    if legacy:
        fc = fcurves.new(path, index=index, action_group=gname)
    else:
        fc = fcurves.new(path, index=index)
        try:
            fc.group = group(gname)
        except (AttributeError, TypeError, RuntimeError):
            pass
    n = len(frames)
    kp = fc.keyframe_points
    kp.add(n)
    co = [0.0] * (2 * n)
    co[0::2] = frames
    co[1::2] = values
    kp.foreach_set("co", co)
    kp.foreach_set("interpolation", [1] * n)  # LINEAR
    fc.update()
    return fc


def euler_filter(rotations, order, first=None):
    """Blender's Euler discontinuity filter per key: each key takes, of all Euler triples of its rotation,
    the one nearest the previous key (`to_euler(order, previous)`)."""
    out = []
    prev = first
    for r in rotations:
        e = r.to_euler(order, prev) if prev is not None else r.to_euler(order)
        out.append(e)
        prev = e
    return out


def _key_track(arm, t, a_from_body, fcurves, group, legacy):
    pb = arm.pose.bones[t["bone"]]
    frames = _blob(t["frames"], "d")
    vals = _blob(t["values"], "f")
    n = t["count"]
    mode = t["mode"]
    if t["kind"] == "quat":
        if t["axes"] == "rest":
            m = pb.bone.matrix_local.to_3x3().transposed() @ a_from_body
        else:
            m = Matrix(t["axes"])
        qm = m.to_quaternion()
        qmi = qm.conjugated()
        rots = [qm @ Quaternion((vals[4 * k], vals[4 * k + 1], vals[4 * k + 2], vals[4 * k + 3])) @ qmi for k in range(n)]
        if mode == "QUATERNION":
            comps, prev = [], None
            for q in rots:
                if prev is not None and prev.dot(q) < 0.0:
                    q.negate()
                comps.append(q)
                prev = q
            prop, width = "rotation_quaternion", 4
        else:
            comps = euler_filter(rots, mode)
            prop, width = "rotation_euler", 3
    else:  # thesis mapping: Euler XYZ channels given; filter them like Blender's Euler filter does.
        given = [Euler((vals[3 * k], vals[3 * k + 1], vals[3 * k + 2]), "XYZ") for k in range(n)]
        comps = euler_filter([e.to_matrix() for e in given], "XYZ", given[0] if given else None)
        prop, width = "rotation_euler", 3
    pb.rotation_mode = mode
    path = pb.path_from_id(prop)
    flist = list(frames)
    for i in range(width):
        _write_fcurve(fcurves, group, legacy, path, i, pb.name, flist, [c[i] for c in comps])
    # Leave the pose at the first key so a render or save without frame change shows data.
    if width == 4:
        pb.rotation_quaternion = comps[0]
    else:
        pb.rotation_euler = comps[0]
    return n


def _ensure_camera(scene, arm):
    if scene.camera is not None:
        return
    pts = []
    for pb in arm.pose.bones:
        pts.append(arm.matrix_world @ pb.head)
        pts.append(arm.matrix_world @ pb.tail)
    lo = [min(p[i] for p in pts) for i in range(3)]
    hi = [max(p[i] for p in pts) for i in range(3)]
    c = [(lo[i] + hi[i]) / 2 for i in range(3)]
    cam = bpy.data.cameras.new("MocapCamera")
    cam.type = "ORTHO"
    cam.ortho_scale = 1.3 * max(hi[0] - lo[0], hi[2] - lo[2], 0.5)
    obj = bpy.data.objects.new("MocapCamera", cam)
    scene.collection.objects.link(obj)
    obj.location = (c[0], lo[1] - 10.0, c[2])
    obj.rotation_euler = (math.pi / 2, 0.0, 0.0)
    cam.clip_end = 100.0
    scene.camera = obj


def render(scene, arm, out, frame):
    out = os.path.abspath(out)
    scene.render.engine = "BLENDER_WORKBENCH"
    ims = scene.render.image_settings
    if frame is None:
        frame = scene.frame_start
    whole = int(math.floor(frame))
    scene.frame_set(whole, subframe=frame - whole)
    _ensure_camera(scene, arm)
    if out.lower().endswith((".mp4", ".mkv", ".mov", ".avi")):
        if hasattr(ims, "media_type"):  # Blender 5.0
            ims.media_type = "VIDEO"
        ims.file_format = "FFMPEG"
        scene.render.ffmpeg.format = "MPEG4"
        scene.render.ffmpeg.codec = "H264"
        scene.render.filepath = out
        bpy.ops.render.render(animation=True)
    else:
        ims.file_format = "PNG"
        scene.render.filepath = out
        bpy.ops.render.render(write_still=True)
    print("mocap: rendered %s" % out)


def main():
    opts = _options(_script_args())
    if opts["scene"]:
        bpy.ops.wm.open_mainfile(filepath=os.path.abspath(opts["scene"]))
    tracks = MOCAP["tracks"]
    arm, arms = _find_armature(opts["armature"], [t["bone"] for t in tracks])
    if arm is None:
        print("mocap: no armature %s in this scene (armatures: %s)"
              % (repr(opts["armature"]) if opts["armature"] else "at all", [o.name for o in arms]), file=sys.stderr)
        return 2
    missing = [t["bone"] for t in tracks if t["bone"] not in arm.pose.bones]
    if missing:
        print("mocap: armature %r lacks %d mapped bone(s), not keyed: %s" % (arm.name, len(missing), ", ".join(missing)),
              file=sys.stderr)
        if opts["strict"] or len(missing) == len(tracks):
            return 3
    a_from_body = Matrix(MOCAP["armature_from_body"])
    fcurves, group, legacy = _channels(arm)
    keys = 0
    for t in tracks:
        if t["bone"] in arm.pose.bones:
            keys += _key_track(arm, t, a_from_body, fcurves, group, legacy)
    scene = bpy.context.scene
    fps = float(MOCAP["fps"])
    ifps = max(1, int(round(fps)))
    scene.render.fps = ifps
    scene.render.fps_base = ifps / fps
    scene.frame_start = MOCAP["frame_start"]
    scene.frame_end = MOCAP["frame_end"]
    print("mocap: keyed %d bone(s) of %r, %d keys, frames %d..%d at %g fps"
          % (len(tracks) - len(missing), arm.name, keys, scene.frame_start, scene.frame_end, fps))
    if opts["render"]:
        render(scene, arm, opts["render"], opts["render_frame"])
    if opts["save"]:
        bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(opts["save"]))
        print("mocap: saved %s" % os.path.abspath(opts["save"]))
    return 0


if __name__ == "__main__":
    _rc = main()
    if _rc and bpy.app.background:
        sys.exit(_rc)
