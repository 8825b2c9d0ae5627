//! A minimal w-first unit quaternion and 3-vector helpers.
//!
//! Convention (the whole crate): Hamilton product, `q` maps sensor-frame vectors to earth-frame
//! vectors: `v_earth = q ⊗ [0, v_sensor] ⊗ q*`.

use crate::real::Real;

/// A 3-vector.
pub type Vec3<T> = [T; 3];

/// Quaternion `w + x i + y j + z k`, w first.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Quat<T> {
    pub w: T,
    pub x: T,
    pub y: T,
    pub z: T,
}

impl<T: Real> From<[T; 4]> for Quat<T> {
    fn from(a: [T; 4]) -> Self {
        Quat::new(a[0], a[1], a[2], a[3])
    }
}

impl<T: Real> From<Quat<T>> for [T; 4] {
    fn from(q: Quat<T>) -> Self {
        q.to_array()
    }
}

/// Hamilton product `a ⊗ b`.
impl<T: Real> core::ops::Mul for Quat<T> {
    type Output = Self;
    fn mul(self, b: Self) -> Self {
        let a = self;
        Quat::new(
            a.w * b.w - a.x * b.x - a.y * b.y - a.z * b.z,
            a.w * b.x + a.x * b.w + a.y * b.z - a.z * b.y,
            a.w * b.y - a.x * b.z + a.y * b.w + a.z * b.x,
            a.w * b.z + a.x * b.y - a.y * b.x + a.z * b.w,
        )
    }
}

/// All four components negated (the same rotation).
impl<T: Real> core::ops::Neg for Quat<T> {
    type Output = Self;
    fn neg(self) -> Self {
        Quat::new(-self.w, -self.x, -self.y, -self.z)
    }
}

impl<T: Real> Quat<T> {
    pub const fn new(w: T, x: T, y: T, z: T) -> Self {
        Quat { w, x, y, z }
    }

    pub fn identity() -> Self {
        Quat::new(T::ONE, T::ZERO, T::ZERO, T::ZERO)
    }

    /// `[w, x, y, z]`.
    pub fn to_array(self) -> [T; 4] {
        [self.w, self.x, self.y, self.z]
    }

    /// Converts the scalar type (e.g. `Quat<f32>` → `Quat<f64>`).
    pub fn cast<U: Real>(self) -> Quat<U> {
        Quat::new(U::from_f64(self.w.to_f64()), U::from_f64(self.x.to_f64()), U::from_f64(self.y.to_f64()), U::from_f64(self.z.to_f64()))
    }

    /// Rotation by `angle` radians about `axis` (need not be unit length; a zero axis gives identity).
    pub fn from_axis_angle(axis: Vec3<T>, angle: T) -> Self {
        let n = norm3(axis);
        if !(n > T::ZERO) || !n.is_finite() {
            return Self::identity();
        }
        let h = angle * T::HALF;
        let s = h.sin() / n;
        Quat::new(h.cos(), axis[0] * s, axis[1] * s, axis[2] * s)
    }

    /// `R = Rz(yaw)·Ry(pitch)·Rx(roll)` (radians): the inverse of [`crate::ArduinoAngles`]'s
    /// roll/pitch/yaw (before the library's `+180°` on yaw).
    pub fn from_euler_zyx(roll: T, pitch: T, yaw: T) -> Self {
        let (sr, cr) = ((roll * T::HALF).sin(), (roll * T::HALF).cos());
        let (sp, cp) = ((pitch * T::HALF).sin(), (pitch * T::HALF).cos());
        let (sy, cy) = ((yaw * T::HALF).sin(), (yaw * T::HALF).cos());
        Quat::new(cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)
    }

    pub fn conj(self) -> Self {
        Quat::new(self.w, -self.x, -self.y, -self.z)
    }

    pub fn dot(self, r: Self) -> T {
        self.w * r.w + self.x * r.x + self.y * r.y + self.z * r.z
    }

    pub fn norm(self) -> T {
        self.dot(self).sqrt()
    }

    pub fn scale(self, s: T) -> Self {
        Quat::new(self.w * s, self.x * s, self.y * s, self.z * s)
    }

    /// All four components finite.
    pub fn is_finite(self) -> bool {
        self.w.is_finite() && self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }

