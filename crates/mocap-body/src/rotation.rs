//! Rotation conventions shared by every node. Read this before touching an angle.
//!
//! * **Quaternions** are w-first, unit, and map the *sensor (or segment) frame to the earth frame*:
//!   `v_earth = q ⊗ v_sensor ⊗ q⁻¹`.
//! * **Earth frame** is NWU, as in Madgwick's report: x = magnetic north, y = west, z = up.
//! * **Euler angles** are intrinsic ZYX ("yaw, pitch, roll", aerospace order) of that rotation:
//!   `R = Rz(yaw) · Ry(pitch) · Rx(roll)`, yaw ∈ (−180, 180], pitch ∈ [−90, 90], roll ∈ (−180, 180].
//! * **What an SOU prints** (the Arduino MadgwickAHRS library's `getYaw/getPitch/getRoll`) is the same
//!   ZYX triple in degrees *except that yaw is shifted by +180°* so it spans [0, 360]. Use
//!   [`from_sou_euler`] / [`to_sou_euler`] at that boundary and nowhere else.
//!
//! Relative rotations between a parent and a child segment are `q_rel = q_parent⁻¹ ⊗ q_child`, so that
//! `q_child = q_parent ⊗ q_rel` (forward kinematics composes from the anchor outwards).

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

/// A unit quaternion mapping a local frame to its parent (or earth) frame, w-first.
pub type Rot = UnitQuaternion<f64>;

/// The yaw offset the Arduino library adds to its yaw (degrees).
pub const SOU_YAW_OFFSET_DEG: f64 = 180.0;

/// ZYX Euler angles in degrees: `R = Rz(yaw)·Ry(pitch)·Rx(roll)`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EulerZyx {
    pub yaw: f64,
    pub pitch: f64,
    pub roll: f64,
}

/// Rotation from ZYX Euler angles in degrees.
pub fn from_euler_zyx(e: EulerZyx) -> Rot {
    let (y, p, r) = (e.yaw.to_radians(), e.pitch.to_radians(), e.roll.to_radians());
    // Rz(yaw) * Ry(pitch) * Rx(roll), written out so the convention is visible.
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), y)
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), p)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), r)
}

/// ZYX Euler angles in degrees of a rotation (the inverse of [`from_euler_zyx`]); pitch is clamped at
/// the poles so the result is never NaN.
pub fn to_euler_zyx(q: &Rot) -> EulerZyx {
    let (w, x, y, z) = (q.w, q.i, q.j, q.k);
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let sinp = (2.0 * (w * y - x * z)).clamp(-1.0, 1.0);
    let pitch = sinp.asin();
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    EulerZyx { yaw: yaw.to_degrees(), pitch: pitch.to_degrees(), roll: roll.to_degrees() }
}

/// Rotation from the angles an SOU prints (yaw includes the +180° offset).
pub fn from_sou_euler(yaw_reported: f64, pitch: f64, roll: f64) -> Rot {
    from_euler_zyx(EulerZyx { yaw: yaw_reported - SOU_YAW_OFFSET_DEG, pitch, roll })
}

/// The angles an SOU would print for a rotation: yaw + 180 ∈ [0, 360].
pub fn to_sou_euler(q: &Rot) -> EulerZyx {
    let mut e = to_euler_zyx(q);
    e.yaw += SOU_YAW_OFFSET_DEG;
    e
}

/// The rotation of a node's orientation as a sample carries it (a v1 reading's SOU angles, or a
/// quaternion); `None` for a quaternion that is not finite or is (near) zero.
pub fn from_orientation(o: &mocap_wire::Orientation) -> Option<Rot> {
    match *o {
        mocap_wire::Orientation::SouEuler { yaw, pitch, roll } => Some(from_sou_euler(yaw, pitch, roll)),
        mocap_wire::Orientation::Quat { w, x, y, z } => from_wxyz([w, x, y, z]),
    }
}

