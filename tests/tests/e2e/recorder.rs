//! mocap-record against the real bridge: late start, remote control with two recorders, kill -9 and
//! repair, disk full, a lossy link with a blackout between two network namespaces, and raw-mode
//! units at full rate over a link that stalls.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use mocap_tests::{client_config, eventually, loopback_session, query_json, root_test_unavailable, sh, NetPair, Proc};
use mocap_wire::keys;

fn ctl(args: &[&str], d: &Path) -> (bool, serde_json::Value) {
    let mut p = Proc::start("mocap-record", args, d);
    let (ok, out) = p.wait_output(Duration::from_secs(90));
    // One reply per recorder, pretty-printed JSON objects one after another.
    let v = serde_json::Deserializer::from_str(&out).into_iter::<serde_json::Value>().next().and_then(Result::ok);
    (ok, v.unwrap_or(serde_json::Value::Null))
}

fn session_json(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("session.json")).unwrap()).unwrap()
}

fn verify(dir: &Path, d: &Path) -> (bool, String) {
    let mut p = Proc::start("mocap-record", &["verify", dir.to_str().unwrap()], d);
    p.wait_output(Duration::from_secs(60))
}

/// The bridge's log lines per SOU, in order (line k of an SOU is its seq k in this bridge run).
fn bridge_log(path: &Path) -> BTreeMap<String, Vec<String>> {
    let mut m: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for l in std::fs::read_to_string(path).unwrap().lines() {
        m.entry(l.split(',').nth(1).unwrap().to_string()).or_default().push(l.to_string());
    }
    m
}

/// The session's raw.csv rows per SOU.
fn session_rows(dir: &Path) -> BTreeMap<String, Vec<String>> {
    let mut m: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for l in std::fs::read_to_string(dir.join("raw.csv")).unwrap().lines().skip(1) {
        m.entry(l.split(',').nth(1).unwrap().to_string()).or_default().push(l.to_string());
    }
    m
}

