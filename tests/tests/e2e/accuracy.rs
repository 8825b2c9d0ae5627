//! Issue 12, accuracy (c) and (d): raw-mode units through the real binaries.
//!
//! (c) The 15 BROAD trials, quantized to v3 counts (±2000 dps, ±16 g, 0.15 µT), fed as v3 frames
//! through pseudo-terminals into the real `sou-bridge`, all at once: eight simulated units on eight
//! ptys, each carrying two trials (one per sensor; the 15th trial's unit has one sensor), in real
//! time at the data's own rate: frame k is written 3.5 ms × k after the unit's start (BROAD's
//! 2000/7 Hz). Feeding faster would tell the bridge a wrong clock; so the test takes the longest
//! trial's length, ≈ 3.5 min. Each unit has its own `micros()`: a random start (some wrap during the
//! run), 4 µs steps like a 16 MHz AVR, and an oscillator off by 0.5–2 % either way (two units run
//! exact), so `t_us` = the data's time × the unit's clock ratio and the bridge has to find the
//! ratio from arrivals to integrate the gyro over the true 3.5 ms — as with a real unit. What it
//! publishes on `mocap/<rig>/sou/<SOU>` (received live; what Zenoh dropped on this loaded machine
//! fetched from the bridge's history queryable, as a recorder does) must be within 0.02° (mean over
//! the trial) of `mocap-process fuse --filter vqf` on the same quantized data (written as a
//! BROAD-style CSV), with every frame fused; the bridge's clock rate within 2·10⁻⁵ of the truth.
//! Needs ../shared/data/broad (or $BROAD_DIR); prints SKIPPED and passes without it.
//!
//! (d) `sou-sim --format v3` units → bridge → recorder → `mocap-process run --tpose` against the
//! simulator's truth (joint rotations), beside the same chain with v1 Madgwick units.
//!
//! `cargo test --workspace --test e2e accuracy -- --nocapture` prints the tables.

use std::io::Write;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mocap_fusion::metrics::rmse_deg;
use mocap_fusion::{read_columns, read_quaternions, Quat};
use mocap_tests::{eventually, history, loopback_session, query_json, test_pty, Proc};
use mocap_wire::frame::{flags, ranges};
use mocap_wire::{keys, SouSample, V3Frame};
use sou_bridge::sim::v3::to_counts;

