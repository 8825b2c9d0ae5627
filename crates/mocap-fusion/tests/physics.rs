//! Physical behaviour of the filter on synthetic data (both modes, f32 and f64).

use mocap_fusion::synth::{body_rate, DEFAULT_FIELD_NWU, STANDARD_GRAVITY};
use mocap_fusion::{ArduinoAngles, ImuSynth, Madgwick, Mode, Quat, Real, SynthConfig, Vec3};

const MODES: [Mode; 2] = [Mode::Paper, Mode::Xio];

fn to<T: Real>(v: Vec3<f64>) -> Vec3<T> {
    [T::from_f64(v[0]), T::from_f64(v[1]), T::from_f64(v[2])]
}

/// Runs a filter on the synthetic sensor following `truth(t)` for `secs` at `hz`; returns the
/// final estimate (as f64) and the final truth.
#[allow(clippy::too_many_arguments)]
fn run<T: Real>(
    mode: Mode,
    beta: f64,
    q_start: Quat<f64>,
    cfg: SynthConfig,
    truth: impl Fn(f64) -> Quat<f64>,
    secs: f64,
    hz: f64,
    marg: bool,
) -> (Quat<f64>, Quat<f64>) {
    let mut f = Madgwick::<T>::with_quaternion(T::from_f64(beta), mode, q_start.cast());
    let mut syn = ImuSynth::new(cfg, 99);
    let dt = 1.0 / hz;
    let n = (secs * hz).round() as usize;
    let mut q_prev = truth(0.0);
    for i in 1..=n {
        let q_now = truth(i as f64 * dt);
        let s = syn.sample(q_prev, q_now, dt);
        let mag = if marg { Some(to::<T>(s.mag)) } else { None };
        let k = f.update(to::<T>(s.gyr), to::<T>(s.acc), mag, T::from_f64(dt));
        assert!(!k.is_skipped(), "{k:?}");
        q_prev = q_now;
    }
    (f.quaternion().cast(), q_prev)
}

// Note on tolerances: with noise-free data the normalised gradient step still has length β·dt,
// so a static estimate chatters by up to ~2·β·dt rad around the truth (0.02° at β = 0.1 and
// 500 Hz); and while rotating, Madgwick's update compares the previous estimate with the new
// measurement, so the estimate leads the truth by about one sample's rotation (|ω|·dt).

#[test]
fn gravity_only_converges_to_roll_and_pitch() {
    for mode in MODES {
        for (roll, pitch) in [(30.0f64, 0.0f64), (0.0, -40.0), (-120.0, 25.0), (170.0, -70.0)] {
            let q_true = Quat::from_euler_zyx(roll.to_radians(), pitch.to_radians(), 0.7);
            for marg in [false, true] {
                // x-io's MARG update converges much more slowly from far away (its quirk leaves a
                // residual at the truth, so most of the normalised step is radial): from the
                // identity to roll 170°/pitch −70° it is still 4° off after 120 s at β = 0.1. It
                // gets β = 0.5 here; it chatters little, as its tangential step shrinks near the
                // truth.
                let (beta, secs) = match (mode, marg) {
                    (Mode::Xio, true) => (0.5, 60.0),
                    (_, true) => (0.1, 30.0),
                    _ => (0.1, 20.0),
                };
                let (est32, _) = run::<f32>(mode, beta, Quat::identity(), SynthConfig::ideal(), |_| q_true, secs, 500.0, marg);
                let (est64, _) = run::<f64>(mode, beta, Quat::identity(), SynthConfig::ideal(), |_| q_true, secs, 500.0, marg);
                for est in [est32, est64] {
                    let a = ArduinoAngles::from_quat(est);
                    let ctx = format!("{mode:?} marg={marg} roll={roll} pitch={pitch}: {a:?}");
                    assert!((a.roll - roll).abs() < 0.1, "{ctx}");
                    assert!((a.pitch - pitch).abs() < 0.05, "{ctx}");
                    // gravity (and, with the magnetometer, heading) right as a whole
                    let up = est.rotate_inverse([0.0, 0.0, 1.0]);
                    let up_true = q_true.rotate_inverse([0.0, 0.0, 1.0]);
                    let d = (up[0] - up_true[0]).abs() + (up[1] - up_true[1]).abs() + (up[2] - up_true[2]).abs();
                    assert!(d < 3e-3, "{ctx}");
                    if marg {
                        assert!(est.angle_to(q_true).to_degrees() < 0.05, "{ctx}");
                    }
                }
            }
        }
    }
}

