//! Where samples are published: one Zenoh publisher per SOU and stream, on
//! `mocap/<rig>/sou/<SOU>` (and, for raw-mode units, `mocap/<rig>/raw/<SOU>`), put from the port
//! task that read the sample, and each stream's recovery cache.
//!
//! **Compatible with zenoh-ext's `AdvancedPublisher`, without its cache.** Each stream speaks
//! zenoh-ext 1.10.2's advanced-publisher protocol, so a third-party `AdvancedSubscriber` recovers
//! gaps from it (`recorder::an_advanced_subscriber_recovers_what_a_congested_link_dropped`):
//! - every sample carries `SourceInfo(publisher id, sn)`, with `sn` the sample's `seq` (mod 2³²);
//! - a liveliness token on `<key>/@adv/pub/<zid>/<eid>/_` (publisher detection);
//! - a heartbeat on that key every 500 ms: the last `sn` put (zenoh-ext's periodic
//!   heartbeat, so a subscriber notices losing the *last* samples too);
//! - a queryable on that key answering zenoh-ext's cache queries (`_sn=A..B`, `A..`, `..B`, `A`;
//!   `_max=N`: the newest N of them) from the hub's history, limited to the newest
//!   `--cache-seconds` × `--cache-rate` samples, each reply on the stream's key with its
//!   `SourceInfo`, oldest first. (`_time` is not honoured: zenoh-ext honours it only for samples
//!   with a Zenoh timestamp, and the bridge's carry none unless a `--config` turns timestamping on.)
//!
//! Why not zenoh-ext's own cache: it answers a query from inside a lock that every put on the
//! stream takes, and a reply travels with its query's QoS (`Block`), so a reply waiting on a
//! stalled link held up the port putting (bounded only by `STALLED_LINK_WAIT`, lib.rs), and it
//! kept a second copy of every sample. Here a cache query is answered like a history query: the
//! payloads are copied out of the hub under its lock, then replied on the bridge's query threads
//! (`sou-serve`) with no lock held. Nothing a put does can wait for a reply.
//!
//! That is what lets the port tasks run on Zenoh's own transmit runtime (lib.rs): a put there
//! schedules Zenoh's link writer on the same thread instead of waking a writer thread (measured
//! at stop 19: bridge CPU at 12 sensors × 200 Hz down by a sixth, `futex` calls per frame 1.6 →
//! 0.002). With zenoh-ext's cache it deadlocked: a cache reply waited, holding the lock, for room
//! in a queue only the transmit thread empties, while that thread waited in a put for the lock.
//!
//! Puts are `CongestionControl::Drop` and `Priority::DataHigh` and let Zenoh batch (measured:
//! `express` costs 10× in throughput and gains nothing in p99 latency at 12 × 100 Hz). A put finding
//! its link's queue full waits at most Zenoh's `wait_before_drop` (1 ms), once per congestion
//! episode (Zenoh then marks the queue congested and drops at once until it drains), so a put never
//! stalls the bridge on a stalled link (with `Block` a put can stall its caller for seconds, measured on
//! loopback with zenoh 1.10.2; tested at full raw rate: `recorder::a_stalled_link_never_slows_the_bridge_reading_raw_units`).
//! A dropped sample is still in the hub's history, which the cache and the history queryable both
//! serve, and the end-to-end sequence numbers reveal the gap.
//!
//! Publishers live as long as the bridge: a unit unplugged and plugged back, on any port, goes on
//! with the same publisher and sequence numbers.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mocap_wire::{keys, SeqRange};
use zenoh::handlers::FifoChannelHandler;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Publisher;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::query::{Query, Queryable};
use zenoh::sample::SourceInfo;
use zenoh::session::EntityGlobalId;
use zenoh::Wait;

use crate::hub::{Hub, StreamKind, HISTORY_PAGE};

/// The key of an SOU's stream.
pub fn key(rig: &str, kind: StreamKind, sou: &str) -> String {
    match kind {
        StreamKind::Sou => keys::sou(rig, sou),
        StreamKind::Raw => keys::raw(rig, sou),
    }
}

