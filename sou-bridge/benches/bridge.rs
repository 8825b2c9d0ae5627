//! Bridge benchmarks (a bench binary, not a timed test):
//!
//! 1. throughput — lines/s through decode → number → encode → put (with its zenoh-ext SourceInfo), on one
//!    thread, with a subscriber connected over loopback TCP. Median of several runs.
//! 2. latency — 12 SOUs × 100 Hz written into real pseudo-terminals, read by the real bridge
//!    (`sou_bridge::run`), received by a subscriber in another Zenoh session over loopback TCP:
//!    p50 / p99 / max of (receive time − write time).
//! 3. latency-v3 — the same for raw-mode units: 6 units × 200 v3 frames/s with both sensors (12
//!    sensors fused by VQF on the bridge), frame written → its fused SouSample received.
//!
//! `cargo bench -p sou-bridge --bench bridge` (add `-- throughput`, `-- latency` or `-- latency-v3`
//! for one part).

use std::io::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::BytesMut;
use mocap_wire::line::format_v1;
use mocap_wire::{decode, keys, SouLine, SouLineCodec, SouSample};
use sou_bridge::clock::UtcClock;
use sou_bridge::hub::Hub;
use sou_bridge::publish::{self, PublishSettings};
use tokio_util::codec::Decoder;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() as f64 - 1.0) * p).round() as usize]
}

async fn pair() -> (zenoh::Session, zenoh::Session) {
    let mut a = zenoh::Config::default();
    a.insert_json5("listen/endpoints", "[\"tcp/127.0.0.1:0\"]").unwrap();
    a.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let a = zenoh::open(a).await.unwrap();
    let loc = a.info().locators().await[0].to_string();
    let mut b = zenoh::Config::default();
    b.insert_json5("connect/endpoints", &format!("[\"{loc}\"]")).unwrap();
    b.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let b = zenoh::open(b).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    (a, b)
}

/// One byte stream per SOU (each port carries one SOU).
fn input(lines: usize, sous: usize) -> Vec<Vec<u8>> {
    (0..sous)
        .map(|k| {
            let mut s = String::new();
            for i in 0..lines / sous {
                let a = (i % 36000) as f64 / 100.0;
                s.push_str(&format_v1(&format!("N{k}"), [a, -12.5, 170.25], [359.99 - a, 45.0, -0.5]));
                s.push_str("\r\n");
            }
            s.into_bytes()
        })
        .collect()
}

