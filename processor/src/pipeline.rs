//! The offline pipeline of `mocap-process run`: absolute → relative → T-pose → smoothing →
//! resampling → Euler unwrap. Each stage is also usable on its own.

use mocap_body::rotation::{from_euler_zyx, from_sou_euler, relative, to_euler_zyx, EulerZyx};
use mocap_body::{Body, Rot};
use realfft::RealFftPlanner;

use crate::clean::Cleaned;
use crate::interp::{latest_at, lerp_at, slerp_at, slerp_iter, uniform_clock, unwrap_series};
use crate::smooth::{fft_angles, gaussian_angles, quat_gaussian_in_place, OneEuroRot, SmoothSpec};
use crate::tpose::{circular_mean, Calibration};

/// How absolute readings become relative rotations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RelativeMode {
    /// `q_parent⁻¹ ⊗ q_child`, the parent SLERP-interpolated at the child's time stamp.
    #[default]
    Quat,
    /// The thesis's per-axis subtraction of the parent's latest sample at or before the child's stamp
    /// (Listing 1). Wrong for compound rotations; kept for comparison.
    Euler,
}

#[derive(Debug, Clone)]
pub struct PipelineConfig {
    pub relative: RelativeMode,
    /// T-pose interval in seconds of re-based time, both ends included.
    pub tpose: Option<(f64, f64)>,
    pub smooth: SmoothSpec,
    /// Resample every node to this rate (Hz).
    pub rate: Option<f64>,
    /// Keep each node's unsmoothed relative angles (for plots).
    pub keep_raw: bool,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig { relative: RelativeMode::Quat, tpose: None, smooth: SmoothSpec::default_spec(), rate: None, keep_raw: false }
    }
}

/// Time stamps (ms) and `[yaw, pitch, roll]` angles (degrees) of one node.
pub type RawAngles = (Vec<f64>, Vec<[f64; 3]>);

/// One node's output series.
#[derive(Debug, Clone)]
pub struct NodeTrack {
    pub id: String,
    /// `None` for the anchor.
    pub parent: Option<String>,
    /// Re-based time stamps (ms), increasing.
    pub t_ms: Vec<f64>,
    /// Rotation relative to the parent (the anchor: its own world rotation); the first has w ≥ 0 and
    /// consecutive ones never flip sign.
    pub q: Vec<Rot>,
    /// ZYX Euler angles (degrees) `[yaw, pitch, roll]` of the same rotation, unwrapped; in euler mode
    /// the thesis's subtracted angles.
    pub euler: Vec<[f64; 3]>,
    /// With `keep_raw`: the relative angles before smoothing and resampling, at the node's own stamps,
    /// unwrapped.
    pub raw: Option<RawAngles>,
}

#[derive(Debug, Clone)]
pub struct Processed {
    pub nodes: Vec<NodeTrack>,
    /// SOUs in the data that the body does not use.
    pub ignored_sous: Vec<String>,
    /// The T-pose calibration, if one was made (quat mode).
    pub calibration: Option<Calibration>,
}

#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    #[error("{origin}: node {node} of body {body:?} has no samples (SOU {sou} is not in the data; found {found:?})")]
    MissingNode { origin: String, node: String, body: String, sou: String, found: Vec<String> },
    #[error("{origin}: --tpose {start}:{end}: node {node} has no samples in that interval")]
    TposeEmpty { origin: String, node: String, start: f64, end: f64 },
    #[error("--tpose {start}:{end}: need 0 ≤ START ≤ END, finite (seconds)")]
    TposeRange { start: f64, end: f64 },
    #[error("--rate {0}: must be a finite number > 0 (Hz)")]
    BadRate(f64),
    #[error("{origin}: --rate {rate}: the nodes share no time span to resample (latest first sample {start} ms, earliest last {end} ms)")]
    NoCommonSpan { origin: String, rate: f64, start: f64, end: f64 },
    #[error("--rate {rate}: {samples} samples per node is too many (at most 100 million)")]
    RateTooHigh { rate: f64, samples: f64 },
    #[error("--relative euler works with --smooth gaussian, fft or none (it smooths the subtracted angles), not {0}")]
    EulerSmooth(String),
}

/// Progress of the stages, reported as units of work done out of a total.
pub trait Progress {
    fn stage(&mut self, _name: &str, _total: u64) {}
    fn advance(&mut self, _n: u64) {}
}

/// No progress reporting.
pub struct Quiet;
impl Progress for Quiet {}

