//! sou-sim → sou-bridge → a Zenoh subscriber on loopback, all real: real ptys, real processes,
//! real Zenoh sessions.

use std::collections::BTreeMap;
use std::io::Write;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mocap_tests::{eventually, liveliness_events, loopback_session, query_json, test_pty, Proc};
use mocap_wire::line::{format_v1, format_v2};
use mocap_wire::{decode, keys, Orientation, SouSample};
use zenoh::sample::SampleKind;

/// Collects every sample published under `mocap/<rig>/sou/*`, in arrival order.
async fn collect(session: &zenoh::Session, rig: &str) -> (Arc<Mutex<Vec<SouSample>>>, Arc<Mutex<u64>>) {
    let got = Arc::new(Mutex::new(Vec::new()));
    let bad = Arc::new(Mutex::new(0u64));
    let (g, b) = (got.clone(), bad.clone());
    session
        .declare_subscriber(keys::sou_all(rig))
        .callback(move |s| match decode::<SouSample>(&s.payload().to_bytes()) {
            Ok(x) => g.lock().unwrap().push(x),
            Err(_) => *b.lock().unwrap() += 1,
        })
        .background()
        .await
        .unwrap();
    (got, bad)
}

/// The v1 text a sample was made from (angles are two-decimal numbers, which survive f64).
fn v1_text(s: &SouSample) -> String {
    let e = |n: &Option<Orientation>| match n {
        Some(Orientation::SouEuler { yaw, pitch, roll }) => [*yaw, *pitch, *roll],
        _ => panic!("v1 sample without Euler angles: {s:?}"),
    };
    format_v1(&s.sou, e(&s.nodes[0]), e(&s.nodes[1]))
}

