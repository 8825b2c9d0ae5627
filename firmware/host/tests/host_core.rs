//! The firmware's portable core (../sou/madgwick.cpp, ../sou/souline.cpp, ../sou/souframe.cpp),
//! compiled on the host with g++, against the Rust reference on shared vectors: mocap-fusion's
//! Mode::Paper in f32 (quaternions ≤ 1e-5 apart — in practice bit-identical), ArduinoAngles,
//! from_acc_mag/from_acc, mocap-wire's format_v1/format_v2 (identical lines), and the v3 raw frame:
//! issue 12's golden frame, frames identical to `mocap_wire::frame::V3Frame::to_bytes`/`to_wire`,
//! and register bursts (MPU big-endian counts, AK8963 ST1/data/ST2 with its ASA) turned into the
//! same frames as the datasheet's formulas + the Rust encoder give. Skips with a message if g++ is
//! missing.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::{Command, Stdio};

use mocap_fusion::synth::SplitMix64;
use mocap_fusion::{from_acc, from_acc_mag, ArduinoAngles, ImuSynth, Madgwick, Mode, Quat, Skip, SynthConfig, UpdateKind};
use mocap_wire::frame::{self, V3Frame};
use mocap_wire::line::{format_v1, format_v2, parse_line};
use mocap_wire::RawImu;
use sou_firmware_tests::{firmware_dir, have};

/// The host build of the core, compiled once per test process: the tests run in parallel, and
/// rebuilding one path while another test executes it fails with "text file busy".
fn host_binary() -> Option<PathBuf> {
    static BUILT: std::sync::OnceLock<Option<PathBuf>> = std::sync::OnceLock::new();
    BUILT.get_or_init(build_host_binary).clone()
}

