//! The files of a session directory and how they are written and read back, in bounded memory
//! whatever the session's length (a working day of 6 raw-mode units is ~70 M samples).
//!
//! * `samples.mcap` — the binary log: every sample exactly as received (its postcard payload), one
//!   MCAP channel per key (`mocap/<rig>/sou/<SOU>`; raw-mode units also `mocap/<rig>/raw/<SOU>`,
//!   schema `mocap_wire::RawSample`), message encoding `postcard`, log time = the sample's `t_us`.
//!   MCAP gives versioned, CRC-checked chunks that Foxglove and other robotics tools open; the writer
//!   closes a chunk at every flush (≤ [`FLUSH_EVERY`]), so after a crash every flushed chunk reads
//!   back and only a torn tail is lost. [`scan`] reads it as a stream.
//! * `raw.csv` (one rig) or `raw-<rig>.csv` (several) — the thesis's Table 4 with a header:
//!   `t_ms,SOU,yaw1,pitch1,roll1,yaw2,pitch2,roll2`, Unix ms, in time order. A row waits in a reorder
//!   buffer until [`REORDER_US`] of newer samples have come (late samples recovered from the bridge
//!   find their place), then goes to the file; a row recovered later still goes to a side file and
//!   is merged in when the session stops. After a crash the rows of the last [`REORDER_US`] may be
//!   missing from it: the binary log has them, and `repair` rebuilds the CSV from it.
//! * `session.json` — metadata and counts ([`crate::meta::SessionMeta`]).

use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap};
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use mocap_wire::{keys, SouSample};

pub const FLUSH_EVERY: Duration = Duration::from_millis(250);
pub const MCAP_FILE: &str = "samples.mcap";
pub const META_FILE: &str = "session.json";
/// The Table 4 header, as the processor reads it.
pub const CSV_HEADER: &str = mocap_process::clean::HEADER;
/// How long a CSV row waits for older samples to be recovered before it is written (sample time).
pub const REORDER_US: u64 = 30_000_000;
const SCHEMA_NAME: &str = "mocap_wire::SouSample";
const RAW_SCHEMA_NAME: &str = "mocap_wire::RawSample";
const SCHEMA_DOC: &[u8] = b"postcard, format 1; field by field in docs/wire.md";

/// Whether a channel's key holds raw frames (`mocap/<rig>/raw/<SOU>`) rather than samples.
pub fn is_raw_key(key: &str) -> bool {
    keys::sou_of_raw_key(key).is_some()
}

/// The raw CSV file of a rig in a session with `rigs` rigs.
pub fn csv_name(rig: &str, rigs: usize) -> String {
    if rigs <= 1 {
        "raw.csv".into()
    } else {
        format!("raw-{rig}.csv")
    }
}

/// The rig of a key `mocap/<rig>/…`.
pub fn rig_of(key: &str) -> &str {
    key.split('/').nth(1).unwrap_or("")
}

/// One Table 4 row: the sample's ms, SOU, and the two nodes as SOU-convention Euler angles (two
/// decimals; `nan` for a missing sensor), as the bridge's safety log writes them.
pub fn csv_row(s: &SouSample) -> String {
    mocap_body::rotation::table4_row(s.t_us, &s.sou, &s.nodes)
}

/// The thesis's data summary (7.4.2) computed on the fly from the rows as they go to the CSV in time
/// order, by the processor's cleaning rules for rows the recorder writes: a row with a missing sensor
/// (`nan`) is not a clean sample, and a row with the same SOU and ms as that SOU's previous one is a
/// duplicate. Equal to `summarize(clean_path(raw.csv))` (tested), without reading the file again.
#[derive(Debug, Default, Clone)]
pub struct SummaryAcc {
    per: BTreeMap<String, (usize, f64, f64, f64, f64)>,
    first: Option<f64>,
    last: f64,
}

impl SummaryAcc {
    fn push(&mut self, row: &str) {
        let mut f = row.splitn(3, ',');
        let (Some(t), Some(sou), Some(rest)) = (f.next(), f.next(), f.next()) else { return };
        let Ok(t) = t.parse::<f64>() else { return };
        if rest.contains("nan") {
            return;
        }
        let e = self.per.entry(sou.to_string()).or_insert((0, f64::NAN, 0.0, f64::INFINITY, f64::NEG_INFINITY));
        if e.0 > 0 {
            if t == e.1 {
                return;
            }
            let d = t - e.1;
            e.2 += d;
            e.3 = e.3.min(d);
            e.4 = e.4.max(d);
        }
        e.0 += 1;
        e.1 = t;
        self.first = Some(self.first.map_or(t, |f| f.min(t)));
        self.last = self.last.max(t);
    }

