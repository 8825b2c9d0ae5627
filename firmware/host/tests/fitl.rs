//! Firmware in the loop: the real .elf in simavr (firmware/sim/sou_fitl.c: two virtual MPU-9250 +
//! AK8963 answering from a scripted motion, UART bridged to a pty).
//!
//! * `v2_through_the_bridge`, `v1_through_the_bridge`: each build (simulation variant: 1 s
//!   calibration) read by the real `sou-bridge`, received over Zenoh on loopback. Lines parse (no
//!   rejections); both sensors converge to the scripted pose within 1.5°; yaw follows the scripted
//!   30°/s turn (v2, with device time stamps: within 2° all along and the rate within 2 %; v1,
//!   arrival times only: the rate within 10 %); the final pose within 1.5°; ≥ 60 lines/s; killing
//!   the simulator is seen as an unplug (liveliness token deleted, port no longer open). Prints the
//!   line rate, the cycles per Madgwick update and the hardware line-rate estimate.
//! * `v1_missing_sensor_and_id_command`: the v1 build with sensor 1 absent and sensor 0 level with
//!   an accelerometer bias, read from the pty directly: `#` diagnostics, v1 lines with
//!   180.00,0.00,0.00 for the missing node, node 0 at the pose (bias removed), and the `ID`
//!   command changes the id.
//! * `v3_raw_frames_follow_the_motion`: the raw-mode build (v3) with both sensors, each AK8963 read
//!   through its own MPU's I2C master, read from the pty and decoded with mocap-wire's v3 decoder:
//!   ≥ 200 frames/s of simulated time, no seq gap, t_us steps of 5 ms, the magnetometer fresh at
//!   100 Hz (ST1.DRDY is visible in EXT_SENS_DATA only 1 ms in 10), an overflow window flagged
//!   exactly, counts against the scripted motion (accelerometer, gyro in the earth frame, the
//!   magnetometer with ASA and axis rotation), and a 9D fusion of the frames in the test within 1°
//!   of the truth after 5 s: mocap-fusion's VQF as the bridge runs it (raw gyro, Δt from t_us,
//!   fresh/overflow flags) and its Madgwick (bias from the first second). No bypass write, no
//!   AK8963 transfer over the bypass, the UART programmed for 500000 baud. Prints the timing (bursts, encoding, whole frame,
//!   the bursts' estimated time on hardware at 400 kHz).
//! * `v3_missing_magnetometer_failing_sensor_and_id_command`: v3 with sensor 0's AK8963 absent and
//!   sensor 1 failing at 3 s: diagnostics, zeros and no fresh bit for the missing magnetometer,
//!   sensor 1's present bit cleared from its first failed read on, frames going on at 200/s, `ID`.
//!
//! * `v3_through_the_bridge`: the v3 unit through the real bridge (500000 baud) — no rejections,
//!   per-sensor status (frame and magnetometer rates, no clipping), raw samples without a bridge or
//!   unit seq gap and with 5 ms unit steps, fused samples with their frame's seq, and the bridge's
//!   VQF orientation within 1° of the script after 5 s (measured 0.39° / 0.21°).
//!
//! Needs avr-gcc, cc, libsimavr-dev and libelf-dev (skips with a message otherwise). The bridge
//! binary is `target/<profile>/sou-bridge` of the target dir this test was built in: build it first
//! with `cargo build -p sou-bridge` (same CARGO_TARGET_DIR and profile); if it is missing the test
//! runs that command itself.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use mocap_fusion::{ArduinoAngles, Madgwick, MagInput, Mode, Quat, SamplePeriods, Vqf};
use mocap_tests::{collect, eventually, liveliness_events, loopback_session, query_json};
use mocap_wire::frame::{self, V3Frame};
use mocap_wire::line::parse_line;
use mocap_wire::{keys, Orientation, RawSample, SouSample};
use sou_firmware_tests::{have, make};
use zenoh::sample::SampleKind;

const POSE0: [f64; 3] = [20.0, -10.0, 30.0]; // roll, pitch, ZYX yaw (deg)
const POSE1: [f64; 3] = [-15.0, 25.0, -60.0];
const HOLD: f64 = 5.0;
const TURN: f64 = 6.0;
const RATE: f64 = 30.0; // deg/s about earth z

// Zenoh helpers are the workspace's (mocap-tests); this crate's own Proc takes a binary path.

