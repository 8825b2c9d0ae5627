//! mocap-process: the thesis's post-processing, quaternion-correct and fast.
//!
//! Stages, each usable on its own (the offline `run` chains them in this order):
//! [`clean`] (thesis 6.3) → [`pipeline::quat_relative`] or [`pipeline::euler_relative`] (6.4) →
//! [`tpose`] calibration → [`smooth`] (6.5–6.6) → resampling ([`interp`]) → Euler unwrap (6.8,
//! [`interp::Unwrapper`]) → [`output`]. [`summary`] is the thesis's data summary (7.4.2),
//! [`error_budget`] its Table 7, [`plot`] draws SVG figures, [`synth`] renders known truth for tests.
//!
//! Raw-mode (v3) sessions: [`raw_session`] reads their raw channels in bounded memory;
//! [`session_fuse`] fuses them again into a new session, [`session_magcal`] fits the magnetometer
//! calibration file from a recorded figure 8; [`raw_synth`] renders synthetic raw units for tests.
//! [`heading`] corrects the heading of hinge joints (elbows, knees) from the joint constraint.
//! [`bounded`] runs `run`'s stages and `summary` over a log of any length in bounded memory, with
//! the same output bytes (several passes over the file instead of holding it).
//!
//! Causal pieces work one sample at a time for live use: [`smooth::OneEuroRot`],
//! [`smooth::QuatGaussianLag`] (fixed lag, equal to the offline quat-gaussian),
//! [`tpose::Calibration::apply`], [`interp::Unwrapper`], [`interp::slerp`].
//!
//! Conventions are `mocap_body::rotation`'s: unit quaternions w-first mapping the segment frame to its
//! parent's (the anchor's: to the world, NWU, or to the body frame after T-pose calibration), ZYX Euler
//! angles in degrees.

pub mod bounded;
pub mod clean;
pub mod error_budget;
pub mod fuse;
pub mod heading;
pub mod interp;
pub mod live;
pub mod output;
pub mod pipeline;
pub mod plot;
pub mod raw_session;
pub mod raw_synth;
pub mod session_fuse;
pub mod session_heading;
pub mod session_magcal;
pub mod smooth;
pub mod stream;
pub mod summary;
pub mod synth;
pub mod tpose;

pub use clean::{clean_bytes, clean_path, CleanOptions, Cleaned};
pub use pipeline::{process, PipelineConfig, Processed, RelativeMode};
pub use smooth::SmoothSpec;
