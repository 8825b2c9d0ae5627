"""Reads a BVH file with PyPI's `bvh` package (an independent reader) and prints what it sees as
JSON: frame count, frame time, joints in file order with their channels, and every channel value.
    python read_bvh_pypi.py FILE.bvh"""
import json
import sys

from bvh import Bvh

with open(sys.argv[1]) as f:
    mocap = Bvh(f.read())
joints = mocap.get_joints_names()
out = {"frames": mocap.nframes, "frame_time": mocap.frame_time, "joints": []}
for j in joints:
    ch = mocap.joint_channels(j)
    values = [[float(v) for v in mocap.frame_joint_channels(k, j, ch)] for k in range(mocap.nframes)]
    out["joints"].append({"name": j, "channels": ch, "values": values, "offset": list(mocap.joint_offset(j))})
print(json.dumps(out))
