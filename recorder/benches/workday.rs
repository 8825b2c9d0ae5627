//! A working day, time-compressed (a bench binary, not a timed test): the real `mocap-record`
//! (release) records `MOCAP_WORKDAY_HOURS` (default 8) hours of 6 raw-mode units at 200 Hz — a
//! RawSample and its fused SouSample per frame, 34.6 M frames and 69.1 M samples for 8 h — fed over
//! Zenoh on loopback as fast as it takes them. This process plays the bridge's network part: it
//! publishes both streams of each unit and answers the bridge's status query, as sou-bridge does.
//! Reported: the recorder's RSS over the whole run (sampled every 0.5 s) and its peak, the feeding
//! rate, how long `stop` takes, the session's size on disk, then `verify` (time, peak RSS) and, after
//! cutting the binary log's tail off as a crash would, `repair` and `verify` again.
//!
//! `cargo bench -p mocap-record --bench workday` (needs ~1.3 GB of free disk per hour; the session
//! goes to `MOCAP_WORKDAY_DIR`, default a temporary directory, and is deleted afterwards).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use mocap_wire::{encode, keys, DeviceStamp, Orientation, RawImu, RawSample, SouSample, WIRE_VERSION};
use zenoh::Wait;

const SOUS: usize = 6;
const HZ: u64 = 200;

fn rss_kb(pid: u32, field: &str) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines().find(|l| l.starts_with(field))?.split_whitespace().nth(1)?.parse().ok()
}

/// Runs `cmd` to completion, sampling its peak RSS; returns (success, seconds, peak MB, output).
fn measured(cmd: &mut Command) -> (bool, f64, f64, String) {
    let t = Instant::now();
    let mut child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("spawn");
    let pid = child.id();
    let mut peak = 0;
    loop {
        if let Some(h) = rss_kb(pid, "VmHWM:") {
            peak = peak.max(h);
        }
        if let Ok(Some(_)) = child.try_wait() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().expect("output");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), t.elapsed().as_secs_f64(), peak as f64 / 1024.0, text)
}

fn dir_size(p: &Path) -> u64 {
    std::fs::read_dir(p).map(|d| d.flatten().filter_map(|e| e.metadata().ok()).filter(|m| m.is_file()).map(|m| m.len()).sum()).unwrap_or(0)
}

