//! Smoothing (thesis 6.5, 6.6, 7.4.4) of one node's rotation series.
//!
//! * [`gaussian_filter1d`] is `scipy.ndimage.gaussian_filter1d(x, sigma, mode='reflect', truncate=4.0)`;
//!   the thesis's Cartesian smoothing applies it to cos and sin of each Euler angle, then `atan2`.
//! * [`fft_filter`] is the thesis's frequency-domain filter on one series.
//! * `quat-gaussian` filters hemisphere-aligned quaternion components and renormalises.
//! * [`OneEuroRot`] is the causal 1€ filter on rotations, one sample at a time.
//!
//! Sigmas are in **samples** (as in scipy): at ~26 Hz one sample is ~38 ms.

use std::str::FromStr;

use mocap_body::Rot;
use nalgebra::{Quaternion, UnitQuaternion};
use realfft::num_complex::Complex;
use realfft::RealFftPlanner;

use crate::interp::slerp;

/// A smoothing stage, as given to `--smooth`.
#[derive(Debug, Clone, PartialEq)]
pub enum SmoothSpec {
    None,
    /// Per ZYX Euler axis sigma (samples): `x` for roll (about x), `y` for pitch, `z` for yaw.
    Gaussian {
        x: f64,
        y: f64,
        z: f64,
    },
    Fft {
        threshold: f64,
        keep: f64,
    },
    QuatGaussian {
        sigma: f64,
    },
    OneEuro {
        mincutoff: f64,
        beta: f64,
        dcutoff: f64,
    },
}

impl SmoothSpec {
    /// The default: chosen by measured accuracy on the synthetic truth data (see the README).
    pub const DEFAULT: &'static str = "quat-gaussian:sigma=1";

    pub fn default_spec() -> SmoothSpec {
        SmoothSpec::from_str(Self::DEFAULT).expect("the default smoothing spec parses")
    }

    /// Whether it works on Euler angles (and so also in `--relative euler` mode).
    pub fn is_euler(&self) -> bool {
        matches!(self, SmoothSpec::None | SmoothSpec::Gaussian { .. } | SmoothSpec::Fft { .. })
    }
}

impl std::fmt::Display for SmoothSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SmoothSpec::None => write!(f, "none"),
            SmoothSpec::Gaussian { x, y, z } => write!(f, "gaussian:sigma={x},{y},{z}"),
            SmoothSpec::Fft { threshold, keep } => write!(f, "fft:threshold={threshold},keep={keep}"),
            SmoothSpec::QuatGaussian { sigma } => write!(f, "quat-gaussian:sigma={sigma}"),
            SmoothSpec::OneEuro { mincutoff, beta, dcutoff } => {
                write!(f, "one-euro:mincutoff={mincutoff},beta={beta},dcutoff={dcutoff}")
            }
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("--smooth {spec:?}: {what}")]
pub struct SpecError {
    pub spec: String,
    pub what: String,
}

