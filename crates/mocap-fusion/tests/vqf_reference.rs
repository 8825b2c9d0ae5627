//! VQF against the authors' implementation (PyPI `vqf` 2.1.2) on BROAD (../shared/data/broad or
//! $BROAD_DIR): the online filter (`fuse_vqf` ↔ `VQF(Ts).updateBatch`) and the offline one
//! (`offline_vqf_fixed` ↔ `offlineVQF`) within 0.01° at every sample; and their error against
//! BROAD's optical truth, the online one next to the figure BROAD publishes for VQF.
//!
//! The reference runs through tests/ref/gen_vqf_ref.py with `$MOCAP_REF_PYTHON` (else
//! `python3`), which needs vqf 2.1.2 and numpy (deploy/install-test-deps.sh). Without the data
//! or the Python package the test prints SKIPPED and passes. By default it checks three trials
//! (fast rotation, fast combined motion, a magnet; `mocap-process`'s suite checks all 15 through
//! the CLI); `BROAD_TRIALS=all` or a list of prefixes (`01,27`) chooses others.

#![cfg(feature = "csv")]

use std::path::{Path, PathBuf};
use std::process::Command;

use mocap_fusion::metrics::rmse_deg;
use mocap_fusion::{fuse_vqf, offline_vqf_fixed, read_columns, Quat, VqfOptions};

const TOL_DEG: f64 = 0.01;
const RATE_HZ: f64 = 2000.0 / 7.0;

fn python_with_vqf() -> Option<String> {
    let candidates: Vec<String> = std::env::var("MOCAP_REF_PYTHON").into_iter().chain(["python3".to_string()]).collect();
    candidates.into_iter().find(|py| {
        Command::new(py)
            .args(["-c", "import importlib.metadata as m, numpy, vqf, sys; sys.exit(0 if m.version('vqf') == '2.1.2' else 3)"])
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false)
    })
}

fn published_vqf(dir: &Path) -> Vec<(String, f64)> {
    let text = std::fs::read_to_string(dir.join("madgwick_reference.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let t = header.iter().position(|h| *h == "trial").unwrap();
    let v = header.iter().position(|h| *h == "vqf_9d_total_deg").unwrap();
    lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[t].to_string(), f[v].parse().unwrap())
        })
        .collect()
}

fn selected(trial: &str) -> bool {
    let default = "07,21,29".to_string();
    let s = std::env::var("BROAD_TRIALS").unwrap_or(default);
    s == "all" || s.split(',').any(|p| !p.trim().is_empty() && trial.starts_with(p.trim()))
}

fn quats(c: &[Vec<f64>], k: usize) -> Vec<[f64; 4]> {
    (0..c[k].len()).map(|i| [c[k][i], c[k + 1][i], c[k + 2][i], c[k + 3][i]]).collect()
}

/// Largest angle between our NWU estimates (turned to ENU) and the reference's ENU ones.
fn max_diff_deg(ours_nwu: &[[f64; 4]], theirs_enu: &[[f64; 4]]) -> f64 {
    assert_eq!(ours_nwu.len(), theirs_enu.len());
    ours_nwu.iter().zip(theirs_enu).map(|(a, b)| Quat::from(*a).nwu_to_enu().angle_to(Quat::from(*b)).to_degrees()).fold(0.0, f64::max)
}

