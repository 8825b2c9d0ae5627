//! VQF, the online filter of D. Laidig and T. Seel, "VQF: Highly accurate IMU orientation
//! estimation with bias estimation and magnetic disturbance rejection", Information Fusion 91
//! (2023) 187–204, through the crate `vqf-rs` (f64, bit-identical to the authors' C++), in this
//! crate's conventions (std).
//!
//! - Quaternions are w first and map sensor → earth, as everywhere in this crate. VQF's earth
//!   frame is ENU; [`Vqf::quaternion`] returns **NWU**: `q_NWU = [√½, 0, 0, −√½] ⊗ q_ENU`.
//! - Gyro in rad/s, accelerometer in m/s² (VQF's rest threshold is 0.5 m/s²), magnetometer in any
//!   unit. Per sample the order is gyro → accelerometer → magnetometer, the magnetometer only
//!   when it has a fresh sample (as the reference does).
//! - Sample periods: the filter is built with nominal gyro/accelerometer/magnetometer periods.
//!   A sample whose real interval differs (a unit's clock is off by up to 2 %) passes it, and
//!   two things follow. The gyro step integrates over that interval
//!   (`vqf_rs::VQF::update_gyr_with_ts`): every orientation increment scales with it. And the
//!   periods are tracked ([`PeriodTracking`], on by default): once a second the mean interval
//!   (and the mean interval between fresh magnetometer samples) replaces the nominal period when
//!   it differs, and VQF's coefficients are derived again for it, the state kept
//!   ([`Vqf::set_periods`]). Its low-pass filters, bias-estimation weights and timers are then
//!   the reference's at the true rate. tests/vqf.rs measures this against the filter run at the
//!   true rate: on a fast BROAD trial with a period 2 % off, integrating Δt alone leaves 0.1°
//!   mean (1.2° at worst), scaling the gyro by Δt/Ts the same; with the tracking the mean is
//!   below 0.001°.
//! - Bad input never produces NaN and never changes the state into something non-finite; each
//!   case is counted in [`VqfStats`] (see [`Vqf::update`]).

use core::fmt;

use crate::quat::{Quat, Vec3};

/// VQF's tuning parameters (`vqf_rs::Params`; the defaults are the paper's).
pub use vqf_rs::Params as VqfParams;

/// Default upper limit of a sample's Δt in seconds (larger values are clamped to it).
pub const VQF_DEFAULT_MAX_DT: f64 = 1.0;

/// Errors of the VQF constructors and batch functions.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VqfError {
    /// A sample period is not a positive finite number of seconds.
    #[error("{which} sample period must be a positive number of seconds, got {value}")]
    BadPeriod { which: &'static str, value: f64 },
    /// A VQF parameter would make the filter panic or divide by zero.
    #[error("VQF parameter {name} = {value} is invalid: {why}")]
    BadParam { name: &'static str, value: f64, why: &'static str },
    /// Input arrays of different lengths.
    #[error("invalid input: {0}")]
    Input(String),
}

/// Nominal sample periods in seconds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SamplePeriods {
    pub gyr_s: f64,
    pub acc_s: f64,
    pub mag_s: f64,
}

impl SamplePeriods {
    /// The same period for all three sensors.
    pub fn uniform(ts: f64) -> Self {
        SamplePeriods { gyr_s: ts, acc_s: ts, mag_s: ts }
    }

    pub fn validate(&self) -> Result<(), VqfError> {
        for (which, value) in [("gyro", self.gyr_s), ("accelerometer", self.acc_s), ("magnetometer", self.mag_s)] {
            if !(value > 0.0 && value.is_finite()) {
                return Err(VqfError::BadPeriod { which, value });
            }
        }
        Ok(())
    }
}

/// Checks the parameters that vqf-rs would panic on (it asserts positive filter time constants)
/// or that would make a coefficient non-finite.
pub fn validate_params(p: &VqfParams) -> Result<(), VqfError> {
    let positive = [
        ("tau_acc", p.tau_acc, "the accelerometer low-pass needs τ > 0"),
        ("rest_filter_tau", p.rest_filter_tau, "the rest-detection low-pass needs τ > 0"),
        ("bias_forgetting_time", p.bias_forgetting_time, "it divides the bias process noise"),
    ];
    for (name, value, why) in positive {
        if !(value > 0.0 && value.is_finite()) {
            return Err(VqfError::BadParam { name, value, why });
        }
    }
    let finite = [
        ("tau_mag", p.tau_mag),
        ("bias_sigma_init", p.bias_sigma_init),
        ("bias_clip", p.bias_clip),
        ("bias_sigma_motion", p.bias_sigma_motion),
        ("bias_vertical_forgetting_factor", p.bias_vertical_forgetting_factor),
        ("bias_sigma_rest", p.bias_sigma_rest),
        ("rest_min_t", p.rest_min_t),
        ("rest_th_gyr", p.rest_th_gyr),
        ("rest_th_acc", p.rest_th_acc),
        ("mag_current_tau", p.mag_current_tau),
        ("mag_ref_tau", p.mag_ref_tau),
        ("mag_norm_th", p.mag_norm_th),
        ("mag_dip_th", p.mag_dip_th),
        ("mag_new_time", p.mag_new_time),
        ("mag_new_first_time", p.mag_new_first_time),
        ("mag_new_min_gyr", p.mag_new_min_gyr),
        ("mag_min_undisturbed_time", p.mag_min_undisturbed_time),
        ("mag_max_rejection_time", p.mag_max_rejection_time),
        ("mag_rejection_factor", p.mag_rejection_factor),
    ];
    for (name, value) in finite {
        if !value.is_finite() {
            return Err(VqfError::BadParam { name, value, why: "must be finite" });
        }
    }
    if !(p.mag_rejection_factor > 0.0) {
        return Err(VqfError::BadParam {
            name: "mag_rejection_factor",
            value: p.mag_rejection_factor,
            why: "it divides the magnetometer gain",
        });
    }
    Ok(())
}

