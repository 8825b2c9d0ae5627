//! Interpolation of rotation and angle series at other time stamps (used by the relative stage, to
//! read a parent at its child's stamps, and by resampling).

use mocap_body::Rot;
use nalgebra::{Quaternion, UnitQuaternion};

/// Spherical linear interpolation from `a` (s = 0) to `b` (s = 1) along the shorter arc.
pub fn slerp(a: &Rot, b: &Rot, s: f64) -> Rot {
    let (qa, mut qb) = (a.quaternion(), *b.quaternion());
    let mut d = qa.coords.dot(&qb.coords);
    if d < 0.0 {
        qb = -qb;
        d = -d;
    }
    let coords = if d > 0.9999 {
        // Nearly equal: the linear blend, renormalised, is SLERP to well below 1e-9 rad.
        qa.coords * (1.0 - s) + qb.coords * s
    } else {
        let th = d.min(1.0).acos();
        let st = th.sin();
        qa.coords * (((1.0 - s) * th).sin() / st) + qb.coords * ((s * th).sin() / st)
    };
    UnitQuaternion::from_quaternion(Quaternion::from(coords))
}

/// The series `(xs, ys)` (sorted `xs`) linearly interpolated at `x`, extrapolated from the end
/// segments (scipy's `interp1d(fill_value="extrapolate")`); one point: its value, none: 0.
pub fn lerp_extrapolated(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    if xs.len() < 2 {
        return ys.first().copied().unwrap_or(0.0);
    }
    // The segment whose upper end is the first xs ≥ x, clipped to the ends.
    let hi = xs.partition_point(|&v| v < x).clamp(1, xs.len() - 1);
    let lo = hi - 1;
    let slope = (ys[hi] - ys[lo]) / (xs[hi] - xs[lo]);
    slope * (x - xs[lo]) + ys[lo]
}

/// For each time in `at` (sorted), the index `j` and weight `s` such that the value there is
/// `v[j]·(1−s) + v[j+1]·s`; before the first / after the last stamp the end value is held (`s` = 0).
/// `t` must be sorted and non-empty.
fn brackets<'a>(t: &'a [f64], at: &'a [f64]) -> impl Iterator<Item = (usize, f64)> + 'a {
    let mut j = 0usize;
    at.iter().map(move |&x| {
        while j + 1 < t.len() && t[j + 1] <= x {
            j += 1;
        }
        if j + 1 >= t.len() || x <= t[j] {
            (j, 0.0)
        } else {
            (j, (x - t[j]) / (t[j + 1] - t[j]))
        }
    })
}

/// The rotation series `(t, q)` SLERP-interpolated at the sorted times `at`, ends held.
pub fn slerp_at(t: &[f64], q: &[Rot], at: &[f64]) -> Vec<Rot> {
    slerp_iter(t, q, at).collect()
}

/// [`slerp_at`] one value at a time, without building the series (empty if `t` is).
pub fn slerp_iter<'a>(t: &'a [f64], q: &'a [Rot], at: &'a [f64]) -> impl Iterator<Item = Rot> + 'a {
    let at = if t.is_empty() { &[][..] } else { at };
    brackets(t, at).map(|(j, s)| if s == 0.0 { q[j] } else { slerp(&q[j], &q[j + 1], s) })
}

/// The angle series `(t, e)` linearly interpolated per component at the sorted times `at`, ends held.
/// Unwrap `e` first, or an interpolation may go the long way round.
pub fn lerp_at(t: &[f64], e: &[[f64; 3]], at: &[f64]) -> Vec<[f64; 3]> {
    if t.is_empty() {
        return Vec::new();
    }
    brackets(t, at)
        .map(|(j, s)| {
            if s == 0.0 {
                e[j]
            } else {
                let (a, b) = (e[j], e[j + 1]);
                [a[0] + (b[0] - a[0]) * s, a[1] + (b[1] - a[1]) * s, a[2] + (b[2] - a[2]) * s]
            }
        })
        .collect()
}

