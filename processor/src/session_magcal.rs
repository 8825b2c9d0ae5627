//! `mocap-process magcal SESSION --sou N3 [-o cal.json]`: the magnetometer calibration of a raw-mode
//! unit from a recorded figure 8, written into the bridge's calibration file.
//!
//! For each sensor of the SOU (`N3_0`, `N3_1`), its fresh magnetometer samples (µT, the MPU's axes;
//! overflowing ones left out) are fitted with mocap-magcal's ellipsoid ([`mocap_magcal::fit`]):
//! the hard-iron offset and the symmetric soft-iron matrix that maps the ellipsoid onto a sphere of
//! the field's strength, `m = soft_iron · (m_raw − hard_iron)` — exactly the calibration file's
//! `mag_hard_iron_ut` and `mag_soft_iron`. A fit is refused unless the corrected samples point in
//! enough directions ([`MIN_COVERAGE`] of [`CELLS`] equal cells of the sphere): a figure 8 that
//! does not turn the sensor through every orientation leaves the ellipsoid undetermined along the
//! missing directions, and a fit would then look good on the samples and be wrong elsewhere.
//!
//! If the unit was held still for a few seconds (≥ 2 s of gyro and accelerometer steady), the mean
//! gyro over the longest such stretch is written as `gyro_bias_dps`, the bias start value. A stuck
//! sensor (not one count changed in a half-second block; a real sensor's noise always moves one) is
//! not still: its samples, the magnetometer's too, are left out and reported.
//!
//! Quality figures per sensor: samples, the field magnitude, the residual (std/mean of the corrected
//! magnitude, and before correction), the coverage, the semi-axes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mocap_magcal::MagCal;
use mocap_wire::calibration::{mag_ut, Calibration, SensorCalibration};
use mocap_wire::frame::{flags, ranges};

use crate::raw_session::{io_err, new_segment, scan, Frame, Message, SessionError, Spool, MCAP_FILE};

/// Cells of the sphere for the coverage (a Fibonacci lattice: cells of ≈ 860 deg², 33° across).
pub const CELLS: usize = 48;
/// A cell counts as covered with this many samples.
pub const CELL_MIN_SAMPLES: usize = 3;
/// Fewest covered cells, as a share of [`CELLS`], for a fit to be written.
pub const MIN_COVERAGE: f64 = 0.6;
/// At most this many samples go into the fit (evenly spaced); the coverage uses all of them.
pub const MAX_FIT_SAMPLES: usize = 50_000;
/// A stretch this long (unit µs) with the gyro and accelerometer steady gives the gyro bias.
const STILL_MIN_US: u64 = 2_000_000;
/// Steady: every gyro axis within this range (°/s, max − min over a 0.5 s block), the
/// accelerometer's magnitude within this range (g).
const STILL_GYR_DPS: f64 = 1.5;
const STILL_ACC_G: f64 = 0.03;
const BLOCK_US: u64 = 500_000;

/// One sensor's result.
#[derive(Debug, Clone)]
pub struct SensorFit {
    pub node: String,
    pub cal: MagCal,
    /// Share of the cells covered and how many of [`CELLS`].
    pub coverage: f64,
    pub cells: usize,
    /// Fresh samples the sensor had (all used for the coverage; at most [`MAX_FIT_SAMPLES`] fitted).
    pub samples: usize,
    /// Overflowing samples left out.
    pub overflow: u64,
    /// Samples of a stuck sensor left out (half-second blocks in which no count changed).
    pub stuck: u64,
    /// Mean gyro over the longest still stretch (°/s) and its length (s), if there was one.
    pub gyro_bias_dps: Option<([f64; 3], f64)>,
}

