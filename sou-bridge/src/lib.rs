//! `sou-bridge`: every SOU's serial stream becomes its own Zenoh key.
//!
//! ```text
//!  /dev/ttyUSB* ──► port task (port.rs) ──► Hub (hub.rs) ──┬─► safety log thread (log.rs)
//!   one per port    frame, parse, stamp     seq, history   └─► publishers (publish.rs), put
//!                                                              from the port task: mocap/<rig>/sou/<SOU>
//!                                                              (raw-mode units: also raw/<SOU>)
//!  queryables (serve.rs): mocap/<rig>/bridge/{status,control,history/<SOU>,raw-history/<SOU>}
//!  liveliness: mocap/<rig>/alive/<SOU> while that SOU delivers valid lines
//! ```
//!
//! `run` is the whole bridge; `main.rs` only parses flags and opens the session, so tests and
//! benchmarks call `run` with their own session. `sim` is the SOU simulator behind `sou-sim`.

pub mod clock;
pub mod hub;
pub mod log;
pub mod port;
pub mod publish;
pub mod raw;
pub mod serve;
pub mod sim;
pub mod unitclock;

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use crate::clock::UtcClock;
use crate::hub::Hub;
use crate::port::{Origin, Outputs, PortSettings};
use crate::serve::PortTable;

/// The Zenoh version this build is pinned to (Cargo.toml: `zenoh = "=1.10.2"`).
pub const ZENOH_VERSION: &str = "1.10.2";

/// How long a Zenoh `Block` message (a reply to a query, a declaration) may wait for room on a
/// stalled link before Zenoh closes that link, unless configured otherwise (Zenoh's own default
/// is 5 s). A reply carries its query's `Block`, so each reply to a querier that stopped reading
/// waits this long, and with it every other query the bridge's two query threads (`sou-serve`)
/// would answer meanwhile. It once bounded a worse wait: zenoh-ext's cache answered inside a
/// lock every put of its stream took, so the port task putting waited as long as the reply, and
/// with 5 s a recovery query from a stalled querier cost every unit 630–670 frames (a pty holds
/// 1.7 s of raw-mode frames; `recorder::cache_queries_over_a_stalled_link_never_stall_a_port`).
/// The bridge now answers cache queries itself (publish.rs) and no put waits for a reply; what a
/// port task can still wait this long for is a declaration on a link already stalled (lib.rs, `run`).
pub const STALLED_LINK_WAIT: Duration = Duration::from_millis(500);

/// The Zenoh key of that wait, in microseconds.
const WAIT_BEFORE_CLOSE: &str = "transport/link/tx/queue/congestion_control/block/wait_before_close";

/// Zenoh's default for it (µs).
const ZENOH_WAIT_BEFORE_CLOSE_US: u64 = 5_000_000;

/// Sets the bridge's bound on how long a `Block` message waits on a stalled link: `wait` if given
/// (`--stalled-link-ms`), else [`STALLED_LINK_WAIT`] unless the configuration (a `--config` file)
/// already sets a value of its own.
pub fn bound_stalled_link_wait(config: &mut zenoh::Config, wait: Option<Duration>) -> anyhow::Result<()> {
    let current: Option<u64> = config.get_json(WAIT_BEFORE_CLOSE).ok().and_then(|v| v.trim().parse().ok());
    let us = match (wait, current) {
        (Some(w), _) => w.as_micros() as u64,
        (None, Some(own)) if own != ZENOH_WAIT_BEFORE_CLOSE_US => {
            tracing::info!("Zenoh {WAIT_BEFORE_CLOSE} = {own} µs, from the config file");
            return Ok(());
        }
        (None, _) => STALLED_LINK_WAIT.as_micros() as u64,
    };
    config.insert_json5(WAIT_BEFORE_CLOSE, &us.to_string()).map_err(|e| anyhow::anyhow!("Zenoh option {WAIT_BEFORE_CLOSE} = {us}: {e}"))
}

