//! The recorder's command line on bad input (its network behaviour is in tests/tests/e2e, which
//! also relies on `cargo test` building this binary because this integration test exists).

use std::process::Command;

fn run(args: &[&str]) -> (i32, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_mocap-record")).args(args).env_remove("RUST_BACKTRACE").output().unwrap();
    (o.status.code().unwrap_or(-1), format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr)))
}

#[test]
fn verify_and_repair_name_what_is_wrong() {
    let d = tempfile::tempdir().unwrap();
    let (code, out) = run(&["verify", d.path().join("nope").to_str().unwrap()]);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("session.json"), "{out}");
    std::fs::write(d.path().join("session.json"), "{ not json").unwrap();
    let (code, out) = run(&["repair", d.path().to_str().unwrap()]);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("not a session file"), "{out}");
    let (code, out) =
        run(&["run", "--out", d.path().to_str().unwrap(), "--rig", "a b", "--no-multicast-scouting", "--listen", "tcp/127.0.0.1:0"]);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("--rig"), "{out}");
}