fn main() {
    let hours: f64 = std::env::var("MOCAP_WORKDAY_HOURS").ok().and_then(|s| s.parse().ok()).unwrap_or(8.0);
    let frames_per_sou = (hours * 3600.0 * HZ as f64) as u64;
    let base = std::env::var("MOCAP_WORKDAY_DIR").map(PathBuf::from).unwrap_or_else(|_| std::env::temp_dir());
    let tmp = tempfile::tempdir_in(&base).expect("work dir");
    let out = tmp.path().join("sessions");
    let rig = "day";
    let port = 20_000 + (std::process::id() % 10_000) as u16;
    let ep = format!("tcp/127.0.0.1:{port}");

    // The bridge's side: a listening session, the status queryable, the publishers.
    let mut c = zenoh::Config::default();
    c.insert_json5("listen/endpoints", &format!("[\"{ep}\"]")).unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let session = zenoh::open(c).wait().expect("zenoh");
    let epoch = 1_765_000_000_000_000u64;
    let sent = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let s2 = sent.clone();
    let _status = session
        .declare_queryable(keys::bridge_status(rig))
        .callback(move |q| {
            let n = s2.load(std::sync::atomic::Ordering::Acquire);
            let sous: Vec<serde_json::Value> =
                (0..SOUS).map(|k| serde_json::json!({"sou": format!("N{k}"), "next_seq": n, "raw": true})).collect();
            let body = serde_json::json!({"rig": rig, "epoch": epoch, "sous": sous}).to_string();
            let _ = q.reply(q.key_expr().clone(), body).wait();
        })
        .wait()
        .unwrap();
    let pubs: Vec<(zenoh::pubsub::Publisher<'static>, zenoh::pubsub::Publisher<'static>)> = (0..SOUS)
        .map(|k| {
            let mk = |key: String| session.declare_publisher(key).congestion_control(zenoh::qos::CongestionControl::Block).wait().unwrap();
            (mk(keys::sou(rig, &format!("N{k}"))), mk(keys::raw(rig, &format!("N{k}"))))
        })
        .collect();

    let recorder = env!("CARGO_BIN_EXE_mocap-record");
    let mut rec: Child = Command::new(recorder)
        .args([
            "run",
            "--out",
            out.to_str().unwrap(),
            "--rig",
            rig,
            "--recorder",
            "day",
            "--connect",
            &ep,
            "--no-multicast-scouting",
            "--listen",
            "tcp/127.0.0.1:0",
        ])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("mocap-record");
    let pid = rec.id();
    let ctl = |cmd: &str| -> (bool, String) {
        let o = Command::new(recorder)
            .args(["ctl", "--rig", rig, "--recorder", "day", "--connect", &ep, "--no-multicast-scouting"])
            .args(cmd.split(' '))
            .output()
            .unwrap();
        (o.status.success(), String::from_utf8_lossy(&o.stdout).to_string())
    };
    let t_up = Instant::now();
    while !ctl("status").0 {
        assert!(t_up.elapsed() < Duration::from_secs(30), "the recorder did not come up");
        std::thread::sleep(Duration::from_millis(200));
    }
    let (ok, text) = ctl("start workday");
    assert!(ok, "start: {text}");

    let imu = |k: u64, s: u64| RawImu::from_counts([(k % 97) as i16, -(s as i16), 2048, (k % 13) as i16 - 6, 3, -2, 160, 0, -290]);
    let q = |k: u64| {
        let a = (k % 3600) as f64 * 1e-3;
        Some(Orientation::Quat { w: a.cos(), x: 0.0, y: 0.0, z: a.sin() })
    };
    let t0 = Instant::now();
    let mut rss_trace: Vec<(f64, u64)> = Vec::new();
    let mut last_sample = Instant::now();
    for k in 0..frames_per_sou {
        let t_us = epoch + 10_000_000 + k * (1_000_000 / HZ);
        for (s, (sp, rp)) in pubs.iter().enumerate() {
            let sou = format!("N{s}");
            let device = DeviceStamp { seq: k as u32, t_us: 7_000_000 + k * 5000, flags: 0x0f };
            let raw = RawSample {
                format: WIRE_VERSION,
                sou: sou.clone(),
                epoch,
                seq: k,
                t_us,
                arrival_us: t_us + 1500,
                device,
                ranges: 0x0f,
                clipped: 0,
                sensors: [Some(imu(k, s as u64)), Some(imu(k + 1, s as u64))],
            };
            let fused = SouSample { format: WIRE_VERSION, sou, epoch, seq: k, t_us, device: Some(device), nodes: [q(k), q(k + 7)] };
            rp.put(encode(&raw)).wait().unwrap();
            sp.put(encode(&fused)).wait().unwrap();
        }
        sent.store(k + 1, std::sync::atomic::Ordering::Release);
        if last_sample.elapsed() >= Duration::from_millis(500) {
            last_sample = Instant::now();
            if let Some(r) = rss_kb(pid, "VmRSS:") {
                rss_trace.push((k as f64 / HZ as f64 / 3600.0, r));
            }
        }
    }
    let feed_s = t0.elapsed().as_secs_f64();
    let total = frames_per_sou * SOUS as u64 * 2;
    // Let the recorder drain what is in flight before the stop is measured.
    std::thread::sleep(Duration::from_secs(2));
    let t_stop = Instant::now();
    let (ok, text) = ctl("stop");
    let stop_s = t_stop.elapsed().as_secs_f64();
    assert!(ok, "stop: {text}");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
    let peak_rec = rss_kb(pid, "VmHWM:").unwrap_or(0);
    let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), nix::sys::signal::Signal::SIGINT);
    let _ = rec.wait();
    let dir = out.join("workday");
    let size = dir_size(&dir);
    let max_rss = rss_trace.iter().map(|x| x.1).max().unwrap_or(0);
    println!(
        "workday: {hours} h of {SOUS} raw-mode units at {HZ} Hz = {} frames, {total} samples (raw + fused)",
        frames_per_sou * SOUS as u64
    );
    println!(
        "  fed in {feed_s:.0} s ({:.0} samples/s); received {} recovered {} lost {}",
        total as f64 / feed_s,
        v["received"],
        v["recovered"],
        v["lost"]
    );
    println!(
        "  recorder RSS: max sampled {:.0} MB, peak (VmHWM) {:.0} MB; trace (hour of data → MB):",
        max_rss as f64 / 1024.0,
        peak_rec as f64 / 1024.0
    );
    let step = (rss_trace.len() / 12).max(1);
    for (h, r) in rss_trace.iter().step_by(step) {
        println!("    {h:5.2} h  {:6.1} MB", *r as f64 / 1024.0);
    }
    println!("  stop: {stop_s:.2} s (target ≤ 10 s)");
    println!(
        "  session on disk: {:.2} GB ({})",
        size as f64 / 1e9,
        std::fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .map(|e| format!("{} {:.2} GB", e.file_name().to_string_lossy(), e.metadata().map(|m| m.len()).unwrap_or(0) as f64 / 1e9))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let (ok, secs, peak, text) = measured(Command::new(recorder).args(["verify", dir.to_str().unwrap()]));
    println!("  verify: {} in {secs:.1} s, peak RSS {peak:.0} MB", if ok { "OK" } else { "FAILED" });
    if !ok {
        println!("{text}");
    }
    // A crash: the footer and the last record are gone, the session still says "recording".
    let mcap = dir.join("samples.mcap");
    let len = std::fs::metadata(&mcap).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&mcap).unwrap().set_len(len - 4096).unwrap();
    let meta_path = dir.join("session.json");
    let meta = std::fs::read_to_string(&meta_path).unwrap().replace("\"status\": \"stopped\"", "\"status\": \"recording\"");
    std::fs::write(&meta_path, meta).unwrap();
    let (ok, secs, peak, text) = measured(Command::new(recorder).args(["repair", dir.to_str().unwrap()]));
    println!("  repair after a cut tail: {} in {secs:.1} s, peak RSS {peak:.0} MB", if ok { "OK" } else { "FAILED" });
    if !ok {
        println!("{text}");
    }
    let _ = std::fs::remove_file(dir.join("samples.mcap.orig"));
    let (ok, secs, peak, text) = measured(Command::new(recorder).args(["verify", dir.to_str().unwrap()]));
    println!("  verify after repair: {} in {secs:.1} s, peak RSS {peak:.0} MB", if ok { "OK" } else { "FAILED" });
    if !ok {
        println!("{text}");
    }
}
