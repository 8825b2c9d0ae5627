//! The bounded-memory `run` and `summary` (src/bounded.rs) against the in-memory path, byte for
//! byte: logs that span hundreds of chunks (chunk sizes down to one line, a cache of none, so chunk
//! boundaries fall inside T-pose intervals and smoothing kernels), with gaps, a unit that drops out
//! for good, one that starts late, a log not in time order across units, garbage, duplicates,
//! CRLF, lines longer than a read piece; every pipeline option the passes support; and the same
//! errors and reports.

use std::path::{Path, PathBuf};

use mocap_body::Body;
use mocap_process::bounded::{self, Tuning};
use mocap_process::clean::{clean_path, CleanOptions};
use mocap_process::output::write_csv;
use mocap_process::pipeline::{process, PipelineConfig, Quiet};
use mocap_process::summary::summarize;
use mocap_process::synth::{Synth, SynthConfig};

struct Tmp(PathBuf);

impl Drop for Tmp {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn tmp(name: &str) -> Tmp {
    let d = std::env::temp_dir().join(format!("mocap-bounded-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    Tmp(d)
}

/// Chunk sizes from one line each to the default, caches from none to the default, the smallest
/// read piece that still holds a sample line.
fn tunings() -> Vec<Tuning> {
    vec![
        Tuning::default(),
        Tuning { chunk_bytes: 1, cache_chunks: 0, piece_bytes: 137 },
        Tuning { chunk_bytes: 700, cache_chunks: 1, piece_bytes: 300 },
        Tuning { chunk_bytes: 5000, cache_chunks: 3, piece_bytes: 4096 },
    ]
}

fn whole(path: &Path, opts: &CleanOptions, body: &Body, cfg: &PipelineConfig) -> Result<Vec<u8>, String> {
    let c = clean_path(path, opts).map_err(|e| e.to_string())?;
    let p = process(&c, body, cfg, &mut Quiet).map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    write_csv(&p, &mut out, &mut |_| {}).unwrap();
    Ok(out)
}

fn bounded_run(
    path: &Path,
    opts: &CleanOptions,
    body: &Body,
    cfg: &PipelineConfig,
    t: Tuning,
) -> Result<(Vec<u8>, bounded::RunStats), String> {
    let mut out = Vec::new();
    let stats = bounded::run_file(path, opts, body, cfg, t, &mut out).map_err(|e| e.to_string())?;
    Ok((out, stats))
}

fn first_difference(a: &[u8], b: &[u8]) -> String {
    let (a, b) = (String::from_utf8_lossy(a), String::from_utf8_lossy(b));
    for (k, (x, y)) in a.lines().zip(b.lines()).enumerate() {
        if x != y {
            return format!("line {}: whole {x:?} vs bounded {y:?}", k + 1);
        }
    }
    format!("{} vs {} lines", a.lines().count(), b.lines().count())
}

/// The same bytes (or the same error) for every tuning; returns the output and the most chunks any
/// tuning made.
fn same(path: &Path, opts: &CleanOptions, body: &Body, cfg: &PipelineConfig, what: &str) -> (Vec<u8>, usize) {
    let w = whole(path, opts, body, cfg);
    let mut chunks = 0;
    for t in tunings() {
        let b = bounded_run(path, opts, body, cfg, t);
        match (&w, &b) {
            (Ok(w), Ok((b, stats))) => {
                assert!(w == b, "{what}, {t:?}: {}", first_difference(w, b));
                chunks = chunks.max(stats.chunks);
            }
            (Err(w), Err(b)) => assert_eq!(w, b, "{what}, {t:?}"),
            (w, b) => panic!("{what}, {t:?}: whole {:?} vs bounded {:?}", w.as_ref().err(), b.as_ref().err()),
        }
    }
    (w.unwrap_or_default(), chunks)
}

fn configs() -> Vec<(&'static str, PipelineConfig)> {
    let c = |tpose: Option<(f64, f64)>, smooth: &str, rate: Option<f64>| PipelineConfig {
        tpose,
        smooth: smooth.parse().unwrap(),
        rate,
        ..Default::default()
    };
    vec![
        ("default", PipelineConfig::default()),
        ("tpose + default smoothing + 60 Hz", c(Some((0.5, 2.5)), "quat-gaussian:sigma=1", Some(60.0))),
        ("tpose, no smoothing, 100 Hz", c(Some((1.0, 2.9)), "none", Some(100.0))),
        ("wide quat-gaussian, 33.3 Hz", c(None, "quat-gaussian:sigma=2.5", Some(33.3))),
        ("quat-gaussian sigma 0", c(None, "quat-gaussian:sigma=0", None)),
        ("euler gaussian per axis + tpose", c(Some((0.2, 2.0)), "gaussian:sigma=1,2,0.5", None)),
        ("one-euro, 60 Hz", c(Some((0.5, 2.5)), "one-euro:mincutoff=3,beta=0.5", Some(60.0))),
    ]
}

/// A log's lines with their SOU and stamp, for editing.
fn lines(text: &str) -> Vec<(String, f64, String)> {
    text.lines()
        .map(|l| {
            let mut f = l.split(',');
            let t: f64 = f.next().unwrap().parse().unwrap();
            (f.next().unwrap().to_string(), t, l.to_string())
        })
        .collect()
}

fn join(v: &[(String, f64, String)]) -> String {
    let mut s = String::new();
    for (_, _, l) in v {
        s.push_str(l);
        s.push('\n');
    }
    s
}

fn synth(seconds: f64, seed: u64) -> String {
    Synth::new(Body::table1(), SynthConfig { seconds, seed, ..Default::default() }).render()
}

/// Every interval of one SOU's stamps longer than `ms`.
fn gaps(text: &str, sou: &str, ms: f64) -> usize {
    let t: Vec<f64> = lines(text).into_iter().filter(|(s, ..)| s == sou).map(|(_, t, _)| t).collect();
    t.windows(2).filter(|w| w[1] - w[0] > ms).count()
}

#[test]
fn gaps_dropouts_and_late_units_give_the_same_bytes() {
    let d = tmp("gaps");
    let v = lines(&synth(30.0, 3));
    let t0 = v[0].1;
    // N3 is silent from 1.9 s to 2.2 s (inside the T-pose intervals) and from 8 to 19 s, N4 drops
    // out for good at 12 s, N5 starts at 1.5 s, N2 misses single samples now and then.
    let kept: Vec<_> = v
        .into_iter()
        .enumerate()
        .filter(|(k, (s, t, _))| {
            let t = t - t0;
            !(s == "N3" && ((1900.0..2200.0).contains(&t) || (8000.0..19000.0).contains(&t))
                || s == "N4" && t > 12_000.0
                || s == "N5" && t < 1500.0
                || s == "N2" && k % 17 == 0)
        })
        .map(|(_, l)| l)
        .collect();
    let text = join(&kept);
    assert!(gaps(&text, "N3", 10_000.0) == 1 && gaps(&text, "N3", 250.0) == 2, "the log has the gaps it should");
    let path = d.0.join("raw.csv");
    std::fs::write(&path, &text).unwrap();
    for (what, cfg) in configs() {
        let (out, chunks) = same(&path, &CleanOptions::default(), &Body::table1(), &cfg, what);
        assert!(chunks > 3000, "{what}: {chunks} chunks");
        assert!(out.len() > 100_000, "{what}");
    }
}

#[test]
fn a_log_out_of_time_order_across_units_gives_the_same_bytes() {
    // N1's lines reach the file 3 s late (a recovered stretch), N0's first line is not the
    // earliest sample: the cursors run far apart and the summary's first guess of t0 fails.
    let d = tmp("order");
    let mut v = lines(&synth(25.0, 5));
    v.sort_by(|a, b| {
        let key = |x: &(String, f64, String)| x.1 + if x.0 == "N1" { 3000.0 } else { 0.0 } - if x.0 == "N5" { 200.0 } else { 0.0 };
        key(a).total_cmp(&key(b))
    });
    let first_sou = v[0].0.clone();
    let text = join(&v);
    let path = d.0.join("raw.csv");
    std::fs::write(&path, &text).unwrap();
    let c = clean_path(&path, &CleanOptions::default()).unwrap();
    assert!(c.t0_ms < v[0].1, "the first line ({first_sou}) is not the earliest sample");
    for (what, cfg) in configs() {
        same(&path, &CleanOptions::default(), &Body::table1(), &cfg, what);
    }
    for t in tunings() {
        let b = bounded::summary_file(&path, &CleanOptions::default(), t).unwrap();
        assert_eq!(b.to_string(), summarize(&c).to_string());
    }
}

/// Garbage of every kind, duplicates, lines going backwards, CRLF, a header, lines longer than a
/// read piece (and one longer than the default piece), a torn last line.
fn dirty_log(seconds: f64) -> String {
    let v = lines(&synth(seconds, 9));
    let mut s = String::from("t_ms,SOU,yaw1,pitch1,roll1,yaw2,pitch2,roll2\r\n");
    let mut prev: Option<String> = None;
    for (k, (_, _, l)) in v.iter().enumerate() {
        match k % 97 {
            3 => s.push_str("# a diagnostic line\n"),
            5 => s.push_str(&format!("{l}\n")), // duplicate below
            7 => s.push_str("1234,N1,400,0,0,0,0,0\n"),
            11 => s.push_str("$2,N1,whatever*ABCD\n"),
            13 => s.push('\n'),
            17 => s.push_str(&format!("{},{}\n", "9".repeat(20), "x".repeat(400))),
            19 if k % 3 == 0 => s.push_str(&"y".repeat(300 * 1024)),
            19 => s.push_str(&"z".repeat(5000)),
            23 => s.push_str("12,N1,1.2.3,0,0,0,0,0\n"),
            29 => {
                // An older sample of the previous line's SOU, long after it (backwards).
                if let Some(p) = &prev {
                    let mut f = p.splitn(2, ',');
                    let t: u64 = f.next().unwrap().parse().unwrap();
                    s.push_str(&format!("{},{}\n", t - 1, f.next().unwrap()));
                }
            }
            _ => {}
        }
        if k % 97 == 19 {
            s.push('\n');
        }
        s.push_str(l);
        s.push_str(if k % 5 == 0 { "\r\n" } else { "\n" });
        prev = Some(l.clone());
    }
    s.push_str("99999999,N1,1,2,3"); // torn
    s
}

#[test]
fn dirty_logs_give_the_same_bytes_reports_and_summaries() {
    let d = tmp("dirty");
    let path = d.0.join("raw.csv");
    std::fs::write(&path, dirty_log(12.0)).unwrap();
    let opts = [
        CleanOptions { drop_backwards: true, ..Default::default() },
        CleanOptions { drop_backwards: true, skip_lines: 250, ..Default::default() },
        CleanOptions { drop_backwards: true, skip_seconds: 1.3, ..Default::default() },
        CleanOptions { drop_backwards: true, skip_lines: 3, skip_seconds: 0.7 },
    ];
    for o in &opts {
        for (what, cfg) in configs().into_iter().step_by(2) {
            same(&path, o, &Body::table1(), &cfg, &format!("{what}, {o:?}"));
        }
        let c = clean_path(&path, o).unwrap();
        assert!(c.dropped.len() > 100);
        for t in tunings() {
            assert_eq!(bounded::summary_file(&path, o, t).unwrap().to_string(), summarize(&c).to_string(), "{o:?}");
            let mut report = Vec::new();
            let (scan, _) = bounded::scan(&path, &c.origin, o, &[], Some(&mut report), false, t, &mut |_| {}).unwrap();
            report.extend_from_slice(bounded::report_footer(&scan).as_bytes());
            assert!(String::from_utf8(report).unwrap() == c.report(), "{o:?} {t:?}: the report differs");
        }
    }
    // Without --drop-backwards: the same error, naming the same line.
    let e = whole(&path, &CleanOptions::default(), &Body::table1(), &PipelineConfig::default()).unwrap_err();
    assert!(e.contains("time goes backwards"), "{e}");
    same(&path, &CleanOptions::default(), &Body::table1(), &PipelineConfig::default(), "backwards");
}

#[test]
fn working_day_rates_and_stamps_give_the_same_bytes() {
    // 200 Hz units stamped in Unix ms, as the recorder writes raw.csv for raw-mode units.
    let d = tmp("fast");
    let s = Synth::new(
        Body::table1(),
        SynthConfig { seconds: 6.0, rate_hz: 200.0, jitter_ms: 1.0, start_ms: 1_765_000_000_000.0, seed: 4, ..Default::default() },
    );
    let path = d.0.join("raw.csv");
    std::fs::write(&path, s.render()).unwrap();
    for (what, cfg) in configs() {
        same(&path, &CleanOptions::default(), &Body::table1(), &cfg, what);
    }
}

#[test]
fn sorted_logs_parse_each_chunk_once() {
    // The cursors move together over a log in time order (within the smoothing lookahead, ~0.2 s
    // here): with chunks of ~0.4 s and a cache of two chunks beyond those in use, no chunk is parsed
    // twice. (The default chunk holds 14 s of a 6 × 200 Hz log, the cache eight.)
    let d = tmp("once");
    let path = d.0.join("raw.csv");
    std::fs::write(&path, synth(30.0, 2)).unwrap();
    let t = Tuning { chunk_bytes: 3000, cache_chunks: 2, piece_bytes: 4096 };
    let (_, stats) = bounded_run(&path, &CleanOptions::default(), &Body::table1(), &PipelineConfig::default(), t).unwrap();
    assert!(stats.chunks > 60, "{}", stats.chunks);
    assert_eq!(stats.parsed, stats.chunks as u64);
}

#[test]
fn errors_are_the_same() {
    let d = tmp("errors");
    let path = d.0.join("raw.csv");
    let v = lines(&synth(20.0, 6));
    let t0 = v[0].1;
    // N3 stops at 5 s, N4 starts at 8 s: nothing to resample in common.
    let kept: Vec<_> = v.into_iter().filter(|(s, t, _)| !(s == "N3" && t - t0 > 5000.0 || s == "N4" && t - t0 < 8000.0)).collect();
    std::fs::write(&path, join(&kept)).unwrap();
    let b = Body::table1();
    let o = CleanOptions::default();
    let cfg = |tpose, rate| PipelineConfig { tpose, rate, ..Default::default() };
    for (what, c) in [
        ("no common span", cfg(None, Some(60.0))),
        ("T-pose where N4 has no samples", cfg(Some((0.5, 2.5)), None)),
        ("T-pose after the end", cfg(Some((500.0, 501.0)), None)),
        ("T-pose backwards", cfg(Some((3.0, 2.0)), None)),
        ("rate too high", cfg(None, Some(1e9))),
        ("bad rate", cfg(None, Some(-1.0))),
    ] {
        let w = whole(&path, &o, &b, &c).unwrap_err();
        let r = bounded_run(&path, &o, &b, &c, Tuning::default()).unwrap_err();
        assert_eq!(w, r, "{what}");
    }
    let arm = Body::from_json_str(
        r#"{"name":"arm","nodes":[{"id":"N0_0","parent":null,"segment":"a","offset":[0,0,0],"direction":[1,0,0],"length":1},{"id":"N9_1","parent":"N0_0","segment":"b","offset":[1,0,0],"direction":[1,0,0],"length":1}]}"#,
        "arm.json",
    )
    .unwrap();
    let w = whole(&path, &o, &arm, &PipelineConfig::default()).unwrap_err();
    assert!(w.contains("N9"), "{w}");
    assert_eq!(w, bounded_run(&path, &o, &arm, &PipelineConfig::default(), Tuning::default()).unwrap_err());
    // Nothing clean: all garbage, or all skipped.
    for (text, opts) in [
        ("garbage\n# hello\n1,N1,2\n", CleanOptions::default()),
        ("", CleanOptions::default()),
        ("0,N0,1,2,3,4,5,6\n40,N0,1,2,3,4,5,6\n", CleanOptions { skip_seconds: 100.0, ..Default::default() }),
        ("0,N0,1,2,3,4,5,6\n", CleanOptions { skip_seconds: f64::NAN, ..Default::default() }),
    ] {
        std::fs::write(&path, text).unwrap();
        let w = whole(&path, &opts, &b, &PipelineConfig::default()).unwrap_err();
        let r = bounded_run(&path, &opts, &b, &PipelineConfig::default(), Tuning::default()).unwrap_err();
        assert_eq!(w, r, "{text:?}");
    }
    // A body SOU with no samples left after --skip-seconds is missing.
    std::fs::write(&path, "0,N0,1,2,3,4,5,6\n4000,N1,1,2,3,4,5,6\n").unwrap();
    let opts = CleanOptions { skip_seconds: 1.0, ..Default::default() };
    let w = whole(&path, &opts, &b, &PipelineConfig::default()).unwrap_err();
    assert_eq!(w, bounded_run(&path, &opts, &b, &PipelineConfig::default(), Tuning::default()).unwrap_err());
}

#[test]
fn global_stages_are_refused_not_approximated() {
    let d = tmp("refuse");
    let path = d.0.join("raw.csv");
    std::fs::write(&path, synth(5.0, 1)).unwrap();
    for cfg in [
        PipelineConfig { smooth: "fft:threshold=0.5,keep=0.3".parse().unwrap(), ..Default::default() },
        PipelineConfig { relative: mocap_process::RelativeMode::Euler, smooth: "none".parse().unwrap(), ..Default::default() },
        PipelineConfig { keep_raw: true, ..Default::default() },
    ] {
        let e = bounded_run(&path, &CleanOptions::default(), &Body::table1(), &cfg, Tuning::default()).unwrap_err();
        assert!(e.contains("whole series"), "{e}");
        assert!(bounded::supports(&cfg).is_err());
    }
}
