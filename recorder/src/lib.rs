//! `mocap-record`: lossless session recording over lossy links.
//!
//! ```text
//! AdvancedSubscriber (recovery)  ──► on_sample: decode, account (account.rs) ──► writer thread
//!   mocap/<rig>/sou/*                  per (rig, SOU, epoch) sequence numbers       samples.mcap + raw.csv
//! gap filler (every 0.5 s) ──► bridge history queryable for missing ranges ──┘   (files.rs)
//! control queryable mocap/<rig>/recorder/<name>/control: start <session> | stop | mark <text> | status
//! ```
//!
//! A session starts at the bridge's own sequence numbers at the moment of `start` (read from its
//! status queryable), so it begins exactly where it was asked to, whatever Zenoh delivers first;
//! it ends at the bridge's sequence numbers at `stop`. In between, every gap is fetched from the
//! bridge's history, and only samples the bridge no longer holds are recorded as lost, by range.

pub mod account;
pub mod files;
pub mod meta;
pub mod verify;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use mocap_wire::{decode, keys, SeqRange, SouSample};
use serde_json::json;
use tokio_util::sync::CancellationToken;
use zenoh_ext::{AdvancedSubscriberBuilderExt, RecoveryConfig};

use account::{Offer, Stream, StreamId};
use files::SessionWriter;
use meta::{now_us, utc, Annotation, SessionMeta, StreamCounts, SESSION_FORMAT};

#[derive(Debug, Clone)]
pub struct RecorderConfig {
    pub out: PathBuf,
    /// This recorder's name (its control key).
    pub name: String,
    pub rigs: Vec<String>,
    /// Key expressions to record (default: `mocap/<rig>/sou/*` for each rig).
    pub keys: Vec<String>,
    /// Start this session at once.
    pub start: Option<String>,
    pub body: serde_json::Value,
    /// How long a stop waits for missing samples before declaring them lost.
    pub stop_timeout: Duration,
    /// How long a gap may stay open before it is fetched explicitly.
    pub gap_grace: Duration,
}

/// What a stopped session amounted to.
#[derive(Debug, Clone)]
pub struct Stopped {
    pub dir: PathBuf,
    pub meta: SessionMeta,
    pub summary: String,
}

enum WriterMsg {
    Sample { key: String, rig: String, sample: Box<SouSample>, payload: Vec<u8> },
    Finish(std::sync::mpsc::SyncSender<anyhow::Result<()>>),
}

/// A bridge's epoch and each SOU's next sequence number, from its status.
type Snapshot = (u64, BTreeMap<String, u64>);

struct Active {
    dir: PathBuf,
    meta: SessionMeta,
    streams: BTreeMap<StreamId, Stream>,
    /// Per rig: the bridge's epoch and each SOU's next seq at the start, if the bridge answered.
    start_snapshot: BTreeMap<String, Option<Snapshot>>,
    writer: std::sync::mpsc::SyncSender<WriterMsg>,
    writer_thread: Option<std::thread::JoinHandle<()>>,
    /// The writer's first error: the session is being failed.
    write_error: Arc<Mutex<Option<String>>>,
    last_save: Instant,
    stopping: bool,
}

#[derive(Default)]
struct State {
    active: Option<Active>,
    undecodable: u64,
    warned_undecodable: Option<Instant>,
}

type Shared = Arc<Mutex<State>>;

fn lock(s: &Shared) -> std::sync::MutexGuard<'_, State> {
    s.lock().unwrap_or_else(|p| p.into_inner())
}

/// The rig of a key `mocap/<rig>/…`.
fn rig_of(key: &str) -> String {
    key.split('/').nth(1).unwrap_or("").to_string()
}

