//! One name, one node: a node that serves a control key claims it with a Zenoh liveliness token on
//! that very key, and refuses to start when another node already holds it; a controller refuses to
//! treat replies from two nodes on one exact key as an answer.
//!
//! Why: the secure profile's access control authorises identities, not processes. A second process
//! holding the recorder's certificate and password could declare the same control queryable beside
//! the running recorder; every command then reached both and two replies came back. Nothing in Zenoh
//! forbids two queryables on one key, so the nodes and the controllers do it here.
//!
//! The contract (docs/wire.md §2): a recorder, a stream processor and a bridge each hold a
//! liveliness token on their own control key (`mocap/<rig>/recorder/<name>/control`,
//! `<prefix>/processor/<name>/control`, `mocap/<rig>/bridge/control`) for as long as they run.
//! Before declaring any queryable, [`claim`] asks for tokens on that key (for [`claim_wait`],
//! 1 s by default) and fails if one answers.
//!
//! What remains: two nodes that start within one check window of each other can both find the key
//! free and both declare it. The token cannot tell them apart afterwards (Zenoh's routing hands a
//! session one declaration per key, however many nodes hold it, so a liveliness subscriber never
//! sees the second token). What does tell them apart is the replies: each queryable reply carries
//! its replier's id. So the claim keeps a watch that queries the node's own status key a moment
//! after start and then every [`WATCH_EVERY`], and logs an error (at most once per
//! [`WATCH_REPORT_EVERY`]) when a node other than this one answers it. That is a warning to the
//! operator, not a lock: both nodes keep running, and the controllers refuse their double replies.

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use zenoh::query::{ConsolidationMode, QueryTarget, Reply};

/// How long [`claim`] looks for a token already on the key, unless `MOCAP_CLAIM_WAIT_MS` says
/// otherwise (0–10000 ms).
pub const CLAIM_WAIT: Duration = Duration::from_secs(1);

/// How often the watch of a claim queries the node's own status key for a second replier.
pub const WATCH_EVERY: Duration = Duration::from_secs(10);

/// How often the watch may report the same double at most.
pub const WATCH_REPORT_EVERY: Duration = Duration::from_secs(60);

/// The check window: `MOCAP_CLAIM_WAIT_MS` (milliseconds, 0–10000) or [`CLAIM_WAIT`].
pub fn claim_wait() -> Duration {
    std::env::var("MOCAP_CLAIM_WAIT_MS")
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok())
        .filter(|ms| *ms <= 10_000)
        .map(Duration::from_millis)
        .unwrap_or(CLAIM_WAIT)
}

/// A node's hold on its control key: the liveliness token (undeclared when this is dropped or the
/// session closes; peers see it go within a fraction of a second on a clean close) and the watch.
pub struct Claim {
    key: String,
    _token: zenoh::liveliness::LivelinessToken,
    watch: Option<tokio::task::JoinHandle<()>>,
}

impl Claim {
    /// The claimed control key.
    pub fn key(&self) -> &str {
        &self.key
    }
}

impl Drop for Claim {
    fn drop(&mut self) {
        if let Some(w) = self.watch.take() {
            w.abort();
        }
    }
}

/// The error a node stops with when `key` is already served.
pub fn already_served(what: &str, key: &str) -> String {
    format!(
        "another node already serves {key} (its liveliness token answered): refusing to start a second {what} \
         under the same name; stop the other one or give this one another name"
    )
}

/// Claims `control_key` for this node (`what`: "recorder", "bridge", "stream processor", for the
/// error): fails with [`already_served`] if a liveliness token on it answers within [`claim_wait`],
/// else declares the token. Call it before declaring the key's queryable. With `status_key`, the
/// claim also watches that key for replies from a second node (see the module's text).
pub async fn claim(session: &zenoh::Session, what: &str, control_key: &str, status_key: Option<&str>) -> anyhow::Result<Claim> {
    claim_within(session, what, control_key, status_key, claim_wait()).await
}

/// [`claim`] with an explicit check window.
pub async fn claim_within(
    session: &zenoh::Session,
    what: &str,
    control_key: &str,
    status_key: Option<&str>,
    wait: Duration,
) -> anyhow::Result<Claim> {
    if token_present(session, control_key, wait).await? {
        anyhow::bail!(already_served(what, control_key));
    }
    let token = session
        .liveliness()
        .declare_token(control_key.to_string())
        .await
        .map_err(|e| anyhow::anyhow!("declaring the liveliness token on {control_key}: {e}"))?;
    let watch = status_key.map(|status| {
        let (session, control, status) = (session.clone(), control_key.to_string(), status.to_string());
        tokio::spawn(async move { watch(session, control, status, wait.max(Duration::from_millis(500)) * 2).await })
    });
    Ok(Claim { key: control_key.to_string(), _token: token, watch })
}

