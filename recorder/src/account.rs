//! Per-stream sequence accounting: the recorder's own guarantee that no sample is lost silently.
//!
//! A stream is one SOU of one rig within one bridge epoch. Every sequence number from the session's
//! start to its end is, at the end, exactly one of: received (live or recovered) or lost (by range,
//! with a reason). Zenoh's delivery is never trusted on its own: zenoh-ext 1.10.2's
//! AdvancedSubscriber, joining late with history and recovery, loses a source's pre-join history in
//! about half of the runs without reporting a miss (see the e2e test
//! `bridge::the_streams_speak_zenoh_ext_advanced_publisher_protocol`). Gaps are found here and
//! filled explicitly from the bridge's history.

use std::collections::BTreeSet;
use std::time::Instant;

use serde::{Deserialize, Serialize};

/// Identifies one stream: one SOU's samples (`kind` "sou") or raw frames ("raw") within one bridge run.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
pub struct StreamId {
    pub rig: String,
    pub kind: String,
    pub sou: String,
    pub epoch: u64,
}

/// How many recent sequence numbers per stream keep a fingerprint of their payload, so a second
/// sample with the same seq but other bytes is caught (≈ 5.5 min at 200 Hz; 1 MiB per stream).
pub const FINGERPRINTS: usize = 1 << 16;

/// FNV-1a, 64 bit: a payload's fingerprint (not cryptographic: it tells a forged or corrupted copy
/// from the recorded one; the recorder never replaces what it recorded).
pub fn fingerprint(payload: &[u8]) -> u64 {
    payload.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3))
}

/// What to do with an offered sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Offer {
    /// Record it; `recovered` if it filled a known gap.
    Record {
        recovered: bool,
    },
    Duplicate,
    /// A second sample with a seq already recorded but other bytes: forged or corrupted. Counted,
    /// never recorded, never a replacement.
    Conflict,
    /// Outside the session's sequence range.
    Outside,
}

/// A range of sequence numbers known to be gone, and why.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LostRange {
    pub from: u64,
    pub to: u64,
    pub reason: String,
}

/// What of the inclusive range `(a, b)` the `lost` ranges do not cover, in order.
pub fn not_lost<'a>((a, b): (u64, u64), lost: impl IntoIterator<Item = &'a LostRange>) -> Vec<(u64, u64)> {
    let mut pieces = vec![(a, b)];
    for l in lost {
        pieces = pieces
            .into_iter()
            .flat_map(|(x, y)| {
                let mut v = Vec::new();
                if l.to < x || l.from > y {
                    v.push((x, y));
                } else {
                    if x < l.from {
                        v.push((x, l.from - 1));
                    }
                    if l.to < y {
                        v.push((l.to + 1, y));
                    }
                }
                v
            })
            .collect();
    }
    pieces
}

#[derive(Debug, Clone)]
pub struct Stream {
    /// First sequence number of the session (inclusive).
    pub start: u64,
    /// Last sequence number of the session (inclusive), once the session is stopping.
    pub end: Option<u64>,
    /// Every seq in `start..next` is accounted for (received or lost).
    next: u64,
    /// Received seqs ≥ `next`.
    ahead: BTreeSet<u64>,
    /// When the oldest currently missing seq was first noticed.
    pub gap_since: Option<Instant>,
    pub received: u64,
    pub recovered: u64,
    pub duplicates: u64,
    /// Duplicates whose bytes differ from the recorded sample's.
    pub conflicts: u64,
    /// The first conflicting seqs (at most [`MAX_CONFLICT_SEQS`]).
    pub conflict_seqs: Vec<u64>,
    pub lost: Vec<LostRange>,
    pub first_t_us: Option<u64>,
    pub last_t_us: Option<u64>,
    /// `(seq, fingerprint)` of recent recorded samples, indexed by seq modulo [`FINGERPRINTS`].
    prints: Vec<(u64, u64)>,
}

/// Conflicting seqs listed in session.json per stream (all are counted).
pub const MAX_CONFLICT_SEQS: usize = 100;

impl Stream {
    pub fn new(start: u64) -> Self {
        Stream {
            start,
            end: None,
            next: start,
            ahead: BTreeSet::new(),
            gap_since: None,
            received: 0,
            recovered: 0,
            duplicates: 0,
            conflicts: 0,
            conflict_seqs: Vec::new(),
            lost: Vec::new(),
            first_t_us: None,
            last_t_us: None,
            prints: Vec::new(),
        }
    }

    fn remember(&mut self, seq: u64, print: u64) {
        if self.prints.is_empty() {
            self.prints = vec![(u64::MAX, 0); FINGERPRINTS];
        }
        self.prints[(seq % FINGERPRINTS as u64) as usize] = (seq, print);
    }

