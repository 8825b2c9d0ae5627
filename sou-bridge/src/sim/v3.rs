//! A simulated raw-mode (v3) unit: what `make -C firmware LINE=v3` sends, from the moving body.
//!
//! Each present sensor is a synthetic MPU-9250 ([`mocap_fusion::ImuSynth`] with
//! [`mocap_fusion::synth::SynthConfig::mpu9250`]: noise, bias, bias drift), sampled once per frame
//! at the frame's true read time and quantized to the counts the firmware reads at ±2000 dps /
//! ±16 g (16.4 LSB per °/s, 2048 LSB per g) and the AK8963's 0.15 µT, in the MPU's axes, clamped to
//! the i16 ends as a saturated sensor reads. The magnetometer runs at 100 Hz of the unit's time (at
//! 200 frames/s a fresh sample every other frame; otherwise the last value repeats with its fresh
//! bit clear).
//!
//! The unit's clock: frames are timer-driven, exactly `1e6 / rate` µs apart *in the unit's own
//! time*, and the unit's oscillator runs `clock_ratio` unit µs per true µs (a Nano's resonator is
//! off by up to 2 %), from a random `micros()` offset (so it may wrap during a run). `t_us` is that
//! `micros()` at the frame's reads, in steps of 4 µs like a 16 MHz AVR's. The bridge cannot see the
//! ratio in `t_us` and has to estimate it from arrivals; the simulator writes each frame when its
//! reads happen, so the arrival is the time of validity plus the pty's latency.

use mocap_body::rotation::Rot;
use mocap_fusion::synth::{ImuSynth, SynthConfig};
use mocap_fusion::Quat;
use mocap_wire::frame::{flags, ranges};
use mocap_wire::{RawImu, V3Frame};

use super::magnet::{self, Dipole, Magnet};
use super::motion::Motion;

/// The AK8963's sample period in continuous mode 2 (100 Hz), in the unit's µs.
pub const MAG_PERIOD_US: u64 = 10_000;

/// The counts an MPU-9250 (ranges `rg`) and its AK8963 report for gyro (rad/s), accelerometer
/// (m/s²) and magnetometer (µT) values in the MPU's axes: rounded, clamped to the i16 range.
pub fn to_counts(gyr: [f64; 3], acc: [f64; 3], mag: [f64; 3], rg: u8) -> RawImu {
    let q = |x: f64| x.round().clamp(i16::MIN as f64, i16::MAX as f64) as i16;
    let dps = ranges::gyro_dps_per_count(rg);
    let gpc = ranges::accel_g_per_count(rg);
    RawImu {
        acc: acc.map(|a| q(a / mocap_fusion::synth::STANDARD_GRAVITY / gpc)),
        gyr: gyr.map(|w| q(w.to_degrees() / dps)),
        mag: mag.map(|m| q(m / ranges::MAG_UT_PER_COUNT)),
    }
}

fn to_fq(q: &Rot) -> Quat<f64> {
    Quat::new(q.w, q.i, q.j, q.k)
}

/// One sensor of a simulated raw-mode unit.
struct Sensor {
    /// Index of its node in the body.
    node: usize,
    mount: Rot,
    synth: ImuSynth,
    /// The true orientation at the previous frame (the gyro is the rate between the two).
    last: Option<(f64, Quat<f64>)>,
    /// The magnetometer counts last read (repeated while not fresh).
    mag: [i16; 3],
}

/// One frame and what it really was.
#[derive(Debug, Clone)]
pub struct SimFrame {
    pub frame: V3Frame,
    /// Seconds of simulator (motion) time at the frame's reads: its true time of validity.
    pub t: f64,
    /// The true sensor → NWU orientation of each present sensor (its mounting included): what a
    /// perfect filter on this unit would output.
    pub truth: [Option<Rot>; 2],
}

