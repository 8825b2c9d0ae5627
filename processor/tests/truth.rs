//! Against known truth: the synthetic rig of `mocap_process::synth`, through the real pipeline.

use mocap_body::Body;
use mocap_process::clean::{clean_bytes, CleanOptions};
use mocap_process::pipeline::{process, PipelineConfig, Processed, Quiet, RelativeMode};
use mocap_process::smooth::SmoothSpec;
use mocap_process::synth::{Synth, SynthConfig};

/// Per node: mean and 95th-percentile angle (degrees) between output and truth, over samples after
/// `from_s` seconds of synthetic time.
pub fn errors(s: &Synth, p: &Processed, t0_ms: f64, from_s: f64) -> Vec<(String, f64, f64)> {
    p.nodes
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let mut e: Vec<f64> = n
                .t_ms
                .iter()
                .zip(&n.q)
                .filter_map(|(t, q)| {
                    let ts = (t + t0_ms - s.config.start_ms) / 1000.0;
                    (ts >= from_s).then(|| q.angle_to(&s.truth(i, ts)).to_degrees())
                })
                .collect();
            e.sort_by(f64::total_cmp);
            let mean = e.iter().sum::<f64>() / e.len() as f64;
            (n.id.clone(), mean, e[(e.len() as f64 * 0.95) as usize])
        })
        .collect()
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

#[test]
#[ignore = "exploration: prints a table"]
fn explore() {
    for (name, c) in [
        ("quat none notpose", cfg(RelativeMode::Quat, None, "none")),
        ("euler none notpose", cfg(RelativeMode::Euler, None, "none")),
    ] {
        let s = Synth::new(Body::table1(), SynthConfig { mounting_deg: 0.0, heading_deg: 0.0, ..Default::default() });
        let (p, t0) = run(&s, &c);
        println!("{name}: {:?}", errors(&s, &p, t0, 0.0));
    }
    for spec in ["none", "quat-gaussian:sigma=1", "quat-gaussian:sigma=1.5", "quat-gaussian:sigma=2", "gaussian:sigma=1.5", "one-euro:mincutoff=1,beta=0.5", "fft:threshold=0.5,keep=0.3"] {
        let s = Synth::new(Body::table1(), SynthConfig::default());
        let (p, t0) = run(&s, &cfg(RelativeMode::Quat, Some((0.5, 2.5)), spec));
        let e = errors(&s, &p, t0, 0.0);
        let mean = e.iter().map(|x| x.1).sum::<f64>() / e.len() as f64;
        println!("{spec}: mean {mean:.3} {:?}", e.iter().map(|x| format!("{} {:.2}/{:.2}", x.0, x.1, x.2)).collect::<Vec<_>>());
    }
    let _ = SmoothSpec::None;
}
