//! The body model: which sensor node sits on which segment, and which node is its parent.
//!
//! A body is a tree of nodes. Each node is one MARG sensor, named `<SOU>_<k>` where `<SOU>` is the unit
//! that carries it and `k` is 0 (AD0 → GND, I2C 0x68) or 1 (AD0 → 3V3, 0x69). Exactly one node has no
//! parent: the *anchor*, whose rotation is absolute; every other rotation is relative to its parent.
//! The default is the thesis's Table 1 ([`Body::table1`]); any other tree (an animal, a machine) loads
//! from a JSON file in the same layout as `bodies/human12.json`.
//!
//! Geometry (offsets, segment directions and lengths) is given in the T-pose in the body frame
//! x forward, y left, z up, in metres. Rotation conventions live in [`rotation`].
//!
//! Invariants of a constructed [`Body`]: ids are unique and well formed, there is one anchor, every
//! parent exists, there is no cycle, and [`Body::nodes`] is in topological order (parents first).
//!
//! **Joints.** A body file may describe the joint between each node and its parent (`"joints"`, one
//! entry per non-anchor node, keyed by the child node): `"type": "hinge"` with an `"axis"` (body
//! frame, T-pose, positive rotation about it flexes the joint), `"type": "hinge2"` with `"axes":
//! [[parent axis], [child axis]]` (a 2-DoF joint with two perpendicular axes, body frame at the
//! T-pose: the joint is `R(parent axis, α) · R(child axis, β)` — first about the axis fixed in the
//! parent, then about the axis fixed in the child, which turns with the first rotation; an
//! elbow's flexion then its forearm's pronation), or `"type": "ball"` with no axis. Hinges and
//! hinge2 joints are what the heading correction uses (`mocap_process::heading`): the child's
//! heading follows its parent's through the joint's constraint. The sign of a hinge2 axis only
//! flips the sign of its angle (the constraint, "the two axes stay perpendicular", is the same). The field is optional; a body without it loads and
//! reports [`NO_JOINTS_NOTE`] ([`Body::joints_note`]); a body with it must give every non-anchor node
//! exactly one joint. The built-in body: knees are hinges about +y (the leg hangs along −z; flexion
//! swings the shank back); elbows are hinge2 joints: flexion about the vertical, +z for the right
//! and −z for the left, then pronation about the forearm's long axis (elbow to wrist: −y right,
//! +y left) — the order of the simulator's `Rz(flexion) · Ry(pronation)` — because the T-pose is taken with the elbow crease facing forward (palms forward, or palms
//! down by pronating the forearm, which turns the forearm about its own length and leaves the
//! elbow's axis where it is): bending the elbows from that pose swings the forearms forward in the
//! horizontal plane. A T-pose with the palms up (upper arm rotated outwards, crease up) would turn
//! that axis to ∓x. Shoulders, hips, spine, neck and head are ball joints.

pub mod rotation;

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

pub use rotation::{EulerZyx, Rot};

/// One sensor node of a body.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Node {
    /// `<SOU>_<0|1>`, e.g. `N1_0`.
    pub id: String,
    /// The parent node's id; `None` for the anchor.
    pub parent: Option<String>,
    /// The body segment this sensor measures, e.g. `right_upper_arm`.
    pub segment: String,
    /// Position of this node's joint relative to its parent's joint in the T-pose (m, body frame).
    pub offset: [f64; 3],
    /// Direction of the segment from its joint in the T-pose (body frame; normalised on load).
    pub direction: [f64; 3],
    /// Segment length (m).
    pub length: f64,
}

