//! Synthetic 9-axis IMU data from a true orientation trajectory (for simulators and tests).
//!
//! Given the true sensor → NWU orientations at consecutive sample times, [`ImuSynth::sample`]
//! returns what a MARG sensor would report at the later time:
//!
//! - gyro (rad/s, sensor frame): the constant body rate that takes `q_prev` to `q_now` in `dt`
//!   (`q_now = q_prev ⊗ exp(½ ω dt)`), plus bias and white noise;
//! - accelerometer (m/s², sensor frame): the reaction to gravity, `+g` along earth z (up),
//!   rotated into the sensor frame (`q_now* ⊗ [0,0,g] ⊗ q_now`), plus bias and white noise —
//!   no linear acceleration is modelled;
//! - magnetometer (µT, sensor frame): the earth field `field_nwu` rotated into the sensor frame,
//!   plus bias (hard iron) and white noise.
//!
//! Biases start at the configured constants and drift as random walks
//! (`bias += drift · √dt · N(0,1)` per sample, per axis). Everything is deterministic from the
//! seed (SplitMix64 + Box–Muller).

use crate::quat::{Quat, Vec3};

/// Default earth field in NWU, µT: 50 µT with 60° inclination (`[25, 0, −25√3]`).
pub const DEFAULT_FIELD_NWU: Vec3<f64> = [25.0, 0.0, -43.30127018922193];
/// Standard gravity, m/s².
pub const STANDARD_GRAVITY: f64 = 9.80665;

/// Sensor model. All noise figures are per-sample standard deviations; drifts are random-walk
/// intensities in units per √s.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthConfig {
    /// Gravity magnitude, m/s².
    pub gravity: f64,
    /// Earth magnetic field in the NWU frame, µT.
    pub field_nwu: Vec3<f64>,
    /// Gyro white noise, rad/s.
    pub gyr_noise: f64,
    /// Accelerometer white noise, m/s².
    pub acc_noise: f64,
    /// Magnetometer white noise, µT.
    pub mag_noise: f64,
    /// Initial gyro bias, rad/s.
    pub gyr_bias: Vec3<f64>,
    /// Initial accelerometer bias, m/s².
    pub acc_bias: Vec3<f64>,
    /// Initial magnetometer bias (hard iron), µT.
    pub mag_bias: Vec3<f64>,
    /// Gyro bias random walk, rad/s/√s.
    pub gyr_bias_drift: f64,
    /// Accelerometer bias random walk, m/s²/√s.
    pub acc_bias_drift: f64,
    /// Magnetometer bias random walk, µT/√s.
    pub mag_bias_drift: f64,
}

impl SynthConfig {
    /// No noise, no bias, no drift.
    pub fn ideal() -> Self {
        SynthConfig {
            gravity: STANDARD_GRAVITY,
            field_nwu: DEFAULT_FIELD_NWU,
            gyr_noise: 0.0,
            acc_noise: 0.0,
            mag_noise: 0.0,
            gyr_bias: [0.0; 3],
            acc_bias: [0.0; 3],
            mag_bias: [0.0; 3],
            gyr_bias_drift: 0.0,
            acc_bias_drift: 0.0,
            mag_bias_drift: 0.0,
        }
    }

    /// Roughly a calibrated MPU-9250 sampled at ~100 Hz: gyro noise 0.1 °/s, a residual gyro bias
    /// of a few tenths of °/s drifting ~0.005 °/s/√s; accelerometer noise 0.02 m/s² (≈ 2 mg) with
    /// a 0.05 m/s² residual bias; magnetometer noise 0.3 µT (the AK8963's 0.15 µT/LSB) with 1 µT
    /// of residual hard iron.
    pub fn mpu9250() -> Self {
        SynthConfig {
            gyr_noise: 0.1_f64.to_radians(),
            acc_noise: 0.02,
            mag_noise: 0.3,
            gyr_bias: [0.3_f64.to_radians(), -0.2_f64.to_radians(), 0.1_f64.to_radians()],
            acc_bias: [0.05, -0.03, 0.04],
            mag_bias: [1.0, -0.5, 0.7],
            gyr_bias_drift: 0.005_f64.to_radians(),
            acc_bias_drift: 0.001,
            mag_bias_drift: 0.01,
            ..Self::ideal()
        }
    }
}

