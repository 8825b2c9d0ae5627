//! Mapping files: which node drives which bone, and how.
//!
//! Two formats, told apart by a top-level `"format"` key:
//!
//! * **Thesis link file** (Listing 2), no `"format"` key: per SOU id an object with `"MPU1"` (node
//!   `<SOU>_0`) and/or `"MPU2"` (node `<SOU>_1`), each `{"target": bone, "X": "+yaw1", "Y": "-pitch2",
//!   "Z": "+roll1"}`: the bone's Blender Euler XYZ channels are taken, with the sign, from the SOU's ZYX
//!   angles (`1` = MPU1, `2` = MPU2) as the CSV carries them. Exact only when the bone's axes happen to
//!   match; kept because it is the thesis's format.
//! * **Native**, `"format": "mocap-export-mapping/1"`: per node `{"bone", "rotation_mode", "axes"}` where
//!   the bone's rotation is `M·R·Mᵀ` (R the node's relative rotation, M the axis change from the body
//!   frame to the bone's local rest frame). `"axes": "rest"` (default) derives `M = B_restᵀ·A` from the
//!   rig's rest pose at run time, `A` being `"armature_from_body"`; an explicit M is a 3×3 row-major
//!   proper rotation.
//!
//! Errors carry the JSON path (`$.N1.MPU1.X`, `$.nodes.N9_0`).

use std::collections::HashMap;
use std::path::Path;

use mocap_body::Body;
use serde_json::Value;

/// The `"format"` value of a native mapping.
pub const NATIVE_FORMAT: &str = "mocap-export-mapping/1";

/// Default body → armature axes: body x (forward) → −Y, y (left) → +X, z (up) → +Z, so a rig facing −Y
/// (Blender's front view) is driven as-is. Row-major.
pub const ARMATURE_FROM_BODY: [[f64; 3]; 3] = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];

/// Blender rotation modes a mapped bone can use.
pub const ROTATION_MODES: [&str; 7] = ["QUATERNION", "XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"];

#[derive(Debug, thiserror::Error)]
pub enum MappingError {
    #[error("{origin}: cannot read: {source}")]
    Io { origin: String, source: std::io::Error },
    #[error("{origin}: not JSON: {source}")]
    Json { origin: String, source: serde_json::Error },
    #[error("{origin}: {path}: {what}")]
    At { origin: String, path: String, what: String },
}

/// Which of a node's ZYX angles a channel reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Angle {
    Yaw,
    Pitch,
    Roll,
}

/// One Euler channel of a thesis mapping: `sign · angle(node)`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Channel {
    pub sign: f64,
    pub node: String,
    pub angle: Angle,
}

/// The axis change of a native entry.
#[derive(Debug, Clone, PartialEq)]
pub enum Axes {
    /// Derived from the bone's rest matrix and [`Mapping::armature_from_body`].
    Rest,
    /// Row-major proper rotation, body frame → bone local frame.
    Matrix([[f64; 3]; 3]),
}

/// How a bone is driven.
#[derive(Debug, Clone, PartialEq)]
pub enum Drive {
    /// Native: `M·R·Mᵀ`, written in `mode` (a Blender rotation mode).
    Rotation { mode: String, axes: Axes },
    /// Thesis: Euler XYZ channels X, Y, Z from signed angles.
    EulerChannels([Channel; 3]),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    /// The node whose samples set the keyframe times (and, for [`Drive::Rotation`], the rotation).
    pub node: String,
    pub bone: String,
    pub drive: Drive,
}

/// A validated mapping in either format.
#[derive(Debug, Clone, PartialEq)]
pub struct Mapping {
    /// `true` for the thesis's link file.
    pub thesis: bool,
    /// Armature object name, if the file names one.
    pub armature: Option<String>,
    pub armature_from_body: [[f64; 3]; 3],
    pub entries: Vec<Entry>,
}

