//! Offline VQF: the acausal (forward-backward) variant of Laidig & Seel's filter (Information
//! Fusion 91, 2023, the offline version described there and in the authors' reference
//! implementation, PyPI `vqf` 2.1.2 `offlineVQF`) (std).
//!
//! With the whole recording at hand, each quantity the online filter estimates causally is
//! estimated from both sides:
//!
//! 1. **Bias, rest and disturbance.** The online filter runs forward, then again from its initial
//!    state backward in time (gyro negated, so that the reversed motion is consistent). At each
//!    row the two bias estimates are fused by their covariances (the backward run sees the
//!    negated bias): `b = (P₁⁻¹ + P₂⁻¹)⁻¹ (P₁⁻¹ b₁ − P₂⁻¹ b₂)`, with the uncertainty of the fused
//!    covariance. Rest counts where either run detected it; a magnetic disturbance only where
//!    both did.
//! 2. **Strapdown integration** of the bias-corrected gyro from the identity: `q₃D`.
//! 3. **Inclination.** The accelerometer is brought into that integration frame
//!    (`a_I = q₃D ⊗ a ⊗ q₃D*`) and low-passed there with VQF's second-order Butterworth (τ_acc)
//!    forward and then backward (zero phase; forward start-up by averaging the first τ_acc, the
//!    backward pass starting from the steady state of the last value). A running correction
//!    quaternion then rotates each filtered `a_I` onto the vertical, as the online
//!    filter does: `q₆D = q_acc ⊗ q₃D`.
//! 4. **Heading.** At each magnetometer sample the disagreement `δ = atan2(m_E,x, m_E,y)` of the
//!    magnetometer in the 6D frame is computed; δ is filtered by VQF's first-order step (gain
//!    from τ_mag, start-up gain 1/N, disturbance rejection from the fused disturbance flags)
//!    forward, and the result filtered again backward. `q₉D = [cos δ/2, 0, 0, sin δ/2] ⊗ q₆D`.
//!
//! The frames are VQF's (ENU); [`OfflineRun`] returns NWU like the rest of the crate.
//!
//! Beyond the reference (which takes one period and a magnetometer sample on every row): rows
//! may carry their own Δt (used by both online runs and the integration), the magnetometer may
//! be fresh on some rows only (the heading filter then steps on those rows and δ is
//! interpolated between them), and unusable rows are skipped as the online filter skips them
//! (a bad gyro or Δt keeps the integration where it was; an unusable accelerometer holds the
//! last good inertial-frame value). For the reference's input the operations are its own.
//!
//! Memory: [`offline_vqf_rows`] reads its input through [`OfflineRows`] (so a source can keep raw
//! counts and convert them as they are read) and hands the results to an [`OfflineSink`] row by
//! row; besides the source it holds [`OFFLINE_BYTES_PER_ROW`] (97) bytes per row — 70 MB per hour
//! of one sensor at 200 Hz. [`offline_vqf`] is the same filter over arrays, collecting an
//! [`OfflineRun`].

use crate::quat::Vec3;
use crate::vqf::{check_lengths, enu_to_nwu, MagInput, PeriodTracking, SamplePeriods, Vqf, VqfError, VqfOptions, VqfParams, VqfStats};

/// Input of [`offline_vqf`].
#[derive(Clone, Copy, Debug, Default)]
pub struct OfflineInput<'a> {
    /// rad/s.
    pub gyr: &'a [Vec3<f64>],
    /// m/s².
    pub acc: &'a [Vec3<f64>],
    /// Any unit; `None`: 6D only.
    pub mag: Option<&'a [Vec3<f64>]>,
    /// Rows whose magnetometer sample is new (`None`: every row). A false row's `mag` is ignored.
    pub mag_fresh: Option<&'a [bool]>,
    /// Each row's real interval in seconds (`None`: `VqfOptions::ts` for every row).
    pub dt: Option<&'a [f64]>,
}

/// Per-row results. Quaternions are sensor → NWU, w first.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OfflineRun {
    /// 9D orientation; the 6D one when there is no magnetometer.
    pub quat: Vec<[f64; 4]>,
    /// 6D orientation (heading free), rotated to NWU by the same fixed turn as `quat`.
    pub quat_6d: Vec<[f64; 4]>,
    /// Heading offset δ between the 6D and the 9D frame, rad (0 without a magnetometer).
    pub delta: Vec<f64>,
    /// Fused gyro bias estimate, rad/s.
    pub bias: Vec<Vec3<f64>>,
    /// Its uncertainty, rad/s.
    pub bias_sigma: Vec<f64>,
    pub rest: Vec<bool>,
    pub mag_disturbance: Vec<bool>,
    /// The forward online run's counters (the backward run sees the same rows).
    pub stats: VqfStats,
}

type M3 = [[f64; 3]; 3];

/// 3×3 inverse by the adjugate; zero if (nearly) singular, so that an estimate without
/// information drops out of the covariance-weighted mean.
fn inv3(m: &M3) -> M3 {
    let a = m[1][1] * m[2][2] - m[1][2] * m[2][1];
    let b = m[1][2] * m[2][0] - m[1][0] * m[2][2];
    let c = m[1][0] * m[2][1] - m[1][1] * m[2][0];
    let det = m[0][0] * a + m[0][1] * b + m[0][2] * c;
    if !(det.abs() > f64::EPSILON) || !det.is_finite() {
        return [[0.0; 3]; 3];
    }
    let d = m[0][2] * m[2][1] - m[0][1] * m[2][2];
    let e = m[0][0] * m[2][2] - m[0][2] * m[2][0];
    let f = m[0][1] * m[2][0] - m[0][0] * m[2][1];
    let g = m[0][1] * m[1][2] - m[0][2] * m[1][1];
    let h = m[0][2] * m[1][0] - m[0][0] * m[1][2];
    let i = m[0][0] * m[1][1] - m[0][1] * m[1][0];
    [[a / det, d / det, g / det], [b / det, e / det, h / det], [c / det, f / det, i / det]]
}

