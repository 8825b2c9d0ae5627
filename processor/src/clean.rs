//! Cleaning (thesis 6.3, 7.4.1): turn a thesis-format raw log into per-SOU time series.
//!
//! Input lines are `t_ms,SOU,yaw1,pitch1,roll1,yaw2,pitch2,roll2` (the bridge's `--log`, the recorder's
//! `raw.csv`), optionally preceded by exactly that header line. Everything after `t_ms,` is a v1 SOU
//! line and is parsed by [`mocap_wire::line::parse_line`], so the rules are the wire crate's: strict
//! numbers, yaw ∈ [0, 360], pitch ∈ [−90, 90], roll ∈ [−180, 180].
//!
//! Invariants of a [`Cleaned`]: every SOU's time stamps are strictly increasing, time is re-based so the
//! earliest clean sample is t = 0, and every dropped line is listed with its 1-based line number.

use std::fmt;
use std::path::{Path, PathBuf};

use mocap_wire::line::{parse_decimal, parse_line, LineFormat, RejectReason};
use mocap_wire::sample::Orientation;

/// The header line the recorder writes (the bridge's log has none; both are accepted).
pub const HEADER: &str = "t_ms,SOU,yaw1,pitch1,roll1,yaw2,pitch2,roll2";

pub use mocap_body::rotation::table4_row;

/// Fixed-length and time-order options of cleaning.
#[derive(Debug, Clone, Default)]
pub struct CleanOptions {
    /// Drop the first N data lines (the header, if any, is not counted).
    pub skip_lines: usize,
    /// Drop samples earlier than the first clean sample + S seconds.
    pub skip_seconds: f64,
    /// A sample older than its SOU's previous one is dropped (reason `time_backwards`) instead of
    /// being an error.
    pub drop_backwards: bool,
}

/// Why a line did not become a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DropReason {
    /// The SOU part failed the wire crate's v1 rules.
    Line(RejectReason),
    /// The `t_ms` field is missing or not a non-negative strict decimal.
    BadTime,
    /// A `#` diagnostic line.
    Diagnostic,
    /// A v2 (`$`) line: not thesis format.
    NotV1,
    /// Within the first `--skip-lines` lines.
    SkipLines,
    /// Within the first `--skip-seconds` seconds.
    SkipSeconds,
    /// Same (SOU, t_ms) as the previous sample of that SOU: the first is kept.
    Duplicate,
    /// Older than the previous sample of that SOU (only with `drop_backwards`).
    TimeBackwards,
}

impl fmt::Display for DropReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DropReason::Line(r) => write!(f, "{r}"),
            DropReason::BadTime => f.write_str("bad_time"),
            DropReason::Diagnostic => f.write_str("diagnostic"),
            DropReason::NotV1 => f.write_str("not_v1"),
            DropReason::SkipLines => f.write_str("skip_lines"),
            DropReason::SkipSeconds => f.write_str("skip_seconds"),
            DropReason::Duplicate => f.write_str("duplicate"),
            DropReason::TimeBackwards => f.write_str("time_backwards"),
        }
    }
}

/// One dropped line.
#[derive(Debug, Clone, PartialEq)]
pub struct Dropped {
    /// 1-based line number in the input file.
    pub line: usize,
    pub reason: DropReason,
    /// The line, cut at 80 bytes, non-printable bytes replaced.
    pub text: String,
}

/// The clean samples of one SOU: both of its nodes share each time stamp.
#[derive(Debug, Clone, Default)]
pub struct SouSeries {
    pub id: String,
    /// Re-based time stamps (ms), strictly increasing.
    pub t_ms: Vec<f64>,
    /// The angles as the SOU printed them: `[yaw1, pitch1, roll1, yaw2, pitch2, roll2]`, degrees,
    /// yaw with the +180° offset (see `mocap_body::rotation`).
    pub angles: Vec<[f64; 6]>,
    /// Input line number of each sample.
    pub line: Vec<u32>,
}

/// A cleaned log.
#[derive(Debug, Clone)]
pub struct Cleaned {
    /// The file the data came from (for messages).
    pub origin: String,
    /// SOUs in natural id order (`N2` before `N10`).
    pub sous: Vec<SouSeries>,
    pub dropped: Vec<Dropped>,
    /// Lines read, header included.
    pub lines_read: usize,
    /// The original time stamp (ms) of the first clean sample, i.e. what was subtracted.
    pub t0_ms: f64,
}

impl Cleaned {
    pub fn sou(&self, id: &str) -> Option<&SouSeries> {
        self.sous.iter().find(|s| s.id == id)
    }
    /// Number of clean samples (lines) over all SOUs.
    pub fn samples(&self) -> usize {
        self.sous.iter().map(|s| s.t_ms.len()).sum()
    }
    /// The dropped-line report, one line per dropped line: `FILE:LINE: REASON: TEXT`.
    pub fn report(&self) -> String {
        let mut s = String::new();
        for d in &self.dropped {
            s.push_str(&report_line(&self.origin, d));
        }
        s.push_str(&report_total(&self.origin, self.lines_read, self.samples(), self.dropped.len()));
        s
    }
}

