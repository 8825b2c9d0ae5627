//! Against known truth: the synthetic rig of `mocap_process::synth` (compound joint motion, yaw
//! wrapping through 0/360, a T-pose start, mounting offsets, jittered unsynchronised ~26 Hz SOUs,
//! rotation noise, two-decimal lines) through the real pipeline.

use mocap_body::rotation::{from_euler_zyx, EulerZyx};
use mocap_body::Body;
use mocap_process::clean::{clean_bytes, CleanOptions};
use mocap_process::pipeline::{process, PipelineConfig, Processed, Quiet, RelativeMode};
use mocap_process::summary::summarize;
use mocap_process::synth::{Synth, SynthConfig};

/// Per node: (id, mean, 95th percentile) angle in degrees between output and truth.
pub fn errors(s: &Synth, p: &Processed, t0_ms: f64) -> Vec<(String, f64, f64)> {
    p.nodes
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let mut e: Vec<f64> = n
                .t_ms
                .iter()
                .zip(&n.q)
                .map(|(t, q)| q.angle_to(&s.truth(i, (t + t0_ms - s.config.start_ms) / 1000.0)).to_degrees())
                .collect();
            e.sort_by(f64::total_cmp);
            (n.id.clone(), e.iter().sum::<f64>() / e.len() as f64, e[(e.len() as f64 * 0.95) as usize])
        })
        .collect()
}

fn mean_of(e: &[(String, f64, f64)], nodes: &[&str]) -> f64 {
    let v: Vec<f64> = e.iter().filter(|x| nodes.contains(&x.0.as_str())).map(|x| x.1).collect();
    v.iter().sum::<f64>() / v.len() as f64
}

pub fn run(s: &Synth, cfg: &PipelineConfig) -> (Processed, f64) {
    let text = s.render();
    let c = clean_bytes(text.as_bytes(), "synth", &CleanOptions::default()).unwrap();
    assert!(c.dropped.is_empty(), "{}", c.report());
    (process(&c, &s.body, cfg, &mut Quiet).unwrap(), c.t0_ms)
}

fn cfg(relative: RelativeMode, tpose: Option<(f64, f64)>, smooth: &str) -> PipelineConfig {
    PipelineConfig { relative, tpose, smooth: smooth.parse().unwrap(), rate: None, keep_raw: false }
}

const ARMS: [&str; 4] = ["N1_0", "N1_1", "N2_0", "N2_1"];

#[test]
fn the_fixture_is_what_it_claims() {
    let s = Synth::new(Body::table1(), SynthConfig::default());
    let text = s.render();
    let c = clean_bytes(text.as_bytes(), "synth", &CleanOptions::default()).unwrap();
    // Unsynchronised ~26 Hz SOUs with jitter.
    let sum = summarize(&c);
    for u in &sum.sous {
        assert!((u.rate_hz() - 26.0).abs() < 0.5, "{u:?}");
        assert!(u.min_dt_ms < 33.0 && u.max_dt_ms > 43.0, "{u:?}");
    }
    let firsts: Vec<f64> = c.sous.iter().map(|s| s.t_ms[0]).collect();
    assert!(firsts.iter().any(|&t| t > 5.0), "{firsts:?}");
    // The anchor's reported yaw wraps through 0/360.
    let yaw: Vec<f64> = c.sou("N0").unwrap().angles.iter().map(|a| a[0]).collect();
    let wraps = yaw.windows(2).filter(|w| (w[1] - w[0]).abs() > 300.0).count();
    assert!(wraps >= 4, "{wraps}");
    // Mounting offsets are real: the sensors are up to 15° off their segments.
    assert!(s.mounting.iter().skip(1).any(|m| m.angle().to_degrees() > 8.0));
}

#[test]
fn quaternion_pipeline_with_tpose_recovers_every_joint() {
    // Default stages + T-pose calibration, on three seeds.
    for seed in 1..=3 {
        let s = Synth::new(Body::table1(), SynthConfig { seed, ..Default::default() });
        let (p, t0) = run(&s, &PipelineConfig { tpose: Some((0.5, 2.5)), ..Default::default() });
        for (node, mean, p95) in errors(&s, &p, t0) {
            // Measured: mean 0.4–0.7°, p95 0.8–1.3° (noise 0.3° per axis on each sensor).
            assert!(mean < 1.0 && p95 < 2.0, "seed {seed} {node}: mean {mean:.2}° p95 {p95:.2}°");
        }
    }
}

#[test]
fn without_tpose_mounting_offsets_remain() {
    let s = Synth::new(Body::table1(), SynthConfig::default());
    let (p, t0) = run(&s, &cfg(RelativeMode::Quat, None, "none"));
    let e = errors(&s, &p, t0);
    // The anchor keeps the world heading (180° here); the joints keep their sensors' mounting.
    assert!(e[0].1 > 170.0, "{e:?}");
    let joints = e.iter().skip(1).map(|x| x.1).sum::<f64>() / 11.0;
    assert!(joints > 5.0, "{e:?}");
}