/// A raw-mode unit's frame generator (no I/O): see the module docs.
pub struct V3Unit {
    sou: String,
    sensors: [Option<Sensor>; 2],
    /// Unit µs per true µs.
    clock_ratio: f64,
    /// The frame period in unit µs.
    period_us: u64,
    /// Since the current boot: frames taken, the motion time of the first, the unit's µs then.
    k: u64,
    t0: f64,
    unit0: u32,
    seq: u32,
    /// Fields fixed in a sensor's frame, per sensor.
    magnets: [Vec<Magnet>; 2],
    /// Dipoles fixed in the world (felt by every sensor).
    dipoles: Vec<Dipole>,
}

impl V3Unit {
    /// `nodes[k]`: the body index of sensor k (None: that sensor is absent), with its mounting
    /// rotation on the segment. `seed` makes each sensor's noise its own.
    pub fn new(sou: &str, nodes: [Option<(usize, Rot)>; 2], rate_hz: f64, clock_ratio: f64, seed: u64) -> Self {
        let sensors = [0usize, 1].map(|k| {
            nodes[k].map(|(node, mount)| Sensor {
                node,
                mount,
                synth: ImuSynth::new(SynthConfig::mpu9250(), seed.wrapping_mul(31).wrapping_add(k as u64)),
                last: None,
                mag: [0; 3],
            })
        });
        V3Unit {
            sou: sou.to_string(),
            sensors,
            clock_ratio,
            period_us: ((1e6 / rate_hz).round() as u64).max(1),
            k: 0,
            t0: 0.0,
            unit0: 0,
            seq: 0,
            magnets: [Vec::new(), Vec::new()],
            dipoles: Vec::new(),
        }
    }

    /// Disturbs this unit's magnetometers: the `magnets` whose node is one of its sensors', and
    /// every dipole (see [`magnet`]).
    pub fn with_disturbances(mut self, magnets: &[Magnet], dipoles: &[Dipole]) -> Self {
        for (k, m) in self.magnets.iter_mut().enumerate() {
            let node = mocap_body::node_id(&self.sou, k);
            *m = magnets.iter().filter(|x| x.node == node).cloned().collect();
        }
        self.dipoles = dipoles.to_vec();
        self
    }

    /// The disturbing field (µT, in the sensor's axes) sensor `k` at orientation `q` (sensor → NWU)
    /// and position `p` (NWU, m) feels at `t`.
    fn disturbance(&self, k: usize, q: &Rot, p: Option<nalgebra::Vector3<f64>>, t: f64) -> [f64; 3] {
        let mut b = nalgebra::Vector3::zeros();
        for m in &self.magnets[k] {
            b += nalgebra::Vector3::from(m.field_ut) * magnet::weight(m.t0, m.t1, t);
        }
        if let Some(p) = p {
            let world: nalgebra::Vector3<f64> = self.dipoles.iter().map(|d| d.field_at(p, t)).sum();
            b += q.inverse() * world;
        }
        [b.x, b.y, b.z]
    }

    pub fn clock_ratio(&self) -> f64 {
        self.clock_ratio
    }

    /// The unit (re)boots: its first frame is taken at motion time `t0` with `micros()` = `unit0`;
    /// the frame counter starts again at 0.
    pub fn boot(&mut self, t0: f64, unit0: u32) {
        self.t0 = t0;
        self.unit0 = unit0 & !3;
        self.k = 0;
        self.seq = 0;
    }

    /// Motion time of the next frame's reads.
    pub fn next_time(&self) -> f64 {
        self.t0 + (self.k * self.period_us) as f64 * 1e-6 / self.clock_ratio
    }

