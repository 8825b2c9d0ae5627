"""Mocap Live: drives a rig in real time from `mocap/<rig>/pose` (Zenoh) and can record it as keyframes.

Needs the `eclipse-zenoh` Python package importable from Blender's Python
(`<blender>/<version>/python/bin/python3.* -m pip install eclipse-zenoh==1.10.2`).
"""
bl_info = {
    "name": "Mocap Live",
    "author": "open-mocap",
    "version": (0, 1, 0),
    "blender": (3, 4, 0),
    "location": "View3D > Sidebar > Mocap",
    "description": "Live pose stream (Zenoh, mocap/<rig>/pose) onto a mapped rig, with recording",
    "category": "Animation",
}

import os

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, PointerProperty, StringProperty

from . import live

_link = None
TICK_S = 1.0 / 120.0
DEMO_MAPPING = os.path.join(os.path.dirname(__file__), "demo_mapping.json")


def _tick():
    if _link is None:
        return None
    try:
        _link.pump()
    except Exception as e:  # keep the timer alive; show the problem in the panel
        _link.last_error = "%s: %s" % (type(e).__name__, e)
    return TICK_S


def connect(arm, mapping_path, rig, endpoint, mode="peer", multicast=False):
    """Starts the link (also usable from scripts and tests). Returns the Link."""
    global _link
    disconnect()
    _link = live.Link(arm, mapping_path=mapping_path or DEMO_MAPPING, rig=rig, connect=[endpoint], mode=mode,
                      multicast=multicast).start()
    if not bpy.app.timers.is_registered(_tick):
        bpy.app.timers.register(_tick, first_interval=0.0, persistent=True)
    return _link


def disconnect():
    global _link
    if _link is not None:
        _link.stop()
        _link = None
    if bpy.app.timers.is_registered(_tick):
        bpy.app.timers.unregister(_tick)


class MocapLiveSettings(bpy.types.PropertyGroup):
    rig: StringProperty(name="Rig", default="demo", description="The <rig> of mocap/<rig>/pose")
    endpoint: StringProperty(name="Connect", default="tcp/127.0.0.1:7447", description="Zenoh endpoint to connect to")
    mode: EnumProperty(name="Mode", items=[("peer", "Peer", ""), ("client", "Client", "")], default="peer")
    multicast: BoolProperty(name="Multicast scouting", default=False)
    mapping: StringProperty(name="Mapping", subtype="FILE_PATH", default="",
                            description="Mapping file (native or thesis format); empty = the demo rig's")
    armature: PointerProperty(name="Armature", type=bpy.types.Object, poll=lambda self, o: o.type == "ARMATURE")
    record_fps: FloatProperty(name="Record fps", default=60.0, min=1.0)


class MOCAP_OT_connect(bpy.types.Operator):
    bl_idname = "mocap.live_connect"
    bl_label = "Connect"

    def execute(self, context):
        s = context.scene.mocap_live
        arm = s.armature or (context.object if context.object and context.object.type == "ARMATURE" else None)
        if arm is None:
            self.report({"ERROR"}, "choose an armature")
            return {"CANCELLED"}
        try:
            link = connect(arm, bpy.path.abspath(s.mapping) if s.mapping else None, s.rig, s.endpoint, s.mode, s.multicast)
        except Exception as e:
            self.report({"ERROR"}, "cannot connect: %s" % e)
            return {"CANCELLED"}
        if link.driver.missing:
            self.report({"WARNING"}, "missing bones: %s" % ", ".join(link.driver.missing))
        return {"FINISHED"}


class MOCAP_OT_disconnect(bpy.types.Operator):
    bl_idname = "mocap.live_disconnect"
    bl_label = "Disconnect"

    def execute(self, context):
        disconnect()
        return {"FINISHED"}


class MOCAP_OT_record(bpy.types.Operator):
    bl_idname = "mocap.live_record"
    bl_label = "Record"
    bl_description = "Start/stop keyframing what arrives (from the current frame)"

    def execute(self, context):
        if _link is None:
            self.report({"ERROR"}, "not connected")
            return {"CANCELLED"}
        _link.set_recording(not _link.recording, context.scene.mocap_live.record_fps, context.scene.frame_current)
        return {"FINISHED"}


class MOCAP_PT_live(bpy.types.Panel):
    bl_label = "Mocap Live"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Mocap"

    def draw(self, context):
        s, col = context.scene.mocap_live, self.layout.column()
        for p in ("armature", "mapping", "rig", "endpoint", "mode", "multicast", "record_fps"):
            col.prop(s, p)
        if _link is None:
            col.operator("mocap.live_connect")
        else:
            col.operator("mocap.live_disconnect")
            col.operator("mocap.live_record", text="Stop recording" if _link.recording else "Record")
            col.label(text=_link.status())
            if _link.last_error:
                col.label(text=_link.last_error)


CLASSES = (MocapLiveSettings, MOCAP_OT_connect, MOCAP_OT_disconnect, MOCAP_OT_record, MOCAP_PT_live)


def register():
    for c in CLASSES:
        bpy.utils.register_class(c)
    bpy.types.Scene.mocap_live = PointerProperty(type=MocapLiveSettings)


def unregister():
    disconnect()
    del bpy.types.Scene.mocap_live
    for c in reversed(CLASSES):
        bpy.utils.unregister_class(c)