fn mul3(m: &M3, v: Vec3<f64>) -> Vec3<f64> {
    [
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    ]
}

fn add3(a: &M3, b: &M3) -> M3 {
    let mut o = *a;
    for (ro, rb) in o.iter_mut().zip(b) {
        for (x, y) in ro.iter_mut().zip(rb) {
            *x += y;
        }
    }
    o
}

fn normal3(v: Vec3<f64>) -> bool {
    let n2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    n2.is_finite() && n2 >= f64::MIN_POSITIVE
}

/// `q ⊗ [0, v] ⊗ q*` written out (the rotation matrix of q applied to v).
fn rotate(q: &[f64; 4], v: Vec3<f64>) -> Vec3<f64> {
    let [w, x, y, z] = *q;
    [
        (1.0 - 2.0 * y * y - 2.0 * z * z) * v[0] + 2.0 * v[1] * (y * x - w * z) + 2.0 * v[2] * (w * y + z * x),
        2.0 * v[0] * (w * z + x * y) + v[1] * (1.0 - 2.0 * x * x - 2.0 * z * z) + 2.0 * v[2] * (y * z - x * w),
        2.0 * v[0] * (z * x - w * y) + 2.0 * v[1] * (w * x + z * y) + v[2] * (1.0 - 2.0 * x * x - 2.0 * y * y),
    ]
}

fn qmul(a: &[f64; 4], b: &[f64; 4]) -> [f64; 4] {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

fn normalize<const N: usize>(v: &mut [f64; N]) {
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    if n < f64::EPSILON {
        return;
    }
    for x in v.iter_mut() {
        *x /= n;
    }
}

/// VQF's second-order Butterworth low-pass for time constant `tau` at period `ts`: numerator b,
/// denominator a₁, a₂ (a₀ = 1). Its cut-off is `√2 / (2π τ)`, the bilinear transform prewarped.
fn butter2(tau: f64, ts: f64) -> ([f64; 3], [f64; 2]) {
    let fc = (core::f64::consts::SQRT_2 / (2.0 * core::f64::consts::PI)) / tau;
    let c = (core::f64::consts::PI * fc * ts).tan();
    let d = c * c + core::f64::consts::SQRT_2 * c + 1.0;
    let b0 = c * c / d;
    ([b0, 2.0 * b0, b0], [2.0 * (c * c - 1.0) / d, (1.0 - core::f64::consts::SQRT_2 * c + c * c) / d])
}

/// One step of the section in direct form II transposed.
#[inline]
fn step(x: f64, b: &[f64; 3], a: &[f64; 2], s: &mut [f64; 2]) -> f64 {
    let y = b[0] * x + s[0];
    s[0] = b[1] * x - a[0] * y + s[1];
    s[1] = b[2] * x - a[1] * y;
    y
}

/// The state in which the section outputs `x0` for a constant input `x0`.
fn steady(x0: f64, b: &[f64; 3], a: &[f64; 2]) -> [f64; 2] {
    [x0 * (1.0 - b[0]), x0 * (b[2] - a[1])]
}

/// Zero-phase low-pass of 3-vectors in place (read and written through `get`/`set`): forward (the
/// first rows up to `tau` seconds give their running mean, whose last value starts the filter),
/// then backward from the steady state of the last forward output.
fn filtfilt<T>(x: &mut [T], get: impl Fn(&T) -> Vec3<f64>, set: impl Fn(&mut T, Vec3<f64>), tau: f64, ts: f64) {
    let n = x.len();
    if n == 0 {
        return;
    }
    let (b, a) = butter2(tau, ts);
    let mut s = [[0.0f64; 2]; 3];
    let mut sum = [0.0f64; 3];
    let mut count = 0usize;
    let mut started = false;
    for t in x.iter_mut() {
        let mut v = get(t);
        if started {
            for k in 0..3 {
                v[k] = step(v[k], &b, &a, &mut s[k]);
            }
        } else {
            count += 1;
            for k in 0..3 {
                sum[k] += v[k];
                v[k] = sum[k] / count as f64;
            }
            if count as f64 * ts >= tau {
                for k in 0..3 {
                    s[k] = steady(v[k], &b, &a);
                }
                started = true;
            }
        }
        set(t, v);
    }
    let last = get(&x[n - 1]);
    for k in 0..3 {
        s[k] = steady(last[k], &b, &a);
    }
    for t in x.iter_mut().rev() {
        let mut v = get(t);
        for k in 0..3 {
            v[k] = step(v[k], &b, &a, &mut s[k]);
        }
        set(t, v);
    }
}

fn gain_from_tau(tau: f64, ts: f64) -> f64 {
    if tau < 0.0 {
        0.0
    } else if tau == 0.0 {
        1.0
    } else {
        1.0 - (-ts / tau).exp()
    }
}

fn wrap_pi(a: f64) -> f64 {
    use core::f64::consts::PI;
    if a > PI {
        a - 2.0 * PI
    } else if a < -PI {
        a + 2.0 * PI
    } else {
        a
    }
}

/// VQF's heading filter over the rows in `rows` (in the order given), in place in the slots' δ.
fn filter_delta(slots: &mut [Slot], rows: &mut dyn Iterator<Item = usize>, flags: &[u8], mag_ts: f64, params: &VqfParams) {
    let k_mag = gain_from_tau(params.tau_mag, mag_ts);
    let mut k_init = 1.0f64;
    let mut reject_t = 0.0f64;
    let mut d: Option<f64> = None;
    for j in rows {
        let cur = *d.get_or_insert(slots[j][DELTA]);
        let dis = wrap_pi(slots[j][DELTA] - cur);
        let mut k = k_mag;
        if params.mag_dist_rejection_enabled {
            if flags[j] & F_DIST != 0 {
                if reject_t <= params.mag_max_rejection_time {
                    reject_t += mag_ts;
                    k = 0.0;
                } else {
                    k /= params.mag_rejection_factor;
                }
            } else {
                reject_t = (reject_t - params.mag_rejection_factor * mag_ts).max(0.0);
            }
        }
        if k_init != 0.0 {
            // at least 1/N in the first samples, until N·Ts exceeds τ_mag
            if k < k_init {
                k = k_init;
            }
            k_init /= k_init + 1.0;
            if k_init * params.tau_mag < mag_ts {
                k_init = 0.0;
            }
        }
        let next = wrap_pi(cur + k * dis);
        d = Some(next);
        slots[j][DELTA] = next;
    }
}

/// The periods the offline filter runs at: the mean gyro period of the rows' Δt (valid values
/// within 0.8–1.25× their median, so that gaps do not count; NaN and ≤ 0 are left out) and the mean
/// interval between the rows where a magnetometer sample arrived (`fresh`; `None`: the nominal
/// magnetometer period scaled as the gyro's); the given periods where there is nothing to measure.
pub fn measure_periods(dt: &[f64], fresh: Option<&[bool]>, nominal: &SamplePeriods) -> SamplePeriods {
    let robust_mean = |v: &mut Vec<f64>| -> Option<f64> {
        v.retain(|x| *x > 0.0 && x.is_finite());
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let med = v[v.len() / 2];
        let kept: Vec<f64> = v.iter().copied().filter(|x| *x >= 0.8 * med && *x <= 1.25 * med).collect();
        Some(kept.iter().sum::<f64>() / kept.len() as f64)
    };
    let mut out = *nominal;
    if let Some(mean) = robust_mean(&mut dt.to_vec()) {
        out.acc_s = nominal.acc_s * mean / nominal.gyr_s;
        out.gyr_s = mean;
    }
    if let Some(fresh) = fresh {
        let mut intervals = Vec::new();
        let mut since: Option<f64> = None;
        for (d, f) in dt.iter().zip(fresh) {
            if let Some(s) = since.as_mut() {
                if *d > 0.0 && d.is_finite() {
                    *s += d;
                }
            }
            if *f {
                if let Some(s) = since {
                    intervals.push(s);
                }
                since = Some(0.0);
            }
        }
        if let Some(mean) = robust_mean(&mut intervals) {
            out.mag_s = mean;
        }
    } else {
        out.mag_s = out.gyr_s * nominal.mag_s / nominal.gyr_s;
    }
    out
}

/// One row of a recording as [`OfflineRows`] hands it to the offline filter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OfflineRow {
    /// rad/s.
    pub gyr: Vec3<f64>,
    /// m/s².
    pub acc: Vec3<f64>,
    /// The magnetometer: a new sample, none, or an overflow (counted as an arrival, not used).
    pub mag: MagInput,
    /// The row's real interval in seconds (`None`: the gyro period).
    pub dt: Option<f64>,
}

