//! `mocap-process fuse SESSION -o OUT --filter vqf|vqf-offline|madgwick`: fuses a recorded session's
//! raw channels again — with the offline filter, another calibration file, or just to check the
//! bridge — into a new session directory that `mocap-process run` (and the Python package) read.
//!
//! Per raw-mode SOU, per sensor:
//! * counts → SI units with the frame's `ranges` byte and the calibration file if given
//!   ([`mocap_wire::calibration`], the bridge's own parser and conversion);
//! * Δt = the unit's µs since the sensor's previous frame × the rate the bridge mapped the unit's
//!   clock with, fitted offline from the frames' time of validity against the unit's µs
//!   ([`crate::raw_session::clock_segments`]);
//! * the magnetometer only when its fresh bit is set; an overflow skips that update;
//! * a missing sensor is not fused and is missing in the output (`nan` in Table 4); a frozen one
//!   (accelerometer and gyro counts unchanged for 1 s: a stuck sensor) is treated as missing from
//!   then until its counts change, never fed to a filter (stuck values look like perfect rest, and
//!   the offline filter's backward pass would carry them into the real data before them); a
//!   skipped row (bad Δt) is missing — the bridge's rules;
//! * a hole in a sensor's data — more than [`HOLE_US`] (50 ms) between its frames (the sensor
//!   missing or frozen, frames lost), a unit reset or a bridge restart — starts the filter again after it
//!   (the orientation across it is unknown), keeping the gyro-bias estimate.
//!
//! `--filter vqf` is the bridge's online VQF run the bridge's way (nominal 5 ms / 10 ms periods at
//! start, then tracked; the calibration's gyro bias as the start value). On a session that holds a
//! unit's stream from its first frame it equals what the bridge published within a few hundredths
//! of a degree (the e2e test measured a worst 0.008° on a quiet machine, 0.021–0.037° under load;
//! it allows 0.1°), the only difference being the clock rate: the bridge integrates with
//! its live estimate, the re-fuse with the fit over the whole segment. The bridge's estimate is 1
//! until its first fit (about 1 s), so a unit moving from power-on with a clock 1 % off differs by
//! up to ~0.3° for tens of seconds (the bridge's error). A recording started mid-stream starts the
//! filter at its first frame and converges to the bridge's within VQF's time constants (τ_acc 3 s,
//! τ_mag 9 s; longer in a disturbed field). After a hole the two differ (the bridge carries on).
//! `vqf-offline` is [`mocap_fusion::offline_vqf_rows`] over each run of a sensor's rows, the next
//! run starting from the bias the previous one ended with; `madgwick` is mocap-fusion's Madgwick
//! (β, `--xio`), started from the first accelerometer (+ magnetometer) sample, with the last fresh
//! magnetometer value on every update.
//!
//! The output directory gets `raw.csv` (`raw-<rig>.csv` per rig when several), Table 4 in time
//! order with each frame's time of validity; `samples.mcap` with one fused `SouSample` per raw frame
//! on `mocap/<rig>/sou/<SOU>` (the frame's epoch, seq, time of validity and device stamp, the
//! orientation as `Orientation::Quat`), SOUs without raw channels copied as they were recorded;
//! and `session.json`: the source session's, with `"fused"` saying how (filter, source,
//! calibration, each unit's clock segments and rates, per-sensor counts) and a note. No wall-clock
//! time goes in: the same input gives the same bytes.
//!
//! Bounded memory: frames go to per-SOU spool files on disk (74 bytes a frame, in a temporary
//! directory inside the output, removed at the end), one sensor is fused at a time, and the output
//! is merged from files. The largest allocation is one sensor's rows: 28 bytes a row (its counts,
//! flags, Δt, frame index) plus, for `vqf-offline`, the filter's 97 — 90 MB per hour of recording
//! at 200 Hz (20 MB for the online filters), whatever the number of SOUs.

use std::collections::{BTreeMap, BTreeSet, BinaryHeap};
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use mocap_fusion::{
    from_acc, from_acc_mag, measure_periods, offline_vqf_rows, Madgwick, MagInput, Mode, OfflineOut, OfflineRow, OfflineRows, OfflineSink,
    Quat, Real, SamplePeriods, Vqf, VqfParams,
};
use mocap_wire::calibration::{to_si, Calibration, ImuSi, SensorCalibration};
use mocap_wire::frame::flags;
use mocap_wire::{encode, keys, Orientation, SouSample, WIRE_VERSION};
use serde_json::json;

use crate::fuse::Filter;
use crate::raw_session::{
    clock_segments, io_err, new_segment, scan, ClockSegment, Frame, Message, ScanReport, SessionError, Spool, SpoolFile, MCAP_FILE,
};
use crate::session_heading::{HeadingMode, HeadingPlan, UnitFiles};

/// Options of a session fuse.
#[derive(Debug, Clone)]
pub struct SessionFuseOptions {
    pub filter: Filter,
    /// Madgwick's β (default [`crate::fuse::DEFAULT_BETA`]).
    pub beta: Option<f64>,
    /// Madgwick in x-io's f32 arithmetic.
    pub xio: bool,
    /// Gyro + accelerometer only.
    pub imu: bool,
    /// The calibration file (its path, for the record, and its contents).
    pub calibration: Option<(PathBuf, Calibration)>,
    /// Where the heading comes from ([`crate::session_heading`]); `Mag`: each sensor's own fusion.
    pub heading: HeadingMode,
    /// The T-pose window (s of the session, as `run --tpose`): the joint axes in the sensors' frames.
    pub tpose: Option<(f64, f64)>,
    /// The body whose hinges are corrected (default: the built-in human12).
    pub body: Option<mocap_body::Body>,
}

/// Nominal periods the bridge starts each sensor's filter with (s): sou-bridge/src/raw.rs.
const NOMINAL_GYR_S: f64 = 0.005;
const NOMINAL_MAG_S: f64 = 0.010;
/// Counts unchanged this long (unit µs) make a sensor frozen, as on the bridge.
const FROZEN_AFTER_US: u64 = 1_000_000;
/// No Δt for a row: the first of a run (see [`HOLE_US`]).
const NO_DT: u32 = u32::MAX;
/// A sensor's rows further apart than this (unit µs) leave a hole the filter cannot bridge (the
/// sensor missing, frames lost): the filter starts again after it, keeping its gyro-bias estimate.
const HOLE_US: u64 = 50_000;

