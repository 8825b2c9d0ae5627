//! Live latency (issue 12, item 8), a bench binary: 6 raw-mode units (`sou-sim --format v3`, 200
//! frames/s, both sensors) → the real `sou-bridge` (VQF per sensor) → the real `mocap-process
//! stream` (T-pose over the first 2 s, 60 Hz, `--delay-ms` auto or fixed) → a subscriber here, all on
//! loopback. The latency of a PoseFrame is the time it is received here minus its time of validity
//! `t_us` (bridge clock): the moment its newest data was measured, so it includes the alignment delay
//! the processor waits for every unit to bracket that moment. The raw samples' `arrival_us − t_us`
//! (what the bridge's arrival adds to the time of validity) is printed beside it.
//!
//! Needs the release binaries: `cargo build --release --workspace --bins`, then
//! `cargo bench -p mocap-tests --bench live` (`-- auto`, `-- 10` for one delay; `--seconds N`).

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mocap_tests::{eventually, loopback_session, query_json, Proc};
use mocap_wire::{keys, PoseFrame, RawSample};

fn unix_us() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_micros() as u64).unwrap_or(0)
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() as f64 - 1.0) * p).round() as usize]
}

async fn run(delay: &str, seconds: u64) {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (session, loc) = loopback_session().await;
    let rig = "live";
    let poses: Arc<Mutex<Vec<(u64, u64)>>> = Default::default();
    let p2 = poses.clone();
    let _sub = session
        .declare_subscriber(keys::pose(rig))
        .callback(move |s| {
            let now = unix_us();
            if let Ok(f) = mocap_wire::decode::<PoseFrame>(&s.payload().to_bytes()) {
                p2.lock().unwrap().push((now, f.t_us));
            }
        })
        .await
        .unwrap();
    let arrivals: Arc<Mutex<Vec<f64>>> = Default::default();
    let a2 = arrivals.clone();
    let _raw = session
        .declare_subscriber(keys::raw_all(rig))
        .callback(move |s| {
            if let Ok(r) = mocap_wire::decode::<RawSample>(&s.payload().to_bytes()) {
                a2.lock().unwrap().push(r.arrival_us as f64 - r.t_us as f64);
            }
        })
        .await
        .unwrap();
    let z = ["--connect", loc.as_str(), "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting"];
    let glob = format!("{}/ttySOU*@500000", d.display());
    let mut a = vec!["--rig", rig, "--port", &glob, "--rescan", "0.2"];
    a.extend_from_slice(&z);
    let _bridge = Proc::start("sou-bridge", &a, d);
    let mut a = vec!["stream", "--rig", rig, "--name", "live", "--tpose-seconds", "2", "--rate", "60", "--delay-ms", delay];
    a.extend_from_slice(&z);
    let _stream = Proc::start("mocap-process", &a, d);
    let st_key = keys::processor_status(&keys::rig_prefix(rig), "live");
    eventually(Duration::from_secs(30), || query_json(&session, &st_key, None)).await.expect("the processor never answered");
    // The bridge's clock against ours (both UTC-anchored monotonic clocks of this machine).
    let bst = keys::bridge_status(rig);
    let mut offset = None;
    for _ in 0..5 {
        let t0 = unix_us();
        if let Some(st) = query_json(&session, &bst, None).await {
            let t1 = unix_us();
            let o = st["now_us"].as_u64().unwrap_or(0) as f64 - (t0 + t1) as f64 / 2.0;
            if offset.is_none_or(|(_, rtt)| (t1 - t0) < rtt) {
                offset = Some((o, t1 - t0));
            }
        }
    }
    let (offset, rtt) = offset.expect("bridge status");
    let total = seconds + 8;
    let mut sim = Proc::start(
        "sou-sim",
        &["--count", "6", "--format", "v3", "--dir", d.to_str().unwrap(), "--duration", &total.to_string(), "--boot", "0.2"],
        d,
    );
    let started = unix_us();
    let t = Instant::now();
    let (ok, _) = sim.wait_output(Duration::from_secs(total + 30));
    assert!(ok, "sou-sim: {}", sim.stderr_text());
    let wall = t.elapsed().as_secs_f64();
    let status = query_json(&session, &st_key, None).await.unwrap_or_default();
    // After the T-pose and the automatic delay's warm-up (8 s), until the units stop.
    let from = started as f64 + 8e6 + offset;
    let mut lat: Vec<f64> =
        poses.lock().unwrap().iter().filter(|(_, t)| *t as f64 > from).map(|(rx, t)| *rx as f64 + offset - *t as f64).collect();
    // p99 per 5 s of the units' time: how the automatic delay settles.
    let windows: Vec<String> = {
        let all = poses.lock().unwrap().clone();
        let mut w: std::collections::BTreeMap<u64, Vec<f64>> = Default::default();
        for (rx, t) in all.iter().filter(|(_, t)| *t as f64 > from) {
            w.entry(((*t as f64 - from) / 5e6) as u64).or_default().push(*rx as f64 + offset - *t as f64);
        }
        w.into_iter()
            .map(|(k, mut v)| {
                v.sort_by(|a, b| a.total_cmp(b));
                format!("{}–{} s: p99 {:.1} ms", 8 + k * 5, 13 + k * 5, pct(&v, 0.99) / 1e3)
            })
            .collect()
    };
    lat.sort_by(|a, b| a.total_cmp(b));
    let mut arr = arrivals.lock().unwrap().clone();
    arr.sort_by(|a, b| a.total_cmp(b));
    println!(
        "--delay-ms {delay}: {} PoseFrames over {:.0} s (6 v3 units × 200 Hz, 12 sensors); time of validity → received: p50 {:.1} ms, p90 {:.1} ms, p99 {:.1} ms, max {:.1} ms (target p99 ≤ 15 ms); the processor's delay {} ms; bridge arrival − time of validity p50 {:.2} ms; clock offset {:.0} µs (±{} µs)",
        lat.len(),
        wall - 8.0,
        pct(&lat, 0.5) / 1e3,
        pct(&lat, 0.9) / 1e3,
        pct(&lat, 0.99) / 1e3,
        lat.last().copied().unwrap_or(f64::NAN) / 1e3,
        status["delay_ms"],
        pct(&arr, 0.5) / 1e3,
        offset,
        rtt / 2
    );
    println!("  by window after the start: {}", windows.join("; "));
}

fn main() {
    // `cargo bench` adds `--bench`; `--seconds N` is ours; the other words are delays.
    let mut seconds = 20;
    let mut delays = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        if a == "--seconds" {
            seconds = args.next().and_then(|s| s.parse().ok()).expect("--seconds N");
        } else if a == "auto" || a.parse::<f64>().is_ok() {
            delays.push(a);
        }
    }
    if delays.is_empty() {
        delays = vec!["auto".into(), "10".into()];
    }
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(async {
        for d in &delays {
            run(d, seconds).await;
        }
    });
}