/// A node's absolute readings: the sensor rotation and the angles as printed.
#[derive(Debug, Clone)]
pub struct AbsTrack<'a> {
    pub sou: usize,
    pub slot: usize,
    pub t_ms: &'a [f64],
    pub q: Vec<Rot>,
}

/// Each body node's absolute rotations from the cleaned SOU series (body order).
pub fn absolute<'a>(c: &'a Cleaned, body: &Body) -> Result<(Vec<AbsTrack<'a>>, Vec<String>), ProcessError> {
    let mut out = Vec::with_capacity(body.nodes().len());
    for n in body.nodes() {
        let Some(si) = c.sous.iter().position(|s| s.id == n.sou()) else {
            return Err(ProcessError::MissingNode {
                origin: c.origin.clone(),
                node: n.id.clone(),
                body: body.name.clone(),
                sou: n.sou().to_string(),
                found: c.sous.iter().map(|s| s.id.clone()).collect(),
            });
        };
        let s = &c.sous[si];
        let k = 3 * n.slot();
        let q = s.angles.iter().map(|a| from_sou_euler(a[k], a[k + 1], a[k + 2])).collect();
        out.push(AbsTrack { sou: si, slot: n.slot(), t_ms: &s.t_ms, q });
    }
    let used = body.sou_ids();
    let ignored = c.sous.iter().filter(|s| !used.contains(&s.id)).map(|s| s.id.clone()).collect();
    Ok((out, ignored))
}

/// `q_parent⁻¹ ⊗ q_child` for every node (the anchor keeps its own rotation), the parent interpolated
/// at the child's stamps when it belongs to another SOU.
pub fn quat_relative(body: &Body, abs: &[AbsTrack]) -> Vec<Vec<Rot>> {
    let mut rel: Vec<Vec<Rot>> = abs.iter().map(|a| a.q.clone()).collect();
    quat_relative_in_place(body, abs.iter().map(|a| (a.sou, a.t_ms)).collect::<Vec<_>>().as_slice(), &mut rel);
    rel
}

/// [`quat_relative`] in place: `q[i]` holds node i's absolute rotations on entry, its relative ones on
/// return. Children are done before their parents (reverse topological order), so every parent is
/// still absolute when its children read it.
pub fn quat_relative_in_place(body: &Body, stamps: &[(usize, &[f64])], q: &mut [Vec<Rot>]) {
    for i in (0..q.len()).rev() {
        let Some(p) = body.parent_index(i) else { continue };
        let (before, after) = q.split_at_mut(i);
        let (parent, child) = (&before[p], &mut after[0]);
        if stamps[p].0 == stamps[i].0 {
            child.iter_mut().zip(parent).for_each(|(c, qp)| *c = relative(qp, c));
        } else {
            let qp = slerp_iter(stamps[p].1, parent, stamps[i].1);
            child.iter_mut().zip(qp).for_each(|(c, qp)| *c = relative(&qp, c));
        }
    }
}

/// The thesis's per-axis subtraction (Listing 1): child angles − the parent's latest angles at or
/// before the child's stamp (before the parent's first sample: its first). The anchor keeps its
/// angles, with the SOU's +180° yaw offset removed.
pub fn euler_relative(c: &Cleaned, body: &Body, abs: &[AbsTrack]) -> Vec<Vec<[f64; 3]>> {
    let angles = |t: &AbsTrack| -> Vec<[f64; 3]> {
        let k = 3 * t.slot;
        c.sous[t.sou].angles.iter().map(|a| [a[k], a[k + 1], a[k + 2]]).collect()
    };
    (0..abs.len())
        .map(|i| {
            let child = angles(&abs[i]);
            match body.parent_index(i) {
                None => child.iter().map(|e| [e[0] - mocap_body::rotation::SOU_YAW_OFFSET_DEG, e[1], e[2]]).collect(),
                Some(p) => {
                    let parent = latest_at(abs[p].t_ms, &angles(&abs[p]), abs[i].t_ms);
                    child.iter().zip(&parent).map(|(c, p)| [c[0] - p[0], c[1] - p[1], c[2] - p[2]]).collect()
                }
            }
        })
        .collect()
}

fn window(t: &[f64], (start, end): (f64, f64)) -> std::ops::Range<usize> {
    let a = t.partition_point(|&x| x < start * 1000.0);
    let b = t.partition_point(|&x| x <= end * 1000.0);
    a..b.max(a)
}