#[test]
fn default_smoothing_beats_none() {
    let s = Synth::new(Body::table1(), SynthConfig { noise_deg: 1.0, seed: 5, ..Default::default() });
    let tp = Some((0.5, 2.5));
    let all: Vec<&str> = s.body.nodes().iter().map(|n| n.id.as_str()).collect();
    let (p0, t0) = run(&s, &cfg(RelativeMode::Quat, tp, "none"));
    let (p1, _) = run(&s, &PipelineConfig { tpose: tp, ..Default::default() });
    let (none, dflt) = (mean_of(&errors(&s, &p0, t0), &all), mean_of(&errors(&s, &p1, t0), &all));
    assert!(dflt < 0.75 * none, "default {dflt:.3}° vs none {none:.3}°");
}

#[test]
fn euler_subtraction_errs_on_compound_arm_motion_where_quaternions_do_not() {
    // Sensors aligned with their segments and no T-pose, so only the relative method differs.
    let s = Synth::new(Body::table1(), SynthConfig { mounting_deg: 0.0, heading_deg: 0.0, amplitude: 1.4, seed: 7, ..Default::default() });
    let (pq, t0) = run(&s, &cfg(RelativeMode::Quat, None, "none"));
    let (pe, _) = run(&s, &cfg(RelativeMode::Euler, None, "none"));
    let (eq, ee) = (mean_of(&errors(&s, &pq, t0), &ARMS), mean_of(&errors(&s, &pe, t0), &ARMS));
    eprintln!("compound arm motion: euler {ee:.2}°, quat {eq:.2}°");
    // Measured: euler ≈ 18°, quat ≈ 0.65°.
    assert!(ee > 12.0, "euler {ee:.2}°");
    assert!(eq < 1.5, "quat {eq:.2}°");
    assert!(ee > 10.0 * eq);
}

#[test]
fn euler_mode_outputs_subtracted_angles_and_their_rotation() {
    let s = Synth::new(Body::table1(), SynthConfig { seconds: 10.0, ..Default::default() });
    let (p, _) = run(&s, &cfg(RelativeMode::Euler, None, "none"));
    for n in &p.nodes {
        for (q, e) in n.q.iter().zip(&n.euler) {
            let r = from_euler_zyx(EulerZyx { yaw: e[0], pitch: e[1], roll: e[2] });
            assert!(q.angle_to(&r) < 1e-9);
        }
    }
}

#[test]
fn resampling_puts_every_node_on_one_uniform_clock() {
    let s = Synth::new(Body::table1(), SynthConfig { seed: 2, ..Default::default() });
    let (p, t0) = run(&s, &PipelineConfig { tpose: Some((0.5, 2.5)), rate: Some(60.0), ..Default::default() });
    let clock = &p.nodes[0].t_ms;
    assert!(clock.len() > 59 * 60);
    for w in clock.windows(2) {
        assert!((w[1] - w[0] - 1000.0 / 60.0).abs() < 1e-9);
    }
    for n in &p.nodes {
        assert_eq!(&n.t_ms, clock, "{}", n.id);
    }
    for (node, mean, p95) in errors(&s, &p, t0) {
        assert!(mean < 1.2 && p95 < 2.5, "{node}: mean {mean:.2}° p95 {p95:.2}°");
    }
}

#[test]
fn euler_output_is_unwrapped_and_matches_the_quaternion() {
    // A fast, large motion: the anchor's heading turns through ±180 relative to the T-pose.
    let s = Synth::new(Body::table1(), SynthConfig { amplitude: 4.0, seed: 9, seconds: 30.0, ..Default::default() });
    for mode in [RelativeMode::Quat, RelativeMode::Euler] {
        let (p, _) = run(&s, &cfg(mode, Some((0.5, 2.5)), "none"));
        let mut any_outside = false;
        for n in &p.nodes {
            for w in n.euler.windows(2) {
                for k in 0..3 {
                    assert!((w[1][k] - w[0][k]).abs() <= 180.0, "{} {:?}", n.id, w);
                }
            }
            any_outside |= n.euler.iter().any(|e| e[0].abs() > 180.0 || e[2].abs() > 180.0);
            for (q, e) in n.q.iter().zip(&n.euler) {
                let r = from_euler_zyx(EulerZyx { yaw: e[0], pitch: e[1], roll: e[2] });
                assert!(q.angle_to(&r).to_degrees() < 1e-6, "{}", n.id);
            }
        }
        assert!(any_outside, "the fixture should need unwrapping");
    }
}
