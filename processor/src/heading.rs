//! Heading correction for hinge (1-DoF) joints from the joint's kinematic constraint.
//!
//! Two segments joined by a hinge — an elbow, a knee — are each tracked by a 6D orientation
//! estimate (gyroscope and accelerometer, no magnetometer): inclination is right, but each sensor's
//! heading drifts on its own, so each sensor has its own earth frame, turned about the vertical by an
//! unknown, slowly varying angle. The hinge ties the two together: the joint axis, seen from either
//! sensor, must point the same way in a common earth frame. This module estimates the heading offset
//! δ between the two earth frames over a sliding window of the motion, rates how well the window
//! observes it, filters it over time and turns the child segment about the vertical by it, so that
//! its heading follows its parent's through the joint whatever each sensor's heading does on its own.
//!
//! Method: Laidig, Schauer, Seel, "Exploiting kinematic constraints to compensate magnetometer
//! disturbances when calculating joint angles of approximate hinge joints from orientation
//! estimates of inertial sensors", ICORR 2017. The behaviour follows `headingCorrection` of PyPI
//! `qmt` 0.2.4 (MIT licence, Laidig et al.) for 1-DoF joints with its default backward window, and
//! is tested to equal it (`processor/tests/suite/heading_qmt.rs`):
//!
//! * every `1 / estimation_rate` s (and, during the first window, at every data step — the
//!   "startup", which also tries δ + π to find the global minimum), δ is found by
//!   [`HeadingSettings::optimizer_steps`] Gauss–Newton steps on the constraint's residuals over the
//!   last `window_time` s of data taken at `data_rate`, started from the previous estimate;
//! * the rating is the RMS over the window of the product of the joint axis's horizontal lengths in
//!   both earth frames: a vertical axis (a hinge seen end-on) says nothing about heading;
//! * while both segments are still (mean gyro norm below the threshold over `stillness_time`),
//!   no estimation: δ is carried so that the relative orientation at the start of the stillness is
//!   held;
//! * a filter with a slope (bias) state smooths δ; estimates rated below `rating_min` are ignored
//!   (the filter extrapolates); the output is advanced by half a window, the backward window's lag.
//!
//! Conventions: unit quaternions w-first mapping the sensor frame to its earth frame (z up), as
//! [`mocap_body::rotation`]; gyroscopes in rad/s in the sensor frame; δ in rad, such that the
//! corrected child orientation is `Rz(δ) ⊗ q_child`. The joint axis is given in each sensor's own
//! frame and must point the same physical way (both "left", say). qmt's 1-DoF methods take one axis
//! with the same coordinates in both sensors; for different coordinates the child sensor's frame is
//! first re-expressed by the shortest rotation taking the parent's coordinates to the child's,
//! which leaves δ and the corrected orientation unchanged.
//!
//! Where this differs from qmt, on purpose: the per-sample state is the latest estimate's (qmt
//! interpolates the numeric state codes); a low rating is reported as its own state
//! ([`HeadingState::LowRating`]); inputs are validated (non-finite data and zero axes are errors);
//! the proj constraint's `arccos` argument is clamped (qmt lets rounding make it NaN); qmt 0.2.4
//! hands its filter `tauDelta` and `tauBias` in swapped positions — here each drives what its name
//! says, so the two agree whenever the two are equal (the defaults); the startup constants are the
//! ones qmt's filter effectively applies.

use std::collections::VecDeque;
use std::f64::consts::{LN_2, PI, TAU};
use std::fmt;
use std::str::FromStr;

use crate::interp::lerp_extrapolated;
use mocap_body::rotation::{from_wxyz, to_wxyz, Rot};
use nalgebra::{Unit, UnitQuaternion, Vector3};

/// The residual that defines "the two sensors agree on the hinge".
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HingeConstraint {
    /// qmt `euler_1d` (its 1-DoF default): the relative orientation, in frames whose z is the
    /// joint axis, has no second and third `zxy` Euler angle.
    #[default]
    Euler1d,
    /// qmt `1d_corr`: the joint axis has the same heading in both earth frames.
    Corr1d,
    /// qmt `proj`: the relative orientation has no rotation left after removing its component
    /// about the joint axis.
    Proj,
}

impl HingeConstraint {
    /// qmt's name for the constraint.
    pub fn qmt_name(self) -> &'static str {
        match self {
            HingeConstraint::Euler1d => "euler_1d",
            HingeConstraint::Corr1d => "1d_corr",
            HingeConstraint::Proj => "proj",
        }
    }
}

impl fmt::Display for HingeConstraint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.qmt_name())
    }
}

impl FromStr for HingeConstraint {
    type Err = HeadingError;
    fn from_str(s: &str) -> Result<Self, HeadingError> {
        match s {
            "euler_1d" => Ok(HingeConstraint::Euler1d),
            "1d_corr" => Ok(HingeConstraint::Corr1d),
            "proj" => Ok(HingeConstraint::Proj),
            _ => Err(HeadingError::UnknownConstraint(s.to_string())),
        }
    }
}

/// Estimation settings; [`Default`] is qmt 0.2.4's defaults (its names in brackets).
#[derive(Debug, Clone, PartialEq)]
pub struct HeadingSettings {
    /// Width of the estimation window, s (`windowTime`, 8).
    pub window_time: f64,
    /// Estimations per second after the first window, Hz (`estimationRate`, 1).
    pub estimation_rate: f64,
    /// Rate the window's data is taken at, Hz (`dataRate`, 5); the sample rate must be a multiple.
    pub data_rate: f64,
    /// Half-life of the filter's δ gain at rating 1, s (`tauDelta`, 5).
    pub tau_delta: f64,
    /// Half-life of the filter's slope gain at rating 1, s (`tauBias`, 5).
    pub tau_bias: f64,
    /// Estimates rated below this are ignored by the filter (`ratingMin`, 0.4).
    pub rating_min: f64,
    /// Hold the relative orientation while both segments are still (`enableStillness`, true).
    pub enable_stillness: bool,
    /// How long both segments must be still, s (`stillnessTime`, 3).
    pub stillness_time: f64,
    /// Mean gyro norm under which a segment counts as still, rad/s (`stillnessThreshold`, 4°/s).
    pub stillness_threshold: f64,
    /// Rating given to estimates during stillness (`stillnessRating`, 1).
    pub stillness_rating: f64,
    /// Rating given to estimates during the startup (`startRating`, 1).
    pub start_rating: f64,
    /// Gauss–Newton steps per estimation (`optimizerSteps`, 5).
    pub optimizer_steps: usize,
    /// The residual (`constraint`, `euler_1d` for 1-DoF joints).
    pub constraint: HingeConstraint,
}

