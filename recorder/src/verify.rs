//! `verify` checks a session; `repair` brings a crashed one back to a consistent state.

use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::Path;

use anyhow::Context;
use mocap_wire::{decode, RawSample, SouSample};

use crate::account::{not_lost, LostRange};
use crate::files::{self, csv_name, csv_row, SessionWriter, CSV_HEADER, MCAP_FILE};
use crate::meta::{now_us, utc, SessionMeta, StreamCounts};

/// What verification found: `errors` make the session invalid; `warnings` do not.
#[derive(Debug, Default)]
pub struct Report {
    pub errors: Vec<String>,
    pub warnings: Vec<String>,
    pub info: Vec<String>,
}

impl Report {
    pub fn ok(&self) -> bool {
        self.errors.is_empty()
    }

    pub fn print(&self) -> String {
        let mut s = String::new();
        for l in &self.info {
            s.push_str(&format!("  {l}\n"));
        }
        for l in &self.warnings {
            s.push_str(&format!("  warning: {l}\n"));
        }
        for l in &self.errors {
            s.push_str(&format!("  ERROR: {l}\n"));
        }
        s.push_str(if self.ok() { "OK\n" } else { "INVALID\n" });
        s
    }
}

/// (rig, kind, SOU, epoch).
type Key = (String, String, String, u64);

/// The rig and kind (`sou` / `raw`) a channel's key names, and its SOU.
fn key_parts(key: &str) -> (String, &'static str, Option<&str>) {
    let rig = key.split('/').nth(1).unwrap_or("").to_string();
    match (mocap_wire::keys::sou_of_key(key), mocap_wire::keys::sou_of_raw_key(key)) {
        (Some(s), _) => (rig, "sou", Some(s)),
        (_, Some(s)) => (rig, "raw", Some(s)),
        _ => (rig, "sou", None),
    }
}

/// A set of sequence numbers as sorted, disjoint, non-adjacent ranges: a stream's seqs arrive mostly
/// in order, so a working day of samples is a handful of ranges.
#[derive(Debug, Default, Clone)]
pub struct SeqSet {
    runs: Vec<(u64, u64)>,
    count: u64,
}

impl SeqSet {
    /// Adds `s`; false if it was already there.
    pub fn insert(&mut self, s: u64) -> bool {
        // The run that starts at or before s (the last one, most of the time).
        let i = match self.runs.last() {
            Some(&(a, _)) if a <= s => self.runs.len() - 1,
            _ => match self.runs.partition_point(|&(a, _)| a <= s) {
                0 => {
                    if self.runs.first().is_some_and(|&(a, _)| a == s + 1) {
                        self.runs[0].0 = s;
                    } else {
                        self.runs.insert(0, (s, s));
                    }
                    self.count += 1;
                    return true;
                }
                k => k - 1,
            },
        };
        let (a, b) = self.runs[i];
        if s <= b {
            debug_assert!(a <= s);
            return false;
        }
        self.count += 1;
        let joins_next = self.runs.get(i + 1).is_some_and(|&(c, _)| c == s + 1);
        if s == b + 1 {
            self.runs[i].1 = s;
            if joins_next {
                self.runs[i].1 = self.runs[i + 1].1;
                self.runs.remove(i + 1);
            }
        } else if joins_next {
            self.runs[i + 1].0 = s;
        } else {
            self.runs.insert(i + 1, (s, s));
        }
        true
    }

