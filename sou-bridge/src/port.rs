//! One task per serial port: where an SOU's bytes are read, framed, parsed and time-stamped.
//!
//! The task opens the port, decodes lines with [`SouLineCodec`], stamps each at arrival (the
//! moment the read that completed it returned, [`ReadStamp`]), hands
//! accepted lines to the [`Hub`] and then to the log and the publishers (publish.rs). When the port vanishes
//! (read returns 0 or fails) it closes, drops the SOU's liveliness token and reopens with backoff;
//! no other port notices. Bad lines are counted by reason and warned about at most once per reason
//! per [`WARN_EVERY`].

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::StreamExt;
use mocap_wire::{keys, RejectReason, SouLine, SouLineCodec};
use tokio::sync::{mpsc, oneshot};
use tokio_serial::{SerialPort, SerialPortBuilderExt};
use tokio_util::codec::FramedRead;
use tokio_util::sync::CancellationToken;

use crate::hub::Hub;
use crate::hub::StreamKind;
use crate::log::LogSender;
use crate::publish::Publishers;

pub const WARN_EVERY: Duration = Duration::from_secs(5);
const BACKOFF_MIN: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(2);

/// Settings every port task shares.
#[derive(Debug, Clone)]
pub struct PortSettings {
    pub baud: u32,
    /// Drop the SOU's liveliness token after this long without a valid line.
    pub silence: Duration,
    /// Report a port that has sent no valid line for this long.
    pub no_data_after: Duration,
}

/// A command to a port task.
pub enum PortCmd {
    /// Pulse DTR low for 100 ms: resets an Arduino Nano (and restarts its calibration).
    Reset(oneshot::Sender<Result<(), String>>),
}

/// Where accepted samples go, and the calibration raw-mode units are fused with.
#[derive(Clone)]
pub struct Outputs {
    pub publish: Arc<Publishers>,
    pub log: Option<LogSender>,
    pub calibration: Arc<crate::raw::CalibrationStore>,
}

/// Whether a port was named explicitly (retry forever) or matched by a glob (end when it vanishes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    Explicit,
    Glob,
}

struct Warn {
    last: [Option<Instant>; RejectReason::ALL.len()],
    suppressed: [u64; RejectReason::ALL.len()],
}

impl Warn {
    fn new() -> Self {
        Warn { last: [None; RejectReason::ALL.len()], suppressed: [0; RejectReason::ALL.len()] }
    }

    fn reject(&mut self, port: &str, reason: RejectReason, excerpt: &str) {
        let i = reason.index();
        let now = Instant::now();
        if self.last[i].is_some_and(|t| now.duration_since(t) < WARN_EVERY) {
            self.suppressed[i] += 1;
            return;
        }
        let more = std::mem::take(&mut self.suppressed[i]);
        let more = if more > 0 { format!(" (+{more} more since the last warning)") } else { String::new() };
        tracing::warn!("{port}: rejected line ({reason}): {excerpt:?}{more}");
        self.last[i] = Some(now);
    }
}