impl Default for HeadingSettings {
    fn default() -> Self {
        HeadingSettings {
            window_time: 8.0,
            estimation_rate: 1.0,
            data_rate: 5.0,
            tau_delta: 5.0,
            tau_bias: 5.0,
            rating_min: 0.4,
            enable_stillness: true,
            stillness_time: 3.0,
            stillness_threshold: 4f64.to_radians(),
            stillness_rating: 1.0,
            start_rating: 1.0,
            optimizer_steps: 5,
            constraint: HingeConstraint::Euler1d,
        }
    }
}

/// During the startup the filter follows new estimates fast (qmt's startup: the δ gain's half-life
/// is 1 s and the slope is not updated).
const STARTUP_TAU_DELTA: f64 = 1.0;
/// The filter's slope is limited to this, rad/s (qmt: 2°/s).
const MAX_SLOPE: f64 = 2.0 * PI / 180.0;
/// Step of the forward-difference Jacobian (qmt's).
const JACOBIAN_EPS: f64 = 1e-8;
/// Relative tolerance on time steps when checking that the batch input is equidistant.
const TIME_STEP_TOLERANCE: f64 = 1e-3;

/// Which of the two segments a piece of input belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Segment {
    Parent,
    Child,
}

impl fmt::Display for Segment {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Segment::Parent => "parent",
            Segment::Child => "child",
        })
    }
}

/// What was wrong with the input or the settings.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HeadingError {
    #[error("{segment} joint axis {axis:?} is not a finite non-zero vector")]
    BadAxis { segment: Segment, axis: [f64; 3] },
    #[error("sample {index}: {segment} orientation {q:?} is not a finite non-zero quaternion")]
    BadQuaternion { index: usize, segment: Segment, q: [f64; 4] },
    #[error("sample {index}: {segment} gyroscope {gyr:?} is not finite")]
    BadGyro { index: usize, segment: Segment, gyr: [f64; 3] },
    #[error("sample {index}: time stamp {t} is not finite")]
    BadTime { index: usize, t: f64 },
    #[error("inputs differ in length: {what}")]
    LengthMismatch { what: String },
    #[error("{samples} samples do not cover one estimation window ({needed} needed at {rate} Hz)")]
    TooShort { samples: usize, needed: usize, rate: f64 },
    #[error("time stamps are not equidistant: step {index} is {step} s, expected {expected} s (resample first)")]
    NonUniformTime { index: usize, step: f64, expected: f64 },
    #[error("sample rate {rate} Hz is not a positive multiple of the data rate {data_rate} Hz")]
    RateNotMultiple { rate: f64, data_rate: f64 },
    #[error("setting {name} = {value}: {what}")]
    BadSetting { name: &'static str, value: f64, what: &'static str },
    #[error("unknown hinge constraint {0:?} (euler_1d, 1d_corr or proj)")]
    UnknownConstraint(String),
}

/// What the estimator is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeadingState {
    /// No estimate yet: δ = 0, the child is not corrected.
    Waiting,
    /// Within the first window: estimates from all data so far, followed fast.
    Startup,
    /// Regular windowed estimation.
    Regular,
    /// A regular estimate whose rating is below `rating_min` (the joint axis close to vertical
    /// through the window): the filter keeps its estimate and slope.
    LowRating,
    /// Both segments still: δ holds the relative orientation from the start of the stillness.
    Still,
}

impl HeadingState {
    /// qmt's state code: 0 none, 1 regular, 2 startup, 3 stillness.
    pub fn qmt_code(self) -> u8 {
        match self {
            HeadingState::Waiting => 0,
            HeadingState::Regular | HeadingState::LowRating => 1,
            HeadingState::Startup => 2,
            HeadingState::Still => 3,
        }
    }
}

/// One estimation instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadingEstimate {
    /// Sample index and time stamp of the instant.
    pub index: usize,
    pub t: f64,
    /// The raw estimate, rad, in [0, 2π) (carried unwrapped through stillness).
    pub delta: f64,
    /// The filtered estimate, rad, continuous (not wrapped).
    pub delta_filt: f64,
    /// The filter's slope, rad per estimation period.
    pub bias: f64,
    /// The estimate's rating (≈ 0: unobservable, 1: axis horizontal in both frames throughout).
    pub rating: f64,
    pub state: HeadingState,
}

/// The joint axis in each sensor's frame (normalised on use; same physical direction).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HingeAxes {
    pub parent: [f64; 3],
    pub child: [f64; 3],
}

/// The two axes of a 2-DoF joint with orthogonal axes (an elbow: flexion, then pronation), each
/// in its own sensor's frame (normalised on use): the first is fixed in the parent (the flexion
/// axis), the second in the child (the pronation axis, the forearm's long axis). The joint is
/// `R(parent axis, α) · R(child axis, β)` from a reference pose in which the two axes are
/// perpendicular; the sign of either axis does not matter (it flips α or β only).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwoDofAxes {
    pub parent: [f64; 3],
    pub child: [f64; 3],
}

/// The joint whose constraint fixes the heading offset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum JointAxes {
    /// 1-DoF: one axis, seen from both sensors (the residual: [`HeadingSettings::constraint`]).
    Hinge(HingeAxes),
    /// 2-DoF: qmt's `euler` constraint, its 2-DoF default (the only 2-DoF one implemented here;
    /// [`HeadingSettings::constraint`] does not apply).
    TwoDof(TwoDofAxes),
}

impl From<HingeAxes> for JointAxes {
    fn from(a: HingeAxes) -> JointAxes {
        JointAxes::Hinge(a)
    }
}

impl From<TwoDofAxes> for JointAxes {
    fn from(a: TwoDofAxes) -> JointAxes {
        JointAxes::TwoDof(a)
    }
}

