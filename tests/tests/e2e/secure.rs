//! The secure Zenoh profile (deploy/zenoh/secure-*.json5, certificates made by
//! deploy/zenoh/make-certs.sh at test time) on loopback, with the real sou-bridge as the TLS hub and
//! sou-sim as its SOUs: who can open a session, subscribe and publish is asserted, not assumed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mocap_tests::{eventually, query_json, unused_port, Proc};

fn deploy_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("deploy")
}

/// Every shipped Zenoh config parses with the zenoh version we link (catches a misspelt option).
#[test]
fn shipped_zenoh_configs_parse() {
    let dir = deploy_dir().join("zenoh");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().and_then(|x| x.to_str()) == Some("json5") {
            zenoh::Config::from_file(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            n += 1;
        }
    }
    assert!(n >= 5, "expected the shipped configs in {}", dir.display());
}

fn openssl_missing() -> bool {
    Command::new("openssl").arg("version").output().map(|o| !o.status.success()).unwrap_or(true)
}

fn make_certs(out: &Path, port: u16, nodes: &[&str]) {
    let script = deploy_dir().join("zenoh").join("make-certs.sh");
    let o = Command::new("bash")
        .arg(&script)
        .args(["--port", &port.to_string(), out.to_str().unwrap()])
        .args(nodes)
        .output()
        .expect("running make-certs.sh");
    assert!(o.status.success(), "make-certs.sh failed: {}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
}

/// A client session from the rendered config `out/<node>.json5`, with `tweaks` (key, JSON5 value) on
/// top. Err(reason) if the session could not be opened within 10 s.
async fn client(out: &Path, node: &str, tweaks: &[(&str, &str)]) -> Result<zenoh::Session, String> {
    let mut c = zenoh::Config::from_file(out.join(format!("{node}.json5"))).map_err(|e| e.to_string())?;
    // Fail fast instead of retrying for ever (the shipped client config waits for the hub).
    c.insert_json5("connect/timeout_ms", "3000").unwrap();
    for (k, v) in tweaks {
        c.insert_json5(k, v).unwrap_or_else(|e| panic!("{k} = {v}: {e}"));
    }
    match tokio::time::timeout(Duration::from_secs(10), zenoh::open(c)).await {
        Ok(Ok(s)) => Ok(s),
        Ok(Err(e)) => Err(e.to_string()),
        Err(_) => Err("timed out".into()),
    }
}

type Seen = Arc<Mutex<BTreeMap<String, Vec<Vec<u8>>>>>;

/// Subscribes to `mocap/**` and keeps every payload by key.
async fn watch_all(s: &zenoh::Session) -> Seen {
    let seen: Seen = Default::default();
    let w = seen.clone();
    s.declare_subscriber("mocap/**")
        .callback(move |x| {
            w.lock().unwrap().entry(x.key_expr().as_str().to_string()).or_default().push(x.payload().to_bytes().to_vec());
        })
        .background()
        .await
        .unwrap();
    seen
}

fn raw_count(seen: &Seen, rig: &str) -> usize {
    let prefix = format!("mocap/{rig}/sou/");
    seen.lock().unwrap().iter().filter(|(k, _)| k.starts_with(&prefix)).map(|(_, v)| v.len()).sum()
}

fn has_payload(seen: &Seen, payload: &[u8]) -> bool {
    seen.lock().unwrap().values().any(|v| v.iter().any(|p| p == payload))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_authorised_nodes_subscribe_and_only_the_bridge_publishes_raw() {
    if openssl_missing() {
        eprintln!("SKIPPED secure profile test: openssl is not installed (apt-get install openssl)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let certs = d.join("certs");
    let rogue = d.join("rogue");
    let port = unused_port();
    // `intruder` gets a valid certificate and password but is not named by the ACL.
    make_certs(&certs, port, &["bridge", "recorder", "processor", "watch", "intruder"]);
    // Another CA: a certificate that looks right (CN=recorder) but is not ours.
    make_certs(&rogue, port, &["recorder"]);
    let rig = "sec1";
    let hub = format!("tls/localhost:{port}");

    let glob = format!("{}/ttySOU*", d.display());
    let bridge_cfg = certs.join("bridge.json5");
    let bridge = Proc::start(
        "sou-bridge",
        &["-c", bridge_cfg.to_str().unwrap(), "--listen", &hub, "--rig", rig, "--port", &glob, "--rescan", "0.2"],
        d,
    );
    let mut sim = Proc::start(
        "sou-sim",
        &["--count", "2", "--dir", d.to_str().unwrap(), "--rate", "26", "--duration", "40", "--boot", "0.2"],
        d,
    );

    // The authorised reader: its session opens, it sees the bridge's status and raw samples.
    let recorder = eventually(Duration::from_secs(20), || async { client(&certs, "recorder", &[]).await.ok() })
        .await
        .unwrap_or_else(|| panic!("the authorised recorder could not connect; bridge stderr:\n{}", bridge.stderr_text()));
    let seen = watch_all(&recorder).await;
    let status_key = format!("mocap/{rig}/bridge/status");
    let status = eventually(Duration::from_secs(20), || query_json(&recorder, &status_key, None)).await;
    assert!(status.is_some(), "the authorised recorder got no status reply; bridge stderr:\n{}", bridge.stderr_text());

    // Refused at the door: no certificate, a certificate from another CA, a wrong password, no password.
    let no_cert = client(&certs, "recorder", &[("transport/link/tls/connect_certificate", "null"), ("transport/link/tls/connect_private_key", "null")]).await;
    let rogue_ca = client(&rogue, "recorder", &[]).await;
    let wrong_pw = client(&certs, "recorder", &[("transport/auth/usrpwd/password", "\"wrong-password\"")]).await;
    let no_pw = client(&certs, "recorder", &[("transport/auth/usrpwd/user", "null"), ("transport/auth/usrpwd/password", "null")]).await;
    // Plain TCP to the TLS port is not zenoh at all.
    let plain = client(&certs, "recorder", &[
        ("transport/link/protocols", "[\"tcp\"]"),
        ("connect/endpoints", &format!("[\"tcp/127.0.0.1:{port}\"]")),
    ]).await;
    let mut refused_sessions = Vec::new();
    for (what, r) in [("no certificate", no_cert), ("another CA", rogue_ca), ("wrong password", wrong_pw), ("no password", no_pw), ("plain tcp", plain)] {
        match r {
            Err(e) => eprintln!("{what}: refused as expected ({e})"),
            // Should not happen; if it does, the session must at least see nothing (checked below).
            Ok(s) => {
                eprintln!("{what}: a session opened (unexpected) — checking it sees nothing");
                let seen = watch_all(&s).await;
                refused_sessions.push((what, s, seen));
            }
        }
    }

    // Authenticated but not authorised: the intruder. Subscribe-only: watch. Publisher of frames: processor.
    let intruder = client(&certs, "intruder", &[]).await.expect("intruder has valid credentials: its session opens");
    let intruder_seen = watch_all(&intruder).await;
    let watch = client(&certs, "watch", &[]).await.expect("watch session");
    let watch_seen = watch_all(&watch).await;
    let processor = client(&certs, "processor", &[]).await.expect("processor session");
    let intruder_status = query_json(&intruder, &status_key, None).await;

    // Let declarations settle, then forge: raw samples (only the bridge may), and a frame.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let forged: [(&zenoh::Session, String, &[u8]); 5] = [
        (&intruder, format!("mocap/{rig}/sou/N0"), b"forged-by-intruder"),
        (&watch, format!("mocap/{rig}/sou/N0"), b"forged-raw-by-watch"),
        (&watch, format!("mocap/{rig}/pose"), b"forged-pose-by-watch"),
        (&processor, format!("mocap/{rig}/sou/N1"), b"forged-raw-by-processor"),
        (&processor, format!("mocap/{rig}/pose"), b"pose-by-processor"),
    ];
    for _ in 0..5 {
        for (s, k, p) in &forged {
            s.put(k.as_str(), p.to_vec()).await.unwrap();
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    tokio::time::sleep(Duration::from_secs(3)).await;

    let got_raw = raw_count(&seen, rig);
    assert!(got_raw > 50, "the authorised recorder received only {got_raw} raw samples");
    assert!(raw_count(&watch_seen, rig) > 50, "the subscribe-only watch should receive raw samples");
    assert!(has_payload(&seen, b"pose-by-processor"), "positive control: the processor may publish frames");
    for bad in [&b"forged-by-intruder"[..], b"forged-raw-by-watch", b"forged-pose-by-watch", b"forged-raw-by-processor"] {
        assert!(!has_payload(&seen, bad), "a refused put reached the recorder: {}", String::from_utf8_lossy(bad));
    }
    // The intruder's own puts reach its own subscriber locally (same session); nothing else may.
    let from_network: Vec<(String, usize)> = intruder_seen
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.iter().filter(|p| p.as_slice() != b"forged-by-intruder").count()))
        .filter(|(_, n)| *n > 0)
        .collect();
    assert!(from_network.is_empty(), "the intruder (not in the ACL) received samples: {from_network:?}");
    assert!(intruder_status.is_none(), "the intruder's status query was answered");
    for (what, _s, seen) in &refused_sessions {
        assert!(seen.lock().unwrap().is_empty(), "{what}: an unauthorised session received samples");
    }
    assert!(refused_sessions.is_empty(), "sessions that should have been refused opened: {:?}",
        refused_sessions.iter().map(|(w, _, _)| *w).collect::<Vec<_>>());

    drop((intruder, watch, processor, recorder));
    let (ok, _) = bridge.interrupt(Duration::from_secs(10));
    assert!(ok, "bridge did not exit cleanly on SIGINT");
    let _ = sim.wait_output(Duration::from_millis(10));
}