fn to_euler(q: &[Rot]) -> Vec<[f64; 3]> {
    q.iter()
        .map(|q| {
            let e = to_euler_zyx(q);
            [e.yaw, e.pitch, e.roll]
        })
        .collect()
}

fn from_euler(e: &[[f64; 3]]) -> Vec<Rot> {
    e.iter().map(|e| from_euler_zyx(EulerZyx { yaw: e[0], pitch: e[1], roll: e[2] })).collect()
}

/// Smooths Euler angle series per axis (`[yaw, pitch, roll]`) with an Euler-domain filter.
fn smooth_euler(e: &[[f64; 3]], spec: &SmoothSpec, planner: &mut RealFftPlanner<f64>) -> Vec<[f64; 3]> {
    let axis = |k: usize| e.iter().map(|v| v[k]).collect::<Vec<f64>>();
    let axes: [Vec<f64>; 3] = match spec {
        SmoothSpec::Gaussian { x, y, z } => {
            // yaw is about z, pitch about y, roll about x.
            [gaussian_angles(&axis(0), *z), gaussian_angles(&axis(1), *y), gaussian_angles(&axis(2), *x)]
        }
        SmoothSpec::Fft { threshold, keep } => std::array::from_fn(|k| fft_angles(&axis(k), *threshold, *keep, planner)),
        _ => return e.to_vec(),
    };
    (0..e.len()).map(|i| [axes[0][i], axes[1][i], axes[2][i]]).collect()
}

/// Gives a quaternion series one sign convention: the first has w ≥ 0, each next one is on the side
/// of its predecessor (no sign flips between neighbours, so downstream interpolation stays short).
pub fn hemisphere_continuous(q: &mut [Rot]) {
    let mut prev: Option<nalgebra::Vector4<f64>> = None;
    for r in q.iter_mut() {
        let c = r.quaternion().coords;
        let flip = match prev {
            None => c[3] < 0.0,
            Some(p) => p.dot(&c) < 0.0,
        };
        if flip {
            *r = Rot::new_unchecked(-*r.quaternion());
        }
        prev = Some(r.quaternion().coords);
    }
}

