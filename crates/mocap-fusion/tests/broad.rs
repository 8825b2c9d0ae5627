//! Accuracy on the BROAD benchmark subset (../shared/data/broad, or $BROAD_DIR).
//!
//! x-io mode (f32, β = 0.12, the BROAD authors' initial orientation) must reproduce the
//! published `xio_b0.12_total_deg` of every trial run within 0.02°; the paper-correct mode (f64,
//! same start) must reproduce `paper_b0.12_total_deg` within 0.02° too. Heading and inclination
//! RMSEs are printed next to the published ones.
//!
//! All 15 trials run by default (≈ 7 s in a debug build here); `BROAD_TRIALS` = a
//! comma-separated list of trial-name prefixes (e.g. `01,27`) runs a subset. The test prints a
//! Markdown table (run with `-- --nocapture`).

// The BROAD files are gzip'd: needs the `csv` feature (on by default).
#![cfg(feature = "csv")]

use std::path::Path;
use std::time::Instant;

use mocap_fusion::metrics::{rmse_deg, OrientationRmse};
use mocap_fusion::{fuse, fuse_file, read_columns, FuseOptions, InitOrientation, Mode, Quat};

const RATE_HZ: f64 = 2000.0 / 7.0;
const BETA: f64 = 0.12;
const XIO_TOL_DEG: f64 = 0.02;
const PAPER_TOL_DEG: f64 = 0.02;

struct Reference {
    trial: String,
    xio: [f64; 3],
    paper: [f64; 3],
}

fn read_reference(dir: &Path) -> Vec<Reference> {
    let text = std::fs::read_to_string(dir.join("madgwick_reference.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n).unwrap_or_else(|| panic!("no column {n}"));
    let (t, x, p) = (col("trial"), col("xio_b0.12_total_deg"), col("paper_b0.12_total_deg"));
    let (xh, xi) = (col("xio_b0.12_heading_deg"), col("xio_b0.12_inclination_deg"));
    let (ph, pi) = (col("paper_b0.12_heading_deg"), col("paper_b0.12_inclination_deg"));
    lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let n = |i: usize| f[i].parse::<f64>().unwrap();
            Reference { trial: f[t].to_string(), xio: [n(x), n(xh), n(xi)], paper: [n(p), n(ph), n(pi)] }
        })
        .collect()
}

fn selected(trial: &str) -> bool {
    match std::env::var("BROAD_TRIALS") {
        Ok(s) if s == "all" || s.trim().is_empty() => true,
        Ok(s) => s.split(',').any(|p| !p.trim().is_empty() && trial.starts_with(p.trim())),
        Err(_) => true,
    }
}

fn run(
    gyr: &[[f64; 3]],
    acc: &[[f64; 3]],
    mag: &[[f64; 3]],
    opt: &[[f64; 4]],
    movement: &[bool],
    mode: Mode,
    init: InitOrientation,
) -> OrientationRmse {
    let mut o = FuseOptions::new(RATE_HZ, BETA).init(init);
    o.mode = mode;
    let q = fuse(gyr, acc, Some(mag), &o).unwrap();
    let enu: Vec<[f64; 4]> = q.iter().map(|q| Quat::from(*q).nwu_to_enu().to_array()).collect();
    rmse_deg(&enu, opt, Some(movement))
}

