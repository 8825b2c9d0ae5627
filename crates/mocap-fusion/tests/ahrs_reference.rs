//! Paper-correct mode (f64) against PyPI `ahrs` 0.4.0 `ahrs.filters.Madgwick`: ≤ 1e-9 per
//! quaternion component on every row of every case.
//!
//! Always: the committed golden files in tests/ref/ (made by tests/ref/gen_ahrs_ref.py).
//! Also, when a Python with ahrs 0.4.0 is available (`$AHRS_PYTHON`, else `python3`): the
//! script is re-run into a temporary directory, the fresh files are compared with the committed
//! ones and checked the same way. Otherwise that part is skipped with a printed message.
//!
//! The ahrs quirks are mirrored, not inherited: rows whose gyro is exactly zero are expected to
//! leave q unchanged (ahrs returns early; our filter would apply the accelerometer correction),
//! and row 0 is the initial state (ahrs's batch mode does not update with sample 0).

use std::path::{Path, PathBuf};
use std::process::Command;

use mocap_fusion::{read_columns, Madgwick, Mode, Quat, UpdateKind};

const TOL: f64 = 1e-9;

fn ref_dir() -> PathBuf {
    PathBuf::from(&*std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into())).join("tests/ref")
}

struct Case {
    name: String,
    marg: bool,
    beta: f64,
}

fn read_cases(dir: &Path) -> Vec<Case> {
    let text = std::fs::read_to_string(dir.join("cases.csv")).expect("cases.csv");
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("case,kind,beta"));
    lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 3, "{l}");
            let marg = match f[1] {
                "marg" => true,
                "imu" => false,
                k => panic!("unknown kind {k}"),
            };
            Case { name: f[0].to_string(), marg, beta: f[2].parse().unwrap() }
        })
        .collect()
}

#[derive(Default, Debug)]
struct Summary {
    rows: usize,
    max_err: f64,
    zero_gyro_rows: usize,
    imu_fallback_rows: usize,
    gyro_only_rows: usize,
    total_rotation_deg: f64,
}

fn check_case(dir: &Path, case: &Case) -> Summary {
    let path = dir.join(format!("{}.csv", case.name));
    let mut names = vec!["dt", "gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z"];
    if case.marg {
        names.extend(["mag_x", "mag_y", "mag_z"]);
    }
    names.extend(["qw", "qx", "qy", "qz"]);
    let c = read_columns(&path, &names).unwrap_or_else(|e| panic!("{e}"));
    let n = c[0].len();
    assert!(n > 100, "{}: only {n} rows", case.name);
    let qcol = names.len() - 4;
    let q_ref = |i: usize| [c[qcol][i], c[qcol + 1][i], c[qcol + 2][i], c[qcol + 3][i]];
    let v3 = |k: usize, i: usize| [c[k][i], c[k + 1][i], c[k + 2][i]];

    let mut f = Madgwick::<f64>::new(case.beta, Mode::Paper);
    f.set_quaternion_raw(Quat::from(q_ref(0)));
    let mut s = Summary::default();
    #[allow(clippy::needless_range_loop)]
    for i in 1..n {
        let gyr = v3(1, i);
        let acc = v3(4, i);
        let dt = c[0][i];
        if gyr == [0.0, 0.0, 0.0] {
            s.zero_gyro_rows += 1; // ahrs: q unchanged
        } else {
            let k = if case.marg { f.update_marg(gyr, acc, v3(7, i), dt) } else { f.update_imu(gyr, acc, dt) };
            match k {
                UpdateKind::Imu if case.marg => s.imu_fallback_rows += 1,
                UpdateKind::GyroOnly => s.gyro_only_rows += 1,
                UpdateKind::Skipped(w) => panic!("{}: row {i} skipped ({w:?})", case.name),
                _ => {}
            }
        }
        let ours = f.quaternion().to_array();
        let theirs = q_ref(i);
        for k in 0..4 {
            let e = (ours[k] - theirs[k]).abs();
            s.max_err = s.max_err.max(e);
            assert!(
                e <= TOL,
                "{}: row {} (line {}), component {}: ours {:?} vs ahrs {:?} (|Δ| = {:e})",
                case.name,
                i,
                i + 2,
                k,
                ours,
                theirs,
                e
            );
        }
        s.total_rotation_deg += Quat::from(q_ref(i - 1)).angle_to(Quat::from(theirs)).to_degrees();
        s.rows += 1;
    }
    s
}

