//! `sou-sim --format v3` through the real bridge: raw-mode units with drifting clocks and every
//! fault (garbage between frames, torn frames, unplug) — what is published is exactly the frames
//! the simulator sent whole, each fused close to its true orientation at its true time, and every
//! fault is counted, never published.

use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

use mocap_body::rotation::from_wxyz;
use mocap_tests::{client_config, collect, eventually, history, loopback_session, query_json, Proc};
use mocap_wire::{keys, Orientation, RawSample, SouSample};
use sou_bridge::sim::v3::parse_truth_line;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn v3_units_with_faults_through_the_bridge() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (session, loc) = loopback_session().await;
    let rig = "simv3";
    let sou_got = collect::<SouSample>(&session, &keys::sou_all(rig)).await;
    let raw_got = collect::<RawSample>(&session, &keys::raw_all(rig)).await;
    let glob = format!("{}/ttySOU*@500000", d.display());
    let bridge_ep = format!("tcp/127.0.0.1:{}", mocap_tests::unused_port());
    let _bridge = Proc::start(
        "sou-bridge",
        &["--rig", rig, "--port", &glob, "--rescan", "0.2", "--connect", &loc, "--listen", &bridge_ep, "--no-multicast-scouting"],
        d,
    );
    let st_key = keys::bridge_status(rig);
    eventually(Duration::from_secs(30), || query_json(&session, &st_key, None)).await.expect("bridge status");
    let truth = d.join("truth.txt");
    let mut sim = Proc::start(
        "sou-sim",
        &[
            "--count",
            "2",
            "--format",
            "v3",
            "--dir",
            d.to_str().unwrap(),
            "--duration",
            "16",
            "--boot",
            "0.1",
            "--faults",
            "all",
            "--unplug-every",
            "5",
            "--unplug-for",
            "1",
            "--truth",
            truth.to_str().unwrap(),
            "--seed",
            "3",
        ],
        d,
    );
    let (ok, report) = sim.wait_output(Duration::from_secs(60));
    assert!(ok, "{}", sim.stderr_text());
    let report: serde_json::Value = serde_json::from_str(report.trim()).unwrap();
    tokio::time::sleep(Duration::from_millis(800)).await;
    let st = query_json(&session, &st_key, None).await.unwrap();

    // The truth: every frame sent whole, by (SOU, unit seq, unit t_us) — seq restarts after a replug.
    let text = std::fs::read_to_string(&truth).unwrap();
    let frames: Vec<_> = text.lines().filter_map(parse_truth_line).collect();
    let mut by_key = BTreeMap::new();
    for f in &frames {
        by_key.insert((f.sou.clone(), f.seq, f.t_us), f.clone());
    }
    // One raw sample per fused sample, with the same seq. Zenoh's `CongestionControl::Drop` may
    // shed a put while this machine starves the link's writer (then the first of a frame's two
    // puts); a recorder takes such samples from the bridge's history, and so does this test. The
    // bridge's record must pair up exactly, and the network may have lost only a few.
    // The fill asks over a link of its own, as a recorder that reconnects would: in one loaded
    // fresh-clone rehearsal the live link delivered no raw sample of either unit's last 85 ms
    // (the fused ones came) and the history query on that same link got no answer.
    let filler = zenoh::open(client_config(&bridge_ep)).await.expect("a client session to the bridge");
    let mut sous = sou_got.lock().unwrap().clone();
    let mut raws = raw_got.lock().unwrap().clone();
    let live = sous.len() + raws.len();
    let epochs: BTreeSet<u64> = sous.iter().map(|s| s.epoch).chain(raws.iter().map(|r| r.epoch)).collect();
    assert_eq!(epochs.len(), 1, "one bridge run, one epoch: {epochs:?}");
    let epoch = *epochs.first().unwrap();
    let ids: BTreeSet<String> = sous.iter().map(|s| s.sou.clone()).chain(raws.iter().map(|r| r.sou.clone())).collect();
    for sou in &ids {
        let have_sou: BTreeSet<u64> = sous.iter().filter(|s| &s.sou == sou).map(|s| s.seq).collect();
        let have_raw: BTreeSet<u64> = raws.iter().filter(|r| &r.sou == sou).map(|r| r.seq).collect();
        let want_raw: BTreeSet<u64> = have_sou.difference(&have_raw).copied().collect();
        let want_sou: BTreeSet<u64> = have_raw.difference(&have_sou).copied().collect();
        if let (Some(&a), Some(&b)) = (want_raw.first(), want_raw.last()) {
            let got = history::<RawSample>(&filler, &keys::bridge_raw_history(rig, sou), epoch, a, b).await;
            raws.extend(got.into_iter().filter(|r| want_raw.contains(&r.seq)));
        }
        if let (Some(&a), Some(&b)) = (want_sou.first(), want_sou.last()) {
            let got = history::<SouSample>(&filler, &keys::bridge_history(rig, sou), epoch, a, b).await;
            sous.extend(got.into_iter().filter(|s| want_sou.contains(&s.seq)));
        }
    }
    let recovered = sous.len() + raws.len() - live;
    let sou_seqs: BTreeSet<(String, u64)> = sous.iter().map(|s| (s.sou.clone(), s.seq)).collect();
    let raw_seqs: BTreeSet<(String, u64)> = raws.iter().map(|r| (r.sou.clone(), r.seq)).collect();
    assert_eq!(sou_seqs.len(), sous.len(), "a fused sample published twice");
    assert_eq!(raw_seqs.len(), raws.len(), "a raw sample published twice");
    assert_eq!(sou_seqs, raw_seqs, "one raw sample per fused sample, same seq ({recovered} taken from the bridge's history)");
    assert!(recovered * 20 <= live, "{recovered} of {live} samples only in the bridge's history: published samples went missing");
    if recovered > 0 {
        println!("{recovered} samples the live link did not deliver taken from the bridge's history (over a second link)");
    }
    let mut matched = 0;
    let (mut errs, mut dts) = (Vec::new(), Vec::new());
    for s in &sous {
        let dev = s.device.expect("device stamp");
        let key = (s.sou.clone(), dev.seq, (dev.t_us & 0xFFFF_FFFF) as u32);
        let f = by_key.get(&key).unwrap_or_else(|| panic!("published a frame the simulator never sent whole: {key:?}"));
        matched += 1;
        // The unit's clock is estimated after its first second (a replug starts again).
        if f.seq >= 400 {
            dts.push(s.t_us as f64 - f.unix_us as f64);
        }
        let t_motion = (f.unix_us - report[0]["start_us"].as_u64().unwrap()) as f64 / 1e6;
        for k in 0..2 {
            if let (Some(Orientation::Quat { w, x, y, z }), Some(q)) = (s.nodes[k], f.q[k]) {
                if t_motion > 3.0 {
                    errs.push(from_wxyz([w, x, y, z]).unwrap().angle_to(&from_wxyz(q).unwrap()).to_degrees());
                }
            }
        }
    }
    // At most a few frames per unplug lost in the vanishing pty's buffer.
    let unplugs: u64 = report.as_array().unwrap().iter().map(|u| u["unplugs"].as_u64().unwrap()).sum();
    let garbage: u64 = report.as_array().unwrap().iter().map(|u| u["garbage_bursts"].as_u64().unwrap()).sum();
    let torn: u64 = report.as_array().unwrap().iter().map(|u| u["torn"].as_u64().unwrap()).sum();
    println!("{} frames sent whole, {matched} published; {unplugs} unplugs, {garbage} garbage bursts, {torn} torn frames", frames.len());
    assert!(unplugs >= 2 && garbage >= 1 && torn >= 2, "{report}");
    assert!(matched + 10 * unplugs as usize >= frames.len(), "{matched} of {} frames published", frames.len());
    errs.sort_by(|a, b| a.total_cmp(b));
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    dts.sort_by(|a, b| a.total_cmp(b));
    let med_dt = dts[dts.len() / 2];
    println!("fused vs true orientation (sensor → NWU, after 3 s): mean {mean:.2}°, p95 {:.2}°; published t_us − true time of validity (a unit's second second on): median {med_dt:.0} µs, p99 {:.0} µs", errs[errs.len() * 95 / 100], dts[dts.len() * 99 / 100]);
    assert!(mean < 3.0, "fused orientation {mean:.2}° from the truth");
    // A time of validity is never after the arrival; the envelope sits at the smallest delay (here
    // a pty's ~0.2 ms), so the published times line up with the truth well under a millisecond.
    assert!(med_dt.abs() < 1_000.0, "the bridge's times of validity are off the truth: median {med_dt} µs");
    // Every fault counted by reason on the ports; the clock of each unit found.
    let rejected: u64 = st["ports"].as_array().unwrap().iter().map(|p| p["rejected_total"].as_u64().unwrap_or(0)).sum();
    assert!(rejected >= torn, "{torn} torn frames but {rejected} rejections: {st}");
    for u in report.as_array().unwrap() {
        let ratio = u["clock_ratio"].as_f64().unwrap();
        let s = st["sous"].as_array().unwrap().iter().find(|s| s["sou"] == u["sou"]).unwrap_or_else(|| panic!("{st}"));
        let rate = s["clock"]["rate"].as_f64().unwrap();
        println!("{}: unit clock {ratio:.5}, bridge's estimate of its inverse {rate:.5}", u["sou"]);
        assert!((rate * ratio - 1.0).abs() < 5e-4, "{}: rate {rate} vs 1/{ratio}", u["sou"]);
        assert!((s["sensors"][0]["mag_hz"].as_f64().unwrap() - 100.0 * ratio).abs() < 1.0, "{s}");
        assert!((s["sensors"][0]["frame_hz"].as_f64().unwrap() - 200.0 * ratio).abs() < 2.0, "{s}");
    }
}
