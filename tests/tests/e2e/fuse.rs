//! A raw-mode session recorded by the real binaries, fused again, and the calibration procedure:
//! two synthetic v3 units (known motion, clocks 1.5 % slow and 1 % fast, one with hard and soft
//! iron) played in real time through pseudo-terminals into the real `sou-bridge` (500000 baud), a
//! real `mocap-record` session, then the real `mocap-process`:
//!
//! * `fuse --filter vqf` equals the bridge's live VQF (both from the session: its raw channels
//!   re-fused, its fused channels as the bridge published them), and `fuse --filter vqf-offline`
//!   is at least as close to the truth; `run` reads the fused session;
//! * `magcal SESSION --sou N4` recovers the unit's hard and soft iron; the file is loaded into the
//!   running bridge by `sou-watch --control "calibration reload"` (the status then says so); fused
//!   with it, the distorted unit's orientation comes right.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mocap_fusion::Quat;
use mocap_process::raw_session::{scan, Message};
use mocap_process::raw_synth::{frames, Motion, RawSynthConfig, SynthFrame};
use mocap_tests::{eventually, loopback_session, query_json, test_pty, Proc};
use mocap_wire::{keys, Orientation, SouSample};

const H: [f64; 3] = [18.0, -22.0, 9.0];
const A: [[f64; 3]; 3] = [[1.10, 0.05, -0.03], [0.05, 0.92, 0.04], [-0.03, 0.04, 1.02]];
const SECONDS: f64 = 36.0;

/// Plays `frames` into the pty master in real time, two frames per write (a USB adapter's
/// bursts), then the last frame again with the counter running on until `stop`.
fn play(mut master: std::fs::File, frames: Vec<SynthFrame>, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let start = Instant::now();
        let period = frames[1].real_us - frames[0].real_us;
        let mut k = 0usize;
        let mut last = frames.last().unwrap().frame.clone();
        while !stop.load(Ordering::Relaxed) {
            let mut bytes = Vec::new();
            for _ in 0..2 {
                let (f, at) = if k < frames.len() {
                    (frames[k].frame.clone(), frames[k].real_us)
                } else {
                    // After its frames the unit holds the last one: a stuck sensor after a second
                    // (left out of every filter, and of the offline one from its first frame).
                    last.seq = last.seq.wrapping_add(1);
                    last.t_us = last.t_us.wrapping_add(5000);
                    (last.clone(), frames.last().unwrap().real_us + (k + 1 - frames.len()) as f64 * period)
                };
                let due = start + Duration::from_micros(at as u64);
                if let Some(w) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(w);
                }
                bytes.extend(f.to_wire());
                k += 1;
            }
            if master.write_all(&bytes).is_err() {
                return;
            }
        }
    })
}

fn fused_samples(dir: &Path) -> BTreeMap<(String, u64), SouSample> {
    let mut m = BTreeMap::new();
    scan(&dir.join("samples.mcap"), &mut |_, msg| {
        if let Message::Sou(s) = msg {
            m.insert((s.sou.clone(), s.seq), s);
        }
        Ok(())
    })
    .unwrap();
    m
}

fn quat(o: &Option<Orientation>) -> Option<Quat<f64>> {
    o.as_ref()?.wxyz().map(|[w, x, y, z]| Quat::new(w, x, y, z))
}

/// Mean angle (°) to the truth of one SOU's node over the frames after `skip_s` of the unit's motion.
fn vs_truth(got: &BTreeMap<(String, u64), SouSample>, sou: &str, truth: &[SynthFrame], sensor: usize, skip_s: f64) -> (f64, usize) {
    let (mut sum, mut n) = (0.0, 0usize);
    for ((s, _), x) in got.range((sou.to_string(), 0)..=(sou.to_string(), u64::MAX)) {
        let _ = s;
        let k = x.device.unwrap().seq as usize;
        let Some(f) = truth.get(k) else { continue };
        if f.real_us < skip_s * 1e6 {
            continue;
        }
        if let Some(q) = quat(&x.nodes[sensor]) {
            sum += q.angle_to(f.truth[sensor]).to_degrees();
            n += 1;
        }
    }
    (sum / n.max(1) as f64, n)
}