const B_FRESH: u8 = 1;
const B_OVERFLOW: u8 = 2;
/// A row of a stuck sensor's last second before it was found frozen: left out of the offline filter.
const B_STUCK: u8 = 4;

/// One sensor's frames, as compact as the filters allow (28 bytes a row); counts are converted to
/// SI units when a filter asks for a row.
struct SensorRows<'a> {
    counts: Vec<[i16; 9]>,
    bits: Vec<u8>,
    ranges: Vec<u8>,
    dt_us: Vec<u32>,
    frame: Vec<u32>,
    /// (first row, rate) of each clock segment with rows, ascending.
    seg_rows: Vec<(u32, f64)>,
    cal: Option<&'a SensorCalibration>,
    imu_only: bool,
}

/// What a sensor's frames held.
#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct SensorCounts {
    pub node: String,
    /// Frames of its SOU; of them, rows where the sensor was present, and missing.
    pub frames: u64,
    pub present: u64,
    pub missing: u64,
    /// Present rows inside a frozen stretch (not fused, written as missing).
    pub frozen: u64,
    pub mag_fresh: u64,
    pub mag_overflow: u64,
    /// Rows with a saturated accelerometer / gyro axis (fused as they are).
    pub clipped_acc: u64,
    pub clipped_gyr: u64,
    /// Runs the rows fell into: the filter started again after each hole (a clock restart, or the
    /// sensor's data missing for more than 50 ms).
    pub runs: u64,
    /// Rows the filter skipped (bad Δt) and rows written with an orientation.
    pub skipped: u64,
    pub valid: u64,
    /// The filter's last gyro-bias estimate, °/s (VQF).
    pub bias_dps: Option<[f64; 3]>,
    /// Share of the rows at rest (VQF).
    pub rest_share: Option<f64>,
    pub calibrated: bool,
}

impl<'a> SensorRows<'a> {
    fn len(&self) -> usize {
        self.counts.len()
    }

    fn rate(&self, i: usize) -> f64 {
        let k = self.seg_rows.partition_point(|s| s.0 as usize <= i);
        self.seg_rows[k.saturating_sub(1)].1
    }

    fn dt(&self, i: usize) -> Option<f64> {
        let d = self.dt_us[i];
        (d != NO_DT).then(|| d as f64 * 1e-6 * self.rate(i))
    }

    fn si(&self, i: usize) -> ImuSi {
        to_si(&mocap_wire::RawImu::from_counts(self.counts[i]), self.ranges[i], self.cal)
    }

    fn mag(&self, i: usize, si: &ImuSi) -> MagInput {
        if self.imu_only {
            return MagInput::None;
        }
        match (self.bits[i] & B_FRESH != 0, self.bits[i] & B_OVERFLOW != 0) {
            (true, false) => MagInput::Fresh(si.mag),
            (true, true) => MagInput::Overflow,
            _ => MagInput::None,
        }
    }

    /// Whether row `i` starts a run (the first row, or the first after a hole).
    fn run_start(&self, i: usize) -> bool {
        self.dt_us[i] == NO_DT
    }

    /// The offline filter's runs as (first row, rows): split at holes, without stuck rows.
    fn runs(&self) -> Vec<(usize, usize)> {
        let mut v: Vec<(usize, usize)> = Vec::new();
        for i in 0..self.len() {
            if self.bits[i] & B_STUCK != 0 {
                continue;
            }
            match v.last_mut() {
                Some(r) if !self.run_start(i) && r.0 + r.1 == i => r.1 += 1,
                _ => v.push((i, 1)),
            }
        }
        v
    }

    /// Sensor `k`'s rows of a SOU's frames, and what they held.
    fn build(
        spool: &SpoolFile,
        segments: &[ClockSegment],
        k: usize,
        node: &str,
        cal: Option<&'a SensorCalibration>,
        imu_only: bool,
    ) -> Result<(SensorRows<'a>, SensorCounts, Option<f64>), SessionError> {
        let mut present = 0usize;
        let mut r = spool.read()?;
        while let Some(f) = r.next_frame()? {
            present += f.sensors[k].is_some() as usize;
        }
        let mut rows = SensorRows {
            counts: Vec::with_capacity(present),
            bits: Vec::with_capacity(present),
            ranges: Vec::with_capacity(present),
            dt_us: Vec::with_capacity(present),
            frame: Vec::with_capacity(present),
            seg_rows: Vec::new(),
            cal,
            imu_only,
        };
        let mut c = SensorCounts { node: node.to_string(), calibrated: cal.is_some(), ..Default::default() };
        // The first row's interval as the bridge creates its filter with it (its frame's Δt).
        let mut first_dt = None;
        let mut seg = 0usize;
        let mut prev_frame: Option<Frame> = None;
        let mut last_present_us: Option<u64> = None;
        let mut last_counts: Option<([i16; 6], u64)> = None;
        // Rows kept since the counts last changed, and whether they are marked stuck already.
        let (mut stretch, mut marked) = (0usize, false);
        let mut r = spool.read()?;
        let mut i = 0u64;
        let mut seg_pending = true;
        while let Some(f) = r.next_frame()? {
            c.frames += 1;
            let boundary = new_segment(prev_frame.as_ref(), &f);
            if boundary {
                while seg + 1 < segments.len() && segments[seg + 1].start <= i {
                    seg += 1;
                }
                last_present_us = None;
                last_counts = None;
                (stretch, marked) = (0, false);
                seg_pending = true;
            }
            let frame_dt_us = if boundary { None } else { prev_frame.map(|p| f.device.t_us - p.device.t_us) };
            prev_frame = Some(f);
            i += 1;
            let Some(imu) = f.sensors[k] else {
                c.missing += 1;
                last_counts = None;
                (stretch, marked) = (0, false);
                continue;
            };
            c.present += 1;
            let unit_us = f.device.t_us;
            let fresh = f.device.flags & flags::mag_fresh(k) != 0;
            let overflow = f.device.flags & flags::mag_overflow(k) != 0;
            c.mag_fresh += fresh as u64;
            c.mag_overflow += (fresh && overflow) as u64;
            let (sat_acc, sat_gyr) = imu.saturated();
            c.clipped_acc += sat_acc as u64;
            c.clipped_gyr += sat_gyr as u64;
            let six = [imu.acc[0], imu.acc[1], imu.acc[2], imu.gyr[0], imu.gyr[1], imu.gyr[2]];
            let frozen = match last_counts {
                Some((s, since)) if s == six => unit_us.saturating_sub(since) >= FROZEN_AFTER_US,
                _ => {
                    last_counts = Some((six, unit_us));
                    (stretch, marked) = (0, false);
                    false
                }
            };
            if frozen {
                // Not a measurement: like a missing row, and a stretch longer than a hole starts
                // the filter again after it. In hindsight the second before the detection was
                // stuck too: the offline filter leaves it out as well.
                if !marked {
                    let n = rows.bits.len();
                    rows.bits[n - stretch..].iter_mut().for_each(|b| *b |= B_STUCK);
                    marked = true;
                }
                c.frozen += 1;
                continue;
            }
            let dt_us = match last_present_us {
                Some(l) if unit_us - l <= HOLE_US => (unit_us - l) as u32,
                _ => NO_DT,
            };
            c.runs += (dt_us == NO_DT) as u64;
            if rows.counts.is_empty() {
                first_dt = frame_dt_us.map(|d| d as f64 * 1e-6 * segments[seg].rate);
            }
            last_present_us = Some(unit_us);
            if seg_pending {
                rows.seg_rows.push((rows.counts.len() as u32, segments[seg].rate));
                seg_pending = false;
            }
            rows.counts.push(imu.counts());
            rows.bits.push(((fresh as u8) * B_FRESH) | ((overflow as u8) * B_OVERFLOW));
            rows.ranges.push(f.ranges);
            rows.dt_us.push(dt_us);
            rows.frame.push((i - 1) as u32);
            stretch += 1;
        }
        Ok((rows, c, first_dt))
    }
}