impl SensorFit {
    /// Lines for the terminal.
    pub fn describe(&self) -> String {
        let c = &self.cal;
        let mut s = format!(
            "{}: {} samples ({} fitted), field {:.2} µT, residual {:.2} % (std/mean of |m|; {:.1} % before), coverage {:.0} % ({} of {CELLS} cells), semi-axes {:.2} {:.2} {:.2} µT, hard iron [{:.2}, {:.2}, {:.2}] µT",
            self.node,
            self.samples,
            c.samples,
            c.field,
            c.spread_rel_std * 100.0,
            c.raw_rel_std * 100.0,
            self.coverage * 100.0,
            self.cells,
            c.radii[0],
            c.radii[1],
            c.radii[2],
            c.offset[0],
            c.offset[1],
            c.offset[2],
        );
        match self.gyro_bias_dps {
            Some((b, secs)) => s += &format!(", gyro bias [{:.3}, {:.3}, {:.3}] °/s from {secs:.1} s still", b[0], b[1], b[2]),
            None => s += ", no still stretch ≥ 2 s (gyro bias not written)",
        }
        if self.overflow > 0 {
            s += &format!(", {} overflowing samples left out", self.overflow);
        }
        if self.stuck > 0 {
            s += &format!(", {} samples of a stuck sensor left out", self.stuck);
        }
        s
    }
}

/// The cell centres: a Fibonacci lattice on the unit sphere.
fn cell_centres() -> Vec<[f64; 3]> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..CELLS)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / CELLS as f64;
            let r = (1.0 - z * z).sqrt();
            let a = golden * i as f64;
            [r * a.cos(), r * a.sin(), z]
        })
        .collect()
}

/// Share of the sphere's cells that hold at least [`CELL_MIN_SAMPLES`] of the directions of `v`,
/// and how many cells.
pub fn coverage(v: impl Iterator<Item = [f64; 3]>) -> (f64, usize) {
    let centres = cell_centres();
    let mut count = vec![0usize; CELLS];
    for m in v {
        let n = (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]).sqrt();
        if !(n > 0.0 && n.is_finite()) {
            continue;
        }
        let (mut best, mut k) = (f64::NEG_INFINITY, 0);
        for (j, c) in centres.iter().enumerate() {
            let d = (c[0] * m[0] + c[1] * m[1] + c[2] * m[2]) / n;
            if d > best {
                (best, k) = (d, j);
            }
        }
        count[k] += 1;
    }
    let cells = count.iter().filter(|&&c| c >= CELL_MIN_SAMPLES).count();
    (cells as f64 / CELLS as f64, cells)
}

/// Per sensor: fresh magnetometer samples and the still-stretch accumulator.
#[derive(Default)]
struct Gather {
    mag: Vec<[f64; 3]>,
    overflow: u64,
    present: u64,
    /// The current block: start µs, min/max gyro counts per axis, min/max |acc| (g), gyro sums.
    block: Option<Block>,
    /// The current still run: start µs, end µs, gyro sum (°/s), samples.
    run: Option<(u64, u64, [f64; 3], u64)>,
    best: Option<(u64, [f64; 3], u64)>,
    /// Samples in stuck blocks (left out).
    stuck: u64,
}

#[derive(Clone, Copy)]
struct Block {
    start: u64,
    last: u64,
    gmin: [f64; 3],
    gmax: [f64; 3],
    amin: f64,
    amax: f64,
    gsum: [f64; 3],
    n: u64,
    /// Fresh magnetometer samples kept before this block.
    mag_at: usize,
}

impl Gather {
    fn end_run(&mut self) {
        if let Some((s, e, sum, n)) = self.run.take() {
            let len = e - s;
            if len >= STILL_MIN_US && self.best.is_none_or(|b| len > b.0) {
                self.best = Some((len, sum, n));
            }
        }
    }

    fn end_block(&mut self) {
        let Some(b) = self.block.take() else { return };
        // Not one count changed in half a second: a stuck sensor (a real one's noise always moves
        // a count), not a still one. Its samples are not measurements: the magnetometer's are
        // dropped too, and the still run ends.
        let stuck = b.n >= 2 && (0..3).all(|i| b.gmax[i] == b.gmin[i]) && b.amax == b.amin;
        if stuck {
            self.mag.truncate(b.mag_at);
            self.stuck += b.n;
            self.end_run();
            return;
        }
        let still = (0..3).all(|i| b.gmax[i] - b.gmin[i] <= STILL_GYR_DPS)
            && b.amax - b.amin <= STILL_ACC_G
            && b.last - b.start >= BLOCK_US * 8 / 10;
        if still {
            let r = self.run.get_or_insert((b.start, b.start, [0.0; 3], 0));
            r.1 = b.last;
            for i in 0..3 {
                r.2[i] += b.gsum[i];
            }
            r.3 += b.n;
        } else {
            self.end_run();
        }
    }