/// A recording the offline filter reads row by row, several times and in both directions, so that
/// it need not be held as f64 arrays (a session's raw counts are converted as they are read).
pub trait OfflineRows {
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Row `i` (`i < len()`); the same values every time it is asked.
    fn row(&self, i: usize) -> OfflineRow;
}

/// What the offline filter found for one row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OfflineOut {
    /// 9D orientation, sensor → NWU, w first (the 6D one without a magnetometer).
    pub quat: [f64; 4],
    /// 6D orientation, rotated to NWU by the same fixed turn.
    pub quat_6d: [f64; 4],
    /// Heading offset δ between the 6D and the 9D frame, rad.
    pub delta: f64,
    pub rest: bool,
    pub mag_disturbance: bool,
    /// False if the online filter skipped the row (bad gyro or Δt): its orientation is the
    /// previous row's.
    pub used: bool,
}

/// Where [`offline_vqf_rows`] puts its results.
pub trait OfflineSink {
    /// Row `i`'s fused gyro bias (rad/s) and its uncertainty (rad/s), in ascending row order,
    /// all before the first [`row`](Self::row).
    fn bias(&mut self, _i: usize, _bias: Vec3<f64>, _sigma: f64) {}
    /// Row `i`'s result, in ascending row order.
    fn row(&mut self, i: usize, out: &OfflineOut);
}

/// Working memory of [`offline_vqf_rows`] per row, bytes (besides what the source holds): twelve
/// f64 that hold, in turn, the backward run's inverse bias covariance and weighted bias, then the
/// integrated orientation and the accelerometer in its frame, then the 6D orientation and the
/// heading offset; and one byte of flags.
pub const OFFLINE_BYTES_PER_ROW: usize = 12 * 8 + 1;

const F_REST: u8 = 1;
const F_DIST: u8 = 2;
const F_USED: u8 = 4;
const F_FRESH: u8 = 8;
/// Slot layout in the later stages: orientation [0..4], accelerometer [4..7], δ at [4].
const ACC: usize = 4;
const DELTA: usize = 4;

type Slot = [f64; 12];

fn q_of(s: &Slot) -> [f64; 4] {
    [s[0], s[1], s[2], s[3]]
}

