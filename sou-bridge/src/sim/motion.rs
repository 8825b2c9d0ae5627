//! A moving 12-node body (or any body model): smooth joint motion that exercises what matters —
//! compound rotations at shoulders and hips, heading through 0/360, a T-pose at the start.
//!
//! Joint rotations are relative to the parent segment (q_child = q_parent ⊗ q_rel); the world
//! orientation of each segment comes from composing them from the anchor outwards.

use std::f64::consts::TAU;

use mocap_body::rotation::{from_euler_zyx, EulerZyx, Rot};
use mocap_body::Body;

/// Seconds of T-pose at the start, then a 2 s blend into the motion.
pub const TPOSE_SECONDS: f64 = 3.0;
const BLEND_SECONDS: f64 = 2.0;

/// Deterministic body motion.
#[derive(Debug, Clone)]
pub struct Motion {
    body: Body,
    /// Heading rate of the anchor, degrees per second.
    pub turn_rate: f64,
}

fn wave(amp: f64, hz: f64, phase: f64, t: f64) -> f64 {
    amp * (TAU * hz * t + phase).sin()
}

impl Motion {
    pub fn new(body: Body) -> Self {
        Motion { body, turn_rate: 12.0 }
    }

    pub fn body(&self) -> &Body {
        &self.body
    }

    /// How far the motion has blended in at `t` (0 in the T-pose, 1 in full motion).
    fn blend(t: f64) -> f64 {
        let x = ((t - TPOSE_SECONDS) / BLEND_SECONDS).clamp(0.0, 1.0);
        x * x * (3.0 - 2.0 * x)
    }

    /// The joint rotation (relative to the parent) of the node with segment name `segment`.
    pub fn joint(&self, segment: &str, t: f64) -> Rot {
        let b = Self::blend(t);
        let tm = (t - TPOSE_SECONDS).max(0.0);
        let e = |yaw: f64, pitch: f64, roll: f64| from_euler_zyx(EulerZyx { yaw: yaw * b, pitch: pitch * b, roll: roll * b });
        let side = if segment.starts_with("left") { -1.0 } else { 1.0 };
        match segment {
            "pelvis" => {
                // The anchor's world rotation: heading turns steadily (through 0/360) plus sway.
                let heading = self.turn_rate * tm;
                from_euler_zyx(EulerZyx { yaw: heading, pitch: wave(3.0, 0.5, 0.0, t) * b, roll: wave(2.0, 1.0, 0.3, t) * b })
            }
            "chest" => e(wave(15.0, 0.5, 0.0, tm), wave(8.0, 0.25, 1.0, tm), wave(5.0, 0.5, 0.5, tm)),
            "right_upper_arm" | "left_upper_arm" => {
                e(side * wave(35.0, 0.5, 0.0, tm), wave(25.0, 0.3, 0.7, tm), side * (-30.0 + wave(45.0, 0.4, 0.2, tm)))
            }
            "right_forearm" | "left_forearm" => e(side * (45.0 + wave(40.0, 0.6, 0.0, tm)), wave(15.0, 0.4, 1.1, tm), 0.0),
            "right_thigh" | "left_thigh" => e(wave(10.0, 0.25, 0.0, tm), side * wave(30.0, 0.5, 0.0, tm), side * wave(8.0, 0.5, 1.6, tm)),
            "right_shank" | "left_shank" => e(0.0, 30.0 - 30.0 * (TAU * 0.5 * tm + side).cos(), 0.0),
            "neck" => e(wave(20.0, 0.2, 0.0, tm), wave(10.0, 0.3, 0.0, tm), 0.0),
            "head" => e(wave(15.0, 0.35, 0.4, tm), wave(12.0, 0.45, 0.0, tm), wave(6.0, 0.3, 0.0, tm)),
            // Another body's segment: a gentle compound motion so everything moves.
            _ => e(wave(20.0, 0.3, 0.0, tm), wave(20.0, 0.4, 0.5, tm), wave(20.0, 0.5, 1.0, tm)),
        }
    }

    /// World orientation (segment → earth) of every node of the body at `t`, in body order.
    pub fn world(&self, t: f64) -> Vec<Rot> {
        let mut out: Vec<Rot> = Vec::with_capacity(self.body.nodes().len());
        for (i, n) in self.body.nodes().iter().enumerate() {
            let rel = self.joint(&n.segment, t);
            let q = match self.body.parent_index(i) {
                Some(p) => out[p] * rel,
                None => rel,
            };
            out.push(q);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocap_body::rotation::angle_deg;

    #[test]
    fn starts_in_the_tpose_then_moves() {
        let m = Motion::new(Body::table1());
        for q in m.world(1.0) {
            assert!(angle_deg(&q) < 1e-9);
        }
        let moving = m.world(8.0);
        assert!(moving.iter().filter(|q| angle_deg(q) > 5.0).count() >= 10);
    }

    #[test]
    fn world_composes_the_tree() {
        let m = Motion::new(Body::table1());
        let b = m.body().clone();
        let w = m.world(9.3);
        let i = b.index_of("N1_1").unwrap();
        let p = b.parent_index(i).unwrap();
        let rel = w[p].inverse() * w[i];
        assert!(rel.angle_to(&m.joint("right_forearm", 9.3)) < 1e-9);
    }
}
