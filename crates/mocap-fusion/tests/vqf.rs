//! VQF (online and offline) on synthetic data with known truth, and the sample-period handling
//! against the filter run at the true rate.

use mocap_fusion::synth::{DEFAULT_FIELD_NWU, STANDARD_GRAVITY};
use mocap_fusion::{
    offline_vqf, offline_vqf_fixed, ImuSynth, MagInput, OfflineInput, PeriodTracking, Quat, SamplePeriods, SynthConfig, Vec3, Vqf,
    VqfOptions,
};

fn deg(q: Quat<f64>, r: Quat<f64>) -> f64 {
    q.angle_to(r).to_degrees()
}

/// Inclination error (angle between the estimated and the true "up" in the sensor frame), °.
fn incl_deg(q: Quat<f64>, truth: Quat<f64>) -> f64 {
    let a = q.rotate_inverse([0.0, 0.0, 1.0]);
    let b = truth.rotate_inverse([0.0, 0.0, 1.0]);
    let d = (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).clamp(-1.0, 1.0);
    d.acos().to_degrees()
}

/// Samples of a synthetic sensor following `truth` at `hz` for `secs`: (gyr, acc, mag, truth).
type Recording = (Vec<Vec3<f64>>, Vec<Vec3<f64>>, Vec<Vec3<f64>>, Vec<Quat<f64>>);

fn record(cfg: SynthConfig, seed: u64, truth: impl Fn(f64) -> Quat<f64>, secs: f64, hz: f64) -> Recording {
    let mut syn = ImuSynth::new(cfg, seed);
    let dt = 1.0 / hz;
    let n = (secs * hz).round() as usize;
    let (mut g, mut a, mut m, mut t) = (vec![], vec![], vec![], vec![]);
    let mut q_prev = truth(0.0);
    for i in 1..=n {
        let q_now = truth(i as f64 * dt);
        let s = syn.sample(q_prev, q_now, dt);
        g.push(s.gyr);
        a.push(s.acc);
        m.push(s.mag);
        t.push(q_now);
        q_prev = q_now;
    }
    (g, a, m, t)
}

#[test]
fn gravity_gives_roll_and_pitch_and_the_field_gives_heading_in_nwu() {
    // Includes exactly upside down (roll 180°): vqf-rs's start-up step for an accelerometer
    // within 0.0001° of straight down differs from the C++ reference ([0,1,0,1] instead of
    // [0,1,0,0]); the next sample corrects it, as this case shows.
    for (roll, pitch, yaw) in
        [(30.0f64, 0.0f64, 0.0f64), (0.0, -40.0, 40.0), (-120.0, 25.0, -100.0), (170.0, -70.0, 10.0), (180.0, 0.0, 0.0)]
    {
        let q_true = Quat::from_euler_zyx(roll.to_radians(), pitch.to_radians(), yaw.to_radians());
        let (g, a, m, _) = record(SynthConfig::ideal(), 1, |_| q_true, 20.0, 100.0);
        let mut f6 = Vqf::new(SamplePeriods::uniform(0.01)).unwrap();
        let mut f9 = Vqf::new(SamplePeriods::uniform(0.01)).unwrap();
        for i in 0..g.len() {
            f6.update(g[i], a[i], MagInput::None, None);
            f9.update(g[i], a[i], MagInput::Fresh(m[i]), None);
            assert!(f9.quaternion().is_finite());
        }
        let e6 = incl_deg(f6.quaternion(), q_true);
        let e9 = deg(f9.quaternion(), q_true);
        assert!(e6 < 0.01, "roll {roll} pitch {pitch}: 6D inclination off by {e6}°");
        assert!(e9 < 0.01, "roll {roll} pitch {pitch} yaw {yaw}: 9D off by {e9}°");
        assert!(f9.rest_detected(), "a still sensor is at rest");
    }
    // Sign check: a level sensor turned +40° about up (counter-clockwise seen from above) has
    // its x axis 40° west of north: NWU yaw +40°.
    let q_true = Quat::from_axis_angle([0.0, 0.0, 1.0], 40f64.to_radians());
    let mag = q_true.rotate_inverse(DEFAULT_FIELD_NWU);
    let acc = q_true.rotate_inverse([0.0, 0.0, STANDARD_GRAVITY]);
    let mut f = Vqf::new(SamplePeriods::uniform(0.01)).unwrap();
    for _ in 0..1000 {
        f.update([0.0; 3], acc, MagInput::Fresh(mag), None);
    }
    let x = f.quaternion().rotate([1.0, 0.0, 0.0]);
    let yaw = x[1].atan2(x[0]).to_degrees();
    assert!((yaw - 40.0).abs() < 0.01, "yaw {yaw}");
}