    pub fn len(&self) -> u64 {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    pub fn first(&self) -> Option<u64> {
        self.runs.first().map(|r| r.0)
    }

    pub fn last(&self) -> Option<u64> {
        self.runs.last().map(|r| r.1)
    }

    /// The ranges within `lo..=hi` that are not in the set.
    pub fn gaps(&self, lo: u64, hi: u64) -> Vec<(u64, u64)> {
        let mut out = Vec::new();
        let mut cur = lo;
        for &(a, b) in &self.runs {
            if b < cur {
                continue;
            }
            if a > hi {
                break;
            }
            if a > cur {
                out.push((cur, a - 1));
            }
            cur = b + 1;
        }
        if cur <= hi {
            out.push((cur, hi));
        }
        out
    }
}

/// An order-independent digest of a multiset of rows: their count and the wrapping sum of their
/// 64-bit fingerprints. Two files with equal digests hold the same rows (up to a 2⁻⁶⁴ collision).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
struct RowDigest {
    count: u64,
    sum: u64,
}

impl RowDigest {
    fn add(&mut self, row: &str) {
        self.count += 1;
        self.sum = self.sum.wrapping_add(crate::account::fingerprint(row.as_bytes()).wrapping_mul(0x9e37_79b9_7f4a_7c15));
    }
}

/// What one pass over the binary log finds, per stream and per rig.
#[derive(Default)]
struct LogScan {
    seqs: BTreeMap<Key, SeqSet>,
    duplicates: BTreeMap<Key, u64>,
    undecodable: u64,
    mismatched: Vec<String>,
    mismatched_n: u64,
    /// Per rig: the digest of the CSV rows its SOU samples make, and their count.
    rows: BTreeMap<String, RowDigest>,
    last_t_us: u64,
}

fn scan_log(path: &Path) -> anyhow::Result<(LogScan, files::ScanReport)> {
    let mut ls = LogScan::default();
    // Per channel key: its rig, kind and SOU (parsed once), and per epoch the stream's state (looked
    // up without allocating: a working day is ~70 M messages).
    struct Channel {
        rig: String,
        kind: &'static str,
        sou: Option<String>,
        streams: Vec<(u64, SeqSet, u64)>,
    }
    let mut chans: std::collections::HashMap<String, Channel> = std::collections::HashMap::new();
    let rep = files::scan(path, |key, _, payload| {
        let ch = match chans.get_mut(key) {
            Some(c) => c,
            None => {
                let (rig, kind, sou) = key_parts(key);
                chans.entry(key.to_string()).or_insert(Channel { rig, kind, sou: sou.map(str::to_string), streams: Vec::new() })
            }
        };
        let parsed = if ch.kind == "raw" {
            decode::<RawSample>(payload).map(|s| (s.sou, s.epoch, s.seq, s.t_us, None))
        } else {
            decode::<SouSample>(payload).map(|s| (s.sou.clone(), s.epoch, s.seq, s.t_us, Some(csv_row(&s))))
        };
        let Ok((sou, epoch, seq, t_us, row)) = parsed else {
            ls.undecodable += 1;
            return;
        };
        if ch.sou.as_deref() != Some(sou.as_str()) {
            ls.mismatched_n += 1;
            if ls.mismatched.len() < 5 {
                ls.mismatched.push(format!("seq {seq} of SOU {sou:?} on channel {key:?}"));
            }
            return;
        }
        let st = match ch.streams.iter_mut().position(|x| x.0 == epoch) {
            Some(i) => &mut ch.streams[i],
            None => {
                ch.streams.push((epoch, SeqSet::default(), 0));
                ch.streams.last_mut().expect("pushed")
            }
        };
        if !st.1.insert(seq) {
            st.2 += 1;
        }
        if let Some(row) = row {
            match ls.rows.get_mut(&ch.rig) {
                Some(d) => d.add(&row),
                None => ls.rows.entry(ch.rig.clone()).or_default().add(&row),
            }
        }
        ls.last_t_us = ls.last_t_us.max(t_us);
    })?;
    for ch in chans.into_values() {
        let Some(sou) = ch.sou else { continue };
        for (epoch, set, dups) in ch.streams {
            let k = (ch.rig.clone(), ch.kind.to_string(), sou.clone(), epoch);
            if dups > 0 {
                ls.duplicates.insert(k.clone(), dups);
            }
            ls.seqs.insert(k, set);
        }
    }
    Ok((ls, rep))
}

/// Checks checksums, per-SOU sequence gaps against the declared losses, counts against
/// session.json, that every message's channel names its payload's SOU, and the CSV files against
/// the binary log (the same rows, in time order). One streaming pass over each file: memory is
/// bounded by the number of streams and of sequence gaps, not by the session's length.
pub fn verify(dir: &Path) -> anyhow::Result<Report> {
    let mut r = Report::default();
    let meta = SessionMeta::load(dir)?;
    let clean = meta.status == "stopped" || meta.status.starts_with("repaired");
    r.info.push(format!("session {:?} ({}), status {}", meta.name, dir.display(), meta.status));
    if !clean {
        r.warnings.push(format!("the session was not closed cleanly (status {:?}); `repair` settles it", meta.status));
    }
    let (log, rep) = scan_log(&dir.join(MCAP_FILE))?;
    r.info.push(format!(
        "{}: {} samples in CRC-checked chunks{}",
        MCAP_FILE,
        rep.messages,
        if rep.closed { "" } else { ", no summary/footer" }
    ));
    if let Some(t) = &rep.torn {
        let msg = format!("{MCAP_FILE}: torn tail after the last complete record ({t})");
        if clean {
            r.errors.push(msg)
        } else {
            r.warnings.push(msg)
        }
    }
    if !rep.closed && clean {
        r.errors.push(format!("{MCAP_FILE} has no footer although the session is marked {:?}", meta.status));
    }
    if log.undecodable > 0 {
        r.errors.push(format!("{MCAP_FILE}: {} messages do not decode", log.undecodable));
    }
    if log.mismatched_n > 0 {
        r.errors.push(format!(
            "{MCAP_FILE}: {} messages whose channel key does not name their payload's SOU: {}",
            log.mismatched_n,
            log.mismatched.join("; ")
        ));
    }
    let declared: BTreeMap<Key, &StreamCounts> =
        meta.streams.iter().map(|c| ((c.rig.clone(), c.kind.clone(), c.sou.clone(), c.epoch), c)).collect();
    for (k, set) in &log.seqs {
        if let Some(n) = log.duplicates.get(k) {
            r.errors.push(format!("{}/{}/{} epoch {}: {n} duplicate samples", k.0, k.1, k.2, k.3));
        }
        let lost: Vec<&LostRange> = declared.get(k).map(|c| c.lost_ranges.iter().collect()).unwrap_or_default();
        let (first, last) = (set.first().unwrap_or(0), set.last().unwrap_or(0));
        let lo = declared.get(k).map(|c| c.first_seq).unwrap_or(first);
        let hi = declared.get(k).and_then(|c| c.last_seq).unwrap_or(last).max(last);
        let mut undeclared = Vec::new();
        for gap in set.gaps(lo, hi) {
            undeclared.extend(not_lost(gap, lost.iter().copied()));
        }
        let lost_n: u64 = lost.iter().map(|l| l.to - l.from + 1).sum();
        let conflicts = declared.get(k).map(|c| c.conflicts).unwrap_or(0);
        r.info.push(format!(
            "{}/{}/{} epoch {}: seq {lo}..={hi}, {} samples, {lost_n} declared lost{}",
            k.0,
            k.1,
            k.2,
            k.3,
            set.len(),
            if conflicts > 0 { format!(", {conflicts} conflicting copies refused") } else { String::new() }
        ));
        if conflicts > 0 {
            r.warnings.push(format!(
                "{}/{}/{}: {conflicts} samples arrived twice with different bytes (forged or corrupted; the first was kept): seqs {:?}",
                k.0,
                k.1,
                k.2,
                declared.get(k).map(|c| c.conflict_seqs.clone()).unwrap_or_default()
            ));
        }
        if !undeclared.is_empty() {
            undeclared.truncate(20);
            let msg = format!("{}/{}/{} epoch {}: sequence gaps not declared lost: {undeclared:?}", k.0, k.1, k.2, k.3);
            if clean {
                r.errors.push(msg)
            } else {
                r.warnings.push(msg)
            }
        }
        match declared.get(k) {
            Some(c) if clean && c.received != set.len() => r.errors.push(format!(
                "{}/{}/{}: session.json says {} received, the binary log holds {}",
                k.0,
                k.1,
                k.2,
                c.received,
                set.len()
            )),
            None if clean => r.errors.push(format!("{}/{}/{} epoch {} is in the binary log but not in session.json", k.0, k.1, k.2, k.3)),
            _ => {}
        }
    }
    for (k, c) in &declared {
        if !log.seqs.contains_key(k) && c.received > 0 {
            r.errors.push(format!("{}/{}/{}: session.json says {} received, the binary log has none", k.0, k.1, k.2, c.received));
        }
    }
    if !meta.rejected.is_empty() {
        r.info.push(format!("refused before recording: {:?}", meta.rejected));
    }
    // CSVs against the log: the same multiset of rows, in time order.
    let rigs = log.rows.len().max(meta.rigs.len()).max(1);
    for (rig, want) in &log.rows {
        let name = csv_name(rig, rigs);
        let path = dir.join(&name);
        let f = match std::fs::File::open(&path) {
            Ok(f) => f,
            Err(e) => {
                let msg = format!("{name}: {e}");
                if clean {
                    r.errors.push(msg)
                } else {
                    r.warnings.push(msg)
                }
                continue;
            }
        };
        let mut got = RowDigest::default();
        let mut last_t: u64 = 0;
        let mut out_of_order = 0u64;
        for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
            let line = line.map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
            if i == 0 {
                if line != CSV_HEADER {
                    r.errors.push(format!("{name}: line 1 is not the header {CSV_HEADER:?}"));
                } else {
                    continue;
                }
            }
            got.add(&line);
            let t: u64 = line.split(',').next().and_then(|t| t.parse().ok()).unwrap_or(0);
            if t < last_t {
                out_of_order += 1;
            }
            last_t = last_t.max(t);
        }
        if got != *want {
            let msg = if got.count != want.count {
                format!("{name}: {} rows, but the binary log's samples make {}", got.count, want.count)
            } else {
                format!("{name}: {} rows, as many as the binary log's samples make, but not the same rows", got.count)
            };
            // After a crash the CSV can lack the rows still in the reorder buffer, or run past the
            // binary log's last complete chunk; `repair` rebuilds it from the log.
            if clean {
                r.errors.push(msg)
            } else {
                r.warnings.push(msg)
            }
        }
        if clean && out_of_order > 0 {
            r.errors.push(format!("{name}: rows are not in time order ({out_of_order} rows earlier than a row before them)"));
        }
        r.info.push(format!("{name}: {} rows", got.count));
    }
    let (received, recovered, lost) = meta.totals();
    r.info.push(format!("totals: received {received}, recovered {recovered}, lost {lost}"));
    Ok(r)
}

