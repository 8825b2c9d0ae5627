//! The processor's output CSV, read back into per-node tracks.
//!
//! Contract (see `processor/src/output.rs`): header `t_ms,node,parent,qw,qx,qy,qz,yaw,pitch,roll`, one row
//! per node sample sorted by time; `q` (w-first) is the node's rotation relative to its parent (the anchor:
//! its world rotation, NWU); `yaw,pitch,roll` are ZYX Euler degrees of the same rotation, unwrapped per
//! node; `parent` is empty for the anchor. Quaternions are normalised on read (they carry 7 decimals).

use std::collections::HashMap;
use std::io::BufRead;
use std::path::Path;

use mocap_body::rotation::{from_wxyz, EulerZyx, Rot};

/// The header line every input must start with.
pub const HEADER: &str = "t_ms,node,parent,qw,qx,qy,qz,yaw,pitch,roll";

/// Why an input CSV was refused; every variant names the file and line.
#[derive(Debug, thiserror::Error)]
pub enum MotionError {
    #[error("{origin}: cannot read: {source}")]
    Io { origin: String, source: std::io::Error },
    #[error("{origin}: line 1: header must be {HEADER:?}, found {found:?}")]
    Header { origin: String, found: String },
    #[error("{origin}: line {line}: {what}")]
    Row { origin: String, line: usize, what: String },
    #[error("{origin}: no samples")]
    Empty { origin: String },
}

/// One node's samples in time order.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    pub node: String,
    /// `None` for the anchor.
    pub parent: Option<String>,
    pub t_ms: Vec<f64>,
    /// Rotation relative to the parent (anchor: world), unit.
    pub q: Vec<Rot>,
    /// The CSV's ZYX Euler degrees (unwrapped by the processor).
    pub euler: Vec<EulerZyx>,
}

/// All tracks of a recording, in order of first appearance.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Motion {
    pub tracks: Vec<Track>,
}

impl Motion {
    pub fn track(&self, node: &str) -> Option<&Track> {
        self.tracks.iter().find(|t| t.node == node)
    }

    /// Number of rows.
    pub fn samples(&self) -> usize {
        self.tracks.iter().map(|t| t.t_ms.len()).sum()
    }

    /// Reads a CSV file.
    pub fn load(path: &Path) -> Result<Motion, MotionError> {
        let origin = path.display().to_string();
        let f = std::fs::File::open(path).map_err(|source| MotionError::Io { origin: origin.clone(), source })?;
        Motion::read(std::io::BufReader::with_capacity(1 << 20, f), &origin)
    }

    /// Parses CSV text from a reader; `origin` names it in errors.
    pub fn read<R: BufRead>(mut r: R, origin: &str) -> Result<Motion, MotionError> {
        let io = |source| MotionError::Io { origin: origin.into(), source };
        let mut line = String::new();
        r.read_line(&mut line).map_err(io)?;
        let header = line.trim_end_matches(['\n', '\r']);
        if header != HEADER {
            return Err(MotionError::Header { origin: origin.into(), found: header.into() });
        }
        let mut motion = Motion::default();
        let mut index: HashMap<String, usize> = HashMap::new();
        let mut last_t = f64::NEG_INFINITY;
        let mut lineno = 1;
        loop {
            line.clear();
            if r.read_line(&mut line).map_err(io)? == 0 {
                break;
            }
            lineno += 1;
            let text = line.trim_end_matches(['\n', '\r']);
            if text.is_empty() {
                continue;
            }
            let row = |what: String| MotionError::Row { origin: origin.into(), line: lineno, what };
            let f: Vec<&str> = text.split(',').collect();
            if f.len() != 10 {
                return Err(row(format!("expected 10 fields, found {}", f.len())));
            }
            let mut nums = [0.0f64; 8];
            for (k, (slot, name)) in nums.iter_mut().zip(["t_ms", "qw", "qx", "qy", "qz", "yaw", "pitch", "roll"]).enumerate() {
                let s = if k == 0 { f[0] } else { f[k + 2] };
                *slot = s.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| row(format!("{name}: bad number {s:?}")))?;
            }
            let t = nums[0];
            if t < last_t {
                return Err(row(format!("t_ms {t} is earlier than the previous row's {last_t} (rows must be sorted by time)")));
            }
            last_t = t;
            let node = f[1];
            if node.is_empty() {
                return Err(row("empty node id".into()));
            }
            let parent = if f[2].is_empty() { None } else { Some(f[2].to_string()) };
            let q = from_wxyz([nums[1], nums[2], nums[3], nums[4]]).ok_or_else(|| row("quaternion is zero or not finite".into()))?;
            let i = match index.get(node) {
                Some(&i) => i,
                None => {
                    index.insert(node.to_string(), motion.tracks.len());
                    motion.tracks.push(Track { node: node.into(), parent: parent.clone(), t_ms: vec![], q: vec![], euler: vec![] });
                    motion.tracks.len() - 1
                }
            };
            let tr = &mut motion.tracks[i];
            if tr.parent != parent {
                return Err(row(format!("node {node}: parent {:?} differs from earlier rows' {:?}", parent, tr.parent)));
            }
            if tr.t_ms.last() == Some(&t) {
                return Err(row(format!("node {node}: two samples at t_ms {t}")));
            }
            tr.t_ms.push(t);
            tr.q.push(q);
            tr.euler.push(EulerZyx { yaw: nums[5], pitch: nums[6], roll: nums[7] });
        }
        if motion.tracks.is_empty() {
            return Err(MotionError::Empty { origin: origin.into() });
        }
        Ok(motion)
    }
}

