"""The add-on's postcard decoder against docs/golden/payloads.txt and the values of
crates/mocap-wire/src/payload.rs (example_pose, example_joint).   python test_postcard.py REPO_ROOT"""
import os
import sys

root = sys.argv[1]
sys.path.insert(0, os.path.join(root, "exporter", "blender_addon", "mocap_live"))
import postcard  # noqa: E402

golden = {}
for line in open(os.path.join(root, "docs", "golden", "payloads.txt")):
    if line.strip() and not line.startswith("#"):
        name, hexs = line.split()
        golden[name] = bytes.fromhex(hexs)

pose = postcard.decode_pose_frame(golden["pose_frame"])
assert pose == {"format": 1, "epoch": 7, "seq": 129, "t_us": 1765000000000001,
                "joints": [("N0_0", (1.0, 0.0, 0.0, 0.0)), ("N0_1", (0.5, 0.5, -0.5, 0.5))]}, pose
assert postcard.encode_pose_frame(7, 129, 1765000000000001, pose["joints"]) == golden["pose_frame"]
joint = postcard.decode_joint_sample(golden["joint_sample"])
assert joint == {"format": 1, "epoch": 7, "seq": 3, "t_us": 1000, "node": "N1_1", "parent": "N1_0",
                 "q": (0.0, 1.0, 0.0, 0.0)}, joint


def refused(b, why):
    try:
        postcard.decode_pose_frame(b)
    except postcard.DecodeError as e:
        assert why in str(e), (why, str(e))
        return
    raise AssertionError("accepted: %s" % why)


g = golden["pose_frame"]
refused(b"", "empty")
refused(b"\x09" + g[1:], "format 9")
refused(g + b"\x00", "trailing")
refused(g[:-3], "truncated")
refused(postcard.encode_pose_frame(7, 1, 1, [("N0/0", (1, 0, 0, 0))]), "node id")
refused(postcard.encode_pose_frame(7, 1, 1, [("N0_0", (2, 0, 0, 0))]), "norm")
refused(b"\x01" + b"\xff" * 11, "varint")
refused(b"\x01\x00\x00\x00\x82\x02", "joints >")
# Another payload type is not a PoseFrame.
try:
    postcard.decode_pose_frame(golden["v1_euler"])
    raise AssertionError("v1_euler decoded as a PoseFrame")
except postcard.DecodeError:
    pass
print("OK postcard: golden pose_frame and joint_sample decode to example_pose/example_joint; 8 refusals")