/// Runs the recorder until `shutdown`; a running session is stopped cleanly first.
pub async fn run(config: RecorderConfig, session: zenoh::Session, shutdown: CancellationToken) -> anyhow::Result<Vec<Stopped>> {
    keys::check_chunk("--recorder", &config.name).map_err(anyhow::Error::msg)?;
    for r in &config.rigs {
        keys::check_chunk("--rig", r).map_err(anyhow::Error::msg)?;
    }
    std::fs::create_dir_all(&config.out).with_context(|| format!("--out {}", config.out.display()))?;
    let mut sub_keys = config.keys.clone();
    if sub_keys.is_empty() {
        sub_keys = config.rigs.iter().map(|r| keys::sou_all(r)).collect();
    }
    anyhow::ensure!(!sub_keys.is_empty(), "nothing to record: give --rig or --key");
    let state: Shared = Default::default();
    let config = Arc::new(config);
    let mut subs = Vec::new();
    for k in &sub_keys {
        let (st, cfg) = (state.clone(), config.clone());
        let sub = session
            .declare_subscriber(k.clone())
            .recovery(RecoveryConfig::default().heartbeat())
            .callback(move |s| {
                let key = s.key_expr().as_str().to_string();
                on_sample(&st, &cfg, &key, &s.payload().to_bytes());
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribing to {k}: {e}"))?;
        subs.push(sub);
    }
    // Control keys: one per rig we know by name.
    let mut control_rigs: Vec<String> = config.rigs.clone();
    for k in &config.keys {
        let r = rig_of(k);
        if !r.is_empty() && !r.contains('*') && !control_rigs.contains(&r) {
            control_rigs.push(r);
        }
    }
    if control_rigs.is_empty() {
        control_rigs.push("*".into());
    }
    let mut stopped = Vec::new();
    let (cmd_tx, mut cmd_rx) = tokio::sync::mpsc::channel::<(String, tokio::sync::oneshot::Sender<serde_json::Value>)>(16);
    let tasks = tokio_util::task::TaskTracker::new();
    for r in &control_rigs {
        let key = keys::recorder_control(r, &config.name);
        let q = session.declare_queryable(key.clone()).await.map_err(|e| anyhow::anyhow!("declaring {key}: {e}"))?;
        let (tx, sd) = (cmd_tx.clone(), shutdown.clone());
        tasks.spawn(async move {
            loop {
                tokio::select! {
                    _ = sd.cancelled() => break,
                    q = q.recv_async() => {
                        let Ok(query) = q else { break };
                        let text = query.payload().and_then(|p| p.try_to_string().ok().map(|s| s.trim().to_string())).unwrap_or_default();
                        let (rtx, rrx) = tokio::sync::oneshot::channel();
                        if tx.send((text, rtx)).await.is_err() { break; }
                        let reply = rrx.await.unwrap_or_else(|_| json!({"ok": false, "error": "recorder stopping"}));
                        let ok = reply["ok"].as_bool().unwrap_or(false);
                        let body = reply.to_string();
                        let _ = if ok { query.reply(query.key_expr().clone(), body).await } else { query.reply_err(body).await };
                    }
                }
            }
        });
    }
    drop(cmd_tx);
    tracing::info!("mocap-record {:?}: recording {:?} into {}; control {:?}", config.name, sub_keys, config.out.display(),
        control_rigs.iter().map(|r| keys::recorder_control(r, &config.name)).collect::<Vec<_>>());
    if let Some(name) = &config.start {
        let r = start(&state, &config, &session, name).await;
        if !r["ok"].as_bool().unwrap_or(false) {
            anyhow::bail!("cannot start session {name:?}: {}", r["error"]);
        }
    }
    let mut tick = tokio::time::interval(Duration::from_millis(500));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => break,
            cmd = cmd_rx.recv() => {
                let Some((text, reply)) = cmd else { break };
                let (r, s) = command(&state, &config, &session, &text).await;
                if let Some(s) = s { stopped.push(s); }
                let _ = reply.send(r);
            }
            _ = tick.tick() => {
                if let Some(s) = maintain(&state, &config, &session).await {
                    stopped.push(s);
                }
            }
        }
    }
    if lock(&state).active.is_some() {
        match stop(&state, &config, &session).await {
            Ok(s) => stopped.push(s),
            Err(e) => tracing::error!("stopping the session: {e:#}"),
        }
    }
    tasks.close();
    tasks.wait().await;
    for s in subs {
        let _ = s.undeclare().await;
    }
    Ok(stopped)
}