/// Whether a liveliness token on `key` answers within `wait`. The question is asked again every
/// 200 ms of the window: a peer that has just opened its session may not be linked yet to the node
/// holding the token (peers find each other by gossip, after the session is open), and one answer is
/// enough. Through a router (client mode) the first answer is already complete.
async fn token_present(session: &zenoh::Session, key: &str, wait: Duration) -> anyhow::Result<bool> {
    let deadline = Instant::now() + wait;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let replies = session
            .liveliness()
            .get(key.to_string())
            .timeout(left.clamp(Duration::from_millis(100), Duration::from_millis(500)))
            .await
            .map_err(|e| anyhow::anyhow!("asking for liveliness tokens on {key}: {e}"))?;
        while let Ok(r) = replies.recv_async().await {
            if r.result().is_ok() {
                return Ok(true);
            }
        }
        if Instant::now() >= deadline {
            return Ok(false);
        }
        tokio::time::sleep(Duration::from_millis(200).min(deadline.saturating_duration_since(Instant::now()))).await;
    }
}

/// Queries `status` now and then; logs when a node other than this one answers it.
async fn watch(session: zenoh::Session, control: String, status: String, first: Duration) {
    let mut last_report: Option<Instant> = None;
    let mut unreported = 0u64;
    tokio::time::sleep(first).await;
    loop {
        if let Ok(others) = others_answering(&session, &status).await {
            if !others.is_empty() {
                if last_report.is_none_or(|t| t.elapsed() >= WATCH_REPORT_EVERY) {
                    tracing::error!(
                        "another node (zid {}) also serves {status}, and so most likely {control}: two nodes run under this \
                         name and both act on every command sent to it; stop one of them ({} similar reports suppressed)",
                        others.into_iter().collect::<Vec<_>>().join(", "),
                        unreported
                    );
                    last_report = Some(Instant::now());
                    unreported = 0;
                } else {
                    unreported += 1;
                }
            }
        }
        tokio::time::sleep(WATCH_EVERY).await;
    }
}

/// The sessions other than this one whose queryables answer `status`.
pub async fn others_answering(session: &zenoh::Session, status: &str) -> anyhow::Result<BTreeSet<String>> {
    let me = session.zid();
    let replies = get_all(session, status, None, Duration::from_secs(2)).await?;
    Ok(replies.iter().filter_map(|r| r.replier_id()).filter(|id| id.zid() != me).map(|id| id.zid().to_string()).collect())
}

/// Queries exactly `key` (`payload`, if any, as the command) and returns every reply, from every
/// queryable on the key (no consolidation, target all), within `timeout`.
pub async fn get_all(session: &zenoh::Session, key: &str, payload: Option<&str>, timeout: Duration) -> anyhow::Result<Vec<Reply>> {
    let mut get = session.get(key).target(QueryTarget::All).consolidation(ConsolidationMode::None).timeout(timeout);
    if let Some(p) = payload {
        get = get.payload(p.to_string());
    }
    let replies = get.await.map_err(|e| anyhow::anyhow!("query {key}: {e}"))?;
    let mut out = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        out.push(r);
    }
    Ok(out)
}

/// A controller's rule for the replies to a command (or a status query) on one exact key: a node
/// answers such a query once, so more than one reply, or replies from more than one replier, mean two
/// nodes serve the key. A command has then already reached both; the point is that the operator is
/// told, and that neither reply is taken for the answer.
pub fn one_reply(key: &str, replies: &[Reply]) -> anyhow::Result<()> {
    check(key, replies, true)
}

/// [`one_reply`] for a key whose one node may send many replies (a bridge's history pages): only
/// replies from more than one replier (Zenoh session and queryable) are refused.
pub fn one_responder(key: &str, replies: &[Reply]) -> anyhow::Result<()> {
    check(key, replies, false)
}

