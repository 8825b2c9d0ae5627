//! Where a parsed line becomes a [`SouSample`]: the bridge's shared state.
//!
//! The hub assigns each SOU's sequence numbers (contiguous over accepted lines, continuing across
//! unplug/replug within one bridge run), unwraps device clocks, keeps each SOU's recent samples for
//! the history queryable, and holds the per-port and per-SOU counters the status queryable reports.
//! One mutex guards it; every operation under it is O(1) amortised.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use mocap_wire::{DeviceStamp, ParsedLine, RawSample, RejectReason, SeqRange, SouSample, V3Frame, WIRE_VERSION};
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

/// Which of an SOU's streams: its samples on `sou/<SOU>` (every unit) or its raw frames on
/// `raw/<SOU>` (raw-mode units).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum StreamKind {
    Sou,
    Raw,
}

impl StreamKind {
    pub fn name(self) -> &'static str {
        match self {
            StreamKind::Sou => "sou",
            StreamKind::Raw => "raw",
        }
    }
}

/// Most samples one history query is answered with; a longer range is served in pages (the final
/// reply says where to continue).
pub const HISTORY_PAGE: usize = 1000;

/// One stream's recent samples, kept exactly as published (the encoded payload), oldest first.
#[derive(Default)]
struct History {
    items: VecDeque<(u64, u64, Box<[u8]>)>,
}

impl History {
    /// Appends a sample and drops what is older than `horizon_us` or beyond `max` samples.
    fn push(&mut self, seq: u64, t_us: u64, payload: &[u8], horizon_us: u64, max: usize) {
        self.items.push_back((seq, t_us, payload.into()));
        while self.items.len() > max || self.items.front().is_some_and(|f| f.1 < horizon_us) {
            self.items.pop_front();
        }
    }

    fn span(&self) -> Option<(u64, u64)> {
        Some((self.items.front()?.0, self.items.back()?.0))
    }

    /// Up to `limit` payloads with `from ≤ seq ≤ to`, ascending, and the range they cover.
    fn range(&self, from: u64, to: u64, limit: usize) -> (Vec<Vec<u8>>, Option<(u64, u64)>, bool) {
        let Some((first, _)) = self.span() else { return (Vec::new(), None, false) };
        // Sequence numbers are contiguous within a stream, so the index is the offset from the first.
        let start = from.saturating_sub(first) as usize;
        let mut out = Vec::new();
        let mut served: Option<(u64, u64)> = None;
        let mut truncated = false;
        for (seq, _, p) in self.items.iter().skip(start) {
            if *seq > to {
                break;
            }
            if *seq < from {
                continue;
            }
            if out.len() == limit {
                truncated = true;
                break;
            }
            out.push(p.to_vec());
            served = Some((served.map_or(*seq, |s| s.0), *seq));
        }
        (out, served, truncated)
    }
}

/// What the history queryable answers for a valid request.
#[derive(Debug, Clone, PartialEq)]
pub struct HistoryAnswer {
    /// The encoded samples, ascending by seq.
    pub payloads: Vec<Vec<u8>>,
    /// First and last seq served.
    pub served: Option<(u64, u64)>,
    /// First and last seq the bridge holds for this stream now.
    pub held: Option<(u64, u64)>,
    /// More samples of the range are held than one page carries.
    pub truncated: bool,
}

struct SouState {
    next_seq: u64,
    /// The port currently delivering this SOU.
    owner: Option<String>,
    device_clock: DeviceClock,
    last_device_seq: Option<u32>,
    device_seq_gaps: u64,
    history: History,
    raw_history: History,
    arrivals: VecDeque<Instant>,
    last_t_us: u64,
    /// A raw-mode unit: its fusion state for the status report (set by its port task).
    raw: Option<serde_json::Value>,
}

impl SouState {
    fn new() -> Self {
        SouState {
            next_seq: 0,
            owner: None,
            device_clock: DeviceClock::default(),
            last_device_seq: None,
            device_seq_gaps: 0,
            history: History::default(),
            raw_history: History::default(),
            arrivals: VecDeque::new(),
            last_t_us: 0,
            raw: None,
        }
    }
}