/// The default port globs: USB serial adapters (CH340/FTDI) and CDC-ACM boards.
pub const DEFAULT_PORTS: [&str; 2] = ["/dev/ttyUSB*", "/dev/ttyACM*"];

#[derive(Debug, Clone)]
pub struct BridgeConfig {
    pub rig: String,
    /// Port paths or shell globs, each optionally with its own baud rate: `PATH@BAUD`.
    pub ports: Vec<String>,
    /// The baud rate of ports given without one.
    pub baud: u32,
    pub rescan: Duration,
    pub log: Option<PathBuf>,
    /// Zenoh cache per SOU, in samples.
    pub cache_samples: usize,
    pub heartbeat: Duration,
    /// How long the history queryable keeps samples, and its cap per SOU.
    pub history_for: Duration,
    pub history_max: usize,
    pub silence: Duration,
    pub no_data_after: Duration,
    /// Per-sensor calibration of raw-mode units (JSON; reloadable by `calibration reload`).
    pub calibration: Option<PathBuf>,
}

impl BridgeConfig {
    pub fn new(rig: &str) -> Self {
        BridgeConfig {
            rig: rig.to_string(),
            ports: DEFAULT_PORTS.iter().map(|s| s.to_string()).collect(),
            baud: 115_200,
            rescan: Duration::from_secs(2),
            log: None,
            cache_samples: 60 * 120,
            heartbeat: Duration::from_millis(500),
            history_for: Duration::from_secs(300),
            history_max: 300 * 250,
            silence: Duration::from_secs(3),
            no_data_after: Duration::from_secs(10),
            calibration: None,
        }
    }
}

fn is_glob(s: &str) -> bool {
    s.contains(['*', '?', '['])
}

/// Splits a `--port` value into its path or glob and its own baud rate: `/dev/sou/raw-*@500000`.
/// (Only a trailing `@` followed by digits is a baud rate; any other `@` is part of the path.)
pub fn port_spec(s: &str) -> Result<(String, Option<u32>), String> {
    match s.rsplit_once('@') {
        Some((path, baud)) if !baud.is_empty() && baud.bytes().all(|b| b.is_ascii_digit()) => {
            let b: u32 = baud.parse().map_err(|_| format!("--port {s:?}: baud rate {baud} is too large"))?;
            if !(300..=4_000_000).contains(&b) {
                return Err(format!("--port {s:?}: baud rate {b} is outside 300–4000000"));
            }
            if path.is_empty() {
                return Err(format!("--port {s:?}: no path before @{b}"));
            }
            Ok((path.to_string(), Some(b)))
        }
        _ => Ok((s.to_string(), None)),
    }
}

