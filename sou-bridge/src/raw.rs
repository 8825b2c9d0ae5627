//! Where a raw-mode unit's v3 frame becomes an orientation: per port, per unit, per sensor.
//!
//! For each frame: the unit's 32-bit `micros()` is unwrapped (a step back that is not a wrap is a
//! clock jump: the unit reset); the frame's time of validity is the unit's time mapped through its
//! estimated offset and rate ([`UnitClock`]); each present sensor's counts are turned into SI units
//! (the frame's ranges, then the calibration file) and fused by VQF 9D with the frame's real Δt
//! (the unit's Δt times the estimated rate). A saturated axis is fused as it is, counted and flagged;
//! a magnetometer overflow skips that magnetometer update; a sensor that is missing, or frozen
//! (accelerometer and gyro counts unchanged for a second), is published as missing — never as a
//! valid orientation — and not fused until its counts change. No operation here can panic or yield NaN on any frame.

use mocap_fusion::{MagInput, Quat, SamplePeriods, Vqf};
use mocap_wire::calibration::{to_si, ImuSi};
pub use mocap_wire::calibration::{Calibration, SensorCalibration};
use mocap_wire::frame::{flags, ranges};
use mocap_wire::sample::clipped;
use mocap_wire::{Orientation, V3Frame};
use serde_json::json;

use crate::unitclock::UnitClock;

/// Nominal periods a filter starts with before the unit's own Δt is known (s).
const NOMINAL_GYR_S: f64 = 0.005;
const NOMINAL_MAG_S: f64 = 0.010;
/// A sensor whose accelerometer and gyro counts do not change for this long (unit µs) is frozen.
const FROZEN_AFTER_US: u64 = 1_000_000;
/// A unit Δt beyond this (µs) is a clock jump, not a gap.
const MAX_GAP_US: u64 = 2_000_000;

/// Reads and checks a calibration file (the layout is mocap-wire's); the error names the file and
/// what is wrong.
pub fn load_calibration(path: &std::path::Path) -> anyhow::Result<Calibration> {
    let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("--calibration {}: {e}", path.display()))?;
    Calibration::parse(&text).map_err(|e| anyhow::anyhow!("--calibration {}: {e}", path.display()))
}

/// The calibration the port tasks apply, reloadable while the bridge runs (control command
/// `calibration reload`): each port task checks the version at every frame.
pub struct CalibrationStore {
    path: Option<std::path::PathBuf>,
    current: std::sync::RwLock<std::sync::Arc<Calibration>>,
    version: std::sync::atomic::AtomicU64,
}

impl CalibrationStore {
    /// Loads `path` (None: no calibration); an error names the file and the field.
    pub fn open(path: Option<std::path::PathBuf>) -> anyhow::Result<Self> {
        let c = match &path {
            Some(p) => load_calibration(p)?,
            None => Calibration::default(),
        };
        Ok(CalibrationStore { path, current: std::sync::RwLock::new(std::sync::Arc::new(c)), version: 0.into() })
    }