fn on_sample(state: &Shared, _config: &RecorderConfig, key: &str, payload: &[u8]) {
    let sample = match decode::<SouSample>(payload) {
        Ok(s) => s,
        Err(e) => {
            let mut g = lock(state);
            g.undecodable += 1;
            if let Some(a) = &mut g.active {
                a.meta.undecodable += 1;
            }
            if g.warned_undecodable.is_none_or(|t| t.elapsed() > Duration::from_secs(5)) {
                tracing::warn!("{key}: undecodable payload ({e}); not recorded ({} so far)", g.undecodable);
                g.warned_undecodable = Some(Instant::now());
            }
            return;
        }
    };
    let mut g = lock(state);
    if let Some(a) = &mut g.active {
        accept(a, key, sample, payload.to_vec());
    }
}

/// Accounts one sample of the active session and hands it to the writer if it is new.
fn accept(a: &mut Active, key: &str, sample: SouSample, payload: Vec<u8>) {
    let rig = rig_of(key);
    let id = StreamId { rig: rig.clone(), sou: sample.sou.clone(), epoch: sample.epoch };
    if !a.streams.contains_key(&id) {
        let start = match a.start_snapshot.get(&rig) {
            Some(Some((epoch, next))) if *epoch == sample.epoch => next.get(&sample.sou).copied().unwrap_or(0),
            // A bridge run that began after our start: all of it is ours.
            Some(Some(_)) => {
                a.meta.notes.push(format!("{rig}: bridge epoch {} began during the session ({})", sample.epoch, sample.sou));
                0
            }
            // The bridge did not answer at the start: begin at the first sample we see.
            _ => sample.seq,
        };
        a.streams.insert(id.clone(), Stream::new(start));
        if !a.meta.sous.contains(&sample.sou) {
            a.meta.sous.push(sample.sou.clone());
            a.meta.sous.sort();
        }
    }
    let stream = a.streams.get_mut(&id).expect("inserted above");
    if let Offer::Record { .. } = stream.offer(sample.seq, sample.t_us, Instant::now()) {
        let _ = a.writer.send(WriterMsg::Sample { key: key.to_string(), rig, sample: Box::new(sample), payload });
    }
}

async fn command(state: &Shared, config: &RecorderConfig, session: &zenoh::Session, text: &str) -> (serde_json::Value, Option<Stopped>) {
    let (word, rest) = text.split_once(char::is_whitespace).map(|(a, b)| (a, b.trim())).unwrap_or((text, ""));
    match word {
        "start" if !rest.is_empty() => (start(state, config, session, rest).await, None),
        "stop" => match stop(state, config, session).await {
            Ok(s) => {
                let (received, recovered, lost) = s.meta.totals();
                let r = json!({"ok": true, "session": s.meta.name, "dir": s.dir, "received": received,
                    "recovered": recovered, "lost": lost, "summary": s.summary});
                (r, Some(s))
            }
            Err(e) => (json!({"ok": false, "error": format!("{e:#}")}), None),
        },
        "mark" if !rest.is_empty() => {
            let mut g = lock(state);
            match &mut g.active {
                Some(a) => {
                    let t = now_us();
                    a.meta.annotations.push(Annotation { t_us: t, utc: utc(t), text: rest.to_string() });
                    (json!({"ok": true, "session": a.meta.name, "t_us": t}), None)
                }
                None => (json!({"ok": false, "error": "no session is recording"}), None),
            }
        }
        "status" => (status(state, config), None),
        _ => (json!({"ok": false, "error": format!("unknown command {text:?}; expected: start <session> | stop | mark <text> | status")}), None),
    }
}