/// The magnetometer part of one sample.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum MagInput {
    /// No new magnetometer sample since the last update (or no magnetometer).
    #[default]
    None,
    /// A new magnetometer sample.
    Fresh(Vec3<f64>),
    /// The magnetometer reported an overflow (AK8963 HOFL): no magnetometer update.
    Overflow,
}

impl From<Option<Vec3<f64>>> for MagInput {
    fn from(m: Option<Vec3<f64>>) -> Self {
        m.map_or(MagInput::None, MagInput::Fresh)
    }
}

/// Why a sample left the state unchanged.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VqfSkip {
    /// Δt NaN, infinite, zero or negative.
    BadDt,
    /// A gyro component NaN/±∞, or its squared norm overflows.
    BadGyro,
    /// The update produced a non-finite orientation or bias; the previous state was restored.
    /// (Not reachable with the input guards; kept as the last line of defence.)
    NonFinite,
}

/// What happened to the magnetometer part of a sample.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MagUse {
    /// Magnetometer update done.
    Used,
    /// No fresh sample.
    NotFresh,
    /// Zero, NaN/±∞ or a squared norm outside the normal f64 range: not used.
    Unusable,
    /// Overflow reported: not used.
    Overflow,
}

/// What one [`Vqf::update`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct VqfOutcome {
    /// `Some`: the whole sample was skipped, nothing changed.
    pub skipped: Option<VqfSkip>,
    /// The accelerometer update ran (false: zero, NaN/±∞ or overflowing accelerometer, or skipped).
    pub acc_used: bool,
    pub mag: MagUse,
    /// Δt was larger than the limit and was clamped.
    pub dt_clamped: bool,
}

/// Counters of a filter's life (bad input by reason).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct VqfStats {
    /// Samples whose gyro step ran.
    pub updates: u64,
    /// Samples skipped whole, by reason.
    pub skipped_bad_dt: u64,
    pub skipped_bad_gyro: u64,
    pub skipped_non_finite: u64,
    /// Samples whose Δt was clamped to the limit.
    pub dt_clamped: u64,
    /// Samples whose accelerometer update was left out (gyro integrated only).
    pub acc_unusable: u64,
    /// Magnetometer updates done.
    pub mag_updates: u64,
    /// Fresh magnetometer samples left out: unusable values, or an overflow.
    pub mag_unusable: u64,
    pub mag_overflow: u64,
    /// Times the coefficients were derived again for a tracked period.
    pub retunes: u64,
}

impl VqfStats {
    /// Samples that left the state unchanged.
    pub fn skipped(&self) -> u64 {
        self.skipped_bad_dt + self.skipped_bad_gyro + self.skipped_non_finite
    }
}

/// Gyro bias estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GyroBias {
    /// rad/s, sensor frame (subtracted from the gyro before integration).
    pub rad_s: Vec3<f64>,
    /// Uncertainty in rad/s: a standard deviation in the worst direction (VQF's bound from
    /// the covariance's largest absolute row sum).
    pub sigma_rad_s: f64,
}

impl GyroBias {
    pub fn deg_s(&self) -> Vec3<f64> {
        self.rad_s.map(f64::to_degrees)
    }
}

/// A copy of a filter's whole state, to restore later ([`Vqf::snapshot`], [`Vqf::restore`]).
#[derive(Clone, Copy)]
pub struct VqfSnapshot {
    state: vqf_rs::State,
    stats: VqfStats,
}

impl fmt::Debug for VqfSnapshot {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("VqfSnapshot").field("stats", &self.stats).finish_non_exhaustive()
    }
}

/// ENU (VQF) → NWU (this crate): `[√½, 0, 0, −√½] ⊗ q`.
pub(crate) fn enu_to_nwu(q: vqf_rs::Quaternion) -> Quat<f64> {
    Quat::new(q.0, q.1, q.2, q.3).enu_to_nwu()
}

