//! Benchmarks and measurements (not timed tests). `cargo bench -p mocap-process --bench run -- MODE`:
//!
//! * `run` (default): renders one hour of 6 SOUs at ~26 Hz (≈561 k lines), runs the release binary
//!   `mocap-process run FILE -o OUT` with default stages N times (each into a fresh file, synced before) and prints the median wall time,
//!   an in-process stage breakdown, and the thesis-style Python baseline (`benches/baseline.py`, run
//!   with `$MOCAP_PYTHON` or `python3`, needs pandas + scipy) timed on the same file in the same run.
//! * `smoothing`: mean error against truth of every smoothing option on the synthetic rig (how the
//!   default was chosen).
//! * `contrast`: mean error of `--relative euler` vs `quat` on compound arm motion.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use mocap_body::Body;
use mocap_process::clean::{clean_bytes, CleanOptions};
use mocap_process::pipeline::{process, PipelineConfig, Processed, Quiet, RelativeMode};
use mocap_process::synth::{Synth, SynthConfig};

/// CPU seconds (user + system) used so far by this process's waited-for children (Linux /proc, in
/// USER_HZ = 100 ticks per second); `None` elsewhere.
fn children_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // After "pid (comm) ", field 3 is f[0]; cutime and cstime are fields 16 and 17.
    let cu: f64 = f.get(13)?.parse().ok()?;
    let cs: f64 = f.get(14)?.parse().ok()?;
    Some((cu + cs) / 100.0)
}

