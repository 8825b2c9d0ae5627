//! Where a parsed line becomes a [`SouSample`]: the bridge's shared state.
//!
//! The hub assigns each SOU's sequence numbers (contiguous over accepted lines, continuing across
//! unplug/replug within one bridge run), unwraps device clocks, keeps each SOU's recent samples for
//! the history queryable, and holds the per-port and per-SOU counters the status queryable reports.
//! One mutex guards it; every operation under it is O(1) amortised.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use mocap_wire::{ParsedLine, RejectReason, SeqRange, SouSample, WIRE_VERSION};
use serde_json::json;

use crate::clock::{DeviceClock, UtcClock};

/// Rate window for lines/s figures.
const RATE_WINDOW: Duration = Duration::from_secs(5);

/// What a port is doing, for the status report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PortState {
    Opening,
    Open,
    /// Open for a while but no valid SOU line yet.
    NoValidData,
    Closed,
    /// A glob match whose device node disappeared.
    Gone,
}

impl PortState {
    fn name(self) -> &'static str {
        match self {
            PortState::Opening => "opening",
            PortState::Open => "open",
            PortState::NoValidData => "no_valid_data",
            PortState::Closed => "closed",
            PortState::Gone => "gone",
        }
    }
}

#[derive(Debug)]
pub struct PortStats {
    pub state: PortState,
    pub sou: Option<String>,
    pub opens: u64,
    pub accepted: u64,
    pub diagnostics: u64,
    pub rejected: [u64; RejectReason::ALL.len()],
    pub last_line_us: Option<u64>,
    pub last_error: Option<String>,
    pub last_diagnostic: Option<String>,
}

impl PortStats {
    fn new() -> Self {
        PortStats {
            state: PortState::Opening,
            sou: None,
            opens: 0,
            accepted: 0,
            diagnostics: 0,
            rejected: [0; RejectReason::ALL.len()],
            last_line_us: None,
            last_error: None,
            last_diagnostic: None,
        }
    }
}

struct SouState {
    next_seq: u64,
    /// The port currently delivering this SOU.
    owner: Option<String>,
    device_clock: DeviceClock,
    last_device_seq: Option<u32>,
    device_seq_gaps: u64,
    history: VecDeque<SouSample>,
    arrivals: VecDeque<Instant>,
    last_t_us: u64,
}

struct Inner {
    sous: BTreeMap<String, SouState>,
    ports: BTreeMap<String, PortStats>,
    published: u64,
    publish_overflow: u64,
    log_errors: u64,
}

/// The bridge's shared state.
pub struct Hub {
    pub rig: String,
    pub clock: UtcClock,
    started: Instant,
    history_for: Duration,
    history_max: usize,
    inner: Mutex<Inner>,
}

impl Hub {
    /// `history_for`: how long samples stay available to the history queryable; `history_max` caps
    /// the count per SOU whatever the rate.
    pub fn new(rig: String, clock: UtcClock, history_for: Duration, history_max: usize) -> Self {
        Hub {
            rig,
            clock,
            started: Instant::now(),
            history_for,
            history_max: history_max.max(1),
            inner: Mutex::new(Inner {
                sous: BTreeMap::new(),
                ports: BTreeMap::new(),
                published: 0,
                publish_overflow: 0,
                log_errors: 0,
            }),
        }
    }

    /// The bridge run id carried by every sample.
    pub fn epoch(&self) -> u64 {
        self.clock.anchor_us()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // A panic while holding the lock cannot leave the counters inconsistent enough to matter.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn port_opening(&self, port: &str) {
        let mut g = self.lock();
        let p = g.ports.entry(port.to_string()).or_insert_with(PortStats::new);
        p.state = PortState::Opening;
    }

    pub fn port_opened(&self, port: &str) {
        let mut g = self.lock();
        let p = g.ports.entry(port.to_string()).or_insert_with(PortStats::new);
        p.state = PortState::Open;
        p.opens += 1;
        p.last_error = None;
    }

    pub fn port_no_valid_data(&self, port: &str) {
        if let Some(p) = self.lock().ports.get_mut(port) {
            p.state = PortState::NoValidData;
        }
    }

    /// The port closed (or failed to open, with `error`); it releases its SOU.
    pub fn port_closed(&self, port: &str, error: Option<String>) {
        let mut g = self.lock();
        let p = g.ports.entry(port.to_string()).or_insert_with(PortStats::new);
        p.state = PortState::Closed;
        if error.is_some() {
            p.last_error = error;
        }
        if let Some(sou) = p.sou.clone() {
            if let Some(s) = g.sous.get_mut(&sou) {
                if s.owner.as_deref() == Some(port) {
                    s.owner = None;
                    s.device_clock = DeviceClock::default();
                    s.last_device_seq = None;
                }
            }
        }
    }