impl FromStr for SmoothSpec {
    type Err = SpecError;
    fn from_str(s: &str) -> Result<Self, SpecError> {
        let err = |what: String| SpecError { spec: s.to_string(), what };
        let (kind, params) = s.split_once(':').unwrap_or((s, ""));
        // Parameters: `name=v[,v…]` groups separated by commas; a bare number continues the previous list.
        let mut kv: Vec<(String, Vec<f64>)> = Vec::new();
        for tok in params.split(',').filter(|t| !t.is_empty()) {
            let (name, val) = match tok.split_once('=') {
                Some((n, v)) => (Some(n.trim()), v.trim()),
                None => (None, tok.trim()),
            };
            let v: f64 = val.parse().map_err(|_| err(format!("{val:?} is not a number")))?;
            if !v.is_finite() || v < 0.0 {
                return Err(err(format!("{val} must be a finite number ≥ 0")));
            }
            if v > 10_000.0 {
                return Err(err(format!("{val} is too large (at most 10000)")));
            }
            match name {
                Some(n) => {
                    if kv.iter().any(|(k, _)| k == n) {
                        return Err(err(format!("{n} given twice")));
                    }
                    kv.push((n.to_string(), vec![v]));
                }
                None => match kv.last_mut() {
                    Some((_, vs)) => vs.push(v),
                    None => return Err(err(format!("{val:?} has no parameter name"))),
                },
            }
        }
        let allowed: &[&str] = match kind {
            "none" => &[],
            "gaussian" => &["sigma"],
            "fft" => &["threshold", "keep"],
            "quat-gaussian" => &["sigma"],
            "one-euro" => &["mincutoff", "beta", "dcutoff"],
            _ => return Err(err(format!("unknown filter {kind:?}; one of gaussian, fft, quat-gaussian, one-euro, none"))),
        };
        for (k, vs) in &kv {
            if !allowed.contains(&k.as_str()) {
                return Err(err(format!("{kind} has no parameter {k:?} (it takes {allowed:?})")));
            }
            if vs.len() > 1 && !(kind == "gaussian" && k == "sigma") {
                return Err(err(format!("{k} takes one value")));
            }
        }
        let get = |k: &str, default: Option<f64>| -> Result<f64, SpecError> {
            match kv.iter().find(|(n, _)| n == k) {
                Some((_, v)) => Ok(v[0]),
                None => default.ok_or_else(|| err(format!("{kind} needs {k}="))),
            }
        };
        Ok(match kind {
            "none" => SmoothSpec::None,
            "gaussian" => {
                let v = kv
                    .iter()
                    .find(|(n, _)| n == "sigma")
                    .map(|(_, v)| v.clone())
                    .ok_or_else(|| err("gaussian needs sigma=SX,SY,SZ".into()))?;
                match v.as_slice() {
                    [s] => SmoothSpec::Gaussian { x: *s, y: *s, z: *s },
                    [x, y, z] => SmoothSpec::Gaussian { x: *x, y: *y, z: *z },
                    _ => return Err(err("sigma takes one value or three (SX,SY,SZ)".into())),
                }
            }
            "fft" => {
                let threshold = get("threshold", Some(0.5))?;
                let keep = get("keep", Some(0.3))?;
                if threshold > 1.0 || keep > 1.0 {
                    return Err(err("threshold and keep are fractions in [0, 1]".into()));
                }
                SmoothSpec::Fft { threshold, keep }
            }
            "quat-gaussian" => SmoothSpec::QuatGaussian { sigma: get("sigma", None)? },
            "one-euro" => {
                let mincutoff = get("mincutoff", None)?;
                if mincutoff <= 0.0 {
                    return Err(err("mincutoff must be > 0 Hz".into()));
                }
                let dcutoff = get("dcutoff", Some(1.0))?;
                if dcutoff <= 0.0 {
                    return Err(err("dcutoff must be > 0 Hz".into()));
                }
                SmoothSpec::OneEuro { mincutoff, beta: get("beta", Some(0.0))?, dcutoff }
            }
            _ => unreachable!(),
        })
    }
}

/// scipy's `_gaussian_kernel1d(sigma, 0, radius)` with `radius = int(4.0 * sigma + 0.5)`.
/// `sigma` = 0 gives the identity kernel `[1]`.
pub fn gaussian_kernel(sigma: f64) -> Vec<f64> {
    let radius = (4.0 * sigma + 0.5) as usize;
    if sigma <= 0.0 || radius == 0 {
        return vec![1.0];
    }
    let a = -0.5 / (sigma * sigma);
    let phi: Vec<f64> = (-(radius as i64)..=radius as i64).map(|x| (a * (x * x) as f64).exp()).collect();
    let sum: f64 = phi.iter().sum();
    phi.into_iter().map(|p| p / sum).collect()
}

/// scipy's `mode='reflect'` (half-sample symmetric, `d c b a | a b c d | d c b a`), repeated for
/// indices further out than one length.
#[inline]
pub(crate) fn reflect(i: isize, n: usize) -> usize {
    let n2 = 2 * n as isize;
    let m = i.rem_euclid(n2);
    if m < n as isize {
        m as usize
    } else {
        (n2 - 1 - m) as usize
    }
}