/// A writer that only counts bytes.
struct Counting(usize);
impl std::io::Write for Counting {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0 += b.len();
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// Before each timed run (Rust and Python alike): the previous output removed and the file system
/// synced, outside the timing. Otherwise every run after the first also pays for truncating the
/// last run's 97 MB and competes with its writeback (nine runs dirty ~900 MB in seconds), which
/// measures the loop, not one `run`.
fn fresh_output(path: &Path) {
    let _ = std::fs::remove_file(path);
    let _ = Command::new("sync").status();
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn hour_file(dir: &Path) -> PathBuf {
    let path = dir.join("hour.csv");
    if !path.exists() {
        let s = Synth::new(Body::table1(), SynthConfig { seconds: 3600.0, seed: 42, ..Default::default() });
        std::fs::write(&path, s.render()).expect("write the benchmark input");
    }
    path
}

fn bench_run(runs: usize) {
    let dir = std::env::var_os("MOCAP_BENCH_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| std::env::temp_dir().join("mocap-process-bench"));
    std::fs::create_dir_all(&dir).expect("bench dir");
    let input = hour_file(&dir);
    let bytes = std::fs::metadata(&input).map(|m| m.len()).unwrap_or(0);
    let lines = std::fs::read(&input).map(|d| d.iter().filter(|&&b| b == b'\n').count()).unwrap_or(0);
    println!("input: {} ({lines} lines, {:.1} MB)", input.display(), bytes as f64 / 1e6);
    let out = dir.join("out.csv");
    let bin = env!("CARGO_BIN_EXE_mocap-process");
    let mut times = Vec::new();
    let mut cpu = Vec::new();
    for _ in 0..runs {
        fresh_output(&out);
        let c0 = children_cpu_s();
        let t = Instant::now();
        let st = Command::new(bin).arg("run").arg(&input).arg("-o").arg(&out).status().expect("run the binary");
        assert!(st.success(), "mocap-process run failed");
        times.push(t.elapsed().as_secs_f64());
        if let (Some(a), Some(b)) = (c0, children_cpu_s()) {
            cpu.push(b - a);
        }
    }
    let rust = median(times.clone());
    let rows = std::fs::read(&out).map(|d| d.iter().filter(|&&b| b == b'\n').count()).unwrap_or(0);
    println!(
        "mocap-process run (default stages, {runs} runs): wall median {rust:.3} s, min {:.3} s, max {:.3} s; CPU (user+sys) median {}; {} output rows",
        times.iter().cloned().fold(f64::INFINITY, f64::min),
        times.iter().cloned().fold(0.0, f64::max),
        if cpu.is_empty() { "n/a".to_string() } else { format!("{:.2} s", median(cpu.clone())) },
        rows.saturating_sub(1)
    );

    // Where the time goes, in process (best of 3, to see through a busy machine).
    let (mut t_read, mut t_clean, mut t_proc, mut t_fmt, mut mb) = (f64::MAX, f64::MAX, f64::MAX, f64::MAX, 0.0);
    for _ in 0..3 {
        let t = Instant::now();
        let data = std::fs::read(&input).unwrap();
        t_read = t_read.min(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let c = clean_bytes(&data, "hour.csv", &CleanOptions::default()).unwrap();
        t_clean = t_clean.min(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let p = process(&c, &Body::table1(), &PipelineConfig::default(), &mut Quiet).unwrap();
        t_proc = t_proc.min(t.elapsed().as_secs_f64());
        // Into a counting sink: the formatting alone, not the page faults of a 97 MB buffer.
        let t = Instant::now();
        let mut sink = Counting(0);
        mocap_process::output::write_csv(&p, &mut sink, &mut |_| {}).unwrap();
        t_fmt = t_fmt.min(t.elapsed().as_secs_f64());
        mb = sink.0 as f64 / 1e6;
    }
    println!("in process (best of 3; the binary streams its input in 256 KB chunks and is single-threaded): read {t_read:.3} s, clean {t_clean:.3} s, absolute+relative+smooth+unwrap {t_proc:.3} s, format CSV {t_fmt:.3} s ({mb:.0} MB)");

    // The thesis-style Python baseline on the same file, now.
    let py = std::env::var("MOCAP_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/baseline.py");
    let py_out = dir.join("out-python.csv");
    let mut ptimes = Vec::new();
    let mut pcpu = Vec::new();
    let pruns = std::env::var("MOCAP_PY_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(3usize);
    for _ in 0..pruns {
        fresh_output(&py_out);
        let c0 = children_cpu_s();
        let t = Instant::now();
        match Command::new(&py).arg(&script).arg(&input).arg(&py_out).status() {
            Ok(st) if st.success() => {
                ptimes.push(t.elapsed().as_secs_f64());
                if let (Some(a), Some(b)) = (c0, children_cpu_s()) {
                    pcpu.push(b - a);
                }
            }
            Ok(st) => {
                println!("python baseline failed ({st}); set MOCAP_PYTHON to a python with pandas and scipy");
                break;
            }
            Err(e) => {
                println!("python baseline not run: {py}: {e}");
                break;
            }
        }
    }
    if !ptimes.is_empty() {
        let p = median(ptimes.clone());
        println!(
            "python baseline (pandas+scipy: clean + relative + gaussian, {} runs): wall median {p:.3} s, CPU median {}; ratio python/rust (wall medians) = {:.1}×",
            ptimes.len(),
            if pcpu.is_empty() { "n/a".to_string() } else { format!("{:.2} s", median(pcpu.clone())) },
            p / rust
        );
    }
}

fn mean_error(s: &Synth, p: &Processed, t0_ms: f64, nodes: Option<&[&str]>) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for (i, node) in p.nodes.iter().enumerate() {
        if nodes.is_some_and(|ns| !ns.contains(&node.id.as_str())) {
            continue;
        }
        for (t, q) in node.t_ms.iter().zip(&node.q) {
            let ts = (t + t0_ms - s.config.start_ms) / 1000.0;
            sum += q.angle_to(&s.truth(i, ts)).to_degrees();
            n += 1;
        }
    }
    sum / n as f64
}

fn run_synth(s: &Synth, cfg: &PipelineConfig) -> (Processed, f64) {
    let text = s.render();
    let c = clean_bytes(text.as_bytes(), "synth", &CleanOptions::default()).unwrap();
    (process(&c, &s.body, cfg, &mut Quiet).unwrap(), c.t0_ms)
}

fn smoothing() {
    let specs = [
        "none",
        "quat-gaussian:sigma=0.5",
        "quat-gaussian:sigma=0.75",
        "quat-gaussian:sigma=1",
        "quat-gaussian:sigma=1.25",
        "quat-gaussian:sigma=1.5",
        "quat-gaussian:sigma=2",
        "gaussian:sigma=1,1,1",
        "gaussian:sigma=1.5,1.5,1.5",
        "gaussian:sigma=3,3,3",
        "fft:threshold=0.5,keep=0.3",
        "fft:threshold=0.05,keep=0.3",
        "one-euro:mincutoff=1,beta=0.5",
        "one-euro:mincutoff=3,beta=0.5",
        "one-euro:mincutoff=5,beta=0.5",
        "one-euro:mincutoff=3,beta=2",
        "one-euro:mincutoff=5,beta=2",
    ];
    let scenarios: [(&str, f64, f64); 4] = [
        ("noise 0.3°, normal speed", 0.3, 1.0),
        ("noise 1.0°, normal speed", 1.0, 1.0),
        ("noise 0.3°, slow (×0.5)", 0.3, 0.5),
        ("noise 1.0°, fast (×2)", 1.0, 2.0),
    ];
    print!("{:<32}", "mean error (°) vs truth");
    for (name, ..) in &scenarios {
        print!(" | {name:>26}");
    }
    println!(" | {:>8}", "average");
    for spec in specs {
        print!("{spec:<32}");
        let mut acc = 0.0;
        for (_, noise, speed) in &scenarios {
            let mut e = 0.0;
            for seed in 1..=3 {
                let s = Synth::new(
                    Body::table1(),
                    SynthConfig { noise_deg: *noise, speed: *speed, seed, seconds: 60.0, ..Default::default() },
                );
                let cfg =
                    PipelineConfig { tpose: Some((0.5, 2.5)), smooth: spec.parse().unwrap(), ..Default::default() };
                let (p, t0) = run_synth(&s, &cfg);
                e += mean_error(&s, &p, t0, None) / 3.0;
            }
            acc += e / scenarios.len() as f64;
            print!(" | {e:>26.3}");
        }
        println!(" | {acc:>8.3}");
    }
}

fn contrast() {
    let arms = ["N1_0", "N1_1", "N2_0", "N2_1"];
    for amp in [1.0, 1.4, 1.5, 2.0] {
        let s = Synth::new(
            Body::table1(),
            SynthConfig { mounting_deg: 0.0, heading_deg: 0.0, amplitude: amp, seed: 7, ..Default::default() },
        );
        let q = run_synth(&s, &PipelineConfig { smooth: "none".parse().unwrap(), ..Default::default() });
        let e = run_synth(
            &s,
            &PipelineConfig { relative: RelativeMode::Euler, smooth: "none".parse().unwrap(), ..Default::default() },
        );
        println!(
            "amplitude ×{amp}: arm nodes mean error: euler {:.2}°, quat {:.2}°; all nodes: euler {:.2}°, quat {:.2}°",
            mean_error(&s, &e.0, e.1, Some(&arms)),
            mean_error(&s, &q.0, q.1, Some(&arms)),
            mean_error(&s, &e.0, e.1, None),
            mean_error(&s, &q.0, q.1, None)
        );
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let runs = std::env::var("MOCAP_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(7);
    match args.first().map(String::as_str) {
        None | Some("run") => bench_run(runs),
        Some("smoothing") => smoothing(),
        Some("contrast") => contrast(),
        Some("stages") => {
            // For profilers: the in-process stages only, a few times.
            let dir = std::env::temp_dir().join("mocap-process-bench");
            std::fs::create_dir_all(&dir).expect("bench dir");
            let data = std::fs::read(hour_file(&dir)).unwrap();
            for _ in 0..3 {
                let c = clean_bytes(&data, "hour.csv", &CleanOptions::default()).unwrap();
                let p = process(&c, &Body::table1(), &PipelineConfig::default(), &mut Quiet).unwrap();
                let mut sink = Counting(0);
                mocap_process::output::write_csv(&p, &mut sink, &mut |_| {}).unwrap();
            }
        }
        Some(other) => {
            eprintln!("unknown mode {other:?}: run | smoothing | contrast");
            std::process::exit(2);
        }
    }
}
