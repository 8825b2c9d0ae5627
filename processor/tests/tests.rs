//! The integration tests of mocap-process: one binary, a module per area.

#[path = "suite/cleaning.rs"]
mod cleaning;
#[path = "suite/cli.rs"]
mod cli;
#[path = "suite/reference.rs"]
mod reference;
#[path = "suite/summary.rs"]
mod summary;
#[path = "suite/truth.rs"]
mod truth;
#[path = "suite/fusion_cli.rs"]
mod fusion_cli;
#[path = "suite/vqf_broad.rs"]
mod vqf_broad;
#[path = "suite/session.rs"]
mod session;
#[path = "suite/bounded.rs"]
mod bounded;
#[path = "suite/heading_qmt.rs"]
mod heading_qmt;
