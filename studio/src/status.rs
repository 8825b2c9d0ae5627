//! Status and command replies from the network, parsed into typed, bounded views before anything of
//! them reaches a browser.
//!
//! Any node that can answer a status key can put anything in its reply, so nothing of a reply is
//! forwarded as it came: each field the page shows is read into a typed struct here — numbers as
//! numbers, booleans as booleans, ids checked against the id rules of docs/wire.md (a rig, recorder
//! or processor name is a key chunk, a SOU id 1–16 letters and digits, a node `<SOU>_<0|1>`), text
//! at most [`MAX_TEXT`] characters without control characters, lists capped. A field of the wrong
//! type, an oversized one and every unknown one are dropped; a reply over its size cap, one that is
//! not a JSON object, or one whose id is missing or invalid is refused as a whole and reported as
//! malformed ([`Malformed`]), never forwarded.
//!
//! The page still builds its DOM with text nodes only (studio/web), and the page's Content Security
//! Policy forbids inline script: parsing here is the first of three walls, not the only one.

use std::collections::BTreeMap;

use mocap_wire::keys;
use serde::Serialize;
use serde_json::{Map, Value};

/// Largest bridge status reply accepted (a bridge with 64 raw-mode units is ~60 KiB).
pub const MAX_BRIDGE_STATUS: usize = 256 * 1024;
/// Largest recorder or processor status reply accepted.
pub const MAX_NODE_STATUS: usize = 64 * 1024;
/// Largest command reply accepted.
pub const MAX_COMMAND_REPLY: usize = 64 * 1024;
/// Longest text field kept (characters).
pub const MAX_TEXT: usize = 200;
/// Most ports and SOUs read from one bridge status.
pub const MAX_PORTS: usize = 64;
pub const MAX_SOUS: usize = 64;
/// Most rejection reasons kept per port.
pub const MAX_REASONS: usize = 16;
/// Most recorder streams summed (a recorder of 64 units × sou/raw has 128).
pub const MAX_STREAMS: usize = 1024;

/// A reply the studio refused, and why; shown to the operator as "malformed status from KEY".
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Malformed {
    /// The key the reply came on (or the key asked, for replies that carry none), as text.
    pub key: String,
    pub error: String,
}

impl Malformed {
    /// The key as text (at most [`MAX_TEXT`] characters) and the error, cut to 300 characters
    /// (errors quote what they refused).
    pub fn new(key: &str, error: impl Into<String>) -> Malformed {
        let error: String = error.into().chars().filter(|c| !c.is_control()).take(300).collect();
        Malformed { key: text_of(key).unwrap_or_else(|| "(unprintable key)".into()), error }
    }
}

/// Text safe to show: at most [`MAX_TEXT`] characters, control characters refused.
fn text_of(s: &str) -> Option<String> {
    (s.chars().count() <= MAX_TEXT && !s.chars().any(char::is_control)).then(|| s.to_string())
}

fn text(v: &Value, f: &str) -> Option<String> {
    v.get(f)?.as_str().and_then(text_of)
}

fn uint(v: &Value, f: &str) -> Option<u64> {
    v.get(f)?.as_u64()
}

fn num(v: &Value, f: &str) -> Option<f64> {
    v.get(f)?.as_f64().filter(|x| x.is_finite())
}

fn flag(v: &Value, f: &str) -> Option<bool> {
    v.get(f)?.as_bool()
}

fn chunk(v: &Value, f: &str) -> Option<String> {
    v.get(f)?.as_str().filter(|s| keys::check_chunk(f, s).is_ok()).map(str::to_string)
}

fn sou_id(v: &Value, f: &str) -> Option<String> {
    v.get(f)?.as_str().filter(|s| keys::check_sou(s).is_ok()).map(str::to_string)
}

fn list<'a>(v: &'a Value, f: &str, cap: usize) -> impl Iterator<Item = &'a Value> {
    v.get(f).and_then(Value::as_array).into_iter().flatten().take(cap)
}

/// The JSON object of a reply, or why not.
fn object(bytes: &[u8], cap: usize) -> Result<Value, String> {
    if bytes.len() > cap {
        return Err(format!("{} bytes, more than the {cap} a status reply may have", bytes.len()));
    }
    let v: Value = serde_json::from_slice(bytes).map_err(|e| format!("not JSON: {e}"))?;
    if !v.is_object() {
        return Err("not a JSON object".into());
    }
    Ok(v)
}

