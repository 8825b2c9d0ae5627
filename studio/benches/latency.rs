//! Zenoh sample → WebSocket send latency of the studio's pose path, with two browsers connected.
//!
//!   cargo bench -p mocap-studio --bench latency [-- --seconds 20 --hz 200 --clients 2]
//!
//! The studio runs in-process on a loopback Zenoh network; a second session publishes 12-joint
//! PoseFrames at `--hz` (their t_us = this machine's clock at the put); `--clients` WebSocket clients
//! read everything. Reported: the studio's own figure (the Zenoh callback's arrival → the WebSocket
//! send of that frame completed), and put → received by the client (the whole hop, same clock).

use std::time::{Duration, Instant};

use futures::StreamExt;
use mocap_body::Body;
use mocap_studio::hub::unix_us;
use mocap_studio::StudioConfig;
use mocap_wire::{encode, keys, PoseFrame, PoseJoint, WIRE_VERSION};
use tokio_util::sync::CancellationToken;

fn arg(name: &str, default: f64) -> f64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn pct(v: &mut [u64], p: f64) -> u64 {
    v.sort_unstable();
    if v.is_empty() {
        return 0;
    }
    v[((v.len() as f64 - 1.0) * p).round() as usize]
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let seconds = arg("--seconds", 20.0);
    let hz = arg("--hz", 200.0);
    let clients = arg("--clients", 2.0) as usize;
    let rig = "bench";
    let mut c = zenoh::Config::default();
    c.insert_json5("listen/endpoints", "[\"tcp/127.0.0.1:0\"]").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let studio_session = zenoh::open(c).await.unwrap();
    let loc = studio_session.info().locators().await.into_iter().next().unwrap().to_string();
    let mut c = zenoh::Config::default();
    c.insert_json5("connect/endpoints", &format!("[\"{loc}\"]")).unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let publisher = zenoh::open(c).await.unwrap();
    let stop = CancellationToken::new();
    let config = StudioConfig::new("127.0.0.1:0".parse().unwrap(), None, Some(rig.into()), Body::table1());
    let running = mocap_studio::start(config, studio_session, stop.clone()).await.unwrap();
    let hub = running.hub.clone();
    let url = format!("ws://{}/ws", running.addr);

    let mut readers = Vec::new();
    for _ in 0..clients {
        let (mut ws, _) = tokio_tungstenite::connect_async(url.clone()).await.unwrap();
        let stop = stop.clone();
        readers.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut warm = true;
            let t0 = Instant::now();
            loop {
                let m = tokio::select! {
                    _ = stop.cancelled() => break,
                    m = ws.next() => m,
                };
                let Some(Ok(tokio_tungstenite::tungstenite::Message::Text(t))) = m else { break };
                let now = unix_us();
                if warm && t0.elapsed() > Duration::from_secs(2) {
                    warm = false;
                }
                if warm || !t.as_str().contains("\"type\":\"pose\"") {
                    continue;
                }
                let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                lat.push(now.saturating_sub(v["t_us"].as_u64().unwrap()));
            }
            lat
        }));
    }

    let body = Body::table1();
    let p = publisher.declare_publisher(keys::pose(rig)).await.unwrap();
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / hz));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    let warmup = Duration::from_secs(2);
    let started = Instant::now();
    let mut seq = 0u64;
    let mut cleared = false;
    while started.elapsed() < warmup + Duration::from_secs_f64(seconds) {
        tick.tick().await;
        if !cleared && started.elapsed() > warmup {
            hub.stats.lock().unwrap().pose_latency_us.clear();
            cleared = true;
        }
        let joints = body
            .nodes()
            .iter()
            .enumerate()
            .map(|(i, n)| {
                let a = 0.01 * seq as f64 + i as f64 * 0.1;
                PoseJoint { node: n.id.clone(), q: [(a / 2.0).cos(), (a / 2.0).sin() * 0.6, (a / 2.0).sin() * 0.8, 0.0] }
            })
            .collect();
        let f = PoseFrame { format: WIRE_VERSION, epoch: 1, seq, t_us: unix_us(), joints };
        p.put(encode(&f)).await.unwrap();
        seq += 1;
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    stop.cancel();
    let mut e2e: Vec<u64> = Vec::new();
    let mut per_client = Vec::new();
    for r in readers {
        let l = r.await.unwrap();
        per_client.push(l.len());
        e2e.extend(l);
    }
    let (mut studio_lat, skipped): (Vec<u64>, u64) = {
        let s = hub.stats.lock().unwrap();
        (s.pose_latency_us.iter().map(|&x| x as u64).collect(), s.pose_skipped)
    };
    let n = studio_lat.len();
    println!("input: {seq} frames of 12 joints at {hz} Hz over {seconds} s (+2 s warm-up); {clients} browsers");
    println!(
        "frames per browser: {per_client:?} ({:.1}/s each); skipped by the 60 Hz throttle: {skipped}",
        per_client.first().copied().unwrap_or(0) as f64 / seconds
    );
    println!(
        "studio: Zenoh sample → WebSocket send, {n} sends: p50 {} µs, p99 {} µs, max {} µs",
        pct(&mut studio_lat, 0.5),
        pct(&mut studio_lat, 0.99),
        pct(&mut studio_lat, 1.0)
    );
    println!(
        "whole hop: publisher put → received by the client: p50 {} µs, p99 {} µs, max {} µs",
        pct(&mut e2e, 0.5),
        pct(&mut e2e, 0.99),
        pct(&mut e2e, 1.0)
    );
}
