//! The page's commands: parsed strictly from one JSON text message, then sent as queries to the
//! control queryables that exist (docs/wire.md), each reply passed back to the page as it came.
//!
//! | page message | query |
//! |---|---|
//! | `{"cmd":"tpose","seconds":S[,"processor":P]}` | `mocap/<rig>/processor/<P>/control` ← `tpose S`, for every processor publishing `mocap/<rig>/pose` unless P is named |
//! | `{"cmd":"reset","sou":"N1"\|"all"}` | `mocap/<rig>/bridge/control` ← `reset N1` |
//! | `{"cmd":"record_start","session":NAME[,"recorder":R]}` | `mocap/<rig>/recorder/<R>/control` ← `start NAME`, every recorder that answers status unless R is named |
//! | `{"cmd":"record_mark","text":T[,"recorder":R]}` | … ← `mark T` |
//! | `{"cmd":"record_stop"[,"recorder":R]}` | … ← `stop` |
//! | `{"cmd":"select","rig":R}` | — (which rig this browser sees) |
//! | `{"cmd":"ping","t":X}` | — (answered `pong`, for the page's round-trip time) |
//! | `{"cmd":"flow","window":W}` | — (flow control: at most W messages sent and not yet acknowledged) |
//! | `{"cmd":"ack","n":N}` | — (the page has handled the first N messages of this connection) |
//!
//! Every message may carry `"id"` (a number), echoed in its reply. Control keys are always exact
//! (never wildcards): the names come from the status replies, each checked as an id and against
//! the key it came on ([`crate::hub`]). A command answered by two nodes on one exact key is
//! reported as failed ("two nodes answer KEY"): the studio cannot tell which answer is the
//! recorder's or processor's own. Reply bodies reach the page bounded ([`crate::status::bounded_reply`]).

use std::sync::Arc;

use mocap_wire::keys;
use serde::Deserialize;
use serde_json::{json, Value};

use crate::hub::{query_all, Hub};
use crate::status;

/// Largest text message a browser may send (bytes).
pub const MAX_MESSAGE: usize = 4096;
/// Longest annotation text.
pub const MAX_MARK: usize = 200;

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "cmd", rename_all = "snake_case", deny_unknown_fields)]
pub enum Command {
    Select { id: Option<u64>, rig: String },
    Ping { id: Option<u64>, t: Option<f64> },
    Flow { id: Option<u64>, window: u64 },
    Ack { id: Option<u64>, n: u64 },
    Tpose { id: Option<u64>, rig: Option<String>, seconds: Option<f64>, processor: Option<String> },
    Reset { id: Option<u64>, rig: Option<String>, sou: String },
    RecordStart { id: Option<u64>, rig: Option<String>, session: String, recorder: Option<String> },
    RecordMark { id: Option<u64>, rig: Option<String>, text: String, recorder: Option<String> },
    RecordStop { id: Option<u64>, rig: Option<String>, recorder: Option<String> },
}

/// A message the studio refuses, and why (sent back as `{"type":"error",…}`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct Refused {
    pub id: Option<u64>,
    pub message: String,
}

const KNOWN: &str = "select, ping, flow, ack, tpose, reset, record_start, record_mark, record_stop";

impl Command {
    pub fn id(&self) -> Option<u64> {
        match self {
            Command::Select { id, .. }
            | Command::Ping { id, .. }
            | Command::Flow { id, .. }
            | Command::Ack { id, .. }
            | Command::Tpose { id, .. }
            | Command::Reset { id, .. }
            | Command::RecordStart { id, .. }
            | Command::RecordMark { id, .. }
            | Command::RecordStop { id, .. } => *id,
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Command::Select { .. } => "select",
            Command::Ping { .. } => "ping",
            Command::Flow { .. } => "flow",
            Command::Ack { .. } => "ack",
            Command::Tpose { .. } => "tpose",
            Command::Reset { .. } => "reset",
            Command::RecordStart { .. } => "record_start",
            Command::RecordMark { .. } => "record_mark",
            Command::RecordStop { .. } => "record_stop",
        }
    }

    pub fn rig(&self) -> Option<&str> {
        match self {
            Command::Tpose { rig, .. }
            | Command::Reset { rig, .. }
            | Command::RecordStart { rig, .. }
            | Command::RecordMark { rig, .. }
            | Command::RecordStop { rig, .. } => rig.as_deref(),
            Command::Select { rig, .. } => Some(rig),
            Command::Ping { .. } | Command::Flow { .. } | Command::Ack { .. } => None,
        }
    }
}

