//! A recorded session's raw channels (`mocap/<rig>/raw/<SOU>` in `samples.mcap`), read in bounded
//! memory: what `fuse` and `magcal` on a session build on.
//!
//! * [`scan`] streams the MCAP file record by record (mcap's sans-io reader, 256 KiB at a time,
//!   every chunk's CRC checked before its messages are used) and hands each decoded sample over.
//!   A torn tail (a recorder killed mid-chunk) ends the scan there, as `mocap-record verify` does:
//!   everything before it is used and the report says where it stopped.
//! * [`Spool`] keeps one SOU's raw frames on disk as fixed-size records ([`Frame`], 74 bytes), so an
//!   eight-hour session (35 M frames) never has to be held in memory; [`Spool::finish`] puts them in
//!   the bridge's order (epoch, then seq — a recorder appends late-recovered samples out of order)
//!   and drops repeats.
//! * [`clock_segments`] finds where the unit's clock restarts and, per segment, the rate the
//!   bridge mapped it with (see its docs).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mocap_wire::{decode, keys, DeviceStamp, RawImu, RawSample, SouSample};

/// The session's binary log, as the recorder names it.
pub const MCAP_FILE: &str = "samples.mcap";

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{0}")]
    Bad(String),
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SessionError + '_ {
    move |source| SessionError::Io { path: path.to_path_buf(), source }
}

/// One decoded message of the session's log.
pub enum Message {
    Raw(RawSample),
    Sou(SouSample),
}

/// What [`scan`] read.
#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct ScanReport {
    /// Raw frames and SOU samples decoded.
    pub raw: u64,
    pub sou: u64,
    /// Payloads that did not decode (or whose SOU is not their key's), by key.
    pub undecodable: BTreeMap<String, u64>,
    /// Why reading stopped before the end of the file (a torn tail), if it did.
    pub torn: Option<String>,
    /// Whether the file has its footer (the recorder closed it).
    pub closed: bool,
}

/// Streams `path` and calls `f` with each `mocap/<rig>/raw/<SOU>` and `mocap/<rig>/sou/<SOU>`
/// message (its key and decoded payload), in file order. Other channels are skipped.
pub fn scan(path: &Path, f: &mut dyn FnMut(&str, Message) -> Result<(), SessionError>) -> Result<ScanReport, SessionError> {
    let mut file = File::open(path).map_err(io_err(path))?;
    let opts =
        LinearReaderOptions::default().with_prevalidate_chunk_crcs(true).with_skip_end_magic(true).with_record_length_limit(256 << 20);
    let mut reader = LinearReader::new_with_options(opts);
    let mut channels: BTreeMap<u16, String> = BTreeMap::new();
    let mut report = ScanReport::default();
    let mut eof = false;
    while let Some(event) = reader.next_event() {
        let event = match event {
            Ok(e) => e,
            Err(e) => {
                report.torn = Some(if eof { format!("the file ends inside a record ({e})") } else { e.to_string() });
                break;
            }
        };
        match event {
            LinearReadEvent::ReadRequest(need) => {
                let buf = reader.insert(need.clamp(1, 256 << 10));
                let n = file.read(buf).map_err(io_err(path))?;
                eof = n == 0;
                reader.notify_read(n);
            }
            LinearReadEvent::Record { opcode, data } => {
                let record = match mcap::parse_record(opcode, data) {
                    Ok(r) => r,
                    Err(e) => {
                        report.torn = Some(format!("bad record: {e}"));
                        break;
                    }
                };
                match record {
                    mcap::records::Record::Channel(c) => {
                        channels.insert(c.id, c.topic);
                    }
                    mcap::records::Record::Message { header, data } => {
                        let Some(key) = channels.get(&header.channel_id) else { continue };
                        let msg = if let Some(sou) = keys::sou_of_raw_key(key) {
                            decode::<RawSample>(&data).ok().filter(|s| s.sou == sou).map(Message::Raw)
                        } else if let Some(sou) = keys::sou_of_key(key) {
                            decode::<SouSample>(&data).ok().filter(|s| s.sou == sou).map(Message::Sou)
                        } else {
                            continue;
                        };
                        match msg {
                            Some(m) => {
                                match m {
                                    Message::Raw(_) => report.raw += 1,
                                    Message::Sou(_) => report.sou += 1,
                                }
                                f(key, m)?;
                            }
                            None => *report.undecodable.entry(key.clone()).or_default() += 1,
                        }
                    }
                    mcap::records::Record::Footer(_) => report.closed = true,
                    _ => {}
                }
            }
        }
    }
    Ok(report)
}