    pub fn summary(&self) -> mocap_process::summary::Summary {
        let mut ids: Vec<&String> = self.per.keys().collect();
        ids.sort_by(|a, b| mocap_process::clean::natural_cmp(a, b));
        let sous = ids
            .into_iter()
            .map(|id| {
                let (n, _, sum, min, max) = self.per[id];
                let (mean, min, max) = if n < 2 { (f64::NAN, f64::NAN, f64::NAN) } else { (sum / (n - 1) as f64, min, max) };
                mocap_process::summary::SouSummary { id: id.clone(), count: n, mean_dt_ms: mean, min_dt_ms: min, max_dt_ms: max }
            })
            .collect();
        let frame = self.first.map_or(0.0, |f| (self.last - f) / 1000.0);
        mocap_process::summary::Summary { time_frame_s: frame, sous }
    }
}

/// The order rows are written in: sample time, then SOU and seq (a total order).
type RowKey = (u64, String, u64);

/// One CSV file written in time order through a reorder buffer (module docs).
struct OrderedCsv {
    path: PathBuf,
    out: BufWriter<File>,
    heap: BinaryHeap<Reverse<(RowKey, String)>>,
    newest: u64,
    /// Key of the last row written to the file.
    emitted: Option<RowKey>,
    /// Rows that came after newer rows had been written: `t_us SOU seq<TAB>row` lines.
    late: Option<(PathBuf, BufWriter<File>)>,
    late_rows: u64,
    summary: SummaryAcc,
}

impl OrderedCsv {
    fn create(path: PathBuf) -> anyhow::Result<Self> {
        let f = OpenOptions::new().write(true).create_new(true).open(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut out = BufWriter::with_capacity(64 * 1024, f);
        writeln!(out, "{CSV_HEADER}").with_context(|| format!("writing {}", path.display()))?;
        Ok(OrderedCsv {
            path,
            out,
            heap: BinaryHeap::new(),
            newest: 0,
            emitted: None,
            late: None,
            late_rows: 0,
            summary: SummaryAcc::default(),
        })
    }

    fn push(&mut self, key: RowKey, row: String) -> anyhow::Result<()> {
        if self.emitted.as_ref().is_some_and(|e| key < *e) {
            let (p, w) = match &mut self.late {
                Some(x) => x,
                None => {
                    let p = self.path.with_extension("late.tmp");
                    let f = File::create(&p).with_context(|| format!("creating {}", p.display()))?;
                    self.late.insert((p, BufWriter::new(f)))
                }
            };
            writeln!(w, "{} {} {}\t{row}", key.0, key.1, key.2).with_context(|| format!("writing {}", p.display()))?;
            self.late_rows += 1;
            return Ok(());
        }
        self.newest = self.newest.max(key.0);
        self.heap.push(Reverse((key, row)));
        while let Some(Reverse((k, _))) = self.heap.peek() {
            if k.0 + REORDER_US > self.newest {
                break;
            }
            let Some(Reverse((k, r))) = self.heap.pop() else { break };
            self.emit(k, &r)?;
        }
        Ok(())
    }

    fn emit(&mut self, k: RowKey, row: &str) -> anyhow::Result<()> {
        writeln!(self.out, "{row}").with_context(|| format!("writing {}", self.path.display()))?;
        self.summary.push(row);
        self.emitted = Some(k);
        Ok(())
    }

    fn flush(&mut self) -> anyhow::Result<()> {
        self.out.flush().with_context(|| format!("writing {}", self.path.display()))?;
        if let Some((p, w)) = &mut self.late {
            w.flush().with_context(|| format!("writing {}", p.display()))?;
        }
        Ok(())
    }

    /// Writes what waits, merges the late rows in (a pass over the file, only if there are any) and
    /// closes the file; returns the rig's summary.
    fn finish(mut self) -> anyhow::Result<SummaryAcc> {
        while let Some(Reverse((k, r))) = self.heap.pop() {
            self.emit(k, &r)?;
        }
        let f = self.out.into_inner().map_err(|e| anyhow::anyhow!("writing {}: {e}", self.path.display()))?;
        f.sync_all().ok();
        let Some((late_path, w)) = self.late.take() else { return Ok(self.summary) };
        drop(w.into_inner().map_err(|e| anyhow::anyhow!("writing {}: {e}", late_path.display()))?);
        let summary = merge_late(&self.path, &late_path)?;
        std::fs::remove_file(&late_path).ok();
        Ok(summary)
    }
}

/// Merges the sorted rows of `late` (lines `t_us SOU seq<TAB>row`) into the time-ordered CSV `path`
/// (rows ordered by their ms) and recomputes the summary over the result.
fn merge_late(path: &Path, late: &Path) -> anyhow::Result<SummaryAcc> {
    let text = std::fs::read_to_string(late).with_context(|| format!("reading {}", late.display()))?;
    let mut rows: Vec<(RowKey, &str)> = text
        .lines()
        .filter_map(|l| {
            let (k, row) = l.split_once('\t')?;
            let mut p = k.split(' ');
            Some(((p.next()?.parse().ok()?, p.next()?.to_string(), p.next()?.parse().ok()?), row))
        })
        .collect();
    rows.sort();
    let tmp = path.with_extension("merge.tmp");
    let mut out = BufWriter::new(File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?);
    let mut summary = SummaryAcc::default();
    let input = BufReader::new(File::open(path).with_context(|| format!("reading {}", path.display()))?);
    let mut late = rows.into_iter().peekable();
    for (i, line) in input.lines().enumerate() {
        let line = line.with_context(|| format!("reading {}", path.display()))?;
        if i == 0 {
            writeln!(out, "{line}")?;
            continue;
        }
        let t_ms: u64 = line.split(',').next().and_then(|t| t.parse().ok()).unwrap_or(0);
        while let Some((k, r)) = late.peek() {
            if k.0 / 1000 >= t_ms {
                break;
            }
            writeln!(out, "{r}")?;
            summary.push(r);
            late.next();
        }
        writeln!(out, "{line}")?;
        summary.push(&line);
    }
    for (_, r) in late {
        writeln!(out, "{r}")?;
        summary.push(r);
    }
    let f = out.into_inner().map_err(|e| anyhow::anyhow!("writing {}: {e}", tmp.display()))?;
    f.sync_all().ok();
    std::fs::rename(&tmp, path).with_context(|| format!("replacing {}", path.display()))?;
    Ok(summary)
}

/// Writes a session's binary log and CSV files.
pub struct SessionWriter {
    dir: PathBuf,
    mcap: mcap::Writer<BufWriter<File>>,
    channels: BTreeMap<String, u16>,
    schema: u16,
    raw_schema: Option<u16>,
    csv: BTreeMap<String, OrderedCsv>,
    /// Write the CSV files too (false when only the binary log is rebuilt).
    with_csv: bool,
    rigs: usize,
    pub written: u64,
}

impl SessionWriter {
    /// Creates `dir/samples.mcap` and, as samples come, the CSV files.
    pub fn create(dir: &Path, rigs: usize) -> anyhow::Result<Self> {
        Self::create_file(dir, &dir.join(MCAP_FILE), rigs, true)
    }

