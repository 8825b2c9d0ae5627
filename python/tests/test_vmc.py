"""`mocap-export vmc` against a python-osc receiver: we publish PoseFrames on Zenoh, the real binary
sends VMC, and every bone's rotation must equal the published pose after the documented conversion
(exporter/README.md, "VMC"): Unity (x, y, z, w) = (y, −z, −x, w) of our (w, x, y, z), within 1e-4."""
import json
import math
import os
import random
import signal
import socket
import subprocess
import threading
import time

import zenoh
from pythonosc import dispatcher, osc_server

from open_mocap import wire
from conftest import ROOT, need_env

UNITY_BONES = {"Hips", "Spine", "Chest", "UpperChest", "Neck", "Head", "LeftShoulder", "RightShoulder", "LeftUpperArm",
               "RightUpperArm", "LeftLowerArm", "RightLowerArm", "LeftHand", "RightHand", "LeftUpperLeg", "RightUpperLeg",
               "LeftLowerLeg", "RightLowerLeg", "LeftFoot", "RightFoot", "LeftToes", "RightToes"}
# The documented map of the built-in body (exporter/README.md).
BONE_OF = {"N0_0": "Hips", "N0_1": "Spine", "N1_0": "RightUpperArm", "N1_1": "RightLowerArm", "N2_0": "LeftUpperArm",
           "N2_1": "LeftLowerArm", "N3_0": "RightUpperLeg", "N3_1": "RightLowerLeg", "N4_0": "LeftUpperLeg",
           "N4_1": "LeftLowerLeg", "N5_0": "Neck", "N5_1": "Head"}
IDENTITY = {"Chest", "UpperChest", "LeftShoulder", "RightShoulder"}


def free_port(kind):
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def random_unit(rng):
    q = [rng.gauss(0, 1) for _ in range(4)]
    n = math.sqrt(sum(c * c for c in q))
    return tuple(c / n for c in q)


def unity(q):
    w, x, y, z = q
    return (y, -z, -x, w)


class Receiver:
    def __init__(self, port):
        self.lock = threading.Lock()
        self.bones, self.ok, self.t, self.root = {}, [], [], []
        d = dispatcher.Dispatcher()
        d.map("/VMC/Ext/Bone/Pos", self.on_bone)
        d.map("/VMC/Ext/OK", lambda a, *v: self.ok.append(v))
        d.map("/VMC/Ext/T", lambda a, *v: self.t.append(v[0]))
        d.map("/VMC/Ext/Root/Pos", lambda a, *v: self.root.append(v))
        # One datagram at a time, in arrival order: a threading server hands each to its own
        # thread, and under load their appends reorder what arrived in order (`T` went back).
        self.server = osc_server.BlockingOSCUDPServer(("127.0.0.1", port), d)
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def on_bone(self, addr, name, *v):
        with self.lock:
            self.bones[name] = v

    def snapshot(self):
        with self.lock:
            return dict(self.bones)

    def close(self):
        self.server.shutdown()
        self.server.server_close()


def test_vmc_bones_equal_the_published_pose_and_survive_no_receiver():
    bins = need_env("MOCAP_BIN_DIR", "the directory of the built binaries")
    zport, uport = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_DGRAM)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:%d" % zport]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    pub = session.declare_publisher("mocap/vmc1/pose")
    proc = subprocess.Popen([os.path.join(bins, "mocap-export"), "vmc", "--rig", "vmc1", "--to", "127.0.0.1:%d" % uport,
                             "--rate", "60", "--connect", "tcp/127.0.0.1:%d" % zport, "--no-multicast-scouting"],
                            stderr=subprocess.PIPE, text=True)
    rng = random.Random(14)
    order = list(BONE_OF)
    seq = [0]

    def publish(pose, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            pub.put(wire.encode(wire.pose_frame(1765000000000000, seq[0], 1765000000000000 + seq[0] * 16667, [(n, pose[n]) for n in order])))
            seq[0] += 1
            time.sleep(1 / 30)

    receiver = None
    try:
        # Nobody listens on the UDP port yet: the sender must keep going.
        publish({n: random_unit(rng) for n in order}, 2.0)
        assert proc.poll() is None, proc.stderr.read()
        receiver = Receiver(uport)
        for _ in range(3):
            pose = {n: random_unit(rng) for n in order}
            publish(pose, 1.0)
            time.sleep(0.2)
            got = receiver.snapshot()
            assert set(got) <= UNITY_BONES and set(got) == set(BONE_OF.values()) | IDENTITY, sorted(got)
            for node, bone in BONE_OF.items():
                want = unity(pose[node])
                rot = got[bone][3:7]
                err = min(max(abs(a - b) for a, b in zip(rot, want)), max(abs(a + b) for a, b in zip(rot, want)))
                assert err < 1e-4, (bone, rot, want)
            for bone in IDENTITY:
                assert max(abs(a - b) for a, b in zip(got[bone][3:7], (0, 0, 0, 1))) < 1e-6, bone
            # Hips at the hips' height (Unity y up), the body's offsets elsewhere: N1_1 is 0.30 m
            # along −y (right) of N1_0 in our frame, so +x (right) in Unity.
            assert max(abs(a - b) for a, b in zip(got["Hips"][0:3], (0.0, 0.93, 0.0))) < 1e-6, got["Hips"]
            assert max(abs(a - b) for a, b in zip(got["RightLowerArm"][0:3], (0.30, 0.0, 0.0))) < 1e-6, got["RightLowerArm"]
        assert receiver.ok and all(v[0] == 1 for v in receiver.ok[-10:])
        assert receiver.root and receiver.root[-1][0] == "root"
        assert receiver.t == sorted(receiver.t) and receiver.t[-1] > 2.0
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0
        err = proc.stderr.read()
        assert "bundles sent" in err, err
    finally:
        if proc.poll() is None:
            proc.kill()
        if receiver is not None:
            receiver.close()
        pub.undeclare()
        session.close()