    /// Unit quaternion, or `None` if the norm is zero or not finite.
    pub fn normalized(self) -> Option<Self> {
        let n2 = self.dot(self);
        if !(n2 > T::ZERO) || !n2.is_finite() {
            return None;
        }
        let r = T::ONE / n2.sqrt();
        let q = self.scale(r);
        if q.is_finite() {
            Some(q)
        } else {
            None
        }
    }

    /// Rotates a sensor-frame vector into the earth frame: `q ⊗ v ⊗ q*`.
    pub fn rotate(self, v: Vec3<T>) -> Vec3<T> {
        let p = self * Quat::new(T::ZERO, v[0], v[1], v[2]) * self.conj();
        [p.x, p.y, p.z]
    }

    /// Rotates an earth-frame vector into the sensor frame: `q* ⊗ v ⊗ q`.
    pub fn rotate_inverse(self, v: Vec3<T>) -> Vec3<T> {
        self.conj().rotate(v)
    }

    /// Rotation angle (radians, in `[0, π]`) between two orientations, sign-insensitive.
    pub fn angle_to(self, r: Self) -> T {
        // 2·atan2(|vec(d)|, |w(d)|) with d = self* ⊗ r: accurate for small angles too.
        let d = self.conj() * r;
        let v = (d.x * d.x + d.y * d.y + d.z * d.z).sqrt();
        T::TWO * v.atan2(d.w.abs())
    }

    /// The same rotation with `w ≥ 0`.
    pub fn canonical(self) -> Self {
        if self.w < T::ZERO {
            -self
        } else {
            self
        }
    }

    /// Earth frame NWU → ENU: `q_ENU = [√½, 0, 0, √½] ⊗ q_NWU` (a +90° turn about z).
    pub fn nwu_to_enu(self) -> Self {
        let h = T::from_f64(core::f64::consts::FRAC_1_SQRT_2);
        Quat::new(h, T::ZERO, T::ZERO, h) * self
    }

    /// Earth frame ENU → NWU: `q_NWU = [√½, 0, 0, −√½] ⊗ q_ENU`.
    pub fn enu_to_nwu(self) -> Self {
        let h = T::from_f64(core::f64::consts::FRAC_1_SQRT_2);
        Quat::new(h, T::ZERO, T::ZERO, -h) * self
    }

