//! The binaries' command lines (their end-to-end behaviour is tested in tests/tests/e2e, which also
//! relies on `cargo test` building these binaries because this integration test exists).

use std::process::Command;

fn run(bin: &str, args: &[&str]) -> (i32, String) {
    let o = Command::new(bin).args(args).env_remove("RUST_BACKTRACE").output().unwrap();
    (o.status.code().unwrap_or(-1), format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr)))
}

#[test]
fn bad_arguments_are_refused_with_a_message() {
    let (code, out) = run(env!("CARGO_BIN_EXE_sou-sim"), &["--faults", "fire"]);
    assert_eq!(code, 2, "{out}");
    assert!(out.contains("fire"), "{out}");
    let (code, out) = run(env!("CARGO_BIN_EXE_sou-sim"), &["--rate", "0", "--count", "1", "--dir", "/tmp", "--duration", "0"]);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("--rate 0"), "{out}");
    let (code, out) =
        run(env!("CARGO_BIN_EXE_sou-bridge"), &["--rig", "bad/rig", "--no-multicast-scouting", "--listen", "tcp/127.0.0.1:0"]);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("--rig") && out.contains("bad/rig"), "{out}");
    let (code, out) = run(env!("CARGO_BIN_EXE_sou-bridge"), &["--connect", "nonsense"]);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("nonsense") || out.contains("connect"), "{out}");
    let (code, _) = run(env!("CARGO_BIN_EXE_sou-watch"), &["--help"]);
    assert_eq!(code, 0);
}
