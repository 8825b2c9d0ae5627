//! What the studio knows of every rig, and the feeds the browsers read.
//!
//! Zenoh callbacks only update this state under a short lock and replace the latest frame in a
//! `watch` channel: they never wait for a browser. Each rig has two feeds, the latest pose frame and
//! the latest panel, which every client reads at its own pace (a slow client skips frames; nothing
//! queues). The panel is built at most `panel_hz` times a second, and only while a client watches.
//!
//! Bounds, against mistaken and hostile peers alike: a rig exists only while a bridge says so (a
//! unit's liveliness token `mocap/<rig>/alive/<SOU>`, or a reply to `mocap/<rig>/bridge/status`;
//! `--rig` is always there), expires [`RIG_EXPIRE`] after the last of both went, and at most
//! [`MAX_RIGS`] exist; samples and frames of other rigs are dropped. Per rig at most [`MAX_UNITS`]
//! units, SOU ids checked and equal to their key's. Status replies are parsed into typed views
//! ([`crate::status`]); names taken from them become part of a key only after the id check, and
//! only when the key they came on covers that name's exact key.

use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use mocap_body::rotation::{from_orientation, Rot};
use mocap_node::ratelimit::Every;
use mocap_wire::{decode, keys, PoseFrame, SouSample};
use serde_json::{json, Value};
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;
use zenoh::key_expr::KeyExpr;
use zenoh::sample::SampleKind;

use crate::status::{self, BridgeStatus, Malformed, ProcessorStatus, RecorderStatus};
use crate::StudioConfig;

/// Most rigs a studio keeps, and units per rig (hostile or mistaken peers cannot grow it without bound).
pub const MAX_RIGS: usize = 32;
pub const MAX_UNITS: usize = 64;
/// A rig whose units' tokens all went and whose bridge stopped answering is forgotten after this.
pub const RIG_EXPIRE: Duration = Duration::from_secs(30);
/// How often `mocap/*/bridge/status` is asked, to find rigs that have no unit online yet.
pub const DISCOVER_EVERY: Duration = Duration::from_secs(5);
/// Most malformed-reply notes a rig's panel lists, and how long one stays.
pub const MAX_MALFORMED: usize = 8;
pub const MALFORMED_SHOWN: Duration = Duration::from_secs(10);
/// Most pose arrivals kept for the rate shown (2 s of them at up to ~2 kHz).
const MAX_POSE_COUNT: usize = 4096;
/// Most replies read from one query.
pub const MAX_REPLIES: usize = 64;
/// Most recorders or processors of one rig the studio follows.
pub const MAX_NODES: usize = 16;
/// How long a status poll waits for its replies.
const POLL_TIMEOUT: Duration = Duration::from_secs(2);
/// Warnings a peer can trigger are logged at most once per this window.
pub const WARN_EVERY: Duration = Duration::from_secs(5);
/// Pose frames older than this hand the 3D view to the units' own orientations.
pub const POSE_STALE: Duration = Duration::from_secs(1);
/// Angular speed above which a sensor's row lights up (°/s).
pub const MOVING_DPS: f64 = 25.0;
/// The span over which a sensor's angular speed is measured (µs of the bridge's clock).
pub const SPEED_SPAN_US: u64 = 150_000;
/// Seconds of per-second sample counts kept for the sparkline.
pub const HISTORY_S: usize = 60;
/// The steady rate is the mean over this many complete seconds.
pub const RATE_WINDOW_S: usize = 5;

/// One frame for the 3D view, serialised once for every browser.
#[derive(Debug)]
pub struct Frame {
    /// When the Zenoh sample arrived (for the send-latency figures).
    pub arrived: Instant,
    pub json: Arc<str>,
}

/// The browser-facing feeds of one rig.
#[derive(Clone)]
pub struct Feeds {
    pub pose: watch::Receiver<Option<Arc<Frame>>>,
    pub panel: watch::Receiver<Option<Arc<str>>>,
}

#[derive(Default)]
struct NodeState {
    q: Option<Rot>,
    /// The orientation the speed is measured against (≥ [SPEED_SPAN] older than the newest).
    ref_q: Option<(Rot, u64)>,
    speed_dps: f64,
    moved_at: Option<Instant>,
}

struct Unit {
    alive: Option<bool>,
    drops: u32,
    epoch: u64,
    last_seq: Option<u64>,
    received: u64,
    gaps: u64,
    lost: u64,
    last_rx: Option<Instant>,
    /// Per-second sample counts: (second since the hub started, count).
    per_s: VecDeque<(u64, u32)>,
    nodes: [NodeState; 2],
}

impl Unit {
    fn new() -> Unit {
        Unit {
            alive: None,
            drops: 0,
            epoch: 0,
            last_seq: None,
            received: 0,
            gaps: 0,
            lost: 0,
            last_rx: None,
            per_s: VecDeque::new(),
            nodes: Default::default(),
        }
    }
}

/// A status queryable's last answers, parsed.
#[derive(Clone)]
struct Polled<T> {
    replies: Vec<T>,
    /// `status` (the status key answered) or `control` (the `status` command on the control key).
    via: &'static str,
}