/// Settles a session that did not close cleanly, in one streaming pass: rebuilds the binary log
/// from its complete records (dropping a torn tail; the original is kept as `samples.mcap.orig`) and
/// the CSVs in time order, and recomputes the totals in session.json (gaps become declared losses).
/// Returns what it did.
pub fn repair(dir: &Path) -> anyhow::Result<Vec<String>> {
    let mut did = Vec::new();
    let mut meta = SessionMeta::load(dir)?;
    let path = dir.join(MCAP_FILE);
    let probe = files::scan(&path, |_, _, _| {})?;
    if meta.status == "stopped" && probe.closed && probe.torn.is_none() {
        did.push("closed cleanly: nothing to repair".into());
        return Ok(did);
    }
    // Everything is written anew into a scratch directory, then moved into place.
    let work = dir.join(".repair");
    if work.exists() {
        std::fs::remove_dir_all(&work).map_err(|e| anyhow::anyhow!("{}: {e}", work.display()))?;
    }
    std::fs::create_dir(&work).map_err(|e| anyhow::anyhow!("{}: {e}", work.display()))?;
    let rigs = meta.rigs.len().max(1);
    let mut w = SessionWriter::create(&work, rigs)?;
    let mut per: BTreeMap<Key, SeqSet> = BTreeMap::new();
    let mut last_t = 0u64;
    let mut err: Option<anyhow::Error> = None;
    let mut since_flush = 0u32;
    let rep = files::scan(&path, |key, _, payload| {
        if err.is_some() {
            return;
        }
        // Chunks as the recorder makes them (bounded), not one chunk of the whole log.
        since_flush += 1;
        if since_flush >= 100_000 {
            since_flush = 0;
            if let Err(e) = w.flush() {
                err = Some(e);
                return;
            }
        }
        let (rig, kind, _) = key_parts(key);
        let rec = if kind == "raw" {
            decode::<RawSample>(payload).map(|s| (s.sou, s.epoch, s.seq, s.t_us, None))
        } else {
            decode::<SouSample>(payload).map(|s| (s.sou.clone(), s.epoch, s.seq, s.t_us, Some(s)))
        };
        let Ok((sou, epoch, seq, t_us, sample)) = rec else { return };
        if !per.entry((rig.clone(), kind.to_string(), sou, epoch)).or_default().insert(seq) {
            return; // a duplicate: kept once
        }
        last_t = last_t.max(t_us);
        if let Err(e) = w.write(key, &rig, seq, t_us, sample.as_ref(), payload) {
            err = Some(e);
        }
    })?;
    if let Some(e) = err {
        return Err(e);
    }
    let names: Vec<String> = w.finish()?.into_iter().map(|(n, _)| n).collect();
    did.push(format!("read {} complete samples from {MCAP_FILE}", per.values().map(SeqSet::len).sum::<u64>()));
    if let Some(t) = &rep.torn {
        did.push(format!("dropped a torn tail: {t}"));
    }
    if rep.torn.is_some() || !rep.closed {
        std::fs::rename(&path, dir.join("samples.mcap.orig"))?;
        std::fs::rename(work.join(MCAP_FILE), &path)?;
        did.push(format!("rewrote {MCAP_FILE} with a summary and footer (original kept as samples.mcap.orig)"));
    }
    for n in &names {
        std::fs::rename(work.join(n), dir.join(n)).with_context(|| format!("replacing {}", dir.join(n).display()))?;
    }
    std::fs::remove_dir_all(&work).ok();
    did.push(format!("rewrote {} in time order", names.join(", ")));
    // Totals from what the log holds.
    let old: BTreeMap<Key, StreamCounts> =
        meta.streams.iter().map(|c| ((c.rig.clone(), c.kind.clone(), c.sou.clone(), c.epoch), c.clone())).collect();
    let mut streams = Vec::new();
    for (k, set) in per {
        let prev = old.get(&k);
        let first = prev.map(|c| c.first_seq).unwrap_or(set.first().unwrap_or(0)).min(set.first().unwrap_or(0));
        let last = set.last().unwrap_or(first);
        let lost_ranges: Vec<LostRange> = set
            .gaps(first, last)
            .into_iter()
            .map(|(a, b)| LostRange { from: a, to: b, reason: "missing after an unclean stop (repair)".into() })
            .collect();
        let lost = lost_ranges.iter().map(|l| l.to - l.from + 1).sum();
        streams.push(StreamCounts {
            rig: k.0.clone(),
            kind: k.1.clone(),
            sou: k.2.clone(),
            epoch: k.3,
            first_seq: first,
            last_seq: Some(last),
            received: set.len(),
            recovered: prev.map(|c| c.recovered.min(set.len())).unwrap_or(0),
            lost,
            lost_ranges,
            duplicates: 0,
            conflicts: prev.map(|c| c.conflicts).unwrap_or(0),
            conflict_seqs: prev.map(|c| c.conflict_seqs.clone()).unwrap_or_default(),
        });
    }
    meta.streams = streams;
    if meta.stop_us.is_none() {
        let last = if last_t > 0 { last_t } else { meta.start_us };
        meta.stop_us = Some(last);
        meta.stop_utc = Some(utc(last));
    }
    meta.notes.push(format!("repaired at {} (status was {:?})", utc(now_us()), meta.status));
    meta.status = format!("repaired (was: {})", meta.status);
    meta.save(dir)?;
    let (received, _, lost) = meta.totals();
    did.push(format!("rewrote session.json: received {received}, lost {lost} (tail after the crash unknown)"));
    Ok(did)
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocap_wire::{encode, Orientation, SouSample, WIRE_VERSION};

    fn sample(sou: &str, seq: u64) -> SouSample {
        SouSample {
            format: WIRE_VERSION,
            sou: sou.into(),
            epoch: 5,
            seq,
            t_us: 1_000 + seq,
            device: None,
            nodes: [Some(Orientation::SouEuler { yaw: 10.0, pitch: 0.0, roll: 0.0 }), None],
        }
    }

    /// A stopped session whose binary log holds `msgs` (key, sample) and whose session.json counts
    /// every message under the payload's SOU.
    fn session(dir: &Path, msgs: &[(&str, SouSample)]) {
        let mut w = SessionWriter::create(dir, 1).unwrap();
        for (k, s) in msgs {
            w.write(k, "r", s.seq, s.t_us, Some(s), &encode(s)).unwrap();
        }
        w.finish().unwrap();
        let mut per: BTreeMap<String, u64> = BTreeMap::new();
        for (_, s) in msgs {
            *per.entry(s.sou.clone()).or_default() += 1;
        }
        let streams: Vec<serde_json::Value> = per
            .iter()
            .map(|(sou, n)| {
                serde_json::json!({"rig": "r", "kind": "sou", "sou": sou, "epoch": 5, "first_seq": 0,
                "last_seq": n - 1, "received": n, "recovered": 0, "lost": 0, "lost_ranges": [], "duplicates": 0})
            })
            .collect();
        let meta = serde_json::json!({"format": 1, "name": "t", "recorder": "x", "status": "stopped", "rigs": ["r"],
            "keys": ["mocap/r/sou/*"], "start_utc": "", "start_us": 0, "stop_utc": null, "stop_us": null, "software": "",
            "sous": per.keys().collect::<Vec<_>>(), "streams": streams, "undecodable": 0, "annotations": [],
            "bridge_status": {}, "body": null, "notes": []});
        let meta: SessionMeta = serde_json::from_value(meta).unwrap();
        meta.save(dir).unwrap();
    }

    #[test]
    fn seq_sets_hold_runs_and_find_gaps_and_duplicates() {
        let mut s = SeqSet::default();
        let mut state = 0x1234_5678_u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut truth = std::collections::BTreeSet::new();
        for i in 0..20_000u64 {
            // Mostly in order, with late arrivals and duplicates.
            let x = if next() % 10 == 0 { next() % (i + 1) } else { i };
            assert_eq!(s.insert(x), truth.insert(x), "insert {x}");
        }
        assert_eq!(s.len(), truth.len() as u64);
        let want: Vec<(u64, u64)> = {
            let mut v = Vec::new();
            let mut k = 0;
            while k <= 20_010 {
                if !truth.contains(&k) {
                    let a = k;
                    while k < 20_010 && !truth.contains(&(k + 1)) {
                        k += 1;
                    }
                    v.push((a, k));
                }
                k += 1;
            }
            v
        };
        assert_eq!(s.gaps(0, 20_010), want);
        assert!(s.runs.len() < 2500, "{} runs", s.runs.len());
    }

    #[test]
    fn a_message_whose_key_does_not_name_its_sou_is_an_error() {
        let d = tempfile::tempdir().unwrap();
        session(d.path(), &[("mocap/r/sou/N0", sample("N0", 0)), ("mocap/r/sou/N0", sample("N0", 1))]);
        let r = verify(d.path()).unwrap();
        assert!(r.ok(), "{}", r.print());
        let d = tempfile::tempdir().unwrap();
        session(d.path(), &[("mocap/r/sou/N0", sample("N0", 0)), ("mocap/r/sou/pose", sample("N0", 1))]);
        let r = verify(d.path()).unwrap();
        assert!(!r.ok());
        assert!(r.errors.iter().any(|e| e.contains("does not name") && e.contains("mocap/r/sou/pose")), "{}", r.print());
    }
}
