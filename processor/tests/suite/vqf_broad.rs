//! Issue 12, accuracy (a) and (b): `fuse --filter vqf` equals the authors' VQF (PyPI vqf 2.1.2,
//! `VQF(Ts).updateBatch`) within 0.01° at every sample of all 15 BROAD trials, and
//! `fuse --filter vqf-offline` equals their `offlineVQF` within 0.01°; the error against
//! BROAD's optical truth (RMSE over the movement phase, BROAD's metric) is printed, the online
//! one must match BROAD's published VQF figure per trial (±0.01°), and the offline mean must be
//! ≤ 2.14°.
//!
//! Needs ../shared/data/broad (or $BROAD_DIR) and a Python with vqf 2.1.2 + numpy
//! ($MOCAP_REF_PYTHON, else python3; deploy/install-test-deps.sh builds it); prints SKIPPED and
//! passes without them. Run with `-- --nocapture` for the table.

use std::path::{Path, PathBuf};
use std::process::Command;

use mocap_fusion::metrics::rmse_deg;
use mocap_fusion::{read_columns, read_quaternions, Quat};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mocap-process"))
}

fn python_with_vqf() -> Option<String> {
    crate::ref_python("import importlib.metadata as m, numpy, vqf, sys; sys.exit(0 if m.version('vqf') == '2.1.2' else 3)")
}

/// (trial, BROAD's published VQF 9D RMSE, x-io Madgwick β 0.12 RMSE) from madgwick_reference.csv.
fn published(dir: &Path) -> Vec<(String, f64, f64)> {
    let text = std::fs::read_to_string(dir.join("madgwick_reference.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n).unwrap();
    let (t, v, x) = (col("trial"), col("vqf_9d_total_deg"), col("xio_b0.12_total_deg"));
    lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[t].to_string(), f[v].parse().unwrap(), f[x].parse().unwrap())
        })
        .collect()
}

fn quats(c: &[Vec<f64>], k: usize) -> Vec<[f64; 4]> {
    (0..c[k].len()).map(|i| [c[k][i], c[k + 1][i], c[k + 2][i], c[k + 3][i]]).collect()
}

fn enu(q: &[[f64; 4]]) -> Vec<[f64; 4]> {
    q.iter().map(|q| Quat::from(*q).nwu_to_enu().to_array()).collect()
}

fn max_diff_deg(ours_enu: &[[f64; 4]], theirs_enu: &[[f64; 4]]) -> f64 {
    assert_eq!(ours_enu.len(), theirs_enu.len(), "row counts differ");
    ours_enu.iter().zip(theirs_enu).map(|(a, b)| Quat::from(*a).angle_to(Quat::from(*b)).to_degrees()).fold(0.0, f64::max)
}

#[test]
fn regression_issue12_fuse_vqf_and_vqf_offline_equal_the_reference_on_all_broad_trials() {
    let Some(dir) = mocap_fusion::broad_dir() else {
        println!("SKIPPED fuse --filter vqf on BROAD: data not found (set BROAD_DIR or provide ../shared/data/broad)");
        return;
    };
    let Some(py) = python_with_vqf() else {
        println!("SKIPPED fuse --filter vqf on BROAD: no Python with vqf 2.1.2 and numpy (set MOCAP_REF_PYTHON)");
        return;
    };
    let trials = published(&dir);
    assert_eq!(trials.len(), 15);
    let tmp = tempfile::tempdir().unwrap();
    let refdir = tmp.path().join("ref");
    let script = PathBuf::from(&*std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()))
        .join("../crates/mocap-fusion/tests/ref/gen_vqf_ref.py");
    let o = Command::new(&py).arg(&script).arg("--broad").arg(&dir).arg("--out").arg(&refdir).output().unwrap();
    assert!(o.status.success(), "gen_vqf_ref.py: {}", String::from_utf8_lossy(&o.stderr));
    // BROAD's rate, written so that it parses back to the same f64 as the reference's 2000/7.
    let rate = format!("{}", 2000.0f64 / 7.0);
    println!("| trial | Madgwick x-io (BROAD) | VQF: `fuse --filter vqf` | BROAD's VQF | max |Δ| vs VQF ref | VQF offline | max |Δ| vs offlineVQF |");
    println!("|---|---|---|---|---|---|---|");
    let mut failures = Vec::new();
    let mut sums = [0.0f64; 4];
    for (trial, pub_vqf, pub_xio) in &trials {
        let input = dir.join(format!("{trial}.csv.gz"));
        let mut est = Vec::new();
        for filter in ["vqf", "vqf-offline"] {
            let out = tmp.path().join(format!("{trial}.{filter}.csv"));
            let o = bin()
                .args(["fuse", input.to_str().unwrap(), "-o", out.to_str().unwrap(), "--rate", &rate, "--filter", filter])
                .output()
                .unwrap();
            assert!(o.status.success(), "{trial} {filter}: {}", String::from_utf8_lossy(&o.stderr));
            est.push(enu(&read_quaternions(&out).unwrap()));
        }
        let r = read_columns(
            refdir.join(format!("{trial}.csv")),
            &["on_qw", "on_qx", "on_qy", "on_qz", "off_qw", "off_qx", "off_qy", "off_qz"],
        )
        .unwrap();
        let (d_on, d_off) = (max_diff_deg(&est[0], &quats(&r, 0)), max_diff_deg(&est[1], &quats(&r, 4)));
        let c = read_columns(&input, &["opt_qw", "opt_qx", "opt_qy", "opt_qz", "movement"]).unwrap();
        let truth = quats(&c, 0);
        let movement: Vec<bool> = c[4].iter().map(|m| *m == 1.0).collect();
        let e_on = rmse_deg(&est[0], &truth, Some(&movement)).total_deg;
        let e_off = rmse_deg(&est[1], &truth, Some(&movement)).total_deg;
        println!("| {trial} | {pub_xio:.4} | {e_on:.4} | {pub_vqf:.4} | {d_on:.1e} | {e_off:.4} | {d_off:.1e} |");
        if d_on.is_nan() || d_on > 0.01 {
            failures.push(format!("{trial}: fuse --filter vqf differs from vqf.VQF by up to {d_on}°"));
        }
        if d_off.is_nan() || d_off > 0.01 {
            failures.push(format!("{trial}: fuse --filter vqf-offline differs from vqf.offlineVQF by up to {d_off}°"));
        }
        if e_on.is_nan() || (e_on - pub_vqf).abs() > 0.01 {
            failures.push(format!("{trial}: VQF RMSE {e_on:.4}° but BROAD publishes {pub_vqf:.4}°"));
        }
        for (s, v) in sums.iter_mut().zip([*pub_xio, e_on, *pub_vqf, e_off]) {
            *s += v;
        }
    }
    let m = sums.map(|s| s / trials.len() as f64);
    println!("| **mean** | **{:.4}** | **{:.4}** | **{:.4}** | | **{:.4}** | |", m[0], m[1], m[2], m[3]);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    assert!((m[1] - m[2]).abs() <= 0.001, "VQF mean {:.4}° vs BROAD's {:.4}°", m[1], m[2]);
    assert!(m[3] <= 2.14, "offline VQF mean {:.4}° > 2.14°", m[3]);
}