/// Every sample the bridge logged between a stream's first and last seq is in the session, in
/// order, and session.json says nothing was lost.
pub(crate) fn assert_lossless(session: &Path, log: &Path) {
    let meta = session_json(session);
    // The bridge flushes its log every 0.5 s: wait until it covers the session.
    let need = |l: &BTreeMap<String, Vec<String>>| {
        meta["streams"]
            .as_array()
            .unwrap()
            .iter()
            .all(|s| l.get(s["sou"].as_str().unwrap()).map(|v| v.len() as u64).unwrap_or(0) > s["last_seq"].as_u64().unwrap())
    };
    let mut logged = bridge_log(log);
    for _ in 0..60 {
        if need(&logged) {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
        logged = bridge_log(log);
    }
    let rows = session_rows(session);
    let streams = meta["streams"].as_array().unwrap();
    assert!(!streams.is_empty(), "no streams: {meta}");
    for s in streams {
        let sou = s["sou"].as_str().unwrap();
        let (first, last) = (s["first_seq"].as_u64().unwrap() as usize, s["last_seq"].as_u64().unwrap() as usize);
        assert_eq!(s["lost"], 0, "{sou}: {s}");
        let want: Vec<String> = logged[sou][first..=last].to_vec();
        let mut got = rows[sou].clone();
        got.sort_by_key(|r| r.split(',').next().unwrap().parse::<u64>().unwrap());
        let mut want_sorted = want.clone();
        want_sorted.sort_by_key(|r| r.split(',').next().unwrap().parse::<u64>().unwrap());
        assert_eq!(
            got.len(),
            want.len(),
            "{sou}: session has {} rows, the bridge logged {} in seq {first}..={last}",
            got.len(),
            want.len()
        );
        assert_eq!(got, want_sorted, "{sou}: rows differ from the bridge's log");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn late_start_remote_control_two_recorders_kill9_and_repair() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = "rec1";
    let log = d.join("bridge.log");
    let _sim = Proc::start("sou-sim", &["--count", "3", "--dir", d.to_str().unwrap(), "--duration", "60", "--boot", "0.2"], d);
    let glob = format!("{}/ttySOU*", d.display());
    let _bridge = Proc::start(
        "sou-bridge",
        &[
            "--rig",
            rig,
            "--port",
            &glob,
            "--log",
            log.to_str().unwrap(),
            "--connect",
            &loc,
            "--listen",
            "tcp/127.0.0.1:0",
            "--no-multicast-scouting",
            "--rescan",
            "0.2",
        ],
        d,
    );
    let status_key = keys::bridge_status(rig);
    let up = eventually(Duration::from_secs(20), || async {
        let s = query_json(&session, &status_key, None).await?;
        (s["sous"].as_array()?.len() == 3).then_some(())
    })
    .await;
    assert!(up.is_some(), "bridge never delivered 3 SOUs");
    // Data has been flowing for a while when the recorders come up.
    tokio::time::sleep(Duration::from_secs(4)).await;
    let z = ["--connect", loc.as_str(), "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting"];
    let out_lap = d.join("lap");
    let out_pi = d.join("pi");
    let mut lap_args = vec!["run", "--out", out_lap.to_str().unwrap(), "--rig", rig, "--recorder", "lap"];
    lap_args.extend_from_slice(&z);
    let lap = Proc::start("mocap-record", &lap_args, d);
    let mut pi_args = vec!["run", "--out", out_pi.to_str().unwrap(), "--rig", rig, "--recorder", "pi"];
    pi_args.extend_from_slice(&z);
    let mut pi = Proc::start("mocap-record", &pi_args, d);
    let c = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = vec!["ctl".into(), "--rig".into(), rig.into()];
        v.extend(extra.iter().map(|s| s.to_string()));
        v.extend(["--connect", loc.as_str(), "--no-multicast-scouting"].iter().map(|s| s.to_string()));
        v
    };
    let run = |args: Vec<String>| {
        let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
        ctl(&a, d)
    };
    // Both recorders answer status for themselves.
    let st = eventually(Duration::from_secs(20), || async {
        let (ok, v) = run(c(&["--recorder", "pi", "status"]));
        (ok && v["recorder"] == "pi").then_some(v)
    })
    .await
    .expect("recorder pi never answered");
    assert_eq!(st["recording"], false);
    // Start lap's session while data flows; the bridge's seqs just before and after bound its start.
    let before = query_json(&session, &status_key, None).await.unwrap();
    let (ok, r) = run(c(&["--recorder", "lap", "start", "walk01"]));
    assert!(ok, "start failed: {r}");
    let after = query_json(&session, &status_key, None).await.unwrap();
    let (ok, r) = run(c(&["--recorder", "lap", "start", "again"]));
    assert!(!ok && r["error"].as_str().unwrap().contains("already recording"), "{r}");
    let (ok, r) = run(c(&["--recorder", "pi", "start", "walk01"]));
    assert!(ok && r["session"] == "walk01", "{r}");
    tokio::time::sleep(Duration::from_secs(2)).await;
    let (ok, r) = run(c(&["--recorder", "lap", "mark", "jump", "now"]));
    assert!(ok, "{r}");
    // Undecodable payloads on a sample key are counted, logged and not written.
    for junk in [&b"\x01\x02garbage"[..], &b""[..], &[0xffu8; 40][..]] {
        session.put(keys::sou(rig, "N9"), junk.to_vec()).await.unwrap();
    }
    tokio::time::sleep(Duration::from_secs(2)).await;
    let (ok, r) = run(c(&["--recorder", "lap", "stop"]));
    assert!(ok, "stop failed: {r}");
    assert_eq!(r["lost"], 0, "{r}");
    assert!(r["summary"].as_str().unwrap().starts_with("Time Frame: "), "{r}");
    // pi is still recording: only lap stopped.
    let (_, st) = run(c(&["--recorder", "pi", "status"]));
    assert_eq!(st["recording"], true, "{st}");

    let s1 = out_lap.join("walk01");
    let meta = session_json(&s1);
    assert_eq!(meta["status"], "stopped");
    assert_eq!(meta["annotations"][0]["text"], "jump now");
    assert_eq!(meta["undecodable"], 3, "{meta}");
    assert_eq!(meta["sous"], serde_json::json!(["N0", "N1", "N2"]));
    for s in meta["streams"].as_array().unwrap() {
        let sou = s["sou"].as_str().unwrap();
        let next =
            |st: &serde_json::Value| st["sous"].as_array().unwrap().iter().find(|x| x["sou"] == sou).unwrap()["next_seq"].as_u64().unwrap();
        let first = s["first_seq"].as_u64().unwrap();
        assert!(
            next(&before) <= first && first <= next(&after),
            "{sou}: session starts at {first}, asked between {} and {}",
            next(&before),
            next(&after)
        );
    }
    let (ok, out) = verify(&s1, d);
    assert!(ok, "verify failed:\n{out}");
    assert_lossless(&s1, &log);

    // kill -9 the second recorder mid-session: verify accepts what was written; repair settles it.
    tokio::time::sleep(Duration::from_secs(1)).await;
    pi.signal(nix::sys::signal::Signal::SIGKILL);
    let _ = pi.wait_output(Duration::from_secs(5));
    let s2 = out_pi.join("walk01");
    let (ok, out) = verify(&s2, d);
    assert!(ok, "verify rejected a killed session:\n{out}");
    assert!(out.contains("not closed cleanly"), "{out}");
    let mut rep = Proc::start("mocap-record", &["repair", s2.to_str().unwrap()], d);
    let (ok, out) = rep.wait_output(Duration::from_secs(60));
    assert!(ok, "repair failed: {out}");
    let (ok, out) = verify(&s2, d);
    assert!(ok && !out.contains("warning"), "verify after repair:\n{out}");
    let repaired = session_json(&s2);
    assert!(repaired["status"].as_str().unwrap().starts_with("repaired"));
    let n: u64 = repaired["streams"].as_array().unwrap().iter().map(|s| s["received"].as_u64().unwrap()).sum();
    assert!(n > 100, "repair kept only {n} samples");
    // A restarted recorder never overwrites a session.
    let mut again = vec!["run", "--out", out_pi.to_str().unwrap(), "--rig", rig, "--recorder", "pi", "--name", "walk01"];
    again.extend_from_slice(&z);
    let pi2 = Proc::start("mocap-record", &again, d);
    tokio::time::sleep(Duration::from_secs(2)).await;
    let (ok, _) = pi2.interrupt(Duration::from_secs(30));
    assert!(ok);
    assert!(out_pi.join("walk01-2").join("session.json").exists());
    assert_eq!(session_json(&s2)["status"], repaired["status"], "the old session was touched");
    drop(lap);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn disk_full_closes_the_session_cleanly() {
    if let Some(why) = root_test_unavailable(&["mount"]) {
        println!("SKIPPED disk_full_closes_the_session_cleanly: {why}");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let small = d.join("small");
    std::fs::create_dir(&small).unwrap();
    sh(&["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", small.to_str().unwrap()]);
    struct Unmount(std::path::PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = std::process::Command::new("umount").arg(&self.0).output();
        }
    }
    let _u = Unmount(small.clone());
    let (session, loc) = loopback_session().await;
    let rig = "full1";
    let _sim =
        Proc::start("sou-sim", &["--count", "6", "--rate", "100", "--dir", d.to_str().unwrap(), "--duration", "40", "--boot", "0.1"], d);
    let glob = format!("{}/ttySOU*", d.display());
    let _bridge = Proc::start(
        "sou-bridge",
        &["--rig", rig, "--port", &glob, "--connect", &loc, "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting", "--rescan", "0.2"],
        d,
    );
    let status_key = keys::bridge_status(rig);
    assert!(eventually(Duration::from_secs(20), || query_json(&session, &status_key, None)).await.is_some());
    let mut rec = Proc::start(
        "mocap-record",
        &[
            "run",
            "--out",
            small.to_str().unwrap(),
            "--rig",
            rig,
            "--recorder",
            "full",
            "--name",
            "big",
            "--connect",
            &loc,
            "--listen",
            "tcp/127.0.0.1:0",
            "--no-multicast-scouting",
        ],
        d,
    );
    // 96 KiB fill up within seconds at 600 samples/s; the recorder closes the session and goes on.
    let s = small.join("big");
    let status = || -> Option<String> {
        let text = std::fs::read_to_string(s.join("session.json")).ok()?;
        let v: serde_json::Value = serde_json::from_str(&text).ok()?;
        v["status"].as_str().filter(|st| st.starts_with("failed")).map(|st| st.to_string())
    };
    let noticed = eventually(Duration::from_secs(30), || async {
        (status().is_some() || rec.stderr_text().contains("closed after a write error")).then_some(())
    })
    .await;
    assert!(noticed.is_some(), "the recorder never noticed the full disk:\n{}", rec.stderr_text());
    let failed = status();
    let stderr = rec.stderr_text();
    let (ok, _) = rec.wait_output(Duration::from_millis(10));
    let _ = ok;
    match failed {
        Some(st) => assert!(st.contains("No space left") || st.contains("space"), "{st}"),
        // session.json itself could not be rewritten on the full disk: the error must be in the log.
        None => assert!(stderr.contains("No space left"), "no clear disk-full error:\n{stderr}"),
    }
    assert!(stderr.contains("No space left"), "{stderr}");
    let (ok, out) = verify(&s, d);
    assert!(ok, "verify rejected what was written before the disk filled:\n{out}");
}

/// The Wi-Fi picture across two network namespaces: sou-sim and sou-bridge (with its safety log)
/// in `net.a`, a recorder `laptop` in `net.b` recording session `name` from the bridge across the link.
struct OverLink {
    rig: &'static str,
    log: std::path::PathBuf,
    session: std::path::PathBuf,
    bridge_ep: String,
    rec_ep: String,
    bridge: Proc,
    rec: Proc,
    sim: Proc,
}

impl OverLink {
    /// Starts it; `sim` are sou-sim's arguments after `--dir`, `port` the glob's suffix (a baud rate).
    /// Returns once the session has started.
    fn start(net: &NetPair, d: &Path, rig: &'static str, sim: &[&str], port: &str, name: &str, stop_timeout: &str) -> OverLink {
        let log = d.join("bridge.log");
        let bridge_ep = format!("tcp/{}:7447", net.ip_a);
        let mut sim_args = vec!["--dir", d.to_str().unwrap()];
        sim_args.extend_from_slice(sim);
        let sim = Proc::start_in(Some(&net.a), "sou-sim", &sim_args, d);
        let glob = format!("{}/ttySOU*{port}", d.display());
        let bridge = Proc::start_in(
            Some(&net.a),
            "sou-bridge",
            &[
                "--rig",
                rig,
                "--port",
                &glob,
                "--log",
                log.to_str().unwrap(),
                "--listen",
                &bridge_ep,
                "--no-multicast-scouting",
                "--rescan",
                "0.2",
            ],
            d,
        );
        std::thread::sleep(Duration::from_secs(2));
        let out = d.join("sessions");
        let rec_ep = format!("tcp/{}:7448", net.ip_b);
        let rec = Proc::start_in(
            Some(&net.b),
            "mocap-record",
            &[
                "run",
                "--out",
                out.to_str().unwrap(),
                "--rig",
                rig,
                "--recorder",
                "laptop",
                "--name",
                name,
                "--connect",
                &bridge_ep,
                "--listen",
                &rec_ep,
                "--no-multicast-scouting",
                "--stop-timeout",
                stop_timeout,
            ],
            d,
        );
        let session = out.join(name);
        let started = (0..100).any(|_| {
            std::thread::sleep(Duration::from_millis(100));
            session.join("session.json").exists()
        });
        assert!(started, "session did not start: {}", rec.stderr_text());
        OverLink { rig, log, session, bridge_ep, rec_ep, bridge, rec, sim }
    }

    /// `mocap-record ctl stop` from the recorder's side; its reply.
    fn stop(&self, net: &NetPair, d: &Path, within: Duration) -> String {
        let mut stop = Proc::start_in(
            Some(&net.b),
            "mocap-record",
            &["ctl", "--rig", self.rig, "--recorder", "laptop", "stop", "--connect", &self.rec_ep, "--no-multicast-scouting"],
            d,
        );
        let (ok, reply) = stop.wait_output(within);
        assert!(ok, "ctl stop failed: {reply}\n{}", stop.stderr_text());
        reply
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lossy_link_with_blackout_loses_nothing() {
    if let Some(why) = root_test_unavailable(&["ip", "nft"]) {
        println!("SKIPPED lossy_link_with_blackout_loses_nothing: {why}");
        return;
    }
    let _one_at_a_time = crate::full_rate().await;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let net = NetPair::new("rec");
    let link = OverLink::start(&net, d, "wifi", &["--count", "6", "--duration", "60", "--boot", "0.2"], "", "lossy", "30");
    let s = link.session.clone();
    std::thread::sleep(Duration::from_secs(2));
    net.loss(20);
    std::thread::sleep(Duration::from_secs(8));
    // Longer than Zenoh's 10 s lease: the session drops and must reconnect and recover.
    net.loss(100);
    std::thread::sleep(Duration::from_secs(12));
    net.loss(20);
    std::thread::sleep(Duration::from_secs(5));
    net.loss(0);
    std::thread::sleep(Duration::from_secs(3));
    let reply = link.stop(&net, d, Duration::from_secs(90));
    let meta = session_json(&s);
    assert_eq!(meta["status"], "stopped", "{meta}");
    let recovered: u64 = meta["streams"].as_array().unwrap().iter().map(|x| x["recovered"].as_u64().unwrap()).sum();
    println!(
        "lossy link: recovered {recovered} samples; {}",
        reply.lines().filter(|l| l.contains("received") || l.contains("lost")).collect::<Vec<_>>().join(" ")
    );
    // No assertion on `recovered`: over TCP the blackout's samples usually arrive late but in order
    // (nothing to recover); what must hold is that nothing is lost, checked below against the log.
    let (ok, v) = verify(&s, d);
    assert!(ok, "verify:\n{v}");
    let OverLink { bridge, log, rec, .. } = link;
    let (ok, _) = bridge.interrupt(Duration::from_secs(15));
    assert!(ok, "bridge did not stop cleanly");
    assert_lossless(&s, &log);
    drop(rec);
}

/// Raw-mode units at their full rate over a link that stalls: 6 v3 units × 200 frames/s (2,400 puts/s,
/// raw frames and fused samples, all recorded across the link) while the link drops 90 % of its
/// packets and then everything for longer than Zenoh's lease. The bridge puts from its port tasks,
/// so a put must never make them fall behind the serial ports: its safety log keeps the units' rate
/// throughout, no frame goes missing between a unit and the bridge (frames a starved simulator drops
/// for running late excepted: see the end), and the recorder loses nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_link_never_slows_the_bridge_reading_raw_units() {
    if let Some(why) = root_test_unavailable(&["ip", "nft"]) {
        println!("SKIPPED a_stalled_link_never_slows_the_bridge_reading_raw_units: {why}");
        return;
    }
    let _one_at_a_time = crate::full_rate().await;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let net = NetPair::new("stall");
    let link = OverLink::start(
        &net,
        d,
        "stall",
        &["--count", "6", "--rate", "200", "--format", "v3", "--duration", "90", "--boot", "0.2"],
        "@500000",
        "stall",
        "60",
    );
    let (rig, log, bridge_ep, s) = (link.rig, &link.log, &link.bridge_ep, link.session.clone());
    std::thread::sleep(Duration::from_secs(2));
    let lines = || std::fs::read_to_string(log).map(|t| t.lines().count()).unwrap_or(0);
    let (l0, t0) = (lines(), std::time::Instant::now());
    net.loss(90);
    std::thread::sleep(Duration::from_secs(8));
    net.loss(100);
    std::thread::sleep(Duration::from_secs(14));
    let (l1, t1) = (lines(), std::time::Instant::now());
    net.loss(0);
    // The log is flushed every 0.5 s: the count may trail by that much.
    let rate = (l1 - l0) as f64 / (t1 - t0).as_secs_f64();
    assert!(rate > 0.93 * 1200.0, "the bridge logged {rate:.0} frames/s while the link stalled, the units send 1,200/s");
    std::thread::sleep(Duration::from_secs(8));
    let mut status = Proc::start_in(
        Some(&net.a),
        "sou-watch",
        &["--rig", rig, "--status", "--connect", bridge_ep, "--mode", "client", "--no-multicast-scouting"],
        d,
    );
    let (ok, text) = status.wait_output(Duration::from_secs(20));
    assert!(ok, "sou-watch --status: {text}");
    let st: serde_json::Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("status JSON: {e}: {text}"));
    let sous = st["sous"].as_array().unwrap();
    assert_eq!(sous.len(), 6, "{st}");
    assert_eq!(st["publish_overflow"], 0, "{st}");
    let t_stop = std::time::Instant::now();
    link.stop(&net, d, Duration::from_secs(240));
    println!("stop took {:.1} s", t_stop.elapsed().as_secs_f64());
    let meta = session_json(&s);
    assert_eq!(meta["status"], "stopped", "{meta}");
    let streams = meta["streams"].as_array().unwrap();
    assert_eq!(streams.len(), 12, "6 units × (raw, sou): {meta}");
    for x in streams {
        let span = x["last_seq"].as_u64().unwrap() - x["first_seq"].as_u64().unwrap() + 1;
        assert!(x["lost"] == 0 && x["received"].as_u64() == Some(span) && span > 30 * 200, "{x}");
    }
    println!(
        "stalled link: {rate:.0} frames/s logged during the stall; recovered {}",
        streams.iter().map(|x| x["recovered"].as_u64().unwrap()).sum::<u64>()
    );
    let (ok, v) = verify(&s, d);
    assert!(ok, "verify:\n{v}");
    // No frame was lost between unit and bridge: every gap the bridge saw in a unit's counter. Two
    // exceptions are not the bridge's, and the simulator counts both: when this machine starves
    // it, it drops the frames it is over 250 ms late for (as an overrun unit would: `late`); and
    // when the bridge opens a port after its buffer (≈ 19 KB, 1.7 s of frames) filled, the frames
    // dropped before the open are a gap after the buffered ones it then reads (`unheard_runs`,
    // one gap each; a real adapter's FIFO does the same). A gap beyond those (the bridge not
    // reading an open port) fails.
    let OverLink { bridge, rec, sim, .. } = link;
    let (_, report) = sim.interrupt(Duration::from_secs(15));
    let lost = lost_between_units_and_bridge(sous, &report);
    assert!(lost.is_empty(), "frames lost between the units and the bridge: {lost:?}");
    let (ok, _) = bridge.interrupt(Duration::from_secs(15));
    assert!(ok, "bridge did not stop cleanly");
    drop(rec);
}

/// The units (of a bridge status's `sous`) whose frames went missing between unit and bridge,
/// described, with sou-sim's `report`: each gap the bridge saw in a unit's counter holds at least
/// one frame the unit dropped, and only the drops the simulator explains are excused (see the test
/// above: `late` on a starved machine, one gap per `unheard_runs` stretch before a port's open).
fn lost_between_units_and_bridge(sous: &[serde_json::Value], report: &str) -> Vec<String> {
    let reports: Vec<serde_json::Value> = serde_json::from_str(report.trim()).unwrap_or_else(|e| panic!("sou-sim's report: {e}: {report}"));
    let mut lost = Vec::new();
    for u in sous {
        let sou = u["sou"].as_str().unwrap();
        let r = reports.iter().find(|r| r["sou"] == sou).unwrap_or_else(|| panic!("no sou-sim report for {sou}: {report}"));
        let gaps = u["device_seq_gaps"].as_u64().unwrap();
        let (dropped, late) = (r["dropped"].as_u64().unwrap(), r["late"].as_u64().unwrap());
        let (unheard, runs) = (r["unheard"].as_u64().unwrap(), r["unheard_runs"].as_u64().unwrap());
        println!("{sou}: the simulator dropped {dropped} frames ({late} late, starved; {unheard} before the bridge opened the port); the bridge saw {gaps} gaps");
        if gaps > late + runs {
            lost.push(format!(
                "{sou}: the bridge saw {gaps} gaps in the unit's frames; the simulator dropped {dropped}, {late} of them late, {unheard} before the port was open ({runs} stretches): {u}"
            ));
        }
    }
    lost
}

/// 6 v3 units at 200 Hz (`sou-sim` for `seconds`) into a bridge listening on loopback, for the tests
/// that stall one of its links; `bridge_args` are added to the bridge's command line.
struct UnitsAtFullRate {
    sim: Proc,
    bridge: Proc,
    ep: String,
    /// The bridge's Table 4 log: one line per frame it read.
    log: std::path::PathBuf,
}

impl UnitsAtFullRate {
    fn start(rig: &str, seconds: u32, bridge_args: &[&str], d: &Path) -> UnitsAtFullRate {
        let ep = format!("tcp/127.0.0.1:{}", mocap_tests::unused_port());
        let sim = Proc::start(
            "sou-sim",
            &[
                "--dir",
                d.to_str().unwrap(),
                "--count",
                "6",
                "--rate",
                "200",
                "--format",
                "v3",
                "--duration",
                &seconds.to_string(),
                "--boot",
                "0.2",
            ],
            d,
        );
        let glob = format!("{}/ttySOU*@500000", d.display());
        let log = d.join("bridge.log");
        let mut args = vec![
            "--rig",
            rig,
            "--port",
            &glob,
            "--log",
            log.to_str().unwrap(),
            "--listen",
            &ep,
            "--no-multicast-scouting",
            "--rescan",
            "0.2",
        ];
        args.extend_from_slice(bridge_args);
        let bridge = Proc::start("sou-bridge", &args, d);
        UnitsAtFullRate { sim, bridge, ep, log }
    }

    /// A client session whose socket's receive buffer is 64 KB (no autotuning): once it stops
    /// reading, the bridge's side of its link backs up after 64 KB, not 32 MB. Returned with the
    /// bridge's status once all 6 units are in it.
    async fn slow_reader(&self, rig: &str) -> (zenoh::Session, serde_json::Value) {
        let mut config = client_config(&self.ep);
        config.insert_json5("transport/link/tcp/so_rcvbuf", "65536").unwrap();
        let s = eventually(Duration::from_secs(20), || async { zenoh::open(config.clone()).await.ok() })
            .await
            .expect("a client session to the bridge");
        let status =
            eventually(Duration::from_secs(20), || {
                let s = s.clone();
                async move {
                    query_json(&s, &keys::bridge_status(rig), None).await.filter(|v| v["sous"].as_array().is_some_and(|a| a.len() == 6))
                }
            })
            .await
            .expect("the bridge's status with 6 units");
        (s, status)
    }

    /// Stops units and bridge (the bridge must stop cleanly) and returns the units whose frames
    /// went missing between unit and bridge ([`lost_between_units_and_bridge`]).
    fn stop(self, rig: &str, d: &Path) -> Vec<String> {
        let mut watch =
            Proc::start("sou-watch", &["--rig", rig, "--status", "--connect", &self.ep, "--mode", "client", "--no-multicast-scouting"], d);
        let (ok, text) = watch.wait_output(Duration::from_secs(20));
        assert!(ok, "sou-watch --status: {text}");
        let st: serde_json::Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("status JSON: {e}: {text}"));
        let (_, report) = self.sim.interrupt(Duration::from_secs(15));
        let lost = lost_between_units_and_bridge(st["sous"].as_array().unwrap(), &report);
        let (ok, _) = self.bridge.interrupt(Duration::from_secs(15));
        assert!(ok, "bridge did not stop cleanly");
        lost
    }
}

/// History queries from a querier that has stopped reading its link (its Zenoh receive thread
/// frozen, its socket's buffer small), while its queries still arrive: each page's replies fill the
/// bridge's side of the link and then wait, up to Zenoh's `wait_before_close` a reply (a reply
/// carries its query's `Block`). The bridge answers queries on threads of its own, so its ports are
/// read on throughout: 6 v3 units at their full rate lose no frame between unit and bridge. (On the
/// port tasks' threads, each such wait stopped the ports there for seconds, longer than a pty's
/// 1.7 s of buffered frames.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn history_queries_over_a_stalled_link_never_stall_a_port() {
    queries_over_a_stalled_link(false).await;
}

