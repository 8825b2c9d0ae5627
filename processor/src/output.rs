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

const POW: [f64; 10] = [1.0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9];

/// A row being formatted in a fixed stack buffer: no allocation, no memcpy call per field.
struct Row {
    b: [u8; 256],
    n: usize,
    overflow: bool,
}

impl Row {
    #[inline]
    fn bytes(&mut self, s: &[u8]) {
        if self.n + s.len() > self.b.len() {
            self.overflow = true;
            return;
        }
        self.b[self.n..self.n + s.len()].copy_from_slice(s);
        self.n += s.len();
    }
    #[inline]
    fn byte(&mut self, c: u8) {
        if self.n < self.b.len() {
            self.b[self.n] = c;
            self.n += 1;
        } else {
            self.overflow = true;
        }
    }
    /// `v` with `dec` decimals, rounded half away from zero, never `-0`; values too large for the
    /// fast path go through the standard formatter.
    #[inline]
    fn fixed(&mut self, v: f64, dec: usize) {
        let r = v.abs() * POW[dec];
        if !(r < 9.0e15) || self.n + 40 > self.b.len() {
            self.bytes(format!("{v:.dec$}").as_bytes());
            return;
        }
        let mut m = (r + 0.5) as u64;
        if v < 0.0 && m != 0 {
            self.b[self.n] = b'-';
            self.n += 1;
        }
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
        let len = d.len() - i;
        self.b[self.n..self.n + len].copy_from_slice(&d[i..]);
        self.n += len;
    }
}

/// Appends `v` with exactly `dec` decimals (≤ 9; rounded half away from zero), never `-0`.
pub fn push_fixed(buf: &mut Vec<u8>, v: f64, dec: u32) {
    let mut r = Row { b: [0; 256], n: 0, overflow: false };
    let dec = dec.min(9) as usize;
    r.fixed(v, dec);
    if r.overflow {
        buf.extend_from_slice(format!("{v:.dec$}").as_bytes());
    } else {
        buf.extend_from_slice(&r.b[..r.n]);
    }
}

/// Writes the output CSV, calling `progress(rows)` every few thousand rows.
pub fn write_csv(p: &Processed, w: &mut dyn Write, progress: &mut dyn FnMut(u64)) -> io::Result<()> {
    // Row order: by time, then node order. Each node's series is sorted: merge them.
    let names: Vec<(&[u8], &[u8])> =
        p.nodes.iter().map(|n| (n.id.as_bytes(), n.parent.as_deref().unwrap_or("").as_bytes())).collect();
    let mut next = vec![0usize; p.nodes.len()];
    let mut buf: Vec<u8> = Vec::with_capacity(1 << 20);
    buf.extend_from_slice(HEADER.as_bytes());
    buf.push(b'\n');
    let mut row = Row { b: [0; 256], n: 0, overflow: false };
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
        let q = n.q[j].quaternion();
        let e = n.euler[j];
        row.n = 0;
        row.overflow = false;
        row.fixed(t, 3);
        row.byte(b',');
        row.bytes(names[i].0);
        row.byte(b',');
        row.bytes(names[i].1);
        for v in [q.w, q.i, q.j, q.k] {
            row.byte(b',');
            row.fixed(v, 7);
        }
        for v in e {
            row.byte(b',');
            row.fixed(v, 4);
        }
        row.byte(b'\n');
        if row.overflow {
            // A row longer than the stack buffer (absurd values): the standard formatter.
            let name = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
            buf.extend_from_slice(
                format!(
                    "{t:.3},{},{},{:.7},{:.7},{:.7},{:.7},{:.4},{:.4},{:.4}\n",
                    name(names[i].0),
                    name(names[i].1),
                    q.w, q.i, q.j, q.k, e[0], e[1], e[2]
                )
                .as_bytes(),
            );
        } else {
            buf.extend_from_slice(&row.b[..row.n]);
        }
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