/// The id field a reply must carry, checked.
fn required_id(v: &Value, f: &str, check: fn(&str, &str) -> Result<(), String>) -> Result<String, String> {
    match v.get(f) {
        Some(Value::String(s)) => check(f, s).map(|()| s.clone()),
        Some(other) => Err(format!("\"{f}\" is not a string ({})", kind(other))),
        None => Err(format!("no \"{f}\"")),
    }
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

/// `mocap/<rig>/bridge/status`, as far as the studio uses it.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct BridgeStatus {
    pub rig: String,
    pub epoch: Option<u64>,
    pub uptime_s: Option<f64>,
    pub now_us: Option<u64>,
    pub published: Option<u64>,
    pub publish_overflow: Option<u64>,
    pub log_errors: Option<u64>,
    pub versions: Versions,
    pub ports: Vec<PortStatus>,
    pub sous: Vec<SouStatus>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Versions {
    pub sou_bridge: Option<String>,
    pub wire_format: Option<u64>,
    pub zenoh: Option<String>,
}

/// The states a bridge reports for a port (docs/wire.md §4); anything else is dropped.
pub const PORT_STATES: [&str; 5] = ["open", "opening", "no_valid_data", "closed", "gone"];

#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PortStatus {
    pub path: Option<String>,
    pub state: Option<String>,
    pub sou: Option<String>,
    pub opens: Option<u64>,
    /// Rejected lines by reason (`[a-z0-9_]{1,32}`), at most [`MAX_REASONS`].
    pub rejected: BTreeMap<String, u64>,
    pub rejected_total: Option<u64>,
    pub last_error: Option<String>,
    pub last_diagnostic: Option<String>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SouStatus {
    pub sou: String,
    pub port: Option<String>,
    pub lines_per_s: Option<f64>,
    pub device_seq_gaps: Option<u64>,
    /// The range the history queryable can serve.
    pub history: Option<[u64; 2]>,
    pub raw: Option<bool>,
    pub sensors: Vec<SensorStatus>,
}

/// A raw-mode unit's fusion state for one sensor.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SensorStatus {
    pub node: String,
    pub frame_hz: Option<f64>,
    pub mag_hz: Option<f64>,
    pub rest: Option<bool>,
    pub bias_dps: Option<[f64; 3]>,
    pub mag_disturbance: Option<bool>,
    pub clipped_acc: Option<u64>,
    pub clipped_gyr: Option<u64>,
}

fn reason_ok(r: &str) -> bool {
    (1..=32).contains(&r.len()) && r.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_')
}

impl PortStatus {
    fn read(v: &Value) -> PortStatus {
        let rejected = v
            .get("rejected")
            .and_then(Value::as_object)
            .into_iter()
            .flatten()
            .filter(|(k, _)| reason_ok(k))
            .filter_map(|(k, n)| Some((k.clone(), n.as_u64()?)))
            .take(MAX_REASONS)
            .collect();
        PortStatus {
            path: text(v, "path"),
            state: v.get("state").and_then(Value::as_str).filter(|s| PORT_STATES.contains(s)).map(str::to_string),
            sou: sou_id(v, "sou"),
            opens: uint(v, "opens"),
            rejected,
            rejected_total: uint(v, "rejected_total"),
            last_error: text(v, "last_error"),
            last_diagnostic: text(v, "last_diagnostic"),
        }
    }
}

impl SensorStatus {
    /// A sensor entry of `sou`, or `None` when its node is not one of that SOU's two.
    fn read(v: &Value, sou: &str) -> Option<SensorStatus> {
        let node = v.get("node")?.as_str()?;
        let (s, _) = mocap_body::split_node_id(node)?;
        if s != sou {
            return None;
        }
        let bias_dps = v.get("bias_dps").and_then(Value::as_array).and_then(|a| {
            let b: Vec<f64> = a.iter().filter_map(Value::as_f64).filter(|x| x.is_finite()).collect();
            (a.len() == 3 && b.len() == 3).then(|| [b[0], b[1], b[2]])
        });
        Some(SensorStatus {
            node: node.to_string(),
            frame_hz: num(v, "frame_hz"),
            mag_hz: num(v, "mag_hz"),
            rest: flag(v, "rest"),
            bias_dps,
            mag_disturbance: flag(v, "mag_disturbance"),
            clipped_acc: uint(v, "clipped_acc"),
            clipped_gyr: uint(v, "clipped_gyr"),
        })
    }
}

impl SouStatus {
    fn read(v: &Value) -> Option<SouStatus> {
        let sou = sou_id(v, "sou")?;
        let history = v.get("history").and_then(Value::as_array).and_then(|a| match a.as_slice() {
            [a, b] => Some([a.as_u64()?, b.as_u64()?]),
            _ => None,
        });
        let sensors = list(v, "sensors", 2).filter_map(|s| SensorStatus::read(s, &sou)).collect();
        Some(SouStatus {
            port: text(v, "port"),
            lines_per_s: num(v, "lines_per_s"),
            device_seq_gaps: uint(v, "device_seq_gaps"),
            history,
            raw: flag(v, "raw"),
            sensors,
            sou,
        })
    }
}