fn status(state: &Shared, config: &RecorderConfig) -> serde_json::Value {
    let g = lock(state);
    match &g.active {
        Some(a) => json!({"ok": true, "recorder": config.name, "recording": true, "session": a.meta.name,
            "dir": a.dir, "start_utc": a.meta.start_utc, "streams": counts(a), "annotations": a.meta.annotations.len(),
            "undecodable": a.meta.undecodable}),
        None => json!({"ok": true, "recorder": config.name, "recording": false, "undecodable": g.undecodable}),
    }
}

fn counts(a: &Active) -> Vec<StreamCounts> {
    a.streams
        .iter()
        .map(|(id, s)| StreamCounts {
            rig: id.rig.clone(),
            sou: id.sou.clone(),
            epoch: id.epoch,
            first_seq: s.start,
            last_seq: s.end.or(s.highest()),
            received: s.received,
            recovered: s.recovered,
            lost: s.lost_count(),
            lost_ranges: s.lost.clone(),
            duplicates: s.duplicates,
        })
        .collect()
}

/// Creates a session directory whose name does not exist yet (never overwrite a session):
/// `name`, then `name-2`, `name-3`… Any error other than "exists" (permission denied, read-only or
/// full disk, not a directory) is returned, naming the path.
fn fresh_dir(out: &Path, name: &str) -> anyhow::Result<(String, PathBuf)> {
    for n in 1..=10_000 {
        let candidate = if n == 1 { name.to_string() } else { format!("{name}-{n}") };
        let dir = out.join(&candidate);
        match std::fs::create_dir(&dir) {
            Ok(()) => return Ok((candidate, dir)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(anyhow::anyhow!("cannot create the session directory {}: {e}", dir.display())),
        }
    }
    anyhow::bail!("{}: 10000 sessions named {name:?} already exist", out.display())
}

async fn bridge_status(session: &zenoh::Session, rig: &str) -> Option<serde_json::Value> {
    let replies = session.get(keys::bridge_status(rig)).timeout(Duration::from_secs(2)).await.ok()?;
    let reply = replies.recv_async().await.ok()?;
    serde_json::from_slice(&reply.result().ok()?.payload().to_bytes()).ok()
}

fn snapshot_of(status: &serde_json::Value) -> Option<Snapshot> {
    let epoch = status["epoch"].as_u64()?;
    let next = status["sous"]
        .as_array()?
        .iter()
        .filter_map(|s| Some((s["sou"].as_str()?.to_string(), s["next_seq"].as_u64()?)))
        .collect();
    Some((epoch, next))
}

async fn start(state: &Shared, config: &RecorderConfig, session: &zenoh::Session, name: &str) -> serde_json::Value {
    if let Err(e) = keys::check_chunk("session name", name) {
        return json!({"ok": false, "error": e});
    }
    if let Some(a) = &lock(state).active {
        return json!({"ok": false, "error": format!("already recording session {:?}; stop it first", a.meta.name)});
    }
    // The bridges' sequence numbers now are where the session starts.
    let rigs: Vec<String> = config.rigs.iter().cloned().chain(config.keys.iter().map(|k| rig_of(k))).filter(|r| !r.contains('*')).collect();
    let mut snapshot = BTreeMap::new();
    let mut bridge = BTreeMap::new();
    let mut notes = Vec::new();
    for rig in &rigs {
        let st = bridge_status(session, rig).await;
        if st.is_none() {
            notes.push(format!("{rig}: no bridge answered its status query at the start; streams start at the first sample received"));
        }
        snapshot.insert(rig.clone(), st.as_ref().and_then(snapshot_of));
        bridge.insert(rig.clone(), st.unwrap_or(serde_json::Value::Null));
    }
    let (actual, dir) = match fresh_dir(&config.out, name) {
        Ok(x) => x,
        Err(e) => return json!({"ok": false, "error": format!("{e:#}")}),
    };
    let rig_count = rigs.len().max(1);
    let mut writer = match SessionWriter::create(&dir, rig_count) {
        Ok(w) => w,
        Err(e) => return json!({"ok": false, "error": format!("{e:#}")}),
    };
    let t = now_us();
    let meta = SessionMeta {
        format: SESSION_FORMAT,
        name: actual.clone(),
        recorder: config.name.clone(),
        status: "recording".into(),
        rigs: rigs.clone(),
        keys: if config.keys.is_empty() { config.rigs.iter().map(|r| keys::sou_all(r)).collect() } else { config.keys.clone() },
        start_utc: utc(t),
        start_us: t,
        stop_utc: None,
        stop_us: None,
        software: format!("mocap-record {}", env!("CARGO_PKG_VERSION")),
        sous: Vec::new(),
        streams: Vec::new(),
        undecodable: 0,
        annotations: Vec::new(),
        bridge_status: bridge,
        body: config.body.clone(),
        notes,
    };
    if let Err(e) = meta.save(&dir) {
        return json!({"ok": false, "error": format!("{e:#}")});
    }
    let (tx, rx) = std::sync::mpsc::sync_channel::<WriterMsg>(65_536);
    let write_error: Arc<Mutex<Option<String>>> = Default::default();
    let we = write_error.clone();
    let thread = std::thread::Builder::new().name("record-writer".into()).spawn(move || {
        let mut last_flush = Instant::now();
        let mut failed = false;
        let fail = |e: anyhow::Error, failed: &mut bool| {
            if !*failed {
                tracing::error!("{e:#}");
                *we.lock().unwrap_or_else(|p| p.into_inner()) = Some(format!("{e:#}"));
            }
            *failed = true;
        };
        loop {
            match rx.recv_timeout(files::FLUSH_EVERY) {
                Ok(WriterMsg::Sample { key, rig, sample, payload }) => {
                    if !failed {
                        if let Err(e) = writer.write(&key, &rig, &sample, &payload) {
                            fail(e, &mut failed);
                        }
                    }
                }
                Ok(WriterMsg::Finish(reply)) => {
                    let r = if failed { Err(anyhow::anyhow!("the session failed earlier")) } else { writer.finish() };
                    let _ = reply.send(r);
                    return;
                }
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                    let _ = writer.finish();
                    return;
                }
            }
            if !failed && last_flush.elapsed() >= files::FLUSH_EVERY {
                if let Err(e) = writer.flush() {
                    fail(e, &mut failed);
                }
                last_flush = Instant::now();
            }
        }
    });
    let thread = match thread {
        Ok(t) => t,
        Err(e) => return json!({"ok": false, "error": format!("cannot start the writer: {e}")}),
    };
    tracing::info!("session {actual:?} started in {}", dir.display());
    lock(state).active = Some(Active {
        dir: dir.clone(),
        meta,
        streams: BTreeMap::new(),
        start_snapshot: snapshot,
        writer: tx,
        writer_thread: Some(thread),
        write_error,
        last_save: Instant::now(),
        stopping: false,
    });
    json!({"ok": true, "session": actual, "dir": dir})
}