/// One line of the dropped-line report.
pub(crate) fn report_line(origin: &str, d: &Dropped) -> String {
    format!("{}:{}: {}: {}\n", origin, d.line, d.reason, d.text)
}

/// The report's last line.
pub(crate) fn report_total(origin: &str, lines: usize, samples: usize, dropped: usize) -> String {
    format!("{origin}: {lines} lines read, {samples} clean samples, {dropped} dropped\n")
}

/// [`CleanError::Empty`] from the dropped lines' reasons in order of first appearance with their
/// counts, and the first dropped line.
pub(crate) fn empty_error(origin: &str, lines: usize, dropped: usize, counts: &[(String, usize)], first: Option<&Dropped>) -> CleanError {
    let reasons = match first {
        None => "the input is empty".to_string(),
        Some(first) => {
            let list: Vec<String> = counts.iter().map(|(r, n)| format!("{n} {r}")).collect();
            format!("{}; the first, line {}: {:?}", list.join(", "), first.line, first.text)
        }
    };
    CleanError::Empty { origin: origin.to_string(), lines, dropped, reasons }
}

#[derive(Debug, thiserror::Error)]
pub enum CleanError {
    #[error("{origin}: cannot read: {source}")]
    Io { origin: String, source: std::io::Error },
    #[error("{origin}: no clean samples ({lines} lines read, {dropped} dropped: {reasons})")]
    Empty { origin: String, lines: usize, dropped: usize, reasons: String },
    #[error(
        "{origin}:{line}: SOU {sou}: time goes backwards ({t} ms after {prev} ms at line {prev_line}); \
         pass --drop-backwards to drop such lines instead"
    )]
    Backwards { origin: String, line: usize, sou: String, t: f64, prev: f64, prev_line: u32 },
    #[error("--skip-seconds must be a finite number ≥ 0, not {0}")]
    BadSkip(f64),
}

/// Where the raw log of INPUT is: INPUT itself, or `INPUT/raw.csv` for a recorder session directory.
pub fn raw_path(input: &Path) -> PathBuf {
    if input.is_dir() {
        input.join("raw.csv")
    } else {
        input.to_path_buf()
    }
}

/// Reads and cleans a file or recorder session directory.
pub fn clean_path(input: &Path, opts: &CleanOptions) -> Result<Cleaned, CleanError> {
    let path = raw_path(input);
    let origin = path.display().to_string();
    let mut file = std::fs::File::open(&path).map_err(|source| CleanError::Io { origin: origin.clone(), source })?;
    clean_reader(&mut file, &origin, opts, &mut |_| {})
}

pub(crate) fn excerpt(line: &[u8]) -> String {
    let cut = &line[..line.len().min(80)];
    let mut s: String = cut.iter().map(|&b| if (0x20..0x7f).contains(&b) { b as char } else { '?' }).collect();
    if line.len() > 80 {
        s.push('…');
    }
    s
}

/// String equality for short ids without a `memcmp` call (this runs once per line).
#[inline]
pub(crate) fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x == y)
}

fn sou_index(sous: &mut Vec<SouSeries>, id: &str) -> usize {
    match sous.iter().position(|s| s.id == id) {
        Some(i) => i,
        None => {
            sous.push(SouSeries { id: id.to_string(), ..Default::default() });
            sous.len() - 1
        }
    }
}

/// The wire crate's v1 ranges for field `k` of `y1,p1,r1,y2,p2,r2`: yaw ∈ [0, 360], pitch ∈
/// [−90, 90], roll ∈ [−180, 180].
#[inline]
fn angle_in_range(k: usize, x: f64) -> bool {
    match k % 3 {
        0 => (0.0..=360.0).contains(&x),
        1 => (-90.0..=90.0).contains(&x),
        _ => (-180.0..=180.0).contains(&x),
    }
}

/// The fast path for a valid v1 line (`SOU,y1,p1,r1,y2,p2,r2`): the same rules as
/// [`mocap_wire::line::parse_line`] (numbers through its [`parse_decimal`]), without allocating.
/// `None` for anything else; the caller then asks `parse_line` for the reason.
pub fn fast_v1(rest: &[u8]) -> Option<(&str, [f64; 6])> {
    // Non-printable bytes need no check of their own: they fail the SOU id or number rules.
    let text = std::str::from_utf8(rest).ok()?;
    let mut f = text.split(',');
    let sou = f.next()?;
    if sou.is_empty() || sou.len() > mocap_wire::sample::MAX_SOU_ID || !sou.bytes().all(|b| b.is_ascii_alphanumeric()) {
        return None;
    }
    let mut a = [0.0; 6];
    for (k, v) in a.iter_mut().enumerate() {
        let x = parse_decimal(f.next()?).ok()?;
        if !angle_in_range(k, x) {
            return None;
        }
        *v = x;
    }
    if f.next().is_some() {
        return None;
    }
    Some((sou, a))
}