struct Inner {
    sous: BTreeMap<String, SouState>,
    ports: BTreeMap<String, PortStats>,
    published: u64,
    publish_overflow: u64,
    log_errors: u64,
    /// Control commands received (answered), and how many were refused.
    commands: u64,
    commands_refused: u64,
    /// Zenoh transports (one per connected node) and links opened and closed since the start.
    transports: [u64; 2],
    links: [u64; 2],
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
                commands: 0,
                commands_refused: 0,
                transports: [0; 2],
                links: [0; 2],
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

    /// A control command was answered (`ok`) or refused.
    pub fn command(&self, ok: bool) {
        let mut g = self.lock();
        g.commands += 1;
        if !ok {
            g.commands_refused += 1;
        }
    }

    /// A Zenoh transport (`link == false`) or link opened (`opened`) or closed.
    pub fn connection_event(&self, link: bool, opened: bool) {
        let mut g = self.lock();
        let c = if link { &mut g.links } else { &mut g.transports };
        c[if opened { 0 } else { 1 }] += 1;
    }

    /// Accepts a parsed line from `port` that arrived at `t_us`: numbers it and keeps it. Returns
    /// the sample and its encoded payload (what is published and what history replies carry).
    /// Refuses it (and counts it) if another port is delivering the same SOU.
    pub fn accept(&self, port: &str, line: ParsedLine, t_us: u64, now: Instant) -> Result<(SouSample, Vec<u8>), RejectReason> {
        let epoch = self.epoch();
        let mut g = self.lock();
        let inner = &mut *g;
        let s = Self::owned(inner, port, &line.sou)?;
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
        // Arrival times are monotonic per SOU by construction of the clock. Two lines from one
        // read carry that read's time, equal: not nudged apart, since the safety log writes the
        // port's time and a recorded row must equal its log row (a 1 µs nudge crossed a
        // millisecond now and then and failed the secure soak's row comparison).
        let t_us = t_us.max(s.last_t_us);
        s.last_t_us = t_us;
        let sample = SouSample { format: WIRE_VERSION, sou: line.sou, epoch, seq: s.next_seq, t_us, device, nodes: line.nodes };
        s.next_seq += 1;
        let payload = mocap_wire::encode(&sample);
        let horizon = t_us.saturating_sub(self.history_for.as_micros() as u64);
        s.history.push(sample.seq, t_us, &payload, horizon, self.history_max);
        Self::arrived(inner, port, &sample.sou, t_us, now);
        Ok((sample, payload))
    }