/// A vector that VQF may normalise and divide by: finite, with a squared norm in the normal
/// f64 range (so the norm is neither zero nor infinite).
fn normal3(v: Vec3<f64>) -> bool {
    let n2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    n2.is_finite() && n2 >= f64::MIN_POSITIVE
}

fn finite3(v: Vec3<f64>) -> bool {
    let n2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    n2.is_finite()
}

/// How a [`Vqf`] follows the real sample periods from the Δt it is given.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PeriodTracking {
    /// Off: the nominal periods stay (the gyro still integrates each sample's Δt).
    pub enabled: bool,
    /// Re-derive the coefficients when a block's mean period differs from the current one by
    /// more than this fraction. Default 1e-4 (a coefficient error of that size is invisible: the
    /// full 2 % costs 0.1°).
    pub rel_threshold: f64,
    /// Block length, seconds of data (default 1 s; at least 16 intervals).
    pub block_s: f64,
}

impl Default for PeriodTracking {
    fn default() -> Self {
        PeriodTracking { enabled: true, rel_threshold: 1e-4, block_s: 1.0 }
    }
}

/// Gyro intervals count towards the mean within this factor of the current period (a lost
/// frame's double interval does not); magnetometer intervals within 4× (so a nominal period off
/// by a factor 2 is still corrected).
const GYR_WINDOW: (f64, f64) = (0.8, 1.25);
const MAG_WINDOW: (f64, f64) = (0.25, 4.0);

#[derive(Clone, Copy, Debug, Default)]
struct Tracker {
    gyr_sum: f64,
    gyr_n: u32,
    /// Time since the last fresh magnetometer sample (None before the first).
    mag_since: Option<f64>,
    mag_sum: f64,
    mag_n: u32,
}

/// The online VQF filter of one sensor (9D with a magnetometer, 6D without).
///
/// Input guards (each counted in [`VqfStats`]):
/// - Δt NaN/∞ or ≤ 0: the sample is skipped ([`VqfSkip::BadDt`]); Δt > `max_dt` (default 1 s) is
///   clamped.
/// - gyro NaN/∞ (or its squared norm overflows): the sample is skipped ([`VqfSkip::BadGyro`]).
/// - accelerometer zero, NaN/∞ or outside the normal range: the gyro step runs, the
///   accelerometer step does not (VQF itself ignores an all-zero accelerometer this way).
/// - magnetometer likewise unusable, or [`MagInput::Overflow`]: no magnetometer step.
/// - should an update still yield a non-finite orientation or bias, the state before it is
///   restored ([`VqfSkip::NonFinite`]).
///
/// For valid input the guards change no operation: the results equal the reference's.
pub struct Vqf {
    inner: vqf_rs::VQF,
    params: VqfParams,
    periods: SamplePeriods,
    max_dt: f64,
    stats: VqfStats,
    tracking: PeriodTracking,
    tracker: Tracker,
}

impl fmt::Debug for Vqf {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Vqf")
            .field("periods", &self.periods)
            .field("quaternion_nwu", &self.quaternion())
            .field("rest", &self.rest_detected())
            .field("mag_disturbance", &self.mag_disturbance())
            .field("bias", &self.bias())
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl Clone for Vqf {
    fn clone(&self) -> Self {
        let mut inner = vqf_rs::VQF::new(self.periods.gyr_s, Some(self.periods.acc_s), Some(self.periods.mag_s), Some(self.params));
        *inner.state_mut() = *self.inner.state();
        Vqf {
            inner,
            params: self.params,
            periods: self.periods,
            max_dt: self.max_dt,
            stats: self.stats,
            tracking: self.tracking,
            tracker: self.tracker,
        }
    }
}

impl Vqf {
    /// Default parameters.
    pub fn new(periods: SamplePeriods) -> Result<Self, VqfError> {
        Self::with_params(periods, VqfParams::default())
    }

    pub fn with_params(periods: SamplePeriods, params: VqfParams) -> Result<Self, VqfError> {
        periods.validate()?;
        validate_params(&params)?;
        Ok(Vqf {
            inner: vqf_rs::VQF::new(periods.gyr_s, Some(periods.acc_s), Some(periods.mag_s), Some(params)),
            params,
            periods,
            max_dt: VQF_DEFAULT_MAX_DT,
            stats: VqfStats::default(),
            tracking: PeriodTracking::default(),
            tracker: Tracker::default(),
        })
    }