/// Periodic work: fill gaps, save the metadata, fail the session on a write error.
async fn maintain(state: &Shared, config: &RecorderConfig, session: &zenoh::Session) -> Option<Stopped> {
    let failed = {
        let mut g = lock(state);
        let a = g.active.as_mut()?;
        if a.stopping {
            return None;
        }
        let err = a.write_error.lock().unwrap_or_else(|p| p.into_inner()).clone();
        if err.is_none() && a.last_save.elapsed() > Duration::from_secs(5) {
            a.meta.streams = counts(a);
            if let Err(e) = a.meta.save(&a.dir) {
                tracing::warn!("{e:#}");
            }
            a.last_save = Instant::now();
        }
        err
    };
    if let Some(e) = failed {
        return Some(fail(state, &e));
    }
    fill_gaps(state, config, session, false).await;
    None
}

/// Closes a session whose files cannot be written: everything written so far stays valid.
fn fail(state: &Shared, error: &str) -> Stopped {
    let mut a = lock(state).active.take().expect("active session");
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    let _ = a.writer.send(WriterMsg::Finish(tx));
    let _ = rx.recv_timeout(Duration::from_secs(10));
    if let Some(t) = a.writer_thread.take() {
        let _ = t.join();
    }
    let t = now_us();
    a.meta.status = format!("failed: {error}");
    a.meta.stop_us = Some(t);
    a.meta.stop_utc = Some(utc(t));
    a.meta.streams = counts(&a);
    if let Err(e) = a.meta.save(&a.dir) {
        tracing::error!("cannot even write the session's metadata: {e:#}");
    }
    tracing::error!("session {:?} closed after a write error: {error}", a.meta.name);
    Stopped { dir: a.dir, summary: String::new(), meta: a.meta }
}