/// A child process killed when dropped; stderr in a file.
struct Proc {
    child: Child,
    stderr: PathBuf,
}
impl Proc {
    fn start(bin: &Path, args: &[&str], dir: &Path) -> Proc {
        let name = bin.file_name().unwrap().to_string_lossy().to_string();
        let stderr = dir.join(format!("{name}.stderr"));
        let child = Command::new(bin)
            .args(args)
            .env("RUST_LOG", "info,zenoh=warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&stderr).unwrap())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {name}: {e}"));
        Proc { child, stderr }
    }
    /// SIGINT, then wait up to `within`; true if it exited successfully.
    fn interrupt(mut self, within: Duration) -> bool {
        let _ = Command::new("kill").arg("-INT").arg(self.child.id().to_string()).status();
        let deadline = Instant::now() + within;
        while Instant::now() < deadline {
            if let Ok(Some(st)) = self.child.try_wait() {
                return st.success();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        false
    }
    fn stderr_text(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }
}
impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn tools_present() -> bool {
    let simavr = Path::new("/usr/include/simavr/sim_avr.h").exists() && Path::new("/usr/include/libelf.h").exists();
    let ok = have("avr-gcc") && have("cc") && have("make") && simavr;
    if !ok {
        eprintln!("SKIP: firmware-in-the-loop needs avr-gcc, cc, make, libsimavr-dev and libelf-dev");
    }
    ok
}

static BUILD_LOCK: Mutex<()> = Mutex::new(());

/// Builds the simulation firmware (`SIM=1`, short calibration) and the harness; returns (elf, harness).
fn build(line: &str) -> (PathBuf, PathBuf) {
    build_with(line, None)
}

/// [`build`] with another magnetometer header (`make MAG_CAL=…`).
fn build_with(line: &str, mag_cal: Option<&Path>) -> (PathBuf, PathBuf) {
    let _g = BUILD_LOCK.lock().unwrap();
    let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    let b = tmp.join(format!("fitl-{line}{}", if mag_cal.is_some() { "-magcal" } else { "" }));
    let harness = tmp.join("sou_fitl");
    let mut args = vec!["SIM=1".to_string(), format!("LINE={line}"), format!("BUILD={}", b.display())];
    if let Some(m) = mag_cal {
        args.push(format!("MAG_CAL={}", m.display()));
    }
    make(&args.iter().map(String::as_str).collect::<Vec<_>>());
    make(&["sim", &format!("SIMBIN={}", harness.display())]);
    (b.join("sou.elf"), harness)
}

/// Runs the harness with `args` until it exits (give it `--duration`), reading the pty directly;
/// `after_cal` is written to the unit once it prints `# calibration done`. Returns every line.
fn run_direct(harness: &Path, elf: &Path, args: &[&str], after_cal: &[u8], dir: &Path, name: &str) -> (Vec<String>, Vec<String>) {
    let link = dir.join(name);
    let mut sim = Sim::start(harness, elf, &link, args, dir);
    let port = std::fs::OpenOptions::new().read(true).write(true).open(&link).expect("open the pty");
    let mut w = port.try_clone().unwrap();
    let mut lines = Vec::new();
    let mut sent = false;
    let mut reader = BufReader::new(port);
    loop {
        let mut l = Vec::new();
        // EIO or EOF: the simulator exited. A line it had not finished when it stopped (its
        // `--duration` ends mid-line now and then) is not a line: only terminated ones count.
        match reader.read_until(b'\n', &mut l) {
            Ok(_) if l.last() == Some(&b'\n') => {
                l.pop();
            }
            _ => break,
        }
        let l = String::from_utf8(l).unwrap().trim_end_matches('\r').to_string();
        if !sent && l == "# calibration done" {
            w.write_all(after_cal).unwrap();
            sent = true;
        }
        lines.push(l);
    }
    let _ = sim.child.wait();
    (lines, sim.stats())
}

fn sou_bridge() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let profile_dir = exe.parent().and_then(Path::parent).unwrap().to_path_buf();
    let bin = profile_dir.join("sou-bridge");
    if !bin.exists() {
        let target = profile_dir.parent().unwrap();
        let release = profile_dir.file_name().is_some_and(|n| n == "release");
        eprintln!("building sou-bridge into {}", target.display());
        let mut c = Command::new(env!("CARGO"));
        c.args(["build", "-p", "sou-bridge"]).env("CARGO_TARGET_DIR", target);
        if release {
            c.arg("--release");
        }
        assert!(c.status().unwrap().success(), "cargo build -p sou-bridge failed");
    }
    assert!(bin.exists(), "{} missing", bin.display());
    bin
}

struct Sim {
    child: Child,
    stderr: PathBuf,
}
impl Sim {
    fn start(harness: &Path, elf: &Path, link: &Path, extra: &[&str], dir: &Path) -> Sim {
        let stderr = dir.join(format!("fitl-{}.stderr", link.file_name().unwrap().to_string_lossy()));
        let child = Command::new(harness)
            .arg("--elf")
            .arg(elf)
            .arg("--link")
            .arg(link)
            .args(["--quiet", "--hold", &HOLD.to_string(), "--turn", &TURN.to_string(), "--rate", &RATE.to_string()])
            .args(["--pose0", &format!("{},{},{}", POSE0[0], POSE0[1], POSE0[2])])
            .args(["--pose1", &format!("{},{},{}", POSE1[0], POSE1[1], POSE1[2])])
            .args(extra)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&stderr).unwrap())
            .spawn()
            .expect("starting sou_fitl");
        let deadline = Instant::now() + Duration::from_secs(10);
        while !link.exists() {
            assert!(Instant::now() < deadline, "sou_fitl did not create {}", link.display());
            std::thread::sleep(Duration::from_millis(20));
        }
        Sim { child, stderr }
    }
    fn stats(&self) -> Vec<String> {
        std::fs::read_to_string(&self.stderr).unwrap_or_default().lines().filter(|l| l.starts_with("fitl t=")).map(str::to_string).collect()
    }
}
impl Drop for Sim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn stat(line: &str, key: &str) -> f64 {
    line.split_whitespace()
        .find_map(|kv| kv.strip_prefix(&format!("{key}=")))
        .unwrap_or_else(|| panic!("no {key} in {line}"))
        .parse()
        .unwrap()
}

fn rad(d: f64) -> f64 {
    d.to_radians()
}

/// The scripted sensor → NWU orientation of sensor k at simulated time t.
fn truth(k: usize, t: f64) -> Quat<f64> {
    let p = if k == 0 { POSE0 } else { POSE1 };
    let psi = RATE * (t - HOLD).clamp(0.0, TURN);
    Quat::from_axis_angle([0.0, 0.0, 1.0], rad(psi)) * Quat::from_euler_zyx(rad(p[0]), rad(p[1]), rad(p[2]))
}

fn wrap180(d: f64) -> f64 {
    (d + 540.0).rem_euclid(360.0) - 180.0
}

fn unix_us() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_micros() as u64
}

/// [`run_direct`] for the raw build: the pty's bytes as they came; `cmd` is written once the
/// stream contains `trigger`. Returns the bytes and the harness's stats lines.
fn run_raw(harness: &Path, elf: &Path, args: &[&str], trigger: &[u8], cmd: &[u8], dir: &Path, name: &str) -> (Vec<u8>, Vec<String>) {
    use std::io::Read;
    let link = dir.join(name);
    let mut sim = Sim::start(harness, elf, &link, args, dir);
    let mut port = std::fs::OpenOptions::new().read(true).write(true).open(&link).expect("open the pty");
    let mut w = port.try_clone().unwrap();
    let mut bytes = Vec::new();
    let mut buf = vec![0u8; 1 << 16];
    let mut sent = cmd.is_empty();
    loop {
        match port.read(&mut buf) {
            Ok(0) | Err(_) => break, // EIO: the simulator exited
            Ok(n) => bytes.extend_from_slice(&buf[..n]),
        }
        if !sent && bytes.windows(trigger.len()).any(|x| x == trigger) {
            w.write_all(cmd).unwrap();
            sent = true;
        }
    }
    let _ = sim.child.wait();
    (bytes, sim.stats())
}

/// A v3 stream split at 0x00: the `#` lines (without CR LF) and the frames. Panics on any chunk
/// that is neither (the last, unterminated piece is dropped: the simulator stopped mid-frame).
fn split_v3(bytes: &[u8]) -> (Vec<String>, Vec<V3Frame>) {
    let mut text = Vec::new();
    let mut frames = Vec::new();
    let mut parts: Vec<&[u8]> = bytes.split(|&b| b == 0).collect();
    parts.pop();
    for c in parts {
        if c.is_empty() {
            continue;
        }
        if c[0] == b'#' {
            let t = std::str::from_utf8(c).expect("diagnostic is text");
            let t = t.strip_suffix("\r\n").unwrap_or_else(|| panic!("no CR LF after {t:?}"));
            assert!(!t.contains('\n'), "one line per chunk: {t:?}");
            text.push(t.to_string());
            continue;
        }
        match V3Frame::from_chunk(c) {
            Ok(Some(f)) => frames.push(f),
            other => panic!("chunk {c:02x?} is neither text nor a frame: {other:?}"),
        }
    }
    (text, frames)
}