fn acc_of(s: &Slot) -> Vec3<f64> {
    [s[ACC], s[ACC + 1], s[ACC + 2]]
}

fn set_acc(s: &mut Slot, v: Vec3<f64>) {
    s[ACC..ACC + 3].copy_from_slice(&v);
}

/// The offline filter over a row source, with the sample periods already known (e.g. from
/// [`measure_periods`]); `has_mag` false runs it in 6D (the rows' magnetometer ignored);
/// `start_bias` (rad/s, and its uncertainty) is a gyro-bias start value for both online runs, e.g.
/// from the same sensor's previous stretch of data (`None`: VQF's own start). Results go to `sink`
/// in ascending row order; the forward online run's counters are returned. It holds
/// [`OFFLINE_BYTES_PER_ROW`] bytes per row besides the source.
///
/// The operations are those of the reference's `offlineVQF` (see the module docs), in an order that
/// needs less memory: the backward online run comes first and keeps only what the bias fusion
/// needs; the forward run fuses the two estimates as it goes and integrates at once.
pub fn offline_vqf_rows(
    rows: &dyn OfflineRows,
    periods: SamplePeriods,
    params: &VqfParams,
    has_mag: bool,
    start_bias: Option<(Vec3<f64>, f64)>,
    sink: &mut dyn OfflineSink,
) -> Result<VqfStats, VqfError> {
    let n = rows.len();
    // `sign` −1 for the backward run, which sees the negated gyro and so the negated bias.
    let new_filter = |sign: f64| -> Result<Vqf, VqfError> {
        let mut v = Vqf::with_params(periods, *params)?;
        // The whole recording's periods are known here: no need to track them.
        v.set_period_tracking(PeriodTracking { enabled: false, ..Default::default() });
        if let Some((b, sigma)) = start_bias {
            v.set_bias(b.map(|x| sign * x), Some(sigma));
        }
        Ok(v)
    };
    let mag_in = |r: &OfflineRow| if has_mag { r.mag } else { MagInput::None };

    // 1. the backward online run (gyro negated), from VQF's initial state
    let mut flags = vec![0u8; n];
    let mut slots: Vec<Slot> = vec![[0.0; 12]; n];
    let mut vqf = new_filter(-1.0)?;
    for i in (0..n).rev() {
        let r = rows.row(i);
        let g = r.gyr;
        vqf.update([-g[0], -g[1], -g[2]], r.acc, mag_in(&r), r.dt);
        flags[i] = ((vqf.rest_detected() as u8) * F_REST) | ((vqf.mag_disturbance() as u8) * F_DIST);
        let p2_inv = inv3(&vqf.bias_covariance());
        let b2 = mul3(&p2_inv, vqf.bias().rad_s);
        let s = &mut slots[i];
        for (k, row) in p2_inv.iter().enumerate() {
            s[3 * k..3 * k + 3].copy_from_slice(row);
        }
        s[9..12].copy_from_slice(&b2);
    }

    // 2. the forward run; the two bias estimates fused by their covariances; strapdown
    //    integration with the fused bias; the accelerometer brought into that frame
    let mut vqf = new_filter(1.0)?;
    let max_dt = vqf.max_dt();
    let mut q = [1.0, 0.0, 0.0, 0.0];
    let mut first_acc: Option<usize> = None;
    let mut last_acc = [0.0; 3];
    for i in 0..n {
        let r = rows.row(i);
        let o = vqf.update(r.gyr, r.acc, mag_in(&r), r.dt);
        let used = o.skipped.is_none();
        let rest = vqf.rest_detected() || flags[i] & F_REST != 0;
        let dist = vqf.mag_disturbance() && flags[i] & F_DIST != 0;
        flags[i] = ((rest as u8) * F_REST) | ((dist as u8) * F_DIST) | ((used as u8) * F_USED);
        let s = &mut slots[i];
        let p2_inv = [[s[0], s[1], s[2]], [s[3], s[4], s[5]], [s[6], s[7], s[8]]];
        let b2 = [s[9], s[10], s[11]];
        let p1_inv = inv3(&vqf.bias_covariance());
        let b1 = mul3(&p1_inv, vqf.bias().rad_s);
        let p = inv3(&add3(&p1_inv, &p2_inv));
        let bias = mul3(&p, [b1[0] - b2[0], b1[1] - b2[1], b1[2] - b2[2]]);
        // uncertainty as VQF states it: Gershgorin bound of the largest eigenvalue
        let row_sum = |r: usize| p[r][0].abs() + p[r][1].abs() + p[r][2].abs();
        let bound = row_sum(0).max(row_sum(1)).max(row_sum(2));
        let sigma = (bound.sqrt() * (core::f64::consts::PI / 100.0 / 180.0)).min(params.bias_sigma_init);
        sink.bias(i, bias, sigma);
        if used {
            let ts = r.dt.map_or(periods.gyr_s, |d| d.min(max_dt));
            let w = [r.gyr[0] - bias[0], r.gyr[1] - bias[1], r.gyr[2] - bias[2]];
            let norm = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
            if norm > f64::EPSILON {
                let angle = norm * ts;
                let c = (angle / 2.0).cos();
                let sn = (angle / 2.0).sin() / norm;
                q = qmul(&q, &[c, sn * w[0], sn * w[1], sn * w[2]]);
                normalize(&mut q);
            }
        }
        s[0..4].copy_from_slice(&q);
        if normal3(r.acc) {
            first_acc.get_or_insert(i);
            last_acc = rotate(&q, r.acc);
        }
        set_acc(s, last_acc);
    }

    // 3. inclination: zero-phase low-pass of the accelerometer in the integration frame, then the
    //    running correction onto the vertical
    if let Some(first) = first_acc {
        let a0 = acc_of(&slots[first]);
        for s in &mut slots[..first] {
            set_acc(s, a0);
        }
        filtfilt(&mut slots, acc_of, set_acc, params.tau_acc, periods.acc_s);
        let mut q_acc = [1.0, 0.0, 0.0, 0.0];
        for s in &mut slots {
            let mut e = rotate(&q_acc, acc_of(s));
            normalize(&mut e);
            let qw = ((e[2] + 1.0) / 2.0).sqrt();
            let corr = if qw > 1e-6 {
                [qw, 0.5 * e[1] / qw, -0.5 * e[0] / qw, 0.0]
            } else {
                // within 0.0001° of upside down: turn half way about x
                [0.0, 1.0, 0.0, 0.0]
            };
            q_acc = qmul(&corr, &q_acc);
            normalize(&mut q_acc);
            let q6 = qmul(&q_acc, &q_of(s));
            s[0..4].copy_from_slice(&q6);
        }
    }

    // 4. heading: the disagreement δ at each usable magnetometer sample, filtered forward, then
    //    backward, and interpolated between the samples
    for s in &mut slots {
        s[DELTA] = 0.0;
    }
    if has_mag {
        for i in 0..n {
            if flags[i] & F_USED == 0 {
                continue;
            }
            if let MagInput::Fresh(m) = rows.row(i).mag {
                if normal3(m) {
                    let e = rotate(&q_of(&slots[i]), m);
                    slots[i][DELTA] = e[0].atan2(e[1]);
                    flags[i] |= F_FRESH;
                }
            }
        }
        let fresh = |i: &usize| flags[*i] & F_FRESH != 0;
        filter_delta(&mut slots, &mut (0..n).filter(fresh), &flags, periods.mag_s, params);
        filter_delta(&mut slots, &mut (0..n).rev().filter(fresh), &flags, periods.mag_s, params);
        interpolate_between(&mut slots, |i| flags[i] & F_FRESH != 0);
    }

    // 5. q₉D = [cos δ/2, 0, 0, sin δ/2] ⊗ q₆D
    for (i, s) in slots.iter().enumerate() {
        let q6 = q_of(s);
        let q9 = if has_mag {
            let (sn, c) = (s[DELTA] / 2.0).sin_cos();
            qmul(&[c, 0.0, 0.0, sn], &q6)
        } else {
            q6
        };
        let f = flags[i];
        sink.row(
            i,
            &OfflineOut {
                quat: to_nwu(q9),
                quat_6d: to_nwu(q6),
                delta: s[DELTA],
                rest: f & F_REST != 0,
                mag_disturbance: f & F_DIST != 0,
                used: f & F_USED != 0,
            },
        );
    }
    Ok(vqf.stats())
}

