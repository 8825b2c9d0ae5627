//! Batch fusion of whole recordings at a fixed rate (std).

use std::fmt;
use std::io;
use std::path::PathBuf;

use crate::filter::{Madgwick, Mode, Skip, UpdateKind, DEFAULT_MAX_DT};
use crate::init::{from_acc, from_acc_mag, from_acc_mag_broad};
use crate::quat::{usable3, Quat, Vec3};

/// How the batch run picks its starting orientation.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum InitOrientation {
    /// [`from_acc_mag`] on the first row whose accelerometer (and magnetometer, when there is
    /// one) is usable; [`from_acc`] if there is no magnetometer data; identity if no row is
    /// usable.
    #[default]
    AccMag,
    /// Like `AccMag` but with the BROAD authors' construction ([`from_acc_mag_broad`]), to
    /// reproduce their published figures. Falls back as `AccMag` does.
    BroadAccMag,
    /// Start from the identity.
    Identity,
    /// Start from this sensor → NWU quaternion (w first; normalised).
    Given([f64; 4]),
}

/// Options of a batch run (and of `mocap-process fuse`).
#[derive(Clone, Debug, PartialEq)]
pub struct FuseOptions {
    /// Sample rate, Hz: `dt = 1/rate_hz` for every row.
    pub rate_hz: f64,
    /// Filter gain β (rad/s).
    pub beta: f64,
    /// [`Mode::Paper`] runs in f64; [`Mode::Xio`] runs the x-io arithmetic in f32
    /// (`dt = 1.0f32 / (rate_hz as f32)`, inputs and the initial quaternion cast to f32, as the
    /// BROAD authors' wrapper did).
    pub mode: Mode,
    /// Ignore the magnetometer in the updates (gyro + accelerometer only). The magnetometer, if
    /// present, is still used for the initial orientation.
    pub imu_only: bool,
    /// Starting orientation.
    pub init: InitOrientation,
    /// Passed to [`Madgwick::set_max_dt`] (seconds).
    pub max_dt: f64,
}

impl FuseOptions {
    pub fn new(rate_hz: f64, beta: f64) -> Self {
        FuseOptions { rate_hz, beta, mode: Mode::Paper, imu_only: false, init: InitOrientation::AccMag, max_dt: DEFAULT_MAX_DT }
    }

    pub fn xio(mut self) -> Self {
        self.mode = Mode::Xio;
        self
    }

    pub fn imu_only(mut self, on: bool) -> Self {
        self.imu_only = on;
        self
    }

    pub fn init(mut self, init: InitOrientation) -> Self {
        self.init = init;
        self
    }

    fn validate(&self) -> Result<(), FuseError> {
        if !(self.rate_hz > 0.0 && self.rate_hz.is_finite()) {
            return Err(FuseError::Options(format!("rate must be a positive number of Hz, got {}", self.rate_hz)));
        }
        if !(self.beta >= 0.0 && self.beta.is_finite()) {
            return Err(FuseError::Options(format!("beta must be a finite number ≥ 0, got {}", self.beta)));
        }
        if !(self.max_dt > 0.0) {
            return Err(FuseError::Options(format!("max_dt must be > 0, got {}", self.max_dt)));
        }
        Ok(())
    }
}

/// How many updates of each kind a batch run made.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FuseStats {
    pub marg: usize,
    pub imu: usize,
    pub gyro_only: usize,
    pub skipped_bad_dt: usize,
    pub skipped_bad_gyro: usize,
    pub skipped_non_finite: usize,
    /// Index of the row the initial orientation was taken from (`None`: identity or given).
    pub init_row: Option<usize>,
}

impl FuseStats {
    fn count(&mut self, k: UpdateKind) {
        match k {
            UpdateKind::Marg => self.marg += 1,
            UpdateKind::Imu => self.imu += 1,
            UpdateKind::GyroOnly => self.gyro_only += 1,
            UpdateKind::Skipped(Skip::BadDt) => self.skipped_bad_dt += 1,
            UpdateKind::Skipped(Skip::BadGyro) => self.skipped_bad_gyro += 1,
            UpdateKind::Skipped(Skip::NonFinite) => self.skipped_non_finite += 1,
        }
    }