    pub fn current(&self) -> std::sync::Arc<Calibration> {
        self.current.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    pub fn version(&self) -> u64 {
        self.version.load(std::sync::atomic::Ordering::Acquire)
    }

    /// Reads the file again. On an error the calibration in use is kept.
    pub fn reload(&self) -> anyhow::Result<serde_json::Value> {
        let path = self.path.as_ref().ok_or_else(|| anyhow::anyhow!("the bridge was started without --calibration"))?;
        let c = load_calibration(path)?;
        let nodes: Vec<String> = c.sensors.keys().cloned().collect();
        *self.current.write().unwrap_or_else(|p| p.into_inner()) = std::sync::Arc::new(c);
        self.version.fetch_add(1, std::sync::atomic::Ordering::AcqRel);
        Ok(json!({ "file": path, "sensors": nodes }))
    }
}

/// Per-sensor counters and state, for the status JSON.
#[derive(Debug, Default, Clone)]
struct SensorStats {
    frames: u64,
    missing: u64,
    frozen: u64,
    clipped_acc: u64,
    clipped_gyr: u64,
    mag_fresh: u64,
    mag_overflow: u64,
    /// Unit µs of the last fresh magnetometer sample, and an average interval between them.
    last_mag_us: Option<u64>,
    mag_interval_us: Option<f64>,
}

struct Sensor {
    node: String,
    vqf: Option<Vqf>,
    /// Counts of the last frame (acc + gyro) and the unit µs they first appeared.
    last_counts: Option<([i16; 6], u64)>,
    stats: SensorStats,
    calibration: Option<SensorCalibration>,
    /// Whether the filter's nominal period has been set from a real frame interval.
    period_known: bool,
}

impl Sensor {
    fn new(node: String) -> Self {
        Sensor { node, vqf: None, last_counts: None, stats: SensorStats::default(), calibration: None, period_known: false }
    }
}

/// What one frame amounted to.
#[derive(Debug, Clone, PartialEq)]
pub struct Processed {
    /// Time of validity on the bridge's clock, Unix µs: strictly increasing, never after `arrival_us`.
    pub t_us: u64,
    /// The frame's arrival, Unix µs: its read's time, or 1 µs after the previous frame's when one
    /// read held both (see [`RawUnit::process`]).
    pub arrival_us: u64,
    /// The unit's `micros()`, unwrapped.
    pub device_t_us: u64,
    /// The fused orientations (NWU) of the valid sensors.
    pub nodes: [Option<Orientation>; 2],
    /// `mocap_wire::sample::clipped` bits of the frame.
    pub clipped: u8,
}

/// One raw-mode unit on one port.
pub struct RawUnit {
    pub sou: String,
    clock: UnitClock,
    /// Unwrapping of the unit's 32-bit µs.
    last_raw_us: Option<u32>,
    high: u64,
    last_unit_us: Option<u64>,
    last_arrival_us: Option<u64>,
    last_seq: Option<u32>,
    /// Frames, unit-seq gaps, clock jumps.
    frames: u64,
    seq_gaps: u64,
    clock_jumps: u64,
    last_ranges: u8,
    sensors: [Sensor; 2],
    /// Unit µs of the first frame of the current frame-rate window, and frames since.
    rate_window: Option<(u64, u64)>,
    frame_hz: f64,
}

impl RawUnit {
    pub fn new(sou: &str) -> Self {
        RawUnit {
            sou: sou.to_string(),
            clock: UnitClock::default(),
            last_raw_us: None,
            high: 0,
            last_unit_us: None,
            last_arrival_us: None,
            last_seq: None,
            frames: 0,
            seq_gaps: 0,
            clock_jumps: 0,
            last_ranges: 0,
            sensors: [Sensor::new(mocap_body::node_id(sou, 0)), Sensor::new(mocap_body::node_id(sou, 1))],
            rate_window: None,
            frame_hz: 0.0,
        }
    }

    /// Applies a (re)loaded calibration: each sensor takes its entry; a running filter takes the gyro
    /// bias start value too.
    pub fn calibrate(&mut self, cal: &Calibration) {
        for s in &mut self.sensors {
            s.calibration = cal.sensors.get(&s.node).cloned();
            if let (Some(v), Some(c)) = (&mut s.vqf, &s.calibration) {
                if let Some(b) = c.gyro_bias_dps {
                    v.set_bias(b.map(f64::to_radians), c.gyro_bias_sigma_dps.map(f64::to_radians));
                }
            }
        }
    }

    /// Unwraps the unit's µs; `true` in the second value if the clock jumped (a unit reset).
    fn unwrap(&mut self, raw: u32) -> (u64, bool) {
        let mut jumped = false;
        if let Some(last) = self.last_raw_us {
            if raw < last {
                if last - raw > u32::MAX / 2 {
                    self.high += 1 << 32;
                } else {
                    jumped = true;
                }
            }
        }
        self.last_raw_us = Some(raw);
        let t = self.high + raw as u64;
        if let Some(prev) = self.last_unit_us {
            if t > prev + MAX_GAP_US {
                jumped = true;
            }
        }
        (t, jumped)
    }