/// Runs the bridge until `shutdown` is cancelled, then flushes the log and undeclares everything.
pub async fn run(config: BridgeConfig, session: zenoh::Session, shutdown: CancellationToken) -> anyhow::Result<()> {
    mocap_wire::keys::check_chunk("--rig", &config.rig).map_err(anyhow::Error::msg)?;
    let mut specs = Vec::new();
    for spec in &config.ports {
        let (p, baud) = port_spec(spec).map_err(anyhow::Error::msg)?;
        if is_glob(&p) {
            glob::Pattern::new(&p).map_err(|e| anyhow::anyhow!("--port {p:?}: bad glob: {e}"))?;
        }
        specs.push((p, baud));
    }
    // One name, one node: refuse to start when another bridge already holds this rig's control key
    // (its liveliness token answers), before opening a port or declaring anything; then hold the token.
    let claim = mocap_node::one_node::claim(
        &session,
        "bridge",
        &mocap_wire::keys::bridge_control(&config.rig),
        Some(&mocap_wire::keys::bridge_status(&config.rig)),
    )
    .await?;
    let hub = Arc::new(Hub::new(config.rig.clone(), UtcClock::new(), config.history_for, config.history_max));
    let (log, log_thread) = match &config.log {
        Some(path) => {
            let (tx, h) = log::start(path, hub.clone())?;
            (Some(tx), Some(h))
        }
        None => (None, None),
    };
    // Queries are answered on threads of their own, never on the port tasks': a reply waits for
    // room on its querier's link (serve.rs), for up to Zenoh's `wait_before_close` (the bridge's
    // `STALLED_LINK_WAIT`) when that link stalls, and a port task behind it on the same thread
    // would stop reading its unit.
    let serving = ServeRuntime::new()?;
    let on = serving.handle();
    let publishers = publish::Publishers::new(
        session.clone(),
        hub.clone(),
        publish::PublishSettings { cache_samples: config.cache_samples, heartbeat: config.heartbeat, serve: on.clone() },
    );
    let calibration = Arc::new(raw::CalibrationStore::open(config.calibration.clone())?);
    let out = Outputs { publish: publishers.clone(), log, calibration: calibration.clone() };
    let ports: PortTable = Default::default();
    let tasks = tokio_util::task::TaskTracker::new();
    // The port tasks run on Zenoh's transmit runtime (`tx`, one thread unless `ZENOH_RUNTIME`
    // says otherwise): a put there schedules Zenoh's link writer on the same thread instead of
    // waking a writer thread, and the writer then sends what several puts batched (publish.rs: a
    // sixth of the bridge's CPU). Safe because nothing a port task does waits on another thread
    // for long: no reply is sent from it (queries are answered on `sou-serve`), its puts are
    // `Drop` and no lock it takes is held across a reply. What it can still wait for is a Zenoh
    // declaration (a SOU's liveliness token, a stream's publisher, at most once per unit
    // connecting) on a link already stalled, up to `STALLED_LINK_WAIT`, and a full safety log
    // queue (log.rs, `block_in_place`).
    let transmit: tokio::runtime::Handle = (*zenoh_runtime::ZRuntime::TX).clone();
    tasks.spawn_on(serve::serve_status(session.clone(), hub.clone(), shutdown.clone()), &on);
    tasks.spawn_on(serve::serve_control(session.clone(), hub.clone(), ports.clone(), calibration.clone(), shutdown.clone()), &on);
    tasks.spawn_on(serve::serve_history(session.clone(), hub.clone(), hub::StreamKind::Sou, shutdown.clone()), &on);
    tasks.spawn_on(serve::serve_history(session.clone(), hub.clone(), hub::StreamKind::Raw, shutdown.clone()), &on);
    tasks.spawn_on(serve::watch_connections(session.clone(), hub.clone(), shutdown.clone()), &on);
    tracing::info!("sou-bridge {} rig {:?} epoch {} ports {:?}", env!("CARGO_PKG_VERSION"), config.rig, hub.epoch(), config.ports);
    let settings = PortSettings { baud: config.baud, silence: config.silence, no_data_after: config.no_data_after };
    let mut scan = tokio::time::interval(config.rescan);
    let mut warned_empty = false;
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => break,
            _ = scan.tick() => {}
        }
        let wanted = expand(&specs);
        let mut table = ports.lock().unwrap_or_else(|p| p.into_inner());
        table.retain(|_, tx| !tx.is_closed());
        if table.is_empty() && wanted.is_empty() && !warned_empty {
            tracing::warn!("no serial port matches {:?} yet; rescanning every {:?}", config.ports, config.rescan);
            warned_empty = true;
        }
        for (path, origin, baud) in wanted {
            if table.contains_key(&path) {
                continue;
            }
            let mut settings = settings.clone();
            settings.baud = baud.unwrap_or(config.baud);
            warned_empty = false;
            let (tx, rx) = mpsc::channel(4);
            table.insert(path.clone(), tx);
            tasks.spawn_on(
                port::run_port(path, origin, settings, hub.clone(), session.clone(), out.clone(), rx, shutdown.clone()),
                &transmit,
            );
        }
    }
    tasks.close();
    tasks.wait().await;
    drop(out);
    drop(ports);
    publishers.close();
    let _ = tokio::task::spawn_blocking(move || {
        if let Some(h) = log_thread {
            let _ = h.join();
        }
    })
    .await;
    drop(claim);
    tracing::info!("sou-bridge stopped");
    Ok(())
}