#[test]
fn a_constant_rate_is_integrated() {
    // 90 °/s about up for 8 s, and then 45 °/s about the sensor's x axis: the gyro carries the
    // orientation, the accelerometer and magnetometer agree with it (ideal sensor).
    let w = 90f64.to_radians();
    for (axis, rate) in [([0.0, 0.0, 1.0], w), ([1.0, 0.0, 0.0], 0.5 * w)] {
        let truth = |t: f64| Quat::from_axis_angle(axis, rate * t);
        let (g, a, m, tq) = record(SynthConfig::ideal(), 2, truth, 8.0, 200.0);
        let mut f = Vqf::new(SamplePeriods::uniform(0.005)).unwrap();
        let mut worst = 0.0f64;
        for i in 0..g.len() {
            f.update(g[i], a[i], MagInput::Fresh(m[i]), None);
            if i > 200 {
                worst = worst.max(deg(f.quaternion(), tq[i]));
            }
        }
        assert!(worst < 0.05, "axis {axis:?}: worst {worst}°");
    }
    // Gyro only (no accelerometer, no magnetometer update): pure integration of 90 °/s.
    let mut f = Vqf::new(SamplePeriods::uniform(0.005)).unwrap();
    for _ in 0..200 {
        f.update([0.0, 0.0, w], [0.0; 3], MagInput::None, None);
    }
    let turned = deg(f.quaternion(), Vqf::new(SamplePeriods::uniform(0.005)).unwrap().quaternion());
    assert!((turned - 90.0).abs() < 1e-9, "{turned}");
    assert_eq!(f.stats().acc_unusable, 200);
}

#[test]
fn gyro_bias_converges_at_rest() {
    // MPU-9250-like noise and gyro bias; no accelerometer/magnetometer bias, so that the
    // orientation check below sees the gyro bias alone.
    let cfg = SynthConfig {
        gyr_bias_drift: 0.0,
        acc_bias: [0.0; 3],
        mag_bias: [0.0; 3],
        acc_bias_drift: 0.0,
        mag_bias_drift: 0.0,
        ..SynthConfig::mpu9250()
    };
    let true_bias = cfg.gyr_bias;
    let q_true = Quat::from_euler_zyx(0.3, -0.2, 1.0);
    let (g, a, m, _) = record(cfg, 3, |_| q_true, 60.0, 200.0);
    let mut f = Vqf::new(SamplePeriods::uniform(0.005)).unwrap();
    let sigma0 = f.bias().sigma_rad_s;
    let mut rest_from = None;
    for i in 0..g.len() {
        f.update(g[i], a[i], MagInput::Fresh(m[i]), None);
        if rest_from.is_none() && f.rest_detected() {
            rest_from = Some(i as f64 * 0.005);
        }
    }
    let t_rest = rest_from.expect("rest detected");
    assert!((1.4..3.0).contains(&t_rest), "rest after {t_rest} s (VQF needs 1.5 s)");
    let b = f.bias();
    for k in 0..3 {
        let err = (b.rad_s[k] - true_bias[k]).to_degrees().abs();
        assert!(err < 0.01, "axis {k}: bias {:?} °/s vs true {:?}", b.deg_s(), true_bias.map(f64::to_degrees));
    }
    assert!(b.sigma_rad_s < 0.2 * sigma0, "σ {} → {}", sigma0, b.sigma_rad_s);
    // The estimate is used: a still sensor with a 0.3 °/s bias does not turn.
    assert!(deg(f.quaternion(), q_true) < 0.5, "{}", deg(f.quaternion(), q_true));
}