fn check_dir(dir: &Path, label: &str) {
    let cases = read_cases(dir);
    assert!(cases.len() >= 4, "expected at least 4 cases");
    let (mut any_imu, mut any_marg) = (false, false);
    for case in &cases {
        let s = check_case(dir, case);
        println!("{label} {:<16} {:?}", case.name, s);
        // The reference data must exercise the motion and the special rows it claims to.
        assert!(s.total_rotation_deg > 30.0, "{}: hardly any motion", case.name);
        assert!(s.zero_gyro_rows >= 1, "{}: no zero-gyro row", case.name);
        if case.name.ends_with("_step") || case.name.contains("_step_") {
            assert!(s.gyro_only_rows >= 1, "{}: no zero-accelerometer row", case.name);
            if case.marg {
                assert!(s.imu_fallback_rows >= 1, "{}: no zero-magnetometer row", case.name);
            }
        }
        any_imu |= !case.marg;
        any_marg |= case.marg;
    }
    assert!(any_imu && any_marg);
}

#[test]
fn matches_committed_ahrs_reference() {
    check_dir(&ref_dir(), "committed");
}

fn python_with_ahrs() -> Option<String> {
    let candidates: Vec<String> = std::env::var("AHRS_PYTHON").into_iter().chain(["python3".to_string()]).collect();
    for py in candidates {
        let ok = Command::new(&py)
            .args(["-c", "import ahrs, numpy, sys; sys.exit(0 if ahrs.__version__ == '0.4.0' else 3)"])
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false);
        if ok {
            return Some(py);
        }
    }
    None
}

fn read_numbers(path: &Path) -> Vec<Vec<f64>> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|v| v.parse::<f64>().unwrap_or(f64::NAN)).collect())
        .collect()
}

#[test]
fn matches_freshly_generated_ahrs_reference() {
    let Some(py) = python_with_ahrs() else {
        println!(
            "SKIPPED matches_freshly_generated_ahrs_reference: no Python with ahrs 0.4.0 (set AHRS_PYTHON, e.g. \
             after `python3 -m venv /work/venv-ahrs && /work/venv-ahrs/bin/pip install ahrs==0.4.0 numpy`); \
             the committed reference was still checked"
        );
        return;
    };
    let out = std::env::temp_dir().join(format!("mocap-fusion-ahrs-{}", std::process::id()));
    let script = ref_dir().join("gen_ahrs_ref.py");
    let o = Command::new(&py).arg(&script).arg("--out").arg(&out).output().expect("run python");
    assert!(
        o.status.success(),
        "{} failed:\n{}\n{}",
        script.display(),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    println!("{}", String::from_utf8_lossy(&o.stdout).trim());
    check_dir(&out, "fresh");
    // The committed files are what the script makes (to 1e-12: another numpy/libm build may
    // differ in the last bits).
    for case in read_cases(&ref_dir()) {
        let a = read_numbers(&ref_dir().join(format!("{}.csv", case.name)));
        let b = read_numbers(&out.join(format!("{}.csv", case.name)));
        assert_eq!(a.len(), b.len(), "{}: row count differs from the committed file", case.name);
        for (i, (ra, rb)) in a.iter().zip(&b).enumerate() {
            assert_eq!(ra.len(), rb.len());
            for (x, y) in ra.iter().zip(rb) {
                assert!((x - y).abs() <= 1e-12, "{}: row {} differs from the committed file: {x} vs {y}", case.name, i + 1);
            }
        }
    }
    std::fs::remove_dir_all(&out).ok();
}