    /// One sample: gyro (rad/s), accelerometer (m/s²), the magnetometer if it has a fresh sample,
    /// and the sample's real interval `dt` in seconds (`None`: the nominal gyro period).
    pub fn update(&mut self, gyr: Vec3<f64>, acc: Vec3<f64>, mag: MagInput, dt: Option<f64>) -> VqfOutcome {
        let mut out = VqfOutcome { skipped: None, acc_used: false, mag: MagUse::NotFresh, dt_clamped: false };
        let given = dt;
        let dt = match dt {
            None => self.periods.gyr_s,
            Some(dt) if !(dt > 0.0 && dt.is_finite()) => {
                self.stats.skipped_bad_dt += 1;
                out.skipped = Some(VqfSkip::BadDt);
                return out;
            }
            Some(dt) if dt > self.max_dt => {
                self.stats.dt_clamped += 1;
                out.dt_clamped = true;
                self.max_dt
            }
            Some(dt) => dt,
        };
        if given.is_some() && self.tracking.enabled {
            self.track(dt, !matches!(mag, MagInput::None));
        }
        if !finite3(gyr) {
            self.stats.skipped_bad_gyro += 1;
            out.skipped = Some(VqfSkip::BadGyro);
            return out;
        }
        let before = *self.inner.state();
        // `update_gyr` is `update_gyr_with_ts(gyr, gyr_ts)`: the same operations for dt = None.
        self.inner.update_gyr_with_ts(gyr, dt);
        if normal3(acc) {
            self.inner.update_acc(acc);
            out.acc_used = true;
        }
        match mag {
            MagInput::None => {}
            MagInput::Overflow => out.mag = MagUse::Overflow,
            MagInput::Fresh(m) if normal3(m) => {
                self.inner.update_mag(m);
                out.mag = MagUse::Used;
            }
            MagInput::Fresh(_) => out.mag = MagUse::Unusable,
        }
        let s = self.inner.state();
        let q = self.inner.quat_9d();
        if !(q.0.is_finite() && q.1.is_finite() && q.2.is_finite() && q.3.is_finite() && s.bias.iter().all(|b| b.is_finite())) {
            *self.inner.state_mut() = before;
            self.stats.skipped_non_finite += 1;
            return VqfOutcome { skipped: Some(VqfSkip::NonFinite), acc_used: false, mag: MagUse::NotFresh, dt_clamped: out.dt_clamped };
        }
        self.stats.updates += 1;
        if !out.acc_used {
            self.stats.acc_unusable += 1;
        }
        match out.mag {
            MagUse::Used => self.stats.mag_updates += 1,
            MagUse::Unusable => self.stats.mag_unusable += 1,
            MagUse::Overflow => self.stats.mag_overflow += 1,
            MagUse::NotFresh => {}
        }
        out
    }

    /// Sensor → NWU orientation, 9D (with the magnetometer's heading; without magnetometer
    /// updates the heading is the gyro's, starting at VQF's arbitrary initial heading).
    pub fn quaternion(&self) -> Quat<f64> {
        enu_to_nwu(self.inner.quat_9d())
    }

    /// Sensor → ENU orientation, 9D, as the reference returns it.
    pub fn quaternion_enu(&self) -> Quat<f64> {
        let q = self.inner.quat_9d();
        Quat::new(q.0, q.1, q.2, q.3)
    }

    /// The 6D orientation (gyro + accelerometer, heading drifting freely), rotated by the same
    /// −90° about up as [`quaternion`](Self::quaternion) so that both agree when VQF's heading
    /// offset δ is 0.
    pub fn quaternion_6d(&self) -> Quat<f64> {
        enu_to_nwu(self.inner.quat_6d())
    }

    /// VQF's heading offset δ (rad) between the 6D and the 9D earth frame.
    pub fn delta(&self) -> f64 {
        self.inner.delta()
    }

    /// True while VQF detects rest (gyro and accelerometer steady for `rest_min_t`, 1.5 s).
    pub fn rest_detected(&self) -> bool {
        self.inner.rest_detected()
    }

    /// True while VQF considers the magnetic field disturbed (its heading correction is then
    /// suspended or slowed). Also true before the first magnetometer samples were accepted.
    pub fn mag_disturbance(&self) -> bool {
        self.inner.mag_dist_detected()
    }

    pub fn bias(&self) -> GyroBias {
        let (b, sigma) = self.inner.bias_estimate();
        GyroBias { rad_s: b, sigma_rad_s: sigma }
    }

    /// Sets the gyro bias estimate (e.g. a calibration's start value, rad/s) and, if given, its
    /// uncertainty (rad/s). Ignored if not finite.
    pub fn set_bias(&mut self, rad_s: Vec3<f64>, sigma_rad_s: Option<f64>) -> bool {
        if !rad_s.iter().all(|v| v.is_finite()) || sigma_rad_s.is_some_and(|s| !(s >= 0.0 && s.is_finite())) {
            return false;
        }
        self.inner.set_bias_estimate(rad_s, sigma_rad_s);
        true
    }

    /// The rest-detection deviations relative to their thresholds, `[gyro, accelerometer]`; rest
    /// needs both below 1.
    pub fn relative_rest_deviations(&self) -> [f64; 2] {
        self.inner.relative_rest_deviations()
    }