/// One row of the thesis's Table 4 (the bridge's safety log, a session's raw.csv; docs/wire.md §5):
/// Unix ms (`t_us / 1000`), SOU, and the two nodes as SOU-convention Euler angles with two decimals
/// (a v1 reading as it was printed; `nan,nan,nan` for a missing sensor, which strict readers drop).
pub fn table4_row(t_us: u64, sou: &str, nodes: &[Option<mocap_wire::Orientation>; 2]) -> String {
    let mut row = String::with_capacity(80);
    push_u64(&mut row, t_us / 1000);
    row.push(',');
    row.push_str(sou);
    for n in nodes {
        let e = match n {
            Some(mocap_wire::Orientation::SouEuler { yaw, pitch, roll }) => Some(EulerZyx { yaw: *yaw, pitch: *pitch, roll: *roll }),
            Some(o) => from_orientation(o).map(|q| to_sou_euler(&q)),
            None => None,
        };
        match e {
            Some(e) => {
                for v in [e.yaw, e.pitch, e.roll] {
                    row.push(',');
                    push_2_decimals(&mut row, v);
                }
            }
            None => row.push_str(",nan,nan,nan"),
        }
    }
    row
}

/// Appends `n` in decimal, as `format!("{n}")` writes it, without the formatting machinery (which
/// was 3 % of the bridge's CPU in the safety log's rows).
pub fn push_u64(out: &mut String, mut n: u64) {
    let mut digits = [0u8; 20];
    let mut i = digits.len();
    loop {
        i -= 1;
        digits[i] = b'0' + (n % 10) as u8;
        n /= 10;
        if n == 0 {
            break;
        }
    }
    for &d in &digits[i..] {
        out.push(d as char);
    }
}

/// Appends `x` exactly as `format!("{x:.2}")` writes it (the bridge's log writes 7,200 of these a
/// second at 12 sensors × 200 Hz; Rust's exact formatter was 4 % of the bridge's CPU).
///
/// `x × 100` rounded to an integer is that formatter's result unless the product lies within
/// 1e-6 of a rounding boundary (the product's own error is < 1e-8 for |x| < 1e6): there, and for
/// large or non-finite values, it defers to the formatter. Negative values that round to zero
/// keep their sign (`-0.00`), as the formatter does.
pub fn push_2_decimals(out: &mut String, x: f64) {
    use std::fmt::Write;
    let y = x.abs() * 100.0;
    let r = y.round();
    if !y.is_finite() || y >= 1e8 || ((y - y.floor()) - 0.5).abs() < 1e-6 {
        let _ = write!(out, "{x:.2}");
        return;
    }
    let r = r as u64;
    if x.is_sign_negative() {
        out.push('-');
    }
    push_u64(out, r / 100);
    out.push('.');
    let c = (r % 100) as u8;
    out.push((b'0' + c / 10) as char);
    out.push((b'0' + c % 10) as char);
}

/// Rotation from a w-first quaternion, normalised; `None` if it is not finite or is (near) zero.
pub fn from_wxyz(q: [f64; 4]) -> Option<Rot> {
    if !q.iter().all(|v| v.is_finite()) {
        return None;
    }
    let raw = Quaternion::new(q[0], q[1], q[2], q[3]);
    if raw.norm() < 1e-9 {
        return None;
    }
    Some(UnitQuaternion::from_quaternion(raw))
}

/// The w-first components of a rotation.
pub fn to_wxyz(q: &Rot) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// `q_parent⁻¹ ⊗ q_child`: the child's rotation expressed in its parent's frame.
pub fn relative(parent: &Rot, child: &Rot) -> Rot {
    parent.inverse() * child
}

/// The angle of a rotation in degrees, in [0, 180].
pub fn angle_deg(q: &Rot) -> f64 {
    q.angle().to_degrees()
}