/// Fetches missing ranges from the bridges' history. With `all`, every gap, however young.
/// Returns whether anything is still missing.
async fn fill_gaps(state: &Shared, config: &RecorderConfig, session: &zenoh::Session, all: bool) -> bool {
    let wanted: Vec<(StreamId, Vec<(u64, u64)>)> = {
        let g = lock(state);
        let Some(a) = &g.active else { return false };
        a.streams
            .iter()
            .filter(|(_, s)| all || s.gap_since.is_some_and(|t| t.elapsed() >= config.gap_grace) || s.end.is_some())
            .map(|(id, s)| (id.clone(), s.missing()))
            .filter(|(_, m)| !m.is_empty())
            .collect()
    };
    if wanted.is_empty() {
        return false;
    }
    let mut statuses: BTreeMap<String, Option<serde_json::Value>> = BTreeMap::new();
    for (id, ranges) in wanted {
        for (from, to) in ranges {
            // Bounded queries: a long outage is fetched in pieces.
            let mut a = from;
            while a <= to {
                let b = to.min(a + 1999);
                let got = fetch(session, &id, a, b).await;
                {
                    let mut g = lock(state);
                    if let Some(act) = &mut g.active {
                        let key = keys::sou(&id.rig, &id.sou);
                        for (sample, payload) in got {
                            accept(act, &key, sample, payload);
                        }
                    }
                }
                a = b + 1;
            }
        }
        // What is still missing: is it gone from the bridge for good?
        let still: Vec<(u64, u64)> = {
            let g = lock(state);
            g.active.as_ref().and_then(|a| a.streams.get(&id)).map(|s| s.missing()).unwrap_or_default()
        };
        if still.is_empty() {
            continue;
        }
        if !statuses.contains_key(&id.rig) {
            statuses.insert(id.rig.clone(), bridge_status(session, &id.rig).await);
        }
        let Some(Some(st)) = statuses.get(&id.rig) else { continue };
        let epoch = st["epoch"].as_u64();
        let first_held = st["sous"]
            .as_array()
            .and_then(|v| v.iter().find(|s| s["sou"] == id.sou.as_str()))
            .and_then(|s| s["history"][0].as_u64());
        let mut g = lock(state);
        let Some(s) = g.active.as_mut().and_then(|a| a.streams.get_mut(&id)) else { continue };
        for (a, b) in still {
            if epoch != Some(id.epoch) {
                s.mark_lost(a, b, "the bridge restarted; the old run's history is gone");
            } else if let Some(first) = first_held {
                if a < first {
                    s.mark_lost(a, b.min(first - 1), "no longer in the bridge's history");
                }
            }
        }
    }
    let g = lock(state);
    g.active.as_ref().is_some_and(|a| a.streams.values().any(|s| !s.missing().is_empty()))
}