/// Parses one text message; the error names what was wrong.
pub fn parse(text: &str) -> Result<Command, Refused> {
    let refuse = |id, message: String| Refused { id, message };
    if text.len() > MAX_MESSAGE {
        return Err(refuse(None, format!("message of {} bytes is longer than {MAX_MESSAGE}", text.len())));
    }
    let v: Value = serde_json::from_str(text).map_err(|e| refuse(None, format!("not JSON: {e}")))?;
    let id = v.get("id").and_then(Value::as_u64);
    let Some(obj) = v.as_object() else {
        return Err(refuse(None, "a command is a JSON object {\"cmd\": …}".into()));
    };
    match obj.get("cmd") {
        Some(Value::String(c)) if !KNOWN.split(", ").any(|k| k == c) => {
            return Err(refuse(id, format!("unknown command {c:?}; expected one of: {KNOWN}")));
        }
        Some(Value::String(_)) => {}
        _ => return Err(refuse(id, format!("missing \"cmd\" (one of: {KNOWN})"))),
    }
    let name = obj["cmd"].to_string();
    let cmd: Command = serde_json::from_value(v).map_err(|e| refuse(id, format!("bad {name}: {e}")))?;
    check(&cmd).map_err(|m| refuse(id, m))?;
    Ok(cmd)
}

fn check(cmd: &Command) -> Result<(), String> {
    if let Some(r) = cmd.rig() {
        keys::check_chunk("rig", r)?;
    }
    let name = |what: &str, n: &Option<String>| n.as_deref().map_or(Ok(()), |n| keys::check_chunk(what, n));
    match cmd {
        Command::Tpose { seconds, processor, .. } => {
            if let Some(s) = seconds {
                if !(s.is_finite() && *s > 0.0 && *s <= 60.0) {
                    return Err(format!("tpose seconds {s}: must be in (0, 60]"));
                }
            }
            name("processor", processor)
        }
        Command::Reset { sou, .. } => {
            if sou != "all" && (sou.is_empty() || sou.len() > 16 || !sou.bytes().all(|b| b.is_ascii_alphanumeric())) {
                return Err(format!("reset {sou:?}: a SOU id is 1–16 letters and digits, or \"all\""));
            }
            Ok(())
        }
        Command::RecordStart { session, recorder, .. } => {
            keys::check_chunk("session name", session)?;
            name("recorder", recorder)
        }
        Command::RecordMark { text, recorder, .. } => {
            let t = text.trim();
            if t.is_empty() || t.chars().count() > MAX_MARK || t.chars().any(char::is_control) {
                return Err(format!("mark text must be 1–{MAX_MARK} characters without control characters"));
            }
            name("recorder", recorder)
        }
        Command::RecordStop { recorder, .. } => name("recorder", recorder),
        Command::Flow { window, .. } if !(1..=256).contains(window) => Err(format!("flow window {window}: must be 1–256")),
        Command::Select { .. } | Command::Ping { .. } | Command::Flow { .. } | Command::Ack { .. } => Ok(()),
    }
}

