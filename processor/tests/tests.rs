//! The integration tests of mocap-process: one binary, a module per area.

#[path = "suite/bounded.rs"]
mod bounded;
#[path = "suite/cleaning.rs"]
mod cleaning;
#[path = "suite/cli.rs"]
mod cli;
#[path = "suite/fusion_cli.rs"]
mod fusion_cli;
#[path = "suite/heading_qmt.rs"]
mod heading_qmt;
#[path = "suite/reference.rs"]
mod reference;
#[path = "suite/session.rs"]
mod session;
#[path = "suite/summary.rs"]
mod summary;
#[path = "suite/truth.rs"]
mod truth;
#[path = "suite/vqf_broad.rs"]
mod vqf_broad;