impl Node {
    /// The SOU that carries this node (`N1` for `N1_0`).
    pub fn sou(&self) -> &str {
        split_node_id(&self.id).map(|(s, _)| s).unwrap_or(&self.id)
    }
    /// 0 or 1: which of the SOU's two sensors this is.
    pub fn slot(&self) -> usize {
        split_node_id(&self.id).map(|(_, k)| k).unwrap_or(0)
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct BodyFile {
    name: String,
    #[serde(default)]
    description: String,
    nodes: Vec<Node>,
    #[serde(default)]
    joints: Option<Vec<JointSpec>>,
}

/// A joint as written in a body file (validated into a [`Joint`]).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct JointSpec {
    node: String,
    #[serde(rename = "type")]
    kind: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    axis: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    axes: Option<[[f64; 3]; 2]>,
}

/// How far from perpendicular a hinge2 joint's two axes may be, degrees.
pub const HINGE2_PERPENDICULAR_TOLERANCE_DEG: f64 = 1.0;

/// What [`Body::joints_note`] says of a body without a joints description.
pub const NO_JOINTS_NOTE: &str = "no joints: no heading correction possible";

/// The kind of joint between a node and its parent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum JointKind {
    /// One degree of freedom about `axis` (unit, body frame at the T-pose; positive flexes).
    Hinge { axis: [f64; 3] },
    /// Two degrees of freedom: about `axes[0]` (fixed in the parent), then about `axes[1]` (fixed in
    /// the child); unit, perpendicular, body frame at the T-pose.
    Hinge2 { axes: [[f64; 3]; 2] },
    /// Three rotational degrees of freedom.
    Ball,
}

/// The joint between node `node` and its parent.
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    pub node: String,
    pub kind: JointKind,
}

impl Joint {
    fn to_spec(&self) -> JointSpec {
        match self.kind {
            JointKind::Hinge { axis } => JointSpec { node: self.node.clone(), kind: "hinge".into(), axis: Some(axis), axes: None },
            JointKind::Hinge2 { axes } => JointSpec { node: self.node.clone(), kind: "hinge2".into(), axis: None, axes: Some(axes) },
            JointKind::Ball => JointSpec { node: self.node.clone(), kind: "ball".into(), axis: None, axes: None },
        }
    }
}

/// A validated body tree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Body {
    pub name: String,
    pub description: String,
    nodes: Vec<Node>,
    #[serde(skip)]
    index: HashMap<String, usize>,
    #[serde(skip)]
    parents: Vec<Option<usize>>,
    /// Per node (index as [`Body::nodes`]; `None` for the anchor), when the body describes joints.
    #[serde(skip)]
    joints: Option<Vec<Option<Joint>>>,
}

/// What is wrong with a body description; every variant names where.
#[derive(Debug, thiserror::Error)]
pub enum BodyError {
    #[error("{origin}: cannot read: {source}")]
    Io { origin: String, source: std::io::Error },
    #[error("{origin}: not a body file: {source}")]
    Json { origin: String, source: serde_json::Error },
    #[error("{origin}: body has no nodes")]
    Empty { origin: String },
    #[error("{origin}: node #{index} id {id:?} is not of the form <SOU>_<0|1> (SOU: letters and digits)")]
    BadId { origin: String, index: usize, id: String },
    #[error("{origin}: node {id:?} is listed twice")]
    Duplicate { origin: String, id: String },
    #[error("{origin}: node {id:?} has parent {parent:?}, which is not a node of this body")]
    MissingParent { origin: String, id: String, parent: String },
    #[error("{origin}: body needs exactly one anchor (a node with \"parent\": null); found {found:?}")]
    Anchors { origin: String, found: Vec<String> },
    #[error("{origin}: nodes {nodes:?} form a cycle (never reach the anchor)")]
    Cycle { origin: String, nodes: Vec<String> },
    #[error("{origin}: node {id:?}: {what}")]
    BadGeometry { origin: String, id: String, what: String },
    #[error("{origin}: joint of node {node:?}: {what}")]
    BadJoint { origin: String, node: String, what: String },
}

/// Splits `N1_0` into (`N1`, 0).
pub fn split_node_id(id: &str) -> Option<(&str, usize)> {
    let (sou, k) = id.rsplit_once('_')?;
    let slot = match k {
        "0" => 0,
        "1" => 1,
        _ => return None,
    };
    if sou.is_empty() || sou.len() > 16 || !sou.bytes().all(|b| b.is_ascii_alphanumeric()) {
        return None;
    }
    Some((sou, slot))
}

/// The node id of slot `k` of SOU `sou`.
pub fn node_id(sou: &str, slot: usize) -> String {
    format!("{sou}_{slot}")
}

const TABLE1_JSON: &str = include_str!("../bodies/human12.json");

