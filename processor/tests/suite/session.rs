//! `fuse` and `magcal` on recorded raw-mode sessions: synthetic units with a known truth (motion,
//! clock error, magnetic distortion) written as a recorder writes a session (MCAP channels
//! `mocap/<rig>/raw/<SOU>`, postcard RawSample), then the real `mocap-process` binary on them.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::process::Command;

use mocap_fusion::Quat;
use mocap_process::raw_session::{scan, Message};
use mocap_process::raw_synth::{frames, raw_sample, Motion, RawSynthConfig, SynthFrame};
use mocap_wire::{encode, keys, Orientation, SouSample};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mocap-process"))
}

fn run(args: &[&str]) -> (bool, String) {
    let out = bin().args(args).output().expect("mocap-process runs");
    (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

const T0: u64 = 1_800_000_000_000_000;

/// A recorded unit: rig, its frames, and the session's seqs start at `first_seq`.
struct Unit {
    rig: &'static str,
    frames: Vec<SynthFrame>,
    epoch: u64,
    /// Bridge µs of the first frame's reads.
    t0: u64,
}

/// Writes `dir/samples.mcap` (every unit's frames as a recorder writes them: in time order, one
/// channel per key) and a `session.json`; `extra` messages (key, payload, t_us) are added.
fn write_session(dir: &Path, units: &[Unit], extra: &[(String, Vec<u8>, u64)]) {
    std::fs::create_dir_all(dir).unwrap();
    let mut msgs: Vec<(u64, String, u64, Vec<u8>)> = Vec::new();
    for u in units {
        for (k, f) in u.frames.iter().enumerate() {
            let s = raw_sample(f, u.epoch, k as u64, u.t0, 1500);
            msgs.push((s.t_us, keys::raw(u.rig, &s.sou), s.seq, encode(&s)));
        }
    }
    for (key, p, t) in extra {
        msgs.push((*t, key.clone(), 0, p.clone()));
    }
    msgs.sort_by(|a, b| (a.0, &a.1).cmp(&(b.0, &b.1)));
    let f = std::fs::File::create(dir.join("samples.mcap")).unwrap();
    let mut w =
        mcap::WriteOptions::new().compression(None).profile("").chunk_size(Some(16 << 10)).create(std::io::BufWriter::new(f)).unwrap();
    let raw_schema = w.add_schema("mocap_wire::RawSample", "", b"postcard").unwrap();
    let sou_schema = w.add_schema("mocap_wire::SouSample", "", b"postcard").unwrap();
    let mut ch: BTreeMap<String, u16> = BTreeMap::new();
    for (t, key, seq, p) in &msgs {
        let id = *ch.entry(key.clone()).or_insert_with(|| {
            let schema = if key.contains("/raw/") { raw_schema } else { sou_schema };
            w.add_channel(schema, key, "postcard", &BTreeMap::new()).unwrap()
        });
        let h = mcap::records::MessageHeader { channel_id: id, sequence: *seq as u32, log_time: t * 1000, publish_time: t * 1000 };
        w.write_to_known_channel(&h, p).unwrap();
    }
    w.finish().unwrap();
    let streams: Vec<serde_json::Value> = units
        .iter()
        .map(|u| {
            serde_json::json!({"rig": u.rig, "kind": "raw", "sou": u.frames[0].frame.sou, "epoch": u.epoch, "first_seq": 0,
            "last_seq": u.frames.len() - 1, "received": u.frames.len(), "recovered": 0, "lost": 0, "lost_ranges": [], "duplicates": 0})
        })
        .collect();
    let meta = serde_json::json!({"format": 1, "name": "synthetic", "recorder": "test", "status": "stopped", "rigs": ["r"],
        "streams": streams, "notes": [], "body": null});
    std::fs::write(dir.join("session.json"), serde_json::to_string_pretty(&meta).unwrap()).unwrap();
}

/// The fused samples of a session directory, per SOU by seq.
fn fused(dir: &Path) -> BTreeMap<String, BTreeMap<u64, SouSample>> {
    let mut m: BTreeMap<String, BTreeMap<u64, SouSample>> = BTreeMap::new();
    scan(&dir.join("samples.mcap"), &mut |_, msg| {
        if let Message::Sou(s) = msg {
            m.entry(s.sou.clone()).or_default().insert(s.seq, s);
        }
        Ok(())
    })
    .unwrap();
    m
}

fn quat(o: &Option<Orientation>) -> Option<Quat<f64>> {
    o.as_ref()?.wxyz().map(|[w, x, y, z]| Quat::new(w, x, y, z))
}

/// Mean and worst angle (°) between each fused node and the truth, after `skip_s` seconds.
fn error_vs_truth(unit: &Unit, got: &BTreeMap<u64, SouSample>, sensor: usize, skip_s: f64) -> (f64, f64, usize) {
    let (mut sum, mut worst, mut n) = (0.0, 0.0f64, 0usize);
    for (k, f) in unit.frames.iter().enumerate() {
        if f.real_us < skip_s * 1e6 {
            continue;
        }
        if let Some(q) = quat(&got[&(k as u64)].nodes[sensor]) {
            let e = q.angle_to(f.truth[sensor]).to_degrees();
            sum += e;
            worst = worst.max(e);
            n += 1;
        }
    }
    (sum / n.max(1) as f64, worst, n)
}

/// Two SOUs, N3 the anchor.
const BODY: &str = r#"{"name":"two","nodes":[
  {"id":"N3_0","parent":null,"segment":"thigh","offset":[0,0,0],"direction":[0,0,-1],"length":0.45},
  {"id":"N3_1","parent":"N3_0","segment":"shank","offset":[0,0,-0.45],"direction":[0,0,-1],"length":0.43},
  {"id":"N4_0","parent":"N3_0","segment":"other","offset":[0,0.2,0],"direction":[0,0,-1],"length":0.45},
  {"id":"N4_1","parent":"N4_0","segment":"other2","offset":[0,0,-0.45],"direction":[0,0,-1],"length":0.43}]}"#;

