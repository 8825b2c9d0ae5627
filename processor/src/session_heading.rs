//! `mocap-process fuse --heading constraints|constraints-only`: the heading of hinge and hinge2 children (elbows,
//! knees) from the joint constraint ([`crate::heading`]) instead of their magnetometers.
//!
//! For every hinge of the body whose parent sensor P and child sensor C are both raw-mode sensors of
//! the session (same rig), both are also fused in 6D (the same filter without the magnetometer). The
//! joint axis in each sensor's frame comes from the body's T-pose axis `a` and a T-pose window:
//! `j_s = q̄_s⁻¹ ⊗ H ⊗ a` (q̄_s the sensor's mean orientation in the window, H the anchor's heading as
//! [`crate::tpose`] defines it). P's and C's 6D orientations and gyros are resampled onto a common
//! uniform grid ([`GRID_HZ`]; slerp, linear for the gyro) for [`HingeHeading`], whose filtered δ is
//! interpolated linearly between its estimation instants (as [`crate::heading::correct_hinge`]) at
//! each of C's own frame times, and C is written as `q_C' = q_P ⊗ q_P6D⁻¹ ⊗ Rz(δ) ⊗ q_C6D`: its
//! heading follows its parent through the joint, its magnetometer never used (q_P: P's output,
//! 9D with `constraints`, interpolated at C's time when they are different units).
//!
//! `constraints-only`: every sensor is fused in 6D. Each 6D filter has its own heading (unobserved
//! without a magnetometer), so every sensor's earth frame is first turned about the vertical so that
//! its heading in the T-pose window is the anchor's (`Rz(ψ_anchor − ψ_s)`, ψ the ZYX yaw of the mean
//! T-pose reading): this assumes each sensor is mounted tilted, not turned, on its segment, as
//! [`crate::tpose`] assumes of the anchor — its mounting yaw is an error of the ball joints (the
//! hinge children are then corrected through their parents and do not depend on it, except through
//! the knee's horizontal axis). The turn is applied when the output is written.
//!
//! Memory: everything streams from per-frame files on disk (the spools and 32-byte orientation and
//! gyro records); per hinge one pass estimates δ (keeping only its estimation instants: about one a
//! second) and one writes C's corrected orientations. Nothing grows with the session's length but
//! the estimates (≈ 40 bytes a second per hinge).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::PathBuf;

use mocap_body::rotation::{from_wxyz, to_euler_zyx, to_wxyz, Rot};
use mocap_body::Body;
use nalgebra::Vector3;
use serde_json::{json, Value};

use crate::heading::rz;
use crate::heading::{HeadingSettings, HeadingState, HingeAxes, JointAxes, JointHeading, JointSample, TwoDofAxes};
use crate::interp::{lerp_extrapolated, slerp};
use crate::raw_session::{io_err, FrameReader, SessionError, SpoolFile};
use crate::session_fuse::QuatWriter;
use crate::tpose::MeanRotation;
use mocap_body::JointKind;

/// The estimator's sample rate (Hz): a multiple of its 5 Hz data rate.
pub const GRID_HZ: f64 = 100.0;
/// A hinge whose constraint residual (the angle between the joint axis seen from the parent and
/// from the corrected child, mean after the first window) exceeds this (degrees) does not move as a
/// hinge: its child is not corrected (a warning names it). A real knee stays within a few degrees.
pub const MAX_RESIDUAL_DEG: f64 = 5.0;
/// A grid point further than this (s) from P's or C's nearest samples is bridged by interpolation
/// across the hole (counted, reported).
const GRID_HOLE_S: f64 = 0.05;

/// Where the heading of the output comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HeadingMode {
    /// Each sensor's own 9D fusion (the magnetometer), as before.
    #[default]
    Mag,
    /// 9D, but hinge children follow their parents through the joint constraint.
    Constraints,
    /// No magnetometer anywhere: 6D for every sensor, hinge children corrected through their parents.
    ConstraintsOnly,
}

impl HeadingMode {
    pub fn name(self) -> &'static str {
        match self {
            HeadingMode::Mag => "mag",
            HeadingMode::Constraints => "constraints",
            HeadingMode::ConstraintsOnly => "constraints-only",
        }
    }
}

