//! The network side of `mocap-process stream`: subscribe, feed the [`Streamer`], publish frames on
//! `<prefix>/pose` and `<prefix>/joint/<node>`, answer `<prefix>/processor/<name>/control`
//! (`tpose [seconds]`, `status`; only a query on that exact key carries a command, and every command
//! is answered) and `<prefix>/processor/<name>/status` (read-only, the same JSON as `status`).
//! It holds a liveliness token on its control key and refuses to start when another node already
//! holds one there (`mocap_node::one_node`).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use mocap_wire::{decode, encode, keys, PoseFrame, SouSample};
use serde_json::json;
use tokio_util::sync::CancellationToken;
use zenoh::qos::CongestionControl;

use crate::stream::Streamer;

#[derive(Debug, Clone)]
pub struct LiveConfig {
    /// Key expressions to read: raw `mocap/<rig>/sou/*` or another processor's `<prefix>/pose`.
    pub input: Vec<String>,
    /// Where to publish: `<output>/pose`, `<output>/joint/<node>`.
    pub output: String,
    /// This processor's name (its control key).
    pub name: String,
    /// Publish per-node JointSamples too.
    pub joints: bool,
}

/// Counters for the status reply.
#[derive(Default)]
struct Counts {
    samples: u64,
    frames: u64,
    undecodable: u64,
    /// T-pose calibrations requested by command.
    tpose_requests: u64,
}

