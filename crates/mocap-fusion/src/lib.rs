//! # mocap-fusion — Madgwick orientation filter
//!
//! Madgwick's gradient-descent IMU (gyro + accelerometer) and MARG (gyro + accelerometer +
//! magnetometer) orientation filter, generic over `f32` and `f64`, `no_std` with
//! `--no-default-features` (math from `libm`).
//!
//! ## Conventions
//!
//! - Quaternions are **w first**: `[w, x, y, z]` ([`Quat`]), Hamilton product.
//! - `q` maps **sensor → earth**: `v_earth = q ⊗ [0, v_sensor] ⊗ q*`
//!   ([`Quat::rotate`]; the gyro kinematics are `q̇ = ½ q ⊗ [0, ω_sensor]`).
//! - The earth frame is **NWU**: x magnetic north, y west, z up — what Madgwick's report and
//!   code converge to. To ENU: `q_ENU = [√½, 0, 0, √½] ⊗ q_NWU` ([`Quat::nwu_to_enu`]).
//! - Units: gyro rad/s; accelerometer and magnetometer in any unit (they are normalised); a
//!   resting accelerometer reads `+g` along earth z (the reaction to gravity); `dt` in seconds,
//!   passed with every update.
//!
//! ## Modes ([`Mode`])
//!
//! - [`Mode::Paper`]: the 2010 report (S. O. H. Madgwick, *An efficient orientation filter for
//!   inertial and inertial/magnetic sensor arrays*): reference field `[0, bx, 0, bz]` with the
//!   objective in `2bx`, `2bz`; normalised gradient step; gain β. Matches PyPI `ahrs` 0.4.0's
//!   `Madgwick` to ≤ 1e-9 in f64 (tests/ahrs_reference.rs).
//! - [`Mode::Xio`]: x-io's `MadgwickAHRS.c` (also the Arduino `MadgwickAHRS` library)
//!   operation by operation, including its `_2bx`/`_2bz` quirk (they hold `bx`, `bz`), with an
//!   exact `1/sqrt`. In `f32` this reproduces the C code; it reproduces BROAD's published
//!   x-io figures (tests/broad.rs).
//!
//! Bad input never yields NaN; see [`Madgwick`] for the exact guards (NaN/zero vectors fall back
//! to the IMU update or gyro-only integration, NaN gyro or `dt ≤ 0` skip the sample, `dt > 1 s`
//! is clamped).
//!
//! ## Other pieces
//!
//! - [`from_acc_mag`] / [`from_acc`]: initial orientation from one sample;
//!   [`from_acc_mag_broad`]: the BROAD authors' construction (only right for their start pose;
//!   see its docs).
//! - [`ArduinoAngles`]: the Arduino library's roll/pitch/yaw in degrees (yaw + 180°).
//! - std: [`fuse`] (batch at a fixed rate), [`synth`] (synthetic IMU data), [`metrics`] (BROAD's
//!   error metrics), and CSV I/O
//!   ([`fuse_file`], [`write_quaternions`]; gzip with feature `csv`, on by default).
//!
//! ```
//! use mocap_fusion::{Madgwick, Mode, Quat, ArduinoAngles};
//! let mut f = Madgwick::<f32>::new(0.1, Mode::Paper);
//! // sensor rolled +30° about x: gravity reaction seen as [0, g sin30°, g cos30°]
//! for _ in 0..2000 {
//!     f.update_imu([0.0, 0.0, 0.0], [0.0, 4.905, 8.496], 0.01);
//! }
//! let a = ArduinoAngles::from_quat(f.quaternion());
//! assert!((a.roll - 30.0).abs() < 0.1 && a.pitch.abs() < 0.1);
//! ```
#![cfg_attr(not(feature = "std"), no_std)]
#![warn(missing_debug_implementations)]
// `!(x > 0)` is used on purpose throughout: it is also true for NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod angles;
pub mod filter;
pub mod init;
pub mod quat;
pub mod real;

#[cfg(feature = "std")]
pub mod batch;
#[cfg(feature = "std")]
pub mod csv;
#[cfg(feature = "std")]
pub mod metrics;
#[cfg(feature = "std")]
pub mod synth;
#[cfg(feature = "std")]
pub mod vqf;
#[cfg(feature = "std")]
pub mod vqf_offline;

pub use angles::ArduinoAngles;
pub use filter::{Madgwick, Mode, Skip, UpdateKind, DEFAULT_MAX_DT};
pub use init::{from_acc, from_acc_mag, from_acc_mag_broad};
pub use quat::{Quat, Vec3};
pub use real::Real;

#[cfg(feature = "std")]
pub use batch::{fuse, fuse_with_stats, FuseError, FuseOptions, FuseStats, InitOrientation};
#[cfg(feature = "std")]
pub use csv::{
    broad_dir, fuse_file, fuse_file_with_stats, read_columns, read_imu_csv, read_quaternions, write_quaternions, write_quaternions_file,
    ImuLog,
};
#[cfg(feature = "std")]
pub use synth::{ImuSynth, RawImu, SynthConfig};
#[cfg(feature = "std")]
pub use vqf::{
    fuse_vqf, GyroBias, MagInput, MagUse, PeriodTracking, SamplePeriods, Vqf, VqfError, VqfOptions, VqfOutcome, VqfParams, VqfRun, VqfSkip,
    VqfSnapshot, VqfStats,
};
#[cfg(feature = "std")]
pub use vqf_offline::{
    measure_periods, offline_vqf, offline_vqf_fixed, offline_vqf_rows, OfflineInput, OfflineOut, OfflineRow, OfflineRows, OfflineRun,
    OfflineSink, OFFLINE_BYTES_PER_ROW,
};