impl<T> Default for Polled<T> {
    fn default() -> Self {
        Polled { replies: Vec::new(), via: "status" }
    }
}

struct Rig {
    units: BTreeMap<String, Unit>,
    pose_at: Option<Instant>,
    pose_count: VecDeque<Instant>,
    sou_dirty: bool,
    sou_t_us: u64,
    bridge: Option<(Instant, BridgeStatus)>,
    recorders: Polled<RecorderStatus>,
    processors: Polled<ProcessorStatus>,
    /// Replies refused lately, shown as "malformed status from KEY".
    malformed: VecDeque<(Instant, Malformed)>,
    /// `--rig`: never expires.
    pinned: bool,
    /// Last time a bridge said this rig exists (a unit's token appeared, its status answered).
    evidence_at: Instant,
    /// Bridge clock − this machine's clock (µs), from the bridge's status replies.
    clock_offset_us: Option<i64>,
    best_rtt_us: u64,
    undecodable: u64,
    polling: bool,
    pose_tx: watch::Sender<Option<Arc<Frame>>>,
    panel_tx: watch::Sender<Option<Arc<str>>>,
}

impl Rig {
    fn new(pinned: bool) -> Rig {
        Rig {
            units: BTreeMap::new(),
            pose_at: None,
            pose_count: VecDeque::new(),
            sou_dirty: false,
            sou_t_us: 0,
            bridge: None,
            recorders: Polled::default(),
            processors: Polled::default(),
            malformed: VecDeque::new(),
            pinned,
            evidence_at: Instant::now(),
            clock_offset_us: None,
            best_rtt_us: u64::MAX,
            undecodable: 0,
            polling: false,
            pose_tx: watch::channel(None).0,
            panel_tx: watch::channel(None).0,
        }
    }

    fn pose_fresh(&self, now: Instant) -> bool {
        self.pose_at.is_some_and(|t| now.duration_since(t) < POSE_STALE)
    }

    /// Whether a bridge still says this rig exists.
    fn live(&self, now: Instant, expire: Duration) -> bool {
        self.pinned || self.units.values().any(|u| u.alive == Some(true)) || now.duration_since(self.evidence_at) < expire
    }

    fn note_malformed(&mut self, m: Malformed, now: Instant) {
        self.malformed.retain(|(t, x)| now.duration_since(*t) < MALFORMED_SHOWN && *x != m);
        if self.malformed.len() >= MAX_MALFORMED {
            self.malformed.pop_front();
        }
        self.malformed.push_back((now, m));
    }
}

/// Send-side measurements, for the benchmarks and `/stats`.
#[derive(Default)]
pub struct Stats {
    /// Zenoh sample arrival → WebSocket send completed, µs, for pose frames (last 200 000).
    pub pose_latency_us: VecDeque<u32>,
    pub pose_sent: u64,
    pub pose_skipped: u64,
    pub panels_sent: u64,
    pub replies_dropped: u64,
    pub clients: u64,
    pub clients_closed_slow: u64,
    pub bad_messages: u64,
    /// Samples, frames and tokens of rigs no bridge has announced (dropped).
    pub unknown_rig: u64,
    /// Status replies refused (malformed, oversized, a name that is no id or not its key's).
    pub malformed: u64,
}

pub struct Hub {
    pub config: StudioConfig,
    pub session: zenoh::Session,
    pub addr: SocketAddr,
    pub shutdown: CancellationToken,
    pub body_json: Value,
    started: Instant,
    rigs: Mutex<BTreeMap<String, Rig>>,
    pub stats: Mutex<Stats>,
    /// Connection, WebSocket, token and command limits of the HTTP side.
    pub guard: crate::limit::Guard,
    warn_malformed: Every,
    warn_unknown_rig: Every,
    warn_rigs_full: Every,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// This machine's clock, Unix µs.
pub fn unix_us() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_micros() as u64).unwrap_or(0)
}

/// The (rig, last chunk) of `mocap/<rig>/<kind>/<last>` when the middle chunk is `kind`.
fn rig_and_leaf<'a>(key: &'a str, kind: &str) -> Option<(&'a str, &'a str)> {
    let mut it = key.split('/');
    let (root, rig, k, leaf) = (it.next()?, it.next()?, it.next()?, it.next()?);
    (root == keys::ROOT && k == kind && it.next().is_none()).then_some((rig, leaf))
}

/// The rig of `mocap/<rig>/pose`.
fn rig_of_pose(key: &str) -> Option<&str> {
    let mut it = key.split('/');
    let (root, rig, k) = (it.next()?, it.next()?, it.next()?);
    (root == keys::ROOT && k == "pose" && it.next().is_none()).then_some(rig)
}

impl Hub {
    pub fn new(config: StudioConfig, session: zenoh::Session, addr: SocketAddr, shutdown: CancellationToken) -> Arc<Hub> {
        let body_json = config.body.to_json();
        let config_copy = config.limits.clone();
        let hub = Hub {
            config,
            session,
            addr,
            shutdown,
            body_json,
            started: Instant::now(),
            rigs: Mutex::new(BTreeMap::new()),
            stats: Mutex::new(Stats::default()),
            guard: crate::limit::Guard::new(config_copy),
            warn_malformed: Every::new(WARN_EVERY),
            warn_unknown_rig: Every::new(WARN_EVERY),
            warn_rigs_full: Every::new(WARN_EVERY),
        };
        if let Some(r) = hub.config.rig.clone() {
            lock(&hub.rigs).insert(r, Rig::new(true));
        }
        Arc::new(hub)
    }

