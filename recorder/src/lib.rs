//! `mocap-record`: lossless session recording over lossy links.
//!
//! ```text
//! subscriber (live samples)      ──► on_sample: check key, decode, account ──► writer thread
//!   mocap/<rig>/sou/*, raw/*           per (rig, kind, SOU, epoch) seq (account.rs)   samples.mcap + raw.csv
//! gap filler (every 0.5 s) ──► bridge history queryables, paged ──┘               (files.rs)
//! control queryable mocap/<rig>/recorder/<name>/control: start <session> | stop | mark <text> | status
//! status queryable  mocap/<rig>/recorder/<name>/status (read-only)
//! ```
//!
//! Defence in depth, whatever the network's access control lets through: a sample is accepted only
//! on a key this recorder subscribed to and only if the key's SOU is the payload's (else it is
//! refused and counted by reason in session.json); a second sample with a seq already recorded but
//! other bytes is a conflict, counted and listed, never a replacement; control answers only its
//! exact key.
//!
//! A session starts at the bridge's own sequence numbers at the moment of `start` (read from its
//! status queryable), so it begins exactly where it was asked to, whatever Zenoh delivers first;
//! it ends at the bridge's sequence numbers at `stop`. In between, every gap is fetched from the
//! bridge's history, and only samples the bridge no longer holds are recorded as lost, by range.
//!
//! Gaps are filled only from the bridge's history queryable, by the samples' own `seq`, never
//! through zenoh-ext's recovery (which asks the bridge's per-stream caches, a shorter window, by
//! zenoh-ext's sequence numbers). Why it was decided so: zenoh-ext's own cache, which the bridge
//! used until 2026-12-18, answered a query holding a lock that every put on that stream took, and
//! on a congested link (the very moment samples go missing) each recovery query held up the
//! bridge's port behind it. Measured then: 6 raw-mode units into a bridge on a 2-core machine
//! overloaded by the test suite and two busy loops, recorded with recovery, dropped 500–530 frames
//! a unit at the units (their ports unread; 2,000 with Zenoh's 5 s `wait_before_close`), and the
//! fused joints erred 10–48°; without recovery, see the README. The bridge now answers cache
//! queries itself, from the same history and on the same threads as history queries (its
//! publish.rs), so that hazard is gone; the history queryable stays the lossless path (300 s, its
//! `epoch` check, pages with a summary).

pub mod account;
pub mod files;
pub mod meta;
pub mod verify;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use mocap_wire::{decode, keys, RawSample, SeqRange, SouSample};
use serde_json::json;
use tokio_util::sync::CancellationToken;

use account::{fingerprint, Offer, Stream, StreamId};
use files::SessionWriter;
use meta::{now_us, utc, Annotation, SessionMeta, StreamCounts, SESSION_FORMAT};

#[derive(Debug, Clone)]
pub struct RecorderConfig {
    pub out: PathBuf,
    /// This recorder's name (its control key).
    pub name: String,
    pub rigs: Vec<String>,
    /// Key expressions to record (default: `mocap/<rig>/sou/*` and `mocap/<rig>/raw/*` for each rig).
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
    /// `csv`: the SOU sample for raw.csv (None for a raw frame).
    Sample { key: String, rig: String, seq: u64, t_us: u64, csv: Option<Box<SouSample>>, payload: Vec<u8> },
    /// Close every file; the reply carries each CSV's name and its thesis summary.
    Finish(std::sync::mpsc::SyncSender<anyhow::Result<Vec<(String, files::SummaryAcc)>>>),
}

/// A bridge's epoch and each SOU's next sequence number, from its status.
/// A bridge's epoch and, per SOU, its next sequence number and whether it is a raw-mode unit.
type Snapshot = (u64, BTreeMap<String, (u64, bool)>);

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
    warned_conflict: Option<Instant>,
}

#[derive(Default)]
struct State {
    active: Option<Active>,
    undecodable: u64,
    warned_undecodable: Option<Instant>,
    /// Samples refused before accounting, by reason, since the recorder started.
    rejected: BTreeMap<&'static str, u64>,
    warned_rejected: BTreeMap<&'static str, Instant>,
}

/// A decoded sample on its way to accounting.
struct Incoming {
    kind: &'static str,
    sou: String,
    epoch: u64,
    seq: u64,
    t_us: u64,
    /// The SOU sample (for raw.csv); None for a raw frame.
    csv: Option<Box<SouSample>>,
}