fn build_host_binary() -> Option<PathBuf> {
    if !have("g++") {
        eprintln!("SKIP: g++ not found; the firmware's host tests need it");
        return None;
    }
    let fw = firmware_dir();
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    // Built under a name of this process, then renamed into place: a test binary of an earlier
    // run that is still executing the old file is not disturbed either.
    let tmp = dir.join(format!("sou_host.{}", std::process::id()));
    let out = dir.join("sou_host");
    let st = Command::new("g++")
        .args(["-O2", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off", "-o"])
        .arg(&tmp)
        .arg(fw.join("host/sou_host.cpp"))
        .arg(fw.join("sou/madgwick.cpp"))
        .arg(fw.join("sou/souline.cpp"))
        .arg(fw.join("sou/souframe.cpp"))
        .status()
        .expect("g++");
    assert!(st.success(), "g++ failed to build the host core");
    std::fs::rename(&tmp, &out).expect("move the host core into place");
    Some(out)
}

/// Runs the host binary on `cmds` (one per line) and returns its answers.
fn run(bin: &PathBuf, cmds: &str) -> Vec<String> {
    let dir = tempfile::tempdir().unwrap();
    let inp = dir.path().join("in.txt");
    std::fs::write(&inp, cmds).unwrap();
    let out = Command::new(bin).stdin(std::fs::File::open(&inp).unwrap()).stdout(Stdio::piped()).output().unwrap();
    assert!(out.status.success());
    let v: Vec<String> = String::from_utf8(out.stdout).unwrap().lines().map(str::to_string).collect();
    assert_eq!(v.len(), cmds.lines().count(), "one answer per command");
    v
}

fn h(v: f32) -> String {
    format!("{:08x}", v.to_bits())
}
fn unh(s: &str) -> f32 {
    f32::from_bits(u32::from_str_radix(s, 16).unwrap())
}
fn kind_code(k: UpdateKind) -> i32 {
    match k {
        UpdateKind::Marg => 0,
        UpdateKind::Imu => 1,
        UpdateKind::GyroOnly => 2,
        UpdateKind::Skipped(Skip::BadDt) => 3,
        UpdateKind::Skipped(Skip::BadGyro) => 4,
        UpdateKind::Skipped(Skip::NonFinite) => 5,
    }
}
fn parse_q(ans: &str) -> (i32, Quat<f32>) {
    let f: Vec<&str> = ans.split(' ').collect();
    assert_eq!(f.len(), 5, "{ans}");
    (f[0].parse().unwrap(), Quat::new(unh(f[1]), unh(f[2]), unh(f[3]), unh(f[4])))
}
fn qdiff(a: Quat<f32>, b: Quat<f32>) -> f32 {
    [(a.w - b.w), (a.x - b.x), (a.y - b.y), (a.z - b.z)].iter().fold(0.0f32, |m, d| m.max(d.abs()))
}

type Step = ([f32; 3], [f32; 3], Option<[f32; 3]>, f32);

/// A moving sensor sampled by the synthetic MPU-9250 (noise, bias, drift), at the firmware's
/// jittery loop period, with bad samples mixed in.
fn trajectory(seed: u64, n: usize) -> Vec<Step> {
    let mut synth = ImuSynth::new(SynthConfig::mpu9250(), seed);
    let mut r = SplitMix64::new(seed ^ 0x5eed);
    let mut q = Quat::<f64>::from_euler_zyx(0.3, -0.2, 1.0);
    let mut t = 0.0f64;
    let mut out = Vec::new();
    for i in 0..n {
        let dt = r.range(0.010, 0.017);
        t += dt;
        let w = [1.5 * (0.7 * t).sin(), 1.0 * (1.3 * t).cos(), 2.0 * (0.4 * t).sin()];
        let n_ = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        let q_new = (q * Quat::from_axis_angle(w, n_ * dt)).normalized().unwrap();
        let s = synth.sample(q, q_new, dt);
        q = q_new;
        let f3 = |v: [f64; 3]| [v[0] as f32, v[1] as f32, v[2] as f32];
        let (mut g, mut a, mut m, mut d) = (f3(s.gyr), f3(s.acc), Some(f3(s.mag)), dt as f32);
        match i % 97 {
            11 => a = [0.0; 3],
            23 => a = [f32::NAN, 1.0, 2.0],
            31 => m = Some([0.0; 3]),
            37 => m = Some([f32::INFINITY, 0.0, 1.0]),
            41 => g = [f32::NAN, 0.0, 0.0],
            43 => d = 0.0,
            47 => d = -0.01,
            53 => d = 5.0,
            59 => m = None,
            61 => a = [156.9, -156.9, 156.9], // saturated ±16 g in m/s²
            67 => g = [34.9, 34.9, -34.9],    // saturated ±2000 dps
            71 => g = [0.0; 3],
            _ => {}
        }
        out.push((g, a, m, d));
    }
    out
}

#[test]
fn madgwick_matches_the_rust_core() {
    let Some(bin) = host_binary() else { return };
    let beta = 0.1f32;
    let mut worst = 0.0f32;
    let (mut steps, mut identical) = (0usize, 0usize);
    for seed in [1u64, 2, 3] {
        let traj = trajectory(seed, 1500);
        let (_, a0, m0, _) = traj[0];
        let q0 = from_acc_mag(a0, m0.unwrap()).unwrap();
        let mut cmds = format!(
            "F {}\nA {} {} {} {} {} {}\nS {} {} {} {}\n",
            h(beta),
            h(a0[0]),
            h(a0[1]),
            h(a0[2]),
            h(m0.unwrap()[0]),
            h(m0.unwrap()[1]),
            h(m0.unwrap()[2]),
            h(q0.w),
            h(q0.x),
            h(q0.y),
            h(q0.z)
        );
        let mut rust = Madgwick::<f32>::with_quaternion(beta, Mode::Paper, q0);
        let mut expect = Vec::new();
        for (g, a, m, dt) in &traj {
            let k = rust.update(*g, *a, *m, *dt);
            expect.push((kind_code(k), rust.quaternion()));
            // "M g a m dt" (MARG) or "I g a dt" (IMU), every value as its f32 bits in hex.
            let (tag, mag) = match m {
                Some(m) => ("M", &m[..]),
                None => ("I", &[][..]),
            };
            let values: Vec<String> = g.iter().chain(a).chain(mag).chain([dt]).map(|v| h(*v)).collect();
            writeln!(cmds, "{tag} {}", values.join(" ")).unwrap();
        }
        let ans = run(&bin, &cmds);
        let (ok, qa) = parse_q(&ans[1]);
        assert_eq!(ok, 1);
        assert!(qdiff(qa, q0) <= 1e-6, "from_acc_mag: host {qa:?} rust {q0:?}");
        assert!(ans[2] == "ok 1");
        for (i, (a, (kind, q))) in ans[3..].iter().zip(&expect).enumerate() {
            let (hk, hq) = parse_q(a);
            assert_eq!(hk, *kind, "seed {seed} step {i}: update kind");
            assert!(hq.is_finite(), "seed {seed} step {i}: NaN");
            let d = qdiff(hq, *q);
            worst = worst.max(d);
            assert!(d <= 1e-5, "seed {seed} step {i}: host {hq:?} rust {q:?}");
            steps += 1;
            identical += (hq == *q) as usize;
        }
    }
    println!("Madgwick paper mode f32: {steps} updates, max |Δq| = {worst:e}, {identical} bit-identical");
}

#[test]
fn initial_orientation_and_angles_match() {
    let Some(bin) = host_binary() else { return };
    let mut r = SplitMix64::new(99);
    let mut cmds = String::new();
    type Case = (Option<Quat<f32>>, Option<Quat<f32>>, Quat<f32>);
    let mut expect: Vec<Case> = Vec::new();
    for i in 0..400 {
        let q = Quat::<f64>::from_euler_zyx(r.range(-3.1, 3.1), r.range(-1.55, 1.55), r.range(-3.1, 3.1));
        let acc = q.rotate_inverse([0.0, 0.0, 9.81]);
        let mag = q.rotate_inverse([22.0, 0.0, -41.0]);
        let mut a = [acc[0] as f32, acc[1] as f32, acc[2] as f32];
        let m = [mag[0] as f32, mag[1] as f32, mag[2] as f32];
        if i == 5 {
            a = [0.0, 0.0, 0.0];
        }
        if i == 6 {
            a = [0.0, 9.81, 0.0]; // x axis horizontal, along the field's plane: fine
        }
        if i == 7 {
            a = [9.81, 0.0, 0.0]; // x axis vertical: from_acc's fallback
        }
        let qf: Quat<f32> = q.cast();
        writeln!(cmds, "A {} {} {} {} {} {}", h(a[0]), h(a[1]), h(a[2]), h(m[0]), h(m[1]), h(m[2])).unwrap();
        writeln!(cmds, "G {} {} {}", h(a[0]), h(a[1]), h(a[2])).unwrap();
        writeln!(cmds, "E {} {} {} {}", h(qf.w), h(qf.x), h(qf.y), h(qf.z)).unwrap();
        expect.push((from_acc_mag(a, m), from_acc(a), qf));
    }
    let ans = run(&bin, &cmds);
    for (i, (am, g, qf)) in expect.iter().enumerate() {
        for (k, want) in [(0, am), (1, g)] {
            let (ok, hq) = parse_q(&ans[3 * i + k]);
            match want {
                Some(w) => {
                    assert_eq!(ok, 1, "case {i}/{k}");
                    assert!(qdiff(hq, *w) <= 1e-6, "case {i}/{k}: host {hq:?} rust {w:?}");
                }
                None => assert_eq!(ok, 0, "case {i}/{k}"),
            }
        }
        let f: Vec<f32> = ans[3 * i + 2].split(' ').map(unh).collect();
        let a = ArduinoAngles::from_quat(*qf);
        for (x, y) in f.iter().zip([a.roll, a.pitch, a.yaw]) {
            assert!((x - y).abs() <= 1e-4, "case {i}: host {f:?} rust {a:?}");
        }
    }
}

#[test]
fn lines_are_identical_to_mocap_wire() {
    let Some(bin) = host_binary() else { return };
    let mut r = SplitMix64::new(2024);
    let mut cmds = String::new();
    let mut expect = Vec::new();
    // Edge values: exact ties (round half to even), negative zero, values that round to ±0, ends.
    let edges: [f32; 14] = [0.125, 0.375, -0.125, 2.675, -0.0, -0.001, -0.004999, 359.995, 360.0, 0.0, -180.0, 180.0, 90.0, -90.0];
    for i in 0..600 {
        let mut e = [
            r.range(0.0, 360.0) as f32,
            r.range(-90.0, 90.0) as f32,
            r.range(-180.0, 180.0) as f32,
            r.range(0.0, 360.0) as f32,
            r.range(-90.0, 90.0) as f32,
            r.range(-180.0, 180.0) as f32,
        ];
        if i < edges.len() {
            e[(i % 3) + 3] = edges[i].clamp(-90.0, 90.0);
            e[2] = edges[i].clamp(-180.0, 180.0);
            e[0] = edges[i].abs();
        }
        let sou = ["N0", "N5", "Z9", "abc123DEF4567890"][i % 4];
        writeln!(cmds, "V1 {sou} {}", e.iter().map(|v| h(*v)).collect::<Vec<_>>().join(" ")).unwrap();
        let d = |k: usize| e[k] as f64;
        expect.push(format_v1(sou, [d(0), d(1), d(2)], [d(3), d(4), d(5)]));
    }
    let smalls: [f32; 8] = [4.9e-6, -4.9e-6, 5.1e-6, -5.1e-6, -0.0, 0.000015, -0.000025, 1.0];
    for i in 0..600 {
        let mut q = [[0f32; 4]; 2];
        for qk in q.iter_mut() {
            let v = Quat::<f64>::new(r.range(-1.0, 1.0), r.range(-1.0, 1.0), r.range(-1.0, 1.0), r.range(-1.0, 1.0)).normalized().unwrap();
            *qk = [v.w as f32, v.x as f32, v.y as f32, v.z as f32];
        }
        if i < 8 {
            q[0][1] = smalls[i];
            q[1][3] = -smalls[7 - i];
        }
        let present = [i % 5 != 3, i % 7 != 4];
        let seq = [0u32, u32::MAX, 41][i % 3].wrapping_add((r.uniform() * 1e9) as u32 * (i > 3) as u32);
        let t = if i == 1 { u32::MAX } else { (r.uniform() * 4.2e9) as u32 };
        let mf = (r.uniform() * 16.0) as u8 & 0x0f;
        let sou = ["N3", "N0", "X12345678901234Y"][i % 3];
        writeln!(
            cmds,
            "V2 {sou} {seq} {t} {mf:02x} {} {} {} {}",
            present[0] as u8,
            present[1] as u8,
            q[0].iter().map(|v| h(*v)).collect::<Vec<_>>().join(" "),
            q[1].iter().map(|v| h(*v)).collect::<Vec<_>>().join(" ")
        )
        .unwrap();
        let qd = |k: usize| present[k].then(|| [q[k][0] as f64, q[k][1] as f64, q[k][2] as f64, q[k][3] as f64]);
        expect.push(format_v2(sou, seq, t, mf, [qd(0), qd(1)]));
    }
    let ans = run(&bin, &cmds);
    for (i, (a, e)) in ans.iter().zip(&expect).enumerate() {
        assert_eq!(a, e, "line {i}");
        assert!(a.len() <= 128);
        // Everything parses (the first 8 v2 cases carry hand-set, non-unit components).
        if !(600..608).contains(&i) {
            parse_line(a.as_bytes()).unwrap_or_else(|e| panic!("line {i} {a}: {e}"));
        }
    }
    println!("{} lines identical", ans.len());
}

#[test]
fn generated_mag_cal_header_compiles() {
    if !have("g++") {
        eprintln!("SKIP: g++ not found");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let pts: Vec<[f64; 3]> = (0..500)
        .map(|i| {
            let t = i as f64 * 0.1;
            let (la, lo) = (1.4 * (2.0 * t).sin(), t);
            [40.0 * la.cos() * lo.cos() + 5.0, 55.0 * la.cos() * lo.sin() - 3.0, 47.0 * la.sin() + 1.0]
        })
        .collect();
    let cal = mocap_magcal::fit(&pts).unwrap();
    for (name, header) in
        [("generated", cal.to_c_header()), ("committed", std::fs::read_to_string(firmware_dir().join("sou/mag_cal.h")).unwrap())]
    {
        std::fs::write(dir.path().join("mag_cal.h"), &header).unwrap();
        let src = dir.path().join("t.cpp");
        std::fs::write(
            &src,
            "#include <stdio.h>\n#include \"mag_cal.h\"\nstatic const float o[2][3] = {MAG_CAL_0_OFFSET, MAG_CAL_1_OFFSET};\n\
             static const float s[2][3][3] = {MAG_CAL_0_SOFT, MAG_CAL_1_SOFT};\n\
             int main() { printf(\"%.6g %.6g %.6g %.6g\\n\", o[0][0], o[1][2], s[0][0][0], s[1][2][1]); return 0; }\n",
        )
        .unwrap();
        let exe = dir.path().join("t");
        let st = Command::new("g++").arg("-Wall").arg("-Werror").arg("-o").arg(&exe).arg(&src).status().unwrap();
        assert!(st.success(), "{name} header does not compile:\n{header}");
        let out = String::from_utf8(Command::new(&exe).output().unwrap().stdout).unwrap();
        let v: Vec<f64> = out.split_whitespace().map(|x| x.parse().unwrap()).collect();
        if name == "generated" {
            assert!((v[0] - cal.offset[0]).abs() < 1e-4 && (v[1] - cal.offset[2]).abs() < 1e-4, "{out}");
            assert!((v[2] - cal.soft[0][0]).abs() < 1e-5 && (v[3] - cal.soft[2][1]).abs() < 1e-5, "{out}");
        } else {
            assert_eq!(v, vec![0.0, 0.0, 1.0, 0.0]);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// v3 raw frames
// ---------------------------------------------------------------------------------------------

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// `V3` command for a frame (present bits from `sensors`, flags/ranges passed as they are).
fn v3_cmd(f: &V3Frame) -> String {
    let c = |k: usize| f.sensors[k].map(|s| s.counts()).unwrap_or([0; 9]);
    let vals: Vec<String> = c(0).iter().chain(c(1).iter()).map(|v| v.to_string()).collect();
    format!(
        "V3 {} {} {} {} {} {} {} {}\n",
        f.sou,
        f.seq,
        f.t_us,
        f.flags,
        f.ranges,
        f.sensors[0].is_some() as u8,
        f.sensors[1].is_some() as u8,
        vals.join(" ")
    )
}

#[test]
fn v3_golden_frame() {
    let Some(bin) = host_binary() else { return };
    // Issue 12 / docs/wire.md, written out here as the contract states it.
    let raw = format!("03024e3304030201f0ffffff050f0008ffff0000a4005cff0000850038ffd4fe{}a673", "00".repeat(18));
    let wire = format!("0f03024e3304030201f0ffffff050f0408ffff0102a4035cff0102850538ffd4fe{}03a67300", "01".repeat(17));
    let f = V3Frame {
        sou: "N3".into(),
        seq: 0x0102_0304,
        t_us: 0xFFFF_FFF0,
        flags: frame::flags::S0_PRESENT | frame::flags::S0_MAG_FRESH,
        ranges: frame::ranges::FULL,
        sensors: [Some(RawImu::from_counts([2048, -1, 0, 164, -164, 0, 133, -200, -300])), None],
    };
    let ans = run(&bin, &v3_cmd(&f));
    assert_eq!(ans[0], format!("{raw} {wire}"));
    assert_eq!(hex(&f.to_bytes()), raw);
    assert_eq!(hex(&f.to_wire()), wire);

    // The same frame from register bytes, as the sketch builds it: sensor 0's burst (accel, temp,
    // gyro big-endian; ST1 with DRDY, HXL..HZH little-endian in the AK8963's axes, ST2 16-bit), ASA
    // 128 (factor 1). MPU (133, −200, −300) = AK (y, x, −z) → AK x = −200, y = 133, z = 300.
    let mut b = Vec::new();
    for v in [2048i16, -1, 0, 3000, 164, -164, 0] {
        b.extend_from_slice(&v.to_be_bytes());
    }
    b.push(0x01);
    for v in [-200i16, 133, 300] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    b.push(0x10);
    let ans = run(&bin, &format!("R 0 80 80 80\nP N3 16909060 4294967280 {} -\n", hex(&b)));
    assert_eq!(ans[1], wire);
}

#[test]
fn v3_frames_match_mocap_wire() {
    let Some(bin) = host_binary() else { return };
    let mut r = SplitMix64::new(0x3f3);
    let mut frames = Vec::new();
    let edge = [i16::MIN, -1, 0, 1, i16::MAX];
    let u32s = [0u32, 1, 0xFF, 0x100, 0xFFFF_FFFF, 0x8000_0000];
    for i in 0..2000 {
        let len = 1 + (r.next_u64() % 16) as usize;
        let sou: String = (0..len)
            .map(|_| {
                let c = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789";
                c[(r.next_u64() % c.len() as u64) as usize] as char
            })
            .collect();
        let mut counts =
            |k: u64| -> [i16; 9] {
                std::array::from_fn(|j| {
                    if (i + j as u64 + k).is_multiple_of(7) {
                        edge[(r.next_u64() % 5) as usize]
                    } else {
                        r.next_u64() as i16
                    }
                })
            };
        let s0 = counts(0);
        let s1 = counts(3);
        let pres = r.next_u64() % 4;
        let pick = |x: u64| if i % 5 == 0 { u32s[(x % 6) as usize] } else { x as u32 };
        frames.push(V3Frame {
            sou,
            seq: pick(r.next_u64()),
            t_us: pick(r.next_u64()),
            // Any byte, reserved bits included: both encoders keep only what the contract allows.
            flags: r.next_u64() as u8,
            ranges: r.next_u64() as u8,
            sensors: [(pres & 1 != 0).then(|| RawImu::from_counts(s0)), (pres & 2 != 0).then(|| RawImu::from_counts(s1))],
        });
    }
    let cmds: String = frames.iter().map(v3_cmd).collect();
    let ans = run(&bin, &cmds);
    for (f, a) in frames.iter().zip(&ans) {
        let want = format!("{} {}", hex(&f.to_bytes()), hex(&f.to_wire()));
        assert_eq!(a, &want, "{f:?}");
        // And the decoder reads it back.
        let w = f.to_wire();
        let back = V3Frame::from_chunk(&w[..w.len() - 1]).unwrap().unwrap();
        assert_eq!(back.sensors, f.sensors);
    }
    println!("{} v3 frames identical to mocap_wire's encoder", frames.len());
}

/// The AK8963's sensitivity adjustment, as the datasheet writes it, rounded to nearest (halves
/// up) and saturated to i16.
fn asa_adjust(h: i16, asa: u8) -> i16 {
    let v = (h as f64 * ((asa as f64 - 128.0) * 0.5 / 128.0 + 1.0) + 0.5).floor();
    v.clamp(-32768.0, 32767.0) as i16
}

#[test]
fn v3_magnetometer_adjustment() {
    let Some(bin) = host_binary() else { return };
    let mut r = SplitMix64::new(0xa5a);
    let mut cases = Vec::new();
    for asa in 0..=255u8 {
        for h in [i16::MIN, -32767, -21846, -255, -128, -1, 0, 1, 127, 128, 255, 21845, 32767] {
            cases.push((h, asa));
        }
        for _ in 0..20 {
            cases.push((r.next_u64() as i16, asa));
        }
    }
    let cmds: String = cases.iter().map(|(h, a)| format!("J {h} {a}\n")).collect();
    let ans = run(&bin, &cmds);
    for ((h, a), got) in cases.iter().zip(&ans) {
        assert_eq!(got, &asa_adjust(*h, *a).to_string(), "h {h} asa {a}");
    }
}

/// A register-level model of one sensor as the firmware sees it, for the `P` command: what the
/// frame must carry for each burst, per docs/wire.md and the MPU-9250/AK8963 datasheets.
struct MagModel {
    asa: [u8; 3],
    last_h: [u8; 6],
    mag: [i16; 3],
    ovf: bool,
}

impl MagModel {
    /// Counts and the fresh/overflow bits (sensor 0 positions) for one burst.
    fn burst(&mut self, b: &[u8; 22]) -> ([i16; 9], u8) {
        let be = |i: usize| i16::from_be_bytes([b[i], b[i + 1]]);
        let le = |i: usize| i16::from_le_bytes([b[i], b[i + 1]]);
        let mut c = [0i16; 9];
        for i in 0..3 {
            c[i] = be(2 * i);
            c[3 + i] = be(8 + 2 * i);
        }
        let h: [u8; 6] = b[15..21].try_into().unwrap();
        let fresh = b[14] & 0x01 != 0 || h != self.last_h;
        self.last_h = h;
        if fresh {
            let ak = [0, 1, 2].map(|i| asa_adjust(le(15 + 2 * i), self.asa[i]));
            // MPU axes: x = AK y, y = AK x, z = −AK z (saturated).
            self.mag = [ak[1], ak[0], (-(ak[2] as i32)).clamp(-32768, 32767) as i16];
            self.ovf = b[21] & 0x08 != 0;
        }
        c[6..].copy_from_slice(&self.mag);
        let bits = if fresh { frame::flags::S0_MAG_FRESH } else { 0 } | if self.ovf { frame::flags::S0_MAG_OVERFLOW } else { 0 };
        (c, bits)
    }
}

#[test]
fn v3_register_bursts_make_the_same_frames() {
    let Some(bin) = host_binary() else { return };
    let mut r = SplitMix64::new(0xb0b);
    let asa = [[0xB0u8, 0x80, 0x70], [0x00, 0xFF, 0x81]];
    let mut model = asa.map(|a| MagModel { asa: a, last_h: [0; 6], mag: [0; 3], ovf: false });
    let mut cmds =
        format!("R 0 {:02x} {:02x} {:02x}\nR 1 {:02x} {:02x} {:02x}\n", asa[0][0], asa[0][1], asa[0][2], asa[1][0], asa[1][1], asa[1][2]);
    let mut want = vec![String::from("ok"), String::from("ok")];
    // Each sensor's AK8963 makes a new sample every other burst (100 Hz vs 200 Hz); DRDY is seen
    // for only some of them (the MPU's master re-reads at 1 kHz), sometimes a new sample repeats
    // the old bytes exactly, some samples overflow, bytes at the ends of the ranges, bursts missing.
    let mut h = [[0u8; 6]; 2];
    let mut fresh_seen = [0usize; 2];
    let n = 3000u32;
    for i in 0..n {
        let mut bursts: [Option<[u8; 22]>; 2] = [None, None];
        for (k, slot) in bursts.iter_mut().enumerate() {
            if (i + k as u32 * 7) % 97 < 3 {
                continue; // this sensor's read failed or it is absent in this frame
            }
            let mut b = [0u8; 22];
            for x in b[..14].iter_mut() {
                *x = r.next_u64() as u8;
            }
            if i % 50 == 7 {
                b[..14].copy_from_slice(&[0x7f, 0xff, 0x80, 0x00, 0xff, 0xff, 0, 0, 0x80, 0, 0x7f, 0xff, 0, 1]);
            }
            let new_sample = i % 2 == k as u32 % 2 && i > 20; // zeros before the first sample
            let mut st1 = 0u8;
            if new_sample {
                let same = r.next_u64().is_multiple_of(40);
                if !same {
                    for x in h[k].iter_mut() {
                        *x = r.next_u64() as u8;
                    }
                    if i % 31 == 0 {
                        h[k][4..6].copy_from_slice(&i16::MIN.to_le_bytes()); // z = −32768
                    }
                }
                // DRDY visible about 1 time in 5; a repeat of identical bytes is only "fresh" then.
                if r.next_u64().is_multiple_of(5) {
                    st1 = 0x01;
                }
            }
            b[14] = st1;
            b[15..21].copy_from_slice(&h[k]);
            b[21] = 0x10 | if i % 113 < 4 { 0x08 } else { 0 };
            *slot = Some(b);
        }
        let mut sensors = [None, None];
        let mut fl = 0u8;
        for k in 0..2 {
            if let Some(b) = &bursts[k] {
                let (c, bits) = model[k].burst(b);
                fl |= bits << k;
                if bits & frame::flags::S0_MAG_FRESH != 0 {
                    fresh_seen[k] += 1;
                }
                sensors[k] = Some(RawImu::from_counts(c));
            }
        }
        let f = V3Frame {
            sou: "N12".into(),
            seq: i.wrapping_add(0xFFFF_F000),
            t_us: i.wrapping_mul(5000).wrapping_add(0xFFF0_0000),
            flags: fl,
            ranges: frame::ranges::FULL,
            sensors,
        };
        let arg = |k: usize| bursts[k].map(|b| hex(&b)).unwrap_or_else(|| "-".into());
        cmds.push_str(&format!("P N12 {} {} {} {}\n", f.seq, f.t_us, arg(0), arg(1)));
        want.push(hex(&f.to_wire()));
    }
    let ans = run(&bin, &cmds);
    let mut diff = 0;
    for (i, (a, w)) in ans.iter().zip(&want).enumerate() {
        if a != w {
            diff += 1;
            if diff < 5 {
                eprintln!("burst {i}: firmware {a}\n          expected {w}");
            }
        }
    }
    println!(
        "{n} frames from register bursts identical to the datasheet model + mocap_wire encoder; fresh magnetometer samples {fresh_seen:?}"
    );
    assert_eq!(diff, 0, "{diff} frames differ");
    assert!(fresh_seen.iter().all(|&f| f > 1000), "{fresh_seen:?}");
}