/// One raw frame as the spool keeps it: what fusion and the output need, nothing else.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    pub epoch: u64,
    pub seq: u64,
    /// Time of validity on the bridge's clock, Unix µs.
    pub t_us: u64,
    pub device: DeviceStamp,
    pub ranges: u8,
    pub sensors: [Option<RawImu>; 2],
}

impl Frame {
    pub fn of(s: &RawSample) -> Frame {
        Frame { epoch: s.epoch, seq: s.seq, t_us: s.t_us, device: s.device, ranges: s.ranges, sensors: s.sensors }
    }
}

/// Bytes of a spooled [`Frame`].
pub const FRAME_BYTES: usize = 74;

fn put_frame(f: &Frame) -> [u8; FRAME_BYTES] {
    let mut b = [0u8; FRAME_BYTES];
    b[0..8].copy_from_slice(&f.epoch.to_le_bytes());
    b[8..16].copy_from_slice(&f.seq.to_le_bytes());
    b[16..24].copy_from_slice(&f.t_us.to_le_bytes());
    b[24..28].copy_from_slice(&f.device.seq.to_le_bytes());
    b[28..36].copy_from_slice(&f.device.t_us.to_le_bytes());
    b[36] = f.device.flags;
    b[37] = f.ranges;
    for (k, s) in f.sensors.iter().enumerate() {
        // Presence travels in device.flags (the decoder checked that they agree).
        let c = s.map(|s| s.counts()).unwrap_or([0; 9]);
        for (j, v) in c.iter().enumerate() {
            let at = 38 + 18 * k + 2 * j;
            b[at..at + 2].copy_from_slice(&v.to_le_bytes());
        }
    }
    b
}

fn get_frame(b: &[u8; FRAME_BYTES]) -> Frame {
    let u64_at = |i: usize| u64::from_le_bytes(b[i..i + 8].try_into().expect("8 bytes"));
    let flags = b[36];
    let mut sensors = [None, None];
    for (k, s) in sensors.iter_mut().enumerate() {
        if flags & mocap_wire::frame::flags::present(k) != 0 {
            let mut c = [0i16; 9];
            for (j, v) in c.iter_mut().enumerate() {
                let at = 38 + 18 * k + 2 * j;
                *v = i16::from_le_bytes([b[at], b[at + 1]]);
            }
            *s = Some(RawImu::from_counts(c));
        }
    }
    Frame {
        epoch: u64_at(0),
        seq: u64_at(8),
        t_us: u64_at(16),
        device: DeviceStamp { seq: u32::from_le_bytes(b[24..28].try_into().expect("4 bytes")), t_us: u64_at(28), flags },
        ranges: b[37],
        sensors,
    }
}

/// One SOU's raw frames on disk.
pub struct Spool {
    path: PathBuf,
    out: Option<BufWriter<File>>,
    /// Frames written, and whether they came in (epoch, seq) order without repeats.
    pub frames: u64,
    in_order: bool,
    last: Option<(u64, u64)>,
}

impl Spool {
    pub fn create(path: PathBuf) -> Result<Spool, SessionError> {
        let f = File::create(&path).map_err(io_err(&path))?;
        Ok(Spool { out: Some(BufWriter::with_capacity(256 << 10, f)), path, frames: 0, in_order: true, last: None })
    }

    pub fn push(&mut self, f: &Frame) -> Result<(), SessionError> {
        let key = (f.epoch, f.seq);
        if self.last.is_some_and(|l| key <= l) {
            self.in_order = false;
        }
        self.last = Some(key);
        let out = self.out.as_mut().expect("pushing into a finished spool");
        out.write_all(&put_frame(f)).map_err(io_err(&self.path))?;
        self.frames += 1;
        Ok(())
    }

