//! BVH (Biovision hierarchy) export.
//!
//! * Hierarchy from the body model: one joint per node (parents before children, depth first), joint
//!   OFFSET = the node's T-pose offset from its parent's joint, ROOT OFFSET 0 0 0, an End Site on every
//!   leaf at `direction · length`. Names: segment names (default) or node ids.
//! * **Axes.** BVH is Y-up by custom (and Blender's importer assumes it: BVH (x,y,z) → Blender (x,−z,y)).
//!   We write BVH X = body y (left), BVH Y = body z (up), BVH Z = body x (forward): `v_bvh = C·v_body`
//!   with C = [[0,1,0],[0,0,1],[1,0,0]], and rotations `R_bvh = C·R·Cᵀ`. Imported into Blender with
//!   default options the figure stands on +Z, faces −Y and has its left on +X.
//! * Channels `Zrotation Xrotation Yrotation` on every joint, meaning `R = Rz·Rx·Ry`; no position
//!   channels (we measure no translation). Angles in degrees, unwrapped: each frame takes, of the two
//!   ZXY solutions and their 360° shifts, the one nearest the previous frame.
//! * A uniform `Frame Time` with 10 decimals; input that is not uniform (or not at `--fps`) is
//!   resampled by SLERP. The file ends with a newline.

use std::io::{self, Write};

use mocap_body::rotation::Rot;
use mocap_body::Body;
use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

use crate::motion::Motion;

/// Body frame → BVH frame, row-major.
pub const BVH_FROM_BODY: [[f64; 3]; 3] = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]];

/// Fps used when the input must be resampled and none was given.
pub const DEFAULT_FPS: f64 = 60.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum JointNames {
    #[default]
    Segments,
    Nodes,
}

#[derive(Debug, Clone, Default)]
pub struct BvhOptions {
    /// Output rate; `None` keeps a uniform input's own rate (else 60).
    pub fps: Option<f64>,
    pub joint_names: JointNames,
}

#[derive(Debug, thiserror::Error)]
pub enum BvhError {
    #[error("input node {node:?} is not part of body {body:?}")]
    UnknownNode { node: String, body: String },
    #[error("input node {node:?} has parent {csv:?}, body {body:?} says {model:?}")]
    Parent { node: String, csv: Option<String>, body: String, model: Option<String> },
    #[error("--fps must be a positive number, got {0}")]
    Fps(f64),
    #[error(transparent)]
    Io(#[from] io::Error),
}

/// The frame grid chosen for an export.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    /// Frame times (ms).
    pub t_ms: Vec<f64>,
    /// Seconds per frame.
    pub frame_time: f64,
    /// Whether the samples were interpolated.
    pub resampled: bool,
}

fn c() -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| BVH_FROM_BODY[i][j])
}

/// Whether every track has the same, evenly spaced times; returns the mean step (ms).
pub fn uniform_step(motion: &Motion) -> Option<f64> {
    let t = &motion.tracks.first()?.t_ms;
    if t.len() < 2 {
        return None;
    }
    for tr in &motion.tracks[1..] {
        if tr.t_ms.len() != t.len() || tr.t_ms.iter().zip(t).any(|(a, b)| (a - b).abs() > 1e-6) {
            return None;
        }
    }
    let mean = (t[t.len() - 1] - t[0]) / (t.len() - 1) as f64;
    let tol = (2e-3f64).max(1e-4 * mean);
    if mean <= 0.0 || t.windows(2).any(|w| ((w[1] - w[0]) - mean).abs() > tol) {
        return None;
    }
    Some(mean)
}