fn mixed_units() -> Vec<Unit> {
    // N3: both sensors, its clock 1.5 % slow. N4: 1 % fast, sensor 1 absent for 2 s, sensor 0's
    // magnetometer overflowing for 1 s, and the unit resetting (its clock starting again) at 25 s.
    let n3 = RawSynthConfig::new("N3", Motion::Mixed, 40.0, 1.015);
    let mut n4 = RawSynthConfig::new("N4", Motion::Mixed, 40.0, 0.99);
    n4.seed = 11;
    n4.missing = vec![(2000, 2400, 1)];
    n4.overflow = vec![(3000, 3200, 0)];
    let mut f4 = frames(&n4);
    for f in f4.iter_mut().skip(5000) {
        f.unit_us -= 20_000_000;
    }
    vec![Unit { rig: "r", frames: frames(&n3), epoch: 42, t0: T0 }, Unit { rig: "r", frames: f4, epoch: 42, t0: T0 + 1234 }]
}

#[test]
fn fuse_session_follows_the_truth_and_offline_vqf_is_at_least_as_close() {
    let d = tempfile::tempdir().unwrap();
    let src = d.path().join("s");
    let units = mixed_units();
    // A v1 unit without raw channels: copied as recorded.
    let v1 = SouSample {
        format: 1,
        sou: "N1".into(),
        epoch: 42,
        seq: 0,
        t_us: T0 + 500_000,
        device: None,
        nodes: [Some(Orientation::SouEuler { yaw: 180.0, pitch: 1.0, roll: 2.0 }), None],
    };
    write_session(&src, &units, &[(keys::sou("r", "N1"), encode(&v1), v1.t_us)]);
    let mut means = BTreeMap::new();
    for filter in ["vqf", "vqf-offline", "madgwick"] {
        let out = d.path().join(filter);
        let (ok, text) = run(&["fuse", src.to_str().unwrap(), "-o", out.to_str().unwrap(), "--filter", filter]);
        assert!(ok, "{filter}: {text}");
        assert!(text.contains("N4_0") && text.contains("segment"), "{text}");
        let got = fused(&out);
        for (u, unit) in units.iter().enumerate() {
            let sou = &unit.frames[0].frame.sou;
            assert_eq!(got[sou].len(), unit.frames.len(), "{filter}: one fused sample per frame");
            for (k, f) in unit.frames.iter().enumerate() {
                let s = &got[sou][&(k as u64)];
                let r = raw_sample(f, unit.epoch, k as u64, unit.t0, 1500);
                assert_eq!((s.epoch, s.t_us, s.device), (42, r.t_us, Some(r.device)), "{filter}: the frame's stamps are kept");
                for sensor in 0..2 {
                    assert_eq!(s.nodes[sensor].is_some(), f.frame.sensors[sensor].is_some(), "{filter} {sou} frame {k}");
                }
            }
            for sensor in 0..2 {
                let (mean, worst, n) = error_vs_truth(unit, &got[sou], sensor, 5.0);
                println!("{filter} {sou}_{sensor}: mean {mean:.3}°, worst {worst:.3}° over {n} frames after 5 s");
                means.insert((filter, u, sensor), mean);
                let limit = if filter == "madgwick" { 8.0 } else { 1.5 };
                assert!(mean < limit, "{filter} {sou}_{sensor}: mean error {mean}°");
            }
        }
        assert_eq!(got["N1"].len(), 1, "the v1 unit is copied");
        assert_eq!(got["N1"][&0], v1);
        // raw.csv: Table 4 in time order, the time of validity in ms, nan for a missing sensor.
        let csv = std::fs::read_to_string(out.join("raw.csv")).unwrap();
        let mut lines = csv.lines();
        assert_eq!(lines.next(), Some(mocap_process::clean::HEADER));
        let rows: Vec<&str> = lines.collect();
        assert_eq!(rows.len(), units.iter().map(|u| u.frames.len()).sum::<usize>() + 1);
        let t: Vec<u64> = rows.iter().map(|r| r.split(',').next().unwrap().parse().unwrap()).collect();
        assert!(t.windows(2).all(|w| w[0] <= w[1]), "raw.csv in time order");
        let n4_nan = rows.iter().filter(|r| r.contains(",N4,") && r.ends_with(",nan,nan,nan")).count();
        assert_eq!(n4_nan, 400, "N4_1 absent for 400 frames");
        let first_n3 = rows.iter().find(|r| r.contains(",N3,")).unwrap();
        assert!(first_n3.starts_with(&format!("{},N3,", (T0 + 1500) / 1000)), "{first_n3}");
        // session.json says how.
        let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("session.json")).unwrap()).unwrap();
        assert_eq!(meta["fused"]["filter"], filter);
        assert!(meta["notes"][0].as_str().unwrap().contains(&format!("re-fused from {} with --filter {filter}", src.display())), "{meta}");
        let n4 = meta["fused"]["units"].as_array().unwrap().iter().find(|u| u["sou"] == "N4").unwrap();
        let segs = n4["clock_segments"].as_array().unwrap();
        assert_eq!(segs.len(), 2, "the unit's reset starts a new clock segment: {n4}");
        for s in segs {
            assert!((s["rate"].as_f64().unwrap() - 0.99).abs() < 1e-5, "{n4}");
        }
        assert_eq!(n4["sensors"][0]["mag_overflow"], 100, "{n4}");
        assert_eq!(n4["sensors"][1]["missing"], 400, "{n4}");
        assert!(meta["streams"].as_array().unwrap().iter().all(|s| s["kind"] == "sou"), "{meta}");
        // `run` reads it as a session; N3_1 sits on N3_0 turned 90° about x, and its relative
        // rotation says so.
        let body = d.path().join("body.json");
        std::fs::write(&body, BODY).unwrap();
        let csv_out = d.path().join(format!("{filter}.csv"));
        let (ok, text) = run(&["run", out.to_str().unwrap(), "-o", csv_out.to_str().unwrap(), "--body", body.to_str().unwrap()]);
        assert!(ok, "run on the fused session: {text}");
        let processed = std::fs::read_to_string(&csv_out).unwrap();
        let rel: Vec<f64> = processed
            .lines()
            .skip(1)
            .filter(|l| l.split(',').nth(1) == Some("N3_1"))
            .filter(|l| l.split(',').next().unwrap().parse::<f64>().unwrap() > 5000.0)
            .map(|l| {
                let v: Vec<f64> = l.split(',').skip(3).take(4).map(|x| x.parse().unwrap()).collect();
                Quat::new(v[0], v[1], v[2], v[3]).angle_to(mocap_process::raw_synth::mounting1()).to_degrees()
            })
            .collect();
        let mean_rel = rel.iter().sum::<f64>() / rel.len() as f64;
        println!("{filter}: run's N3_1 relative to N3_0 is the 90° mounting within {mean_rel:.3}° (mean of {} rows)", rel.len());
        assert!(rel.len() > 1000 && mean_rel < if filter == "madgwick" { 5.0 } else { 1.0 }, "{filter}: {mean_rel}");
        assert!(!out.join(".fuse-tmp").exists(), "the temporary files are gone");
    }
    // Offline is closer over the session; per sensor it may lose by noise (measured: 0.336/0.301/
    // 0.329/0.448° offline vs 0.366/0.394/0.387/0.402° online — N4_1, cut into three runs by its
    // hole and the unit's reset, is the one it loses).
    let (mut on_sum, mut off_sum) = (0.0, 0.0);
    for u in 0..2 {
        for s in 0..2 {
            let (on, off) = (means[&("vqf", u, s)], means[&("vqf-offline", u, s)]);
            on_sum += on;
            off_sum += off;
            assert!(off <= on + 0.1, "unit {u} sensor {s}: offline {off:.3}° vs online {on:.3}°");
        }
    }
    println!("mean over the four sensors: vqf {:.3}°, vqf-offline {:.3}°", on_sum / 4.0, off_sum / 4.0);
    assert!(off_sum <= on_sum, "offline {off_sum} vs online {on_sum} (sums over the sensors)");
}

