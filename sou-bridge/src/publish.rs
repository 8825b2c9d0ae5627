//! Where samples are published: one Zenoh `AdvancedPublisher` per SOU and stream, on
//! `mocap/<rig>/sou/<SOU>` (and, for raw-mode units, `mocap/<rig>/raw/<SOU>`), put from the port
//! task that read the sample.
//!
//! Each publisher keeps a sample cache (so subscribers can recover gaps after a Wi-Fi blip), sends
//! heartbeats (so a subscriber notices losing the *last* samples too), lets Zenoh batch (measured:
//! `express` costs 10× in throughput and gains nothing in p99 latency at 12 × 100 Hz) and uses
//! `CongestionControl::Drop`, so a put waits at most Zenoh's `wait_before_drop` (1 ms by default)
//! for room in a backed-up queue and then drops (FACTS.md: with `Block` a put can stall its caller
//! for seconds), and a stalled link never stalls the bridge (tested at full raw rate through a
//! stalled link: `recorder::a_stalled_link_never_slows_the_bridge_reading_raw_units`). A dropped
//! sample is still in the cache and in the hub's history, and the end-to-end sequence numbers
//! reveal the gap.
//! Putting from the port task itself, not through a publisher thread, saves a thread wake-up per
//! sample (measured: the handoff was a quarter of the bridge's CPU at 12 sensors × 200 Hz).
//!
//! Tried and rejected: running the port tasks on Zenoh's own TX runtime, so that a put wakes
//! Zenoh's writer on the same thread (19 % less bridge CPU at 12 sensors × 200 Hz, one TCP send and
//! one thread wake-up per frame). It deadlocks: zenoh-ext's cache answers a query while holding
//! its lock and waits for room in the link's queue, while a put from the TX thread waits for that
//! lock, so the queue is never emptied; the recorder's recovery query then times out
//! (`secure::roles_hold_for_every_identity` caught it). Whatever a port task calls must never wait
//! on the thread that drains Zenoh's queue.
//!
//! The same lock bounds how long a put can wait even without that: zenoh-ext replies to a
//! recovery query from inside its cache's read lock, and a put must take the write lock. With the
//! default `Block` replies, a reply on a stalled link waits up to Zenoh's `wait_before_close` (5 s),
//! and the port task behind it stopped reading for that long (a unit dropped 648 frames on a full
//! port buffer in `recorder::a_stalled_link_never_slows_the_bridge_reading_raw_units`). So the
//! cache replies with `CongestionControl::Drop`: on a backed-up link the first reply waits at most
//! `wait_before_drop` (1 ms), and once Zenoh marks the queue congested the rest of the answer drops
//! at once (zenoh-transport's pipeline), so a whole-cache answer holds the lock about 1 ms, not
//! the up to 5 s of a `Block` reply. A recovery reply so dropped is not lost to a recorder: it fills what is
//! still missing from the bridge's history queryable (serve.rs), which holds no lock a put needs.
//!
//! Publishers live as long as the bridge: a unit unplugged and plugged back, on any port, goes on
//! with the same publisher and cache.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mocap_wire::keys;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;
use zenoh_ext::{AdvancedPublisher, AdvancedPublisherBuilderExt, CacheConfig, MissDetectionConfig, RepliesConfig};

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
        // The cache answers a query while holding its lock, which every put needs: its replies
        // must not wait on a stalled link (the default, `Block`, waits up to 5 s a reply; below).
        .cache(
            CacheConfig::default()
                .max_samples(settings.cache_samples)
                .replies_config(RepliesConfig::default().congestion_control(CongestionControl::Drop)),
        )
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
