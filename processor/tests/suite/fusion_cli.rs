//! `mocap-process fuse` and `mocap-process magcal` through the real binary.

use std::process::Command;

use mocap_fusion::{ImuSynth, Quat, SynthConfig};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mocap-process"))
}

#[test]
fn fuse_writes_one_quaternion_per_row_and_tracks_a_turn() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("raw.csv");
    // 20 s at 100 Hz: level, turning about up at 18°/s, with MPU-9250-like noise; an extra column.
    let mut synth = ImuSynth::new(SynthConfig::mpu9250(), 3);
    let mut text = String::from("t,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n");
    let q_at = |t: f64| Quat::from_axis_angle([0.0, 0.0, 1.0], (18.0f64 * t).to_radians());
    let n = 2000;
    for k in 0..n {
        let t = k as f64 / 100.0;
        let raw = synth.sample(q_at(t - 0.01), q_at(t), 0.01);
        text.push_str(&format!(
            "{t},{},{},{},{},{},{},{},{},{}\n",
            raw.gyr[0], raw.gyr[1], raw.gyr[2], raw.acc[0], raw.acc[1], raw.acc[2], raw.mag[0], raw.mag[1], raw.mag[2]
        ));
    }
    std::fs::write(&input, text).unwrap();
    let out = dir.path().join("q.csv");
    let o = bin().args(["fuse", input.to_str().unwrap(), "-o", out.to_str().unwrap(), "--rate", "100", "--beta", "0.1"]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows: Vec<String> = std::fs::read_to_string(&out).unwrap().lines().map(String::from).collect();
    assert_eq!(rows[0], "qw,qx,qy,qz");
    assert_eq!(rows.len(), n + 1, "one quaternion per input row");
    // The last estimate is within a few degrees of the true heading.
    let v: Vec<f64> = rows[n].split(',').map(|x| x.parse().unwrap()).collect();
    let est = Quat::new(v[0], v[1], v[2], v[3]);
    let err = est.angle_to(q_at((n - 1) as f64 / 100.0)).to_degrees();
    assert!(err < 3.0, "final error {err:.2}°");
    // Malformed input is named.
    std::fs::write(&input, "gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n1,2,3,4,5,six,7,8,9\n").unwrap();
    let o = bin().args(["fuse", input.to_str().unwrap(), "-o", out.to_str().unwrap(), "--rate", "100"]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("raw.csv") && e.contains("acc_z"), "{e}");
    let o = bin().args(["fuse", input.to_str().unwrap(), "-o", out.to_str().unwrap(), "--rate", "-1"]).output().unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--rate"));
}

#[test]
fn magcal_writes_a_header_that_undoes_the_distortion() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("mag.csv");
    // A 50 µT field seen through hard iron (12, −7, 20) and a soft-iron stretch, over many directions.
    let mut text = String::from("mag_x,mag_y,mag_z\n");
    let mut k = 0u32;
    for a in 0..36 {
        for b in 1..18 {
            let (az, el) = ((a * 10) as f64, (b * 10 - 90) as f64);
            let (az, el) = (az.to_radians(), el.to_radians());
            let f = [50.0 * el.cos() * az.cos(), 50.0 * el.cos() * az.sin(), 50.0 * el.sin()];
            let d = [1.2 * f[0] + 0.1 * f[1] + 12.0, 0.9 * f[1] - 7.0, 1.05 * f[2] + 0.05 * f[0] + 20.0];
            text.push_str(&format!("{},{},{}\n", d[0], d[1], d[2]));
            k += 1;
        }
    }
    assert!(k > 500);
    std::fs::write(&input, text).unwrap();
    let out = dir.path().join("mag_cal.h");
    let o = bin().args(["magcal", input.to_str().unwrap(), "-o", out.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let h = std::fs::read_to_string(&out).unwrap();
    assert!(h.contains("OFFSET") || h.contains("offset"), "{h}");
    let cal = mocap_magcal::fit_file(&input).unwrap();
    assert!(
        (cal.offset[0] - 12.0).abs() < 0.5 && (cal.offset[1] + 7.0).abs() < 0.5 && (cal.offset[2] - 20.0).abs() < 0.5,
        "{:?}",
        cal.offset
    );
    std::fs::write(&input, "mag_x,mag_y\n1,2\n").unwrap();
    let o = bin().args(["magcal", input.to_str().unwrap(), "-o", out.to_str().unwrap()]).output().unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("mag_z"), "{}", String::from_utf8_lossy(&o.stderr));
}

/// A synthetic 9-axis log: 20 s at 100 Hz, level, turning about up at 18°/s, MPU-9250-like noise.
fn turning_log(path: &std::path::Path) -> (usize, impl Fn(f64) -> Quat<f64>) {
    let mut synth = ImuSynth::new(SynthConfig::mpu9250(), 3);
    let mut text = String::from("t,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n");
    let q_at = |t: f64| Quat::from_axis_angle([0.0, 0.0, 1.0], (18.0f64 * t).to_radians());
    let n = 2000;
    for k in 0..n {
        let t = k as f64 / 100.0;
        let raw = synth.sample(q_at(t - 0.01), q_at(t), 0.01);
        text.push_str(&format!(
            "{t},{},{},{},{},{},{},{},{},{}\n",
            raw.gyr[0], raw.gyr[1], raw.gyr[2], raw.acc[0], raw.acc[1], raw.acc[2], raw.mag[0], raw.mag[1], raw.mag[2]
        ));
    }
    std::fs::write(path, text).unwrap();
    (n, q_at)
}