impl OfflineRows for SensorRows<'_> {
    fn len(&self) -> usize {
        self.counts.len()
    }
    fn row(&self, i: usize) -> OfflineRow {
        let si = self.si(i);
        OfflineRow { gyr: si.gyr, acc: si.acc, mag: self.mag(i, &si), dt: self.dt(i) }
    }
}

/// Writes one sensor's orientation per frame of its SOU (NaN where it has none), 32 bytes a frame.
pub(crate) struct QuatWriter {
    out: BufWriter<File>,
    path: PathBuf,
    written: u64,
}

impl QuatWriter {
    pub(crate) fn create(path: PathBuf) -> Result<QuatWriter, SessionError> {
        let f = File::create(&path).map_err(io_err(&path))?;
        Ok(QuatWriter { out: BufWriter::with_capacity(256 << 10, f), path, written: 0 })
    }
    /// The orientation of frame `frame` (frames before it that got none are filled with NaN).
    pub(crate) fn put(&mut self, frame: u64, q: Option<[f64; 4]>) -> Result<(), SessionError> {
        self.fill(frame)?;
        self.write(q)
    }
    fn fill(&mut self, upto: u64) -> Result<(), SessionError> {
        while self.written < upto {
            self.write(None)?;
        }
        Ok(())
    }
    fn write(&mut self, q: Option<[f64; 4]>) -> Result<(), SessionError> {
        let q = q.unwrap_or([f64::NAN; 4]);
        let mut b = [0u8; 32];
        for (j, v) in q.iter().enumerate() {
            b[8 * j..8 * j + 8].copy_from_slice(&v.to_le_bytes());
        }
        self.out.write_all(&b).map_err(io_err(&self.path))?;
        self.written += 1;
        Ok(())
    }
    pub(crate) fn finish(mut self, frames: u64) -> Result<PathBuf, SessionError> {
        self.fill(frames)?;
        self.out.flush().map_err(io_err(&self.path))?;
        Ok(self.path)
    }
}

fn unit_quat(q: [f64; 4]) -> Option<[f64; 4]> {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    (n.is_finite() && (n - 1.0).abs() < 0.01).then(|| q.map(|v| v / n))
}

/// The bridge's online VQF over one sensor's rows.
fn run_vqf(rows: &SensorRows, first_dt: Option<f64>, c: &mut SensorCounts, out: &mut QuatWriter) -> Result<(), SessionError> {
    let mut vqf: Option<Vqf> = None;
    let mut rest = 0u64;
    for i in 0..rows.len() {
        let si = rows.si(i);
        let dt = rows.dt(i);
        let v = match &mut vqf {
            Some(v) if rows.run_start(i) => {
                // After a hole the orientation is unknown: start again, but keep the bias.
                let b = v.bias();
                v.reset();
                v.set_bias(b.rad_s, Some(b.sigma_rad_s));
                v
            }
            Some(v) => v,
            None => {
                let gyr_s = first_dt.filter(|d| *d > 0.0 && *d < 0.1).unwrap_or(NOMINAL_GYR_S);
                let periods = SamplePeriods { gyr_s, acc_s: gyr_s, mag_s: NOMINAL_MAG_S.max(gyr_s) };
                let mut v = Vqf::new(periods).map_err(|e| SessionError::Bad(e.to_string()))?;
                if let Some(b) = rows.cal.and_then(|c| c.gyro_bias_dps) {
                    v.set_bias(b.map(f64::to_radians), rows.cal.and_then(|c| c.gyro_bias_sigma_dps).map(f64::to_radians));
                }
                vqf.insert(v)
            }
        };
        let o = v.update(si.gyr, si.acc, rows.mag(i, &si), dt.filter(|d| *d > 0.0));
        rest += v.rest_detected() as u64;
        let q = if o.skipped.is_some() {
            c.skipped += 1;
            None
        } else {
            unit_quat(v.quaternion().to_array())
        };
        c.valid += q.is_some() as u64;
        out.put(rows.frame[i] as u64, q)?;
    }
    if let Some(v) = &vqf {
        c.bias_dps = Some(v.bias().deg_s());
        c.rest_share = Some(rest as f64 / rows.len().max(1) as f64);
    }
    Ok(())
}