/// The rows of an [`OfflineInput`].
struct SliceRows<'a> {
    input: OfflineInput<'a>,
}

impl OfflineRows for SliceRows<'_> {
    fn len(&self) -> usize {
        self.input.gyr.len()
    }
    fn row(&self, i: usize) -> OfflineRow {
        let x = &self.input;
        let fresh = x.mag_fresh.is_none_or(|f| f[i]);
        OfflineRow {
            gyr: x.gyr[i],
            acc: x.acc[i],
            mag: match x.mag {
                Some(m) if fresh => MagInput::Fresh(m[i]),
                _ => MagInput::None,
            },
            dt: x.dt.map(|d| d[i]),
        }
    }
}

/// Collects everything into an [`OfflineRun`].
struct Collect(OfflineRun);

impl OfflineSink for Collect {
    fn bias(&mut self, _i: usize, bias: Vec3<f64>, sigma: f64) {
        self.0.bias.push(bias);
        self.0.bias_sigma.push(sigma);
    }
    fn row(&mut self, _i: usize, o: &OfflineOut) {
        let r = &mut self.0;
        r.quat.push(o.quat);
        r.quat_6d.push(o.quat_6d);
        r.delta.push(o.delta);
        r.rest.push(o.rest);
        r.mag_disturbance.push(o.mag_disturbance);
    }
}

/// What [`checked_input`] returns: the magnetometer to use, the row count, the periods.
type CheckedInput<'a> = (Option<&'a [Vec3<f64>]>, usize, SamplePeriods);

/// The input's magnetometer as the options use it (`None` for `imu_only`), its row count and the
/// periods to run with; errors when the arrays' lengths differ.
fn checked_input<'a>(input: &OfflineInput<'a>, opts: &VqfOptions) -> Result<CheckedInput<'a>, VqfError> {
    let OfflineInput { gyr, acc, mag, mag_fresh, dt } = *input;
    let mag = if opts.imu_only { None } else { mag };
    check_lengths(gyr, acc, mag)?;
    let n = gyr.len();
    for (name, len) in [("mag_fresh", mag_fresh.map(|f| f.len())), ("dt", dt.map(|d| d.len()))] {
        if let Some(len) = len {
            if len != n {
                return Err(VqfError::Input(format!("{n} gyro rows but {len} {name} rows")));
            }
        }
    }
    let periods = match dt {
        Some(d) => measure_periods(d, mag.and(mag_fresh), &opts.periods()),
        None => opts.periods(),
    };
    Ok((mag, n, periods))
}