    pub fn token(&self) -> Option<&str> {
        self.config.token.as_deref()
    }

    /// Rigs known so far (seen publishing, or named with `--rig`).
    pub fn rigs(&self) -> Vec<String> {
        lock(&self.rigs).keys().cloned().collect()
    }

    /// The rig a new browser sees first: `--rig`, else the first that published.
    pub fn default_rig(&self) -> Option<String> {
        self.config.rig.clone().or_else(|| lock(&self.rigs).keys().next().cloned())
    }

    pub fn knows_rig(&self, rig: &str) -> bool {
        lock(&self.rigs).contains_key(rig)
    }

    /// The feeds of a known rig.
    pub fn feeds(&self, rig: &str) -> Option<Feeds> {
        lock(&self.rigs).get(rig).map(|r| Feeds { pose: r.pose_tx.subscribe(), panel: r.panel_tx.subscribe() })
    }

    /// The processors whose last status says they publish `mocap/<rig>/pose`, and all of them.
    /// Every name passed the id check ([`crate::status`]).
    pub fn processors(&self, rig: &str) -> (Vec<String>, Vec<String>) {
        let g = lock(&self.rigs);
        let Some(r) = g.get(rig) else { return (Vec::new(), Vec::new()) };
        let prefix = keys::rig_prefix(rig);
        let all = r.processors.replies.iter().map(|p| p.name.clone()).collect();
        let pose = r.processors.replies.iter().filter(|p| p.output.as_deref() == Some(prefix.as_str())).map(|p| p.name.clone()).collect();
        (pose, all)
    }

    /// The names of the recorders that answered the last status poll (each passed the id check).
    pub fn recorders(&self, rig: &str) -> Vec<String> {
        let g = lock(&self.rigs);
        g.get(rig).map(|r| r.recorders.replies.iter().map(|v| v.recorder.clone()).collect()).unwrap_or_default()
    }

    /// Runs `f` on a rig a bridge has announced; samples of other rigs are counted and dropped.
    fn with_rig<R>(&self, rig: &str, f: impl FnOnce(&mut Rig) -> R) -> Option<R> {
        let mut g = lock(&self.rigs);
        match g.get_mut(rig) {
            Some(r) => Some(f(r)),
            None => {
                drop(g);
                lock(&self.stats).unknown_rig += 1;
                if let Some(n) = self.warn_unknown_rig.admit() {
                    let shown: String = rig.chars().take(64).filter(|c| !c.is_control()).collect();
                    tracing::debug!("data for rig {shown:?}, which no bridge has announced: dropped (+{n} more)");
                }
                None
            }
        }
    }

    /// A bridge says `rig` exists: creates it (within [`MAX_RIGS`]) and runs `f` on it.
    fn announce_rig<R>(&self, rig: &str, f: impl FnOnce(&mut Rig) -> R) -> Option<R> {
        if keys::check_chunk("rig", rig).is_err() {
            return None;
        }
        let mut g = lock(&self.rigs);
        if !g.contains_key(rig) {
            if g.len() >= MAX_RIGS {
                drop(g);
                if let Some(n) = self.warn_rigs_full.admit() {
                    tracing::warn!("rig {rig:?} announced, but {MAX_RIGS} rigs are known already: ignored (+{n} more)");
                }
                return None;
            }
            tracing::info!("rig {rig:?} appeared");
            g.insert(rig.to_string(), Rig::new(false));
        }
        let r = g.get_mut(rig)?;
        r.evidence_at = Instant::now();
        Some(f(r))
    }

    /// Forgets rigs no bridge speaks for any more (never `--rig`, never one a browser could still use).
    fn expire_rigs(&self, now: Instant) {
        let expire = self.config.rig_expire;
        let mut g = lock(&self.rigs);
        g.retain(|name, r| {
            let keep = r.live(now, expire);
            if !keep {
                tracing::info!("rig {name:?} went (no unit token and no bridge status for {expire:?})");
            }
            keep
        });
    }

    fn malformed(&self, rig: &str, m: Malformed) {
        lock(&self.stats).malformed += 1;
        if let Some(n) = self.warn_malformed.admit() {
            tracing::warn!("malformed status from {}: {} (+{n} more since the last such warning)", m.key, m.error);
        }
        let now = Instant::now();
        if let Some(r) = lock(&self.rigs).get_mut(rig) {
            r.note_malformed(m, now);
        }
    }

    fn second(&self, now: Instant) -> u64 {
        now.duration_since(self.started).as_secs()
    }

