//! `mocap-process stream` engine benchmark (a bench binary, not a timed test): node samples per
//! second through [`Streamer`] (time alignment + relative rotations + each live smoothing stage),
//! 6 SOUs × 2 nodes, unsynchronised, plus the latency each causal stage adds by construction.
//!
//! `cargo bench -p mocap-process --bench stream`

use std::time::Instant;

use mocap_body::rotation::{from_euler_zyx, to_sou_euler, EulerZyx};
use mocap_body::Body;
use mocap_process::stream::{LiveSmooth, StreamSettings, Streamer};
use mocap_wire::{Orientation, SouSample, WIRE_VERSION};

fn samples(n_per_sou: usize) -> Vec<SouSample> {
    let mut v = Vec::with_capacity(n_per_sou * 6);
    for k in 0..n_per_sou {
        for s in 0..6u64 {
            let t_us = 1_000_000 + k as u64 * 38_000 + s * 6_100;
            let e = |d: f64| {
                let q = from_euler_zyx(EulerZyx { yaw: d, pitch: 0.3 * d % 60.0, roll: 10.0 });
                let e = to_sou_euler(&q);
                Some(Orientation::SouEuler { yaw: e.yaw, pitch: e.pitch, roll: e.roll })
            };
            let a = (k as f64 * 1.7 + s as f64 * 13.0) % 360.0;
            v.push(SouSample {
                format: WIRE_VERSION,
                sou: format!("N{s}"),
                epoch: 1,
                seq: k as u64,
                t_us,
                device: None,
                nodes: [e(a), e(a + 20.0)],
            });
        }
    }
    v
}

fn main() {
    let input = samples(100_000); // 600 k SOU samples = 1.2 M node samples (≈ 1 h 3 min at 26 Hz)
    let node_samples = input.len() * 2;
    for (name, smooth, rate) in [
        ("none, frames at 26 Hz", LiveSmooth::None, 26.0),
        ("none, frames at 60 Hz", LiveSmooth::None, 60.0),
        ("one-euro, 60 Hz", LiveSmooth::OneEuro { mincutoff: 1.0, beta: 0.3, dcutoff: 1.0 }, 60.0),
        ("quat-gaussian σ=1, 60 Hz", LiveSmooth::QuatGaussian { sigma: 1.0 }, 60.0),
    ] {
        let mut times = Vec::new();
        let mut frames = 0;
        for _ in 0..3 {
            let settings = StreamSettings {
                rate,
                delay: mocap_process::stream::Delay::Fixed(60_000),
                tpose_leading_s: Some(2.0),
                smooth: smooth.clone(),
            };
            let mut s = Streamer::new(Body::table1(), settings, 1);
            let t0 = Instant::now();
            frames = 0;
            for x in &input {
                frames += s.push_sou(x).len();
            }
            times.push(t0.elapsed().as_secs_f64());
        }
        times.sort_by(|a, b| a.total_cmp(b));
        let t = times[1];
        let lag_frames = match smooth {
            LiveSmooth::QuatGaussian { sigma } => (4.0 * sigma + 0.5).floor(),
            _ => 0.0,
        };
        println!(
            "stream [{name}]: {:.2} M node samples/s ({frames} frames of 12 joints, median of 3: {t:.3} s); added latency: alignment delay 60 ms + smoothing {:.0} ms",
            node_samples as f64 / t / 1e6,
            lag_frames * 1000.0 / rate
        );
    }
}
