//! Orientation from a single accelerometer (+ magnetometer) sample.

use crate::quat::{cross, normalize3, Quat, Vec3};
use crate::real::Real;

/// Sensor → NWU orientation from one accelerometer and one magnetometer sample (any units).
///
/// Earth axes in sensor coordinates: up `z = acc/|acc|` (a resting accelerometer measures the
/// reaction to gravity, +z up), west `y = (z × mag)/|z × mag|`, north `x = y × z`; the
/// sensor → earth rotation matrix has these as its **rows**. Exact for every orientation given
/// noise-free data. `None` if either vector is unusable or they are parallel.
pub fn from_acc_mag<T: Real>(acc: Vec3<T>, mag: Vec3<T>) -> Option<Quat<T>> {
    let z = normalize3(acc)?;
    let y = normalize3(cross(z, mag))?;
    let x = cross(y, z);
    Some(Quat::from_rotation_matrix([x, y, z]))
}

/// The BROAD authors' construction (`quatFromAccMag` in their `broad_utils.py`), reproduced
/// operation for operation because their published figures start from it:
/// `z = acc`, `x = (z × (−mag)) × z`, `y = z × x`, each normalised; `q0` = the quaternion of the
/// matrix whose **columns** are `x, y, z`, by their per-component `sqrt` + `copysign` formula.
///
/// Caution: this equals the sensor → NWU orientation only when the sensor is level with its x
/// axis pointing east or west (which is how every BROAD trial starts, so there it is within a
/// few degrees). In general it returns `±q* ⊗ [0,0,0,1]` where `q` is the true sensor → NWU
/// orientation (verified by a unit test): use [`from_acc_mag`] for anything but reproducing
/// BROAD figures. `None` if either vector is unusable or they are parallel.
pub fn from_acc_mag_broad<T: Real>(acc: Vec3<T>, mag: Vec3<T>) -> Option<Quat<T>> {
    let z = acc;
    let neg_mag = [-mag[0], -mag[1], -mag[2]];
    let x = cross(cross(z, neg_mag), z);
    let y = cross(z, x);
    let (x, y, z) = (normalize3(x)?, normalize3(y)?, normalize3(z)?);
    // R[row][col] with columns x, y, z.
    let r = [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]];
    let quarter = T::from_f64(0.25);
    let sq = |v: T| -> T {
        let v = v * quarter;
        if v > T::ZERO {
            v.sqrt()
        } else {
            T::ZERO
        }
    };
    let copysign = |mag: T, sign: T| if sign < T::ZERO { -mag } else { mag };
    let w = sq(T::ONE + r[0][0] + r[1][1] + r[2][2]);
    let qx = copysign(sq(T::ONE + r[0][0] - r[1][1] - r[2][2]), r[2][1] - r[1][2]);
    let qy = copysign(sq(T::ONE - r[0][0] + r[1][1] - r[2][2]), r[0][2] - r[2][0]);
    let qz = copysign(sq(T::ONE - r[0][0] - r[1][1] + r[2][2]), r[1][0] - r[0][1]);
    let q = Quat::new(w, qx, qy, qz);
    if q.is_finite() {
        Some(q)
    } else {
        None
    }
}

/// Sensor → NWU orientation from an accelerometer sample alone: roll and pitch from gravity,
/// heading chosen so that the ZYX yaw (see [`crate::ArduinoAngles`]) is 0 (the sensor's x axis,
/// projected on the horizontal plane, points north; if x is vertical, y is used instead).
/// `None` if the vector is unusable.
pub fn from_acc<T: Real>(acc: Vec3<T>) -> Option<Quat<T>> {
    let _ = normalize3(acc)?;
    from_acc_mag(acc, [T::ONE, T::ZERO, T::ZERO]).or_else(|| {
        // x axis vertical: let the sensor's y axis point west (yaw undefined at ±90° pitch).
        let z = normalize3(acc)?;
        let y = normalize3([T::ZERO - z[1] * z[0], T::ONE - z[1] * z[1], T::ZERO - z[1] * z[2]])?;
        let x = cross(y, z);
        Some(Quat::from_rotation_matrix([x, y, z]))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::angles::ArduinoAngles;

    fn random_quats(n: usize) -> impl Iterator<Item = Quat<f64>> {
        let mut s = 0x1234_5678_9abc_def0u64;
        (0..n).map(move |_| {
            let mut c = [0.0; 4];
            for v in c.iter_mut() {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                *v = ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0;
            }
            Quat::from(c).normalized().unwrap()
        })
    }

    const G: [f64; 3] = [0.0, 0.0, 9.81];
    const B: [f64; 3] = [25.0, 0.0, -43.3];

    #[test]
    fn acc_mag_recovers_any_orientation() {
        for q in random_quats(200) {
            let est = from_acc_mag(q.rotate_inverse(G), q.rotate_inverse(B)).unwrap();
            assert!(est.angle_to(q) < 1e-9, "{q:?} -> {est:?}");
        }
    }

    #[test]
    fn broad_construction_is_conjugate_times_z180() {
        let k = Quat::new(0.0, 0.0, 0.0, 1.0);
        for q in random_quats(200) {
            let est = from_acc_mag_broad(q.rotate_inverse(G), q.rotate_inverse(B)).unwrap();
            assert!(est.angle_to(q.conj() * k) < 1e-6, "{q:?} -> {est:?}");
        }
        // ... and it is right for a level sensor whose x axis points east (how BROAD starts).
        let q = Quat::from_axis_angle([0.0, 0.0, 1.0], -core::f64::consts::FRAC_PI_2);
        let est = from_acc_mag_broad(q.rotate_inverse(G), q.rotate_inverse(B)).unwrap();
        assert!(est.angle_to(q) < 1e-7);
    }

    #[test]
    fn acc_only_gives_roll_pitch_and_zero_yaw() {
        for (roll, pitch) in [(0.3f64, -0.4f64), (-2.5, 0.2), (1.0, 1.2), (0.0, 0.0)] {
            let q = Quat::from_euler_zyx(roll, pitch, 1.1);
            let est = from_acc(q.rotate_inverse(G)).unwrap();
            let a = ArduinoAngles::from_quat(est);
            assert!((a.roll - roll.to_degrees()).abs() < 1e-3, "{a:?}");
            assert!((a.pitch - pitch.to_degrees()).abs() < 1e-3, "{a:?}");
            assert!(a.yaw_signed().abs() < 1e-3, "{a:?}");
        }
        // x axis vertical
        let q = Quat::from_euler_zyx(0.0, core::f64::consts::FRAC_PI_2, 0.0);
        let est = from_acc(q.rotate_inverse(G)).unwrap();
        let up = est.rotate([1.0, 0.0, 0.0]);
        assert!((up[2] + 1.0).abs() < 1e-9, "{up:?}");
    }

    #[test]
    fn unusable_inputs() {
        assert!(from_acc_mag([0.0, 0.0, 0.0], B).is_none());
        assert!(from_acc_mag(G, [0.0, 0.0, 0.0]).is_none());
        assert!(from_acc_mag(G, [0.0, 0.0, -40.0]).is_none()); // parallel
        assert!(from_acc_mag([f64::NAN, 0.0, 1.0], B).is_none());
        assert!(from_acc_mag_broad([0.0, 0.0, 0.0], B).is_none());
        assert!(from_acc_mag_broad(G, [f64::NAN, 0.0, 1.0]).is_none());
        assert!(from_acc::<f32>([0.0, 0.0, 0.0]).is_none());
    }
}