/// The angle between two rotations in degrees, in [0, 180].
pub fn angle_between_deg(a: &Rot, b: &Rot) -> f64 {
    a.angle_to(b).to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn two_decimals(x: f64) -> String {
        let mut s = String::new();
        push_2_decimals(&mut s, x);
        s
    }

    #[test]
    fn two_decimals_match_the_formatter_at_the_edges() {
        let mut edges = vec![
            0.0,
            -0.0,
            0.001,
            -0.001,
            0.004999,
            -0.005,
            0.005,
            0.125,
            0.375,
            -0.625,
            1.005,
            2.675,
            179.995,
            -179.995,
            359.999,
            999_999.994,
            999_999.996,
            1e6,
            1e7,
            1e300,
            -1e300,
            f64::MIN_POSITIVE,
            -f64::MIN_POSITIVE,
            f64::NAN,
            -f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MAX,
            f64::MIN,
        ];
        // Every exact tie and its neighbours on a grid of representable halves.
        for k in -4000..4000 {
            let x = k as f64 / 8.0 + 0.005;
            edges.extend([x, x.next_up(), x.next_down(), k as f64 / 200.0]);
        }
        for x in edges {
            assert_eq!(two_decimals(x), format!("{x:.2}"), "{x:e}");
        }
    }

    proptest! {
        #[test]
        fn two_decimals_match_the_formatter(x in -1e7f64..1e7, y in -720.0f64..720.0, bits in any::<u64>(), k in -100_000i64..100_000) {
            for v in [x, y, f64::from_bits(bits), k as f64 / 1000.0, k as f64 / 100.0 + 0.005] {
                prop_assert_eq!(two_decimals(v), format!("{v:.2}"), "{:e}", v);
            }
        }

        #[test]
        fn integers_match_the_formatter(n in any::<u64>(), small in 0u64..1000) {
            for v in [n, small, n >> 20, u64::MAX, 0] {
                let mut s = String::from("x");
                push_u64(&mut s, v);
                prop_assert_eq!(s, format!("x{v}"));
            }
        }
    }

    #[test]
    fn yaw_is_a_turn_about_up() {
        let q = from_euler_zyx(EulerZyx { yaw: 90.0, pitch: 0.0, roll: 0.0 });
        // The sensor's x axis (north at rest) now points west (+y in NWU).
        let v = q * Vector3::x();
        assert!((v - Vector3::y()).norm() < 1e-12, "{v}");
    }

    #[test]
    fn pitch_positive_tilts_nose_down() {
        // Ry(+θ) maps x towards −z: positive pitch is nose down in NWU, as the Arduino library reports.
        let q = from_euler_zyx(EulerZyx { yaw: 0.0, pitch: 30.0, roll: 0.0 });
        let v = q * Vector3::x();
        assert!(v.z < -0.49 && v.z > -0.51, "{v}");
    }

    #[test]
    fn order_is_zyx_not_xyz() {
        let e = EulerZyx { yaw: 40.0, pitch: 20.0, roll: 10.0 };
        let q = from_euler_zyx(e);
        let manual = UnitQuaternion::from_euler_angles(e.roll.to_radians(), e.pitch.to_radians(), e.yaw.to_radians()); // nalgebra: roll, then pitch, then yaw about fixed axes == Rz·Ry·Rx
        assert!(q.angle_to(&manual) < 1e-12);
    }

    #[test]
    fn sou_offset_round_trip() {
        let q = from_sou_euler(0.0, 0.0, 0.0);
        // yaw 0 reported = −180° true heading.
        assert!((angle_deg(&q) - 180.0).abs() < 1e-9);
        let e = to_sou_euler(&from_sou_euler(359.5, -10.0, 170.0));
        assert!((e.yaw - 359.5).abs() < 1e-9 && (e.pitch + 10.0).abs() < 1e-9 && (e.roll - 170.0).abs() < 1e-9);
    }

    #[test]
    fn gimbal_pole_is_finite() {
        let e = to_euler_zyx(&from_euler_zyx(EulerZyx { yaw: 10.0, pitch: 90.0, roll: 5.0 }));
        assert!(e.yaw.is_finite() && e.roll.is_finite());
        assert!((e.pitch - 90.0).abs() < 1e-4);
    }

    #[test]
    fn bad_quaternions_are_rejected() {
        assert!(from_wxyz([f64::NAN, 0.0, 0.0, 0.0]).is_none());
        assert!(from_wxyz([0.0; 4]).is_none());
        assert!(from_wxyz([2.0, 0.0, 0.0, 0.0]).is_some());
    }

    proptest! {
        #[test]
        fn euler_round_trip(yaw in -179.9f64..180.0, pitch in -89.0f64..89.0, roll in -179.9f64..180.0) {
            let e = to_euler_zyx(&from_euler_zyx(EulerZyx { yaw, pitch, roll }));
            prop_assert!((e.yaw - yaw).abs() < 1e-7);
            prop_assert!((e.pitch - pitch).abs() < 1e-7);
            prop_assert!((e.roll - roll).abs() < 1e-7);
        }

        #[test]
        fn relative_composes(a in proptest::array::uniform4(-1.0f64..1.0), b in proptest::array::uniform4(-1.0f64..1.0)) {
            prop_assume!(from_wxyz(a).is_some() && from_wxyz(b).is_some());
            let (p, c) = (from_wxyz(a).unwrap(), from_wxyz(b).unwrap());
            let rel = relative(&p, &c);
            prop_assert!((p * rel).angle_to(&c) < 1e-9);
        }
    }
}