fn bridge_args<'a>(rig: &'a str, port: &'a str, log: &'a str, connect: &'a str) -> Vec<&'a str> {
    vec!["--rig", rig, "--port", port, "--log", log, "--connect", connect, "--no-multicast-scouting", "--rescan", "0.2", "--silence", "1"]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn six_sous_reach_a_subscriber_and_survive_an_unplug() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = "e2e1";
    let (got, bad) = collect(&session, rig).await;
    let alive = liveliness_events(&session, rig).await;

    let glob = format!("{}/ttySOU*", d.display());
    let log = d.join("bridge.log");
    let bridge = Proc::start("sou-bridge", &bridge_args(rig, &glob, log.to_str().unwrap(), &loc), d);
    let status_key = keys::bridge_status(rig);
    let up = eventually(Duration::from_secs(20), || query_json(&session, &status_key, None)).await;
    assert!(up.is_some(), "bridge never answered its status query; stderr:\n{}", bridge.stderr_text());

    let truth = d.join("truth.txt");
    let mut sim = Proc::start(
        "sou-sim",
        &[
            "--count",
            "6",
            "--dir",
            d.to_str().unwrap(),
            "--rate",
            "26",
            "--duration",
            "11",
            "--faults",
            "unplug",
            "--unplug-every",
            "4",
            "--unplug-for",
            "1.5",
            "--truth",
            truth.to_str().unwrap(),
            "--boot",
            "0.2",
        ],
        d,
    );
    let (ok, report) = sim.wait_output(Duration::from_secs(40));
    assert!(ok, "sou-sim failed: {}", sim.stderr_text());
    let report: serde_json::Value = serde_json::from_str(report.trim()).expect("sou-sim report");
    let unplugged: Vec<String> = report
        .as_array()
        .unwrap()
        .iter()
        .filter(|u| u["unplugs"].as_u64().unwrap() > 0)
        .map(|u| u["sou"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(unplugged, vec!["N0", "N1"], "the simulator's unplug schedule changed: {report}");
    let status = query_json(&session, &keys::bridge_status(rig), None).await.expect("status");
    let (ok, _) = bridge.interrupt(Duration::from_secs(10));
    assert!(ok, "bridge did not exit cleanly on SIGINT");

    let got = got.lock().unwrap().clone();
    assert_eq!(*bad.lock().unwrap(), 0, "undecodable payloads");
    let mut per: BTreeMap<String, Vec<SouSample>> = BTreeMap::new();
    for s in got {
        per.entry(s.sou.clone()).or_default().push(s);
    }
    assert_eq!(per.keys().cloned().collect::<Vec<_>>(), vec!["N0", "N1", "N2", "N3", "N4", "N5"]);

    // The local log holds exactly the published lines, in order, with the same time stamps.
    let log_text = std::fs::read_to_string(&log).unwrap();
    let mut logged: BTreeMap<String, Vec<(u64, String)>> = BTreeMap::new();
    for l in log_text.lines() {
        let (t, rest) = l.split_once(',').unwrap();
        let sou = rest.split(',').next().unwrap().to_string();
        logged.entry(sou).or_default().push((t.parse().unwrap(), rest.to_string()));
    }
    // What the simulator wrote.
    let mut sent: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for l in std::fs::read_to_string(&truth).unwrap().lines() {
        let line = l.split_once(' ').unwrap().1.to_string();
        sent.entry(line.split(',').next().unwrap().to_string()).or_default().push(line);
    }

    for (sou, samples) in &per {
        // Sequence numbers contiguous from 0, even across the unplug; one epoch.
        let seqs: Vec<u64> = samples.iter().map(|s| s.seq).collect();
        assert_eq!(seqs, (0..samples.len() as u64).collect::<Vec<_>>(), "{sou}: sequence not contiguous");
        assert!(samples.windows(2).all(|w| w[0].epoch == w[1].epoch));
        assert!(samples.windows(2).all(|w| w[0].t_us <= w[1].t_us), "{sou}: time went backwards");
        let texts: Vec<String> = samples.iter().map(v1_text).collect();
        let log = &logged[sou];
        assert_eq!(texts, log.iter().map(|(_, t)| t.clone()).collect::<Vec<_>>(), "{sou}: log and stream differ");
        assert!(samples.iter().zip(log).all(|(s, (t, _))| s.t_ms() == *t), "{sou}: log time stamps differ");
        // Every published line was really sent, in order; at most one per unplug lost in the
        // kernel buffer of the vanishing pty.
        let sent = &sent[sou];
        let mut it = sent.iter();
        for t in &texts {
            assert!(it.any(|s| s == t), "{sou}: published a line the unit never sent (or out of order): {t}");
        }
        let allowed = if unplugged.contains(sou) { 3 } else { 0 };
        assert!(sent.len() - texts.len() <= allowed, "{sou}: sent {} lines, bridge published {}", sent.len(), texts.len());
        // The rate is the simulator's ~26 lines/s.
        let span = (samples.last().unwrap().t_us - samples[0].t_us) as f64 / 1e6;
        let rate = samples.len() as f64 / span;
        if !unplugged.contains(sou) {
            assert!((20.0..32.0).contains(&rate), "{sou}: {rate:.1} lines/s");
            // Unaffected by the others' unplugs: no gap longer than jitter allows.
            let worst = samples.windows(2).map(|w| w[1].t_us - w[0].t_us).max().unwrap();
            assert!(worst < 400_000, "{sou}: a {worst} µs gap while other units were unplugged");
        } else {
            // The unplugged unit has one long gap (≥ its 1.5 s absence), then continues.
            let gaps = samples.windows(2).filter(|w| w[1].t_us - w[0].t_us > 1_200_000).count();
            assert_eq!(gaps, 1, "{sou}: expected exactly one outage");
        }
    }
    // Liveliness: the unplugged units' tokens went away and came back; the others never left.
    let alive = alive.lock().unwrap().clone();
    for sou in ["N0", "N1", "N2", "N3", "N4", "N5"] {
        let deletes_before_end = alive.iter().filter(|(s, k, _)| s == sou && *k == SampleKind::Delete).count();
        let puts = alive.iter().filter(|(s, k, _)| s == sou && *k == SampleKind::Put).count();
        if unplugged.iter().any(|u| u == sou) {
            assert!(puts >= 2 && deletes_before_end >= 1, "{sou}: liveliness {alive:?}");
        } else {
            assert_eq!(puts, 1, "{sou}: liveliness {alive:?}");
        }
    }
    // The status report agrees.
    let ports = status["ports"].as_array().unwrap();
    assert_eq!(ports.len(), 6, "{status}");
    for p in ports {
        assert_eq!(p["rejected_total"].as_u64(), Some(0), "{p}");
        let sou = p["sou"].as_str().unwrap();
        let opens = p["opens"].as_u64().unwrap();
        assert_eq!(opens, if unplugged.iter().any(|u| u == sou) { 2 } else { 1 }, "{p}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage_is_counted_exactly_and_never_published() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = "e2e2";
    let (got, _) = collect(&session, rig).await;
    let link = d.join("ttyG");
    let mut pty = test_pty(&link);
    let log = d.join("bridge.log");
    let bridge = Proc::start("sou-bridge", &bridge_args(rig, link.to_str().unwrap(), log.to_str().unwrap(), &loc), d);
    let up = eventually(Duration::from_secs(20), || async {
        let s = query_json(&session, &keys::bridge_status(rig), None).await?;
        (s["ports"][0]["state"] == "open").then_some(())
    })
    .await;
    assert!(up.is_some(), "bridge did not open the port; stderr:\n{}", bridge.stderr_text());

    let v2 = format_v2("N7", 10, 123, 0, [Some([1.0, 0.0, 0.0, 0.0]), Some([0.0, 0.0, 0.0, 1.0])]);
    let v2_bad_crc = v2.replacen("1.00000", "1.00001", 1);
    let valid = ["N7,1.00,2.00,3.00,4.00,5.00,6.00", "N7,360.00,-90.00,180.00,0.00,90.00,-180.00", &v2];
    let mut script: Vec<u8> = Vec::new();
    let mut push = |b: &[u8]| script.extend_from_slice(b);
    push(format!("{}\r\n", valid[0]).as_bytes());
    push(b"# boot message\r\n");
    push(b"N7,1,2,3,4,5\n"); // field_count
    push(b"N7,-,2,3,4,5,6\n"); // bad_number
    push(b"N7,1.2.3,2,3,4,5,6\n"); // bad_number
    push(b"N7,nan,2,3,4,5,6\n"); // bad_number
    push(b"N7,inf,2,3,4,5,6\n"); // bad_number
    push(b"N7,361,2,3,4,5,6\n"); // out_of_range
                                 // not_text (no 0x00 here: the bridge splits the stream at 0x00 before LF, wire.md v3 framing,
                                 // so "N7,1,2,3\xff\x00,4,5,6" would be two chunks: not_text and field_count)
    push(b"N7,1,2,3\xff\x01,4,5,6\n");
    push(b"N8,1,2,3,4,5,6\n"); // sou_id_changed
    push(b"\n"); // empty
    push(format!("{v2_bad_crc}\n").as_bytes()); // bad_checksum
    push(&vec![b'A'; 1 << 20]); // too_long (a megabyte with no newline)
    push(b"\n");
    push(format!("{}\n", valid[1]).as_bytes());
    push(format!("{}\n", valid[2]).as_bytes());
    let writer = std::thread::spawn(move || {
        for chunk in script.chunks(997) {
            pty.master.write_all(chunk).unwrap();
        }
        pty
    });
    let status = eventually(Duration::from_secs(20), || async {
        let s = query_json(&session, &keys::bridge_status(rig), None).await?;
        (s["ports"][0]["accepted"].as_u64() == Some(3)).then_some(s)
    })
    .await
    .unwrap_or_else(|| panic!("bridge did not accept the 3 valid lines; stderr:\n{}", bridge.stderr_text()));
    let _pty = writer.join().unwrap();
    let p = &status["ports"][0];
    let expect = serde_json::json!({
        "field_count": 1, "bad_number": 4, "out_of_range": 1, "not_text": 1, "sou_id_changed": 1,
        "empty": 1, "bad_checksum": 1, "too_long": 1,
    });
    assert_eq!(p["rejected"], expect, "{p}");
    assert_eq!(p["diagnostics"].as_u64(), Some(1));
    tokio::time::sleep(Duration::from_millis(300)).await;
    let got = got.lock().unwrap().clone();
    assert_eq!(got.len(), 3, "{got:?}");
    assert_eq!(got.iter().map(|s| s.seq).collect::<Vec<_>>(), vec![0, 1, 2]);
    assert_eq!(v1_text(&got[0]), valid[0]);
    assert_eq!(v1_text(&got[1]), valid[1]);
    let dev = got[2].device.expect("v2 keeps the device stamp");
    assert_eq!((dev.seq, dev.t_us), (10, 123));
    assert_eq!(got[2].nodes[1], Some(Orientation::Quat { w: 0.0, x: 0.0, y: 0.0, z: 1.0 }));
    // The reset command is refused clearly on a pty (no DTR line).
    let r = query_json(&session, &keys::bridge_control(rig), Some("reset N7")).await.expect("control reply");
    assert_eq!(r["ok"], false);
    assert!(r["results"][0]["error"].as_str().unwrap().contains("DTR"), "{r}");
    let r = query_json(&session, &keys::bridge_control(rig), Some("explode")).await.expect("control reply");
    assert!(r["error"].as_str().unwrap().contains("unknown command"), "{r}");
    // History serves what it holds by range.
    let epoch = got[0].epoch;
    let replies = session
        .get(format!("{}?epoch={epoch};from=1;to=2", keys::bridge_history(rig, "N7")))
        .consolidation(zenoh::query::ConsolidationMode::None)
        .await
        .unwrap();
    let mut hist = Vec::new();
    let mut summaries = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        let r = r.result().unwrap();
        let bytes = r.payload().to_bytes();
        // After the samples, one JSON reply names the range served (docs/wire.md §2.1).
        if *r.encoding() == zenoh::bytes::Encoding::APPLICATION_JSON {
            summaries.push(serde_json::from_slice::<serde_json::Value>(&bytes).unwrap());
        } else {
            hist.push(decode::<SouSample>(&bytes).unwrap());
        }
    }
    assert_eq!(hist, got[1..3].to_vec());
    assert_eq!(summaries.len(), 1, "{summaries:?}");
    assert_eq!((summaries[0]["count"].as_u64(), summaries[0]["truncated"].as_bool()), (Some(2), Some(false)), "{}", summaries[0]);
    let (ok, _) = bridge.interrupt(Duration::from_secs(10));
    assert!(ok);
    // The safety log has the three lines, readable by the thesis's regex.
    let log = std::fs::read_to_string(&log).unwrap();
    let lines: Vec<&str> = log.lines().collect();
    assert_eq!(lines.len(), 3, "{log}");
    for l in &lines {
        assert!(thesis_regex(l), "{l:?} does not match the thesis's regex");
    }
    // v2 quaternions are logged as SOU Euler angles: identity → yaw 180; a half turn about z → 360.
    assert!(lines[2].ends_with(",N7,180.00,0.00,0.00,360.00,0.00,0.00"), "{}", lines[2]);
}

/// `^[0-9]+,[a-zA-Z0-9]+(,[\-0-9\.]+){6}$`, written out.
fn thesis_regex(l: &str) -> bool {
    let f: Vec<&str> = l.split(',').collect();
    f.len() == 8
        && !f[0].is_empty()
        && f[0].bytes().all(|b| b.is_ascii_digit())
        && !f[1].is_empty()
        && f[1].bytes().all(|b| b.is_ascii_alphanumeric())
        && f[2..].iter().all(|x| !x.is_empty() && x.bytes().all(|b| b == b'-' || b == b'.' || b.is_ascii_digit()))
}

/// The bridge serves zenoh-ext 1.10.2's advanced-publisher protocol itself (sou-bridge/src/publish.rs),
/// so it is checked here against that protocol directly, beside the AdvancedSubscriber tests in
/// recorder.rs: every sample's `SourceInfo` sn is its seq; one liveliness token per stream on
/// `<key>/@adv/pub/<zid>/<eid>/_` naming the samples' source; heartbeats there carrying a seq the
/// stream reached; cache queries by `_sn` and `_max` answered exactly, on the stream's key, with
/// each reply's `SourceInfo`; and a late-joining `AdvancedSubscriber` with history gets the newest
/// samples and then the live ones, without a break or a miss. (Recovery by an AdvancedSubscriber:
/// recorder.rs, `an_advanced_subscriber_recovers_what_a_congested_link_dropped`.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_streams_speak_zenoh_ext_advanced_publisher_protocol() {
    use zenoh::query::{ConsolidationMode, ReplyKeyExpr};
    use zenoh_ext::{AdvancedSubscriberBuilderExt, HistoryConfig};
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = "advproto";
    let key = keys::sou(rig, "N0");
    // Live samples of N0 with their SourceInfo.
    // A sample's SourceInfo: (zid, eid, sn).
    type Info = Option<(String, u32, u32)>;
    fn info(s: &zenoh::sample::Sample) -> Info {
        s.source_info().map(|i| (i.source_id().zid().to_string(), i.source_id().eid(), i.source_sn()))
    }
    type Seen = Arc<Mutex<Vec<(u64, Info)>>>;
    let live: Seen = Default::default();
    let l = live.clone();
    let _live = session
        .declare_subscriber(key.clone())
        .callback(move |s| {
            if let Ok(x) = decode::<SouSample>(&s.payload().to_bytes()) {
                l.lock().unwrap().push((x.seq, info(&s)));
            }
        })
        .await
        .unwrap();
    let beats: Arc<Mutex<Vec<(String, u32)>>> = Default::default();
    let b = beats.clone();
    let _beats = session
        .declare_subscriber(format!("{key}/@adv/pub/**"))
        .callback(move |s| {
            let sn = zenoh_ext::z_deserialize::<u32>(s.payload()).unwrap_or(u32::MAX);
            b.lock().unwrap().push((s.key_expr().to_string(), sn));
        })
        .await
        .unwrap();
    let glob = format!("{}/ttySOU*", d.display());
    let log = d.join("bridge.log");
    let bridge = Proc::start("sou-bridge", &bridge_args(rig, &glob, log.to_str().unwrap(), &loc), d);
    let sim =
        Proc::start("sou-sim", &["--count", "2", "--dir", d.to_str().unwrap(), "--rate", "50", "--duration", "14", "--boot", "0.2"], d);
    let seen = eventually(Duration::from_secs(20), || async { (live.lock().unwrap().len() >= 150).then_some(()) }).await;
    assert!(seen.is_some(), "fewer than 150 samples of {key} within 20 s; bridge:\n{}", bridge.stderr_text());

    // SourceInfo: sn = seq, one source.
    let snapshot = live.lock().unwrap().clone();
    let (zid, eid, _) = snapshot[0].1.clone().expect("a live sample without SourceInfo");
    let source = |seq: u64| Some((zid.clone(), eid, seq as u32));
    for (seq, info) in &snapshot {
        assert_eq!(info, &source(*seq), "sample seq {seq}'s SourceInfo");
    }
    // Publisher detection: exactly one token, on the key the source names.
    let tokens: Vec<String> = session
        .liveliness()
        .get(format!("{key}/@adv/**"))
        .timeout(Duration::from_secs(2))
        .await
        .unwrap()
        .into_iter()
        .filter_map(|r| r.into_result().ok().map(|s| s.key_expr().to_string()))
        .collect();
    assert_eq!(tokens.len(), 1, "tokens under {key}/@adv: {tokens:?}");
    let adv = &tokens[0];
    assert_eq!(adv, &format!("{key}/@adv/pub/{zid}/{eid}/_"), "the token's key");
    // Heartbeats: on that key, each naming a seq the stream had reached by then.
    let beats_now = beats.lock().unwrap().clone();
    assert!(beats_now.len() >= 2, "{} heartbeats in ≥ 3 s (every 500 ms expected)", beats_now.len());
    let newest = live.lock().unwrap().last().unwrap().0;
    for (k, sn) in &beats_now {
        assert_eq!(k, adv, "a heartbeat's key");
        assert!(u64::from(*sn) <= newest, "heartbeat sn {sn} beyond the newest seq {newest} seen after it");
    }
    assert!(beats_now.windows(2).all(|w| w[0].1 <= w[1].1), "heartbeats went backwards: {beats_now:?}");

    // Cache queries, as zenoh-ext asks them: replies on the stream's key, sn = seq, oldest first.
    let ask = |params: &'static str| {
        let (session, adv) = (session.clone(), adv.clone());
        async move {
            let got = session
                .get(format!("{adv}?{params}"))
                .accept_replies(ReplyKeyExpr::Any)
                .consolidation(ConsolidationMode::None)
                .timeout(Duration::from_secs(3))
                .await
                .unwrap();
            let mut out = Vec::new();
            while let Ok(r) = got.recv_async().await {
                let s = r.into_result().expect("an error reply to a cache query");
                let seq = decode::<SouSample>(&s.payload().to_bytes()).expect("a cache reply that is no SouSample").seq;
                out.push((s.key_expr().to_string(), seq, info(&s)));
            }
            out
        }
    };
    let check = |what: &str, got: &[(String, u64, Info)], want: Vec<u64>| {
        let seqs: Vec<u64> = got.iter().map(|g| g.1).collect();
        assert_eq!(seqs, want, "{what}: seqs replied");
        for (k, seq, info) in got {
            assert_eq!(k, &key, "{what}: a reply's key");
            assert_eq!(info, &source(*seq), "{what}: reply seq {seq}'s SourceInfo");
        }
    };
    check("_sn=5..9", &ask("_sn=5..9").await, (5..=9).collect());
    check("_sn=7", &ask("_sn=7").await, vec![7]);
    let before = live.lock().unwrap().last().unwrap().0;
    let newest3 = ask("_max=3").await;
    let after = live.lock().unwrap().last().unwrap().0;
    assert_eq!(newest3.len(), 3, "_max=3: {newest3:?}");
    assert!(newest3[2].1 >= before && newest3[2].1 <= after + 1, "_max=3 ended at {} (live {before}..{after})", newest3[2].1);
    check("_max=3", &newest3, (newest3[2].1 - 2..=newest3[2].1).collect());
    check("_sn=10..20;_max=4", &ask("_sn=10..20;_max=4").await, (17..=20).collect());
    let whole = ask("_sn=0..").await;
    assert!(whole.len() as u64 > before, "_sn=0.. gave {} samples, the stream had {}", whole.len(), before + 1);
    check("_sn=0..", &whole, (0..whole.len() as u64).collect());

    // A late joiner with zenoh-ext's history (`_max`): the newest 40, then live, unbroken. History
    // alone: with `recovery` or `detect_late_publishers` too, zenoh-ext 1.10.2 loses a source's
    // pre-join history in about half of the runs, whoever publishes (zenoh-ext's advanced_subscriber.rs buffers
    // live samples only while any query is pending, not while this source's is; no miss is reported).
    let late: Arc<Mutex<Vec<u64>>> = Default::default();
    let lt = late.clone();
    let joined_at = live.lock().unwrap().last().unwrap().0;
    let sub = session
        .declare_subscriber(key.clone())
        .history(HistoryConfig::default().max_samples(40))
        .callback(move |s| {
            if let Ok(x) = decode::<SouSample>(&s.payload().to_bytes()) {
                lt.lock().unwrap().push(x.seq);
            }
        })
        .await
        .expect("an AdvancedSubscriber");
    let missed = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let m = missed.clone();
    let _miss = sub
        .sample_miss_listener()
        .callback(move |x| {
            m.fetch_add(u64::from(x.nb()), std::sync::atomic::Ordering::Relaxed);
        })
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_secs(3)).await;
    let late = late.lock().unwrap().clone();
    println!(
        "advanced-publisher protocol on {key}: {} live, {} heartbeats, late joiner from seq {joined_at}: {} samples {:?}..{:?}",
        snapshot.len(),
        beats_now.len(),
        late.len(),
        late.first(),
        late.last()
    );
    assert!(late.len() > 40 + 50, "the late joiner got {} samples in 3 s at 50 Hz with a history of 40", late.len());
    let first = late[0];
    assert!(
        first + 40 > joined_at && first + 40 <= joined_at + 10,
        "the late joiner's history began at seq {first}; it joined at {joined_at} and asked for 40"
    );
    let breaks: Vec<(u64, u64)> = late.windows(2).filter(|w| w[1] != w[0] + 1).map(|w| (w[0], w[1])).take(5).collect();
    assert!(breaks.is_empty(), "the late joiner's stream has breaks {breaks:?}");
    assert_eq!(missed.load(std::sync::atomic::Ordering::Relaxed), 0, "misses reported to the late joiner");
    drop(sub);
    let _ = sim.interrupt(Duration::from_secs(10));
    let (ok, _) = bridge.interrupt(Duration::from_secs(10));
    assert!(ok, "bridge did not exit cleanly");
}