/// Why a sample was refused before accounting.
enum Refusal {
    /// The key's SOU (its last chunk) is not the payload's, or the key is neither `sou/` nor `raw/`.
    KeyMismatch(String),
    Undecodable(mocap_wire::DecodeError),
}

/// The default keys of a rig: its SOU samples and its raw frames.
pub fn default_keys(rig: &str) -> [String; 2] {
    [keys::sou_all(rig), keys::raw_all(rig)]
}

/// Decodes a sample by the kind its key names and checks that the key is the payload's SOU.
fn decode_incoming(key: &str, payload: &[u8]) -> Result<Incoming, Refusal> {
    if let Some(k) = keys::sou_of_key(key) {
        let s = decode::<SouSample>(payload).map_err(Refusal::Undecodable)?;
        if s.sou != k {
            return Err(Refusal::KeyMismatch(format!("key {key} carries a sample of SOU {:?}", s.sou)));
        }
        return Ok(Incoming { kind: "sou", sou: s.sou.clone(), epoch: s.epoch, seq: s.seq, t_us: s.t_us, csv: Some(Box::new(s)) });
    }
    if let Some(k) = keys::sou_of_raw_key(key) {
        let s = decode::<RawSample>(payload).map_err(Refusal::Undecodable)?;
        if s.sou != k {
            return Err(Refusal::KeyMismatch(format!("key {key} carries a raw frame of SOU {:?}", s.sou)));
        }
        return Ok(Incoming { kind: "raw", sou: s.sou, epoch: s.epoch, seq: s.seq, t_us: s.t_us, csv: None });
    }
    Err(Refusal::KeyMismatch(format!("key {key} is neither mocap/<rig>/sou/<SOU> nor mocap/<rig>/raw/<SOU>")))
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
        sub_keys = config.rigs.iter().flat_map(|r| default_keys(r)).collect();
    }
    anyhow::ensure!(!sub_keys.is_empty(), "nothing to record: give --rig or --key");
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
    // One name, one node: refuse to start when another recorder already holds one of our control
    // keys (its liveliness token answers), before subscribing or declaring anything; then hold a
    // token on each for as long as we run.
    let mut claims = Vec::new();
    for r in &control_rigs {
        let key = keys::recorder_control(r, &config.name);
        let status = keys::recorder_status(r, &config.name);
        claims.push(mocap_node::one_node::claim(&session, "recorder", &key, Some(&status)).await?);
    }
    let state: Shared = Default::default();
    let config = Arc::new(config);
    let mut subs = Vec::new();
    for k in &sub_keys {
        let st = state.clone();
        let subscribed = zenoh::key_expr::KeyExpr::try_from(k.clone()).map_err(|e| anyhow::anyhow!("--key {k:?}: {e}"))?;
        let sub = session
            .declare_subscriber(k.clone())
            .callback(move |s| {
                on_sample(&st, &subscribed, s.key_expr(), &s.payload().to_bytes());
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribing to {k}: {e}"))?;
        subs.push(sub);
    }
    let mut stopped = Vec::new();
    let (cmd_tx, mut cmd_rx) = tokio::sync::mpsc::channel::<(String, tokio::sync::oneshot::Sender<serde_json::Value>)>(16);
    let tasks = tokio_util::task::TaskTracker::new();
    for r in &control_rigs {
        let key = keys::recorder_control(r, &config.name);
        let q = session.declare_queryable(key.clone()).await.map_err(|e| anyhow::anyhow!("declaring {key}: {e}"))?;
        let skey = keys::recorder_status(r, &config.name);
        let sq = session.declare_queryable(skey.clone()).await.map_err(|e| anyhow::anyhow!("declaring {skey}: {e}"))?;
        let reply_key = zenoh::key_expr::KeyExpr::try_from(skey.clone()).map_err(|e| anyhow::anyhow!("{skey}: {e}"))?;
        let (tx, sd, st, cfg) = (cmd_tx.clone(), shutdown.clone(), state.clone(), config.clone());
        tasks.spawn(async move {
            loop {
                tokio::select! {
                    _ = sd.cancelled() => break,
                    q = sq.recv_async() => {
                        let Ok(query) = q else { break };
                        // On our own key, not the query's: a wildcard query (`recorder/*/status`,
                        // how `ctl --recorder '*'` finds the recorders) learns our name from it.
                        let _ = query.reply(reply_key.clone(), status(&st, &cfg).to_string()).await;
                    }
                    q = q.recv_async() => {
                        let Ok(query) = q else { break };
                        let reply = if query.key_expr().as_str() != key {
                            // A wildcard query reaches every control key it intersects: it carries no command.
                            json!({"ok": false, "error": format!("a command must be sent to exactly {key}, not to {}; nothing done", query.key_expr())})
                        } else {
                            match query.payload().map(|p| p.try_to_string().map(|s| s.trim().to_string())) {
                                Some(Ok(text)) => {
                                    let (rtx, rrx) = tokio::sync::oneshot::channel();
                                    if tx.send((text, rtx)).await.is_err() { break; }
                                    rrx.await.unwrap_or_else(|_| json!({"ok": false, "error": "recorder stopping"}))
                                }
                                Some(Err(_)) => json!({"ok": false, "error": "the command is not UTF-8 text; nothing done"}),
                                None => json!({"ok": false, "error": "no command in the query's payload; expected: start <session> | stop | mark <text> | status"}),
                            }
                        };
                        let ok = reply["ok"].as_bool().unwrap_or(false);
                        let body = reply.to_string();
                        let _ = if ok { query.reply(query.key_expr().clone(), body).await } else { query.reply_err(body).await };
                    }
                }
            }
        });
    }
    drop(cmd_tx);
    tracing::info!(
        "mocap-record {:?}: recording {:?} into {}; control {:?}",
        config.name,
        sub_keys,
        config.out.display(),
        control_rigs.iter().map(|r| keys::recorder_control(r, &config.name)).collect::<Vec<_>>()
    );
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
    drop(claims);
    Ok(stopped)
}

fn on_sample(state: &Shared, subscribed: &zenoh::key_expr::KeyExpr<'_>, key: &zenoh::key_expr::KeyExpr<'_>, payload: &[u8]) {
    let refusal = if !subscribed.includes(key) {
        Err(("key_not_subscribed", format!("key {key} is not within the subscribed {subscribed}")))
    } else {
        match decode_incoming(key.as_str(), payload) {
            Ok(inc) => Ok(inc),
            Err(Refusal::KeyMismatch(why)) => Err(("key_mismatch", why)),
            Err(Refusal::Undecodable(e)) => {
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
        }
    };
    let mut g = lock(state);
    match refusal {
        Ok(inc) => {
            if let Some(a) = &mut g.active {
                accept(a, key.as_str(), inc, payload.to_vec());
            }
        }
        Err((reason, why)) => {
            let n = {
                let c = g.rejected.entry(reason).or_default();
                *c += 1;
                *c
            };
            if let Some(a) = &mut g.active {
                *a.meta.rejected.entry(reason.to_string()).or_default() += 1;
            }
            let now = Instant::now();
            if g.warned_rejected.get(reason).is_none_or(|t| now.duration_since(*t) > Duration::from_secs(5)) {
                tracing::warn!("refused a sample ({reason}): {why}; not recorded ({n} so far)");
                g.warned_rejected.insert(reason, now);
            }
        }
    }
}

/// Accounts one sample of the active session and hands it to the writer if it is new.
fn accept(a: &mut Active, key: &str, inc: Incoming, payload: Vec<u8>) {
    let rig = rig_of(key);
    let id = StreamId { rig: rig.clone(), kind: inc.kind.to_string(), sou: inc.sou.clone(), epoch: inc.epoch };
    if !a.streams.contains_key(&id) {
        let (start, note) = stream_start(&mut a.streams, a.start_snapshot.get(&rig).and_then(|s| s.as_ref()), &id, inc.seq, Instant::now());
        a.meta.notes.extend(note);
        a.streams.insert(id.clone(), Stream::new(start));
        if !a.meta.sous.contains(&inc.sou) {
            a.meta.sous.push(inc.sou.clone());
            a.meta.sous.sort();
        }
    }
    let stream = a.streams.get_mut(&id).expect("inserted above");
    match stream.offer(inc.seq, inc.t_us, Instant::now(), fingerprint(&payload)) {
        Offer::Record { .. } => {
            let _ = a.writer.send(WriterMsg::Sample { key: key.to_string(), rig, seq: inc.seq, t_us: inc.t_us, csv: inc.csv, payload });
        }
        Offer::Conflict => {
            let n = stream.conflicts;
            if a.warned_conflict.is_none_or(|t| t.elapsed() > Duration::from_secs(5)) {
                tracing::warn!("{key}: seq {} arrived again with other bytes (forged or corrupted); the recorded sample is kept, the conflict counted ({n} on this stream)", inc.seq);
                a.warned_conflict = Some(Instant::now());
            }
        }
        Offer::Duplicate | Offer::Outside => {}
    }
}

/// Where a new stream `id` of the session begins, its first sample having `seq`, with `snapshot`
/// the rig's bridge at the start (None: it did not answer); and a note for session.json if any.
/// One seq counter per SOU serves its fused samples and its raw frames alike, so both begin at
/// the same seq.
fn stream_start(
    streams: &mut BTreeMap<StreamId, Stream>,
    snapshot: Option<&Snapshot>,
    id: &StreamId,
    seq: u64,
    now: Instant,
) -> (u64, Option<String>) {
    match snapshot {
        Some((epoch, next)) if *epoch == id.epoch => (next.get(&id.sou).map(|n| n.0).unwrap_or(0), None),
        // A bridge run that began after our start: all of it is ours.
        Some(_) => (0, Some(format!("{}: bridge epoch {} began during the session ({} {})", id.rig, id.epoch, id.kind, id.sou))),
        // The bridge did not answer at the start: begin at the first sample we see of this SOU,
        // whichever of its streams brought it.
        None => match same_sou(streams, id) {
            Some(s) if s.start <= seq => (s.start, None),
            Some(s) => {
                s.lower_start(seq, now);
                (seq, None)
            }
            None => (seq, None),
        },
    }
}

/// The key a stream's samples are published on: `kind` "raw" is a raw-mode unit's frames, anything
/// else its fused samples.
fn stream_key(rig: &str, kind: &str, sou: &str) -> String {
    if kind == "raw" {
        keys::raw(rig, sou)
    } else {
        keys::sou(rig, sou)
    }
}

/// A stream of the same SOU and bridge run as `id` (its other kind), if the session has one.
fn same_sou<'a>(streams: &'a mut BTreeMap<StreamId, Stream>, id: &StreamId) -> Option<&'a mut Stream> {
    streams.iter_mut().find(|(k, _)| k.rig == id.rig && k.sou == id.sou && k.epoch == id.epoch && k.kind != id.kind).map(|(_, s)| s)
}

