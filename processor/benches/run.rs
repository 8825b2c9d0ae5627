//! Benchmarks and measurements (not timed tests). `cargo bench -p mocap-process --bench run -- MODE`:
//!
//! * `run` (default): renders one hour of 6 SOUs at ~26 Hz (≈561 k lines), runs the release binary
//!   `mocap-process run FILE -o OUT` with default stages N times (each into a fresh file, synced before) and prints the median wall time,
//!   an in-process stage breakdown, and the thesis-style Python baseline (`benches/baseline.py`, run
//!   with `$MOCAP_PYTHON` or `python3`, needs pandas + scipy) timed on the same file in the same run.
//! * `smoothing`: mean error against truth of every smoothing option on the synthetic rig (how the
//!   default was chosen).
//! * `contrast`: mean error of `--relative euler` vs `quat` on compound arm motion.
//! * `day`: a working day — `MOCAP_DAY_HOURS` (8) of the 6-SOU rig at `MOCAP_DAY_RATE` Hz (200,
//!   raw-mode units; stamps in Unix ms as the recorder writes them) rendered once into
//!   `$MOCAP_DAY_DIR/day-<h>h-<rate>hz/raw.csv` (a session directory; default under the temp dir;
//!   refused unless 10 GB stay free), then `summary`, `run` with default stages and `run --tpose
//!   0.5:2.5 --rate 60` on it, `MOCAP_DAY_RUNS` (1) times each: wall time, CPU time, peak RSS
//!   (wait4), output size and rows. Outputs are deleted after each run; the log is kept for the
//!   next bench (delete it yourself).
//! * `memory`: peak RSS of `run --memory whole` and `--memory bounded` on one hour at 26 Hz and at
//!   200 Hz (what the in-memory path costs per sample), and their wall times.
//! * `fuse-day`: `fuse --filter vqf-offline` (and `vqf`) on a BROAD-layout CSV of one sensor,
//!   `MOCAP_DAY_HOURS` × 200 Hz, rendered into `$MOCAP_DAY_DIR`: wall, CPU, peak RSS.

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

/// What one child process cost.
struct Cost {
    wall_s: f64,
    cpu_s: f64,
    max_rss_mb: f64,
}

/// Runs `cmd` (stdout and stderr to /dev/null unless set) and measures it with wait4: peak RSS
/// (the kernel's `ru_maxrss`), user + system CPU, wall time.
fn measure(cmd: &mut Command) -> Cost {
    measure_counting(cmd, false).0
}

/// [`measure`]; with `count`, stdout is read from a pipe and its bytes and lines counted (for
/// outputs too large for the disk).
fn measure_counting(cmd: &mut Command, count: bool) -> (Cost, u64, u64) {
    use std::io::Read;
    if count {
        cmd.stdout(std::process::Stdio::piped());
    }
    let t = Instant::now();
    #[allow(clippy::zombie_processes, reason = "reaped below by wait4, which also returns its rusage")]
    let mut child = cmd.spawn().expect("start the command");
    let reader = child.stdout.take().map(|mut out| {
        std::thread::spawn(move || {
            let mut buf = vec![0u8; 1 << 20];
            let (mut bytes, mut lines) = (0u64, 0u64);
            loop {
                match out.read(&mut buf) {
                    Ok(0) | Err(_) => return (bytes, lines),
                    Ok(k) => {
                        bytes += k as u64;
                        lines += buf[..k].iter().filter(|&&b| b == b'\n').count() as u64;
                    }
                }
            }
        })
    });
    let mut status = 0i32;
    // SAFETY: rusage is plain old data that wait4 fills in; the pid is our own child, reaped
    // here (std's Child does not wait on drop).
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::wait4(child.id() as libc::pid_t, &mut status, 0, &mut ru) };
    let wall_s = t.elapsed().as_secs_f64();
    assert!(r > 0, "wait4 failed");
    assert!(libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0, "{cmd:?} failed ({status})");
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 / 1e6;
    let (bytes, lines) = reader.map(|r| r.join().expect("the counting thread")).unwrap_or((0, 0));
    (Cost { wall_s, cpu_s: tv(ru.ru_utime) + tv(ru.ru_stime), max_rss_mb: ru.ru_maxrss as f64 / 1024.0 }, bytes, lines)
}