/// `scipy.ndimage.gaussian_filter1d(x, sigma, mode='reflect', truncate=4.0)` into `out`.
pub fn gaussian_filter1d_into(x: &[f64], kernel: &[f64], out: &mut Vec<f64>) {
    let n = x.len();
    out.clear();
    if n == 0 {
        return;
    }
    let r = kernel.len() / 2;
    out.reserve(n);
    let edge = |i: usize| -> f64 {
        let mut acc = 0.0;
        for (k, w) in kernel.iter().enumerate() {
            acc += w * x[reflect(i as isize + k as isize - r as isize, n)];
        }
        acc
    };
    if n <= 2 * r {
        out.extend((0..n).map(edge));
        return;
    }
    out.extend((0..r).map(edge));
    for i in r..n - r {
        let win = &x[i - r..=i + r];
        let mut acc = 0.0;
        for (w, v) in kernel.iter().zip(win) {
            acc += w * v;
        }
        out.push(acc);
    }
    out.extend((n - r..n).map(edge));
}

/// `scipy.ndimage.gaussian_filter1d(x, sigma, mode='reflect', truncate=4.0)`.
pub fn gaussian_filter1d(x: &[f64], sigma: f64) -> Vec<f64> {
    let mut out = Vec::new();
    gaussian_filter1d_into(x, &gaussian_kernel(sigma), &mut out);
    out
}

/// The thesis's Cartesian smoothing of one angle series (degrees): cos and sin each Gaussian-filtered,
/// then `atan2` (result in (−180, 180]).
pub fn gaussian_angles(deg: &[f64], sigma: f64) -> Vec<f64> {
    cartesian(deg, |v| gaussian_filter1d(v, sigma))
}

fn cartesian(deg: &[f64], mut f: impl FnMut(&[f64]) -> Vec<f64>) -> Vec<f64> {
    let (s, c): (Vec<f64>, Vec<f64>) = deg.iter().map(|d| d.to_radians().sin_cos()).unzip();
    let (s, c) = (f(&s), f(&c));
    s.iter().zip(&c).map(|(s, c)| s.atan2(*c).to_degrees()).collect()
}

/// The frequency-domain filter: `rfft`; every non-DC bin whose magnitude is below
/// `threshold` × the largest non-DC magnitude is scaled by `keep`; DC always passes; inverse `rfft`
/// to the same length (numpy's `irfft(X, n)`).
pub fn fft_filter(x: &[f64], threshold: f64, keep: f64, planner: &mut RealFftPlanner<f64>) -> Vec<f64> {
    let n = x.len();
    if n < 2 {
        return x.to_vec();
    }
    let fwd = planner.plan_fft_forward(n);
    let inv = planner.plan_fft_inverse(n);
    let mut buf = x.to_vec();
    let mut spec = fwd.make_output_vec();
    fwd.process(&mut buf, &mut spec).expect("buffer sizes come from the plan");
    let max = spec[1..].iter().map(|c| c.norm()).fold(0.0f64, f64::max);
    let cut = threshold * max;
    for c in spec[1..].iter_mut() {
        if c.norm() < cut {
            *c *= keep;
        }
    }
    // A real signal's DC (and, for even n, Nyquist) bin is real; irfft ignores their imaginary parts.
    spec[0].im = 0.0;
    if n & 1 == 0 {
        let last = spec.len() - 1;
        spec[last].im = 0.0;
    }
    let mut out = inv.make_output_vec();
    inv.process(&mut spec, &mut out).expect("buffer sizes come from the plan");
    let scale = 1.0 / n as f64;
    out.iter_mut().for_each(|v| *v *= scale);
    out
}

/// The thesis's frequency-domain smoothing of one angle series (degrees), on cos and sin.
pub fn fft_angles(deg: &[f64], threshold: f64, keep: f64, planner: &mut RealFftPlanner<f64>) -> Vec<f64> {
    cartesian(deg, |v| fft_filter(v, threshold, keep, planner))
}

/// numpy's `rfft(x)`: the n/2 + 1 non-negative-frequency bins, unnormalised.
pub fn rfft(x: &[f64], planner: &mut RealFftPlanner<f64>) -> Vec<Complex<f64>> {
    if x.is_empty() {
        return Vec::new();
    }
    let fwd = planner.plan_fft_forward(x.len());
    let mut buf = x.to_vec();
    let mut spec = fwd.make_output_vec();
    fwd.process(&mut buf, &mut spec).expect("buffer sizes come from the plan");
    spec
}

