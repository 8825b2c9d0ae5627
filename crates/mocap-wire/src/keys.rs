//! Every Zenoh key expression the project uses, built here and nowhere else.
//!
//! All keys live under `mocap/<rig>/…`, where `<rig>` names one wearer's set of units (default: the
//! bridge's host name). Name chunks are checked by [`check_chunk`]: letters, digits, `_` and `-` only,
//! so no key ever contains wildcards or Zenoh's `@` internals.

/// The root of every key.
pub const ROOT: &str = "mocap";

/// Checks that `s` can be one chunk of a key: 1–64 of `[A-Za-z0-9_-]`.
pub fn check_chunk(what: &str, s: &str) -> Result<(), String> {
    if s.is_empty() || s.len() > 64 || !s.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-') {
        return Err(format!("{what} {s:?} must be 1–64 letters, digits, '_' or '-'"));
    }
    Ok(())
}

/// Checks a SOU id (the first field of a unit's line, the last chunk of its keys): 1–16 ASCII
/// letters and digits ([`crate::sample::MAX_SOU_ID`]).
pub fn check_sou(s: &str) -> Result<(), String> {
    if s.is_empty() || s.len() > crate::sample::MAX_SOU_ID || !s.bytes().all(|b| b.is_ascii_alphanumeric()) {
        return Err(format!("SOU id {s:?} must be 1–{} letters and digits", crate::sample::MAX_SOU_ID));
    }
    Ok(())
}

/// Turns a host name into a valid rig name (`pi-4.local` → `pi-4_local`).
pub fn sanitize_chunk(s: &str) -> String {
    let t: String = s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' || c == '-' { c } else { '_' }).take(64).collect();
    if t.is_empty() {
        "rig".into()
    } else {
        t
    }
}

/// `mocap/<rig>/sou/<SOU>` — postcard [`crate::SouSample`], one per accepted line of that SOU.
pub fn sou(rig: &str, sou: &str) -> String {
    format!("{ROOT}/{rig}/sou/{sou}")
}

/// `mocap/<rig>/sou/*` — every SOU of a rig.
pub fn sou_all(rig: &str) -> String {
    format!("{ROOT}/{rig}/sou/*")
}

/// `mocap/<rig>/raw/<SOU>` — postcard [`crate::RawSample`], one per v3 frame of a raw-mode unit (the
/// fused [`crate::SouSample`] of the same frame, with the same seq, is on [`sou`]).
pub fn raw(rig: &str, sou: &str) -> String {
    format!("{ROOT}/{rig}/raw/{sou}")
}

/// `mocap/<rig>/raw/*` — every raw-mode SOU of a rig.
pub fn raw_all(rig: &str) -> String {
    format!("{ROOT}/{rig}/raw/*")
}

/// `mocap/<rig>/alive/<SOU>` — liveliness token held while that SOU delivers valid lines.
pub fn alive(rig: &str, sou: &str) -> String {
    format!("{ROOT}/{rig}/alive/{sou}")
}

/// `mocap/<rig>/alive/*`.
pub fn alive_all(rig: &str) -> String {
    format!("{ROOT}/{rig}/alive/*")
}

/// `mocap/<rig>/bridge/status` — queryable; replies JSON (see docs/wire.md).
pub fn bridge_status(rig: &str) -> String {
    format!("{ROOT}/{rig}/bridge/status")
}

/// `mocap/<rig>/bridge/control` — queryable; payload is a UTF-8 command (`reset <SOU|all>`), reply JSON.
pub fn bridge_control(rig: &str) -> String {
    format!("{ROOT}/{rig}/bridge/control")
}

/// `mocap/<rig>/bridge/history/<SOU>` — queryable with parameters [`crate::SeqRange`]; one reply per
/// sample still held, each a postcard [`crate::SouSample`], all on this same key: query it with
/// `ConsolidationMode::None`, or Zenoh keeps only the last reply.
pub fn bridge_history(rig: &str, sou: &str) -> String {
    format!("{ROOT}/{rig}/bridge/history/{sou}")
}

/// `mocap/<rig>/bridge/raw-history/<SOU>` — as [`bridge_history`], for the [`crate::RawSample`]s of
/// a raw-mode SOU.
pub fn bridge_raw_history(rig: &str, sou: &str) -> String {
    format!("{ROOT}/{rig}/bridge/raw-history/{sou}")
}

/// `mocap/<rig>/recorder/<name>/status` — a recorder's status queryable (JSON; what the `status`
/// command returns). Readable by every reader; commands go to [`recorder_control`].
pub fn recorder_status(rig: &str, name: &str) -> String {
    format!("{ROOT}/{rig}/recorder/{name}/status")
}

/// `mocap/<rig>/recorder/<name>/control` — a recorder's control queryable.
pub fn recorder_control(rig: &str, name: &str) -> String {
    format!("{ROOT}/{rig}/recorder/{name}/control")
}

/// `mocap/<rig>`: the prefix under which a rig's processed streams live by default.
pub fn rig_prefix(rig: &str) -> String {
    format!("{ROOT}/{rig}")
}