/// Natural order of SOU ids: letters, then the number (`N2` < `N10`), then the text.
pub fn natural_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    let split = |s: &str| {
        let i = s.find(|c: char| c.is_ascii_digit()).unwrap_or(s.len());
        let (p, n) = s.split_at(i);
        (p.to_string(), n.parse::<u64>().ok())
    };
    split(a).cmp(&split(b)).then_with(|| a.cmp(b))
}

/// One strict decimal field, the bytes from `*pos` up to the next `,` or the end, with exactly the
/// rules and the value of [`parse_decimal`] (1–16 bytes, an optional leading `-`, digits with at most
/// one `.` that has digits on both sides); `*pos` moves past the comma. `None` if it is not one.
#[inline]
fn decimal_field(b: &[u8], pos: &mut usize) -> Option<f64> {
    if let Some((v, next)) = decimal_swar(b, *pos) {
        *pos = next;
        return Some(v);
    }
    decimal_scalar(b, pos)
}

const POW10: [f64; 7] = [1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6];

/// The value of up to 8 ASCII digits in the high bytes of `w` (little-endian, so the first digit
/// read is the most significant), the low bytes being ASCII `0`: three multiply-shift steps combine
/// digit pairs, then pairs of pairs, then quads.
#[inline]
fn eight_digits(w: u64) -> u64 {
    let w = (w & 0x0f0f_0f0f_0f0f_0f0f).wrapping_mul(2561) >> 8;
    let w = (w & 0x00ff_00ff_00ff_00ff).wrapping_mul(6_553_601) >> 16;
    (w & 0x0000_ffff_0000_ffff).wrapping_mul(42_949_672_960_001) >> 32
}

/// The common short field (`d…d,` or `d…d.d…d,` with its comma — or the end of the line — within 8
/// bytes after an optional `-`)
/// read 8 bytes at once: the digits are found with one mask, with no branch per byte. `None` for
/// anything else, which [`decimal_scalar`] (the reference) then decides. The value is computed as
/// the scalar path does, so the two agree bit for bit.
#[inline(always)]
fn decimal_swar(b: &[u8], pos: usize) -> Option<(f64, usize)> {
    let neg = b.get(pos) == Some(&b'-');
    let start = pos + neg as usize;
    let w = match b.get(start..start + 8) {
        Some(x) => u64::from_le_bytes(x.try_into().ok()?),
        // The line's last field: the end of the line reads as a comma.
        None => {
            let rest = b.get(start..)?;
            let mut x = [b','; 8];
            x[..rest.len()].copy_from_slice(rest);
            u64::from_le_bytes(x)
        }
    };
    let byte = |k: usize| (w >> (8 * k)) as u8;
    // Digit values 0–9 per byte; every other byte becomes > 9 and gets its high bit set below (a
    // carry out of a byte ≥ 0x8a only reaches later bytes, never the first flagged one).
    let d = w ^ 0x3030_3030_3030_3030;
    let non_digit = (d.wrapping_add(0x7676_7676_7676_7676) | d) & 0x8080_8080_8080_8080;
    let first = (non_digit.trailing_zeros() / 8) as usize;
    if first == 0 || first >= 8 {
        return None;
    }
    // The integer digits, bytes [0, first), moved to the high end.
    let int = eight_digits(w << (8 * (8 - first)));
    match byte(first) {
        b',' => Some((with_sign(int as f64, neg), start + first + 1)),
        b'.' if first <= 5 => {
            // The flags after the dot's: the lowest set bit cleared (no dependency on `first`).
            let rest = non_digit & non_digit.wrapping_sub(1);
            let second = (rest.trailing_zeros() / 8) as usize;
            if second >= 8 || second == first + 1 || byte(second) != b',' {
                return None;
            }
            // The fraction digits, bytes [first + 1, second), moved to the high end alone.
            let frac = second - first - 1;
            let f = eight_digits((w << (8 * (8 - second))) & (u64::MAX << (8 * (8 - frac))));
            let m = int * POW10_U[frac] + f;
            Some((with_sign(m as f64 / POW10[frac], neg), start + second + 1))
        }
        _ => None,
    }
}

/// `-v` when `neg` (v ≥ +0 here, so setting the sign bit is negation), without a branch.
#[inline]
fn with_sign(v: f64, neg: bool) -> f64 {
    f64::from_bits(v.to_bits() | (neg as u64) << 63)
}

