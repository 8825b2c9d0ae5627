//! Magnetic disturbances for simulated raw-mode units: what a watch, a magnetic clasp or a steel
//! cabinet does to a magnetometer, so that tests and the demo can show heading errors and their
//! correction.
//!
//! * [`Magnet`] — a field fixed in one sensor's frame (a magnet worn on the segment moves with
//!   it): `NODE:T0:T1:BX,BY,BZ`, µT in the MPU's axes, present from T0 to T1 s of simulator time,
//!   ramping in over its first second and out over its last.
//! * [`Dipole`] — a magnetic dipole fixed in the world (a magnet or a motor near a point of the
//!   room): `X,Y,Z:MX,MY,MZ[:T0:T1]`, position in metres in the body's frame at the start (NWU, the
//!   pelvis joint at the origin), moment in A·m²; its field at each sensor follows the sensor's
//!   position through the body's forward kinematics, `B = μ0/4π · (3 r̂ (m·r̂) − m) / r³`.

use std::str::FromStr;

use mocap_body::rotation::Rot;
use mocap_body::Body;
use nalgebra::Vector3;

/// How long a disturbance ramps in and out (seconds).
pub const RAMP_SECONDS: f64 = 1.0;

/// μ0/4π in µT·m per A: B in µT from a moment in A·m² at a distance in m.
const MU0_4PI_UT: f64 = 0.1;

/// A field fixed in one sensor's frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Magnet {
    /// The node id (`N1_1`) of the sensor it sits on.
    pub node: String,
    pub t0: f64,
    pub t1: f64,
    /// µT in the sensor's (MPU's) axes.
    pub field_ut: [f64; 3],
}

/// A dipole fixed in the world.
#[derive(Debug, Clone, PartialEq)]
pub struct Dipole {
    /// Metres, NWU, the pelvis joint at the origin.
    pub at: [f64; 3],
    /// A·m², NWU.
    pub moment: [f64; 3],
    pub t0: f64,
    pub t1: f64,
}

/// How strongly a disturbance present from `t0` to `t1` acts at `t` (0–1).
pub fn weight(t0: f64, t1: f64, t: f64) -> f64 {
    if !(t >= t0 && t <= t1) {
        return 0.0;
    }
    let ramp = RAMP_SECONDS.min((t1 - t0) / 2.0).max(1e-9);
    ((t - t0) / ramp).min((t1 - t) / ramp).clamp(0.0, 1.0)
}

fn triple(what: &str, s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().ok().filter(|x| x.is_finite()))
        .collect::<Option<_>>()
        .ok_or_else(|| format!("{what} {s:?}: three numbers X,Y,Z"))?;
    match v.as_slice() {
        [x, y, z] => Ok([*x, *y, *z]),
        _ => Err(format!("{what} {s:?}: three numbers X,Y,Z, not {}", v.len())),
    }
}

fn span(t0: &str, t1: &str) -> Result<(f64, f64), String> {
    let p = |s: &str| s.trim().parse::<f64>().ok().filter(|x| x.is_finite() && *x >= 0.0);
    match (p(t0), p(t1)) {
        (Some(a), Some(b)) if b > a => Ok((a, b)),
        _ => Err(format!("T0 {t0:?}, T1 {t1:?}: seconds from the simulator's start, 0 ≤ T0 < T1")),
    }
}

impl FromStr for Magnet {
    type Err = String;

    /// `NODE:T0:T1:BX,BY,BZ`.
    fn from_str(s: &str) -> Result<Magnet, String> {
        let parts: Vec<&str> = s.split(':').collect();
        let [node, t0, t1, b] = parts.as_slice() else {
            return Err(format!("--magnet {s:?}: expected NODE:T0:T1:BX,BY,BZ (e.g. N1_1:10:60:20,-15,10)"));
        };
        if mocap_body::split_node_id(node).is_none() {
            return Err(format!("--magnet {s:?}: {node:?} is not a node id (<SOU>_0 or <SOU>_1)"));
        }
        let (t0, t1) = span(t0, t1).map_err(|e| format!("--magnet {s:?}: {e}"))?;
        let field_ut = triple("field", b).map_err(|e| format!("--magnet {s:?}: {e} (µT)"))?;
        Ok(Magnet { node: node.to_string(), t0, t1, field_ut })
    }
}

impl FromStr for Dipole {
    type Err = String;

    /// `X,Y,Z:MX,MY,MZ[:T0:T1]` (without a span: for the whole run).
    fn from_str(s: &str) -> Result<Dipole, String> {
        let parts: Vec<&str> = s.split(':').collect();
        let (at, m, t0, t1) = match parts.as_slice() {
            [at, m] => (*at, *m, 0.0, f64::INFINITY),
            [at, m, t0, t1] => {
                let (a, b) = span(t0, t1).map_err(|e| format!("--dipole {s:?}: {e}"))?;
                (*at, *m, a, b)
            }
            _ => return Err(format!("--dipole {s:?}: expected X,Y,Z:MX,MY,MZ[:T0:T1] (metres, A·m², seconds)")),
        };
        let at = triple("position", at).map_err(|e| format!("--dipole {s:?}: {e} (metres)"))?;
        let moment = triple("moment", m).map_err(|e| format!("--dipole {s:?}: {e} (A·m²)"))?;
        Ok(Dipole { at, moment, t0, t1 })
    }
}

