//! # mocap-magcal — magnetometer hard- and soft-iron calibration
//!
//! Replaces MagMaster, the proprietary tool the thesis used. From raw magnetometer samples taken
//! while the sensor is waved in a figure 8 (every orientation visited), [`fit`] finds the
//! ellipsoid the samples lie on and returns the correction
//!
//! ```text
//! m_cal = soft · (m_raw − offset)
//! ```
//!
//! where `offset` is the hard-iron offset (the ellipsoid's centre) and `soft` the symmetric
//! soft-iron matrix that maps the ellipsoid onto a sphere whose radius is the geometric mean of
//! the ellipsoid's semi-axes (so the corrected field keeps the raw data's unit and about its
//! strength). [`MagCal::to_c_header`] writes it as the SOU firmware's `mag_cal.h`.
//!
//! ## Method
//!
//! Samples are centred on their mean and scaled to unit RMS (conditioning), then the quadric
//! `xᵀA x + 2uᵀx = 1` (9 unknowns) is fitted by linear least squares (SVD). The centre is
//! `c = −A⁻¹u`, and `M = A / (1 + cᵀA c)` describes the ellipsoid `(x−c)ᵀM(x−c) = 1`; `M` must
//! be positive definite. `soft = r·M^½` with `r = (r₁r₂r₃)^⅓`, `rᵢ = 1/√λᵢ(M)`.
//!
//! ## Input file ([`fit_file`])
//!
//! CSV with a header row naming (at least) `mag_x,mag_y,mag_z`, in any order; other columns are
//! ignored; blank lines and lines starting with `#` are skipped. Errors name the file, the line
//! and the column.

// `!(x > 0.0)` is used on purpose: it is also true for NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::path::{Path, PathBuf};

use nalgebra::{DMatrix, DVector, Matrix3, SymmetricEigen, Vector3};

/// Fewest samples [`fit`] accepts.
pub const MIN_SAMPLES: usize = 30;

/// A fitted calibration: `m_cal = soft · (m_raw − offset)`.
#[derive(Clone, Debug, PartialEq)]
pub struct MagCal {
    /// Hard-iron offset, in the input's unit.
    pub offset: [f64; 3],
    /// Soft-iron matrix (symmetric, row-major).
    pub soft: [[f64; 3]; 3],
    /// Radius the corrected samples lie on (input unit): the geometric mean of the semi-axes.
    pub field: f64,
    /// The ellipsoid's semi-axes, largest first (input unit).
    pub radii: [f64; 3],
    /// Samples used.
    pub samples: usize,
    /// Field magnitude after correction: standard deviation / mean.
    pub spread_rel_std: f64,
    /// Field magnitude after correction: (max − min) / mean.
    pub spread_rel_range: f64,
    /// Field magnitude before correction: standard deviation / mean.
    pub raw_rel_std: f64,
}

/// Why a fit failed.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error("{0} samples: need at least {MIN_SAMPLES} (wave the sensor in a figure 8 for 20-30 s)")]
    TooFewSamples(usize),
    #[error("a sample is not finite")]
    NotFinite,
    #[error("the samples do not determine an ellipsoid ({0}); record a figure 8 that turns the sensor through every orientation")]
    NotAnEllipsoid(String),
}

/// Errors of [`fit_file`]. Positions are 1-based.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: empty file (expected a header row naming mag_x,mag_y,mag_z)")]
    Empty { path: PathBuf },
    #[error("{path}:{line}: header has no column `{column}` (need mag_x,mag_y,mag_z)")]
    MissingColumn { path: PathBuf, line: usize, column: &'static str },
    #[error("{path}:{line}: {got} fields, the header has {expected}")]
    FieldCount { path: PathBuf, line: usize, expected: usize, got: usize },
    #[error("{path}:{line}: column {column} ({name}): `{value}` is not a finite number")]
    BadValue { path: PathBuf, line: usize, column: usize, name: String, value: String },
    #[error("{path}: {source}")]
    Fit { path: PathBuf, source: FitError },
}

impl MagCal {
    /// The identity calibration (what the committed firmware header holds).
    pub fn identity() -> MagCal {
        MagCal {
            offset: [0.0; 3],
            soft: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            field: 1.0,
            radii: [1.0; 3],
            samples: 0,
            spread_rel_std: 0.0,
            spread_rel_range: 0.0,
            raw_rel_std: 0.0,
        }
    }

    /// `soft · (m − offset)`.
    pub fn apply(&self, m: [f64; 3]) -> [f64; 3] {
        let d = [m[0] - self.offset[0], m[1] - self.offset[1], m[2] - self.offset[2]];
        let s = &self.soft;
        [
            s[0][0] * d[0] + s[0][1] * d[1] + s[0][2] * d[2],
            s[1][0] * d[0] + s[1][1] * d[1] + s[1][2] * d[2],
            s[2][0] * d[0] + s[2][1] * d[1] + s[2][2] * d[2],
        ]
    }

