//! Where samples are published: one Zenoh `AdvancedPublisher` per SOU and stream, on
//! `mocap/<rig>/sou/<SOU>` (and, for raw-mode units, `mocap/<rig>/raw/<SOU>`), put from the port
//! task that read the sample.
//!
//! Each publisher keeps a sample cache (so subscribers can recover gaps after a Wi-Fi blip), sends
//! heartbeats (so a subscriber notices losing the *last* samples too), lets Zenoh batch (measured:
//! `express` costs 10× in throughput and gains nothing in p99 latency at 12 × 100 Hz) and uses
//! `CongestionControl::Drop`, so a put waits at most Zenoh's `wait_before_drop` (1 ms by default)
//! for room in a backed-up queue and then drops (FACTS.md: with `Block` a put can stall its caller
//! for seconds), so a put alone never stalls the bridge on a stalled link (tested at full raw rate
//! through one: `recorder::a_stalled_link_never_slows_the_bridge_reading_raw_units`; and see the
//! cache's lock, below). A dropped
//! sample is still in the cache and in the hub's history, and the end-to-end sequence numbers
//! reveal the gap.
//! Putting from the port task itself, not through a publisher thread, saves a thread wake-up per
//! sample (measured: the handoff was a quarter of the bridge's CPU at 12 sensors × 200 Hz).
//!
//! What a put can still wait for: zenoh-ext answers a recovery query from inside its cache's read
//! lock, and a put must take the write lock. A reply travels with its *query's* QoS (zenoh
//! 1.10.2's router sets it, `route_send_response`), and zenoh-ext's AdvancedSubscriber queries with
//! the default, `Block`: on a stalled link each reply waits for room, holding the lock, and a put
//! on that SOU's stream waits behind it, and with it the worker thread its port task runs on. The
//! cache's own `RepliesConfig` congestion control never reaches a remote querier (an earlier stop
//! set it to `Drop` believing otherwise; it changed nothing). The wait ends when Zenoh gives up on
//! the link: after its `wait_before_close`, 5 s by default, longer than the 1.7 s of frames a pty
//! holds; the bridge sets 500 ms (`STALLED_LINK_WAIT`, lib.rs; `--stalled-link-ms`). Measured with
//! `recorder::cache_queries_over_a_stalled_link_never_stall_a_port`, whose querier stops reading
//! while its queries keep arriving: with 5 s every one of 6 units lost 631–668 frames; with 500 ms,
//! none. (An earlier version of that test dropped the bridge's packets to the querier instead, and
//! found nothing: the querier's TCP, hearing no acknowledgement, sent no query after its first
//! window, and the bridge's 4 MB socket buffer held every reply to those.)
//! The same wait did show for the bridge's own queryables: their replies (history pages of 1,000,
//! `Block` from the query) ran on the port tasks' threads, and a stalled querier stopped every
//! port (`recorder::history_queries_over_a_stalled_link_never_stall_a_port`: 630–670 frames lost at
//! each of 6 units). They now reply on threads of their own (lib.rs): 0 lost.
//!
//! Tried and rejected: running the port tasks on Zenoh's own TX runtime, so that a put schedules
//! Zenoh's writer on the same thread instead of waking a writer thread (measured on 2026-12-17:
//! bridge CPU at 12 sensors × 200 Hz down by a sixth, medians of four interleaved pairs 15.96 →
//! 13.39 %; `futex` calls per frame 1.6 → 0.002). It deadlocks for the reason above: a cache reply
//! waits, holding the lock, for room in a queue that only the TX thread empties, while that thread
//! waits in a put for the lock, up to `wait_before_close` a reply (`gdb` shows exactly those two waits;
//! `secure::roles_hold_for_every_identity` fails on the status queries after a cache query, and
//! `recorder::a_stalled_link_never_slows_the_bridge_reading_raw_units` loses 4,867 frames). With two
//! TX threads (`ZENOH_RUNTIME='(tx: (worker_threads: 2))'`) the secure test passed once, but most
//! of the saving went too (medians 10.1 → 9.4 %, within the noise). The 500 ms bound on the wait
//! does not rescue it: there the queue waited on is a healthy link's, stuck only because its
//! writer is the thread waiting, and each such wait would close a healthy link.
//!
//! Publishers live as long as the bridge: a unit unplugged and plugged back, on any port, goes on
//! with the same publisher and cache.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mocap_wire::keys;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;
use zenoh_ext::{AdvancedPublisher, AdvancedPublisherBuilderExt, CacheConfig, MissDetectionConfig};

