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

/// Output bytes: a fixed buffer with a cursor, flushed by the caller when [`Out::full`]. Every
/// number is written with at most two stores; the 64-byte tail reserve makes the 8-byte stores
/// always fit.
struct Out {
    b: Vec<u8>,
    n: usize,
}

/// Flush threshold and the reserve beyond it (one row is far shorter than the reserve).
const OUT_FLUSH: usize = 1 << 20;
const OUT_RESERVE: usize = 4096;

impl Out {
    fn new() -> Out {
        Out { b: vec![0; OUT_FLUSH + OUT_RESERVE], n: 0 }
    }
    #[inline]
    fn full(&self) -> bool {
        self.n >= OUT_FLUSH
    }
    #[inline]
    fn bytes(&mut self, s: &[u8]) {
        if self.n + s.len() > self.b.len() {
            self.b.resize(self.n + s.len() + OUT_RESERVE, 0);
        }
        self.b[self.n..self.n + s.len()].copy_from_slice(s);
        self.n += s.len();
    }
    #[inline]
    fn byte(&mut self, c: u8) {
        self.bytes(&[c]);
    }
    #[inline]
    fn put8(&mut self, at: usize, v: u64) {
        self.b[at..at + 8].copy_from_slice(&v.to_le_bytes());
    }
    /// `v` with `DEC` decimals, rounded half away from zero, never `-0`.
    ///
    /// The scaled value `m = round(|v|·10^DEC)` is written as its 8 (or 16) decimal digits at once
    /// ([`digits8`]), the leading zeros of the integer part shifted out, and the `.` spliced in with
    /// a second overlapping store.
    #[inline]
    fn fixed<const DEC: usize>(&mut self, v: f64) {
        let r = v.abs() * POW[DEC];
        if DEC > 7 || !r.is_finite() || r >= 9.0e15 || self.n + 40 > self.b.len() {
            return self.fixed_slow::<DEC>(v);
        }
        let m = (r + 0.5) as u64;
        if v < 0.0 && m != 0 {
            self.b[self.n] = b'-';
            self.n += 1;
        }
        let int_width = 8 - DEC;
        if m < 100_000_000 {
            let d = digits8(m as u32);
            // Leading '0' digits (the low bytes), keeping at least one integer digit.
            let zeros = ((d ^ 0x3030_3030_3030_3030).trailing_zeros() / 8) as usize;
            let skip = zeros.min(int_width - 1);
            let int_count = int_width - skip;
            self.put8(self.n, d >> (8 * skip));
            if DEC > 0 {
                self.b[self.n + int_count] = b'.';
                self.put8(self.n + int_count + 1, d >> (8 * int_width));
                self.n += int_count + 1 + DEC;
            } else {
                self.n += int_count;
            }
        } else {
            // m < 9·10^15: the high part has 1–8 digits, the low part all 8.
            let (hi, lo) = ((m / 100_000_000) as u32, (m % 100_000_000) as u32);
            let hc = hi.ilog10() as usize + 1;
            self.put8(self.n, digits8(hi) >> (8 * (8 - hc)));
            self.n += hc;
            let d = digits8(lo);
            self.put8(self.n, d);
            if DEC > 0 {
                self.b[self.n + int_width] = b'.';
                self.put8(self.n + int_width + 1, d >> (8 * int_width));
                self.n += 9;
            } else {
                self.n += 8;
            }
        }
    }

    /// The general case (integer parts ≥ 10^8, more than 7 decimals, non-finite values): digit
    /// pairs from a table; the standard formatter beyond 9·10^15.
    fn fixed_slow<const DEC: usize>(&mut self, v: f64) {
        let dec = DEC;
        let r = v.abs() * POW[dec];
        if !r.is_finite() || r >= 9.0e15 {
            return self.bytes(format!("{v:.dec$}").as_bytes());
        }
        let m = (r + 0.5) as u64;
        let neg = v < 0.0 && m != 0;
        let p = const { 10u64.pow(DEC as u32) };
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
        self.bytes(&tmp[i..]);
    }

