//! The Python package (`python/open_mocap`) and the interop exporters, with the real binaries: pytest
//! runs under `$MOCAP_PY_PYTHON` (a venv from deploy/install-test-deps.sh with pytest, eclipse-zenoh
//! 1.10.2, mcap, pandas, matplotlib, python-osc) against
//! * the golden vectors and a corpus of mutated payloads carrying the Rust decoder's verdicts;
//! * a session recorded here (sou-sim → sou-bridge → mocap-record), `mocap-process run` of it, and
//!   `mocap-export foxglove` of both;
//! * a running bridge and stream processor (open_mocap.live), cross-checked with our own decoding;
//! * `mocap-export vmc` with a python-osc receiver.
//!
//! Without the interpreter each test prints SKIP and passes; CI has it.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use mocap_tests::{bin, collect, eventually, loopback_session, query_json, workspace, Proc};
use mocap_wire::{decode, keys, JointSample, PoseFrame, RawSample, SouSample};

/// `$MOCAP_PY_PYTHON` if it imports everything the tests use.
fn py() -> Option<PathBuf> {
    let p = PathBuf::from(std::env::var_os("MOCAP_PY_PYTHON")?);
    let ok = Command::new(&p)
        .args(["-c", "import pytest, zenoh, mcap, pandas, matplotlib, pythonosc"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    ok.then_some(p)
}

macro_rules! need_py {
    ($name:expr) => {
        match py() {
            Some(p) => p,
            None => {
                println!(
                    "SKIP {}: set MOCAP_PY_PYTHON to a Python with pytest, eclipse-zenoh==1.10.2, mcap, pandas, matplotlib, python-osc (deploy/install-test-deps.sh makes one)",
                    $name
                );
                return;
            }
        }
    };
}

/// Runs `pytest python/tests/<files>` with `env`; fails on any failure or skip (every variable a
/// test needs is given here).
fn pytest(py: &Path, files: &[&str], env: &[(&str, String)]) {
    let mut c = Command::new("timeout");
    c.arg("300").arg(py).args(["-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider"]);
    for f in files {
        c.arg(workspace().join("python/tests").join(f));
    }
    c.current_dir(workspace().join("python")).env("MOCAP_BIN_DIR", bin("mocap-export").parent().unwrap());
    for (k, v) in env {
        c.env(k, v);
    }
    let o = c.output().expect("running pytest");
    let out = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    println!("{out}");
    assert!(o.status.success(), "pytest {files:?} failed:\n{out}");
    assert!(!out.contains("skipped"), "pytest {files:?} skipped tests that must run here:\n{out}");
}

/// A small deterministic generator (the corpus must be reproducible).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        self.0 >> 33
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn verdict(ty: &str, b: &[u8]) -> (Option<&'static str>, serde_json::Value) {
    fn of<T: mocap_wire::Payload>(b: &[u8]) -> (Option<&'static str>, serde_json::Value) {
        match decode::<T>(b) {
            Ok(v) => (None, serde_json::to_value(&v).unwrap()),
            Err(e) => (Some(e.reason()), serde_json::Value::Null),
        }
    }
    match ty {
        "SouSample" => of::<SouSample>(b),
        "PoseFrame" => of::<PoseFrame>(b),
        "JointSample" => of::<JointSample>(b),
        "RawSample" => of::<RawSample>(b),
        _ => unreachable!(),
    }
}

#[test]
fn python_decoders_agree_with_rust_on_golden_and_mutated_payloads() {
    let py = need_py!("python_decoders_agree_with_rust_on_golden_and_mutated_payloads");
    let golden = std::fs::read_to_string(workspace().join("docs/golden/payloads.txt")).unwrap();
    let types = [
        ("v1_euler", "SouSample"),
        ("v2_quat_missing_node0", "SouSample"),
        ("pose_frame", "PoseFrame"),
        ("joint_sample", "JointSample"),
        ("raw_sample", "RawSample"),
    ];
    let mut rng = Lcg(14);
    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus.jsonl");
    let mut lines = Vec::new();
    let (mut refused, mut total) = (0, 0);
    for l in golden.lines().filter(|l| !l.starts_with('#') && !l.trim().is_empty()) {
        let (name, hex) = l.split_once(' ').unwrap();
        let ty = types.iter().find(|(n, _)| *n == name).map(|(_, t)| *t).unwrap_or_else(|| panic!("no type for golden {name}"));
        let base: Vec<u8> = (0..hex.len()).step_by(2).map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap()).collect();
        for k in 0..1200 {
            let mut b = base.clone();
            // Mutations an encoder bug, a torn packet or a hostile peer would make.
            for _ in 0..1 + rng.below(3) {
                let at = rng.below(b.len());
                match rng.below(8) {
                    0 => b[at] ^= 1 << rng.below(8),
                    1 => b[at] = rng.next() as u8,
                    2 => b.truncate(at),
                    3 => b.push(rng.next() as u8),
                    4 => b.insert(at, rng.next() as u8),
                    5 if at < b.len() && b[at] < 0x80 => {
                        // Lengthen a byte that may be a varint: same value, not shortest.
                        let v = b[at];
                        b[at] = v | 0x80;
                        b.insert(at + 1, 0);
                    }
                    6 if !b.is_empty() => {
                        b.remove(at);
                    }
                    _ => {}
                }
                if b.is_empty() {
                    break;
                }
            }
            if k == 0 {
                b = base.clone();
            }
            let (reason, value) = verdict(ty, &b);
            refused += reason.is_some() as usize;
            total += 1;
            let hexs: String = b.iter().map(|x| format!("{x:02x}")).collect();
            lines.push(serde_json::json!({"type": ty, "hex": hexs, "reason": reason, "value": value}).to_string());
        }
    }
    std::fs::write(&corpus, lines.join("\n") + "\n").unwrap();
    println!("corpus: {total} payloads, {refused} refused by Rust");
    assert!(refused > total / 4 && refused < total, "{refused} of {total}");
    pytest(&py, &["test_wire.py"], &[("MOCAP_TEST_CORPUS", corpus.display().to_string())]);
    // `pip install ./python` builds and installs a package that imports on its own.
    let target = dir.path().join("site");
    let o = Command::new(&py)
        .args(["-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--disable-pip-version-check", "--target"])
        .arg(&target)
        .arg(workspace().join("python"))
        .output()
        .unwrap();
    assert!(o.status.success(), "pip install ./python: {}", String::from_utf8_lossy(&o.stderr));
    let o = Command::new(&py)
        .args(["-I", "-c", "import sys; sys.path.insert(0, sys.argv[1]); import open_mocap; assert open_mocap.__file__.startswith(sys.argv[1]); print(open_mocap.__version__)"])
        .arg(&target)
        .output()
        .unwrap();
    assert!(o.status.success(), "the installed package: {}", String::from_utf8_lossy(&o.stderr));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_reads_a_recorded_session_and_the_exports() {
    let py = need_py!("python_reads_a_recorded_session_and_the_exports");
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = "py1";
    let z = ["--connect", loc.as_str(), "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting"];
    let glob = format!("{}/ttySOU*", d.display());
    let mut a = vec!["--rig", rig, "--port", &glob, "--rescan", "0.2"];
    a.extend_from_slice(&z);
    let _bridge = Proc::start("sou-bridge", &a, d);
    let _sim =
        Proc::start("sou-sim", &["--count", "6", "--dir", d.to_str().unwrap(), "--format", "v2", "--duration", "60", "--boot", "0.1"], d);
    let up = eventually(Duration::from_secs(20), || async {
        let s = query_json(&session, &keys::bridge_status(rig), None).await?;
        (s["sous"].as_array()?.len() == 6).then_some(())
    })
    .await;
    assert!(up.is_some(), "bridge never delivered 6 SOUs");
    let out = d.join("sessions");
    let mut r = vec!["run", "--out", out.to_str().unwrap(), "--rig", rig, "--name", "walk01"];
    r.extend_from_slice(&z);
    let rec = Proc::start("mocap-record", &r, d);
    tokio::time::sleep(Duration::from_secs(6)).await;
    let (ok, _) = rec.interrupt(Duration::from_secs(30));
    assert!(ok, "the recorder did not stop cleanly");
    let s = out.join("walk01");
    let processed = d.join("walk01.csv");
    let run = |args: &[&std::ffi::OsStr]| {
        let o = Command::new(bin(args[0].to_str().unwrap())).args(&args[1..]).output().unwrap();
        assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    };
    run(&["mocap-process".as_ref(), "run".as_ref(), s.as_os_str(), "-o".as_ref(), processed.as_os_str()]);
    let fox = d.join("view.mcap");
    let fox_s = d.join("view-session.mcap");
    run(&["mocap-export".as_ref(), "foxglove".as_ref(), processed.as_os_str(), "-o".as_ref(), fox.as_os_str()]);
    run(&["mocap-export".as_ref(), "foxglove".as_ref(), s.as_os_str(), "-o".as_ref(), fox_s.as_os_str()]);
    let before = std::fs::read(s.join("samples.mcap")).unwrap();
    let env = [
        ("MOCAP_TEST_SESSION", s.display().to_string()),
        ("MOCAP_TEST_PROCESSED", processed.display().to_string()),
        ("MOCAP_TEST_FOXGLOVE", fox.display().to_string()),
        ("MOCAP_TEST_FOXGLOVE_SESSION", fox_s.display().to_string()),
    ];
    let py2 = py.clone();
    tokio::task::spawn_blocking(move || pytest(&py2, &["test_session.py", "test_processed.py", "test_foxglove.py"], &env)).await.unwrap();
    // Reading never changes a recording.
    assert_eq!(std::fs::read(s.join("samples.mcap")).unwrap(), before);
}

/// A raw-mode session: two v3 units at 200 frames/s through the bridge's VQF, recorded with their
/// raw channels; `open_mocap.session` reads both kinds of stream (python/tests/test_session_raw.py).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_reads_a_raw_mode_session() {
    let py = need_py!("python_reads_a_raw_mode_session");
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = "py3";
    let z = ["--connect", loc.as_str(), "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting"];
    let glob = format!("{}/ttySOU*@500000", d.display());
    let mut a = vec!["--rig", rig, "--port", &glob, "--rescan", "0.2"];
    a.extend_from_slice(&z);
    let _bridge = Proc::start("sou-bridge", &a, d);
    let _sim =
        Proc::start("sou-sim", &["--count", "2", "--dir", d.to_str().unwrap(), "--format", "v3", "--duration", "60", "--boot", "0.1"], d);
    let up = eventually(Duration::from_secs(20), || async {
        let s = query_json(&session, &keys::bridge_status(rig), None).await?;
        (s["sous"].as_array()?.len() == 2).then_some(())
    })
    .await;
    assert!(up.is_some(), "bridge never delivered 2 raw-mode units");
    let out = d.join("sessions");
    let mut r = vec!["run", "--out", out.to_str().unwrap(), "--rig", rig, "--name", "raw01"];
    r.extend_from_slice(&z);
    let rec = Proc::start("mocap-record", &r, d);
    tokio::time::sleep(Duration::from_secs(5)).await;
    let (ok, _) = rec.interrupt(Duration::from_secs(30));
    assert!(ok, "the recorder did not stop cleanly");
    let s = out.join("raw01");
    let before = std::fs::read(s.join("samples.mcap")).unwrap();
    let env = [("MOCAP_TEST_RAW_SESSION", s.display().to_string())];
    let py2 = py.clone();
    tokio::task::spawn_blocking(move || pytest(&py2, &["test_session_raw.py"], &env)).await.unwrap();
    assert_eq!(std::fs::read(s.join("samples.mcap")).unwrap(), before, "reading never changes a recording");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_follows_a_running_bridge() {
    let py = need_py!("python_follows_a_running_bridge");
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = "py2";
    let z = ["--connect", loc.as_str(), "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting"];
    let glob = format!("{}/ttySOU*", d.display());
    let mut a = vec!["--rig", rig, "--port", &glob, "--rescan", "0.2"];
    a.extend_from_slice(&z);
    let _bridge = Proc::start("sou-bridge", &a, d);
    let mut st = vec!["stream", "--rig", rig, "--rate", "60", "--delay-ms", "60"];
    st.extend_from_slice(&z);
    let _stream = Proc::start("mocap-process", &st, d);
    let _sim = Proc::start("sou-sim", &["--count", "6", "--dir", d.to_str().unwrap(), "--duration", "90", "--boot", "0.1"], d);
    let samples = collect::<SouSample>(&session, &keys::sou_all(rig)).await;
    let frames = collect::<PoseFrame>(&session, &keys::pose(rig)).await;
    let up = eventually(Duration::from_secs(30), || async { (frames.lock().unwrap().len() > 10).then_some(()) }).await;
    assert!(up.is_some(), "no pose frames");
    let out = d.join("py-out");
    std::fs::create_dir_all(&out).unwrap();
    let env = [("MOCAP_TEST_CONNECT", loc.clone()), ("MOCAP_TEST_RIG", rig.to_string()), ("MOCAP_TEST_OUT", out.display().to_string())];
    let py2 = py.clone();
    tokio::task::spawn_blocking(move || pytest(&py2, &["test_live.py"], &env)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    // What Python decoded is what we decoded from the same publications.
    let text = std::fs::read_to_string(out.join("live.jsonl")).unwrap();
    let samples = samples.lock().unwrap();
    let frames = frames.lock().unwrap();
    let (mut ns, mut nf) = (0, 0);
    for l in text.lines() {
        let v: serde_json::Value = serde_json::from_str(l).unwrap();
        let seq = v["seq"].as_u64().unwrap();
        let ours = match v["type"].as_str().unwrap() {
            "SouSample" => {
                ns += 1;
                samples.iter().find(|s| s.seq == seq && v["key"] == s.sou.as_str()).map(mocap_wire::encode)
            }
            "PoseFrame" => {
                nf += 1;
                frames.iter().find(|f| f.seq == seq && v["key"].as_u64() == Some(f.epoch)).map(mocap_wire::encode)
            }
            t => panic!("unexpected {t}"),
        };
        let hex = ours.map(|b| b.iter().map(|x| format!("{x:02x}")).collect::<String>());
        assert_eq!(hex.as_deref(), v["hex"].as_str(), "Python decoded a payload differently (or one we never saw): {l}");
    }
    assert!(ns >= 150 && nf >= 40, "{ns} samples, {nf} frames");
}

#[test]
fn python_osc_receiver_gets_vmc_bones() {
    let py = need_py!("python_osc_receiver_gets_vmc_bones");
    pytest(&py, &["test_vmc.py"], &[]);
}