    /// A seq we already hold came again with `print`: a plain duplicate or a conflict.
    fn again(&mut self, seq: u64, print: u64) -> Offer {
        match self.prints.get((seq % FINGERPRINTS as u64) as usize) {
            Some(&(s, p)) if s == seq && p != print => {
                self.conflicts += 1;
                if self.conflict_seqs.len() < MAX_CONFLICT_SEQS {
                    self.conflict_seqs.push(seq);
                }
                Offer::Conflict
            }
            _ => {
                self.duplicates += 1;
                Offer::Duplicate
            }
        }
    }

    fn is_lost(&self, seq: u64) -> bool {
        self.lost.iter().any(|r| (r.from..=r.to).contains(&seq))
    }

    /// Accounts a sample with `seq`, arriving at `now`, whose payload has fingerprint `print`.
    pub fn offer(&mut self, seq: u64, t_us: u64, now: Instant, print: u64) -> Offer {
        if seq < self.start || self.end.is_some_and(|e| seq > e) {
            return Offer::Outside;
        }
        if seq < self.next && !self.is_lost(seq) || self.ahead.contains(&seq) {
            return self.again(seq, print);
        }
        self.remember(seq, print);
        let recovered = seq < self.highest().unwrap_or(0) || self.is_lost(seq);
        if self.is_lost(seq) {
            // Declared lost too early (it came after all): take it back.
            self.unlose(seq);
            self.received += 1;
            self.recovered += 1;
            return Offer::Record { recovered: true };
        }
        self.ahead.insert(seq);
        while self.ahead.remove(&self.next) {
            self.next += 1;
        }
        self.received += 1;
        if recovered {
            self.recovered += 1;
        }
        self.first_t_us = Some(self.first_t_us.map_or(t_us, |f| f.min(t_us)));
        self.last_t_us = Some(self.last_t_us.map_or(t_us, |l| l.max(t_us)));
        self.gap_since = if self.ahead.is_empty() { None } else { self.gap_since.or(Some(now)) };
        Offer::Record { recovered }
    }

    fn unlose(&mut self, seq: u64) {
        let mut out = Vec::new();
        for r in self.lost.drain(..) {
            if (r.from..=r.to).contains(&seq) {
                if r.from < seq {
                    out.push(LostRange { from: r.from, to: seq - 1, reason: r.reason.clone() });
                }
                if seq < r.to {
                    out.push(LostRange { from: seq + 1, to: r.to, reason: r.reason });
                }
            } else {
                out.push(r);
            }
        }
        self.lost = out;
    }

    /// The highest seq received so far.
    pub fn highest(&self) -> Option<u64> {
        self.ahead.iter().next_back().copied().or(if self.next > self.start { Some(self.next - 1) } else { None })
    }

    /// Ranges (inclusive) not yet received nor declared lost, up to the highest received seq, or
    /// up to `end` once it is known.
    pub fn missing(&self) -> Vec<(u64, u64)> {
        let top = match (self.end, self.highest()) {
            (Some(e), _) => e,
            (None, Some(h)) => h,
            (None, None) => return Vec::new(),
        };
        let mut out = Vec::new();
        let mut cur = self.next;
        for &s in self.ahead.iter().chain(std::iter::once(&(top + 1))) {
            if s > top + 1 {
                break;
            }
            if s > cur {
                out.push((cur, s - 1));
            }
            cur = cur.max(s + 1);
        }
        out.retain(|&(a, b)| a <= b && a <= top);
        // Ranges already declared lost are not missing.
        out.into_iter().flat_map(|r| not_lost(r, &self.lost)).collect()
    }

    /// Declares `from..=to` lost (only what is still missing in it).
    pub fn mark_lost(&mut self, from: u64, to: u64, reason: &str) {
        for (a, b) in self.missing() {
            let (x, y) = (a.max(from), b.min(to));
            if x <= y {
                self.lost.push(LostRange { from: x, to: y, reason: reason.to_string() });
            }
        }
        self.lost.sort_by_key(|r| r.from);
        self.advance_over_lost();
        if self.missing().is_empty() {
            self.gap_since = None;
        }
    }

    /// Moves the session's first seq of this stream down to `start`, because the other stream of
    /// the same SOU (its fused samples or its raw frames: one seq counter serves both) began there.
    /// `start..` the old start becomes missing, to be fetched like any other gap.
    pub fn lower_start(&mut self, start: u64, now: Instant) {
        if start >= self.start {
            return;
        }
        // Everything in old start..next is received or lost: keep the received seqs as `ahead`.
        for seq in self.start..self.next {
            if !self.is_lost(seq) {
                self.ahead.insert(seq);
            }
        }
        self.start = start;
        self.next = start;
        self.advance_over_lost();
        if !self.missing().is_empty() {
            self.gap_since = self.gap_since.or(Some(now));
        }
    }