const POW10_U: [u64; 8] = [1, 10, 100, 1000, 10_000, 100_000, 1_000_000, 10_000_000];

/// [`decimal_field`] for the other fields: the bytes up to the next `,` (or the end) through the
/// wire crate's [`parse_decimal`], the reference.
fn decimal_scalar(b: &[u8], pos: &mut usize) -> Option<f64> {
    let field = b.get(*pos..)?;
    let end = memchr::memchr(b',', field).unwrap_or(field.len());
    let v = parse_decimal(std::str::from_utf8(&field[..end]).ok()?).ok()?;
    *pos += end + 1;
    Some(v)
}

/// The fast path for a whole valid line `t_ms,SOU,y1,p1,r1,y2,p2,r2`: one pass over the bytes, no
/// allocation, and the same acceptance and values as the general path (`t_ms` a non-negative strict
/// decimal without a sign, then [`fast_v1`]); `None` for anything else, which the general path then
/// names a reason for.
#[inline]
pub fn fast_line(line: &[u8]) -> Option<(f64, &[u8], [f64; 6])> {
    let mut pos = 0;
    if line.first() == Some(&b'-') {
        return None;
    }
    let t = decimal_field(line, &mut pos)?;
    if pos > line.len() {
        return None; // the line ended after t_ms
    }
    let sou_start = pos;
    while pos < line.len() && line[pos] != b',' {
        if !line[pos].is_ascii_alphanumeric() {
            return None;
        }
        pos += 1;
    }
    let sou = &line[sou_start..pos];
    if sou.is_empty() || sou.len() > mocap_wire::sample::MAX_SOU_ID || pos >= line.len() {
        return None;
    }
    pos += 1;
    let mut a = [0.0; 6];
    for (k, v) in a.iter_mut().enumerate() {
        if pos > line.len() {
            return None; // fewer than six numbers
        }
        let x = decimal_field(line, &mut pos)?;
        if !angle_in_range(k, x) {
            return None;
        }
        *v = x;
    }
    // The last number must end the line: `pos` is one past it exactly when no comma followed.
    if pos != line.len() + 1 {
        return None;
    }
    Some((t, sou, a))
}

/// Cleans a whole log held in memory. `origin` names it in reports and errors.
pub fn clean_bytes(data: &[u8], origin: &str, opts: &CleanOptions) -> Result<Cleaned, CleanError> {
    clean_bytes_with_progress(data, origin, opts, &mut |_| {})
}

/// [`clean_bytes`], calling `progress(bytes_done)` every few thousand lines.
pub fn clean_bytes_with_progress(
    data: &[u8],
    origin: &str,
    opts: &CleanOptions,
    progress: &mut dyn FnMut(usize),
) -> Result<Cleaned, CleanError> {
    let mut c = Cleaner::new(origin, opts)?;
    let mut pos = 0usize;
    while pos < data.len() {
        match memchr::memchr(b'\n', &data[pos..]) {
            Some(i) => {
                c.line(&data[pos..pos + i], true)?;
                pos += i + 1;
            }
            None => {
                c.line(&data[pos..], false)?;
                pos = data.len();
            }
        }
        if c.pos.lineno & 0xffff == 0 {
            progress(pos);
        }
    }
    progress(data.len());
    c.finish()
}

/// Bytes read at a time by [`clean_reader`]: small enough to stay in cache, large enough that
/// the system calls do not matter.
const READ_CHUNK: usize = 256 << 10;

/// Cleans a log read from `r` chunk by chunk (the file is never held in memory whole), calling
/// `progress(bytes_done)` every few thousand lines. A read error is [`CleanError::Io`]; a line
/// longer than a chunk is still one line.
pub fn clean_reader(
    r: &mut dyn std::io::Read,
    origin: &str,
    opts: &CleanOptions,
    progress: &mut dyn FnMut(usize),
) -> Result<Cleaned, CleanError> {
    let mut c = Cleaner::new(origin, opts)?;
    read_lines(r, origin, progress, |line, complete, _| c.line(line, complete))?;
    c.finish()
}