impl Default for SynthConfig {
    /// [`SynthConfig::mpu9250`].
    fn default() -> Self {
        Self::mpu9250()
    }
}

/// One raw 9-axis sample.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct RawImu {
    /// rad/s
    pub gyr: Vec3<f64>,
    /// m/s²
    pub acc: Vec3<f64>,
    /// µT
    pub mag: Vec3<f64>,
}

/// SplitMix64 generator with Box–Muller normals. Small, fast, deterministic.
#[derive(Clone, Debug)]
pub struct SplitMix64 {
    state: u64,
    spare: Option<f64>,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64 { state: seed, spare: None }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal (Box–Muller; the second value of each pair is kept for the next call).
    pub fn normal(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let t = 2.0 * core::f64::consts::PI * u2;
        self.spare = Some(r * t.sin());
        r * t.cos()
    }
}

/// Synthetic IMU: see the module docs.
#[derive(Clone, Debug)]
pub struct ImuSynth {
    config: SynthConfig,
    rng: SplitMix64,
    gyr_bias: Vec3<f64>,
    acc_bias: Vec3<f64>,
    mag_bias: Vec3<f64>,
}

impl ImuSynth {
    pub fn new(config: SynthConfig, seed: u64) -> Self {
        ImuSynth { gyr_bias: config.gyr_bias, acc_bias: config.acc_bias, mag_bias: config.mag_bias, rng: SplitMix64::new(seed), config }
    }

    pub fn config(&self) -> &SynthConfig {
        &self.config
    }

    /// Current (drifted) biases: gyro, accelerometer, magnetometer.
    pub fn biases(&self) -> (Vec3<f64>, Vec3<f64>, Vec3<f64>) {
        (self.gyr_bias, self.acc_bias, self.mag_bias)
    }

    /// The sample at the time of `q_now`, `dt` seconds after `q_prev` (both sensor → NWU).
    /// With `dt ≤ 0` (or NaN) the true rate is taken as zero and the biases do not drift.
    pub fn sample(&mut self, q_prev: Quat<f64>, q_now: Quat<f64>, dt: f64) -> RawImu {
        let c = &self.config;
        let q_now = q_now.normalized().unwrap_or_else(Quat::identity);
        let q_prev = q_prev.normalized().unwrap_or(q_now);
        let ok_dt = dt > 0.0 && dt.is_finite();
        if ok_dt {
            let s = dt.sqrt();
            let (gd, ad, md) = (c.gyr_bias_drift * s, c.acc_bias_drift * s, c.mag_bias_drift * s);
            for i in 0..3 {
                self.gyr_bias[i] += gd * self.rng.normal();
                self.acc_bias[i] += ad * self.rng.normal();
                self.mag_bias[i] += md * self.rng.normal();
            }
        }
        let rate = if ok_dt { body_rate(q_prev, q_now, dt) } else { [0.0; 3] };
        let acc_true = q_now.rotate_inverse([0.0, 0.0, c.gravity]);
        let mag_true = q_now.rotate_inverse(c.field_nwu);
        let mut out = RawImu::default();
        for i in 0..3 {
            out.gyr[i] = rate[i] + self.gyr_bias[i] + c.gyr_noise * self.rng.normal();
            out.acc[i] = acc_true[i] + self.acc_bias[i] + c.acc_noise * self.rng.normal();
            out.mag[i] = mag_true[i] + self.mag_bias[i] + c.mag_noise * self.rng.normal();
        }
        out
    }
}

