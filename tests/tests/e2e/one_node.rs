//! One name, one node (issue 24): a recorder, a stream processor and a bridge refuse to start when
//! their control key is already served (another node's liveliness token on it answers), the first
//! keeps answering alone, the name is free again once the first has gone; and the command-line
//! controllers refuse to treat two replies on one exact control key as the answer.

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mocap_tests::{client_config, eventually, loopback_session, query_json, Proc};
use mocap_wire::keys;
use zenoh::query::{ConsolidationMode, QueryTarget};
use zenoh::sample::SampleKind;

/// Waits up to `within` for `p` to exit by itself; its exit status, or None if it was still running
/// (then it is killed: a node that should have refused and did not fails the test here).
fn exits_by_itself(p: &mut Proc, within: Duration) -> Option<std::process::ExitStatus> {
    let deadline = Instant::now() + within;
    loop {
        if let Ok(Some(s)) = p.child.try_wait() {
            return Some(s);
        }
        if Instant::now() >= deadline {
            let _ = p.child.kill();
            let _ = p.child.wait();
            return None;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Starts a second node that must refuse: it exits non-zero within a few seconds and names the key.
fn assert_refused(name: &str, args: &[&str], key: &str, d: &Path) {
    let t = Instant::now();
    let mut p = Proc::start(name, args, d);
    let status = exits_by_itself(&mut p, Duration::from_secs(15));
    let err = p.stderr_text();
    let status = status.unwrap_or_else(|| panic!("a second {name} on {key} kept running (not refused); stderr:\n{err}"));
    assert!(!status.success(), "a second {name} on {key} exited 0; stderr:\n{err}");
    assert!(
        err.contains(&format!("another node already serves {key}")),
        "the refusal must name the key and say another node serves it; stderr:\n{err}"
    );
    eprintln!("second {name}: refused after {:.2} s: {}", t.elapsed().as_secs_f64(), err.lines().last().unwrap_or(""));
}

/// A Zenoh router on loopback, as the hub of a deployment (the secure profile's bridge, or zenohd):
/// it routes every query to every queryable on the key, whoever asks. (In a peer mesh a query
/// reaches the peers the asking session is linked to, and a controller's session that has just
/// opened may not be linked to every peer yet; see docs/wire.md §2.)
async fn router_session() -> (zenoh::Session, String) {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"router\"").unwrap();
    c.insert_json5("listen/endpoints", "[\"tcp/127.0.0.1:0\"]").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let s = zenoh::open(c).await.expect("zenoh router session");
    let loc = s.info().locators().await.into_iter().next().expect("a listening locator").to_string();
    (s, loc)
}

/// A hostile node: its own Zenoh session (a client of the hub at `loc`) with a queryable on exactly
/// `key` that answers every query with `reply`.
async fn hostile(loc: &str, key: &str, reply: &'static str) -> (zenoh::Session, zenoh::query::Queryable<()>) {
    let s = zenoh::open(client_config(loc)).await.expect("hostile session");
    let q = s
        .declare_queryable(key.to_string())
        .callback(move |q| {
            let k = q.key_expr().clone();
            let _ = zenoh::Wait::wait(q.reply(k, reply));
        })
        .await
        .unwrap();
    (s, q)
}

/// Every reply to `payload` on exactly `key`, from every queryable.
async fn all_replies(s: &zenoh::Session, key: &str, payload: &str) -> Vec<zenoh::query::Reply> {
    let rx = s
        .get(key)
        .payload(payload.to_string())
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .timeout(Duration::from_secs(3))
        .await
        .unwrap();
    let mut out = Vec::new();
    while let Ok(r) = rx.recv_async().await {
        out.push(r);
    }
    out
}

/// The liveliness events on `key`, with when they came.
async fn token_events(s: &zenoh::Session, key: &str) -> Arc<Mutex<Vec<(SampleKind, Instant)>>> {
    let ev: Arc<Mutex<Vec<(SampleKind, Instant)>>> = Default::default();
    let e = ev.clone();
    s.liveliness()
        .declare_subscriber(key.to_string())
        .history(true)
        .callback(move |x| e.lock().unwrap().push((x.kind(), Instant::now())))
        .background()
        .await
        .unwrap();
    ev
}

/// Stops `first` cleanly; its token must go (a Delete) within a second of its exit.
async fn stop_then_restart(first: Proc, events: &Arc<Mutex<Vec<(SampleKind, Instant)>>>, key: &str) {
    let (ok, _) = first.interrupt(Duration::from_secs(20));
    let exited = Instant::now();
    assert!(ok, "the first node did not stop cleanly");
    let gone = eventually(Duration::from_secs(3), || async {
        events.lock().unwrap().iter().find(|(k, _)| *k == SampleKind::Delete).map(|(_, t)| *t)
    })
    .await
    .unwrap_or_else(|| panic!("no Delete of the token on {key} after the node stopped: {:?}", events.lock().unwrap()));
    let after = gone.saturating_duration_since(exited);
    eprintln!("{key}: the token's Delete came {:.3} s after the process exited", after.as_secs_f64());
    assert!(after < Duration::from_secs(1), "the token outlived its node by {after:?}");
    // (The Delete usually precedes the exit: the node closes its session before it returns.)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_recorder_of_one_name_is_refused_and_ctl_refuses_two_replies() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = router_session().await;
    let rig = "one1";
    // Every node a client of one hub, as in the secure profile.
    let z = ["--mode", "client", "--connect", loc.as_str(), "--no-multicast-scouting"];
    let control = keys::recorder_control(rig, "rec");
    let events = token_events(&session, &control).await;
    let run = |out: &str, name: &'static str| -> Vec<String> {
        let mut v: Vec<String> =
            ["run", "--out", &d.join(out).to_string_lossy(), "--rig", rig, "--recorder", name].iter().map(|s| s.to_string()).collect();
        v.extend(z.iter().map(|s| s.to_string()));
        v
    };
    let a = run("a", "rec");
    let first = Proc::start("mocap-record", &a.iter().map(String::as_str).collect::<Vec<_>>(), d);
    eventually(Duration::from_secs(20), || query_json(&session, &control, Some("status")))
        .await
        .unwrap_or_else(|| panic!("the first recorder never answered; stderr:\n{}", first.stderr_text()));
    assert!(events.lock().unwrap().iter().any(|(k, _)| *k == SampleKind::Put), "the recorder holds no token on {control}");

    // The same rig and name, elsewhere on the network: refused, and nothing answers beside the first.
    let b = run("b", "rec");
    assert_refused("mocap-record", &b.iter().map(String::as_str).collect::<Vec<_>>(), &control, d);
    let replies = all_replies(&session, &control, "status").await;
    assert_eq!(replies.len(), 1, "{control} must be answered by one node");
    assert!(!d.join("b").exists() || std::fs::read_dir(d.join("b")).unwrap().next().is_none(), "the refused recorder wrote a session");
    // Another name on the same rig is another key: it starts.
    let c = run("c", "other");
    let other = Proc::start("mocap-record", &c.iter().map(String::as_str).collect::<Vec<_>>(), d);
    let ok = keys::recorder_control(rig, "other");
    eventually(Duration::from_secs(20), || query_json(&session, &ok, Some("status")))
        .await
        .unwrap_or_else(|| panic!("a recorder of another name did not start; stderr:\n{}", other.stderr_text()));

    // `mocap-record ctl` against two answering nodes: a hostile queryable on the exact control key.
    let hostile = hostile(&loc, &control, r#"{"ok":true,"recorder":"rec","recording":false,"hostile":true}"#).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut ctl = Proc::start(
        "mocap-record",
        &["ctl", "--rig", rig, "--recorder", "rec", "status", "--mode", "client", "--connect", &loc, "--no-multicast-scouting"],
        d,
    );
    let status = exits_by_itself(&mut ctl, Duration::from_secs(30)).expect("ctl did not finish");
    let err = ctl.stderr_text();
    assert!(!status.success(), "ctl took one of two replies as the answer; stderr:\n{err}");
    assert!(
        err.contains(&format!("two nodes answer {control}")) && err.contains("refusing to treat either reply as the answer"),
        "ctl's error must say two nodes answer the key; stderr:\n{err}"
    );
    // ctl --recorder '*' reaches the key by name too, and refuses the same way.
    let mut all =
        Proc::start("mocap-record", &["ctl", "--rig", rig, "status", "--mode", "client", "--connect", &loc, "--no-multicast-scouting"], d);
    let status = exits_by_itself(&mut all, Duration::from_secs(30)).expect("ctl '*' did not finish");
    assert!(!status.success() && all.stderr_text().contains(&format!("two nodes answer {control}")), "ctl '*': {}", all.stderr_text());
    // With the hostile node gone, the same ctl works (so the refusal above was about the double).
    drop(hostile);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut ctl = Proc::start(
        "mocap-record",
        &["ctl", "--rig", rig, "--recorder", "rec", "status", "--mode", "client", "--connect", &loc, "--no-multicast-scouting"],
        d,
    );
    let (ok_ctl, out) = ctl.wait_output(Duration::from_secs(30));
    assert!(ok_ctl && out.contains("\"recorder\": \"rec\""), "ctl with one node: {out}\n{}", ctl.stderr_text());

    // The name is free again once the first has stopped.
    stop_then_restart(first, &events, &control).await;
    let again = Proc::start("mocap-record", &b.iter().map(String::as_str).collect::<Vec<_>>(), d);
    eventually(Duration::from_secs(20), || query_json(&session, &control, Some("status")))
        .await
        .unwrap_or_else(|| panic!("a new recorder of the freed name did not start; stderr:\n{}", again.stderr_text()));
    assert_eq!(all_replies(&session, &control, "status").await.len(), 1);
    let (ok, _) = again.interrupt(Duration::from_secs(20));
    assert!(ok);
    drop(other);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_bridge_of_one_rig_is_refused_and_sou_watch_refuses_two_replies() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = router_session().await;
    let rig = "one2";
    let control = keys::bridge_control(rig);
    let events = token_events(&session, &control).await;
    let glob = format!("{}/ttySOU*", d.display());
    // Every node a client of one hub, as in the secure profile when zenohd is the hub.
    let args = ["--rig", rig, "--port", &glob, "--rescan", "0.2", "--mode", "client", "--connect", &loc, "--no-multicast-scouting"];
    let _sim = Proc::start("sou-sim", &["--count", "1", "--dir", d.to_str().unwrap(), "--duration", "90", "--boot", "0.2"], d);
    let first = Proc::start("sou-bridge", &args, d);
    let status_key = keys::bridge_status(rig);
    eventually(Duration::from_secs(20), || async {
        let s = query_json(&session, &status_key, None).await?;
        (s["sous"].as_array()?.len() == 1).then_some(())
    })
    .await
    .unwrap_or_else(|| panic!("the first bridge never delivered its unit; stderr:\n{}", first.stderr_text()));

    // A second bridge for the same rig (other ports, same network): refused.
    let other_glob = format!("{}/none/ttySOU*", d.display());
    let second = ["--rig", rig, "--port", &other_glob, "--rescan", "0.2", "--mode", "client", "--connect", &loc, "--no-multicast-scouting"];
    assert_refused("sou-bridge", &second, &control, d);
    assert_eq!(all_replies(&session, &status_key, "").await.len(), 1, "{status_key} must be answered by one bridge");
    let s = query_json(&session, &status_key, None).await.unwrap();
    assert_eq!(s["sous"].as_array().map(Vec::len), Some(1), "the first bridge lost its unit: {s}");

    // `sou-watch --control` with a hostile second queryable on the exact control key.
    let hostile = hostile(&loc, &control, r#"{"ok":true,"command":"calibration reload","hostile":true}"#).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let watch = |cmd: &[&str]| {
        let mut a = vec!["--rig", rig, "--mode", "client", "--connect", loc.as_str(), "--no-multicast-scouting"];
        a.extend_from_slice(cmd);
        let mut p = Proc::start("sou-watch", &a, d);
        let st = exits_by_itself(&mut p, Duration::from_secs(30)).expect("sou-watch did not finish");
        let mut out = String::new();
        if let Some(mut o) = p.child.stdout.take() {
            use std::io::Read;
            let _ = o.read_to_string(&mut out);
        }
        (st.success(), format!("{}\nstdout:\n{out}", p.stderr_text()))
    };
    let (ok, err) = watch(&["--control", "calibration reload"]);
    assert!(!ok, "sou-watch took one of two replies as the answer:\n{err}");
    assert!(err.contains(&format!("two nodes answer {control}")) && err.contains("refusing to treat either reply as the answer"), "{err}");
    // --query on the same exact key (how processors are commanded) refuses the same way.
    let (ok, err) = watch(&["--query", &control, "--payload", "calibration reload"]);
    assert!(!ok && err.contains(&format!("two nodes answer {control}")), "{err}");
    drop(hostile);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (ok, err) = watch(&["--status"]);
    assert!(ok, "sou-watch --status with one bridge: {err}");

    stop_then_restart(first, &events, &control).await;
    let again = Proc::start("sou-bridge", &args, d);
    eventually(Duration::from_secs(20), || async {
        let s = query_json(&session, &status_key, None).await?;
        (s["sous"].as_array()?.len() == 1).then_some(())
    })
    .await
    .unwrap_or_else(|| panic!("a new bridge for the freed rig did not start; stderr:\n{}", again.stderr_text()));
    let (ok, _) = again.interrupt(Duration::from_secs(20));
    assert!(ok);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_stream_processor_of_one_name_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = "one3";
    let prefix = format!("mocap/{rig}/smooth");
    let control = keys::processor_control(&prefix, "smooth");
    let events = token_events(&session, &control).await;
    let args = [
        "stream",
        "--rig",
        rig,
        "--output",
        &prefix,
        "--name",
        "smooth",
        "--rate",
        "50",
        "--connect",
        &loc,
        "--listen",
        "tcp/127.0.0.1:0",
        "--no-multicast-scouting",
    ];
    let first = Proc::start("mocap-process", &args, d);
    eventually(Duration::from_secs(20), || query_json(&session, &control, Some("status")))
        .await
        .unwrap_or_else(|| panic!("the first processor never answered; stderr:\n{}", first.stderr_text()));
    assert_refused("mocap-process", &args, &control, d);
    let replies = all_replies(&session, &control, "status").await;
    assert_eq!(replies.len(), 1, "{control} must be answered by one processor");
    // The same name under another prefix is another key.
    let other_prefix = format!("mocap/{rig}/other");
    let other_args = [
        "stream",
        "--rig",
        rig,
        "--output",
        &other_prefix,
        "--name",
        "smooth",
        "--rate",
        "50",
        "--connect",
        &loc,
        "--listen",
        "tcp/127.0.0.1:0",
        "--no-multicast-scouting",
    ];
    let other = Proc::start("mocap-process", &other_args, d);
    let ok = keys::processor_control(&other_prefix, "smooth");
    eventually(Duration::from_secs(20), || query_json(&session, &ok, Some("status")))
        .await
        .unwrap_or_else(|| panic!("a processor under another prefix did not start; stderr:\n{}", other.stderr_text()));

    stop_then_restart(first, &events, &control).await;
    let again = Proc::start("mocap-process", &args, d);
    eventually(Duration::from_secs(20), || query_json(&session, &control, Some("status")))
        .await
        .unwrap_or_else(|| panic!("a new processor of the freed name did not start; stderr:\n{}", again.stderr_text()));
    let (ok, _) = again.interrupt(Duration::from_secs(20));
    assert!(ok);
    drop(other);
}