async fn fetch(session: &zenoh::Session, id: &StreamId, from: u64, to: u64) -> Vec<(SouSample, Vec<u8>)> {
    let range = SeqRange { epoch: id.epoch, from, to };
    let selector = format!("{}?{}", keys::bridge_history(&id.rig, &id.sou), range.to_parameters());
    let Ok(replies) = session
        .get(selector)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(Duration::from_secs(3))
        .await
    else {
        return Vec::new();
    };
    let mut out = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            let bytes = s.payload().to_bytes().to_vec();
            if let Ok(sample) = decode::<SouSample>(&bytes) {
                if sample.sou == id.sou && sample.epoch == id.epoch {
                    out.push((sample, bytes));
                }
            }
        }
    }
    out
}

/// Stops the active session: settles where it ends, fills every gap it can, closes the files.
async fn stop(state: &Shared, config: &RecorderConfig, session: &zenoh::Session) -> anyhow::Result<Stopped> {
    let rigs: Vec<String> = {
        let mut g = lock(state);
        let a = g.active.as_mut().ok_or_else(|| anyhow::anyhow!("no session is recording"))?;
        a.stopping = true;
        a.meta.rigs.clone()
    };
    let t_stop = now_us();
    let deadline = Instant::now() + config.stop_timeout;
    // Where each stream ends: the bridge's next seq now, minus one.
    for rig in &rigs {
        let mut st = None;
        while st.is_none() && Instant::now() < deadline {
            st = bridge_status(session, rig).await;
            if st.is_none() {
                tokio::time::sleep(Duration::from_millis(300)).await;
            }
        }
        let mut g = lock(state);
        let a = g.active.as_mut().expect("active");
        let snap = st.as_ref().and_then(snapshot_of);
        for (id, s) in a.streams.iter_mut().filter(|(id, _)| &id.rig == rig) {
            match &snap {
                Some((epoch, next)) if *epoch == id.epoch => {
                    let n = next.get(&id.sou).copied().unwrap_or(s.start);
                    s.end = Some(n.saturating_sub(1).max(s.highest().unwrap_or(0)));
                }
                _ => {
                    s.end = s.highest();
                    a.meta.notes.push(format!(
                        "{}/{} epoch {}: the bridge {} at the stop; samples after seq {:?} are unverified",
                        id.rig,
                        id.sou,
                        id.epoch,
                        if st.is_none() { "did not answer" } else { "had restarted" },
                        s.highest()
                    ));
                }
            }
        }
        // Streams the bridge knows but we never received a sample of: all lost unless fetched.
        if let Some((epoch, next)) = &snap {
            let known: Vec<String> = a.streams.keys().filter(|id| &id.rig == rig).map(|id| id.sou.clone()).collect();
            for (sou, &n) in next {
                let start = a.start_snapshot.get(rig).and_then(|s| s.as_ref()).filter(|(e, _)| e == epoch).and_then(|(_, m)| m.get(sou).copied()).unwrap_or(0);
                if !known.contains(sou) && n > start {
                    let mut s = Stream::new(start);
                    s.end = Some(n - 1);
                    a.streams.insert(StreamId { rig: rig.clone(), sou: sou.clone(), epoch: *epoch }, s);
                }
            }
        }
    }
    while fill_gaps(state, config, session, true).await && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    let mut a = lock(state).active.take().expect("active");
    for s in a.streams.values_mut() {
        if let Some(e) = s.end {
            s.mark_lost(s.start, e, "not recovered before the stop timeout (bridge unreachable?)");
        }
    }
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    let _ = a.writer.send(WriterMsg::Finish(tx));
    let finished = tokio::task::spawn_blocking(move || rx.recv_timeout(Duration::from_secs(60))).await;
    if let Some(t) = a.writer_thread.take() {
        let _ = tokio::task::spawn_blocking(move || t.join()).await;
    }
    let write_error = a.write_error.lock().unwrap_or_else(|p| p.into_inner()).clone();
    a.meta.stop_us = Some(t_stop);
    a.meta.stop_utc = Some(utc(t_stop));
    a.meta.streams = counts(&a);
    a.meta.status = match (write_error, finished) {
        (Some(e), _) => format!("failed: {e}"),
        (None, Ok(Ok(Ok(())))) => "stopped".into(),
        (None, Ok(Ok(Err(e)))) => format!("failed: {e:#}"),
        (None, _) => "failed: the writer did not finish".into(),
    };
    // raw.csv in time order, from what the binary log really holds.
    let mut summary = String::new();
    if a.meta.status == "stopped" {
        match files::read_log(&a.dir.join(files::MCAP_FILE)) {
            Ok(log) => match files::rewrite_csvs(&a.dir, &log.samples) {
                Ok(names) => {
                    // The thesis's data summary, computed by the processor from the CSV it reads.
                    for name in &names {
                        if names.len() > 1 {
                            summary.push_str(&format!("{name}:\n"));
                        }
                        match mocap_process::clean_path(&a.dir.join(name), &mocap_process::CleanOptions::default()) {
                            Ok(c) => summary.push_str(&mocap_process::summary::summarize(&c).to_string()),
                            Err(e) => summary.push_str(&format!("(no summary: {e})\n")),
                        }
                    }
                }
                Err(e) => a.meta.status = format!("failed: {e:#}"),
            },
            Err(e) => a.meta.status = format!("failed: {e:#}"),
        }
    }
    a.meta.save(&a.dir)?;
    let (received, recovered, lost) = a.meta.totals();
    tracing::info!("session {:?} {}: received {received}, recovered {recovered}, lost {lost}", a.meta.name, a.meta.status);
    Ok(Stopped { dir: a.dir, meta: a.meta, summary })
}