/// One sample of both segments.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HingeSample {
    pub t: f64,
    pub gyr_parent: [f64; 3],
    pub gyr_child: [f64; 3],
    pub q_parent: [f64; 4],
    pub q_child: [f64; 4],
}

/// Sample counts derived from the settings at a sample rate (qmt's rounding: ties to even).
#[derive(Debug, Clone, Copy)]
struct Steps {
    window: usize,
    estimation: usize,
    data: usize,
    stillness: usize,
}

impl Steps {
    fn new(s: &HeadingSettings, rate: f64) -> Result<Steps, HeadingError> {
        let positive = |name, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(HeadingError::BadSetting { name, value, what: "must be finite and > 0" })
            }
        };
        positive("sample rate", rate)?;
        positive("window_time", s.window_time)?;
        positive("estimation_rate", s.estimation_rate)?;
        positive("data_rate", s.data_rate)?;
        positive("tau_delta", s.tau_delta)?;
        positive("tau_bias", s.tau_bias)?;
        positive("stillness_time", s.stillness_time)?;
        for (name, value) in [
            ("rating_min", s.rating_min),
            ("stillness_threshold", s.stillness_threshold),
            ("stillness_rating", s.stillness_rating),
            ("start_rating", s.start_rating),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(HeadingError::BadSetting { name, value, what: "must be finite and ≥ 0" });
            }
        }
        if s.optimizer_steps == 0 {
            return Err(HeadingError::BadSetting { name: "optimizer_steps", value: 0.0, what: "must be ≥ 1" });
        }
        let ratio = rate / s.data_rate;
        if ratio.round() < 1.0 || (ratio - ratio.round()).abs() > 1e-6 * ratio {
            return Err(HeadingError::RateNotMultiple { rate, data_rate: s.data_rate });
        }
        let steps = |x: f64| x.round_ties_even().max(1.0) as usize;
        Ok(Steps {
            window: steps(s.window_time * rate),
            estimation: steps(rate / s.estimation_rate),
            data: steps(rate / s.data_rate),
            stillness: steps(s.stillness_time * rate),
        })
    }

    /// The first estimation instant (qmt's `starts[0]`, which is not estimated).
    fn first(&self) -> usize {
        if self.data < self.window {
            self.data
        } else {
            self.window
        }
    }

    /// The instant after `index`: every data step until the window is full, then every
    /// estimation step.
    fn next(&self, index: usize) -> usize {
        if index < self.window {
            (index + self.data).min(self.window)
        } else {
            index + self.estimation
        }
    }
}

fn axis_unit(axis: [f64; 3], segment: Segment) -> Result<Unit<Vector3<f64>>, HeadingError> {
    let v = Vector3::from(axis);
    if !v.iter().all(|c| c.is_finite()) {
        return Err(HeadingError::BadAxis { segment, axis });
    }
    Unit::try_new(v, 1e-9).ok_or(HeadingError::BadAxis { segment, axis })
}

/// The turn about the vertical by `angle` (rad): how δ is applied, `Rz(δ) ⊗ q_child`.
pub(crate) fn rz(angle: f64) -> Rot {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), angle)
}

/// Python's `(x + π) % 2π − π`.
fn wrap_to_pi(x: f64) -> f64 {
    (x + PI).rem_euclid(TAU) - PI
}

/// qmt's `wrapTo2Pi`: [0, 2π), except that positive multiples of 2π map to 2π.
fn wrap_to_2pi(x: f64) -> f64 {
    let m = x.rem_euclid(TAU);
    if m == 0.0 && x > 0.0 {
        TAU
    } else {
        m
    }
}

/// The rotation taking `from` to `to` along the shortest arc (π about a perpendicular when opposite).
fn shortest_arc(from: &Unit<Vector3<f64>>, to: &Unit<Vector3<f64>>) -> Rot {
    let cross = from.cross(to);
    let dot = from.dot(to).clamp(-1.0, 1.0);
    match Unit::try_new(cross, 1e-12) {
        Some(axis) => UnitQuaternion::from_axis_angle(&axis, dot.acos()),
        None if dot > 0.0 => Rot::identity(),
        None => {
            let helper = if from.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
            let perp = Unit::new_normalize(from.cross(&helper));
            UnitQuaternion::from_axis_angle(&perp, PI)
        }
    }
}

/// qmt `quatFromAngleAxis(arccos(z·j), z × j)`: takes the z axis to `j`.
fn z_to(j: &Unit<Vector3<f64>>) -> Rot {
    shortest_arc(&Vector3::z_axis(), j)
}

/// Product of the joint axes' horizontal lengths in the two earth frames (`j1` seen from the
/// parent, `j2` from the child).
fn weight(q1: &Rot, q2: &Rot, j1: &Vector3<f64>, j2: &Vector3<f64>) -> f64 {
    let v1 = q1 * j1;
    let v2 = q2 * j2;
    v1.xy().norm() * v2.xy().norm()
}

/// The joint's constraint: what the estimator's residual is.
#[derive(Debug, Clone, Copy)]
enum Model {
    /// A hinge: the axis `j` in both sensors' (re-expressed) frames, `z_to_j` rotating z to it
    /// (the frames in which the `euler_1d` residual is taken).
    Hinge { constraint: HingeConstraint, j: Unit<Vector3<f64>>, z_to_j: Rot },
    /// A 2-DoF joint (Laidig, Lehmann, Bégin, Seel, EMBC 2019; qmt `euler`): in the frame B1 of the
    /// parent whose z is the flexion axis `j1` and the frame B2 of the child whose y is the
    /// pronation axis `j2`, the relative orientation is `Rz(α) · Ry(β)`: its intrinsic `zxy` Euler
    /// angle about x (the "carrying angle", `asin(j1 · j2)` in a common frame) vanishes.
    TwoDof { j1: Unit<Vector3<f64>>, j2: Unit<Vector3<f64>>, b1: Rot, b2: Rot },
}