impl BridgeStatus {
    /// Parses a reply to `mocap/<rig>/bridge/status`; its `rig` must be the rig asked.
    pub fn parse(bytes: &[u8], rig: &str) -> Result<BridgeStatus, String> {
        let v = object(bytes, MAX_BRIDGE_STATUS)?;
        let r = required_id(&v, "rig", keys::check_chunk)?;
        if r != rig {
            return Err(format!("a status of rig {r:?} answered for rig {rig:?}"));
        }
        Ok(BridgeStatus::read(&v, r))
    }

    /// Parses a reply to the discovery query `mocap/*/bridge/status`, whatever its rig.
    pub fn parse_any(bytes: &[u8]) -> Result<BridgeStatus, String> {
        let v = object(bytes, MAX_BRIDGE_STATUS)?;
        let r = required_id(&v, "rig", keys::check_chunk)?;
        Ok(BridgeStatus::read(&v, r))
    }

    fn read(v: &Value, rig: String) -> BridgeStatus {
        let versions = v.get("versions").map_or_else(Versions::default, |x| Versions {
            sou_bridge: text(x, "sou_bridge"),
            wire_format: uint(x, "wire_format"),
            zenoh: text(x, "zenoh"),
        });
        let mut sous: Vec<SouStatus> = Vec::new();
        for s in list(v, "sous", MAX_SOUS).filter_map(SouStatus::read) {
            if !sous.iter().any(|x| x.sou == s.sou) {
                sous.push(s);
            }
        }
        BridgeStatus {
            rig,
            epoch: uint(v, "epoch"),
            uptime_s: num(v, "uptime_s"),
            now_us: uint(v, "now_us"),
            published: uint(v, "published"),
            publish_overflow: uint(v, "publish_overflow"),
            log_errors: uint(v, "log_errors"),
            versions,
            ports: list(v, "ports", MAX_PORTS).map(PortStatus::read).collect(),
            sous,
        }
    }

    pub fn sou(&self, sou: &str) -> Option<&SouStatus> {
        self.sous.iter().find(|s| s.sou == sou)
    }

    pub fn port_of(&self, sou: &str) -> Option<&PortStatus> {
        self.ports.iter().find(|p| p.sou.as_deref() == Some(sou))
    }
}

/// `mocap/<rig>/recorder/<name>/status` (or the `status` command's reply).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RecorderStatus {
    pub recorder: String,
    pub recording: bool,
    pub session: Option<String>,
    pub dir: Option<String>,
    /// When the session started, Unix µs (the recorder's clock).
    pub start_us: Option<u64>,
    pub received: u64,
    pub recovered: u64,
    pub lost: u64,
    pub annotations: Option<u64>,
}

impl RecorderStatus {
    pub fn parse(bytes: &[u8]) -> Result<RecorderStatus, String> {
        let v = object(bytes, MAX_NODE_STATUS)?;
        let recorder = required_id(&v, "recorder", keys::check_chunk)?;
        let total = |f: &str| list(&v, "streams", MAX_STREAMS).filter_map(|s| uint(s, f)).fold(0u64, u64::saturating_add);
        Ok(RecorderStatus {
            recording: flag(&v, "recording").unwrap_or(false),
            session: chunk(&v, "session"),
            dir: text(&v, "dir"),
            start_us: uint(&v, "start_us"),
            received: total("received"),
            recovered: total("recovered"),
            lost: total("lost"),
            annotations: uint(&v, "annotations"),
            recorder,
        })
    }
}

/// `<prefix>/processor/<name>/status` (or the `status` command's reply).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ProcessorStatus {
    pub name: String,
    pub input: Option<String>,
    /// The key prefix it publishes under (`mocap/<rig>` for a rig's pose).
    pub output: Option<String>,
    pub frames: Option<u64>,
    pub calibrated: Option<bool>,
    pub collecting_tpose: Option<bool>,
}

/// A key prefix of our own: chunks of `[A-Za-z0-9_-]` joined by `/`, at most 8.
fn prefix_ok(p: &str) -> bool {
    let chunks: Vec<&str> = p.split('/').collect();
    chunks.len() <= 8 && chunks.iter().all(|c| keys::check_chunk("prefix", c).is_ok())
}