/// Chooses the frame grid (see the module docs).
pub fn grid(motion: &Motion, fps: Option<f64>) -> Result<Grid, BvhError> {
    if let Some(f) = fps {
        if !(f.is_finite() && f > 0.0) {
            return Err(BvhError::Fps(f));
        }
    }
    if let Some(step) = uniform_step(motion) {
        let matches = match fps {
            None => true,
            Some(f) => (step - 1000.0 / f).abs() <= (2e-3f64).max(1e-4 * step),
        };
        if matches {
            let frame_time = fps.map_or(step / 1000.0, |f| 1.0 / f);
            return Ok(Grid { t_ms: motion.tracks[0].t_ms.clone(), frame_time, resampled: false });
        }
    }
    let fps = fps.unwrap_or(DEFAULT_FPS);
    let t0 = motion.tracks.iter().filter_map(|t| t.t_ms.first()).copied().fold(f64::INFINITY, f64::min);
    let t1 = motion.tracks.iter().filter_map(|t| t.t_ms.last()).copied().fold(f64::NEG_INFINITY, f64::max);
    let dt = 1000.0 / fps;
    let n = ((t1 - t0) / dt + 1e-9).floor() as usize + 1;
    Ok(Grid { t_ms: (0..n).map(|k| t0 + k as f64 * dt).collect(), frame_time: 1.0 / fps, resampled: true })
}

/// Shortest-path spherical interpolation.
pub fn slerp(a: &Rot, b: &Rot, s: f64) -> Rot {
    let (qa, mut qb) = (a.into_inner(), b.into_inner());
    let mut d = qa.coords.dot(&qb.coords);
    if d < 0.0 {
        qb = -qb;
        d = -d;
    }
    if d > 0.9995 {
        return UnitQuaternion::from_quaternion(qa * (1.0 - s) + qb * s);
    }
    let th = d.clamp(-1.0, 1.0).acos();
    let (wa, wb) = (((1.0 - s) * th).sin() / th.sin(), (s * th).sin() / th.sin());
    UnitQuaternion::from_quaternion(Quaternion::from(qa.coords * wa + qb.coords * wb))
}

/// A track's rotation at each time (held constant outside its samples).
pub fn resample(t_ms: &[f64], q: &[Rot], at: &[f64]) -> Vec<Rot> {
    let mut out = Vec::with_capacity(at.len());
    let mut i = 0;
    for &t in at {
        while i + 1 < t_ms.len() && t_ms[i + 1] <= t {
            i += 1;
        }
        let r = if t <= t_ms[0] || i + 1 >= t_ms.len() {
            if t <= t_ms[0] {
                q[0]
            } else {
                q[q.len() - 1]
            }
        } else {
            let s = (t - t_ms[i]) / (t_ms[i + 1] - t_ms[i]);
            slerp(&q[i], &q[i + 1], s)
        };
        out.push(r);
    }
    out
}

/// ZXY Euler angles (radians) of `R = Rz(z)·Rx(x)·Ry(y)`: the two solutions `(z, x, y)`.
fn zxy_solutions(m: &Matrix3<f64>, prev: Option<[f64; 3]>) -> [[f64; 3]; 2] {
    let sx = m[(2, 1)].clamp(-1.0, 1.0);
    let x = sx.asin();
    let cx = (1.0 - sx * sx).sqrt();
    if cx < 1e-7 {
        // Gimbal lock: only z ± y is defined; keep y from the previous frame (or 0).
        let y = prev.map_or(0.0, |p| p[2]);
        let n = m * Matrix3::from(nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), -y));
        let z = n[(1, 0)].atan2(n[(0, 0)]);
        return [[z, x, y], [z, x, y]];
    }
    let y = (-m[(2, 0)]).atan2(m[(2, 2)]);
    let z = (-m[(0, 1)]).atan2(m[(1, 1)]);
    let pi = std::f64::consts::PI;
    [[z, x, y], [z + pi, pi - x, y + pi]]
}

fn near(a: f64, prev: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    a + ((prev - a) / tau).round() * tau
}

