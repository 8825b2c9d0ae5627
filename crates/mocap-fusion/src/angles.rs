//! The Arduino MadgwickAHRS library's Euler angles.

use crate::quat::Quat;
use crate::real::Real;

/// Angles in degrees exactly as the Arduino `MadgwickAHRS` library computes them
/// (`computeAngles()`, then `getRoll()`, `getPitch()`, `getYaw()`), from `q = [q0,q1,q2,q3]`:
///
/// - `roll  = atan2(q0q1 + q2q3, ½ − q1² − q2²)`            in (−180, 180]
/// - `pitch = asin(−2(q1q3 − q0q2))` (argument clamped to [−1, 1]) in [−90, 90]
/// - `yaw   = atan2(q1q2 + q0q3, ½ − q2² − q3²) + 180`      in [0, 360] (`getYaw()`)
///
/// Radians → degrees uses the library's factor `57.29578`. These are ZYX (yaw–pitch–roll) angles
/// of the sensor → NWU rotation, `R = Rz(yaw−180°)·Ry(pitch)·Rx(roll)` (see
/// [`Quat::from_euler_zyx`]). Note the sign of `pitch`: the formula as written gives the ZYX
/// pitch, i.e. positive when the sensor's x axis points *down*.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArduinoAngles<T> {
    /// Degrees.
    pub roll: T,
    /// Degrees.
    pub pitch: T,
    /// Degrees, `getYaw()`: the ZYX yaw + 180, so it spans [0, 360].
    pub yaw: T,
}

impl<T: Real> ArduinoAngles<T> {
    pub fn from_quat(q: Quat<T>) -> Self {
        let (q0, q1, q2, q3) = (q.w, q.x, q.y, q.z);
        let roll = (q0 * q1 + q2 * q3).atan2(T::HALF - q1 * q1 - q2 * q2);
        let s = (-T::TWO * (q1 * q3 - q0 * q2)).clamp_to(-T::ONE, T::ONE);
        let pitch = s.asin();
        let yaw = (q1 * q2 + q0 * q3).atan2(T::HALF - q2 * q2 - q3 * q3);
        let k = T::RAD_TO_DEG_ARDUINO;
        ArduinoAngles { roll: roll * k, pitch: pitch * k, yaw: yaw * k + T::from_f64(180.0) }
    }

    /// The ZYX yaw without the library's +180°, in (−180, 180].
    pub fn yaw_signed(&self) -> T {
        self.yaw - T::from_f64(180.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_euler_definition() {
        for (r, p, y) in [(10.0f64, 20.0f64, 30.0f64), (-170.0, 80.0, -100.0), (45.0, -30.0, 179.0)] {
            let q = Quat::from_euler_zyx(r.to_radians(), p.to_radians(), y.to_radians());
            let a = ArduinoAngles::from_quat(q);
            assert!((a.roll - r).abs() < 1e-4, "{a:?}");
            assert!((a.pitch - p).abs() < 1e-4, "{a:?}");
            assert!((a.yaw - (y + 180.0)).abs() < 1e-4, "{a:?}");
        }
    }

    #[test]
    fn identity_and_ranges() {
        let a = ArduinoAngles::from_quat(Quat::<f32>::identity());
        assert_eq!(a.roll, 0.0);
        assert_eq!(a.pitch, 0.0);
        assert_eq!(a.yaw, 180.0);
        // A quaternion with |2(q1q3 − q0q2)| slightly > 1 (not normalised): no NaN.
        // (−90° about y: the x axis points up, ZYX pitch −90°.)
        let q = Quat::new(0.7072f32, 0.0, -0.7072, 0.0);
        let a = ArduinoAngles::from_quat(q);
        assert!(a.pitch.is_finite() && (a.pitch + 90.0).abs() < 1e-3, "{a:?}");
        let a = ArduinoAngles::from_quat(-q.conj());
        assert!(a.pitch.is_finite() && (a.pitch - 90.0).abs() < 1e-3, "{a:?}");
        // A positive rotation about z increases yaw (z up in NWU).
        let q = Quat::from_axis_angle([0.0f64, 0.0, 1.0], 0.5);
        assert!((ArduinoAngles::from_quat(q).yaw_signed() - 0.5f64.to_degrees()).abs() < 1e-4);
    }
}