    /// The firmware's `mag_cal.h` with this calibration for both sensors (0x68 and 0x69). Use
    /// [`c_header`] to give each sensor its own.
    pub fn to_c_header(&self) -> String {
        c_header([self, self])
    }
}

fn c_float(v: f64) -> String {
    // 9 significant digits round-trip an f32; always a decimal point so C reads a float.
    let s = format!("{:.9e}", v as f32);
    format!("{s}f")
}

/// `mag_cal.h` for the firmware (firmware/sou/mag_cal.h's format): `cals[0]` for the MPU-9250
/// at 0x68 (node `<SOU>_0`), `cals[1]` for 0x69 (`<SOU>_1`).
pub fn c_header(cals: [&MagCal; 2]) -> String {
    let mut s = String::new();
    s.push_str("/* Magnetometer hard- and soft-iron correction, per sensor: m_cal = SOFT * (m - OFFSET),\n");
    s.push_str(" * in uT in the sensor's accelerometer/gyro frame. Generated by mocap-magcal (ellipsoid fit);\n");
    s.push_str(" * copy to firmware/sou/mag_cal.h and rebuild. */\n");
    s.push_str("#ifndef SOU_MAG_CAL_H\n#define SOU_MAG_CAL_H\n#define MAG_CAL_VERSION 1\n");
    for (k, c) in cals.iter().enumerate() {
        let node = if k == 0 { "0x68 (AD0 -> GND, node NX_0)" } else { "0x69 (AD0 -> 3V3, node NX_1)" };
        s.push_str(&format!(
            "/* sensor {k}: MPU-9250 at {node}; {} samples, field {:.3}, semi-axes {:.3} {:.3} {:.3},\n * magnitude spread (std/mean) {:.3} % raw -> {:.3} % corrected */\n",
            c.samples,
            c.field,
            c.radii[0],
            c.radii[1],
            c.radii[2],
            c.raw_rel_std * 100.0,
            c.spread_rel_std * 100.0
        ));
        s.push_str(&format!(
            "#define MAG_CAL_{k}_OFFSET {{ {}, {}, {} }}\n",
            c_float(c.offset[0]),
            c_float(c.offset[1]),
            c_float(c.offset[2])
        ));
        let row = |r: &[f64; 3]| format!("{{ {}, {}, {} }}", c_float(r[0]), c_float(r[1]), c_float(r[2]));
        s.push_str(&format!("#define MAG_CAL_{k}_SOFT {{ {}, {}, {} }}\n", row(&c.soft[0]), row(&c.soft[1]), row(&c.soft[2])));
    }
    s.push_str("#endif\n");
    s
}

fn magnitude_stats(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let m: Vec<f64> = v.collect();
    let n = m.len() as f64;
    let mean = m.iter().sum::<f64>() / n;
    let var = m.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
    let (lo, hi) = m.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
    (var.sqrt() / mean, (hi - lo) / mean)
}

