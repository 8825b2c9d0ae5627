//! End-to-end tests: the real binaries, real pseudo-terminals, real Zenoh sessions on loopback, and
//! (as root) real network namespaces with injected packet loss. One test binary, a module per area.

mod accuracy;
mod blender;
mod bridge;
mod fuse;
mod launch;
mod one_node;
mod python;
mod recorder;
mod secure;
mod sim_v3;
mod stream;
mod studio;

/// The tests that stream units at full rate in real time and judge their timing (the BROAD trials
/// fed through the bridge at 285.7 Hz, raw-mode units at 200 Hz over a stalled or lossy link, the
/// v3 joint-angle chain, the live-vs-offline fusion of a recorded raw session) take this lock and
/// run one at a time; every other test still runs beside them. Two of them at once on a 2-core
/// machine starve each other (measured: the BROAD feeder 623 ms late, so the bridge's clock
/// tracking drifted to 0.054° from `fuse`; a recorder's stop after the stall over 60 s; a debug
/// bridge not reading one port for 0.3 s, so its unit overran); each passes alone.
pub async fn full_rate() -> tokio::sync::MutexGuard<'static, ()> {
    static LOCK: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());
    LOCK.lock().await
}