fn trials(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("madgwick_reference.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let t = header.iter().position(|h| *h == "trial").unwrap();
    lines.filter(|l| !l.trim().is_empty()).map(|l| l.split(',').nth(t).unwrap().to_string()).collect()
}

/// BROAD's sample period in µs (2000/7 Hz).
const BROAD_PERIOD_US: f64 = 3500.0;

/// One trial, quantized: its counts per frame and what the reference filter makes of them.
struct Trial {
    name: String,
    counts: Vec<mocap_wire::RawImu>,
    /// `fuse --filter vqf` on the quantized CSV (NWU), one per frame.
    reference: Vec<[f64; 4]>,
    /// BROAD's optical truth (ENU) and its movement mask.
    truth: Vec<[f64; 4]>,
    movement: Vec<bool>,
}

fn prepare(dir: &Path, name: &str, tmp: &Path) -> Trial {
    let names = [
        "gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z", "mag_x", "mag_y", "mag_z", "opt_qw", "opt_qx", "opt_qy", "opt_qz", "movement",
    ];
    let c = read_columns(dir.join(format!("{name}.csv.gz")), &names).unwrap();
    let n = c[0].len();
    let csv_path = tmp.join(format!("{name}.v3.csv"));
    let mut csv = std::io::BufWriter::new(std::fs::File::create(&csv_path).unwrap());
    writeln!(csv, "gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z").unwrap();
    let mut counts = Vec::with_capacity(n);
    #[allow(clippy::needless_range_loop, reason = "row k across nine column vectors")]
    for k in 0..n {
        let v = |j: usize| [c[j][k], c[j + 1][k], c[j + 2][k]];
        let q = to_counts(v(0), v(3), v(6), ranges::FULL);
        assert_eq!(q.saturated(), (false, false), "{name} row {k}: ±2000 dps / ±16 g should hold BROAD");
        // The values the counts stand for, by the data sheet's scales (docs/wire.md), for the reference.
        let gyr = q.gyr.map(|x| (x as f64 / 16.4).to_radians());
        let acc = q.acc.map(|x| x as f64 / 2048.0 * 9.80665);
        let mag = q.mag.map(|x| x as f64 * 0.15);
        writeln!(csv, "{},{},{},{},{},{},{},{},{}", gyr[0], gyr[1], gyr[2], acc[0], acc[1], acc[2], mag[0], mag[1], mag[2]).unwrap();
        counts.push(q);
    }
    csv.flush().unwrap();
    drop(csv);
    let out = tmp.join(format!("{name}.fused.csv"));
    let rate = format!("{}", 2000.0f64 / 7.0);
    let o = std::process::Command::new(mocap_tests::bin("mocap-process"))
        .args(["fuse", csv_path.to_str().unwrap(), "-o", out.to_str().unwrap(), "--rate", &rate, "--filter", "vqf"])
        .output()
        .unwrap();
    assert!(o.status.success(), "fuse {name}: {}", String::from_utf8_lossy(&o.stderr));
    let reference = read_quaternions(&out).unwrap();
    assert_eq!(reference.len(), n);
    let truth = (0..n).map(|k| [c[9][k], c[10][k], c[11][k], c[12][k]]).collect();
    let movement = c[13].iter().map(|m| *m == 1.0).collect();
    Trial { name: name.to_string(), counts, reference, truth, movement }
}

/// A simulated unit carrying two trials, one per sensor (the second absent once its trial ends).
struct Unit {
    sou: String,
    /// Unit µs per true µs.
    ratio: f64,
    trials: [usize; 2],
    wire: Vec<Vec<u8>>,
}

fn unit(j: usize, trials: &[Trial]) -> Unit {
    let sou = format!("B{j}");
    // Two units on exact clocks, the others 0.5–2 % off either way.
    let ratio = [1.0, 1.02, 0.98, 1.005, 0.99, 1.0, 1.01, 0.995][j % 8];
    // micros() from a random-looking start; it wraps during some trials.
    let unit0 = (0xFFFF_FFFFu32 - (j as u32 % 3) * 100_000_000).wrapping_add(j as u32 * 7_777_777) & !3;
    let ids = [2 * j, (2 * j + 1).min(trials.len() - 1)];
    let n = ids.iter().map(|&i| trials[i].counts.len()).max().unwrap();
    let wire = (0..n)
        .map(|k| {
            let s = |i: usize| if ids[0] == ids[1] && i == 1 { None } else { trials[ids[i]].counts.get(k).copied() };
            let sensors = [s(0), s(1)];
            let mut fl = 0;
            for (i, x) in sensors.iter().enumerate() {
                if x.is_some() {
                    fl |= flags::present(i) | flags::mag_fresh(i);
                }
            }
            // The unit's micros() at the reads, in a 16 MHz AVR's 4 µs steps.
            let unit_us = ((k as f64 * BROAD_PERIOD_US * ratio) as u64 as u32) & !3;
            V3Frame { sou: sou.clone(), seq: k as u32, t_us: unit0.wrapping_add(unit_us), flags: fl, ranges: ranges::FULL, sensors }
                .to_wire()
        })
        .collect();
    Unit { sou, ratio, trials: ids, wire }
}

fn enu(q: [f64; 4]) -> [f64; 4] {
    Quat::from(q).nwu_to_enu().to_array()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::neg_cmp_op_on_partial_ord, reason = "`!(x < bound)` fails on NaN too, on purpose")]