/// The same with the streams' caches queried instead (`<key>/@adv/**`, as zenoh-ext's recovery
/// asks). zenoh-ext's own cache, which the bridge used until 2026-12-18, sent its whole answer
/// inside a lock every put on that stream took, so a reply waiting on the stalled link held up the
/// port that put (631–668 frames lost a unit with Zenoh's 5 s wait). The bridge now answers these
/// itself with no lock held (publish.rs), and its port tasks run on Zenoh's transmit thread, where
/// any wait of theirs would stop every port and every link's writer: this is the test of both.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cache_queries_over_a_stalled_link_never_stall_a_port() {
    queries_over_a_stalled_link(true).await;
}

/// 6 v3 units at full rate into a bridge; a client of it, subscribed to every stream, keeps asking
/// for whole pages of every stream's history (or, with `cache`, zenoh-ext's whole cache) while it
/// reads nothing for 8 s; then no frame may be missing between unit and bridge.
///
/// Why a querier that stops reading, and not one whose link drops the bridge's packets (nftables,
/// an earlier version): with the bridge's packets dropped, its TCP acknowledgements are dropped
/// too, so the querier's TCP stops sending after its first window and no later query arrives
/// (`ss` showed the bridge receiving 416 bytes in 8 s), while the bridge's 4 MB socket buffer held
/// every reply to those few: the cache variant tested nothing. A querier that does not read keeps
/// sending (its acknowledgements flow) and its replies back up into the bridge's queue.
async fn queries_over_a_stalled_link(cache: bool) {
    use std::sync::atomic::{AtomicBool, Ordering};
    use zenoh::query::{ConsolidationMode, ReplyKeyExpr};
    let _one_at_a_time = crate::full_rate().await;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let rig = "qstall";
    let units = UnitsAtFullRate::start(rig, 45, &[], d);
    let (ep, log) = (units.ep.clone(), units.log.clone());
    // The bridge's replies back up after 64 KB.
    let (s, status) = units.slow_reader(rig).await;
    // Every stream, so the link carries the bridge's full load, as a recorder's does. While
    // `frozen`, the callback holds the thread that reads this link: the client reads nothing more.
    let frozen = std::sync::Arc::new(AtomicBool::new(false));
    // Set once a sample arrived while frozen: the receive thread really was held (else the test
    // would pass without any stall).
    let held = std::sync::Arc::new(AtomicBool::new(false));
    let (f, h) = (frozen.clone(), held.clone());
    let _all = s
        .declare_subscriber(format!("mocap/{rig}/**"))
        .callback(move |_| {
            while f.load(Ordering::Relaxed) {
                h.store(true, Ordering::Relaxed);
                std::thread::sleep(Duration::from_millis(5));
            }
        })
        .await
        .unwrap();
    let epoch = status["epoch"].as_u64().unwrap();
    let sous: Vec<String> = status["sous"].as_array().unwrap().iter().map(|u| u["sou"].as_str().unwrap().to_string()).collect();
    tokio::time::sleep(Duration::from_secs(2)).await;
    let lines = || std::fs::read_to_string(&log).map(|t| t.lines().count()).unwrap_or(0);
    let (l0, t0) = (lines(), std::time::Instant::now());
    frozen.store(true, Ordering::Relaxed);
    let mut asked = 0;
    // Shorter than Zenoh's 10 s lease.
    while t0.elapsed() < Duration::from_secs(8) {
        for sou in &sous {
            let selectors = match cache {
                false => [keys::bridge_history(rig, sou), keys::bridge_raw_history(rig, sou)]
                    .map(|k| format!("{k}?epoch={epoch};from=0;to=100000000")),
                true => [keys::sou(rig, sou), keys::raw(rig, sou)].map(|k| format!("{k}/@adv/**")),
            };
            for sel in selectors {
                // Fire and forget: the replies cannot reach us while frozen. (A cache replies on
                // the stream's own key, as zenoh-ext's recovery accepts.)
                let _ = s
                    .get(sel)
                    .accept_replies(ReplyKeyExpr::Any)
                    .consolidation(ConsolidationMode::None)
                    .timeout(Duration::from_millis(500))
                    .await;
                asked += 1;
            }
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    frozen.store(false, Ordering::Relaxed);
    assert!(held.load(Ordering::Relaxed), "no sample reached the querier while frozen: its link never stalled");
    let (l1, t1) = (lines(), std::time::Instant::now());
    let rate = (l1 - l0) as f64 / (t1 - t0).as_secs_f64();
    tokio::time::sleep(Duration::from_secs(6)).await;
    // Positive control: what was asked for during the stall answers in full over a new link (the
    // bridge may have closed the stalled one).
    let s = zenoh::open(client_config(&ep)).await.expect("a second client session to the bridge");
    let control = match cache {
        false => format!("{}?epoch={epoch};from=0;to=100000000", keys::bridge_history(rig, &sous[0])),
        true => format!("{}/@adv/**", keys::sou(rig, &sous[0])),
    };
    let got = s
        .get(control.clone())
        .accept_replies(ReplyKeyExpr::Any)
        .consolidation(ConsolidationMode::None)
        .timeout(Duration::from_secs(5))
        .await
        .unwrap();
    let mut answers = 0;
    while let Ok(r) = got.recv_async().await {
        answers += usize::from(r.result().is_ok());
    }
    println!("{control}: {answers} replies over a healthy link; {asked} queries sent while the first link was stalled");
    assert!(answers > 500, "{control}: {answers} replies after the stall (positive control)");
    let lost = units.stop(rig, d);
    println!("stalled querier: the bridge logged {rate:.0} frames/s");
    assert!(lost.is_empty(), "frames lost between the units and the bridge while a querier's link stalled: {lost:?}");
    assert!(rate > 0.93 * 1200.0, "the bridge logged {rate:.0} frames/s while a querier's link stalled, the units send 1,200/s");
}

/// What a third-party user with zenoh-ext's recovery (`AdvancedSubscriber`, `RecoveryConfig`) gets
/// from the bridge's caches (issue 2: "so subscribers can recover gaps"; the bridge serves
/// zenoh-ext's advanced-publisher protocol itself, publish.rs, so this is its compatibility test): every
/// sample its congested link dropped, back, in order, with no miss reported. The link congests for
/// real: the subscriber's session stops reading for 6 s (a callback holds its receive thread; its
/// socket buffer is 64 KB) while the bridge, whose own send buffer is 64 KB too (`--config`), puts
/// 2,400 samples/s with `CongestionControl::Drop`. A plain subscriber on the same session is the
/// positive control: it must see the gap. And the recovery's cache replies, answered while the
/// ports put on Zenoh's transmit thread, must not cost a frame between units and bridge.
///
/// Recovery by `periodic_queries`, not `heartbeat()`: with `heartbeat()` zenoh-ext 1.10.2 reported
/// 936–945 of the ~1,020 dropped samples missed in 3 runs of 3, although the cache held every one
/// of them (a query after the test got them all). A heartbeat sent before the drops began arrives
/// after them; it asks only up to its own sequence number, and when that query ends,
/// `flush_sequenced_source` declares everything between it and the live samples waiting behind it
/// missed, never asked for. A periodic query asks from the last delivered sample on, unbounded.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_advanced_subscriber_recovers_what_a_congested_link_dropped() {
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    use std::sync::{Arc, Mutex};
    use zenoh_ext::{AdvancedSubscriberBuilderExt, RecoveryConfig};
    let _one_at_a_time = crate::full_rate().await;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let rig = "advrec";
    let cfg = d.join("bridge.json5");
    // The bridge's send buffer small (no autotuning to 4 MB): its queue fills within a second.
    std::fs::write(&cfg, "{ transport: { link: { tcp: { so_sndbuf: 65536 } } } }").unwrap();
    let units = UnitsAtFullRate::start(rig, 50, &["--config", cfg.to_str().unwrap()], d);
    let (s, status) = units.slow_reader(rig).await;
    let sou = status["sous"][0]["sou"].as_str().unwrap().to_string();
    let key = keys::sou(rig, &sou);
    let seq_of =
        |sample: &zenoh::sample::Sample| mocap_wire::decode::<mocap_wire::SouSample>(&sample.payload().to_bytes()).ok().map(|x| x.seq);
    // The plain subscriber takes every stream (the link carries the bridge's full load) and, while
    // `frozen`, holds the thread that reads this link.
    let frozen = Arc::new(AtomicBool::new(false));
    let plain: Arc<Mutex<Vec<u64>>> = Default::default();
    let (f, p, k) = (frozen.clone(), plain.clone(), key.clone());
    let _all = s
        .declare_subscriber(format!("mocap/{rig}/**"))
        .callback(move |x| {
            if x.key_expr().as_str() == k {
                if let Some(seq) = seq_of(&x) {
                    p.lock().unwrap().push(seq);
                }
            }
            while f.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(5));
            }
        })
        .await
        .unwrap();
    let advanced: Arc<Mutex<Vec<u64>>> = Default::default();
    let a = advanced.clone();
    let sub = s
        .declare_subscriber(key.clone())
        .recovery(RecoveryConfig::default().periodic_queries(Duration::from_secs(1)))
        .query_timeout(Duration::from_secs(10))
        .callback(move |x| {
            if let Some(seq) = seq_of(&x) {
                a.lock().unwrap().push(seq);
            }
        })
        .await
        .expect("an AdvancedSubscriber with recovery");
    let missed = Arc::new(AtomicU64::new(0));
    let m = missed.clone();
    let _misses = sub
        .sample_miss_listener()
        .callback(move |miss| {
            m.fetch_add(u64::from(miss.nb()), Ordering::Relaxed);
        })
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_secs(3)).await;
    frozen.store(true, Ordering::Relaxed);
    tokio::time::sleep(Duration::from_secs(6)).await;
    frozen.store(false, Ordering::Relaxed);
    tokio::time::sleep(Duration::from_secs(12)).await;
    let (plain, advanced) = (plain.lock().unwrap().clone(), advanced.lock().unwrap().clone());
    // The largest hole in what the plain subscriber saw: the congested link's drops.
    let (hole_from, hole) = plain.windows(2).map(|w| (w[0] + 1, w[1].saturating_sub(w[0] + 1))).max_by_key(|h| h.1).unwrap_or((0, 0));
    println!(
        "advanced subscriber on {key}: plain subscriber {} samples, largest hole {hole} from seq {hole_from}; advanced {} samples ({}..={}), {} missed",
        plain.len(), advanced.len(), advanced.first().unwrap_or(&0), advanced.last().unwrap_or(&0), missed.load(Ordering::Relaxed)
    );
    assert!(hole >= 200, "the congested link dropped {hole} consecutive samples of {key} (positive control: the test congests nothing)");
    let breaks: Vec<(u64, u64)> = advanced.windows(2).filter(|w| w[1] != w[0] + 1).map(|w| (w[0], w[1])).take(5).collect();
    assert!(breaks.is_empty(), "the AdvancedSubscriber delivered {key} with breaks {breaks:?} (first of them)");
    assert!(
        advanced.first().is_some_and(|&f| f < hole_from) && advanced.last().is_some_and(|&l| l >= hole_from + hole),
        "the AdvancedSubscriber's samples do not span the hole at {hole_from} (+{hole})"
    );
    assert_eq!(missed.load(Ordering::Relaxed), 0, "misses reported by the AdvancedSubscriber");
    drop(sub);
    let lost = units.stop(rig, d);
    assert!(lost.is_empty(), "frames lost between the units and the bridge while an AdvancedSubscriber recovered: {lost:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unwritable_output_directory_is_a_clear_error() {
    if let Some(why) = root_test_unavailable(&["mount"]) {
        println!("SKIPPED an_unwritable_output_directory_is_a_clear_error: {why}");
        return;
    }
    // Root ignores file modes, so a read-only mount stands in for "permission denied".
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ro = d.join("ro");
    std::fs::create_dir(&ro).unwrap();
    sh(&["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", ro.to_str().unwrap()]);
    let (_session, loc) = loopback_session().await;
    let mut rec = Proc::start(
        "mocap-record",
        &[
            "run",
            "--out",
            ro.to_str().unwrap(),
            "--rig",
            "ro1",
            "--name",
            "walk",
            "--connect",
            &loc,
            "--listen",
            "tcp/127.0.0.1:0",
            "--no-multicast-scouting",
        ],
        d,
    );
    let (ok, _) = rec.wait_output(Duration::from_secs(30));
    let err = rec.stderr_text();
    let _ = std::process::Command::new("umount").arg(&ro).output();
    assert!(!ok, "the recorder should refuse to start: {err}");
    assert!(err.contains("cannot create the session directory") && err.contains("Read-only"), "{err}");
}