impl Mapping {
    /// Reads and validates a mapping file against `body` (node and SOU ids).
    pub fn load(path: &Path, body: &Body) -> Result<Mapping, MappingError> {
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| MappingError::Io { origin: origin.clone(), source })?;
        Mapping::parse(&text, &origin, body)
    }

    pub fn parse(text: &str, origin: &str, body: &Body) -> Result<Mapping, MappingError> {
        let v: Value = serde_json::from_str(text).map_err(|source| MappingError::Json { origin: origin.into(), source })?;
        let at = |path: &str, what: String| MappingError::At { origin: origin.into(), path: path.into(), what };
        let obj = v.as_object().ok_or_else(|| at("$", "must be a JSON object".into()))?;
        let m = if obj.contains_key("format") { parse_native(obj, body, &at)? } else { parse_thesis(obj, body, &at)? };
        // One bone, one driver.
        let mut seen: HashMap<&str, &str> = HashMap::new();
        for e in &m.1 {
            if let Some(prev) = seen.insert(&e.1.bone, &e.0) {
                return Err(at(&e.0, format!("duplicate target: bone {:?} is already driven by {prev}", e.1.bone)));
            }
        }
        let (thesis, armature, armature_from_body) = m.0;
        Ok(Mapping { thesis, armature, armature_from_body, entries: m.1.into_iter().map(|e| e.1).collect() })
    }

    /// Checks every target bone against a rig's bone names; the error lists all that are missing.
    pub fn check_bones(&self, bones: &[String], origin: &str) -> Result<(), MappingError> {
        let missing: Vec<&str> = self.entries.iter().map(|e| e.bone.as_str()).filter(|b| !bones.iter().any(|x| x == b)).collect();
        if missing.is_empty() {
            return Ok(());
        }
        Err(MappingError::At { origin: origin.into(), path: "$".into(), what: format!("unknown bones (not in the rig): {missing:?}") })
    }
}

/// A parsed entry with the JSON path it came from (for the duplicate check's message).
struct Located(String, Entry);

type Header = (bool, Option<String>, [[f64; 3]; 3]);
type At<'a> = dyn Fn(&str, String) -> MappingError + 'a;

/// Every key of the object at `path` is one of `allowed`.
fn only_keys(e: &serde_json::Map<String, Value>, path: &str, allowed: &[&str], at: &At) -> Result<(), MappingError> {
    match e.keys().find(|k| !allowed.contains(&k.as_str())) {
        Some(k) => Err(at(&format!("{path}.{k}"), format!("unknown key (expected {})", allowed.join(", ")))),
        None => Ok(()),
    }
}

/// The non-empty string at `path.key`.
fn required_str<'v>(e: &'v serde_json::Map<String, Value>, path: &str, key: &str, at: &At) -> Result<&'v str, MappingError> {
    e.get(key)
        .and_then(Value::as_str)
        .filter(|s| !s.is_empty())
        .ok_or_else(|| at(&format!("{path}.{key}"), "missing or not a non-empty string".into()))
}