#[test]
fn offline_is_at_least_as_good_as_online_and_never_nan() {
    // Slow wobble plus a turn, realistic noise and bias, 40 s at 100 Hz.
    let truth = |t: f64| Quat::from_axis_angle([0.0, 0.0, 1.0], 0.4 * t) * Quat::from_axis_angle([1.0, 0.0, 0.0], 0.5 * (0.7 * t).sin());
    let (g, a, m, tq) = record(SynthConfig::mpu9250(), 4, truth, 40.0, 100.0);
    let opts = VqfOptions::new(100.0);
    let on = mocap_fusion::fuse_vqf(&g, &a, Some(&m), &opts).unwrap();
    let off = offline_vqf_fixed(&g, &a, Some(&m), &opts).unwrap();
    let rms = |q: &[[f64; 4]]| {
        let s: f64 = (500..q.len()).map(|i| deg(Quat::from(q[i]), tq[i]).powi(2)).sum();
        (s / (q.len() - 500) as f64).sqrt()
    };
    let (e_on, e_off) = (rms(&on.quat), rms(&off.quat));
    assert!(e_off <= e_on + 0.05 && e_off < 1.0, "online {e_on}°, offline {e_off}°");
    // Bad rows: NaN gyro, zero accelerometer, NaN magnetometer, a zero Δt.
    let (mut g2, mut a2, mut m2) = (g.clone(), a.clone(), m.clone());
    let mut dt = vec![0.01; g.len()];
    g2[100] = [f64::NAN; 3];
    a2[200] = [0.0; 3];
    m2[300] = [f64::NAN, 0.0, 0.0];
    dt[400] = 0.0;
    let off2 = offline_vqf(&OfflineInput { gyr: &g2, acc: &a2, mag: Some(&m2), mag_fresh: None, dt: Some(&dt) }, &opts).unwrap();
    assert!(off2.quat.iter().flatten().all(|v| v.is_finite()));
    assert!(off2.bias.iter().flatten().all(|v| v.is_finite()));
    assert_eq!(off2.stats.skipped_bad_gyro, 1);
    assert_eq!(off2.stats.skipped_bad_dt, 1);
    assert_eq!(off2.stats.acc_unusable, 1);
    assert_eq!(off2.stats.mag_unusable, 1);
    assert!(rms(&off2.quat) < e_off + 0.05, "{} vs {e_off}", rms(&off2.quat));
    // The magnetometer on every other row only (100 Hz gyro, 50 Hz magnetometer).
    let fresh: Vec<bool> = (0..g.len()).map(|i| i % 2 == 0).collect();
    let mut o = opts;
    o.mag_ts = Some(0.02);
    let off3 = offline_vqf(&OfflineInput { gyr: &g, acc: &a, mag: Some(&m), mag_fresh: Some(&fresh), dt: None }, &o).unwrap();
    assert!(rms(&off3.quat) < e_off + 0.1, "{} vs {e_off}", rms(&off3.quat));
}

/// The orientation error of `f` against `reference`, both run over the same samples; `feed`
/// gives what `f` is fed per sample (gyro, Δt). Returns (max, mean) in degrees and whether
/// every quaternion was bit-identical.
fn compare_runs(
    g: &[Vec3<f64>],
    a: &[Vec3<f64>],
    m: &[Vec3<f64>],
    reference: &mut Vqf,
    f: &mut Vqf,
    mut feed: impl FnMut(&mut Vqf, usize, Vec3<f64>) -> (Vec3<f64>, Option<f64>),
) -> (f64, f64, bool) {
    let (mut worst, mut sum, mut same) = (0.0f64, 0.0, true);
    for i in 0..g.len() {
        reference.update(g[i], a[i], MagInput::Fresh(m[i]), None);
        let (gi, dt) = feed(f, i, g[i]);
        f.update(gi, a[i], MagInput::Fresh(m[i]), dt);
        let e = deg(f.quaternion(), reference.quaternion());
        same &= f.quaternion() == reference.quaternion();
        worst = worst.max(e);
        sum += e;
    }
    (worst, sum / g.len() as f64, same)
}

