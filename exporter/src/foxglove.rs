//! An MCAP file that Foxglove or Lichtblick's 3D panel shows as a moving skeleton.
//!
//! One channel, topic [`TOPIC`], schema `foxglove.FrameTransforms` (encoding `jsonschema`, messages
//! `json`): per time stamp of the processed CSV one message with one `FrameTransform` per node
//! sampled then, parent frame → node frame, plus `world` → the anchor. A node's frame has its origin
//! at the node's joint and the segment's orientation: `translation` is the node's joint offset from
//! its parent's joint (the body model's T-pose offsets, which carry its segment lengths; metres, body
//! frame x forward, y left, z up — after T-pose calibration a parent's frame is the body frame in the
//! T-pose, so the offset is also in the parent's frame), `rotation` the CSV's relative quaternion (x,
//! y, z, w). The anchor sits at the hips' height above the lowest segment end, so the feet stand on
//! Foxglove's ground grid (z = 0). `timestamp` and the log time are the CSV's `t_ms` (re-based, from 0).

use std::collections::{BTreeMap, BTreeSet};
use std::io::{Seek, Write};

use mocap_body::Body;
use nalgebra::Vector3;
use serde_json::json;

use crate::Motion;

pub const TOPIC: &str = "/tf";
pub const SCHEMA_NAME: &str = "foxglove.FrameTransforms";
/// The root frame the anchor hangs from.
pub const WORLD: &str = "world";

/// The JSON Schema of `foxglove.FrameTransforms` (field names and types as Foxglove defines them).
pub fn schema() -> serde_json::Value {
    let num = json!({"type": "number"});
    json!({
        "title": SCHEMA_NAME,
        "description": "Transforms of one time stamp, parent frame to child frame",
        "type": "object",
        "properties": {
            "transforms": {
                "type": "array",
                "items": {
                    "title": "foxglove.FrameTransform",
                    "type": "object",
                    "properties": {
                        "timestamp": {
                            "type": "object", "title": "time",
                            "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}
                        },
                        "parent_frame_id": {"type": "string"},
                        "child_frame_id": {"type": "string"},
                        "translation": {"title": "foxglove.Vector3", "type": "object", "properties": {"x": num, "y": num, "z": num}},
                        "rotation": {"title": "foxglove.Quaternion", "type": "object", "properties": {"x": num, "y": num, "z": num, "w": num}}
                    }
                }
            }
        }
    })
}

/// What was written.
#[derive(Debug, Default)]
pub struct FoxgloveStats {
    pub messages: u64,
    pub transforms: u64,
    /// CSV nodes the body model does not know (placed at their parent's origin).
    pub unknown_nodes: Vec<String>,
}

/// The hips' height: how far the lowest segment end is below the anchor's joint in the T-pose.
pub fn hip_height(body: &Body) -> f64 {
    let nodes = body.nodes();
    let mut joint = vec![Vector3::zeros(); nodes.len()];
    let mut lowest = 0.0f64;
    for (i, n) in nodes.iter().enumerate() {
        joint[i] = body.parent_index(i).map(|p| joint[p]).unwrap_or_else(Vector3::zeros) + Vector3::from(n.offset);
        lowest = lowest.min(joint[i].z).min((joint[i] + Vector3::from(n.direction) * n.length).z);
    }
    -lowest
}

fn stamp(t_ms: f64) -> (u64, serde_json::Value) {
    let ns = (t_ms * 1e6).round().max(0.0) as u64;
    (ns, json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000}))
}