/// `mocap/<rig>/joint/<node>` — postcard [`crate::JointSample`], one node's relative rotation.
pub fn joint(rig: &str, node: &str) -> String {
    joint_under(&rig_prefix(rig), node)
}

/// `mocap/<rig>/pose` — postcard [`crate::PoseFrame`], a whole-body frame from the processor.
pub fn pose(rig: &str) -> String {
    pose_under(&rig_prefix(rig))
}

/// `<prefix>/joint/<node>`: a processor publishing under `--output <prefix>` (for chaining).
pub fn joint_under(prefix: &str, node: &str) -> String {
    format!("{prefix}/joint/{node}")
}

/// `<prefix>/pose`.
pub fn pose_under(prefix: &str) -> String {
    format!("{prefix}/pose")
}

/// `<prefix>/processor/<name>/control` — a stream processor's control queryable (`tpose [S]`,
/// `status`); replies JSON.
pub fn processor_control(prefix: &str, name: &str) -> String {
    format!("{prefix}/processor/{name}/control")
}

/// `<prefix>/processor/<name>/status` — a stream processor's status queryable (JSON).
pub fn processor_status(prefix: &str, name: &str) -> String {
    format!("{prefix}/processor/{name}/status")
}

/// The SOU id at the end of a `mocap/<rig>/sou/<SOU>` key.
pub fn sou_of_key(key: &str) -> Option<&str> {
    let mut it = key.rsplitn(3, '/');
    let sou = it.next()?;
    (it.next()? == "sou").then_some(sou)
}

/// The SOU id at the end of a `mocap/<rig>/raw/<SOU>` key.
pub fn sou_of_raw_key(key: &str) -> Option<&str> {
    let mut it = key.rsplitn(3, '/');
    let sou = it.next()?;
    (it.next()? == "raw").then_some(sou)
}

/// The SOU id at the end of a `mocap/<rig>/bridge/history/<SOU>` key.
pub fn sou_of_history_key(key: &str) -> Option<&str> {
    let mut it = key.rsplitn(3, '/');
    let sou = it.next()?;
    (it.next()? == "history" && check_chunk("", sou).is_ok()).then_some(sou)
}

/// The SOU id at the end of a `mocap/<rig>/bridge/raw-history/<SOU>` key.
pub fn sou_of_raw_history_key(key: &str) -> Option<&str> {
    let mut it = key.rsplitn(3, '/');
    let sou = it.next()?;
    (it.next()? == "raw-history" && check_chunk("", sou).is_ok()).then_some(sou)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sou_ids() {
        for ok in ["N0", "N12", "abc", "A1234567890BCDEF"] {
            assert!(check_sou(ok).is_ok(), "{ok}");
        }
        for bad in ["", "*", "N-1", "N_1", "a/b", "A1234567890BCDEFG", "N1 ", "\u{e9}"] {
            assert!(check_sou(bad).unwrap_err().contains("SOU id"), "{bad}");
        }
    }

    #[test]
    fn keys_have_the_documented_shape() {
        assert_eq!(sou("demo", "N3"), "mocap/demo/sou/N3");
        assert_eq!(alive("demo", "N3"), "mocap/demo/alive/N3");
        assert_eq!(bridge_history("demo", "N3"), "mocap/demo/bridge/history/N3");
        assert_eq!(sou_of_key("mocap/demo/sou/N3"), Some("N3"));
        assert_eq!(sou_of_key("mocap/demo/alive/N3"), None);
        assert_eq!(sou_of_history_key("mocap/demo/bridge/history/N3"), Some("N3"));
        assert_eq!(sou_of_history_key("mocap/demo/bridge/history/*"), None);
        assert_eq!(sou_of_history_key("mocap/demo/bridge/history/$*"), None);
        assert_eq!(raw("demo", "N3"), "mocap/demo/raw/N3");
        assert_eq!(sou_of_raw_key("mocap/demo/raw/N3"), Some("N3"));
        assert_eq!(sou_of_raw_key("mocap/demo/sou/N3"), None);
        assert_eq!(bridge_raw_history("demo", "N3"), "mocap/demo/bridge/raw-history/N3");
        assert_eq!(sou_of_raw_history_key("mocap/demo/bridge/raw-history/N3"), Some("N3"));
        assert_eq!(sou_of_raw_history_key("mocap/demo/bridge/history/N3"), None);
        assert_eq!(recorder_status("demo", "r1"), "mocap/demo/recorder/r1/status");
        assert_eq!(processor_status("mocap/demo/smooth", "smooth"), "mocap/demo/smooth/processor/smooth/status");
    }

    #[test]
    fn chunks_are_checked() {
        assert!(check_chunk("rig", "demo-1_a").is_ok());
        for bad in ["", "a/b", "a*", "@x", "a b", "$x"] {
            assert!(check_chunk("rig", bad).is_err(), "{bad}");
        }
        assert_eq!(sanitize_chunk("pi-4.local"), "pi-4_local");
    }
}