/// Reads `r` chunk by chunk and calls `f(line, complete, offset)` for every line, without its
/// `\n` (`complete` is false for a last line without one; `offset` is where the line starts);
/// `progress(bytes_done)` every 65536 lines and at the end. Returns the bytes read. A line longer
/// than a chunk is still one line (held whole). A read error is [`CleanError::Io`].
pub(crate) fn read_lines<E: From<CleanError>>(
    r: &mut dyn std::io::Read,
    origin: &str,
    progress: &mut dyn FnMut(usize),
    mut f: impl FnMut(&[u8], bool, usize) -> Result<(), E>,
) -> Result<usize, E> {
    let mut buf = vec![0u8; READ_CHUNK];
    // buf[start..end] is read but not yet cleaned; `done` counts the bytes before buf[0].
    let (mut start, mut end, mut done) = (0usize, 0usize, 0usize);
    let mut lines = 0usize;
    loop {
        while let Some(i) = memchr::memchr(b'\n', &buf[start..end]) {
            f(&buf[start..start + i], true, done + start)?;
            start += i + 1;
            lines += 1;
            if lines & 0xffff == 0 {
                progress(done + start);
            }
        }
        buf.copy_within(start..end, 0);
        done += start;
        end -= start;
        start = 0;
        if end == buf.len() {
            buf.resize(2 * buf.len(), 0);
        }
        let k = loop {
            match r.read(&mut buf[end..]) {
                Ok(k) => break k,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(source) => return Err(CleanError::Io { origin: origin.to_string(), source }.into()),
            }
        };
        if k == 0 {
            if end > 0 {
                f(&buf[..end], false, done)?;
            }
            progress(done + end);
            return Ok(done + end);
        }
        end += k;
    }
}

/// What one input line is, by the rules every reader of a log shares (the in-memory cleaner,
/// the bounded-memory passes of [`crate::bounded`]).
#[derive(Debug, Clone, Copy)]
pub(crate) enum Verdict<'a> {
    /// The header line (line 1 only).
    Header,
    Drop(DropReason),
    /// A valid v1 line: its `t_ms` (not re-based), SOU id and six angles. Whether it becomes a
    /// sample still depends on its SOU's previous sample ([`admit`]).
    Sample(f64, &'a [u8], [f64; 6]),
}

/// Where a reader is in a log: the rules that depend on a line's position (the header, the first
/// `--skip-lines` data lines, a last line without newline).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct LinePos {
    /// 1-based number of the line last classified.
    pub lineno: usize,
    /// Data lines (all but a header) so far.
    pub data_lines: usize,
}

impl LinePos {
    /// Classifies one input line without its `\n` (`complete` is false for a last line that has
    /// none); returns it without a trailing `\r`, and what it is.
    #[inline]
    pub(crate) fn classify<'a>(&mut self, raw: &'a [u8], complete: bool, skip_lines: usize) -> (&'a [u8], Verdict<'a>) {
        self.lineno += 1;
        let line = raw.strip_suffix(b"\r").unwrap_or(raw);
        if self.lineno == 1 && line == HEADER.as_bytes() {
            return (line, Verdict::Header);
        }
        self.data_lines += 1;
        if self.data_lines <= skip_lines {
            return (line, Verdict::Drop(DropReason::SkipLines));
        }
        if !complete {
            return (line, Verdict::Drop(DropReason::Line(RejectReason::Incomplete)));
        }
        (line, classify_content(line))
    }

    /// Counts a line too long to hold that is known not to be a sample nor the header (see
    /// [`MAX_SAMPLE_LINE`]).
    pub(crate) fn skip_long(&mut self) {
        self.lineno += 1;
        self.data_lines += 1;
    }
}

/// No line longer than this (its `\r` included) can be a sample: `t_ms` and six angles are at most
/// 16 bytes each, the SOU id at most 16, plus 7 commas.
pub(crate) const MAX_SAMPLE_LINE: usize = 16 + 1 + mocap_wire::sample::MAX_SOU_ID + 6 * 17 + 1;

/// A complete data line past `--skip-lines`: a sample candidate or the reason it is not one.
#[inline]
fn classify_content(line: &[u8]) -> Verdict<'_> {
    if let Some((t, sou, a)) = fast_line(line) {
        return Verdict::Sample(t, sou, a);
    }
    if line.is_empty() {
        return Verdict::Drop(DropReason::Line(RejectReason::Empty));
    }
    let Some(comma) = line.iter().position(|&b| b == b',') else {
        return Verdict::Drop(DropReason::Line(RejectReason::FieldCount));
    };
    let t = match std::str::from_utf8(&line[..comma]).ok().map(parse_decimal) {
        Some(Ok(t)) if t >= 0.0 && !line[..comma].starts_with(b"-") => t,
        _ => return Verdict::Drop(DropReason::BadTime),
    };
    let rest = &line[comma + 1..];
    match fast_v1(rest) {
        Some((sou, a)) => Verdict::Sample(t, sou.as_bytes(), a),
        // Not a plain valid v1 line: the wire crate decides, and names the reason.
        None => match parse_line(rest) {
            Ok(Some(p)) if p.format == LineFormat::V1 => {
                // Unreachable while `fast_v1` accepts every valid v1 line; kept as the reference.
                let mut a = [0.0; 6];
                for (k, n) in p.nodes.iter().enumerate() {
                    if let Some(Orientation::SouEuler { yaw, pitch, roll }) = n {
                        a[3 * k..3 * k + 3].copy_from_slice(&[*yaw, *pitch, *roll]);
                    }
                }
                // parse_line's id is the text before the first comma.
                let k = rest.iter().position(|&b| b == b',').unwrap_or(rest.len());
                Verdict::Sample(t, &rest[..k], a)
            }
            Ok(Some(_)) => Verdict::Drop(DropReason::NotV1),
            Ok(None) => Verdict::Drop(DropReason::Diagnostic),
            Err(r) => Verdict::Drop(DropReason::Line(r)),
        },
    }
}

