//! Recorder benchmark (a bench binary, not a timed test): sustained recording throughput to disk
//! with the durability we ship — every sample accounted (sequence bookkeeping), its exact payload
//! appended to samples.mcap and its Table 4 row to raw.csv, a flush (MCAP chunk closed, buffers
//! written to the OS) every 250 ms — then the stop (closing the files; nothing is read back).
//!
//! `cargo bench -p mocap-record --bench record`

use std::time::{Duration, Instant};

use mocap_record::account::Stream;
use mocap_record::files::{self, SessionWriter};
use mocap_wire::{encode, Orientation, SouSample, WIRE_VERSION};

fn main() {
    const N: u64 = 1_000_000;
    const SOUS: u64 = 12;
    let mut rates = Vec::new();
    let mut stop_times = Vec::new();
    for run in 0..5 {
        let dir = tempfile::tempdir().unwrap();
        let mut w = SessionWriter::create(dir.path(), 1).unwrap();
        let mut streams: Vec<Stream> = (0..SOUS).map(|_| Stream::new(0)).collect();
        let keys: Vec<String> = (0..SOUS).map(|k| format!("mocap/bench/sou/N{k}")).collect();
        let t0 = Instant::now();
        let mut last_flush = Instant::now();
        for i in 0..N {
            let k = i % SOUS;
            let seq = i / SOUS;
            let s = SouSample {
                format: WIRE_VERSION,
                sou: format!("N{k}"),
                epoch: 1,
                seq,
                t_us: 1_765_000_000_000_000 + i * 800,
                device: None,
                nodes: [
                    Some(Orientation::SouEuler { yaw: (i % 36000) as f64 / 100.0, pitch: -12.5, roll: 170.25 }),
                    Some(Orientation::SouEuler { yaw: 180.0, pitch: 0.0, roll: -0.5 }),
                ],
            };
            let payload = encode(&s);
            let _ = streams[k as usize].offer(seq, s.t_us, Instant::now(), mocap_record::account::fingerprint(&payload));
            w.write(&keys[k as usize], "bench", seq, s.t_us, Some(&s), &payload).unwrap();
            if last_flush.elapsed() >= files::FLUSH_EVERY {
                w.flush().unwrap();
                last_flush = Instant::now();
            }
        }
        let rate = N as f64 / t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        w.finish().unwrap();
        stop_times.push(t1.elapsed());
        let mut n = 0u64;
        files::scan(&dir.path().join(files::MCAP_FILE), |_, _, _| n += 1).unwrap();
        assert_eq!(n, N, "run {run}: read back {n} samples");
        rates.push(rate);
        let size = std::fs::metadata(dir.path().join(files::MCAP_FILE)).unwrap().len();
        eprintln!(
            "run {run}: {rate:.0} samples/s, samples.mcap {:.1} MB, stop (finish: MCAP summary, CSV reorder buffer) {:?}",
            size as f64 / 1e6,
            stop_times[run]
        );
    }
    rates.sort_by(|a, b| a.total_cmp(b));
    stop_times.sort();
    println!(
        "recording throughput (1 M samples, 12 SOUs, flush every {:?}): median {:.0} samples/s (target ≥ 100,000); stop (finish) median {:?}",
        files::FLUSH_EVERY,
        rates[2],
        stop_times[2]
    );
    let _ = Duration::ZERO;
}