/// Runs a control command for `rig` (the command's own `rig`, else the browser's) and returns the
/// reply message for the page: `{"type":"reply","id","cmd","rig","ok","error","replies":[{"key","ok","body"}]}`.
pub async fn execute(hub: &Arc<Hub>, cmd: &Command, browser_rig: Option<&str>) -> Value {
    let rig = cmd.rig().or(browser_rig).map(str::to_string);
    let reply = |ok: bool, error: Option<String>, replies: Vec<Value>, rig: Option<&str>| json!({"type": "reply", "id": cmd.id(), "cmd": cmd.name(), "rig": rig, "ok": ok, "error": error, "replies": replies});
    let Some(rig) = rig else {
        return reply(false, Some("no rig selected (none publishes yet)".into()), vec![], None);
    };
    if !hub.knows_rig(&rig) {
        return reply(false, Some(format!("no rig {rig:?} publishes here (known: {:?})", hub.rigs())), vec![], Some(&rig));
    }
    let prefix = keys::rig_prefix(&rig);
    let (targets, payload): (Vec<String>, String) = match cmd {
        Command::Tpose { seconds, processor, .. } => {
            let names = match processor {
                Some(p) => vec![p.clone()],
                None => hub.processors(&rig).0,
            };
            if names.is_empty() {
                let (_, all) = hub.processors(&rig);
                return reply(
                    false,
                    Some(format!("no processor publishes {} (processors answering status: {all:?})", keys::pose(&rig))),
                    vec![],
                    Some(&rig),
                );
            }
            let s = seconds.unwrap_or(3.0);
            (names.iter().map(|n| keys::processor_control(&prefix, n)).collect(), format!("tpose {s}"))
        }
        Command::Reset { sou, .. } => (vec![keys::bridge_control(&rig)], format!("reset {sou}")),
        Command::RecordStart { recorder, .. } | Command::RecordMark { recorder, .. } | Command::RecordStop { recorder, .. } => {
            let names = match recorder {
                Some(r) => vec![r.clone()],
                None => hub.recorders(&rig),
            };
            if names.is_empty() {
                return reply(
                    false,
                    Some(format!("no recorder of rig {rig:?} answers on {}", keys::recorder_status(&rig, "*"))),
                    vec![],
                    Some(&rig),
                );
            }
            let payload = match cmd {
                Command::RecordStart { session, .. } => format!("start {session}"),
                Command::RecordMark { text, .. } => format!("mark {}", text.trim()),
                _ => "stop".to_string(),
            };
            (names.iter().map(|n| keys::recorder_control(&rig, n)).collect(), payload)
        }
        Command::Select { .. } | Command::Ping { .. } | Command::Flow { .. } | Command::Ack { .. } => {
            return reply(false, Some(format!("{} is not a control command", cmd.name())), vec![], Some(&rig));
        }
    };
    let mut replies = Vec::new();
    let mut all_ok = true;
    let mut missing = Vec::new();
    let answers = futures::future::join_all(
        targets.iter().map(|k| query_all(&hub.session, k, Some(&payload), hub.config.command_timeout, status::MAX_COMMAND_REPLY)),
    )
    .await;
    let mut doubled = Vec::new();
    for (key, answers) in targets.iter().zip(answers) {
        if answers.is_empty() {
            all_ok = false;
            missing.push(key.clone());
        }
        if answers.len() > 1 {
            // One name, one node: two answers on one exact key mean two nodes hold the name.
            all_ok = false;
            doubled.push(format!("{} nodes answer {key}", answers.len()));
        }
        for a in answers {
            let (ok, body) = match status::bounded_reply(&a.bytes) {
                Ok(body) => (a.ok, body),
                Err(e) => (false, json!({ "ok": false, "error": format!("reply refused: {e}") })),
            };
            // Some nodes answer a refusal with a success reply carrying "ok": false.
            let ok = ok && body.get("ok").and_then(Value::as_bool).unwrap_or(true);
            all_ok &= ok;
            replies.push(json!({"key": key, "ok": ok, "body": body}));
        }
    }
    let error = (!doubled.is_empty())
        .then(|| format!("{} (one name, one node): refusing to treat either answer as the node's; stop the duplicate", doubled.join("; ")));
    let error = error
        .or_else(|| (!missing.is_empty()).then(|| format!("no answer within {:?} on {}", hub.config.command_timeout, missing.join(", "))));
    let error = error.or_else(|| {
        (!all_ok).then(|| {
            replies
                .iter()
                .filter(|r| r["ok"] == false)
                .map(|r| r["body"]["error"].as_str().map(str::to_string).unwrap_or_else(|| r["body"].to_string()))
                .collect::<Vec<_>>()
                .join("; ")
        })
    });
    tracing::info!("command {} on {rig}: {payload:?} → ok {all_ok}", cmd.name());
    reply(all_ok, error, replies, Some(&rig))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_parse_strictly() {
        assert_eq!(
            parse(r#"{"id":3,"cmd":"tpose","seconds":2.5}"#).unwrap(),
            Command::Tpose { id: Some(3), rig: None, seconds: Some(2.5), processor: None }
        );
        assert_eq!(parse(r#"{"cmd":"reset","sou":"N1"}"#).unwrap().name(), "reset");
        let e = |t: &str| parse(t).unwrap_err().message;
        assert!(e("nonsense").contains("not JSON"));
        assert!(e("[1,2]").contains("JSON object"));
        assert!(e(r#"{"id":1}"#).contains("missing \"cmd\""));
        assert!(e(r#"{"id":1,"cmd":"launch_rocket"}"#).contains("unknown command \"launch_rocket\""));
        assert_eq!(parse(r#"{"id":9,"cmd":"launch_rocket"}"#).unwrap_err().id, Some(9));
        assert!(e(r#"{"cmd":"tpose","seconds":-1}"#).contains("(0, 60]"));
        assert!(e(r#"{"cmd":"tpose","colour":1}"#).contains("colour"));
        assert!(e(r#"{"cmd":"reset","sou":"N1 all"}"#).contains("SOU id"));
        assert!(e(r#"{"cmd":"record_start","session":"a b"}"#).contains("session name"));
        assert!(e(r#"{"cmd":"record_start","session":"ok","rig":"a/*"}"#).contains("rig"));
        assert!(e(r#"{"cmd":"record_mark","text":"two\nlines"}"#).contains("control"));
        assert!(e(&format!(r#"{{"cmd":"ping","pad":"{}"}}"#, "x".repeat(5000))).contains("longer than"));
    }
}