    /// Processes one frame that arrived at `arrival_us` (the bridge's Unix µs).
    pub fn process(&mut self, f: &V3Frame, arrival_us: u64) -> Processed {
        self.frames += 1;
        if let Some(prev) = self.last_seq {
            if f.seq != prev.wrapping_add(1) {
                self.seq_gaps += 1;
                // An interval across lost frames is not the magnetometer's period.
                for s in &mut self.sensors {
                    s.stats.last_mag_us = None;
                }
            }
        }
        self.last_seq = Some(f.seq);
        let (unit_us, jumped) = self.unwrap(f.t_us);
        if jumped {
            self.clock_jumps += 1;
            self.clock.reset();
            self.last_unit_us = None;
            self.rate_window = None;
            for s in &mut self.sensors {
                s.last_counts = None;
                s.stats.last_mag_us = None;
            }
        }
        // Frames from one read share its time. The later of two is taken to arrive 1 µs after the
        // earlier, so that times of validity can both strictly increase and never pass their
        // arrival (with equal arrivals the clock's clamp to the arrival and its +1 µs against a
        // repeat contradict: a time of validity 1 µs after its arrival, caught by the firmware
        // test `v3_through_the_bridge`). Unlike a v1/v2 line's (hub.rs), a frame's log row is
        // its time of validity, so this never splits a log row from its recorded row.
        let arrival_us = match self.last_arrival_us {
            Some(l) if arrival_us <= l => l + 1,
            _ => arrival_us,
        };
        self.last_arrival_us = Some(arrival_us);
        let t_us = self.clock.observe(unit_us, arrival_us);
        let dt = self.last_unit_us.map(|p| unit_us.saturating_sub(p) as f64 * 1e-6 * self.clock.rate());
        self.last_unit_us = Some(unit_us);
        match self.rate_window {
            Some((t0, n)) if unit_us > t0 + 2_000_000 => {
                self.frame_hz = n as f64 / ((unit_us - t0) as f64 * 1e-6 * self.clock.rate());
                self.rate_window = Some((unit_us, 0));
            }
            Some((t0, n)) => self.rate_window = Some((t0, n + 1)),
            None => self.rate_window = Some((unit_us, 0)),
        }
        self.last_ranges = f.ranges;
        let mut nodes = [None, None];
        for (k, slot) in nodes.iter_mut().enumerate() {
            let s = &mut self.sensors[k];
            s.stats.frames += 1;
            let Some(imu) = &f.sensors[k] else {
                s.stats.missing += 1;
                s.last_counts = None;
                s.stats.last_mag_us = None;
                continue;
            };
            let (acc_sat, gyr_sat) = imu.saturated();
            s.stats.clipped_acc += acc_sat as u64;
            s.stats.clipped_gyr += gyr_sat as u64;
            let fresh = f.flags & flags::mag_fresh(k) != 0;
            let overflow = f.flags & flags::mag_overflow(k) != 0;
            if fresh {
                s.stats.mag_fresh += 1;
                if let Some(l) = s.stats.last_mag_us {
                    let iv = unit_us.saturating_sub(l) as f64;
                    s.stats.mag_interval_us = Some(s.stats.mag_interval_us.map_or(iv, |m| 0.95 * m + 0.05 * iv));
                }
                s.stats.last_mag_us = Some(unit_us);
            }
            s.stats.mag_overflow += (fresh && overflow) as u64;
            let counts = [imu.acc[0], imu.acc[1], imu.acc[2], imu.gyr[0], imu.gyr[1], imu.gyr[2]];
            let frozen = match s.last_counts {
                Some((c, since)) if c == counts => unit_us.saturating_sub(since) >= FROZEN_AFTER_US,
                _ => {
                    s.last_counts = Some((counts, unit_us));
                    false
                }
            };
            if frozen {
                // A stuck sensor's counts are not measurements: the filter carries on without
                // them (fed, they would look like perfect rest and pull the gyro-bias estimate).
                s.stats.frozen += 1;
                continue;
            }
            let ImuSi { gyr, acc, mag } = to_si(imu, f.ranges, s.calibration.as_ref());
            let vqf = match &mut s.vqf {
                Some(v) => v,
                None => {
                    let gyr_s = dt.filter(|d| *d > 0.0 && *d < 0.1).unwrap_or(NOMINAL_GYR_S);
                    let periods = SamplePeriods { gyr_s, acc_s: gyr_s, mag_s: NOMINAL_MAG_S.max(gyr_s) };
                    match Vqf::new(periods) {
                        Ok(mut v) => {
                            if let Some(b) = s.calibration.as_ref().and_then(|c| c.gyro_bias_dps) {
                                v.set_bias(
                                    b.map(f64::to_radians),
                                    s.calibration.as_ref().and_then(|c| c.gyro_bias_sigma_dps).map(f64::to_radians),
                                );
                            }
                            s.vqf.insert(v)
                        }
                        Err(_) => continue,
                    }
                }
            };
            // The filter was made before the unit's frame interval was known: take it as the
            // nominal period once it is (the period tracking then follows it, but only within
            // ±25 % of where it starts, and a unit need not run at 200 Hz).
            if !s.period_known {
                if let Some(d) = dt.filter(|d| *d > 0.0 && *d < 0.1) {
                    let p = vqf.periods();
                    if (d / p.gyr_s - 1.0).abs() > 1e-4 {
                        let _ = vqf.set_periods(SamplePeriods { gyr_s: d, acc_s: d, mag_s: p.mag_s.max(d) });
                    }
                    s.period_known = true;
                }
            }
            let mag_in = match (fresh, overflow) {
                (true, false) => MagInput::Fresh(mag),
                (true, true) => MagInput::Overflow,
                _ => MagInput::None,
            };
            let out = vqf.update(gyr, acc, mag_in, dt.filter(|d| *d > 0.0));
            if out.skipped.is_some() {
                continue;
            }
            let q: Quat<f64> = vqf.quaternion();
            let n = (q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z).sqrt();
            if n.is_finite() && (n - 1.0).abs() < 0.01 {
                *slot = Some(Orientation::Quat { w: q.w / n, x: q.x / n, y: q.y / n, z: q.z / n });
            }
        }
        Processed { t_us, arrival_us, device_t_us: unit_us, nodes, clipped: clipped::of(&f.sensors) }
    }

