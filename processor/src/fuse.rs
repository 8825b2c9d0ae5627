//! `mocap-process fuse`: an orientation filter over a raw 9-axis CSV log (BROAD's layout:
//! columns `gyr_x..z` in rad/s, `acc_x..z` in m/s², `mag_x..z` in any unit, any order, extra
//! columns ignored; `.csv` or `.csv.gz`), one sensor → NWU quaternion per row.
//!
//! Filters: Madgwick (mocap-fusion's, paper or x-io arithmetic), VQF online and VQF offline
//! (mocap-fusion's `vqf` modules). The rows are sampled at one fixed rate (`--rate`).

use std::path::Path;

use mocap_fusion::{
    fuse_file_with_stats, fuse_vqf, offline_vqf_fixed, read_imu_csv, FuseError, FuseOptions, VqfError, VqfOptions, VqfStats,
};

/// Which filter `fuse` runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Filter {
    #[default]
    Madgwick,
    /// VQF, online (causal), what the bridge runs.
    Vqf,
    /// VQF, offline (forward-backward over the whole log).
    VqfOffline,
}

impl Filter {
    pub fn name(self) -> &'static str {
        match self {
            Filter::Madgwick => "madgwick",
            Filter::Vqf => "vqf",
            Filter::VqfOffline => "vqf-offline",
        }
    }
}

/// `fuse`'s options.
#[derive(Clone, Debug, PartialEq)]
pub struct FuseCsvOptions {
    pub filter: Filter,
    /// Sample rate of the rows, Hz.
    pub rate_hz: f64,
    /// Madgwick's β; `None`: 0.1. Only for Madgwick.
    pub beta: Option<f64>,
    /// x-io arithmetic in f32. Only for Madgwick.
    pub xio: bool,
    /// Gyro + accelerometer only (the magnetometer columns may then be missing; Madgwick still
    /// takes its initial heading from them when present).
    pub imu: bool,
}

/// Default Madgwick β of `fuse`.
pub const DEFAULT_BETA: f64 = 0.1;

#[derive(Debug, thiserror::Error)]
pub enum FuseCmdError {
    /// A flag that does not apply, or a bad value.
    #[error("{0}")]
    Usage(String),
    /// Reading the log (names the file, line and column).
    #[error("{0}")]
    File(#[from] FuseError),
    #[error("{0}")]
    Vqf(#[from] VqfError),
}

/// The quaternions (w first, sensor → NWU), one per data row, and a one-line account of the run
/// (VQF always; Madgwick only when rows were skipped, so its output stays as it was).
#[derive(Clone, Debug, PartialEq)]
pub struct FuseCsvResult {
    pub quats: Vec<[f64; 4]>,
    pub summary: Option<String>,
}

pub fn check_options(o: &FuseCsvOptions) -> Result<(), FuseCmdError> {
    if !(o.rate_hz.is_finite() && o.rate_hz > 0.0) {
        return Err(FuseCmdError::Usage(format!("--rate {}: must be a positive number of Hz", o.rate_hz)));
    }
    if o.filter != Filter::Madgwick {
        let name = o.filter.name();
        if o.beta.is_some() {
            return Err(FuseCmdError::Usage(format!("--beta applies to --filter madgwick only, not {name}")));
        }
        if o.xio {
            return Err(FuseCmdError::Usage(format!("--xio applies to --filter madgwick only, not {name}")));
        }
    }
    if let Some(b) = o.beta {
        if !(b.is_finite() && b >= 0.0) {
            return Err(FuseCmdError::Usage(format!("--beta {b}: must be ≥ 0")));
        }
    }
    Ok(())
}

fn vqf_summary(kind: &str, rows: usize, s: &VqfStats, rest: &[bool], bias_rad_s: Option<[f64; 3]>) -> String {
    let rest_pct = if rows == 0 { 0.0 } else { 100.0 * rest.iter().filter(|r| **r).count() as f64 / rows as f64 };
    let mut out = format!("{kind}: at rest on {rest_pct:.1} % of the rows");
    if let Some(b) = bias_rad_s {
        out += &format!(", last gyro bias [{:.4}, {:.4}, {:.4}] °/s", b[0].to_degrees(), b[1].to_degrees(), b[2].to_degrees());
    }
    let skipped = s.skipped();
    if skipped + s.acc_unusable + s.mag_unusable > 0 {
        out += &format!(
            "; skipped {skipped} rows (bad gyro {}, bad Δt {}), accelerometer unusable on {}, magnetometer on {}",
            s.skipped_bad_gyro, s.skipped_bad_dt, s.acc_unusable, s.mag_unusable
        );
    }
    out
}

/// Reads `path` and runs the chosen filter over it.
pub fn fuse_csv(path: &Path, o: &FuseCsvOptions) -> Result<FuseCsvResult, FuseCmdError> {
    check_options(o)?;
    match o.filter {
        Filter::Madgwick => {
            let mut opts = FuseOptions::new(o.rate_hz, o.beta.unwrap_or(DEFAULT_BETA)).imu_only(o.imu);
            if o.xio {
                opts = opts.xio();
            }
            let (quats, st) = fuse_file_with_stats(path, &opts)?;
            let mut summary = None;
            if st.skipped() + st.gyro_only > 0 {
                summary = Some(format!(
                    "Madgwick: skipped {} rows (bad gyro {}, bad Δt {}, non-finite {}), gyro only on {}",
                    st.skipped(),
                    st.skipped_bad_gyro,
                    st.skipped_bad_dt,
                    st.skipped_non_finite,
                    st.gyro_only
                ));
            }
            Ok(FuseCsvResult { quats, summary })
        }
        Filter::Vqf | Filter::VqfOffline => {
            let log = read_imu_csv(path, !o.imu)?;
            let opts = VqfOptions::new(o.rate_hz).imu_only(o.imu);
            let mag = log.mag.as_deref();
            let dims = if o.imu || mag.is_none() { "6D" } else { "9D" };
            if o.filter == Filter::Vqf {
                let r = fuse_vqf(&log.gyr, &log.acc, mag, &opts)?;
                let summary = vqf_summary(&format!("VQF {dims}"), r.quat.len(), &r.stats, &r.rest, r.bias.last().copied());
                Ok(FuseCsvResult { quats: r.quat, summary: Some(summary) })
            } else {
                let r = offline_vqf_fixed(&log.gyr, &log.acc, mag, &opts)?;
                let summary = vqf_summary(&format!("offline VQF {dims}"), r.quat.len(), &r.stats, &r.rest, r.bias.last().copied());
                Ok(FuseCsvResult { quats: r.quat, summary: Some(summary) })
            }
        }
    }
}