struct OfflineWriter<'a, 'b> {
    rows: &'a SensorRows<'b>,
    /// The run's first row.
    offset: usize,
    out: &'a mut QuatWriter,
    c: &'a mut SensorCounts,
    last_bias: Option<([f64; 3], f64)>,
    rest: u64,
    err: Option<SessionError>,
}

impl OfflineSink for OfflineWriter<'_, '_> {
    fn bias(&mut self, _i: usize, bias: [f64; 3], sigma: f64) {
        self.last_bias = Some((bias, sigma));
    }
    fn row(&mut self, i: usize, o: &OfflineOut) {
        if self.err.is_some() {
            return;
        }
        let i = i + self.offset;
        self.rest += o.rest as u64;
        let q = if !o.used {
            self.c.skipped += 1;
            None
        } else {
            unit_quat(o.quat)
        };
        self.c.valid += q.is_some() as u64;
        if let Err(e) = self.out.put(self.rows.frame[i] as u64, q) {
            self.err = Some(e);
        }
    }
}

/// One run of a sensor's rows.
struct Run<'r, 'a> {
    rows: &'r SensorRows<'a>,
    start: usize,
    len: usize,
}

impl OfflineRows for Run<'_, '_> {
    fn len(&self) -> usize {
        self.len
    }
    fn row(&self, i: usize) -> OfflineRow {
        self.rows.row(self.start + i)
    }
}

/// The offline VQF over each run of one sensor's recording.
fn run_vqf_offline(rows: &SensorRows, c: &mut SensorCounts, out: &mut QuatWriter) -> Result<(), SessionError> {
    let nominal = SamplePeriods { gyr_s: NOMINAL_GYR_S, acc_s: NOMINAL_GYR_S, mag_s: NOMINAL_MAG_S };
    let periods = {
        // 9 bytes a row, freed before the filter's own memory is taken.
        // Stuck rows measure nothing.
        let stuck = |i: usize| rows.bits[i] & B_STUCK != 0;
        let dt: Vec<f64> = (0..rows.len()).map(|i| if stuck(i) { f64::NAN } else { rows.dt(i).unwrap_or(f64::NAN) }).collect();
        let fresh: Vec<bool> = (0..rows.len()).map(|i| rows.bits[i] & B_FRESH != 0 && !stuck(i)).collect();
        measure_periods(&dt, (!rows.imu_only).then_some(&fresh[..]), &nominal)
    };
    let mut sink = OfflineWriter { rows, offset: 0, out, c, last_bias: None, rest: 0, err: None };
    for (start, len) in rows.runs() {
        sink.offset = start;
        let run = Run { rows, start, len };
        // A run after a hole starts from the bias the previous one ended with.
        let start_bias = sink.last_bias;
        offline_vqf_rows(&run, periods, &VqfParams::default(), !rows.imu_only, start_bias, &mut sink)
            .map_err(|e| SessionError::Bad(e.to_string()))?;
        if let Some(e) = sink.err.take() {
            return Err(e);
        }
    }
    let (bias, rest) = (sink.last_bias, sink.rest);
    c.bias_dps = bias.map(|(b, _)| b.map(f64::to_degrees));
    c.rest_share = Some(rest as f64 / rows.len().max(1) as f64);
    Ok(())
}

/// Madgwick over one sensor's rows, in `T` arithmetic.
fn run_madgwick<T: Real>(rows: &SensorRows, beta: f64, mode: Mode, c: &mut SensorCounts, out: &mut QuatWriter) -> Result<(), SessionError> {
    let v = |a: [f64; 3]| a.map(T::from_f64);
    let mut f: Option<Madgwick<T>> = None;
    let mut mag: Option<[f64; 3]> = None;
    for i in 0..rows.len() {
        let si = rows.si(i);
        match rows.mag(i, &si) {
            MagInput::Fresh(m) => mag = Some(m),
            MagInput::Overflow | MagInput::None => {}
        }
        let dt = rows.dt(i).unwrap_or(NOMINAL_GYR_S * rows.rate(i));
        if rows.run_start(i) {
            // After a hole the orientation is unknown: start again from the accelerometer.
            f = None;
        }
        let filter = match &mut f {
            Some(f) => f,
            None => {
                let q0 = mag.and_then(|m| from_acc_mag(v(si.acc), v(m))).or_else(|| from_acc(v(si.acc)));
                let Some(q0) = q0 else {
                    // No usable accelerometer yet: nothing to start from.
                    out.put(rows.frame[i] as u64, None)?;
                    continue;
                };
                f.insert(Madgwick::with_quaternion(T::from_f64(beta), mode, q0))
            }
        };
        let k = filter.update(v(si.gyr), v(si.acc), mag.map(v), T::from_f64(dt));
        let q = if k.is_skipped() {
            c.skipped += 1;
            None
        } else {
            let q: Quat<T> = filter.quaternion();
            unit_quat([q.w.to_f64(), q.x.to_f64(), q.y.to_f64(), q.z.to_f64()])
        };
        c.valid += q.is_some() as u64;
        out.put(rows.frame[i] as u64, q)?;
    }
    Ok(())
}

/// What a session fuse did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SessionFuseReport {
    pub filter: &'static str,
    pub scan: ScanReport,
    pub units: Vec<UnitReport>,
    /// SOUs without raw channels, copied as recorded: (rig, SOU, samples).
    pub copied: Vec<(String, String, u64)>,
    /// Files written in the output directory.
    pub files: Vec<String>,
    /// How the heading was made (`--heading` other than `mag`): session.json's `fused.heading`.
    #[serde(skip)]
    pub heading: Option<serde_json::Value>,
    /// Warnings of the heading correction (no hinge could be corrected, and why).
    #[serde(skip)]
    pub warnings: Vec<String>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct UnitReport {
    pub rig: String,
    pub sou: String,
    pub frames: u64,
    /// Frames recorded twice (same epoch and seq): the first was kept.
    pub repeats: u64,
    pub clock_segments: Vec<ClockSegment>,
    pub sensors: Vec<SensorCounts>,
}