/// Runs one port until shutdown (or, for a glob match, until its path is gone).
#[allow(clippy::too_many_arguments, reason = "one task's whole context, passed once at spawn")]
pub async fn run_port(
    path: PathBuf,
    origin: Origin,
    settings: PortSettings,
    hub: Arc<Hub>,
    session: zenoh::Session,
    out: Outputs,
    mut cmds: mpsc::Receiver<PortCmd>,
    shutdown: CancellationToken,
) {
    let name = path.display().to_string();
    let mut backoff = BACKOFF_MIN;
    let mut warned_open = false;
    hub.port_opening(&name);
    loop {
        if shutdown.is_cancelled() {
            break;
        }
        if origin == Origin::Glob && !path.exists() {
            tracing::info!("{name}: gone");
            hub.port_gone(&name);
            return;
        }
        match tokio_serial::new(name.clone(), settings.baud).open_native_async() {
            Ok(stream) => {
                backoff = BACKOFF_MIN;
                warned_open = false;
                hub.port_opened(&name);
                tracing::info!("{name}: open at {} baud", settings.baud);
                let why = read_port(&name, stream, &settings, &hub, &session, &out, &mut cmds, &shutdown).await;
                match &why {
                    Some(e) => tracing::warn!("{name}: closed: {e}"),
                    None if !shutdown.is_cancelled() => tracing::warn!("{name}: closed (unplugged?)"),
                    None => {}
                }
                hub.port_closed(&name, why);
            }
            Err(e) => {
                if !warned_open {
                    tracing::warn!("{name}: cannot open: {e}; retrying");
                    warned_open = true;
                }
                hub.port_closed(&name, Some(format!("cannot open: {e}")));
            }
        }
        // Answer commands while waiting, so a reset of an absent port gets a reply.
        let wait = tokio::time::sleep(backoff);
        tokio::pin!(wait);
        loop {
            tokio::select! {
                _ = &mut wait => break,
                _ = shutdown.cancelled() => break,
                Some(cmd) = cmds.recv() => match cmd {
                    PortCmd::Reset(reply) => { let _ = reply.send(Err(format!("{name} is not open"))); }
                },
            }
        }
        backoff = (backoff * 2).min(BACKOFF_MAX);
    }
    hub.port_closed(&name, None);
}