/// Adds the streams of `rig` the bridge knows at the stop (`snapshot`) but the session never
/// received a sample of, for the keys it records (`sub_keys`), with their whole span missing: to be
/// fetched, else declared lost. Each begins where its SOU's other stream began, else where the
/// bridge was at the start (`at_start`), else at 0.
fn add_unseen(streams: &mut BTreeMap<StreamId, Stream>, rig: &str, snapshot: &Snapshot, at_start: Option<&Snapshot>, sub_keys: &[String]) {
    let (epoch, next) = snapshot;
    for (sou, &(n, raw)) in next {
        let kinds: &[&str] = if raw { &["sou", "raw"] } else { &["sou"] };
        for kind in kinds {
            let key = stream_key(rig, kind, sou);
            let id = StreamId { rig: rig.to_string(), kind: kind.to_string(), sou: sou.clone(), epoch: *epoch };
            if streams.contains_key(&id) || !records(sub_keys, &key) {
                continue;
            }
            let start = same_sou(streams, &id)
                .map(|s| s.start)
                .unwrap_or_else(|| at_start.filter(|(e, _)| e == epoch).and_then(|(_, m)| m.get(sou).map(|x| x.0)).unwrap_or(0));
            if n > start {
                let mut s = Stream::new(start);
                s.end = Some(n - 1);
                streams.insert(id, s);
            }
        }
    }
}