impl Model {
    /// The axes whose horizontal lengths rate the window: (seen from the parent, from the child).
    fn rating_axes(&self) -> (Vector3<f64>, Vector3<f64>) {
        match *self {
            Model::Hinge { j, .. } => (j.into_inner(), j.into_inner()),
            Model::TwoDof { j1, j2, .. } => (j1.into_inner(), j2.into_inner()),
        }
    }
}

/// The constraint's residuals over a window and the one-parameter Gauss–Newton solve.
struct Solver {
    model: Model,
    steps: usize,
}

impl Solver {
    fn residuals(&self, delta: f64, q1: &[Rot], q2: &[Rot], out: &mut Vec<f64>) {
        out.clear();
        let (constraint, j, z_to_j) = match self.model {
            Model::Hinge { constraint, j, z_to_j } => (constraint, j, z_to_j),
            Model::TwoDof { .. } => {
                self.two_dof(delta, q1, q2, out, None);
                return;
            }
        };
        let jv = j.into_inner();
        match constraint {
            HingeConstraint::Euler1d => {
                let e2e1 = rz(delta);
                for (a, b) in q1.iter().zip(q2) {
                    let rel = (a * z_to_j).inverse() * e2e1 * (b * z_to_j);
                    let (w, x, y, z) = (rel.w, rel.i, rel.j, rel.k);
                    // Intrinsic zxy Euler angles, second (about x) and third (about y), as qmt
                    // computes them; in gimbal lock the third is set to 0.
                    let second = (2.0 * (x * w + y * z)).clamp(-1.0, 1.0).asin();
                    let locked = (second - PI / 2.0).abs() < 1e-7 || (second + PI / 2.0).abs() < 1e-7;
                    let third = if locked { 0.0 } else { (2.0 * (y * w - x * z)).atan2(w * w - y * y - x * x + z * z) };
                    out.push(weight(a, b, &jv, &jv) * (second * second + third * third).sqrt());
                }
            }
            HingeConstraint::Corr1d => {
                for (a, b) in q1.iter().zip(q2) {
                    let v1 = a * jv;
                    let v2 = b * jv;
                    let heading = v2.y.atan2(v2.x) - v1.y.atan2(v1.x);
                    out.push(wrap_to_pi(heading + delta) * weight(a, b, &jv, &jv));
                }
            }
            HingeConstraint::Proj => {
                let e2e1 = rz(delta);
                for (a, b) in q1.iter().zip(q2) {
                    let hat = a.inverse() * e2e1 * b;
                    let alpha = 2.0 * hat.imag().dot(&jv).atan2(hat.w);
                    let res = UnitQuaternion::from_axis_angle(&j, alpha).inverse() * hat;
                    out.push(weight(a, b, &jv, &jv) * 2.0 * res.w.clamp(-1.0, 1.0).acos());
                }
            }
        }
    }

    /// The 2-DoF residuals `weight · asin(2(xw + yz))` of `B1⁻¹ ⊗ Rz(δ) ⊗ B2` and, if asked, their
    /// Jacobian as qmt 0.2.4 computes it: analytic, but of the unweighted angle and twice its
    /// derivative (qmt differentiates `Rz(δ)` to a normalised quaternion, twice the true
    /// derivative). The Gauss–Newton step `−Σ J e / Σ J²` is therefore not the weighted problem's
    /// exact one; it is kept so that the estimates are qmt's.
    fn two_dof(&self, delta: f64, q1: &[Rot], q2: &[Rot], out: &mut Vec<f64>, mut jac: Option<&mut Vec<f64>>) {
        let Model::TwoDof { j1, j2, b1, b2 } = self.model else { unreachable!("a 2-DoF model") };
        let (j1, j2) = (j1.into_inner(), j2.into_inner());
        let e2e1 = rz(delta);
        let (s, c) = (delta / 2.0).sin_cos();
        // d/dδ of Rz(δ) = (cos δ/2, 0, 0, sin δ/2), normalised as qmt does (w first).
        let d_rz = nalgebra::Quaternion::new(-s, 0.0, 0.0, c);
        out.clear();
        if let Some(jac) = jac.as_deref_mut() {
            jac.clear();
        }
        for (a, b) in q1.iter().zip(q2) {
            let s1 = (a * b1).inverse();
            let s2 = b * b2;
            let rel = s1 * e2e1 * s2;
            let (w, x, y, z) = (rel.w, rel.i, rel.j, rel.k);
            let arg = 2.0 * (x * w + y * z);
            out.push(weight(a, b, &j1, &j2) * arg.clamp(-1.0, 1.0).asin());
            if let Some(jac) = jac.as_deref_mut() {
                let dq = s1.quaternion() * d_rz * s2.quaternion();
                let d = 2.0 * (dq.i * w + x * dq.w + dq.j * z + y * dq.k) / (1.0 - arg * arg).sqrt();
                // At a carrying angle of ±90° the angle is not differentiable: no information.
                jac.push(if d.is_finite() { d } else { 0.0 });
            }
        }
    }

    /// Residuals and their derivative by δ (analytic for `1d_corr`, forward differences otherwise).
    fn residuals_and_jacobian(&self, delta: f64, q1: &[Rot], q2: &[Rot], e: &mut Vec<f64>, jac: &mut Vec<f64>) {
        match self.model {
            Model::TwoDof { .. } => self.two_dof(delta, q1, q2, e, Some(jac)),
            Model::Hinge { constraint: HingeConstraint::Corr1d, j, .. } => {
                self.residuals(delta, q1, q2, e);
                let j = j.into_inner();
                jac.clear();
                jac.extend(q1.iter().zip(q2).map(|(a, b)| weight(a, b, &j, &j)));
            }
            Model::Hinge { .. } => {
                self.residuals(delta, q1, q2, e);
                self.residuals(delta + JACOBIAN_EPS, q1, q2, jac);
                for (d, r) in jac.iter_mut().zip(e.iter()) {
                    *d = (*d - r) / JACOBIAN_EPS;
                }
            }
        }
    }