/// Newlines in a file, read in pieces.
fn count_lines(path: &Path) -> u64 {
    use std::io::Read;
    let mut f = std::fs::File::open(path).expect("open");
    let mut buf = vec![0u8; 1 << 20];
    let mut n = 0u64;
    loop {
        let k = f.read(&mut buf).expect("read");
        if k == 0 {
            return n;
        }
        n += buf[..k].iter().filter(|&&b| b == b'\n').count() as u64;
    }
}

/// Free bytes on the file system of `dir` (`df`), if it can tell.
fn free_bytes(dir: &Path) -> Option<u64> {
    let o = Command::new("df").arg("--output=avail").arg("-B1").arg(dir).output().ok()?;
    String::from_utf8_lossy(&o.stdout).lines().nth(1)?.trim().parse().ok()
}

fn env_f64(name: &str, default: f64) -> f64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn day_dir() -> PathBuf {
    let d = std::env::var_os("MOCAP_DAY_DIR").map(PathBuf::from).unwrap_or_else(|| std::env::temp_dir().join("mocap-process-day"));
    std::fs::create_dir_all(&d).expect("day dir");
    d
}

/// Refuses to write `bytes` more unless 10 GB stay free.
fn check_room(dir: &Path, bytes: f64) {
    if let Some(free) = free_bytes(dir) {
        let left = free as f64 - bytes;
        assert!(left > 10e9, "{}: {:.1} GB free, {:.1} GB needed and 10 GB must stay free", dir.display(), free as f64 / 1e9, bytes / 1e9);
    }
}

/// A session directory holding `hours` of the 6-SOU rig at `rate` Hz (rendered once).
fn day_session(dir: &Path, hours: f64, rate: f64) -> PathBuf {
    let session = dir.join(format!("day-{hours}h-{rate}hz"));
    let raw = session.join("raw.csv");
    if !raw.exists() {
        std::fs::create_dir_all(&session).unwrap();
        check_room(dir, hours * 3600.0 * rate * 6.0 * 64.0);
        let jitter = (0.2 * 1000.0 / rate).min(8.0);
        let s = Synth::new(
            Body::table1(),
            SynthConfig {
                seconds: hours * 3600.0,
                rate_hz: rate,
                jitter_ms: jitter,
                start_ms: 1_765_000_000_000.0,
                header: true,
                seed: 42,
                ..Default::default()
            },
        );
        let t = Instant::now();
        let tmp = session.join("raw.csv.part");
        let mut f = std::fs::File::create(&tmp).unwrap();
        let bytes = s.render_to(&mut f).expect("render the log");
        std::fs::rename(&tmp, &raw).unwrap();
        println!("rendered {} ({:.2} GB) in {:.0} s", raw.display(), bytes as f64 / 1e9, t.elapsed().as_secs_f64());
    }
    session
}

fn report(what: &str, costs: &[Cost]) {
    let m = |f: &dyn Fn(&Cost) -> f64| median(costs.iter().map(f).collect());
    let (lo, hi) = costs.iter().fold((f64::INFINITY, 0.0f64), |(a, b), c| (a.min(c.wall_s), b.max(c.wall_s)));
    println!(
        "{what}: wall median {:.1} s (min {lo:.1}, max {hi:.1}, {} runs), CPU median {:.1} s, peak RSS median {:.0} MB (max {:.0} MB)",
        m(&|c| c.wall_s),
        costs.len(),
        m(&|c| c.cpu_s),
        m(&|c| c.max_rss_mb),
        costs.iter().map(|c| c.max_rss_mb).fold(0.0, f64::max)
    );
}