/// Where each SOU of `rig` ends at the stop, per (SOU, epoch), with `snapshot` the bridge's status
/// now (None: it did not answer): its next seq minus one, or further if more arrived. One end per
/// SOU: its fused samples and raw frames share one seq counter, so a raw frame that arrived before
/// its fused sample extends both.
fn sou_ends(streams: &BTreeMap<StreamId, Stream>, rig: &str, snapshot: Option<&Snapshot>) -> BTreeMap<(String, u64), Option<u64>> {
    let mut ends: BTreeMap<(String, u64), Option<u64>> = BTreeMap::new();
    for (id, s) in streams.iter().filter(|(id, _)| id.rig == rig) {
        let end = match snapshot {
            Some((epoch, next)) if *epoch == id.epoch => {
                let n = next.get(&id.sou).map(|n| n.0).unwrap_or(s.start);
                Some(n.saturating_sub(1).max(s.highest().unwrap_or(0)))
            }
            _ => s.highest(),
        };
        let e = ends.entry((id.sou.clone(), id.epoch)).or_default();
        *e = (*e).max(end);
    }
    ends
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
        _ => (
            json!({"ok": false, "error": format!("unknown command {text:?}; expected: start <session> | stop | mark <text> | status")}),
            None,
        ),
    }
}

fn status(state: &Shared, config: &RecorderConfig) -> serde_json::Value {
    let g = lock(state);
    match &g.active {
        Some(a) => json!({"ok": true, "recorder": config.name, "recording": true, "session": a.meta.name,
            "dir": a.dir, "start_utc": a.meta.start_utc, "start_us": a.meta.start_us, "streams": counts(a),
            "annotations": a.meta.annotations.len(), "undecodable": a.meta.undecodable, "rejected": a.meta.rejected}),
        None => json!({"ok": true, "recorder": config.name, "recording": false, "undecodable": g.undecodable, "rejected": g.rejected}),
    }
}