    /// Takes the next frame (reads at [`V3Unit::next_time`]).
    pub fn next_frame(&mut self, motion: &Motion) -> SimFrame {
        let t = self.next_time();
        let since_us = self.k * self.period_us;
        // A new AK8963 sample since the previous frame's reads (the first frame has one).
        let mag_fresh = self.k == 0 || since_us / MAG_PERIOD_US != (since_us - self.period_us) / MAG_PERIOD_US;
        let world = motion.world(t);
        let positions = (!self.dipoles.is_empty()).then(|| magnet::sensor_positions(motion.body(), &world));
        let mut fl = 0u8;
        let mut sensors = [None, None];
        let mut truth = [None, None];
        let disturbances: [[f64; 3]; 2] = [0, 1].map(|k| match &self.sensors[k] {
            Some(s) => self.disturbance(k, &(world[s.node] * s.mount), positions.as_ref().map(|p| p[s.node]), t),
            None => [0.0; 3],
        });
        for (k, slot) in self.sensors.iter_mut().enumerate() {
            let Some(s) = slot else { continue };
            let q = world[s.node] * s.mount;
            let now = to_fq(&q);
            let dt = self.period_us as f64 * 1e-6 / self.clock_ratio;
            let (t_prev, q_prev) = s.last.unwrap_or_else(|| (t - dt, to_fq(&(motion.world(t - dt)[s.node] * s.mount))));
            let mut raw = s.synth.sample(q_prev, now, t - t_prev);
            for (m, d) in raw.mag.iter_mut().zip(disturbances[k]) {
                *m += d;
            }
            s.last = Some((t, now));
            let c = to_counts(raw.gyr, raw.acc, raw.mag, ranges::FULL);
            if mag_fresh {
                s.mag = c.mag;
                fl |= flags::mag_fresh(k);
            }
            sensors[k] = Some(RawImu { mag: s.mag, ..c });
            truth[k] = Some(q);
        }
        let t_us = self.unit0.wrapping_add(since_us as u32);
        let frame = V3Frame { sou: self.sou.clone(), seq: self.seq, t_us, flags: fl, ranges: ranges::FULL, sensors };
        self.seq = self.seq.wrapping_add(1);
        self.k += 1;
        SimFrame { frame, t, truth }
    }
}

/// One line of a v3 `--truth` file (see [`truth_line`]).
#[derive(Debug, Clone, PartialEq)]
pub struct TruthFrame {
    /// Unix µs of the frame's reads (its true time of validity).
    pub unix_us: u64,
    pub sou: String,
    /// The frame's `seq` and `t_us` as sent.
    pub seq: u32,
    pub t_us: u32,
    /// The true sensor → NWU orientations, w first.
    pub q: [Option<[f64; 4]>; 2],
}

/// `<unix_us> v3 <SOU> <seq> <t_us> <w,x,y,z|-> <w,x,y,z|->`: one frame in the truth file.
pub fn truth_line(unix_us: u64, f: &SimFrame) -> String {
    let q = |q: &Option<Rot>| match q {
        Some(q) => format!("{:.9},{:.9},{:.9},{:.9}", q.w, q.i, q.j, q.k),
        None => "-".to_string(),
    };
    format!("{unix_us} v3 {} {} {} {} {}", f.frame.sou, f.frame.seq, f.frame.t_us, q(&f.truth[0]), q(&f.truth[1]))
}