    /// Rows that left the quaternion unchanged.
    pub fn skipped(&self) -> usize {
        self.skipped_bad_dt + self.skipped_bad_gyro + self.skipped_non_finite
    }
}

/// Errors of the batch and file APIs. File errors name the file, the line (1-based, the header
/// is line 1) and the column.
#[derive(Debug)]
pub enum FuseError {
    /// Opening or reading failed (including a corrupt gzip stream).
    Io { path: PathBuf, line: Option<usize>, source: io::Error },
    /// The header lacks a required column.
    MissingColumn { path: PathBuf, column: String, header: Vec<String> },
    /// A data line has a different number of fields than the header.
    FieldCount { path: PathBuf, line: usize, expected: usize, found: usize },
    /// A field of a used column is not a number.
    BadNumber { path: PathBuf, line: usize, column: String, field: usize, text: String },
    /// The file has no header line.
    Empty { path: PathBuf },
    /// A `.gz` file but the crate was built without gzip support.
    GzipUnsupported { path: PathBuf },
    /// Invalid [`FuseOptions`].
    Options(String),
    /// Inconsistent arrays given to [`fuse`].
    Input(String),
}

impl fmt::Display for FuseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FuseError::Io { path, line: Some(l), source } => {
                write!(f, "{}: line {}: read error: {}", path.display(), l, source)
            }
            FuseError::Io { path, line: None, source } => write!(f, "{}: {}", path.display(), source),
            FuseError::MissingColumn { path, column, header } => {
                write!(f, "{}: line 1: missing column `{}` (header has: {})", path.display(), column, header.join(","))
            }
            FuseError::FieldCount { path, line, expected, found } => {
                write!(f, "{}: line {}: expected {} fields (as in the header), found {}", path.display(), line, expected, found)
            }
            FuseError::BadNumber { path, line, column, field, text } => {
                write!(f, "{}: line {}, column `{}` (field {}): cannot parse {:?} as a number", path.display(), line, column, field, text)
            }
            FuseError::Empty { path } => {
                write!(f, "{}: empty file (no header line)", path.display())
            }
            FuseError::GzipUnsupported { path } => {
                write!(f, "{}: gzip input needs mocap-fusion's `csv` feature", path.display())
            }
            FuseError::Options(m) => write!(f, "invalid options: {m}"),
            FuseError::Input(m) => write!(f, "invalid input: {m}"),
        }
    }
}

impl std::error::Error for FuseError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            FuseError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// Runs the filter over a recording sampled at `opts.rate_hz` and returns the sensor → NWU
/// quaternion (w first) after each row's update — one per input row. `mag` may be `None`
/// (IMU updates only).
pub fn fuse(gyr: &[Vec3<f64>], acc: &[Vec3<f64>], mag: Option<&[Vec3<f64>]>, opts: &FuseOptions) -> Result<Vec<[f64; 4]>, FuseError> {
    fuse_with_stats(gyr, acc, mag, opts).map(|(q, _)| q)
}