impl SessionFuseReport {
    /// Lines for the terminal.
    pub fn summary(&self) -> Vec<String> {
        let mut v = Vec::new();
        for u in &self.units {
            let rates: Vec<String> =
                u.clock_segments.iter().map(|s| format!("{:.6}{}", s.rate, if s.fitted { "" } else { " (mean)" })).collect();
            v.push(format!(
                "{}/{}: {} frames, unit clock rate {} over {} segment(s)",
                u.rig,
                u.sou,
                u.frames,
                rates.join(", "),
                u.clock_segments.len()
            ));
            for s in &u.sensors {
                let mut line = format!(
                    "  {}: {} fused of {} present ({} missing, {} frozen, {} skipped), magnetometer {} fresh, {} overflow, clipped acc {} gyr {}",
                    s.node, s.valid, s.present, s.missing, s.frozen, s.skipped, s.mag_fresh, s.mag_overflow, s.clipped_acc, s.clipped_gyr
                );
                if let Some(b) = s.bias_dps {
                    line += &format!(", gyro bias [{:.3}, {:.3}, {:.3}] °/s", b[0], b[1], b[2]);
                }
                v.push(line);
            }
        }
        for (rig, sou, n) in &self.copied {
            v.push(format!("{rig}/{sou}: no raw channel, {n} samples copied as recorded"));
        }
        if let Some(h) = &self.heading {
            for j in h["joints"].as_array().into_iter().flatten() {
                if j["corrected"] == true {
                    v.push(format!(
                        "heading {}: {}/{} follows {} through the hinge (axis in the sensors' frames {} / {}; {} estimates, final δ {}°, mean rating {})",
                        h["mode"].as_str().unwrap_or(""),
                        j["rig"].as_str().unwrap_or(""),
                        j["node"].as_str().unwrap_or(""),
                        j["parent"].as_str().unwrap_or(""),
                        j["axis_parent_sensor"],
                        j["axis_child_sensor"],
                        j["estimates"],
                        j["final_delta_deg"],
                        j["mean_rating"]
                    ));
                }
            }
        }
        v.extend(self.warnings.iter().cloned());
        if !self.scan.undecodable.is_empty() {
            v.push(format!("undecodable payloads (not used): {:?}", self.scan.undecodable));
        }
        if let Some(t) = &self.scan.torn {
            v.push(format!("the session's {MCAP_FILE} is cut short ({t}): everything before that was used"));
        }
        v
    }
}

/// Samples of SOUs without raw channels, kept on disk as their payloads.
struct CopySpool {
    path: PathBuf,
    out: BufWriter<File>,
    offset: u64,
    /// (epoch, seq, t_us, offset, length), sorted before the merge.
    index: Vec<(u64, u64, u64, u64, u32)>,
}

fn split_key(key: &str) -> Option<(String, String)> {
    let mut p = key.split('/');
    match (p.next(), p.next(), p.next(), p.next(), p.next()) {
        (Some("mocap"), Some(rig), Some(_), Some(sou), None) => Some((rig.to_string(), sou.to_string())),
        _ => None,
    }
}

/// Removes the temporary directory however the fuse ends.
struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Removes what a failed fuse wrote: the output directory if it made it, else its files.
struct Undo {
    out: PathBuf,
    made_dir: bool,
    armed: bool,
}

impl Drop for Undo {
    fn drop(&mut self) {
        if !self.armed {
            return;
        }
        if self.made_dir {
            let _ = std::fs::remove_dir_all(&self.out);
        } else if let Ok(rd) = std::fs::read_dir(&self.out) {
            for e in rd.flatten() {
                let p = e.path();
                let _ = if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) };
            }
        }
    }
}

