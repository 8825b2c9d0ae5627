//! Issue 23, accuracy (a): the offline hinge heading correction (`mocap_process::heading`) equals
//! qmt's `headingCorrection` (PyPI qmt 0.2.4) within 0.1° on the same 6D inputs — the filtered δ at
//! every estimation instant after the first window and the corrected child orientation at every
//! sample after it, for each 1-DoF constraint — and, without Python, the correction removes the
//! injected heading drift from the knee's relative orientation.
//!
//! The inputs are simulated here (deterministic): a thigh and a shank walking-like for 60 s at
//! 100 Hz (knee 0–70° at 1 Hz, hip swing, the body turning, a 6 s pause at 40 s), two sensors
//! mounted at arbitrary orientations, gyroscopes from the true motion plus noise, and 6D
//! orientations = truth with a small noise and a drifting heading per sensor (the shank's drifts
//! 30° over the minute and steps 15° at 20 s).
//!
//! The qmt comparison needs a Python with qmt 0.2.4 ($MOCAP_REF_PYTHON, else python3;
//! deploy/install-test-deps.sh builds it); it prints SKIPPED and passes without one. Run with
//! `-- --nocapture` for the figures.

use std::f64::consts::PI;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::Command;

use mocap_body::rotation::{from_wxyz, to_wxyz, Rot};
use mocap_process::heading::{
    correct_hinge, HeadingSettings, HeadingState, HingeAxes, HingeConstraint, HingeInputs, JointAxes, TwoDofAxes,
};
use nalgebra::{UnitQuaternion, Vector3};

const RATE: f64 = 100.0;
const SECONDS: f64 = 60.0;

/// xorshift64* with Box–Muller: reproducible noise without a dependency.
struct Noise(u64);