#[derive(Debug, Clone)]
pub struct PublishSettings {
    /// The newest samples per stream a cache query is answered from.
    pub cache_samples: usize,
    pub heartbeat: Duration,
    /// Where cache queries are answered and heartbeats sent from (the bridge's query threads).
    pub serve: tokio::runtime::Handle,
}

/// One SOU's stream: its publisher, and the zenoh-ext advanced-publisher protocol around it
/// (module doc). Dropping it ends its heartbeat and its cache queryable and undeclares them.
pub struct StreamPublisher {
    publisher: Publisher<'static>,
    id: EntityGlobalId,
    /// The seq of the latest put, plus one (0: nothing put yet); what the heartbeat announces.
    next: Arc<AtomicU64>,
    _token: LivelinessToken,
    tasks: [tokio::task::AbortHandle; 2],
}

/// Declares the publisher of one SOU's stream, configured as the bridge publishes, with its
/// liveliness token, heartbeat and cache queryable; the cache answers from `hub`'s history.
pub fn declare(
    session: &zenoh::Session,
    hub: Arc<Hub>,
    kind: StreamKind,
    sou: &str,
    settings: &PublishSettings,
) -> zenoh::Result<StreamPublisher> {
    let key = key(&hub.rig, kind, sou);
    let publisher =
        session.declare_publisher(key.clone()).congestion_control(CongestionControl::Drop).priority(Priority::DataHigh).wait()?;
    let id = publisher.id();
    // zenoh-ext's key for a sequenced publisher without metadata (the `_` is its empty chunk).
    let adv = format!("{key}/@adv/pub/{}/{}/_", id.zid().into_keyexpr(), id.eid());
    let queryable = session.declare_queryable(adv.clone()).wait()?;
    let token = session.liveliness().declare_token(adv.clone()).wait()?;
    let beat = session.declare_publisher(adv).wait()?;
    let next = Arc::new(AtomicU64::new(0));
    let cache = Cache { hub, kind, sou: sou.to_string(), key: publisher.key_expr().clone(), id, window: settings.cache_samples.max(1) };
    let serving = settings.serve.spawn(cache.serve(queryable)).abort_handle();
    // (A zero period would make `interval` panic.)
    let (n, period) = (next.clone(), settings.heartbeat.max(Duration::from_millis(1)));
    let beating = settings
        .serve
        .spawn(async move {
            let mut tick = tokio::time::interval(period);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tick.tick().await;
                let next = n.load(Ordering::Relaxed);
                if next > 0 {
                    let _ = beat.put(zenoh_ext::z_serialize(&sn(next - 1))).await;
                }
            }
        })
        .abort_handle();
    Ok(StreamPublisher { publisher, id, next, _token: token, tasks: [serving, beating] })
}

/// A sample's zenoh-ext sequence number: its seq, mod 2³².
fn sn(seq: u64) -> u32 {
    seq as u32
}

impl StreamPublisher {
    /// Puts sample `seq` (its encoded payload). Synchronous: with `CongestionControl::Drop` it waits
    /// at most `wait_before_drop` (module doc).
    pub fn put(&self, seq: u64, payload: Vec<u8>) -> zenoh::Result<()> {
        let r = self.publisher.put(payload).source_info(SourceInfo::new(self.id, sn(seq))).wait();
        self.next.fetch_max(seq + 1, Ordering::Relaxed);
        r
    }

    pub fn key_expr(&self) -> &zenoh::key_expr::KeyExpr<'static> {
        self.publisher.key_expr()
    }
}

impl Drop for StreamPublisher {
    fn drop(&mut self) {
        self.tasks.iter().for_each(|t| t.abort());
    }
}

/// What a stream's cache queryable answers from.
struct Cache {
    hub: Arc<Hub>,
    kind: StreamKind,
    sou: String,
    /// The stream's key, which replies carry (validated once, not per reply).
    key: zenoh::key_expr::KeyExpr<'static>,
    id: EntityGlobalId,
    window: usize,
}

impl Cache {
    async fn serve(self, queryable: Queryable<FifoChannelHandler<Query>>) {
        while let Ok(query) = queryable.recv_async().await {
            self.answer(&query).await;
        }
    }