async fn regression_issue12_broad_as_v3_frames_through_the_bridge_equals_fuse_vqf() {
    let Some(broad) = mocap_fusion::broad_dir() else {
        println!("SKIPPED BROAD through the bridge: data not found (set BROAD_DIR or provide ../shared/data/broad)");
        return;
    };
    let _one_at_a_time = crate::full_rate().await;
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let names = trials(&broad);
    assert_eq!(names.len(), 15);
    let t_prep = Instant::now();
    // Three at a time: reading, quantizing and fusing a trial is a few seconds of one core.
    let trials: Vec<Trial> = names
        .chunks(3)
        .flat_map(|c| {
            std::thread::scope(|s| {
                c.iter()
                    .map(|n| s.spawn(|| prepare(&broad, n, d)))
                    .collect::<Vec<_>>()
                    .into_iter()
                    .map(|h| h.join().unwrap())
                    .collect::<Vec<_>>()
            })
        })
        .collect();
    let units: Vec<Unit> = (0..trials.len().div_ceil(2)).map(|j| unit(j, &trials)).collect();
    println!("quantized and fused 15 trials in {:.1} s", t_prep.elapsed().as_secs_f64());

    let (session, loc) = loopback_session().await;
    let rig = "broad";
    let got: Arc<Mutex<Vec<SouSample>>> = mocap_tests::collect::<SouSample>(&session, &keys::sou_all(rig)).await;
    let ptys: Vec<_> = units.iter().map(|u| test_pty(&d.join(format!("ttyV{}", u.sou)))).collect();
    // Raw-mode ports at their real rate (a pty ignores it).
    let glob = format!("{}/ttyV*@500000", d.display());
    let _bridge = Proc::start(
        "sou-bridge",
        &["--rig", rig, "--port", &glob, "--rescan", "0.2", "--connect", &loc, "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting"],
        d,
    );
    let status_key = keys::bridge_status(rig);
    eventually(Duration::from_secs(30), || async {
        let st = query_json(&session, &status_key, None).await?;
        let open = st["ports"].as_array()?.iter().filter(|p| p["state"] == "open").count();
        (open == units.len()).then_some(())
    })
    .await
    .expect("the bridge never opened every port");

    // The feeder: unit j's frame k at start + j × 0.4 ms + k × 3.5 ms, one thread for all.
    let frames: Vec<Vec<Vec<u8>>> = units.iter().map(|u| u.wire.clone()).collect();
    let mut masters: Vec<std::fs::File> = ptys.into_iter().map(|p| p.master).collect();
    let feeder = std::thread::spawn(move || {
        let start = Instant::now() + Duration::from_millis(200);
        let mut next = vec![0usize; frames.len()];
        let mut late = Vec::new();
        loop {
            let mut due_min: Option<Instant> = None;
            for (i, f) in frames.iter().enumerate() {
                while next[i] < f.len() {
                    let due =
                        start + Duration::from_micros(i as u64 * 400) + Duration::from_secs_f64(next[i] as f64 * BROAD_PERIOD_US * 1e-6);
                    let now = Instant::now();
                    if due > now {
                        due_min = Some(due_min.map_or(due, |m: Instant| m.min(due)));
                        break;
                    }
                    late.push((now - due).as_secs_f64() * 1e3);
                    masters[i].write_all(&f[next[i]]).unwrap();
                    next[i] += 1;
                }
            }
            match due_min {
                Some(due) => std::thread::sleep(due.saturating_duration_since(Instant::now())),
                None => break,
            }
        }
        late.sort_by(|a, b| a.total_cmp(b));
        (masters, late, start)
    });
    let (masters, late, start) = tokio::task::spawn_blocking(move || feeder.join().unwrap()).await.unwrap();
    let fed_s = start.elapsed().as_secs_f64();
    let total: usize = units.iter().map(|u| u.wire.len()).sum();
    eventually(Duration::from_secs(20), || async { (got.lock().unwrap().len() >= total).then_some(()) }).await;
    let st = query_json(&session, &status_key, None).await.expect("bridge status");
    drop(masters);
    let live = got.lock().unwrap().clone();
    println!(
        "fed {total} frames of {} units in {fed_s:.1} s (the feeder was late by p50 {:.2} ms, p99 {:.1} ms, max {:.0} ms); {} samples received live; bridge publish_overflow {}",
        units.len(),
        late[late.len() / 2],
        late[late.len() * 99 / 100],
        late.last().unwrap(),
        live.len(),
        st["publish_overflow"]
    );

    println!();
    println!("| trial | unit clock | bridge's rate (true) | frames live / from history | bridge vs `fuse --filter vqf`: mean | max | RMSE vs optical truth: bridge | fuse |");
    println!("|---|---|---|---|---|---|---|---|");
    let mut failures = Vec::new();
    let (mut sum_mean, mut sum_b, mut sum_f) = (0.0, 0.0, 0.0);
    let epoch = st["epoch"].as_u64().unwrap();
    for u in &units {
        // Every frame by the unit's counter: live, then the gaps from the bridge's history.
        let n = u.wire.len();
        let mut by_frame: Vec<Option<SouSample>> = vec![None; n];
        for s in live.iter().filter(|s| s.sou == u.sou) {
            let k = s.device.expect("a raw-mode sample carries the unit's stamp").seq as usize;
            assert_eq!(s.seq as usize, k, "{}: every frame is accepted, so the bridge's seq is the unit's", u.sou);
            by_frame[k] = Some(s.clone());
        }
        let n_live = by_frame.iter().filter(|x| x.is_some()).count();
        let mut k = 0;
        while k < n {
            if by_frame[k].is_some() {
                k += 1;
                continue;
            }
            let mut e = k;
            while e + 1 < n && by_frame[e + 1].is_none() {
                e += 1;
            }
            for s in history::<SouSample>(&session, &keys::bridge_history(rig, &u.sou), epoch, k as u64, e as u64).await {
                let i = s.seq as usize;
                by_frame[i] = Some(s);
            }
            k = e + 1;
        }
        let n_hist = by_frame.iter().filter(|x| x.is_some()).count() - n_live;
        let sou_st = st["sous"].as_array().and_then(|a| a.iter().find(|s| s["sou"] == u.sou.as_str())).cloned().unwrap_or_default();
        let rate = sou_st["clock"]["rate"].as_f64().unwrap_or(f64::NAN);
        if !((rate * u.ratio - 1.0).abs() < 2e-5) {
            failures.push(format!("{}: the bridge's clock rate {rate} is not 1/{} within 2e-5", u.sou, u.ratio));
        }
        for (slot, &ti) in u.trials.iter().enumerate() {
            if slot == 1 && u.trials[0] == ti {
                continue;
            }
            let t = &trials[ti];
            let fused: Vec<Option<[f64; 4]>> =
                (0..t.counts.len()).map(|k| by_frame[k].as_ref().and_then(|s| s.nodes[slot].as_ref()?.wxyz())).collect();
            let published = fused.iter().filter(|q| q.is_some()).count();
            let diffs: Vec<f64> = fused
                .iter()
                .zip(&t.reference)
                .filter_map(|(b, r)| b.map(|b| Quat::from(b).angle_to(Quat::from(*r)).to_degrees()))
                .collect();
            let mean = diffs.iter().sum::<f64>() / diffs.len().max(1) as f64;
            let max = diffs.iter().copied().fold(0.0, f64::max);
            // A frame without an orientation takes the reference's value, so it never helps.
            let bridge_enu: Vec<[f64; 4]> = fused.iter().zip(&t.reference).map(|(b, r)| enu(b.unwrap_or(*r))).collect();
            let ref_enu: Vec<[f64; 4]> = t.reference.iter().map(|r| enu(*r)).collect();
            let e_b = rmse_deg(&bridge_enu, &t.truth, Some(&t.movement)).total_deg;
            let e_f = rmse_deg(&ref_enu, &t.truth, Some(&t.movement)).total_deg;
            println!(
                "| {} | {} {:+.1} % | {:.6} ({:.6}) | {n_live} / {n_hist} | {mean:.4}° | {max:.3}° | {e_b:.4}° | {e_f:.4}° |",
                t.name,
                u.sou,
                (u.ratio - 1.0) * 100.0,
                rate,
                1.0 / u.ratio
            );
            if published != t.counts.len() {
                failures.push(format!("{}: {published} of {} frames published with an orientation", t.name, t.counts.len()));
            }
            if !(mean <= 0.02) {
                failures.push(format!("{}: the bridge is {mean:.4}° (mean) from fuse --filter vqf", t.name));
            }
            sum_mean += mean;
            sum_b += e_b;
            sum_f += e_f;
        }
    }
    let n = trials.len() as f64;
    println!("| **mean** | | | | **{:.4}°** | | **{:.4}°** | **{:.4}°** |", sum_mean / n, sum_b / n, sum_f / n);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Per-joint errors of a processed CSV (`mocap-process run`'s output) against the simulator's
/// motion: the full rotation error and the difference of the rotation angles (as `stream.rs` checks).
struct JointErrors {
    rotation: Vec<f64>,
    magnitude: Vec<f64>,
    per_node: std::collections::BTreeMap<String, (f64, usize)>,
    /// Every rotation error of each joint (for its p95).
    per_node_values: std::collections::BTreeMap<String, Vec<f64>>,
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

fn p95(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    s.get(s.len() * 95 / 100).copied().unwrap_or(f64::NAN)
}

/// The earliest time stamp (ms) of a complete line of a session's raw.csv: `run`'s time 0.
fn first_clean_ms(raw_csv: &Path) -> f64 {
    std::fs::read_to_string(raw_csv)
        .unwrap()
        .lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let ok = f.len() == 8 && f[2..].iter().all(|x| x.parse::<f64>().is_ok_and(f64::is_finite));
            ok.then(|| f[0].parse::<f64>().ok()).flatten()
        })
        .fold(f64::INFINITY, f64::min)
}

fn joint_errors(out_csv: &Path, t0_ms: f64, start_us: u64, from_s: f64, to_s: f64) -> JointErrors {
    use mocap_body::rotation::from_wxyz;
    let body = mocap_body::Body::table1();
    let motion = sou_bridge::sim::motion::Motion::new(body.clone());
    let text = std::fs::read_to_string(out_csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n).unwrap_or_else(|| panic!("no column {n} in {header:?}"));
    let (ct, cn, cp, cq) = (col("t_ms"), col("node"), col("parent"), col("qw"));
    let mut e =
        JointErrors { rotation: Vec::new(), magnitude: Vec::new(), per_node: Default::default(), per_node_values: Default::default() };
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        if f[cp].is_empty() {
            continue; // the anchor: a world rotation, not a joint
        }
        let t = (f[ct].parse::<f64>().unwrap() + t0_ms) / 1000.0 - start_us as f64 / 1e6;
        if t < from_s || t > to_s {
            continue;
        }
        let q: Vec<f64> = f[cq..cq + 4].iter().map(|x| x.parse().unwrap()).collect();
        let got = from_wxyz([q[0], q[1], q[2], q[3]]).unwrap();
        let i = body.index_of(f[cn]).unwrap();
        let want = motion.joint(&body.nodes()[i].segment, t);
        let r = got.angle_to(&want).to_degrees();
        e.rotation.push(r);
        e.magnitude.push((got.angle() - want.angle()).abs().to_degrees());
        let n = e.per_node.entry(f[cn].to_string()).or_insert((0.0, 0));
        n.0 += r;
        n.1 += 1;
        e.per_node_values.entry(f[cn].to_string()).or_default().push(r);
    }
    e
}