async fn throughput() {
    let (bridge, client) = pair().await;
    let received = Arc::new(AtomicU64::new(0));
    let r = received.clone();
    let _sub = client
        .declare_subscriber(keys::sou_all("bench"))
        .callback(move |_| {
            r.fetch_add(1, Ordering::Relaxed);
        })
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    const LINES: usize = 200_000;
    let bytes = input(LINES, 12);
    let settings = PublishSettings { cache_samples: 7200, heartbeat: Duration::from_millis(500), serve: tokio::runtime::Handle::current() };
    let bridge2 = bridge.clone();
    let out = tokio::task::spawn_blocking(move || {
        // The publishers' caches answer from this hub's history (no query comes in this benchmark).
        let cache_hub = Arc::new(Hub::new("bench".into(), UtcClock::new(), Duration::from_secs(300), 300 * 250));
        let pubs: Vec<_> = (0..12)
            .map(|i| publish::declare(&bridge2, cache_hub.clone(), sou_bridge::hub::StreamKind::Sou, &format!("N{i}"), &settings).unwrap())
            .collect();
        let mut decode_only = Vec::new();
        let mut no_put = Vec::new();
        let mut full = Vec::new();
        for _run in 0..5 {
            for mode in 0..3 {
                let hub = Hub::new("bench".into(), UtcClock::new(), Duration::from_secs(300), 300 * 250);
                let names: Vec<String> = (0..12).map(|k| format!("p{k}")).collect();
                names.iter().for_each(|p| hub.port_opened(p));
                let mut codecs: Vec<SouLineCodec> = (0..12).map(|_| SouLineCodec::new()).collect();
                let mut bufs: Vec<BytesMut> = (0..12).map(|_| BytesMut::new()).collect();
                let chunks: Vec<Vec<&[u8]>> = bytes.iter().map(|b| b.chunks(512).collect()).collect();
                let mut n = 0usize;
                let t0 = Instant::now();
                // Reads of 512 bytes, like a serial port's, round robin over the ports.
                for c in 0..chunks[0].len() {
                    for k in 0..12 {
                        let Some(chunk) = chunks[k].get(c) else { continue };
                        let (codec, buf) = (&mut codecs[k], &mut bufs[k]);
                        buf.extend_from_slice(chunk);
                        while let Some(item) = codec.decode(buf).unwrap() {
                            if let SouLine::Sample(line) = item {
                                if mode == 0 {
                                    n += 1;
                                    continue;
                                }
                                let now = Instant::now();
                                let (s, payload) = hub.accept(&names[k], line, hub.clock.at(now), now).unwrap();
                                if mode == 2 {
                                    let idx = s.sou[1..].parse::<usize>().unwrap();
                                    pubs[idx].put(s.seq, payload).unwrap();
                                } else {
                                    std::hint::black_box(payload);
                                }
                                n += 1;
                            }
                        }
                    }
                }
                let rate = n as f64 / t0.elapsed().as_secs_f64();
                [&mut decode_only, &mut no_put, &mut full][mode].push(rate);
            }
        }
        (median(decode_only), median(no_put), median(full))
    })
    .await
    .unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    println!("throughput (one thread, {LINES} v1 lines, 12 SOUs, median of 5 runs):");
    println!("  decode only                       {:>12.0} lines/s", out.0);
    println!("  decode + number + encode          {:>12.0} lines/s", out.1);
    println!("  decode + number + encode + put    {:>12.0} lines/s   (target ≥ 200,000)", out.2);
    println!("  subscriber received {} samples over loopback TCP", received.load(Ordering::Relaxed));
}

/// What each simulated port writes: a v1 line or a v3 frame (its bytes for SOU `i`, item `k`).
#[derive(Clone, Copy, PartialEq)]
enum Feed {
    V1,
    V3,
}

fn item(feed: Feed, i: usize, k: usize) -> Vec<u8> {
    match feed {
        Feed::V1 => (format_v1(&format!("N{i}"), [10.0, 1.0, 2.0], [20.0, 3.0, 4.0]) + "\r\n").into_bytes(),
        Feed::V3 => {
            use mocap_wire::frame::{flags, ranges};
            // A slowly turning sensor pair: counts that change every frame (never "frozen").
            let s = |j: i16| Some(mocap_wire::RawImu { acc: [j, -j, 2048], gyr: [164 + j, -20, 3], mag: [160, j, -290] });
            let j = (k % 50) as i16;
            let fl =
                flags::S0_PRESENT | flags::S1_PRESENT | if k.is_multiple_of(2) { flags::S0_MAG_FRESH | flags::S1_MAG_FRESH } else { 0 };
            mocap_wire::V3Frame {
                sou: format!("N{i}"),
                seq: k as u32,
                t_us: 1000 + 5000 * k as u32,
                flags: fl,
                ranges: ranges::FULL,
                sensors: [s(j), s(-j)],
            }
            .to_wire()
        }
    }
}