impl Noise {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        ((self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    fn gauss(&mut self) -> f64 {
        (-2.0 * self.uniform().ln()).sqrt() * (2.0 * PI * self.uniform()).cos()
    }
    fn vec(&mut self, sigma: f64) -> Vector3<f64> {
        Vector3::new(self.gauss(), self.gauss(), self.gauss()) * sigma
    }
}

fn rot(axis: Vector3<f64>, angle: f64) -> Rot {
    UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle)
}

fn rz(angle: f64) -> Rot {
    rot(Vector3::z(), angle)
}

struct Hinge {
    t: Vec<f64>,
    gyr: [Vec<[f64; 3]>; 2],
    /// 6D estimates, sensor → its own drifting earth frame.
    q6d: [Vec<[f64; 4]>; 2],
    /// Truth, sensor → earth.
    truth: [Vec<Rot>; 2],
    axes: JointAxes,
}

impl Hinge {
    /// The two axes in their sensors' frames, as the reference script's header takes them.
    fn axis_pair(&self) -> ([f64; 3], [f64; 3]) {
        match self.axes {
            JointAxes::Hinge(a) => (a.parent, a.child),
            JointAxes::TwoDof(a) => (a.parent, a.child),
        }
    }
}

/// Motion amplitude: walking, a smooth pause from 40 to 46 s, walking again.
fn envelope(t: f64) -> f64 {
    let ramp = |x: f64| 0.5 - 0.5 * (PI * x.clamp(0.0, 1.0)).cos();
    1.0 - ramp(t - 39.0) + ramp(t - 46.0)
}

/// Segment orientations (thigh, shank) in the body frame x forward, y left, z up; the knee's axis
/// is the segments' y.
fn segments(t: f64) -> (Rot, Rot) {
    let a = envelope(t);
    let w = 2.0 * PI; // 1 Hz gait
    let heading = 0.6 * (2.0 * PI * t / 25.0).sin() + 0.02 * t;
    let hip_flex = a * 0.45 * (w * t).sin();
    let hip_abd = a * 0.08 * (w * t + 0.7).sin();
    let hip_rot = a * 0.12 * (w * t + 1.9).sin();
    let thigh = rz(heading) * rot(Vector3::y(), -hip_flex) * rot(Vector3::x(), hip_abd) * rz(hip_rot);
    let knee = a * 0.61 * (1.0 - (w * t - 0.6).cos()) + 0.05; // 3°–73°
    let shank = thigh * rot(Vector3::y(), knee);
    (thigh, shank)
}

/// Segment orientations (upper arm, forearm) of a right arm (T-pose: along −y), the elbow a
/// 2-DoF joint: flexion 0–110° about the upper arm's z (vertical in the T-pose), then pronation
/// ±30° about the forearm's own long axis (−y), the simulator's `Rz · Ry` order. The arm hangs
/// ~50° below the T-pose and swings, so that neither axis stays vertical.
fn elbow_segments(t: f64) -> (Rot, Rot) {
    let a = envelope(t);
    let w = 2.0 * PI;
    let heading = 0.6 * (2.0 * PI * t / 25.0).sin() + 0.02 * t;
    let upper = rz(heading)
        * rot(Vector3::x(), -0.9 - a * 0.35 * (w * 0.4 * t).sin())
        * rot(Vector3::y(), a * 0.5 * (w * 0.3 * t + 0.4).sin())
        * rz(a * 0.3 * (w * 0.5 * t + 1.2).sin());
    let flex = a * 55f64.to_radians() * (1.0 - (w * 0.5 * t).cos());
    let pron = a * 30f64.to_radians() * (w * 0.35 * t + 0.8).sin();
    let forearm = upper * rz(flex) * rot(-Vector3::y(), pron);
    (upper, forearm)
}

fn simulate() -> Hinge {
    simulate_joint(segments, |m| {
        HingeAxes { parent: (m[0].inverse() * Vector3::y()).into(), child: (m[1].inverse() * Vector3::y()).into() }.into()
    })
}

fn simulate_elbow() -> Hinge {
    simulate_joint(elbow_segments, |m| {
        TwoDofAxes { parent: (m[0].inverse() * Vector3::z()).into(), child: (m[1].inverse() * -Vector3::y()).into() }.into()
    })
}

fn simulate_joint(segments: fn(f64) -> (Rot, Rot), axes: impl Fn(&[Rot; 2]) -> JointAxes) -> Hinge {
    let mounts = [rot(Vector3::new(0.3, -0.8, 0.5), 1.9), rot(Vector3::new(-0.6, 0.2, 0.9), 2.6)];
    let drift = |s: usize, t: f64| -> f64 {
        if s == 0 {
            (10.0 - 10.0 * t / SECONDS).to_radians()
        } else {
            (-20.0 + 30.0 * t / SECONDS + if t >= 20.0 { 15.0 } else { 0.0 }).to_radians()
        }
    };
    let mut noise = Noise(0x9E37_79B9_7F4A_7C15);
    let n = (SECONDS * RATE) as usize;
    let h = 1.0 / RATE;
    let sensor = |s: usize, t: f64| -> Rot {
        let (thigh, shank) = segments(t);
        (if s == 0 { thigh } else { shank }) * mounts[s]
    };
    let mut out = Hinge {
        t: Vec::with_capacity(n),
        gyr: [Vec::new(), Vec::new()],
        q6d: [Vec::new(), Vec::new()],
        truth: [Vec::new(), Vec::new()],
        axes: axes(&mounts),
    };
    for i in 0..n {
        let t = i as f64 * h;
        out.t.push(t);
        for s in 0..2 {
            let q = sensor(s, t);
            // Body-frame rate from the motion over ±half a sample.
            let dq = sensor(s, t - h / 2.0).inverse() * sensor(s, t + h / 2.0);
            let omega = dq.scaled_axis() / h + noise.vec(0.3f64.to_radians());
            out.gyr[s].push(omega.into());
            let wobble = UnitQuaternion::from_scaled_axis(noise.vec(0.2f64.to_radians()));
            out.q6d[s].push(to_wxyz(&(rz(drift(s, t)) * q * wobble)));
            out.truth[s].push(q);
        }
    }
    out
}

fn inputs(h: &Hinge) -> HingeInputs<'_> {
    HingeInputs { t: &h.t, gyr_parent: &h.gyr[0], gyr_child: &h.gyr[1], q_parent: &h.q6d[0], q_child: &h.q6d[1] }
}

fn q(a: [f64; 4]) -> Rot {
    from_wxyz(a).expect("unit quaternion")
}

/// Error of the corrected relative orientation against the truth's, degrees.
fn relative_error_deg(h: &Hinge, i: usize, q_child: [f64; 4]) -> f64 {
    let truth = h.truth[0][i].inverse() * h.truth[1][i];
    let est = q(h.q6d[0][i]).inverse() * q(q_child);
    truth.angle_to(&est).to_degrees()
}

/// The largest relative-orientation error of the uncorrected 6D child after 10 s (the drift injected).
fn uncorrected_max_deg(h: &Hinge) -> f64 {
    (0..h.t.len()).filter(|&i| h.t[i] >= 10.0).map(|i| relative_error_deg(h, i, h.q6d[1][i])).fold(0.0, f64::max)
}

