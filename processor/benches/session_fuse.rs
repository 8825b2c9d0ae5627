//! `mocap-process fuse SESSION` on a long synthetic raw-mode session: wall time and peak memory.
//!
//! Writes a session of `MOCAP_FUSE_BENCH_SOUS` units (default 6) × `MOCAP_FUSE_BENCH_HOURS` hours
//! (default 1) at 200 frames/s (both sensors, magnetometer at 100 Hz, compound motion) as a
//! recorder writes it (`samples.mcap`, raw channels only), then runs the `mocap-process` binary of
//! this build with `--filter vqf` and `--filter vqf-offline` under `/usr/bin/time -v` and prints
//! its wall time, peak RSS and throughput, and the sizes on disk. Everything lives in a temporary
//! directory (`MOCAP_FUSE_BENCH_DIR`, default the system's) and is removed at the end.
//!
//! `cargo bench -p mocap-process --bench session_fuse` (or `--workspace --bench session_fuse`).

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Instant;

use mocap_process::raw_synth::{raw_sample, Generator, Motion, RawSynthConfig};
use mocap_wire::{encode, keys};

fn env_f64(name: &str, default: f64) -> f64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn du(p: &Path) -> u64 {
    let mut n = 0;
    if let Ok(rd) = std::fs::read_dir(p) {
        for e in rd.flatten() {
            let m = e.metadata().unwrap();
            n += if m.is_dir() { du(&e.path()) } else { m.len() };
        }
    }
    n
}

fn write_session(dir: &Path, sous: usize, hours: f64) -> u64 {
    std::fs::create_dir_all(dir).unwrap();
    let cfgs: Vec<RawSynthConfig> = (0..sous)
        .map(|i| {
            let mut c = RawSynthConfig::new(&format!("N{i}"), Motion::Mixed, hours * 3600.0, 1.0 + (i as f64 - 2.5) * 0.004);
            c.seed = 100 + i as u64;
            c
        })
        .collect();
    let mut gens: Vec<_> = cfgs.iter().map(Generator::new).collect();
    let f = std::fs::File::create(dir.join("samples.mcap")).unwrap();
    let mut w = mcap::WriteOptions::new().compression(None).profile("").create(std::io::BufWriter::with_capacity(1 << 20, f)).unwrap();
    let schema = w.add_schema("mocap_wire::RawSample", "", b"postcard").unwrap();
    let channels: Vec<u16> =
        cfgs.iter().map(|c| w.add_channel(schema, &keys::raw("bench", &c.sou), "postcard", &BTreeMap::new()).unwrap()).collect();
    let t0 = 1_800_000_000_000_000u64;
    let mut heads: Vec<_> = gens.iter_mut().map(|g| g.next()).collect();
    let mut seqs = vec![0u64; sous];
    let mut n = 0u64;
    // The unit whose next frame is the earliest, as a recorder receives them.
    while let Some(i) = (0..sous)
        .filter(|&i| heads[i].is_some())
        .min_by(|&a, &b| heads[a].as_ref().unwrap().real_us.total_cmp(&heads[b].as_ref().unwrap().real_us))
    {
        let f = heads[i].take().unwrap();
        let s = raw_sample(&f, 7, seqs[i], t0 + i as u64 * 777, 1500);
        seqs[i] += 1;
        let h = mcap::records::MessageHeader {
            channel_id: channels[i],
            sequence: s.seq as u32,
            log_time: s.t_us * 1000,
            publish_time: s.t_us * 1000,
        };
        w.write_to_known_channel(&h, &encode(&s)).unwrap();
        n += 1;
        heads[i] = gens[i].next();
    }
    w.finish().unwrap();
    std::fs::write(dir.join("session.json"), "{\"format\": 1, \"status\": \"stopped\"}\n").unwrap();
    n
}

fn main() {
    // `cargo bench` passes `--bench`; nothing to filter here.
    let hours = env_f64("MOCAP_FUSE_BENCH_HOURS", 1.0);
    let sous = env_f64("MOCAP_FUSE_BENCH_SOUS", 6.0) as usize;
    let base = std::env::var("MOCAP_FUSE_BENCH_DIR").map(std::path::PathBuf::from).unwrap_or_else(|_| std::env::temp_dir());
    let tmp = tempfile::tempdir_in(base).unwrap();
    let src = tmp.path().join("session");
    let t = Instant::now();
    let frames = write_session(&src, sous, hours);
    let size = du(&src);
    println!(
        "session: {sous} units × {hours} h at 200 frames/s = {frames} frames, samples.mcap {:.1} MB ({:.0} B/frame), written in {:.1} s",
        size as f64 / 1e6,
        size as f64 / frames as f64,
        t.elapsed().as_secs_f64()
    );
    let exe = env!("CARGO_BIN_EXE_mocap-process");
    for filter in ["vqf", "vqf-offline"] {
        let out = tmp.path().join(filter);
        let o = Command::new("/usr/bin/time")
            .args(["-v", exe, "fuse", src.to_str().unwrap(), "-o", out.to_str().unwrap(), "--filter", filter])
            .output()
            .expect("/usr/bin/time runs");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{filter}: {err}");
        let field = |name: &str| err.lines().find_map(|l| l.trim().strip_prefix(name).map(|v| v.trim().to_string())).unwrap_or_default();
        let rss_kb: f64 = field("Maximum resident set size (kbytes):").parse().unwrap_or(f64::NAN);
        let wall = field("Elapsed (wall clock) time (h:mm:ss or m:ss):");
        let secs: f64 = wall.split(':').fold(0.0, |acc, p| acc * 60.0 + p.parse::<f64>().unwrap_or(0.0));
        let user: f64 = field("User time (seconds):").parse().unwrap_or(f64::NAN);
        let sys: f64 = field("System time (seconds):").parse().unwrap_or(f64::NAN);
        println!(
            "fuse --filter {filter}: wall {secs:.1} s (CPU {:.1} s), {:.2} M frames/s, peak RSS {:.0} MB; output {:.1} MB",
            user + sys,
            frames as f64 / secs / 1e6,
            rss_kb / 1024.0,
            du(&out) as f64 / 1e6
        );
        std::fs::remove_dir_all(&out).ok();
    }
}
