//! The self-contained Blender script: data + the keyframing code in `py/anim_body.py`.
//!
//! The Rust side resolves the mapping into *tracks* (one per mapped bone): keyframe numbers (thesis eq.
//! 12–13, fractional) and either the node's relative quaternions (native mapping: the script applies
//! `M·R·Mᵀ` and writes the bone's rotation mode) or the three signed Euler XYZ channels (thesis
//! mapping). Arrays travel base64-encoded little-endian (frames f64, values f32) so an hour of data stays
//! a quick-to-parse script. The Euler discontinuity filter, rotation modes and fcurves are done in the
//! script with Blender's own `mathutils`, so they match what Blender's filter does.

use std::io::{self, Write};

use serde_json::json;

use crate::mapping::{Angle, Axes, Drive, Mapping};
use mocap_body::rotation::EulerZyx;

use crate::motion::{frame_number, Motion};

/// The keyframing code appended after the data.
pub const SCRIPT_BODY: &str = include_str!("py/anim_body.py");

#[derive(Debug, Clone)]
pub struct BlenderOptions {
    pub fps: f64,
    /// Baked-in default for the script's `--render`.
    pub render: Option<String>,
    /// Frame rendered for a still (default: the first frame).
    pub render_frame: Option<f64>,
    /// Armature object name (overrides the mapping's).
    pub armature: Option<String>,
    /// Shown in the script's header comment.
    pub source: String,
}

