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
const DIGITS2: &[u8; 200] = b"0001020304050607080910111213141516171819202122232425262728293031323334353637383940414243444546474849\
5051525354555657585960616263646566676869707172737475767778798081828384858687888990919293949596979899";

const POW: [f64; 10] = [1.0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9];

/// The 8 decimal digits of `n < 10^8` (leading zeros included) as ASCII in a little-endian `u64`: the
/// most significant digit is the lowest byte. Divisions by 10^4, 100 and 10 happen in parallel
/// lanes of one register (multiply-shift by reciprocals exact in these ranges; see the tests).
#[inline]
fn digits8(n: u32) -> u64 {
    debug_assert!(n < 100_000_000);
    let x = n as u64;
    // Two 32-bit lanes: the high four digits in the low lane, the low four in the high lane.
    let x = (x / 10_000) | ((x % 10_000) << 32);
    // Each lane < 10^4: ⌊v·10486 / 2^20⌋ = ⌊v / 100⌋ (exact below 43 699); four 16-bit lanes.
    let hi = ((x * 10_486) >> 20) & 0x0000_007f_0000_007f;
    let x = hi | ((x - hi * 100) << 16);
    // Each lane < 100: ⌊v·103 / 2^10⌋ = ⌊v / 10⌋ (exact below 179); eight byte lanes.
    let hi = ((x * 103) >> 10) & 0x000f_000f_000f_000f;
    let x = hi | ((x - hi * 10) << 8);
    x + 0x3030_3030_3030_3030
}

/// Whether `v` with `DEC` decimals takes the fast path of [`put_fixed`] (finite, `|v|·10^DEC` below
/// 9·10^15, at most 7 decimals).
#[inline]
fn fast_ok<const DEC: usize>(v: f64) -> bool {
    DEC <= 7 && v.abs() * POW[DEC] < 9.0e15
}

#[inline]
fn put8(b: &mut [u8], at: usize, v: u64) {
    b[at..at + 8].copy_from_slice(&v.to_le_bytes());
}

/// Writes `v` with `DEC` decimals at `b[n..]`, rounded half away from zero, never `-0`, and returns
/// the new end. Needs [`fast_ok`] and 32 bytes of room (8-byte stores may write past the end).
///
/// The scaled value `m = round(|v|·10^DEC)` is written as its 8 (or 16) decimal digits at once
/// ([`digits8`]), the leading zeros of the integer part shifted out, and the `.` spliced in with a
/// second overlapping store. The cursor lives in a register: the caller keeps it in a local.
#[inline(always)]
fn put_fixed<const DEC: usize>(b: &mut [u8], mut n: usize, v: f64) -> usize {
    debug_assert!(fast_ok::<DEC>(v));
    let m = (v.abs() * POW[DEC] + 0.5) as u64;
    // The sign without a branch (signs of angles and quaternion components are a coin toss, and a
    // mispredicted branch per number cost more than the digits).
    b[n] = b'-';
    n += (v < 0.0 && m != 0) as usize;
    let int_width = 8 - DEC;
    if m < 100_000_000 {
        let d = digits8(m as u32);
        // Leading '0' digits (the low bytes), keeping at least one integer digit.
        let zeros = ((d ^ 0x3030_3030_3030_3030).trailing_zeros() / 8) as usize;
        let skip = zeros.min(int_width - 1);
        let int_count = int_width - skip;
        put8(b, n, d >> (8 * skip));
        if DEC > 0 {
            b[n + int_count] = b'.';
            put8(b, n + int_count + 1, d >> (8 * int_width));
            n + int_count + 1 + DEC
        } else {
            n + int_count
        }
    } else {
        // m < 9·10^15: the high part has 1–8 digits, the low part all 8.
        let (hi, lo) = ((m / 100_000_000) as u32, (m % 100_000_000) as u32);
        let hc = hi.ilog10() as usize + 1;
        put8(b, n, digits8(hi) >> (8 * (8 - hc)));
        n += hc;
        let d = digits8(lo);
        put8(b, n, d);
        if DEC > 0 {
            b[n + int_width] = b'.';
            put8(b, n + int_width + 1, d >> (8 * int_width));
            n + 9
        } else {
            n + 8
        }
    }
}