    /// A sample on `mocap/<rig>/sou/<SOU>`.
    pub fn on_sou(&self, key: &str, payload: &[u8]) {
        let Some((rig, leaf)) = rig_and_leaf(key, "sou") else { return };
        let now = Instant::now();
        let sec = self.second(now);
        // A sample must name the SOU of its key, and that must be an id (it becomes a key and a row).
        let decoded = decode::<SouSample>(payload).map_err(|e| e.to_string()).and_then(|s| {
            keys::check_sou(&s.sou)?;
            if s.sou != leaf {
                return Err(format!("the sample names SOU {:?}", s.sou));
            }
            Ok(s)
        });
        self.with_rig(rig, |r| {
            let s = match decoded {
                Ok(s) => s,
                Err(e) => {
                    r.undecodable += 1;
                    if r.undecodable == 1 || r.undecodable % 1000 == 0 {
                        tracing::warn!("{key}: undecodable payload ({e}); {} so far", r.undecodable);
                    }
                    return;
                }
            };
            if !r.units.contains_key(&s.sou) && r.units.len() >= MAX_UNITS {
                return;
            }
            let u = r.units.entry(s.sou.clone()).or_insert_with(Unit::new);
            match u.last_seq {
                Some(last) if u.epoch == s.epoch && s.seq > last + 1 => {
                    u.gaps += 1;
                    u.lost += s.seq - last - 1;
                }
                _ => {}
            }
            if u.epoch != s.epoch || u.last_seq.is_none_or(|l| s.seq > l) {
                u.last_seq = Some(s.seq);
            }
            u.epoch = s.epoch;
            u.received += 1;
            u.last_rx = Some(now);
            match u.per_s.back_mut() {
                Some((t, n)) if *t == sec => *n += 1,
                _ => {
                    u.per_s.push_back((sec, 1));
                    while u.per_s.front().is_some_and(|(t, _)| *t + (HISTORY_S as u64) + 1 < sec) {
                        u.per_s.pop_front();
                    }
                }
            }
            for (k, o) in s.nodes.iter().enumerate() {
                let Some(o) = o else {
                    u.nodes[k].q = None;
                    continue;
                };
                let Some(q) = from_orientation(o) else { continue };
                let n = &mut u.nodes[k];
                // Over a span, not sample to sample: lines read in one burst carry nearly equal
                // arrival stamps, which would turn a small step into a huge speed.
                match n.ref_q {
                    Some((r0, t0)) if s.t_us >= t0 + SPEED_SPAN_US => {
                        let dt = (s.t_us - t0) as f64 / 1e6;
                        n.speed_dps = if dt < 2.0 { r0.angle_to(&q).to_degrees() / dt } else { 0.0 };
                        if n.speed_dps > MOVING_DPS {
                            n.moved_at = Some(now);
                        }
                        n.ref_q = Some((q, s.t_us));
                    }
                    Some((_, t0)) if s.t_us < t0 => n.ref_q = Some((q, s.t_us)),
                    Some(_) => {}
                    None => n.ref_q = Some((q, s.t_us)),
                }
                n.q = Some(q);
            }
            r.sou_dirty = true;
            r.sou_t_us = r.sou_t_us.max(s.t_us);
        });
    }

    /// A frame on `mocap/<rig>/pose`.
    pub fn on_pose(&self, key: &str, payload: &[u8]) {
        let arrived = Instant::now();
        let Some(rig) = rig_of_pose(key) else { return };
        let decoded = decode::<PoseFrame>(payload);
        self.with_rig(rig, |r| {
            let f = match decoded {
                Ok(f) => f,
                Err(e) => {
                    r.undecodable += 1;
                    if r.undecodable == 1 || r.undecodable % 1000 == 0 {
                        tracing::warn!("{key}: undecodable payload ({e}); {} so far", r.undecodable);
                    }
                    return;
                }
            };
            r.pose_at = Some(arrived);
            if r.pose_count.len() >= MAX_POSE_COUNT {
                r.pose_count.pop_front();
            }
            r.pose_count.push_back(arrived);
            while r.pose_count.front().is_some_and(|t| arrived.duration_since(*t) > Duration::from_secs(2)) {
                r.pose_count.pop_front();
            }
            let age_ms = r.clock_offset_us.map(|o| ((unix_us() as i64 + o) - f.t_us as i64) as f64 / 1000.0);
            let joints: Vec<Value> = f.joints.iter().map(|j| json!({"node": j.node, "q": j.q})).collect();
            let v = json!({"type": "pose", "rig": rig, "source": "pose", "epoch": f.epoch, "seq": f.seq,
                "t_us": f.t_us, "age_ms": age_ms, "joints": joints});
            r.pose_tx.send_replace(Some(Arc::new(Frame { arrived, json: v.to_string().into() })));
        });
    }

    /// A liveliness token of `mocap/<rig>/alive/<SOU>` appeared or went.
    pub fn on_alive(&self, key: &str, kind: SampleKind) {
        let Some((rig, sou)) = rig_and_leaf(key, "alive") else { return };
        if keys::check_sou(sou).is_err() {
            return;
        }
        let update = |r: &mut Rig| {
            if !r.units.contains_key(sou) && r.units.len() >= MAX_UNITS {
                return;
            }
            let u = r.units.entry(sou.to_string()).or_insert_with(Unit::new);
            let alive = kind == SampleKind::Put;
            if u.alive == Some(true) && !alive {
                u.drops += 1;
            }
            u.alive = Some(alive);
        };
        // A unit's token coming is a bridge announcing its rig; one going only updates a known rig.
        if kind == SampleKind::Put {
            self.announce_rig(rig, update);
        } else {
            self.with_rig(rig, update);
        }
    }