/// Whether a valid line at `t` becomes a sample of its SOU, whose previous sample is at `prev`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Admit {
    Yes,
    Drop(DropReason),
    /// Older than the previous sample, without `drop_backwards`: an error.
    Backwards,
}

#[inline]
pub(crate) fn admit(prev: Option<f64>, t: f64, drop_backwards: bool) -> Admit {
    match prev {
        Some(p) if t == p => Admit::Drop(DropReason::Duplicate),
        Some(p) if t < p => {
            if drop_backwards {
                Admit::Drop(DropReason::TimeBackwards)
            } else {
                Admit::Backwards
            }
        }
        _ => Admit::Yes,
    }
}

/// Cleaning state over a sequence of lines.
struct Cleaner<'a> {
    origin: &'a str,
    opts: &'a CleanOptions,
    sous: Vec<SouSeries>,
    dropped: Vec<Dropped>,
    pos: LinePos,
    /// The SOU most recently seen: lines of one unit often come in runs, and there are few units.
    last_sou: usize,
}

impl<'a> Cleaner<'a> {
    fn new(origin: &'a str, opts: &'a CleanOptions) -> Result<Self, CleanError> {
        if !opts.skip_seconds.is_finite() || opts.skip_seconds < 0.0 {
            return Err(CleanError::BadSkip(opts.skip_seconds));
        }
        Ok(Cleaner { origin, opts, sous: Vec::new(), dropped: Vec::new(), pos: LinePos::default(), last_sou: usize::MAX })
    }

    /// One input line without its `\n`; `complete` is false for a last line that has none.
    #[inline]
    fn line(&mut self, raw: &[u8], complete: bool) -> Result<(), CleanError> {
        let (line, verdict) = self.pos.classify(raw, complete, self.opts.skip_lines);
        let lineno = self.pos.lineno;
        let (t, sou, a) = match verdict {
            Verdict::Header => return Ok(()),
            Verdict::Drop(reason) => {
                self.dropped.push(Dropped { line: lineno, reason, text: excerpt(line) });
                return Ok(());
            }
            Verdict::Sample(t, sou, a) => (t, sou, a),
        };
        let sous = &mut self.sous;
        let si = if self.last_sou < sous.len() && same(sous[self.last_sou].id.as_bytes(), sou) {
            self.last_sou
        } else {
            // ASCII alphanumerics: always UTF-8.
            sou_index(sous, std::str::from_utf8(sou).unwrap_or_default())
        };
        self.last_sou = si;
        let s = &mut sous[si];
        match admit(s.t_ms.last().copied(), t, self.opts.drop_backwards) {
            Admit::Yes => {}
            Admit::Drop(reason) => {
                self.dropped.push(Dropped { line: lineno, reason, text: excerpt(line) });
                return Ok(());
            }
            Admit::Backwards => {
                return Err(CleanError::Backwards {
                    origin: self.origin.to_string(),
                    line: lineno,
                    sou: s.id.clone(),
                    t,
                    prev: *s.t_ms.last().unwrap_or(&0.0),
                    prev_line: *s.line.last().unwrap_or(&0),
                });
            }
        }
        s.t_ms.push(t);
        s.angles.push(a);
        s.line.push(lineno.min(u32::MAX as usize) as u32);
        Ok(())
    }