    /// δ from `start` by Gauss–Newton, wrapped to [0, 2π); the rating; the residual norm of the
    /// last step (what the startup compares its two starts by).
    fn estimate(&self, q1: &[Rot], q2: &[Rot], start: f64) -> (f64, f64, f64) {
        let mut delta = start;
        let mut cost = 0.0;
        let (mut e, mut jac) = (Vec::with_capacity(q1.len()), Vec::with_capacity(q1.len()));
        for _ in 0..self.steps {
            self.residuals_and_jacobian(delta, q1, q2, &mut e, &mut jac);
            let jtj: f64 = jac.iter().map(|d| d * d).sum();
            let jte: f64 = jac.iter().zip(&e).map(|(d, r)| d * r).sum();
            cost = e.iter().map(|r| r * r).sum::<f64>().sqrt();
            // An unobservable window (all weights zero) leaves δ where it was, as least squares'
            // minimum-norm step does.
            let step = if jtj > 0.0 { -jte / jtj } else { 0.0 };
            if step.is_finite() {
                delta += step;
            }
        }
        let (j1, j2) = self.model.rating_axes();
        let rating = if q1.is_empty() {
            0.0
        } else {
            (q1.iter().zip(q2).map(|(a, b)| weight(a, b, &j1, &j2).powi(2)).sum::<f64>() / q1.len() as f64).sqrt()
        };
        (wrap_to_2pi(delta), rating, cost)
    }
}

/// The filter over the estimates: δ with a slope, both gains scaled by the rating.
#[derive(Debug, Clone, Default)]
struct Filter {
    out: f64,
    bias: f64,
    /// Estimations seen (qmt's `i`) and non-startup ones (qmt's `j`).
    count: usize,
    regular_count: usize,
    prev_delta: f64,
}

impl Filter {
    /// Feeds one estimate; returns (filtered δ advanced by half a window, slope).
    fn update(&mut self, s: &HeadingSettings, delta: f64, rating: f64, startup: bool) -> (f64, f64) {
        let ts = 1.0 / s.estimation_rate;
        let gain = |tau: f64| 1.0 - (-ts * LN_2 / tau).exp();
        let rating = if rating < s.rating_min { 0.0 } else { rating };
        if self.count > 0 {
            let (k_bias, k_delta) = if startup {
                (0.0, (rating * gain(STARTUP_TAU_DELTA)).max(1.0 / (self.count + 1) as f64))
            } else {
                let k = (rating * gain(s.tau_bias), (rating * gain(s.tau_delta)).max(1.0 / (self.regular_count + 1) as f64));
                self.regular_count += 1;
                k
            };
            let clip = MAX_SLOPE * ts;
            let step = wrap_to_pi(delta - self.prev_delta).clamp(-clip, clip);
            self.bias = (self.bias + k_bias * (step - self.bias)).clamp(-clip, clip);
            self.out += self.bias + k_delta * (wrap_to_pi(delta - self.out) - self.bias);
        } else {
            self.out = delta;
        }
        self.count += 1;
        self.prev_delta = delta;
        (self.out + s.window_time * s.estimation_rate / 2.0 * self.bias, self.bias)
    }
}

/// Keeps δ during stillness so that the relative orientation at its start is held.
#[derive(Debug, Clone, Default)]
struct StillnessHold {
    reference: Option<(Rot, f64)>,
}

impl StillnessHold {
    fn delta(&mut self, q1: &Rot, q2: &Rot, last_delta: f64, restart: bool) -> f64 {
        let (rel_ref, delta_still) = match self.reference {
            Some(r) if !restart => r,
            _ => {
                let r = (q1.inverse() * rz(last_delta) * q2, last_delta);
                self.reference = Some(r);
                r
            }
        };
        let e2e1 = q1 * rel_ref * q2.inverse();
        let rel = rz(delta_still).inverse() * e2e1;
        delta_still + 2.0 * rel.k.atan2(rel.w)
    }
}

/// The causal estimator for one joint (a hinge or a 2-DoF joint): push one sample at a time.
#[derive(Debug, Clone)]
pub struct JointHeading {
    settings: HeadingSettings,
    rate: f64,
    steps: Steps,
    model: Model,
    /// Re-expresses the child sensor's frame so that a hinge's axis has the parent's coordinates
    /// (identity for a 2-DoF joint).
    child_frame: Rot,
    /// The last `window + 1` samples (parent, re-expressed child).
    window: VecDeque<(Rot, Rot)>,
    /// Gyro norms (parent, child) of the last `stillness + 1` samples.
    gyro_norms: VecDeque<(f64, f64)>,
    /// Samples pushed so far.
    n: usize,
    next_index: usize,
    /// Estimation instants passed (qmt's `k`).
    k: usize,
    prev_delta: f64,
    prev_code: u8,
    hold: StillnessHold,
    filter: Filter,
    last: Option<HeadingEstimate>,
    scratch: (Vec<Rot>, Vec<Rot>),
}

/// The estimator's name from when it only knew hinges.
pub type HingeHeading = JointHeading;

/// One sample of both segments of any joint.
pub type JointSample = HingeSample;

impl JointHeading {
    /// An estimator for samples at `rate` Hz, for a hinge ([`HingeAxes`]) or a 2-DoF joint
    /// ([`TwoDofAxes`]).
    pub fn new(settings: HeadingSettings, axes: impl Into<JointAxes>, rate: f64) -> Result<JointHeading, HeadingError> {
        let steps = Steps::new(&settings, rate)?;
        let (model, child_frame) = match axes.into() {
            JointAxes::Hinge(axes) => {
                let j1 = axis_unit(axes.parent, Segment::Parent)?;
                let j2 = axis_unit(axes.child, Segment::Child)?;
                (Model::Hinge { constraint: settings.constraint, j: j1, z_to_j: z_to(&j1) }, shortest_arc(&j1, &j2))
            }
            JointAxes::TwoDof(axes) => {
                let j1 = axis_unit(axes.parent, Segment::Parent)?;
                let j2 = axis_unit(axes.child, Segment::Child)?;
                let b1 = z_to(&j1);
                let b2 = shortest_arc(&Vector3::y_axis(), &j2);
                (Model::TwoDof { j1, j2, b1, b2 }, Rot::identity())
            }
        };
        Ok(JointHeading {
            model,
            child_frame,
            window: VecDeque::with_capacity(steps.window + 1),
            gyro_norms: VecDeque::with_capacity(steps.stillness + 1),
            n: 0,
            next_index: steps.first(),
            k: 0,
            prev_delta: 0.0,
            prev_code: 0,
            hold: StillnessHold::default(),
            filter: Filter::default(),
            last: None,
            scratch: (Vec::new(), Vec::new()),
            settings,
            rate,
            steps,
        })
    }