/// [`fuse`], also returning how each row was used.
pub fn fuse_with_stats(
    gyr: &[Vec3<f64>],
    acc: &[Vec3<f64>],
    mag: Option<&[Vec3<f64>]>,
    opts: &FuseOptions,
) -> Result<(Vec<[f64; 4]>, FuseStats), FuseError> {
    opts.validate()?;
    if gyr.len() != acc.len() {
        return Err(FuseError::Input(format!("{} gyro rows but {} accelerometer rows", gyr.len(), acc.len())));
    }
    if let Some(m) = mag {
        if m.len() != gyr.len() {
            return Err(FuseError::Input(format!("{} gyro rows but {} magnetometer rows", gyr.len(), m.len())));
        }
    }
    let mut stats = FuseStats::default();
    let q0 = initial_orientation(acc, mag, opts.init, &mut stats);
    let upd_mag = if opts.imu_only { None } else { mag };
    let mut out = Vec::with_capacity(gyr.len());
    match opts.mode {
        Mode::Paper => {
            let mut f = Madgwick::<f64>::new(opts.beta, Mode::Paper);
            f.set_quaternion_raw(q0);
            f.set_max_dt(opts.max_dt);
            let dt = 1.0 / opts.rate_hz;
            for i in 0..gyr.len() {
                let k = f.update(gyr[i], acc[i], upd_mag.map(|m| m[i]), dt);
                stats.count(k);
                out.push(f.quaternion().to_array());
            }
        }
        Mode::Xio => {
            let mut f = Madgwick::<f32>::new(opts.beta as f32, Mode::Xio);
            f.set_quaternion_raw(q0.cast());
            f.set_max_dt(opts.max_dt as f32);
            let dt = 1.0f32 / (opts.rate_hz as f32);
            let c = |v: Vec3<f64>| [v[0] as f32, v[1] as f32, v[2] as f32];
            for i in 0..gyr.len() {
                let k = f.update(c(gyr[i]), c(acc[i]), upd_mag.map(|m| c(m[i])), dt);
                stats.count(k);
                out.push(f.quaternion().cast::<f64>().to_array());
            }
        }
    }
    Ok((out, stats))
}

fn initial_orientation(acc: &[Vec3<f64>], mag: Option<&[Vec3<f64>]>, init: InitOrientation, stats: &mut FuseStats) -> Quat<f64> {
    let construct = match init {
        InitOrientation::Identity => return Quat::identity(),
        InitOrientation::Given(q) => return Quat::from(q).normalized().unwrap_or_else(Quat::identity),
        InitOrientation::AccMag => from_acc_mag::<f64>,
        InitOrientation::BroadAccMag => from_acc_mag_broad::<f64>,
    };
    if let Some(m) = mag {
        for i in 0..acc.len() {
            if usable3(acc[i]) && usable3(m[i]) {
                if let Some(q) = construct(acc[i], m[i]) {
                    stats.init_row = Some(i);
                    return q;
                }
            }
        }
    }
    for (i, a) in acc.iter().enumerate() {
        if let Some(q) = from_acc(*a) {
            stats.init_row = Some(i);
            return q;
        }
    }
    Quat::identity()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_output_per_row_and_validation() {
        let g = vec![[0.0, 0.0, 0.1]; 5];
        let a = vec![[0.0, 0.0, 9.8]; 5];
        let m = vec![[20.0, 0.0, -40.0]; 5];
        let q = fuse(&g, &a, Some(&m), &FuseOptions::new(100.0, 0.1)).unwrap();
        assert_eq!(q.len(), 5);
        let q = fuse(&g, &a, None, &FuseOptions::new(100.0, 0.1).xio()).unwrap();
        assert_eq!(q.len(), 5);
        assert!(fuse(&g, &a[..4], None, &FuseOptions::new(100.0, 0.1)).is_err());
        assert!(fuse(&g, &a, Some(&m[..3]), &FuseOptions::new(100.0, 0.1)).is_err());
        assert!(matches!(fuse(&g, &a, None, &FuseOptions::new(0.0, 0.1)), Err(FuseError::Options(_))));
        assert!(matches!(fuse(&g, &a, None, &FuseOptions::new(100.0, f64::NAN)), Err(FuseError::Options(_))));
        assert!(fuse(&[], &[], None, &FuseOptions::new(100.0, 0.1)).unwrap().is_empty());
    }

    #[test]
    fn init_skips_unusable_first_rows() {
        let g = vec![[0.0; 3]; 3];
        let a = vec![[f64::NAN, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 9.8, 0.0]];
        let m = vec![[20.0, 0.0, -40.0]; 3];
        let (q, st) = fuse_with_stats(&g, &a, Some(&m), &FuseOptions::new(100.0, 0.0)).unwrap();
        assert_eq!(st.init_row, Some(2));
        assert_eq!(st.gyro_only, 2);
        assert_eq!(st.marg, 1);
        // sensor y axis up
        let up = Quat::from(q[2]).rotate([0.0, 1.0, 0.0]);
        assert!((up[2] - 1.0).abs() < 1e-9, "{up:?}");
    }
}