/// A unit whose real period is `ts_true` while the filter is built with a period off by
/// `ratio`; the reference is the filter built with the true period (vqf-rs, bit-identical to
/// the authors' VQF: tests/vqf_reference.rs).
fn drift_case(name: &str, g: &[Vec3<f64>], a: &[Vec3<f64>], m: &[Vec3<f64>], ts_true: f64, ratios: &[f64]) {
    for &ratio in ratios {
        let ts_nom = ts_true * ratio;
        let reference = || Vqf::new(SamplePeriods::uniform(ts_true)).unwrap();
        let nominal = || Vqf::new(SamplePeriods::uniform(ts_nom)).unwrap();
        let untracked = || {
            let mut f = nominal();
            f.set_period_tracking(PeriodTracking { enabled: false, ..Default::default() });
            f
        };
        let ignored = compare_runs(g, a, m, &mut reference(), &mut nominal(), |_, _, g| (g, None));
        let scaled = compare_runs(g, a, m, &mut reference(), &mut nominal(), |_, _, g| (g.map(|v| v * ts_true / ts_nom), None));
        let integrated = compare_runs(g, a, m, &mut reference(), &mut untracked(), |_, _, g| (g, Some(ts_true)));
        let mut tracked_f = nominal();
        let tracked = compare_runs(g, a, m, &mut reference(), &mut tracked_f, |_, _, g| (g, Some(ts_true)));
        let exact = compare_runs(g, a, m, &mut reference(), &mut nominal(), |f, i, g| {
            if i == 0 {
                f.set_periods(SamplePeriods::uniform(ts_true)).unwrap();
            }
            (g, Some(ts_true))
        });
        println!(
            "{name}, period {ratio} × the true one; max/mean ° vs the filter at the true rate: Δt ignored {:.4}/{:.4}, \
             gyro scaled by Δt/Ts {:.4}/{:.4}, Δt integrated {:.4}/{:.4}, Δt integrated + periods tracked (default) \
             {:.4}/{:.5} ({} retunes), periods set before the first sample: bit-identical {}",
            ignored.0,
            ignored.1,
            scaled.0,
            scaled.1,
            integrated.0,
            integrated.1,
            tracked.0,
            tracked.1,
            tracked_f.stats().retunes,
            exact.2
        );
        assert!(exact.2, "{name}: periods set at the start = the true-rate filter, bit for bit");
        let p = tracked_f.periods();
        assert!((p.gyr_s / ts_true - 1.0).abs() < 1e-9 && (p.mag_s / ts_true - 1.0).abs() < 1e-9, "{p:?}");
        assert!(tracked.1 < 0.01 * ignored.1 && tracked.1 < 0.005 && tracked.0 < 0.05, "{name}: {tracked:?} vs ignored {ignored:?}");
        assert!(tracked.1 < 0.2 * integrated.1.max(1e-3), "{name}: {tracked:?} vs integrated {integrated:?}");
    }
}

#[test]
fn clock_drift_the_real_interval_is_integrated() {
    // Synthetic: turns, tilts and pauses at 200 Hz for 60 s with MPU-9250-like noise and bias.
    let truth = |t: f64| {
        let s = if (t % 12.0) < 8.0 { t } else { 8.0 * (t / 12.0).floor() + 8.0 };
        Quat::from_axis_angle([0.0, 0.0, 1.0], 1.5 * (0.3 * s).sin()) * Quat::from_axis_angle([0.0, 1.0, 0.0], 0.8 * (0.5 * s).sin())
    };
    let (g, a, m, _) = record(SynthConfig::mpu9250(), 5, truth, 60.0, 200.0);
    drift_case("synthetic", &g, &a, &m, 0.005, &[1.02, 0.98, 1.001]);
    // BROAD trials when present (fast rotation and a magnet).
    let Some(dir) = mocap_fusion::broad_dir() else {
        println!("SKIPPED the BROAD part: no BROAD data (set BROAD_DIR or provide ../shared/data/broad)");
        return;
    };
    // (a slow clock on the fast trial, a fast one next to the magnet; both 2 % off)
    for (trial, ratio) in [("07_undisturbed_fast_rotation_B", 1.02), ("29_disturbed_stationary_magnet_B", 0.98)] {
        let (g, a, m) = read_broad(&dir.join(format!("{trial}.csv.gz")));
        drift_case(trial, &g, &a, &m, 7.0 / 2000.0, &[ratio]);
    }
}

type Imu = (Vec<Vec3<f64>>, Vec<Vec3<f64>>, Vec<Vec3<f64>>);

fn read_broad(path: &std::path::Path) -> Imu {
    let log = mocap_fusion::read_imu_csv(path, true).unwrap_or_else(|e| panic!("{e}"));
    (log.gyr, log.acc, log.mag.unwrap())
}
