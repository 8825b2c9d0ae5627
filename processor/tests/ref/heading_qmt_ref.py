#!/usr/bin/env python3
"""qmt's heading correction for a hinge or a 2-DoF joint (PyPI qmt 0.2.4, qmt.headingCorrection).

Reads --input: a header line `# j1x j1y j1z j2x j2y j2z` (the joint axis in each sensor's frame),
then one row per sample: t, gyr1 (3, rad/s), gyr2 (3), quat1 (4, w first, sensor -> earth), quat2 (4).

qmt takes one axis with the same coordinates in both sensors; sensor 2's frame is re-expressed by
the shortest rotation taking j1 to j2 (quat2' = quat2 * qR, qR j1 = j2), as mocap-process does.

With --joint 2dof, j1 is the first (flexion) axis in sensor 1's frame and j2 the second
(pronation) axis in sensor 2's frame, passed to qmt as its 2x3 joint matrix [j1, j2] unchanged;
the constraints are 2-DoF ones (default: euler, qmt's 2-DoF default).

For each constraint in --constraints (default euler_1d,1d_corr,proj) with default settings, writes
  <out>/<constraint>_est.csv : index,t,delta,delta_filt,rating,state at each estimation instant
  <out>/<constraint>_corr.csv: delta_filt,qw,qx,qy,qz per sample (quat2Corr of the original quat2)
numbers with 17 significant digits.

    heading_qmt_ref.py --input FILE --out DIR [--joint hinge|2dof] [--constraints euler_1d,proj]
"""
import argparse
import importlib.metadata
import os
import sys

import numpy as np
import qmt

WANT = "0.2.4"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--input", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--joint", choices=["hinge", "2dof"], default="hinge")
    ap.add_argument("--constraints", default=None)
    a = ap.parse_args()
    have = importlib.metadata.version("qmt")
    if have != WANT:
        sys.exit(f"heading_qmt_ref.py: qmt {have} installed, {WANT} required")

    with open(a.input) as f:
        header = f.readline()
    if not header.startswith("#"):
        sys.exit("heading_qmt_ref.py: the first line must be '# j1x j1y j1z j2x j2y j2z'")
    axes = np.array([float(v) for v in header[1:].split()], float)
    j1 = axes[:3] / np.linalg.norm(axes[:3])
    j2 = axes[3:6] / np.linalg.norm(axes[3:6])
    d = np.loadtxt(a.input, comments="#", ndmin=2)
    t = d[:, 0]
    gyr1, gyr2 = np.ascontiguousarray(d[:, 1:4]), np.ascontiguousarray(d[:, 4:7])
    norm = lambda q: q / np.linalg.norm(q, axis=1, keepdims=True)
    quat1, quat2 = norm(d[:, 7:11]), norm(d[:, 11:15])

    if a.joint == "2dof":
        joint = np.array([j1, j2])
        quat2e = quat2
        constraints = a.constraints or "euler"
    else:
        joint = j1
        qR = qmt.quatFromAngleAxis(np.arccos(np.clip(j1 @ j2, -1, 1)), np.cross(j1, j2))
        quat2e = qmt.qmult(quat2, qR)
        constraints = a.constraints or "euler_1d,1d_corr,proj"

    os.makedirs(a.out, exist_ok=True)
    for constraint in constraints.split(","):
        _, _, deltaFilt, _, _, dbg = qmt.headingCorrection(
            gyr1, gyr2, quat1, quat2e, t, joint, None, dict(constraint=constraint), debug=True)
        u = dbg["uninterpolated"]
        starts = dbg["starts"]
        est = np.column_stack([starts, t[starts], u["delta"].ravel(), u["deltaFilt"].ravel(),
                               u["rating"].ravel(), u["stateOut"].ravel()])
        np.savetxt(os.path.join(a.out, f"{constraint}_est.csv"), est, delimiter=",", fmt="%.17g",
                   header="index,t,delta,delta_filt,rating,state", comments="")
        # quat2Corr of the original quat2: qR only re-labels sensor 2's frame.
        corr = qmt.qmult(qmt.quatFromAngleAxis(deltaFilt, [0, 0, 1]), quat2)
        np.savetxt(os.path.join(a.out, f"{constraint}_corr.csv"), np.column_stack([deltaFilt, corr]),
                   delimiter=",", fmt="%.17g", header="delta_filt,qw,qx,qy,qz", comments="")


if __name__ == "__main__":
    main()