    /// Replies to one cache query, page by page from the hub's history (its lock held only to copy
    /// a page out), until done or a reply fails (the querier gone, or refused by an ACL).
    async fn answer(&self, query: &Query) {
        let Some((first, last)) = self.hub.stream_span(self.kind, &self.sou) else { return };
        let first = first.max((last + 1).saturating_sub(self.window as u64));
        let params = query.parameters();
        let Some((mut from, to)) = cache_range(params.get("_sn"), params.get("_max"), first, last) else { return };
        let epoch = self.hub.epoch();
        while from <= to {
            let Ok(page) = self.hub.history(self.kind, &self.sou, SeqRange { epoch, from, to }, HISTORY_PAGE) else { return };
            let Some((served_from, served_to)) = page.served else { return };
            for (i, payload) in page.payloads.into_iter().enumerate() {
                let seq = served_from + i as u64;
                if let Err(e) = query.reply(self.key.clone(), payload).source_info(SourceInfo::new(self.id, sn(seq))).await {
                    tracing::debug!("cache reply on {} failed (querier gone?): {e}", self.key);
                    return;
                }
            }
            from = served_to + 1;
        }
    }
}

/// The seq range a cache query asks for, within the cache's `first..=last`: zenoh-ext's `_sn`
/// (`A..B`, `A..`, `..B`, `..` or `A`; a bound that does not parse is open, as zenoh-ext reads it),
/// compared with wrapping sequence numbers, then `_max`: the newest that many. None if empty.
fn cache_range(sn_param: Option<&str>, max: Option<&str>, first: u64, last: u64) -> Option<(u64, u64)> {
    let (start, end) = match sn_param {
        None => (None, None),
        Some(r) => {
            let mut split = r.split("..");
            let start = split.next().and_then(|s| s.parse::<u32>().ok());
            let end = match split.next() {
                Some(e) => e.parse::<u32>().ok(),
                None => start,
            };
            (start, end)
        }
    };
    // The seq a wrapping sn names, taken as the nearest to the newest sample: at most 2³¹ behind
    // or ahead of it (zenoh-ext's order on sequence numbers).
    let unwrap = |s: u32| -> i128 {
        let d = sn(last).wrapping_sub(s);
        if d <= u32::MAX / 2 {
            last as i128 - d as i128
        } else {
            last as i128 + s.wrapping_sub(sn(last)) as i128
        }
    };
    let from = start.map_or(first as i128, |s| unwrap(s).max(first as i128));
    let to = end.map_or(last as i128, |e| unwrap(e).min(last as i128));
    let mut from = u64::try_from(from).ok()?;
    let to = u64::try_from(to).ok()?;
    if let Some(max) = max.and_then(|m| m.parse::<u32>().ok()) {
        if max == 0 {
            return None;
        }
        from = from.max((to + 1).saturating_sub(max as u64));
    }
    (from <= to).then_some((from, to))
}

type Id = (StreamKind, String);

/// Every publisher of the bridge, declared on first use.
pub struct Publishers {
    session: zenoh::Session,
    hub: Arc<Hub>,
    settings: PublishSettings,
    all: Mutex<HashMap<Id, Arc<StreamPublisher>>>,
}

impl Publishers {
    pub fn new(session: zenoh::Session, hub: Arc<Hub>, settings: PublishSettings) -> Arc<Self> {
        Arc::new(Publishers { session, hub, settings, all: Mutex::new(HashMap::new()) })
    }

    /// The publisher of `sou`'s `kind` stream, declared if new (under the lock, so two ports never
    /// declare one twice; once per SOU and stream); None (logged) if Zenoh refuses it.
    fn get(&self, kind: StreamKind, sou: &str) -> Option<Arc<StreamPublisher>> {
        let mut all = self.all.lock().unwrap_or_else(|p| p.into_inner());
        let id = (kind, sou.to_string());
        if let Some(p) = all.get(&id) {
            return Some(p.clone());
        }
        let key = key(&self.hub.rig, kind, sou);
        match declare(&self.session, self.hub.clone(), kind, sou, &self.settings) {
            Ok(p) => {
                tracing::info!("publishing {key} (cache {} samples)", self.settings.cache_samples);
                let p = Arc::new(p);
                all.insert(id, p.clone());
                Some(p)
            }
            Err(e) => {
                tracing::error!("cannot declare publisher {key}: {e}");
                None
            }
        }
    }