fn parse_native(obj: &serde_json::Map<String, Value>, body: &Body, at: &At) -> Result<(Header, Vec<Located>), MappingError> {
    match obj.get("format").and_then(Value::as_str) {
        Some(NATIVE_FORMAT) => {}
        other => return Err(at("$.format", format!("must be {NATIVE_FORMAT:?}, found {other:?}"))),
    }
    for k in obj.keys() {
        if !["format", "armature", "armature_from_body", "nodes", "description"].contains(&k.as_str()) {
            return Err(at(&format!("$.{k}"), "unknown key (expected format, description, armature, armature_from_body, nodes)".into()));
        }
    }
    let armature = match obj.get("armature") {
        None | Some(Value::Null) => None,
        Some(Value::String(s)) => Some(s.clone()),
        Some(_) => return Err(at("$.armature", "must be a string (the armature object's name)".into())),
    };
    let a = match obj.get("armature_from_body") {
        None => ARMATURE_FROM_BODY,
        Some(v) => matrix(v, "$.armature_from_body", at)?,
    };
    let nodes = obj.get("nodes").and_then(Value::as_object).ok_or_else(|| at("$.nodes", "must be an object of node id → entry".into()))?;
    let mut out = Vec::new();
    for (node, e) in nodes {
        let path = format!("$.nodes.{node}");
        if body.node(node).is_none() {
            return Err(at(&path, format!("unknown node {node:?} (body {:?} has {})", body.name, ids(body))));
        }
        let e = e.as_object().ok_or_else(|| at(&path, "must be an object {bone, rotation_mode, axes}".into()))?;
        only_keys(e, &path, &["bone", "rotation_mode", "axes"], at)?;
        let bone = required_str(e, &path, "bone", at)?;
        let mode = match e.get("rotation_mode") {
            None => "QUATERNION".to_string(),
            Some(Value::String(s)) if ROTATION_MODES.contains(&s.as_str()) => s.clone(),
            Some(v) => return Err(at(&format!("{path}.rotation_mode"), format!("{v} is not one of {ROTATION_MODES:?}"))),
        };
        let axes = match e.get("axes") {
            None => Axes::Rest,
            Some(Value::String(s)) if s == "rest" => Axes::Rest,
            Some(v) => Axes::Matrix(matrix(v, &format!("{path}.axes"), at)?),
        };
        out.push(Located(path, Entry { node: node.clone(), bone: bone.into(), drive: Drive::Rotation { mode, axes } }));
    }
    Ok(((false, armature, a), out))
}

fn parse_thesis(obj: &serde_json::Map<String, Value>, body: &Body, at: &At) -> Result<(Header, Vec<Located>), MappingError> {
    let sous = body.sou_ids();
    let mut out = Vec::new();
    for (sou, v) in obj {
        let path = format!("$.{sou}");
        if !sous.contains(sou) {
            return Err(at(&path, format!("unknown SOU id {sou:?} (body {:?} has {sous:?})", body.name)));
        }
        let v = v.as_object().ok_or_else(|| at(&path, "must be an object with \"MPU1\" and/or \"MPU2\"".into()))?;
        for (mpu, e) in v {
            let path = format!("{path}.{mpu}");
            let slot = match mpu.as_str() {
                "MPU1" => 0,
                "MPU2" => 1,
                _ => return Err(at(&path, "unknown key (expected \"MPU1\" or \"MPU2\")".into())),
            };
            let node = mocap_body::node_id(sou, slot);
            if body.node(&node).is_none() {
                return Err(at(&path, format!("node {node} is not part of body {:?}", body.name)));
            }
            let e = e.as_object().ok_or_else(|| at(&path, "must be an object {target, X, Y, Z}".into()))?;
            only_keys(e, &path, &["target", "X", "Y", "Z"], at)?;
            let bone = required_str(e, &path, "target", at)?;
            let mut ch = Vec::new();
            for axis in ["X", "Y", "Z"] {
                let p = format!("{path}.{axis}");
                let s = e.get(axis).and_then(Value::as_str).ok_or_else(|| at(&p, "missing or not a string like \"+yaw1\"".into()))?;
                let (sign, angle, k) = parse_channel(s).map_err(|w| at(&p, w))?;
                let src = mocap_body::node_id(sou, k);
                if body.node(&src).is_none() {
                    return Err(at(&p, format!("{s:?} reads node {src}, which is not part of body {:?}", body.name)));
                }
                ch.push(Channel { sign, node: src, angle });
            }
            let ch: [Channel; 3] = ch.try_into().expect("three axes");
            out.push(Located(path, Entry { node, bone: bone.into(), drive: Drive::EulerChannels(ch) }));
        }
    }
    Ok(((true, None, ARMATURE_FROM_BODY), out))
}