/// Mean and max relative-orientation error of the corrected child over `from..to` s (all finite).
fn corrected_error_deg(h: &Hinge, corrected: &[[f64; 4]], from: f64, to: f64) -> (f64, f64) {
    let errs: Vec<f64> =
        (0..h.t.len()).filter(|&i| h.t[i] >= from && h.t[i] < to).map(|i| relative_error_deg(h, i, corrected[i])).collect();
    assert!(errs.iter().all(|e| e.is_finite()), "an error over {from}–{to} s is not finite");
    (errs.iter().sum::<f64>() / errs.len() as f64, errs.iter().copied().fold(0.0, f64::max))
}

/// The spans reported: after the first window, the filter's slope still converging; after the
/// 15° step at 20 s; converged.
const SPANS: [(f64, f64, &str); 3] = [(10.0, 20.0, "10–20 s"), (20.0, 30.0, "20–30 s (15° step at 20 s)"), (30.0, SECONDS, "30–60 s")];

fn python_with_qmt() -> Option<String> {
    crate::ref_python("import importlib.metadata as m, numpy, scipy, qmt, sys; sys.exit(0 if m.version('qmt') == '0.2.4' else 3)")
}

fn read_csv(path: &std::path::Path) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .skip(1)
        .map(|l| l.split(',').map(|v| v.parse().unwrap_or_else(|_| panic!("{}: bad number {v:?}", path.display()))).collect())
        .collect()
}

fn wrapped_deg(a: f64) -> f64 {
    (a + PI).rem_euclid(2.0 * PI) - PI
}

/// Writes the joint's inputs, runs the reference script (with `--joint JOINT`) and returns the
/// directory of its CSVs (kept alive by the returned temp dir).
fn run_qmt(py: &str, h: &Hinge, joint: &str) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().expect("temp dir");
    let input = tmp.path().join("joint.txt");
    let mut text = String::new();
    let (a, b) = h.axis_pair();
    writeln!(text, "# {} {} {} {} {} {}", a[0], a[1], a[2], b[0], b[1], b[2]).unwrap();
    for i in 0..h.t.len() {
        write!(text, "{}", h.t[i]).unwrap();
        for v in h.gyr[0][i].iter().chain(&h.gyr[1][i]).chain(&h.q6d[0][i]).chain(&h.q6d[1][i]) {
            write!(text, " {v}").unwrap();
        }
        text.push('\n');
    }
    std::fs::write(&input, text).expect("write inputs");
    let out = tmp.path().join("qmt");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/ref/heading_qmt_ref.py");
    let o = Command::new(py)
        .arg(&script)
        .arg("--input")
        .arg(&input)
        .arg("--out")
        .arg(&out)
        .arg("--joint")
        .arg(joint)
        .output()
        .expect("run python");
    assert!(o.status.success(), "heading_qmt_ref.py: {}", String::from_utf8_lossy(&o.stderr));
    (tmp, out)
}

/// Compares ours with qmt's CSVs for one constraint: asserts the same instants and states, prints
/// and returns the max differences (filtered δ, corrected child; degrees, after the first window).
fn compare_with_qmt(h: &Hinge, settings: &HeadingSettings, out: &std::path::Path, name: &str) -> (f64, f64) {
    let ours = correct_hinge(settings, h.axes, inputs(h)).expect("correct_hinge");
    let est = read_csv(&out.join(format!("{name}_est.csv")));
    let corr = read_csv(&out.join(format!("{name}_corr.csv")));
    assert_eq!(est.len(), ours.estimates.len(), "{name}: estimation instants");
    assert_eq!(corr.len(), h.t.len(), "{name}: samples");
    let window_end = settings.window_time;
    let (mut max_filt, mut max_raw, mut max_q) = (0.0f64, 0.0f64, 0.0f64);
    let mut states_differ = 0;
    for (e, r) in ours.estimates.iter().zip(&est) {
        assert_eq!(e.index, r[0] as usize, "{name}: estimation instants differ");
        if e.state.qmt_code() != r[5] as u8 {
            states_differ += 1;
        }
        if e.t >= window_end {
            max_filt = max_filt.max(wrapped_deg(e.delta_filt - r[3]).abs().to_degrees());
            max_raw = max_raw.max(wrapped_deg(e.delta - r[2]).abs().to_degrees());
        }
    }
    for (i, r) in corr.iter().enumerate() {
        if h.t[i] >= window_end {
            let theirs = q([r[1], r[2], r[3], r[4]]);
            max_q = max_q.max(q(ours.q_child_corrected[i]).angle_to(&theirs).to_degrees());
        }
    }
    let still = ours.estimates.iter().filter(|e| e.state == HeadingState::Still).count();
    println!(
        "qmt {name}: max |Δδ_filt| {max_filt:.2e}°, max |Δδ_raw| {max_raw:.2e}°, max corrected child {max_q:.2e}° \
         ({} instants, {still} still, {states_differ} states differ)",
        est.len()
    );
    assert_eq!(states_differ, 0, "{name}: states differ from qmt's");
    assert!(still > 0, "{name}: the pause should be detected as stillness");
    (max_filt, max_q)
}