    pub fn settings(&self) -> &HeadingSettings {
        &self.settings
    }

    /// Takes the next sample; returns the estimate made at it, if this sample is an estimation
    /// instant. A bad sample is refused and changes nothing.
    pub fn push(&mut self, s: &HingeSample) -> Result<Option<HeadingEstimate>, HeadingError> {
        let index = self.n;
        if !s.t.is_finite() {
            return Err(HeadingError::BadTime { index, t: s.t });
        }
        for (segment, gyr) in [(Segment::Parent, s.gyr_parent), (Segment::Child, s.gyr_child)] {
            if !gyr.iter().all(|g| g.is_finite()) {
                return Err(HeadingError::BadGyro { index, segment, gyr });
            }
        }
        let q1 = from_wxyz(s.q_parent).ok_or(HeadingError::BadQuaternion { index, segment: Segment::Parent, q: s.q_parent })?;
        let q2 = from_wxyz(s.q_child).ok_or(HeadingError::BadQuaternion { index, segment: Segment::Child, q: s.q_child })?;
        let q2 = q2 * self.child_frame;

        if self.window.len() == self.steps.window + 1 {
            self.window.pop_front();
        }
        self.window.push_back((q1, q2));
        if self.gyro_norms.len() == self.steps.stillness + 1 {
            self.gyro_norms.pop_front();
        }
        self.gyro_norms.push_back((Vector3::from(s.gyr_parent).norm(), Vector3::from(s.gyr_child).norm()));
        self.n += 1;

        if index != self.next_index {
            return Ok(None);
        }
        self.next_index = self.steps.next(index);
        let k = self.k;
        self.k += 1;
        let estimate = if k == 0 {
            // qmt's first instant carries δ = 0 with no estimation.
            let (delta_filt, bias) = self.filter.update(&self.settings, 0.0, 0.0, false);
            HeadingEstimate { index, t: s.t, delta: 0.0, delta_filt, bias, rating: 0.0, state: HeadingState::Waiting }
        } else {
            self.estimate_at(index, s.t)
        };
        self.prev_delta = estimate.delta;
        self.prev_code = estimate.state.qmt_code();
        self.last = Some(estimate);
        Ok(Some(estimate))
    }

    fn estimate_at(&mut self, index: usize, t: f64) -> HeadingEstimate {
        let set = &self.settings;
        let startup = index < self.steps.window;
        let still = !startup && set.enable_stillness && index > self.steps.stillness && {
            let n = self.gyro_norms.len() as f64;
            let (s1, s2) = self.gyro_norms.iter().fold((0.0, 0.0), |(a, b), (g1, g2)| (a + g1, b + g2));
            s1 / n < set.stillness_threshold && s2 / n < set.stillness_threshold
        };
        let (delta, rating, state) = if still {
            // A new stillness (after a regular estimate) holds the relative orientation it starts at.
            let restart = self.prev_code == HeadingState::Regular.qmt_code();
            let (q1, q2) = self.window[self.window.len() - 1];
            let delta = self.hold.delta(&q1, &q2, self.prev_delta, restart);
            (delta, set.stillness_rating, HeadingState::Still)
        } else {
            // The window's samples from its start (the first sample, during the startup) at
            // every data step.
            let start = if startup { 0 } else { index - self.steps.window };
            let first_held = self.n - self.window.len();
            let (q1s, q2s) = &mut self.scratch;
            q1s.clear();
            q2s.clear();
            for i in (start..=index).step_by(self.steps.data) {
                let (a, b) = self.window[i - first_held];
                q1s.push(a);
                q2s.push(b);
            }
            let solver = Solver { model: self.model, steps: set.optimizer_steps };
            let (mut delta, mut rating, cost) = solver.estimate(q1s, q2s, self.prev_delta);
            if startup {
                let (delta2, _, cost2) = solver.estimate(q1s, q2s, self.prev_delta + PI);
                if cost2 < cost {
                    delta = delta2;
                }
                rating = set.start_rating;
                (delta, rating, HeadingState::Startup)
            } else if rating < set.rating_min {
                (delta, rating, HeadingState::LowRating)
            } else {
                (delta, rating, HeadingState::Regular)
            }
        };
        let (delta_filt, bias) = self.filter.update(&self.settings, delta, rating, startup);
        HeadingEstimate { index, t, delta, delta_filt, bias, rating, state }
    }

    /// The latest estimate, if any.
    pub fn last_estimate(&self) -> Option<&HeadingEstimate> {
        self.last.as_ref()
    }

    /// The current δ (rad) and state: the latest filtered estimate, advanced along the filter's
    /// slope to the last pushed sample (causal: no look-ahead). 0 and [`HeadingState::Waiting`]
    /// before the first estimate.
    pub fn current(&self) -> (f64, HeadingState) {
        match &self.last {
            None => (0.0, HeadingState::Waiting),
            Some(e) => {
                let elapsed = (self.n.saturating_sub(1) - e.index) as f64 / self.rate;
                (e.delta_filt + e.bias * self.settings.estimation_rate * elapsed, e.state)
            }
        }
    }

    /// How far the two orientations are from satisfying the joint's constraint at δ, rad, ≥ 0
    /// (orientations as pushed: sensor to its own earth frame; the child's corrected one is
    /// `Rz(δ) ⊗ q_child`). A hinge: the angle between its axis seen from the parent and from the
    /// corrected child. A 2-DoF joint: `|asin(j1 · j2)|`, how far the flexion axis (parent) and
    /// the pronation axis (corrected child) are from perpendicular — its carrying angle.
    pub fn residual(&self, q_parent: &Rot, q_child: &Rot, delta: f64) -> f64 {
        let q2 = rz(delta) * q_child * self.child_frame;
        match self.model {
            Model::Hinge { j, .. } => (q_parent * j.into_inner()).angle(&(q2 * j.into_inner())),
            Model::TwoDof { j1, j2, .. } => (q_parent * j1.into_inner()).dot(&(q2 * j2.into_inner())).clamp(-1.0, 1.0).asin().abs(),
        }
    }