/// Defence in depth, with no access control at all (plain loopback): a sample on a key that does not
/// name its SOU is refused and counted; a second copy of a seq with other bytes is a conflict,
/// counted and listed, never a replacement; a wildcard query carries no command, and every command
/// gets a reply. (Regression: issue 11.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn forged_samples_and_wildcard_commands_leave_no_trace() {
    use mocap_wire::{decode, encode, DeviceStamp, Orientation, RawImu, RawSample, SouSample, WIRE_VERSION};
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = "forge";
    let _sim = Proc::start("sou-sim", &["--count", "2", "--dir", d.to_str().unwrap(), "--duration", "60", "--boot", "0.2"], d);
    let glob = format!("{}/ttySOU*", d.display());
    let _bridge = Proc::start(
        "sou-bridge",
        &["--rig", rig, "--port", &glob, "--connect", &loc, "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting", "--rescan", "0.2"],
        d,
    );
    let out = d.join("s");
    let z = ["--connect", loc.as_str(), "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting"];
    let mut args = vec!["run", "--out", out.to_str().unwrap(), "--rig", rig, "--recorder", "rec"];
    args.extend_from_slice(&z);
    let rec = Proc::start("mocap-record", &args, d);
    let status = keys::recorder_status(rig, "rec");
    let control = keys::recorder_control(rig, "rec");
    eventually(Duration::from_secs(20), || query_json(&session, &status, None)).await.expect("recorder status");
    let r = query_json(&session, &control, Some("start take")).await.unwrap();
    assert_eq!(r["ok"], true, "{r}");
    // Collect the bridge's real N0 samples, to forge copies of real seqs.
    let real: std::sync::Arc<std::sync::Mutex<Vec<SouSample>>> = Default::default();
    let r2 = real.clone();
    let _sub = session
        .declare_subscriber(keys::sou(rig, "N0"))
        .callback(move |s| {
            if let Ok(x) = decode::<SouSample>(&s.payload().to_bytes()) {
                r2.lock().unwrap().push(x);
            }
        })
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_secs(3)).await;
    let last = real.lock().unwrap().last().cloned().expect("no N0 sample seen");
    let fake = |seq: u64| SouSample { seq, nodes: [Some(Orientation::Quat { w: 0.0, x: 0.0, y: 1.0, z: 0.0 }), None], ..last.clone() };
    let raw = RawSample {
        format: WIRE_VERSION,
        sou: "N1".into(),
        epoch: last.epoch,
        seq: 3,
        t_us: 1,
        arrival_us: 1,
        device: DeviceStamp { seq: 0, t_us: 0, flags: 0x01 },
        ranges: 0x0f,
        clipped: 0,
        sensors: [Some(RawImu::from_counts([1, 2, 3, 4, 5, 6, 7, 8, 9])), None],
    };
    let forged_behind = fake(last.seq - 5);
    let forged_ahead = fake(last.seq + 60);
    for _ in 0..3 {
        session.put(keys::sou(rig, "pose"), encode(&fake(last.seq + 1))).await.unwrap();
        session.put(keys::raw(rig, "N0"), encode(&raw)).await.unwrap();
    }
    session.put(keys::sou(rig, "N0"), encode(&forged_behind)).await.unwrap();
    session.put(keys::sou(rig, "N0"), encode(&forged_ahead)).await.unwrap();
    // Wildcard queries carry no command; a command on the exact key with no payload is answered.
    let wild = format!("mocap/{rig}/recorder/*/control");
    for (key, payload) in [("mocap/**", Some("mark wild")), (wild.as_str(), Some("stop")), (control.as_str(), None)] {
        let mut g = session
            .get(key)
            .target(zenoh::query::QueryTarget::All)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(Duration::from_secs(3));
        if let Some(p) = payload {
            g = g.payload(p.to_string());
        }
        let rx = g.await.unwrap();
        let mut errors = 0;
        while let Ok(r) = rx.recv_async().await {
            match r.result() {
                // Read-only queryables (status) answer any query that reaches them.
                Ok(s) => assert!(
                    !s.key_expr().as_str().ends_with("/control"),
                    "{key}: a control key carried out a wildcard or empty command: {:?}",
                    s.payload().try_to_string()
                ),
                Err(e) => {
                    let t = e.payload().try_to_string().unwrap().to_string();
                    if t.contains("exactly") || t.contains("no command") {
                        errors += 1;
                    }
                }
            }
        }
        assert!(errors >= 1, "{key}: the refusal got no reply");
    }
    tokio::time::sleep(Duration::from_secs(4)).await;
    let st = query_json(&session, &status, None).await.unwrap();
    assert_eq!((st["recording"].as_bool(), st["annotations"].as_u64()), (Some(true), Some(0)), "{st}");
    let r = query_json(&session, &control, Some("stop")).await.unwrap();
    assert_eq!(r["ok"], true, "{r}");
    let meta = session_json(&out.join("take"));
    assert_eq!(meta["rejected"]["key_mismatch"], 6, "{}", meta["rejected"]);
    let streams = meta["streams"].as_array().unwrap();
    let names: Vec<String> = streams.iter().map(|s| format!("{}/{}", s["kind"].as_str().unwrap(), s["sou"].as_str().unwrap())).collect();
    assert_eq!(names, vec!["sou/N0", "sou/N1"], "a forged stream was recorded");
    let n0 = streams.iter().find(|s| s["sou"] == "N0").unwrap();
    let conflicts: Vec<u64> = n0["conflict_seqs"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
    // The copy behind the live stream is refused outright; the one ahead of the bridge wins the race
    // for its seq (nothing can tell it from the real one yet) and the real one is then the conflict.
    assert!(
        conflicts.contains(&forged_behind.seq) && conflicts.contains(&forged_ahead.seq),
        "conflicts {conflicts:?}, want {} and {}",
        forged_behind.seq,
        forged_ahead.seq
    );
    assert_eq!(n0["lost"], 0);
    let (ok, text) = verify(&out.join("take"), d);
    assert!(ok, "verify: {text}");
    assert!(text.contains("arrived twice with different bytes"), "verify does not report the conflicts:\n{text}");
    let _ = rec.interrupt(Duration::from_secs(10));
}
