//! The Madgwick filter: paper-correct and x-io-compatible updates, with input guards.

use crate::quat::{usable3, Quat, Vec3};
use crate::real::Real;

/// Which arithmetic the filter uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Mode {
    /// Madgwick's 2010 report: reference field `b = [0, bx, 0, bz]` with the objective written in
    /// `2bx`, `2bz` (eqs. 29–30 and 45–46), gradient `∇f = Jᵀ f` normalised (eq. 44), rate
    /// `q̇ = ½ q ⊗ ω − β ∇f/|∇f|`, first-order integration, renormalisation. The report's optional
    /// gyro-bias (ζ) compensation is not included (ζ = 0), as in every reference used here.
    #[default]
    Paper,
    /// The x-io `MadgwickAHRS.c` (and Arduino `MadgwickAHRS`) arithmetic, operation by operation:
    /// its `_2bx`/`_2bz` hold `bx`, `bz` (half the report's values), the IMU update is its
    /// algebraically simplified form. Inverse square roots are exact (`1/sqrt(x)`), not the
    /// fast approximation. Use it with `T = f32` to reproduce the C code bit for bit.
    Xio,
}

/// Why an update left the quaternion unchanged.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Skip {
    /// `dt` was NaN, zero or negative.
    BadDt,
    /// A gyroscope component was NaN or infinite.
    BadGyro,
    /// The arithmetic produced a non-finite or zero quaternion (e.g. an absurd gyro rate); the
    /// previous state was kept.
    NonFinite,
}

/// What an update did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UpdateKind {
    /// Gyro + accelerometer + magnetometer correction.
    Marg,
    /// Gyro + accelerometer correction (also the fallback of a MARG update whose magnetometer
    /// vector was zero, NaN, infinite or overflowing).
    Imu,
    /// Gyro integration only (the accelerometer vector was unusable).
    GyroOnly,
    /// Nothing changed.
    Skipped(Skip),
}

impl UpdateKind {
    pub fn is_skipped(self) -> bool {
        matches!(self, UpdateKind::Skipped(_))
    }
}

/// Default upper limit for `dt` in seconds (see [`Madgwick::set_max_dt`]).
pub const DEFAULT_MAX_DT: f64 = 1.0;

/// Madgwick orientation filter over `f32` or `f64`.
///
/// State: the unit quaternion `q` (w first) mapping sensor → earth (NWU). Every update takes
/// its own `dt` (seconds). Gyro in rad/s; accelerometer and magnetometer in any units (they are
/// normalised).
///
/// Input guards (both modes):
/// - `dt` NaN or ≤ 0: the sample is skipped ([`Skip::BadDt`]); `dt` > `max_dt` (default 1 s) is
///   clamped to `max_dt` (the gyro is integrated over at most `max_dt`, the correction is applied).
/// - a gyro component NaN/±∞: the sample is skipped ([`Skip::BadGyro`]).
/// - accelerometer unusable (zero, NaN/±∞ component, or a squared norm that overflows): gyro-only
///   integration, as Madgwick's code does for a zero vector.
/// - magnetometer unusable in a MARG update: the IMU update, as Madgwick's code does for a zero
///   vector.
/// - a zero or non-finite gradient: no correction this step (the C code would produce NaN).
/// - if the result is not a finite non-zero quaternion the previous state is kept
///   ([`Skip::NonFinite`]).
///
/// For valid input none of these guards changes a single operation of either mode.
#[derive(Clone, Debug)]
pub struct Madgwick<T> {
    q: Quat<T>,
    beta: T,
    mode: Mode,
    max_dt: T,
}

impl<T: Real> Madgwick<T> {
    /// Identity orientation.
    pub fn new(beta: T, mode: Mode) -> Self {
        Madgwick { q: Quat::identity(), beta, mode, max_dt: T::from_f64(DEFAULT_MAX_DT) }
    }

    /// Starts from `q` (normalised; identity if `q` is not a usable quaternion).
    pub fn with_quaternion(beta: T, mode: Mode, q: Quat<T>) -> Self {
        let mut f = Self::new(beta, mode);
        f.set_quaternion(q);
        f
    }

    pub fn quaternion(&self) -> Quat<T> {
        self.q
    }