/// A raw unit's files after fusion: its spool (frame times), per sensor the output orientations and,
/// where the heading correction needs them, the 6D orientations and the gyro.
pub(crate) struct UnitFiles {
    pub rig: String,
    pub sou: String,
    pub spool: SpoolFile,
    pub out: [PathBuf; 2],
    pub six: [Option<PathBuf>; 2],
    pub gyr: [Option<PathBuf>; 2],
}

/// The merge's instructions: per (rig, SOU, slot), a replacement orientation file and a turn about
/// the vertical applied on output.
#[derive(Default)]
pub(crate) struct HeadingPlan {
    pub replace: BTreeMap<(String, String, usize), PathBuf>,
    pub turn: BTreeMap<(String, String, usize), Rot>,
    /// The `heading` record of session.json's `fused` block.
    pub record: Value,
    /// Warnings for the terminal.
    pub warnings: Vec<String>,
}

/// Reads a per-frame file of 32-byte records (four little-endian f64; NaN: none).
struct RecReader {
    r: BufReader<File>,
    path: PathBuf,
}

impl RecReader {
    fn open(p: &PathBuf) -> Result<RecReader, SessionError> {
        Ok(RecReader { r: BufReader::with_capacity(64 << 10, File::open(p).map_err(io_err(p))?), path: p.clone() })
    }
    fn next(&mut self) -> Result<Option<[f64; 4]>, SessionError> {
        let mut b = [0u8; 32];
        self.r.read_exact(&mut b).map_err(io_err(&self.path))?;
        let v: [f64; 4] = std::array::from_fn(|j| f64::from_le_bytes(b[8 * j..8 * j + 8].try_into().expect("8 bytes")));
        Ok(v.iter().all(|x| x.is_finite()).then_some(v))
    }
}

/// One frame of a sensor: time (s after the session's time 0) and what the files hold.
#[derive(Clone, Copy)]
struct Vals {
    t: f64,
    out: Option<[f64; 4]>,
    six: Option<[f64; 4]>,
    gyr: Option<[f64; 3]>,
}

/// A sensor's frames in order, from its unit's spool and files.
struct Series {
    frames: FrameReader,
    out: RecReader,
    six: Option<RecReader>,
    gyr: Option<RecReader>,
    t0_us: u64,
}

impl Series {
    fn open(u: &UnitFiles, k: usize, t0_us: u64) -> Result<Series, SessionError> {
        Ok(Series {
            frames: u.spool.read()?,
            out: RecReader::open(&u.out[k])?,
            six: u.six[k].as_ref().map(RecReader::open).transpose()?,
            gyr: u.gyr[k].as_ref().map(RecReader::open).transpose()?,
            t0_us,
        })
    }
    fn next(&mut self) -> Result<Option<Vals>, SessionError> {
        let Some(f) = self.frames.next_frame()? else { return Ok(None) };
        let t = (f.t_us as i128 - self.t0_us as i128) as f64 * 1e-6;
        let out = self.out.next()?;
        let six = match &mut self.six {
            Some(r) => r.next()?,
            None => None,
        };
        let gyr = match &mut self.gyr {
            Some(r) => r.next()?.map(|g| [g[0], g[1], g[2]]),
            None => None,
        };
        Ok(Some(Vals { t, out, six, gyr }))
    }
    /// The next frame with `pick` giving a value.
    fn next_with<T>(&mut self, pick: &dyn Fn(&Vals) -> Option<T>) -> Result<Option<(f64, T)>, SessionError> {
        while let Some(v) = self.next()? {
            if let Some(x) = pick(&v) {
                return Ok(Some((v.t, x)));
            }
        }
        Ok(None)
    }
}

type Pick<T> = fn(&Vals) -> Option<T>;
/// Two samples (time, value) and the fraction of the way between them.
type Between<T> = ((f64, T), (f64, T), f64);

/// Samples of one series bracketing a moving time: `prev.t ≤ t < next.t` as far as the data goes.
struct Bracket<T: Copy> {
    s: Series,
    pick: Pick<T>,
    prev: Option<(f64, T)>,
    next: Option<(f64, T)>,
}