    fn take(&mut self, f: &Frame, k: usize, clock_restart: bool) {
        if clock_restart {
            self.end_block();
            self.end_run();
        }
        let Some(imu) = f.sensors[k] else {
            self.end_block();
            self.end_run();
            return;
        };
        self.present += 1;
        let fl = f.device.flags;
        if fl & flags::mag_fresh(k) != 0 {
            if fl & flags::mag_overflow(k) != 0 {
                self.overflow += 1;
            } else {
                self.mag.push(mag_ut(&imu));
            }
        }
        let t = f.device.t_us;
        if self.block.is_some_and(|b| t >= b.start + BLOCK_US) {
            self.end_block();
        }
        let dps = ranges::gyro_dps_per_count(f.ranges);
        let gpc = ranges::accel_g_per_count(f.ranges);
        let g = imu.gyr.map(|c| c as f64 * dps);
        let a = imu.acc.map(|c| c as f64 * gpc);
        let an = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        let mag_at = self.mag.len() - (fl & flags::mag_fresh(k) != 0 && fl & flags::mag_overflow(k) == 0) as usize;
        let b = self.block.get_or_insert(Block { start: t, last: t, gmin: g, gmax: g, amin: an, amax: an, gsum: [0.0; 3], n: 0, mag_at });
        b.last = t;
        #[allow(clippy::needless_range_loop, reason = "per-axis arithmetic over four arrays")]
        for i in 0..3 {
            b.gmin[i] = b.gmin[i].min(g[i]);
            b.gmax[i] = b.gmax[i].max(g[i]);
            b.gsum[i] += g[i];
        }
        b.amin = b.amin.min(an);
        b.amax = b.amax.max(an);
        b.n += 1;
    }
}

/// Why a sensor has no fit.
#[derive(Debug, Clone, PartialEq)]
pub struct Refusal {
    pub node: String,
    /// The sensor (or its magnetometer) was not there at all: nothing to calibrate, not an error.
    pub absent: bool,
    pub message: String,
}

/// What [`fit_session`] found, per sensor: a fit, or why there is none.
pub struct SessionMagcal {
    pub rig: String,
    pub sou: String,
    pub sensors: Vec<Result<SensorFit, Refusal>>,
    /// Where reading the log stopped early, if it did.
    pub torn: Option<String>,
}

/// Reads SOU `sou`'s raw frames from the session and fits each sensor. `rig` picks the rig when
/// several recorded that SOU id.
pub fn fit_session(session: &Path, sou: &str, rig: Option<&str>) -> Result<SessionMagcal, SessionError> {
    mocap_wire::keys::check_chunk("--sou", sou).map_err(SessionError::Bad)?;
    let log = session.join(MCAP_FILE);
    if !log.is_file() {
        return Err(SessionError::Bad(format!(
            "{}: no {MCAP_FILE}: magcal with --sou reads a recorder session directory with raw channels",
            session.display()
        )));
    }
    // The frames in the bridge's order need sorting (recovered samples come late): spool them.
    let tmp = spool_dir()?;
    let mut spools: BTreeMap<String, Spool> = BTreeMap::new();
    let report = scan(&log, &mut |key, m| {
        let Message::Raw(s) = m else { return Ok(()) };
        let mut p = key.split('/');
        let (Some(_), Some(r)) = (p.next(), p.next()) else { return Ok(()) };
        if s.sou != sou || rig.is_some_and(|want| want != r) {
            return Ok(());
        }
        let spool = match spools.get_mut(r) {
            Some(s) => s,
            None => {
                let s = Spool::create(tmp.0.join(format!("{}.spool", spools.len())))?;
                spools.entry(r.to_string()).or_insert(s)
            }
        };
        spool.push(&Frame::of(&s))
    })?;
    let rigs: Vec<String> = spools.keys().cloned().collect();
    let (rig, spool) = match spools.len() {
        0 => {
            return Err(SessionError::Bad(format!(
            "{}: no raw frames of SOU {sou}{} (mocap/<rig>/raw/{sou}): record the figure 8 with the unit in raw mode (firmware LINE=v3)",
            log.display(),
            rig.map(|r| format!(" on rig {r}")).unwrap_or_default()
        )))
        }
        1 => spools.into_iter().next().expect("one"),
        _ => return Err(SessionError::Bad(format!("SOU {sou} was recorded on several rigs ({}): choose one with --rig", rigs.join(", ")))),
    };
    let file = spool.finish()?;
    let mut g = [Gather::default(), Gather::default()];
    let mut r = file.read()?;
    let mut prev: Option<Frame> = None;
    while let Some(f) = r.next_frame()? {
        let restart = prev.is_some() && new_segment(prev.as_ref(), &f);
        for (k, gk) in g.iter_mut().enumerate() {
            gk.take(&f, k, restart);
        }
        prev = Some(f);
    }
    let mut sensors = Vec::new();
    for (k, mut gk) in g.into_iter().enumerate() {
        gk.end_block();
        gk.end_run();
        let node = mocap_body::node_id(sou, k);
        sensors.push(fit_sensor(&node, gk));
    }
    Ok(SessionMagcal { rig, sou: sou.to_string(), sensors, torn: report.torn })
}