/// The amplitude spectrum |rfft(x)| / n (for plots).
pub fn amplitude_spectrum(x: &[f64], planner: &mut RealFftPlanner<f64>) -> Vec<f64> {
    let n = x.len();
    if n < 2 {
        return x.iter().map(|v| v.abs()).collect();
    }
    let fwd = planner.plan_fft_forward(n);
    let mut buf = x.to_vec();
    let mut spec: Vec<Complex<f64>> = fwd.make_output_vec();
    fwd.process(&mut buf, &mut spec).expect("buffer sizes come from the plan");
    spec.iter().map(|c| c.norm() / n as f64).collect()
}

/// Gaussian smoothing of a rotation series: each quaternion is flipped into the hemisphere of its
/// predecessor, the four components are filtered like [`gaussian_filter1d`], and renormalised.
pub fn quat_gaussian(q: &[Rot], sigma: f64) -> Vec<Rot> {
    let mut out = q.to_vec();
    quat_gaussian_in_place(&mut out, sigma, &mut Vec::new());
    out
}

/// [`quat_gaussian`] in place; `scratch` (any contents, reused across calls) holds the aligned
/// input. Sums run in the same order as [`gaussian_filter1d_into`]'s, so results are identical.
pub fn quat_gaussian_in_place(q: &mut [Rot], sigma: f64, scratch: &mut Vec<[f64; 4]>) {
    let n = q.len();
    scratch.clear();
    let mut prev: Option<Quaternion<f64>> = None;
    for r in q.iter() {
        let mut c = *r.quaternion();
        if let Some(p) = prev {
            if p.coords.dot(&c.coords) < 0.0 {
                c = -c;
            }
        }
        prev = Some(c);
        scratch.push([c.w, c.i, c.j, c.k]);
    }
    let x = &scratch[..];
    let kernel = gaussian_kernel(sigma);
    let r = kernel.len() / 2;
    let finish = |acc: [f64; 4], raw: &Rot| {
        let c = Quaternion::new(acc[0], acc[1], acc[2], acc[3]);
        // Aligned unit quaternions never average to ~0 unless the series turns by ~180° within
        // the kernel; keep the raw sample then.
        if c.norm() < 1e-6 {
            *raw
        } else {
            UnitQuaternion::from_quaternion(c)
        }
    };
    let edge = |i: usize| {
        let mut acc = [0.0; 4];
        for (k, w) in kernel.iter().enumerate() {
            let v = &x[reflect(i as isize + k as isize - r as isize, n)];
            (0..4).for_each(|c| acc[c] += w * v[c]);
        }
        acc
    };
    for i in 0..n {
        let acc = if i < r || i + r >= n {
            edge(i)
        } else {
            let mut acc = [0.0; 4];
            for (w, v) in kernel.iter().zip(&x[i - r..=i + r]) {
                (0..4).for_each(|c| acc[c] += w * v[c]);
            }
            acc
        };
        q[i] = finish(acc, &q[i]);
    }
}

/// [`quat_gaussian`] as a fixed-lag causal stage for live use: each sample comes out `lag_samples()`
/// samples after it went in; [`QuatGaussianLag::flush`] returns the rest at the end of a stream. The
/// outputs equal the offline [`quat_gaussian`] of the whole series (the left edge is reflected the
/// same way; the right edge only at `flush`).
#[derive(Debug, Clone)]
pub struct QuatGaussianLag {
    kernel: Vec<f64>,
    r: usize,
    /// (t, aligned components w,x,y,z, the sample as given) from index `base` on.
    buf: std::collections::VecDeque<(f64, [f64; 4], Rot)>,
    base: usize,
    received: usize,
    next_out: usize,
    prev: Option<[f64; 4]>,
}

impl QuatGaussianLag {
    pub fn new(sigma: f64) -> Self {
        let kernel = gaussian_kernel(sigma);
        let r = kernel.len() / 2;
        QuatGaussianLag { kernel, r, buf: Default::default(), base: 0, received: 0, next_out: 0, prev: None }
    }

    /// The delay in samples between a sample going in and its smoothed value coming out.
    pub fn lag_samples(&self) -> usize {
        self.r
    }