impl ProcessorStatus {
    pub fn parse(bytes: &[u8]) -> Result<ProcessorStatus, String> {
        let v = object(bytes, MAX_NODE_STATUS)?;
        let name = required_id(&v, "name", keys::check_chunk)?;
        Ok(ProcessorStatus {
            input: text(&v, "input"),
            output: text(&v, "output").filter(|p| prefix_ok(p)),
            frames: uint(&v, "frames"),
            calibrated: flag(&v, "calibrated"),
            collecting_tpose: flag(&v, "collecting_tpose"),
            name,
        })
    }
}

/// Deepest nesting kept of a command reply's body.
const MAX_DEPTH: usize = 4;
/// Most members of one object or array kept.
const MAX_MEMBERS: usize = 64;

/// A command reply's body, bounded for the page: members named `[A-Za-z0-9_]{1,40}`, text as
/// [`MAX_TEXT`], at most [`MAX_MEMBERS`] members per level and [`MAX_DEPTH`] levels; what does not fit
/// is dropped. Command replies vary by command and node; the page shows them as text only.
pub fn bounded_reply(bytes: &[u8]) -> Result<Value, String> {
    if bytes.len() > MAX_COMMAND_REPLY {
        return Err(format!("{} bytes, more than the {MAX_COMMAND_REPLY} a command reply may have", bytes.len()));
    }
    match serde_json::from_slice::<Value>(bytes) {
        Ok(v) => Ok(bound(&v, 0).unwrap_or(Value::Null)),
        // Nodes answer in JSON; a plain-text answer is shown as text.
        Err(_) => {
            let s = String::from_utf8_lossy(bytes);
            let t: String = s.chars().filter(|c| !c.is_control()).take(MAX_TEXT).collect();
            Ok(serde_json::json!({ "text": t }))
        }
    }
}