    /// `Rz(δ) ⊗ q_child` with the current δ.
    pub fn correct(&self, q_child: &Rot) -> Rot {
        rz(self.current().0) * q_child
    }
}

/// The inputs of [`correct_hinge`]: equidistant samples of both segments.
#[derive(Debug, Clone, Copy)]
pub struct HingeInputs<'a> {
    pub t: &'a [f64],
    pub gyr_parent: &'a [[f64; 3]],
    pub gyr_child: &'a [[f64; 3]],
    pub q_parent: &'a [[f64; 4]],
    pub q_child: &'a [[f64; 4]],
}

/// Per-sample outputs of [`correct_hinge`] (qmt's `quat2Corr, delta, deltaFilt, rating, state`).
#[derive(Debug, Clone, Default)]
pub struct HingeCorrection {
    /// `Rz(δ_filt) ⊗ q_child`: the child in its parent's earth frame.
    pub q_child_corrected: Vec<[f64; 4]>,
    /// Raw δ (unwrapped), filtered δ, rating: interpolated linearly between estimation instants
    /// (extrapolated beyond the first and last), as qmt does.
    pub delta: Vec<f64>,
    pub delta_filt: Vec<f64>,
    pub rating: Vec<f64>,
    /// The state of the latest estimate at or before each sample.
    pub state: Vec<HeadingState>,
    /// The estimation instants themselves.
    pub estimates: Vec<HeadingEstimate>,
}

/// The offline correction of a whole recording of a hinge or a 2-DoF joint (drives
/// [`JointHeading`], then interpolates).
pub fn correct_hinge(
    settings: &HeadingSettings,
    axes: impl Into<JointAxes>,
    input: HingeInputs<'_>,
) -> Result<HingeCorrection, HeadingError> {
    let n = input.t.len();
    for (name, len) in [
        ("gyr_parent", input.gyr_parent.len()),
        ("gyr_child", input.gyr_child.len()),
        ("q_parent", input.q_parent.len()),
        ("q_child", input.q_child.len()),
    ] {
        if len != n {
            return Err(HeadingError::LengthMismatch { what: format!("{n} time stamps but {len} {name}") });
        }
    }
    if let Some(index) = input.t.iter().position(|t| !t.is_finite()) {
        return Err(HeadingError::BadTime { index, t: input.t[index] });
    }
    if n < 2 {
        return Err(HeadingError::TooShort { samples: n, needed: 2, rate: f64::NAN });
    }
    let dt = (input.t[n - 1] - input.t[0]) / (n - 1) as f64;
    for (i, w) in input.t.windows(2).enumerate() {
        let step = w[1] - w[0];
        if dt <= 0.0 || (step - dt).abs() > TIME_STEP_TOLERANCE * dt {
            return Err(HeadingError::NonUniformTime { index: i + 1, step, expected: dt });
        }
    }
    let rate = 1.0 / dt;
    let mut est = JointHeading::new(settings.clone(), axes, rate)?;
    if n <= est.steps.window {
        return Err(HeadingError::TooShort { samples: n, needed: est.steps.window + 1, rate });
    }
    let mut estimates = Vec::new();
    for i in 0..n {
        let sample = HingeSample {
            t: input.t[i],
            gyr_parent: input.gyr_parent[i],
            gyr_child: input.gyr_child[i],
            q_parent: input.q_parent[i],
            q_child: input.q_child[i],
        };
        if let Some(e) = est.push(&sample)? {
            estimates.push(e);
        }
    }

    let times: Vec<f64> = estimates.iter().map(|e| e.t).collect();
    let raw = unwrap(estimates.iter().map(|e| e.delta));
    let filt: Vec<f64> = estimates.iter().map(|e| e.delta_filt).collect();
    let rating: Vec<f64> = estimates.iter().map(|e| e.rating).collect();
    let mut out = HingeCorrection { estimates, ..HingeCorrection::default() };
    let mut latest = 0;
    for (i, &t) in input.t.iter().enumerate() {
        while latest + 1 < out.estimates.len() && out.estimates[latest + 1].index <= i {
            latest += 1;
        }
        let state = if out.estimates[latest].index <= i { out.estimates[latest].state } else { HeadingState::Waiting };
        let delta_filt = lerp_extrapolated(&times, &filt, t);
        out.delta.push(lerp_extrapolated(&times, &raw, t));
        out.delta_filt.push(delta_filt);
        out.rating.push(lerp_extrapolated(&times, &rating, t));
        out.state.push(state);
        // The quaternion was validated by push.
        let q = from_wxyz(input.q_child[i]).unwrap_or_else(Rot::identity);
        out.q_child_corrected.push(to_wxyz(&(rz(delta_filt) * q)));
    }
    Ok(out)
}