async fn latency(feed: Feed) {
    let (sous, rate): (usize, f64) = match feed {
        Feed::V1 => (12, 100.0),
        Feed::V3 => (6, 200.0),
    };
    const SECONDS: f64 = 10.0;
    let rig = if feed == Feed::V1 { "lat" } else { "latv3" };
    let dir = tempfile::tempdir().unwrap();
    let (bridge_session, client) = pair().await;
    let n_lines = (rate * SECONDS) as usize;
    // write instants per SOU and line index; receive instants per SOU and seq (= line index)
    let writes: Arc<Vec<Mutex<Vec<Option<Instant>>>>> = Arc::new((0..sous).map(|_| Mutex::new(vec![None; n_lines])).collect());
    let recvs: Arc<Vec<Mutex<Vec<Option<Instant>>>>> = Arc::new((0..sous).map(|_| Mutex::new(vec![None; n_lines])).collect());
    let r = recvs.clone();
    let _sub = client
        .declare_subscriber(keys::sou_all(rig))
        .callback(move |s| {
            let now = Instant::now();
            if let Ok(x) = decode::<SouSample>(&s.payload().to_bytes()) {
                let i: usize = x.sou[1..].parse().unwrap();
                if let Some(slot) = r[i].lock().unwrap().get_mut(x.seq as usize) {
                    *slot = Some(now);
                }
            }
        })
        .await
        .unwrap();
    let mut ptys = Vec::new();
    for i in 0..sous {
        let link = dir.path().join(format!("ttyL{i}"));
        ptys.push(make_pty(&link));
    }
    let mut config = sou_bridge::BridgeConfig::new(rig);
    config.ports = vec![format!("{}/ttyL*", dir.path().display())];
    if feed == Feed::V3 {
        config.ports = vec![format!("{}/ttyL*@500000", dir.path().display())];
    }
    config.rescan = Duration::from_millis(100);
    let shutdown = tokio_util::sync::CancellationToken::new();
    let bridge = tokio::spawn(sou_bridge::run(config, bridge_session.clone(), shutdown.clone()));
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let start = Instant::now();
    let mut threads = Vec::new();
    for (i, mut master) in ptys.into_iter().enumerate() {
        let w = writes.clone();
        threads.push(std::thread::spawn(move || {
            let offset = Duration::from_secs_f64(i as f64 / (rate * sous as f64));
            for k in 0..n_lines {
                let due = start + offset + Duration::from_secs_f64(k as f64 / rate);
                let now = Instant::now();
                if due > now {
                    std::thread::sleep(due - now);
                }
                let bytes = item(feed, i, k);
                let t = Instant::now();
                master.write_all(&bytes).unwrap();
                w[i].lock().unwrap()[k] = Some(t);
            }
            master
        }));
    }
    let masters: Vec<_> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    tokio::time::sleep(Duration::from_millis(500)).await;
    shutdown.cancel();
    let _ = bridge.await;
    drop(masters);
    let mut lat = Vec::new();
    let mut missing = 0;
    for i in 0..sous {
        let w = writes[i].lock().unwrap();
        let r = recvs[i].lock().unwrap();
        for k in 0..n_lines {
            match (w[k], r[k]) {
                (Some(a), Some(b)) => lat.push(b.saturating_duration_since(a).as_secs_f64() * 1e6),
                _ => missing += 1,
            }
        }
    }
    lat.sort_by(|a, b| a.total_cmp(b));
    match feed {
        Feed::V1 => println!("latency, serial line written → subscriber callback ({sous} SOUs × {rate} Hz, {SECONDS} s, real ptys, loopback TCP):"),
        Feed::V3 => println!(
            "latency, v3 frame written → its fused SouSample at the subscriber ({sous} raw-mode units × {rate} Hz, 2 sensors each fused by VQF, {SECONDS} s, real ptys, loopback TCP):"
        ),
    }
    println!(
        "  samples {}  missing {missing}  p50 {:.0} µs  p90 {:.0} µs  p99 {:.0} µs  max {:.0} µs   (target p99 ≤ 1000 µs)",
        lat.len(),
        percentile(&lat, 0.5),
        percentile(&lat, 0.9),
        percentile(&lat, 0.99),
        lat.last().copied().unwrap_or(0.0)
    );
}

fn make_pty(link: &std::path::Path) -> std::fs::File {
    use nix::sys::termios;
    let pair = nix::pty::openpty(None, None).unwrap();
    let mut t = termios::tcgetattr(&pair.slave).unwrap();
    termios::cfmakeraw(&mut t);
    termios::tcsetattr(&pair.slave, termios::SetArg::TCSANOW, &t).unwrap();
    let path = nix::unistd::ttyname(&pair.slave).unwrap();
    drop(pair.slave);
    std::os::unix::fs::symlink(path, link).unwrap();
    std::fs::File::from(pair.master)
}

fn main() {
    let which: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with('-')).collect();
    let want = |n: &str| which.is_empty() || which.iter().any(|w| w == n);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(async {
        if want("throughput") {
            throughput().await;
        }
        if want("latency") {
            latency(Feed::V1).await;
        }
        if want("latency-v3") {
            latency(Feed::V3).await;
        }
    });
}
