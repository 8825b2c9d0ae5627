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

/// "00" "01" … "99".
const DIGITS2: &[u8; 200] =
    b"0001020304050607080910111213141516171819202122232425262728293031323334353637383940414243444546474849\
5051525354555657585960616263646566676869707172737475767778798081828384858687888990919293949596979899";

const POW: [f64; 10] = [1.0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9];

/// A row being formatted in a fixed stack buffer: no allocation, no memcpy call per field.
struct Row {
    b: [u8; 320],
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
    fn fixed<const DEC: usize>(&mut self, v: f64) {
        let dec = DEC;
        let r = v.abs() * POW[dec];
        if !r.is_finite() || r >= 9.0e15 || self.n + 40 > self.b.len() {
            self.bytes(format!("{v:.dec$}").as_bytes());
            return;
        }
        let m = (r + 0.5) as u64;
        let neg = v < 0.0 && m != 0;
        let p = const { 10u64.pow(DEC as u32) };
        let (mut int, mut frac) = (m / p, m % p);
        let int_digits = int.checked_ilog10().unwrap_or(0) as usize + 1;
        let len = neg as usize + int_digits + if dec > 0 { dec + 1 } else { 0 };
        // Digits straight into place, from the right (the guard above leaves room).
        let mut i = self.n + len;
        if dec > 0 {
            let mut k = dec;
            while k >= 2 {
                i -= 2;
                let two = (frac % 100) as usize * 2;
                self.b[i..i + 2].copy_from_slice(&DIGITS2[two..two + 2]);
                frac /= 100;
                k -= 2;
            }
            if k == 1 {
                i -= 1;
                self.b[i] = b'0' + frac as u8;
            }
            i -= 1;
            self.b[i] = b'.';
        }
        while int >= 100 {
            i -= 2;
            let two = (int % 100) as usize * 2;
            self.b[i..i + 2].copy_from_slice(&DIGITS2[two..two + 2]);
            int /= 100;
        }
        if int >= 10 {
            i -= 2;
            let two = int as usize * 2;
            self.b[i..i + 2].copy_from_slice(&DIGITS2[two..two + 2]);
        } else {
            i -= 1;
            self.b[i] = b'0' + int as u8;
        }
        if neg {
            i -= 1;
            self.b[i] = b'-';
        }
        debug_assert_eq!(i, self.n);
        self.n += len;
    }

    /// A short name padded to 32 bytes: one fixed-size copy, then the cursor moves by its length.
    #[inline]
    fn name(&mut self, padded: &Padded) {
        if padded.1 > 32 || self.n + 32 > self.b.len() {
            self.overflow = true;
            return;
        }
        self.b[self.n..self.n + 32].copy_from_slice(&padded.0);
        self.n += padded.1;
    }
}

/// A name in 32 bytes and its length (`usize::MAX` if it does not fit).
type Padded = ([u8; 32], usize);

fn pad(s: &str) -> Padded {
    let mut b = [0u8; 32];
    let n = s.len().min(32);
    b[..n].copy_from_slice(&s.as_bytes()[..n]);
    (b, if s.len() > 32 { usize::MAX } else { s.len() })
}

/// Appends `v` with exactly `dec` decimals (≤ 9; rounded half away from zero), never `-0`.
pub fn push_fixed(buf: &mut Vec<u8>, v: f64, dec: u32) {
    let mut r = Row { b: [0; 320], n: 0, overflow: false };
    let dec = dec.min(9) as usize;
    match dec {
        0 => r.fixed::<0>(v),
        1 => r.fixed::<1>(v),
        2 => r.fixed::<2>(v),
        3 => r.fixed::<3>(v),
        4 => r.fixed::<4>(v),
        5 => r.fixed::<5>(v),
        6 => r.fixed::<6>(v),
        7 => r.fixed::<7>(v),
        8 => r.fixed::<8>(v),
        _ => r.fixed::<9>(v),
    }
    if r.overflow {
        buf.extend_from_slice(format!("{v:.dec$}").as_bytes());
    } else {
        buf.extend_from_slice(&r.b[..r.n]);
    }
}

