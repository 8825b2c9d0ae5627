//! Orientation error metrics as defined by the BROAD benchmark (Laidig et al. 2021) (std).
//!
//! With both orientations sensor → earth in the same earth frame, the error quaternion in the
//! earth frame is `e = q_est ⊗ q_ref*` (both normalised first, `e` normalised after), and
//! - total error       `2·acos(|e_w|)`,
//! - heading error     `2·atan(|e_z / e_w|)`,
//! - inclination error `2·acos(√(e_w² + e_z²))`,
//!
//! each RMS over the selected samples, samples whose error is NaN (e.g. the reference lost
//! tracking) ignored.

use crate::quat::Quat;

/// RMS errors in degrees.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrientationRmse {
    pub total_deg: f64,
    pub heading_deg: f64,
    pub inclination_deg: f64,
    /// Samples that entered the mean (selected and not NaN).
    pub samples: usize,
}

/// Per-sample errors in radians: (total, heading, inclination). NaN if either input is NaN.
pub fn errors(est: [f64; 4], reference: [f64; 4]) -> (f64, f64, f64) {
    let n = |q: [f64; 4]| {
        let q = Quat::from(q);
        q.scale(1.0 / q.norm())
    };
    let e = n(est) * n(reference).conj();
    let e = e.scale(1.0 / e.norm());
    let total = 2.0 * e.w.abs().clamp(0.0, 1.0).acos();
    let heading = 2.0 * (e.z / e.w).abs().atan();
    let incl = 2.0 * (e.w * e.w + e.z * e.z).sqrt().clamp(0.0, 1.0).acos();
    (total, heading, incl)
}

/// RMS of [`errors`] over the samples with `mask[i]` (all samples if `mask` is `None`).
/// Panics if the slices differ in length.
pub fn rmse_deg(est: &[[f64; 4]], reference: &[[f64; 4]], mask: Option<&[bool]>) -> OrientationRmse {
    assert_eq!(est.len(), reference.len(), "estimate and reference lengths differ");
    if let Some(m) = mask {
        assert_eq!(m.len(), est.len(), "mask length differs");
    }
    let (mut st, mut sh, mut si, mut n) = (0.0, 0.0, 0.0, 0usize);
    for i in 0..est.len() {
        if let Some(m) = mask {
            if !m[i] {
                continue;
            }
        }
        let (t, h, inc) = errors(est[i], reference[i]);
        if t.is_nan() || h.is_nan() || inc.is_nan() {
            continue;
        }
        st += t * t;
        sh += h * h;
        si += inc * inc;
        n += 1;
    }
    let f = |s: f64| {
        if n == 0 {
            f64::NAN
        } else {
            (s / n as f64).sqrt().to_degrees()
        }
    };
    OrientationRmse { total_deg: f(st), heading_deg: f(sh), inclination_deg: f(si), samples: n }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heading_and_inclination_split() {
        let r = Quat::from_euler_zyx(0.1, 0.2, 0.3);
        // pure heading error of 5°
        let e = Quat::from_axis_angle([0.0, 0.0, 1.0], 5f64.to_radians());
        let (t, h, i) = errors((e * r).to_array(), r.to_array());
        assert!((t.to_degrees() - 5.0).abs() < 1e-9 && (h.to_degrees() - 5.0).abs() < 1e-9 && i.abs() < 1e-7);
        // pure inclination error of 3° about an earth-horizontal axis
        let e = Quat::from_axis_angle([1.0, 1.0, 0.0], 3f64.to_radians());
        let (t, h, i) = errors((e * r).to_array(), (-r).to_array());
        assert!((t.to_degrees() - 3.0).abs() < 1e-9 && h.abs() < 1e-9 && (i.to_degrees() - 3.0).abs() < 1e-9);
        // RMSE, mask and NaN handling
        let est = [(e * r).to_array(), r.to_array(), r.to_array()];
        let refq = [r.to_array(), [f64::NAN; 4], r.to_array()];
        let m = rmse_deg(&est, &refq, None);
        assert_eq!(m.samples, 2);
        assert!((m.total_deg - (4.5f64).sqrt()).abs() < 1e-9);
        let m = rmse_deg(&est, &refq, Some(&[false, true, true]));
        assert_eq!(m.samples, 1);
        assert!(m.total_deg.abs() < 1e-6);
    }
}