#[test]
fn constant_rate_about_z_integrates_to_the_right_yaw() {
    // 0.5 rad/s for 4 s about earth (= sensor) z on a level sensor: yaw 0 → 2 rad (114.59°).
    let w = 0.5;
    let truth = |t: f64| Quat::from_axis_angle([0.0, 0.0, 1.0], w * t);
    for mode in MODES {
        for beta in [0.0, 0.1] {
            let (est, q_true) = run::<f64>(mode, beta, Quat::identity(), SynthConfig::ideal(), truth, 4.0, 200.0, false);
            let yaw = ArduinoAngles::from_quat(est).yaw_signed();
            assert!((yaw - (w * 4.0).to_degrees()).abs() < 0.01, "{mode:?} β={beta}: yaw {yaw}");
            assert!(est.angle_to(q_true).to_degrees() < 0.01);
            let (est32, _) = run::<f32>(mode, beta, Quat::identity(), SynthConfig::ideal(), truth, 4.0, 200.0, false);
            let yaw32 = ArduinoAngles::from_quat(est32).yaw_signed();
            assert!((yaw32 - (w * 4.0).to_degrees()).abs() < 0.05, "{mode:?} f32 yaw {yaw32}");
        }
    }
}

#[test]
fn signs_of_gyro_acc_and_mag() {
    for mode in MODES {
        // Positive rates about sensor x, y, z (from level, pure gyro): roll, ZYX pitch and yaw
        // increase (pitch > 0 = x axis pointing down).
        for (axis, which) in [([1.0, 0.0, 0.0], 0), ([0.0, 1.0, 0.0], 1), ([0.0, 0.0, 1.0], 2)] {
            let mut f = Madgwick::<f32>::new(0.0, mode);
            for _ in 0..100 {
                f.update_imu([axis[0] * 0.2, axis[1] * 0.2, axis[2] * 0.2], [0.0, 0.0, 0.0], 0.01);
            }
            let a = ArduinoAngles::from_quat(f.quaternion());
            let got = [a.roll, a.pitch, a.yaw_signed()];
            let expect = 0.2f32.to_degrees();
            for (k, g) in got.iter().enumerate() {
                if k == which {
                    assert!((g - expect).abs() < 0.01, "{mode:?} axis {which}: {a:?}");
                } else {
                    assert!(g.abs() < 0.01, "{mode:?} axis {which}: {a:?}");
                }
            }
        }
        // A resting sensor rolled +30° sees gravity's reaction on +y: estimated roll +30°.
        let mut f = Madgwick::<f64>::new(0.1, mode);
        let s30 = 30f64.to_radians();
        for _ in 0..10000 {
            f.update_imu([0.0; 3], [0.0, 9.81 * s30.sin(), 9.81 * s30.cos()], 0.002);
        }
        let a = ArduinoAngles::from_quat(f.quaternion());
        assert!((a.roll - 30.0).abs() < 0.05 && a.pitch.abs() < 0.05, "{mode:?} {a:?}");
        // A level sensor whose x axis points 40° west of north (+40° about up): yaw +40°,
        // i.e. getYaw() = 220°.
        let q_true = Quat::from_axis_angle([0.0, 0.0, 1.0], 40f64.to_radians());
        let g = q_true.rotate_inverse([0.0, 0.0, STANDARD_GRAVITY]);
        let m = q_true.rotate_inverse(DEFAULT_FIELD_NWU);
        let mut f = Madgwick::<f64>::new(0.1, mode);
        for _ in 0..15000 {
            f.update_marg([0.0; 3], g, m, 0.002);
        }
        let a = ArduinoAngles::from_quat(f.quaternion());
        assert!((a.yaw - 220.0).abs() < 0.05, "{mode:?} {a:?}");
        assert!((0.0..=360.0).contains(&a.yaw));
    }
}