    /// The state of `sou`, created if new, if `port` may deliver it (no other port does).
    fn owned<'a>(inner: &'a mut Inner, port: &str, sou: &str) -> Result<&'a mut SouState, RejectReason> {
        let s = inner.sous.entry(sou.to_string()).or_insert_with(SouState::new);
        if s.owner.as_deref().is_some_and(|o| o != port) {
            if let Some(p) = inner.ports.get_mut(port) {
                p.rejected[RejectReason::DuplicateSou.index()] += 1;
            }
            return Err(RejectReason::DuplicateSou);
        }
        if s.owner.is_none() {
            s.owner = Some(port.to_string());
        }
        Ok(s)
    }

    /// Rates and port counters after an accepted sample.
    fn arrived(inner: &mut Inner, port: &str, sou: &str, t_us: u64, now: Instant) {
        if let Some(s) = inner.sous.get_mut(sou) {
            s.arrivals.push_back(now);
            while s.arrivals.front().is_some_and(|&a| now.duration_since(a) > RATE_WINDOW) {
                s.arrivals.pop_front();
            }
        }
        if let Some(p) = inner.ports.get_mut(port) {
            p.accepted += 1;
            p.last_line_us = Some(t_us);
            p.sou = Some(sou.to_string());
            p.state = PortState::Open;
        }
    }

    /// Accepts a raw-mode unit's frame, fused (`p`, which holds its arrival), from `port`:
    /// numbers it once and returns the fused sample (for the log) and both encoded payloads, the
    /// [`SouSample`] on `sou/<SOU>` and the [`RawSample`] on `raw/<SOU>`, with the same seq.
    pub fn accept_raw(
        &self,
        port: &str,
        f: &V3Frame,
        p: &crate::raw::Processed,
        now: Instant,
    ) -> Result<(SouSample, Vec<u8>, Vec<u8>), RejectReason> {
        let epoch = self.epoch();
        let mut g = self.lock();
        let inner = &mut *g;
        let s = Self::owned(inner, port, &f.sou)?;
        if let Some(prev) = s.last_device_seq {
            if f.seq != prev.wrapping_add(1) {
                s.device_seq_gaps += 1;
            }
        }
        s.last_device_seq = Some(f.seq);
        let t_us = p.t_us.max(s.last_t_us);
        s.last_t_us = t_us;
        let device = DeviceStamp { seq: f.seq, t_us: p.device_t_us, flags: f.flags };
        let seq = s.next_seq;
        s.next_seq += 1;
        let sample = SouSample { format: WIRE_VERSION, sou: f.sou.clone(), epoch, seq, t_us, device: Some(device), nodes: p.nodes };
        let raw = RawSample {
            format: WIRE_VERSION,
            sou: f.sou.clone(),
            epoch,
            seq,
            t_us,
            arrival_us: p.arrival_us,
            device,
            ranges: f.ranges,
            clipped: p.clipped,
            sensors: f.sensors,
        };
        let (sp, rp) = (mocap_wire::encode(&sample), mocap_wire::encode(&raw));
        let horizon = t_us.saturating_sub(self.history_for.as_micros() as u64);
        s.history.push(seq, t_us, &sp, horizon, self.history_max);
        s.raw_history.push(seq, t_us, &rp, horizon, self.history_max);
        if s.raw.is_none() {
            s.raw = Some(json!({}));
        }
        Self::arrived(inner, port, &f.sou, t_us, now);
        Ok((sample, sp, rp))
    }

    /// A raw-mode unit's fusion state for the status report.
    pub fn set_raw_status(&self, sou: &str, status: serde_json::Value) {
        if let Some(s) = self.lock().sous.get_mut(sou) {
            s.raw = Some(status);
        }
    }

    /// At most `limit` samples of `sou`'s `kind` stream within `range`, as published. `Err(current
    /// epoch)` if the range names another bridge run. An SOU the bridge does not know, or a range
    /// it no longer holds, is an answer with nothing served.
    pub fn history(&self, kind: StreamKind, sou: &str, range: SeqRange, limit: usize) -> Result<HistoryAnswer, u64> {
        if range.epoch != self.epoch() {
            return Err(self.epoch());
        }
        let g = self.lock();
        let Some(s) = g.sous.get(sou) else {
            return Ok(HistoryAnswer { payloads: Vec::new(), served: None, held: None, truncated: false });
        };
        let h = match kind {
            StreamKind::Sou => &s.history,
            StreamKind::Raw => &s.raw_history,
        };
        let (payloads, served, truncated) = h.range(range.from, range.to, limit);
        Ok(HistoryAnswer { payloads, served, held: h.span(), truncated })
    }

    /// The oldest and newest sequence numbers held for `sou`.
    pub fn history_span(&self, sou: &str) -> Option<(u64, u64)> {
        self.stream_span(StreamKind::Sou, sou)
    }

    /// The oldest and newest sequence numbers held for `sou`'s `kind` stream.
    pub fn stream_span(&self, kind: StreamKind, sou: &str) -> Option<(u64, u64)> {
        let g = self.lock();
        let s = g.sous.get(sou)?;
        match kind {
            StreamKind::Sou => s.history.span(),
            StreamKind::Raw => s.raw_history.span(),
        }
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
                let mut v = json!({
                    "sou": id,
                    "port": s.owner,
                    "next_seq": s.next_seq,
                    "lines_per_s": recent as f64 / RATE_WINDOW.as_secs_f64(),
                    "last_line_us": s.last_t_us,
                    "device_seq_gaps": s.device_seq_gaps,
                    "history": s.history.span().map(|(a, b)| json!([a, b])),
                    "raw": s.raw.is_some(),
                });
                // A raw-mode unit: its raw history, clock and per-sensor fusion state beside the rest.
                if let (Some(serde_json::Value::Object(raw)), Some(o)) = (&s.raw, v.as_object_mut()) {
                    o.insert("raw_history".into(), json!(s.raw_history.span().map(|(a, b)| [a, b])));
                    for (k, x) in raw {
                        o.insert(k.clone(), x.clone());
                    }
                }
                v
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
            "control": { "commands": g.commands, "refused": g.commands_refused },
            "zenoh": {
                "transports_opened": g.transports[0], "transports_closed": g.transports[1],
                "links_opened": g.links[0], "links_closed": g.links[1],
            },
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
        assert_eq!(h.accept("a", line("N1,1,2,3,4,5,6"), 10, now).unwrap().0.seq, 0);
        assert_eq!(h.accept("b", line("N1,1,2,3,4,5,6"), 11, now), Err(RejectReason::DuplicateSou));
        h.port_closed("a", None);
        // Same SOU comes back on another port: numbering continues.
        assert_eq!(h.accept("b", line("N1,1,2,3,4,5,6"), 12, now).unwrap().0.seq, 1);
        assert_eq!(h.accept("b", line("N2,1,2,3,4,5,6"), 12, now).unwrap().0.seq, 0);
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
        let seqs = |a: &HistoryAnswer| -> Vec<u64> { a.payloads.iter().map(|p| mocap_wire::decode::<SouSample>(p).unwrap().seq).collect() };
        let a = h.history(StreamKind::Sou, "N1", SeqRange { epoch: e, from: 140, to: 155 }, 1000).unwrap();
        assert_eq!(seqs(&a), (150..=155).collect::<Vec<_>>());
        assert_eq!((a.served, a.held, a.truncated), (Some((150, 155)), Some((150, 249)), false));
        // Pages: at most `limit`, and it says so.
        let a = h.history(StreamKind::Sou, "N1", SeqRange { epoch: e, from: 160, to: 400 }, 25).unwrap();
        assert_eq!(seqs(&a), (160..185).collect::<Vec<_>>());
        assert_eq!((a.served, a.truncated), (Some((160, 184)), true));
        // Exactly a page is not truncated.
        let a = h.history(StreamKind::Sou, "N1", SeqRange { epoch: e, from: 225, to: 400 }, 25).unwrap();
        assert_eq!((a.served, a.truncated), (Some((225, 249)), false));
        // Another epoch is an error naming ours; an unknown SOU or an old range serves nothing.
        assert_eq!(h.history(StreamKind::Sou, "N1", SeqRange { epoch: e + 1, from: 0, to: 300 }, 1000), Err(e));
        let a = h.history(StreamKind::Sou, "N9", SeqRange { epoch: e, from: 0, to: 300 }, 1000).unwrap();
        assert_eq!((a.served, a.held), (None, None));
        let a = h.history(StreamKind::Sou, "N1", SeqRange { epoch: e, from: 0, to: 100 }, 1000).unwrap();
        assert_eq!((a.served, a.held, a.payloads.len()), (None, Some((150, 249)), 0));
        // What history serves is byte for byte what accept returned for publishing.
        let (s, p) = h.accept("a", line("N1,1,2,3,4,5,6"), 5_000, now).unwrap();
        let a = h.history(StreamKind::Sou, "N1", SeqRange { epoch: e, from: s.seq, to: s.seq }, 1000).unwrap();
        assert_eq!(a.payloads, vec![p]);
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
