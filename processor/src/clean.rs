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
            s.push_str(&format!("{}:{}: {}: {}\n", self.origin, d.line, d.reason, d.text));
        }
        s.push_str(&format!(
            "{}: {} lines read, {} clean samples, {} dropped\n",
            self.origin,
            self.lines_read,
            self.samples(),
            self.dropped.len()
        ));
        s
    }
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
    let data = std::fs::read(&path).map_err(|source| CleanError::Io { origin: origin.clone(), source })?;
    clean_bytes(&data, &origin, opts)
}

fn excerpt(line: &[u8]) -> String {
    let cut = &line[..line.len().min(80)];
    let mut s: String = cut.iter().map(|&b| if (0x20..0x7f).contains(&b) { b as char } else { '?' }).collect();
    if line.len() > 80 {
        s.push('…');
    }
    s
}

/// String equality for short ids without a `memcmp` call (this runs once per line).
#[inline]
fn same(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).all(|(x, y)| x == y)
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
        let ok = match k % 3 {
            0 => (0.0..=360.0).contains(&x),
            1 => (-90.0..=90.0).contains(&x),
            _ => (-180.0..=180.0).contains(&x),
        };
        if !ok {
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
    if !opts.skip_seconds.is_finite() || opts.skip_seconds < 0.0 {
        return Err(CleanError::BadSkip(opts.skip_seconds));
    }
    let mut sous: Vec<SouSeries> = Vec::new();
    let mut dropped = Vec::new();
    let mut pos = 0usize;
    let mut lineno = 0usize;
    let mut data_lines = 0usize;
    // The SOU most recently seen: lines of one unit often come in runs, and there are few units.
    let mut last_sou = usize::MAX;
    while pos < data.len() {
        let (raw, complete) = match memchr::memchr(b'\n', &data[pos..]) {
            Some(i) => {
                let l = &data[pos..pos + i];
                pos += i + 1;
                (l, true)
            }
            None => {
                let l = &data[pos..];
                pos = data.len();
                (l, false)
            }
        };
        lineno += 1;
        if lineno & 0xffff == 0 {
            progress(pos);
        }
        let line = raw.strip_suffix(b"\r").unwrap_or(raw);
        let mut drop = |reason| dropped.push(Dropped { line: lineno, reason, text: excerpt(line) });
        if lineno == 1 && line == HEADER.as_bytes() {
            continue;
        }
        data_lines += 1;
        if data_lines <= opts.skip_lines {
            drop(DropReason::SkipLines);
            continue;
        }
        if !complete {
            drop(DropReason::Line(RejectReason::Incomplete));
            continue;
        }
        if line.is_empty() {
            drop(DropReason::Line(RejectReason::Empty));
            continue;
        }
        let Some(comma) = line.iter().position(|&b| b == b',') else {
            drop(DropReason::Line(RejectReason::FieldCount));
            continue;
        };
        let t = match std::str::from_utf8(&line[..comma]).ok().map(parse_decimal) {
            Some(Ok(t)) if t >= 0.0 && !line[..comma].starts_with(b"-") => t,
            _ => {
                drop(DropReason::BadTime);
                continue;
            }
        };
        let rest = &line[comma + 1..];
        let (si, a) = match fast_v1(rest) {
            Some((sou, a)) => {
                let si = if last_sou < sous.len() && same(&sous[last_sou].id, sou) {
                    last_sou
                } else {
                    sou_index(&mut sous, sou)
                };
                (si, a)
            }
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
                    (sou_index(&mut sous, &p.sou), a)
                }
                Ok(Some(_)) => {
                    drop(DropReason::NotV1);
                    continue;
                }
                Ok(None) => {
                    drop(DropReason::Diagnostic);
                    continue;
                }
                Err(r) => {
                    drop(DropReason::Line(r));
                    continue;
                }
            },
        };
        last_sou = si;
        let s = &mut sous[si];
        if let Some(&prev) = s.t_ms.last() {
            if t == prev {
                drop(DropReason::Duplicate);
                continue;
            }
            if t < prev {
                if opts.drop_backwards {
                    drop(DropReason::TimeBackwards);
                    continue;
                }
                return Err(CleanError::Backwards {
                    origin: origin.to_string(),
                    line: lineno,
                    sou: s.id.clone(),
                    t,
                    prev,
                    prev_line: *s.line.last().unwrap_or(&0),
                });
            }
        }
        s.t_ms.push(t);
        s.angles.push(a);
        s.line.push(lineno.min(u32::MAX as usize) as u32);
    }
    progress(data.len());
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
        let reasons = if counts.is_empty() {
            "the input is empty".to_string()
        } else {
            let first = &dropped[0];
            let list: Vec<String> = counts.iter().map(|(r, n)| format!("{n} {r}")).collect();
            format!("{}; the first, line {}: {:?}", list.join(", "), first.line, first.text)
        };
        return Err(CleanError::Empty { origin: origin.to_string(), lines: lineno, dropped: dropped.len(), reasons });
    }
    for s in &mut sous {
        s.t_ms.iter_mut().for_each(|t| *t -= t0);
    }
    sous.sort_by(|a, b| natural_cmp(&a.id, &b.id));
    Ok(Cleaned { origin: origin.to_string(), sous, dropped, lines_read: lineno, t0_ms: t0 })
}