    /// A glob match whose device node vanished; its counters stay in the report.
    pub fn port_gone(&self, port: &str) {
        self.port_closed(port, None);
        if let Some(p) = self.lock().ports.get_mut(port) {
            p.state = PortState::Gone;
        }
    }

    pub fn rejected(&self, port: &str, reason: RejectReason) {
        if let Some(p) = self.lock().ports.get_mut(port) {
            p.rejected[reason.index()] += 1;
        }
    }

    pub fn diagnostic(&self, port: &str, text: &str) {
        if let Some(p) = self.lock().ports.get_mut(port) {
            p.diagnostics += 1;
            p.last_diagnostic = Some(text.chars().take(200).collect());
        }
    }

    pub fn publish_overflow(&self) {
        self.lock().publish_overflow += 1;
    }

    pub fn published(&self, n: u64) {
        self.lock().published += n;
    }

    pub fn log_error(&self) {
        self.lock().log_errors += 1;
    }

    /// Accepts a parsed line from `port` that arrived at `t_us`: numbers it and keeps it.
    /// Refuses it (and counts it) if another port is delivering the same SOU.
    pub fn accept(&self, port: &str, line: ParsedLine, t_us: u64, now: Instant) -> Result<SouSample, RejectReason> {
        let epoch = self.epoch();
        let mut g = self.lock();
        let inner = &mut *g;
        let s = inner.sous.entry(line.sou.clone()).or_insert_with(|| SouState {
            next_seq: 0,
            owner: None,
            device_clock: DeviceClock::default(),
            last_device_seq: None,
            device_seq_gaps: 0,
            history: VecDeque::new(),
            arrivals: VecDeque::new(),
            last_t_us: 0,
        });
        match &s.owner {
            Some(o) if o != port => {
                if let Some(p) = inner.ports.get_mut(port) {
                    p.rejected[RejectReason::DuplicateSou.index()] += 1;
                }
                return Err(RejectReason::DuplicateSou);
            }
            Some(_) => {}
            None => s.owner = Some(port.to_string()),
        }
        let device = line.device.map(|mut d| {
            if let Some(prev) = s.last_device_seq {
                let expected = prev.wrapping_add(1);
                if d.seq != expected {
                    s.device_seq_gaps += 1;
                }
            }
            s.last_device_seq = Some(d.seq);
            d.t_us = s.device_clock.unwrap(d.t_us as u32);
            d
        });
        // Arrival times are monotonic per SOU by construction of the clock; keep them strictly so
        // even when two lines arrive in one read.
        let t_us = t_us.max(s.last_t_us);
        s.last_t_us = t_us;
        let sample = SouSample {
            format: WIRE_VERSION,
            sou: line.sou,
            epoch,
            seq: s.next_seq,
            t_us,
            device,
            nodes: line.nodes,
        };
        s.next_seq += 1;
        s.history.push_back(sample.clone());
        let horizon = t_us.saturating_sub(self.history_for.as_micros() as u64);
        while s.history.len() > self.history_max || s.history.front().is_some_and(|f| f.t_us < horizon) {
            s.history.pop_front();
        }
        s.arrivals.push_back(now);
        while s.arrivals.front().is_some_and(|&a| now.duration_since(a) > RATE_WINDOW) {
            s.arrivals.pop_front();
        }
        if let Some(p) = inner.ports.get_mut(port) {
            p.accepted += 1;
            p.last_line_us = Some(t_us);
            p.sou = Some(sample.sou.clone());
            p.state = PortState::Open;
        }
        Ok(sample)
    }

    /// The samples still held for `sou` within `range` (empty if the epoch is not ours).
    pub fn history(&self, sou: &str, range: SeqRange) -> Vec<SouSample> {
        if range.epoch != self.epoch() {
            return Vec::new();
        }
        let g = self.lock();
        let Some(s) = g.sous.get(sou) else { return Vec::new() };
        let Some(first) = s.history.front().map(|f| f.seq) else { return Vec::new() };
        let start = range.from.saturating_sub(first) as usize;
        s.history.iter().skip(start).take_while(|x| x.seq <= range.to).filter(|x| x.seq >= range.from).cloned().collect()
    }

    /// The oldest and newest sequence numbers held for `sou`.
    pub fn history_span(&self, sou: &str) -> Option<(u64, u64)> {
        let g = self.lock();
        let s = g.sous.get(sou)?;
        Some((s.history.front()?.seq, s.history.back()?.seq))
    }