use crate::hub::{Hub, StreamKind};

/// The key of an SOU's stream.
pub fn key(rig: &str, kind: StreamKind, sou: &str) -> String {
    match kind {
        StreamKind::Sou => keys::sou(rig, sou),
        StreamKind::Raw => keys::raw(rig, sou),
    }
}

#[derive(Debug, Clone)]
pub struct PublishSettings {
    /// Samples kept per SOU by the Zenoh cache.
    pub cache_samples: usize,
    pub heartbeat: Duration,
}

/// Declares the publisher of one SOU's stream, configured as the bridge publishes.
pub fn declare(
    session: &zenoh::Session,
    rig: &str,
    kind: StreamKind,
    sou: &str,
    settings: &PublishSettings,
) -> zenoh::Result<AdvancedPublisher<'static>> {
    session
        .declare_publisher(key(rig, kind, sou))
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::DataHigh)
        // Its replies go with their queries' QoS, whatever a `RepliesConfig` says (module doc).
        .cache(CacheConfig::default().max_samples(settings.cache_samples))
        .sample_miss_detection(MissDetectionConfig::default().heartbeat(settings.heartbeat))
        .publisher_detection()
        .wait()
}

type Id = (StreamKind, String);

/// Every publisher of the bridge, declared on first use.
pub struct Publishers {
    session: zenoh::Session,
    hub: Arc<Hub>,
    settings: PublishSettings,
    all: Mutex<HashMap<Id, Arc<AdvancedPublisher<'static>>>>,
}

impl Publishers {
    pub fn new(session: zenoh::Session, hub: Arc<Hub>, settings: PublishSettings) -> Arc<Self> {
        Arc::new(Publishers { session, hub, settings, all: Mutex::new(HashMap::new()) })
    }

    /// The publisher of `sou`'s `kind` stream, declared if new (under the lock, so two ports never
    /// declare one twice; once per SOU and stream); None (logged) if Zenoh refuses it.
    fn get(&self, kind: StreamKind, sou: &str) -> Option<Arc<AdvancedPublisher<'static>>> {
        let mut all = self.all.lock().unwrap_or_else(|p| p.into_inner());
        let id = (kind, sou.to_string());
        if let Some(p) = all.get(&id) {
            return Some(p.clone());
        }
        let key = key(&self.hub.rig, kind, sou);
        match declare(&self.session, &self.hub.rig, kind, sou, &self.settings) {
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

    /// Undeclares every publisher (at shutdown, once the port tasks have ended).
    pub async fn close(&self) {
        let all: Vec<_> = self.all.lock().unwrap_or_else(|p| p.into_inner()).drain().collect();
        for (_, p) in all {
            if let Ok(p) = Arc::try_unwrap(p) {
                let _ = p.undeclare().await;
            }
        }
    }
}

/// How often the published count is added to the hub's (one lock per this many samples).
const COUNT_EVERY: u64 = 64;

/// One port task's publishers (looked up once per SOU and stream) and its published count.
pub struct PortPublisher {
    all: Arc<Publishers>,
    /// A port delivers one SOU (two streams for a raw-mode unit): a short list beats a map.
    mine: Vec<(StreamKind, String, Arc<AdvancedPublisher<'static>>)>,
    count: u64,
}

impl PortPublisher {
    /// Publishes one encoded sample of `sou`'s `kind` stream; a failure is counted as an overflow
    /// (the sample is still in the hub's history, where a recorder fills the gap from).
    pub fn put(&mut self, kind: StreamKind, sou: &str, payload: Vec<u8>) {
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
        // Synchronous: with CongestionControl::Drop it waits at most `wait_before_drop` (above).
        if let Err(e) = publisher.put(payload).wait() {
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
