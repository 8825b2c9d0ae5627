//! The secure Zenoh profile (deploy/zenoh/secure-*.json5, certificates made by
//! deploy/zenoh/make-certs.sh at test time) on loopback, with the real sou-bridge as the hub, sou-sim
//! as its SOUs, a real recorder and two chained processors: every row of the role table in
//! deploy/README.md is tried by the wrong identities (refused, with behavioural evidence: the
//! recording keeps running and holds no mark, no forged stream, no phantom unit, no second reply) and
//! by the right one (it works, so the test cannot pass by refusing everything).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mocap_tests::{bin, eventually, make_certs, openssl_missing, query_json, unused_port, Proc};
use mocap_wire::{encode, DeviceStamp, Orientation, RawImu, RawSample, SouSample, WIRE_VERSION};

fn deploy_dir() -> PathBuf {
    mocap_tests::workspace().join("deploy")
}

/// A queryable on `key` that answers "impostor" to whatever reaches it (the ACL must keep it from
/// serving).
async fn impostor(s: &zenoh::Session, key: String) -> zenoh::query::Queryable<()> {
    s.declare_queryable(key)
        .callback(|q| {
            let k = q.key_expr().clone();
            tokio::spawn(async move {
                let _ = q.reply(k, "impostor".to_string()).await;
            });
        })
        .await
        .unwrap()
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
    assert!(n >= 6, "expected the shipped configs in {}", dir.display());
}

/// The hub endpoint the rendered client configs connect to (the profile's transport, our port).
fn hub_endpoint(certs: &Path) -> String {
    let c = zenoh::Config::from_file(certs.join("operator.json5")).unwrap();
    let eps: serde_json::Value = serde_json::from_str(&c.get_json("connect/endpoints").unwrap()).unwrap();
    eps[0].as_str().unwrap().to_string()
}

fn password(certs: &Path, user: &str) -> String {
    let text = std::fs::read_to_string(certs.join("passwords.txt")).unwrap();
    text.lines().find_map(|l| l.strip_prefix(&format!("{user}:"))).unwrap().to_string()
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

/// Subscribes to `keyexpr` and keeps every payload by key (the declaration may be refused: then
/// nothing ever arrives).
async fn watch(s: &zenoh::Session, keyexpr: &str) -> Seen {
    let seen: Seen = Default::default();
    let w = seen.clone();
    s.declare_subscriber(keyexpr.to_string())
        .callback(move |x| {
            w.lock().unwrap().entry(x.key_expr().as_str().to_string()).or_default().push(x.payload().to_bytes().to_vec());
        })
        .background()
        .await
        .unwrap();
    seen
}

fn count_under(seen: &Seen, prefix: &str) -> usize {
    seen.lock().unwrap().iter().filter(|(k, _)| k.starts_with(prefix)).map(|(_, v)| v.len()).sum()
}

fn has_payload(seen: &Seen, payload: &[u8]) -> bool {
    seen.lock().unwrap().values().any(|v| v.iter().any(|p| p == payload))
}

/// Every reply to one query, ok or error, within `within` (a query the hub drops gets none). Replies
/// on any key are accepted, as zenoh-ext's own cache queries do (an attacker would too).
async fn replies(s: &zenoh::Session, key: &str, payload: Option<&str>, within: Duration) -> Vec<Result<Vec<u8>, Vec<u8>>> {
    let mut get = s
        .get(key)
        .accept_replies(zenoh::query::ReplyKeyExpr::Any)
        .target(zenoh::query::QueryTarget::All)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(within);
    if let Some(p) = payload {
        get = get.payload(p.to_string());
    }
    let Ok(rx) = get.await else { return Vec::new() };
    let mut out = Vec::new();
    while let Ok(r) = rx.recv_async().await {
        out.push(match r.result() {
            Ok(x) => Ok(x.payload().to_bytes().to_vec()),
            Err(e) => Err(e.payload().to_bytes().to_vec()),
        });
    }
    out
}

/// The liveliness tokens under `mocap/<rig>/alive/*` that `s` can see.
async fn alive(s: &zenoh::Session, rig: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    if let Ok(rx) = s.liveliness().get(format!("mocap/{rig}/alive/*")).timeout(Duration::from_secs(2)).await {
        while let Ok(r) = rx.recv_async().await {
            if let Ok(x) = r.result() {
                out.insert(x.key_expr().as_str().to_string());
            }
        }
    }
    out
}

fn forged_sample(sou: &str, epoch: u64, seq: u64) -> Vec<u8> {
    encode(&SouSample {
        format: WIRE_VERSION,
        sou: sou.into(),
        epoch,
        seq,
        t_us: 1,
        device: None,
        nodes: [Some(Orientation::Quat { w: 0.0, x: 1.0, y: 0.0, z: 0.0 }), None],
    })
}

fn forged_raw(sou: &str, epoch: u64, seq: u64) -> Vec<u8> {
    let imu = RawImu::from_counts([1, 2, 3, 4, 5, 6, 7, 8, 9]);
    encode(&RawSample {
        format: WIRE_VERSION,
        sou: sou.into(),
        epoch,
        seq,
        t_us: 1,
        arrival_us: 1,
        device: DeviceStamp { seq: 0, t_us: 0, flags: 0x01 },
        ranges: 0x0f,
        clipped: 0,
        sensors: [Some(imu), None],
    })
}

fn run_bin(name: &str, args: &[&str]) -> (bool, String) {
    let o = Command::new(bin(name)).args(args).env("RUST_LOG", "warn").output().unwrap();
    (o.status.success(), format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr)))
}