    pub fn stats(&self) -> VqfStats {
        self.stats
    }

    pub fn periods(&self) -> SamplePeriods {
        self.periods
    }

    pub fn params(&self) -> &VqfParams {
        &self.params
    }

    pub fn max_dt(&self) -> f64 {
        self.max_dt
    }

    /// Largest Δt an update integrates over; larger values are clamped. Must be > 0.
    pub fn set_max_dt(&mut self, max_dt: f64) -> bool {
        if max_dt > 0.0 && max_dt.is_finite() {
            self.max_dt = max_dt;
            true
        } else {
            false
        }
    }

    pub fn period_tracking(&self) -> PeriodTracking {
        self.tracking
    }

    /// Changes the tracking; the blocks under way start again.
    pub fn set_period_tracking(&mut self, t: PeriodTracking) {
        self.tracking = t;
        self.tracker = Tracker::default();
    }

    /// Feeds one valid Δt (and whether a magnetometer sample arrived with it) to the period
    /// tracking; re-derives the coefficients at the end of a block whose mean moved.
    fn track(&mut self, dt: f64, mag_arrived: bool) {
        let p = self.periods;
        let t = &mut self.tracker;
        if dt >= GYR_WINDOW.0 * p.gyr_s && dt <= GYR_WINDOW.1 * p.gyr_s {
            t.gyr_sum += dt;
            t.gyr_n += 1;
        }
        if let Some(since) = t.mag_since.as_mut() {
            *since += dt;
        }
        if mag_arrived {
            if let Some(iv) = t.mag_since {
                if iv >= MAG_WINDOW.0 * p.mag_s && iv <= MAG_WINDOW.1 * p.mag_s {
                    t.mag_sum += iv;
                    t.mag_n += 1;
                }
            }
            t.mag_since = Some(0.0);
        }
        let block = self.tracking.block_s;
        let mut next = p;
        let mut moved = false;
        let thr = self.tracking.rel_threshold;
        if t.gyr_n >= 16 && t.gyr_sum >= block {
            let mean = t.gyr_sum / f64::from(t.gyr_n);
            (t.gyr_sum, t.gyr_n) = (0.0, 0);
            if (mean / p.gyr_s - 1.0).abs() > thr {
                // gyro and accelerometer come from the same frames, on the same clock
                next.acc_s = p.acc_s * (mean / p.gyr_s);
                next.gyr_s = mean;
                moved = true;
            }
        }
        if t.mag_n >= 16 && t.mag_sum >= block {
            let mean = t.mag_sum / f64::from(t.mag_n);
            (t.mag_sum, t.mag_n) = (0.0, 0);
            if (mean / p.mag_s - 1.0).abs() > thr {
                next.mag_s = mean;
                moved = true;
            }
        }
        if moved && self.retune(next) {
            self.stats.retunes += 1;
        }
    }

    /// New periods (a better estimate of the unit's rate; the tracking does this by itself): the
    /// coefficients are derived again for them, the state is kept. The low-pass states are adjusted so that each filter's
    /// steady-state output stays where it was (as vqf-rs does for a new τ) — except the two
    /// motion-bias low-passes, whose last outputs vqf-rs does not keep (their error decays with
    /// τ_acc and is of the order of the relative period change).
    pub fn set_periods(&mut self, periods: SamplePeriods) -> Result<(), VqfError> {
        periods.validate()?;
        self.retune(periods);
        Ok(())
    }

    /// [`set_periods`](Self::set_periods) for valid periods; false if they did not change.
    fn retune(&mut self, periods: SamplePeriods) -> bool {
        if periods == self.periods || periods.validate().is_err() {
            return false;
        }
        let mut next = vqf_rs::VQF::new(periods.gyr_s, Some(periods.acc_s), Some(periods.mag_s), Some(self.params));
        let mut s = *self.inner.state();
        let (old, new) = (self.inner.coeffs(), next.coeffs());
        adapt(&s.last_acc_lp, old.acc_lp_b, old.acc_lp_a, new.acc_lp_b, new.acc_lp_a, &mut s.acc_lp_state);
        adapt(&s.rest_last_gyr_lp, old.rest_gyr_lp_b, old.rest_gyr_lp_a, new.rest_gyr_lp_b, new.rest_gyr_lp_a, &mut s.rest_gyr_lp_state);
        adapt(&s.rest_last_acc_lp, old.rest_acc_lp_b, old.rest_acc_lp_a, new.rest_acc_lp_b, new.rest_acc_lp_a, &mut s.rest_acc_lp_state);
        if self.params.mag_current_tau > 0.0 {
            adapt(
                &s.mag_norm_dip,
                old.mag_norm_dip_lp_b,
                old.mag_norm_dip_lp_a,
                new.mag_norm_dip_lp_b,
                new.mag_norm_dip_lp_a,
                &mut s.mag_norm_dip_lp_state,
            );
        }
        *next.state_mut() = s;
        self.inner = next;
        self.periods = periods;
        true
    }