/// Parses a [`truth_line`]; `None` for anything else (the v1/v2 lines of a mixed file).
pub fn parse_truth_line(line: &str) -> Option<TruthFrame> {
    let w: Vec<&str> = line.split_whitespace().collect();
    if w.len() != 7 || w[1] != "v3" {
        return None;
    }
    let q = |s: &str| -> Option<Option<[f64; 4]>> {
        if s == "-" {
            return Some(None);
        }
        let v: Vec<f64> = s.split(',').map(|x| x.parse().ok()).collect::<Option<_>>()?;
        (v.len() == 4).then(|| Some([v[0], v[1], v[2], v[3]]))
    };
    Some(TruthFrame {
        unix_us: w[0].parse().ok()?,
        sou: w[2].to_string(),
        seq: w[3].parse().ok()?,
        t_us: w[4].parse().ok()?,
        q: [q(w[5])?, q(w[6])?],
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocap_body::Body;

    #[test]
    fn counts_follow_the_mpu9250_scales_and_saturate_at_the_i16_ends() {
        let c = to_counts([100f64.to_radians(), 0.0, -1.0], [0.0, 0.0, 9.80665], [30.0, -0.15, 0.0], ranges::FULL);
        assert_eq!(c.gyr, [1640, 0, (-57.29577951308232f64 * 16.4).round() as i16]);
        assert_eq!(c.acc, [0, 0, 2048]);
        assert_eq!(c.mag, [200, -1, 0]);
        let sat = to_counts([40.0, -40.0, 0.0], [200.0, -200.0, f64::NAN], [0.0; 3], ranges::FULL);
        assert_eq!((sat.gyr[0], sat.gyr[1], sat.acc[0], sat.acc[1]), (i16::MAX, i16::MIN, i16::MAX, i16::MIN));
        assert_eq!(sat.saturated(), (true, true));
        assert_eq!(sat.acc[2], 0, "NaN becomes 0, never a panic");
    }

    #[test]
    fn a_worn_magnet_adds_its_field_in_the_sensors_frame_and_ramps() {
        use crate::sim::magnet::{Dipole, Magnet};
        let body = mocap_body::Body::table1();
        let motion = Motion::new(body.clone());
        let nodes = [Some((body.index_of("N1_0").unwrap(), Rot::identity())), Some((body.index_of("N1_1").unwrap(), Rot::identity()))];
        let mut clean = V3Unit::new("N1", nodes, 100.0, 1.0, 7);
        let magnet: Magnet = "N1_1:1:3:30,-15,6".parse().unwrap();
        let mut worn = V3Unit::new("N1", nodes, 100.0, 1.0, 7).with_disturbances(&[magnet], &[]);
        clean.boot(0.0, 0);
        worn.boot(0.0, 0);
        let per_count = ranges::MAG_UT_PER_COUNT;
        for _ in 0..400 {
            let (a, b) = (clean.next_frame(&motion), worn.next_frame(&motion));
            let w = crate::sim::magnet::weight(1.0, 3.0, a.t);
            let (ma, mb) = (a.frame.sensors[1].unwrap().mag, b.frame.sensors[1].unwrap().mag);
            for (i, want) in [30.0, -15.0, 6.0].iter().enumerate() {
                let got = (mb[i] - ma[i]) as f64 * per_count;
                // The last fresh sample is up to one magnetometer period old; rounding adds ±1 count.
                let w_prev = crate::sim::magnet::weight(1.0, 3.0, a.t - 0.011);
                let (lo, hi) = (w.min(w_prev) * want, w.max(w_prev) * want);
                assert!(
                    got >= lo.min(hi) - 2.0 * per_count && got <= lo.max(hi) + 2.0 * per_count,
                    "t {:.3}: axis {i} {got} not in [{lo}, {hi}]",
                    a.t
                );
            }
            // The other sensor wears nothing.
            assert_eq!(a.frame.sensors[0].unwrap().mag, b.frame.sensors[0].unwrap().mag);
        }
        // A world dipole: felt by both sensors, more by the nearer.
        let near_forearm: Dipole = "0,-0.65,0.47:0,0,2".parse().unwrap();
        let mut clean = V3Unit::new("N1", nodes, 100.0, 1.0, 7);
        let mut room = V3Unit::new("N1", nodes, 100.0, 1.0, 7).with_disturbances(&[], &[near_forearm]);
        clean.boot(0.0, 0);
        room.boot(0.0, 0);
        let (a, b) = (clean.next_frame(&motion), room.next_frame(&motion));
        let diff = |k: usize| {
            let (x, y) = (a.frame.sensors[k].unwrap().mag, b.frame.sensors[k].unwrap().mag);
            (0..3).map(|i| ((y[i] - x[i]) as f64 * per_count).powi(2)).sum::<f64>().sqrt()
        };
        assert!(diff(1) > 10.0 * diff(0).max(0.3), "forearm {} µT, upper arm {} µT", diff(1), diff(0));
    }

    #[test]
    fn frames_run_on_the_units_clock_with_the_magnetometer_every_other_frame() {
        let body = Body::table1();
        let motion = Motion::new(body.clone());
        let n0 = body.index_of("N1_0").unwrap();
        let mut u = V3Unit::new("N1", [Some((n0, Rot::identity())), None], 200.0, 1.01, 7);
        u.boot(8.0, u32::MAX - 12_345);
        let frames: Vec<SimFrame> = (0..400).map(|_| u.next_frame(&motion)).collect();
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(f.frame.seq, k as u32);
            assert_eq!(f.frame.t_us, (u32::MAX - 12_347).wrapping_add(5000 * k as u32), "4 µs steps, wrapping");
            assert!((f.t - (8.0 + k as f64 * 0.005 / 1.01)).abs() < 1e-12, "true time runs 1 % slower");
            assert_eq!(f.frame.flags & flags::S0_MAG_FRESH != 0, k % 2 == 0, "frame {k}");
            assert!(f.frame.sensors[1].is_none() && f.truth[1].is_none());
            if k % 2 == 1 {
                assert_eq!(f.frame.sensors[0].unwrap().mag, frames[k - 1].frame.sensors[0].unwrap().mag);
            }
            // Decodes as a v3 frame with sensor 0 present, sensor 1 absent.
            let back = V3Frame::from_chunk(&f.frame.to_wire()[..f.frame.to_wire().len() - 1]).unwrap().unwrap();
            assert_eq!(back, V3Frame { flags: f.frame.flags | flags::S0_PRESENT, ..f.frame.clone() });
        }
        // The counts are the true motion's: the gyro integrates to the true rotation over 2 s (within
        // noise, bias and one LSB), gravity points up, the field north and down.
        let mut q = to_fq(frames[0].truth[0].as_ref().unwrap());
        for w in frames.windows(2) {
            let g = w[1].frame.sensors[0].unwrap().gyr.map(|c| (c as f64 / 16.4).to_radians());
            let dt = w[1].t - w[0].t;
            let n = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            if n > 0.0 {
                q = q * Quat::from_axis_angle([g[0] / n, g[1] / n, g[2] / n], n * dt);
            }
        }
        let truth = to_fq(frames[399].truth[0].as_ref().unwrap());
        let err = q.angle_to(truth).to_degrees();
        assert!(err < 1.5, "gyro integration {err}° from the truth after 2 s");
        let moved = to_fq(frames[0].truth[0].as_ref().unwrap()).angle_to(truth).to_degrees();
        assert!(moved > 10.0, "the segment moved {moved}°");
        let f = &frames[399];
        let s = f.frame.sensors[0].unwrap();
        let qt = to_fq(f.truth[0].as_ref().unwrap());
        let up = qt.rotate(s.acc.map(|c| c as f64 / 2048.0));
        assert!((up[2] - 1.0).abs() < 0.02 && up[0].abs() < 0.02, "gravity reaction {up:?}");
    }

    #[test]
    fn truth_lines_round_trip() {
        let body = Body::table1();
        let motion = Motion::new(body.clone());
        let mut u = V3Unit::new("N0", [Some((0, Rot::identity())), Some((1, Rot::identity()))], 200.0, 0.99, 1);
        u.boot(0.0, 5);
        let f = u.next_frame(&motion);
        let l = truth_line(1_700_000_000_000_000, &f);
        let p = parse_truth_line(&l).unwrap();
        assert_eq!((p.unix_us, p.sou.as_str(), p.seq, p.t_us), (1_700_000_000_000_000, "N0", 0, 4));
        assert!(p.q[0].is_some() && p.q[1].is_some());
        assert_eq!(parse_truth_line("1700000000000000 N1,1,2,3,4,5,6"), None);
    }
}