/// Counts as physical values, per the frame's ranges: (acc in g, gyro in rad/s, mag in µT).
fn physical(f: &V3Frame, k: usize) -> Option<([f64; 3], [f64; 3], [f64; 3])> {
    let s = f.sensors[k]?;
    let (ga, dg) = (frame::ranges::accel_g_per_count(f.ranges), frame::ranges::gyro_dps_per_count(f.ranges));
    let m = frame::ranges::MAG_UT_PER_COUNT;
    Some((s.acc.map(|v| v as f64 * ga), s.gyr.map(|v| (v as f64 * dg).to_radians()), s.mag.map(|v| v as f64 * m)))
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn angle_deg(a: [f64; 3], b: [f64; 3]) -> f64 {
    let c = (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]) / (norm(a) * norm(b));
    c.clamp(-1.0, 1.0).acos().to_degrees()
}

/// The simulated earth field (sim/sou_fitl.c): 50 µT, 60° inclination, NWU.
const MAG_EARTH: [f64; 3] = [25.0, 0.0, -43.30127];

/// Least-squares slope of y over x.
fn slope(pts: &[(f64, f64)]) -> f64 {
    let n = pts.len() as f64;
    let (mx, my) = (pts.iter().map(|p| p.0).sum::<f64>() / n, pts.iter().map(|p| p.1).sum::<f64>() / n);
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum();
    sxy / sxx
}

