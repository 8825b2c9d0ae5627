//! `session.json`: what a session is, and its counts. Written when the session starts, refreshed
//! every few seconds while it records (atomically: a temporary file renamed over the old one), and
//! finally when it stops — so even after `kill -9` it says what was being recorded.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use serde::{Deserialize, Serialize};

use crate::account::LostRange;

/// Version of the session layout (files and this JSON).
pub const SESSION_FORMAT: u32 = 1;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Annotation {
    /// Unix µs on the recorder's clock.
    pub t_us: u64,
    pub utc: String,
    pub text: String,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct StreamCounts {
    pub rig: String,
    /// `sou` (samples on `mocap/<rig>/sou/<SOU>`) or `raw` (raw frames on `mocap/<rig>/raw/<SOU>`).
    #[serde(default = "kind_sou")]
    pub kind: String,
    pub sou: String,
    pub epoch: u64,
    /// First and last sequence numbers of the session (inclusive; `last` once stopped).
    pub first_seq: u64,
    pub last_seq: Option<u64>,
    pub received: u64,
    /// Of `received`, how many arrived after their gap was noticed (a late delivery or our fetch
    /// from the bridge's history).
    pub recovered: u64,
    pub lost: u64,
    pub lost_ranges: Vec<LostRange>,
    pub duplicates: u64,
    /// Samples with a seq already recorded but other bytes (forged or corrupted): never recorded.
    #[serde(default)]
    pub conflicts: u64,
    /// The first conflicting seqs (at most 100).
    #[serde(default)]
    pub conflict_seqs: Vec<u64>,
}

fn kind_sou() -> String {
    "sou".into()
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SessionMeta {
    pub format: u32,
    pub name: String,
    pub recorder: String,
    /// `recording` while running, `stopped` after a clean stop, `failed: …` after an error.
    pub status: String,
    pub rigs: Vec<String>,
    pub keys: Vec<String>,
    pub start_utc: String,
    pub start_us: u64,
    pub stop_utc: Option<String>,
    pub stop_us: Option<u64>,
    pub software: String,
    pub sous: Vec<String>,
    pub streams: Vec<StreamCounts>,
    pub undecodable: u64,
    /// Samples refused before accounting, by reason: `key_mismatch` (the key's SOU is not the
    /// payload's), `key_not_subscribed` (a key outside what this recorder records).
    #[serde(default)]
    pub rejected: BTreeMap<String, u64>,
    pub annotations: Vec<Annotation>,
    /// Each rig's bridge status at the start (`null` if it did not answer).
    pub bridge_status: BTreeMap<String, serde_json::Value>,
    pub body: serde_json::Value,
    /// Notes on anything unusual (bridge restarts, an unreachable bridge at stop).
    pub notes: Vec<String>,
}

impl SessionMeta {
    pub fn totals(&self) -> (u64, u64, u64) {
        self.streams.iter().fold((0, 0, 0), |(a, b, c), s| (a + s.received, b + s.recovered, c + s.lost))
    }

    /// Writes `dir/session.json` atomically.
    pub fn save(&self, dir: &Path) -> anyhow::Result<()> {
        let tmp = dir.join(".session.json.tmp");
        let text = serde_json::to_string_pretty(self)?;
        std::fs::write(&tmp, text + "\n").with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, dir.join(crate::files::META_FILE))
            .with_context(|| format!("replacing {}", dir.join(crate::files::META_FILE).display()))
    }

    pub fn load(dir: &Path) -> anyhow::Result<SessionMeta> {
        let path = dir.join(crate::files::META_FILE);
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{}: not a session file", path.display()))
    }
}

/// Unix µs → RFC 3339 UTC with µs (`2026-12-14T17:07:06.123456Z`), without a date library.
pub fn utc(us: u64) -> String {
    let secs = us / 1_000_000;
    let micros = us % 1_000_000;
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    let (h, m, s) = (rem / 3600, (rem % 3600) / 60, rem % 60);
    // Civil from days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let mo = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = if mo <= 2 { y + 1 } else { y };
    format!("{y:04}-{mo:02}-{d:02}T{h:02}:{m:02}:{s:02}.{micros:06}Z")
}

pub fn now_us() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_micros() as u64).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_formats() {
        assert_eq!(utc(0), "1970-01-01T00:00:00.000000Z");
        assert_eq!(utc(951_782_400_000_001), "2000-02-29T00:00:00.000001Z");
        assert_eq!(utc(1_797_268_945_788_000), "2026-12-14T17:22:25.788000Z");
    }
}