/// Fuses `input` (a recorder session directory) into the new directory `out` (which must not
/// exist or be empty). On an error nothing is left in `out`.
pub fn fuse_session(input: &Path, out: &Path, o: &SessionFuseOptions) -> Result<SessionFuseReport, SessionError> {
    let tpose = match (o.heading, o.tpose) {
        (HeadingMode::Mag, _) => None,
        (m, None) => {
            return Err(SessionError::Bad(format!(
                "--heading {}: the joint axes in the sensors' frames come from a T-pose: pass --tpose START:END (seconds of the session, as `run --tpose`)",
                m.name()
            )))
        }
        (_, Some((a, b))) if !(a.is_finite() && b.is_finite() && 0.0 <= a && a <= b) => {
            return Err(SessionError::Bad(format!("--tpose {a}:{b}: need 0 ≤ START ≤ END, finite (seconds)")));
        }
        (HeadingMode::Constraints, Some(_)) if o.imu => {
            return Err(SessionError::Bad(
                "--imu with --heading constraints: without a magnetometer the parents have no heading to follow; use --heading constraints-only".into(),
            ));
        }
        (_, Some(w)) => Some(w),
    };
    let body = o.body.clone().unwrap_or_else(mocap_body::Body::table1);
    let log = input.join(MCAP_FILE);
    if !log.is_file() {
        return Err(SessionError::Bad(format!(
            "{}: no {MCAP_FILE}: fuse reads a recorder session directory with raw channels (mocap/<rig>/raw/<SOU>)",
            input.display()
        )));
    }
    if out.exists() && std::fs::read_dir(out).map_err(io_err(out))?.next().is_some() {
        return Err(SessionError::Bad(format!("{}: exists and is not empty (a session is never overwritten)", out.display())));
    }
    let made_dir = !out.exists();
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    let mut undo = Undo { out: out.to_path_buf(), made_dir, armed: true };
    let tmp = TempDir(out.join(".fuse-tmp"));
    std::fs::create_dir_all(&tmp.0).map_err(io_err(&tmp.0))?;

    // 1. One pass over the log: raw frames to per-SOU spools; samples of SOUs that have no raw
    //    channel (v1/v2 units) to be copied.
    let mut spools: BTreeMap<(String, String), Spool> = BTreeMap::new();
    let mut copies: BTreeMap<(String, String), CopySpool> = BTreeMap::new();
    let mut n_files = 0usize;
    let scan_report = scan(&log, &mut |key, m| {
        let Some(id) = split_key(key) else { return Ok(()) };
        match m {
            Message::Raw(s) => {
                if let Some(c) = copies.remove(&id) {
                    let _ = std::fs::remove_file(&c.path);
                }
                let spool = match spools.get_mut(&id) {
                    Some(s) => s,
                    None => {
                        n_files += 1;
                        let s = Spool::create(tmp.0.join(format!("{n_files}.spool")))?;
                        spools.entry(id).or_insert(s)
                    }
                };
                spool.push(&Frame::of(&s))
            }
            Message::Sou(s) => {
                if spools.contains_key(&id) {
                    return Ok(());
                }
                let c = match copies.get_mut(&id) {
                    Some(c) => c,
                    None => {
                        n_files += 1;
                        let path = tmp.0.join(format!("{n_files}.copy"));
                        let f = File::create(&path).map_err(io_err(&path))?;
                        copies.entry(id).or_insert(CopySpool {
                            out: BufWriter::with_capacity(64 << 10, f),
                            path,
                            offset: 0,
                            index: Vec::new(),
                        })
                    }
                };
                let p = encode(&s);
                c.out.write_all(&p).map_err(io_err(&c.path))?;
                c.index.push((s.epoch, s.seq, s.t_us, c.offset, p.len() as u32));
                c.offset += p.len() as u64;
                Ok(())
            }
        }
    })?;
    if spools.is_empty() {
        return Err(SessionError::Bad(format!(
            "{}: no raw channels (mocap/<rig>/raw/<SOU>): the session has no raw-mode (v3) units to fuse{}",
            log.display(),
            scan_report.torn.as_ref().map(|t| format!(" (reading stopped early: {t})")).unwrap_or_default()
        )));
    }

    // 2. Per SOU, per sensor: rows, filter, one orientation per frame to a file (and, for the
    //    heading correction, the 6D orientation and the gyro of the hinges' sensors).
    let beta = o.beta.unwrap_or(crate::fuse::DEFAULT_BETA);
    let six_only = o.heading == HeadingMode::ConstraintsOnly;
    let raw_ids: Vec<(String, String)> = spools.keys().cloned().collect();
    let mut hinge_sensors: BTreeSet<(String, String, usize)> = BTreeSet::new();
    if o.heading != HeadingMode::Mag {
        for (rig, p, c) in crate::session_heading::hinge_pairs(&body, &raw_ids) {
            for i in [p, c] {
                if let Some((sou, k)) = mocap_body::split_node_id(&body.nodes()[i].id) {
                    hinge_sensors.insert((rig.clone(), sou.to_string(), k));
                }
            }
        }
    }
    let run_filter = |rows: &SensorRows, first_dt: Option<f64>, c: &mut SensorCounts, w: &mut QuatWriter| -> Result<(), SessionError> {
        match o.filter {
            Filter::Vqf => run_vqf(rows, first_dt, c, w),
            Filter::VqfOffline => run_vqf_offline(rows, c, w),
            Filter::Madgwick if o.xio => run_madgwick::<f32>(rows, beta, Mode::Xio, c, w),
            Filter::Madgwick => run_madgwick::<f64>(rows, beta, Mode::Paper, c, w),
        }
    };
    let mut units = Vec::new();
    let mut unit_files: Vec<UnitFiles> = Vec::new();
    for ((rig, sou), spool) in spools {
        let file = spool.finish()?;
        let segments = clock_segments(&file)?;
        let mut sensors = Vec::new();
        let mut outs = Vec::new();
        let mut six: [Option<PathBuf>; 2] = [None, None];
        let mut gyr: [Option<PathBuf>; 2] = [None, None];
        for k in 0..2 {
            let node = mocap_body::node_id(&sou, k);
            let cal = o.calibration.as_ref().and_then(|(_, c)| c.sensors.get(&node));
            let (mut rows, mut c, first_dt) = SensorRows::build(&file, &segments, k, &node, cal, o.imu || six_only)?;
            let mut w = QuatWriter::create(file.path.with_extension(format!("q{k}")))?;
            run_filter(&rows, first_dt, &mut c, &mut w)?;
            let out_path = w.finish(file.frames)?;
            if hinge_sensors.contains(&(rig.clone(), sou.clone(), k)) {
                if six_only {
                    six[k] = Some(out_path.clone());
                } else {
                    // The same filter without the magnetometer; its counts are not reported.
                    rows.imu_only = true;
                    let mut w6 = QuatWriter::create(file.path.with_extension(format!("s{k}")))?;
                    run_filter(&rows, first_dt, &mut SensorCounts::default(), &mut w6)?;
                    six[k] = Some(w6.finish(file.frames)?);
                }
                let mut wg = QuatWriter::create(file.path.with_extension(format!("g{k}")))?;
                for i in 0..rows.len() {
                    let g = rows.si(i).gyr;
                    wg.put(rows.frame[i] as u64, Some([g[0], g[1], g[2], 0.0]))?;
                }
                gyr[k] = Some(wg.finish(file.frames)?);
            }
            drop(rows);
            outs.push(out_path);
            sensors.push(c);
        }
        units.push(UnitReport {
            rig: rig.clone(),
            sou: sou.clone(),
            frames: file.frames,
            repeats: file.repeats,
            clock_segments: segments,
            sensors,
        });
        let [a, b]: [PathBuf; 2] = outs.try_into().expect("two sensors");
        unit_files.push(UnitFiles { rig, sou, spool: file, out: [a, b], six, gyr });
    }
    let mut copied = Vec::new();
    let mut copy_streams = Vec::new();
    for ((rig, sou), mut c) in copies {
        c.out.flush().map_err(io_err(&c.path))?;
        c.index.sort_unstable();
        c.index.dedup_by_key(|k| (k.0, k.1));
        copied.push((rig.clone(), sou.clone(), c.index.len() as u64));
        copy_streams.push((rig, sou, c));
    }

    // 3. The heading correction: which orientation files the merge takes, turned how.
    let plan = match tpose {
        Some(w) => {
            let copied_first_us = copy_streams.iter().filter_map(|(_, _, c)| c.index.iter().map(|k| k.2).min()).min();
            crate::session_heading::plan(o.heading, &body, w, &unit_files, copied_first_us, &tmp.0)?
        }
        None => HeadingPlan::default(),
    };

    // 4. Merge every stream in time order into the CSV file(s) and the binary log.
    let streams = unit_files
        .into_iter()
        .map(|u| {
            let paths: [PathBuf; 2] =
                std::array::from_fn(|k| plan.replace.get(&(u.rig.clone(), u.sou.clone(), k)).cloned().unwrap_or_else(|| u.out[k].clone()));
            let turn: [Option<mocap_body::Rot>; 2] = std::array::from_fn(|k| plan.turn.get(&(u.rig.clone(), u.sou.clone(), k)).copied());
            (u.rig, u.sou, u.spool, paths, turn)
        })
        .collect();
    let files = merge(out, streams, copy_streams)?;
    let heading = (o.heading != HeadingMode::Mag).then(|| plan.record.clone());
    let report = SessionFuseReport { filter: o.filter.name(), scan: scan_report, units, copied, files, heading, warnings: plan.warnings };
    write_meta(input, out, o, &report)?;
    let mut report = report;
    report.files.push("session.json".into());
    undo.armed = false;
    Ok(report)
}