    /// The quaternion of a rotation matrix `m` (row-major, `m[row][col]`, proper orthonormal),
    /// Shepperd's method (numerically robust for every rotation). Result has `w ≥ 0`.
    pub fn from_rotation_matrix(m: [[T; 3]; 3]) -> Self {
        let tr = m[0][0] + m[1][1] + m[2][2];
        let q = if tr > T::ZERO {
            let s = (tr + T::ONE).sqrt() * T::TWO; // 4w
            Quat::new(s / T::FOUR, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s)
        } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
            let s = (T::ONE + m[0][0] - m[1][1] - m[2][2]).sqrt() * T::TWO; // 4x
            Quat::new((m[2][1] - m[1][2]) / s, s / T::FOUR, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s)
        } else if m[1][1] > m[2][2] {
            let s = (T::ONE + m[1][1] - m[0][0] - m[2][2]).sqrt() * T::TWO; // 4y
            Quat::new((m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, s / T::FOUR, (m[1][2] + m[2][1]) / s)
        } else {
            let s = (T::ONE + m[2][2] - m[0][0] - m[1][1]).sqrt() * T::TWO; // 4z
            Quat::new((m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, s / T::FOUR)
        };
        q.normalized().unwrap_or_else(Self::identity).canonical()
    }

    /// The rotation matrix (row-major) of this unit quaternion: `v_earth = R · v_sensor`.
    pub fn to_rotation_matrix(self) -> [[T; 3]; 3] {
        let Quat { w, x, y, z } = self;
        let (one, two) = (T::ONE, T::TWO);
        [
            [one - two * (y * y + z * z), two * (x * y - w * z), two * (x * z + w * y)],
            [two * (x * y + w * z), one - two * (x * x + z * z), two * (y * z - w * x)],
            [two * (x * z - w * y), two * (y * z + w * x), one - two * (x * x + y * y)],
        ]
    }
}

pub(crate) fn dot3<T: Real>(a: Vec3<T>, b: Vec3<T>) -> T {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub(crate) fn norm3<T: Real>(a: Vec3<T>) -> T {
    dot3(a, a).sqrt()
}

pub(crate) fn cross<T: Real>(a: Vec3<T>, b: Vec3<T>) -> Vec3<T> {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// `a / |a|`, or `None` for a zero, overflowing or non-finite vector.
pub(crate) fn normalize3<T: Real>(a: Vec3<T>) -> Option<Vec3<T>> {
    if !(a[0].is_finite() && a[1].is_finite() && a[2].is_finite()) {
        return None;
    }
    let n2 = dot3(a, a);
    if !(n2 > T::ZERO) || !n2.is_finite() {
        return None;
    }
    let r = T::ONE / n2.sqrt();
    let v = [a[0] * r, a[1] * r, a[2] * r];
    if v[0].is_finite() && v[1].is_finite() && v[2].is_finite() {
        Some(v)
    } else {
        None
    }
}

/// A vector the filter can use: all components finite and a squared norm that is finite and > 0.
#[inline]
pub(crate) fn usable3<T: Real>(a: Vec3<T>) -> bool {
    if !(a[0].is_finite() && a[1].is_finite() && a[2].is_finite()) {
        return false;
    }
    let n2 = a[0] * a[0] + a[1] * a[1] + a[2] * a[2];
    n2 > T::ZERO && n2.is_finite()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_matrix_roundtrip_all_branches() {
        // Angles chosen to hit each Shepperd branch (trace > 0, and each diagonal maximum).
        let cases: [([f64; 3], f64); 5] = [
            ([0.3, -0.2, 0.9], 0.4),
            ([1.0, 0.1, 0.0], 3.0),
            ([0.1, 1.0, 0.2], 3.1),
            ([0.0, 0.2, 1.0], 2.9),
            ([1.0, 1.0, 1.0], core::f64::consts::PI),
        ];
        for (axis, angle) in cases {
            let q = Quat::from_axis_angle(axis, angle);
            let r = Quat::from_rotation_matrix(q.to_rotation_matrix());
            assert!(q.angle_to(r) < 1e-12, "{q:?} vs {r:?}");
            // matrix and quaternion rotate alike
            let v = [0.3, -1.2, 2.0];
            let m = q.to_rotation_matrix();
            let mv = [dot3(m[0], v), dot3(m[1], v), dot3(m[2], v)];
            let qv = q.rotate(v);
            for i in 0..3 {
                assert!((mv[i] - qv[i]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn enu_nwu_conversions() {
        // A sensor whose x axis points east: in NWU that is a −90° yaw, in ENU the identity.
        let q_nwu = Quat::from_axis_angle([0.0, 0.0, 1.0], -core::f64::consts::FRAC_PI_2);
        let q_enu = q_nwu.nwu_to_enu();
        assert!(q_enu.angle_to(Quat::identity()) < 1e-12);
        assert!(q_enu.enu_to_nwu().angle_to(q_nwu) < 1e-12);
        // x_sensor in NWU is [0,-1,0] (east)
        let e = q_nwu.rotate([1.0, 0.0, 0.0]);
        assert!((e[1] + 1.0).abs() < 1e-12 && e[0].abs() < 1e-12);
    }

    #[test]
    fn euler_zyx_matches_matrix_definition() {
        let (r, p, y) = (0.3_f64, -0.5_f64, 2.0_f64);
        let q = Quat::from_euler_zyx(r, p, y);
        let rz = Quat::from_axis_angle([0.0, 0.0, 1.0], y);
        let ry = Quat::from_axis_angle([0.0, 1.0, 0.0], p);
        let rx = Quat::from_axis_angle([1.0, 0.0, 0.0], r);
        assert!(q.angle_to(rz * ry * rx) < 1e-12);
    }

    #[test]
    fn normalized_rejects_bad() {
        assert!(Quat::new(0.0f32, 0.0, 0.0, 0.0).normalized().is_none());
        assert!(Quat::new(f32::NAN, 0.0, 0.0, 1.0).normalized().is_none());
        assert!(Quat::new(f32::MAX, f32::MAX, 0.0, 0.0).normalized().is_none());
        assert!(!usable3([0.0f32, 0.0, 0.0]));
        assert!(!usable3([1e30f32, 0.0, 0.0]));
        assert!(usable3([1e-3f32, 0.0, 0.0]));
    }
}