    /// When no processor publishes, the 3D view shows each unit's own orientation (world rotations).
    fn sou_frame(&self, rig: &str, r: &mut Rig, now: Instant) -> Option<Frame> {
        if !r.sou_dirty || r.pose_fresh(now) {
            return None;
        }
        r.sou_dirty = false;
        let mut joints = Vec::new();
        for (sou, u) in &r.units {
            for (k, n) in u.nodes.iter().enumerate() {
                if let Some(q) = n.q {
                    joints.push(json!({"node": mocap_body::node_id(sou, k), "q": [q.w, q.i, q.j, q.k]}));
                }
            }
        }
        let age_ms = r.clock_offset_us.map(|o| ((unix_us() as i64 + o) - r.sou_t_us as i64) as f64 / 1000.0);
        let v = json!({"type": "pose", "rig": rig, "source": "sou", "t_us": r.sou_t_us, "age_ms": age_ms, "joints": joints});
        Some(Frame { arrived: now, json: v.to_string().into() })
    }

    fn panel(&self, rig: &str, r: &Rig, rigs: &[String], now: Instant) -> Value {
        let sec = self.second(now);
        let status = r.bridge.as_ref().map(|(_, s)| s);
        let mut expected: Vec<String> = self.config.body.sou_ids();
        let seen = r.units.keys().chain(status.into_iter().flat_map(|s| s.sous.iter().map(|x| &x.sou)));
        for s in seen {
            if !expected.contains(s) && expected.len() < MAX_UNITS {
                expected.push(s.clone());
            }
        }
        expected.sort();
        let mut online = 0;
        let mut units = Vec::new();
        for sou in &expected {
            let u = r.units.get(sou);
            let alive = u.and_then(|u| u.alive).unwrap_or(false);
            online += alive as usize;
            // Complete seconds only: the current one is still filling.
            let count_at = |s: u64| u.and_then(|u| u.per_s.iter().find(|(t, _)| *t == s).map(|(_, n)| *n)).unwrap_or(0);
            let hist: Vec<u32> = (1..=HISTORY_S as u64).rev().map(|back| if sec >= back { count_at(sec - back) } else { 0 }).collect();
            let window = RATE_WINDOW_S.min(sec as usize).max(1);
            let rate = hist[HISTORY_S - window..].iter().sum::<u32>() as f64 / window as f64;
            let bridge_sou = status.and_then(|s| s.sou(sou));
            let port = status.and_then(|s| s.port_of(sou));
            let sensors: Vec<Value> = (0..2)
                .map(|k| {
                    let node = mocap_body::node_id(sou, k);
                    let n = u.map(|u| &u.nodes[k]);
                    let moving = n.and_then(|n| n.moved_at).is_some_and(|t| now.duration_since(t) < Duration::from_millis(400));
                    let f = bridge_sou.and_then(|b| b.sensors.iter().find(|f| f.node == node));
                    json!({"node": node, "present": n.is_some_and(|n| n.q.is_some()), "moving": moving,
                        "speed_dps": n.map(|n| (n.speed_dps * 10.0).round() / 10.0), "fusion": f})
                })
                .collect();
            units.push(json!({
                "sou": sou, "alive": alive, "seen": u.is_some(), "drops": u.map(|u| u.drops),
                "rate": (rate * 10.0).round() / 10.0, "rate_hist": hist,
                "received": u.map(|u| u.received), "gaps": u.map(|u| u.gaps), "lost": u.map(|u| u.lost),
                "age_ms": u.and_then(|u| u.last_rx).map(|t| now.duration_since(t).as_millis() as u64),
                "epoch": u.map(|u| u.epoch), "last_seq": u.and_then(|u| u.last_seq),
                "in_body": self.config.body.sou_ids().contains(sou),
                "bridge": bridge_sou.map(|b| json!({"lines_per_s": b.lines_per_s, "device_seq_gaps": b.device_seq_gaps, "history": b.history, "port": b.port})),
                "port": port,
                "sensors": sensors,
            }));
        }
        let stray_ports: Vec<&status::PortStatus> = status.into_iter().flat_map(|s| s.ports.iter()).filter(|p| p.sou.is_none()).collect();
        let bridge = r.bridge.as_ref().map(|(at, s)| {
            json!({"age_s": now.duration_since(*at).as_secs_f64().round(), "epoch": s.epoch, "uptime_s": s.uptime_s,
                "published": s.published, "publish_overflow": s.publish_overflow, "log_errors": s.log_errors,
                "versions": s.versions})
        });
        let now_us = unix_us();
        let recorders: Vec<Value> = r
            .recorders
            .replies
            .iter()
            .map(|v| {
                // Both clocks are Unix µs; a recorder on another machine may be off by its clock's error.
                let duration = v.start_us.filter(|_| v.recording).map(|s| now_us.saturating_sub(s) as f64 / 1e6);
                json!({"name": v.recorder, "recording": v.recording, "session": v.session, "dir": v.dir,
                    "duration_s": duration, "received": v.received, "recovered": v.recovered, "lost": v.lost,
                    "annotations": v.annotations, "via": r.recorders.via})
            })
            .collect();
        let prefix = keys::rig_prefix(rig);
        let processors: Vec<Value> = r
            .processors
            .replies
            .iter()
            .map(|v| {
                json!({"name": v.name, "input": v.input, "output": v.output, "frames": v.frames,
                    "calibrated": v.calibrated, "collecting_tpose": v.collecting_tpose,
                    "publishes_pose": v.output.as_deref() == Some(prefix.as_str()), "via": r.processors.via})
            })
            .collect();
        let malformed: Vec<&Malformed> =
            r.malformed.iter().filter(|(t, _)| now.duration_since(*t) < MALFORMED_SHOWN).map(|(_, m)| m).collect();
        let pose_hz = r.pose_count.iter().filter(|t| now.duration_since(**t) <= Duration::from_secs(2)).count() as f64 / 2.0;
        json!({
            "type": "panel", "rig": rig, "rigs": rigs, "now_us": now_us,
            "online": online, "expected": expected.len(), "units": units, "ports": stray_ports,
            "bridge": bridge, "recorders": recorders, "processors": processors, "malformed": malformed,
            "view": {"source": if r.pose_fresh(now) { "pose" } else if r.units.values().any(|u| u.nodes.iter().any(|n| n.q.is_some())) { "sou" } else { "none" },
                     "pose_hz": pose_hz},
            "clock_offset_ms": r.clock_offset_us.map(|o| o as f64 / 1000.0),
            "undecodable": r.undecodable,
        })
    }