/// The latest value at or before each time of `at` (the thesis's Listing 1 "last value"); before the
/// first stamp, the first value.
pub fn latest_at<T: Copy>(t: &[f64], v: &[T], at: &[f64]) -> Vec<T> {
    if t.is_empty() {
        return Vec::new();
    }
    brackets(t, at).map(|(j, _)| v[j]).collect()
}

/// A uniform clock at `rate_hz`: the multiples of 1000/rate ms inside [start, end].
pub fn uniform_clock(start_ms: f64, end_ms: f64, rate_hz: f64) -> Vec<f64> {
    let dt = 1000.0 / rate_hz;
    let k0 = (start_ms / dt - 1e-9).ceil().max(0.0) as u64;
    let k1 = (end_ms / dt + 1e-9).floor();
    if k1 < k0 as f64 {
        return Vec::new();
    }
    (k0..=k1 as u64).map(|k| k as f64 * dt).collect()
}

/// Makes consecutive angles (degrees) of one component never jump by more than 180°, by adding
/// multiples of 360 (the discontinuity filter of thesis 6.8, per axis). Works one sample at a time.
#[derive(Debug, Clone, Default)]
pub struct Unwrapper {
    prev: Option<[f64; 3]>,
}

impl Unwrapper {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn push(&mut self, e: [f64; 3]) -> [f64; 3] {
        let out = match self.prev {
            None => e,
            Some(p) => {
                let mut o = e;
                for k in 0..3 {
                    let d = o[k] - p[k];
                    if d.abs() > 180.0 {
                        o[k] -= 360.0 * (d / 360.0).round();
                    }
                }
                o
            }
        };
        self.prev = Some(out);
        out
    }
}

/// Unwraps a whole series in place.
pub fn unwrap_series(e: &mut [[f64; 3]]) {
    let mut u = Unwrapper::new();
    e.iter_mut().for_each(|v| *v = u.push(*v));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lerp_extrapolated_extends_the_end_segments_like_scipy() {
        let xs = [0.0, 1.0, 3.0];
        let ys = [0.0, 2.0, 4.0];
        assert_eq!(lerp_extrapolated(&xs, &ys, -1.0), -2.0);
        assert_eq!(lerp_extrapolated(&xs, &ys, 2.0), 3.0);
        assert_eq!(lerp_extrapolated(&xs, &ys, 4.0), 5.0);
    }
    use mocap_body::rotation::{from_euler_zyx, EulerZyx};

    #[test]
    fn slerp_midpoint_and_short_arc() {
        let a = from_euler_zyx(EulerZyx { yaw: 0.0, pitch: 0.0, roll: 0.0 });
        let b = from_euler_zyx(EulerZyx { yaw: 90.0, pitch: 0.0, roll: 0.0 });
        let m = slerp(&a, &b, 0.5);
        assert!((mocap_body::rotation::to_euler_zyx(&m).yaw - 45.0).abs() < 1e-9);
        // The same rotation with the other sign still interpolates the short way.
        let nb = Rot::new_unchecked(-*b.quaternion());
        assert!(slerp(&a, &nb, 0.5).angle_to(&m) < 1e-9);
    }

    #[test]
    fn brackets_hold_ends() {
        let t = [10.0, 20.0, 30.0];
        let e = [[0.0; 3], [10.0; 3], [20.0; 3]];
        let v = lerp_at(&t, &e, &[0.0, 10.0, 15.0, 30.0, 99.0]);
        assert_eq!(v.iter().map(|x| x[0]).collect::<Vec<_>>(), vec![0.0, 0.0, 5.0, 20.0, 20.0]);
        assert_eq!(latest_at(&t, &[1, 2, 3], &[5.0, 10.0, 19.9, 20.0, 50.0]), vec![1, 1, 1, 2, 3]);
    }

    #[test]
    fn clock_and_unwrap() {
        assert_eq!(uniform_clock(5.0, 40.0, 100.0), vec![10.0, 20.0, 30.0, 40.0]);
        let mut e = vec![[170.0, 0.0, -179.0], [-175.0, 0.0, 179.0], [-170.0, 0.0, 170.0]];
        unwrap_series(&mut e);
        assert_eq!(e, vec![[170.0, 0.0, -179.0], [185.0, 0.0, -181.0], [190.0, 0.0, -190.0]]);
    }
}