#[test]
fn issue23_hinge_heading_correction_equals_qmt_heading_correction() {
    let Some(py) = python_with_qmt() else {
        println!("SKIPPED hinge heading vs qmt: no Python with qmt 0.2.4, numpy and scipy (set MOCAP_REF_PYTHON)");
        return;
    };
    let h = simulate();
    let (_tmp, out) = run_qmt(&py, &h, "hinge");
    for constraint in [HingeConstraint::Euler1d, HingeConstraint::Corr1d, HingeConstraint::Proj] {
        let settings = HeadingSettings { constraint, ..HeadingSettings::default() };
        let (max_filt, max_q) = compare_with_qmt(&h, &settings, &out, constraint.qmt_name());
        assert!(max_filt <= 0.1, "{constraint}: filtered δ differs from qmt's by {max_filt}°");
        assert!(max_q <= 0.1, "{constraint}: corrected child differs from qmt's by {max_q}°");
    }
}

/// The 2-DoF elbow (flexion then pronation, Laidig et al. EMBC 2019) against qmt's 2-DoF
/// default, `euler`, its joint matrix [flexion axis in the upper-arm sensor, pronation axis in the
/// forearm sensor].
#[test]
fn issue23_two_dof_heading_correction_equals_qmt_heading_correction() {
    let Some(py) = python_with_qmt() else {
        println!("SKIPPED 2-DoF heading vs qmt: no Python with qmt 0.2.4, numpy and scipy (set MOCAP_REF_PYTHON)");
        return;
    };
    let h = simulate_elbow();
    let (_tmp, out) = run_qmt(&py, &h, "2dof");
    let (max_filt, max_q) = compare_with_qmt(&h, &HeadingSettings::default(), &out, "euler");
    assert!(max_filt <= 0.1, "2-DoF euler: filtered δ differs from qmt's by {max_filt}°");
    assert!(max_q <= 0.1, "2-DoF euler: corrected child differs from qmt's by {max_q}°");
}

/// Without Python: the 2-DoF correction removes the injected heading drift from the elbow.
#[test]
fn issue23_two_dof_heading_correction_removes_the_heading_drift_from_the_elbow() {
    let h = simulate_elbow();
    let before = uncorrected_max_deg(&h);
    assert!(before > 20.0, "the injected drift should be tens of degrees, is {before}°");
    let out = correct_hinge(&HeadingSettings::default(), h.axes, inputs(&h)).expect("correct_hinge");
    let mut line = format!("elbow relative-orientation error: uncorrected max {before:.1}° after 10 s; 2-DoF corrected");
    for (from, to, what) in SPANS {
        let (mean, max) = corrected_error_deg(&h, &out.q_child_corrected, from, to);
        write!(line, "; {what} mean {mean:.2}° max {max:.2}°").unwrap();
        if from >= 30.0 {
            // Measured 1.46° mean, 5.6° max: the 2-DoF window observes δ less well than the knee's
            // hinge (qmt's estimates, equal to ours, trail the 0.67°/s drift by 1–2°).
            assert!(mean <= 2.0 && max <= 6.5, "2-DoF: {what}: mean {mean}°, max {max}° after convergence");
        }
    }
    println!("{line}");
}

#[test]
fn issue23_hinge_heading_correction_removes_the_heading_drift_from_the_knee() {
    let h = simulate();
    let before = uncorrected_max_deg(&h);
    assert!(before > 20.0, "the injected drift should be tens of degrees, is {before}°");
    println!("knee relative-orientation error without correction: max {before:.1}° after 10 s");
    for constraint in [HingeConstraint::Euler1d, HingeConstraint::Corr1d, HingeConstraint::Proj] {
        let settings = HeadingSettings { constraint, ..HeadingSettings::default() };
        let out = correct_hinge(&settings, h.axes, inputs(&h)).expect("correct_hinge");
        let mut line = format!("{constraint}: corrected");
        for (from, to, what) in SPANS {
            let (mean, max) = corrected_error_deg(&h, &out.q_child_corrected, from, to);
            write!(line, "; {what} mean {mean:.2}° max {max:.2}°").unwrap();
            if from >= 30.0 {
                // The 6D orientations' own noise (0.2° per axis per sensor, white) is in these.
                assert!(mean <= 1.0 && max <= 2.5, "{constraint}: {what}: mean {mean}°, max {max}° after convergence");
            }
        }
        println!("{line}");
    }
}
