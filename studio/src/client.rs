//! One browser's WebSocket: a reader that checks and runs its commands, and a writer that sends the
//! selected rig's frames and panels, throttled, plus the replies.
//!
//! Nothing here can hold up the node or another browser: the feeds are `watch` channels (only the
//! latest value is kept), replies go through a small bounded queue that drops when full, a send that
//! does not complete within [`SEND_TIMEOUT`] closes this connection, and at most [`MAX_IN_FLIGHT`]
//! commands per browser run at once. Control commands are rate-limited per connection and for all
//! of them together, `reset all` and `tpose` at most once a second per rig ([`crate::limit`]); any
//! message beyond the connection's message rate is answered with an error and not acted on; a
//! browser that sends nothing for `idle_timeout` (the page pings every 2 s) is closed.
//!
//! A page may ask for flow control (`flow`, then `ack` as it handles messages): then at most that
//! many messages are in flight, so a page that renders slowly sees the newest frame, not a backlog
//! queued in socket buffers. Without it (plain clients), the socket's own backpressure applies.
//!
//! Pose frames are sent when they arrive, paced by a token bucket (`pose_hz` tokens a second, at most
//! [`POSE_BURST`] saved): a frame that finds no token is skipped, unless nothing newer comes within
//! [`POSE_FLUSH`], when it is sent then (so the last pose of a burst is always shown).

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::ws::{Message, WebSocket};
use futures::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio::sync::{mpsc, watch, Semaphore};

use crate::command::{self, Command, Refused};
use crate::hub::{Feeds, Frame, Hub};
use crate::limit::{Bucket, Permit};

pub const SEND_TIMEOUT: Duration = Duration::from_secs(10);
pub const REPLY_QUEUE: usize = 32;
pub const MAX_IN_FLIGHT: usize = 4;
pub const POSE_BURST: f64 = 1.5;
pub const POSE_FLUSH: Duration = Duration::from_millis(50);

/// The page's flow control: its window (None: off) and how many messages it has handled.
#[derive(Debug, Clone, Copy, Default)]
struct Flow {
    window: Option<u64>,
    acked: u64,
}

fn error_msg(id: Option<u64>, message: &str) -> String {
    json!({"type": "error", "id": id, "error": message}).to_string()
}

fn queue(hub: &Hub, out: &mpsc::Sender<String>, msg: String) {
    if out.try_send(msg).is_err() {
        hub.stats.lock().unwrap_or_else(|p| p.into_inner()).replies_dropped += 1;
    }
}

/// Serves one browser until it leaves, stops reading, or the studio stops.
pub async fn serve(hub: Arc<Hub>, socket: WebSocket, rig: Option<String>, from: std::net::IpAddr, permit: Permit) {
    let _permit = permit;
    hub.stats.lock().unwrap_or_else(|p| p.into_inner()).clients += 1;
    let (mut sink, stream) = socket.split();
    let (out_tx, out_rx) = mpsc::channel::<String>(REPLY_QUEUE);
    let requested_unknown = rig.as_ref().filter(|r| !hub.knows_rig(r)).cloned();
    let initial = rig.filter(|r| hub.knows_rig(r)).or_else(|| hub.default_rig());
    let (rig_tx, rig_rx) = watch::channel(initial.clone());
    let hello = json!({
        "type": "hello", "studio": env!("CARGO_PKG_VERSION"), "three": crate::assets::THREE_VERSION.trim(),
        "rig": initial, "rigs": hub.rigs(), "body": hub.body_json,
        "limits": {"pose_hz": hub.config.pose_hz, "panel_hz": hub.config.panel_hz, "max_message": command::MAX_MESSAGE},
    });
    if send(&mut sink, hello.to_string()).await.is_err() {
        return;
    }
    if let Some(r) = requested_unknown {
        queue(&hub, &out_tx, error_msg(None, &format!("no rig {r:?} publishes here (known: {:?})", hub.rigs())));
    }
    let (flow_tx, flow_rx) = watch::channel(Flow::default());
    let reader = tokio::spawn(read(hub.clone(), stream, out_tx, rig_tx, flow_tx, from));
    write(&hub, &mut sink, out_rx, rig_rx, flow_rx).await;
    reader.abort();
    let _ = sink.close().await;
}

#[derive(Debug)]
struct Closed;

async fn send(sink: &mut futures::stream::SplitSink<WebSocket, Message>, text: String) -> Result<(), Closed> {
    match tokio::time::timeout(SEND_TIMEOUT, sink.send(Message::Text(text.into()))).await {
        Ok(Ok(())) => Ok(()),
        _ => Err(Closed),
    }
}

type PoseRx = watch::Receiver<Option<Arc<Frame>>>;
type PanelRx = watch::Receiver<Option<Arc<str>>>;

fn split(f: Option<Feeds>) -> (Option<PoseRx>, Option<PanelRx>) {
    match f {
        Some(f) => (Some(f.pose), Some(f.panel)),
        None => (None, None),
    }
}

async fn changed<T>(rx: Option<&mut watch::Receiver<T>>) -> bool {
    match rx {
        Some(r) => r.changed().await.is_ok(),
        None => std::future::pending().await,
    }
}