    /// Builds what the watched feeds need: sou frames (at most `pose_hz`) and panels (`panel_hz`).
    fn tick(&self, build_panels: bool) {
        let now = Instant::now();
        let mut g = lock(&self.rigs);
        let rigs: Vec<String> = g.keys().cloned().collect();
        for (name, r) in g.iter_mut() {
            if r.pose_tx.receiver_count() > 0 {
                if let Some(f) = self.sou_frame(name, r, now) {
                    r.pose_tx.send_replace(Some(Arc::new(f)));
                }
            }
            if build_panels && r.panel_tx.receiver_count() > 0 {
                let p = self.panel(name, r, &rigs, now).to_string();
                r.panel_tx.send_replace(Some(p.into()));
            }
        }
    }

    /// One poll of a rig's status queryables.
    async fn poll(self: &Arc<Hub>, rig: String) {
        let t0 = unix_us();
        let bridge_key = keys::bridge_status(&rig);
        let bridge = query_all(&self.session, &bridge_key, None, POLL_TIMEOUT, status::MAX_BRIDGE_STATUS).await;
        let t1 = unix_us();
        let prefix = keys::rig_prefix(&rig);
        let recorders = self.poll_nodes(
            &rig,
            |n| keys::recorder_status(&rig, n),
            |n| keys::recorder_control(&rig, n),
            RecorderStatus::parse,
            |s| &s.recorder,
        );
        let processors = self.poll_nodes(
            &rig,
            |n| keys::processor_status(&prefix, n),
            |n| keys::processor_control(&prefix, n),
            ProcessorStatus::parse,
            |s| &s.name,
        );
        let (recorders, processors) = tokio::join!(recorders, processors);
        let mut found = None;
        for a in bridge.into_iter().filter(|a| a.ok) {
            let key = a.key.as_deref().unwrap_or(&bridge_key);
            match BridgeStatus::parse(&a.bytes, &rig) {
                Ok(_) if found.is_some() => self.malformed(
                    &rig,
                    Malformed::new(key, format!("a second bridge answers {bridge_key} (one name, one node): its status is ignored")),
                ),
                Ok(s) => found = Some(s),
                Err(e) => self.malformed(&rig, Malformed::new(key, e)),
            }
        }
        let now = Instant::now();
        let announced = found.is_some();
        let update = |r: &mut Rig| {
            if let Some(v) = found {
                if let Some(b_now) = v.now_us {
                    let rtt = t1.saturating_sub(t0);
                    // The fastest round trip bounds the error best; an old estimate yields slowly.
                    if rtt <= r.best_rtt_us.saturating_add(2_000) {
                        r.best_rtt_us = r.best_rtt_us.min(rtt);
                        let off = b_now as i64 - ((t0 + t1) / 2) as i64;
                        r.clock_offset_us = Some(match r.clock_offset_us {
                            Some(o) => (o * 3 + off) / 4,
                            None => off,
                        });
                    } else {
                        r.best_rtt_us = r.best_rtt_us.saturating_add(100);
                    }
                }
                r.bridge = Some((now, v));
            }
            r.recorders = recorders;
            r.processors = processors;
            r.polling = false;
        };
        if announced {
            self.announce_rig(&rig, update);
        } else {
            self.with_rig(&rig, update);
        }
    }