#[test]
fn a_stuck_sensor_at_the_end_leaves_the_offline_fusion_of_the_frames_before_it_alone() {
    // The same unit recorded twice: once as it was, once with its sensors stuck after it, mid-turn
    // (its last frame repeated for 3 s, as an I2C bus that hangs leaves a unit sending).
    let d = tempfile::tempdir().unwrap();
    let moving = frames(&RawSynthConfig::new("N3", Motion::Mixed, 14.0, 1.0));
    let mut stuck = moving.clone();
    let last = moving.last().unwrap().clone();
    for k in 1..=600u32 {
        let mut f = last.clone();
        f.frame.seq = last.frame.seq + k;
        f.frame.t_us = last.frame.t_us.wrapping_add(5000 * k);
        f.unit_us = last.unit_us + 5000 * k as u64;
        f.real_us = last.real_us + 5000.0 * k as f64;
        stuck.push(f);
    }
    let fuse = |name: &str, fr: Vec<SynthFrame>| {
        let (src, out) = (d.path().join(name), d.path().join(format!("{name}-fused")));
        write_session(&src, &[Unit { rig: "r", frames: fr, epoch: 1, t0: T0 }], &[]);
        let (ok, text) = run(&["fuse", src.to_str().unwrap(), "-o", out.to_str().unwrap(), "--filter", "vqf-offline"]);
        assert!(ok, "{text}");
        (fused(&out).remove("N3").unwrap(), text)
    };
    let ((a, _), (b, text)) = (fuse("moving", moving.clone()), fuse("stuck", stuck));
    assert!(text.contains("frozen"), "{text}");
    let mut worst = 0.0f64;
    for k in 0..moving.len() as u64 {
        for sensor in 0..2 {
            match (quat(&a[&k].nodes[sensor]), quat(&b[&k].nodes[sensor])) {
                (Some(p), Some(q)) => worst = worst.max(p.angle_to(q).to_degrees()),
                // The recording's own last frame is where the sensor stuck: in hindsight, stuck.
                (Some(_), None) => assert_eq!(k, moving.len() as u64 - 1, "frame {k} sensor {sensor} lost"),
                (None, _) => panic!("frame {k} sensor {sensor}: no orientation without the stuck stretch"),
            }
        }
    }
    for k in moving.len() as u64..b.len() as u64 {
        assert!(b[&k].nodes.iter().all(Option::is_none), "frame {k} of the stuck sensor was published as valid");
    }
    // Fed to the filter, this stuck stretch moves the frames before it by 0.26° (0.15° when only the
    // second before the freeze was found is fed); in an e2e recording it moved them by up to 11°.
    assert!(worst < 0.01, "the stuck stretch moved the orientation before it by {worst}°");
}

