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

/// Appends `v` with exactly `dec` decimals (rounded half away from zero), never `-0`.
pub fn push_fixed(buf: &mut Vec<u8>, v: f64, dec: u32) {
    let scale = 10f64.powi(dec as i32);
    let scaled = (v * scale).round();
    if !scaled.is_finite() || scaled.abs() >= 9.0e15 {
        // Out of the fast path's range: the standard formatter (never reached by angles or stamps).
        buf.extend_from_slice(format!("{v:.*}", dec as usize).as_bytes());
        return;
    }
    let mut m = scaled as i64;
    if m < 0 {
        buf.push(b'-');
        m = -m;
    }
    let p = 10u64.pow(dec);
    let (int, frac) = ((m as u64) / p, (m as u64) % p);
    push_u64(buf, int);
    if dec > 0 {
        buf.push(b'.');
        let mut digits = [b'0'; 20];
        let mut f = frac;
        for k in (0..dec as usize).rev() {
            digits[k] = b'0' + (f % 10) as u8;
            f /= 10;
        }
        buf.extend_from_slice(&digits[..dec as usize]);
    }
}

fn push_u64(buf: &mut Vec<u8>, mut v: u64) {
    let mut d = [0u8; 20];
    let mut i = d.len();
    loop {
        i -= 1;
        d[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    buf.extend_from_slice(&d[i..]);
}

/// Writes the output CSV, calling `progress(rows)` every few thousand rows.
pub fn write_csv(p: &Processed, w: &mut dyn Write, progress: &mut dyn FnMut(u64)) -> io::Result<()> {
    // Row order: by time, then node order. Each node's series is already sorted, so sort a compact key.
    let total: usize = p.nodes.iter().map(|n| n.t_ms.len()).sum();
    let mut order: Vec<(f64, u32, u32)> = Vec::with_capacity(total);
    for (i, n) in p.nodes.iter().enumerate() {
        order.extend(n.t_ms.iter().enumerate().map(|(j, &t)| (t, i as u32, j as u32)));
    }
    order.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let names: Vec<(Vec<u8>, Vec<u8>)> = p
        .nodes
        .iter()
        .map(|n| (n.id.as_bytes().to_vec(), n.parent.as_deref().unwrap_or("").as_bytes().to_vec()))
        .collect();
    let mut buf: Vec<u8> = Vec::with_capacity(1 << 20);
    buf.extend_from_slice(HEADER.as_bytes());
    buf.push(b'\n');
    for (k, &(t, i, j)) in order.iter().enumerate() {
        let n = &p.nodes[i as usize];
        let j = j as usize;
        push_fixed(&mut buf, t, 3);
        buf.push(b',');
        buf.extend_from_slice(&names[i as usize].0);
        buf.push(b',');
        buf.extend_from_slice(&names[i as usize].1);
        let q = n.q[j].quaternion();
        for v in [q.w, q.i, q.j, q.k] {
            buf.push(b',');
            push_fixed(&mut buf, v, 7);
        }
        for v in n.euler[j] {
            buf.push(b',');
            push_fixed(&mut buf, v, 4);
        }
        buf.push(b'\n');
        if buf.len() > (1 << 20) - 256 {
            w.write_all(&buf)?;
            buf.clear();
            progress(k as u64);
        }
    }
    w.write_all(&buf)?;
    progress(order.len() as u64);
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
