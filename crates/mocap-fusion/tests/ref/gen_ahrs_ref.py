#!/usr/bin/env python3
"""Reference vectors for mocap-fusion's paper-correct Madgwick filter from PyPI `ahrs` 0.4.0.

Pinned: ahrs==0.4.0 (checked below) and numpy (its PCG64 generator is stable across versions).
Set up with:

    python3 -m venv /work/venv-ahrs && /work/venv-ahrs/bin/pip install ahrs==0.4.0 numpy

Usage: gen_ahrs_ref.py [--out DIR]   (default: the directory of this script)

Writes `cases.csv` (case, kind, beta) and one `<case>.csv` per case with columns
`dt,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z[,mag_x,mag_y,mag_z],qw,qx,qy,qz`:
row 0 holds the initial state (its sensor values are not used), row i > 0 the state after
updating with row i's sensors and dt. Inputs are written with 7 significant digits and fed to
ahrs as the parsed values, so both sides see identical doubles; outputs are full precision.

ahrs quirks, kept as they are (the Rust test mirrors them):
- a sample whose gyro is exactly zero returns q unchanged (no accelerometer correction);
- batch mode (`Madgwick(gyr=, acc=, ...)`) does not update with sample 0: Q[0] is its own
  initial orientation (acc2q for IMU, ecompass(..., 'NED') for MARG), updates start at row 1;
- `updateMARG` falls back to `updateIMU(q, gyr, acc)` for a zero magnetometer WITHOUT passing
  dt, so it uses the object's Dt (0.01 here): rows with a zero magnetometer get dt = 0.01.
"""

import argparse
import os
import sys

import numpy as np

try:
    import ahrs
    from ahrs.filters import Madgwick
except ImportError as e:  # pragma: no cover
    sys.exit(f"ahrs not importable: {e}")

if ahrs.__version__ != "0.4.0":
    sys.exit(f"need ahrs 0.4.0, found {ahrs.__version__}")

GRAVITY = np.array([0.0, 0.0, 9.81])
FIELD_NWU = np.array([22.0, 0.0, -40.0])  # µT, ~61° inclination
FREQ = 100.0
DT = 1.0 / FREQ


def qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def qexp(v):
    """Quaternion of the rotation vector v (rad)."""
    a = np.linalg.norm(v)
    if a < 1e-15:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.concatenate([[np.cos(a / 2)], np.sin(a / 2) * v / a])


def rot_inv(q, v):
    """Earth vector v seen in the sensor frame of sensor→earth q: q* ⊗ v ⊗ q."""
    qc = q * np.array([1, -1, -1, -1])
    return qmul(qmul(qc, np.concatenate([[0.0], v])), q)[1:]


def rounded(x):
    """7 significant digits, as written to the file."""
    return np.array([float(f"{v:.7g}") for v in np.ravel(x)]).reshape(np.shape(x))