/// The general case (more than 7 decimals, huge or non-finite values): digit pairs from a table;
/// the standard formatter beyond 9·10^15. Same rounding as [`put_fixed`].
#[cold]
fn push_fixed_general(out: &mut Vec<u8>, v: f64, dec: usize) {
    let r = v.abs() * POW[dec];
    if !r.is_finite() || r >= 9.0e15 {
        out.extend_from_slice(format!("{v:.dec$}").as_bytes());
        return;
    }
    let m = (r + 0.5) as u64;
    let neg = v < 0.0 && m != 0;
    let p = 10u64.pow(dec as u32);
    let (mut int, mut frac) = (m / p, m % p);
    let mut tmp = [0u8; 40];
    let mut i = tmp.len();
    if dec > 0 {
        let mut k = dec;
        while k >= 2 {
            i -= 2;
            let two = (frac % 100) as usize * 2;
            tmp[i..i + 2].copy_from_slice(&DIGITS2[two..two + 2]);
            frac /= 100;
            k -= 2;
        }
        if k == 1 {
            i -= 1;
            tmp[i] = b'0' + frac as u8;
        }
        i -= 1;
        tmp[i] = b'.';
    }
    loop {
        i -= 1;
        tmp[i] = b'0' + (int % 10) as u8;
        int /= 10;
        if int == 0 {
            break;
        }
    }
    if neg {
        i -= 1;
        tmp[i] = b'-';
    }
    out.extend_from_slice(&tmp[i..]);
}