/// Writes the MCAP.
pub fn write_mcap<W: Write + Seek>(motion: &Motion, body: &Body, w: W) -> anyhow::Result<FoxgloveStats> {
    let mut out =
        mcap::WriteOptions::new().compression(None).profile("").library(concat!("mocap-export ", env!("CARGO_PKG_VERSION"))).create(w)?;
    let schema = out.add_schema(SCHEMA_NAME, "jsonschema", schema().to_string().as_bytes())?;
    let channel = out.add_channel(schema, TOPIC, "json", &BTreeMap::new())?;
    let mut stats = FoxgloveStats::default();
    let height = hip_height(body);
    // Every time stamp, and per track the index of its next sample.
    let times: BTreeSet<u64> = motion.tracks.iter().flat_map(|t| t.t_ms.iter().map(|v| v.to_bits())).collect();
    let mut times: Vec<f64> = times.into_iter().map(f64::from_bits).collect();
    times.sort_by(f64::total_cmp);
    let mut next = vec![0usize; motion.tracks.len()];
    for t in times {
        let (ns, ts) = stamp(t);
        let mut transforms = Vec::new();
        for (k, tr) in motion.tracks.iter().enumerate() {
            let i = next[k];
            if i >= tr.t_ms.len() || tr.t_ms[i] != t {
                continue;
            }
            next[k] += 1;
            let q = &tr.q[i];
            let (parent, p) = match &tr.parent {
                None => (WORLD.to_string(), Vector3::new(0.0, 0.0, height)),
                Some(par) => {
                    let off = body.node(&tr.node).map(|n| Vector3::from(n.offset));
                    if off.is_none() && !stats.unknown_nodes.contains(&tr.node) {
                        stats.unknown_nodes.push(tr.node.clone());
                    }
                    (par.clone(), off.unwrap_or_else(Vector3::zeros))
                }
            };
            transforms.push(json!({
                "timestamp": ts,
                "parent_frame_id": parent,
                "child_frame_id": tr.node,
                "translation": {"x": p.x, "y": p.y, "z": p.z},
                "rotation": {"x": q.i, "y": q.j, "z": q.k, "w": q.w},
            }));
        }
        stats.transforms += transforms.len() as u64;
        let data = serde_json::to_vec(&json!({ "transforms": transforms }))?;
        out.write_to_known_channel(
            &mcap::records::MessageHeader { channel_id: channel, sequence: stats.messages as u32, log_time: ns, publish_time: ns },
            &data,
        )?;
        stats.messages += 1;
    }
    out.finish()?;
    Ok(stats)
}

/// A session directory processed as `mocap-process run SESSION` does with its defaults (quaternion
/// relative rotations, `quat-gaussian:sigma=1`, no T-pose, no resampling), read back as the CSV.
pub fn process_session(dir: &std::path::Path, body: &Body) -> anyhow::Result<Motion> {
    use mocap_process::{clean_path, output, pipeline::Quiet, process, CleanOptions, PipelineConfig};
    let cleaned = clean_path(dir, &CleanOptions::default()).map_err(|e| anyhow::anyhow!("{e}"))?;
    let p = process(&cleaned, body, &PipelineConfig::default(), &mut Quiet).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
    let mut csv = Vec::new();
    output::write_csv(&p, &mut csv, &mut |_| {})?;
    Ok(Motion::read(&csv[..], &dir.display().to_string())?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn feet_on_the_ground() {
        assert!((hip_height(&Body::table1()) - 0.93).abs() < 1e-12);
    }

    #[test]
    fn one_message_per_time_stamp_parent_to_child() {
        let csv = "t_ms,node,parent,qw,qx,qy,qz,yaw,pitch,roll\n\
            0.000,N0_0,,1,0,0,0,0,0,0\n0.000,N0_1,N0_0,0.7071068,0,0,0.7071068,90,0,0\n\
            16.667,N0_0,,1,0,0,0,0,0,0\n16.667,N0_1,N0_0,1,0,0,0,0,0,0\n";
        let m = Motion::read(csv.as_bytes(), "t.csv").unwrap();
        let mut buf = std::io::Cursor::new(Vec::new());
        let s = write_mcap(&m, &Body::table1(), &mut buf).unwrap();
        assert_eq!((s.messages, s.transforms), (2, 4));
        let bytes = buf.into_inner();
        let msgs: Vec<_> = mcap::MessageStream::new(&bytes).unwrap().map(|m| m.unwrap()).collect();
        assert_eq!(msgs.len(), 2);
        assert_eq!(msgs[1].log_time, 16_667_000);
        let v: serde_json::Value = serde_json::from_slice(&msgs[0].data).unwrap();
        let t = &v["transforms"][1];
        assert_eq!((t["parent_frame_id"].as_str(), t["child_frame_id"].as_str()), (Some("N0_0"), Some("N0_1")));
        assert_eq!(t["translation"]["z"], 0.25);
        assert_eq!(v["transforms"][0]["parent_frame_id"], WORLD);
        assert_eq!(msgs[0].channel.topic, TOPIC);
        assert_eq!(msgs[0].channel.schema.as_ref().unwrap().name, SCHEMA_NAME);
    }
}