    /// A port task's handle on the publishers.
    pub fn port(self: &Arc<Self>) -> PortPublisher {
        PortPublisher { all: self.clone(), mine: Vec::new(), count: 0 }
    }

    /// Undeclares every publisher (at shutdown, once the port tasks have ended): each one dropped
    /// ends its heartbeat and cache, and Zenoh undeclares its publisher, queryable and token.
    pub fn close(&self) {
        self.all.lock().unwrap_or_else(|p| p.into_inner()).clear();
    }
}

/// How often the published count is added to the hub's (one lock per this many samples).
const COUNT_EVERY: u64 = 64;

/// One port task's publishers (looked up once per SOU and stream) and its published count.
pub struct PortPublisher {
    all: Arc<Publishers>,
    /// A port delivers one SOU (two streams for a raw-mode unit): a short list beats a map.
    mine: Vec<(StreamKind, String, Arc<StreamPublisher>)>,
    count: u64,
}

impl PortPublisher {
    /// Publishes sample `seq` of `sou`'s `kind` stream (its encoded payload); a failure is counted
    /// as an overflow (the sample is still in the hub's history, where a recorder fills the gap from).
    pub fn put(&mut self, kind: StreamKind, sou: &str, seq: u64, payload: Vec<u8>) {
        let i = match self.mine.iter().position(|(k, s, _)| *k == kind && s == sou) {
            Some(i) => i,
            None => match self.all.get(kind, sou) {
                Some(p) => {
                    self.mine.push((kind, sou.to_string(), p));
                    self.mine.len() - 1
                }
                None => {
                    self.all.hub.publish_overflow();
                    return;
                }
            },
        };
        let publisher = &self.mine[i].2;
        if let Err(e) = publisher.put(seq, payload) {
            tracing::warn!("put on {} failed: {e}", publisher.key_expr());
            self.all.hub.publish_overflow();
        } else {
            self.count += 1;
            if self.count == COUNT_EVERY {
                self.all.hub.published(COUNT_EVERY);
                self.count = 0;
            }
        }
    }
}

impl Drop for PortPublisher {
    fn drop(&mut self) {
        self.all.hub.published(self.count);
    }
}

#[cfg(test)]
mod tests {
    use super::cache_range;

    #[test]
    fn cache_queries_name_ranges_as_zenoh_ext_does() {
        let r = |sn: Option<&str>, max: Option<&str>| cache_range(sn, max, 100, 199);
        // No range: the whole cache; `_max`: its newest.
        assert_eq!(r(None, None), Some((100, 199)));
        assert_eq!(r(None, Some("10")), Some((190, 199)));
        assert_eq!(r(None, Some("0")), None);
        assert_eq!(r(None, Some("1000")), Some((100, 199)));
        // Bounds are inclusive and clamped to what is held; one number is that sample alone.
        assert_eq!(r(Some("150..160"), None), Some((150, 160)));
        assert_eq!(r(Some("150.."), None), Some((150, 199)));
        assert_eq!(r(Some("..120"), None), Some((100, 120)));
        assert_eq!(r(Some(".."), None), Some((100, 199)));
        assert_eq!(r(Some("150"), None), Some((150, 150)));
        assert_eq!(r(Some("50..120"), None), Some((100, 120)));
        assert_eq!(r(Some("150..5000"), Some("5")), Some((195, 199)));
        // Past the newest, or before the oldest, is nothing; a bound that does not parse is open.
        assert_eq!(r(Some("200.."), None), None);
        assert_eq!(r(Some("10..20"), None), None);
        assert_eq!(r(Some("x..120"), None), Some((100, 120)));
        assert_eq!(r(Some("150..x"), None), Some((150, 199)));
        // Sequence numbers wrap at 2³²: sn 2 after 4,294,967,295 names seq 2³² + 2.
        let base = 1u64 << 32;
        assert_eq!(cache_range(Some("4294967290..2"), None, base - 10, base + 5), Some((base - 6, base + 2)));
        assert_eq!(cache_range(Some("3.."), None, base - 10, base + 5), Some((base + 3, base + 5)));
        // A start far behind (more than 2³¹ before the newest) reads as ahead of it: nothing.
        assert_eq!(cache_range(Some("2147483000.."), None, 0, 5), None);
    }
}
