//! `csv` and `json` pass-through: the input's samples with their frame numbers, for other tools.
//!
//! CSV: header `frame,t_ms,node,parent,qw,qx,qy,qz,yaw,pitch,roll`, rows in the input's order (time,
//! then first appearance). JSON: `{"fps", "frame_start", "frame_end", "nodes": [{"node", "parent",
//! "t_ms": [..], "frame": [..], "q": [[w,x,y,z], ..], "ypr": [[yaw,pitch,roll], ..]}]}` (degrees).

use std::io::{self, Write};

use crate::motion::{frame_number, Motion};

/// Header of the CSV pass-through.
pub const CSV_HEADER: &str = "frame,t_ms,node,parent,qw,qx,qy,qz,yaw,pitch,roll";

pub fn write_csv<W: Write>(motion: &Motion, fps: f64, w: W) -> io::Result<()> {
    let mut w = io::BufWriter::with_capacity(1 << 20, w);
    writeln!(w, "{CSV_HEADER}")?;
    let mut rows: Vec<(f64, usize, usize)> =
        motion.tracks.iter().enumerate().flat_map(|(i, t)| t.t_ms.iter().enumerate().map(move |(k, &ts)| (ts, i, k))).collect();
    rows.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    for (t, i, k) in rows {
        let tr = &motion.tracks[i];
        let (q, e) = (tr.q[k], tr.euler[k]);
        writeln!(
            w,
            "{:.6},{:.3},{},{},{:.7},{:.7},{:.7},{:.7},{:.4},{:.4},{:.4}",
            frame_number(t, fps),
            t,
            tr.node,
            tr.parent.as_deref().unwrap_or(""),
            q.w,
            q.i,
            q.j,
            q.k,
            e.yaw,
            e.pitch,
            e.roll
        )?;
    }
    w.flush()
}

pub fn write_json<W: Write>(motion: &Motion, fps: f64, w: W) -> io::Result<()> {
    let r = |v: f64, d: i32| (v * 10f64.powi(d)).round() / 10f64.powi(d);
    let nodes: Vec<serde_json::Value> = motion
        .tracks
        .iter()
        .map(|t| {
            serde_json::json!({
                "node": t.node,
                "parent": t.parent,
                "t_ms": t.t_ms,
                "frame": t.t_ms.iter().map(|&x| r(frame_number(x, fps), 6)).collect::<Vec<_>>(),
                "q": t.q.iter().map(|q| [r(q.w, 7), r(q.i, 7), r(q.j, 7), r(q.k, 7)]).collect::<Vec<_>>(),
                "ypr": t.euler.iter().map(|e| [e.yaw, e.pitch, e.roll]).collect::<Vec<_>>(),
            })
        })
        .collect();
    let fmin = motion.tracks.iter().filter_map(|t| t.t_ms.first()).fold(f64::INFINITY, |a, &b| a.min(b));
    let fmax = motion.tracks.iter().filter_map(|t| t.t_ms.last()).fold(f64::NEG_INFINITY, |a, &b| a.max(b));
    let doc = serde_json::json!({
        "fps": fps,
        "frame_start": frame_number(fmin, fps).floor(),
        "frame_end": frame_number(fmax, fps).ceil(),
        "nodes": nodes,
    });
    let mut w = io::BufWriter::new(w);
    serde_json::to_writer(&mut w, &doc).map_err(io::Error::other)?;
    writeln!(w)?;
    w.flush()
}
