//! The output CSV (a contract: the exporter and outside tools read it).
//!
//! Header `t_ms,node,parent,qw,qx,qy,qz,yaw,pitch,roll`; one row per node sample, sorted by time, ties
//! in body order (parents first). `t_ms` is re-based ms with 3 decimals; `parent` is the parent's node
//! id, or the **empty string** for the anchor (whose rotation is its own world rotation); `q` is the
//! unit quaternion w-first with 7 decimals; `yaw,pitch,roll` are ZYX Euler degrees with 4 decimals,
//! unwrapped per node.

use std::io::{self, Write};

use crate::pipeline::Processed;

/// The output header line.
pub const HEADER: &str = "t_ms,node,parent,qw,qx,qy,qz,yaw,pitch,roll";

/// Appends `v` with exactly `dec` decimals (≤ 9; rounded half away from zero), never `-0`.
pub fn push_fixed(buf: &mut Vec<u8>, v: f64, dec: u32) {
    const POW: [f64; 10] = [1.0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9];
    let dec = dec.min(9);
    let scaled = (v * POW[dec as usize]).round();
    if !scaled.is_finite() || scaled.abs() >= 9.0e15 {
        // Out of the fast path's range: the standard formatter (never reached by angles or stamps).
        buf.extend_from_slice(format!("{v:.*}", dec as usize).as_bytes());
        return;
    }
    let neg = scaled < 0.0;
    let mut m = scaled.abs() as u64;
    // Digits from the right into a small array, then byte pushes (no memcpy call per number).
    let mut d = [0u8; 24];
    let mut i = d.len();
    for _ in 0..dec {
        i -= 1;
        d[i] = b'0' + (m % 10) as u8;
        m /= 10;
    }
    if dec > 0 {
        i -= 1;
        d[i] = b'.';
    }
    loop {
        i -= 1;
        d[i] = b'0' + (m % 10) as u8;
        m /= 10;
        if m == 0 {
            break;
        }
    }
    if neg {
        i -= 1;
        d[i] = b'-';
    }
    for &b in &d[i..] {
        buf.push(b);
    }
}

/// Writes the output CSV, calling `progress(rows)` every few thousand rows.
pub fn write_csv(p: &Processed, w: &mut dyn Write, progress: &mut dyn FnMut(u64)) -> io::Result<()> {
    // Row order: by time, then node order. Each node's series is sorted: merge them.
    let names: Vec<(Vec<u8>, Vec<u8>)> = p
        .nodes
        .iter()
        .map(|n| (n.id.as_bytes().to_vec(), n.parent.as_deref().unwrap_or("").as_bytes().to_vec()))
        .collect();
    let mut next = vec![0usize; p.nodes.len()];
    let mut buf: Vec<u8> = Vec::with_capacity(1 << 20);
    let mut row: Vec<u8> = Vec::with_capacity(256);
    buf.extend_from_slice(HEADER.as_bytes());
    buf.push(b'\n');
    let mut rows = 0u64;
    loop {
        let mut best: Option<(usize, f64)> = None;
        for (i, n) in p.nodes.iter().enumerate() {
            if let Some(&t) = n.t_ms.get(next[i]) {
                if best.map_or(true, |(_, bt)| t < bt) {
                    best = Some((i, t));
                }
            }
        }
        let Some((i, t)) = best else { break };
        let j = next[i];
        next[i] += 1;
        let n = &p.nodes[i];
        row.clear();
        push_fixed(&mut row, t, 3);
        row.push(b',');
        row.extend_from_slice(&names[i].0);
        row.push(b',');
        row.extend_from_slice(&names[i].1);
        let q = n.q[j].quaternion();
        for v in [q.w, q.i, q.j, q.k] {
            row.push(b',');
            push_fixed(&mut row, v, 7);
        }
        for v in n.euler[j] {
            row.push(b',');
            push_fixed(&mut row, v, 4);
        }
        row.push(b'\n');
        buf.extend_from_slice(&row);
        rows += 1;
        if buf.len() > (1 << 20) - 512 {
            w.write_all(&buf)?;
            buf.clear();
            progress(rows);
        }
    }
    w.write_all(&buf)?;
    progress(rows);
    w.flush()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f(v: f64, d: u32) -> String {
        let mut b = Vec::new();
        push_fixed(&mut b, v, d);
        String::from_utf8(b).unwrap()
    }

    #[test]
    fn fixed_formatting() {
        assert_eq!(f(0.0, 3), "0.000");
        assert_eq!(f(-0.00001, 3), "0.000");
        assert_eq!(f(-1.5, 4), "-1.5000");
        assert_eq!(f(123.45678, 4), "123.4568");
        assert_eq!(f(0.7071067811865476, 7), "0.7071068");
        assert_eq!(f(-0.0000001, 7), "-0.0000001");
        assert_eq!(f(1234567.0, 0), "1234567");
        assert_eq!(f(1e300, 2), format!("{:.2}", 1e300));
    }
}