impl Body {
    /// The thesis's 12-node human body (Table 1).
    pub fn table1() -> Body {
        Body::from_json_str(TABLE1_JSON, "built-in human12.json").expect("the built-in body is valid")
    }

    /// Loads and validates a body file.
    pub fn load(path: &Path) -> Result<Body, BodyError> {
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| BodyError::Io { origin: origin.clone(), source })?;
        Body::from_json_str(&text, &origin)
    }

    /// Parses and validates a body description; `origin` names it in errors.
    pub fn from_json_str(text: &str, origin: &str) -> Result<Body, BodyError> {
        let file: BodyFile = serde_json::from_str(text).map_err(|source| BodyError::Json { origin: origin.into(), source })?;
        let body = Body::new(file.name, file.description, file.nodes, origin)?;
        match file.joints {
            Some(specs) => body.with_joints(&specs, origin),
            None => Ok(body),
        }
    }

    /// Attaches and validates a joints description: one joint per non-anchor node.
    fn with_joints(mut self, specs: &[JointSpec], origin: &str) -> Result<Body, BodyError> {
        let err = |node: &str, what: String| BodyError::BadJoint { origin: origin.into(), node: node.into(), what };
        let mut joints: Vec<Option<Joint>> = vec![None; self.nodes.len()];
        for spec in specs {
            let Some(i) = self.index_of(&spec.node) else {
                return Err(err(&spec.node, "no such node in this body".into()));
            };
            if self.parents[i].is_none() {
                return Err(err(&spec.node, "the anchor has no parent, so no joint".into()));
            }
            if joints[i].is_some() {
                return Err(err(&spec.node, "listed twice".into()));
            }
            let unit = |what: &str, axis: [f64; 3]| {
                let norm = axis.iter().map(|v| v * v).sum::<f64>().sqrt();
                if !norm.is_finite() || norm < 1e-9 {
                    return Err(err(&spec.node, format!("{what} {axis:?} must be finite and non-zero")));
                }
                Ok(axis.map(|v| v / norm))
            };
            let kind = match (spec.kind.as_str(), spec.axis, spec.axes) {
                ("hinge", Some(axis), None) => JointKind::Hinge { axis: unit("hinge axis", axis)? },
                ("hinge", None, None) => return Err(err(&spec.node, "a hinge needs an \"axis\" (body frame, T-pose)".into())),
                ("hinge", _, Some(_)) => {
                    return Err(err(&spec.node, "a hinge has one \"axis\", not \"axes\" (or make it a hinge2)".into()))
                }
                ("hinge2", None, Some([a, b])) => {
                    let (a, b) = (unit("hinge2 parent axis", a)?, unit("hinge2 child axis", b)?);
                    let dot: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
                    let off = 90.0 - dot.clamp(-1.0, 1.0).acos().to_degrees();
                    if off.abs() > HINGE2_PERPENDICULAR_TOLERANCE_DEG {
                        return Err(err(
                            &spec.node,
                            format!(
                                "hinge2 axes {a:?} and {b:?} are {:.1}° from perpendicular (at most {HINGE2_PERPENDICULAR_TOLERANCE_DEG}°)",
                                off.abs()
                            ),
                        ));
                    }
                    JointKind::Hinge2 { axes: [a, b] }
                }
                ("hinge2", _, _) => {
                    return Err(err(
                        &spec.node,
                        "a hinge2 needs \"axes\": [[parent axis], [child axis]] (body frame, T-pose) and no \"axis\"".into(),
                    ))
                }
                ("ball", None, None) => JointKind::Ball,
                ("ball", _, _) => return Err(err(&spec.node, "a ball joint has no axis; give none, or make it a hinge".into())),
                (other, _, _) => return Err(err(&spec.node, format!("unknown type {other:?} (hinge, hinge2 or ball)"))),
            };
            joints[i] = Some(Joint { node: spec.node.clone(), kind });
        }
        if let Some(i) = (0..self.nodes.len()).find(|&i| self.parents[i].is_some() && joints[i].is_none()) {
            return Err(err(&self.nodes[i].id, "missing: \"joints\" must describe every node but the anchor".into()));
        }
        self.joints = Some(joints);
        Ok(self)
    }

    /// The joint between node `i` and its parent; `None` for the anchor or a body without joints.
    pub fn joint(&self, i: usize) -> Option<&Joint> {
        self.joints.as_ref()?.get(i)?.as_ref()
    }

    /// Whether the body describes its joints.
    pub fn has_joints(&self) -> bool {
        self.joints.is_some()
    }

    /// The hinges: (node index, unit axis in the body frame at the T-pose).
    pub fn hinges(&self) -> Vec<(usize, [f64; 3])> {
        (0..self.nodes.len())
            .filter_map(|i| match self.joint(i)?.kind {
                JointKind::Hinge { axis } => Some((i, axis)),
                JointKind::Hinge2 { .. } | JointKind::Ball => None,
            })
            .collect()
    }

    /// The joints with a heading constraint (hinges and hinge2 joints): (node index, kind).
    pub fn constrained_joints(&self) -> Vec<(usize, JointKind)> {
        (0..self.nodes.len())
            .filter_map(|i| match self.joint(i)?.kind {
                JointKind::Ball => None,
                k => Some((i, k)),
            })
            .collect()
    }

    /// [`NO_JOINTS_NOTE`] when the body has no joints description, else `None`.
    pub fn joints_note(&self) -> Option<&'static str> {
        (!self.has_joints()).then_some(NO_JOINTS_NOTE)
    }

    /// Validates a list of nodes into a body, ordering them parents first.
    pub fn new(name: String, description: String, nodes: Vec<Node>, origin: &str) -> Result<Body, BodyError> {
        let o = || origin.to_string();
        if nodes.is_empty() {
            return Err(BodyError::Empty { origin: o() });
        }
        let mut seen = HashMap::new();
        for (i, n) in nodes.iter().enumerate() {
            if split_node_id(&n.id).is_none() {
                return Err(BodyError::BadId { origin: o(), index: i, id: n.id.clone() });
            }
            if seen.insert(n.id.clone(), i).is_some() {
                return Err(BodyError::Duplicate { origin: o(), id: n.id.clone() });
            }
            let finite = n.offset.iter().chain(n.direction.iter()).all(|v| v.is_finite());
            if !finite || !n.length.is_finite() || n.length < 0.0 {
                return Err(BodyError::BadGeometry {
                    origin: o(),
                    id: n.id.clone(),
                    what: "offset, direction and length must be finite and length ≥ 0".into(),
                });
            }
            if n.direction.iter().map(|v| v * v).sum::<f64>() < 1e-18 {
                return Err(BodyError::BadGeometry { origin: o(), id: n.id.clone(), what: "direction is zero".into() });
            }
        }
        for n in &nodes {
            if let Some(p) = &n.parent {
                if !seen.contains_key(p) {
                    return Err(BodyError::MissingParent { origin: o(), id: n.id.clone(), parent: p.clone() });
                }
            }
        }
        let anchors: Vec<String> = nodes.iter().filter(|n| n.parent.is_none()).map(|n| n.id.clone()).collect();
        if anchors.len() != 1 {
            return Err(BodyError::Anchors { origin: o(), found: anchors });
        }
        // Topological order by repeated sweeps; whatever is left over sits on a cycle.
        let mut ordered: Vec<Node> = Vec::with_capacity(nodes.len());
        let mut placed: HashMap<String, usize> = HashMap::new();
        let mut rest: Vec<Node> = nodes;
        loop {
            let before = rest.len();
            let mut keep = Vec::new();
            for n in rest {
                let ready = match &n.parent {
                    None => true,
                    Some(p) => placed.contains_key(p),
                };
                if ready {
                    placed.insert(n.id.clone(), ordered.len());
                    ordered.push(n);
                } else {
                    keep.push(n);
                }
            }
            rest = keep;
            if rest.is_empty() {
                break;
            }
            if rest.len() == before {
                return Err(BodyError::Cycle { origin: o(), nodes: rest.into_iter().map(|n| n.id).collect() });
            }
        }
        for n in &mut ordered {
            let norm = n.direction.iter().map(|v| v * v).sum::<f64>().sqrt();
            n.direction.iter_mut().for_each(|v| *v /= norm);
        }
        let parents = ordered.iter().map(|n| n.parent.as_ref().map(|p| placed[p])).collect();
        Ok(Body { name, description, nodes: ordered, index: placed, parents, joints: None })
    }

    /// The nodes, parents before children.
    pub fn nodes(&self) -> &[Node] {
        &self.nodes
    }

    /// The node's index in [`Body::nodes`].
    pub fn index_of(&self, id: &str) -> Option<usize> {
        self.index.get(id).copied()
    }

    pub fn node(&self, id: &str) -> Option<&Node> {
        self.index_of(id).map(|i| &self.nodes[i])
    }

    /// Index of the parent of node `i` (`None` for the anchor).
    pub fn parent_index(&self, i: usize) -> Option<usize> {
        self.parents[i]
    }

    /// The anchor (always index 0).
    pub fn anchor(&self) -> &Node {
        &self.nodes[0]
    }

    /// Indices of the children of node `i`.
    pub fn children(&self, i: usize) -> Vec<usize> {
        (0..self.nodes.len()).filter(|&c| self.parents[c] == Some(i)).collect()
    }

    /// Number of nodes from the anchor to `i`, both included (the thesis's "chain length").
    pub fn chain_length(&self, i: usize) -> usize {
        let mut n = 1;
        let mut cur = i;
        while let Some(p) = self.parents[cur] {
            n += 1;
            cur = p;
        }
        n
    }

    /// The SOU ids the body expects, sorted, without duplicates.
    pub fn sou_ids(&self) -> Vec<String> {
        let mut v: Vec<String> = self.nodes.iter().map(|n| n.sou().to_string()).collect();
        v.sort();
        v.dedup();
        v
    }

    /// The body as a JSON document in the file layout (for session metadata).
    pub fn to_json(&self) -> serde_json::Value {
        let mut v = serde_json::json!({ "name": self.name, "description": self.description, "nodes": self.nodes });
        if let Some(joints) = &self.joints {
            let specs: Vec<JointSpec> = joints.iter().flatten().map(Joint::to_spec).collect();
            v["joints"] = serde_json::json!(specs);
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(id: &str, parent: Option<&str>) -> Node {
        Node {
            id: id.into(),
            parent: parent.map(Into::into),
            segment: format!("seg_{id}"),
            offset: [0.0; 3],
            direction: [0.0, 0.0, 1.0],
            length: 0.1,
        }
    }

    #[test]
    fn table1_matches_the_thesis() {
        let b = Body::table1();
        let expect = [
            ("N0_0", None),
            ("N0_1", Some("N0_0")),
            ("N1_0", Some("N0_1")),
            ("N1_1", Some("N1_0")),
            ("N2_0", Some("N0_1")),
            ("N2_1", Some("N2_0")),
            ("N3_0", Some("N0_0")),
            ("N3_1", Some("N3_0")),
            ("N4_0", Some("N0_0")),
            ("N4_1", Some("N4_0")),
            ("N5_0", Some("N0_1")),
            ("N5_1", Some("N5_0")),
        ];
        assert_eq!(b.nodes().len(), 12);
        for (id, parent) in expect {
            let n = b.node(id).unwrap_or_else(|| panic!("missing {id}"));
            assert_eq!(n.parent.as_deref(), parent, "{id}");
        }
        assert_eq!(b.anchor().id, "N0_0");
        // Table 7's chain lengths.
        assert_eq!(b.chain_length(b.index_of("N1_1").unwrap()), 4);
        assert_eq!(b.chain_length(b.index_of("N3_0").unwrap()), 2);
        assert_eq!(b.sou_ids(), vec!["N0", "N1", "N2", "N3", "N4", "N5"]);
    }

    #[test]
    fn topological_order_puts_parents_first() {
        let b = Body::new("t".into(), String::new(), vec![node("A0_1", Some("A0_0")), node("A0_0", None)], "t").unwrap();
        assert_eq!(b.nodes()[0].id, "A0_0");
        assert_eq!(b.parent_index(1), Some(0));
    }

    #[test]
    fn errors_name_the_problem() {
        let err = |nodes: Vec<Node>| Body::new("t".into(), String::new(), nodes, "dog.json").unwrap_err().to_string();
        assert!(err(vec![]).contains("no nodes"));
        let e = err(vec![node("A0_0", None), node("A0_0", None)]);
        assert!(e.contains("dog.json") && e.contains("twice"), "{e}");
        let e = err(vec![node("A0_0", None), node("A0_1", Some("B9_0"))]);
        assert!(e.contains("B9_0") && e.contains("A0_1"), "{e}");
        let e = err(vec![node("A0_0", None), node("A1_0", None)]);
        assert!(e.contains("exactly one anchor"), "{e}");
        let e = err(vec![node("A0_0", None), node("A1_0", Some("A1_1")), node("A1_1", Some("A1_0"))]);
        assert!(e.contains("cycle") && e.contains("A1_0"), "{e}");
        let e = err(vec![node("tail", None)]);
        assert!(e.contains("<SOU>_<0|1>"), "{e}");
        let mut n = node("A0_0", None);
        n.length = f64::NAN;
        assert!(err(vec![n]).contains("finite"));
    }

    #[test]
    fn unknown_fields_are_rejected() {
        let e = Body::from_json_str(r#"{"name":"x","nodes":[],"colour":1}"#, "x.json").unwrap_err().to_string();
        assert!(e.contains("x.json") && e.contains("colour"), "{e}");
    }

    #[test]
    fn table1_joints_are_hinges_at_knees_and_hinge2_at_elbows() {
        let b = Body::table1();
        assert!(b.has_joints() && b.joints_note().is_none());
        let two: Vec<(String, JointKind)> = b
            .constrained_joints()
            .into_iter()
            .filter(|(_, k)| matches!(k, JointKind::Hinge2 { .. }))
            .map(|(i, k)| (b.nodes()[i].segment.clone(), k))
            .collect();
        assert_eq!(
            two,
            vec![
                ("right_forearm".to_string(), JointKind::Hinge2 { axes: [[0.0, 0.0, 1.0], [0.0, -1.0, 0.0]] }),
                ("left_forearm".to_string(), JointKind::Hinge2 { axes: [[0.0, 0.0, -1.0], [0.0, 1.0, 0.0]] }),
            ]
        );
        // The elbows' flexion swings the forearms forward; the second axis is the forearm's length.
        for (i, k) in b.constrained_joints() {
            let n = &b.nodes()[i];
            if let JointKind::Hinge2 { axes } = k {
                let r = nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axes[0].into()), 0.5);
                assert!((r * nalgebra::Vector3::from(n.direction)).x > 0.4, "{}", n.segment);
                assert_eq!(axes[1], n.direction, "{}", n.segment);
            }
        }
        let again = Body::from_json_str(&b.to_json().to_string(), "meta").unwrap();
        assert_eq!(again.constrained_joints(), b.constrained_joints());
        let hinges: Vec<(String, [f64; 3])> = b.hinges().into_iter().map(|(i, a)| (b.nodes()[i].segment.clone(), a)).collect();
        assert_eq!(hinges, vec![("right_shank".to_string(), [0.0, 1.0, 0.0]), ("left_shank".to_string(), [0.0, 1.0, 0.0]),]);
        assert!(b.joint(0).is_none(), "the anchor has no joint");
        for i in 1..b.nodes().len() {
            assert!(b.joint(i).is_some(), "{}", b.nodes()[i].id);
        }
        // A hinge's positive rotation flexes: the shanks swing back.
        for (i, axis) in b.hinges() {
            let n = &b.nodes()[i];
            let r = nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis.into()), 0.5);
            let moved = r * nalgebra::Vector3::from(n.direction);
            let forward = if n.segment.ends_with("forearm") { 1.0 } else { -1.0 };
            assert!(moved.x * forward > 0.4, "{}: {moved:?}", n.segment);
        }
        // The joints survive the session-metadata round trip.
        let again = Body::from_json_str(&b.to_json().to_string(), "meta").unwrap();
        assert_eq!(again.hinges(), b.hinges());
    }

    #[test]
    fn bodies_without_joints_load_and_say_so() {
        let b = Body::from_json_str(
            r#"{"name":"x","nodes":[{"id":"A0_0","parent":null,"segment":"s","offset":[0,0,0],"direction":[0,0,1],"length":1}]}"#,
            "x.json",
        )
        .unwrap();
        assert!(!b.has_joints() && b.hinges().is_empty());
        assert_eq!(b.joints_note(), Some("no joints: no heading correction possible"));
        assert!(b.to_json().get("joints").is_none());
    }

    #[test]
    fn joint_errors_name_the_joint() {
        let nodes = r#""nodes":[{"id":"A0_0","parent":null,"segment":"s","offset":[0,0,0],"direction":[0,0,1],"length":1},
            {"id":"A0_1","parent":"A0_0","segment":"t","offset":[0,0,1],"direction":[0,0,1],"length":1},
            {"id":"A1_0","parent":"A0_1","segment":"u","offset":[0,0,1],"direction":[0,0,1],"length":1}]"#;
        let load = |joints: &str| Body::from_json_str(&format!(r#"{{"name":"x",{nodes},"joints":[{joints}]}}"#), "dog.json");
        assert!(
            load(r#"{"node":"A0_1","type":"ball"},{"node":"A1_0","type":"hinge","axis":[0,2,0]}"#).unwrap().hinges()
                == vec![(2, [0.0, 1.0, 0.0])]
        );
        let err = |joints: &str| load(joints).unwrap_err().to_string();
        let e = err(r#"{"node":"A0_1","type":"ball"}"#);
        assert!(e.contains("dog.json") && e.contains("\"A1_0\"") && e.contains("missing"), "{e}");
        let e = err(r#"{"node":"A0_1","type":"ball"},{"node":"A1_0","type":"hinge"}"#);
        assert!(e.contains("\"A1_0\"") && e.contains("needs an \"axis\""), "{e}");
        let e = err(r#"{"node":"A0_1","type":"ball","axis":[1,0,0]},{"node":"A1_0","type":"ball"}"#);
        assert!(e.contains("\"A0_1\"") && e.contains("no axis"), "{e}");
        let e = err(r#"{"node":"A0_1","type":"ball"},{"node":"A1_0","type":"hinge","axis":[0,0,0]}"#);
        assert!(e.contains("\"A1_0\"") && e.contains("non-zero"), "{e}");
        let e = err(r#"{"node":"A0_1","type":"saddle"},{"node":"A1_0","type":"ball"}"#);
        assert!(e.contains("\"A0_1\"") && e.contains("saddle"), "{e}");
        let ok = load(r#"{"node":"A0_1","type":"ball"},{"node":"A1_0","type":"hinge2","axes":[[0,0,2],[0,-1,0]]}"#).unwrap();
        assert_eq!(ok.constrained_joints(), vec![(2, JointKind::Hinge2 { axes: [[0.0, 0.0, 1.0], [0.0, -1.0, 0.0]] })]);
        let e = err(r#"{"node":"A0_1","type":"ball"},{"node":"A1_0","type":"hinge2","axes":[[0,0,1],[0,1,0.2]]}"#);
        assert!(e.contains("\"A1_0\"") && e.contains("perpendicular"), "{e}");
        let e = err(r#"{"node":"A0_1","type":"ball"},{"node":"A1_0","type":"hinge2","axis":[0,0,1]}"#);
        assert!(e.contains("\"A1_0\"") && e.contains("needs \"axes\""), "{e}");
        let e = err(r#"{"node":"A0_1","type":"ball"},{"node":"A1_0","type":"hinge2","axes":[[0,0,1],[0,0,0]]}"#);
        assert!(e.contains("\"A1_0\"") && e.contains("child axis"), "{e}");
        let e = err(r#"{"node":"A0_0","type":"ball"}"#);
        assert!(e.contains("\"A0_0\"") && e.contains("anchor"), "{e}");
        let e = err(r#"{"node":"B9_0","type":"ball"}"#);
        assert!(e.contains("\"B9_0\"") && e.contains("no such node"), "{e}");
        let e = err(r#"{"node":"A0_1","type":"ball"},{"node":"A0_1","type":"ball"},{"node":"A1_0","type":"ball"}"#);
        assert!(e.contains("\"A0_1\"") && e.contains("twice"), "{e}");
    }

    #[test]
    fn node_ids_split() {
        assert_eq!(split_node_id("N12_1"), Some(("N12", 1)));
        assert_eq!(split_node_id("N1_2"), None);
        assert_eq!(split_node_id("_0"), None);
        assert_eq!(split_node_id("N-1_0"), None);
    }
}