/// Appends `v` with exactly `dec` decimals (≤ 9; rounded half away from zero), never `-0`.
pub fn push_fixed(out: &mut Vec<u8>, v: f64, dec: u32) {
    fn fast<const DEC: usize>(out: &mut Vec<u8>, v: f64) {
        if fast_ok::<DEC>(v) {
            let mut b = [0u8; 64];
            let n = put_fixed::<DEC>(&mut b, 0, v);
            out.extend_from_slice(&b[..n]);
        } else {
            push_fixed_general(out, v, DEC);
        }
    }
    match dec.min(9) {
        0 => fast::<0>(out, v),
        1 => fast::<1>(out, v),
        2 => fast::<2>(out, v),
        3 => fast::<3>(out, v),
        4 => fast::<4>(out, v),
        5 => fast::<5>(out, v),
        6 => fast::<6>(out, v),
        7 => fast::<7>(out, v),
        d => push_fixed_general(out, v, d as usize),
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

/// Rows ahead of the one being written whose node data is requested from memory early.
const AHEAD: usize = 12;

/// A hint that `*p` will be read soon (the merge walks up to 30 series at once, more streams than
/// the hardware prefetcher follows; without it a third of the write stage waits for memory).
#[inline(always)]
fn prefetch<T>(p: Option<&T>) {
    #[cfg(target_arch = "x86_64")]
    if let Some(p) = p {
        // SAFETY: a prefetch is only a hint: it never faults and has no effect on program state;
        // SSE is part of the x86_64 baseline.
        unsafe { core::arch::x86_64::_mm_prefetch::<{ core::arch::x86_64::_MM_HINT_T0 }>((p as *const T).cast()) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// Output buffer size: flushed when a row ends past `FLUSH_AT`; `ROW_ROOM` more bytes hold the
/// longest row the fast path writes (about 300) with the 8-byte stores' overhang.
const FLUSH_AT: usize = 1 << 20;
const ROW_ROOM: usize = 512;

/// The time column of one instant, formatted once for all its rows (a [`Padded`] text;
/// `usize::MAX` long when it needs the general formatter).
fn time_text(t: f64) -> Padded {
    let mut b = [0u8; 64];
    if !fast_ok::<3>(t) {
        return ([0; 32], usize::MAX);
    }
    let n = put_fixed::<3>(&mut b, 0, t);
    let mut p = [0u8; 32];
    p.copy_from_slice(&b[..32]);
    (p, if n <= 32 { n } else { usize::MAX })
}

/// One row: `t_ms,node,parent,qw,qx,qy,qz,yaw,pitch,roll\n` at `b[n..]`, returning the new end, or
/// `None` (nothing written) if a value or name needs the general path.
#[inline(always)]
fn put_row(b: &mut [u8], n: usize, t: &Padded, names: &(Padded, Padded), q: [f64; 4], e: [f64; 3]) -> Option<usize> {
    let fast =
        t.1 <= 32 && names.0 .1 <= 32 && names.1 .1 <= 32 && q.iter().all(|&v| fast_ok::<7>(v)) && e.iter().all(|&v| fast_ok::<4>(v));
    if !fast || n + ROW_ROOM > b.len() {
        return None;
    }
    b[n..n + 32].copy_from_slice(&t.0);
    let mut n = n + t.1;
    for name in [&names.0, &names.1] {
        b[n] = b',';
        b[n + 1..n + 33].copy_from_slice(&name.0);
        n += 1 + name.1;
    }
    for v in q {
        b[n] = b',';
        n = put_fixed::<7>(b, n + 1, v);
    }
    for v in e {
        b[n] = b',';
        n = put_fixed::<4>(b, n + 1, v);
    }
    b[n] = b'\n';
    Some(n + 1)
}

/// The same row through the general formatter (absurd values, names over 32 bytes).
#[cold]
fn general_row(t: f64, names: (&str, &str), q: [f64; 4], e: [f64; 3]) -> Vec<u8> {
    let mut r = Vec::with_capacity(256);
    push_fixed(&mut r, t, 3);
    for name in [names.0, names.1] {
        r.push(b',');
        r.extend_from_slice(name.as_bytes());
    }
    for v in q {
        r.push(b',');
        push_fixed(&mut r, v, 7);
    }
    for v in e {
        r.push(b',');
        push_fixed(&mut r, v, 4);
    }
    r.push(b'\n');
    r
}

/// The output CSV one instant at a time, for writers that produce rows in order (the
/// bounded-memory `run`): the same bytes as [`write_csv`] for the same rows.
pub(crate) struct RowWriter<'w> {
    w: &'w mut dyn Write,
    buf: Vec<u8>,
    n: usize,
    names: Vec<(String, String)>,
    padded: Vec<(Padded, Padded)>,
    t: f64,
    t_text: Padded,
    pub rows: u64,
}

impl<'w> RowWriter<'w> {
    /// `names`: each node's id and parent id (`""` for the anchor), in body order.
    pub(crate) fn new(w: &'w mut dyn Write, names: Vec<(String, String)>) -> Self {
        let mut buf = vec![0u8; FLUSH_AT + ROW_ROOM];
        buf[..HEADER.len()].copy_from_slice(HEADER.as_bytes());
        buf[HEADER.len()] = b'\n';
        let padded = names.iter().map(|(a, b)| (pad(a), pad(b))).collect();
        RowWriter { w, buf, n: HEADER.len() + 1, names, padded, t: f64::NAN, t_text: ([0; 32], usize::MAX), rows: 0 }
    }

    /// One row of node `i` at `t`.
    #[inline]
    pub(crate) fn row(&mut self, t: f64, i: usize, q: [f64; 4], e: [f64; 3]) -> io::Result<()> {
        if t.to_bits() != self.t.to_bits() {
            self.t = t;
            self.t_text = time_text(t);
        }
        match put_row(&mut self.buf, self.n, &self.t_text, &self.padded[i], q, e) {
            Some(end) => self.n = end,
            None => {
                let (a, b) = &self.names[i];
                let row = general_row(t, (a, b), q, e);
                if self.n + row.len() > self.buf.len() {
                    self.w.write_all(&self.buf[..self.n])?;
                    self.n = 0;
                }
                if row.len() > self.buf.len() {
                    self.w.write_all(&row)?;
                } else {
                    self.buf[self.n..self.n + row.len()].copy_from_slice(&row);
                    self.n += row.len();
                }
            }
        }
        self.rows += 1;
        Ok(())
    }

    /// Writes the buffer out once it is full enough; true if it did.
    pub(crate) fn maybe_flush(&mut self) -> io::Result<bool> {
        if self.n >= FLUSH_AT {
            self.w.write_all(&self.buf[..self.n])?;
            self.n = 0;
            return Ok(true);
        }
        Ok(false)
    }

    pub(crate) fn finish(self) -> io::Result<()> {
        self.w.write_all(&self.buf[..self.n])?;
        self.w.flush()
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
    let stamps: Vec<&[f64]> = groups.iter().map(|g| p.nodes[g[0]].t_ms.as_slice()).collect();
    let mut group_of = vec![0usize; p.nodes.len()];
    for (g, nodes) in groups.iter().enumerate() {
        nodes.iter().for_each(|&i| group_of[i] = g);
    }
    let mut next = vec![0usize; groups.len()];
    let mut buf = vec![0u8; FLUSH_AT + ROW_ROOM];
    buf[..HEADER.len()].copy_from_slice(HEADER.as_bytes());
    buf[HEADER.len()] = b'\n';
    let mut n = HEADER.len() + 1;
    let mut rows = 0u64;
    let mut tied: Vec<usize> = Vec::with_capacity(p.nodes.len());
    loop {
        let mut best: Option<(usize, f64)> = None;
        let mut ties = false;
        for (g, t) in stamps.iter().enumerate() {
            prefetch(t.get(next[g] + 8 * AHEAD));
            if let Some(&t) = t.get(next[g]) {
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
            for (g, ts) in stamps.iter().enumerate() {
                if ts.get(next[g]) == Some(&t) {
                    tied.extend_from_slice(&groups[g]);
                }
            }
            tied.sort_unstable();
        } else {
            tied.extend_from_slice(&groups[g0]);
        }
        let t_text = time_text(t);
        for &i in &tied {
            let j = next[group_of[i]];
            let node = &p.nodes[i];
            prefetch(node.q.get(j + AHEAD));
            prefetch(node.euler.get(j + AHEAD));
            let q = node.q[j].quaternion();
            let (q, e) = ([q.w, q.i, q.j, q.k], node.euler[j]);
            match put_row(&mut buf, n, &t_text, &padded[i], q, e) {
                Some(end) => n = end,
                None => {
                    let row = general_row(t, names[i], q, e);
                    if n + row.len() > buf.len() {
                        w.write_all(&buf[..n])?;
                        n = 0;
                    }
                    if row.len() > buf.len() {
                        w.write_all(&row)?;
                    } else {
                        buf[n..n + row.len()].copy_from_slice(&row);
                        n += row.len();
                    }
                }
            }
            rows += 1;
        }
        for (g, ts) in stamps.iter().enumerate() {
            if ts.get(next[g]) == Some(&t) {
                next[g] += 1;
            }
        }
        if n >= FLUSH_AT {
            w.write_all(&buf[..n])?;
            n = 0;
            progress(rows);
        }
    }
    w.write_all(&buf[..n])?;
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
        assert_eq!(order, ["A0_0@0.000", "B0_0@0.000", "A0_1@0.000", "B0_0@5.000", "A0_0@10.000", "B0_0@10.000", "A0_1@10.000"]);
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
                assert!(!(got.starts_with('-') && got[1..].bytes().all(|b| b == b'0' || b == b'.')), "negative zero {got}");
            }
        }
    }

    #[test]
    fn digits8_is_exact() {
        let check = |n: u32| {
            let got = digits8(n).to_le_bytes();
            assert_eq!(&got, format!("{n:08}").as_bytes(), "{n}");
        };
        (0..200_000).for_each(check);
        (0..100_000_000).step_by(997).for_each(check);
        (99_800_000..100_000_000).for_each(check);
        let mut rng = crate::synth::Rng::new(5);
        (0..200_000).for_each(|_| check((rng.next_u64() % 100_000_000) as u32));
    }

    #[test]
    fn fast_and_general_paths_agree_digit_for_digit() {
        // The same rounding (half away from zero on v·10^dec) either way; only the digit emission differs.
        let mut rng = crate::synth::Rng::new(12);
        fn one<const DEC: usize>(v: f64) {
            let mut fast = Vec::new();
            push_fixed(&mut fast, v, DEC as u32);
            let mut general = Vec::new();
            push_fixed_general(&mut general, v, DEC);
            assert_eq!(String::from_utf8_lossy(&fast), String::from_utf8_lossy(&general), "{v} with {DEC}");
        }
        let both = |v: f64| {
            one::<0>(v);
            one::<3>(v);
            one::<4>(v);
            one::<7>(v);
        };
        for _ in 0..100_000 {
            let v = (rng.uniform() - 0.5) * 10f64.powi((rng.next_u64() % 10) as i32);
            both(v);
        }
        for v in [
            0.0,
            -0.0,
            1.0,
            -1.0,
            0.99999995,
            -0.99999995,
            9.99999995,
            -9.9999999,
            10.0,
            9999.9999,
            9999.99995,
            -9999.99995,
            99999.999,
            99999.9995,
            100000.0,
            99_999_999.4,
            99_999_999.999_6,
            1e8,
            -1e8,
            123.00005,
            5e-8,
            -5e-8,
            8.99e8,
            8.99e11,
            8.99e14,
            3_599_999.999_5,
            3_600_000.0,
        ] {
            both(v);
        }
    }

    #[test]
    fn absurd_rows_take_the_general_path_with_the_same_layout() {
        use crate::pipeline::{NodeTrack, Processed};
        let long = "N".repeat(40);
        let p = Processed {
            nodes: vec![NodeTrack {
                id: long.clone(),
                parent: None,
                t_ms: vec![0.0, 1.5, 2.0],
                q: vec![mocap_body::Rot::identity(); 3],
                euler: vec![[1e300, f64::NAN, -2.5], [1e17, 0.0, 0.0], [1.0, 2.0, 3.0]],
                raw: None,
            }],
            ignored_sous: vec![],
            calibration: None,
        };
        let mut out = Vec::new();
        write_csv(&p, &mut out, &mut |_| {}).unwrap();
        let text = String::from_utf8(out).unwrap();
        let rows: Vec<&str> = text.lines().skip(1).collect();
        assert_eq!(rows.len(), 3);
        let q = "1.0000000,0.0000000,0.0000000,0.0000000";
        assert_eq!(rows[0], format!("0.000,{long},,{q},{:.4},NaN,-2.5000", 1e300));
        assert_eq!(rows[1], format!("1.500,{long},,{q},{:.4},0.0000,0.0000", 1e17));
        assert_eq!(rows[2], format!("2.000,{long},,{q},1.0000,2.0000,3.0000"));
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