def synth(rng, n, dts, rate_amp, q_start):
    """Smooth random rotation; returns (gyr, acc, mag) with noise, gyro bias and a few
    disturbances."""
    freqs = rng.uniform(0.2, 1.5, size=3)
    phases = rng.uniform(0, 2 * np.pi, size=3)
    bias = rng.normal(0, 0.01, size=3)
    q = q_start.copy()
    t = 0.0
    gyr = np.zeros((n, 3))
    acc = np.zeros((n, 3))
    mag = np.zeros((n, 3))
    for i in range(n):
        dt = dts[i]
        t += dt
        w = rate_amp * np.sin(freqs * t + phases)
        if i > 0:
            q = qmul(q, qexp(w * dt))
            q /= np.linalg.norm(q)
        gyr[i] = w + bias + rng.normal(0, 0.005, 3)
        acc[i] = rot_inv(q, GRAVITY) + rng.normal(0, 0.05, 3)
        mag[i] = rot_inv(q, FIELD_NWU) + rng.normal(0, 0.4, 3)
    # linear-acceleration burst and a magnetic disturbance
    acc[n // 2: n // 2 + 10] += np.array([4.0, -3.0, 2.0])
    mag[n // 3: n // 3 + 10] += np.array([15.0, 10.0, -5.0])
    return gyr, acc, mag


def write_case(out, name, dts, gyr, acc, mag, Q):
    cols = ["dt", "gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z"]
    if mag is not None:
        cols += ["mag_x", "mag_y", "mag_z"]
    cols += ["qw", "qx", "qy", "qz"]
    with open(os.path.join(out, f"{name}.csv"), "w") as f:
        f.write(",".join(cols) + "\n")
        for i in range(len(dts)):
            vals = [dts[i], *gyr[i], *acc[i]] + ([*mag[i]] if mag is not None else [])
            f.write(",".join(f"{v:.7g}" for v in vals) + "," + ",".join(repr(float(v)) for v in Q[i]) + "\n")


def step_case(rng, n, beta, marg, jitter, rate_amp, start_error_deg):
    dts = np.full(n, DT)
    if jitter:
        dts = rounded(rng.uniform(0.006, 0.014, size=n))
        dts[n - 40] = 0.05  # one late sample
    q_true0 = qexp(rng.normal(0, 1.0, 3))
    gyr, acc, mag = synth(rng, n, dts, rate_amp, q_true0)
    # special rows
    gyr[n // 4] = 0.0                      # exactly zero gyro: ahrs leaves q unchanged
    acc[n // 5] = 0.0                      # zero accelerometer: gyro-only integration
    if marg:
        mag[n // 6: n // 6 + 2] = 0.0      # zero magnetometer: IMU fallback
        dts[n // 6: n // 6 + 2] = DT       # (ahrs uses its Dt there, see the docstring)
    gyr, acc, mag = rounded(gyr), rounded(acc), rounded(mag)
    axis = rng.normal(size=3)
    q0 = qmul(q_true0, qexp(np.radians(start_error_deg) * axis / np.linalg.norm(axis)))
    f = Madgwick(frequency=FREQ, gain=beta)
    Q = np.zeros((n, 4))
    Q[0] = q0
    for i in range(1, n):
        if marg:
            Q[i] = f.updateMARG(Q[i - 1], gyr[i], acc[i], mag[i], dt=dts[i])
        else:
            Q[i] = f.updateIMU(Q[i - 1], gyr[i], acc[i], dt=dts[i])
    return dts, gyr, acc, (mag if marg else None), Q


def batch_case(rng, n, beta, marg):
    dts = np.full(n, DT)
    gyr, acc, mag = synth(rng, n, dts, 1.5, qexp(rng.normal(0, 1.0, 3)))
    gyr[n // 4] = 0.0
    gyr, acc, mag = rounded(gyr), rounded(acc), rounded(mag)
    if marg:
        Q = Madgwick(gyr=gyr, acc=acc, mag=mag, frequency=FREQ, gain=beta).Q
    else:
        Q = Madgwick(gyr=gyr, acc=acc, frequency=FREQ, gain=beta).Q
    return dts, gyr, acc, (mag if marg else None), Q


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.dirname(os.path.abspath(__file__)))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    rng = np.random.default_rng(20240611)
    cases = [
        # name, kind, beta, generator
        ("marg_step", "marg", 0.1, lambda: step_case(rng, 300, 0.1, True, True, 1.5, 60.0)),
        ("marg_step_fast", "marg", 0.5, lambda: step_case(rng, 200, 0.5, True, False, 5.0, 150.0)),
        ("imu_step", "imu", 0.05, lambda: step_case(rng, 300, 0.05, False, True, 1.5, 40.0)),
        ("marg_batch", "marg", 0.041, lambda: batch_case(rng, 250, 0.041, True)),
        ("imu_batch", "imu", 0.033, lambda: batch_case(rng, 250, 0.033, False)),
    ]
    with open(os.path.join(args.out, "cases.csv"), "w") as f:
        f.write("case,kind,beta\n")
        for name, kind, beta, gen in cases:
            dts, gyr, acc, mag, Q = gen()
            write_case(args.out, name, dts, gyr, acc, mag, Q)
            f.write(f"{name},{kind},{beta!r}\n")
    print(f"wrote {len(cases)} cases to {args.out} (ahrs {ahrs.__version__}, numpy {np.__version__})")


if __name__ == "__main__":
    main()
