//! The bridge's queryables: status (JSON), control (`reset <SOU|all>`) and history (recent samples
//! of one SOU by sequence range, for recorders filling gaps that Zenoh's own recovery missed).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mocap_wire::{encode, keys, SeqRange};
use serde_json::json;
use tokio::sync::{mpsc, oneshot};
use tokio_util::sync::CancellationToken;

use crate::hub::Hub;
use crate::port::PortCmd;

/// The running port tasks, by path, and their command channels.
pub type PortTable = Arc<Mutex<BTreeMap<PathBuf, mpsc::Sender<PortCmd>>>>;

pub async fn serve_status(session: zenoh::Session, hub: Arc<Hub>, shutdown: CancellationToken) -> zenoh::Result<()> {
    let q = session.declare_queryable(keys::bridge_status(&hub.rig)).await?;
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => break,
            query = q.recv_async() => {
                let Ok(query) = query else { break };
                let body = hub.status(json!({})).to_string();
                if let Err(e) = query.reply(query.key_expr().clone(), body).await {
                    tracing::debug!("status reply failed: {e}");
                }
            }
        }
    }
    Ok(())
}

pub async fn serve_control(
    session: zenoh::Session,
    hub: Arc<Hub>,
    ports: PortTable,
    shutdown: CancellationToken,
) -> zenoh::Result<()> {
    let q = session.declare_queryable(keys::bridge_control(&hub.rig)).await?;
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => break,
            query = q.recv_async() => {
                let Ok(query) = query else { break };
                let text = query
                    .payload()
                    .and_then(|p| p.try_to_string().ok().map(|s| s.trim().to_string()))
                    .unwrap_or_default();
                let reply = control(&text, &hub, &ports).await;
                let ok = reply["ok"].as_bool().unwrap_or(false);
                let body = reply.to_string();
                let r = if ok {
                    query.reply(query.key_expr().clone(), body).await
                } else {
                    query.reply_err(body).await
                };
                if let Err(e) = r {
                    tracing::debug!("control reply failed: {e}");
                }
            }
        }
    }
    Ok(())
}

async fn control(text: &str, hub: &Hub, ports: &PortTable) -> serde_json::Value {
    let mut words = text.split_whitespace();
    match (words.next(), words.next(), words.next()) {
        (Some("reset"), Some(target), None) => {
            let status = hub.status(json!({}));
            // Which ports carry the target SOU(s).
            let wanted: Vec<PathBuf> = status["ports"]
                .as_array()
                .into_iter()
                .flatten()
                .filter(|p| target == "all" || p["sou"].as_str() == Some(target))
                .filter_map(|p| p["path"].as_str().map(PathBuf::from))
                .collect();
            if wanted.is_empty() {
                return json!({ "ok": false, "error": format!("no port carries SOU {target:?}") });
            }
            let mut results = Vec::new();
            let mut all_ok = true;
            for path in wanted {
                let tx = ports.lock().unwrap_or_else(|p| p.into_inner()).get(&path).cloned();
                let r = match tx {
                    None => Err(format!("{} has no running task", path.display())),
                    Some(tx) => {
                        let (rtx, rrx) = oneshot::channel();
                        if tx.send(PortCmd::Reset(rtx)).await.is_err() {
                            Err(format!("{} has stopped", path.display()))
                        } else {
                            match tokio::time::timeout(Duration::from_secs(2), rrx).await {
                                Ok(Ok(r)) => r,
                                _ => Err(format!("{}: no answer", path.display())),
                            }
                        }
                    }
                };
                all_ok &= r.is_ok();
                results.push(json!({ "port": path, "ok": r.is_ok(), "error": r.err() }));
            }
            json!({ "ok": all_ok, "command": text, "results": results })
        }
        _ => json!({
            "ok": false,
            "error": format!("unknown command {text:?}; expected: reset <SOU|all>"),
        }),
    }
}

pub async fn serve_history(session: zenoh::Session, hub: Arc<Hub>, shutdown: CancellationToken) -> zenoh::Result<()> {
    let q = session.declare_queryable(keys::bridge_history(&hub.rig, "*")).await?;
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => break,
            query = q.recv_async() => {
                let Ok(query) = query else { break };
                let sou = keys::sou_of_history_key(query.key_expr().as_str()).map(str::to_string);
                let range = SeqRange::from_parameters(query.parameters().as_str());
                match (sou, range) {
                    (Some(sou), Ok(range)) => {
                        let key = keys::bridge_history(&hub.rig, &sou);
                        for s in hub.history(&sou, range) {
                            if query.reply(key.clone(), encode(&s)).await.is_err() {
                                break;
                            }
                        }
                    }
                    (None, _) => {
                        let _ = query.reply_err("history: ask for one SOU, mocap/<rig>/bridge/history/<SOU>").await;
                    }
                    (_, Err(e)) => {
                        let _ = query.reply_err(format!("history: {e}")).await;
                    }
                }
            }
        }
    }
    Ok(())
}