async fn sleep_until(t: Option<Instant>) {
    match t {
        Some(t) => tokio::time::sleep_until(t.into()).await,
        None => std::future::pending().await,
    }
}

async fn write(
    hub: &Arc<Hub>,
    sink: &mut futures::stream::SplitSink<WebSocket, Message>,
    mut out_rx: mpsc::Receiver<String>,
    mut rig_rx: watch::Receiver<Option<String>>,
    mut flow_rx: watch::Receiver<Flow>,
) {
    let rate = hub.config.pose_hz;
    // The hello went out already.
    let mut sent: u64 = 1;
    let panel_every = Duration::from_secs_f64(1.0 / hub.config.panel_hz);
    let mut rig: Option<String> = rig_rx.borrow_and_update().clone();
    let (mut pose_rx, mut panel_rx) = split(rig.as_deref().and_then(|r| hub.feeds(r)));
    let mut tokens = 1.0f64;
    let mut refilled = Instant::now();
    let mut pending_pose: Option<(Arc<Frame>, Instant)> = None;
    let mut last_panel: Option<Instant> = None;
    let mut panel_due: Option<Instant> = None;
    let mut idle = tokio::time::interval(Duration::from_secs(1));
    idle.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    if let Some(p) = &mut panel_rx {
        p.mark_changed();
    }
    let slow = |hub: &Hub| hub.stats.lock().unwrap_or_else(|p| p.into_inner()).clients_closed_slow += 1;
    loop {
        let mut to_send: Option<(String, Option<Instant>)> = None;
        let mut is_panel = false;
        let flow = *flow_rx.borrow();
        let blocked = flow.window.is_some_and(|w| sent.saturating_sub(flow.acked) >= w);
        tokio::select! {
            _ = hub.shutdown.cancelled() => break,
            r = flow_rx.changed() => {
                // Re-evaluated at the top of the loop: held frames and panels go out when unblocked.
                if r.is_err() { break; }
            }
            r = rig_rx.changed() => {
                if r.is_err() { break; }
                rig = rig_rx.borrow_and_update().clone();
                (pose_rx, panel_rx) = split(rig.as_deref().and_then(|r| hub.feeds(r)));
                pending_pose = None;
                if let Some(p) = &mut panel_rx { p.mark_changed(); }
                if let Some(p) = &mut pose_rx { p.mark_changed(); }
            }
            ok = changed(pose_rx.as_mut()) => {
                if !ok { pose_rx = None; continue; }
                let frame = pose_rx.as_mut().and_then(|p| p.borrow_and_update().clone());
                if let Some(frame) = frame {
                    let now = Instant::now();
                    tokens = (tokens + now.duration_since(refilled).as_secs_f64() * rate).min(POSE_BURST);
                    refilled = now;
                    if tokens >= 1.0 && !blocked {
                        tokens -= 1.0;
                        pending_pose = None;
                        to_send = Some((frame.json.to_string(), Some(frame.arrived)));
                    } else {
                        hub.stats.lock().unwrap_or_else(|p| p.into_inner()).pose_skipped += 1;
                        pending_pose = Some((frame, now + POSE_FLUSH));
                    }
                }
            }
            _ = sleep_until(pending_pose.as_ref().map(|p| p.1)), if !blocked => {
                if let Some((frame, _)) = pending_pose.take() {
                    let now = Instant::now();
                    tokens = ((tokens + now.duration_since(refilled).as_secs_f64() * rate).min(POSE_BURST) - 1.0).max(0.0);
                    refilled = now;
                    to_send = Some((frame.json.to_string(), None));
                }
            }
            ok = changed(panel_rx.as_mut()) => {
                if !ok { panel_rx = None; continue; }
                let now = Instant::now();
                match last_panel {
                    _ if blocked => panel_due = Some(now),
                    Some(t) if now.duration_since(t) < panel_every => panel_due = Some(t + panel_every),
                    _ => {
                        if let Some(p) = panel_rx.as_mut().and_then(|p| p.borrow_and_update().clone()) {
                            last_panel = Some(now);
                            is_panel = true;
                            to_send = Some((p.to_string(), None));
                        }
                    }
                }
            }
            _ = sleep_until(panel_due), if !blocked => {
                panel_due = None;
                if let Some(p) = panel_rx.as_mut().and_then(|p| p.borrow_and_update().clone()) {
                    last_panel = Some(Instant::now());
                    is_panel = true;
                    to_send = Some((p.to_string(), None));
                }
            }
            m = out_rx.recv() => {
                match m {
                    Some(m) => to_send = Some((m, None)),
                    None => break,
                }
            }
            _ = idle.tick() => {
                // A browser that connected before any rig published gets the first one that does.
                if rig.is_none() {
                    if let Some(r) = hub.default_rig() {
                        rig = Some(r.clone());
                        (pose_rx, panel_rx) = split(hub.feeds(&r));
                        if let Some(p) = &mut panel_rx { p.mark_changed(); }
                        to_send = Some((json!({"type": "selected", "rig": r, "rigs": hub.rigs()}).to_string(), None));
                    }
                }
            }
        }
        if let Some((text, arrived)) = to_send {
            sent += 1;
            if send(sink, text).await.is_err() {
                slow(hub);
                tracing::info!("a browser stopped reading (or left): its connection is closed");
                break;
            }
            let mut s = hub.stats.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(a) = arrived {
                s.pose_sent += 1;
                if s.pose_latency_us.len() >= 200_000 {
                    s.pose_latency_us.pop_front();
                }
                s.pose_latency_us.push_back(a.elapsed().as_micros().min(u32::MAX as u128) as u32);
            } else if is_panel {
                s.panels_sent += 1;
            }
        }
    }
}

