"""Thesis-style post-processing in Python (pandas + scipy), the baseline for benches/run.rs.

Clean (the thesis's regex, 7.4.1) + re-base time + absolute→relative by per-axis subtraction
(equations 14–16 within an SOU, Listing 1's "latest parent value" across SOUs, via merge_asof)
+ Cartesian Gaussian smoothing (6.5, 7.4.4) + CSV out. Usage: baseline.py IN.csv OUT.csv
"""
import re
import sys

import numpy as np
import pandas as pd
from scipy.ndimage import gaussian_filter1d

PARENT = {"N0_1": "N0_0", "N1_0": "N0_1", "N1_1": "N1_0", "N2_0": "N0_1", "N2_1": "N2_0",
          "N3_0": "N0_0", "N3_1": "N3_0", "N4_0": "N0_0", "N4_1": "N4_0", "N5_0": "N0_1", "N5_1": "N5_0"}
COLS = ["t", "sou", "yaw1", "pitch1", "roll1", "yaw2", "pitch2", "roll2"]
SIGMA = 1.0


def main(src, dst):
    lines = pd.read_csv(src, header=None, names=["line"], sep="\x01", dtype=str)["line"]
    ok = lines.str.match(r"^[0-9]+,[a-zA-Z0-9]+(,[\-0-9\.]+){6}$")
    df = lines[ok].str.split(",", expand=True)
    df.columns = COLS
    for c in COLS[2:]:
        df[c] = pd.to_numeric(df[c], errors="coerce")
    df["t"] = pd.to_numeric(df["t"])
    df = df.dropna().drop_duplicates(subset=["sou", "t"], keep="first")
    df["t"] -= df["t"].min()
    df = df.sort_values("t", kind="stable")
    nodes = {}
    for sou, g in df.groupby("sou"):
        for k in (0, 1):
            a = g[["t", f"yaw{k+1}", f"pitch{k+1}", f"roll{k+1}"]].copy()
            a.columns = ["t", "yaw", "pitch", "roll"]
            nodes[f"{sou}_{k}"] = a.reset_index(drop=True)
    out = []
    for node, a in nodes.items():
        rel = a.copy()
        parent = PARENT.get(node)
        if parent is not None:
            p = nodes[parent]
            if parent.split("_")[0] == node.split("_")[0]:
                pv = p
            else:
                pv = pd.merge_asof(a[["t"]], p, on="t", direction="backward")
                pv = pv.bfill()
            for ax in ("yaw", "pitch", "roll"):
                rel[ax] = a[ax].values - pv[ax].values
        for ax in ("yaw", "pitch", "roll"):
            r = np.radians(rel[ax].values)
            x = gaussian_filter1d(np.cos(r), SIGMA, mode="reflect", truncate=4.0)
            y = gaussian_filter1d(np.sin(r), SIGMA, mode="reflect", truncate=4.0)
            rel[ax] = np.degrees(np.arctan2(y, x))
        rel["node"] = node
        out.append(rel)
    res = pd.concat(out).sort_values("t", kind="stable")
    res.to_csv(dst, index=False, float_format="%.4f")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