/// ZXY angles of R (radians), unwrapped towards `prev`.
pub fn zxy_unwrapped(m: &Matrix3<f64>, prev: Option<[f64; 3]>) -> [f64; 3] {
    let sols = zxy_solutions(m, prev);
    let Some(p) = prev else { return sols[0] };
    let mut best = sols[0];
    let mut cost = f64::INFINITY;
    for s in sols {
        let cand = [near(s[0], p[0]), near(s[1], p[1]), near(s[2], p[2])];
        let c = (0..3).map(|k| (cand[k] - p[k]).abs()).sum::<f64>();
        if c < cost {
            cost = c;
            best = cand;
        }
    }
    best
}

/// `Rz(z)·Rx(x)·Ry(y)` (radians).
pub fn from_zxy(a: [f64; 3]) -> Matrix3<f64> {
    let r = |ax: &nalgebra::Unit<Vector3<f64>>, t: f64| *nalgebra::Rotation3::from_axis_angle(ax, t).matrix();
    r(&Vector3::z_axis(), a[0]) * r(&Vector3::x_axis(), a[1]) * r(&Vector3::y_axis(), a[2])
}

/// World joint positions (body frame, m) of every node for one frame of relative rotations, plus the
/// end of each node's segment: `p_child = p_parent + G_parent·offset`, `G_child = G_parent·q_rel`.
pub fn forward_kinematics(body: &Body, rel: &[Rot]) -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
    let n = body.nodes().len();
    let mut g: Vec<Rot> = Vec::with_capacity(n);
    let mut p: Vec<Vector3<f64>> = Vec::with_capacity(n);
    let mut ends = Vec::with_capacity(n);
    for (i, node) in body.nodes().iter().enumerate() {
        let off = Vector3::from(node.offset);
        let (gi, pi) = match body.parent_index(i) {
            None => (rel[i], off * 0.0),
            Some(pa) => (g[pa] * rel[i], p[pa] + g[pa] * off),
        };
        ends.push(pi + gi * (Vector3::from(node.direction) * node.length));
        g.push(gi);
        p.push(pi);
    }
    (p, ends)
}

/// Per body node (body order), its rotation at every grid time.
pub fn body_rotations(body: &Body, motion: &Motion, grid: &Grid) -> Result<Vec<Vec<Rot>>, BvhError> {
    for tr in &motion.tracks {
        let Some(node) = body.node(&tr.node) else {
            return Err(BvhError::UnknownNode { node: tr.node.clone(), body: body.name.clone() });
        };
        if node.parent != tr.parent {
            return Err(BvhError::Parent {
                node: tr.node.clone(),
                csv: tr.parent.clone(),
                body: body.name.clone(),
                model: node.parent.clone(),
            });
        }
    }
    Ok(body
        .nodes()
        .iter()
        .map(|n| match motion.track(&n.id) {
            Some(tr) if !grid.resampled => tr.q.clone(),
            Some(tr) => resample(&tr.t_ms, &tr.q, &grid.t_ms),
            None => vec![Rot::identity(); grid.t_ms.len()],
        })
        .collect())
}

fn dfs(body: &Body, i: usize, out: &mut Vec<usize>) {
    out.push(i);
    for c in body.children(i) {
        dfs(body, c, out);
    }
}