fn fit_sensor(node: &str, g: Gather) -> Result<SensorFit, Refusal> {
    let refuse = |absent, message: String| Refusal { node: node.to_string(), absent, message };
    if g.present == 0 {
        return Err(refuse(true, format!("{node}: not present in any frame")));
    }
    if g.mag.is_empty() {
        return Err(refuse(true, format!("{node}: no magnetometer samples (its AK8963 never sent a fresh one)")));
    }
    let step = g.mag.len().div_ceil(MAX_FIT_SAMPLES);
    let used: Vec<[f64; 3]> = g.mag.iter().step_by(step).copied().collect();
    let cal = mocap_magcal::fit(&used).map_err(|e| refuse(false, format!("{node}: {e}")))?;
    let (cov, cells) = coverage(g.mag.iter().map(|m| cal.apply(*m)));
    if cov < MIN_COVERAGE {
        return Err(refuse(
            false,
            format!(
                "{node}: the motion covers only {:.0} % of the directions ({cells} of {CELLS} cells of the sphere; at least {:.0} % needed): \
                 wave the SOU in a slow figure 8 that turns it through every orientation, for 30–60 s",
                cov * 100.0,
                MIN_COVERAGE * 100.0
            ),
        ));
    }
    let gyro_bias_dps = g.best.map(|(len, sum, n)| (sum.map(|s| s / n as f64), len as f64 * 1e-6));
    Ok(SensorFit {
        node: node.to_string(),
        cal,
        coverage: cov,
        cells,
        samples: g.mag.len(),
        overflow: g.overflow,
        stuck: g.stuck,
        gyro_bias_dps,
    })
}

/// `base` with the fits' magnetometer entries (and gyro bias start values) replaced; every other
/// sensor and field kept.
pub fn update(mut base: Calibration, fits: &[&SensorFit]) -> Calibration {
    for f in fits {
        let e: &mut SensorCalibration = base.sensors.entry(f.node.clone()).or_default();
        e.mag_hard_iron_ut = Some(f.cal.offset);
        e.mag_soft_iron = Some(f.cal.soft);
        if let Some((b, _)) = f.gyro_bias_dps {
            e.gyro_bias_dps = Some(b);
        }
    }
    base
}

/// Reads the calibration file at `path` if it exists (an unreadable or invalid one is an error: it
/// is not overwritten), applies the fits and writes it back atomically.
pub fn write_file(path: &Path, fits: &[&SensorFit]) -> Result<Calibration, SessionError> {
    let base = if path.exists() {
        let text = std::fs::read_to_string(path).map_err(io_err(path))?;
        Calibration::parse(&text).map_err(|e| SessionError::Bad(format!("{}: {e} (not overwritten)", path.display())))?
    } else {
        Calibration::default()
    };
    let c = update(base, fits);
    c.validate().map_err(|e| SessionError::Bad(format!("the fitted calibration is not valid: {e}")))?;
    let tmp = path.with_file_name(format!(".{}.tmp", path.file_name().map(|n| n.to_string_lossy()).unwrap_or_default()));
    std::fs::write(&tmp, c.to_json()).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))?;
    Ok(c)
}

struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A temporary directory for the spool (the system's: nothing is written into the session).
fn spool_dir() -> Result<TempDir, SessionError> {
    let p = std::env::temp_dir().join(format!("mocap-magcal-{}", std::process::id()));
    std::fs::create_dir_all(&p).map_err(io_err(&p))?;
    Ok(TempDir(p))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coverage_counts_cells_of_the_sphere() {
        // Every direction: all cells.
        let all: Vec<[f64; 3]> = cell_centres().iter().flat_map(|c| std::iter::repeat_n(*c, 3)).collect();
        assert_eq!(coverage(all.into_iter()), (1.0, CELLS));
        // A level turn only (the field's direction sweeps a cone): a small share.
        let ring = (0..3600).map(|i| {
            let a = (i as f64 / 10.0).to_radians();
            [20.0 * a.cos(), 20.0 * a.sin(), -40.0]
        });
        let (c, _) = coverage(ring);
        assert!(c < 0.25, "{c}");
    }
}

#[cfg(test)]
mod still_tests {
    use super::*;
    use crate::raw_synth::{frames, Motion, RawSynthConfig};

    #[test]
    fn the_gyro_bias_comes_from_the_longest_still_stretch() {
        let c = RawSynthConfig::new("N4", Motion::Figure8, 36.0, 0.99);
        let fr = frames(&c);
        let mut g = Gather::default();
        for f in fr.iter().take_while(|f| f.real_us < 35e6) {
            let frame = Frame {
                epoch: 1,
                seq: f.frame.seq as u64,
                t_us: 0,
                device: mocap_wire::DeviceStamp { seq: f.frame.seq, t_us: f.unit_us, flags: f.frame.flags },
                ranges: f.frame.ranges,
                sensors: f.frame.sensors,
            };
            g.take(&frame, 0, false);
        }
        g.end_block();
        g.end_run();
        let (len, sum, n) = g.best.expect("a still stretch");
        let b = sum.map(|s| s / n as f64);
        let want = mocap_fusion::synth::SynthConfig::mpu9250().gyr_bias.map(f64::to_degrees);
        assert!(len as f64 >= 2.0e6, "{len}");
        for i in 0..3 {
            assert!((b[i] - want[i]).abs() < 0.1, "{b:?} vs {want:?}");
        }
        assert_eq!(g.stuck, 0, "a real (noisy) still sensor is not stuck");
    }

    #[test]
    fn a_stuck_sensor_is_not_still_and_its_samples_are_dropped() {
        let c = RawSynthConfig::new("N4", Motion::Figure8, 36.0, 0.99);
        let fr = frames(&c);
        let frame = |f: &crate::raw_synth::SynthFrame, seq: u32, unit_us: u64| Frame {
            epoch: 1,
            seq: seq as u64,
            t_us: 0,
            device: mocap_wire::DeviceStamp { seq, t_us: unit_us, flags: f.frame.flags },
            ranges: f.frame.ranges,
            sensors: f.frame.sensors,
        };
        let (mut real, mut with_stuck) = (Gather::default(), Gather::default());
        for f in &fr {
            real.take(&frame(f, f.frame.seq, f.unit_us), 0, false);
            with_stuck.take(&frame(f, f.frame.seq, f.unit_us), 0, false);
        }
        // Then the sensor sticks, mid-turn of the last still stretch: 10 s of its last frame.
        let last = fr.last().unwrap();
        for k in 1..=2000u64 {
            with_stuck.take(&frame(last, last.frame.seq + k as u32, last.unit_us + k * 5000), 0, false);
        }
        for g in [&mut real, &mut with_stuck] {
            g.end_block();
            g.end_run();
        }
        // The longest still stretch is the real one, not the 10 s stuck: they differ by at most
        // the half-second block the sensor stuck in (real frames in it, so not a stuck block). No
        // stuck magnetometer sample is kept but that block's.
        let (r, w) = (real.best.expect("a still stretch").0, with_stuck.best.expect("a still stretch").0);
        assert!(w.abs_diff(r) <= BLOCK_US, "still {w} µs with the stuck stretch, {r} µs without");
        assert!(with_stuck.stuck >= 1900, "stuck samples {}", with_stuck.stuck);
        assert!(with_stuck.mag.len() <= real.mag.len() + 100, "{} magnetometer samples kept of {}", with_stuck.mag.len(), real.mag.len());
    }
}