/// The offline filter. Errors: arrays of different lengths, bad periods or parameters.
pub fn offline_vqf(input: &OfflineInput<'_>, opts: &VqfOptions) -> Result<OfflineRun, VqfError> {
    let (mag, n, periods) = checked_input(input, opts)?;
    let rows = SliceRows { input: OfflineInput { mag, ..*input } };
    let mut out = Collect(OfflineRun {
        quat: Vec::with_capacity(n),
        quat_6d: Vec::with_capacity(n),
        delta: Vec::with_capacity(n),
        bias: Vec::with_capacity(n),
        bias_sigma: Vec::with_capacity(n),
        rest: Vec::with_capacity(n),
        mag_disturbance: Vec::with_capacity(n),
        stats: VqfStats::default(),
    });
    out.0.stats = offline_vqf_rows(&rows, periods, &opts.params, mag.is_some(), None, &mut out)?;
    Ok(out.0)
}

fn to_nwu(q: [f64; 4]) -> [f64; 4] {
    enu_to_nwu(vqf_rs::Quaternion(q[0], q[1], q[2], q[3])).to_array()
}

/// Fills the rows between the `known` rows with the angle interpolated along the shorter way; rows
/// before the first / after the last take its value.
fn interpolate_between(slots: &mut [Slot], known: impl Fn(usize) -> bool) {
    let n = slots.len();
    let mut prev: Option<usize> = None;
    for b in 0..n {
        if !known(b) {
            continue;
        }
        match prev {
            None => {
                let d0 = slots[b][DELTA];
                for s in &mut slots[..b] {
                    s[DELTA] = d0;
                }
            }
            Some(a) if b > a + 1 => {
                let (da, step) = (slots[a][DELTA], wrap_pi(slots[b][DELTA] - slots[a][DELTA]));
                for (j, s) in slots.iter_mut().enumerate().take(b).skip(a + 1) {
                    let t = (j - a) as f64 / (b - a) as f64;
                    s[DELTA] = wrap_pi(da + t * step);
                }
            }
            Some(_) => {}
        }
        prev = Some(b);
    }
    if let Some(last) = prev {
        let d1 = slots[last][DELTA];
        for s in &mut slots[last + 1..] {
            s[DELTA] = d1;
        }
    }
}

