//! The local safety log (`--log FILE`): every accepted line in the thesis's Table 4 format
//! `t_ms,SOU,yaw1,pitch1,roll1,yaw2,pitch2,roll2`, so a capture survives a network outage of any
//! length and the thesis's own tools read it.
//!
//! v1 lines are written as received after the arrival time (Unix ms). v2 lines are written as the
//! Euler angles (two decimals, SOU convention, yaw + 180°) of their quaternions; a sensor the unit
//! reported missing is written as `nan`, so strict readers drop that line rather than read a fake
//! zero. A dedicated thread writes and flushes at least every [`FLUSH_EVERY`]; a write error (disk
//! full) is logged and counted, and the bridge keeps publishing.

use std::fs::OpenOptions;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, SyncSender, TryRecvError, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mocap_body::rotation::table4_row;
use mocap_wire::{LineFormat, ParsedLine};

use crate::hub::Hub;

pub const FLUSH_EVERY: Duration = Duration::from_millis(500);
/// How often the writer thread takes the queued lines.
const POLL: Duration = Duration::from_millis(20);

/// The Table 4 line for a parsed SOU line that arrived at `t_us`.
pub fn table4_line(line: &ParsedLine, t_us: u64) -> String {
    if line.format == LineFormat::V1 {
        return format!("{},{}", t_us / 1000, line.text);
    }
    table4_row(t_us, &line.sou, &line.nodes)
}

/// The Table 4 line of a sample (a raw-mode unit's fused frame: its time of validity).
pub fn table4_sample(s: &mocap_wire::SouSample) -> String {
    table4_row(s.t_us, &s.sou, &s.nodes)
}

/// Cloneable handle the port tasks write through.
#[derive(Clone)]
pub struct LogSender {
    tx: SyncSender<String>,
}

impl LogSender {
    /// Queues a line. Never drops it: if the queue is full the caller waits (the serial port's own
    /// buffer absorbs the delay).
    pub fn send(&self, line: String) {
        match self.tx.try_send(line) {
            Ok(()) => {}
            Err(TrySendError::Full(line)) => {
                let tx = self.tx.clone();
                tokio::task::block_in_place(move || {
                    let _ = tx.send(line);
                });
            }
            Err(TrySendError::Disconnected(_)) => {}
        }
    }
}

/// Opens (appends to) the log and starts its writer thread. The thread ends, flushed, when every
/// sender is dropped.
pub fn start(path: &Path, hub: Arc<Hub>) -> anyhow::Result<(LogSender, std::thread::JoinHandle<()>)> {
    let file = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| anyhow::anyhow!("--log {}: cannot open for appending: {e}", path.display()))?;
    let (tx, rx) = sync_channel::<String>(65_536);
    let path: PathBuf = path.to_path_buf();
    let handle = std::thread::Builder::new().name("sou-log".into()).spawn(move || {
        let mut w = BufWriter::with_capacity(64 * 1024, file);
        let mut last_flush = Instant::now();
        let mut failing = false;
        let report = |r: std::io::Result<()>, failing: &mut bool| match r {
            Ok(()) => {
                if *failing {
                    tracing::info!("--log {}: writing again", path.display());
                }
                *failing = false;
            }
            Err(e) => {
                hub.log_error();
                if !*failing {
                    tracing::error!("--log {}: write failed: {e} (samples are still published)", path.display());
                }
                *failing = true;
            }
        };
        // The thread drains the queue every POLL instead of blocking on it: a sender then never has a
        // sleeping thread to wake (one futex call and a context switch per line at 1,200 lines/s,
        // measured as a share of the bridge's CPU), and a line waits at most POLL in memory.
        'run: loop {
            loop {
                match rx.try_recv() {
                    Ok(line) => {
                        let r = w.write_all(line.as_bytes()).and_then(|_| w.write_all(b"\n"));
                        report(r, &mut failing);
                    }
                    Err(TryRecvError::Empty) => break,
                    Err(TryRecvError::Disconnected) => break 'run,
                }
            }
            if last_flush.elapsed() >= FLUSH_EVERY {
                report(w.flush(), &mut failing);
                last_flush = Instant::now();
            }
            std::thread::sleep(POLL);
        }
        report(w.flush(), &mut failing);
    })?;
    Ok((LogSender { tx }, handle))
}

#[cfg(test)]
#[allow(clippy::approx_constant, reason = "0.70711 is a five-decimal wire value, not an approximation of 1/√2")]
mod tests {
    use super::*;
    use mocap_wire::line::{format_v2, parse_line};

    #[test]
    fn v1_is_written_as_received() {
        let l = parse_line(b"N1,359.99,-12.50,170.25,0.00,90.00,-180.00").unwrap().unwrap();
        assert_eq!(table4_line(&l, 1_700_000_000_123_999), "1700000000123,N1,359.99,-12.50,170.25,0.00,90.00,-180.00");
    }

    #[test]
    fn v2_is_written_as_sou_euler_and_matches_the_thesis_regex() {
        // Identity quaternion: true yaw 0 → reported 180.
        let raw = format_v2("N2", 1, 2, 0, [Some([1.0, 0.0, 0.0, 0.0]), None]);
        let l = parse_line(raw.as_bytes()).unwrap().unwrap();
        assert_eq!(table4_line(&l, 5_000), "5,N2,180.00,0.00,0.00,nan,nan,nan");
        let raw = format_v2("N2", 1, 2, 0, [Some([0.70711, 0.0, 0.0, 0.70711]), Some([1.0, 0.0, 0.0, 0.0])]);
        let l = parse_line(raw.as_bytes()).unwrap().unwrap();
        let t4 = table4_line(&l, 5_000);
        assert_eq!(t4, "5,N2,270.00,0.00,0.00,180.00,0.00,0.00");
    }
}