impl<T: Copy> Bracket<T> {
    fn new(s: Series, pick: Pick<T>) -> Result<Bracket<T>, SessionError> {
        let mut b = Bracket { s, pick, prev: None, next: None };
        b.next = b.s.next_with(&b.pick)?;
        Ok(b)
    }
    /// Moves so that `prev` is the last sample at or before `t` (times asked never decrease).
    fn seek(&mut self, t: f64) -> Result<(), SessionError> {
        while let Some(n) = self.next {
            if n.0 > t {
                break;
            }
            self.prev = Some(n);
            self.next = self.s.next_with(&self.pick)?;
        }
        Ok(())
    }
    /// The bracketing pair and the fraction of the way from the first to the second at `t`
    /// (the nearest end held outside the data); `None` without data.
    fn at(&self, t: f64) -> Option<Between<T>> {
        match (self.prev, self.next) {
            (Some(a), Some(b)) => Some((a, b, ((t - a.0) / (b.0 - a.0)).clamp(0.0, 1.0))),
            (Some(a), None) => Some((a, a, 0.0)),
            (None, Some(b)) => Some((b, b, 0.0)),
            (None, None) => None,
        }
    }
    /// The distance (s) from `t` to the nearest sample.
    fn gap(&self, t: f64) -> f64 {
        let a = self.prev.map_or(f64::INFINITY, |p| (t - p.0).abs());
        let b = self.next.map_or(f64::INFINITY, |n| (n.0 - t).abs());
        a.min(b)
    }
}

fn rot(q: [f64; 4]) -> Option<Rot> {
    from_wxyz(q)
}

/// The ZYX yaw, rad (EulerZyx is in degrees).
fn yaw(q: &Rot) -> f64 {
    to_euler_zyx(q).yaw.to_radians()
}

fn slerp_pair(a: [f64; 4], b: [f64; 4], s: f64) -> Option<Rot> {
    let (a, b) = (rot(a)?, rot(b)?);
    Some(if s == 0.0 { a } else { slerp(&a, &b, s) })
}

fn lerp3(a: [f64; 3], b: [f64; 3], s: f64) -> [f64; 3] {
    std::array::from_fn(|j| a[j] + (b[j] - a[j]) * s)
}

fn r3(v: [f64; 3]) -> [f64; 3] {
    v.map(|x| (x * 1e6).round() / 1e6)
}

fn deg(x: f64) -> f64 {
    (x.to_degrees() * 1e4).round() / 1e4
}

/// The sensors the correction needs 6D orientations and gyros of: per rig, (P, C) node ids of each
/// hinge of the body whose two nodes are raw-mode sensors there.
pub(crate) fn hinge_pairs(body: &Body, raw: &[(String, String)]) -> Vec<(String, usize, usize)> {
    let mut v = Vec::new();
    let rigs: std::collections::BTreeSet<&String> = raw.iter().map(|(r, _)| r).collect();
    for rig in rigs {
        let has = |node: &str| mocap_body::split_node_id(node).is_some_and(|(sou, _)| raw.iter().any(|(r, s)| r == rig && s == sou));
        for (c, _) in body.constrained_joints() {
            let Some(p) = body.parent_index(c) else { continue };
            if has(&body.nodes()[c].id) && has(&body.nodes()[p].id) {
                v.push((rig.clone(), p, c));
            }
        }
    }
    v
}

/// Finds unit and slot of a node in a rig.
fn locate<'a>(units: &'a [UnitFiles], rig: &str, node: &str) -> Option<(&'a UnitFiles, usize)> {
    let (sou, k) = mocap_body::split_node_id(node)?;
    units.iter().find(|u| u.rig == rig && u.sou == sou).map(|u| (u, k))
}

/// The session's time 0 as `run` takes it: the earliest frame of any raw unit with both sensors'
/// orientations (a line of raw.csv that cleans), or the earliest copied sample.
fn time_zero(units: &[UnitFiles], copied_first_us: Option<u64>) -> Result<Option<u64>, SessionError> {
    let mut t0: Option<u64> = copied_first_us;
    for u in units {
        let mut f = u.spool.read()?;
        let mut a = RecReader::open(&u.out[0])?;
        let mut b = RecReader::open(&u.out[1])?;
        while let Some(fr) = f.next_frame()? {
            let (x, y) = (a.next()?, b.next()?);
            if x.is_some() && y.is_some() {
                t0 = Some(t0.map_or(fr.t_us, |t| t.min(fr.t_us)));
                break;
            }
        }
    }
    Ok(t0)
}