/// [`offline_vqf`] for a fixed-rate recording with a magnetometer sample on every row (what
/// the reference's `offlineVQF(gyr, acc, mag, Ts)` takes).
pub fn offline_vqf_fixed(
    gyr: &[Vec3<f64>],
    acc: &[Vec3<f64>],
    mag: Option<&[Vec3<f64>]>,
    opts: &VqfOptions,
) -> Result<OfflineRun, VqfError> {
    offline_vqf(&OfflineInput { gyr, acc, mag, ..Default::default() }, opts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn inverse_and_zero_for_singular() {
        let m = [[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]];
        let i = inv3(&m);
        for r in 0..3 {
            for c in 0..3 {
                let v: f64 = (0..3).map(|k| m[r][k] * i[k][c]).sum();
                assert!((v - if r == c { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
        assert_eq!(inv3(&[[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]]), [[0.0; 3]; 3]);
    }

    #[test]
    fn filtfilt_is_zero_phase_and_keeps_constants() {
        // a constant stays exactly constant; a ramp's middle is not delayed
        let mut x = vec![[2.0, -1.0, 0.5]; 500];
        filtfilt(&mut x, |v| *v, |v, y| *v = y, 0.5, 0.01);
        assert!(x.iter().all(|v| (v[0] - 2.0).abs() < 1e-12 && (v[1] + 1.0).abs() < 1e-12));
        let n = 2000;
        let mut x: Vec<[f64; 3]> = (0..n).map(|i| [i as f64 * 0.01; 3]).collect();
        filtfilt(&mut x, |v| *v, |v, y| *v = y, 0.3, 0.01);
        let mid = n / 2;
        assert!((x[mid][0] - mid as f64 * 0.01).abs() < 1e-6, "{}", x[mid][0]);
    }

    #[test]
    fn interpolation_takes_the_short_way() {
        use core::f64::consts::PI;
        let mut d = vec![[0.0; 12]; 7];
        d[1][DELTA] = PI - 0.1;
        d[5][DELTA] = -PI + 0.1;
        interpolate_between(&mut d, |i| i == 1 || i == 5);
        assert_eq!(d[0][DELTA], PI - 0.1);
        assert_eq!(d[6][DELTA], -PI + 0.1);
        assert!((d[3][DELTA].abs() - PI).abs() < 1e-12, "{}", d[3][DELTA]);
    }

    /// Gyro, accelerometer and magnetometer rows, magnetometer fresh flags and Δt per row.
    type Input = (Vec<Vec3<f64>>, Vec<Vec3<f64>>, Vec<Vec3<f64>>, Vec<bool>, Vec<f64>);

    /// Input with everything the filter has to cope with: motion, a gyro bias, jittered Δt, a
    /// magnetometer fresh on some rows only, and bad rows of every kind.
    fn awkward_input(n: usize) -> Input {
        let (mut g, mut a, mut m, mut f, mut d) = (vec![], vec![], vec![], vec![], vec![]);
        for i in 0..n {
            let t = i as f64 * 0.005;
            let moving = (t % 20.0) > 6.0;
            let w = if moving { [0.9 * (1.3 * t).sin(), 0.5 * (0.7 * t).cos(), 0.8 * (0.4 * t).sin()] } else { [0.0; 3] };
            g.push([w[0] + 0.01, w[1] - 0.02, w[2] + 0.005]);
            a.push([0.4 * (0.9 * t).sin(), -0.3 * (1.1 * t).cos(), 9.7 + 0.2 * (2.0 * t).sin()]);
            m.push([20.0 * (0.3 * t).cos(), 20.0 * (0.3 * t).sin(), -40.0 + (0.1 * t).sin()]);
            f.push(i % 2 == 0 || i % 7 == 3);
            d.push(0.005 * (1.0 + 0.01 * (0.37 * t).sin()));
        }
        for &i in &[17usize, 900, 4000] {
            g[i] = [f64::NAN, 0.0, 0.0];
        }
        for &i in &[18usize, 2500] {
            d[i] = f64::NAN;
        }
        d[3000] = 0.0;
        d[3500] = 0.0301;
        a[1200..1210].fill([0.0; 3]);
        m[5000..5400].fill([0.0; 3]);
        (g, a, m, f, d)
    }

    #[test]
    fn the_rows_and_sink_form_equals_the_array_form_bit_for_bit() {
        let (g, a, m, f, d) = awkward_input(12_000);
        let o = VqfOptions::new(200.0);
        for input in [
            OfflineInput { gyr: &g, acc: &a, mag: Some(&m), mag_fresh: Some(&f), dt: Some(&d) },
            OfflineInput { gyr: &g, acc: &a, mag: Some(&m), mag_fresh: None, dt: None },
            OfflineInput { gyr: &g, acc: &a, mag: None, mag_fresh: None, dt: Some(&d) },
            // no usable accelerometer row at the start
            OfflineInput { gyr: &g[1200..], acc: &a[1200..], mag: Some(&m[1200..]), mag_fresh: None, dt: Some(&d[1200..]) },
        ] {
            let want = reference(&input, &o).unwrap();
            let got = offline_vqf(&input, &o).unwrap();
            assert_eq!(got, want);
        }
        let o6 = VqfOptions::new(200.0).imu_only(true);
        let input = OfflineInput { gyr: &g, acc: &a, mag: Some(&m), mag_fresh: Some(&f), dt: Some(&d) };
        assert_eq!(offline_vqf(&input, &o6).unwrap(), reference(&input, &o6).unwrap());
    }

    #[test]
    fn lengths_are_checked() {
        let g = vec![[0.0; 3]; 3];
        let a = vec![[0.0, 0.0, 9.8]; 3];
        let o = VqfOptions::new(100.0);
        assert!(offline_vqf_fixed(&g, &a[..2], None, &o).is_err());
        let e = offline_vqf(&OfflineInput { gyr: &g, acc: &a, dt: Some(&[0.01; 2]), ..Default::default() }, &o).unwrap_err();
        assert!(e.to_string().contains("dt"), "{e}");
        let r = offline_vqf_fixed(&[], &[], None, &o).unwrap();
        assert!(r.quat.is_empty());
    }

    /// The implementation before the rows/sink split, kept as the oracle of `offline_vqf_rows`.
    fn reference(input: &OfflineInput<'_>, opts: &VqfOptions) -> Result<OfflineRun, VqfError> {
        let (mag, n, periods) = checked_input(input, opts)?;
        let OfflineInput { gyr, acc, mag_fresh, dt, .. } = *input;
        let params = opts.params;
        let mut vqf = Vqf::with_params(periods, params)?;
        // The whole recording's mean periods are known here: no need to track them.
        vqf.set_period_tracking(PeriodTracking { enabled: false, ..Default::default() });
        let max_dt = vqf.max_dt();
        let row_dt = |i: usize| dt.map(|d| d[i]);
        let fresh_row = |i: usize| match mag_fresh {
            Some(f) => f[i],
            None => true,
        };
        let mag_in = |i: usize| -> MagInput {
            match mag {
                Some(m) if fresh_row(i) => MagInput::Fresh(m[i]),
                _ => MagInput::None,
            }
        };

        // 1. forward and backward online runs
        let mut rest = vec![false; n];
        let mut dist = vec![false; n];
        let mut bias = vec![[0.0; 3]; n];
        let mut p_inv = vec![[[0.0; 3]; 3]; n];
        let mut used = vec![false; n];
        for i in 0..n {
            let o = vqf.update(gyr[i], acc[i], mag_in(i), row_dt(i));
            used[i] = o.skipped.is_none();
            rest[i] = vqf.rest_detected();
            dist[i] = vqf.mag_disturbance();
            bias[i] = vqf.bias().rad_s;
            p_inv[i] = inv3(&vqf.bias_covariance());
        }
        let stats = vqf.stats();
        vqf.reset();
        let mut bias_sigma = vec![0.0; n];
        for i in (0..n).rev() {
            let g = gyr[i];
            vqf.update([-g[0], -g[1], -g[2]], acc[i], mag_in(i), row_dt(i));
            rest[i] |= vqf.rest_detected();
            dist[i] &= vqf.mag_disturbance();
            let p2_inv = inv3(&vqf.bias_covariance());
            let b1 = mul3(&p_inv[i], bias[i]);
            let b2 = mul3(&p2_inv, vqf.bias().rad_s);
            let p = inv3(&add3(&p_inv[i], &p2_inv));
            bias[i] = mul3(&p, [b1[0] - b2[0], b1[1] - b2[1], b1[2] - b2[2]]);
            // uncertainty as VQF states it: Gershgorin bound of the largest eigenvalue
            let row_sum = |r: usize| p[r][0].abs() + p[r][1].abs() + p[r][2].abs();
            let bound = row_sum(0).max(row_sum(1)).max(row_sum(2));
            bias_sigma[i] = (bound.sqrt() * (core::f64::consts::PI / 100.0 / 180.0)).min(params.bias_sigma_init);
        }
        drop(p_inv);

        // 2. strapdown integration with the fused bias
        let mut q3 = vec![[1.0, 0.0, 0.0, 0.0]; n];
        let mut q = [1.0, 0.0, 0.0, 0.0];
        for i in 0..n {
            if used[i] {
                let ts = row_dt(i).map_or(periods.gyr_s, |d| d.min(max_dt));
                let w = [gyr[i][0] - bias[i][0], gyr[i][1] - bias[i][1], gyr[i][2] - bias[i][2]];
                let norm = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
                if norm > f64::EPSILON {
                    let angle = norm * ts;
                    let c = (angle / 2.0).cos();
                    let s = (angle / 2.0).sin() / norm;
                    q = qmul(&q, &[c, s * w[0], s * w[1], s * w[2]]);
                    normalize(&mut q);
                }
            }
            q3[i] = q;
        }

        // 3. inclination: the accelerometer in the integration frame, zero-phase low-pass, then the
        //    running correction onto the vertical
        let first_acc = (0..n).find(|&i| normal3(acc[i]));
        let mut acc_i = vec![[0.0; 3]; n];
        let mut quat_6d = q3.clone();
        if let Some(first) = first_acc {
            let mut last = rotate(&q3[first], acc[first]);
            for i in 0..n {
                if normal3(acc[i]) {
                    last = rotate(&q3[i], acc[i]);
                }
                acc_i[i] = last;
            }
            filtfilt(&mut acc_i, |v| *v, |v, x| *v = x, params.tau_acc, periods.acc_s);
            let mut q_acc = [1.0, 0.0, 0.0, 0.0];
            for i in 0..n {
                let mut e = rotate(&q_acc, acc_i[i]);
                normalize(&mut e);
                let qw = ((e[2] + 1.0) / 2.0).sqrt();
                let corr = if qw > 1e-6 {
                    [qw, 0.5 * e[1] / qw, -0.5 * e[0] / qw, 0.0]
                } else {
                    // within 0.0001° of upside down: turn half way about x
                    [0.0, 1.0, 0.0, 0.0]
                };
                q_acc = qmul(&corr, &q_acc);
                normalize(&mut q_acc);
                quat_6d[i] = qmul(&q_acc, &q3[i]);
            }
        }
        drop(acc_i);

        // 4. heading
        let mut delta = vec![0.0; n];
        let fresh: Vec<usize> = match mag {
            Some(m) => (0..n).filter(|&i| fresh_row(i) && normal3(m[i]) && used[i]).collect(),
            None => Vec::new(),
        };
        if let Some(m) = mag {
            for &i in &fresh {
                let e = rotate(&quat_6d[i], m[i]);
                delta[i] = e[0].atan2(e[1]);
            }
            old_filter_delta(&mut delta, &mut fresh.iter().copied(), &dist, periods.mag_s, &params);
            old_filter_delta(&mut delta, &mut fresh.iter().rev().copied(), &dist, periods.mag_s, &params);
            old_interpolate_between(&mut delta, &fresh);
        }
        let mut quat = Vec::with_capacity(n);
        let mut q6_out = Vec::with_capacity(n);
        for i in 0..n {
            let q6 = quat_6d[i];
            let q9 = if mag.is_some() {
                let (s, c) = (delta[i] / 2.0).sin_cos();
                qmul(&[c, 0.0, 0.0, s], &q6)
            } else {
                q6
            };
            quat.push(to_nwu(q9));
            q6_out.push(to_nwu(q6));
        }
        Ok(OfflineRun { quat, quat_6d: q6_out, delta, bias, bias_sigma, rest, mag_disturbance: dist, stats })
    }

    /// VQF's heading filter over the rows in `rows` (in the order given), in place in `delta`.
    fn old_filter_delta(delta: &mut [f64], rows: &mut dyn Iterator<Item = usize>, dist: &[bool], mag_ts: f64, params: &VqfParams) {
        let k_mag = gain_from_tau(params.tau_mag, mag_ts);
        let mut k_init = 1.0f64;
        let mut reject_t = 0.0f64;
        let mut d: Option<f64> = None;
        for j in rows {
            let cur = *d.get_or_insert(delta[j]);
            let dis = wrap_pi(delta[j] - cur);
            let mut k = k_mag;
            if params.mag_dist_rejection_enabled {
                if dist[j] {
                    if reject_t <= params.mag_max_rejection_time {
                        reject_t += mag_ts;
                        k = 0.0;
                    } else {
                        k /= params.mag_rejection_factor;
                    }
                } else {
                    reject_t = (reject_t - params.mag_rejection_factor * mag_ts).max(0.0);
                }
            }
            if k_init != 0.0 {
                // at least 1/N in the first samples, until N·Ts exceeds τ_mag
                if k < k_init {
                    k = k_init;
                }
                k_init /= k_init + 1.0;
                if k_init * params.tau_mag < mag_ts {
                    k_init = 0.0;
                }
            }
            let next = wrap_pi(cur + k * dis);
            d = Some(next);
            delta[j] = next;
        }
    }

    /// Fills the rows between the `known` rows (ascending) with the angle interpolated along the
    /// shorter way; rows before the first / after the last take its value.
    fn old_interpolate_between(delta: &mut [f64], known: &[usize]) {
        let (Some(&first), Some(&last)) = (known.first(), known.last()) else {
            return;
        };
        let (d0, d1) = (delta[first], delta[last]);
        delta[..first].fill(d0);
        delta[last + 1..].fill(d1);
        for w in known.windows(2) {
            let (a, b) = (w[0], w[1]);
            if b > a + 1 {
                let (da, step) = (delta[a], wrap_pi(delta[b] - delta[a]));
                for (j, d) in delta.iter_mut().enumerate().take(b).skip(a + 1) {
                    let t = (j - a) as f64 / (b - a) as f64;
                    *d = wrap_pi(da + t * step);
                }
            }
        }
    }
}