async fn read(
    hub: Arc<Hub>,
    mut stream: futures::stream::SplitStream<WebSocket>,
    out: mpsc::Sender<String>,
    rig_tx: watch::Sender<Option<String>>,
    flow_tx: watch::Sender<Flow>,
    from: std::net::IpAddr,
) {
    let in_flight = Arc::new(Semaphore::new(MAX_IN_FLIGHT));
    let bad = |hub: &Hub| hub.stats.lock().unwrap_or_else(|p| p.into_inner()).bad_messages += 1;
    let limits = hub.guard.limits.clone();
    let mut commands = Bucket::new(limits.commands_per_s, limits.command_burst);
    let mut messages = Bucket::new(limits.messages_per_s, limits.message_burst);
    let mut noted: Option<Instant> = None;
    loop {
        let m = match tokio::time::timeout(limits.idle_timeout, stream.next()).await {
            Ok(Some(m)) => m,
            Ok(None) => break,
            Err(_) => {
                tracing::info!("a browser at {from} sent nothing for {:?}: its connection is closed", limits.idle_timeout);
                break;
            }
        };
        if !matches!(m, Ok(Message::Close(_)) | Err(_)) {
            let now = Instant::now();
            if messages.take(now).is_err() {
                hub.guard.message_refused();
                // One error a second, not one per flooded message.
                if noted.is_none_or(|t| now.duration_since(t) >= Duration::from_secs(1)) {
                    noted = Some(now);
                    queue(&hub, &out, error_msg(None, &format!("too many messages (at most {} a second): ignored", limits.messages_per_s)));
                }
                continue;
            }
        }
        let text = match m {
            Ok(Message::Text(t)) => t,
            Ok(Message::Binary(b)) => {
                bad(&hub);
                queue(&hub, &out, error_msg(None, &format!("binary message of {} bytes: commands are JSON text", b.len())));
                continue;
            }
            Ok(Message::Close(_)) => break,
            Ok(_) => continue,
            Err(e) => {
                // Oversized frames and protocol errors end the connection (the transport cannot resync).
                bad(&hub);
                tracing::info!("browser WebSocket error, closing it: {e}");
                break;
            }
        };
        let cmd = match command::parse(text.as_str()) {
            Ok(c) => c,
            Err(Refused { id, message }) => {
                bad(&hub);
                queue(&hub, &out, error_msg(id, &message));
                continue;
            }
        };
        match &cmd {
            Command::Ping { id, t } => queue(&hub, &out, json!({"type": "pong", "id": id, "t": t}).to_string()),
            Command::Flow { window, .. } => {
                let w = *window;
                flow_tx.send_modify(|f| f.window = Some(w));
            }
            Command::Ack { n, .. } => {
                let n = *n;
                flow_tx.send_if_modified(|f| {
                    let grew = n > f.acked;
                    f.acked = f.acked.max(n);
                    grew
                });
            }
            Command::Select { id, rig } => {
                if hub.knows_rig(rig) {
                    rig_tx.send_replace(Some(rig.clone()));
                    queue(&hub, &out, json!({"type": "selected", "id": id, "rig": rig, "rigs": hub.rigs()}).to_string());
                } else {
                    queue(&hub, &out, error_msg(*id, &format!("no rig {rig:?} publishes here (known: {:?})", hub.rigs())));
                }
            }
            _ => {
                let rig = cmd.rig().map(str::to_string).or_else(|| rig_tx.borrow().clone());
                if let Err(why) = hub.guard.command(&mut commands, &cmd, rig.as_deref(), from) {
                    queue(
                        &hub,
                        &out,
                        json!({"type": "reply", "id": cmd.id(), "cmd": cmd.name(), "rig": rig, "ok": false,
                        "error": why, "replies": []})
                        .to_string(),
                    );
                    continue;
                }
                let Ok(permit) = in_flight.clone().try_acquire_owned() else {
                    queue(&hub, &out, error_msg(cmd.id(), &format!("{} commands already waiting for replies; try again", MAX_IN_FLIGHT)));
                    continue;
                };
                let (hub2, out2) = (hub.clone(), out.clone());
                let rig = rig_tx.borrow().clone();
                tokio::spawn(async move {
                    let reply: Value = command::execute(&hub2, &cmd, rig.as_deref()).await;
                    queue(&hub2, &out2, reply.to_string());
                    drop(permit);
                });
            }
        }
    }
}