/// sou-sim (6 units of `format`) → sou-bridge → mocap-record → `mocap-process run --tpose`; the
/// joint errors against the simulator's motion, and the sim's report.
async fn chain(format: &str, seconds: u32, d: &Path, session: &zenoh::Session, loc: &str) -> (JointErrors, serde_json::Value) {
    let (take, report) = record(format, format, seconds, &[], d, session, loc).await;
    let start_us = report[0]["start_us"].as_u64().unwrap();
    (run_errors(&take, format, start_us, 6.0, seconds as f64 - 0.5, d), report)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn regression_issue12_joint_angles_from_v3_units_and_from_v1_madgwick_units() {
    let _one_at_a_time = crate::full_rate().await;
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (session, loc) = loopback_session().await;
    let seconds = 25;
    let (v3, rep3) = chain("v3", seconds, d, &session, &loc).await;
    let (v1, _) = chain("v1", seconds, d, &session, &loc).await;
    println!("joint error against the simulator's truth, `mocap-process run --tpose 1:2.5 --rate 60` (default smoothing quat-gaussian σ=1), motion t = 6–{} s:", seconds as f64 - 0.5);
    println!("| units | joint samples | rotation error mean | p95 | angle-magnitude error mean | p95 |");
    println!("|---|---|---|---|---|---|");
    for (name, e) in [("v3 raw, VQF on the bridge (200 Hz)", &v3), ("v1, Madgwick on the unit (26 Hz)", &v1)] {
        println!(
            "| {name} | {} | {:.2}° | {:.2}° | {:.2}° | {:.2}° |",
            e.rotation.len(),
            mean(&e.rotation),
            p95(&e.rotation),
            mean(&e.magnitude),
            p95(&e.magnitude)
        );
    }
    println!("per joint, rotation error mean (v3 / v1):");
    for (node, (s, n)) in &v3.per_node {
        let (s1, n1) = v1.per_node.get(node).copied().unwrap_or((f64::NAN, 1));
        println!("  {node}: {:.2}° / {:.2}°", s / *n as f64, s1 / n1 as f64);
    }
    let ratios: Vec<f64> = rep3.as_array().unwrap().iter().filter_map(|u| u["clock_ratio"].as_f64()).collect();
    println!("v3 units' clocks (unit µs per true µs): {ratios:?}");
    assert!(ratios.len() == 6 && ratios.iter().all(|r| (r - 1.0).abs() >= 0.005 - 1e-12 && (r - 1.0).abs() <= 0.02 + 1e-12), "{ratios:?}");
    for (name, e) in [("v3", &v3), ("v1", &v1)] {
        // Both chains cover every joint over the whole window (60 Hz × 18.5 s × 11 joints).
        assert!(e.rotation.len() > 11 * 60 * 17, "{name}: {} joint samples", e.rotation.len());
    }
    assert!(mean(&v3.rotation) < 1.0, "v3 units: joint rotation error {:.2}°", mean(&v3.rotation));
    assert!(mean(&v1.rotation) < 2.5, "v1 units: joint rotation error {:.2}°", mean(&v1.rotation));
    assert!(mean(&v3.rotation) < mean(&v1.rotation), "VQF on v3 units is not better than Madgwick on v1 units");
}

/// sou-sim (6 units of `format`, `extra` arguments) → sou-bridge → mocap-record on rig `acc<tag>`:
/// the recorded session directory and the sim's report.
async fn record(
    format: &str,
    tag: &str,
    seconds: u32,
    extra: &[&str],
    d: &Path,
    session: &zenoh::Session,
    loc: &str,
) -> (std::path::PathBuf, serde_json::Value) {
    let rig = format!("acc{tag}");
    let z = ["--connect", loc, "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting"];
    let dir = d.join(format!("sim-{tag}"));
    std::fs::create_dir_all(&dir).unwrap();
    let glob = format!("{}/ttySOU*{}", dir.display(), if format == "v3" { "@500000" } else { "" });
    let mut a = vec!["--rig", rig.as_str(), "--port", &glob, "--rescan", "0.2"];
    a.extend_from_slice(&z);
    let _bridge = Proc::start("sou-bridge", &a, d);
    let out = d.join(format!("sessions-{tag}"));
    let mut a = vec!["run", "--out", out.to_str().unwrap(), "--rig", &rig, "--recorder", "rec", "--name", "take"];
    a.extend_from_slice(&z);
    let _rec = Proc::start("mocap-record", &a, d);
    let status = keys::recorder_status(&rig, "rec");
    eventually(Duration::from_secs(30), || query_json(session, &status, None)).await.expect("recorder status");
    let secs = seconds.to_string();
    let mut args = vec!["--count", "6", "--format", format, "--dir", dir.to_str().unwrap(), "--duration", &secs, "--boot", "0.1"];
    args.extend_from_slice(extra);
    let mut sim = Proc::start("sou-sim", &args, d);
    let (ok, report) = sim.wait_output(Duration::from_secs(seconds as u64 + 30));
    assert!(ok, "sou-sim {tag}: {}", sim.stderr_text());
    let report: serde_json::Value = serde_json::from_str(report.trim()).unwrap();
    tokio::time::sleep(Duration::from_millis(1000)).await;
    // Stopping writes the session out: give it longer than query_json's 2 s.
    let replies = session.get(keys::recorder_control(&rig, "rec")).payload("stop").timeout(Duration::from_secs(60)).await.unwrap();
    let reply = replies.recv_async().await.expect("a reply to stop");
    let r: serde_json::Value = serde_json::from_slice(&reply.result().expect("stop succeeded").payload().to_bytes()).unwrap();
    assert_eq!(r["ok"], true, "{r}");
    (out.join("take"), report)
}

/// `mocap-process fuse SESSION -o OUT ARGS` (a new session directory).
fn fuse_to(take: &Path, out: &Path, args: &[&str], d: &Path) {
    let mut a = vec!["fuse", take.to_str().unwrap(), "-o", out.to_str().unwrap()];
    a.extend_from_slice(args);
    let mut p = Proc::start("mocap-process", &a, d);
    let (ok, _) = p.wait_output(Duration::from_secs(300));
    assert!(ok, "mocap-process fuse {args:?}: {}", p.stderr_text());
    println!("fuse {args:?}:\n{}", p.stderr_text());
}

/// `mocap-process run --tpose 1:2.5 --rate 60` on a session; its joint errors from `from_s`. The
/// simulator holds the T-pose for motion time 0–3 s; the session's time 0 is its first sample
/// (≈ 0.1 s after the sim's start).
fn run_errors(take: &Path, name: &str, start_us: u64, from_s: f64, to_s: f64, d: &Path) -> JointErrors {
    let processed = d.join(format!("{name}.csv"));
    let mut p = Proc::start(
        "mocap-process",
        &["run", take.to_str().unwrap(), "-o", processed.to_str().unwrap(), "--tpose", "1:2.5", "--rate", "60"],
        d,
    );
    let (ok, _) = p.wait_output(Duration::from_secs(300));
    assert!(ok, "mocap-process run ({name}): {}", p.stderr_text());
    let t0 = first_clean_ms(&take.join("raw.csv"));
    joint_errors(&processed, t0, start_us, from_s, to_s)
}

fn node_mean(e: &JointErrors, node: &str) -> f64 {
    e.per_node_values.get(node).map(|v| mean(v)).unwrap_or(f64::NAN)
}

fn node_p95(e: &JointErrors, node: &str) -> f64 {
    e.per_node_values.get(node).map(|v| p95(v)).unwrap_or(f64::NAN)
}

/// Issue 23, accuracy (b) and (c): a 27 µT magnet on the right forearm's sensor (N1_1) and a 23 µT
/// one on the right shin's (N3_1) from t = 10 s, through the whole chain: as recorded (the bridge's
/// VQF 9D), `fuse --filter vqf --heading constraints`, and `--heading constraints-only`; and the
/// same chain without magnets through `--heading mag` and `--heading constraints`. Joint errors
/// against the simulator's truth from t = 12 s.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::neg_cmp_op_on_partial_ord, reason = "`!(x <= bound)` fails on NaN too, on purpose")]
async fn regression_issue23_magnets_on_forearm_and_shin_heading_from_the_joints() {
    let _one_at_a_time = crate::full_rate().await;
    let tmp = tempfile::tempdir().unwrap();
    // MOCAP_KEEP_TMP=1 keeps the sessions for a look (the path is printed).
    let kept = std::env::var_os("MOCAP_KEEP_TMP").is_some().then(|| tmp.path().to_path_buf());
    let d = tmp.path();
    if let Some(k) = &kept {
        println!("keeping {}", k.display());
    }
    let (session, loc) = loopback_session().await;
    let seconds = 40;
    let (from_s, to_s) = (12.0, seconds as f64 - 0.5);
    let magnets = ["--magnet", "N1_1:10:40:27,0,0", "--magnet", "N3_1:10:40:0,23,0"];
    let (take_m, rep_m) = record("v3", "mag", seconds, &magnets, d, &session, &loc).await;
    let (take_n, rep_n) = record("v3", "nomag", seconds, &[], d, &session, &loc).await;
    let start_m = rep_m[0]["start_us"].as_u64().unwrap();
    let start_n = rep_n[0]["start_us"].as_u64().unwrap();
    let tp = ["--filter", "vqf", "--tpose", "1:2.5"];
    let fused = |take: &Path, name: &str, heading: &str| {
        let out = d.join(name);
        let mut a = tp.to_vec();
        a.extend_from_slice(&["--heading", heading]);
        fuse_to(take, &out, &a, d);
        out
    };
    let m_rec = run_errors(&take_m, "m-recorded", start_m, from_s, to_s, d);
    let m_con = run_errors(&fused(&take_m, "m-con", "constraints"), "m-con", start_m, from_s, to_s, d);
    let m_only = run_errors(&fused(&take_m, "m-only", "constraints-only"), "m-only", start_m, from_s, to_s, d);
    let n_rec = run_errors(&take_n, "n-recorded", start_n, from_s, to_s, d);
    let n_mag = run_errors(&fused(&take_n, "n-mag", "mag"), "n-mag", start_n, from_s, to_s, d);
    let n_con = run_errors(&fused(&take_n, "n-con", "constraints"), "n-con", start_n, from_s, to_s, d);
    let n_only = run_errors(&fused(&take_n, "n-only", "constraints-only"), "n-only", start_n, from_s, to_s, d);
    // The fused session records how its heading was made.
    let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.join("m-con/session.json")).unwrap()).unwrap();
    let joints = meta["fused"]["heading"]["joints"].as_array().unwrap();
    let corrected: Vec<&str> = joints.iter().filter(|j| j["corrected"] == true).filter_map(|j| j["node"].as_str()).collect();
    println!("fused.heading of --heading constraints: {}", serde_json::to_string_pretty(&meta["fused"]["heading"]).unwrap());

    let rows: [(&str, &JointErrors); 7] = [
        ("magnets, as recorded (bridge VQF 9D)", &m_rec),
        ("magnets, fuse --heading constraints", &m_con),
        ("magnets, fuse --heading constraints-only", &m_only),
        ("no magnet, as recorded (bridge VQF 9D)", &n_rec),
        ("no magnet, fuse --heading mag", &n_mag),
        ("no magnet, fuse --heading constraints", &n_con),
        ("no magnet, fuse --heading constraints-only", &n_only),
    ];
    println!("joint rotation error against the simulator's truth, t = {from_s}–{to_s} s, `run --tpose 1:2.5 --rate 60` (fuse --filter vqf --tpose 1:2.5):");
    println!("| chain | all joints mean | p95 | right elbow N1_1 mean | p95 | right knee N3_1 mean | p95 |");
    println!("|---|---|---|---|---|---|---|");
    for (name, e) in rows {
        println!(
            "| {name} | {:.2}° | {:.2}° | {:.2}° | {:.2}° | {:.2}° | {:.2}° |",
            mean(&e.rotation),
            p95(&e.rotation),
            node_mean(e, "N1_1"),
            node_p95(e, "N1_1"),
            node_mean(e, "N3_1"),
            node_p95(e, "N3_1")
        );
    }
    let nodes: Vec<&String> = n_mag.per_node_values.keys().collect();
    println!("per joint, mean (p95):");
    println!("| joint | {} |", rows.iter().map(|r| r.0).collect::<Vec<_>>().join(" | "));
    println!("|---|{}", "---|".repeat(rows.len()));
    for n in &nodes {
        let cells: Vec<String> = rows.iter().map(|(_, e)| format!("{:.2}° ({:.2}°)", node_mean(e, n), node_p95(e, n))).collect();
        println!("| {n} | {} |", cells.join(" | "));
    }

    let mut failures = Vec::new();
    for (name, e) in rows {
        if e.rotation.len() <= 11 * 60 * 25 {
            failures.push(format!("{name}: only {} joint samples", e.rotation.len()));
        }
    }
    // The simulator's elbow is a 2-DoF joint, Rz(45° ± 40°)·Ry(±15°) (flexion about the vertical,
    // then about the forearm's length): human12's elbows are hinge2 joints and corrected with the
    // 2-DoF constraint (residual 0.1–0.2°), the knees (true hinges) with the hinge one (0.2–0.3°).
    if corrected != ["N1_1", "N2_1", "N3_1", "N4_1"] {
        failures.push(format!("--heading constraints corrected {corrected:?}, not the two elbows and the two knees"));
    }
    // (b), the issue's targets, all held (measured over this 40 s run: mean 0.40° vs 0.46° without
    // magnets, right elbow 0.41°, right knee 0.19°).
    let (mm, nm) = (mean(&m_con.rotation), mean(&n_mag.rotation));
    println!("magnets + constraints: mean {mm:.2}° vs no magnet {nm:.2}° (issue target: + 0.3°)");
    if !(mm <= nm + 0.3) {
        failures.push(format!("magnets, constraints: mean joint error {mm:.2}° > no magnet {nm:.2}° + 0.3°"));
    }
    for node in ["N1_1", "N3_1"] {
        let v = node_mean(&m_con, node);
        if !(v <= 2.0) {
            failures.push(format!("magnets, constraints: {node} mean error {v:.2}° > 2.0°"));
        }
    }
    // And with no magnetometer anywhere (`constraints-only`, 6D headings aligned in the T-pose):
    // the right elbow within 2.0° (0.47° measured; 6D drift grows with time) and the mean within
    // 0.6° of the no-magnet chain (0.69° measured).
    let v = node_mean(&m_only, "N1_1");
    if !(v <= 2.0) {
        failures.push(format!("magnets, constraints-only: N1_1 mean error {v:.2}° > 2.0°"));
    }
    let mo = mean(&m_only.rotation);
    if !(mo <= nm + 0.6) {
        failures.push(format!("magnets, constraints-only: mean joint error {mo:.2}° > no magnet {nm:.2}° + 0.6°"));
    }
    // (c) no magnet: constraints no joint worse than mag by more than 0.1°.
    for n in &nodes {
        let (c, m) = (node_mean(&n_con, n), node_mean(&n_mag, n));
        if !(c <= m + 0.1) {
            failures.push(format!("no magnet: {n} with constraints {c:.2}° > mag {m:.2}° + 0.1°"));
        }
    }
    if kept.is_some() {
        std::mem::forget(tmp);
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