    /// The unit's part of the bridge status: clock, rates, per-sensor fusion state.
    pub fn status(&self) -> serde_json::Value {
        let sensors: Vec<serde_json::Value> = self
            .sensors
            .iter()
            .map(|s| {
                let (rest, bias, sigma, dist, stats) = match &s.vqf {
                    Some(v) => {
                        let b = v.bias();
                        (
                            Some(v.rest_detected()),
                            Some(b.deg_s()),
                            Some(b.sigma_rad_s.to_degrees()),
                            Some(v.mag_disturbance()),
                            Some(v.stats()),
                        )
                    }
                    None => (None, None, None, None, None),
                };
                let mag_hz = s.stats.mag_interval_us.filter(|m| *m > 0.0).map(|m| 1e6 / (m * self.clock.rate()));
                json!({
                    "node": s.node,
                    "frame_hz": self.frame_hz,
                    "mag_hz": mag_hz,
                    "rest": rest,
                    "bias_dps": bias,
                    "bias_sigma_dps": sigma,
                    "mag_disturbance": dist,
                    "clipped_acc": s.stats.clipped_acc,
                    "clipped_gyr": s.stats.clipped_gyr,
                    "missing": s.stats.missing,
                    "frozen": s.stats.frozen,
                    "mag_fresh": s.stats.mag_fresh,
                    "mag_overflow": s.stats.mag_overflow,
                    "fusion_skipped": stats.map(|x| x.skipped()),
                    "acc_unusable": stats.map(|x| x.acc_unusable),
                    "calibrated": s.calibration.is_some(),
                })
            })
            .collect();
        json!({
            "frames": self.frames,
            "ranges": { "gyro_dps": ranges::gyro_full_scale_dps(self.last_ranges), "accel_g": ranges::accel_full_scale_g(self.last_ranges) },
            "clock": { "rate": self.clock.rate(), "span_s": self.clock.span_s(), "fits": self.clock.fits },
            "unit_seq_gaps": self.seq_gaps,
            "clock_jumps": self.clock_jumps,
            "sensors": sensors,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocap_wire::RawImu;

    /// Counts of a sensor at rest, level (z up), with a field to the north and down.
    fn level(k: i16) -> RawImu {
        RawImu::from_counts([k, -k, 2048, 0, 0, 0, 160, 0, -290])
    }

    fn frame(seq: u32, t_us: u32, s0: Option<RawImu>, s1: Option<RawImu>, fl: u8) -> V3Frame {
        let mut flags = fl;
        if s0.is_some() {
            flags |= flags::S0_PRESENT;
        }
        if s1.is_some() {
            flags |= flags::S1_PRESENT;
        }
        V3Frame { sou: "N3".into(), seq, t_us, flags, ranges: ranges::FULL, sensors: [s0, s1] }
    }

    fn angle_to_identity(o: &Orientation) -> f64 {
        match o {
            Orientation::Quat { w, .. } => 2.0 * w.abs().min(1.0).acos().to_degrees(),
            _ => f64::NAN,
        }
    }

    /// A USB adapter delivers frames in bursts, so one read often holds several: they share its
    /// time. Their times of validity still strictly increase and none is after its arrival.
    #[test]
    fn frames_of_one_read_are_valid_in_order_and_never_after_they_arrived() {
        let mut u = RawUnit::new("N3");
        let mut last: Option<Processed> = None;
        for k in 0..4000u32 {
            // Reads every 16 ms, each taking the frames of the last 16 ms (three or four), and a
            // bridge that now and then reads 40 ms late, so the line runs above some arrivals.
            let read = (k as u64 * 5000 / 16_000 + 1) * 16_000 + if k % 500 < 8 { 40_000 } else { 0 };
            let p = u.process(&frame(k, k * 5000, Some(level(1)), None, flags::S0_MAG_FRESH), 2_000_000_000 + read);
            assert!(p.t_us <= p.arrival_us, "frame {k}: valid at {} after its arrival {}", p.t_us, p.arrival_us);
            if let Some(l) = &last {
                assert!(p.t_us > l.t_us && p.arrival_us > l.arrival_us, "frame {k}: times must strictly increase");
            }
            last = Some(p);
        }
    }

    /// The reported magnetometer rate is the magnetometer's, also just after frames were lost:
    /// the interval across a gap is not averaged in (it was, and read 86 Hz for 100 Hz here).
    #[test]
    fn lost_frames_do_not_lower_the_reported_magnetometer_rate() {
        let mut u = RawUnit::new("N3");
        let mut k = 0u32;
        for n in 0..1100u32 {
            if n == 1000 {
                k += 81; // 81 frames lost: 405 ms
            }
            let fresh = if k.is_multiple_of(2) { flags::S0_MAG_FRESH } else { 0 };
            u.process(&frame(k, k * 5000, Some(level(1)), None, fresh), 1_000_000_000 + k as u64 * 5000 + 1200);
            k += 1;
        }
        let st = u.status();
        assert_eq!(st["unit_seq_gaps"], 1, "{st}");
        let hz = st["sensors"][0]["mag_hz"].as_f64().unwrap();
        assert!((hz - 100.0).abs() < 1.0, "mag_hz {hz} after a gap, the magnetometer runs at 100 Hz");
    }

    #[test]
    fn a_level_unit_at_rest_converges_and_times_follow_the_units_clock() {
        let mut u = RawUnit::new("N3");
        let mut last = None;
        for k in 0..2000u32 {
            // The unit's clock wraps during the run; arrivals 1.2 ms after the reads.
            let t = 0xFFFF_0000u32.wrapping_add(k * 5000);
            let p = u.process(
                &frame(k, t, Some(level((k % 3) as i16)), Some(level(1)), flags::S0_MAG_FRESH | flags::S1_MAG_FRESH),
                1_000_000_000 + k as u64 * 5000 + 1200,
            );
            if let Some(l) = last {
                assert!(p.t_us > l);
            }
            last = Some(p.t_us);
            if k > 1000 {
                // Heading: x to the magnetic north → identity in NWU.
                let e = angle_to_identity(p.nodes[0].as_ref().expect("sensor 0 valid"));
                assert!(e < 2.0, "frame {k}: {e}° from level north");
            }
        }
        let st = u.status();
        assert_eq!(st["clock_jumps"], 0, "the wrap of micros() is not a jump: {st}");
        assert_eq!(st["unit_seq_gaps"], 0);
        assert!((st["sensors"][0]["frame_hz"].as_f64().unwrap() - 200.0).abs() < 1.0, "{st}");
        assert_eq!(st["sensors"][0]["rest"], true, "{st}");
    }

    #[test]
    fn a_unit_at_another_rate_gets_its_own_period() {
        // 285.7 Hz (BROAD's rate), far outside the tracking window around the 5 ms start value.
        let mut u = RawUnit::new("N3");
        for k in 0..1000u32 {
            // A count of noise: a real sensor's, never frozen.
            u.process(&frame(k, k * 3500, Some(level((k % 2) as i16)), None, flags::S0_MAG_FRESH), 1_000_000 + k as u64 * 3500 + 800);
        }
        let p = u.sensors[0].vqf.as_ref().unwrap().periods();
        assert!((p.gyr_s - 0.0035).abs() < 1e-7 && (p.acc_s - 0.0035).abs() < 1e-7, "{p:?}");
        assert!((p.mag_s - 0.0035).abs() < 1e-6, "the magnetometer is fresh every frame: {p:?}");
    }

    #[test]
    fn a_stuck_sensor_is_not_fused() {
        // At rest, level and north; then the sensor sticks mid-turn (its last frame repeated:
        // 30 °/s about z) for 3 s; then it is read again, at rest where it was.
        let mut u = RawUnit::new("N3");
        let mut k = 0u32;
        let mut feed = |u: &mut RawUnit, imu: RawImu| {
            k += 1;
            u.process(&frame(k, k * 5000, Some(imu), None, flags::S0_MAG_FRESH), 1_000_000 + k as u64 * 5000 + 1000)
        };
        for j in 0..2000 {
            feed(&mut u, level((j % 3) as i16));
        }
        let before = feed(&mut u, level(1)).nodes[0].expect("valid at rest");
        let stuck = RawImu::from_counts([0, 0, 2048, 0, 0, 492, 160, 0, -290]);
        for _ in 0..600 {
            feed(&mut u, stuck);
        }
        let after = feed(&mut u, level(2)).nodes[0].expect("valid again once the counts change");
        // Fed, the stuck 30 °/s would have turned it by up to 60° (the 1 s before the freeze is
        // found is fused: up to 30°, which VQF's magnetometer correction then pulls back).
        let (b, a) = (angle_to_identity(&before), angle_to_identity(&after));
        assert!(a < b + 31.0, "{b}° from level north before the sensor stuck, {a}° after");
        assert!(u.status()["sensors"][0]["frozen"].as_u64().unwrap() >= 390, "{}", u.status());
    }

    #[test]
    fn bad_frames_are_counted_and_never_valid() {
        let mut u = RawUnit::new("N3");
        let mut t = 1_000u32;
        let mut seq = 0u32;
        // Arrivals run on the bridge's clock, 5 ms apart, whatever the unit's clock does.
        let mut arrival = 5_000_000u64;
        let mut next = |u: &mut RawUnit, s0: Option<RawImu>, fl: u8, step: u32| {
            t = t.wrapping_add(step);
            seq = seq.wrapping_add(1);
            arrival += 5000;
            u.process(&frame(seq, t, s0, Some(level(0)), fl), arrival)
        };
        // Saturated axes: fused, counted, flagged.
        let sat = RawImu::from_counts([i16::MIN, 0, 2048, 32767, 0, 0, 0, 0, 0]);
        let p = next(&mut u, Some(sat), 0, 5000);
        assert_eq!(p.clipped, clipped::S0_ACC | clipped::S0_GYR);
        assert!(p.nodes[0].is_some(), "a saturated sample is still fused");
        // A missing sensor: None, counted.
        let p = next(&mut u, None, 0, 5000);
        assert!(p.nodes[0].is_none() && p.nodes[1].is_some());
        // Frozen: identical acc/gyro counts for over a second → no longer valid.
        let still = RawImu::from_counts([5, 6, 2040, 1, 2, 3, 100, 0, -200]);
        let mut frozen_seen = false;
        for _ in 0..300 {
            let p = next(&mut u, Some(still), 0, 5000);
            frozen_seen |= p.nodes[0].is_none();
        }
        assert!(frozen_seen, "a frozen sensor was published as valid for 1.5 s");
        // Overflowing magnetometer and garbage values: never NaN.
        let wild = RawImu::from_counts([0, 0, 0, i16::MAX, i16::MIN, i16::MAX, i16::MAX, i16::MIN, 0]);
        for _ in 0..50 {
            let p = next(&mut u, Some(wild), flags::S0_MAG_FRESH | flags::S0_MAG_OVERFLOW, 5000);
            if let Some(Orientation::Quat { w, x, y, z }) = p.nodes[0] {
                assert!([w, x, y, z].iter().all(|v| v.is_finite()));
            }
        }
        // A unit clock that jumps back (reset) and one that leaps ahead.
        let p0 = next(&mut u, Some(level(0)), 0, 5000).t_us;
        let p1 = next(&mut u, Some(level(1)), 0, 0u32.wrapping_sub(300_000)).t_us;
        let p2 = next(&mut u, Some(level(2)), 0, 10_000_000).t_us;
        assert!(p1 > p0 && p2 > p1, "times must keep increasing across clock jumps");
        let st = u.status();
        assert_eq!(st["clock_jumps"], 2, "{st}");
        let s0 = &st["sensors"][0];
        assert_eq!((s0["clipped_acc"].as_u64(), s0["clipped_gyr"].as_u64(), s0["missing"].as_u64()), (Some(1), Some(51), Some(1)), "{s0}");
        assert!(s0["frozen"].as_u64().unwrap() > 50, "{s0}");
        assert_eq!(s0["mag_overflow"], 50, "{s0}");
    }

    #[test]
    fn calibration_files_are_checked_and_applied() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("cal.json");
        std::fs::write(
            &p,
            r#"{"format": 1, "sensors": {"N3_0": {"acc_offset_g": [0.1, 0, 0], "acc_scale": [1, 1, 1.5],
            "mag_hard_iron_ut": [10, 0, 0], "mag_soft_iron": [[2,0,0],[0,1,0],[0,0,1]], "gyro_bias_dps": [1, 0, 0]}}}"#,
        )
        .unwrap();
        let c = load_calibration(&p).unwrap();
        let imu = RawImu::from_counts([2048, 0, 2048, 164, 0, 0, 100, 0, 0]);
        let ImuSi { gyr: g, acc: a, mag: m } = to_si(&imu, ranges::FULL, c.sensors.get("N3_0"));
        let big_g = mocap_wire::calibration::G;
        assert!((a[0] - 0.9 * big_g).abs() < 1e-9 && (a[2] - 1.5 * big_g).abs() < 1e-9, "{a:?}");
        assert!((m[0] - 2.0 * (15.0 - 10.0)).abs() < 1e-9, "{m:?}");
        assert!((g[0] - 10f64.to_radians()).abs() < 1e-9, "{g:?}");
        // The parser's refusals are tested in mocap_wire::calibration; here: the bridge's error names
        // the file as well as what is wrong in it.
        for (bad, why) in [(r#"{"format": 1, "sensors": {"N3_0": {"acc_scale": [1, 1, 9]}}}"#, "acc_scale"), ("not json", "cal.json")] {
            std::fs::write(&p, bad).unwrap();
            let e = format!("{:#}", load_calibration(&p).unwrap_err());
            assert!(e.contains(why) && e.contains("cal.json"), "{bad}: {e}");
        }
    }
}