#[test]
fn fuse_filter_vqf_and_vqf_offline_track_a_turn() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("raw.csv");
    let (n, q_at) = turning_log(&input);
    let out = dir.path().join("q.csv");
    for filter in ["vqf", "vqf-offline"] {
        let o = bin()
            .args(["fuse", input.to_str().unwrap(), "-o", out.to_str().unwrap(), "--rate", "100", "--filter", filter])
            .output()
            .unwrap();
        assert!(o.status.success(), "{filter}: {}", String::from_utf8_lossy(&o.stderr));
        assert!(String::from_utf8_lossy(&o.stderr).contains("9D"), "{}", String::from_utf8_lossy(&o.stderr));
        let q = mocap_fusion::read_quaternions(&out).unwrap();
        assert_eq!(q.len(), n, "one quaternion per input row");
        // Within 2.5° over the last half (the synthetic sensor has accelerometer and magnetometer
        // biases the filter cannot see; VQF's heading gain needs a few seconds).
        let worst = (n / 2..n).map(|i| Quat::from(q[i]).angle_to(q_at(i as f64 / 100.0)).to_degrees()).fold(0.0, f64::max);
        assert!(worst < 2.5, "{filter}: worst error over the last 10 s {worst:.2}°");
        // The same file through the library gives the same numbers.
        let log = mocap_fusion::read_imu_csv(&input, true).unwrap();
        let opts = mocap_fusion::VqfOptions::new(100.0);
        let lib = if filter == "vqf" {
            mocap_fusion::fuse_vqf(&log.gyr, &log.acc, log.mag.as_deref(), &opts).unwrap().quat
        } else {
            mocap_fusion::offline_vqf_fixed(&log.gyr, &log.acc, log.mag.as_deref(), &opts).unwrap().quat
        };
        assert_eq!(q, lib);
        // --imu: 6D, the magnetometer columns not needed.
        let o = bin()
            .args(["fuse", input.to_str().unwrap(), "-o", out.to_str().unwrap(), "--rate", "100", "--filter", filter, "--imu"])
            .output()
            .unwrap();
        assert!(o.status.success() && String::from_utf8_lossy(&o.stderr).contains("6D"));
    }
    // The default is still Madgwick: identical output with and without --filter madgwick.
    let a = dir.path().join("a.csv");
    let b = dir.path().join("b.csv");
    let o = bin().args(["fuse", input.to_str().unwrap(), "-o", a.to_str().unwrap(), "--rate", "100"]).output().unwrap();
    assert!(o.status.success());
    let o = bin()
        .args(["fuse", input.to_str().unwrap(), "-o", b.to_str().unwrap(), "--rate", "100", "--filter", "madgwick", "--beta", "0.1"])
        .output()
        .unwrap();
    assert!(o.status.success());
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

#[test]
fn fuse_filter_bad_input_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("raw.csv");
    let _ = turning_log(&input);
    let out = dir.path().join("q.csv");
    let run = |extra: &[&str]| {
        let mut args = vec!["fuse", input.to_str().unwrap(), "-o", out.to_str().unwrap()];
        args.extend_from_slice(extra);
        let o = bin().args(&args).output().unwrap();
        (o.status.success(), String::from_utf8_lossy(&o.stderr).to_string())
    };
    for (extra, want) in [
        (&["--rate", "100", "--filter", "kalman"][..], "kalman"),
        (&["--rate", "100", "--filter", "vqf", "--beta", "0.2"][..], "--beta"),
        (&["--rate", "100", "--filter", "vqf-offline", "--xio"][..], "--xio"),
        (&["--rate", "0", "--filter", "vqf"][..], "--rate"),
        (&["--rate", "nan", "--filter", "vqf-offline"][..], "--rate"),
    ] {
        let (ok, e) = run(extra);
        assert!(!ok && e.contains(want), "{extra:?}: {e}");
        assert!(!e.contains("panicked"), "{e}");
    }
    // A bad number, a missing column, a short line: the file, the line and the column are named.
    for (text, want) in [
        ("gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n1,2,3,4,5,six,7,8,9\n", vec!["raw.csv", "line 2", "acc_z"]),
        ("gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y\n1,2,3,4,5,6,7,8\n", vec!["raw.csv", "mag_z"]),
        ("gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n1,2,3,4,5,6,7,8,9\n1,2,3\n", vec!["raw.csv", "line 3"]),
        ("", vec!["raw.csv", "empty"]),
    ] {
        std::fs::write(&input, text).unwrap();
        for filter in ["vqf", "vqf-offline"] {
            let (ok, e) = run(&["--rate", "100", "--filter", filter]);
            assert!(!ok && want.iter().all(|w| e.contains(w)), "{filter} {text:?}: {e}");
        }
    }
    // NaN and zero rows are skipped and counted, never written as NaN.
    std::fs::write(
        &input,
        "gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n0,0,0.1,0,0,9.8,20,0,-40\nnan,0,0,0,0,9.8,20,0,-40\n\
         0,0,0.1,0,0,0,20,0,-40\n0,0,0.1,0,0,9.8,inf,0,-40\n0,0,0.1,0,0,9.8,20,0,-40\n",
    )
    .unwrap();
    for filter in ["vqf", "vqf-offline"] {
        let (ok, e) = run(&["--rate", "100", "--filter", filter]);
        assert!(ok, "{e}");
        assert!(e.contains("skipped 1 rows") && e.contains("accelerometer unusable on 1") && e.contains("magnetometer on 1"), "{e}");
        let q = mocap_fusion::read_quaternions(&out).unwrap();
        assert_eq!(q.len(), 5);
        assert!(q.iter().flatten().all(|v| v.is_finite()), "{q:?}");
    }
}
