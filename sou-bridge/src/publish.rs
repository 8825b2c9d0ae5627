//! Where samples are published: one dedicated thread, off the tokio workers, one Zenoh
//! `AdvancedPublisher` per SOU on `mocap/<rig>/sou/<SOU>`.
//!
//! Each publisher keeps a sample cache (so subscribers can recover gaps after a Wi-Fi blip), sends
//! heartbeats (so a subscriber notices losing the *last* samples too), lets Zenoh batch (measured:
//! `express` costs 10× in throughput and gains nothing in p99 latency at 12 × 100 Hz) and uses
//! `CongestionControl::Drop` so a stalled link never stalls the bridge: a dropped sample is still in
//! the cache and in the hub's history, and the end-to-end sequence numbers reveal the gap.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use mocap_wire::{encode, keys, SouSample};
use tokio::sync::mpsc;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;
use zenoh_ext::{AdvancedPublisher, AdvancedPublisherBuilderExt, CacheConfig, MissDetectionConfig};

use crate::hub::Hub;

#[derive(Debug, Clone)]
pub struct PublishSettings {
    /// Samples kept per SOU by the Zenoh cache.
    pub cache_samples: usize,
    pub heartbeat: Duration,
}

/// Declares the publisher of one SOU, configured as the bridge publishes.
pub fn declare(
    session: &zenoh::Session,
    rig: &str,
    sou: &str,
    settings: &PublishSettings,
) -> zenoh::Result<AdvancedPublisher<'static>> {
    session
        .declare_publisher(keys::sou(rig, sou))
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::DataHigh)
        .cache(CacheConfig::default().max_samples(settings.cache_samples))
        .sample_miss_detection(MissDetectionConfig::default().heartbeat(settings.heartbeat))
        .publisher_detection()
        .wait()
}

/// Starts the publisher thread; it ends when every sender of `rx` is dropped.
pub fn start(
    session: zenoh::Session,
    hub: Arc<Hub>,
    settings: PublishSettings,
    mut rx: mpsc::Receiver<SouSample>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new().name("sou-publish".into()).spawn(move || {
        let mut pubs: HashMap<String, AdvancedPublisher<'static>> = HashMap::new();
        let mut count = 0u64;
        while let Some(sample) = rx.blocking_recv() {
            let publisher = match pubs.get(&sample.sou) {
                Some(p) => p,
                None => {
                    let key = keys::sou(&hub.rig, &sample.sou);
                    match declare(&session, &hub.rig, &sample.sou, &settings) {
                        Ok(p) => {
                            tracing::info!("publishing {key} (cache {} samples)", settings.cache_samples);
                            pubs.entry(sample.sou.clone()).or_insert(p)
                        }
                        Err(e) => {
                            tracing::error!("cannot declare publisher {key}: {e}");
                            hub.publish_overflow();
                            continue;
                        }
                    }
                }
            };
            if let Err(e) = publisher.put(encode(&sample)).wait() {
                tracing::warn!("put on {} failed: {e}", publisher.key_expr());
                hub.publish_overflow();
            } else {
                count += 1;
                if count.is_multiple_of(64) {
                    hub.published(64);
                }
            }
        }
        hub.published(count % 64);
        for (_, p) in pubs {
            let _ = p.undeclare().wait();
        }
    })
}