    /// Advances the watermark over received and lost seqs.
    fn advance_over_lost(&mut self) {
        loop {
            let received = self.ahead.remove(&self.next);
            if received || (self.is_lost(self.next) && self.end.is_none_or(|e| self.next <= e)) {
                self.next += 1;
            } else {
                break;
            }
        }
    }

    pub fn lost_count(&self) -> u64 {
        self.lost.iter().map(|r| r.to - r.from + 1).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_are_found_and_filled() {
        let now = Instant::now();
        let mut s = Stream::new(10);
        assert_eq!(s.offer(9, 0, now, 9), Offer::Outside);
        assert_eq!(s.offer(10, 0, now, 10), Offer::Record { recovered: false });
        assert_eq!(s.offer(13, 0, now, 13), Offer::Record { recovered: false });
        assert_eq!(s.missing(), vec![(11, 12)]);
        assert!(s.gap_since.is_some());
        assert_eq!(s.offer(12, 0, now, 12), Offer::Record { recovered: true });
        assert_eq!(s.offer(12, 0, now, 12), Offer::Duplicate);
        assert_eq!(s.missing(), vec![(11, 11)]);
        assert_eq!(s.offer(11, 0, now, 11), Offer::Record { recovered: true });
        assert!(s.missing().is_empty() && s.gap_since.is_none());
        assert_eq!((s.received, s.recovered, s.duplicates), (4, 2, 1));
    }

    #[test]
    fn a_second_sample_with_other_bytes_is_a_conflict_never_a_replacement() {
        let now = Instant::now();
        let mut s = Stream::new(0);
        assert_eq!(s.offer(0, 0, now, 7), Offer::Record { recovered: false });
        assert_eq!(s.offer(1, 0, now, 8), Offer::Record { recovered: false });
        assert_eq!(s.offer(1, 0, now, 8), Offer::Duplicate);
        assert_eq!(s.offer(1, 0, now, 9), Offer::Conflict);
        assert_eq!(s.offer(0, 0, now, 1), Offer::Conflict);
        assert_eq!((s.received, s.duplicates, s.conflicts, s.conflict_seqs.clone()), (2, 1, 2, vec![1, 0]));
        // Far beyond the fingerprint window the slot holds a newer seq: a plain duplicate.
        let far = FINGERPRINTS as u64 + 1;
        assert_eq!(s.offer(far, 0, now, 5), Offer::Record { recovered: false });
        assert_eq!(s.offer(1, 0, now, 3), Offer::Duplicate);
        assert_ne!(fingerprint(b"N0 seq 1"), fingerprint(b"N0 seq 2"));
    }

    /// A stream from `start` that received `seqs` (each payload's fingerprint is its seq).
    fn fed(start: u64, seqs: &[u64]) -> Stream {
        let mut s = Stream::new(start);
        for &q in seqs {
            s.offer(q, 0, Instant::now(), q);
        }
        s
    }

    #[test]
    fn the_tail_is_missing_once_the_end_is_known() {
        let now = Instant::now();
        let mut s = fed(0, &[0, 1]);
        s.end = Some(4);
        assert_eq!(s.missing(), vec![(2, 4)]);
        assert_eq!(s.offer(5, 0, now, 5), Offer::Outside);
    }

    #[test]
    fn a_lowered_start_makes_the_seqs_before_the_old_start_missing() {
        let now = Instant::now();
        let mut s = fed(19, &[19, 20, 22]);
        s.lower_start(17, now);
        assert_eq!((s.start, s.missing()), (17, vec![(17, 18), (21, 21)]));
        assert!(s.gap_since.is_some());
        // What was received before is still held: a second copy is a duplicate, other bytes a conflict.
        assert_eq!(s.offer(20, 0, now, 20), Offer::Duplicate);
        assert_eq!(s.offer(19, 0, now, 5), Offer::Conflict);
        for q in [17, 18, 21] {
            assert_eq!(s.offer(q, 0, now, q), Offer::Record { recovered: true });
        }
        assert!(s.missing().is_empty());
        assert_eq!(s.highest(), Some(22));
        // Raising is not lowering: nothing changes.
        s.lower_start(30, now);
        assert_eq!(s.start, 17);
    }

    #[test]
    fn lost_is_by_range_and_can_be_taken_back() {
        let now = Instant::now();
        let mut s = fed(0, &[0, 10]);
        s.mark_lost(1, 9, "gone from the bridge's history");
        assert!(s.missing().is_empty());
        assert_eq!(s.lost_count(), 9);
        assert_eq!(s.offer(5, 0, now, 5), Offer::Record { recovered: true });
        assert_eq!(s.lost_count(), 8);
        assert_eq!(
            s.lost,
            vec![
                LostRange { from: 1, to: 4, reason: "gone from the bridge's history".into() },
                LostRange { from: 6, to: 9, reason: "gone from the bridge's history".into() },
            ]
        );
        s.offer(11, 0, now, 11);
        assert!(s.missing().is_empty());
    }
}