fn bench_day() {
    let hours = env_f64("MOCAP_DAY_HOURS", 8.0);
    let rate = env_f64("MOCAP_DAY_RATE", 200.0);
    let runs = env_f64("MOCAP_DAY_RUNS", 1.0) as usize;
    let dir = day_dir();
    let session = day_session(&dir, hours, rate);
    let raw = session.join("raw.csv");
    let bytes = std::fs::metadata(&raw).unwrap().len();
    let lines = count_lines(&raw);
    println!("input: {} — {lines} lines, {:.2} GB ({hours} h, 6 SOUs, {rate} Hz)", raw.display(), bytes as f64 / 1e9);
    let bin = env!("CARGO_BIN_EXE_mocap-process");
    let out = dir.join("day-out.csv");
    let quiet = |c: &mut Command| {
        c.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null());
    };
    let costs: Vec<Cost> = (0..runs)
        .map(|_| {
            let mut c = Command::new(std::env::var_os("MOCAP_DAY_BIN").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(bin)));
            c.arg("summary").arg(&session);
            quiet(&mut c);
            measure(&mut c)
        })
        .collect();
    report("mocap-process summary", &costs);
    // The default stages' output (every sample of every node, ~6 GB for 8 h at 200 Hz) goes to a
    // pipe and is counted; the 60 Hz output to a file.
    let bin_cmd = std::env::var_os("MOCAP_DAY_BIN").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(bin));
    for (what, extra, to_file) in [
        ("mocap-process run --tpose 0.5:2.5 --rate 60, into a file", &["--tpose", "0.5:2.5", "--rate", "60"][..], true),
        ("mocap-process run (default stages), into a pipe", &[][..], false),
    ] {
        let mut sizes = (0, 0);
        let costs: Vec<Cost> = (0..runs)
            .map(|_| {
                fresh_output(&out);
                let mut c = Command::new(&bin_cmd);
                c.arg("run").arg(&session).args(extra);
                quiet(&mut c);
                if to_file {
                    check_room(&dir, bytes as f64);
                    c.arg("-o").arg(&out);
                    let cost = measure(&mut c);
                    sizes = (std::fs::metadata(&out).map(|m| m.len()).unwrap_or(0), count_lines(&out).saturating_sub(1));
                    cost
                } else {
                    c.arg("-o").arg("-");
                    let (cost, b, l) = measure_counting(&mut c, true);
                    sizes = (b, l.saturating_sub(1));
                    cost
                }
            })
            .collect();
        report(&format!("{what} ({})", bin_cmd.display()), &costs);
        println!("  output {:.2} GB, {} rows", sizes.0 as f64 / 1e9, sizes.1);
        let _ = std::fs::remove_file(&out);
    }
}

fn bench_memory() {
    let dir = day_dir();
    let bin = env!("CARGO_BIN_EXE_mocap-process");
    let out = dir.join("memory-out.csv");
    for rate in [26.0, 200.0] {
        let session = day_session(&dir, 1.0, rate);
        let lines = count_lines(&session.join("raw.csv")).saturating_sub(1);
        for mode in ["whole", "bounded"] {
            let costs: Vec<Cost> = (0..3)
                .map(|_| {
                    fresh_output(&out);
                    let mut c = Command::new(bin);
                    c.arg("run").arg(&session).arg("-o").arg(&out).arg("--memory").arg(mode);
                    c.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null());
                    measure(&mut c)
                })
                .collect();
            let rss = median(costs.iter().map(|c| c.max_rss_mb).collect());
            report(&format!("1 h at {rate} Hz ({lines} samples), run --memory {mode}"), &costs);
            println!("  {:.0} bytes of peak RSS per sample", rss * 1024.0 * 1024.0 / lines as f64);
        }
    }
    let _ = std::fs::remove_file(&out);
}