#[test]
fn converges_from_a_wrong_start() {
    // 120° off about several axes, MARG, 100 Hz, β = 0.1, 60 s. The paper-correct update
    // reaches the chatter floor; the x-io update converges more slowly (its `_2bx`/`_2bz` quirk
    // leaves a residual at the truth, so most of the normalised step is radial) but steadily.
    // IMU only: tilt converges from 170°. (From ~150° and more some MARG starts settle in a
    // spurious equilibrium: a property of the algorithm, see README; hence the batch API starts
    // from the acc/mag orientation.)
    let q_true = Quat::from_euler_zyx(0.4f64, -0.3, 2.0);
    let g = q_true.rotate_inverse([0.0, 0.0, STANDARD_GRAVITY]);
    let m = q_true.rotate_inverse(DEFAULT_FIELD_NWU);
    let axes = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.3, -1.0, 0.5], [-1.0, -1.0, 1.0]];
    for mode in MODES {
        for axis in axes {
            let q_wrong = q_true * Quat::from_axis_angle(axis, 120f64.to_radians());
            assert!((q_wrong.angle_to(q_true).to_degrees() - 120.0).abs() < 1e-6);
            let mut err_20s = 0.0;
            let mut f = Madgwick::<f32>::with_quaternion(0.1, mode, q_wrong.cast());
            for i in 1..=6000 {
                f.update_marg([0.0; 3], to(g), to(m), 0.01);
                if i == 2000 {
                    err_20s = f.quaternion().cast::<f64>().angle_to(q_true).to_degrees();
                }
            }
            let e = f.quaternion().cast::<f64>().angle_to(q_true).to_degrees();
            let limit = if mode == Mode::Paper { 0.15 } else { 1.5 };
            assert!(e < limit, "{mode:?} axis {axis:?}: {e}° after 60 s");
            assert!(e <= err_20s.max(limit), "{mode:?} axis {axis:?}: {e}° after 60 s, {err_20s}° after 20 s");

            // IMU only, 170° off: the inclination converges.
            let q_wrong = q_true * Quat::from_axis_angle(axis, 170f64.to_radians());
            let mut f = Madgwick::<f32>::with_quaternion(0.1, mode, q_wrong.cast());
            for _ in 0..6000 {
                f.update_imu([0.0; 3], to(g), 0.01);
            }
            let up = f.quaternion().cast::<f64>().rotate_inverse([0.0, 0.0, 1.0]);
            let up_true = q_true.rotate_inverse([0.0, 0.0, 1.0]);
            let c = (up[0] * up_true[0] + up[1] * up_true[1] + up[2] * up_true[2]).clamp(-1.0, 1.0);
            assert!(c.acos().to_degrees() < 0.15, "{mode:?} IMU axis {axis:?}: {}°", c.acos().to_degrees());
        }
        // With realistic noise and bias (which alone cost ~2° here), a run started 120° off
        // ends where a run started at the truth ends.
        let q_wrong = q_true * Quat::from_axis_angle([0.3, -1.0, 0.5], 120f64.to_radians());
        let (est_w, _) = run::<f32>(mode, 0.1, q_wrong, SynthConfig::mpu9250(), |_| q_true, 60.0, 100.0, true);
        let (est_t, _) = run::<f32>(mode, 0.1, q_true, SynthConfig::mpu9250(), |_| q_true, 60.0, 100.0, true);
        let e = est_w.angle_to(est_t).to_degrees();
        let limit = if mode == Mode::Paper { 0.3 } else { 2.0 };
        assert!(e < limit, "{mode:?} noisy: {e}° from the run started at the truth");
        assert!(est_t.angle_to(q_true).to_degrees() < 3.0);
    }
}

#[test]
fn tracks_a_moving_trajectory_with_realistic_noise() {
    // Smooth 3-axis motion at up to ~1 rad/s, MARG at 100 Hz, after a 10 s settling time.
    // Noise + gyro bias and drift (no acc/mag bias): RMSE < 0.5°; with the full MPU-9250-like
    // model (1 µT hard iron on a 25 µT horizontal field alone is worth ~2° of heading) < 4°.
    let truth = |t: f64| Quat::from_euler_zyx(0.6 * (0.7 * t).sin(), 0.4 * (0.5 * t + 1.0).sin(), 1.5 * (0.2 * t).sin() + 0.3 * t);
    let noise_and_gyro_bias =
        SynthConfig { acc_bias: [0.0; 3], mag_bias: [0.0; 3], acc_bias_drift: 0.0, mag_bias_drift: 0.0, ..SynthConfig::mpu9250() };
    for (cfg, limit) in [(noise_and_gyro_bias, 0.5), (SynthConfig::mpu9250(), 4.0)] {
        for mode in MODES {
            let hz = 100.0;
            let dt = 1.0 / hz;
            let mut f = Madgwick::<f32>::new(0.05, mode);
            let mut syn = ImuSynth::new(cfg.clone(), 5);
            let (mut se, mut n) = (0.0, 0);
            let mut q_prev = truth(0.0);
            for i in 1..=7000 {
                let q_now = truth(i as f64 * dt);
                let s = syn.sample(q_prev, q_now, dt);
                f.update_marg(to(s.gyr), to(s.acc), to(s.mag), dt as f32);
                if i > 1000 {
                    let e = f.quaternion().cast::<f64>().angle_to(q_now).to_degrees();
                    se += e * e;
                    n += 1;
                }
                q_prev = q_now;
            }
            let rmse = (se / n as f64).sqrt();
            assert!(rmse < limit, "{mode:?} {cfg:?}: RMSE {rmse}°");
        }
    }
}

#[test]
fn synthetic_gyro_integrates_back_to_the_truth() {
    // The synthesiser's rate convention is the filter's: β = 0 integration reproduces the path.
    let truth = |t: f64| Quat::from_euler_zyx(1.2 * (1.1 * t).sin(), 0.5 * (0.9 * t).cos(), 2.0 * t);
    let (est, q_true) = run::<f64>(Mode::Paper, 0.0, truth(0.0), SynthConfig::ideal(), truth, 10.0, 500.0, true);
    assert!(est.angle_to(q_true).to_degrees() < 0.05, "{}", est.angle_to(q_true).to_degrees());
    // body_rate is the inverse of a constant-rate step
    let q0 = Quat::from_euler_zyx(0.3, 0.2, 0.1);
    let q1 = q0 * Quat::from_axis_angle([1.0, 2.0, -2.0], 0.3 * 0.01);
    let w = body_rate(q0, q1, 0.01);
    assert!((w[0] - 0.1).abs() < 1e-9 && (w[1] - 0.2).abs() < 1e-9 && (w[2] + 0.2).abs() < 1e-9, "{w:?}");
}
