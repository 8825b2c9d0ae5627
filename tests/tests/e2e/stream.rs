//! sou-sim → sou-bridge → mocap-process stream (two chained: T-pose, then smoother) → a subscriber
//! that compares every frame with the simulator's known joint motion.

use std::time::Duration;

use mocap_body::rotation::from_wxyz;
use mocap_body::Body;
use mocap_tests::{collect, eventually, loopback_session, query_json, Proc};
use mocap_wire::{keys, PoseFrame};
use sou_bridge::sim::motion::Motion;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn chained_stream_processors_recover_the_joint_motion() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = "live1";
    let final_prefix = format!("mocap/{rig}/final");
    let frames = collect::<PoseFrame>(&session, &keys::pose_under(&final_prefix)).await;
    let z = ["--connect", loc.as_str(), "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting"];
    let glob = format!("{}/ttySOU*", d.display());
    let mut args = vec!["--rig", rig, "--port", &glob, "--rescan", "0.2"];
    args.extend_from_slice(&z);
    let _bridge = Proc::start("sou-bridge", &args, d);
    // Stage 1: raw samples → calibrated relative frames (T-pose over the first 2 s).
    let tpose_prefix = format!("mocap/{rig}/tposed");
    let mut a1 = vec!["stream", "--rig", rig, "--output", &tpose_prefix, "--name", "tpose", "--tpose-seconds", "2", "--rate", "50"];
    a1.extend_from_slice(&z);
    let _s1 = Proc::start("mocap-process", &a1, d);
    // Stage 2: chained on stage 1's frames → smoothed frames.
    let in2 = keys::pose_under(&tpose_prefix);
    let mut a2 = vec![
        "stream",
        "--rig",
        rig,
        "--input",
        &in2,
        "--output",
        &final_prefix,
        "--name",
        "smooth",
        "--smooth",
        "one-euro:mincutoff=3,beta=0.5",
        "--rate",
        "50",
        "--delay-ms",
        "0",
        "--no-joints",
    ];
    a2.extend_from_slice(&z);
    let _s2 = Proc::start("mocap-process", &a2, d);
    let ck = keys::processor_control(&tpose_prefix, "tpose");
    assert!(eventually(Duration::from_secs(20), || query_json(&session, &ck, Some("status"))).await.is_some(), "stage 1 never answered");
    let ck2 = keys::processor_control(&final_prefix, "smooth");
    assert!(eventually(Duration::from_secs(20), || query_json(&session, &ck2, Some("status"))).await.is_some(), "stage 2 never answered");
    let mut sim = Proc::start("sou-sim", &["--count", "6", "--dir", d.to_str().unwrap(), "--duration", "12", "--boot", "0.1"], d);
    let (ok, report) = sim.wait_output(Duration::from_secs(40));
    assert!(ok);
    let report: serde_json::Value = serde_json::from_str(report.trim()).unwrap();
    let start_us = report[0]["start_us"].as_u64().unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let st = query_json(&session, &ck, Some("status")).await.unwrap();
    assert_eq!(st["calibrated"], true, "{st}");
    let bad = query_json(&session, &ck, Some("tpose -3")).await.unwrap();
    assert_eq!(bad["ok"], false);

    let frames = frames.lock().unwrap().clone();
    assert!(frames.len() > 300, "{} frames", frames.len());
    assert!(frames.windows(2).all(|w| w[1].t_us - w[0].t_us == 20_000), "frames not on a 50 Hz clock");
    let body = Body::table1();
    let motion = Motion::new(body.clone());
    // Joint angles (rotation magnitudes) against the truth, once calibrated and moving (t > 5 s).
    let mut errs = Vec::new();
    for f in frames.iter().filter(|f| f.t_us > start_us + 5_000_000) {
        let t = (f.t_us - start_us) as f64 / 1e6;
        for (i, j) in f.joints.iter().enumerate().skip(1) {
            let got = from_wxyz(j.q).unwrap().angle().to_degrees();
            let want = motion.joint(&body.nodes()[i].segment, t).angle().to_degrees();
            errs.push((got - want).abs());
        }
    }
    errs.sort_by(|a, b| a.total_cmp(b));
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    let p95 = errs[errs.len() * 95 / 100];
    println!("stream vs truth: {} joint samples, mean {mean:.2}°, p95 {p95:.2}°", errs.len());
    // Noise 0.3°, 8° mountings removed by the T-pose, two-decimal angles, one-euro lag.
    assert!(mean < 2.5 && p95 < 6.0, "mean {mean:.2}°, p95 {p95:.2}°");
}