impl Default for BlenderOptions {
    fn default() -> Self {
        BlenderOptions { fps: 60.0, render: None, render_frame: None, armature: None, source: String::new() }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum BlenderError {
    #[error("--fps must be a positive number, got {0}")]
    Fps(f64),
    #[error("mapping entry {node} → {bone:?}: {what}")]
    Data { node: String, bone: String, what: String },
    #[error("no mapped node has samples in the input (mapped: {0:?})")]
    Nothing(Vec<String>),
    #[error(transparent)]
    Io(#[from] io::Error),
}

/// What went into a script.
#[derive(Debug, Clone, PartialEq)]
pub struct ScriptStats {
    pub tracks: usize,
    pub keys: usize,
    pub frame_start: i64,
    pub frame_end: i64,
    /// Mapped nodes with no samples in the input (skipped).
    pub unmatched_nodes: Vec<String>,
}

/// Standard base64 with padding.
pub fn base64(data: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = Vec::with_capacity(data.len().div_ceil(3) * 4);
    for ch in data.chunks(3) {
        let b = [ch[0], *ch.get(1).unwrap_or(&0), *ch.get(2).unwrap_or(&0)];
        let n = (b[0] as u32) << 16 | (b[1] as u32) << 8 | b[2] as u32;
        out.push(A[(n >> 18) as usize & 63]);
        out.push(A[(n >> 12) as usize & 63]);
        out.push(if ch.len() > 1 { A[(n >> 6) as usize & 63] } else { b'=' });
        out.push(if ch.len() > 2 { A[n as usize & 63] } else { b'=' });
    }
    String::from_utf8(out).expect("ascii")
}

/// The CSV's ZYX triples made continuous *as triples*: each sample takes, of `(y, p, r)` and its twin
/// `(y+180, 180−p, r+180)` with every angle shifted by multiples of 360°, the one nearest the previous
/// sample. Per-channel unwrapping alone leaves gimbal flips in, and once the thesis mapping assigns the
/// angles to other Euler channels a flip is a real jump the Blender-side filter cannot undo.
pub fn continuous_zyx(e: &[EulerZyx]) -> Vec<EulerZyx> {
    let near = |a: f64, p: f64| a + ((p - a) / 360.0).round() * 360.0;
    let mut out: Vec<EulerZyx> = Vec::with_capacity(e.len());
    for &c in e {
        let Some(p) = out.last().copied() else {
            out.push(c);
            continue;
        };
        let mut best = c;
        let mut cost = f64::INFINITY;
        for t in [c, EulerZyx { yaw: c.yaw + 180.0, pitch: 180.0 - c.pitch, roll: c.roll + 180.0 }] {
            let t = EulerZyx { yaw: near(t.yaw, p.yaw), pitch: near(t.pitch, p.pitch), roll: near(t.roll, p.roll) };
            let d = (t.yaw - p.yaw).abs() + (t.pitch - p.pitch).abs() + (t.roll - p.roll).abs();
            if d < cost {
                cost = d;
                best = t;
            }
        }
        out.push(best);
    }
    out
}

fn angle_of(e: &[EulerZyx], k: usize, a: Angle) -> f64 {
    let e = e[k];
    match a {
        Angle::Yaw => e.yaw,
        Angle::Pitch => e.pitch,
        Angle::Roll => e.roll,
    }
}

/// Writes the script.
pub fn write_script<W: Write>(motion: &Motion, mapping: &Mapping, opts: &BlenderOptions, w: W) -> Result<ScriptStats, BlenderError> {
    if !(opts.fps.is_finite() && opts.fps > 0.0) {
        return Err(BlenderError::Fps(opts.fps));
    }
    let mut blobs: Vec<Vec<u8>> = Vec::new();
    let mut add_blob = |b: Vec<u8>, dedupe: bool| -> usize {
        if dedupe {
            if let Some(i) = blobs.iter().position(|x| *x == b) {
                return i;
            }
        }
        blobs.push(b);
        blobs.len() - 1
    };
    let mut tracks = Vec::new();
    let mut unmatched = Vec::new();
    let (mut keys, mut fmin, mut fmax) = (0usize, f64::INFINITY, f64::NEG_INFINITY);
    for e in &mapping.entries {
        let Some(tr) = motion.track(&e.node) else {
            unmatched.push(e.node.clone());
            continue;
        };
        let frames: Vec<f64> = tr.t_ms.iter().map(|&t| frame_number(t, opts.fps)).collect();
        fmin = fmin.min(frames[0]);
        fmax = fmax.max(frames[frames.len() - 1]);
        keys += frames.len();
        let fb: Vec<u8> = frames.iter().flat_map(|f| f.to_le_bytes()).collect();
        let fi = add_blob(fb, true);
        let mut vals: Vec<u8> = Vec::new();
        let meta = match &e.drive {
            Drive::Rotation { mode, axes } => {
                for q in &tr.q {
                    for c in [q.w, q.i, q.j, q.k] {
                        vals.extend_from_slice(&(c as f32).to_le_bytes());
                    }
                }
                let axes = match axes {
                    Axes::Rest => json!("rest"),
                    Axes::Matrix(m) => json!(m),
                };
                json!({ "kind": "quat", "mode": mode, "axes": axes })
            }
            Drive::EulerChannels(ch) => {
                let mut src = Vec::new();
                for c in ch {
                    let s = motion.track(&c.node).ok_or_else(|| BlenderError::Data {
                        node: e.node.clone(),
                        bone: e.bone.clone(),
                        what: format!("reads node {} which has no samples in the input", c.node),
                    })?;
                    if s.t_ms.len() != tr.t_ms.len() || s.t_ms.iter().zip(&tr.t_ms).any(|(a, b)| (a - b).abs() > 1e-6) {
                        return Err(BlenderError::Data {
                            node: e.node.clone(),
                            bone: e.bone.clone(),
                            what: format!("reads node {} whose sample times differ from {}'s", c.node, e.node),
                        });
                    }
                    src.push(continuous_zyx(&s.euler));
                }
                for k in 0..tr.t_ms.len() {
                    for (c, s) in ch.iter().zip(&src) {
                        let v = c.sign * angle_of(s, k, c.angle).to_radians();
                        vals.extend_from_slice(&(v as f32).to_le_bytes());
                    }
                }
                json!({ "kind": "euler", "mode": "XYZ" })
            }
        };
        let vi = add_blob(vals, false);
        let mut meta = meta;
        meta["node"] = json!(e.node);
        meta["bone"] = json!(e.bone);
        meta["frames"] = json!(fi);
        meta["values"] = json!(vi);
        meta["count"] = json!(frames.len());
        tracks.push(meta);
    }
    if tracks.is_empty() {
        return Err(BlenderError::Nothing(mapping.entries.iter().map(|e| e.node.clone()).collect()));
    }
    // Tolerance: t_ms carries 3 decimals, so frame 1 at 60 fps reads back as 1.00002.
    let frame_start = (fmin + 1e-3).floor() as i64;
    let frame_end = ((fmax - 1e-3).ceil() as i64).max(frame_start);
    let meta = json!({
        "version": 1,
        "generator": format!("mocap-export {}", env!("CARGO_PKG_VERSION")),
        "fps": opts.fps,
        "frame_start": frame_start,
        "frame_end": frame_end,
        "render": opts.render,
        "render_frame": opts.render_frame,
        "armature": opts.armature.clone().or_else(|| mapping.armature.clone()),
        "armature_from_body": mapping.armature_from_body,
        "thesis_mapping": mapping.thesis,
        "tracks": tracks,
    });
    let mut w = io::BufWriter::with_capacity(1 << 20, w);
    writeln!(
        w,
        "# Keyframes for Blender, generated by mocap-export {} from {}.",
        env!("CARGO_PKG_VERSION"),
        opts.source.replace('\n', " ")
    )?;
    writeln!(w, "# Run:  blender -b scene.blend --python THIS.py [-- --render OUT.png|OUT.mp4] [--save OUT.blend]")?;
    writeln!(w, "#   or: python THIS.py scene.blend [--render OUT] [--save OUT.blend]   (bpy as a module)")?;
    writeln!(w, "#   or: Blender's text editor, Run Script (keys the open scene).")?;
    // A JSON string literal is also a valid Python string literal.
    let meta_text = serde_json::to_string(&meta).map_err(io::Error::other)?;
    writeln!(w, "import json")?;
    writeln!(w, "MOCAP = json.loads({})", serde_json::to_string(&meta_text).map_err(io::Error::other)?)?;
    writeln!(w, "MOCAP_BLOBS = [")?;
    for b in &blobs {
        writeln!(w, "\"{}\",", base64(b))?;
    }
    writeln!(w, "]")?;
    w.write_all(SCRIPT_BODY.as_bytes())?;
    w.flush()?;
    Ok(ScriptStats { tracks: tracks.len(), keys, frame_start, frame_end, unmatched_nodes: unmatched })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zyx_triples_are_made_continuous() {
        let e = |yaw, pitch, roll| EulerZyx { yaw, pitch, roll };
        // A yaw wrap and a gimbal flip (pitch through 90°: the principal triple jumps to yaw+180, roll+180).
        let out = continuous_zyx(&[e(179.0, 88.0, 0.0), e(-179.0, 89.0, 0.0), e(1.0, 89.0, 180.0), e(1.0, 87.0, -180.0)]);
        let want = [e(179.0, 88.0, 0.0), e(181.0, 89.0, 0.0), e(181.0, 91.0, 0.0), e(181.0, 93.0, 0.0)];
        for (o, w) in out.iter().zip(want) {
            assert!((o.yaw - w.yaw).abs() < 1e-9 && (o.pitch - w.pitch).abs() < 1e-9 && (o.roll - w.roll).abs() < 1e-9, "{o:?} {w:?}");
        }
    }

    #[test]
    fn base64_matches_rfc4648() {
        assert_eq!(base64(b""), "");
        assert_eq!(base64(b"f"), "Zg==");
        assert_eq!(base64(b"fo"), "Zm8=");
        assert_eq!(base64(b"foo"), "Zm9v");
        assert_eq!(base64(b"foobar"), "Zm9vYmFy");
    }
}
