"""Pinned reference vectors for processor/tests: scipy.ndimage.gaussian_filter1d and numpy's rfft.

Run: /work/venv-proc/bin/python processor/tests/ref/make_ref.py   (writes the JSON files beside it)
Inputs are deterministic formulas (no RNG), so the files only change if numpy/scipy do. Floats are
written with repr (round-trip exact).
"""
import json
import os

import numpy as np
import scipy
from scipy.ndimage import gaussian_filter1d

HERE = os.path.dirname(os.path.abspath(__file__))


def signal(n, k=0):
    """A smooth signal plus deterministic pseudo-noise (an LCG), in [-2, 2]."""
    i = np.arange(n, dtype=np.float64)
    state = 12345 + k
    noise = np.empty(n)
    for j in range(n):
        state = (1103515245 * state + 12345) % (2 ** 31)
        noise[j] = state / 2 ** 31 - 0.5
    return np.sin(0.37 * i + k) + 0.3 * np.cos(1.9 * i) + 0.4 * noise


def angles(n):
    """Degrees that wrap through ±180 and 0/360 (a yaw turning back and forth)."""
    i = np.arange(n, dtype=np.float64)
    a = 200.0 * np.sin(0.05 * i) + 3.0 * signal(n, 7)
    return np.mod(a, 360.0)


def fft_filter(x, threshold, keep):
    X = np.fft.rfft(x)
    mag = np.abs(X)
    cut = threshold * mag[1:].max()
    Y = X.copy()
    low = mag < cut
    low[0] = False
    Y[low] *= keep
    return np.fft.irfft(Y, len(x))


def main():
    gauss = []
    for n in (1, 2, 5, 13, 37, 256):
        for sigma in (0.5, 1.0, 1.5, 2.7, 10.0):
            x = signal(n, n)
            y = gaussian_filter1d(x, sigma, mode="reflect", truncate=4.0)
            gauss.append({"sigma": sigma, "x": x.tolist(), "y": y.tolist()})
    cart = []
    for sigma in (1.0, 2.5):
        a = angles(200)
        r = np.radians(a)
        c = gaussian_filter1d(np.cos(r), sigma, mode="reflect", truncate=4.0)
        s = gaussian_filter1d(np.sin(r), sigma, mode="reflect", truncate=4.0)
        cart.append({"sigma": sigma, "deg": a.tolist(), "out_deg": np.degrees(np.arctan2(s, c)).tolist()})
    fft = []
    for n in (2, 7, 64, 101, 300):
        x = signal(n, 3 * n)
        X = np.fft.rfft(x)
        for threshold, keep in ((0.5, 0.3), (0.1, 0.0), (0.9, 0.5)):
            fft.append({"threshold": threshold, "keep": keep, "x": x.tolist(), "re": X.real.tolist(),
                        "im": X.imag.tolist(), "y": fft_filter(x, threshold, keep).tolist()})
    meta = {"numpy": np.__version__, "scipy": scipy.__version__}
    for name, data in (("gaussian.json", gauss), ("cartesian.json", cart), ("fft.json", fft)):
        with open(os.path.join(HERE, name), "w") as f:
            json.dump({"versions": meta, "cases": data}, f)
            f.write("\n")


if __name__ == "__main__":
    main()