    /// Flushes, and rewrites the file in (epoch, seq) order without repeated frames if it was not.
    /// Sorting holds 24 bytes per frame in memory (the keys), not the frames.
    pub fn finish(mut self) -> Result<SpoolFile, SessionError> {
        let out = self.out.take().expect("finished once");
        out.into_inner().map_err(|e| SessionError::Io { path: self.path.clone(), source: e.into_error() })?;
        if self.in_order {
            return Ok(SpoolFile { path: self.path, frames: self.frames, repeats: 0 });
        }
        let src = File::open(&self.path).map_err(io_err(&self.path))?;
        let mut order: Vec<(u64, u64, u64)> = Vec::with_capacity(self.frames as usize);
        {
            let mut r = BufReader::with_capacity(256 << 10, &src);
            let mut b = [0u8; FRAME_BYTES];
            for i in 0..self.frames {
                r.read_exact(&mut b).map_err(io_err(&self.path))?;
                let f = get_frame(&b);
                order.push((f.epoch, f.seq, i));
            }
        }
        order.sort_unstable();
        order.dedup_by_key(|k| (k.0, k.1));
        let sorted = self.path.with_extension("sorted");
        let mut w = BufWriter::with_capacity(256 << 10, File::create(&sorted).map_err(io_err(&sorted))?);
        let mut b = [0u8; FRAME_BYTES];
        for &(_, _, i) in &order {
            src.read_exact_at(&mut b, i * FRAME_BYTES as u64).map_err(io_err(&self.path))?;
            w.write_all(&b).map_err(io_err(&sorted))?;
        }
        w.into_inner().map_err(|e| SessionError::Io { path: sorted.clone(), source: e.into_error() })?;
        std::fs::rename(&sorted, &self.path).map_err(io_err(&self.path))?;
        let repeats = self.frames - order.len() as u64;
        Ok(SpoolFile { path: self.path, frames: order.len() as u64, repeats })
    }
}

/// A finished spool: frames in the bridge's order.
#[derive(Debug, Clone)]
pub struct SpoolFile {
    pub path: PathBuf,
    pub frames: u64,
    /// Frames dropped because their (epoch, seq) was already there.
    pub repeats: u64,
}

impl SpoolFile {
    /// Reads the frames in order.
    pub fn read(&self) -> Result<FrameReader, SessionError> {
        let f = File::open(&self.path).map_err(io_err(&self.path))?;
        Ok(FrameReader { r: BufReader::with_capacity(256 << 10, f), left: self.frames, path: self.path.clone() })
    }
}

pub struct FrameReader {
    r: BufReader<File>,
    left: u64,
    path: PathBuf,
}

impl FrameReader {
    pub fn next_frame(&mut self) -> Result<Option<Frame>, SessionError> {
        if self.left == 0 {
            return Ok(None);
        }
        let mut b = [0u8; FRAME_BYTES];
        self.r.read_exact(&mut b).map_err(io_err(&self.path))?;
        self.left -= 1;
        Ok(Some(get_frame(&b)))
    }
}

/// A unit Δt beyond this (µs) is a clock jump, as the bridge counts it.
pub const MAX_GAP_US: u64 = 2_000_000;
/// Residuals beyond this (µs) are left out of the second fit (as the bridge's envelope fit).
const TRIM_US: f64 = 2_000.0;
/// Segments spanning less unit time than this (µs) take the SOU's mean rate.
const MIN_FIT_SPAN_US: f64 = 2_000_000.0;
/// The bridge's first seconds of a unit (before and just after its first fit) are left out of the
/// fit of segments longer than [`SETTLED_SPAN_US`].
const SETTLE_US: f64 = 2_000_000.0;
const SETTLED_SPAN_US: f64 = 10_000_000.0;

/// A stretch of frames over which the unit's clock runs on: no bridge restart (epoch), no unit
/// reset (its µs going back), no jump of more than [`MAX_GAP_US`].
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ClockSegment {
    /// First frame (index into the SOU's frames) and number of frames.
    pub start: u64,
    pub frames: u64,
    /// Bridge µs per unit µs over the segment.
    pub rate: f64,
    /// Whether `rate` was fitted here (false: too short, the SOU's mean rate or 1).
    pub fitted: bool,
}

/// Whether frame `f` starts a new clock segment after `prev`.
pub fn new_segment(prev: Option<&Frame>, f: &Frame) -> bool {
    match prev {
        None => true,
        Some(p) => f.epoch != p.epoch || f.device.t_us <= p.device.t_us || f.device.t_us > p.device.t_us + MAX_GAP_US,
    }
}