fn check(key: &str, replies: &[Reply], once: bool) -> anyhow::Result<()> {
    let repliers: BTreeSet<String> =
        replies.iter().map(|r| r.replier_id().map(|id| format!("{}/{}", id.zid(), id.eid())).unwrap_or_else(|| "?".into())).collect();
    if repliers.len() > 1 || (once && replies.len() > 1) {
        anyhow::bail!(
            "two nodes answer {key}: {} replies from {} (zid/entity); refusing to treat either reply as the answer. \
             A command reached every one of them; stop the node that should not be there (one name, one node)",
            replies.len(),
            repliers.into_iter().collect::<Vec<_>>().join(", ")
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    async fn peer(connect: Option<&str>) -> (zenoh::Session, String) {
        let mut c = zenoh::Config::default();
        c.insert_json5("mode", "\"peer\"").unwrap();
        c.insert_json5("listen/endpoints", "[\"tcp/127.0.0.1:0\"]").unwrap();
        c.insert_json5("scouting/multicast/enabled", "false").unwrap();
        if let Some(l) = connect {
            c.insert_json5("connect/endpoints", &format!("[\"{l}\"]")).unwrap();
        }
        let s = zenoh::open(c).await.unwrap();
        let loc = s.info().locators().await.into_iter().next().unwrap().to_string();
        (s, loc)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_second_claim_on_one_key_is_refused_and_the_key_is_free_again_after_the_first_goes() {
        let (a, loc) = peer(None).await;
        let (b, _) = peer(Some(&loc)).await;
        let key = "mocap/claimtest/recorder/r1/control";
        let first = claim_within(&a, "recorder", key, None, Duration::from_millis(500)).await.expect("the key is free");
        let e = claim_within(&b, "recorder", key, None, Duration::from_millis(500)).await.err().expect("a second claim must fail");
        let msg = format!("{e:#}");
        assert!(msg.contains(key) && msg.contains("another node already serves"), "{msg}");
        // Another key of the same shape is free.
        let other = claim_within(&b, "recorder", "mocap/claimtest/recorder/r2/control", None, Duration::from_millis(300)).await;
        assert!(other.is_ok());
        drop(first);
        let t = Instant::now();
        let again = loop {
            match claim_within(&b, "recorder", key, None, Duration::from_millis(100)).await {
                Ok(c) => break c,
                Err(_) if t.elapsed() < Duration::from_secs(3) => tokio::time::sleep(Duration::from_millis(50)).await,
                Err(e) => panic!("the key stayed claimed after the first holder went: {e:#}"),
            }
        };
        assert_eq!(again.key(), key);
        a.close().await.unwrap();
        b.close().await.unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn two_queryables_on_one_key_are_two_responders() {
        let (a, loc) = peer(None).await;
        let (b, _) = peer(Some(&loc)).await;
        let key = "mocap/claimtest/bridge/control";
        let qa = a
            .declare_queryable(key)
            .callback(|q| {
                let _ = zenoh::Wait::wait(q.reply(q.key_expr().clone(), "a"));
            })
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(300)).await;
        let one = get_all(&b, key, Some("reset all"), Duration::from_secs(2)).await.unwrap();
        assert_eq!(one.len(), 1);
        one_reply(key, &one).expect("one node, one reply");
        let qb = b
            .declare_queryable(key)
            .callback(|q| {
                let _ = zenoh::Wait::wait(q.reply(q.key_expr().clone(), "b"));
            })
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(300)).await;
        let two = get_all(&b, key, Some("reset all"), Duration::from_secs(2)).await.unwrap();
        assert_eq!(two.len(), 2, "both queryables must be reached");
        let e = format!("{:#}", one_reply(key, &two).unwrap_err());
        assert!(one_responder(key, &two).is_err(), "two sessions are two responders");
        assert!(
            e.contains("two nodes answer mocap/claimtest/bridge/control") && e.contains("refusing to treat either reply as the answer"),
            "{e}"
        );
        drop((qa, qb));
        a.close().await.unwrap();
        b.close().await.unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_watch_tells_this_node_from_another_on_its_status_key() {
        let (a, loc) = peer(None).await;
        let (b, _) = peer(Some(&loc)).await;
        let key = "mocap/claimtest/processor/p/status";
        let reply = |q: zenoh::query::Query| {
            let _ = zenoh::Wait::wait(q.reply(q.key_expr().clone(), "{}"));
        };
        let _qa = a.declare_queryable(key).callback(reply).await.unwrap();
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(others_answering(&a, key).await.unwrap().is_empty(), "its own reply is not another node");
        let _qb = b.declare_queryable(key).callback(reply).await.unwrap();
        tokio::time::sleep(Duration::from_millis(300)).await;
        let others = others_answering(&a, key).await.unwrap();
        assert_eq!(others.into_iter().collect::<Vec<_>>(), vec![b.zid().to_string()]);
    }
}