#[test]
fn broad_xio_and_paper() {
    let Some(dir) = mocap_fusion::broad_dir() else {
        println!(
            "SKIPPED broad_xio_and_paper: BROAD data not found (set BROAD_DIR or provide \
             ../shared/data/broad next to the repository)"
        );
        return;
    };
    let refs = read_reference(&dir);
    assert_eq!(refs.len(), 15, "madgwick_reference.csv should list 15 trials");
    let start = Instant::now();
    println!(
        "| trial | x-io total | ref | Δ | paper total | ref | Δ | x-io heading/ref | x-io incl./ref | \
         paper heading/ref | paper incl./ref | x-io, from_acc_mag start | paper, from_acc_mag start |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut rows = Vec::new();
    let mut failures = Vec::new();
    for r in refs.iter().filter(|r| selected(&r.trial)) {
        let path = dir.join(format!("{}.csv.gz", r.trial));
        let names = [
            "gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z", "mag_x", "mag_y", "mag_z", "opt_qw", "opt_qx", "opt_qy", "opt_qz",
            "movement",
        ];
        let c = read_columns(&path, &names).unwrap_or_else(|e| panic!("{e}"));
        let n = c[0].len();
        let v3 = |k: usize| -> Vec<[f64; 3]> { (0..n).map(|i| [c[k][i], c[k + 1][i], c[k + 2][i]]).collect() };
        let (gyr, acc, mag) = (v3(0), v3(3), v3(6));
        let opt: Vec<[f64; 4]> = (0..n).map(|i| [c[9][i], c[10][i], c[11][i], c[12][i]]).collect();
        let movement: Vec<bool> = c[13].iter().map(|m| *m == 1.0).collect();

        if rows.is_empty() {
            // The file API (what `mocap-process fuse` wraps) gives the same quaternions.
            let o = FuseOptions::new(RATE_HZ, BETA).xio().init(InitOrientation::BroadAccMag);
            let from_file = fuse_file(&path, &o).unwrap();
            assert_eq!(from_file, fuse(&gyr, &acc, Some(&mag), &o).unwrap());
            assert_eq!(from_file.len(), n);
        }
        let xio = run(&gyr, &acc, &mag, &opt, &movement, Mode::Xio, InitOrientation::BroadAccMag);
        let paper = run(&gyr, &acc, &mag, &opt, &movement, Mode::Paper, InitOrientation::BroadAccMag);
        let paper_ok_init = run(&gyr, &acc, &mag, &opt, &movement, Mode::Paper, InitOrientation::AccMag);
        let xio_ok_init = run(&gyr, &acc, &mag, &opt, &movement, Mode::Xio, InitOrientation::AccMag);
        println!(
            "| {} | {:.4} | {:.4} | {:+.4} | {:.4} | {:.4} | {:+.4} | {:.4}/{:.4} | {:.4}/{:.4} | {:.4}/{:.4} | {:.4}/{:.4} | {:.4} | {:.4} |",
            r.trial,
            xio.total_deg,
            r.xio[0],
            xio.total_deg - r.xio[0],
            paper.total_deg,
            r.paper[0],
            paper.total_deg - r.paper[0],
            xio.heading_deg,
            r.xio[1],
            xio.inclination_deg,
            r.xio[2],
            paper.heading_deg,
            r.paper[1],
            paper.inclination_deg,
            r.paper[2],
            xio_ok_init.total_deg,
            paper_ok_init.total_deg,
        );
        if (xio.total_deg - r.xio[0]).abs() > XIO_TOL_DEG || !xio.total_deg.is_finite() {
            failures.push(format!("{}: x-io total {:.4}° vs published {:.4}°", r.trial, xio.total_deg, r.xio[0]));
        }
        if (paper.total_deg - r.paper[0]).abs() > PAPER_TOL_DEG || !paper.total_deg.is_finite() {
            failures.push(format!("{}: paper total {:.4}° vs published {:.4}°", r.trial, paper.total_deg, r.paper[0]));
        }
        rows.push((xio.total_deg, r.xio[0], paper.total_deg, r.paper[0]));
    }
    let k = rows.len() as f64;
    if k > 0.0 {
        let mean = |f: fn(&(f64, f64, f64, f64)) -> f64| rows.iter().map(f).sum::<f64>() / k;
        println!(
            "| mean over {} trials | {:.4} | {:.4} | | {:.4} | {:.4} | | | | | | | |\n\
             max |Δ| total: x-io {:.5}°, paper {:.5}° ({:.1} s)",
            rows.len(),
            mean(|r| r.0),
            mean(|r| r.1),
            mean(|r| r.2),
            mean(|r| r.3),
            rows.iter().map(|r| (r.0 - r.1).abs()).fold(0.0, f64::max),
            rows.iter().map(|r| (r.2 - r.3).abs()).fold(0.0, f64::max),
            start.elapsed().as_secs_f64()
        );
    }
    assert!(!rows.is_empty(), "BROAD_TRIALS selected no trial");
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