/// The constant body-frame rate (rad/s) taking `q0` to `q1` in `dt`: `2·log(q0* ⊗ q1)/dt`,
/// along the shorter arc.
pub fn body_rate(q0: Quat<f64>, q1: Quat<f64>, dt: f64) -> Vec3<f64> {
    let d = (q0.conj() * q1).canonical();
    let v = (d.x * d.x + d.y * d.y + d.z * d.z).sqrt();
    if v < 1e-300 {
        return [0.0; 3];
    }
    let angle = 2.0 * v.atan2(d.w);
    let k = angle / (v * dt);
    [d.x * k, d.y * k, d.z * k]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prng_is_deterministic_and_normal() {
        let mut a = SplitMix64::new(42);
        let mut b = SplitMix64::new(42);
        for _ in 0..10 {
            assert_eq!(a.next_u64(), b.next_u64());
        }
        let mut r = SplitMix64::new(7);
        let n = 200_000;
        let (mut s, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let x = r.normal();
            s += x;
            s2 += x * x;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "var {var}");
    }

    #[test]
    fn ideal_signals() {
        let mut syn = ImuSynth::new(SynthConfig::ideal(), 1);
        let q0 = Quat::from_euler_zyx(0.2, -0.1, 1.0);
        let w = [0.3, -0.5, 0.8];
        let dt = 0.01;
        let q1 = q0 * Quat::from_axis_angle(w, (0.09f64 + 0.25 + 0.64).sqrt() * dt);
        let s = syn.sample(q0, q1, dt);
        for (g, w) in s.gyr.iter().zip(w) {
            assert!((g - w).abs() < 1e-9, "{s:?}");
        }
        // acc and mag are the earth vectors seen from the sensor
        let acc_e = q1.rotate(s.acc);
        assert!((acc_e[2] - STANDARD_GRAVITY).abs() < 1e-12 && acc_e[0].abs() < 1e-12);
        let mag_e = q1.rotate(s.mag);
        for i in 0..3 {
            assert!((mag_e[i] - DEFAULT_FIELD_NWU[i]).abs() < 1e-12);
        }
        // inclination 60°, 50 µT
        let f = DEFAULT_FIELD_NWU;
        assert!(((-f[2]).atan2(f[0]).to_degrees() - 60.0).abs() < 1e-9);
        assert!(((f[0] * f[0] + f[2] * f[2]).sqrt() - 50.0).abs() < 1e-9);
    }

    #[test]
    fn noise_bias_and_drift_statistics() {
        let cfg = SynthConfig { gyr_noise: 0.01, gyr_bias: [0.1, 0.0, 0.0], gyr_bias_drift: 0.0, ..SynthConfig::ideal() };
        let mut syn = ImuSynth::new(cfg, 3);
        let q = Quat::identity();
        let n = 20_000;
        let (mut s, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let g = syn.sample(q, q, 0.01).gyr[0];
            s += g;
            s2 += g * g;
        }
        let mean = s / n as f64;
        let sd = (s2 / n as f64 - mean * mean).sqrt();
        assert!((mean - 0.1).abs() < 5e-4, "{mean}");
        assert!((sd - 0.01).abs() < 5e-4, "{sd}");

        // random walk: after T seconds the bias spread is drift·√T
        let cfg = SynthConfig { gyr_bias_drift: 0.02, ..SynthConfig::ideal() };
        let mut finals = Vec::new();
        for seed in 0..300 {
            let mut syn = ImuSynth::new(cfg.clone(), seed);
            for _ in 0..100 {
                syn.sample(q, q, 0.04); // 4 s in total
            }
            finals.push(syn.biases().0[2]);
        }
        let m = finals.iter().sum::<f64>() / finals.len() as f64;
        let sd = (finals.iter().map(|b| (b - m) * (b - m)).sum::<f64>() / finals.len() as f64).sqrt();
        assert!((sd - 0.04).abs() < 0.006, "drift sd {sd}");

        // deterministic from the seed, different across seeds
        let mk = |seed| {
            let mut s = ImuSynth::new(SynthConfig::mpu9250(), seed);
            s.sample(q, q, 0.01)
        };
        assert_eq!(mk(5), mk(5));
        assert_ne!(mk(5), mk(6));
    }
}