#[test]
fn vqf_online_and_offline_match_the_authors_implementation_on_broad() {
    let Some(dir) = mocap_fusion::broad_dir() else {
        println!("SKIPPED vqf reference: BROAD data not found (set BROAD_DIR or provide ../shared/data/broad)");
        return;
    };
    let Some(py) = python_with_vqf() else {
        println!(
            "SKIPPED vqf reference: no Python with vqf 2.1.2 and numpy (set MOCAP_REF_PYTHON; \
             deploy/install-test-deps.sh builds one)"
        );
        return;
    };
    let trials: Vec<(String, f64)> = published_vqf(&dir).into_iter().filter(|(t, _)| selected(t)).collect();
    assert!(!trials.is_empty(), "BROAD_TRIALS selected no trial");
    let out = std::env::temp_dir().join(format!("mocap-fusion-vqf-ref-{}", std::process::id()));
    let prefixes: Vec<&str> = trials.iter().map(|(t, _)| t.as_str()).collect();
    let o = Command::new(&py)
        .arg(
            PathBuf::from(&*std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()))
                .join("tests/ref/gen_vqf_ref.py"),
        )
        .arg("--broad")
        .arg(&dir)
        .arg("--out")
        .arg(&out)
        .arg("--trials")
        .arg(prefixes.join(","))
        .output()
        .expect("run python");
    assert!(o.status.success(), "gen_vqf_ref.py failed:\n{}", String::from_utf8_lossy(&o.stderr));
    println!("| trial | online vs ref, max ° | offline vs ref, max ° | online RMSE ° | BROAD's VQF ° | offline RMSE ° |");
    println!("|---|---|---|---|---|---|");
    let mut failures = Vec::new();
    let (mut sum_on, mut sum_pub, mut sum_off) = (0.0, 0.0, 0.0);
    for (trial, published) in &trials {
        let names = [
            "gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z", "mag_x", "mag_y", "mag_z", "opt_qw", "opt_qx", "opt_qy", "opt_qz",
            "movement",
        ];
        let c = read_columns(dir.join(format!("{trial}.csv.gz")), &names).unwrap();
        let n = c[0].len();
        let v3 = |k: usize| -> Vec<[f64; 3]> { (0..n).map(|i| [c[k][i], c[k + 1][i], c[k + 2][i]]).collect() };
        let (gyr, acc, mag) = (v3(0), v3(3), v3(6));
        let truth = quats(&c, 9);
        let movement: Vec<bool> = c[13].iter().map(|m| *m == 1.0).collect();
        let r =
            read_columns(out.join(format!("{trial}.csv")), &["on_qw", "on_qx", "on_qy", "on_qz", "off_qw", "off_qx", "off_qy", "off_qz"])
                .unwrap();
        let (ref_on, ref_off) = (quats(&r, 0), quats(&r, 4));
        let opts = VqfOptions::new(RATE_HZ);
        let on = fuse_vqf(&gyr, &acc, Some(&mag), &opts).unwrap();
        let off = offline_vqf_fixed(&gyr, &acc, Some(&mag), &opts).unwrap();
        let (d_on, d_off) = (max_diff_deg(&on.quat, &ref_on), max_diff_deg(&off.quat, &ref_off));
        let enu = |q: &[[f64; 4]]| -> Vec<[f64; 4]> { q.iter().map(|q| Quat::from(*q).nwu_to_enu().to_array()).collect() };
        let e_on = rmse_deg(&enu(&on.quat), &truth, Some(&movement)).total_deg;
        let e_off = rmse_deg(&enu(&off.quat), &truth, Some(&movement)).total_deg;
        println!("| {trial} | {d_on:.2e} | {d_off:.2e} | {e_on:.4} | {published:.4} | {e_off:.4} |");
        if d_on.is_nan() || d_on > TOL_DEG {
            failures.push(format!("{trial}: online differs from the reference by up to {d_on}°"));
        }
        if d_off.is_nan() || d_off > TOL_DEG {
            failures.push(format!("{trial}: offline differs from offlineVQF by up to {d_off}°"));
        }
        if e_on.is_nan() || (e_on - published).abs() > 0.01 {
            failures.push(format!("{trial}: online RMSE {e_on:.4}° vs BROAD's published VQF {published:.4}°"));
        }
        sum_on += e_on;
        sum_pub += published;
        sum_off += e_off;
    }
    let k = trials.len() as f64;
    println!("| mean over {} | | | {:.4} | {:.4} | {:.4} |", trials.len(), sum_on / k, sum_pub / k, sum_off / k);
    std::fs::remove_dir_all(&out).ok();
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