    /// Fixed-length cleaning by time, the re-basing, the natural SOU order.
    fn finish(self) -> Result<Cleaned, CleanError> {
        let Cleaner { origin, opts, mut sous, mut dropped, pos, .. } = self;
        let lineno = pos.lineno;
        let first = sous.iter().filter_map(|s| s.t_ms.first().copied()).fold(f64::INFINITY, f64::min);
        if opts.skip_seconds > 0.0 && first.is_finite() {
            let cut = first + opts.skip_seconds * 1000.0;
            for s in &mut sous {
                let n = s.t_ms.iter().take_while(|&&t| t < cut).count();
                for k in 0..n {
                    dropped.push(Dropped {
                        line: s.line[k] as usize,
                        reason: DropReason::SkipSeconds,
                        text: format!("(t_ms {})", s.t_ms[k]),
                    });
                }
                s.t_ms.drain(..n);
                s.angles.drain(..n);
                s.line.drain(..n);
            }
            sous.retain(|s| !s.t_ms.is_empty());
            dropped.sort_by_key(|d| d.line);
        }
        let t0 = sous.iter().filter_map(|s| s.t_ms.first().copied()).fold(f64::INFINITY, f64::min);
        if !t0.is_finite() {
            let mut counts: Vec<(String, usize)> = Vec::new();
            for d in &dropped {
                let r = d.reason.to_string();
                match counts.iter_mut().find(|(k, _)| *k == r) {
                    Some((_, n)) => *n += 1,
                    None => counts.push((r, 1)),
                }
            }
            return Err(empty_error(origin, lineno, dropped.len(), &counts, dropped.first()));
        }
        for s in &mut sous {
            s.t_ms.iter_mut().for_each(|t| *t -= t0);
        }
        sous.sort_by(|a, b| natural_cmp(&a.id, &b.id));
        Ok(Cleaned { origin: origin.to_string(), sous, dropped, lines_read: lineno, t0_ms: t0 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The general path's verdict on a line: `t_ms` through `parse_decimal`, the rest through
    /// [`fast_v1`] (itself checked against the wire crate's `parse_line` in the test suite).
    fn general(line: &[u8]) -> Option<(f64, String, [f64; 6])> {
        let comma = line.iter().position(|&b| b == b',')?;
        let t = match std::str::from_utf8(&line[..comma]).ok().map(parse_decimal) {
            Some(Ok(t)) if t >= 0.0 && !line[..comma].starts_with(b"-") => t,
            _ => return None,
        };
        fast_v1(&line[comma + 1..]).map(|(s, a)| (t, s.to_string(), a))
    }

    fn fast(line: &[u8]) -> Option<(f64, String, [f64; 6])> {
        fast_line(line).map(|(t, s, a)| (t, String::from_utf8(s.to_vec()).unwrap(), a))
    }

    fn same_verdict(line: &[u8]) {
        let (f, g) = (fast(line), general(line));
        // Bit for bit, signs of zeros included.
        let bits = |v: &Option<(f64, String, [f64; 6])>| v.as_ref().map(|(t, s, a)| (t.to_bits(), s.clone(), a.map(f64::to_bits)));
        assert_eq!(bits(&f), bits(&g), "{:?}", String::from_utf8_lossy(line));
    }

    #[test]
    fn fast_line_agrees_with_the_general_path() {
        for l in [
            "12.5,N0,180.0,0.0,0.0,359.99,-89.9,179.9",
            "0,N10,0,0,0,0,0,0",
            "0,N10,0,0,0,0,0,0,",
            "0,N10,0,0,0,0,0",
            "0,N10,0,0,0,0,0,",
            "-0,N1,0,0,0,0,0,0",
            "1,,0,0,0,0,0,0",
            "1,N1",
            "1,N1,",
            "1",
            "",
            ",",
            "1.,N1,0,0,0,0,0,0",
            ".5,N1,0,0,0,0,0,0",
            "1,N1,-0,-0.0,-0,0,-0,0",
            "1,N1,360.0000000001,0,0,0,0,0",
            "1,N1,1.2.3,0,0,0,0,0",
            "1,N1,-,0,0,0,0,0",
            "1,N-1,0,0,0,0,0,0",
            "1,N\u{e9},0,0,0,0,0,0",
            "12345678901234567,N1,0,0,0,0,0,0",
            "1234567890123456,N1,0,0,0,0,0,0",
            "1,N1,0.00000000000001,0,0,0,0,0",
            "1,N1,0.000000000000001,0,0,0,0,0",
            "1,ABCDEFGHIJKLMNOPQ,0,0,0,0,0,0",
            "1,ABCDEFGHIJKLMNOP,0,0,0,0,0,0",
            "1,N1,0,0,0,0,0,0 ",
            "1, N1,0,0,0,0,0,0",
        ] {
            same_verdict(l.as_bytes());
        }
        // Random lines from the characters that matter, most of them nearly valid.
        let mut rng = crate::synth::Rng::new(21);
        let alphabet = b"0123456789.-,N ";
        let mut accepted = 0;
        for _ in 0..300_000 {
            let mut line = b"1234.5,N3,180.25,-45.5,90.125,0.0,12.0,-179.875".to_vec();
            for _ in 0..(rng.next_u64() % 4) {
                let i = (rng.next_u64() as usize) % (line.len() + 1);
                let c = alphabet[(rng.next_u64() as usize) % alphabet.len()];
                match rng.next_u64() % 3 {
                    0 if i < line.len() => line[i] = c,
                    1 if i < line.len() => {
                        line.remove(i);
                    }
                    _ => line.insert(i, c),
                }
            }
            accepted += fast(&line).is_some() as usize;
            same_verdict(&line);
        }
        assert!(accepted > 10_000, "the fuzz should also exercise accepted lines ({accepted})");
    }

    #[test]
    fn the_word_at_a_time_number_path_agrees_with_parse_decimal() {
        let mut rng = crate::synth::Rng::new(8);
        let alphabet = b"0123456789012345678901234567890123456789..--,,x";
        let mut taken = 0;
        for _ in 0..400_000 {
            let len = (rng.next_u64() % 14) as usize;
            let mut f: Vec<u8> = (0..len).map(|_| alphabet[(rng.next_u64() as usize) % alphabet.len()]).collect();
            // Half of them end the line (the word path then reads the end as a comma).
            if rng.next_u64().is_multiple_of(2) {
                f.extend_from_slice(b",12345678,");
            }
            let mut p = 0;
            let scalar = decimal_scalar(&f, &mut p).map(|v| (v.to_bits(), p));
            if let Some((v, next)) = decimal_swar(&f, 0) {
                taken += 1;
                assert_eq!(Some((v.to_bits(), next)), scalar, "{:?}", String::from_utf8_lossy(&f));
            }
        }
        for f in ["1,xxxxxxxx", "12.5,xxxxxx", "-0.25,xxxxx", "123456.7,xxxxx", "1.234567,xxxx", "9999999,xxxx", "-.5,xxxxxxxx"] {
            let mut p = 0;
            let scalar = decimal_scalar(f.as_bytes(), &mut p).map(|v| (v.to_bits(), p));
            let swar = decimal_swar(f.as_bytes(), 0).map(|(v, n)| (v.to_bits(), n));
            assert!(swar.is_none() || swar == scalar, "{f}: {swar:?} vs {scalar:?}");
        }
        assert_eq!(decimal_swar(b"-12.75,000", 0), Some((-12.75, 7)));
        assert_eq!(decimal_swar(b"12349,0000", 0), Some((12349.0, 6)));
        assert_eq!(decimal_swar(b"9.05", 0), Some((9.05, 5)));
        assert_eq!(decimal_swar(b"-7", 0), Some((-7.0, 3)));
        assert_eq!(decimal_swar(b"1.", 0), None);
        assert!(taken > 20_000, "the fuzz should reach the word path often ({taken})");
    }

    #[test]
    fn the_reader_and_the_in_memory_cleaner_agree_across_chunk_boundaries() {
        // Lines longer than a chunk, a torn last line, CRLF, a header, garbage: the same result.
        let mut text = String::from("t_ms,SOU,yaw1,pitch1,roll1,yaw2,pitch2,roll2\r\n");
        let mut t = 0.0;
        while text.len() < 3 * READ_CHUNK {
            t += 38.5;
            text.push_str(&format!("{t},N1,10.5,1,2,3,4,5\n"));
            if text.len() % 7 == 0 {
                text.push_str("garbage\n");
            }
        }
        text.push_str(&"x".repeat(READ_CHUNK + 10));
        text.push('\n');
        text.push_str(&format!("{},N1,1,2,3,4,5,6\r\n", t + 40.0));
        text.push_str("99999,N1,1,2,3"); // torn
        let a = clean_bytes(text.as_bytes(), "f", &CleanOptions::default()).unwrap();
        // A reader that hands out odd-sized pieces.
        struct Odd<'a>(&'a [u8], usize);
        impl std::io::Read for Odd<'_> {
            fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
                self.1 += 1;
                let n = buf.len().min(self.0.len()).min(1 + (self.1 * 7919) % 100_000);
                buf[..n].copy_from_slice(&self.0[..n]);
                self.0 = &self.0[n..];
                Ok(n)
            }
        }
        let b = clean_reader(&mut Odd(text.as_bytes(), 0), "f", &CleanOptions::default(), &mut |_| {}).unwrap();
        assert_eq!(a.lines_read, b.lines_read);
        assert_eq!(a.dropped, b.dropped);
        assert_eq!(a.sous.len(), b.sous.len());
        for (x, y) in a.sous.iter().zip(&b.sous) {
            assert_eq!((&x.id, &x.t_ms, &x.angles, &x.line), (&y.id, &y.t_ms, &y.angles, &y.line));
        }
        assert!(a.dropped.iter().any(|d| d.reason == DropReason::Line(RejectReason::Incomplete)));
        assert!(a.samples() > 10_000);
    }

    #[test]
    fn a_read_error_names_the_origin() {
        struct Broken;
        impl std::io::Read for Broken {
            fn read(&mut self, _: &mut [u8]) -> std::io::Result<usize> {
                Err(std::io::Error::other("device gone"))
            }
        }
        let e = clean_reader(&mut Broken, "session/raw.csv", &CleanOptions::default(), &mut |_| {}).unwrap_err();
        assert!(e.to_string().contains("session/raw.csv") && e.to_string().contains("device gone"), "{e}");
    }
}