/// Writes the output CSV, calling `progress(rows)` every few thousand rows.
pub fn write_csv(p: &Processed, w: &mut dyn Write, progress: &mut dyn FnMut(u64)) -> io::Result<()> {
    // Row order: by time, then node order. Each node's series is sorted: merge them.
    let names: Vec<(&str, &str)> = p.nodes.iter().map(|n| (n.id.as_str(), n.parent.as_deref().unwrap_or(""))).collect();
    let padded: Vec<(Padded, Padded)> = names.iter().map(|(a, b)| (pad(a), pad(b))).collect();
    // Nodes with identical time stamps (the two of one SOU; every node after resampling) form a group
    // that advances together: the merge compares groups, not nodes.
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for (i, n) in p.nodes.iter().enumerate() {
        match groups.iter_mut().find(|g| p.nodes[g[0]].t_ms == n.t_ms) {
            Some(g) => g.push(i),
            None => groups.push(vec![i]),
        }
    }
    let mut group_of = vec![0usize; p.nodes.len()];
    for (g, nodes) in groups.iter().enumerate() {
        nodes.iter().for_each(|&i| group_of[i] = g);
    }
    let mut next = vec![0usize; groups.len()];
    let mut buf: Vec<u8> = Vec::with_capacity(1 << 20);
    buf.extend_from_slice(HEADER.as_bytes());
    buf.push(b'\n');
    let mut row = Row { b: [0; 320], n: 0, overflow: false };
    let mut rows = 0u64;
    let mut tied: Vec<usize> = Vec::with_capacity(p.nodes.len());
    loop {
        let mut best: Option<(usize, f64)> = None;
        let mut ties = false;
        for (g, nodes) in groups.iter().enumerate() {
            if let Some(&t) = p.nodes[nodes[0]].t_ms.get(next[g]) {
                match best {
                    Some((_, bt)) if t > bt => {}
                    Some((_, bt)) if t == bt => ties = true,
                    _ => {
                        best = Some((g, t));
                        ties = false;
                    }
                }
            }
        }
        let Some((g0, t)) = best else { break };
        // The rows of this instant, in body order.
        tied.clear();
        if ties {
            for (g, nodes) in groups.iter().enumerate() {
                if p.nodes[nodes[0]].t_ms.get(next[g]) == Some(&t) {
                    tied.extend_from_slice(nodes);
                }
            }
            tied.sort_unstable();
        } else {
            tied.extend_from_slice(&groups[g0]);
        }
        for &i in &tied {
            let j = next[group_of[i]];
            let n = &p.nodes[i];
            let q = n.q[j].quaternion();
            let e = n.euler[j];
            row.n = 0;
            row.overflow = false;
            row.fixed::<3>(t);
            row.byte(b',');
            row.name(&padded[i].0);
            row.byte(b',');
            row.name(&padded[i].1);
            for v in [q.w, q.i, q.j, q.k] {
                row.byte(b',');
                row.fixed::<7>(v);
            }
            for v in e {
                row.byte(b',');
                row.fixed::<4>(v);
            }
            row.byte(b'\n');
            if row.overflow {
                // A row longer than the stack buffer (absurd values): the standard formatter.
                buf.extend_from_slice(
                    format!(
                        "{t:.3},{},{},{:.7},{:.7},{:.7},{:.7},{:.4},{:.4},{:.4}\n",
                        names[i].0, names[i].1, q.w, q.i, q.j, q.k, e[0], e[1], e[2]
                    )
                    .as_bytes(),
                );
            } else {
                buf.extend_from_slice(&row.b[..row.n]);
            }
            rows += 1;
        }
        for (g, nodes) in groups.iter().enumerate() {
            if p.nodes[nodes[0]].t_ms.get(next[g]) == Some(&t) {
                next[g] += 1;
            }
        }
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
    fn rows_are_sorted_by_time_then_body_order() {
        use crate::pipeline::{NodeTrack, Processed};
        let node = |id: &str, parent: Option<&str>, t: &[f64]| NodeTrack {
            id: id.into(),
            parent: parent.map(Into::into),
            t_ms: t.to_vec(),
            q: vec![mocap_body::Rot::identity(); t.len()],
            euler: vec![[0.0; 3]; t.len()],
            raw: None,
        };
        let p = Processed {
            nodes: vec![
                node("A0_0", None, &[0.0, 10.0]),
                node("B0_0", Some("A0_0"), &[0.0, 5.0, 10.0]),
                node("A0_1", Some("A0_0"), &[0.0, 10.0]),
            ],
            ignored_sous: vec![],
            calibration: None,
        };
        let mut out = Vec::new();
        write_csv(&p, &mut out, &mut |_| {}).unwrap();
        let order: Vec<String> = String::from_utf8(out)
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| {
                let f: Vec<&str> = l.split(',').collect();
                format!("{}@{}", f[1], f[0])
            })
            .collect();
        assert_eq!(
            order,
            ["A0_0@0.000", "B0_0@0.000", "A0_1@0.000", "B0_0@5.000", "A0_0@10.000", "B0_0@10.000", "A0_1@10.000"]
        );
    }

    #[test]
    fn fixed_matches_the_standard_formatter() {
        let mut rng = crate::synth::Rng::new(11);
        for _ in 0..20_000 {
            let v = (rng.uniform() - 0.5) * 10f64.powi((rng.next_u64() % 7) as i32);
            for d in [3u32, 4, 7] {
                let want = format!("{v:.*}", d as usize);
                let got = f(v, d);
                // Ties may round differently (half away from zero vs the exact decimal value): allow one
                // unit in the last place, never a different format.
                let (a, b): (f64, f64) = (want.parse().unwrap(), got.parse().unwrap());
                assert!((a - b).abs() <= 1.5 * 10f64.powi(-(d as i32)), "{v} {d}: {want} vs {got}");
                assert_eq!(got.split('.').nth(1).map(str::len), Some(d as usize), "{got}");
                assert!(
                    !(got.starts_with('-') && got[1..].bytes().all(|b| b == b'0' || b == b'.')),
                    "negative zero {got}"
                );
            }
        }
    }

    #[test]
    fn fixed_formatting() {
        assert_eq!(f(0.0, 3), "0.000");
        assert_eq!(f(-0.00001, 3), "0.000");
        assert_eq!(f(-1.5, 4), "-1.5000");
        assert_eq!(f(123.45678, 4), "123.4568");
        assert_eq!(f(std::f64::consts::FRAC_1_SQRT_2, 7), "0.7071068");
        assert_eq!(f(-0.0000001, 7), "-0.0000001");
        assert_eq!(f(1234567.0, 0), "1234567");
        assert_eq!(f(1e300, 2), format!("{:.2}", 1e300));
    }
}