    fn output(&self, i: usize, n: Option<usize>) -> (f64, Rot) {
        let mut acc = [0.0; 4];
        for (k, w) in self.kernel.iter().enumerate() {
            let j = i as isize + k as isize - self.r as isize;
            let j = match n {
                Some(n) => reflect(j, n),
                None if j < 0 => (-j - 1) as usize,
                None => j as usize,
            };
            let c = &self.buf[j - self.base].1;
            for m in 0..4 {
                acc[m] += w * c[m];
            }
        }
        let (t, _, raw) = self.buf[i - self.base];
        let c = Quaternion::new(acc[0], acc[1], acc[2], acc[3]);
        (t, if c.norm() < 1e-6 { raw } else { UnitQuaternion::from_quaternion(c) })
    }

    /// Feeds one sample; returns the smoothed sample `lag_samples()` back, once there is one.
    pub fn push(&mut self, t: f64, q: &Rot) -> Option<(f64, Rot)> {
        let mut c = [q.w, q.i, q.j, q.k];
        if let Some(p) = self.prev {
            if p.iter().zip(&c).map(|(a, b)| a * b).sum::<f64>() < 0.0 {
                c = c.map(|v| -v);
            }
        }
        self.prev = Some(c);
        self.buf.push_back((t, c, *q));
        self.received += 1;
        if self.received < self.next_out + self.r + 1 {
            return None;
        }
        let out = self.output(self.next_out, None);
        self.next_out += 1;
        // Keep what the next output reads: indices ≥ next_out − r (and the first r for reflection).
        while self.base + self.r < self.next_out && self.base < self.received {
            self.buf.pop_front();
            self.base += 1;
        }
        Some(out)
    }

    /// Ends the stream: the remaining smoothed samples, the right edge reflected.
    pub fn flush(&mut self) -> Vec<(f64, Rot)> {
        let n = self.received;
        let out = (self.next_out..n).map(|i| self.output(i, Some(n))).collect();
        *self = QuatGaussianLag::new_like(self);
        out
    }

    fn new_like(other: &Self) -> Self {
        QuatGaussianLag { kernel: other.kernel.clone(), r: other.r, buf: Default::default(), base: 0, received: 0, next_out: 0, prev: None }
    }
}

/// The 1€ filter (Casiez et al.) on rotations, causal, one sample at a time.
///
/// The speed is the rotation angle rate in rad/s between the estimate and the new sample, low-passed
/// at `dcutoff` Hz; the cutoff is `mincutoff + beta·speed` Hz; the estimate moves towards the sample by
/// SLERP with the usual `alpha = 1 / (1 + 1/(2π·cutoff·dt))`. dt comes from the time stamps only.
#[derive(Debug, Clone)]
pub struct OneEuroRot {
    pub mincutoff: f64,
    pub beta: f64,
    pub dcutoff: f64,
    state: Option<(f64, Rot, f64)>,
}

impl OneEuroRot {
    pub fn new(mincutoff: f64, beta: f64, dcutoff: f64) -> Self {
        OneEuroRot { mincutoff, beta, dcutoff, state: None }
    }

    fn alpha(dt: f64, cutoff: f64) -> f64 {
        1.0 / (1.0 + 1.0 / (2.0 * std::f64::consts::PI * cutoff * dt))
    }

    /// Filters the sample `q` at `t_s` seconds; a sample not later than the previous one returns the
    /// current estimate unchanged.
    pub fn update(&mut self, t_s: f64, q: &Rot) -> Rot {
        match self.state {
            None => {
                self.state = Some((t_s, *q, 0.0));
                *q
            }
            Some((t0, est, speed)) => {
                let dt = t_s - t0;
                if dt <= 0.0 || !dt.is_finite() {
                    return est;
                }
                let raw_speed = est.angle_to(q) / dt;
                let speed = speed + Self::alpha(dt, self.dcutoff) * (raw_speed - speed);
                let a = Self::alpha(dt, self.mincutoff + self.beta * speed);
                let est = slerp(&est, q, a);
                self.state = Some((t_s, est, speed));
                est
            }
        }
    }