/// One stream of the merge: a raw SOU's frames with its two orientation files, or copied samples.
#[allow(clippy::large_enum_variant, reason = "one per SOU")]
enum Source {
    Raw {
        rig: String,
        sou: String,
        frames: crate::raw_session::FrameReader,
        q: [BufReader<File>; 2],
        paths: [PathBuf; 2],
        turn: [Option<mocap_body::Rot>; 2],
    },
    Copy {
        rig: String,
        file: File,
        path: PathBuf,
        index: std::vec::IntoIter<(u64, u64, u64, u64, u32)>,
    },
}

impl Source {
    fn rig(&self) -> &str {
        match self {
            Source::Raw { rig, .. } | Source::Copy { rig, .. } => rig,
        }
    }

    fn next_sample(&mut self) -> Result<Option<SouSample>, SessionError> {
        match self {
            Source::Raw { sou, frames, q, paths, turn, .. } => {
                let Some(f) = frames.next_frame()? else { return Ok(None) };
                let mut nodes = [None, None];
                for k in 0..2 {
                    let mut b = [0u8; 32];
                    q[k].read_exact(&mut b).map_err(io_err(&paths[k]))?;
                    let mut v: [f64; 4] = std::array::from_fn(|j| f64::from_le_bytes(b[8 * j..8 * j + 8].try_into().expect("8 bytes")));
                    if let (Some(t), Some(r)) = (turn[k], mocap_body::rotation::from_wxyz(v)) {
                        v = mocap_body::rotation::to_wxyz(&(t * r));
                    }
                    if v[0].is_finite() {
                        nodes[k] = Some(Orientation::Quat { w: v[0], x: v[1], y: v[2], z: v[3] });
                    }
                }
                Ok(Some(SouSample {
                    format: WIRE_VERSION,
                    sou: sou.clone(),
                    epoch: f.epoch,
                    seq: f.seq,
                    t_us: f.t_us,
                    device: Some(f.device),
                    nodes,
                }))
            }
            Source::Copy { file, path, index, .. } => {
                let Some((_, _, _, off, len)) = index.next() else { return Ok(None) };
                let mut b = vec![0u8; len as usize];
                file.read_exact_at(&mut b, off).map_err(io_err(path))?;
                mocap_wire::decode::<SouSample>(&b).map(Some).map_err(|e| SessionError::Bad(format!("{}: {e}", path.display())))
            }
        }
    }
}

const SCHEMA_NAME: &str = "mocap_wire::SouSample";
const SCHEMA_DOC: &[u8] = b"postcard, format 1; field by field in docs/wire.md";

type CopyStream = (String, String, CopySpool);

type RawStream = (String, String, SpoolFile, [PathBuf; 2], [Option<mocap_body::Rot>; 2]);