/// Reads one open port until it closes; returns the error that closed it, if any.
#[allow(clippy::too_many_arguments)]
async fn read_port(
    name: &str,
    stream: tokio_serial::SerialStream,
    settings: &PortSettings,
    hub: &Hub,
    session: &zenoh::Session,
    out: &Outputs,
    cmds: &mut mpsc::Receiver<PortCmd>,
    shutdown: &CancellationToken,
) -> Option<String> {
    // 8 KB a read: a bridge that fell behind drains the port's whole backlog at once, so the last
    // frame of the read is fresh and its arrival stays on the unit clock's envelope.
    let mut framed = FramedRead::with_capacity(ReadStamp::new(stream), SouLineCodec::new(), READ_BYTES);
    let mut publish = out.publish.port();
    let mut warn = Warn::new();
    let mut token: Option<zenoh::liveliness::LivelinessToken> = None;
    let opened = Instant::now();
    let mut last_valid: Option<Instant> = None;
    let mut reported_no_data = false;
    let mut tick = tokio::time::interval(Duration::from_millis(250));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    // A raw-mode (v3) unit on this port: its clock, fusion and counters, and the calibration
    // version it was last given.
    let mut raw: Option<(crate::raw::RawUnit, u64)> = None;
    // One wait for the shutdown, not one per frame (each would register with the token).
    let cancelled = shutdown.cancelled();
    tokio::pin!(cancelled);
    loop {
        tokio::select! {
            biased;
            _ = &mut cancelled => return None,
            Some(cmd) = cmds.recv() => match cmd {
                PortCmd::Reset(reply) => {
                    let r = pulse_dtr(&mut framed.get_mut().inner).await.map_err(|e| format!("{name}: cannot toggle DTR: {e}"));
                    if r.is_ok() {
                        tracing::info!("{name}: reset (DTR pulse)");
                    }
                    let _ = reply.send(r);
                }
            },
            item = framed.next() => {
                // The frame arrived when the read holding its last byte returned, not when the
                // frames before it in that read were done with.
                let now = framed.get_ref().at.unwrap_or_else(Instant::now);
                let t_us = hub.clock.at(now);
                match item {
                    None => return None,
                    Some(Err(e)) => return Some(e.to_string()),
                    Some(Ok(SouLine::Sample(line))) => {
                        let sou = line.sou.clone();
                        let log_line = out.log.as_ref().map(|_| crate::log::table4_line(&line, t_us));
                        match hub.accept(name, line, t_us, now) {
                            Ok((sample, payload)) => {
                                last_valid = Some(now);
                                if token.is_none() {
                                    match session.liveliness().declare_token(keys::alive(&hub.rig, &sou)).await {
                                        Ok(t) => token = Some(t),
                                        Err(e) => tracing::warn!("{name}: cannot declare liveliness for {sou}: {e}"),
                                    }
                                    tracing::info!("{name}: delivering SOU {sou}");
                                }
                                if let (Some(log), Some(l)) = (&out.log, log_line) {
                                    log.send(l);
                                }
                                publish.put(StreamKind::Sou, &sample.sou, sample.seq, payload);
                            }
                            Err(reason) => warn.reject(name, reason, &sou),
                        }
                    }
                    Some(Ok(SouLine::Frame(f))) => {
                        let version = out.calibration.version();
                        let (unit, applied) = raw.get_or_insert_with(|| {
                            let mut u = crate::raw::RawUnit::new(&f.sou);
                            u.calibrate(&out.calibration.current());
                            (u, version)
                        });
                        if *applied != version {
                            unit.calibrate(&out.calibration.current());
                            *applied = version;
                        }
                        let p = unit.process(&f, t_us);
                        match hub.accept_raw(name, &f, &p, now) {
                            Ok((sample, sp, rp)) => {
                                last_valid = Some(now);
                                if token.is_none() {
                                    match session.liveliness().declare_token(keys::alive(&hub.rig, &f.sou)).await {
                                        Ok(t) => token = Some(t),
                                        Err(e) => tracing::warn!("{name}: cannot declare liveliness for {}: {e}", f.sou),
                                    }
                                    tracing::info!("{name}: delivering raw-mode SOU {} (fused by VQF on the bridge)", f.sou);
                                }
                                if let Some(log) = &out.log {
                                    log.send(crate::log::table4_sample(&sample));
                                }
                                // The fused sample first: what live viewers wait for.
                                publish.put(StreamKind::Sou, &sample.sou, sample.seq, sp);
                                publish.put(StreamKind::Raw, &sample.sou, sample.seq, rp);
                            }
                            Err(reason) => warn.reject(name, reason, &f.sou),
                        }
                    }
                    Some(Ok(SouLine::Diagnostic(text))) => {
                        hub.diagnostic(name, &text);
                        tracing::info!("{name}: device says: {text}");
                    }
                    Some(Ok(SouLine::Rejected(r))) => {
                        hub.rejected(name, r.reason);
                        warn.reject(name, r.reason, &r.excerpt);
                    }
                }
            }
            _ = tick.tick() => {
                let now = Instant::now();
                if let Some((u, _)) = &raw {
                    hub.set_raw_status(&u.sou, u.status());
                }
                if token.is_some() && last_valid.is_some_and(|t| now.duration_since(t) > settings.silence) {
                    tracing::warn!("{name}: silent for {:?}; dropping its liveliness", settings.silence);
                    token = None;
                }
                if last_valid.is_none() && !reported_no_data && now.duration_since(opened) > settings.no_data_after {
                    tracing::warn!("{name}: no valid SOU line in {:?} (not an SOU, wrong baud rate, or still booting?)", settings.no_data_after);
                    hub.port_no_valid_data(name);
                    reported_no_data = true;
                }
            }
        }
    }
}

/// Bytes a port read may take.
const READ_BYTES: usize = 8192;

/// A reader that notes when each read returned data: the arrival of everything in it.
struct ReadStamp<S> {
    inner: S,
    at: Option<Instant>,
}

impl<S> ReadStamp<S> {
    fn new(inner: S) -> Self {
        ReadStamp { inner, at: None }
    }
}

impl<S: tokio::io::AsyncRead + Unpin> tokio::io::AsyncRead for ReadStamp<S> {
    fn poll_read(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        let me = self.get_mut();
        let before = buf.filled().len();
        let r = std::pin::Pin::new(&mut me.inner).poll_read(cx, buf);
        if matches!(r, std::task::Poll::Ready(Ok(()))) && buf.filled().len() > before {
            me.at = Some(Instant::now());
        }
        r
    }
}

async fn pulse_dtr(port: &mut tokio_serial::SerialStream) -> Result<(), tokio_serial::Error> {
    port.write_data_terminal_ready(false)?;
    tokio::time::sleep(Duration::from_millis(100)).await;
    port.write_data_terminal_ready(true)
}