#[test]
fn fuse_session_refuses_bad_input_with_a_clear_message() {
    let d = tempfile::tempdir().unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    // No binary log.
    let empty = d.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let (ok, text) = run(&["fuse", &s(&empty), "-o", &s(&d.path().join("o1"))]);
    assert!(!ok && text.contains("no samples.mcap"), "{text}");
    // A session without raw channels.
    let v1only = d.path().join("v1only");
    let v1 = SouSample { format: 1, sou: "N1".into(), epoch: 1, seq: 0, t_us: T0, device: None, nodes: [None, None] };
    write_session(&v1only, &[], &[(keys::sou("r", "N1"), encode(&v1), T0)]);
    let (ok, text) = run(&["fuse", &s(&v1only), "-o", &s(&d.path().join("o2"))]);
    assert!(!ok && text.contains("no raw channels"), "{text}");
    assert!(!d.path().join("o2").exists(), "a failed fuse leaves nothing behind");
    // A good one, then misuse.
    let src = d.path().join("src");
    let cfg = RawSynthConfig::new("N3", Motion::Mixed, 6.0, 1.0);
    write_session(&src, &[Unit { rig: "r", frames: frames(&cfg), epoch: 1, t0: T0 }], &[(keys::raw("r", "N3"), vec![1, 2, 3], T0 + 10)]);
    let busy = d.path().join("busy");
    std::fs::create_dir(&busy).unwrap();
    std::fs::write(busy.join("x"), "keep me").unwrap();
    for (args, want) in [
        (vec!["-o", &s(&busy)], "is not empty"),
        (vec!["-o", &s(&d.path().join("o3")), "--rate", "200"], "--rate applies to a CSV"),
        (vec!["-o", &s(&d.path().join("o4")), "--filter", "vqf", "--beta", "0.1"], "--beta applies to --filter madgwick"),
        (vec!["-o", &s(&d.path().join("o5")), "--calibration", &s(&d.path().join("nope.json"))], "nope.json"),
    ] {
        let mut a = vec!["fuse", src.to_str().unwrap()];
        a.extend(args.iter().map(|x| -> &str { x }));
        let (ok, text) = run(&a);
        assert!(!ok && text.contains(want), "{a:?}: {text}");
    }
    assert_eq!(std::fs::read_to_string(busy.join("x")).unwrap(), "keep me");
    let bad_cal = d.path().join("bad.json");
    std::fs::write(&bad_cal, r#"{"format": 1, "sensors": {"N3_0": {"acc_scale": [1, 1, 7]}}}"#).unwrap();
    let (ok, text) = run(&["fuse", &s(&src), "-o", &s(&d.path().join("o6")), "--calibration", &s(&bad_cal)]);
    assert!(!ok && text.contains("bad.json") && text.contains("acc_scale"), "{text}");
    // The undecodable payload is counted, the rest fused.
    let out = d.path().join("o7");
    let (ok, text) = run(&["fuse", &s(&src), "-o", &s(&out), "--filter", "vqf"]);
    assert!(ok && text.contains("undecodable"), "{text}");
    assert_eq!(fused(&out)["N3"].len(), frames(&cfg).len());
    // A log cut short inside a record (a recorder killed mid-write): what is before is used.
    let torn = d.path().join("torn");
    std::fs::create_dir(&torn).unwrap();
    let bytes = std::fs::read(src.join("samples.mcap")).unwrap();
    std::fs::File::create(torn.join("samples.mcap")).unwrap().write_all(&bytes[..bytes.len() * 2 / 3]).unwrap();
    let out = d.path().join("o8");
    let (ok, text) = run(&["fuse", &s(&torn), "-o", &s(&out), "--filter", "vqf"]);
    assert!(ok && text.contains("cut short"), "{text}");
    let n = fused(&out)["N3"].len();
    assert!(n > 100 && n < frames(&cfg).len(), "{n} frames from the torn log");
}

/// The magnetometer distortion of the figure-8 unit: `m_raw = A·m + h`, A symmetric.
const H0: [f64; 3] = [18.0, -22.0, 9.0];
const A0: [[f64; 3]; 3] = [[1.10, 0.05, -0.03], [0.05, 0.92, 0.04], [-0.03, 0.04, 1.02]];
const H1: [f64; 3] = [-35.0, 12.0, 48.0];
const A1: [[f64; 3]; 3] = [[0.95, -0.06, 0.0], [-0.06, 1.08, 0.02], [0.0, 0.02, 0.97]];

fn inv(a: &[[f64; 3]; 3]) -> ([[f64; 3]; 3], f64) {
    let m = nalgebra::Matrix3::from_fn(|r, c| a[r][c]);
    let i = m.try_inverse().unwrap();
    (std::array::from_fn(|r| std::array::from_fn(|c| i[(r, c)])), m.determinant())
}

fn figure8(sou: &str, motion: Motion) -> RawSynthConfig {
    let mut c = RawSynthConfig::new(sou, motion, 50.0, 1.0);
    c.hard_iron_ut = [H0, H1];
    c.soft_iron = [A0, A1];
    c
}

#[test]
fn magcal_session_recovers_hard_and_soft_iron_and_keeps_other_entries() {
    let d = tempfile::tempdir().unwrap();
    let src = d.path().join("fig8");
    let cfg = figure8("N3", Motion::Figure8);
    let unit = Unit { rig: "r", frames: frames(&cfg), epoch: 5, t0: T0 };
    write_session(&src, std::slice::from_ref(&unit), &[]);
    let cal = d.path().join("cal.json");
    std::fs::write(&cal, r#"{"format": 1, "sensors": {"N5_0": {"gyro_bias_dps": [0.5, 0, 0]}, "N3_0": {"acc_scale": [1, 1.01, 1]}}}"#)
        .unwrap();
    let (ok, text) = run(&["magcal", src.to_str().unwrap(), "--sou", "N3", "-o", cal.to_str().unwrap()]);
    assert!(ok, "{text}");
    println!("{text}");
    for want in ["N3_0:", "N3_1:", "field", "residual", "coverage", "semi-axes", "calibration reload"] {
        assert!(text.contains(want), "{want}: {text}");
    }
    let c = mocap_wire::calibration::Calibration::parse(&std::fs::read_to_string(&cal).unwrap()).unwrap();
    assert_eq!(c.sensors["N5_0"].gyro_bias_dps, Some([0.5, 0.0, 0.0]), "another SOU's entry is kept");
    assert_eq!(c.sensors["N3_0"].acc_scale, Some([1.0, 1.01, 1.0]), "the sensor's other fields are kept");
    let field = 50.0; // |DEFAULT_FIELD_NWU|
    for (node, h, a) in [("N3_0", H0, A0), ("N3_1", H1, A1)] {
        let s = &c.sensors[node];
        let got_h = s.mag_hard_iron_ut.unwrap();
        for i in 0..3 {
            assert!((got_h[i] - h[i]).abs() < 0.3, "{node} hard iron {got_h:?} vs {h:?}");
        }
        // The fit maps the ellipsoid onto a sphere of the geometric-mean radius, so for a
        // symmetric distortion A it is det(A)^⅓ · A⁻¹.
        let (ai, det) = inv(&a);
        let soft = s.mag_soft_iron.unwrap();
        for r in 0..3 {
            for k in 0..3 {
                let want = det.cbrt() * ai[r][k];
                assert!((soft[r][k] - want).abs() < 0.01, "{node} soft iron [{r}][{k}] {} vs {want}", soft[r][k]);
            }
        }
        let _ = field;
        // Held still for the last 4 s: the gyro bias start value is the synthetic bias (±0.1 °/s:
        // it drifts as a random walk).
        let b = s.gyro_bias_dps.expect("a still stretch at the end");
        let want = mocap_fusion::synth::SynthConfig::mpu9250().gyr_bias.map(f64::to_degrees);
        for i in 0..3 {
            assert!((b[i] - want[i]).abs() < 0.1, "{node} gyro bias {b:?} vs {want:?}");
        }
    }
    // The calibration makes the re-fused heading right: the offline filter with and without it.
    let mut err = Vec::new();
    for (name, extra) in [("raw", vec![]), ("cal", vec!["--calibration", cal.to_str().unwrap()])] {
        let out = d.path().join(format!("fused-{name}"));
        let mut a = vec!["fuse", src.to_str().unwrap(), "-o", out.to_str().unwrap(), "--filter", "vqf-offline"];
        a.extend(extra);
        let (ok, text) = run(&a);
        assert!(ok, "{text}");
        let got = fused(&out);
        err.push(error_vs_truth(&unit, &got["N3"], 0, 5.0).0);
    }
    println!("figure 8, vqf-offline: mean error {:.3}° uncalibrated, {:.3}° calibrated", err[0], err[1]);
    assert!(err[1] < 1.0 && err[0] > 3.0 * err[1], "{err:?}");
}

#[test]
fn magcal_session_refuses_a_motion_that_does_not_cover_the_sphere() {
    let d = tempfile::tempdir().unwrap();
    let src = d.path().join("turn");
    let unit = Unit { rig: "r", frames: frames(&figure8("N3", Motion::Turn)), epoch: 5, t0: T0 };
    write_session(&src, &[unit], &[]);
    let cal = d.path().join("cal.json");
    let (ok, text) = run(&["magcal", src.to_str().unwrap(), "--sou", "N3", "-o", cal.to_str().unwrap()]);
    assert!(!ok, "{text}");
    assert!(text.contains("covers only") || text.contains("do not determine an ellipsoid"), "{text}");
    assert!(text.contains("figure 8"), "{text}");
    assert!(!cal.exists(), "nothing written");
    // Wrong unit, and the CSV form's flags.
    let (ok, text) = run(&["magcal", src.to_str().unwrap(), "--sou", "N9", "-o", cal.to_str().unwrap()]);
    assert!(!ok && text.contains("no raw frames of SOU N9"), "{text}");
    let (ok, text) = run(&["magcal", src.to_str().unwrap()]);
    assert!(!ok && text.contains("--sou"), "{text}");
}