/// numpy's `unwrap`: removes jumps of more than π.
fn unwrap(values: impl Iterator<Item = f64>) -> Vec<f64> {
    let mut out: Vec<f64> = Vec::new();
    let mut offset = 0.0;
    let mut prev = None;
    for v in values {
        if let Some(p) = prev {
            let d: f64 = v - p;
            let mut dm = (d + PI).rem_euclid(TAU) - PI;
            if dm == -PI && d > 0.0 {
                dm = PI;
            }
            if d.abs() >= PI {
                offset += dm - d;
            }
        }
        prev = Some(v);
        out.push(v + offset);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wraps_match_python() {
        assert!((wrap_to_pi(3.0 * PI) - (-PI)).abs() < 1e-12);
        assert!((wrap_to_pi(-0.5) + 0.5).abs() < 1e-15);
        assert_eq!(wrap_to_2pi(TAU), TAU);
        assert_eq!(wrap_to_2pi(0.0), 0.0);
        assert!((wrap_to_2pi(-0.5) - (TAU - 0.5)).abs() < 1e-12);
    }

    #[test]
    fn unwrap_removes_jumps() {
        let u = unwrap([0.1, TAU - 0.1, 0.2].into_iter());
        assert!((u[1] + 0.1).abs() < 1e-12 && (u[2] - 0.2).abs() < 1e-12, "{u:?}");
    }

    #[test]
    fn shortest_arc_takes_one_axis_to_the_other() {
        let a = Unit::new_normalize(Vector3::new(0.3, -1.0, 0.2));
        for b in [Vector3::new(1.0, 0.5, -0.2), -a.into_inner(), a.into_inner()] {
            let b = Unit::new_normalize(b);
            assert!((shortest_arc(&a, &b) * a.into_inner() - b.into_inner()).norm() < 1e-12);
        }
    }

    #[test]
    fn settings_and_inputs_are_checked() {
        let axes = HingeAxes { parent: [0.0, 1.0, 0.0], child: [0.0, 1.0, 0.0] };
        let bad = HingeAxes { parent: [0.0, 0.0, 0.0], child: [0.0, 1.0, 0.0] };
        assert!(matches!(
            HingeHeading::new(HeadingSettings::default(), bad, 100.0),
            Err(HeadingError::BadAxis { segment: Segment::Parent, .. })
        ));
        let nan = HingeAxes { parent: [0.0, 1.0, 0.0], child: [f64::NAN, 1.0, 0.0] };
        let e = HingeHeading::new(HeadingSettings::default(), nan, 100.0).unwrap_err();
        assert!(e.to_string().contains("child joint axis"), "{e}");
        let e = HingeHeading::new(HeadingSettings::default(), axes, 102.0).unwrap_err();
        assert!(matches!(e, HeadingError::RateNotMultiple { .. }), "{e}");
        let s = HeadingSettings { tau_delta: 0.0, ..HeadingSettings::default() };
        assert!(HingeHeading::new(s, axes, 100.0).unwrap_err().to_string().contains("tau_delta"));

        let mut h = HingeHeading::new(HeadingSettings::default(), axes, 100.0).unwrap();
        let good = HingeSample {
            t: 0.0,
            gyr_parent: [0.0; 3],
            gyr_child: [0.0; 3],
            q_parent: [1.0, 0.0, 0.0, 0.0],
            q_child: [1.0, 0.0, 0.0, 0.0],
        };
        let e = h.push(&HingeSample { q_child: [0.0; 4], ..good }).unwrap_err();
        assert!(e.to_string().contains("sample 0: child orientation"), "{e}");
        let e = h.push(&HingeSample { gyr_parent: [f64::NAN, 0.0, 0.0], ..good }).unwrap_err();
        assert!(matches!(e, HeadingError::BadGyro { segment: Segment::Parent, .. }), "{e}");
        assert!(h.push(&good).unwrap().is_none());
        assert_eq!(h.current(), (0.0, HeadingState::Waiting));
        assert_eq!("proj".parse::<HingeConstraint>(), Ok(HingeConstraint::Proj));
        assert!("2d".parse::<HingeConstraint>().is_err());
    }

    #[test]
    fn batch_inputs_are_checked() {
        let axes = HingeAxes { parent: [0.0, 1.0, 0.0], child: [0.0, 1.0, 0.0] };
        let n = 1000;
        let mut t: Vec<f64> = (0..n).map(|i| i as f64 / 100.0).collect();
        let g = vec![[0.0; 3]; n];
        let q = vec![[1.0, 0.0, 0.0, 0.0]; n];
        let run = |t: &[f64], q_child: &[[f64; 4]]| {
            correct_hinge(
                &HeadingSettings::default(),
                axes,
                HingeInputs { t, gyr_parent: &g[..t.len()], gyr_child: &g[..t.len()], q_parent: &q[..t.len()], q_child },
            )
        };
        let ok = run(&t, &q).unwrap();
        assert_eq!(ok.delta_filt.len(), n);
        assert!(ok.delta_filt.iter().chain(&ok.delta).chain(&ok.rating).all(|v| v.is_finite()));
        assert_eq!(ok.state[0], HeadingState::Waiting);
        assert!(matches!(run(&t[..500], &q[..500]), Err(HeadingError::TooShort { needed: 801, .. })));
        assert!(matches!(run(&t, &q[..999]), Err(HeadingError::LengthMismatch { .. })));
        let mut bad = q.clone();
        bad[700] = [f64::NAN, 0.0, 0.0, 0.0];
        assert!(matches!(run(&t, &bad), Err(HeadingError::BadQuaternion { index: 700, segment: Segment::Child, .. })));
        t[400] += 0.005;
        assert!(matches!(run(&t, &q), Err(HeadingError::NonUniformTime { index: 400, .. })));
    }

    /// A body that never moves, and one whose joint axis stays vertical, keep a finite δ that does
    /// not jump and say why.
    #[test]
    fn still_or_unobservable_keeps_the_estimate() {
        let rate = 50.0;
        for (axis, q_parent, expect) in [
            // Axis horizontal, both still: stillness after the first window.
            ([0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], HeadingState::Still),
            // Axis vertical in both frames while moving: rating 0.
            ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0], HeadingState::LowRating),
        ] {
            let axes = HingeAxes { parent: axis, child: axis };
            let mut h = HingeHeading::new(HeadingSettings::default(), axes, rate).unwrap();
            let moving = expect == HeadingState::LowRating;
            let mut last = None;
            for i in 0..(60.0 * rate) as usize {
                let t = i as f64 / rate;
                // The child turns about the (vertical) axis: a hinge seen end-on.
                let angle = if moving { (t * 2.0).sin() } else { 0.0 };
                let qc = to_wxyz(&rz(angle + 0.3));
                let g = if moving { [0.0, 0.0, 2.0 * (t * 2.0).cos()] } else { [0.0; 3] };
                let s = HingeSample { t, gyr_parent: [0.0; 3], gyr_child: g, q_parent, q_child: qc };
                if let Some(e) = h.push(&s).unwrap() {
                    assert!(e.delta.is_finite() && e.delta_filt.is_finite() && e.rating.is_finite(), "{e:?}");
                    if let Some(p) = last {
                        let p: HeadingEstimate = p;
                        if e.t > 20.0 {
                            assert!((e.delta_filt - p.delta_filt).abs() < 1e-9, "{expect:?}: jump {p:?} → {e:?}");
                        }
                    }
                    last = Some(e);
                }
            }
            assert_eq!(h.current().1, expect);
        }
    }
}