    /// Creates a binary log at `path` (which must not exist), with or without CSV files in `dir`.
    pub fn create_file(dir: &Path, path: &Path, rigs: usize, with_csv: bool) -> anyhow::Result<Self> {
        let path = path.to_path_buf();
        let f = OpenOptions::new().write(true).create_new(true).open(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut mcap = mcap::WriteOptions::new()
            .compression(None)
            .profile("")
            .library(concat!("mocap-record ", env!("CARGO_PKG_VERSION")))
            .chunk_size(None)
            .create(BufWriter::with_capacity(256 * 1024, f))
            .with_context(|| format!("writing {}", path.display()))?;
        let schema = mcap.add_schema(SCHEMA_NAME, "", SCHEMA_DOC).context("MCAP schema")?;
        Ok(SessionWriter {
            dir: dir.to_path_buf(),
            mcap,
            channels: BTreeMap::new(),
            schema,
            raw_schema: None,
            csv: BTreeMap::new(),
            with_csv,
            rigs,
            written: 0,
        })
    }

    /// Appends one sample: its exact payload to the binary log and, for an SOU sample (`csv`), its
    /// row to the rig's CSV. Raw frames (`csv` None) go to the binary log only.
    pub fn write(&mut self, key: &str, rig: &str, seq: u64, t_us: u64, csv: Option<&SouSample>, payload: &[u8]) -> anyhow::Result<()> {
        let channel = match self.channels.get(key) {
            Some(&c) => c,
            None => {
                let schema = if is_raw_key(key) {
                    match self.raw_schema {
                        Some(s) => s,
                        None => {
                            let s = self.mcap.add_schema(RAW_SCHEMA_NAME, "", SCHEMA_DOC).context("MCAP schema")?;
                            self.raw_schema = Some(s);
                            s
                        }
                    }
                } else {
                    self.schema
                };
                let c = self.mcap.add_channel(schema, key, "postcard", &BTreeMap::new()).context("MCAP channel")?;
                self.channels.insert(key.to_string(), c);
                c
            }
        };
        let t_ns = t_us.saturating_mul(1000);
        self.mcap
            .write_to_known_channel(
                &mcap::records::MessageHeader { channel_id: channel, sequence: seq as u32, log_time: t_ns, publish_time: t_ns },
                payload,
            )
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", self.dir.join(MCAP_FILE).display()))?;
        self.written += 1;
        let Some(sample) = csv.filter(|_| self.with_csv) else { return Ok(()) };
        let name = csv_name(rig, self.rigs);
        let out = match self.csv.get_mut(&name) {
            Some(w) => w,
            None => {
                let w = OrderedCsv::create(self.dir.join(&name))?;
                self.csv.entry(name.clone()).or_insert(w)
            }
        };
        out.push((sample.t_us, sample.sou.clone(), sample.seq), csv_row(sample))
    }

    /// Makes everything written so far durable against a crash of this process (the CSV rows still
    /// in the reorder buffer excepted: see the module docs).
    pub fn flush(&mut self) -> anyhow::Result<()> {
        self.mcap.flush().map_err(|e| anyhow::anyhow!("writing {}: {e}", self.dir.join(MCAP_FILE).display()))?;
        for w in self.csv.values_mut() {
            w.flush()?;
        }
        Ok(())
    }

    /// Writes the MCAP summary and footer, the CSV rows still waiting (and any late rows, merged),
    /// and closes every file. Returns each CSV file's name and the thesis's summary of its rows.
    pub fn finish(mut self) -> anyhow::Result<Vec<(String, SummaryAcc)>> {
        self.mcap.flush().map_err(|e| anyhow::anyhow!("writing {}: {e}", self.dir.join(MCAP_FILE).display()))?;
        self.mcap.finish().map_err(|e| anyhow::anyhow!("closing {}: {e}", self.dir.join(MCAP_FILE).display()))?;
        let mut inner = self.mcap.into_inner();
        inner.flush()?;
        inner.get_ref().sync_all().ok();
        let mut out = Vec::new();
        for (name, w) in self.csv {
            out.push((name, w.finish()?));
        }
        Ok(out)
    }
}

/// What reading a binary log found, besides its messages.
#[derive(Debug, Default, Clone)]
pub struct ScanReport {
    /// Messages read (decodable or not).
    pub messages: u64,
    /// Why reading stopped before the end (a torn or corrupt tail), if it did.
    pub torn: Option<String>,
    /// Whether the file has its footer (closed cleanly).
    pub closed: bool,
}

/// Reads every complete record of a (possibly truncated) binary log as a stream, chunk CRCs checked
/// before a chunk's messages are handed on, and calls `f(key, log_time_ns, payload)` per message in
/// file order. Memory: one chunk.
pub fn scan(path: &Path, mut f: impl FnMut(&str, u64, &[u8])) -> anyhow::Result<ScanReport> {
    use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
    let mut file = File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let opts =
        LinearReaderOptions::default().with_skip_end_magic(true).with_prevalidate_chunk_crcs(true).with_record_length_limit(64 << 20);
    let mut reader = LinearReader::new_with_options(opts);
    let mut channels: BTreeMap<u16, String> = BTreeMap::new();
    let mut rep = ScanReport::default();
    while let Some(ev) = reader.next_event() {
        match ev {
            Err(e) => {
                rep.torn = Some(e.to_string());
                break;
            }
            Ok(LinearReadEvent::ReadRequest(n)) => {
                let got = file.read(reader.insert(n.max(64 * 1024))).with_context(|| format!("reading {}", path.display()))?;
                reader.notify_read(got);
            }
            Ok(LinearReadEvent::Record { data, opcode }) => match mcap::parse_record(opcode, data) {
                Ok(mcap::records::Record::Channel(c)) => {
                    channels.insert(c.id, c.topic.to_string());
                }
                Ok(mcap::records::Record::Message { header, data }) => {
                    rep.messages += 1;
                    let key = channels.get(&header.channel_id).map(String::as_str).unwrap_or("");
                    f(key, header.log_time, &data);
                }
                Ok(mcap::records::Record::Footer(_)) => rep.closed = true,
                Ok(_) => {}
                Err(e) => {
                    rep.torn = Some(format!("bad record: {e}"));
                    break;
                }
            },
        }
    }
    if rep.closed {
        // A footer but a bad tail after it is still a torn file.
        rep.closed = rep.torn.is_none();
    }
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocap_wire::{encode, Orientation, WIRE_VERSION};

    fn sample(sou: &str, seq: u64, t_us: u64, missing: bool) -> SouSample {
        let o = Orientation::SouEuler { yaw: (seq % 360) as f64, pitch: 1.0, roll: -2.0 };
        SouSample { format: WIRE_VERSION, sou: sou.into(), epoch: 1, seq, t_us, device: None, nodes: [Some(o), (!missing).then_some(o)] }
    }

    /// Samples of three SOUs in arrival order with a few recovered late: some within the reorder
    /// window, some far beyond it; duplicate ms, missing sensors.
    fn arrivals() -> Vec<SouSample> {
        let mut v = Vec::new();
        let mut held = Vec::new();
        for k in 0..30_000u64 {
            for (j, sou) in ["N0", "N1", "N10"].iter().enumerate() {
                // 200 Hz, the third SOU at 26 Hz; two lines of N1 in the same ms now and then.
                if j == 2 && k % 8 != 0 {
                    continue;
                }
                let t = 1_000_000_000 + k * 5_000 + j as u64 * 700 + if j == 1 && k % 97 == 0 { 4_999 } else { 0 };
                let s = sample(sou, k, t, k % 501 == 0);
                // N0's seqs 1000..1200 are recovered 20 s late (in the window); 5000..5400 90 s late.
                if *sou == "N0" && ((1000..1200).contains(&k) || (5000..5400).contains(&k)) {
                    held.push(s);
                    continue;
                }
                v.push(s);
                if *sou == "N0" && (k == 5000 + 4000 || k == 1200 + 4000 || k == 18_000 + 20) {
                    v.append(&mut held);
                }
            }
        }
        v.append(&mut held);
        v
    }

    #[test]
    fn the_csv_comes_out_in_time_order_with_late_rows_merged_and_the_summary_matches_the_processor() {
        let d = tempfile::tempdir().unwrap();
        let input = arrivals();
        let mut w = SessionWriter::create(d.path(), 1).unwrap();
        for s in &input {
            w.write(&format!("mocap/r/sou/{}", s.sou), "r", s.seq, s.t_us, Some(s), &encode(s)).unwrap();
        }
        let out = w.finish().unwrap();
        assert_eq!(out.len(), 1);
        let text = std::fs::read_to_string(d.path().join("raw.csv")).unwrap();
        let rows: Vec<&str> = text.lines().skip(1).collect();
        assert_eq!(rows.len(), input.len(), "every row once");
        let t: Vec<u64> = rows.iter().map(|r| r.split(',').next().unwrap().parse().unwrap()).collect();
        assert!(t.windows(2).all(|w| w[0] <= w[1]), "rows out of time order");
        let mut want: Vec<String> = input.iter().map(csv_row).collect();
        let mut got: Vec<String> = rows.iter().map(|s| s.to_string()).collect();
        want.sort();
        got.sort();
        assert_eq!(got, want);
        assert!(!d.path().join("raw.late.tmp").exists());
        // The summary on the fly equals the processor's own on the file.
        let cleaned = mocap_process::clean_path(&d.path().join("raw.csv"), &mocap_process::CleanOptions::default()).unwrap();
        let reference = mocap_process::summary::summarize(&cleaned).to_string();
        assert_eq!(out[0].1.summary().to_string(), reference);
    }

    #[test]
    fn a_stream_read_recovers_every_complete_chunk_of_a_torn_file() {
        let d = tempfile::tempdir().unwrap();
        let mut w = SessionWriter::create(d.path(), 1).unwrap();
        for k in 0..3000u64 {
            let s = sample("N0", k, 1_000 + k, false);
            w.write("mocap/r/sou/N0", "r", k, s.t_us, Some(&s), &encode(&s)).unwrap();
            if k % 500 == 499 {
                w.flush().unwrap();
            }
        }
        w.finish().unwrap();
        let path = d.path().join(MCAP_FILE);
        let mut seqs = Vec::new();
        let rep = scan(&path, |k, _, p| {
            assert_eq!(k, "mocap/r/sou/N0");
            seqs.push(mocap_wire::decode::<SouSample>(p).unwrap().seq);
        })
        .unwrap();
        assert!(rep.closed && rep.torn.is_none(), "{rep:?}");
        assert_eq!(seqs, (0..3000).collect::<Vec<_>>());
        // Cut inside the fourth chunk: the first three chunks (1500 samples) read back, the tail is torn.
        let bytes = std::fs::read(&path).unwrap();
        let cut = bytes.len() * 5 / 12;
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let mut n = 0u64;
        let rep = scan(&path, |_, _, _| n += 1).unwrap();
        assert!(!rep.closed && rep.torn.is_some(), "{rep:?}");
        assert!(n.is_multiple_of(500) && (1000..3000).contains(&n), "{n} samples read from a torn file");
    }
}