/// `"+yaw1"`, `"- pitch 2"` → (sign, angle, slot).
fn parse_channel(s: &str) -> Result<(f64, Angle, usize), String> {
    let t: String = s.chars().filter(|c| !c.is_whitespace()).collect();
    let sign = match t.chars().next() {
        Some('+') => 1.0,
        Some('-') => -1.0,
        _ => return Err(format!("{s:?}: bad sign (must start with '+' or '-')")),
    };
    let rest = &t[1..];
    let (name, k) = rest.split_at(rest.len().saturating_sub(1));
    let angle = match name {
        "yaw" => Angle::Yaw,
        "pitch" => Angle::Pitch,
        "roll" => Angle::Roll,
        _ => return Err(format!("{s:?}: bad angle name (expected yaw1, pitch1, roll1, yaw2, pitch2 or roll2)")),
    };
    let k = match k {
        "1" => 0,
        "2" => 1,
        _ => return Err(format!("{s:?}: bad angle name (the angle must end in 1 (MPU1) or 2 (MPU2))")),
    };
    Ok((sign, angle, k))
}

fn matrix(v: &Value, path: &str, at: &At) -> Result<[[f64; 3]; 3], MappingError> {
    let bad = || at(path, "must be \"rest\" or a 3×3 row-major rotation matrix [[..],[..],[..]]".into());
    let rows = v.as_array().filter(|r| r.len() == 3).ok_or_else(bad)?;
    let mut m = [[0.0; 3]; 3];
    for (i, r) in rows.iter().enumerate() {
        let r = r.as_array().filter(|r| r.len() == 3).ok_or_else(bad)?;
        for (j, x) in r.iter().enumerate() {
            m[i][j] = x.as_f64().ok_or_else(bad)?;
        }
    }
    let n = nalgebra::Matrix3::from_fn(|i, j| m[i][j]);
    let ortho = (n * n.transpose() - nalgebra::Matrix3::identity()).abs().max();
    if ortho > 1e-6 || (n.determinant() - 1.0).abs() > 1e-6 {
        return Err(at(
            path,
            format!("not a proper rotation (‖M·Mᵀ − I‖ = {ortho:.2e}, det = {:.6}); an axis change must be a rotation", n.determinant()),
        ));
    }
    Ok(m)
}

fn ids(body: &Body) -> String {
    body.nodes().iter().map(|n| n.id.as_str()).collect::<Vec<_>>().join(", ")
}