fn merge(out: &Path, raw: Vec<RawStream>, copies: Vec<CopyStream>) -> Result<Vec<String>, SessionError> {
    let mut sources: Vec<Source> = Vec::new();
    for (rig, sou, file, paths, turn) in raw {
        let open = |p: &PathBuf| File::open(p).map(|f| BufReader::with_capacity(64 << 10, f)).map_err(io_err(p));
        let q = [open(&paths[0])?, open(&paths[1])?];
        sources.push(Source::Raw { rig, sou, frames: file.read()?, q, paths, turn });
    }
    for (rig, _sou, c) in copies {
        let file = File::open(&c.path).map_err(io_err(&c.path))?;
        sources.push(Source::Copy { rig, file, path: c.path, index: c.index.into_iter() });
    }
    let rigs: BTreeSet<String> = sources.iter().map(|s| s.rig().to_string()).collect();
    let csv_name = |rig: &str| if rigs.len() <= 1 { "raw.csv".to_string() } else { format!("raw-{rig}.csv") };
    let mut csvs: BTreeMap<String, (PathBuf, BufWriter<File>)> = BTreeMap::new();
    for rig in &rigs {
        let path = out.join(csv_name(rig));
        let mut w = BufWriter::with_capacity(256 << 10, File::create_new(&path).map_err(io_err(&path))?);
        writeln!(w, "{}", crate::clean::HEADER).map_err(io_err(&path))?;
        csvs.insert(rig.clone(), (path, w));
    }
    let mcap_path = out.join(MCAP_FILE);
    let mcap_err = |e: mcap::McapError| SessionError::Bad(format!("{}: {e}", mcap_path.display()));
    let mut mcap = mcap::WriteOptions::new()
        .compression(None)
        .profile("")
        .library(concat!("mocap-process fuse ", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::with_capacity(256 << 10, File::create_new(&mcap_path).map_err(io_err(&mcap_path))?))
        .map_err(mcap_err)?;
    let schema = mcap.add_schema(SCHEMA_NAME, "", SCHEMA_DOC).map_err(mcap_err)?;
    let mut channels: BTreeMap<String, u16> = BTreeMap::new();

    // Heap of each source's next sample, ordered as the recorder orders its CSV: (t_us, SOU, seq).
    let mut heads: Vec<Option<SouSample>> = Vec::with_capacity(sources.len());
    let mut heap = BinaryHeap::new();
    for (i, s) in sources.iter_mut().enumerate() {
        let h = s.next_sample()?;
        if let Some(x) = &h {
            heap.push(std::cmp::Reverse((x.t_us, x.sou.clone(), x.seq, i)));
        }
        heads.push(h);
    }
    while let Some(std::cmp::Reverse((_, _, _, i))) = heap.pop() {
        let s = heads[i].take().expect("a head for every heap entry");
        let rig = sources[i].rig().to_string();
        let (path, w) = csvs.get_mut(&rig).expect("a CSV per rig");
        writeln!(w, "{}", crate::clean::table4_row(s.t_us, &s.sou, &s.nodes)).map_err(io_err(path))?;
        let key = keys::sou(&rig, &s.sou);
        let channel = match channels.get(&key) {
            Some(&c) => c,
            None => {
                let c = mcap.add_channel(schema, &key, "postcard", &BTreeMap::new()).map_err(mcap_err)?;
                channels.insert(key, c);
                c
            }
        };
        let t_ns = s.t_us.saturating_mul(1000);
        let header = mcap::records::MessageHeader { channel_id: channel, sequence: s.seq as u32, log_time: t_ns, publish_time: t_ns };
        mcap.write_to_known_channel(&header, &encode(&s)).map_err(mcap_err)?;
        let next = sources[i].next_sample()?;
        if let Some(x) = &next {
            heap.push(std::cmp::Reverse((x.t_us, x.sou.clone(), x.seq, i)));
        }
        heads[i] = next;
    }
    mcap.finish().map_err(mcap_err)?;
    mcap.into_inner().flush().map_err(io_err(&mcap_path))?;
    let mut files = Vec::new();
    for (name, (path, mut w)) in csvs {
        w.flush().map_err(io_err(&path))?;
        files.push(csv_name(&name));
    }
    files.push(MCAP_FILE.to_string());
    Ok(files)
}

/// `session.json` of the output: the source's (when it has one), saying it was re-fused and how.
fn write_meta(input: &Path, out: &Path, o: &SessionFuseOptions, r: &SessionFuseReport) -> Result<(), SessionError> {
    let src = input.join("session.json");
    let mut meta = std::fs::read_to_string(&src)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .filter(|v| v.is_object())
        .unwrap_or_else(|| json!({ "format": 1, "status": "stopped" }));
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let old_streams = meta.get("streams").and_then(|s| s.as_array()).cloned().unwrap_or_default();
    // Each fused stream has exactly the raw stream's samples (one per frame): its accounting is
    // the raw stream's. Copied SOUs keep theirs.
    let mut streams = Vec::new();
    for u in &r.units {
        let from = old_streams
            .iter()
            .find(|s| s["kind"] == "raw" && s["rig"] == u.rig.as_str() && s["sou"] == u.sou.as_str())
            .cloned()
            .unwrap_or_else(|| json!({ "rig": u.rig, "sou": u.sou, "received": u.frames }));
        let mut s = from;
        s["kind"] = json!("sou");
        streams.push(s);
    }
    for (rig, sou, n) in &r.copied {
        let s = old_streams
            .iter()
            .find(|s| s["kind"] != "raw" && s["rig"] == rig.as_str() && s["sou"] == sou.as_str())
            .cloned()
            .unwrap_or_else(|| json!({ "rig": rig, "kind": "sou", "sou": sou, "received": n }));
        streams.push(s);
    }
    let m = meta.as_object_mut().expect("an object");
    m.insert("name".into(), json!(name));
    m.insert("recorder".into(), json!("mocap-process fuse"));
    m.insert("software".into(), json!(concat!("mocap-process ", env!("CARGO_PKG_VERSION"))));
    m.insert("streams".into(), json!(streams));
    let filter = r.filter;
    let from = std::fs::canonicalize(input).unwrap_or_else(|_| input.to_path_buf());
    let mut note = format!(
        "re-fused from {} with --filter {filter}{}",
        from.display(),
        o.calibration.as_ref().map(|(p, _)| format!(" and --calibration {}", p.display())).unwrap_or_default()
    );
    if let Some(h) = &r.heading {
        let corrected: Vec<&str> =
            h["joints"].as_array().into_iter().flatten().filter(|j| j["corrected"] == true).filter_map(|j| j["node"].as_str()).collect();
        note += &format!(" --heading {}", o.heading.name());
        if let Some((a, b)) = o.tpose {
            note += &format!(" --tpose {a}:{b}");
        }
        note += &match (corrected.is_empty(), h["note"].as_str()) {
            (false, _) => format!(": {} follow their parents through the hinge", corrected.join(", ")),
            (true, Some(n)) => format!(": {n}"),
            (true, None) => ": no hinge could be corrected".to_string(),
        };
    }
    match m.get_mut("notes").and_then(|n| n.as_array_mut()) {
        Some(n) => n.push(json!(note)),
        None => {
            m.insert("notes".into(), json!([note]));
        }
    }
    m.insert(
        "fused".into(),
        json!({
            "filter": filter,
            "beta": (o.filter == Filter::Madgwick).then(|| o.beta.unwrap_or(crate::fuse::DEFAULT_BETA)),
            "xio": o.xio,
            "imu_only": o.imu,
            "from": from.display().to_string(),
            "calibration": o.calibration.as_ref().map(|(p, c)| json!({ "file": p.display().to_string(), "contents": c })),
            "units": r.units,
            "copied": r.copied.iter().map(|(rig, sou, n)| json!({ "rig": rig, "sou": sou, "samples": n })).collect::<Vec<_>>(),
            "source_log": r.scan,
        }),
    );
    if let Some(h) = &r.heading {
        m.get_mut("fused").and_then(|f| f.as_object_mut()).expect("an object").insert("heading".into(), h.clone());
    }
    let path = out.join("session.json");
    let text = serde_json::to_string_pretty(&meta).map_err(|e| SessionError::Bad(e.to_string()))? + "\n";
    std::fs::write(&path, text).map_err(io_err(&path))
}