    /// Polls one kind of node of a rig: the status key first, else the `status` command on the
    /// control key (nodes without a status key). The wildcard query only finds the names claimed;
    /// each is then asked on its own exact key (nodes reply on the key they were asked on), and kept
    /// only when exactly one node answers there, with a reply that parses and names itself so. A
    /// name that is no id, that no node answers for on its own key, or that two nodes answer for is
    /// listed as malformed and never becomes part of a command's key.
    async fn poll_nodes<T>(
        &self,
        rig: &str,
        status_key: impl Fn(&str) -> String,
        control_key: impl Fn(&str) -> String,
        parse: fn(&[u8]) -> Result<T, String>,
        name: fn(&T) -> &String,
    ) -> Polled<T> {
        let mut via = "status";
        let mut asked = status_key("*");
        let mut payload = None;
        let mut answers = query_all(&self.session, &asked, None, POLL_TIMEOUT, status::MAX_NODE_STATUS).await;
        if answers.iter().all(|a| !a.ok) {
            via = "control";
            asked = control_key("*");
            payload = Some("status");
            answers = query_all(&self.session, &asked, payload, POLL_TIMEOUT, status::MAX_NODE_STATUS).await;
        }
        let exact = |n: &str| if via == "status" { status_key(n) } else { control_key(n) };
        let mut claimed: Vec<String> = Vec::new();
        for a in answers.into_iter().filter(|a| a.ok) {
            let key = a.key.clone().unwrap_or_else(|| asked.clone());
            match parse(&a.bytes) {
                Ok(s) if claimed.contains(name(&s)) => {}
                Ok(s) if claimed.len() < MAX_NODES => claimed.push(name(&s).clone()),
                Ok(_) => {}
                Err(e) => self.malformed(rig, Malformed::new(&key, e)),
            }
        }
        let confirmations = futures::future::join_all(claimed.iter().map(|n| {
            let k = exact(n);
            async move {
                let answers = query_all(&self.session, &k, payload, POLL_TIMEOUT, status::MAX_NODE_STATUS).await;
                (k, answers)
            }
        }))
        .await;
        let mut replies: Vec<T> = Vec::new();
        for (n, (k, answers)) in claimed.iter().zip(confirmations) {
            let ok: Vec<&Answer> = answers.iter().filter(|a| a.ok).collect();
            let verdict = match ok.as_slice() {
                [] => Err(format!("a reply to {asked} names {n:?}, but nothing answers on {k}")),
                [a] => parse(&a.bytes).and_then(|s| {
                    if name(&s) != n {
                        Err(format!("the node on {k} names itself {:?}", name(&s)))
                    } else if !a.key.as_deref().is_some_and(|rk| covers(rk, &k)) {
                        Err(format!("the reply for {k} came on {}", a.key.as_deref().unwrap_or("no key")))
                    } else {
                        Ok(s)
                    }
                }),
                many => Err(format!("{} nodes answer {k} (one name, one node): none is trusted", many.len())),
            };
            match verdict {
                Ok(s) => replies.push(s),
                Err(e) => self.malformed(rig, Malformed::new(&k, e)),
            }
        }
        Polled { replies, via }
    }

    /// Asks `mocap/*/bridge/status` once for rigs not known yet; each candidate is confirmed on its
    /// own exact key (a reply to a wildcard query carries the wildcard as its key, so it cannot
    /// tell whose it is) before its rig is announced.
    async fn discover(self: &Arc<Hub>) {
        let asked = keys::bridge_status("*");
        let mut candidates: Vec<String> = Vec::new();
        for a in query_all(&self.session, &asked, None, POLL_TIMEOUT, status::MAX_BRIDGE_STATUS).await {
            if !a.ok {
                continue;
            }
            match BridgeStatus::parse_any(&a.bytes) {
                Ok(s) if !self.knows_rig(&s.rig) && !candidates.contains(&s.rig) && candidates.len() < MAX_RIGS => candidates.push(s.rig),
                Ok(_) => {}
                Err(e) => {
                    // A rig not yet known has no panel to show this in: logged only.
                    lock(&self.stats).malformed += 1;
                    if let Some(n) = self.warn_malformed.admit() {
                        let m = Malformed::new(a.key.as_deref().unwrap_or(&asked), e);
                        tracing::warn!("malformed status from {}: {} (+{n} more since the last such warning)", m.key, m.error);
                    }
                }
            }
        }
        for rig in candidates {
            let k = keys::bridge_status(&rig);
            let answers = query_all(&self.session, &k, None, POLL_TIMEOUT, status::MAX_BRIDGE_STATUS).await;
            let confirmed = answers.iter().filter(|a| a.ok).any(|a| BridgeStatus::parse(&a.bytes, &rig).is_ok());
            if confirmed {
                self.announce_rig(&rig, |_| ());
            } else if let Some(n) = self.warn_malformed.admit() {
                tracing::warn!("a reply to {asked} named rig {rig:?}, but {k} does not confirm it: ignored (+{n} more)");
            }
        }
    }
}

/// Whether the key expression a reply came on covers the exact key `exact` (a node answering a
/// wildcard query replies on the query's key, which covers every name; one replying on its own
/// exact key covers only its own).
pub fn covers(reply_key: &str, exact: &str) -> bool {
    match (KeyExpr::try_from(reply_key), KeyExpr::try_from(exact)) {
        (Ok(r), Ok(e)) => r.includes(&e),
        _ => false,
    }
}