fn bound(v: &Value, depth: usize) -> Option<Value> {
    Some(match v {
        Value::Null | Value::Bool(_) => v.clone(),
        Value::Number(n) => Value::Number(n.clone()),
        Value::String(s) => Value::String(s.chars().filter(|c| !c.is_control()).take(MAX_TEXT).collect()),
        Value::Array(a) if depth < MAX_DEPTH => Value::Array(a.iter().take(MAX_MEMBERS).filter_map(|x| bound(x, depth + 1)).collect()),
        Value::Object(o) if depth < MAX_DEPTH => {
            let m: Map<String, Value> = o
                .iter()
                .filter(|(k, _)| (1..=40).contains(&k.len()) && k.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_'))
                .take(MAX_MEMBERS)
                .filter_map(|(k, x)| Some((k.clone(), bound(x, depth + 1)?)))
                .collect();
            Value::Object(m)
        }
        Value::Array(_) | Value::Object(_) => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn bytes(v: Value) -> Vec<u8> {
        v.to_string().into_bytes()
    }

    #[test]
    fn a_real_bridge_status_is_read_and_hostile_fields_are_dropped() {
        let v = json!({
            "rig": "demo", "epoch": 1797268986600460u64, "uptime_s": 6.0, "now_us": 1797268992628247u64,
            "versions": {"sou_bridge": "0.1.0", "wire_format": 1, "zenoh": "1.10.2"},
            "ports": [{"path": "/dev/ttyUSB0", "state": "open", "sou": "N0", "opens": 1, "rejected": {"field_count": 1, "<b>x</b>": 5},
                       "rejected_total": 1, "last_error": null, "last_diagnostic": "calibration done"},
                      {"path": "/dev/ttyUSB1", "state": "<img src=x onerror=alert(1)>", "sou": "*", "opens": "many"}],
            "sous": [{"sou": "N0", "port": "/dev/ttyUSB0", "lines_per_s": 26.2, "device_seq_gaps": 0, "history": [0, 149], "raw": true,
                      "sensors": [{"node": "N0_0", "frame_hz": 199.5, "rest": false, "bias_dps": [0.4, -0.2, 0.1], "mag_disturbance": false,
                                   "clipped_acc": "<script>alert(1)</script>", "clipped_gyr": 12},
                                  {"node": "N9_1", "frame_hz": 1.0}]},
                     {"sou": "N0", "lines_per_s": 1.0},
                     {"sou": "<svg onload=alert(1)>"}],
            "extra": {"anything": "<script>"}
        });
        let s = BridgeStatus::parse(&bytes(v), "demo").unwrap();
        assert_eq!(s.epoch, Some(1797268986600460));
        assert_eq!(s.versions.zenoh.as_deref(), Some("1.10.2"));
        assert_eq!(s.ports.len(), 2);
        assert_eq!(s.ports[0].rejected, BTreeMap::from([("field_count".to_string(), 1)]));
        assert_eq!(s.ports[0].last_diagnostic.as_deref(), Some("calibration done"));
        assert_eq!(s.ports[1].state, None, "an unknown port state is dropped");
        assert_eq!(s.ports[1].sou, None, "a wildcard SOU id is dropped");
        assert_eq!(s.ports[1].opens, None, "a string where a number belongs is dropped");
        assert_eq!(s.sous.len(), 1, "a duplicate SOU and an invalid id are dropped");
        let sensors = &s.sous[0].sensors;
        assert_eq!(sensors.len(), 1, "a sensor of another SOU is dropped");
        assert_eq!(sensors[0].clipped_acc, None);
        assert_eq!(sensors[0].clipped_gyr, Some(12));
        assert_eq!(sensors[0].bias_dps, Some([0.4, -0.2, 0.1]));
        let out = serde_json::to_string(&s).unwrap();
        assert!(!out.contains('<'), "nothing with markup survives: {out}");
    }

    #[test]
    fn bridge_status_refusals_name_the_problem() {
        let e = |v: &[u8]| BridgeStatus::parse(v, "demo").unwrap_err();
        assert!(e(b"<html>").contains("not JSON"));
        assert!(e(b"[1]").contains("not a JSON object"));
        assert!(e(&bytes(json!({"epoch": 1}))).contains("no \"rig\""));
        assert!(e(&bytes(json!({"rig": "*"}))).contains("rig \"*\""));
        assert!(e(&bytes(json!({"rig": 5}))).contains("not a string"));
        assert!(e(&bytes(json!({"rig": "other"}))).contains("rig \"other\""));
        let big = format!("{{\"rig\":\"demo\",\"pad\":\"{}\"}}", "x".repeat(MAX_BRIDGE_STATUS));
        assert!(e(big.as_bytes()).contains("more than"));
        assert_eq!(BridgeStatus::parse_any(&bytes(json!({"rig": "other"}))).unwrap().rig, "other");
    }

    #[test]
    fn recorder_and_processor_status() {
        let r = RecorderStatus::parse(&bytes(json!({"ok": true, "recorder": "rec", "recording": true, "session": "s1",
            "dir": "/data/s1", "start_us": 5u64, "annotations": 2,
            "streams": [{"received": 10, "recovered": 1, "lost": 0}, {"received": 5, "lost": 2}, {"received": "<b>"}]})))
        .unwrap();
        assert_eq!((r.received, r.recovered, r.lost, r.start_us), (15, 1, 2, Some(5)));
        assert!(r.recording);
        let r = RecorderStatus::parse(&bytes(json!({"recorder": "rec", "session": "<img src=x>", "annotations": "<img src=x>"}))).unwrap();
        assert_eq!((r.session, r.annotations, r.recording), (None, None, false));
        assert!(RecorderStatus::parse(&bytes(json!({"recorder": "*"}))).unwrap_err().contains("recorder \"*\""));
        assert!(RecorderStatus::parse(&bytes(json!({"recorder": "a/b"}))).is_err());
        let p = ProcessorStatus::parse(&bytes(json!({"name": "tpose", "output": "mocap/demo", "frames": "<img src=x onerror=alert(1)>",
            "calibrated": true, "input": "mocap/demo/sou/*"})))
        .unwrap();
        assert_eq!((p.output.as_deref(), p.frames, p.calibrated), (Some("mocap/demo"), None, Some(true)));
        let p = ProcessorStatus::parse(&bytes(json!({"name": "x", "output": "mocap/*"}))).unwrap();
        assert_eq!(p.output, None);
        assert!(ProcessorStatus::parse(&bytes(json!({"name": "**"}))).is_err());
    }

    #[test]
    fn command_replies_are_bounded() {
        let deep = json!({"a": {"b": {"c": {"d": {"e": 1}}}}, "ok": false, "error": "line1\nline2<b>", "bad key!": 1});
        let b = bounded_reply(&bytes(deep)).unwrap();
        assert_eq!(b["error"], "line1line2<b>");
        assert!(b.get("bad key!").is_none());
        assert!(b["a"]["b"]["c"].get("d").is_none(), "{b}");
        assert_eq!(bounded_reply(b"plain text\x07").unwrap()["text"], "plain text");
        assert!(bounded_reply(&vec![b' '; MAX_COMMAND_REPLY + 1]).is_err());
        let long = bounded_reply(&bytes(json!({"error": "x".repeat(10_000)}))).unwrap();
        assert_eq!(long["error"].as_str().unwrap().len(), MAX_TEXT);
    }
}