/// Thesis eq. 12–13: frame number `fn = t / δt` with `δt = 1000 / r` (t in ms, r frames per second);
/// fractional.
pub fn frame_number(t_ms: f64, fps: f64) -> f64 {
    t_ms / (1000.0 / fps)
}

#[cfg(test)]
mod tests {
    use super::*;

    const SMALL: &str = "t_ms,node,parent,qw,qx,qy,qz,yaw,pitch,roll\n\
        0.000,N0_0,,1,0,0,0,0,0,0\n\
        0.000,N0_1,N0_0,0.7071068,0,0,0.7071068,90,0,0\n\
        16.667,N0_0,,1,0,0,0,0,0,0\n\
        16.667,N0_1,N0_0,1,0,0,0,0,0,0\n";

    #[test]
    fn reads_tracks() {
        let m = Motion::read(SMALL.as_bytes(), "t.csv").unwrap();
        assert_eq!(m.tracks.len(), 2);
        assert_eq!(m.tracks[1].parent.as_deref(), Some("N0_0"));
        assert_eq!(m.tracks[1].t_ms, vec![0.0, 16.667]);
        assert!((m.tracks[1].q[0].angle().to_degrees() - 90.0).abs() < 1e-5);
        assert_eq!(m.samples(), 4);
    }

    #[test]
    fn errors_name_the_line() {
        let e = |s: &str| Motion::read(s.as_bytes(), "x.csv").unwrap_err().to_string();
        assert!(e("t,node\n").contains("header"));
        let bad = SMALL.replace("16.667,N0_1,N0_0,1,", "16.667,N0_1,N0_0,one,");
        let msg = e(&bad);
        assert!(msg.contains("x.csv: line 5") && msg.contains("qw"), "{msg}");
        let unsorted = format!("{SMALL}1.0,N0_0,,1,0,0,0,0,0,0\n");
        assert!(e(&unsorted).contains("sorted"));
        let reparent = SMALL.replace("16.667,N0_1,N0_0", "16.667,N0_1,N9_0");
        assert!(e(&reparent).contains("parent"));
        assert!(e(HEADER).contains("no samples"));
    }

    #[test]
    fn frame_numbers_follow_eq_12_13() {
        assert_eq!(frame_number(0.0, 60.0), 0.0);
        assert!((frame_number(1000.0, 60.0) - 60.0).abs() < 1e-12);
        assert!((frame_number(25.0, 60.0) - 1.5).abs() < 1e-12);
        assert!((frame_number(40.0, 25.0) - 1.0).abs() < 1e-12);
    }
}