    /// Back to the initial state (identity, no bias, no magnetic reference); counters kept.
    pub fn reset(&mut self) {
        self.inner.reset_state();
    }

    pub fn snapshot(&self) -> VqfSnapshot {
        VqfSnapshot { state: *self.inner.state(), stats: self.stats }
    }

    /// Restores a [`snapshot`](Self::snapshot) (taken from a filter with the same periods and
    /// parameters, normally this one).
    pub fn restore(&mut self, snap: &VqfSnapshot) {
        *self.inner.state_mut() = snap.state;
        self.stats = snap.stats;
    }

    /// The wrapped vqf-rs filter (its state uses VQF's ENU frame).
    pub fn inner(&self) -> &vqf_rs::VQF {
        &self.inner
    }

    /// The bias covariance `P` (VQF's internal units, (0.01 °/s)²).
    pub(crate) fn bias_covariance(&self) -> [[f64; 3]; 3] {
        self.inner.state().bias_p.0
    }
}

/// Keeps a second-order section's steady-state output `y` when its coefficients change (direct
/// form II transposed: `s0 = y(1 − b0)`, `s1 = y(b2 − a2)` at steady state). A state still in
/// its averaging start-up (NaN) is left alone.
fn adapt<const N: usize>(last_y: &[f64; N], b_old: [f64; 3], a_old: [f64; 2], b_new: [f64; 3], a_new: [f64; 2], state: &mut [[f64; 2]; N]) {
    if state[0][0].is_nan() {
        return;
    }
    for (row, y) in state.iter_mut().zip(last_y) {
        row[0] += (b_old[0] - b_new[0]) * y;
        row[1] += (b_old[1] - b_new[1] - a_old[0] + a_new[0]) * y;
    }
}

/// Options of a batch VQF run ([`fuse_vqf`], and the offline filter).
#[derive(Clone, Copy)]
pub struct VqfOptions {
    /// Sample period of every row, seconds (gyro and accelerometer).
    pub ts: f64,
    /// Magnetometer period, seconds (`None`: `ts`, i.e. a sample every row).
    pub mag_ts: Option<f64>,
    /// Leave the magnetometer out (6D); its columns may then be absent.
    pub imu_only: bool,
    pub params: VqfParams,
}

impl fmt::Debug for VqfOptions {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("VqfOptions")
            .field("ts", &self.ts)
            .field("mag_ts", &self.mag_ts)
            .field("imu_only", &self.imu_only)
            .finish_non_exhaustive()
    }
}

impl VqfOptions {
    pub fn new(rate_hz: f64) -> Self {
        VqfOptions { ts: 1.0 / rate_hz, mag_ts: None, imu_only: false, params: VqfParams::default() }
    }

    pub fn imu_only(mut self, on: bool) -> Self {
        self.imu_only = on;
        self
    }

    pub fn periods(&self) -> SamplePeriods {
        SamplePeriods { gyr_s: self.ts, acc_s: self.ts, mag_s: self.mag_ts.unwrap_or(self.ts) }
    }
}

/// Per-row results of a batch run. Quaternions are sensor → NWU, w first.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct VqfRun {
    /// 9D orientation (6D when run without a magnetometer), after each row.
    pub quat: Vec<[f64; 4]>,
    pub rest: Vec<bool>,
    pub mag_disturbance: Vec<bool>,
    /// Gyro bias estimate, rad/s.
    pub bias: Vec<Vec3<f64>>,
    /// Its uncertainty, rad/s.
    pub bias_sigma: Vec<f64>,
    pub stats: VqfStats,
}

pub(crate) fn check_lengths(gyr: &[Vec3<f64>], acc: &[Vec3<f64>], mag: Option<&[Vec3<f64>]>) -> Result<(), VqfError> {
    if gyr.len() != acc.len() {
        return Err(VqfError::Input(format!("{} gyro rows but {} accelerometer rows", gyr.len(), acc.len())));
    }
    if let Some(m) = mag {
        if m.len() != gyr.len() {
            return Err(VqfError::Input(format!("{} gyro rows but {} magnetometer rows", gyr.len(), m.len())));
        }
    }
    Ok(())
}