/// A BROAD-layout CSV (gyr rad/s, acc m/s², mag µT, the optical truth columns) of one sensor on
/// the synthetic rig's right forearm, `hours` at 200 Hz.
fn broad_file(dir: &Path, hours: f64) -> PathBuf {
    use std::io::Write;
    let path = dir.join(format!("broad-{hours}h-200hz.csv"));
    if path.exists() {
        return path;
    }
    let rows = (hours * 3600.0 * 200.0) as u64;
    check_room(dir, rows as f64 * 150.0);
    let s = Synth::new(Body::table1(), SynthConfig { seed: 3, ..Default::default() });
    let node = Body::table1().index_of("N1_1").expect("a forearm");
    let mut imu = mocap_fusion::ImuSynth::new(mocap_fusion::SynthConfig::mpu9250(), 11);
    let quat = |t: f64| {
        let q = s.sensor_world(node, t);
        mocap_fusion::Quat { w: q.w, x: q.i, y: q.j, z: q.k }
    };
    let tmp = path.with_extension("part");
    let mut w = std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(&tmp).unwrap());
    writeln!(w, "gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z,opt_qw,opt_qx,opt_qy,opt_qz,movement").unwrap();
    let dt = 1.0 / 200.0;
    let mut prev = quat(0.0);
    for k in 0..rows {
        let now = quat(k as f64 * dt);
        let r = imu.sample(prev, now, dt);
        let g = |v: f64| format!("{v:.9}");
        writeln!(
            w,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},1",
            g(r.gyr[0]),
            g(r.gyr[1]),
            g(r.gyr[2]),
            g(r.acc[0]),
            g(r.acc[1]),
            g(r.acc[2]),
            g(r.mag[0]),
            g(r.mag[1]),
            g(r.mag[2]),
            g(now.w),
            g(now.x),
            g(now.y),
            g(now.z)
        )
        .unwrap();
        prev = now;
    }
    w.flush().unwrap();
    drop(w);
    std::fs::rename(&tmp, &path).unwrap();
    path
}

fn bench_fuse_day() {
    let hours = env_f64("MOCAP_DAY_HOURS", 8.0);
    let dir = day_dir();
    let t = Instant::now();
    let csv = broad_file(&dir, hours);
    let bytes = std::fs::metadata(&csv).unwrap().len();
    println!(
        "input: {} — {} rows, {:.2} GB (ready in {:.0} s)",
        csv.display(),
        count_lines(&csv) - 1,
        bytes as f64 / 1e9,
        t.elapsed().as_secs_f64()
    );
    let bin = env!("CARGO_BIN_EXE_mocap-process");
    let out = dir.join("fuse-out.csv");
    for filter in ["vqf-offline", "vqf"] {
        fresh_output(&out);
        let mut c = Command::new(bin);
        c.arg("fuse").arg(&csv).arg("-o").arg(&out).arg("--rate").arg("200").arg("--filter").arg(filter);
        c.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null());
        let cost = measure(&mut c);
        report(&format!("mocap-process fuse --filter {filter}"), &[cost]);
        println!("  output {:.2} GB", std::fs::metadata(&out).map(|m| m.len()).unwrap_or(0) as f64 / 1e9);
    }
    let _ = std::fs::remove_file(&out);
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
    let dir = std::env::var_os("MOCAP_BENCH_DIR").map(PathBuf::from).unwrap_or_else(|| std::env::temp_dir().join("mocap-process-bench"));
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
    let script =
        Path::new(&*std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into())).join("benches/baseline.py");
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
                let s =
                    Synth::new(Body::table1(), SynthConfig { noise_deg: *noise, speed: *speed, seed, seconds: 60.0, ..Default::default() });
                let cfg = PipelineConfig { tpose: Some((0.5, 2.5)), smooth: spec.parse().unwrap(), ..Default::default() };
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
        let s =
            Synth::new(Body::table1(), SynthConfig { mounting_deg: 0.0, heading_deg: 0.0, amplitude: amp, seed: 7, ..Default::default() });
        let q = run_synth(&s, &PipelineConfig { smooth: "none".parse().unwrap(), ..Default::default() });
        let e = run_synth(&s, &PipelineConfig { relative: RelativeMode::Euler, smooth: "none".parse().unwrap(), ..Default::default() });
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
        Some("day") => bench_day(),
        Some("memory") => bench_memory(),
        Some("fuse-day") => bench_fuse_day(),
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
            eprintln!("unknown mode {other:?}: run | smoothing | contrast | stages | day | memory | fuse-day");
            std::process::exit(2);
        }
    }
}