/// Runs the whole pipeline on cleaned data.
pub fn process(c: &Cleaned, body: &Body, cfg: &PipelineConfig, progress: &mut dyn Progress) -> Result<Processed, ProcessError> {
    if let Some((s, e)) = cfg.tpose {
        if !(s.is_finite() && e.is_finite() && 0.0 <= s && s <= e) {
            return Err(ProcessError::TposeRange { start: s, end: e });
        }
    }
    if let Some(r) = cfg.rate {
        if !(r.is_finite() && r > 0.0) {
            return Err(ProcessError::BadRate(r));
        }
    }
    if cfg.relative == RelativeMode::Euler && !cfg.smooth.is_euler() {
        return Err(ProcessError::EulerSmooth(cfg.smooth.to_string()));
    }
    let n = body.nodes().len() as u64;
    let (mut abs, ignored_sous) = absolute(c, body)?;
    let mut calibration = None;

    // Stage: relative (+ T-pose). Each node ends with a rotation series and/or an angle series.
    progress.stage("relative", n);
    let mut rot: Vec<Vec<Rot>> = Vec::new();
    let mut ang: Vec<Vec<[f64; 3]>> = Vec::new();
    match cfg.relative {
        RelativeMode::Quat => {
            if let Some(tp) = cfg.tpose {
                let mut win = Vec::with_capacity(abs.len());
                for (i, a) in abs.iter().enumerate() {
                    let r = window(a.t_ms, tp);
                    if r.is_empty() {
                        return Err(ProcessError::TposeEmpty {
                            origin: c.origin.clone(),
                            node: body.nodes()[i].id.clone(),
                            start: tp.0,
                            end: tp.1,
                        });
                    }
                    win.push(&a.q[r]);
                }
                let cal = Calibration::from_samples(&win).map_err(|i| ProcessError::TposeEmpty {
                    origin: c.origin.clone(),
                    node: body.nodes()[i].id.clone(),
                    start: tp.0,
                    end: tp.1,
                })?;
                for (i, a) in abs.iter_mut().enumerate() {
                    a.q.iter_mut().for_each(|q| *q = cal.apply(i, q));
                }
                calibration = Some(cal);
            }
            let stamps: Vec<(usize, &[f64])> = abs.iter().map(|a| (a.sou, a.t_ms)).collect();
            rot = abs.iter_mut().map(|a| std::mem::take(&mut a.q)).collect();
            quat_relative_in_place(body, &stamps, &mut rot);
        }
        RelativeMode::Euler => {
            ang = euler_relative(c, body, &abs);
            if let Some(tp) = cfg.tpose {
                for (i, e) in ang.iter_mut().enumerate() {
                    let r = window(abs[i].t_ms, tp);
                    let Some(m) = circular_mean(&e[r]) else {
                        return Err(ProcessError::TposeEmpty {
                            origin: c.origin.clone(),
                            node: body.nodes()[i].id.clone(),
                            start: tp.0,
                            end: tp.1,
                        });
                    };
                    e.iter_mut().for_each(|v| *v = [v[0] - m[0], v[1] - m[1], v[2] - m[2]]);
                }
            }
        }
    }
    progress.advance(n);

    let times: Vec<Vec<f64>> = abs.iter().map(|a| a.t_ms.to_vec()).collect();
    let raw: Vec<Option<RawAngles>> = (0..abs.len())
        .map(|i| {
            cfg.keep_raw.then(|| {
                let mut e = if cfg.relative == RelativeMode::Quat { to_euler(&rot[i]) } else { ang[i].clone() };
                unwrap_series(&mut e);
                (times[i].clone(), e)
            })
        })
        .collect();
    drop(abs);

    // Stage: smoothing.
    progress.stage("smooth", n);
    let mut planner = RealFftPlanner::<f64>::new();
    let mut scratch = Vec::new();
    for i in 0..times.len() {
        match cfg.relative {
            RelativeMode::Quat => {
                let q = &mut rot[i];
                match &cfg.smooth {
                    SmoothSpec::None => {}
                    SmoothSpec::QuatGaussian { sigma } => quat_gaussian_in_place(q, *sigma, &mut scratch),
                    SmoothSpec::OneEuro { mincutoff, beta, dcutoff } => {
                        *q = OneEuroRot::new(*mincutoff, *beta, *dcutoff).filter(&times[i], q)
                    }
                    spec => *q = from_euler(&smooth_euler(&to_euler(q), spec, &mut planner)),
                }
            }
            RelativeMode::Euler => {
                if cfg.smooth != SmoothSpec::None {
                    ang[i] = smooth_euler(&ang[i], &cfg.smooth, &mut planner);
                }
            }
        }
        progress.advance(1);
    }

    // Stage: resampling, then unwrap and the output pair (q, euler).
    progress.stage("resample", n);
    let clock = match cfg.rate {
        None => None,
        Some(rate) => {
            let start = times.iter().map(|t| t[0]).fold(f64::NEG_INFINITY, f64::max);
            let end = times.iter().map(|t| t[t.len() - 1]).fold(f64::INFINITY, f64::min);
            let samples = (end - start) / 1000.0 * rate;
            if samples > 1e8 {
                return Err(ProcessError::RateTooHigh { rate, samples: samples.round() });
            }
            let clock = uniform_clock(start, end, rate);
            if clock.is_empty() {
                return Err(ProcessError::NoCommonSpan { origin: c.origin.clone(), rate, start, end });
            }
            Some(clock)
        }
    };
    let mut nodes = Vec::with_capacity(times.len());
    for (i, (t, raw)) in times.into_iter().zip(raw).enumerate() {
        let (t, q, e) = match cfg.relative {
            RelativeMode::Quat => {
                let (t, q) = match &clock {
                    None => (t, std::mem::take(&mut rot[i])),
                    Some(clk) => (clk.clone(), slerp_at(&t, &rot[i], clk)),
                };
                let mut e = to_euler(&q);
                unwrap_series(&mut e);
                (t, q, e)
            }
            RelativeMode::Euler => {
                let mut e = std::mem::take(&mut ang[i]);
                unwrap_series(&mut e);
                let (t, mut e) = match &clock {
                    None => (t, e),
                    Some(clk) => (clk.clone(), lerp_at(&t, &e, clk)),
                };
                unwrap_series(&mut e);
                let q = from_euler(&e);
                (t, q, e)
            }
        };
        let mut q = q;
        hemisphere_continuous(&mut q);
        let node = &body.nodes()[i];
        nodes.push(NodeTrack { id: node.id.clone(), parent: node.parent.clone(), t_ms: t, q, euler: e, raw });
        progress.advance(1);
    }
    Ok(Processed { nodes, ignored_sous, calibration })
}
