"""The add-on in headless Blender receives live frames and poses (and records) the demo rig.
    python addon_live.py ADDON_PARENT RIG.blend ENDPOINT RIG FIXTURE.json"""
import math
import os
import sys
import time

import bpy

# bpy as a module: python SCRIPT ARGS; the blender binary: blender -b --python SCRIPT -- ARGS
ARGS = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]

parent, blend, endpoint, rig, fixture = ARGS[0:6]
sys.path.insert(0, parent)
sys.path.insert(0, os.path.dirname(__file__))
import mocap_live  # noqa: E402
import rigcheck  # noqa: E402

bpy.ops.wm.open_mainfile(filepath=blend)
fx = rigcheck.load(fixture)
n = len(fx["frames"])
mocap_live.register()
rc = 1
try:
    arm = bpy.data.objects["DemoRig"]
    link = mocap_live.connect(arm, None, rig, endpoint)
    link.set_recording(True, fps=fx["fps"], start_frame=0)
    deadline = time.monotonic() + 60
    while link.applied < n and time.monotonic() < deadline:
        mocap_live._tick()  # the timer callback; bpy as a module runs no event loop to fire it
        time.sleep(0.005)
    print("add-on: " + link.status())
    assert link.applied == n and link.bad == 0, link.status()
    bpy.context.view_layer.update()
    doc = rigcheck.load(mocap_live.DEMO_MAPPING)
    bones = {node: e["bone"] for node, e in doc["nodes"].items()}
    live_err = rigcheck.pose_errors(arm, bones, fx["parents"], fx["frames"][-1]["q"])
    worst = 0.0
    for k, fr in enumerate(fx["frames"]):
        f = fr["t_ms"] * fx["fps"] / 1000.0
        bpy.context.scene.frame_set(int(math.floor(f)), subframe=f - math.floor(f))
        bpy.context.view_layer.update()
        worst = max(worst, rigcheck.pose_errors(arm, bones, fx["parents"], fr["q"]))
    print("live pose error %.5f deg; recorded keys error %.5f deg over %d frames" % (live_err, worst, n))
    assert live_err < 0.01 and worst < 0.01
    print("OK")
    rc = 0
finally:
    mocap_live.unregister()  # also undeclares the subscriber and closes the session (bpy 4.5 exit hang)
sys.exit(rc)