    /// Sets the state to `q` normalised. Returns `false` (state unchanged) if `q` is zero or not
    /// finite.
    pub fn set_quaternion(&mut self, q: Quat<T>) -> bool {
        match q.normalized() {
            Some(n) => {
                self.q = n;
                true
            }
            None => false,
        }
    }

    /// Sets the state without renormalising (to mirror C code that assigns q0..q3 directly).
    /// Ignored if not finite.
    pub fn set_quaternion_raw(&mut self, q: Quat<T>) {
        if q.is_finite() {
            self.q = q;
        }
    }

    pub fn beta(&self) -> T {
        self.beta
    }

    pub fn set_beta(&mut self, beta: T) {
        if beta.is_finite() && beta >= T::ZERO {
            self.beta = beta;
        }
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    pub fn max_dt(&self) -> T {
        self.max_dt
    }

    /// Largest `dt` used by an update; larger values are clamped to it. Must be > 0.
    pub fn set_max_dt(&mut self, max_dt: T) {
        if max_dt > T::ZERO {
            self.max_dt = max_dt;
        }
    }

    fn check_dt(&self, dt: T) -> Option<T> {
        if !(dt > T::ZERO) {
            None
        } else if dt > self.max_dt {
            Some(self.max_dt)
        } else {
            Some(dt)
        }
    }

    fn commit(&mut self, q: Quat<T>, kind: UpdateKind) -> UpdateKind {
        let n2 = q.dot(q);
        if q.is_finite() && n2 > T::ZERO && n2.is_finite() {
            self.q = q;
            kind
        } else {
            UpdateKind::Skipped(Skip::NonFinite)
        }
    }

    /// Gyro (rad/s) + accelerometer update.
    pub fn update_imu(&mut self, gyr: Vec3<T>, acc: Vec3<T>, dt: T) -> UpdateKind {
        let Some(dt) = self.check_dt(dt) else {
            return UpdateKind::Skipped(Skip::BadDt);
        };
        if !(gyr[0].is_finite() && gyr[1].is_finite() && gyr[2].is_finite()) {
            return UpdateKind::Skipped(Skip::BadGyro);
        }
        let (q, kind) = if usable3(acc) {
            let q = match self.mode {
                Mode::Paper => paper_imu(self.q, gyr, acc, self.beta, dt),
                Mode::Xio => xio_imu(self.q, gyr, acc, self.beta, dt),
            };
            (q, UpdateKind::Imu)
        } else {
            (gyro_only(self.q, gyr, dt), UpdateKind::GyroOnly)
        };
        self.commit(q, kind)
    }

    /// Gyro (rad/s) + accelerometer + magnetometer update.
    pub fn update_marg(&mut self, gyr: Vec3<T>, acc: Vec3<T>, mag: Vec3<T>, dt: T) -> UpdateKind {
        if !usable3(mag) {
            return self.update_imu(gyr, acc, dt);
        }
        let Some(dt) = self.check_dt(dt) else {
            return UpdateKind::Skipped(Skip::BadDt);
        };
        if !(gyr[0].is_finite() && gyr[1].is_finite() && gyr[2].is_finite()) {
            return UpdateKind::Skipped(Skip::BadGyro);
        }
        let (q, kind) = if usable3(acc) {
            let q = match self.mode {
                Mode::Paper => paper_marg(self.q, gyr, acc, mag, self.beta, dt),
                Mode::Xio => xio_marg(self.q, gyr, acc, mag, self.beta, dt),
            };
            (q, UpdateKind::Marg)
        } else {
            (gyro_only(self.q, gyr, dt), UpdateKind::GyroOnly)
        };
        self.commit(q, kind)
    }

    /// [`update_marg`](Self::update_marg) if `mag` is `Some`, else [`update_imu`](Self::update_imu).
    pub fn update(&mut self, gyr: Vec3<T>, acc: Vec3<T>, mag: Option<Vec3<T>>, dt: T) -> UpdateKind {
        match mag {
            Some(m) => self.update_marg(gyr, acc, m, dt),
            None => self.update_imu(gyr, acc, dt),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Shared pieces
// ---------------------------------------------------------------------------------------------

/// `½ q ⊗ [0, ω]`, written as the C code writes it (same operation order in both modes).
#[inline]
fn q_dot<T: Real>(q: Quat<T>, g: Vec3<T>) -> [T; 4] {
    let (q0, q1, q2, q3) = (q.w, q.x, q.y, q.z);
    let (gx, gy, gz) = (g[0], g[1], g[2]);
    [
        T::HALF * (-q1 * gx - q2 * gy - q3 * gz),
        T::HALF * (q0 * gx + q2 * gz - q3 * gy),
        T::HALF * (q0 * gy - q1 * gz + q3 * gx),
        T::HALF * (q0 * gz + q1 * gy - q2 * gx),
    ]
}

/// `q + q̇ dt`, then `q / sqrt(q·q)` as `q * (1/sqrt(q·q))`. A zero/non-finite result is left
/// for [`Madgwick::commit`] to reject.
#[inline]
fn integrate<T: Real>(q: Quat<T>, qd: [T; 4], dt: T) -> Quat<T> {
    let mut q0 = q.w;
    let mut q1 = q.x;
    let mut q2 = q.y;
    let mut q3 = q.z;
    q0 += qd[0] * dt;
    q1 += qd[1] * dt;
    q2 += qd[2] * dt;
    q3 += qd[3] * dt;
    let recip = T::ONE / (q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3).sqrt();
    Quat::new(q0 * recip, q1 * recip, q2 * recip, q3 * recip)
}

fn gyro_only<T: Real>(q: Quat<T>, g: Vec3<T>, dt: T) -> Quat<T> {
    integrate(q, q_dot(q, g), dt)
}

/// `q̇ −= β s/|s|` unless `|s|` is zero or not finite.
#[inline]
fn apply_step<T: Real>(qd: &mut [T; 4], s: [T; 4], beta: T) {
    let n2 = s[0] * s[0] + s[1] * s[1] + s[2] * s[2] + s[3] * s[3];
    if !(n2 > T::ZERO) || !n2.is_finite() {
        return;
    }
    let recip = T::ONE / n2.sqrt();
    let s = [s[0] * recip, s[1] * recip, s[2] * recip, s[3] * recip];
    qd[0] -= beta * s[0];
    qd[1] -= beta * s[1];
    qd[2] -= beta * s[2];
    qd[3] -= beta * s[3];
}

#[inline]
fn unit<T: Real>(v: Vec3<T>) -> Vec3<T> {
    let recip = T::ONE / (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    [v[0] * recip, v[1] * recip, v[2] * recip]
}

// ---------------------------------------------------------------------------------------------
// Paper-correct (Madgwick 2010 report)
// ---------------------------------------------------------------------------------------------

/// Objective `f_g` (eq. 25 with d = [0,0,0,1]) and `J_gᵀ f_g` (eq. 26).
fn paper_imu<T: Real>(q: Quat<T>, g: Vec3<T>, acc: Vec3<T>, beta: T, dt: T) -> Quat<T> {
    let mut qd = q_dot(q, g);
    let a = unit(acc);
    let (q1, q2, q3, q4) = (q.w, q.x, q.y, q.z);
    let two = T::TWO;
    let f = [two * (q2 * q4 - q1 * q3) - a[0], two * (q1 * q2 + q3 * q4) - a[1], two * (T::HALF - q2 * q2 - q3 * q3) - a[2]];
    // J_g rows: [-2q3, 2q4, -2q1, 2q2], [2q2, 2q1, 2q4, 2q3], [0, -4q2, -4q3, 0]
    let s = [
        -two * q3 * f[0] + two * q2 * f[1],
        two * q4 * f[0] + two * q1 * f[1] - T::FOUR * q2 * f[2],
        -two * q1 * f[0] + two * q4 * f[1] - T::FOUR * q3 * f[2],
        two * q2 * f[0] + two * q3 * f[1],
    ];
    apply_step(&mut qd, s, beta);
    integrate(q, qd, dt)
}

/// Objective `[f_g; f_b]` (eqs. 25, 29) with `b = [0, bx, 0, bz]` from eqs. 45–46, and
/// `[J_g; J_b]ᵀ f` (eqs. 26, 30).
fn paper_marg<T: Real>(q: Quat<T>, g: Vec3<T>, acc: Vec3<T>, mag: Vec3<T>, beta: T, dt: T) -> Quat<T> {
    paper_marg_scaled(q, g, acc, mag, beta, dt, T::ONE)
}

/// [`paper_marg`] with the reference field scaled by `field_scale` (1 for the report; ½ gives
/// the x-io quirk, which tests use to check [`xio_marg`] independently).
#[allow(clippy::too_many_arguments)]
fn paper_marg_scaled<T: Real>(q: Quat<T>, g: Vec3<T>, acc: Vec3<T>, mag: Vec3<T>, beta: T, dt: T, field_scale: T) -> Quat<T> {
    let mut qd = q_dot(q, g);
    let a = unit(acc);
    let m = unit(mag);
    // h = q ⊗ m ⊗ q* (the measured field in the earth frame), b = [|h_xy|, 0, h_z].
    let h = q.rotate(m);
    let bx = (h[0] * h[0] + h[1] * h[1]).sqrt() * field_scale;
    let bz = h[2] * field_scale;
    let (q1, q2, q3, q4) = (q.w, q.x, q.y, q.z);
    let two = T::TWO;
    let four = T::FOUR;
    let half = T::HALF;
    let f = [
        two * (q2 * q4 - q1 * q3) - a[0],
        two * (q1 * q2 + q3 * q4) - a[1],
        two * (half - q2 * q2 - q3 * q3) - a[2],
        two * bx * (half - q3 * q3 - q4 * q4) + two * bz * (q2 * q4 - q1 * q3) - m[0],
        two * bx * (q2 * q3 - q1 * q4) + two * bz * (q1 * q2 + q3 * q4) - m[1],
        two * bx * (q1 * q3 + q2 * q4) + two * bz * (half - q2 * q2 - q3 * q3) - m[2],
    ];
    // Jacobian rows (columns q1..q4).
    let j: [[T; 4]; 6] = [
        [-two * q3, two * q4, -two * q1, two * q2],
        [two * q2, two * q1, two * q4, two * q3],
        [T::ZERO, -four * q2, -four * q3, T::ZERO],
        [-two * bz * q3, two * bz * q4, -four * bx * q3 - two * bz * q1, -four * bx * q4 + two * bz * q2],
        [-two * bx * q4 + two * bz * q2, two * bx * q3 + two * bz * q1, two * bx * q2 + two * bz * q4, -two * bx * q1 + two * bz * q3],
        [two * bx * q3, two * bx * q4 - four * bz * q2, two * bx * q1 - four * bz * q3, two * bx * q2],
    ];
    let mut s = [T::ZERO; 4];
    for (c, sc) in s.iter_mut().enumerate() {
        let mut acc_sum = T::ZERO;
        for r in 0..6 {
            acc_sum += j[r][c] * f[r];
        }
        *sc = acc_sum;
    }
    apply_step(&mut qd, s, beta);
    integrate(q, qd, dt)
}

// ---------------------------------------------------------------------------------------------
// x-io MadgwickAHRS.c, operation by operation (exact 1/sqrt)
// ---------------------------------------------------------------------------------------------

/// `MadgwickAHRSupdateIMU` with a valid (non-zero) accelerometer vector.
fn xio_imu<T: Real>(q: Quat<T>, g: Vec3<T>, acc: Vec3<T>, beta: T, dt: T) -> Quat<T> {
    let (q0, q1, q2, q3) = (q.w, q.x, q.y, q.z);
    let mut qd = q_dot(q, g);

    let recip = T::ONE / (acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2]).sqrt();
    let ax = acc[0] * recip;
    let ay = acc[1] * recip;
    let az = acc[2] * recip;

    let _2q0 = T::TWO * q0;
    let _2q1 = T::TWO * q1;
    let _2q2 = T::TWO * q2;
    let _2q3 = T::TWO * q3;
    let _4q0 = T::FOUR * q0;
    let _4q1 = T::FOUR * q1;
    let _4q2 = T::FOUR * q2;
    let _8q1 = T::EIGHT * q1;
    let _8q2 = T::EIGHT * q2;
    let q0q0 = q0 * q0;
    let q1q1 = q1 * q1;
    let q2q2 = q2 * q2;
    let q3q3 = q3 * q3;

    let s0 = _4q0 * q2q2 + _2q2 * ax + _4q0 * q1q1 - _2q1 * ay;
    let s1 = _4q1 * q3q3 - _2q3 * ax + T::FOUR * q0q0 * q1 - _2q0 * ay - _4q1 + _8q1 * q1q1 + _8q1 * q2q2 + _4q1 * az;
    let s2 = T::FOUR * q0q0 * q2 + _2q0 * ax + _4q2 * q3q3 - _2q3 * ay - _4q2 + _8q2 * q1q1 + _8q2 * q2q2 + _4q2 * az;
    let s3 = T::FOUR * q1q1 * q3 - _2q1 * ax + T::FOUR * q2q2 * q3 - _2q2 * ay;
    apply_step(&mut qd, [s0, s1, s2, s3], beta);
    integrate(q, qd, dt)
}

/// `MadgwickAHRSupdate` with valid (non-zero) accelerometer and magnetometer vectors.
#[allow(clippy::too_many_arguments)]
fn xio_marg<T: Real>(q: Quat<T>, g: Vec3<T>, acc: Vec3<T>, mag: Vec3<T>, beta: T, dt: T) -> Quat<T> {
    let (q0, q1, q2, q3) = (q.w, q.x, q.y, q.z);
    let mut qd = q_dot(q, g);
    let two = T::TWO;

    let recip = T::ONE / (acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2]).sqrt();
    let ax = acc[0] * recip;
    let ay = acc[1] * recip;
    let az = acc[2] * recip;
    let recip = T::ONE / (mag[0] * mag[0] + mag[1] * mag[1] + mag[2] * mag[2]).sqrt();
    let mx = mag[0] * recip;
    let my = mag[1] * recip;
    let mz = mag[2] * recip;

    let _2q0mx = two * q0 * mx;
    let _2q0my = two * q0 * my;
    let _2q0mz = two * q0 * mz;
    let _2q1mx = two * q1 * mx;
    let _2q0 = two * q0;
    let _2q1 = two * q1;
    let _2q2 = two * q2;
    let _2q3 = two * q3;
    let _2q0q2 = two * q0 * q2;
    let _2q2q3 = two * q2 * q3;
    let q0q0 = q0 * q0;
    let q0q1 = q0 * q1;
    let q0q2 = q0 * q2;
    let q0q3 = q0 * q3;
    let q1q1 = q1 * q1;
    let q1q2 = q1 * q2;
    let q1q3 = q1 * q3;
    let q2q2 = q2 * q2;
    let q2q3 = q2 * q3;
    let q3q3 = q3 * q3;

    let hx = mx * q0q0 - _2q0my * q3 + _2q0mz * q2 + mx * q1q1 + _2q1 * my * q2 + _2q1 * mz * q3 - mx * q2q2 - mx * q3q3;
    let hy = _2q0mx * q3 + my * q0q0 - _2q0mz * q1 + _2q1mx * q2 - my * q1q1 + my * q2q2 + _2q2 * mz * q3 - my * q3q3;
    // The x-io quirk: these hold bx and bz, not 2bx and 2bz.
    let _2bx = (hx * hx + hy * hy).sqrt();
    let _2bz = -_2q0mx * q2 + _2q0my * q1 + mz * q0q0 + _2q1mx * q3 - mz * q1q1 + _2q2 * my * q3 - mz * q2q2 + mz * q3q3;
    let _4bx = two * _2bx;
    let _4bz = two * _2bz;

    // Common sub-terms, evaluated exactly as the C expression evaluates them.
    let fax = two * q1q3 - _2q0q2 - ax;
    let fay = two * q0q1 + _2q2q3 - ay;
    let faz = T::ONE - two * q1q1 - two * q2q2 - az;
    let fmx = _2bx * (T::HALF - q2q2 - q3q3) + _2bz * (q1q3 - q0q2) - mx;
    let fmy = _2bx * (q1q2 - q0q3) + _2bz * (q0q1 + q2q3) - my;
    let fmz = _2bx * (q0q2 + q1q3) + _2bz * (T::HALF - q1q1 - q2q2) - mz;

    let s0 = -_2q2 * fax + _2q1 * fay - _2bz * q2 * fmx + (-_2bx * q3 + _2bz * q1) * fmy + _2bx * q2 * fmz;
    let s1 = _2q3 * fax + _2q0 * fay - T::FOUR * q1 * faz + _2bz * q3 * fmx + (_2bx * q2 + _2bz * q0) * fmy + (_2bx * q3 - _4bz * q1) * fmz;
    let s2 = -_2q0 * fax + _2q3 * fay - T::FOUR * q2 * faz
        + (-_4bx * q2 - _2bz * q0) * fmx
        + (_2bx * q1 + _2bz * q3) * fmy
        + (_2bx * q0 - _4bz * q2) * fmz;
    let s3 = _2q1 * fax + _2q2 * fay + (-_4bx * q3 + _2bz * q1) * fmx + (-_2bx * q0 + _2bz * q2) * fmy + _2bx * q1 * fmz;
    apply_step(&mut qd, [s0, s1, s2, s3], beta);
    integrate(q, qd, dt)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quat::Quat;

    /// Deterministic test vectors from the crate's generator.
    struct Lcg(crate::synth::SplitMix64);
    impl Lcg {
        fn new(seed: u64) -> Self {
            Lcg(crate::synth::SplitMix64::new(seed))
        }
        fn f(&mut self) -> f64 {
            self.0.range(-1.0, 1.0)
        }
        fn v(&mut self, s: f64) -> Vec3<f64> {
            [self.f() * s, self.f() * s, self.f() * s]
        }
        fn q(&mut self) -> Quat<f64> {
            Quat::new(self.f(), self.f(), self.f(), self.f()).normalized().unwrap()
        }
    }

    fn close(a: Quat<f64>, b: Quat<f64>, tol: f64) -> bool {
        (a.w - b.w).abs() <= tol && (a.x - b.x).abs() <= tol && (a.y - b.y).abs() <= tol && (a.z - b.z).abs() <= tol
    }

    #[test]
    fn xio_marg_is_the_report_gradient_with_half_the_field() {
        // Independent check of the transcription: x-io's s = Jᵀf of the report with b/2.
        let mut r = Lcg::new(11);
        for _ in 0..500 {
            let (q, g, a, m) = (r.q(), r.v(3.0), r.v(10.0), r.v(50.0));
            let beta = 0.3;
            let x = xio_marg(q, g, a, m, beta, 0.01);
            let p = paper_marg_scaled(q, g, a, m, beta, 0.01, 0.5);
            assert!(close(x, p, 1e-12), "{x:?} vs {p:?}");
            // and the report's own field differs (the quirk matters)
            let full = paper_marg(q, g, a, m, beta, 0.01);
            assert!(!close(x, full, 1e-9));
        }
    }

    #[test]
    fn xio_imu_is_the_report_imu_update() {
        let mut r = Lcg::new(12);
        for _ in 0..500 {
            let (q, g, a) = (r.q(), r.v(3.0), r.v(10.0));
            let x = xio_imu(q, g, a, 0.2, 0.01);
            let p = paper_imu(q, g, a, 0.2, 0.01);
            assert!(close(x, p, 1e-12), "{x:?} vs {p:?}");
        }
    }

    #[test]
    fn f32_tracks_f64() {
        let mut r = Lcg::new(13);
        for mode in [Mode::Paper, Mode::Xio] {
            let mut a = Madgwick::<f64>::new(0.1, mode);
            let mut b = Madgwick::<f32>::new(0.1, mode);
            for _ in 0..2000 {
                let (g, acc, m) = (r.v(1.0), r.v(10.0), r.v(50.0));
                let c = |v: Vec3<f64>| [v[0] as f32, v[1] as f32, v[2] as f32];
                a.update_marg(g, acc, m, 0.01);
                b.update_marg(c(g), c(acc), c(m), 0.01);
            }
            let d = a.quaternion().angle_to(b.quaternion().cast());
            assert!(d < 1e-3, "{mode:?}: {d}");
        }
    }

    const G: Vec3<f64> = [0.1, -0.2, 0.3];
    const A: Vec3<f64> = [0.5, 0.2, 9.7];
    const M: Vec3<f64> = [20.0, 3.0, -40.0];

    fn start(mode: Mode) -> Madgwick<f64> {
        Madgwick::with_quaternion(0.1, mode, Quat::from_euler_zyx(0.2, -0.3, 1.0))
    }

    #[test]
    fn bad_acc_falls_back_to_gyro_only() {
        for mode in [Mode::Paper, Mode::Xio] {
            let mut reference = start(mode);
            reference.set_beta(0.0);
            reference.update_imu(G, A, 0.01); // β = 0: pure gyro integration
            for bad in [[0.0, 0.0, 0.0], [f64::NAN, 0.0, 9.8], [f64::INFINITY, 0.0, 0.0], [1e200, 1e200, 0.0]] {
                for with_mag in [false, true] {
                    let mut f = start(mode);
                    let k = if with_mag { f.update_marg(G, bad, M, 0.01) } else { f.update_imu(G, bad, 0.01) };
                    assert_eq!(k, UpdateKind::GyroOnly, "{mode:?} {bad:?}");
                    assert!(close(f.quaternion(), reference.quaternion(), 1e-15));
                }
            }
        }
    }

    #[test]
    fn bad_mag_falls_back_to_imu() {
        for mode in [Mode::Paper, Mode::Xio] {
            let mut reference = start(mode);
            assert_eq!(reference.update_imu(G, A, 0.01), UpdateKind::Imu);
            for bad in [[0.0, 0.0, 0.0], [0.0, f64::NAN, 0.0], [0.0, 0.0, f64::NEG_INFINITY], [1e300, 0.0, 0.0]] {
                let mut f = start(mode);
                assert_eq!(f.update_marg(G, A, bad, 0.01), UpdateKind::Imu);
                assert_eq!(f.quaternion(), reference.quaternion());
            }
            let mut f = start(mode);
            assert_eq!(f.update(G, A, None, 0.01), UpdateKind::Imu);
            assert_eq!(f.update(G, A, Some(M), 0.01), UpdateKind::Marg);
        }
    }

    #[test]
    fn bad_gyro_and_dt_skip_the_sample() {
        for mode in [Mode::Paper, Mode::Xio] {
            let f0 = start(mode);
            for (g, dt, why) in [
                ([f64::NAN, 0.0, 0.0], 0.01, Skip::BadGyro),
                ([0.0, f64::INFINITY, 0.0], 0.01, Skip::BadGyro),
                (G, 0.0, Skip::BadDt),
                (G, -0.01, Skip::BadDt),
                (G, f64::NAN, Skip::BadDt),
            ] {
                let mut f = f0.clone();
                assert_eq!(f.update_marg(g, A, M, dt), UpdateKind::Skipped(why));
                assert_eq!(f.update_imu(g, A, dt), UpdateKind::Skipped(why));
                assert_eq!(f.quaternion(), f0.quaternion());
            }
        }
    }

    #[test]
    fn huge_dt_is_clamped_to_max_dt() {
        for mode in [Mode::Paper, Mode::Xio] {
            let mut a = start(mode);
            let mut b = start(mode);
            let mut c = start(mode);
            a.update_marg(G, A, M, 1e6);
            b.update_marg(G, A, M, DEFAULT_MAX_DT);
            c.update_marg(G, A, M, f64::INFINITY);
            assert_eq!(a.quaternion(), b.quaternion());
            assert_eq!(c.quaternion(), b.quaternion());
            let mut d = start(mode);
            d.set_max_dt(0.05);
            let mut e = start(mode);
            d.update_imu(G, A, 3.0);
            e.update_imu(G, A, 0.05);
            assert_eq!(d.quaternion(), e.quaternion());
            assert!(a.quaternion().is_finite());
        }
    }

    #[test]
    fn zero_gradient_does_not_produce_nan() {
        // Perfectly aligned: f = 0, ∇f = 0. The C code computes 0 · (1/sqrt(0)) = NaN here.
        for mode in [Mode::Paper, Mode::Xio] {
            let mut f = Madgwick::<f32>::new(0.1, mode);
            assert_eq!(f.update_imu([0.0; 3], [0.0, 0.0, 1.0], 0.01), UpdateKind::Imu);
            assert_eq!(f.quaternion(), Quat::identity());
        }
        let mut f = Madgwick::<f32>::new(0.1, Mode::Paper);
        assert_eq!(f.update_marg([0.0; 3], [0.0, 0.0, 9.8], [20.0, 0.0, -40.0], 0.01), UpdateKind::Marg);
        assert_eq!(f.quaternion(), Quat::identity());
    }

    #[test]
    fn absurd_values_never_give_nan_and_the_filter_recovers() {
        for mode in [Mode::Paper, Mode::Xio] {
            let mut f = Madgwick::<f32>::new(0.5, mode);
            type Row = (Vec3<f32>, Vec3<f32>, Vec3<f32>, f32);
            let garbage: [Row; 10] = [
                ([1e30, -1e30, 1e30], [0.0, 0.0, 9.8], [20.0, 0.0, -40.0], 0.01),
                ([f32::MAX, f32::MAX, f32::MAX], [f32::MAX, 0.0, 0.0], [f32::MIN, 0.0, 0.0], 0.01),
                ([34.9, -34.9, 34.9], [156.9, 156.9, -156.9], [4912.0, 4912.0, -4912.0], 0.01), // saturated
                ([0.0; 3], [1e-30, 1e-30, 1e-30], [1e-30, 0.0, 0.0], 0.01),                     // squared norms underflow
                ([f32::NAN; 3], [f32::NAN; 3], [f32::NAN; 3], f32::NAN),
                ([1.0; 3], [1.0; 3], [1.0; 3], f32::INFINITY),
                ([1.0; 3], [f32::INFINITY; 3], [1.0; 3], 0.01),
                ([f32::MIN_POSITIVE; 3], [f32::MIN_POSITIVE, 0.0, 0.0], [0.0, f32::MIN_POSITIVE, 0.0], 1e-30),
                ([3.0e19, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], 1.0),
                ([-1e38, 1e38, 0.0], [1e19, 1e19, 1e19], [1e19, -1e19, 1e19], 0.5),
            ];
            for _ in 0..50 {
                for (g, a, m, dt) in garbage {
                    f.update_marg(g, a, m, dt);
                    assert!(f.quaternion().is_finite(), "{mode:?} {g:?} {a:?} {m:?} {dt}");
                    let n = f.quaternion().norm();
                    assert!((n - 1.0).abs() < 1e-3, "{mode:?} norm {n}");
                    f.update_imu(g, a, dt);
                    assert!(f.quaternion().is_finite());
                }
            }
            // Recovery: a level sensor facing north converges back.
            for _ in 0..3000 {
                f.update_marg([0.0; 3], [0.0, 0.0, 9.8], [20.0, 0.0, -40.0], 0.01);
            }
            let err = f.quaternion().angle_to(Quat::identity()).to_degrees();
            assert!(err < 0.5, "{mode:?}: {err}° after recovery");
        }
    }

    #[test]
    fn overflowing_integration_keeps_the_previous_state() {
        for mode in [Mode::Paper, Mode::Xio] {
            let mut f = Madgwick::<f32>::new(0.1, mode);
            let q0 = f.quaternion();
            assert_eq!(f.update_imu([3e38, 0.0, 0.0], [0.0, 0.0, 1.0], 1.0), UpdateKind::Skipped(Skip::NonFinite));
            assert_eq!(f.quaternion(), q0);
            assert_eq!(f.update_marg([0.0, -3e38, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, -1.0], 1.0), UpdateKind::Skipped(Skip::NonFinite));
            assert_eq!(f.quaternion(), q0);
        }
    }

    #[test]
    fn set_quaternion_rejects_garbage() {
        let mut f = Madgwick::<f64>::new(0.1, Mode::Paper);
        assert!(!f.set_quaternion(Quat::new(f64::NAN, 0.0, 0.0, 0.0)));
        assert!(!f.set_quaternion(Quat::new(0.0, 0.0, 0.0, 0.0)));
        assert_eq!(f.quaternion(), Quat::identity());
        assert!(f.set_quaternion(Quat::new(0.0, 2.0, 0.0, 0.0)));
        assert_eq!(f.quaternion(), Quat::new(0.0, 1.0, 0.0, 0.0));
        f.set_quaternion_raw(Quat::new(f64::NAN, 0.0, 0.0, 0.0));
        assert_eq!(f.quaternion(), Quat::new(0.0, 1.0, 0.0, 0.0));
        f.set_beta(f64::NAN);
        assert_eq!(f.beta(), 0.1);
        f.set_max_dt(-1.0);
        assert_eq!(f.max_dt(), DEFAULT_MAX_DT);
    }
}