/// Mean orientation of a sensor's `pick` values over the T-pose window.
fn tpose_mean(u: &UnitFiles, k: usize, t0_us: u64, window: (f64, f64), six: bool) -> Result<Option<Rot>, SessionError> {
    let mut s = Series::open(u, k, t0_us)?;
    let mut m = MeanRotation::default();
    while let Some(v) = s.next()? {
        if v.t > window.1 {
            break;
        }
        if v.t < window.0 {
            continue;
        }
        if let Some(q) = (if six { v.six } else { v.out }).and_then(rot) {
            m.push(&q);
        }
    }
    Ok(m.mean())
}

/// Everything after the per-sensor fusion: the plan for the merge.
pub(crate) fn plan(
    mode: HeadingMode,
    body: &Body,
    tpose: (f64, f64),
    units: &[UnitFiles],
    copied_first_us: Option<u64>,
    tmp: &std::path::Path,
) -> Result<HeadingPlan, SessionError> {
    let settings = HeadingSettings::default();
    let mut plan = HeadingPlan::default();
    let settings_json = json!({
        "window_time_s": settings.window_time,
        "estimation_rate_hz": settings.estimation_rate,
        "data_rate_hz": settings.data_rate,
        "tau_delta_s": settings.tau_delta,
        "tau_bias_s": settings.tau_bias,
        "rating_min": settings.rating_min,
        "stillness": settings.enable_stillness,
        "stillness_time_s": settings.stillness_time,
        "stillness_threshold_dps": settings.stillness_threshold.to_degrees(),
        "constraint": settings.constraint.qmt_name(),
        "grid_hz": GRID_HZ,
    });
    let raw: Vec<(String, String)> = units.iter().map(|u| (u.rig.clone(), u.sou.clone())).collect();
    let pairs = hinge_pairs(body, &raw);
    let mut record = json!({
        "mode": mode.name(),
        "tpose_s": [tpose.0, tpose.1],
        "body": body.name,
        "settings": settings_json,
        "joints": [],
    });
    let no_joints = body.joints_note();
    if let Some(note) = no_joints {
        plan.warnings.push(format!(
            "warning: --heading {}: body {:?}: {note}; the heading is each sensor's own fusion",
            mode.name(),
            body.name
        ));
        record["note"] = json!(format!("{note} (body {:?})", body.name));
    } else if pairs.is_empty() {
        let note = "no hinge joint of the body has both its sensors in raw mode: no heading correction possible";
        plan.warnings.push(format!("warning: --heading {}: {note}; the heading is each sensor's own fusion", mode.name()));
        record["note"] = json!(note);
    }
    let six_frames = mode == HeadingMode::ConstraintsOnly;
    if pairs.is_empty() && !six_frames {
        plan.record = record;
        return Ok(plan);
    }

    let t0_us = time_zero(units, copied_first_us)?
        .ok_or_else(|| SessionError::Bad("--tpose: no frame of the session has an orientation for both sensors of a unit".into()))?;
    record["t0_us"] = json!(t0_us);
    let rigs: std::collections::BTreeSet<&String> = units.iter().map(|u| &u.rig).collect();
    let anchor = body.anchor().id.clone();
    let mut anchor_heading: BTreeMap<String, f64> = BTreeMap::new();
    let mut aligned = Vec::new();
    for rig in rigs {
        let needs_anchor = six_frames || pairs.iter().any(|p| &p.0 == rig);
        if !needs_anchor {
            continue;
        }
        let Some((au, ak)) = locate(units, rig, &anchor) else {
            return Err(SessionError::Bad(format!(
                "--heading {}: rig {rig}: the body's anchor {anchor} is not a raw-mode sensor of the session: its T-pose heading is needed for the joint axes",
                mode.name()
            )));
        };
        let Some(qa) = tpose_mean(au, ak, t0_us, tpose, false)? else {
            return Err(SessionError::Bad(format!(
                "--heading {}: --tpose {}:{}: the anchor {anchor} (rig {rig}) has no orientation in that window",
                mode.name(),
                tpose.0,
                tpose.1
            )));
        };
        let psi_a = yaw(&qa);
        anchor_heading.insert(rig.clone(), psi_a);
        if six_frames {
            // Every sensor's 6D heading turned to the anchor's in the T-pose window.
            for u in units.iter().filter(|u| &u.rig == rig) {
                for k in 0..2 {
                    let node = mocap_body::node_id(&u.sou, k);
                    if body.node(&node).is_none() {
                        continue;
                    }
                    match tpose_mean(u, k, t0_us, tpose, false)? {
                        Some(q) => {
                            let a = psi_a - yaw(&q);
                            plan.turn.insert((rig.clone(), u.sou.clone(), k), rz(a));
                            aligned.push(json!({ "rig": rig, "node": node, "turn_deg": deg(a) }));
                        }
                        None => plan.warnings.push(format!(
                            "warning: --heading constraints-only: {rig}/{node} has no orientation in the T-pose window {}:{} s: its heading is left as its 6D filter made it",
                            tpose.0, tpose.1
                        )),
                    }
                }
            }
        }
    }
    if six_frames {
        record["aligned"] = json!(aligned);
    }

    let mut joints = Vec::new();
    for (rig, p, c) in &pairs {
        let (pn, cn) = (&body.nodes()[*p].id, &body.nodes()[*c].id);
        let kind = body.constrained_joints().into_iter().find(|h| h.0 == *c).map(|h| h.1).expect("a constrained joint");
        // Hinge: one axis seen from both sides; hinge2: the parent's axis from P, the child's from C.
        let (a_p, a_c) = match kind {
            JointKind::Hinge { axis } => (axis, axis),
            JointKind::Hinge2 { axes } => (axes[0], axes[1]),
            JointKind::Ball => unreachable!("ball joints have no constraint"),
        };
        let (pu, pk) = locate(units, rig, pn).expect("a raw parent");
        let (cu, ck) = locate(units, rig, cn).expect("a raw child");
        let h = rz(anchor_heading[rig]);
        let turn = |u: &UnitFiles, k: usize| plan.turn.get(&(rig.clone(), u.sou.clone(), k)).copied().unwrap_or_else(Rot::identity);
        let mut axis = |u: &UnitFiles, k: usize, node: &str, a: [f64; 3]| -> Result<Option<[f64; 3]>, SessionError> {
            let Some(q) = tpose_mean(u, k, t0_us, tpose, false)? else {
                plan.warnings.push(format!(
                    "warning: --heading {}: {rig}/{node} has no orientation in the T-pose window {}:{} s: hinge {cn} not corrected",
                    mode.name(),
                    tpose.0,
                    tpose.1
                ));
                return Ok(None);
            };
            let q = turn(u, k) * q;
            let j = q.inverse() * h * Vector3::from(a);
            Ok(Some([j.x, j.y, j.z]))
        };
        let (Some(jp), Some(jc)) = (axis(pu, pk, pn, a_p)?, axis(cu, ck, cn, a_c)?) else { continue };
        let axes: JointAxes = match kind {
            JointKind::Hinge2 { .. } => TwoDofAxes { parent: jp, child: jc }.into(),
            _ => HingeAxes { parent: jp, child: jc }.into(),
        };
        match correct_pair(&settings, axes, pu, pk, cu, ck, t0_us, tmp, rig, cn)? {
            Ok((path, stats)) => {
                plan.replace.insert((rig.clone(), cu.sou.clone(), ck), path);
                // The child is in its parent's (turned) frame.
                if let Some(t) = plan.turn.get(&(rig.clone(), pu.sou.clone(), pk)).copied() {
                    plan.turn.insert((rig.clone(), cu.sou.clone(), ck), t);
                } else {
                    plan.turn.remove(&(rig.clone(), cu.sou.clone(), ck));
                }
                let mut j = match kind {
                    JointKind::Hinge2 { axes } => json!({
                        "rig": rig, "node": cn, "parent": pn, "type": "hinge2", "constraint": "euler (qmt 2-DoF)",
                        "axes_body": axes, "axis_parent_sensor": r3(jp), "axis_child_sensor": r3(jc),
                    }),
                    _ => json!({
                        "rig": rig, "node": cn, "parent": pn, "type": "hinge", "constraint": settings.constraint.qmt_name(),
                        "axis_body": a_p, "axis_parent_sensor": r3(jp), "axis_child_sensor": r3(jc),
                    }),
                };
                let o = j.as_object_mut().expect("an object");
                for (k, v) in stats.as_object().expect("an object") {
                    o.insert(k.clone(), v.clone());
                }
                joints.push(j);
            }
            Err(why) => {
                plan.warnings.push(format!("warning: --heading {}: joint {rig}/{cn}: {why}: not corrected", mode.name()));
                joints.push(json!({ "rig": rig, "node": cn, "parent": pn, "corrected": false, "why": why }));
            }
        }
    }
    record["joints"] = json!(joints);
    plan.record = record;
    Ok(plan)
}

