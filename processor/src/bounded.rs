//! `run` and `summary` over a log of any length in bounded memory, with exactly the output of the
//! in-memory path ([`crate::clean`] → [`crate::pipeline::process`] → [`crate::output::write_csv`]).
//!
//! The log is read several times instead of being held:
//! 1. [`scan`]: every line is cleaned by the same rules (`clean`'s `LinePos::classify` and `admit`)
//!    without keeping samples: errors, dropped-line counts, per-SOU counts and first/last stamps (so
//!    the re-basing `t0`, the `--skip-seconds` cut, the resampling span and every series' length are
//!    known before anything is written), and an index of the file in chunks of about
//!    [`CHUNK_BYTES`] starting at line starts, with the SOUs each chunk holds. `--skip-seconds` adds
//!    a second scan (its cut needs the first pass's earliest stamp), `--report` one that prints.
//! 2. T-pose (`--tpose`): the interval's samples, read twice (the means, then each sample's distance
//!    from its mean for the warning), stopping after the interval.
//! 3. The output: every body node is a chain of one-sample-at-a-time stages pulling from cursors
//!    over the chunks (absolute → calibration → relative with the parent SLERP-ed at the child's
//!    stamp → smoothing over a window of ⌊4σ + ½⌋ samples each side, the series' ends reflected as
//!    scipy does — the series' length is known from the scan → resampling on the uniform clock →
//!    Euler unwrap and sign continuity), merged by time into the CSV. Each stage does the same
//!    floating-point operations in the same order as its whole-series counterpart, so the bytes are
//!    equal (tested on logs that span many chunks, with gaps, a unit that drops out, and boundaries
//!    inside T-pose intervals and kernels).
//!
//! A node's parent on another SOU is read through a cursor of its own, so a unit silent for hours
//! costs reading, not memory. Parsed chunks are shared through a small cache: each is parsed once
//! when the cursors move together (the usual case, the recorder writes `raw.csv` in time order), a
//! few times when they are far apart. Memory: the chunks in use (≈ 0.8 MB each, at most one per
//! cursor plus [`CACHE_CHUNKS`]), ⌊4σ + ½⌋ samples per node, the 1 MB output buffer, and 16 bytes
//! per chunk of index (16 KB per GB of log). One line is held whole while the scan reads it, as the
//! in-memory path does.
//!
//! Not here, because they need a whole series: `--smooth fft`, `--relative euler`, `plot`.

use std::collections::VecDeque;
use std::fs::File;
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::rc::Rc;

use mocap_body::rotation::{from_euler_zyx, from_sou_euler, relative, to_euler_zyx, EulerZyx};
use mocap_body::{Body, Rot};
use nalgebra::{Quaternion, UnitQuaternion, Vector4};

use crate::clean::{
    admit, empty_error, excerpt, natural_cmp, read_lines, report_line, report_total, same, Admit, CleanError, CleanOptions, DropReason,
    Dropped, LinePos, Verdict, MAX_SAMPLE_LINE,
};
use crate::interp::{slerp, Unwrapper};
use crate::output::RowWriter;
use crate::pipeline::{PipelineConfig, ProcessError, Progress, RelativeMode};
use crate::smooth::{gaussian_kernel, reflect, OneEuroRot, SmoothSpec};
use crate::summary::{SouSummary, Summary};
use crate::tpose::{Calibration, MeanRotation};

/// The index's granularity: a chunk starts at the first line start at least this far after the
/// previous chunk's start.
pub const CHUNK_BYTES: usize = 1 << 20;

/// Parsed chunks kept besides those cursors are reading.
pub const CACHE_CHUNKS: usize = 8;

/// Chunks are read in pieces of this size; a longer line cannot be a sample and is skipped unread.
pub const READ_PIECE: usize = 256 << 10;

/// The sizes of the bounded passes (tests make them tiny, so that chunk boundaries fall everywhere).
#[derive(Debug, Clone, Copy)]
pub struct Tuning {
    pub chunk_bytes: usize,
    pub cache_chunks: usize,
    /// Greater than the longest possible sample line.
    pub piece_bytes: usize,
}