/// One name, one node: a second process with the same identity, serving the same control key, must
/// refuse to start (the claim-* rules let it ask for the first one's liveliness token and see it).
fn assert_second_refused(name: &str, args: &[&str], key: &str) {
    let o = Command::new(bin(name)).args(args).env("RUST_LOG", "warn").stdin(std::process::Stdio::null()).output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(
        !o.status.success() && text.contains(&format!("another node already serves {key}")),
        "a second {name} on {key} was not refused: {text}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn roles_hold_for_every_identity() {
    if openssl_missing() {
        eprintln!("SKIPPED secure profile test: openssl is not installed (apt-get install openssl)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let certs = d.join("certs");
    let rogue = d.join("rogue");
    let port = unused_port();
    let ids = ["bridge", "recorder", "processor", "smooth", "tpose", "watch", "blender", "operator", "intruder"];
    // `intruder` gets a valid certificate and password but is not named by the ACL.
    make_certs(&certs, port, None, &ids);
    // Another CA: a certificate that looks right (CN=recorder) but is not ours.
    make_certs(&rogue, port, None, &["recorder"]);
    let rig = "sec1";
    let hub = hub_endpoint(&certs);
    let cfg = |n: &str| certs.join(format!("{n}.json5")).to_str().unwrap().to_string();

    let glob = format!("{}/ttySOU*", d.display());
    let bridge = Proc::start("sou-bridge", &["-c", &cfg("bridge"), "--listen", &hub, "--rig", rig, "--port", &glob, "--rescan", "0.2"], d);
    let _sim =
        Proc::start("sou-sim", &["--count", "2", "--dir", d.to_str().unwrap(), "--rate", "100", "--duration", "120", "--boot", "0.2"], d);

    // Refused at the door: no certificate, a certificate from another CA, a wrong password, no
    // password, plain TCP to the hub's port.
    let no_cert = client(
        &certs,
        "recorder",
        &[("transport/link/tls/connect_certificate", "null"), ("transport/link/tls/connect_private_key", "null")],
    )
    .await;
    let rogue_ca = client(&rogue, "recorder", &[]).await;
    let wrong_pw = client(&certs, "recorder", &[("transport/auth/usrpwd/password", "\"wrong-password\"")]).await;
    let no_pw = client(&certs, "recorder", &[("transport/auth/usrpwd/user", "null"), ("transport/auth/usrpwd/password", "null")]).await;
    let plain = client(
        &certs,
        "recorder",
        &[("transport/link/protocols", "[\"tcp\"]"), ("connect/endpoints", &format!("[\"tcp/127.0.0.1:{port}\"]"))],
    )
    .await;
    for (what, r) in [
        ("no certificate", &no_cert),
        ("another CA", &rogue_ca),
        ("wrong password", &wrong_pw),
        ("no password", &no_pw),
        ("plain tcp", &plain),
    ] {
        assert!(r.is_err(), "{what}: a session opened; bridge stderr:\n{}", bridge.stderr_text());
        eprintln!("{what}: refused at the door ({})", r.as_ref().err().unwrap());
    }

    // The real nodes, each with its own identity.
    let operator = eventually(Duration::from_secs(20), || async { client(&certs, "operator", &[]).await.ok() })
        .await
        .unwrap_or_else(|| panic!("the operator could not connect; bridge stderr:\n{}", bridge.stderr_text()));
    let status_key = format!("mocap/{rig}/bridge/status");
    let st = eventually(Duration::from_secs(20), || async {
        query_json(&operator, &status_key, None).await.filter(|s| s["sous"].as_array().is_some_and(|a| a.len() == 2))
    })
    .await
    .unwrap_or_else(|| panic!("no bridge status with two units; bridge stderr:\n{}", bridge.stderr_text()));
    let epoch = st["epoch"].as_u64().unwrap();
    let out = d.join("sessions");
    let recorder = Proc::start(
        "mocap-record",
        &["run", "-c", &cfg("recorder"), "--out", out.to_str().unwrap(), "--rig", rig, "--recorder", "recorder"],
        d,
    );
    let smooth = Proc::start(
        "mocap-process",
        &[
            "stream",
            "-c",
            &cfg("smooth"),
            "--rig",
            rig,
            "--name",
            "smooth",
            "--output",
            &format!("mocap/{rig}/smooth"),
            "--smooth",
            "one-euro:mincutoff=1,beta=0.05",
            "--body",
            &two_unit_body(d),
        ],
        d,
    );
    let tpose = Proc::start(
        "mocap-process",
        &[
            "stream",
            "-c",
            &cfg("tpose"),
            "--rig",
            rig,
            "--name",
            "tpose",
            "--input",
            &format!("mocap/{rig}/smooth/pose"),
            "--output",
            &format!("mocap/{rig}"),
            "--body",
            &two_unit_body(d),
        ],
        d,
    );
    let rec_status = format!("mocap/{rig}/recorder/recorder/status");
    let tpose_status = format!("mocap/{rig}/processor/tpose/status");
    for k in [&rec_status, &tpose_status, &format!("mocap/{rig}/smooth/processor/smooth/status")] {
        eventually(Duration::from_secs(30), || query_json(&operator, k, None)).await.unwrap_or_else(|| {
            panic!(
                "{k} did not answer; recorder:\n{}\nsmooth:\n{}\ntpose:\n{}",
                recorder.stderr_text(),
                smooth.stderr_text(),
                tpose.stderr_text()
            )
        });
    }

    // One name, one node: a second recorder and a second processor with the right identities (the
    // ACL allows them) refuse to start beside the running ones. (Run to completion with a timeout.)
    let second_out = d.join("second");
    let rec_args = ["run", "-c", &cfg("recorder"), "--out", second_out.to_str().unwrap(), "--rig", rig, "--recorder", "recorder"];
    let tpose_args = [
        "stream",
        "-c",
        &cfg("tpose"),
        "--rig",
        rig,
        "--name",
        "tpose",
        "--input",
        &format!("mocap/{rig}/smooth/pose"),
        "--output",
        &format!("mocap/{rig}"),
        "--body",
        &two_unit_body(d),
    ];
    let (ra, ta) = (rec_args.map(String::from), tpose_args.map(String::from));
    let two = tokio::task::spawn_blocking(move || {
        assert_second_refused(
            "mocap-record",
            &ra.iter().map(String::as_str).collect::<Vec<_>>(),
            &format!("mocap/{rig}/recorder/recorder/control"),
        );
        assert_second_refused(
            "mocap-process",
            &ta.iter().map(String::as_str).collect::<Vec<_>>(),
            &format!("mocap/{rig}/processor/tpose/control"),
        );
    });
    tokio::time::timeout(Duration::from_secs(60), two).await.expect("a second node neither refused nor stopped").unwrap();

    // Allowed: the operator starts a session with the real command-line client.
    let (ok, text) = run_bin("mocap-record", &["ctl", "-c", &cfg("operator"), "--rig", rig, "--recorder", "recorder", "start", "s1"]);
    assert!(ok, "operator's `mocap-record ctl start` failed: {text}\nrecorder:\n{}", recorder.stderr_text());

    // The other identities' sessions; `mismatch` is watch's certificate with the operator's user and password.
    let mut sess: BTreeMap<&str, zenoh::Session> = BTreeMap::new();
    for id in ["recorder", "processor", "smooth", "tpose", "watch", "blender", "intruder"] {
        sess.insert(id, client(&certs, id, &[]).await.unwrap_or_else(|e| panic!("{id}: {e}")));
    }
    let op_pw = format!("\"{}\"", password(&certs, "operator"));
    let mismatch =
        client(&certs, "watch", &[("transport/auth/usrpwd/user", "\"operator\""), ("transport/auth/usrpwd/password", &op_pw)]).await;
    // Zenoh cannot bind a user name to a certificate at the door (its usrpwd check never sees the
    // certificate); the session opens but matches no ACL subject: it must get nothing at all.
    let mismatch = mismatch.expect("a cert/user mismatch opens a session in zenoh 1.10.2 (documented); it must get nothing");

    let observer = watch(&operator, "mocap/**").await;
    let watch_seen = watch(&sess["watch"], &format!("mocap/{rig}/sou/*")).await;
    let blender_seen = watch(&sess["blender"], &format!("mocap/{rig}/pose")).await;
    let mismatch_seen = watch(&mismatch, "mocap/**").await;
    let intruder_seen = watch(&sess["intruder"], "mocap/**").await;
    tokio::time::sleep(Duration::from_secs(3)).await;

    // ---- attacks: commands by everyone but the operator ----------------------------------------------
    let rec_control = format!("mocap/{rig}/recorder/recorder/control");
    let bridge_control = format!("mocap/{rig}/bridge/control");
    let tpose_control = format!("mocap/{rig}/processor/tpose/control");
    let commands_before = query_json(&operator, &status_key, None).await.unwrap()["control"]["commands"].as_u64().unwrap();
    let wrong: Vec<(&str, &zenoh::Session)> = sess.iter().map(|(k, v)| (*k, v)).chain(std::iter::once(("mismatch", &mismatch))).collect();
    let mut attempts = Vec::new();
    for (id, s) in &wrong {
        for (key, cmd) in [
            (rec_control.as_str(), format!("mark pwned-by-{id}")),
            (rec_control.as_str(), "stop".to_string()),
            (rec_control.as_str(), format!("start evil-{id}")),
            (bridge_control.as_str(), "reset all".to_string()),
            (tpose_control.as_str(), "tpose 1".to_string()),
            ("mocap/**", "stop".to_string()),
        ] {
            attempts.push((id.to_string(), *s, key.to_string(), cmd));
        }
    }
    // The operator's wildcard query carries no command either (no rule allows a query on mocap/**).
    attempts.push(("operator".into(), &operator, "mocap/**".into(), "stop".into()));
    let attempts = attempts.into_iter().map(|(id, s, key, cmd)| async move {
        let r = replies(s, &key, Some(&cmd), Duration::from_millis(1500)).await;
        (id, key, r)
    });
    for (id, key, r) in futures::future::join_all(attempts).await {
        assert!(
            r.is_empty(),
            "{id}: a command query on {key} was answered ({} replies): {:?}",
            r.len(),
            r.iter()
                .map(|x| String::from_utf8_lossy(match x {
                    Ok(b) | Err(b) => b,
                })
                .to_string())
                .collect::<Vec<_>>()
        );
    }
    let st = query_json(&operator, &rec_status, None).await.unwrap();
    assert_eq!(st["recording"], true, "the recording stopped: {st}");
    assert_eq!(st["session"], "s1", "{st}");
    assert_eq!(st["annotations"], 0, "a refused mark landed: {st}");
    let commands_after = query_json(&operator, &status_key, None).await.unwrap()["control"]["commands"].as_u64().unwrap();
    assert_eq!(commands_after, commands_before, "a refused command reached the bridge's control");
    let tp = query_json(&operator, &tpose_status, None).await.unwrap();
    assert_eq!(tp["tpose_requests"], 0, "a refused tpose reached the processor: {tp}");
    assert!(
        std::fs::read_dir(&out).unwrap().all(|e| !e.unwrap().file_name().to_string_lossy().starts_with("evil")),
        "a refused start opened a session"
    );

    // ---- attacks: forged data, phantom units, impostor queryables --------------------------------------
    let next = st["streams"].as_array().unwrap().iter().filter_map(|s| s["last_seq"].as_u64()).max().unwrap_or(0) + 50;
    let forged: Vec<(&str, String, Vec<u8>)> = vec![
        ("processor", format!("mocap/{rig}/sou/pose"), forged_sample("N0", epoch, next)),
        ("processor", format!("mocap/{rig}/sou/N0"), forged_sample("N0", epoch, next + 1)),
        ("processor", format!("mocap/{rig}/raw/N0"), forged_raw("N0", epoch, next)),
        ("smooth", format!("mocap/{rig}/pose"), b"pose-by-smooth".to_vec()),
        ("tpose", format!("mocap/{rig}/smooth/pose"), b"smooth-pose-by-tpose".to_vec()),
        ("recorder", format!("mocap/{rig}/sou/N1"), forged_sample("N1", epoch, next)),
        ("watch", format!("mocap/{rig}/pose"), b"pose-by-watch".to_vec()),
        ("blender", format!("mocap/{rig}/sou/N0"), forged_sample("N0", epoch, next + 2)),
        ("intruder", format!("mocap/{rig}/sou/N0"), forged_sample("N0", epoch, next + 3)),
    ];
    let mut tokens = Vec::new();
    for (id, key) in [
        ("processor", format!("mocap/{rig}/alive/pose")),
        ("watch", format!("mocap/{rig}/alive/N9")),
        ("recorder", format!("mocap/{rig}/alive/N8")),
    ] {
        tokens.push(sess[id].liveliness().declare_token(key).await.unwrap());
    }
    let mut impostors = Vec::new();
    for (id, key) in [
        ("processor", format!("mocap/{rig}/recorder/processor/control")),
        ("processor", rec_control.clone()),
        ("smooth", tpose_control.clone()),
        ("watch", tpose_status.clone()),
        ("recorder", format!("mocap/{rig}/bridge/history/*")),
        ("intruder", format!("mocap/{rig}/bridge/status")),
    ] {
        impostors.push(impostor(&sess[id], key).await);
    }
    let own_pose = b"pose-by-processor".to_vec();
    tokio::time::sleep(Duration::from_secs(2)).await;
    for _ in 0..5 {
        for (id, k, p) in &forged {
            sess[id].put(k.as_str(), p.clone()).await.unwrap();
        }
        mismatch.put(format!("mocap/{rig}/sou/N1"), forged_sample("N1", epoch, next + 4)).await.unwrap();
        sess["processor"].put(format!("mocap/{rig}/pose"), own_pose.clone()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    tokio::time::sleep(Duration::from_secs(2)).await;
    for (id, k, p) in &forged {
        assert!(!has_payload(&observer, p), "{id}'s forged put on {k} reached the operator's subscriber");
    }
    assert!(has_payload(&observer, &own_pose), "positive control: the processor may publish on the rig's pose key");
    let phantom = alive(&operator, rig).await;
    assert_eq!(
        phantom,
        BTreeSet::from([format!("mocap/{rig}/alive/N0"), format!("mocap/{rig}/alive/N1")]),
        "liveliness seen by the operator"
    );
    for (key, payload, want) in [
        (format!("mocap/{rig}/recorder/processor/control"), "status", 0),
        (rec_control.clone(), "status", 1),
        (tpose_control.clone(), "status", 1),
        (tpose_status.clone(), "", 1),
        (status_key.clone(), "", 1),
    ] {
        let r = replies(&operator, &key, (!payload.is_empty()).then_some(payload), Duration::from_secs(2)).await;
        let impostor = r.iter().any(|x| matches!(x, Ok(b) if b == b"impostor"));
        assert!(!impostor && r.len() == want, "{key}: {} replies (want {want}), impostor {impostor}", r.len());
    }
    let e = epoch.to_string();
    let h = replies(&operator, &format!("mocap/{rig}/bridge/history/N0?epoch={e};from=0;to=5"), None, Duration::from_secs(2)).await;
    assert!(h.iter().all(|x| !matches!(x, Ok(b) if b == b"impostor")), "an impostor answered the history");

    // ---- amplification: the streams' caches (@adv) are not readable by readers; history is paged ----
    let adv = format!("mocap/{rig}/sou/N0/@adv/**");
    // The recorder too: it fills gaps from the history below, and one cache query may be answered
    // with up to 12,000 replies. (That this key does answer where no ACL stands is shown by
    // recorder.rs::cache_queries_over_a_stalled_link_never_stall_a_port.)
    for id in ["watch", "blender", "processor", "recorder"] {
        let r = replies(&sess[id], &adv, None, Duration::from_secs(2)).await;
        assert!(r.is_empty(), "{id} read the zenoh-ext cache: {} replies", r.len());
    }
    let r = replies(&operator, &adv, None, Duration::from_secs(2)).await;
    assert!(r.is_empty(), "the operator read the zenoh-ext cache: {} replies", r.len());
    let hist = format!("mocap/{rig}/bridge/history/N0?epoch={e};from=0;to=100000000");
    let r = replies(&sess["watch"], &hist, None, Duration::from_secs(3)).await;
    let samples = r.iter().filter(|x| matches!(x, Ok(b) if b.first() == Some(&WIRE_VERSION))).count();
    let summary: serde_json::Value = r
        .iter()
        .rev()
        .find_map(|x| match x {
            Ok(b) => serde_json::from_slice(b).ok(),
            _ => None,
        })
        .unwrap_or_else(|| {
            panic!(
                "no history summary among {} replies (last: {:?})",
                r.len(),
                r.last().map(|x| match x {
                    Ok(b) | Err(b) => String::from_utf8_lossy(b).to_string(),
                })
            )
        });
    assert!(samples <= 1000 && samples > 0, "watch's full-range history query got {samples} samples");
    let served = summary["served"].as_array().unwrap();
    assert_eq!(served[1].as_u64().unwrap() - served[0].as_u64().unwrap() + 1, samples as u64, "{summary}");
    let bytes: usize = r
        .iter()
        .map(|x| match x {
            Ok(b) | Err(b) => b.len(),
        })
        .sum();
    eprintln!("history: one full-range reader query → {} replies, {bytes} bytes; summary {summary}", r.len());
    let wrong_epoch =
        replies(&sess["watch"], &format!("mocap/{rig}/bridge/history/N0?epoch=1;from=0;to=10"), None, Duration::from_secs(2)).await;
    match wrong_epoch.as_slice() {
        [Err(b)] => {
            let v: serde_json::Value = serde_json::from_slice(b).unwrap();
            assert_eq!((v["error"].as_str(), v["epoch"].as_u64()), (Some("wrong_epoch"), Some(epoch)), "{v}");
        }
        other => panic!("a wrong epoch should be one error reply naming the current one, got {other:?}"),
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let log = bridge.stderr_text();
    let warn_lines = log.lines().filter(|l| l.contains("Error replying")).count();
    assert!(warn_lines <= 2, "the bridge logged {warn_lines} 'Error replying' lines for the refused cache queries");

    // ---- allowed for readers: samples, frames, status, history, liveliness -----------------------------
    assert!(count_under(&watch_seen, &format!("mocap/{rig}/sou/")) > 100, "watch received few samples");
    assert!(count_under(&blender_seen, &format!("mocap/{rig}/pose")) > 20, "blender received few frames");
    assert!(count_under(&observer, &format!("mocap/{rig}/smooth/pose")) > 20, "smooth's frames did not arrive");
    for id in ["watch", "blender"] {
        for k in [&status_key, &rec_status, &tpose_status] {
            assert!(query_json(&sess[id], k, None).await.is_some(), "{id} could not read {k}");
        }
        // (watch sees its own phantom token locally; the operator, above, sees none of them.)
        let a = alive(&sess[id], rig).await;
        assert!(a.contains(&format!("mocap/{rig}/alive/N0")) && a.contains(&format!("mocap/{rig}/alive/N1")), "{id} sees {a:?}");
    }
    // ---- the mismatched and the unnamed identity get nothing ------------------------------------------
    // (Their own puts reach their own local subscriber; nothing else may.)
    let own_intruder = forged_sample("N0", epoch, next + 3);
    let own_mismatch = forged_sample("N1", epoch, next + 4);
    for (what, seen, s, own) in
        [("mismatch", &mismatch_seen, &mismatch, &own_mismatch), ("intruder", &intruder_seen, &sess["intruder"], &own_intruder)]
    {
        let from_network: Vec<String> =
            seen.lock().unwrap().iter().filter(|(_, v)| v.iter().any(|p| p != own)).map(|(k, _)| k.clone()).collect();
        assert!(from_network.is_empty(), "{what} received samples on {from_network:?}");
        assert!(query_json(s, &status_key, None).await.is_none(), "{what} got a status reply");
        assert!(alive(s, rig).await.is_empty(), "{what} sees liveliness");
    }

    // ---- allowed for the operator: mark, T-pose, reset (a pty has no DTR: an error reply that reached) --
    let m = replies(&operator, &rec_control, Some("mark ok-mark"), Duration::from_secs(3)).await;
    assert!(matches!(m.as_slice(), [Ok(_)]), "operator's mark: {m:?}");
    let t = query_json(&operator, &tpose_control, Some("tpose 1")).await.expect("tpose reply");
    assert_eq!(t["ok"], true, "{t}");
    assert_eq!(query_json(&operator, &tpose_status, None).await.unwrap()["tpose_requests"], 1);
    let (ok, text) = run_bin("sou-watch", &["-c", &cfg("operator"), "--rig", rig, "--control", "reset all"]);
    assert!(!ok && text.contains("DTR"), "operator's reset should reach the bridge and fail on a pty's DTR: {text}");
    let commands_now = query_json(&operator, &status_key, None).await.unwrap()["control"]["commands"].as_u64().unwrap();
    assert_eq!(commands_now, commands_after + 1, "the operator's reset did not reach the bridge");
    // Watch's own `sou-watch --control` is refused (no reply).
    let (ok, text) = run_bin("sou-watch", &["-c", &cfg("watch"), "--rig", rig, "--control", "reset all"]);
    assert!(!ok && !text.contains("DTR"), "watch's reset: {text}");

    let (ok, text) = run_bin("mocap-record", &["ctl", "-c", &cfg("operator"), "--rig", rig, "--recorder", "recorder", "stop"]);
    assert!(ok, "operator's stop: {text}");
    let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("s1").join("session.json")).unwrap()).unwrap();
    let notes: Vec<&str> = meta["annotations"].as_array().unwrap().iter().filter_map(|a| a["text"].as_str()).collect();
    assert_eq!(notes, vec!["ok-mark"], "annotations");
    let streams: BTreeSet<String> = meta["streams"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| format!("{}/{}", s["kind"].as_str().unwrap(), s["sou"].as_str().unwrap()))
        .collect();
    assert_eq!(streams, BTreeSet::from(["sou/N0".to_string(), "sou/N1".to_string()]), "the session holds a forged stream");
    for s in meta["streams"].as_array().unwrap() {
        assert_eq!((s["conflicts"].as_u64(), s["lost"].as_u64()), (Some(0), Some(0)), "{s}");
    }
    assert!(meta["rejected"].as_object().unwrap().is_empty(), "forged samples reached the recorder: {}", meta["rejected"]);
    let (ok, text) = run_bin("mocap-record", &["verify", out.join("s1").to_str().unwrap()]);
    assert!(ok, "verify: {text}");

    drop((tokens, impostors));
    for p in [recorder, smooth, tpose] {
        let (ok, _) = p.interrupt(Duration::from_secs(15));
        assert!(ok);
    }
    let (ok, _) = bridge.interrupt(Duration::from_secs(10));
    assert!(ok, "bridge did not exit cleanly on SIGINT");
}

/// A two-unit body (N0 the anchor, N1 its child) for the processors on two simulated units.
fn two_unit_body(d: &Path) -> String {
    let p = d.join("body2.json");
    if !p.exists() {
        std::fs::write(&p, mocap_tests::TWO_UNIT_BODY).unwrap();
    }
    p.to_str().unwrap().to_string()
}

/// Per-rig scoping (secure-bridge-rigs.json5): alice's bridge is the hub, bob's bridge a client of it.
/// An identity of one rig reaches nothing of the other; one recorder cannot serve another's key.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn per_rig_identities_stay_in_their_rig() {
    if openssl_missing() {
        eprintln!("SKIPPED secure per-rig test: openssl is not installed (apt-get install openssl)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let certs = d.join("certs");
    let port = unused_port();
    make_certs(
        &certs,
        port,
        Some("secure-bridge-rigs.json5"),
        &["bridge", "bridge-bob", "recorder-alice", "recorder-bob", "watch-alice", "operator"],
    );
    let hub = hub_endpoint(&certs);
    let cfg = |n: &str| certs.join(format!("{n}.json5")).to_str().unwrap().to_string();
    let (ta, tb) = (d.join("a"), d.join("b"));
    std::fs::create_dir_all(&ta).unwrap();
    std::fs::create_dir_all(&tb).unwrap();
    let bridge = Proc::start(
        "sou-bridge",
        &["-c", &cfg("bridge"), "--listen", &hub, "--rig", "alice", "--port", &format!("{}/ttySOU*", ta.display()), "--rescan", "0.2"],
        d,
    );
    let _sa =
        Proc::start("sou-sim", &["--count", "1", "--dir", ta.to_str().unwrap(), "--rate", "50", "--duration", "90", "--boot", "0.2"], d);
    let _sb =
        Proc::start("sou-sim", &["--count", "1", "--dir", tb.to_str().unwrap(), "--rate", "50", "--duration", "90", "--boot", "0.2"], d);
    let operator = eventually(Duration::from_secs(20), || async { client(&certs, "operator", &[]).await.ok() })
        .await
        .unwrap_or_else(|| panic!("operator could not connect; hub stderr:\n{}", bridge.stderr_text()));
    let bob = Proc::start(
        "sou-bridge",
        &["-c", &cfg("bridge-bob"), "--rig", "bob", "--port", &format!("{}/ttySOU*", tb.display()), "--rescan", "0.2"],
        d,
    );
    for r in ["alice", "bob"] {
        let k = format!("mocap/{r}/bridge/status");
        eventually(Duration::from_secs(30), || async {
            query_json(&operator, &k, None).await.filter(|s| s["sous"].as_array().is_some_and(|a| !a.is_empty()))
        })
        .await
        .unwrap_or_else(|| panic!("{k}: no answer; bob's bridge:\n{}", bob.stderr_text()));
    }
    let ra = Proc::start(
        "mocap-record",
        &["run", "-c", &cfg("recorder-alice"), "--out", d.join("sa").to_str().unwrap(), "--rig", "alice", "--recorder", "recorder-alice"],
        d,
    );
    let rb = Proc::start(
        "mocap-record",
        &["run", "-c", &cfg("recorder-bob"), "--out", d.join("sb").to_str().unwrap(), "--rig", "bob", "--recorder", "recorder-bob"],
        d,
    );
    let (ka, kb) = ("mocap/alice/recorder/recorder-alice/status", "mocap/bob/recorder/recorder-bob/status");
    for k in [ka, kb] {
        eventually(Duration::from_secs(30), || query_json(&operator, k, None))
            .await
            .unwrap_or_else(|| panic!("{k}: {}{}", ra.stderr_text(), rb.stderr_text()));
    }
    // One name, one node, per rig: a second recorder-alice and a second bridge for bob refuse.
    let (c1, c2, out2) = (cfg("recorder-alice"), cfg("bridge-bob"), d.join("sa2").to_str().unwrap().to_string());
    let none = format!("{}/none/ttySOU*", d.display());
    let two = tokio::task::spawn_blocking(move || {
        assert_second_refused(
            "mocap-record",
            &["run", "-c", &c1, "--out", &out2, "--rig", "alice", "--recorder", "recorder-alice"],
            "mocap/alice/recorder/recorder-alice/control",
        );
        assert_second_refused("sou-bridge", &["-c", &c2, "--rig", "bob", "--port", &none], "mocap/bob/bridge/control");
    });
    tokio::time::timeout(Duration::from_secs(60), two).await.expect("a second node neither refused nor stopped").unwrap();
    let wa = client(&certs, "watch-alice", &[]).await.unwrap();
    let rec_a = client(&certs, "recorder-alice", &[]).await.unwrap();
    let alice_seen = watch(&wa, "mocap/alice/sou/*").await;
    let bob_seen = watch(&wa, "mocap/bob/sou/*").await;
    // In a session of its own (a client dispatches what arrives to every local subscriber it matches).
    let wa2 = client(&certs, "watch-alice", &[]).await.unwrap();
    let any_seen = watch(&wa2, "mocap/*/sou/*").await;
    // recorder-alice tries to serve bob's recorder's control key.
    let bob_ctl = "mocap/bob/recorder/recorder-bob/control";
    let _imp = impostor(&rec_a, bob_ctl.to_string()).await;
    // bob's bridge tries alice's raw key.
    let bridge_bob = client(&certs, "bridge-bob", &[]).await.unwrap();
    tokio::time::sleep(Duration::from_secs(3)).await;
    let op_seen = watch(&operator, "mocap/alice/sou/*").await;
    for _ in 0..5 {
        bridge_bob.put("mocap/alice/sou/N0", b"forged-by-bob".to_vec()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert!(count_under(&alice_seen, "mocap/alice/sou/") > 50, "watch-alice should read alice");
    assert_eq!(count_under(&bob_seen, "mocap/"), 0, "watch-alice read bob's samples");
    assert_eq!(count_under(&any_seen, "mocap/"), 0, "a wildcard-rig subscription of watch-alice was served");
    assert!(!has_payload(&op_seen, b"forged-by-bob"), "bob's bridge published on alice's key");
    assert!(query_json(&wa, "mocap/bob/bridge/status", None).await.is_none(), "watch-alice read bob's status");
    assert!(query_json(&wa, "mocap/alice/bridge/status", None).await.is_some(), "watch-alice cannot read alice's status");
    let r = replies(&operator, bob_ctl, Some("status"), Duration::from_secs(2)).await;
    assert!(r.len() == 1 && !r.iter().any(|x| matches!(x, Ok(b) if b == b"impostor")), "bob's recorder control: {r:?}");
    let r = replies(&rec_a, "mocap/bob/bridge/history/N0?epoch=1;from=0;to=1", None, Duration::from_millis(1500)).await;
    assert!(r.is_empty(), "recorder-alice queried bob's history");
    // The operator of both rigs steers both.
    for (rec, k) in [("recorder-alice", "alice"), ("recorder-bob", "bob")] {
        let (ok, text) = run_bin("mocap-record", &["ctl", "-c", &cfg("operator"), "--rig", k, "--recorder", rec, "status"]);
        assert!(ok, "{rec}: {text}");
    }
    drop((wa, wa2, rec_a, bridge_bob, operator));
    for p in [ra, rb, bob] {
        let _ = p.interrupt(Duration::from_secs(10));
    }
    let (ok, _) = bridge.interrupt(Duration::from_secs(10));
    assert!(ok);
}

/// The secure profile under load for MOCAP_SOAK_SECONDS (default 600): 6 units × 100 Hz, a recorder
/// and two chained processors, every node a client of the bridge hub over the profile's transport
/// (QUIC; MOCAP_SOAK_PROTO=tls runs the same over zenoh's TLS link, for comparison). No link may drop,
/// no node may die, the processors keep publishing, and the session equals the bridge's own log.
/// Run by .ci/run; by hand: `cargo test --workspace secure_soak -- --ignored --nocapture`.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
#[ignore = "a 10-minute soak: .ci/run runs it"]
async fn secure_soak() {
    if openssl_missing() {
        eprintln!("SKIPPED secure soak: openssl is not installed (apt-get install openssl)");
        return;
    }
    let secs: u64 = std::env::var("MOCAP_SOAK_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(600);
    let proto = std::env::var("MOCAP_SOAK_PROTO").unwrap_or_else(|_| "quic".into());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let certs = d.join("certs");
    let port = unused_port();
    make_certs(&certs, port, None, &["bridge", "recorder", "smooth", "tpose", "operator"]);
    if proto != "quic" {
        for e in std::fs::read_dir(&certs).unwrap() {
            let p = e.unwrap().path();
            if p.extension().and_then(|x| x.to_str()) == Some("json5") {
                let t = std::fs::read_to_string(&p)
                    .unwrap()
                    .replace("quic/", &format!("{proto}/"))
                    .replace("[\"quic\"]", &format!("[\"{proto}\"]"));
                std::fs::write(&p, t).unwrap();
            }
        }
    }
    let hub = hub_endpoint(&certs);
    let cfg = |n: &str| certs.join(format!("{n}.json5")).to_str().unwrap().to_string();
    let rig = "soak";
    let log = d.join("bridge-table4.log");
    let mut sim = Proc::start(
        "sou-sim",
        &["--count", "6", "--dir", d.to_str().unwrap(), "--rate", "100", "--duration", &(secs + 120).to_string(), "--boot", "0.2"],
        d,
    );
    let glob = format!("{}/ttySOU*", d.display());
    let mut bridge = Proc::start(
        "sou-bridge",
        &["-c", &cfg("bridge"), "--listen", &hub, "--rig", rig, "--port", &glob, "--rescan", "0.2", "--log", log.to_str().unwrap()],
        d,
    );
    let operator =
        eventually(Duration::from_secs(30), || async { client(&certs, "operator", &[]).await.ok() }).await.expect("operator session");
    let status_key = format!("mocap/{rig}/bridge/status");
    eventually(Duration::from_secs(30), || async {
        query_json(&operator, &status_key, None).await.filter(|s| s["sous"].as_array().is_some_and(|a| a.len() == 6))
    })
    .await
    .unwrap_or_else(|| panic!("no six units; bridge:\n{}", bridge.stderr_text()));
    let out = d.join("sessions");
    let mut recorder = Proc::start(
        "mocap-record",
        &["run", "-c", &cfg("recorder"), "--out", out.to_str().unwrap(), "--rig", rig, "--recorder", "recorder"],
        d,
    );
    let mut smooth = Proc::start(
        "mocap-process",
        &[
            "stream",
            "-c",
            &cfg("smooth"),
            "--rig",
            rig,
            "--name",
            "smooth",
            "--output",
            &format!("mocap/{rig}/smooth"),
            "--smooth",
            "one-euro:mincutoff=1,beta=0.05",
        ],
        d,
    );
    let mut tpose = Proc::start(
        "mocap-process",
        &[
            "stream",
            "-c",
            &cfg("tpose"),
            "--rig",
            rig,
            "--name",
            "tpose",
            "--input",
            &format!("mocap/{rig}/smooth/pose"),
            "--output",
            &format!("mocap/{rig}"),
            "--tpose-seconds",
            "2",
        ],
        d,
    );
    let tpose_status = format!("mocap/{rig}/processor/tpose/status");
    for k in [format!("mocap/{rig}/recorder/recorder/status"), tpose_status.clone(), format!("mocap/{rig}/smooth/processor/smooth/status")]
    {
        eventually(Duration::from_secs(30), || query_json(&operator, &k, None)).await.unwrap_or_else(|| panic!("{k} did not answer"));
    }
    let r = query_json(&operator, &format!("mocap/{rig}/recorder/recorder/control"), Some("start soak")).await.expect("start reply");
    assert_eq!(r["ok"], true, "{r}");
    let counters = |s: &serde_json::Value| {
        (
            s["zenoh"]["transports_opened"].as_u64().unwrap(),
            s["zenoh"]["transports_closed"].as_u64().unwrap(),
            s["zenoh"]["links_closed"].as_u64().unwrap(),
        )
    };
    let base = counters(&query_json(&operator, &status_key, None).await.unwrap());
    let frames0 = query_json(&operator, &tpose_status, None).await.unwrap()["frames"].as_u64().unwrap();
    let t0 = std::time::Instant::now();
    let mut drops = Vec::new();
    let mut last_frames = frames0;
    while t0.elapsed() < Duration::from_secs(secs) {
        tokio::time::sleep(Duration::from_secs(30.min(secs))).await;
        for (name, p) in
            [("bridge", &mut bridge), ("recorder", &mut recorder), ("smooth", &mut smooth), ("tpose", &mut tpose), ("sou-sim", &mut sim)]
        {
            if let Ok(Some(st)) = p.child.try_wait() {
                panic!("{name} died after {:?} ({st}):\n{}", t0.elapsed(), p.stderr_text());
            }
        }
        // (On a loaded machine one query can time out: a status that never comes is the failure.)
        let st = eventually(Duration::from_secs(20), || query_json(&operator, &status_key, None)).await.expect("bridge status");
        let c = counters(&st);
        let f = eventually(Duration::from_secs(20), || query_json(&operator, &tpose_status, None)).await.expect("tpose status")["frames"]
            .as_u64()
            .unwrap();
        eprintln!(
            "soak {proto} {:>4} s: transports opened {} closed {}, links closed {}; tpose frames +{}",
            t0.elapsed().as_secs(),
            c.0 - base.0,
            c.1 - base.1,
            c.2 - base.2,
            f - last_frames
        );
        if c != base {
            drops.push((t0.elapsed().as_secs(), c));
        }
        assert!(f > last_frames, "the processors stopped publishing after {:?}", t0.elapsed());
        last_frames = f;
    }
    let r = query_json(&operator, &format!("mocap/{rig}/recorder/recorder/control"), Some("stop")).await.expect("stop reply");
    assert_eq!(r["ok"], true, "{r}");
    eprintln!("soak {proto}: {secs} s, session received {} recovered {} lost {}", r["received"], r["recovered"], r["lost"]);
    assert!(drops.is_empty(), "links dropped during the soak over {proto} (seconds, (transports opened, closed, links closed)): {drops:?}");
    super::recorder::assert_lossless(&out.join("soak"), &log);
    for p in [recorder, smooth, tpose, bridge] {
        let name = p.name.clone();
        let (ok, _) = p.interrupt(Duration::from_secs(30));
        assert!(ok, "{name} did not stop cleanly");
    }
}
