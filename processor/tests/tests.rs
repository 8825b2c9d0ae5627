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

/// The reference Python (`$MOCAP_REF_PYTHON`, else `python3`; deploy/install-test-deps.sh builds
/// one) on which `check` — a Python snippet that exits 0 when the packages a test needs are there —
/// succeeds; `None` when neither has them (the test then prints SKIPPED).
fn ref_python(check: &str) -> Option<String> {
    let candidates: Vec<String> = std::env::var("MOCAP_REF_PYTHON").into_iter().chain(["python3".to_string()]).collect();
    candidates
        .into_iter()
        .find(|py| std::process::Command::new(py).args(["-c", check]).output().map(|o| o.status.success()).unwrap_or(false))
}