/// Writes a BVH file; returns the grid used.
pub fn write_bvh<W: Write>(body: &Body, motion: &Motion, opts: &BvhOptions, w: W) -> Result<Grid, BvhError> {
    let grid = grid(motion, opts.fps)?;
    let rots = body_rotations(body, motion, &grid)?;
    let mut w = io::BufWriter::with_capacity(1 << 20, w);
    let mut order = Vec::new();
    dfs(body, 0, &mut order);
    let cm = c();
    let name = |i: usize| {
        let n = &body.nodes()[i];
        match opts.joint_names {
            JointNames::Segments => n.segment.clone(),
            JointNames::Nodes => n.id.clone(),
        }
    };
    writeln!(w, "HIERARCHY")?;
    fn joint<W: Write>(
        w: &mut W,
        body: &Body,
        i: usize,
        depth: usize,
        cm: &Matrix3<f64>,
        name: &dyn Fn(usize) -> String,
    ) -> io::Result<()> {
        let ind = "\t".repeat(depth);
        let n = &body.nodes()[i];
        let kind = if depth == 0 { "ROOT" } else { "JOINT" };
        writeln!(w, "{ind}{kind} {}", name(i))?;
        writeln!(w, "{ind}{{")?;
        let o = if depth == 0 { Vector3::zeros() } else { cm * Vector3::from(n.offset) };
        writeln!(w, "{ind}\tOFFSET {:.6} {:.6} {:.6}", o.x, o.y, o.z)?;
        writeln!(w, "{ind}\tCHANNELS 3 Zrotation Xrotation Yrotation")?;
        let kids = body.children(i);
        if kids.is_empty() {
            let e = cm * (Vector3::from(n.direction) * n.length);
            writeln!(w, "{ind}\tEnd Site")?;
            writeln!(w, "{ind}\t{{")?;
            writeln!(w, "{ind}\t\tOFFSET {:.6} {:.6} {:.6}", e.x, e.y, e.z)?;
            writeln!(w, "{ind}\t}}")?;
        }
        for k in kids {
            joint(w, body, k, depth + 1, cm, name)?;
        }
        writeln!(w, "{ind}}}")
    }
    joint(&mut w, body, 0, 0, &cm, &name)?;
    writeln!(w, "MOTION")?;
    writeln!(w, "Frames: {}", grid.t_ms.len())?;
    writeln!(w, "Frame Time: {:.10}", grid.frame_time)?;
    let mut prev: Vec<Option<[f64; 3]>> = vec![None; body.nodes().len()];
    let mut line = String::with_capacity(64 * order.len());
    #[allow(clippy::needless_range_loop)] // f indexes every node's column of rots
    for f in 0..grid.t_ms.len() {
        line.clear();
        for (k, &i) in order.iter().enumerate() {
            let m = cm * rots[i][f].to_rotation_matrix().matrix() * cm.transpose();
            let a = zxy_unwrapped(&m, prev[i]);
            prev[i] = Some(a);
            use std::fmt::Write as _;
            let sep = if k == 0 { "" } else { " " };
            let _ = write!(line, "{sep}{:.6} {:.6} {:.6}", a[0].to_degrees(), a[1].to_degrees(), a[2].to_degrees());
        }
        line.push('\n');
        w.write_all(line.as_bytes())?;
    }
    w.flush()?;
    Ok(grid)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::Track;
    use mocap_body::rotation::{from_euler_zyx, EulerZyx};

    fn rot(y: f64, p: f64, r: f64) -> Rot {
        from_euler_zyx(EulerZyx { yaw: y, pitch: p, roll: r })
    }

    #[test]
    fn zxy_round_trips_and_unwraps() {
        for (y, p, r) in [(10.0, 20.0, 30.0), (-170.0, 80.0, 5.0), (90.0, -89.9, 179.0), (0.0, 90.0, 45.0)] {
            let m = *rot(y, p, r).to_rotation_matrix().matrix();
            let a = zxy_unwrapped(&m, None);
            assert!((from_zxy(a) - m).abs().max() < 1e-9, "{y} {p} {r}");
        }
        // A 350° jump in z is taken as −10°.
        let prev = [175f64.to_radians(), 0.0, 0.0];
        let m = from_zxy([-175f64.to_radians(), 0.0, 0.0]);
        let a = zxy_unwrapped(&m, Some(prev));
        assert!((a[0].to_degrees() - 185.0).abs() < 1e-9, "{a:?}");
        // The flipped solution is not taken when the direct one is closer.
        let prev = [0.0, 89f64.to_radians(), 0.0];
        let m = from_zxy([0.0, 89.5f64.to_radians(), 0.0]);
        let a = zxy_unwrapped(&m, Some(prev));
        assert!(a[0].abs() < 1e-9 && (a[1].to_degrees() - 89.5).abs() < 1e-9, "{a:?}");
    }

    #[test]
    fn slerp_is_shortest_and_exact_at_ends() {
        let a = rot(0.0, 0.0, 0.0);
        let b = rot(90.0, 0.0, 0.0);
        assert!(slerp(&a, &b, 0.5).angle_to(&rot(45.0, 0.0, 0.0)) < 1e-12);
        let nb = UnitQuaternion::new_unchecked(-b.into_inner());
        assert!(slerp(&a, &nb, 0.5).angle_to(&rot(45.0, 0.0, 0.0)) < 1e-12);
        assert!(slerp(&a, &b, 1.0).angle_to(&b) < 1e-12);
    }

    fn motion(times: &[f64]) -> Motion {
        let body = Body::table1();
        Motion {
            tracks: body
                .nodes()
                .iter()
                .map(|n| Track {
                    node: n.id.clone(),
                    parent: n.parent.clone(),
                    t_ms: times.to_vec(),
                    q: times.iter().map(|t| rot(t / 10.0, 0.0, 0.0)).collect(),
                    euler: times.iter().map(|t| EulerZyx { yaw: t / 10.0, pitch: 0.0, roll: 0.0 }).collect(),
                })
                .collect(),
        }
    }

    #[test]
    fn grid_keeps_uniform_input_and_resamples_the_rest() {
        let g = grid(&motion(&[0.0, 16.667, 33.333, 50.0]), None).unwrap();
        assert!(!g.resampled && (g.frame_time - 1.0 / 60.0).abs() < 1e-6);
        let g = grid(&motion(&[0.0, 10.0, 30.0, 40.0]), None).unwrap();
        assert!(g.resampled && g.t_ms.len() == 3 && (g.frame_time - 1.0 / 60.0).abs() < 1e-15);
        let g = grid(&motion(&[0.0, 10.0, 20.0, 30.0, 40.0]), Some(50.0)).unwrap();
        assert!(g.resampled && g.t_ms == vec![0.0, 20.0, 40.0]);
    }

    #[test]
    fn writes_a_complete_file() {
        let body = Body::table1();
        let mut out = Vec::new();
        write_bvh(&body, &motion(&[0.0, 10.0, 30.0, 40.0]), &BvhOptions::default(), &mut out).unwrap();
        let s = String::from_utf8(out).unwrap();
        assert!(s.starts_with("HIERARCHY\nROOT pelvis\n{\n\tOFFSET 0.000000 0.000000 0.000000\n"), "{s}");
        assert!(s.ends_with('\n'));
        assert_eq!(s.matches("End Site").count(), 5);
        assert!(s.contains("Frames: 3\nFrame Time: 0.0166666667\n"));
        assert_eq!(s.matches("CHANNELS 3 Zrotation Xrotation Yrotation").count(), 12);
        let last = s.lines().last().unwrap();
        assert_eq!(last.split(' ').count(), 36);
        let mut out = Vec::new();
        let opts = BvhOptions { fps: None, joint_names: JointNames::Nodes };
        write_bvh(&body, &motion(&[0.0, 10.0]), &opts, &mut out).unwrap();
        assert!(String::from_utf8(out).unwrap().contains("JOINT N1_1"));
    }

    #[test]
    fn forward_kinematics_of_the_t_pose() {
        let body = Body::table1();
        let (p, ends) = forward_kinematics(&body, &vec![Rot::identity(); 12]);
        let i = body.index_of("N1_1").unwrap();
        assert!((p[i] - Vector3::new(0.0, -0.48, 0.47)).norm() < 1e-12, "{}", p[i]);
        assert!((ends[i] - Vector3::new(0.0, -0.75, 0.47)).norm() < 1e-12);
    }
}