/// The online filter over a recording sampled at a fixed period, the magnetometer (when given
/// and not `imu_only`) fresh on every row — what the reference's `VQF(Ts).updateBatch` does.
pub fn fuse_vqf(gyr: &[Vec3<f64>], acc: &[Vec3<f64>], mag: Option<&[Vec3<f64>]>, opts: &VqfOptions) -> Result<VqfRun, VqfError> {
    check_lengths(gyr, acc, mag)?;
    let mag = if opts.imu_only { None } else { mag };
    let mut f = Vqf::with_params(opts.periods(), opts.params)?;
    let n = gyr.len();
    let mut run = VqfRun {
        quat: Vec::with_capacity(n),
        rest: Vec::with_capacity(n),
        mag_disturbance: Vec::with_capacity(n),
        bias: Vec::with_capacity(n),
        bias_sigma: Vec::with_capacity(n),
        stats: VqfStats::default(),
    };
    for i in 0..n {
        f.update(gyr[i], acc[i], mag.map(|m| m[i]).into(), None);
        run.quat.push(f.quaternion().to_array());
        run.rest.push(f.rest_detected());
        run.mag_disturbance.push(f.mag_disturbance());
        let b = f.bias();
        run.bias.push(b.rad_s);
        run.bias_sigma.push(b.sigma_rad_s);
    }
    run.stats = f.stats();
    Ok(run)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn level() -> Vqf {
        Vqf::new(SamplePeriods::uniform(0.01)).unwrap()
    }

    #[test]
    fn conventions_enu_to_nwu() {
        // A sensor lying flat with its x axis to magnetic north: VQF (ENU) reports a +90° yaw
        // (x → north = ENU y); in NWU it is the identity.
        let mut f = level();
        for _ in 0..2000 {
            f.update([0.0; 3], [0.0, 0.0, 9.81], MagInput::Fresh([20.0, 0.0, -40.0]), None);
        }
        let q = f.quaternion();
        assert!(q.angle_to(Quat::identity()) < 1e-6, "{q:?}");
        let e = f.quaternion_enu();
        let x_enu = e.rotate([1.0, 0.0, 0.0]);
        assert!((x_enu[1] - 1.0).abs() < 1e-6, "{x_enu:?}");
    }

    #[test]
    fn bad_input_is_skipped_counted_and_never_nan() {
        let mut f = level();
        for _ in 0..300 {
            f.update([0.01, 0.0, 0.0], [0.0, 0.0, 9.81], MagInput::Fresh([20.0, 0.0, -40.0]), None);
        }
        let q0 = f.quaternion();
        let snap = f.snapshot();
        let nan = f64::NAN;
        let inf = f64::INFINITY;
        let good_acc = [0.0, 0.0, 9.81];
        let good_mag = MagInput::Fresh([20.0, 0.0, -40.0]);
        let o = f.update([nan, 0.0, 0.0], good_acc, good_mag, None);
        assert_eq!(o.skipped, Some(VqfSkip::BadGyro));
        let o = f.update([1e200, 1e200, 0.0], good_acc, good_mag, None);
        assert_eq!(o.skipped, Some(VqfSkip::BadGyro));
        for dt in [0.0, -0.01, nan, inf] {
            let o = f.update([0.0; 3], good_acc, good_mag, Some(dt));
            assert_eq!(o.skipped, Some(VqfSkip::BadDt), "dt {dt}");
        }
        assert_eq!(f.quaternion(), q0, "skipped samples leave the state");
        assert_eq!(f.inner().state().bias, snap.state.bias);
        let st = f.stats();
        assert_eq!((st.skipped_bad_gyro, st.skipped_bad_dt), (2, 4));

        // Unusable accelerometer or magnetometer: the rest of the sample is used.
        for acc in [[0.0; 3], [nan, 0.0, 9.8], [inf, 0.0, 0.0], [1e200, 0.0, 0.0], [1e-170, 0.0, 0.0]] {
            let o = f.update([0.0, 0.0, 0.1], acc, good_mag, None);
            assert!(o.skipped.is_none() && !o.acc_used && o.mag == MagUse::Used, "{acc:?}: {o:?}");
        }
        for mag in [[0.0; 3], [nan, 1.0, 1.0], [1e200, 0.0, 0.0], [1e-170, 1e-170, 0.0]] {
            let o = f.update([0.0, 0.0, 0.1], good_acc, MagInput::Fresh(mag), None);
            assert!(o.acc_used && o.mag == MagUse::Unusable, "{mag:?}: {o:?}");
        }
        let o = f.update([0.0, 0.0, 0.1], good_acc, MagInput::Overflow, None);
        assert_eq!(o.mag, MagUse::Overflow);
        let o = f.update([0.0, 0.0, 0.1], good_acc, good_mag, Some(30.0));
        assert!(o.dt_clamped && o.skipped.is_none());
        let st = f.stats();
        assert_eq!(st.acc_unusable, 5);
        assert_eq!(st.mag_unusable, 4);
        assert_eq!(st.mag_overflow, 1);
        assert_eq!(st.dt_clamped, 1);
        assert_eq!(st.skipped(), 6);
        assert!(f.quaternion().is_finite());
        // The turns above were integrated: 0.1 rad/s × (10 × 0.01 s + 1 s) ≈ 6.3° about up.
        let turned = f.quaternion().angle_to(q0).to_degrees();
        assert!(turned > 3.0, "{turned}");
        // And it goes on with finite values.
        for _ in 0..3000 {
            f.update([0.0; 3], good_acc, good_mag, None);
        }
        assert!(f.quaternion().is_finite() && f.bias().rad_s.iter().all(|b| b.is_finite()));

        f.restore(&snap);
        assert_eq!(f.quaternion(), q0);
        assert_eq!(f.stats(), snap.stats);
    }

    #[test]
    fn constructor_checks() {
        assert!(matches!(Vqf::new(SamplePeriods::uniform(0.0)), Err(VqfError::BadPeriod { which: "gyro", .. })));
        let p = SamplePeriods { gyr_s: 0.005, acc_s: 0.005, mag_s: f64::NAN };
        let e = Vqf::new(p).unwrap_err();
        assert!(e.to_string().contains("magnetometer"), "{e}");
        let params = VqfParams { tau_acc: 0.0, ..Default::default() };
        let e = Vqf::with_params(SamplePeriods::uniform(0.01), params).unwrap_err();
        assert!(e.to_string().contains("tau_acc"), "{e}");
        let mut f = level();
        assert!(f.set_periods(SamplePeriods::uniform(-1.0)).is_err());
        assert!(!f.set_bias([nan(), 0.0, 0.0], None));
        assert!(!f.set_max_dt(0.0));
    }

    fn nan() -> f64 {
        f64::NAN
    }

    #[test]
    fn periods_are_tracked_from_the_given_intervals() {
        // Real gyro period 5.1 ms, nominal 5 ms; the magnetometer fresh on every frame while its
        // nominal period says 10 ms; now and then a lost frame (a 10.2 ms interval).
        let nominal = SamplePeriods { gyr_s: 0.005, acc_s: 0.005, mag_s: 0.010 };
        let mut f = Vqf::new(nominal).unwrap();
        for k in 0..1000 {
            let dt = if k % 97 == 0 { 0.0102 } else { 0.0051 };
            f.update([0.0, 0.0, 0.2], [0.0, 0.0, 9.81], MagInput::Fresh([20.0, 0.0, -40.0]), Some(dt));
        }
        let p = f.periods();
        assert!((p.gyr_s - 0.0051).abs() < 1e-12 && (p.acc_s - 0.0051).abs() < 1e-12, "{p:?}");
        // the magnetometer's is the mean interval between the samples that arrived, gaps included
        let mean_mag = (96.0 * 0.0051 + 0.0102) / 97.0;
        assert!((p.mag_s - mean_mag).abs() < 2e-6, "{p:?}");
        assert!(f.stats().retunes >= 1);
        // A magnetometer sample on every other frame only: its period becomes 2 frames.
        let mut f = Vqf::new(SamplePeriods::uniform(0.005)).unwrap();
        for k in 0..1000 {
            let mag = if k % 2 == 0 { MagInput::Fresh([20.0, 0.0, -40.0]) } else { MagInput::None };
            f.update([0.0; 3], [0.0, 0.0, 9.81], mag, Some(0.005));
        }
        assert!((f.periods().mag_s - 0.010).abs() < 1e-12, "{:?}", f.periods());
        assert!((f.periods().gyr_s - 0.005).abs() < 1e-15);
        // Without Δt, or with the tracking off, the periods stay.
        let mut f = Vqf::new(SamplePeriods::uniform(0.005)).unwrap();
        f.set_period_tracking(PeriodTracking { enabled: false, ..Default::default() });
        let mut g = Vqf::new(SamplePeriods::uniform(0.005)).unwrap();
        for _ in 0..1000 {
            f.update([0.0; 3], [0.0, 0.0, 9.81], MagInput::None, Some(0.0051));
            g.update([0.0; 3], [0.0, 0.0, 9.81], MagInput::None, None);
        }
        assert_eq!(f.periods(), SamplePeriods::uniform(0.005));
        assert_eq!(g.periods(), SamplePeriods::uniform(0.005));
        assert_eq!(f.stats().retunes + g.stats().retunes, 0);
    }

    #[test]
    fn clone_and_same_period_retune_are_exact() {
        let mut f = level();
        for k in 0..500 {
            let t = k as f64 * 0.01;
            f.update([0.3 * t.sin(), 0.1, -0.2], [0.5, 0.2 * t.cos(), 9.7], MagInput::Fresh([20.0, 3.0, -40.0]), None);
        }
        let mut g = f.clone();
        let mut h = f.clone();
        h.set_periods(SamplePeriods::uniform(0.01)).unwrap();
        for k in 0..500 {
            let t = k as f64 * 0.01;
            let (gy, ac, ma) = ([0.3 * t.cos(), 0.1, -0.2], [0.5, 0.2, 9.7], MagInput::Fresh([20.0, 3.0, -40.0]));
            f.update(gy, ac, ma, None);
            g.update(gy, ac, ma, None);
            h.update(gy, ac, ma, Some(0.01));
        }
        assert_eq!(f.quaternion(), g.quaternion());
        assert_eq!(f.quaternion(), h.quaternion());
    }
}