#[derive(Default, Clone, Copy)]
struct LineFit {
    n: f64,
    sx: f64,
    sy: f64,
    sxx: f64,
    sxy: f64,
}

impl LineFit {
    fn add(&mut self, x: f64, y: f64) {
        self.n += 1.0;
        self.sx += x;
        self.sy += y;
        self.sxx += x * x;
        self.sxy += x * y;
    }
    /// (slope, intercept), if determined.
    fn line(&self) -> Option<(f64, f64)> {
        let d = self.n * self.sxx - self.sx * self.sx;
        if !(self.n >= 2.0 && d > 0.0 && d.is_finite()) {
            return None;
        }
        let r = (self.n * self.sxy - self.sx * self.sy) / d;
        let o = (self.sy - r * self.sx) / self.n;
        (r.is_finite() && o.is_finite()).then_some((r, o))
    }
}

/// The clock segments of one SOU's frames and the rate of each.
///
/// The bridge integrates each sensor over the unit's Δt times its live estimate of the unit's rate
/// (bridge µs per unit µs, from the lower envelope of arrivals) — a figure it does not record. But
/// it records what that estimate produced: each frame's time of validity (`t_us`) is the unit's µs
/// mapped through it. So offline the rate is the slope of `t_us` against the unit's µs, fitted by
/// least squares over the whole segment, then again without the frames more than 2 ms off the first
/// line, and without the segment's first 2 s when it is longer than 10 s (the bridge's own start-up,
/// before its first fit, follows arrivals). Over a whole
/// recording this is the average of what the bridge used, and better than its estimate at any one
/// moment (the bridge's early seconds run on rate 1 until its first fit). Segments shorter than 2 s
/// of unit time take the mean rate of the SOU's fitted segments (or 1).
pub fn clock_segments(spool: &SpoolFile) -> Result<Vec<ClockSegment>, SessionError> {
    // Pass 1: boundaries, spans, and a first fit per segment (coordinates relative to its first
    // frame): over every frame, and over the frames after the bridge's start-up.
    struct Seg {
        seg: ClockSegment,
        origin: (u64, u64),
        all: LineFit,
        settled: LineFit,
        span: f64,
    }
    let mut segs: Vec<Seg> = Vec::new();
    let mut r = spool.read()?;
    let mut prev: Option<Frame> = None;
    let mut i = 0u64;
    while let Some(f) = r.next_frame()? {
        if new_segment(prev.as_ref(), &f) {
            segs.push(Seg {
                seg: ClockSegment { start: i, frames: 0, rate: 1.0, fitted: false },
                origin: (f.device.t_us, f.t_us),
                all: LineFit::default(),
                settled: LineFit::default(),
                span: 0.0,
            });
        }
        let s = segs.last_mut().expect("a segment was opened");
        s.seg.frames += 1;
        let (x, y) = ((f.device.t_us - s.origin.0) as f64, f.t_us as f64 - s.origin.1 as f64);
        s.all.add(x, y);
        if x >= SETTLE_US {
            s.settled.add(x, y);
        }
        s.span = x;
        prev = Some(f);
        i += 1;
    }
    let settled = |s: &Seg| s.span >= SETTLED_SPAN_US;
    let first: Vec<Option<(f64, f64)>> = segs.iter().map(|s| if settled(s) { s.settled.line() } else { s.all.line() }).collect();
    // Pass 2: refit without the frames far off the first line.
    let mut second = vec![LineFit::default(); segs.len()];
    let mut r = spool.read()?;
    let mut k = 0usize;
    let mut i = 0u64;
    while let Some(f) = r.next_frame()? {
        while i >= segs[k].seg.start + segs[k].seg.frames {
            k += 1;
        }
        let s = &segs[k];
        if let Some((rate, o)) = first[k] {
            let (x, y) = ((f.device.t_us - s.origin.0) as f64, f.t_us as f64 - s.origin.1 as f64);
            if (y - (o + rate * x)).abs() < TRIM_US && (x >= SETTLE_US || !settled(s)) {
                second[k].add(x, y);
            }
        }
        i += 1;
    }
    let mut out: Vec<ClockSegment> = Vec::with_capacity(segs.len());
    let (mut sum, mut weight) = (0.0, 0.0);
    for (k, s) in segs.into_iter().enumerate() {
        let mut seg = s.seg;
        if let Some((rate, _)) = second[k].line().or(first[k]) {
            if s.span >= MIN_FIT_SPAN_US && (0.5..2.0).contains(&rate) {
                seg.rate = rate;
                seg.fitted = true;
                sum += rate * s.span;
                weight += s.span;
            }
        }
        out.push(seg);
    }
    let mean = if weight > 0.0 { sum / weight } else { 1.0 };
    for s in out.iter_mut().filter(|s| !s.fitted) {
        s.rate = mean;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(epoch: u64, seq: u64, dev: u64, t: u64) -> Frame {
        let imu = RawImu::from_counts([1, -2, 3, i16::MIN, i16::MAX, 0, 7, 8, 9]);
        Frame {
            epoch,
            seq,
            t_us: t,
            device: DeviceStamp { seq: seq as u32, t_us: dev, flags: 0x01 | 0x04 },
            ranges: 0x0F,
            sensors: [Some(imu), None],
        }
    }

    #[test]
    fn spooled_frames_come_back_sorted_and_without_repeats() {
        let d = tempfile::tempdir().unwrap();
        let mut s = Spool::create(d.path().join("a.spool")).unwrap();
        let f = |e, q| frame(e, q, 1000 + q * 5000, 1_700_000_000_000_000 + q * 5000);
        for (e, q) in [(1, 0), (1, 1), (1, 4), (1, 2), (1, 3), (1, 3), (2, 0)] {
            s.push(&f(e, q)).unwrap();
        }
        let file = s.finish().unwrap();
        assert_eq!((file.frames, file.repeats), (6, 1));
        let mut r = file.read().unwrap();
        let mut got = vec![];
        while let Some(x) = r.next_frame().unwrap() {
            got.push(x);
        }
        let want: Vec<Frame> = [(1, 0), (1, 1), (1, 2), (1, 3), (1, 4), (2, 0)].iter().map(|&(e, q)| f(e, q)).collect();
        assert_eq!(got, want);
    }

    #[test]
    fn segments_and_rates_follow_the_mapped_times() {
        let d = tempfile::tempdir().unwrap();
        let mut s = Spool::create(d.path().join("b.spool")).unwrap();
        let mut seq = 0;
        let mut push = |s: &mut Spool, epoch, dev: u64, t: f64| {
            s.push(&frame(epoch, seq, dev, t.round() as u64)).unwrap();
            seq += 1;
        };
        // 30 s of a unit running 1.5 % slow (the bridge maps 5000 unit µs to 5075 µs), with the
        // bridge's start-up second following bursty arrivals (up to 8 ms late).
        let t0 = 1.7e15;
        for k in 0..6000u64 {
            let late = if k < 200 { (k % 4) as f64 * 2000.0 } else { 0.0 };
            push(&mut s, 1, 10_000 + k * 5000, t0 + k as f64 * 5075.0 + late);
        }
        // The unit resets (its clock starts again), runs 1 s only, then a 3 s jump ahead.
        for k in 0..200u64 {
            push(&mut s, 1, 300_000 + k * 5000, t0 + 31e6 + k as f64 * 5075.0);
        }
        for k in 0..2000u64 {
            push(&mut s, 1, 300_000 + 200 * 5000 + 3_000_000 + k * 5000, t0 + 35e6 + k as f64 * 4990.0);
        }
        let segs = clock_segments(&s.finish().unwrap()).unwrap();
        assert_eq!(segs.len(), 3, "{segs:?}");
        assert_eq!((segs[0].start, segs[0].frames, segs[1].start, segs[2].start), (0, 6000, 6000, 6200));
        assert!((segs[0].rate - 1.015).abs() < 1e-7 && segs[0].fitted, "{segs:?}");
        assert!((segs[2].rate - 0.998).abs() < 1e-7 && segs[2].fitted, "{segs:?}");
        assert!(!segs[1].fitted);
        // the short segment takes the span-weighted mean of the others
        let mean = (1.015 * 29_995_000.0 + 0.998 * 9_995_000.0) / (29_995_000.0 + 9_995_000.0);
        assert!((segs[1].rate - mean).abs() < 1e-7, "{segs:?}");
    }
}