/// Fits the ellipsoid to `samples` (any unit).
pub fn fit(samples: &[[f64; 3]]) -> Result<MagCal, FitError> {
    let n = samples.len();
    if n < MIN_SAMPLES {
        return Err(FitError::TooFewSamples(n));
    }
    if samples.iter().flatten().any(|v| !v.is_finite()) {
        return Err(FitError::NotFinite);
    }
    // Conditioning: centre on the mean, scale to unit RMS distance.
    let mut mu = [0.0; 3];
    for s in samples {
        for i in 0..3 {
            mu[i] += s[i] / n as f64;
        }
    }
    let rms = (samples.iter().map(|s| (0..3).map(|i| (s[i] - mu[i]).powi(2)).sum::<f64>()).sum::<f64>() / n as f64).sqrt();
    if !(rms > 0.0) {
        return Err(FitError::NotAnEllipsoid("all samples are equal".into()));
    }
    let mut d = DMatrix::<f64>::zeros(n, 9);
    for (r, s) in samples.iter().enumerate() {
        let x = (s[0] - mu[0]) / rms;
        let y = (s[1] - mu[1]) / rms;
        let z = (s[2] - mu[2]) / rms;
        let row = [x * x, y * y, z * z, 2.0 * y * z, 2.0 * x * z, 2.0 * x * y, 2.0 * x, 2.0 * y, 2.0 * z];
        for (c, v) in row.iter().enumerate() {
            d[(r, c)] = *v;
        }
    }
    let ones = DVector::<f64>::from_element(n, 1.0);
    let svd = d.svd(true, true);
    let sv = &svd.singular_values;
    let (smax, smin) = (sv.max(), sv.min());
    if !(smin > smax * 1e-10) {
        return Err(FitError::NotAnEllipsoid(format!(
            "degenerate: condition number {:.1e}, the samples lie on a plane or a line",
            smax / smin
        )));
    }
    let v = svd.solve(&ones, 1e-14).map_err(|e| FitError::NotAnEllipsoid(e.to_string()))?;
    let a = Matrix3::new(v[0], v[5], v[4], v[5], v[1], v[3], v[4], v[3], v[2]);
    let u = Vector3::new(v[6], v[7], v[8]);
    let a_inv = a.try_inverse().ok_or_else(|| FitError::NotAnEllipsoid("singular quadric".into()))?;
    let c = -(a_inv * u);
    let k = 1.0 + (c.transpose() * a * c)[(0, 0)];
    if !(k > 0.0) {
        return Err(FitError::NotAnEllipsoid("the fitted quadric is not an ellipsoid".into()));
    }
    let m = a / k; // in conditioned coordinates
    let eig = SymmetricEigen::new(m);
    if eig.eigenvalues.iter().any(|&l| !(l > 0.0)) {
        return Err(FitError::NotAnEllipsoid(format!(
            "the fitted quadric is not an ellipsoid (eigenvalues {:?})",
            eig.eigenvalues.as_slice()
        )));
    }
    // Back to input units: x = rms·y + mu, so M_x = M_y / rms², centre = rms·c + mu.
    let mut radii: Vec<f64> = eig.eigenvalues.iter().map(|l| rms / l.sqrt()).collect();
    let field = (radii[0] * radii[1] * radii[2]).cbrt();
    radii.sort_by(|a, b| b.partial_cmp(a).unwrap());
    if radii[0] / radii[2] > 10.0 {
        return Err(FitError::NotAnEllipsoid(format!("semi-axes {:.3} / {:.3} differ more than 10x", radii[0], radii[2])));
    }
    // soft = field · M_x^½ = field/rms · Q diag(√λ) Qᵀ
    let sqrt_l = Matrix3::from_diagonal(&eig.eigenvalues.map(|l| l.sqrt()));
    let soft_m = eig.eigenvectors * sqrt_l * eig.eigenvectors.transpose() * (field / rms);
    let mut cal = MagCal {
        offset: [c[0] * rms + mu[0], c[1] * rms + mu[1], c[2] * rms + mu[2]],
        soft: [
            [soft_m[(0, 0)], soft_m[(0, 1)], soft_m[(0, 2)]],
            [soft_m[(1, 0)], soft_m[(1, 1)], soft_m[(1, 2)]],
            [soft_m[(2, 0)], soft_m[(2, 1)], soft_m[(2, 2)]],
        ],
        field,
        radii: [radii[0], radii[1], radii[2]],
        samples: n,
        spread_rel_std: 0.0,
        spread_rel_range: 0.0,
        raw_rel_std: 0.0,
    };
    let (s, r) = magnitude_stats(samples.iter().map(|s| {
        let v = cal.apply(*s);
        (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
    }));
    cal.spread_rel_std = s;
    cal.spread_rel_range = r;
    cal.raw_rel_std = magnitude_stats(samples.iter().map(|s| (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt())).0;
    Ok(cal)
}

/// Reads `mag_x,mag_y,mag_z` from a CSV file (see the crate docs).
pub fn read_samples(path: impl AsRef<Path>) -> Result<Vec<[f64; 3]>, Error> {
    let path = path.as_ref();
    let text = std::fs::read(path).map_err(|source| Error::Io { path: path.into(), source })?;
    let text = String::from_utf8_lossy(&text);
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim_end_matches('\r')))
        .filter(|(_, l)| !l.trim().is_empty() && !l.starts_with('#'));
    let (hline, header) = lines.next().ok_or_else(|| Error::Empty { path: path.into() })?;
    let names: Vec<&str> = header.split(',').map(|s| s.trim()).collect();
    let mut idx = [0usize; 3];
    for (k, col) in ["mag_x", "mag_y", "mag_z"].into_iter().enumerate() {
        idx[k] = names.iter().position(|n| *n == col).ok_or(Error::MissingColumn { path: path.into(), line: hline, column: col })?;
    }
    let mut out = Vec::new();
    for (ln, l) in lines {
        let f: Vec<&str> = l.split(',').collect();
        if f.len() != names.len() {
            return Err(Error::FieldCount { path: path.into(), line: ln, expected: names.len(), got: f.len() });
        }
        let mut v = [0.0; 3];
        for k in 0..3 {
            let s = f[idx[k]].trim();
            v[k] = s.parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(|| Error::BadValue {
                path: path.into(),
                line: ln,
                column: idx[k] + 1,
                name: names[idx[k]].to_string(),
                value: s.to_string(),
            })?;
        }
        out.push(v);
    }
    Ok(out)
}

/// [`read_samples`] then [`fit`].
pub fn fit_file(path: impl AsRef<Path>) -> Result<MagCal, Error> {
    let path = path.as_ref();
    let s = read_samples(path)?;
    fit(&s).map_err(|source| Error::Fit { path: path.into(), source })
}