/// Sends a control command to a recorder and returns its replies (one per recorder that answered).
/// A fresh session may not have learnt the route to the recorder yet, so an unanswered query is
/// repeated for up to `patience` (a command that reached a recorder is always answered).
pub async fn control(
    session: &zenoh::Session,
    rig: &str,
    recorder: &str,
    command: &str,
    patience: Duration,
) -> anyhow::Result<Vec<(bool, serde_json::Value)>> {
    let key = keys::recorder_control(rig, recorder);
    let deadline = Instant::now() + patience;
    loop {
        let replies = session
            .get(key.clone())
            .payload(command.to_string())
            .target(zenoh::query::QueryTarget::All)
            .timeout(Duration::from_secs(60))
            .consolidation(zenoh::query::ConsolidationMode::None)
            .await
            .map_err(|e| anyhow::anyhow!("query {key}: {e}"))?;
        let mut out = Vec::new();
        while let Ok(r) = replies.recv_async().await {
            let (ok, bytes) = match r.result() {
                Ok(s) => (true, s.payload().to_bytes().to_vec()),
                Err(e) => (false, e.payload().to_bytes().to_vec()),
            };
            let v = serde_json::from_slice(&bytes).unwrap_or_else(|_| json!({"raw": String::from_utf8_lossy(&bytes)}));
            out.push((ok, v));
        }
        if !out.is_empty() || Instant::now() >= deadline {
            return Ok(out);
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn session_dirs_are_never_reused_and_errors_are_named() {
        let d = tempfile::tempdir().unwrap();
        assert_eq!(fresh_dir(d.path(), "walk").unwrap().0, "walk");
        assert_eq!(fresh_dir(d.path(), "walk").unwrap().0, "walk-2");
        assert_eq!(fresh_dir(d.path(), "walk").unwrap().0, "walk-3");
        // A file where the output directory should be: a clear error, not a retry loop.
        let file = d.path().join("not-a-dir");
        std::fs::write(&file, "x").unwrap();
        let e = fresh_dir(&file, "walk").unwrap_err().to_string();
        assert!(e.contains("not-a-dir") && e.contains("cannot create"), "{e}");
    }
}