    /// Filters a whole series (times in ms).
    pub fn filter(&mut self, t_ms: &[f64], q: &[Rot]) -> Vec<Rot> {
        t_ms.iter().zip(q).map(|(t, q)| self.update(t / 1000.0, q)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_parsing() {
        assert_eq!("none".parse::<SmoothSpec>().unwrap(), SmoothSpec::None);
        assert_eq!("gaussian:sigma=1,2,3".parse::<SmoothSpec>().unwrap(), SmoothSpec::Gaussian { x: 1.0, y: 2.0, z: 3.0 });
        assert_eq!("gaussian:sigma=2".parse::<SmoothSpec>().unwrap(), SmoothSpec::Gaussian { x: 2.0, y: 2.0, z: 2.0 });
        assert_eq!("fft:threshold=0.5,keep=0.3".parse::<SmoothSpec>().unwrap(), SmoothSpec::Fft { threshold: 0.5, keep: 0.3 });
        assert_eq!(
            "one-euro:mincutoff=1.5,beta=0.2".parse::<SmoothSpec>().unwrap(),
            SmoothSpec::OneEuro { mincutoff: 1.5, beta: 0.2, dcutoff: 1.0 }
        );
        assert!(SmoothSpec::default_spec() != SmoothSpec::None);
        for bad in [
            "gauss",
            "gaussian",
            "gaussian:sigma=1,2",
            "gaussian:sigma=x",
            "fft:threshold=2",
            "quat-gaussian:sigma=-1",
            "one-euro:mincutoff=0",
            "gaussian:width=3",
            "quat-gaussian:sigma=1,2",
            "fft:keep=nan",
        ] {
            assert!(bad.parse::<SmoothSpec>().is_err(), "{bad}");
        }
        let e = "gaussian:width=3".parse::<SmoothSpec>().unwrap_err().to_string();
        assert!(e.contains("width"), "{e}");
    }

    #[test]
    fn fixed_lag_gaussian_equals_the_offline_one() {
        let mut rng = crate::synth::Rng::new(5);
        for n in [1usize, 2, 3, 5, 9, 10, 40, 500] {
            for sigma in [0.0, 0.7, 1.0, 2.5] {
                let q: Vec<Rot> = (0..n)
                    .map(|k| {
                        let r = Rot::from_euler_angles(0.3 * k as f64, 0.1 * rng.normal(), 0.2 * (k as f64).sin());
                        // Random signs: the alignment must handle them.
                        if rng.uniform() < 0.5 {
                            Rot::new_unchecked(-*r.quaternion())
                        } else {
                            r
                        }
                    })
                    .collect();
                let offline = quat_gaussian(&q, sigma);
                let mut f = QuatGaussianLag::new(sigma);
                let mut live = Vec::new();
                for (k, r) in q.iter().enumerate() {
                    if let Some(o) = f.push(k as f64, r) {
                        assert_eq!(o.0, (k - f.lag_samples()) as f64);
                        live.push(o.1);
                    }
                }
                live.extend(f.flush().into_iter().map(|o| o.1));
                assert_eq!(live.len(), n);
                for (a, b) in live.iter().zip(&offline) {
                    assert!(a.angle_to(b) < 1e-12, "n={n} sigma={sigma}");
                }
            }
        }
    }

    #[test]
    fn kernel_sums_to_one_and_has_scipy_radius() {
        let k = gaussian_kernel(1.5);
        assert_eq!(k.len(), 2 * 6 + 1);
        assert!((k.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        assert_eq!(gaussian_kernel(0.0), vec![1.0]);
    }

    #[test]
    fn reflect_matches_scipy_layout() {
        // d c b a | a b c d | d c b a
        let idx: Vec<usize> = (-5..9).map(|i| reflect(i, 4)).collect();
        assert_eq!(idx, vec![3, 3, 2, 1, 0, 0, 1, 2, 3, 3, 2, 1, 0, 0]);
    }

    #[test]
    fn one_euro_follows_a_constant_and_lags_little_when_fast() {
        let mut f = OneEuroRot::new(1.0, 0.5, 1.0);
        let id = Rot::identity();
        for k in 0..10 {
            assert!(f.update(k as f64 * 0.04, &id).angle() < 1e-12);
        }
        let mut f = OneEuroRot::new(1.0, 5.0, 1.0);
        let mut last = id;
        for k in 0..100 {
            let q = Rot::from_euler_angles(0.0, 0.0, k as f64 * 0.05);
            last = f.update(k as f64 * 0.04, &q);
        }
        let truth = Rot::from_euler_angles(0.0, 0.0, 99.0 * 0.05);
        assert!(last.angle_to(&truth).to_degrees() < 3.0);
    }
}