/// One reply of a query: success or error, the key it came on (success replies carry one), and its
/// bytes.
#[derive(Debug, Clone)]
pub struct Answer {
    pub ok: bool,
    pub key: Option<String>,
    pub bytes: Vec<u8>,
}

/// Queries `key` (payload optional) and returns at most [`MAX_REPLIES`] replies. A payload over
/// `cap` bytes is not copied: its bytes become `cap + 1` spaces, which every parser here refuses
/// as oversized.
pub async fn query_all(session: &zenoh::Session, key: &str, payload: Option<&str>, timeout: Duration, cap: usize) -> Vec<Answer> {
    let mut get =
        session.get(key).target(zenoh::query::QueryTarget::All).consolidation(zenoh::query::ConsolidationMode::None).timeout(timeout);
    if let Some(p) = payload {
        get = get.payload(p.to_string());
    }
    let Ok(replies) = get.await else { return Vec::new() };
    let mut out = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        let (ok, key, payload) = match r.result() {
            Ok(s) => (true, Some(s.key_expr().as_str().to_string()), s.payload()),
            Err(e) => (false, None, e.payload()),
        };
        let bytes = if payload.len() > cap { vec![b' '; cap + 1] } else { payload.to_bytes().to_vec() };
        out.push(Answer { ok, key, bytes });
        if out.len() >= MAX_REPLIES {
            break;
        }
    }
    out
}

/// Subscribes to every rig's samples, frames and liveliness tokens, and starts the tickers and the
/// status poller. Everything stops with the hub's shutdown token.
pub async fn start_feeds(hub: &Arc<Hub>) -> anyhow::Result<()> {
    let s = &hub.session;
    let sou_key = keys::sou_all("*");
    let h = hub.clone();
    let sou = s
        .declare_subscriber(sou_key.clone())
        .callback(move |x| h.on_sou(x.key_expr().as_str(), &x.payload().to_bytes()))
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {sou_key}: {e}"))?;
    let pose_key = keys::pose("*");
    let h = hub.clone();
    let pose = s
        .declare_subscriber(pose_key.clone())
        .callback(move |x| h.on_pose(x.key_expr().as_str(), &x.payload().to_bytes()))
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {pose_key}: {e}"))?;
    let alive_key = keys::alive_all("*");
    let h = hub.clone();
    let alive = s
        .liveliness()
        .declare_subscriber(alive_key.clone())
        .history(true)
        .callback(move |x| h.on_alive(x.key_expr().as_str(), x.kind()))
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to the liveliness tokens {alive_key}: {e}"))?;

    let h = hub.clone();
    tokio::spawn(async move {
        let frame = Duration::from_secs_f64(1.0 / h.config.pose_hz);
        let panel_every = Duration::from_secs_f64(1.0 / h.config.panel_hz);
        let mut tick = tokio::time::interval(frame.min(panel_every));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        let mut last_panel = Instant::now() - panel_every;
        loop {
            tokio::select! {
                _ = h.shutdown.cancelled() => break,
                _ = tick.tick() => {
                    let build = last_panel.elapsed() >= panel_every;
                    if build { last_panel = Instant::now(); }
                    h.tick(build);
                }
            }
        }
        let _ = sou.undeclare().await;
        let _ = pose.undeclare().await;
        let _ = alive.undeclare().await;
    });

    let h = hub.clone();
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(h.config.status_every);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut discovered: Option<Instant> = None;
        loop {
            tokio::select! {
                _ = h.shutdown.cancelled() => break,
                _ = tick.tick() => {
                    h.expire_rigs(Instant::now());
                    if discovered.is_none_or(|t| t.elapsed() >= DISCOVER_EVERY) {
                        discovered = Some(Instant::now());
                        let h2 = h.clone();
                        tokio::spawn(async move { h2.discover().await });
                    }
                    let due: Vec<String> = {
                        let mut g = lock(&h.rigs);
                        g.iter_mut().filter(|(_, r)| !r.polling).map(|(n, r)| { r.polling = true; n.clone() }).collect()
                    };
                    for rig in due {
                        let h2 = h.clone();
                        tokio::spawn(async move { h2.poll(rig).await });
                    }
                }
            }
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_split() {
        assert_eq!(rig_and_leaf("mocap/demo/sou/N3", "sou"), Some(("demo", "N3")));
        assert_eq!(rig_and_leaf("mocap/demo/alive/N3", "sou"), None);
        assert_eq!(rig_and_leaf("mocap/demo/sou/N3/x", "sou"), None);
        assert_eq!(rig_of_pose("mocap/demo/pose"), Some("demo"));
        assert_eq!(rig_of_pose("mocap/demo/smooth/pose"), None);
    }

    #[test]
    fn reply_keys_cover_exact_keys() {
        assert!(covers("mocap/demo/recorder/*/status", "mocap/demo/recorder/rec/status"));
        assert!(covers("mocap/demo/recorder/rec/status", "mocap/demo/recorder/rec/status"));
        assert!(!covers("mocap/demo/recorder/evil/status", "mocap/demo/recorder/rec/status"));
        assert!(!covers("mocap/other/recorder/*/status", "mocap/demo/recorder/rec/status"));
        assert!(!covers("not a key//", "mocap/demo/recorder/rec/status"));
    }
}