/// Runs until `shutdown`.
pub async fn run(config: LiveConfig, streamer: Streamer, session: zenoh::Session, shutdown: CancellationToken) -> anyhow::Result<()> {
    let control_key = keys::processor_control(&config.output, &config.name);
    let status_key = keys::processor_status(&config.output, &config.name);
    // One name, one node: refuse to start when another processor already holds our control key (its
    // liveliness token answers), before publishing or declaring anything; then hold the token.
    let claim = mocap_node::one_node::claim(&session, "stream processor", &control_key, Some(&status_key)).await?;
    let streamer = Arc::new(Mutex::new(streamer));
    let counts = Arc::new(Mutex::new(Counts::default()));
    let pose_pub = session
        .declare_publisher(keys::pose_under(&config.output))
        .congestion_control(CongestionControl::Drop)
        .await
        .map_err(|e| anyhow::anyhow!("declaring {}: {e}", keys::pose_under(&config.output)))?;
    let (tx, mut rx) = tokio::sync::mpsc::channel::<(String, Vec<u8>)>(65_536);
    let mut subs = Vec::new();
    for k in &config.input {
        let tx = tx.clone();
        let sub = session
            .declare_subscriber(k.clone())
            .callback(move |s| {
                let _ = tx.try_send((s.key_expr().as_str().to_string(), s.payload().to_bytes().to_vec()));
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribing to {k}: {e}"))?;
        subs.push(sub);
    }
    drop(tx);
    let control = session.declare_queryable(control_key.clone()).await.map_err(|e| anyhow::anyhow!("declaring {control_key}: {e}"))?;
    let status_q = session.declare_queryable(status_key.clone()).await.map_err(|e| anyhow::anyhow!("declaring {status_key}: {e}"))?;
    let status = |streamer: &Mutex<Streamer>, counts: &Mutex<Counts>| {
        let st = streamer.lock().unwrap_or_else(|p| p.into_inner());
        let c = counts.lock().unwrap_or_else(|p| p.into_inner());
        json!({"ok": true, "name": config.name, "input": config.input, "output": config.output,
            "samples": c.samples, "frames": c.frames, "undecodable": c.undecodable, "tpose_requests": c.tpose_requests,
            "unknown_nodes": st.unknown_nodes, "calibrated": st.calibrated().is_some(),
            "collecting_tpose": st.collecting_tpose(), "delay_ms": st.delay_us() as f64 / 1000.0})
    };
    tracing::info!("mocap-process stream {:?}: {:?} → {}/pose; control {control_key}", config.name, config.input, config.output);
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => break,
            q = status_q.recv_async() => {
                let Ok(query) = q else { break };
                let _ = query.reply(query.key_expr().clone(), status(&streamer, &counts).to_string()).await;
            }
            q = control.recv_async() => {
                let Ok(query) = q else { break };
                let text = query.payload().map(|p| p.try_to_string().map(|s| s.trim().to_string()));
                let reply = match text {
                    _ if query.key_expr().as_str() != control_key => Err(json!({"ok": false, "error": format!(
                        "a command must be sent to exactly {control_key}, not to {}; nothing done", query.key_expr())})),
                    None => Err(json!({"ok": false, "error": "no command in the query's payload; expected: tpose [seconds] | status"})),
                    Some(Err(_)) => Err(json!({"ok": false, "error": "the command is not UTF-8 text; nothing done"})),
                    Some(Ok(text)) => {
                        let mut words = text.split_whitespace();
                        match (words.next(), words.next(), words.next()) {
                            (Some("tpose"), secs, None) => match secs.map(str::parse::<f64>).unwrap_or(Ok(2.0)) {
                                Ok(s) if s.is_finite() && s > 0.0 && s <= 60.0 => {
                                    streamer.lock().unwrap_or_else(|p| p.into_inner()).request_tpose(s);
                                    counts.lock().unwrap_or_else(|p| p.into_inner()).tpose_requests += 1;
                                    Ok(json!({"ok": true, "tpose_seconds": s, "note": "stand still in the T-pose"}))
                                }
                                _ => Err(json!({"ok": false, "error": format!("tpose {}: seconds must be a number in (0, 60]", secs.unwrap_or(""))})),
                            },
                            (Some("status"), None, None) => Ok(status(&streamer, &counts)),
                            _ => Err(json!({"ok": false, "error": format!("unknown command {text:?}; expected: tpose [seconds] | status")})),
                        }
                    }
                };
                let _ = match reply {
                    Ok(v) => query.reply(query.key_expr().clone(), v.to_string()).await,
                    Err(v) => query.reply_err(v.to_string()).await,
                };
            }
            item = rx.recv() => {
                let Some((key, bytes)) = item else { break };
                let frames = {
                    let mut st = streamer.lock().unwrap_or_else(|p| p.into_inner());
                    let r = if key.ends_with("/pose") {
                        decode::<PoseFrame>(&bytes).map(|f| st.push_pose(&f))
                    } else {
                        decode::<SouSample>(&bytes).map(|s| st.push_sou(&s))
                    };
                    match r {
                        Ok(frames) => {
                            let joints: Vec<_> = if config.joints { frames.iter().map(|f| st.joints_of(f)).collect() } else { Vec::new() };
                            counts.lock().unwrap_or_else(|p| p.into_inner()).samples += 1;
                            Some((frames, joints))
                        }
                        Err(e) => {
                            let mut c = counts.lock().unwrap_or_else(|p| p.into_inner());
                            c.undecodable += 1;
                            if c.undecodable == 1 || c.undecodable % 1000 == 0 {
                                tracing::warn!("{key}: undecodable payload ({e}); {} so far", c.undecodable);
                            }
                            None
                        }
                    }
                };
                if let Some((frames, joints)) = frames {
                    for f in &frames {
                        if let Err(e) = pose_pub.put(encode(f)).await {
                            tracing::warn!("publishing a frame: {e}");
                        }
                    }
                    for js in joints.iter().flatten() {
                        let _ = session.put(keys::joint_under(&config.output, &js.node), encode(js)).congestion_control(CongestionControl::Drop).await;
                    }
                    counts.lock().unwrap_or_else(|p| p.into_inner()).frames += frames.len() as u64;
                }
            }
        }
    }
    for s in subs {
        let _ = s.undeclare().await;
    }
    let _ = tokio::time::timeout(Duration::from_secs(1), pose_pub.undeclare()).await;
    drop(claim);
    Ok(())
}