fn counts(a: &Active) -> Vec<StreamCounts> {
    a.streams
        .iter()
        .map(|(id, s)| StreamCounts {
            rig: id.rig.clone(),
            kind: id.kind.clone(),
            sou: id.sou.clone(),
            epoch: id.epoch,
            first_seq: s.start,
            last_seq: s.end.or(s.highest()),
            received: s.received,
            recovered: s.recovered,
            lost: s.lost_count(),
            lost_ranges: s.lost.clone(),
            duplicates: s.duplicates,
            conflicts: s.conflicts,
            conflict_seqs: s.conflict_seqs.clone(),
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

/// How long `start` keeps asking a rig's bridge for its sequence numbers.
const START_STATUS_WAIT: Duration = Duration::from_secs(3);

/// The bridge's status, asked again every `pause` until it answers or `until`.
async fn bridge_status_until(session: &zenoh::Session, rig: &str, until: Instant, pause: Duration) -> Option<serde_json::Value> {
    loop {
        let st = bridge_status(session, rig).await;
        if st.is_some() || Instant::now() >= until {
            return st;
        }
        tokio::time::sleep(pause).await;
    }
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
        .filter_map(|s| Some((s["sou"].as_str()?.to_string(), (s["next_seq"].as_u64()?, s["raw"].as_bool().unwrap_or(false)))))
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
        // A recorder started with its session (`run --name`) may ask before Zenoh has a route to
        // the bridge: ask again for a while before starting at the first samples received.
        let st = bridge_status_until(session, rig, Instant::now() + START_STATUS_WAIT, Duration::from_millis(250)).await;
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
        keys: if config.keys.is_empty() { config.rigs.iter().flat_map(|r| default_keys(r)).collect() } else { config.keys.clone() },
        start_utc: utc(t),
        start_us: t,
        stop_utc: None,
        stop_us: None,
        software: format!("mocap-record {}", env!("CARGO_PKG_VERSION")),
        sous: Vec::new(),
        streams: Vec::new(),
        undecodable: 0,
        rejected: BTreeMap::new(),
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
                Ok(WriterMsg::Sample { key, rig, seq, t_us, csv, payload }) => {
                    if !failed {
                        if let Err(e) = writer.write(&key, &rig, seq, t_us, csv.as_deref(), &payload) {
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
        warned_conflict: None,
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

/// Fetches missing ranges from the bridges' history queryables, a page at a time. With `all`, every
/// gap, however young. What the bridge says it no longer holds (or a bridge that restarted) is
/// declared lost, by range. Returns whether anything is still missing.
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
    for (id, ranges) in wanted {
        let key = stream_key(&id.rig, &id.kind, &id.sou);
        for (from, to) in ranges {
            let mut a = from;
            // The bridge serves a bounded page per query and says where to continue.
            for _ in 0..10_000 {
                let page = fetch(session, &id, a, to).await;
                let mut g = lock(state);
                let Some(act) = &mut g.active else { return false };
                for (inc, payload) in page.samples {
                    accept(act, &key, inc, payload);
                }
                let Some(s) = act.streams.get_mut(&id) else { break };
                match page.answer {
                    Answer::WrongEpoch => {
                        s.mark_lost(a, to, "the bridge restarted; the old run's history is gone");
                        break;
                    }
                    Answer::Served { held_first, next } => {
                        match held_first {
                            Some(first) if a < first => s.mark_lost(a, to.min(first - 1), "no longer in the bridge's history"),
                            None => s.mark_lost(a, to, "no longer in the bridge's history"),
                            _ => {}
                        }
                        match next {
                            Some(n) if n > a && n <= to => a = n,
                            _ => break,
                        }
                    }
                    // No answer (bridge unreachable, link down): try again at the next tick.
                    Answer::None => break,
                }
            }
        }
    }
    let g = lock(state);
    g.active.as_ref().is_some_and(|a| a.streams.values().any(|s| !s.missing().is_empty()))
}

/// What one history query said about the range asked for.
enum Answer {
    /// The final reply: the first seq the bridge still holds (None: nothing) and where to continue.
    Served { held_first: Option<u64>, next: Option<u64> },
    /// The range names another bridge run.
    WrongEpoch,
    /// No final reply (no bridge answered within the timeout).
    None,
}

struct Page {
    samples: Vec<(Incoming, Vec<u8>)>,
    answer: Answer,
}

/// One history query for `from..=to` of a stream (docs/wire.md, "history queryable").
async fn fetch(session: &zenoh::Session, id: &StreamId, from: u64, to: u64) -> Page {
    let range = SeqRange { epoch: id.epoch, from, to };
    let hkey = if id.kind == "raw" { keys::bridge_raw_history(&id.rig, &id.sou) } else { keys::bridge_history(&id.rig, &id.sou) };
    let key = stream_key(&id.rig, &id.kind, &id.sou);
    let selector = format!("{hkey}?{}", range.to_parameters());
    let mut page = Page { samples: Vec::new(), answer: Answer::None };
    let Ok(replies) = session.get(selector).consolidation(zenoh::query::ConsolidationMode::None).timeout(Duration::from_secs(3)).await
    else {
        return page;
    };
    while let Ok(r) = replies.recv_async().await {
        match r.result() {
            Ok(s) if *s.encoding() == zenoh::bytes::Encoding::APPLICATION_JSON => {
                let v: serde_json::Value = serde_json::from_slice(&s.payload().to_bytes()).unwrap_or_default();
                page.answer = Answer::Served { held_first: v["held"][0].as_u64(), next: v["next"].as_u64() };
            }
            Ok(s) => {
                let bytes = s.payload().to_bytes().to_vec();
                if let Ok(inc) = decode_incoming(&key, &bytes) {
                    if inc.sou == id.sou && inc.epoch == id.epoch {
                        page.samples.push((inc, bytes));
                    }
                }
            }
            Err(e) => {
                let v: serde_json::Value = serde_json::from_slice(&e.payload().to_bytes()).unwrap_or_default();
                if v["error"] == "wrong_epoch" {
                    page.answer = Answer::WrongEpoch;
                } else {
                    tracing::warn!("history {hkey}: {}", String::from_utf8_lossy(&e.payload().to_bytes()));
                }
            }
        }
    }
    page
}

/// Whether a session recording `sub_keys` records `key`.
fn records(sub_keys: &[String], key: &str) -> bool {
    let Ok(k) = zenoh::key_expr::KeyExpr::try_from(key) else { return false };
    sub_keys.iter().any(|s| zenoh::key_expr::KeyExpr::try_from(s.as_str()).is_ok_and(|s| s.includes(&k)))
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
        let st = bridge_status_until(session, rig, deadline, Duration::from_millis(300)).await;
        let mut g = lock(state);
        let a = g.active.as_mut().expect("active");
        let snap = st.as_ref().and_then(snapshot_of);
        let ends = sou_ends(&a.streams, rig, snap.as_ref());
        for (id, s) in a.streams.iter_mut().filter(|(id, _)| &id.rig == rig) {
            s.end = ends.get(&(id.sou.clone(), id.epoch)).copied().flatten();
            match &snap {
                Some((epoch, _)) if *epoch == id.epoch => {}
                _ => {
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
        if let Some(snap) = &snap {
            let at_start = a.start_snapshot.get(rig).and_then(|s| s.as_ref());
            add_unseen(&mut a.streams, rig, snap, at_start, &a.meta.keys);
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
    // The CSVs were written in time order as the session went (late rows merged at the finish), and
    // the thesis's data summary was computed on the fly from the same rows: nothing is read again,
    // so a stop takes the same time after a minute or a working day.
    let mut summary = String::new();
    a.meta.status = match (write_error, finished) {
        (Some(e), _) => format!("failed: {e}"),
        (None, Ok(Ok(Ok(csvs)))) => {
            for (name, acc) in &csvs {
                if csvs.len() > 1 {
                    summary.push_str(&format!("{name}:\n"));
                }
                summary.push_str(&acc.summary().to_string());
            }
            "stopped".into()
        }
        (None, Ok(Ok(Err(e)))) => format!("failed: {e:#}"),
        (None, _) => "failed: the writer did not finish".into(),
    };
    a.meta.save(&a.dir)?;
    let (received, recovered, lost) = a.meta.totals();
    tracing::info!("session {:?} {}: received {received}, recovered {recovered}, lost {lost}", a.meta.name, a.meta.status);
    Ok(Stopped { dir: a.dir, meta: a.meta, summary })
}

/// How long a recorder may take to answer `command`. A stop answers when the session is closed:
/// after up to its `--stop-timeout` of gap filling and the writer's finish (up to 60 s more), so
/// a fixed minute gave up on stops that then succeeded (seen on a loaded machine after a 14 s
/// blackout, with `--stop-timeout 60`).
fn reply_within(command: &str) -> Duration {
    if command.split_whitespace().next() == Some("stop") {
        Duration::from_secs(600)
    } else {
        Duration::from_secs(60)
    }
}

/// Sends a control command to a recorder and returns its replies (one per recorder that answered).
/// Fails when two nodes answer one recorder's exact control key (see `mocap_node::one_node`).
/// `recorder` may be `*`: the recorders of the rig are found through their status keys, and the
/// command goes to each one's exact control key (a wildcard query carries no command). A fresh
/// session may not have learnt the route to the recorder yet, so an unanswered query is repeated for
/// up to `patience` (a command that reached a recorder is always answered).
pub async fn control(
    session: &zenoh::Session,
    rig: &str,
    recorder: &str,
    command: &str,
    patience: Duration,
) -> anyhow::Result<Vec<(bool, serde_json::Value)>> {
    let deadline = Instant::now() + patience;
    loop {
        let names = if recorder == "*" { recorder_names(session, rig).await? } else { vec![recorder.to_string()] };
        let mut out = Vec::new();
        for name in &names {
            let key = keys::recorder_control(rig, name);
            let replies = mocap_node::one_node::get_all(session, &key, Some(command), reply_within(command)).await?;
            // One name, one node: two replies on one exact key are two recorders, and neither is the answer.
            mocap_node::one_node::one_reply(&key, &replies)?;
            for r in replies {
                let (ok, bytes) = match r.result() {
                    Ok(s) => (true, s.payload().to_bytes().to_vec()),
                    Err(e) => (false, e.payload().to_bytes().to_vec()),
                };
                let v = serde_json::from_slice(&bytes).unwrap_or_else(|_| json!({"raw": String::from_utf8_lossy(&bytes)}));
                out.push((ok, v));
            }
        }
        if !out.is_empty() || Instant::now() >= deadline {
            return Ok(out);
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
}

/// The names of the recorders of `rig` that answer their status key.
async fn recorder_names(session: &zenoh::Session, rig: &str) -> anyhow::Result<Vec<String>> {
    let key = keys::recorder_status(rig, "*");
    let replies = session
        .get(key.clone())
        .target(zenoh::query::QueryTarget::All)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(Duration::from_secs(2))
        .await
        .map_err(|e| anyhow::anyhow!("query {key}: {e}"))?;
    let mut names = BTreeSet::new();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            // The name is the key's fourth chunk: mocap/<rig>/recorder/<name>/status.
            if let Some(n) = s.key_expr().as_str().split('/').nth(3).filter(|n| keys::check_chunk("", n).is_ok()) {
                names.insert(n.to_string());
            }
        }
    }
    Ok(names.into_iter().collect())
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

    fn sid(kind: &str, sou: &str) -> StreamId {
        StreamId { rig: "r".into(), kind: kind.into(), sou: sou.into(), epoch: 7 }
    }

    /// Recorded seqs of a stream fed `seqs` (what `accept` does, without the writer).
    fn feed(streams: &mut BTreeMap<StreamId, Stream>, snap: Option<&Snapshot>, id: &StreamId, seqs: impl IntoIterator<Item = u64>) {
        let now = Instant::now();
        for q in seqs {
            if !streams.contains_key(id) {
                let (start, _) = stream_start(streams, snap, id, q, now);
                streams.insert(id.clone(), Stream::new(start));
            }
            streams.get_mut(id).unwrap().offer(q, q, now, q);
        }
    }

    #[test]
    fn without_a_start_snapshot_a_raw_units_two_streams_begin_at_one_seq() {
        // The fused sample 18 arrived first, the raw frame 18 never did: the raw stream still
        // begins at 18 and misses it (to be fetched), rather than beginning at 19.
        let mut st = BTreeMap::new();
        feed(&mut st, None, &sid("sou", "N0"), 18..=25);
        feed(&mut st, None, &sid("raw", "N0"), 19..=25);
        assert_eq!(st[&sid("raw", "N0")].start, 18);
        assert_eq!(st[&sid("raw", "N0")].missing(), vec![(18, 18)]);
        // The other way round: the raw frame 30 first, then fused from 31: the fused stream begins
        // at 30; and a late earlier raw frame lowers the start of both kinds' accounting.
        feed(&mut st, None, &sid("raw", "N1"), 30..=35);
        feed(&mut st, None, &sid("sou", "N1"), 31..=35);
        assert_eq!((st[&sid("sou", "N1")].start, st[&sid("sou", "N1")].missing()), (30, vec![(30, 30)]));
        // The sou stream of N2 begins at 40; its raw frame 39 came late (first raw sample seen).
        feed(&mut st, None, &sid("sou", "N2"), 40..=45);
        feed(&mut st, None, &sid("raw", "N2"), 39..=45);
        assert_eq!((st[&sid("sou", "N2")].start, st[&sid("sou", "N2")].missing()), (39, vec![(39, 39)]));
        assert_eq!(st[&sid("raw", "N2")].start, 39);
        // With the bridge's snapshot, both begin at its next seq whatever arrives first.
        let snap: Snapshot = (7, [("N3".to_string(), (50, true))].into_iter().collect());
        feed(&mut st, Some(&snap), &sid("raw", "N3"), 52..=55);
        feed(&mut st, Some(&snap), &sid("sou", "N3"), 51..=55);
        assert_eq!((st[&sid("raw", "N3")].start, st[&sid("sou", "N3")].start), (50, 50));
        // Another epoch than the snapshot's: the whole run is ours, with a note.
        let (start, note) = stream_start(&mut st, Some(&snap), &StreamId { epoch: 8, ..sid("sou", "N4") }, 3, Instant::now());
        assert_eq!(start, 0);
        assert!(note.unwrap().contains("epoch 8 began during the session"));
    }

    #[test]
    fn a_sou_ends_at_one_seq_for_both_of_its_streams() {
        let mut st = BTreeMap::new();
        // The raw frame 60 arrived before the status reply (next 60); its fused sample had not.
        feed(&mut st, None, &sid("sou", "N0"), 10..=59);
        feed(&mut st, None, &sid("raw", "N0"), 10..=60);
        feed(&mut st, None, &sid("sou", "N1"), 10..=40);
        let snap: Snapshot = (7, [("N0".to_string(), (60, true)), ("N1".to_string(), (45, false))].into_iter().collect());
        let ends = sou_ends(&st, "r", Some(&snap));
        assert_eq!(ends[&("N0".to_string(), 7)], Some(60));
        assert_eq!(ends[&("N1".to_string(), 7)], Some(44));
        // The bridge did not answer: the highest of either kind.
        let ends = sou_ends(&st, "r", None);
        assert_eq!((ends[&("N0".to_string(), 7)], ends[&("N1".to_string(), 7)]), (Some(60), Some(40)));
        assert!(sou_ends(&st, "other", None).is_empty());
    }

    #[test]
    fn streams_never_received_begin_where_their_sou_began() {
        let mut st = BTreeMap::new();
        // No snapshot at the start: N0's fused stream began at its first sample, 18; its raw frames
        // never came. N1 was never seen at all.
        feed(&mut st, None, &sid("sou", "N0"), 18..=30);
        let stop: Snapshot = (7, [("N0".to_string(), (40, true)), ("N1".to_string(), (25, false))].into_iter().collect());
        let keys = default_keys("r");
        let with_keys = |st: &mut BTreeMap<StreamId, Stream>, at_start: Option<&Snapshot>| {
            st.retain(|id, _| id.kind == "sou" && id.sou == "N0");
            add_unseen(st, "r", &stop, at_start, &keys);
        };
        with_keys(&mut st, None);
        let raw = &st[&sid("raw", "N0")];
        assert_eq!((raw.start, raw.end, raw.missing()), (18, Some(39), vec![(18, 39)]));
        assert_eq!((st[&sid("sou", "N1")].start, st[&sid("sou", "N1")].end), (0, Some(24)));
        assert!(!st.contains_key(&sid("raw", "N1")), "N1 is not a raw-mode unit");
        // With the bridge's snapshot at the start, an unseen SOU begins where the bridge was then.
        let at_start: Snapshot = (7, [("N1".to_string(), (5, false))].into_iter().collect());
        with_keys(&mut st, Some(&at_start));
        assert_eq!(st[&sid("sou", "N1")].start, 5);
        // Keys the recorder does not record get no stream.
        st.clear();
        add_unseen(&mut st, "r", &stop, None, &[keys::sou("r", "N1")]);
        assert_eq!(st.keys().map(|k| (k.kind.as_str(), k.sou.as_str())).collect::<Vec<_>>(), vec![("sou", "N1")]);
    }
}