/// The runtime the bridge's queryables are served on (two threads, `sou-serve`), apart from the
/// port tasks'; shut down without waiting when the bridge stops (its tasks have ended by then).
/// The price of two threads: while replies to a querier on a stalled link wait (up to
/// `STALLED_LINK_WAIT`, then Zenoh closes that link), a query from elsewhere may wait as long for
/// its answer.
struct ServeRuntime {
    rt: Option<tokio::runtime::Runtime>,
    handle: tokio::runtime::Handle,
}

impl ServeRuntime {
    fn new() -> anyhow::Result<Self> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("sou-serve")
            .enable_all()
            .build()
            .map_err(|e| anyhow::anyhow!("cannot start the threads that answer queries: {e}"))?;
        let handle = rt.handle().clone();
        Ok(ServeRuntime { rt: Some(rt), handle })
    }

    fn handle(&self) -> tokio::runtime::Handle {
        self.handle.clone()
    }
}

impl Drop for ServeRuntime {
    fn drop(&mut self) {
        // Dropped normally, a runtime waits for its threads, which a task of another may not do.
        if let Some(rt) = self.rt.take() {
            rt.shutdown_background();
        }
    }
}

/// The ports the configuration names now: explicit paths always, glob matches that exist; each
/// with its own baud rate if its `--port` gave one (the first pattern naming a path decides).
fn expand(patterns: &[(String, Option<u32>)]) -> Vec<(PathBuf, Origin, Option<u32>)> {
    let mut seen = BTreeSet::new();
    let mut out = Vec::new();
    for (p, baud) in patterns {
        if is_glob(p) {
            for path in glob::glob(p).into_iter().flatten().flatten() {
                if seen.insert(path.clone()) {
                    out.push((path, Origin::Glob, *baud));
                }
            }
        } else {
            let path = PathBuf::from(p);
            if seen.insert(path.clone()) {
                out.push((path, Origin::Explicit, *baud));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stalled_link_is_closed_after_half_a_second_unless_configured() {
        let wait = |c: &zenoh::Config| c.get_json(WAIT_BEFORE_CLOSE).unwrap().trim().parse::<u64>().unwrap();
        let mut c = zenoh::Config::default();
        assert_eq!(wait(&c), ZENOH_WAIT_BEFORE_CLOSE_US, "Zenoh's own default changed: revisit STALLED_LINK_WAIT");
        bound_stalled_link_wait(&mut c, None).unwrap();
        assert_eq!(wait(&c), 500_000);
        // A config file's own value stays; the flag overrides it.
        let mut c = zenoh::Config::default();
        c.insert_json5(WAIT_BEFORE_CLOSE, "2000000").unwrap();
        bound_stalled_link_wait(&mut c, None).unwrap();
        assert_eq!(wait(&c), 2_000_000);
        bound_stalled_link_wait(&mut c, Some(Duration::from_millis(250))).unwrap();
        assert_eq!(wait(&c), 250_000);
    }

    #[test]
    fn ports_carry_their_own_baud_rate() {
        assert_eq!(port_spec("/dev/sou/*"), Ok(("/dev/sou/*".into(), None)));
        assert_eq!(port_spec("/dev/sou/raw-*@500000"), Ok(("/dev/sou/raw-*".into(), Some(500_000))));
        assert_eq!(port_spec("/dev/serial/by-id/usb-FTDI@x"), Ok(("/dev/serial/by-id/usb-FTDI@x".into(), None)));
        for bad in ["/dev/x@12", "/dev/x@99999999999", "@115200"] {
            assert!(port_spec(bad).is_err(), "{bad}");
        }
    }
}