/// One firmware build through the real bridge: see the module docs.
async fn through_the_bridge(line: &str) {
    if !tools_present() {
        return;
    }
    let (elf, harness) = build(line);
    let bridge_bin = sou_bridge();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = format!("fitl{line}");
    let rig = rig.as_str();
    let got = collect::<SouSample>(&session, &keys::sou_all(rig)).await;
    let alive = liveliness_events(&session, rig).await;

    let link = d.join(format!("ttySOU{line}"));
    let mut sim = Sim::start(&harness, &elf, &link, &[], d);
    let sim_start_us = unix_us(); // the simulation starts running right after it creates the pty
    let log = d.join("bridge.log");
    let bridge = Proc::start(
        &bridge_bin,
        &[
            "--rig",
            rig,
            "--port",
            link.to_str().unwrap(),
            "--log",
            log.to_str().unwrap(),
            "--connect",
            &loc,
            "--no-multicast-scouting",
            "--rescan",
            "0.2",
            "--silence",
            "1",
        ],
        d,
    );
    // Run through boot + calibration, the hold, the turn and 3 s after it (real time).
    let t_end = HOLD + TURN + 3.0;
    let ok = eventually(Duration::from_secs(60), || {
        let last = sim.stats().last().map(|l| stat(l, "t")).unwrap_or(0.0);
        async move { (last >= t_end).then_some(()) }
    })
    .await;
    assert!(ok.is_some(), "simulation too slow; stats: {:?}", sim.stats());
    let status = query_json(&session, &keys::bridge_status(rig), None).await.expect("bridge status");
    let stats = sim.stats();
    let last = stats.last().unwrap().clone();

    // Unplug: kill the simulator.
    let killed = Instant::now();
    let _ = sim.child.kill();
    let _ = sim.child.wait();
    let gone = eventually(Duration::from_secs(10), || {
        let a = alive.clone();
        async move { a.lock().unwrap().iter().any(|(s, k, t)| s == "N0" && *k == SampleKind::Delete && *t >= killed).then_some(()) }
    })
    .await;
    let unplug_s = killed.elapsed().as_secs_f64();
    let after = query_json(&session, &keys::bridge_status(rig), None).await.expect("bridge status after the kill");
    let bridge_err = bridge.stderr_text();
    let ok = bridge.interrupt(Duration::from_secs(10));
    assert!(ok, "the bridge did not exit cleanly; stderr:\n{bridge_err}");

    let samples = got.lock().unwrap().clone();
    assert!(samples.len() > 300, "only {} samples; status {status}", samples.len());
    let port = &status["ports"][0];
    assert_eq!(port["rejected_total"].as_u64(), Some(0), "the bridge rejected lines: {port}");
    assert!(port["diagnostics"].as_u64().unwrap() >= 5, "diagnostic lines not seen: {port}");
    assert!(gone.is_some(), "no liveliness Delete after killing the simulator: {:?}", alive.lock().unwrap());
    let st = after["ports"][0]["state"].as_str().unwrap_or("").to_string();
    assert_ne!(st, "open", "port still open after the kill: {after}");

    // Per sample: simulated time and both orientations. v2: the device's micros(); v1 has no
    // device clock: arrival time since the simulation started (it runs in real time).
    let mut obs: Vec<(f64, [Quat<f64>; 2])> = Vec::new();
    let mut seqs = Vec::new();
    for s in &samples {
        let t = match s.device {
            Some(dev) => {
                assert_eq!(dev.flags, 0x0f, "both sensors present with magnetometers");
                seqs.push(dev.seq);
                dev.t_us as f64 / 1e6
            }
            None => (s.t_us as f64 - sim_start_us as f64) / 1e6,
        };
        let q = |k: usize| match s.nodes[k] {
            Some(Orientation::Quat { w, x, y, z }) => Quat::new(w, x, y, z),
            Some(Orientation::SouEuler { yaw, pitch, roll }) => Quat::from_euler_zyx(rad(roll), rad(pitch), rad(yaw - 180.0)),
            None => panic!("node {k} missing: {s:?}"),
        };
        obs.push((t, [q(0), q(1)]));
    }
    assert_eq!(seqs.is_empty(), line == "v1");
    let mut err_hold = [0.0f64; 2];
    let mut yaw_err_turn = [0.0f64; 2];
    let mut yaw_pts: [Vec<(f64, f64)>; 2] = Default::default();
    for (t, q) in &obs {
        for k in 0..2 {
            let want = truth(k, *t);
            let (a, b) = (ArduinoAngles::from_quat(q[k]), ArduinoAngles::from_quat(want));
            let euler_err = [wrap180(a.yaw - b.yaw), a.pitch - b.pitch, wrap180(a.roll - b.roll)];
            if *t > HOLD - 2.5 && *t < HOLD - 0.3 {
                err_hold[k] = err_hold[k].max(q[k].angle_to(want).to_degrees());
                for e in euler_err {
                    assert!(e.abs() <= 1.5, "{line} sensor {k} t={t:.3}: angles {a:?} vs the pose {b:?}");
                }
            }
            if *t > HOLD + 0.5 && *t < HOLD + TURN - 0.3 {
                yaw_err_turn[k] = yaw_err_turn[k].max(euler_err[0].abs());
                let base = ArduinoAngles::from_quat(truth(k, 0.0)).yaw;
                yaw_pts[k].push((*t, wrap180(a.yaw - base)));
            }
        }
    }
    // The end: the last 30 samples (simulated time ≥ hold + turn + 2 s), against the final pose.
    let err_end: Vec<f64> =
        (0..2).map(|k| obs[obs.len() - 30..].iter().map(|(_, q)| q[k].angle_to(truth(k, 1e9)).to_degrees()).fold(0.0, f64::max)).collect();
    let rates: Vec<f64> = (0..2).map(|k| slope(&yaw_pts[k])).collect();
    let (t0, t1) = (obs.first().unwrap().0, obs.last().unwrap().0);
    let rate = obs.len() as f64 / (t1 - t0);
    println!(
        "FITL {line} via sou-bridge: {} samples over {:.2} s = {rate:.1} lines/s; bridge lines_per_s {}; \
         unplug seen after {unplug_s:.2} s; harness: {last}",
        obs.len(),
        t1 - t0,
        status["sous"][0]["lines_per_s"]
    );
    println!(
        "{line}: max error to the pose before the turn {:.3}° / {:.3}°; yaw rate during the turn {:.2} / {:.2} °/s \
         (scripted {RATE}); |yaw error| during the turn {:.3}° / {:.3}°; at the end {:.3}° / {:.3}°",
        err_hold[0], err_hold[1], rates[0], rates[1], yaw_err_turn[0], yaw_err_turn[1], err_end[0], err_end[1]
    );
    println!(
        "{line}: Madgwick update {} cycles mean ({:.2} ms at 16 MHz, min {} max {}), line conversion+formatting {} cycles; \
         estimated on hardware (I2C at 400 kHz): {} lines/s",
        stat(&last, "fuse_cyc"),
        stat(&last, "fuse_cyc") / 16e3,
        stat(&last, "fuse_min"),
        stat(&last, "fuse_max"),
        stat(&last, "fmt_cyc"),
        stats.iter().rev().nth(1).map(|l| stat(l, "hw_lines_1s")).unwrap_or(0.0)
    );
    assert!(err_hold.iter().all(|e| *e <= 1.5), "{line}: pose not reached: {err_hold:?}");
    assert!(err_end.iter().all(|e| *e <= 1.5), "{line}: final pose: {err_end:?}");
    if line == "v2" {
        // Exact device time stamps: yaw within 2° of the script all along the turn, rate within 2 %.
        assert!(yaw_err_turn.iter().all(|e| *e <= 2.0), "yaw does not follow the turn: {yaw_err_turn:?}");
        assert!(rates.iter().all(|r| (r - RATE).abs() <= 0.02 * RATE), "yaw rate {rates:?}");
        assert!(seqs.windows(2).all(|w| w[1] > w[0]), "device seq not increasing");
        let gaps: u64 = seqs.windows(2).map(|w| (w[1] - w[0] - 1) as u64).sum();
        assert!(gaps <= 2, "{gaps} lines lost between the firmware and the bridge");
    } else {
        // Arrival times only (pty + bridge latency, scheduling): the rate within 10 %.
        assert!(rates.iter().all(|r| (r - RATE).abs() <= 0.1 * RATE), "yaw rate {rates:?}");
    }
    assert!(rate >= 60.0, "{rate:.1} lines/s < 60");
    assert_eq!(stat(&last, "conflicts"), 0.0, "both MPUs had their bypass on at once");
    let fuse = stat(&last, "fuse_cyc");
    assert!(fuse > 10_000.0 && fuse < 80_000.0, "{fuse}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn v2_through_the_bridge() {
    through_the_bridge("v2").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn v1_through_the_bridge() {
    through_the_bridge("v1").await;
}

#[test]
fn v1_missing_sensor_and_id_command() {
    if !tools_present() {
        return;
    }
    let (elf, harness) = build("v1");
    let dir = tempfile::tempdir().unwrap();
    // Sensor 0 level (yaw 45°) with a 30 mg accelerometer bias: uncorrected it would tilt the
    // estimate by ≈ 2°; the start-up calibration must remove it. (--pose0 after Sim's own wins.)
    let (lines, stats) = run_direct(
        &harness,
        &elf,
        &["--missing", "1", "--speed", "2", "--duration", "9", "--pose0", "0,0,45", "--acc-bias0", "0.025,-0.015,0.01"],
        b"ID N7\nMAGRAW 0\n",
        dir.path(),
        "ttyV1",
    );
    let diags: Vec<&String> = lines.iter().filter(|l| l.starts_with('#')).collect();
    println!("{} lines, diagnostics: {:#?}", lines.len(), diags.iter().filter(|l| !l.starts_with("#M")).collect::<Vec<_>>());
    assert!(diags.iter().any(|l| l.contains("0x69") && l.contains("no answer")), "{diags:?}");
    assert!(diags.iter().any(|l| l.contains("0x69") && l.contains("missing")), "{diags:?}");
    assert!(diags.iter().any(|l| *l == "# id N7 (eeprom)"), "{diags:?}");
    assert!(diags.iter().any(|l| l.contains("0x68") && l.contains("level, accel bias calibrated")), "{diags:?}");
    // MAGRAW 0: raw magnetometer samples in µT (sensor frame, ASA applied): the simulated field is
    // 50 µT, so this checks the AK8963 register scaling and sensitivity adjustment end to end.
    let raw: Vec<f64> = lines
        .iter()
        .filter_map(|l| l.strip_prefix("#M0,"))
        .map(|r| {
            let v: Vec<f64> = r.split(',').map(|x| x.parse().unwrap()).collect();
            assert_eq!(v.len(), 3, "{r}");
            (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
        })
        .collect();
    let mean = raw.iter().sum::<f64>() / raw.len() as f64;
    println!("MAGRAW 0: {} samples, mean |m| = {mean:.3} µT (simulated field 50 µT)", raw.len());
    assert!(raw.len() > 100 && (mean - 50.0).abs() < 0.5, "{} samples, mean {mean}", raw.len());
    assert!(diags.iter().any(|l| *l == "# magraw on"), "{diags:?}");
    let mut n = [0usize; 2];
    let mut err = 0.0f64;
    for l in lines.iter().filter(|l| !l.starts_with('#')) {
        let p = parse_line(l.as_bytes()).unwrap_or_else(|e| panic!("{l}: {e}")).unwrap();
        let id = if p.sou == "N0" { 0 } else { 1 };
        assert!(p.sou == "N0" || p.sou == "N7", "{l}");
        n[id] += 1;
        assert!(l.ends_with(",180.00,0.00,0.00"), "the missing sensor's fields: {l}");
        if let Some(Orientation::SouEuler { yaw, pitch, roll }) = p.nodes[0] {
            let want = ArduinoAngles::from_quat(Quat::from_euler_zyx(0.0, 0.0, rad(45.0)));
            // Before the turn only (the stream has no time stamps; the first 150 lines after calibration).
            if n[0] + n[1] < 150 {
                err = err.max(wrap180(yaw - want.yaw).abs()).max((pitch - want.pitch).abs()).max(wrap180(roll - want.roll).abs());
            }
        }
    }
    println!("v1: {} lines as N0, {} as N7; max angle error before the turn {err:.3}°", n[0], n[1]);
    assert!(n[0] >= 1 && n[1] > 100, "{n:?}");
    assert!(err <= 1.5, "{err}");
    println!("harness: {}", stats.last().unwrap());
}

/// MagMaster's job, end to end: a distorted magnetometer (hard + soft iron) in the simulator, the
/// firmware's `MAGRAW 0` output during a figure 8, `mocap_magcal::fit_file`, the generated header
/// built into the firmware, and the pose is right again (it is wrong with the identity header).
#[test]
fn magnetometer_calibration_end_to_end() {
    if !tools_present() {
        return;
    }
    let dist = "1.15,0.08,-0.05,0.08,0.88,0.10,-0.05,0.10,1.02,18,-22,9";
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (elf, harness) = build("v1");
    let (lines, _) = run_direct(
        &harness,
        &elf,
        &["--missing", "1", "--speed", "0", "--hold", "2", "--tumble", "40", "--duration", "43", "--mag-dist0", dist],
        b"MAGRAW 0\n",
        d,
        "ttyM1",
    );
    let mut csv = String::from("mag_x,mag_y,mag_z\n");
    let mut n = 0;
    for r in lines.iter().filter_map(|l| l.strip_prefix("#M0,")) {
        csv.push_str(r);
        csv.push('\n');
        n += 1;
    }
    assert!(n > 1000, "{n} raw magnetometer samples");
    let raw = d.join("raw0.csv");
    std::fs::write(&raw, csv).unwrap();
    let cal = mocap_magcal::fit_file(&raw).unwrap();
    println!(
        "magcal on {n} firmware samples: offset {:.2?} µT, field {:.2} µT, magnitude spread (std/mean) {:.2} % raw -> {:.3} %",
        cal.offset,
        cal.field,
        cal.raw_rel_std * 100.0,
        cal.spread_rel_std * 100.0
    );
    assert!(cal.raw_rel_std > 0.05 && cal.spread_rel_std <= 0.01, "{cal:?}");
    let header = d.join("mag_cal.h");
    std::fs::write(&header, mocap_magcal::c_header([&cal, &mocap_magcal::MagCal::identity()])).unwrap();
    let (elf_cal, _) = build_with("v1", Some(&header));

    // A constant pose with the same distortion: heading error with and without the correction.
    let pose = Quat::from_euler_zyx(rad(POSE0[0]), rad(POSE0[1]), rad(POSE0[2]));
    let err = |elf: &Path, name: &str| -> f64 {
        let (lines, _) = run_direct(
            &harness,
            elf,
            &["--missing", "1", "--speed", "0", "--turn", "0", "--duration", "4", "--mag-dist0", dist],
            b"",
            d,
            name,
        );
        let samples: Vec<Quat<f64>> = lines
            .iter()
            .filter(|l| !l.starts_with('#'))
            .map(|l| match parse_line(l.as_bytes()).unwrap().unwrap().nodes[0] {
                Some(Orientation::SouEuler { yaw, pitch, roll }) => Quat::from_euler_zyx(rad(roll), rad(pitch), rad(yaw - 180.0)),
                _ => unreachable!(),
            })
            .collect();
        assert!(samples.len() > 100);
        samples[samples.len() - 100..].iter().map(|q| q.angle_to(pose).to_degrees()).fold(0.0, f64::max)
    };
    let with = err(&elf_cal, "ttyM2");
    let without = err(&elf, "ttyM3");
    println!("distorted magnetometer, error to the pose: {without:.2}° with the identity header, {with:.3}° with the fitted one");
    assert!(with <= 1.5, "{with}");
    assert!(without > 5.0, "the distortion should matter: {without}");
}

/// A sensor that stops answering while running (v2): the firmware drops it after 10 failed reads
/// with a `#` diagnostic and keeps going on the other — present bit cleared, fields empty.
#[test]
fn v2_sensor_fails_while_running() {
    if !tools_present() {
        return;
    }
    let (elf, harness) = build("v2");
    let dir = tempfile::tempdir().unwrap();
    let fail_t = 3.0;
    let (lines, _) =
        run_direct(&harness, &elf, &["--speed", "0", "--duration", "5", "--fail", &format!("1,{fail_t}")], b"", dir.path(), "ttyF");
    let mut before = 0;
    let mut after = 0;
    let mut dropped_at = None;
    for l in &lines {
        if l.starts_with('#') {
            if l.contains("0x69") && l.contains("sensor dropped") {
                dropped_at = Some(before + after);
            }
            continue;
        }
        let p = parse_line(l.as_bytes()).unwrap_or_else(|e| panic!("{l}: {e}")).unwrap();
        let dev = p.device.unwrap();
        let t = dev.t_us as f64 / 1e6;
        assert!(p.nodes[0].is_some(), "{l}");
        if t < fail_t - 0.01 {
            assert_eq!(dev.flags, 0x0f, "{l}");
            before += 1;
        } else if t > fail_t + 0.2 {
            assert_eq!(dev.flags, 0x05, "{l}");
            assert!(p.nodes[1].is_none() && l.contains(",,,,"), "{l}");
            after += 1;
        }
    }
    println!("sensor 1 failed at {fail_t} s: {before} lines before with both, {after} after with sensor 0 only");
    assert!(dropped_at.is_some(), "no 'sensor dropped' diagnostic: {:?}", lines.iter().filter(|l| l.starts_with('#')).collect::<Vec<_>>());
    assert!(before > 50 && after > 100, "{before} {after}");
}

#[test]
fn v3_raw_frames_follow_the_motion() {
    if !tools_present() {
        return;
    }
    let (elf, harness) = build("v3");
    let dir = tempfile::tempdir().unwrap();
    let (ovf0, ovf1) = (2.0, 2.5); // sensor 1's magnetometer overflows for the measurements in here
    let duration = HOLD + TURN + 2.0;
    let (bytes, stats) = run_raw(
        &harness,
        &elf,
        &["--speed", "0", "--duration", &duration.to_string(), "--mag-ovf", &format!("1,{ovf0},{ovf1}")],
        b"",
        b"",
        dir.path(),
        "ttyR",
    );
    println!("harness: {}", stats.last().map(String::as_str).unwrap_or("no stats"));
    let (text, frames) = split_v3(&bytes);
    println!("v3 diagnostics: {text:#?}");
    assert_eq!(text[0], "# SOU firmware, line v3, id N0");
    for a in ["0x68 (N0_0)", "0x69 (N0_1)"] {
        assert!(text.iter().any(|l| l.contains(a) && l.ends_with("ok, AK8963 ok")), "{text:?}");
    }
    assert!(text.iter().any(|l| l.starts_with("# raw frames: 200 per s")), "{text:?}");
    let last = stats.last().expect("harness stats").clone();
    for (k, v) in [
        ("bad_frames", 0.0),
        ("seq_gaps", 0.0),
        ("dropped", 0.0),
        ("bypass_on", 0.0),
        ("ak_direct", 0.0),
        ("conflicts", 0.0),
        ("mst_unmodelled", 0.0),
        ("baud", 500000.0), // UBRR0 = 3 with U2X0: exact at 16 MHz
    ] {
        assert_eq!(stat(&last, k), v, "{k} in {last}");
    }

    // Rate and clock: seq 0, 1, 2 …; t_us in 5 ms steps; every full simulated second ≥ 200 frames.
    assert!(frames.len() > 2000, "{} frames", frames.len());
    let t = |f: &V3Frame| f.t_us as f64 / 1e6;
    for (i, w) in frames.windows(2).enumerate() {
        assert_eq!(w[1].seq, w[0].seq.wrapping_add(1), "seq gap at frame {i}");
        let dt = w[1].t_us.wrapping_sub(w[0].t_us);
        assert!((4984..=5016).contains(&dt), "t_us step {dt} at frame {i}");
    }
    assert_eq!(frames[0].seq, 0);
    let span = t(frames.last().unwrap()) - t(&frames[0]);
    let rate = (frames.len() - 1) as f64 / span;
    let per_s: Vec<f64> =
        stats.iter().filter(|l| stat(l, "t") >= 2.0 && stat(l, "frames_1s") > 0.0).map(|l| stat(l, "frames_1s")).collect();
    assert!(per_s.len() >= 10 && per_s.iter().all(|&n| n >= 200.0), "{per_s:?}");
    assert!(rate >= 199.99, "{rate} frames/s");
    for f in &frames {
        assert_eq!(f.sou, "N0");
        assert_eq!(f.ranges, frame::ranges::FULL);
        assert!(f.sensors[0].is_some() && f.sensors[1].is_some(), "{f:?}");
    }

    // Magnetometer: fresh at the AK8963's 100 Hz on both; sensor 1's overflow window flagged.
    let fresh: Vec<f64> =
        (0..2).map(|k| frames.iter().filter(|f| f.flags & frame::flags::mag_fresh(k) != 0).count() as f64 / span).collect();
    assert!(fresh.iter().all(|&r| (98.0..=100.5).contains(&r)), "fresh rates {fresh:?}");
    let ovf: Vec<f64> = frames.iter().filter(|f| f.flags & frame::flags::mag_overflow(1) != 0).map(t).collect();
    assert!(frames.iter().all(|f| f.flags & frame::flags::mag_overflow(0) == 0), "sensor 0 never overflows");
    assert!(
        ovf.len() >= 95 && ovf.iter().all(|&x| x >= ovf0 && x < ovf1 + 0.016),
        "overflow flags at {:?} … {:?} ({} frames)",
        ovf.first(),
        ovf.last(),
        ovf.len()
    );

    // Counts against the motion.
    let t_boot = t(&frames[0]);
    let bias: Vec<[f64; 3]> = (0..2)
        .map(|k| {
            let g: Vec<[f64; 3]> = frames.iter().filter(|f| t(f) < t_boot + 1.0).map(|f| physical(f, k).unwrap().1).collect();
            let n = g.len() as f64;
            [0, 1, 2].map(|i| g.iter().map(|v| v[i]).sum::<f64>() / n)
        })
        .collect();
    // Per sensor and quantity: (sum, count, worst) of accelerometer direction error (°), |a| − 1 g,
    // gyro error in the earth frame (°/s), magnetometer direction error (°), |m| / 50 µT − 1.
    let mut e = [[(0.0f64, 0usize, 0.0f64); 5]; 2];
    let mut add = |k: usize, i: usize, v: f64| {
        let s = &mut e[k][i];
        s.0 += v.abs();
        s.1 += 1;
        s.2 = f64::max(s.2, v.abs());
    };
    for f in &frames {
        let tf = t(f);
        for (k, bias) in bias.iter().enumerate() {
            let (a, g, m) = physical(f, k).unwrap();
            let q = truth(k, tf);
            let up = q.rotate_inverse([0.0, 0.0, 1.0]);
            add(k, 0, angle_deg(a, up));
            add(k, 1, norm(a) - 1.0);
            // Gyro (bias removed) in the earth frame: 0, or RATE about z during the turn.
            let moving = tf > HOLD + 0.05 && tf < HOLD + TURN - 0.05;
            let steady = !(HOLD - 0.05..=HOLD + TURN + 0.05).contains(&tf);
            if moving || steady {
                let w = q.rotate([0, 1, 2].map(|i| g[i] - bias[i]));
                let want = if moving { RATE.to_radians() } else { 0.0 };
                add(k, 2, norm([w[0], w[1], w[2] - want]).to_degrees());
            }
            if f.flags & frame::flags::mag_fresh(k) != 0 && f.flags & frame::flags::mag_overflow(k) == 0 {
                // The sample is at most ~11 ms old: 0.33° of the turn.
                add(k, 3, angle_deg(m, q.rotate_inverse(MAG_EARTH)));
                add(k, 4, norm(m) / 50.0 - 1.0);
            }
        }
    }
    let mean = |k: usize, i: usize| e[k][i].0 / e[k][i].1 as f64;
    let names = ["accelerometer direction °", "|a| − 1 g", "gyro, earth frame °/s", "magnetometer direction °", "|m| / 50 µT − 1"];
    for (i, n) in names.iter().enumerate() {
        println!(
            "v3 counts vs the motion, {n}: mean {:.4} / {:.4}, worst {:.4} / {:.4} (sensor 0 / 1)",
            mean(0, i),
            mean(1, i),
            e[0][i].2,
            e[1][i].2
        );
    }
    // Means catch systematic errors (scale, axes, ASA, timing); worst cases are noise tails
    // (accelerometer 3.75 counts, magnetometer 1.5 counts rms per axis in the harness).
    for k in 0..2 {
        assert!(mean(k, 0) <= 0.2 && e[k][0].2 <= 0.8, "accelerometer direction {e:?}");
        assert!(mean(k, 1) <= 0.003 && e[k][1].2 <= 0.015, "accelerometer magnitude {e:?}");
        assert!(mean(k, 2) <= 0.15 && e[k][2].2 <= 0.5, "gyro {e:?}");
        assert!(mean(k, 3) <= 0.5 && e[k][3].2 <= 2.0, "magnetometer direction {e:?}");
        assert!(mean(k, 4) <= 0.006 && e[k][4].2 <= 0.03, "magnetometer magnitude {e:?}");
        assert!(e[k][3].1 > 1000, "fresh magnetometer samples: {}", e[k][3].1);
    }

    // 9D fusion of the frames in the test, within 1° of the script after 5 s: VQF as the bridge
    // runs it (raw gyro: VQF estimates the bias; Δt from t_us; magnetometer only when fresh,
    // overflow skipped), and Madgwick (paper mode, gyro bias from the first second).
    let mut err_vqf = [0.0f64; 2];
    let mut err_mw = [0.0f64; 2];
    for (k, bias) in bias.iter().enumerate() {
        let mut vqf = Vqf::new(SamplePeriods { gyr_s: 0.005, acc_s: 0.005, mag_s: 0.01 }).unwrap();
        let first =
            frames.iter().find(|f| f.flags & frame::flags::mag_fresh(k) != 0 && f.flags & frame::flags::mag_overflow(k) == 0).unwrap();
        let (a, _, m) = physical(first, k).unwrap();
        let mut mw = Madgwick::<f64>::with_quaternion(0.1, Mode::Paper, mocap_fusion::from_acc_mag(a, m).unwrap());
        let mut prev: Option<u32> = None;
        for f in &frames {
            let (a, g, m) = physical(f, k).unwrap();
            let dt = prev.map(|p| f.t_us.wrapping_sub(p) as f64 / 1e6);
            prev = Some(f.t_us);
            let mag = if f.flags & frame::flags::mag_overflow(k) != 0 {
                MagInput::Overflow
            } else if f.flags & frame::flags::mag_fresh(k) != 0 {
                MagInput::Fresh(m)
            } else {
                MagInput::None
            };
            vqf.update(g, a.map(|x| x * 9.81), mag, dt);
            if f.seq > first.seq {
                let fresh = matches!(mag, MagInput::Fresh(_));
                mw.update([0, 1, 2].map(|i| g[i] - bias[i]), a, fresh.then_some(m), dt.unwrap());
            }
            if t(f) >= t_boot + 5.0 {
                let want = truth(k, t(f));
                err_vqf[k] = err_vqf[k].max(vqf.quaternion().angle_to(want).to_degrees());
                err_mw[k] = err_mw[k].max(mw.quaternion().angle_to(want).to_degrees());
            }
        }
        println!("v3 sensor {k}: VQF after the run: {vqf:?}");
    }
    println!(
        "v3: {} frames over {span:.2} s = {rate:.2} frames/s; magnetometer fresh {:.2}/{:.2} per s; \
         overflow frames {}; fused in the test, worst error after 5 s: VQF {:.3}°/{:.3}°, Madgwick {:.3}°/{:.3}°",
        frames.len(),
        fresh[0],
        fresh[1],
        ovf.len(),
        err_vqf[0],
        err_vqf[1],
        err_mw[0],
        err_mw[1]
    );
    assert!(err_vqf.iter().chain(&err_mw).all(|&e| e <= 1.0), "VQF {err_vqf:?}, Madgwick {err_mw:?}");

    // Timing on the unit (cycles at 16 MHz, from the probe pins).
    let us = |c: f64| c / 16.0;
    let (rd, rd_hw, enc, frm, frm_max) =
        (stat(&last, "rd_cyc"), stat(&last, "rd_hw_us"), stat(&last, "enc_cyc"), stat(&last, "frm_cyc"), stat(&last, "frm_max"));
    let hw_frame_max = us(frm_max) - us(rd) + rd_hw;
    println!(
        "v3 timing: two 22-byte bursts {rd:.0} cycles = {:.0} µs in simavr ({:.0} bytes on the bus), \
         ≈ {rd_hw:.0} µs on hardware at 400 kHz; encoding (CRC + COBS) {enc:.0} cycles = {:.0} µs; \
         whole frame {frm:.0} cycles = {:.0} µs mean, {frm_max:.0} max; on hardware ≈ {hw_frame_max:.0} µs of the 5000 µs period",
        us(rd),
        stat(&last, "rd_bytes"),
        us(enc),
        us(frm)
    );
    assert!(hw_frame_max < 4000.0, "a frame would take {hw_frame_max:.0} µs on hardware");
}

#[test]
fn v3_missing_magnetometer_failing_sensor_and_id_command() {
    if !tools_present() {
        return;
    }
    let (elf, harness) = build("v3");
    let dir = tempfile::tempdir().unwrap();
    let fail_t = 3.0;
    let (bytes, stats) = run_raw(
        &harness,
        &elf,
        &["--speed", "0", "--duration", "8", "--no-mag", "0", "--fail", &format!("1,{fail_t}")],
        b"# raw frames",
        b"ID N7\nMAGRAW 0\n",
        dir.path(),
        "ttyRF",
    );
    let (text, frames) = split_v3(&bytes);
    println!("v3 diagnostics: {text:#?}");
    let has = |a: &str, b: &str| text.iter().any(|l| l.contains(a) && l.contains(b));
    assert!(has("0x68 (N0_0)", "AK8963 magnetometer: no answer"), "{text:?}");
    assert!(has("0x68 (N0_0)", "ok, no magnetometer"), "{text:?}");
    assert!(has("0x69 (N0_1)", "ok, AK8963 ok"), "{text:?}");
    assert!(text.iter().any(|l| l == "# id N7 (eeprom)"), "{text:?}");
    assert!(text.iter().any(|l| l == "# unknown command: MAGRAW 0"), "{text:?}");
    assert!(has("0x69", "reads keep failing, sensor dropped"), "{text:?}");
    assert!(has("0x69", "missing"), "{text:?}");
    let last = stats.last().unwrap();
    assert_eq!(stat(last, "bad_frames"), 0.0, "{last}");

    let (mut before, mut after, mut n7) = (0, 0, 0);
    for (i, f) in frames.iter().enumerate() {
        if i > 0 {
            assert_eq!(f.seq, frames[i - 1].seq + 1, "seq gap");
            let dt = f.t_us.wrapping_sub(frames[i - 1].t_us);
            assert!((4984..=5016).contains(&dt), "a failing sensor must not stall the frames: {dt} µs");
        }
        if f.sou == "N7" {
            n7 += 1;
        } else {
            assert_eq!(f.sou, "N0");
        }
        let s0 = f.sensors[0].expect("sensor 0 present");
        assert_eq!(s0.mag, [0; 3], "no magnetometer: zeros");
        assert_eq!(f.flags & (frame::flags::S0_MAG_FRESH | frame::flags::S0_MAG_OVERFLOW), 0);
        let tf = f.t_us as f64 / 1e6;
        if tf < fail_t - 0.01 {
            assert!(f.sensors[1].is_some(), "{f:?}");
            before += 1;
        } else if tf > fail_t + 0.006 {
            assert_eq!(f.flags, frame::flags::S0_PRESENT, "{f:?}");
            assert!(f.sensors[1].is_none());
            after += 1;
        }
    }
    println!("v3: {before} frames with both sensors before {fail_t} s, {after} after with sensor 0 only; {n7} as N7");
    assert!(before > 400 && after > 900 && n7 > 1000, "{before} {after} {n7}");
}

/// v3 through the real bridge: the bridge splits the stream at 0x00, decodes the frames, publishes
/// each as a RawSample on `raw/<SOU>` and fuses each sensor with VQF into the SouSample with the
/// same seq on `sou/<SOU>`. After 5 s of frames the fused orientation is within 1° of the script.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn v3_through_the_bridge() {
    if !tools_present() {
        return;
    }
    let (elf, harness) = build("v3");
    let bridge_bin = sou_bridge();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = "fitlv3";
    let fused = collect::<SouSample>(&session, &keys::sou_all(rig)).await;
    let raw = collect::<RawSample>(&session, &keys::raw_all(rig)).await;
    let link = d.join("ttySOUv3");
    let mut sim = Sim::start(&harness, &elf, &link, &[], d);
    let bridge = Proc::start(
        &bridge_bin,
        &[
            "--rig",
            rig,
            "--port",
            link.to_str().unwrap(),
            "--baud",
            "500000",
            "--connect",
            &loc,
            "--no-multicast-scouting",
            "--rescan",
            "0.2",
            "--silence",
            "1",
        ],
        d,
    );
    let t_end = HOLD + TURN + 3.0;
    let ok = eventually(Duration::from_secs(60), || {
        let last = sim.stats().last().map(|l| stat(l, "t")).unwrap_or(0.0);
        async move { (last >= t_end).then_some(()) }
    })
    .await;
    assert!(ok.is_some(), "simulation too slow; stats: {:?}", sim.stats());
    let status = query_json(&session, &keys::bridge_status(rig), None).await.expect("bridge status");
    let last = sim.stats().last().unwrap().clone();
    let _ = sim.child.kill();
    let _ = sim.child.wait();
    let bridge_err = bridge.stderr_text();
    assert!(bridge.interrupt(Duration::from_secs(10)), "the bridge did not exit cleanly:\n{bridge_err}");

    let port = &status["ports"][0];
    assert_eq!(port["rejected_total"].as_u64(), Some(0), "the bridge rejected chunks: {port}");
    let sensors = &status["sous"][0]["sensors"];
    println!("bridge status, sensors: {sensors}");
    for (k, s) in sensors.as_array().expect("per-sensor status").iter().enumerate() {
        assert_eq!(s["node"].as_str(), Some(format!("N0_{k}").as_str()), "{s}");
        let hz = s["frame_hz"].as_f64().unwrap();
        let mag = s["mag_hz"].as_f64().unwrap();
        // The simulation runs in real time only as well as this machine keeps up.
        assert!((170.0..=230.0).contains(&hz) && (85.0..=115.0).contains(&mag), "{s}");
        assert_eq!(s["clipped_acc"].as_u64(), Some(0), "{s}");
        assert_eq!(s["clipped_gyr"].as_u64(), Some(0), "{s}");
    }

    let raw = raw.lock().unwrap().clone();
    let fused = fused.lock().unwrap().clone();
    assert!(raw.len() > 1500 && fused.len() > 1500, "{} raw, {} fused samples", raw.len(), fused.len());
    // Lossless: every frame the harness checked reached the subscriber as a raw sample, in order.
    for w in raw.windows(2) {
        assert_eq!(w[1].seq, w[0].seq + 1, "bridge seq gap");
        assert_eq!(w[1].device.seq, w[0].device.seq.wrapping_add(1), "unit seq gap");
        let dt = w[1].device.t_us - w[0].device.t_us;
        assert!((4984..=5016).contains(&dt), "unit t_us step {dt}");
    }
    for r in &raw {
        assert_eq!(r.ranges, frame::ranges::FULL);
        assert_eq!(r.device.flags & 0x03, 0x03, "both present: {r:?}");
        assert_eq!(r.clipped, 0);
        assert!(r.t_us <= r.arrival_us, "valid after arrival: {r:?}");
    }
    // The fused sample of a frame has that frame's seq.
    let raw_seqs: std::collections::HashSet<u64> = raw.iter().map(|r| r.seq).collect();
    assert!(fused.iter().all(|s| raw_seqs.contains(&s.seq)), "fused seqs without a raw sample");

    let t0 = raw[0].device.t_us as f64 / 1e6;
    let mut err = [0.0f64; 2];
    for s in &fused {
        let dev = s.device.expect("v3 samples carry the unit's stamp");
        let t = dev.t_us as f64 / 1e6;
        if t < t0 + 5.0 {
            continue;
        }
        for (k, e) in err.iter_mut().enumerate() {
            let q = match s.nodes[k] {
                Some(Orientation::Quat { w, x, y, z }) => Quat::new(w, x, y, z),
                other => panic!("node {k}: {other:?}"),
            };
            *e = e.max(q.angle_to(truth(k, t)).to_degrees());
        }
    }
    println!(
        "FITL v3 via sou-bridge: {} raw / {} fused samples; VQF error after 5 s: worst {:.3}° / {:.3}°; harness: {last}",
        raw.len(),
        fused.len(),
        err[0],
        err[1]
    );
    assert!(err.iter().all(|&e| e <= 1.0), "fused orientation {err:?}");
}
