//! Test-only crate: see `tests/` and ../README.md. Holds the helpers the tests share.

use std::path::{Path, PathBuf};
use std::process::Command;

/// `firmware/` in the source tree.
pub fn firmware_dir() -> PathBuf {
    Path::new(&*std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()))
        .parent()
        .expect("firmware dir")
        .to_path_buf()
}

/// Whether `prog` runs (`prog --version`).
pub fn have(prog: &str) -> bool {
    Command::new(prog).arg("--version").output().map(|o| o.status.success()).unwrap_or(false)
}

/// Runs `make -C firmware ARGS…`; panics with make's output on failure. Returns stdout.
pub fn make(args: &[&str]) -> String {
    let out = Command::new("make").arg("-C").arg(firmware_dir()).args(args).output().expect("running make");
    let so = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "make {args:?} failed:\n{so}\n{}", String::from_utf8_lossy(&out.stderr));
    so
}