impl Default for Tuning {
    fn default() -> Self {
        Tuning { chunk_bytes: CHUNK_BYTES, cache_chunks: CACHE_CHUNKS, piece_bytes: READ_PIECE }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum BoundedError {
    #[error(transparent)]
    Clean(#[from] CleanError),
    #[error(transparent)]
    Process(#[from] ProcessError),
    #[error("{origin}: cannot read: {source}")]
    Io { origin: String, source: io::Error },
    #[error("{origin}: the file changed while it was being read (several passes read it; it must stay as it is until the command ends)")]
    Changed { origin: String },
    #[error("{0}")]
    Unsupported(String),
}

/// Where a chunk of the log starts.
#[derive(Debug, Clone, Copy)]
struct ChunkInfo {
    start: u64,
    /// The line position before its first line.
    pos: LinePos,
}

/// One SOU's figures from a scan.
#[derive(Debug, Clone)]
pub struct SouStats {
    pub id: String,
    /// Samples after `--skip-seconds`.
    pub count: usize,
    /// First and last sample after `--skip-seconds` (ms, as in the file).
    pub first_raw: f64,
    pub last_raw: f64,
    /// First sample before the cut.
    first_admitted: f64,
    prev: Option<f64>,
    prev_line: u32,
    /// Index among the tracked SOUs (the body's), if it is one.
    tracked: Option<usize>,
    diff: DiffStats,
}

/// The summary's interval figures, on stamps re-based by the scan's `diff_base`.
#[derive(Debug, Clone, Copy)]
struct DiffStats {
    prev: Option<f64>,
    sum: f64,
    min: f64,
    max: f64,
}

impl Default for DiffStats {
    fn default() -> Self {
        DiffStats { prev: None, sum: 0.0, min: f64::INFINITY, max: f64::NEG_INFINITY }
    }
}

/// Per reason: how many lines, and the first line.
#[derive(Debug, Clone, Default)]
struct DropStats {
    reasons: Vec<(DropReason, usize, usize)>,
    total: usize,
    first: Option<Dropped>,
}

impl DropStats {
    fn add(&mut self, reason: DropReason, line: usize, text: impl FnOnce() -> String) {
        self.total += 1;
        match self.reasons.iter_mut().find(|(r, ..)| *r == reason) {
            Some((_, n, _)) => *n += 1,
            None => self.reasons.push((reason, 1, line)),
        }
        if self.first.as_ref().is_none_or(|f| line < f.line) {
            self.first = Some(Dropped { line, reason, text: text() });
        }
    }
    /// Reasons in order of their first line, with their counts.
    fn counts(&self) -> Vec<(String, usize)> {
        let mut r = self.reasons.clone();
        r.sort_by_key(|&(_, _, first)| first);
        r.into_iter().map(|(reason, n, _)| (reason.to_string(), n)).collect()
    }
}

/// What the scans learnt about a log.
#[derive(Debug, Clone)]
pub struct Scan {
    pub origin: String,
    path: PathBuf,
    /// The bytes the first scan read: every later pass reads exactly these.
    len: u64,
    chunks: Vec<ChunkInfo>,
    /// Per chunk, a bit per tracked SOU: whether it holds a sample of it.
    presence: Vec<u64>,
    words: usize,
    /// The SOUs whose samples the output passes read (the body's), sorted.
    tracked: Vec<String>,
    /// Every SOU with samples (after `--skip-seconds`), in natural order.
    pub sous: Vec<SouStats>,
    pub lines_read: usize,
    /// Dropped lines (`--skip-seconds` included).
    pub dropped: usize,
    /// What re-basing subtracts (the earliest remaining sample, ms as in the file).
    pub t0: f64,
    /// `--skip-seconds`: samples earlier than this (ms as in the file) are dropped.
    cut: f64,
    opts: CleanOptions,
    tuning: Tuning,
}

impl Scan {
    /// Clean samples over all SOUs.
    pub fn samples(&self) -> usize {
        self.sous.iter().map(|s| s.count).sum()
    }
    fn sou(&self, id: &str) -> Option<&SouStats> {
        self.sous.iter().find(|s| s.id == id)
    }
}

/// What one scan pass produced.
struct Pass {
    len: u64,
    chunks: Vec<ChunkInfo>,
    presence: Vec<u64>,
    sous: Vec<SouStats>,
    drops: DropStats,
    lines: usize,
    /// The stamp the summary's differences were re-based with (the first remaining sample in file
    /// order unless given).
    diff_base: Option<f64>,
}

/// How a scan re-bases the summary's differences.
#[derive(Clone, Copy)]
enum DiffBase {
    /// The first remaining sample in file order (usually the earliest: then one pass suffices).
    Guess,
    Known(f64),
}

#[allow(clippy::too_many_arguments)]
fn scan_pass(
    path: &Path,
    origin: &str,
    opts: &CleanOptions,
    chunk_bytes: usize,
    tracked: &[String],
    cut: f64,
    base: DiffBase,
    limit: Option<u64>,
    mut report: Option<&mut dyn Write>,
    progress: &mut dyn FnMut(usize),
) -> Result<Pass, BoundedError> {
    let io_err = |source| BoundedError::Io { origin: origin.to_string(), source };
    let mut file = File::open(path).map_err(io_err)?;
    let words = tracked.len().div_ceil(64).max(1);
    let mut chunks: Vec<ChunkInfo> = Vec::new();
    let mut presence: Vec<u64> = Vec::new();
    let mut next_chunk = 0usize;
    let mut pos = LinePos::default();
    let mut sous: Vec<SouStats> = Vec::new();
    let mut last = usize::MAX;
    let mut drops = DropStats::default();
    let mut diff_base = match base {
        DiffBase::Guess => None,
        DiffBase::Known(b) => Some(b),
    };
    let mut report_err: Option<io::Error> = None;
    let mut reader: Box<dyn Read + '_> = match limit {
        Some(n) => Box::new((&mut file).take(n)),
        None => Box::new(&mut file),
    };
    let len = read_lines(&mut *reader, origin, progress, |raw, complete, offset| -> Result<(), BoundedError> {
        if offset >= next_chunk {
            chunks.push(ChunkInfo { start: offset as u64, pos });
            presence.extend(std::iter::repeat_n(0, words));
            next_chunk = offset + chunk_bytes;
        }
        let (line, verdict) = pos.classify(raw, complete, opts.skip_lines);
        let lineno = pos.lineno;
        let mut drop = |reason: DropReason, text: &dyn Fn() -> String| {
            if let Some(w) = report.as_deref_mut() {
                let d = Dropped { line: lineno, reason, text: text() };
                if let Err(e) = w.write_all(report_line(origin, &d).as_bytes()) {
                    report_err.get_or_insert(e);
                }
            }
            drops.add(reason, lineno, text);
        };
        let (t, sou) = match verdict {
            Verdict::Header => return Ok(()),
            Verdict::Drop(reason) => {
                drop(reason, &|| excerpt(line));
                return Ok(());
            }
            Verdict::Sample(t, sou, _) => (t, sou),
        };
        let si = if last < sous.len() && same(sous[last].id.as_bytes(), sou) {
            last
        } else {
            match sous.iter().position(|s| same(s.id.as_bytes(), sou)) {
                Some(i) => i,
                None => {
                    let id = std::str::from_utf8(sou).unwrap_or_default().to_string();
                    let tracked = tracked.iter().position(|x| *x == id);
                    sous.push(SouStats {
                        id,
                        count: 0,
                        first_raw: f64::NAN,
                        last_raw: f64::NAN,
                        first_admitted: f64::NAN,
                        prev: None,
                        prev_line: 0,
                        tracked,
                        diff: DiffStats::default(),
                    });
                    sous.len() - 1
                }
            }
        };
        last = si;
        let s = &mut sous[si];
        match admit(s.prev, t, opts.drop_backwards) {
            Admit::Yes => {}
            Admit::Drop(reason) => {
                drop(reason, &|| excerpt(line));
                return Ok(());
            }
            Admit::Backwards => {
                return Err(CleanError::Backwards {
                    origin: origin.to_string(),
                    line: lineno,
                    sou: s.id.clone(),
                    t,
                    prev: s.prev.unwrap_or(0.0),
                    prev_line: s.prev_line,
                }
                .into())
            }
        }
        if s.prev.is_none() {
            s.first_admitted = t;
        }
        s.prev = Some(t);
        s.prev_line = lineno.min(u32::MAX as usize) as u32;
        if let Some(k) = s.tracked {
            presence[(chunks.len() - 1) * words + k / 64] |= 1 << (k % 64);
        }
        if t < cut {
            drop(DropReason::SkipSeconds, &|| format!("(t_ms {t})"));
            return Ok(());
        }
        if s.count == 0 {
            s.first_raw = t;
        }
        s.count += 1;
        s.last_raw = t;
        let b = *diff_base.get_or_insert(t);
        let rb = t - b;
        if let Some(p) = s.diff.prev {
            let d = rb - p;
            s.diff.sum += d;
            s.diff.min = s.diff.min.min(d);
            s.diff.max = s.diff.max.max(d);
        }
        s.diff.prev = Some(rb);
        Ok(())
    })?;
    if let Some(e) = report_err {
        return Err(BoundedError::Io { origin: "stderr".into(), source: e });
    }
    if limit.is_some_and(|n| n != len as u64) {
        return Err(BoundedError::Changed { origin: origin.to_string() });
    }
    Ok(Pass { len: len as u64, chunks, presence, sous, drops, lines: pos.lineno, diff_base })
}

/// Scans a log (a file, or a session directory's `raw.csv` already resolved into `path`):
/// everything the bounded passes need, and the errors the in-memory cleaner would give, in the same
/// order. `tracked`: the SOUs later passes will read (the body's). `report`: where the
/// dropped-line report goes (`--report`; exactly [`crate::clean::Cleaned::report`]'s text), printed
/// only once the log is known to be clean of errors. `summary`: compute the summary's interval
/// figures exactly (may take one more pass).
#[allow(clippy::too_many_arguments)]
pub fn scan(
    path: &Path,
    origin: &str,
    opts: &CleanOptions,
    tracked: &[String],
    report: Option<&mut dyn Write>,
    summary: bool,
    tuning: Tuning,
    progress: &mut dyn FnMut(usize),
) -> Result<(Scan, Option<Summary>), BoundedError> {
    if tuning.piece_bytes <= MAX_SAMPLE_LINE || tuning.chunk_bytes == 0 {
        return Err(BoundedError::Unsupported(format!("pieces must exceed {MAX_SAMPLE_LINE} bytes, chunks 0")));
    }
    if !opts.skip_seconds.is_finite() || opts.skip_seconds < 0.0 {
        return Err(CleanError::BadSkip(opts.skip_seconds).into());
    }
    let mut tracked = tracked.to_vec();
    tracked.sort();
    tracked.dedup();
    let first = scan_pass(path, origin, opts, tuning.chunk_bytes, &tracked, f64::NEG_INFINITY, DiffBase::Guess, None, None, progress)?;
    let len = first.len;
    let earliest = first.sous.iter().map(|s| s.first_admitted).filter(|t| !t.is_nan()).fold(f64::INFINITY, f64::min);
    let cut = if opts.skip_seconds > 0.0 && earliest.is_finite() { earliest + opts.skip_seconds * 1000.0 } else { f64::NEG_INFINITY };
    let mut pass = if cut > f64::NEG_INFINITY {
        scan_pass(path, origin, opts, tuning.chunk_bytes, &tracked, cut, DiffBase::Guess, Some(len), None, &mut |_| {})?
    } else {
        first
    };
    let t0 = pass.sous.iter().filter(|s| s.count > 0).map(|s| s.first_raw).fold(f64::INFINITY, f64::min);
    if !t0.is_finite() {
        return Err(empty_error(origin, pass.lines, pass.drops.total, &pass.drops.counts(), pass.drops.first.as_ref()).into());
    }
    if let Some(w) = report {
        // Only now, as the in-memory path prints its report only for a log it could clean.
        scan_pass(path, origin, opts, tuning.chunk_bytes, &tracked, cut, DiffBase::Known(t0), Some(len), Some(w), &mut |_| {})?;
    }
    let summary_out = if summary {
        if pass.diff_base.map(f64::to_bits) != Some(t0.to_bits()) {
            pass = scan_pass(path, origin, opts, tuning.chunk_bytes, &tracked, cut, DiffBase::Known(t0), Some(len), None, &mut |_| {})?;
        }
        Some(make_summary(&pass.sous, t0))
    } else {
        None
    };
    let mut sous: Vec<SouStats> = pass.sous.into_iter().filter(|s| s.count > 0).collect();
    sous.sort_by(|a, b| natural_cmp(&a.id, &b.id));
    let words = tracked.len().div_ceil(64).max(1);
    let scan = Scan {
        origin: origin.to_string(),
        path: path.to_path_buf(),
        len,
        chunks: pass.chunks,
        presence: pass.presence,
        words,
        tracked,
        sous,
        lines_read: pass.lines,
        dropped: pass.drops.total,
        t0,
        cut,
        opts: opts.clone(),
        tuning,
    };
    Ok((scan, summary_out))
}

/// The report's last line (`FILE: N lines read, M clean samples, K dropped`), for a scan made
/// with a report.
pub fn report_footer(scan: &Scan) -> String {
    report_total(&scan.origin, scan.lines_read, scan.samples(), scan.dropped)
}

fn make_summary(sous: &[SouStats], t0: f64) -> Summary {
    let mut sous: Vec<&SouStats> = sous.iter().filter(|s| s.count > 0).collect();
    sous.sort_by(|a, b| natural_cmp(&a.id, &b.id));
    let last = sous.iter().map(|s| s.last_raw - t0).fold(0.0f64, f64::max);
    let sous = sous
        .iter()
        .map(|s| {
            let n = s.count - 1;
            let (mean, min, max) = if n == 0 { (f64::NAN, f64::NAN, f64::NAN) } else { (s.diff.sum / n as f64, s.diff.min, s.diff.max) };
            SouSummary { id: s.id.clone(), count: s.count, mean_dt_ms: mean, min_dt_ms: min, max_dt_ms: max }
        })
        .collect();
    Summary { time_frame_s: last / 1000.0, sous }
}

/// The candidate samples of one chunk, per tracked SOU: `(t_ms as in the file, angles)` of every
/// valid line, before the per-SOU duplicate/order rule and the cut.
struct ParsedChunk {
    sous: Vec<Vec<(f64, [f64; 6])>>,
}

/// Parsed chunks shared by the cursors, least recently used first out.
struct ChunkCache {
    scan: Rc<Scan>,
    file: File,
    piece: Vec<u8>,
    entries: Vec<(usize, Rc<ParsedChunk>, u64)>,
    clock: u64,
    /// Chunks parsed so far (a chunk parsed twice counts twice).
    parsed: u64,
}

impl ChunkCache {
    fn new(scan: Rc<Scan>) -> Result<ChunkCache, BoundedError> {
        let file = File::open(&scan.path).map_err(|source| BoundedError::Io { origin: scan.origin.clone(), source })?;
        let piece = vec![0; scan.tuning.piece_bytes];
        Ok(ChunkCache { scan, file, piece, entries: Vec::new(), clock: 0, parsed: 0 })
    }

    fn changed(&self) -> BoundedError {
        BoundedError::Changed { origin: self.scan.origin.clone() }
    }

    /// The first chunk at or after `from` holding a sample of tracked SOU `k`.
    fn next_present(&self, k: usize, from: usize) -> Option<usize> {
        let s = &self.scan;
        (from..s.chunks.len()).find(|&c| s.presence[c * s.words + k / 64] & (1 << (k % 64)) != 0)
    }

    fn get(&mut self, k: usize) -> Result<Rc<ParsedChunk>, BoundedError> {
        self.clock += 1;
        if let Some(e) = self.entries.iter_mut().find(|e| e.0 == k) {
            e.2 = self.clock;
            return Ok(e.1.clone());
        }
        let c = Rc::new(self.parse(k)?);
        self.parsed += 1;
        self.entries.push((k, c.clone(), self.clock));
        while self.entries.len() > self.scan.tuning.cache_chunks {
            // The least recently used chunk no cursor holds.
            let Some(i) = (0..self.entries.len()).filter(|&i| Rc::strong_count(&self.entries[i].1) == 1).min_by_key(|&i| self.entries[i].2)
            else {
                break;
            };
            self.entries.swap_remove(i);
        }
        Ok(c)
    }

    fn parse(&mut self, k: usize) -> Result<ParsedChunk, BoundedError> {
        let scan = self.scan.clone();
        let info = scan.chunks[k];
        let end = scan.chunks.get(k + 1).map(|c| c.start).unwrap_or(scan.len);
        let io_err = |source| BoundedError::Io { origin: scan.origin.clone(), source };
        self.file.seek(SeekFrom::Start(info.start)).map_err(io_err)?;
        let mut out = ParsedChunk { sous: vec![Vec::new(); scan.tracked.len()] };
        let mut pos = info.pos;
        let mut last = usize::MAX;
        let mut left = end - info.start;
        // piece[s..e]: read, not yet split into lines; `skipping`: inside a line too long to be a sample.
        let (mut s, mut e, mut skipping) = (0usize, 0usize, false);
        let changed = || BoundedError::Changed { origin: scan.origin.clone() };
        let buf = &mut self.piece;
        loop {
            while let Some(i) = memchr::memchr(b'\n', &buf[s..e]) {
                if skipping {
                    pos.skip_long();
                    skipping = false;
                } else {
                    line_into(&buf[s..s + i], true, &mut pos, &scan, &mut last, &mut out);
                }
                s += i + 1;
            }
            if skipping {
                s = e;
            }
            buf.copy_within(s..e, 0);
            e -= s;
            s = 0;
            if e == buf.len() {
                // A line longer than a piece: not a sample.
                skipping = true;
                e = 0;
            }
            if left == 0 {
                if skipping {
                    pos.skip_long();
                } else if e > 0 {
                    line_into(&buf[..e], false, &mut pos, &scan, &mut last, &mut out);
                }
                return Ok(out);
            }
            let want = (buf.len() - e).min(left as usize);
            let got = loop {
                match self.file.read(&mut buf[e..e + want]) {
                    Ok(n) => break n,
                    Err(err) if err.kind() == io::ErrorKind::Interrupted => continue,
                    Err(err) => return Err(io_err(err)),
                }
            };
            if got == 0 {
                return Err(changed());
            }
            e += got;
            left -= got as u64;
        }
    }
}

#[inline]
fn line_into(raw: &[u8], complete: bool, pos: &mut LinePos, scan: &Scan, last: &mut usize, out: &mut ParsedChunk) {
    if let (_, Verdict::Sample(t, sou, a)) = pos.classify(raw, complete, scan.opts.skip_lines) {
        let k = if *last < scan.tracked.len() && same(scan.tracked[*last].as_bytes(), sou) {
            *last
        } else {
            match scan.tracked.iter().position(|x| same(x.as_bytes(), sou)) {
                Some(k) => k,
                None => return,
            }
        };
        *last = k;
        out.sous[k].push((t, a));
    }
}

/// One SOU's clean samples, re-based, in order: the scan's rules applied to each chunk's candidates.
struct SouCursor {
    sou: usize,
    next_chunk: usize,
    chunk: Option<Rc<ParsedChunk>>,
    at: usize,
    prev: Option<f64>,
}

impl SouCursor {
    fn new(sou: usize) -> SouCursor {
        SouCursor { sou, next_chunk: 0, chunk: None, at: 0, prev: None }
    }

    /// The chunk this cursor reads now or next.
    fn chunk_index(&self) -> usize {
        if self.chunk.is_some() {
            self.next_chunk - 1
        } else {
            self.next_chunk
        }
    }

    #[inline]
    fn next(&mut self, cache: &mut ChunkCache) -> Result<Option<(f64, [f64; 6])>, BoundedError> {
        loop {
            if let Some(c) = &self.chunk {
                let v = &c.sous[self.sou];
                while self.at < v.len() {
                    let (t, a) = v[self.at];
                    self.at += 1;
                    match admit(self.prev, t, cache.scan.opts.drop_backwards) {
                        Admit::Yes => {
                            self.prev = Some(t);
                            if t < cache.scan.cut {
                                continue;
                            }
                            return Ok(Some((t - cache.scan.t0, a)));
                        }
                        Admit::Drop(_) => {}
                        Admit::Backwards => return Err(cache.changed()),
                    }
                }
            }
            self.chunk = None;
            match cache.next_present(self.sou, self.next_chunk) {
                None => {
                    self.next_chunk = usize::MAX;
                    return Ok(None);
                }
                Some(k) => {
                    self.chunk = Some(cache.get(k)?);
                    self.next_chunk = k + 1;
                    self.at = 0;
                }
            }
        }
    }
}

/// A node's sensor rotation from a line's angles, calibrated if there is a calibration.
#[inline]
fn abs_rot(i: usize, a: &[f64; 6], slot: usize, cal: Option<&Calibration>) -> Rot {
    let k = 3 * slot;
    let q = from_sou_euler(a[k], a[k + 1], a[k + 2]);
    match cal {
        Some(c) => c.apply(i, &q),
        None => q,
    }
}

type Sample = (f64, Rot);

/// A series read at increasing times, SLERP-interpolated between the samples that bracket each
/// time and held at its ends: [`crate::interp::slerp_iter`] one time at a time.
#[derive(Default)]
struct Bracket {
    cur: Option<Sample>,
    next: Option<Sample>,
    primed: bool,
}

impl Bracket {
    fn at(&mut self, x: f64, pull: &mut dyn FnMut() -> Result<Option<Sample>, BoundedError>) -> Result<Option<Rot>, BoundedError> {
        if !self.primed {
            self.cur = pull()?;
            self.next = if self.cur.is_some() { pull()? } else { None };
            self.primed = true;
        }
        while let Some(n) = self.next {
            if n.0 <= x {
                self.cur = Some(n);
                self.next = pull()?;
            } else {
                break;
            }
        }
        let Some((tj, qj)) = self.cur else { return Ok(None) };
        Ok(Some(match self.next {
            Some((tn, qn)) if x > tj => {
                let s = (x - tj) / (tn - tj);
                if s == 0.0 {
                    qj
                } else {
                    slerp(&qj, &qn, s)
                }
            }
            _ => qj,
        }))
    }
}

/// The parent of a node, as the relative stage reads it.
enum Parent {
    None,
    /// On the same SOU: the same line's other slot.
    Same {
        p: usize,
        slot: usize,
    },
    /// On another SOU: a cursor of its own, SLERP-ed at the child's stamps.
    Cross {
        p: usize,
        slot: usize,
        cursor: SouCursor,
        bracket: Bracket,
    },
}

/// Absolute → calibrated → relative, one sample at a time.
struct RelStage {
    i: usize,
    slot: usize,
    own: SouCursor,
    parent: Parent,
}

struct Cx {
    cache: ChunkCache,
    cal: Option<Calibration>,
}

impl RelStage {
    fn next(&mut self, cx: &mut Cx) -> Result<Option<Sample>, BoundedError> {
        let Some((t, a)) = self.own.next(&mut cx.cache)? else { return Ok(None) };
        let cal = cx.cal.as_ref();
        let q = abs_rot(self.i, &a, self.slot, cal);
        let q = match &mut self.parent {
            Parent::None => q,
            Parent::Same { p, slot } => relative(&abs_rot(*p, &a, *slot, cal), &q),
            Parent::Cross { p, slot, cursor, bracket } => {
                let (p, slot) = (*p, *slot);
                let cache = &mut cx.cache;
                let mut pull =
                    || -> Result<Option<Sample>, BoundedError> { Ok(cursor.next(cache)?.map(|(t, a)| (t, abs_rot(p, &a, slot, cal)))) };
                let Some(qp) = bracket.at(t, &mut pull)? else { return Err(cx.cache.changed()) };
                relative(&qp, &q)
            }
        };
        Ok(Some((t, q)))
    }
}

/// `quat-gaussian` over a sliding window: the same sums as `smooth::quat_gaussian_in_place`.
struct QuatGauss {
    kernel: Vec<f64>,
    r: usize,
    n: usize,
    /// (t, hemisphere-aligned w,x,y,z, the sample as given) from index `base` on.
    buf: VecDeque<(f64, [f64; 4], Rot)>,
    base: usize,
    received: usize,
    next_out: usize,
    prev: Option<Quaternion<f64>>,
}

/// The thesis's Cartesian `gaussian` over a sliding window: per ZYX axis, sin and cos filtered
/// as `smooth::gaussian_filter1d`, then atan2 (what `pipeline::smooth_euler` does).
struct EulerGauss {
    /// Kernels for yaw (σ of z), pitch (y), roll (x).
    kernels: [Vec<f64>; 3],
    r: usize,
    n: usize,
    /// (t, per axis (sin, cos)) from index `base` on.
    buf: VecDeque<(f64, [(f64, f64); 3])>,
    base: usize,
    received: usize,
    next_out: usize,
}

enum Smooth {
    None,
    QuatGauss(QuatGauss),
    EulerGauss(EulerGauss),
    OneEuro(OneEuroRot),
}

impl Smooth {
    fn new(spec: &SmoothSpec, n: usize) -> Result<Smooth, BoundedError> {
        Ok(match spec {
            SmoothSpec::None => Smooth::None,
            SmoothSpec::QuatGaussian { sigma } => {
                let kernel = gaussian_kernel(*sigma);
                let r = kernel.len() / 2;
                Smooth::QuatGauss(QuatGauss { kernel, r, n, buf: VecDeque::new(), base: 0, received: 0, next_out: 0, prev: None })
            }
            SmoothSpec::Gaussian { x, y, z } => {
                let kernels = [gaussian_kernel(*z), gaussian_kernel(*y), gaussian_kernel(*x)];
                let r = kernels.iter().map(|k| k.len() / 2).max().unwrap_or(0);
                Smooth::EulerGauss(EulerGauss { kernels, r, n, buf: VecDeque::new(), base: 0, received: 0, next_out: 0 })
            }
            SmoothSpec::OneEuro { mincutoff, beta, dcutoff } => Smooth::OneEuro(OneEuroRot::new(*mincutoff, *beta, *dcutoff)),
            SmoothSpec::Fft { .. } => return Err(BoundedError::Unsupported(format!("--smooth {spec} needs the whole series"))),
        })
    }

    fn next(&mut self, src: &mut RelStage, cx: &mut Cx) -> Result<Option<Sample>, BoundedError> {
        match self {
            Smooth::None => src.next(cx),
            Smooth::OneEuro(f) => Ok(src.next(cx)?.map(|(t, q)| (t, f.update(t / 1000.0, &q)))),
            Smooth::QuatGauss(g) => {
                if g.next_out >= g.n {
                    return Ok(None);
                }
                let need = (g.next_out + g.r + 1).min(g.n);
                while g.received < need {
                    let Some((t, q)) = src.next(cx)? else { return Err(cx.cache.changed()) };
                    let mut c = *q.quaternion();
                    if let Some(p) = g.prev {
                        if p.coords.dot(&c.coords) < 0.0 {
                            c = -c;
                        }
                    }
                    g.prev = Some(c);
                    g.buf.push_back((t, [c.w, c.i, c.j, c.k], q));
                    g.received += 1;
                }
                let i = g.next_out;
                let mut acc = [0.0; 4];
                for (k, w) in g.kernel.iter().enumerate() {
                    let j = reflect(i as isize + k as isize - g.r as isize, g.n);
                    let v = &g.buf[j - g.base].1;
                    (0..4).for_each(|c| acc[c] += w * v[c]);
                }
                let (t, _, raw) = g.buf[i - g.base];
                let c = Quaternion::new(acc[0], acc[1], acc[2], acc[3]);
                let q = if c.norm() < 1e-6 { raw } else { UnitQuaternion::from_quaternion(c) };
                g.next_out += 1;
                while g.base + g.r < g.next_out {
                    g.buf.pop_front();
                    g.base += 1;
                }
                Ok(Some((t, q)))
            }
            Smooth::EulerGauss(g) => {
                if g.next_out >= g.n {
                    return Ok(None);
                }
                let need = (g.next_out + g.r + 1).min(g.n);
                while g.received < need {
                    let Some((t, q)) = src.next(cx)? else { return Err(cx.cache.changed()) };
                    let e = to_euler_zyx(&q);
                    let sc = [e.yaw, e.pitch, e.roll].map(|d| d.to_radians().sin_cos());
                    g.buf.push_back((t, sc));
                    g.received += 1;
                }
                let i = g.next_out;
                let mut out = [0.0; 3];
                for (axis, kernel) in g.kernels.iter().enumerate() {
                    let r = kernel.len() / 2;
                    let (mut s, mut c) = (0.0, 0.0);
                    for (k, w) in kernel.iter().enumerate() {
                        s += w * g.buf[reflect(i as isize + k as isize - r as isize, g.n) - g.base].1[axis].0;
                    }
                    for (k, w) in kernel.iter().enumerate() {
                        c += w * g.buf[reflect(i as isize + k as isize - r as isize, g.n) - g.base].1[axis].1;
                    }
                    out[axis] = f64::atan2(s, c).to_degrees();
                }
                let t = g.buf[i - g.base].0;
                g.next_out += 1;
                while g.base + g.r < g.next_out {
                    g.buf.pop_front();
                    g.base += 1;
                }
                Ok(Some((t, from_euler_zyx(EulerZyx { yaw: out[0], pitch: out[1], roll: out[2] }))))
            }
        }
    }
}

/// The uniform clock of `--rate`: `k · dt` for k in `k..=k1` (`interp::uniform_clock`).
struct Clock {
    dt: f64,
    k: u64,
    k1: u64,
}

/// One node's output: its stages, then the Euler angles (unwrapped) and the sign continuity.
struct NodePipe {
    rel: RelStage,
    smooth: Smooth,
    resample: Option<(Clock, Bracket)>,
    unwrap: Unwrapper,
    hemi: Option<Vector4<f64>>,
}

/// One output row: time (ms), unit quaternion w-first, unwrapped ZYX Euler degrees.
type Row = (f64, [f64; 4], [f64; 3]);

impl NodePipe {
    fn next(&mut self, cx: &mut Cx) -> Result<Option<Row>, BoundedError> {
        let NodePipe { rel, smooth, resample, unwrap, hemi } = self;
        let (t, q) = match resample {
            None => match smooth.next(rel, cx)? {
                Some(s) => s,
                None => return Ok(None),
            },
            Some((clock, bracket)) => {
                if clock.k > clock.k1 {
                    return Ok(None);
                }
                let x = clock.k as f64 * clock.dt;
                clock.k += 1;
                let mut pull = || smooth.next(rel, cx);
                match bracket.at(x, &mut pull)? {
                    Some(q) => (x, q),
                    None => return Ok(None),
                }
            }
        };
        let e = to_euler_zyx(&q);
        let e = unwrap.push([e.yaw, e.pitch, e.roll]);
        let mut q = q;
        let c = q.quaternion().coords;
        let flip = match hemi {
            None => c[3] < 0.0,
            Some(p) => p.dot(&c) < 0.0,
        };
        if flip {
            q = Rot::new_unchecked(-*q.quaternion());
        }
        *hemi = Some(q.quaternion().coords);
        let q = q.quaternion();
        Ok(Some((t, [q.w, q.i, q.j, q.k], e)))
    }
}

/// Whether the bounded passes can run this pipeline (else it needs the whole series).
pub fn supports(cfg: &PipelineConfig) -> Result<(), String> {
    if cfg.keep_raw {
        return Err("plots need the whole series".into());
    }
    if cfg.relative != RelativeMode::Quat {
        return Err("--relative euler needs the whole series".into());
    }
    if let SmoothSpec::Fft { .. } = cfg.smooth {
        return Err(format!("--smooth {} needs the whole series (a Fourier transform of each)", cfg.smooth));
    }
    Ok(())
}

/// Everything decided before the first output byte: the errors `process` would give are given here.
pub struct Plan {
    scan: Rc<Scan>,
    body: Body,
    cfg: PipelineConfig,
    pub calibration: Option<Calibration>,
    /// SOUs in the data that the body does not use.
    pub ignored_sous: Vec<String>,
    clock: Option<(f64, u64, u64)>,
    /// Per node: its SOU among the tracked ones, and its sample count.
    node_sou: Vec<(usize, usize)>,
    /// Chunks parsed by the T-pose passes.
    pub parsed: u64,
}

impl Plan {
    /// Rows the output will have.
    pub fn rows(&self) -> u64 {
        match self.clock {
            Some((_, k0, k1)) => (k1 - k0 + 1) * self.node_sou.len() as u64,
            None => self.node_sou.iter().map(|&(_, n)| n as u64).sum(),
        }
    }
}

/// Checks the pipeline against the scan (in `process`'s order: its arguments, the body's SOUs,
/// the T-pose interval, the resampling span) and calibrates.
pub fn plan(scan: Scan, body: &Body, cfg: &PipelineConfig) -> Result<Plan, BoundedError> {
    if let Some((s, e)) = cfg.tpose {
        if !(s.is_finite() && e.is_finite() && 0.0 <= s && s <= e) {
            return Err(ProcessError::TposeRange { start: s, end: e }.into());
        }
    }
    if let Some(r) = cfg.rate {
        if !(r.is_finite() && r > 0.0) {
            return Err(ProcessError::BadRate(r).into());
        }
    }
    if cfg.relative == RelativeMode::Euler && !cfg.smooth.is_euler() {
        return Err(ProcessError::EulerSmooth(cfg.smooth.to_string()).into());
    }
    supports(cfg).map_err(BoundedError::Unsupported)?;
    let mut node_sou = Vec::with_capacity(body.nodes().len());
    for n in body.nodes() {
        let (Some(s), Some(k)) = (scan.sou(n.sou()), scan.tracked.iter().position(|x| x == n.sou())) else {
            return Err(ProcessError::MissingNode {
                origin: scan.origin.clone(),
                node: n.id.clone(),
                body: body.name.clone(),
                sou: n.sou().to_string(),
                found: scan.sous.iter().map(|s| s.id.clone()).collect(),
            }
            .into());
        };
        node_sou.push((k, s.count));
    }
    let used = body.sou_ids();
    let ignored_sous = scan.sous.iter().filter(|s| !used.contains(&s.id)).map(|s| s.id.clone()).collect();
    let scan = Rc::new(scan);
    let mut cache = ChunkCache::new(scan.clone())?;
    let calibration = match cfg.tpose {
        None => None,
        Some(tp) => Some(calibrate(&mut cache, body, &node_sou, tp)?),
    };
    let clock = match cfg.rate {
        None => None,
        Some(rate) => {
            let stat = |i: usize| scan.sou(body.nodes()[i].sou()).expect("checked above");
            let start = (0..body.nodes().len()).map(|i| stat(i).first_raw - scan.t0).fold(f64::NEG_INFINITY, f64::max);
            let end = (0..body.nodes().len()).map(|i| stat(i).last_raw - scan.t0).fold(f64::INFINITY, f64::min);
            let samples = (end - start) / 1000.0 * rate;
            if samples > 1e8 {
                return Err(ProcessError::RateTooHigh { rate, samples: samples.round() }.into());
            }
            let dt = 1000.0 / rate;
            let k0 = (start / dt - 1e-9).ceil().max(0.0) as u64;
            let k1 = (end / dt + 1e-9).floor();
            if k1 < k0 as f64 {
                return Err(ProcessError::NoCommonSpan { origin: scan.origin.clone(), rate, start, end }.into());
            }
            Some((dt, k0, k1 as u64))
        }
    };
    Ok(Plan { scan, body: body.clone(), cfg: cfg.clone(), calibration, ignored_sous, clock, node_sou, parsed: cache.parsed })
}

/// The T-pose calibration: per node, the mean sensor reading over the interval, then how far each
/// sample is from it. Cursors are driven in file order so each chunk is parsed once.
fn calibrate(
    cache: &mut ChunkCache,
    body: &Body,
    node_sou: &[(usize, usize)],
    (start, end): (f64, f64),
) -> Result<Calibration, BoundedError> {
    let n = body.nodes().len();
    let (lo, hi) = (start * 1000.0, end * 1000.0);
    // Each SOU the body uses, with its nodes.
    let mut sous: Vec<(usize, Vec<usize>)> = Vec::new();
    for (i, &(k, _)) in node_sou.iter().enumerate() {
        match sous.iter_mut().find(|(s, _)| *s == k) {
            Some((_, v)) => v.push(i),
            None => sous.push((k, vec![i])),
        }
    }
    let slots: Vec<usize> = body.nodes().iter().map(|x| x.slot()).collect();
    let walk = |cache: &mut ChunkCache, f: &mut dyn FnMut(usize, Rot)| -> Result<(), BoundedError> {
        let mut cursors: Vec<(SouCursor, &[usize])> = sous.iter().map(|(k, v)| (SouCursor::new(*k), v.as_slice())).collect();
        while !cursors.is_empty() {
            let c = (0..cursors.len()).min_by_key(|&c| cursors[c].0.chunk_index()).expect("not empty");
            let (cursor, nodes) = &mut cursors[c];
            match cursor.next(cache)? {
                Some((t, a)) if t <= hi => {
                    if t >= lo {
                        for &i in nodes.iter() {
                            f(i, abs_rot(i, &a, slots[i], None));
                        }
                    }
                }
                _ => {
                    cursors.swap_remove(c);
                }
            }
        }
        Ok(())
    };
    let mut means = vec![MeanRotation::default(); n];
    walk(cache, &mut |i, q| means[i].push(&q))?;
    let origin = cache.scan.origin.clone();
    let empty = |i: usize| ProcessError::TposeEmpty { origin: origin.clone(), node: body.nodes()[i].id.clone(), start, end };
    if let Some(i) = (0..n).find(|&i| means[i].count == 0) {
        return Err(empty(i).into());
    }
    let mut tpose = Vec::with_capacity(n);
    for (i, m) in means.iter().enumerate() {
        tpose.push(m.mean().ok_or_else(|| empty(i))?);
    }
    let mut spread = vec![0.0f64; n];
    walk(cache, &mut |i, q| spread[i] = spread[i].max(tpose[i].angle_to(&q).to_degrees()))?;
    Ok(Calibration::from_means(tpose, spread))
}

/// Writes the output CSV (exactly [`crate::output::write_csv`]'s bytes for the same input),
/// reporting rows to `progress`. Returns the number of chunks parsed (for benchmarks).
pub fn write(plan: Plan, w: &mut dyn Write, progress: &mut dyn Progress) -> Result<u64, BoundedError> {
    let Plan { scan, body, cfg, calibration, clock, node_sou, parsed, .. } = plan;
    let n = body.nodes().len();
    let mut pipes = Vec::with_capacity(n);
    for (i, node) in body.nodes().iter().enumerate() {
        let (k, count) = node_sou[i];
        let parent = match body.parent_index(i) {
            None => Parent::None,
            Some(p) if node_sou[p].0 == k => Parent::Same { p, slot: body.nodes()[p].slot() },
            Some(p) => {
                Parent::Cross { p, slot: body.nodes()[p].slot(), cursor: SouCursor::new(node_sou[p].0), bracket: Bracket::default() }
            }
        };
        pipes.push(NodePipe {
            rel: RelStage { i, slot: node.slot(), own: SouCursor::new(k), parent },
            smooth: Smooth::new(&cfg.smooth, count)?,
            resample: clock.map(|(dt, k0, k1)| (Clock { dt, k: k0, k1 }, Bracket::default())),
            unwrap: Unwrapper::new(),
            hemi: None,
        });
    }
    let mut cx = Cx { cache: ChunkCache::new(scan.clone())?, cal: calibration };
    let names: Vec<(String, String)> = body.nodes().iter().map(|n| (n.id.clone(), n.parent.clone().unwrap_or_default())).collect();
    let werr = |source| BoundedError::Io { origin: "output".into(), source };
    let mut out = RowWriter::new(w, names);
    let mut heads: Vec<Option<Row>> = Vec::with_capacity(n);
    for p in pipes.iter_mut() {
        heads.push(p.next(&mut cx)?);
    }
    let mut reported = 0u64;
    loop {
        let t = heads.iter().flatten().map(|h| h.0).fold(f64::INFINITY, f64::min);
        if t == f64::INFINITY {
            break;
        }
        for i in 0..n {
            if let Some((ti, q, e)) = heads[i] {
                if ti == t {
                    out.row(t, i, q, e).map_err(werr)?;
                    heads[i] = pipes[i].next(&mut cx)?;
                }
            }
        }
        if out.maybe_flush().map_err(werr)? {
            progress.advance(out.rows - reported);
            reported = out.rows;
        }
    }
    progress.advance(out.rows - reported);
    out.finish().map_err(werr)?;
    Ok(parsed + cx.cache.parsed)
}

/// `run` in bounded memory from a log file to `w`: [`scan`], [`plan`], [`write`]. Returns the plan's
/// warnings (ignored SOUs, calibration) as [`Plan`] has them, and the chunks parsed.
pub fn run_file(
    path: &Path,
    opts: &CleanOptions,
    body: &Body,
    cfg: &PipelineConfig,
    tuning: Tuning,
    w: &mut dyn Write,
) -> Result<RunStats, BoundedError> {
    let origin = path.display().to_string();
    let (scan, _) = scan(path, &origin, opts, &body.sou_ids(), None, false, tuning, &mut |_| {})?;
    let chunks = scan.chunks.len();
    let plan = plan(scan, body, cfg)?;
    let (ignored_sous, calibration) = (plan.ignored_sous.clone(), plan.calibration.clone());
    let parsed = write(plan, w, &mut crate::pipeline::Quiet)?;
    Ok(RunStats { chunks, parsed, ignored_sous, calibration })
}

/// What [`run_file`] did.
#[derive(Debug, Clone)]
pub struct RunStats {
    /// Chunks in the index.
    pub chunks: usize,
    /// Chunks parsed by the T-pose and output passes (one chunk parsed twice counts twice).
    pub parsed: u64,
    pub ignored_sous: Vec<String>,
    pub calibration: Option<Calibration>,
}

/// The thesis's summary of a log file in bounded memory (exactly `summary::summarize` of the
/// cleaned log).
pub fn summary_file(path: &Path, opts: &CleanOptions, tuning: Tuning) -> Result<Summary, BoundedError> {
    let origin = path.display().to_string();
    let (_, s) = scan(path, &origin, opts, &[], None, true, tuning, &mut |_| {})?;
    Ok(s.expect("a summary was asked for"))
}