/// Estimates δ for one hinge and writes C's corrected orientation per frame of its unit; the file
/// and a record of the estimation, or why it could not be done.
#[allow(clippy::too_many_arguments)]
fn correct_pair(
    settings: &HeadingSettings,
    axes: JointAxes,
    pu: &UnitFiles,
    pk: usize,
    cu: &UnitFiles,
    ck: usize,
    t0_us: u64,
    tmp: &std::path::Path,
    rig: &str,
    cn: &str,
) -> Result<Result<(PathBuf, Value), String>, SessionError> {
    type Sample = ([f64; 4], [f64; 3]);
    let pick6: fn(&Vals) -> Option<Sample> = |v| Some((v.six?, v.gyr?));
    // Pass 1: the estimator on the uniform grid.
    let mut bp = Bracket::new(Series::open(pu, pk, t0_us)?, pick6)?;
    let mut bc = Bracket::new(Series::open(cu, ck, t0_us)?, pick6)?;
    let (Some(p0), Some(c0)) = (bp.next, bc.next) else {
        return Ok(Err("no 6D orientation of both sensors".into()));
    };
    let mut est = match JointHeading::new(settings.clone(), axes, GRID_HZ) {
        Ok(e) => e,
        Err(e) => return Ok(Err(e.to_string())),
    };
    let start = p0.0.max(c0.0);
    let (mut times, mut filt) = (Vec::new(), Vec::new());
    // The first regular (full-window, rated) estimate's position in `filt`.
    let mut first_regular: Option<usize> = None;
    let mut counts: BTreeMap<&'static str, u64> = BTreeMap::new();
    let mut ratings = (0.0, 0u64);
    let (mut grid, mut bridged) = (0u64, 0u64);
    let window_samples = (settings.window_time * GRID_HZ) as u64;
    let mut residual = (0.0, 0u64);
    loop {
        let t = start + grid as f64 / GRID_HZ;
        bp.seek(t)?;
        bc.seek(t)?;
        // Past either series' end: done.
        if bp.next.is_none() && bp.prev.is_some_and(|p| p.0 < t) || bc.next.is_none() && bc.prev.is_some_and(|c| c.0 < t) {
            break;
        }
        let (Some((pa, pb, ps)), Some((ca, cb, cs))) = (bp.at(t), bc.at(t)) else { break };
        if bp.gap(t) > GRID_HOLE_S || bc.gap(t) > GRID_HOLE_S {
            bridged += 1;
        }
        let (Some(qp), Some(qc)) = (slerp_pair(pa.1 .0, pb.1 .0, ps), slerp_pair(ca.1 .0, cb.1 .0, cs)) else {
            return Ok(Err(format!("a 6D orientation near t = {t:.3} s is not a unit quaternion")));
        };
        let s = JointSample {
            t,
            gyr_parent: lerp3(pa.1 .1, pb.1 .1, ps),
            gyr_child: lerp3(ca.1 .1, cb.1 .1, cs),
            q_parent: to_wxyz(&qp),
            q_child: to_wxyz(&qc),
        };
        if grid >= window_samples {
            // The constraint's residual with the causal δ: a hinge's axis from both sides, or a
            // hinge2's two axes' departure from perpendicular.
            let (d, _) = est.current();
            let r = est.residual(&qp, &qc, d).to_degrees();
            if r.is_finite() {
                residual.0 += r;
                residual.1 += 1;
            }
        }
        match est.push(&s) {
            Ok(Some(e)) => {
                if e.state == HeadingState::Regular && first_regular.is_none() {
                    first_regular = Some(filt.len());
                }
                times.push(e.t);
                filt.push(e.delta_filt);
                let name = match e.state {
                    HeadingState::Waiting => "waiting",
                    HeadingState::Startup => "startup",
                    HeadingState::Regular => "regular",
                    HeadingState::LowRating => "low_rating",
                    HeadingState::Still => "still",
                };
                *counts.entry(name).or_default() += 1;
                if e.state == HeadingState::Regular || e.state == HeadingState::LowRating {
                    ratings.0 += e.rating;
                    ratings.1 += 1;
                }
            }
            Ok(None) => {}
            Err(e) => return Ok(Err(e.to_string())),
        }
        grid += 1;
    }
    if times.is_empty() {
        return Ok(Err(format!("the two sensors overlap for {:.1} s: too short for an estimate", grid as f64 / GRID_HZ)));
    }
    if let Some(i) = filt.iter().position(|d| !d.is_finite()) {
        return Ok(Err(format!("the estimate at t = {:.2} s is not finite", times[i])));
    }
    // Offline, δ before the first regular estimate is that estimate's (held back to the start): the
    // startup's estimates come from the T-pose and the first seconds, in which a joint's axis may be
    // vertical (the elbows' flexion axis in the T-pose) and δ unobservable; `run --tpose` calibrates
    // the mountings in that window, so a wrong δ there would stay in the child for the whole session.
    let held_until = first_regular.map(|k| {
        let d = filt[k];
        for v in &mut filt[..k] {
            *v = d;
        }
        times[k]
    });
    let residual_deg = (residual.1 > 0).then(|| residual.0 / residual.1 as f64);
    if let Some(r) = residual_deg.filter(|r| *r > MAX_RESIDUAL_DEG) {
        return Ok(Err(match axes {
            JointAxes::Hinge(_) => format!("the motion contradicts a hinge about the body's axis: the axis seen from the parent and from the child differ by {r:.1}° on average (over {MAX_RESIDUAL_DEG}°: a joint with more freedom, or a wrong axis); its heading is left to its own fusion"),
            JointAxes::TwoDof(_) => format!("the motion contradicts a hinge2 about the body's axes: the parent's and the child's axes are {r:.1}° from perpendicular on average (over {MAX_RESIDUAL_DEG}°: a joint with more freedom, or wrong axes); its heading is left to its own fusion"),
        }));
    }

    // Pass 2: C's corrected orientation at each of its frames.
    let pick_off: fn(&Vals) -> Option<[f64; 4]> = |v| {
        let off = rot(v.out?)? * rot(v.six?)?.inverse();
        Some(to_wxyz(&off))
    };
    let mut off = Bracket::new(Series::open(pu, pk, t0_us)?, pick_off)?;
    let mut cs = Series::open(cu, ck, t0_us)?;
    let path = tmp.join(format!("{rig}-{cn}.hinge"));
    let mut w = QuatWriter::create(path.clone())?;
    let (mut frame, mut written) = (0u64, 0u64);
    while let Some(v) = cs.next()? {
        off.seek(v.t)?;
        let q = v.six.and_then(rot).and_then(|qc| {
            let (a, b, s) = off.at(v.t)?;
            let o = slerp_pair(a.1, b.1, s)?;
            let q = o * rz(lerp_extrapolated(&times, &filt, v.t)) * qc;
            let q = to_wxyz(&q);
            q.iter().all(|x| x.is_finite()).then_some(q)
        });
        written += q.is_some() as u64;
        w.put(frame, q)?;
        frame += 1;
    }
    let path = w.finish(cu.spool.frames)?;
    let last = filt.last().copied().unwrap_or(0.0);
    let stats = json!({
        "corrected": true,
        "grid_samples": grid,
        "grid_bridged": bridged,
        "estimates": times.len(),
        "states": counts,
        "mean_rating": if ratings.1 > 0 { Some((ratings.0 / ratings.1 as f64 * 1e4).round() / 1e4) } else { None },
        "final_delta_deg": deg(last),
        "delta_held_back_from_s": held_until.map(|t| (t * 1e3).round() / 1e3),
        "residual_mean_deg": residual_deg.map(|r| (r * 1e3).round() / 1e3),
        "frames_written": written,
    });
    Ok(Ok((path, stats)))
}