    /// The status report (JSON; layout in docs/wire.md).
    pub fn status(&self, extra: serde_json::Value) -> serde_json::Value {
        let now = Instant::now();
        let g = self.lock();
        let ports: Vec<_> = g
            .ports
            .iter()
            .map(|(path, p)| {
                let rejected: serde_json::Map<String, serde_json::Value> = RejectReason::ALL
                    .iter()
                    .filter(|r| p.rejected[r.index()] > 0)
                    .map(|r| (r.name().to_string(), json!(p.rejected[r.index()])))
                    .collect();
                json!({
                    "path": path,
                    "state": p.state.name(),
                    "sou": p.sou,
                    "opens": p.opens,
                    "accepted": p.accepted,
                    "diagnostics": p.diagnostics,
                    "rejected": rejected,
                    "rejected_total": p.rejected.iter().sum::<u64>(),
                    "last_line_us": p.last_line_us,
                    "last_error": p.last_error,
                    "last_diagnostic": p.last_diagnostic,
                })
            })
            .collect();
        let sous: Vec<_> = g
            .sous
            .iter()
            .map(|(id, s)| {
                let recent = s.arrivals.iter().filter(|&&a| now.duration_since(a) <= RATE_WINDOW).count();
                json!({
                    "sou": id,
                    "port": s.owner,
                    "next_seq": s.next_seq,
                    "lines_per_s": recent as f64 / RATE_WINDOW.as_secs_f64(),
                    "last_line_us": s.last_t_us,
                    "device_seq_gaps": s.device_seq_gaps,
                    "history": s.history.front().map(|f| json!([f.seq, s.history.back().map(|b| b.seq)])),
                })
            })
            .collect();
        json!({
            "rig": self.rig,
            "epoch": self.epoch(),
            "uptime_s": now.duration_since(self.started).as_secs_f64(),
            "now_us": self.clock.now_us(),
            "versions": {
                "sou_bridge": env!("CARGO_PKG_VERSION"),
                "wire_format": WIRE_VERSION,
                "zenoh": crate::ZENOH_VERSION,
            },
            "ports": ports,
            "sous": sous,
            "published": g.published,
            "publish_overflow": g.publish_overflow,
            "log_errors": g.log_errors,
            "extra": extra,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocap_wire::line::parse_line;

    fn line(s: &str) -> ParsedLine {
        parse_line(s.as_bytes()).unwrap().unwrap()
    }

    fn hub() -> Hub {
        Hub::new("t".into(), UtcClock::new(), Duration::from_secs(10), 100)
    }

    #[test]
    fn sequence_continues_across_reopen_and_refuses_duplicates() {
        let h = hub();
        let now = Instant::now();
        h.port_opened("a");
        h.port_opened("b");
        assert_eq!(h.accept("a", line("N1,1,2,3,4,5,6"), 10, now).unwrap().seq, 0);
        assert_eq!(h.accept("b", line("N1,1,2,3,4,5,6"), 11, now), Err(RejectReason::DuplicateSou));
        h.port_closed("a", None);
        // Same SOU comes back on another port: numbering continues.
        assert_eq!(h.accept("b", line("N1,1,2,3,4,5,6"), 12, now).unwrap().seq, 1);
        assert_eq!(h.accept("b", line("N2,1,2,3,4,5,6"), 12, now).unwrap().seq, 0);
    }

    #[test]
    fn history_is_bounded_and_served_by_range() {
        let h = hub();
        h.port_opened("a");
        let now = Instant::now();
        for i in 0..250u64 {
            h.accept("a", line("N1,1,2,3,4,5,6"), 1_000 + i, now).unwrap();
        }
        assert_eq!(h.history_span("N1"), Some((150, 249)));
        let e = h.epoch();
        let got: Vec<u64> = h.history("N1", SeqRange { epoch: e, from: 140, to: 155 }).iter().map(|s| s.seq).collect();
        assert_eq!(got, (150..=155).collect::<Vec<_>>());
        assert!(h.history("N1", SeqRange { epoch: e + 1, from: 0, to: 300 }).is_empty());
    }

    #[test]
    fn history_expires_by_time() {
        let h = hub();
        h.port_opened("a");
        let now = Instant::now();
        h.accept("a", line("N1,1,2,3,4,5,6"), 1_000_000, now).unwrap();
        h.accept("a", line("N1,1,2,3,4,5,6"), 20_000_000, now).unwrap();
        assert_eq!(h.history_span("N1"), Some((1, 1)));
    }
}
