//! Ellipsoid fit on synthetic figure-8 data with known hard- and soft-iron distortion.

use mocap_magcal::{c_header, fit, fit_file, Error, FitError, MagCal};

/// The earth field (50 µT) seen by a sensor waved in a figure 8: the field direction in the
/// sensor frame sweeps a Lissajous path over the whole sphere.
fn figure8(n: usize) -> Vec<[f64; 3]> {
    (0..n)
        .map(|i| {
            let t = i as f64 / n as f64 * 2.0 * std::f64::consts::PI * 7.0;
            let lat = 1.4 * (2.0 * t).sin() * (0.13 * t).cos();
            let lon = t + 0.8 * (0.37 * t).sin();
            [50.0 * lat.cos() * lon.cos(), 50.0 * lat.cos() * lon.sin(), 50.0 * lat.sin()]
        })
        .collect()
}

/// Hard iron [12, −30, 7] µT; soft iron: scale 0.8–1.25 with 10–15 % cross terms.
fn distort(m: &[f64; 3]) -> [f64; 3] {
    let s = [[1.25, 0.12, -0.07], [0.12, 0.85, 0.15], [-0.07, 0.15, 1.05]];
    let h = [12.0, -30.0, 7.0];
    let mut o = [0.0; 3];
    for r in 0..3 {
        o[r] = s[r][0] * m[0] + s[r][1] * m[1] + s[r][2] * m[2] + h[r];
    }
    o
}

fn spread(cal: &MagCal, raw: &[[f64; 3]]) -> (f64, f64) {
    let mags: Vec<f64> = raw
        .iter()
        .map(|m| {
            let v = cal.apply(*m);
            (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
        })
        .collect();
    let mean = mags.iter().sum::<f64>() / mags.len() as f64;
    let lo = mags.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = mags.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    ((hi - lo) / mean, mean)
}

#[test]
fn noise_free_distortion_is_removed() {
    let raw: Vec<[f64; 3]> = figure8(1500).iter().map(distort).collect();
    let raw_spread = spread(&MagCal::identity(), &raw).0;
    let cal = fit(&raw).unwrap();
    let (s, mean) = spread(&cal, &raw);
    println!("raw spread {:.1} %, corrected {:.6} %, field {mean:.3}", raw_spread * 100.0, s * 100.0);
    assert!(raw_spread > 0.3, "the test data should be badly distorted");
    assert!(s <= 1e-6, "spread after calibration {s}");
    for (a, b) in cal.offset.iter().zip([12.0, -30.0, 7.0]) {
        assert!((a - b).abs() < 1e-6, "offset {:?}", cal.offset);
    }
    // The corrected field is 50 µT times det(S)^(-1/3)... i.e. a sphere of the axes' mean radius.
    assert!((cal.field - mean).abs() < 1e-6 * mean);
}

#[test]
fn realistic_noise_spread_within_one_percent() {
    let mut r = mocap_fusion::synth::SplitMix64::new(7);
    // AK8963: 0.15 µT/LSB, noise ~0.3 µT rms.
    let raw: Vec<[f64; 3]> = figure8(1200)
        .iter()
        .map(|m| {
            let d = distort(m);
            [d[0] + 0.3 * r.normal(), d[1] + 0.3 * r.normal(), d[2] + 0.3 * r.normal()]
        })
        .collect();
    let cal = fit(&raw).unwrap();
    let (range, _) = spread(&cal, &raw);
    println!(
        "noisy: spread std/mean {:.3} % (raw {:.1} %), (max-min)/mean {:.3} %",
        cal.spread_rel_std * 100.0,
        cal.raw_rel_std * 100.0,
        range * 100.0
    );
    assert!(cal.spread_rel_std <= 0.01, "{cal:?}");
    // On fresh noise-free data of the same distortion the fitted correction is within 1 %.
    let clean: Vec<[f64; 3]> = figure8(997).iter().map(distort).collect();
    let (s, _) = spread(&cal, &clean);
    assert!(s <= 0.01, "(max-min)/mean on clean data {s}");
}

#[test]
fn degenerate_motion_is_refused() {
    // Rotation about one axis only: the samples lie on a circle.
    let flat: Vec<[f64; 3]> = (0..200).map(|i| (i as f64 * 0.05).sin_cos()).map(|(s, c)| [30.0 * c + 5.0, 30.0 * s, 20.0]).collect();
    match fit(&flat) {
        Err(FitError::NotAnEllipsoid(_)) => {}
        other => panic!("{other:?}"),
    }
    assert!(matches!(fit(&flat[..10]), Err(FitError::TooFewSamples(10))));
}

#[test]
fn header_has_both_sensors_and_parses_as_c_numbers() {
    let raw: Vec<[f64; 3]> = figure8(600).iter().map(distort).collect();
    let cal = fit(&raw).unwrap();
    let h = cal.to_c_header();
    for k in ["MAG_CAL_0_OFFSET", "MAG_CAL_0_SOFT", "MAG_CAL_1_OFFSET", "MAG_CAL_1_SOFT", "#endif"] {
        assert!(h.contains(k), "{h}");
    }
    let two = c_header([&cal, &MagCal::identity()]);
    assert!(two.contains("#define MAG_CAL_1_OFFSET { 0.000000000e0f, 0.000000000e0f, 0.000000000e0f }"), "{two}");
}

#[test]
fn files_and_their_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("raw.csv");
    let raw: Vec<[f64; 3]> = figure8(400).iter().map(distort).collect();
    let mut text = String::from("t,mag_z,mag_x,other,mag_y\n# comment\n");
    for (i, m) in raw.iter().enumerate() {
        text.push_str(&format!("{i},{},{},x,{}\n", m[2], m[0], m[1]));
    }
    std::fs::write(&p, &text).unwrap();
    let cal = fit_file(&p).unwrap();
    assert!(cal.spread_rel_range < 1e-6);

    let bad = |body: &str| {
        std::fs::write(&p, body).unwrap();
        fit_file(&p).unwrap_err()
    };
    let e = bad("mag_x,mag_y\n1,2\n");
    assert!(matches!(e, Error::MissingColumn { line: 1, column: "mag_z", .. }), "{e}");
    let e = bad("mag_x,mag_y,mag_z\n1,2,3\n4,five,6\n");
    assert!(matches!(e, Error::BadValue { line: 3, column: 2, .. }), "{e}");
    assert!(e.to_string().contains("raw.csv:3: column 2 (mag_y): `five`"), "{e}");
    let e = bad("mag_x,mag_y,mag_z\n1,2,3\n4,5\n");
    assert!(matches!(e, Error::FieldCount { line: 3, expected: 3, got: 2, .. }), "{e}");
    let e = bad("mag_x,mag_y,mag_z\n1,2,nan\n");
    assert!(matches!(e, Error::BadValue { line: 2, column: 3, .. }), "{e}");
    let e = bad("");
    assert!(matches!(e, Error::Empty { .. }), "{e}");
    let e = bad("mag_x,mag_y,mag_z\n1,2,3\n");
    assert!(matches!(e, Error::Fit { source: FitError::TooFewSamples(1), .. }), "{e}");
    let e = fit_file(dir.path().join("missing.csv")).unwrap_err();
    assert!(matches!(e, Error::Io { .. }) && e.to_string().contains("missing.csv"), "{e}");
}