/// Reads a bone list: one name per line, blank lines and `#` comments ignored.
pub fn load_bone_list(path: &Path) -> Result<Vec<String>, MappingError> {
    let origin = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| MappingError::Io { origin, source })?;
    Ok(text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).map(String::from).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body() -> Body {
        Body::table1()
    }

    fn err(text: &str) -> String {
        Mapping::parse(text, "map.json", &body()).unwrap_err().to_string()
    }

    #[test]
    fn thesis_listing_2() {
        let text = r#"{ "N1": { "MPU1": { "target": "RightArm", "X": "+yaw1", "Y": "-pitch2", "Z": "+ roll 1" },
                                "MPU2": { "target": "RightForeArm", "X": "-roll2", "Y": "+pitch2", "Z": "+yaw2" } } }"#;
        let m = Mapping::parse(text, "m", &body()).unwrap();
        assert!(m.thesis);
        assert_eq!(m.entries.len(), 2);
        let e = &m.entries[0];
        assert_eq!((e.node.as_str(), e.bone.as_str()), ("N1_0", "RightArm"));
        let Drive::EulerChannels(ch) = &e.drive else { panic!() };
        assert_eq!(ch[1], Channel { sign: -1.0, node: "N1_1".into(), angle: Angle::Pitch });
        assert_eq!(ch[2], Channel { sign: 1.0, node: "N1_0".into(), angle: Angle::Roll });
    }

    #[test]
    fn thesis_errors_have_paths() {
        let e = err(r#"{ "N9": { "MPU1": { "target": "a", "X": "+yaw1", "Y": "+yaw1", "Z": "+yaw1" } } }"#);
        assert!(e.contains("map.json: $.N9: unknown SOU"), "{e}");
        let e = err(r#"{ "N1": { "MPU1": { "target": "a", "X": "*yaw1", "Y": "+yaw1", "Z": "+yaw1" } } }"#);
        assert!(e.contains("$.N1.MPU1.X") && e.contains("bad sign"), "{e}");
        let e = err(r#"{ "N1": { "MPU1": { "target": "a", "X": "+yaw1", "Y": "+heading1", "Z": "+yaw1" } } }"#);
        assert!(e.contains("$.N1.MPU1.Y") && e.contains("bad angle name"), "{e}");
        let e = err(r#"{ "N1": { "MPU1": { "target": "a", "X": "+yaw1", "Y": "+yaw3", "Z": "+yaw1" } } }"#);
        assert!(e.contains("$.N1.MPU1.Y"), "{e}");
        let e = err(r#"{ "N1": { "MPU3": {} } }"#);
        assert!(e.contains("$.N1.MPU3"), "{e}");
        let e = err(r#"{ "N1": { "MPU1": { "target": "a", "X": "+yaw1", "Y": "+yaw1", "Z": "+yaw1" },
                                 "MPU2": { "target": "a", "X": "+yaw1", "Y": "+yaw1", "Z": "+yaw1" } } }"#);
        assert!(e.contains("$.N1.MPU2") && e.contains("duplicate target") && e.contains("$.N1.MPU1"), "{e}");
        let e = err(r#"{ "N1": { "MPU1": { "X": "+yaw1", "Y": "+yaw1", "Z": "+yaw1" } } }"#);
        assert!(e.contains("$.N1.MPU1.target"), "{e}");
    }

    #[test]
    fn native_mapping() {
        let text = r#"{ "format": "mocap-export-mapping/1", "armature": "Rig",
            "nodes": { "N0_0": { "bone": "Hips", "rotation_mode": "XYZ" },
                       "N0_1": { "bone": "Spine2", "axes": [[0,1,0],[-1,0,0],[0,0,1]] } } }"#;
        let m = Mapping::parse(text, "m", &body()).unwrap();
        assert!(!m.thesis);
        assert_eq!(m.armature.as_deref(), Some("Rig"));
        assert_eq!(m.entries[0].drive, Drive::Rotation { mode: "XYZ".into(), axes: Axes::Rest });
        assert_eq!(m.entries[1].drive, Drive::Rotation { mode: "QUATERNION".into(), axes: Axes::Matrix(ARMATURE_FROM_BODY) });
    }

    #[test]
    fn native_errors_have_paths() {
        let e = err(r#"{ "format": "mocap-export-mapping/1", "nodes": { "N9_0": { "bone": "x" } } }"#);
        assert!(e.contains("$.nodes.N9_0") && e.contains("unknown node"), "{e}");
        let e = err(r#"{ "format": "mocap-export-mapping/1", "nodes": { "N0_0": { "bone": "x", "rotation_mode": "XXY" } } }"#);
        assert!(e.contains("$.nodes.N0_0.rotation_mode"), "{e}");
        let e = err(r#"{ "format": "mocap-export-mapping/1", "nodes": { "N0_0": { "bone": "x", "axes": [[1,0,0],[0,1,0],[0,0,-1]] } } }"#);
        assert!(e.contains("$.nodes.N0_0.axes") && e.contains("proper rotation"), "{e}");
        let e = err(r#"{ "format": "mocap-export-mapping/1", "nodes": { "N0_0": { "bone": "x" }, "N0_1": { "bone": "x" } } }"#);
        assert!(e.contains("$.nodes.N0_1") && e.contains("duplicate target"), "{e}");
        let e = err(r#"{ "format": "other" }"#);
        assert!(e.contains("$.format"), "{e}");
    }

    #[test]
    fn bones_are_checked_against_a_rig() {
        let text = r#"{ "format": "mocap-export-mapping/1", "nodes": { "N0_0": { "bone": "Hips" }, "N0_1": { "bone": "Chest" } } }"#;
        let m = Mapping::parse(text, "m", &body()).unwrap();
        let e = m.check_bones(&["Hips".to_string()], "m").unwrap_err().to_string();
        assert!(e.contains("unknown bones") && e.contains("Chest") && !e.contains("\"Hips\""), "{e}");
        assert!(m.check_bones(&["Hips".into(), "Chest".into()], "m").is_ok());
    }
}