impl Dipole {
    /// The field (µT, NWU) at `p` (metres, NWU) at time `t`; zero at the dipole itself.
    pub fn field_at(&self, p: Vector3<f64>, t: f64) -> Vector3<f64> {
        let w = if self.t1.is_infinite() {
            if t >= self.t0 {
                1.0
            } else {
                0.0
            }
        } else {
            weight(self.t0, self.t1, t)
        };
        let r = p - Vector3::from(self.at);
        let d = r.norm();
        if w == 0.0 || d < 1e-3 {
            return Vector3::zeros();
        }
        let u = r / d;
        let m = Vector3::from(self.moment);
        (3.0 * u * m.dot(&u) - m) * (MU0_4PI_UT * w / (d * d * d))
    }
}

/// Where each node's sensor is (metres, NWU): the joint positions by forward kinematics from the
/// T-pose offsets (`p_child = p_parent + G_parent · offset`), the sensor halfway along its segment.
pub fn sensor_positions(body: &Body, world: &[Rot]) -> Vec<Vector3<f64>> {
    let nodes = body.nodes();
    let mut joint = vec![Vector3::zeros(); nodes.len()];
    let mut out = vec![Vector3::zeros(); nodes.len()];
    for (i, n) in nodes.iter().enumerate() {
        // Parents come before their children in a body (checked when it loads).
        let (pj, pg) = match body.parent_index(i) {
            Some(p) => (joint[p], world[p]),
            None => (Vector3::zeros(), Rot::identity()),
        };
        joint[i] = pj + pg * Vector3::from(n.offset);
        out[i] = joint[i] + world[i] * (Vector3::from(n.direction) * (n.length / 2.0));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn magnets_parse_and_refuse_with_the_reason() {
        let m: Magnet = "N1_1:10:60:20,-15,10".parse().unwrap();
        assert_eq!(m, Magnet { node: "N1_1".into(), t0: 10.0, t1: 60.0, field_ut: [20.0, -15.0, 10.0] });
        for (bad, why) in [
            ("N1_1:10:60", "expected NODE"),
            ("N1:10:60:1,2,3", "not a node id"),
            ("N1_1:60:10:1,2,3", "T0 < T1"),
            ("N1_1:-1:10:1,2,3", "T0 < T1"),
            ("N1_1:0:10:1,2", "three numbers"),
            ("N1_1:0:10:1,x,3", "three numbers"),
            ("N1_1:0:10:1,NaN,3", "three numbers"),
        ] {
            let e = bad.parse::<Magnet>().unwrap_err();
            assert!(e.contains(why) && e.contains("--magnet"), "{bad}: {e}");
        }
        let d: Dipole = "0.5,0,1:0,0,2".parse().unwrap();
        assert!(d.t1.is_infinite());
        let d: Dipole = "0.5,0,1:0,0,2:5:20".parse().unwrap();
        assert_eq!((d.t0, d.t1), (5.0, 20.0));
        assert!("1,2:0,0,1".parse::<Dipole>().unwrap_err().contains("position"));
    }

    #[test]
    fn a_disturbance_ramps_in_and_out_over_a_second() {
        assert_eq!(weight(10.0, 20.0, 9.99), 0.0);
        assert!((weight(10.0, 20.0, 10.5) - 0.5).abs() < 1e-12);
        assert_eq!(weight(10.0, 20.0, 15.0), 1.0);
        assert!((weight(10.0, 20.0, 19.75) - 0.25).abs() < 1e-12);
        assert_eq!(weight(10.0, 20.0, 20.01), 0.0);
        // Shorter than two ramps: a triangle.
        assert!((weight(0.0, 1.0, 0.5) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn a_dipole_has_the_textbook_field() {
        // On its axis at 0.5 m: 2·(μ0/4π)·m/r³ = 2·0.1·1/0.125 = 1.6 µT, along the moment.
        let d: Dipole = "0,0,0:0,0,1".parse().unwrap();
        let b = d.field_at(Vector3::new(0.0, 0.0, 0.5), 1.0);
        assert!((b - Vector3::new(0.0, 0.0, 1.6)).norm() < 1e-12, "{b}");
        // In its equatorial plane: −(μ0/4π)·m/r³, against the moment.
        let b = d.field_at(Vector3::new(0.5, 0.0, 0.0), 1.0);
        assert!((b - Vector3::new(0.0, 0.0, -0.8)).norm() < 1e-12, "{b}");
        assert_eq!(d.field_at(Vector3::zeros(), 1.0), Vector3::zeros());
    }

    #[test]
    fn sensors_sit_halfway_along_their_segments() {
        let body = Body::table1();
        let world = vec![Rot::identity(); body.nodes().len()];
        let p = sensor_positions(&body, &world);
        let i = body.index_of("N1_1").unwrap();
        // The right forearm in the T-pose: shoulder (0, −0.18, 0.47), elbow 0.30 further out, sensor 0.135 past it.
        assert!((p[i] - Vector3::new(0.0, -0.18 - 0.30 - 0.135, 0.47)).norm() < 1e-12, "{}", p[i]);
    }
}