    /// A short name padded to 32 bytes: one fixed-size copy, then the cursor moves by its length.
    #[inline]
    fn name(&mut self, padded: &Padded, full: &str) {
        if padded.1 > 32 || self.n + 32 > self.b.len() {
            return self.bytes(full.as_bytes());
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
    let mut o = Out { b: vec![0; 64], n: 0 };
    match dec.min(9) {
        0 => o.fixed::<0>(v),
        1 => o.fixed::<1>(v),
        2 => o.fixed::<2>(v),
        3 => o.fixed::<3>(v),
        4 => o.fixed::<4>(v),
        5 => o.fixed::<5>(v),
        6 => o.fixed::<6>(v),
        7 => o.fixed::<7>(v),
        8 => o.fixed::<8>(v),
        _ => o.fixed::<9>(v),
    }
    buf.extend_from_slice(&o.b[..o.n]);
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
    let mut out = Out::new();
    out.bytes(HEADER.as_bytes());
    out.byte(b'\n');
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
        for &i in &tied {
            let j = next[group_of[i]];
            let n = &p.nodes[i];
            prefetch(n.q.get(j + AHEAD));
            prefetch(n.euler.get(j + AHEAD));
            let q = n.q[j].quaternion();
            let e = n.euler[j];
            out.fixed::<3>(t);
            out.byte(b',');
            out.name(&padded[i].0, names[i].0);
            out.byte(b',');
            out.name(&padded[i].1, names[i].1);
            for v in [q.w, q.i, q.j, q.k] {
                out.byte(b',');
                out.fixed::<7>(v);
            }
            for v in e {
                out.byte(b',');
                out.fixed::<4>(v);
            }
            out.byte(b'\n');
            rows += 1;
        }
        for (g, ts) in stamps.iter().enumerate() {
            if ts.get(next[g]) == Some(&t) {
                next[g] += 1;
            }
        }
        if out.full() {
            w.write_all(&out.b[..out.n])?;
            out.n = 0;
            progress(rows);
        }
    }
    w.write_all(&out.b[..out.n])?;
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
        let both = |v: f64| {
            let mut a = Out { b: vec![0; 64], n: 0 };
            let mut b = Out { b: vec![0; 64], n: 0 };
            a.fixed::<3>(v);
            b.fixed_slow::<3>(v);
            a.fixed::<4>(v);
            b.fixed_slow::<4>(v);
            a.fixed::<7>(v);
            b.fixed_slow::<7>(v);
            a.fixed::<0>(v);
            b.fixed_slow::<0>(v);
            assert_eq!(String::from_utf8_lossy(&a.b[..a.n]), String::from_utf8_lossy(&b.b[..b.n]), "{v}");
        };
        for _ in 0..100_000 {
            let v = (rng.uniform() - 0.5) * 10f64.powi((rng.next_u64() % 10) as i32);
            both(v);
        }
        for v in [
            0.0, -0.0, 1.0, -1.0, 0.99999995, -0.99999995, 9.99999995, -9.9999999, 10.0, 9999.9999, 9999.99995,
            -9999.99995, 99999.999, 99999.9995, 100000.0, 99_999_999.4, 99_999_999.999_6, 1e8, -1e8, 123.00005, 5e-8,
            -5e-8, 8.99e8, 8.99e11, 8.99e14, 3_599_999.999_5, 3_600_000.0,
        ] {
            both(v);
        }
    }

    #[test]
    fn long_names_are_written_whole() {
        let mut o = Out::new();
        let long = "N".repeat(40);
        o.name(&pad(&long), &long);
        o.name(&pad("N0_0"), "N0_0");
        assert_eq!(String::from_utf8_lossy(&o.b[..o.n]), format!("{long}N0_0"));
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