fn process(args: &[&str], d: &Path) -> (bool, String) {
    let mut p = Proc::start("mocap-process", args, d);
    let (ok, out) = p.wait_output(Duration::from_secs(180));
    (ok, out + &p.stderr_text())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn regression_issue12_raw_session_refused_and_magnetometer_calibration_procedure() {
    let _one_at_a_time = crate::full_rate().await;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = "fz";
    // N3 moves until the test ends, however late a loaded host makes `stop`: its motion does not
    // depend on the length, so the first SECONDS are the same frames. (Held, its last moving frame
    // would be data no sensor gives: a turn rate with the accelerometer standing still.)
    let n3 = RawSynthConfig::new("N3", Motion::Mixed, SECONDS + 120.0, 1.015);
    let mut n4 = RawSynthConfig::new("N4", Motion::Figure8, SECONDS, 0.99);
    n4.seed = 3;
    n4.hard_iron_ut = [H, [-35.0, 12.0, 48.0]];
    n4.soft_iron = [A, [[0.95, -0.06, 0.0], [-0.06, 1.08, 0.02], [0.0, 0.02, 0.97]]];
    let (f3, f4) = (frames(&n3), frames(&n4));
    let cal = d.join("cal.json");
    std::fs::write(&cal, "{\"format\": 1}\n").unwrap();
    let ptys = [test_pty(&d.join("ttyN3")), test_pty(&d.join("ttyN4"))];
    let ports: Vec<String> = ["ttyN3", "ttyN4"].iter().map(|p| format!("{}@500000", d.join(p).display())).collect();
    let _bridge = Proc::start(
        "sou-bridge",
        &[
            "--rig",
            rig,
            "--port",
            &ports[0],
            "--port",
            &ports[1],
            "--calibration",
            cal.to_str().unwrap(),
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
    let z = ["--connect", loc.as_str(), "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting"];
    let out = d.join("sessions");
    let mut rec_args = vec!["run", "--out", out.to_str().unwrap(), "--rig", rig, "--recorder", "rec"];
    rec_args.extend_from_slice(&z);
    let recorder = Proc::start("mocap-record", &rec_args, d);
    let ctl = |cmd: &[&str]| -> (bool, String) {
        let mut a = vec!["ctl", "--rig", rig, "--recorder", "rec"];
        a.extend_from_slice(cmd);
        a.extend_from_slice(&["--connect", loc.as_str(), "--no-multicast-scouting"]);
        let mut p = Proc::start("mocap-record", &a, d);
        let (ok, o) = p.wait_output(Duration::from_secs(60));
        (ok, o + &p.stderr_text())
    };
    let ready = eventually(Duration::from_secs(30), || async { ctl(&["status"]).0.then_some(()) }).await;
    assert!(ready.is_some(), "the recorder never answered");
    // Recording starts before the units are plugged in: the session holds each unit's stream
    // from its first frame, as the bridge's filters saw it.
    let (ok, o) = ctl(&["start", "s1"]);
    assert!(ok, "start: {o}");
    let stop = Arc::new(AtomicBool::new(false));
    let [p3, p4] = ptys;
    let players = [play(p3.master, f3.clone(), stop.clone()), play(p4.master, f4.clone(), stop.clone())];
    let started = Instant::now();
    let status_key = keys::bridge_status(rig);
    let up = eventually(Duration::from_secs(20), || async {
        let s = query_json(&session, &status_key, None).await?;
        (s["sous"].as_array()?.len() == 2).then_some(())
    })
    .await;
    assert!(up.is_some(), "the bridge never saw both raw units");
    let left = Duration::from_secs_f64(SECONDS - 1.0).saturating_sub(started.elapsed());
    tokio::time::sleep(left).await;
    // A loaded host delivers late: stop only once the bridge has published both units' frames up
    // to SECONDS − 1 (N4's figure 8 then ends with the 3 s still stretch magcal looks for).
    let upto = |f: &[SynthFrame]| f.iter().position(|x| x.real_us >= (SECONDS - 1.0) * 1e6).unwrap_or(f.len()) as u64;
    let (want3, want4) = (upto(&f3), upto(&f4));
    let published = eventually(Duration::from_secs(60), || async {
        let st = query_json(&session, &status_key, None).await?;
        let next = |sou: &str| st["sous"].as_array()?.iter().find(|u| u["sou"] == sou)?["next_seq"].as_u64();
        (next("N3")? >= want3 && next("N4")? >= want4).then_some(())
    })
    .await;
    assert!(published.is_some(), "the bridge never published the units' first {} s", SECONDS - 1.0);
    let (ok, o) = ctl(&["stop"]);
    assert!(ok, "stop: {o}");
    let s1 = out.join("s1");
    assert!(s1.join("samples.mcap").exists(), "no session");
    let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(s1.join("session.json")).unwrap()).unwrap();
    let kinds: Vec<&str> = meta["streams"].as_array().unwrap().iter().map(|s| s["kind"].as_str().unwrap()).collect();
    assert_eq!(kinds.iter().filter(|k| **k == "raw").count(), 2, "{meta}");

    // 1. Re-fused with the bridge's own filter: equal to what the bridge published.
    let s = |p: &PathBuf| p.to_str().unwrap().to_string();
    let f_vqf = d.join("fused-vqf");
    let (ok, text) = process(&["fuse", &s(&s1), "-o", &s(&f_vqf), "--filter", "vqf"], d);
    assert!(ok, "{text}");
    let live = fused_samples(&s1);
    let again = fused_samples(&f_vqf);
    let mut report = String::new();
    for sou in ["N3", "N4"] {
        let (mut worst, mut sum, mut n) = (0.0f64, 0.0, 0usize);
        for ((x, seq), a) in again.range((sou.to_string(), 0)..=(sou.to_string(), u64::MAX)) {
            let b = live.get(&(x.clone(), *seq)).expect("the bridge published every frame's fused sample");
            assert_eq!((a.t_us, a.device), (b.t_us, b.device), "{sou} seq {seq}: the frame's stamps");
            for sensor in 0..2 {
                assert_eq!(a.nodes[sensor].is_some(), b.nodes[sensor].is_some(), "{sou} seq {seq} node {sensor}");
                if let (Some(p), Some(q)) = (quat(&a.nodes[sensor]), quat(&b.nodes[sensor])) {
                    let e = p.angle_to(q).to_degrees();
                    worst = worst.max(e);
                    sum += e;
                    n += 1;
                }
            }
        }
        let line = format!(
            "{sou}: fuse --filter vqf vs the bridge's live VQF over {n} node samples: worst {worst:.4}°, mean {:.5}°\n",
            sum / n.max(1) as f64
        );
        report.push_str(&line);
        // The only difference is the clock rate (the bridge's live estimate against the offline fit),
        // which depends on the arrival jitter: worst 0.008° on a quiet machine, 0.021° under CI's load,
        // worst 0.037° / mean 0.027° in a CI rehearsal on a host running at about half its speed.
        // A real difference (an axis, the calibration, the call order) is degrees.
        assert!(n > 12_000 && worst < 0.1 && sum / (n as f64) < 0.05, "{line}");
    }

    // 2. The offline filter is at least as close to the truth (N3: no magnetic distortion).
    let f_off = d.join("fused-offline");
    let (ok, text) = process(&["fuse", &s(&s1), "-o", &s(&f_off), "--filter", "vqf-offline"], d);
    assert!(ok, "{text}");
    let off = fused_samples(&f_off);
    for sensor in 0..2 {
        let (live_e, _) = vs_truth(&live, "N3", &f3, sensor, 10.0);
        let (on_e, _) = vs_truth(&again, "N3", &f3, sensor, 10.0);
        let (off_e, n) = vs_truth(&off, "N3", &f3, sensor, 10.0);
        let line = format!(
            "N3_{sensor} vs truth after 10 s ({n} samples): bridge {live_e:.3}°, fuse vqf {on_e:.3}°, fuse vqf-offline {off_e:.3}°\n"
        );
        report.push_str(&line);
        assert!(on_e < 1.0 && off_e <= on_e + 0.05, "{line}");
    }
    // The fused session is a session: the recorder's own check accepts it.
    let mut v = Proc::start("mocap-record", &["verify", &s(&f_off)], d);
    let (ok, text) = v.wait_output(Duration::from_secs(60));
    assert!(ok && text.contains("OK"), "verify: {text}{}", v.stderr_text());
    let body = d.join("body.json");
    std::fs::write(
        &body,
        r#"{"name":"two","nodes":[
  {"id":"N3_0","parent":null,"segment":"thigh","offset":[0,0,0],"direction":[0,0,-1],"length":0.45},
  {"id":"N3_1","parent":"N3_0","segment":"shank","offset":[0,0,-0.45],"direction":[0,0,-1],"length":0.43},
  {"id":"N4_0","parent":"N3_0","segment":"other","offset":[0,0.2,0],"direction":[0,0,-1],"length":0.45},
  {"id":"N4_1","parent":"N4_0","segment":"other2","offset":[0,0,-0.45],"direction":[0,0,-1],"length":0.43}]}"#,
    )
    .unwrap();
    let processed = d.join("processed.csv");
    let (ok, text) = process(&["run", &s(&f_off), "-o", &s(&processed), "--body", &s(&body)], d);
    assert!(ok, "run on the re-fused session: {text}");
    assert!(std::fs::read_to_string(&processed).unwrap().lines().count() > 1000);

    // 3. The calibration procedure: magcal on the recorded figure 8, reload into the bridge, fuse.
    let (ok, text) = process(&["magcal", &s(&s1), "--sou", "N4", "-o", &s(&cal)], d);
    assert!(ok, "{text}");
    report.push_str(&text);
    let c = mocap_wire::calibration::Calibration::parse(&std::fs::read_to_string(&cal).unwrap()).unwrap();
    let got_h = c.sensors["N4_0"].mag_hard_iron_ut.unwrap();
    for i in 0..3 {
        assert!((got_h[i] - H[i]).abs() < 0.5, "hard iron {got_h:?} vs {H:?}");
    }
    let m = nalgebra::Matrix3::from_fn(|r, k| A[r][k]);
    let want = m.try_inverse().unwrap() * m.determinant().cbrt();
    let soft = c.sensors["N4_0"].mag_soft_iron.unwrap();
    for r in 0..3 {
        for k in 0..3 {
            assert!((soft[r][k] - want[(r, k)]).abs() < 0.02, "soft iron {soft:?} vs {want}");
        }
    }
    // Held still for the last seconds of the recording: the gyro bias start value.
    let b = c.sensors["N4_0"].gyro_bias_dps.expect("a gyro bias from the still stretch");
    let want_b = mocap_fusion::synth::SynthConfig::mpu9250().gyr_bias.map(f64::to_degrees);
    for i in 0..3 {
        assert!((b[i] - want_b[i]).abs() < 0.1, "gyro bias {b:?} vs {want_b:?}");
    }
    // Zenoh may still be routing to the new peer: ask again until the bridge answers.
    let reload = eventually(Duration::from_secs(30), || async {
        let mut w =
            Proc::start("sou-watch", &["--rig", rig, "--control", "calibration reload", "--connect", &loc, "--no-multicast-scouting"], d);
        let (ok, reply) = w.wait_output(Duration::from_secs(30));
        let answer: Option<serde_json::Value> =
            reply.find('{').and_then(|i| serde_json::Deserializer::from_str(&reply[i..]).into_iter().next()).and_then(Result::ok);
        (ok && answer.as_ref().is_some_and(|a| a["ok"] == true)).then_some(reply)
    })
    .await;
    let reply = reload.expect("`sou-watch --control \"calibration reload\"` never succeeded");
    assert!(reply.contains("N4_0") && reply.contains("N4_1"), "{reply}");
    let calibrated = eventually(Duration::from_secs(10), || async {
        let st = query_json(&session, &status_key, None).await?;
        let n4 = st["sous"].as_array()?.iter().find(|u| u["sou"] == "N4")?.clone();
        let flags: Vec<bool> = n4["sensors"].as_array()?.iter().filter_map(|x| x["calibrated"].as_bool()).collect();
        (flags == [true, true]).then_some(())
    })
    .await;
    assert!(calibrated.is_some(), "the bridge's status never showed N4 calibrated");
    stop.store(true, Ordering::Relaxed);
    let f_cal = d.join("fused-cal");
    let (ok, text) = process(&["fuse", &s(&s1), "-o", &s(&f_cal), "--filter", "vqf-offline", "--calibration", &s(&cal)], d);
    assert!(ok, "{text}");
    let with_cal = fused_samples(&f_cal);
    let (raw_e, _) = vs_truth(&off, "N4", &f4, 0, 10.0);
    let (cal_e, n) = vs_truth(&with_cal, "N4", &f4, 0, 10.0);
    let line = format!("N4_0 (hard and soft iron) vs truth after 10 s ({n} samples): vqf-offline {raw_e:.3}° uncalibrated, {cal_e:.3}° with magcal's file\n");
    report.push_str(&line);
    assert!(cal_e < 1.0 && raw_e > 3.0 * cal_e, "{line}");
    println!("{report}");
    for p in players {
        let _ = p.join();
    }
    drop(recorder);
}
