//! Parsing (and, for simulators and tests, formatting) of the text lines an SOU prints.
//!
//! Two line formats arrive on the same port type, told apart by their first byte, so the bridge needs
//! no configuration:
//!
//! * **v1** — the thesis's Table 2 line: `N1,yaw1,pitch1,roll1,yaw2,pitch2,roll2`, degrees, with the
//!   conventions of [`crate::Orientation::SouEuler`]. `yaw ∈ [0, 360]`, `pitch ∈ [−90, 90]`,
//!   `roll ∈ [−180, 180]`, ends included.
//! * **v2** — our firmware's line:
//!   `$2,<SOU>,<seq>,<t_us>,<flags>,<qw0>,<qx0>,<qy0>,<qz0>,<qw1>,<qx1>,<qy1>,<qz1>*<CRC>`
//!   where `seq` and `t_us` are the device's u32 line counter and `micros()`, `flags` two hex digits
//!   (see [`flags`]), the quaternions w-first sensor → NWU (a missing sensor leaves its four fields
//!   empty and its present bit clear), and `CRC` four hex digits of CRC-16/CCITT-FALSE over every byte
//!   between `$` and `*`.
//! * Lines starting with `#` are device diagnostics.
//!
//! Both end in LF or CR LF. Numbers are strict: `-?[0-9]+(\.[0-9]+)?` — no `+`, exponent, `nan`, `inf`,
//! bare `-` or `1.2.3` (the thesis's regex lets some of those through).

use crate::sample::{DeviceStamp, Orientation, MAX_SOU_ID};

/// Status bits of a v2 line's `flags` field.
pub mod flags {
    /// Sensor 0 (0x68) answered and its orientation is in the line.
    pub const NODE0_PRESENT: u8 = 0x01;
    /// Sensor 1 (0x69) answered and its orientation is in the line.
    pub const NODE1_PRESENT: u8 = 0x02;
    /// Sensor 0's magnetometer was used (MARG update); clear: IMU-only update.
    pub const NODE0_MAG: u8 = 0x04;
    /// Sensor 1's magnetometer was used.
    pub const NODE1_MAG: u8 = 0x08;
}

/// Why a line was not accepted. Counted per port by the bridge.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum RejectReason {
    /// No newline within [`crate::codec::MAX_LINE`] bytes; discarded up to the next newline.
    TooLong,
    /// A byte outside printable ASCII (binary noise, wrong baud rate).
    NotText,
    /// A blank line.
    Empty,
    /// Wrong number of comma-separated fields.
    FieldCount,
    /// A field that is not a strict decimal number (or integer where one is required).
    BadNumber,
    /// An angle outside its range.
    OutOfRange,
    /// A v2 quaternion whose norm is not 1 (±1 %), or not finite.
    BadQuaternion,
    /// The SOU id is empty, too long or not letters and digits.
    BadSouId,
    /// The SOU id differs from the one this port has been sending.
    SouIdChanged,
    /// A v2 line whose CRC does not match (torn or corrupted).
    BadChecksum,
    /// A `$` line of a version we do not know, or a v2 line without its `*CRC` tail.
    BadFrame,
    /// Bytes at the end of the stream with no newline (the unit was unplugged mid-line).
    Incomplete,
    /// A valid line for an SOU that another port is already delivering (two units with one id).
    DuplicateSou,
}

impl RejectReason {
    pub const ALL: [RejectReason; 13] = [
        RejectReason::TooLong,
        RejectReason::NotText,
        RejectReason::Empty,
        RejectReason::FieldCount,
        RejectReason::BadNumber,
        RejectReason::OutOfRange,
        RejectReason::BadQuaternion,
        RejectReason::BadSouId,
        RejectReason::SouIdChanged,
        RejectReason::BadChecksum,
        RejectReason::BadFrame,
        RejectReason::Incomplete,
        RejectReason::DuplicateSou,
    ];

    /// The snake_case name used in logs and in the bridge's status JSON.
    pub fn name(self) -> &'static str {
        match self {
            RejectReason::TooLong => "too_long",
            RejectReason::NotText => "not_text",
            RejectReason::Empty => "empty",
            RejectReason::FieldCount => "field_count",
            RejectReason::BadNumber => "bad_number",
            RejectReason::OutOfRange => "out_of_range",
            RejectReason::BadQuaternion => "bad_quaternion",
            RejectReason::BadSouId => "bad_sou_id",
            RejectReason::SouIdChanged => "sou_id_changed",
            RejectReason::BadChecksum => "bad_checksum",
            RejectReason::BadFrame => "bad_frame",
            RejectReason::Incomplete => "incomplete",
            RejectReason::DuplicateSou => "duplicate_sou",
        }
    }

    pub fn index(self) -> usize {
        RejectReason::ALL.iter().position(|r| *r == self).unwrap_or(0)
    }
}

impl std::fmt::Display for RejectReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Which line format a sample came in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineFormat {
    V1,
    V2,
}

/// A line that parsed: everything but the bridge's time stamp and sequence number.
#[derive(Debug, Clone, PartialEq)]
pub struct ParsedLine {
    pub format: LineFormat,
    pub sou: String,
    /// The device's stamp; for v2 `t_us` is the raw 32-bit `micros()` (the bridge unwraps it).
    pub device: Option<DeviceStamp>,
    pub nodes: [Option<Orientation>; 2],
    /// The line as received, without its line ending.
    pub text: String,
}

/// Parses one line (without its line ending). `Ok(None)` for a diagnostic (`#…`) line.
pub fn parse_line(line: &[u8]) -> Result<Option<ParsedLine>, RejectReason> {
    if line.is_empty() {
        return Err(RejectReason::Empty);
    }
    if !line.iter().all(|&b| (0x20..=0x7e).contains(&b)) {
        return Err(RejectReason::NotText);
    }
    // Printable ASCII is valid UTF-8.
    let text = std::str::from_utf8(line).map_err(|_| RejectReason::NotText)?;
    match line[0] {
        b'#' => Ok(None),
        b'$' => parse_v2(text).map(Some),
        _ => parse_v1(text).map(Some),
    }
}

fn check_sou_id(id: &str) -> Result<(), RejectReason> {
    if id.is_empty() || id.len() > MAX_SOU_ID || !id.bytes().all(|b| b.is_ascii_alphanumeric()) {
        return Err(RejectReason::BadSouId);
    }
    Ok(())
}

/// Strict decimal: `-?[0-9]+(\.[0-9]+)?`, at most 16 characters.
///
/// One pass over the bytes builds the digits as an integer m with k decimals; the value is then
/// `m / 10^k`, one IEEE division of two exactly representable numbers, which is the correctly
/// rounded value of the decimal — the same f64 as `str::parse` (checked by a test), ~5× faster.
pub fn parse_decimal(s: &str) -> Result<f64, RejectReason> {
    const POW10: [f64; 16] = [1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15];
    let b = s.as_bytes();
    if b.is_empty() || b.len() > 16 {
        return Err(RejectReason::BadNumber);
    }
    let (neg, digits) = if b[0] == b'-' { (true, &b[1..]) } else { (false, b) };
    let mut m: u64 = 0;
    let mut int_digits = 0usize;
    let mut frac_digits = 0usize;
    let mut dot = false;
    for &c in digits {
        match c {
            b'0'..=b'9' => {
                m = m * 10 + (c - b'0') as u64;
                if dot {
                    frac_digits += 1;
                } else {
                    int_digits += 1;
                }
            }
            b'.' if !dot => dot = true,
            _ => return Err(RejectReason::BadNumber),
        }
    }
    if int_digits == 0 || (dot && frac_digits == 0) {
        return Err(RejectReason::BadNumber);
    }
    // ≤ 15 digits: m < 10^15 < 2^53, exact; so is 10^k.
    let v = m as f64 / POW10[frac_digits];
    Ok(if neg { -v } else { v })
}

fn parse_uint(s: &str, max: u64) -> Result<u64, RejectReason> {
    if s.is_empty() || s.len() > 20 || !s.bytes().all(|c| c.is_ascii_digit()) {
        return Err(RejectReason::BadNumber);
    }
    let v: u64 = s.parse().map_err(|_| RejectReason::BadNumber)?;
    if v > max {
        return Err(RejectReason::BadNumber);
    }
    Ok(v)
}

fn in_range(v: f64, lo: f64, hi: f64) -> Result<f64, RejectReason> {
    if (lo..=hi).contains(&v) {
        Ok(v)
    } else {
        Err(RejectReason::OutOfRange)
    }
}

fn parse_v1(text: &str) -> Result<ParsedLine, RejectReason> {
    let fields: Vec<&str> = text.split(',').collect();
    if fields.len() != 7 {
        return Err(RejectReason::FieldCount);
    }
    check_sou_id(fields[0])?;
    let mut v = [0.0f64; 6];
    for (slot, f) in v.iter_mut().zip(&fields[1..]) {
        *slot = parse_decimal(f)?;
    }
    let euler = |y: f64, p: f64, r: f64| -> Result<Orientation, RejectReason> {
        Ok(Orientation::SouEuler { yaw: in_range(y, 0.0, 360.0)?, pitch: in_range(p, -90.0, 90.0)?, roll: in_range(r, -180.0, 180.0)? })
    };
    let nodes = [Some(euler(v[0], v[1], v[2])?), Some(euler(v[3], v[4], v[5])?)];
    Ok(ParsedLine { format: LineFormat::V1, sou: fields[0].to_string(), device: None, nodes, text: text.to_string() })
}

fn parse_v2(text: &str) -> Result<ParsedLine, RejectReason> {
    let body = text.strip_prefix('$').ok_or(RejectReason::BadFrame)?;
    if !body.starts_with("2,") {
        return Err(RejectReason::BadFrame);
    }
    let (payload, crc) = body.rsplit_once('*').ok_or(RejectReason::BadFrame)?;
    if crc.len() != 4 || !crc.bytes().all(|c| c.is_ascii_hexdigit()) {
        return Err(RejectReason::BadFrame);
    }
    let want = u16::from_str_radix(crc, 16).map_err(|_| RejectReason::BadFrame)?;
    if crc16_ccitt_false(payload.as_bytes()) != want {
        return Err(RejectReason::BadChecksum);
    }
    let fields: Vec<&str> = payload.split(',').collect();
    if fields.len() != 13 {
        return Err(RejectReason::FieldCount);
    }
    check_sou_id(fields[1])?;
    let seq = parse_uint(fields[2], u32::MAX as u64)? as u32;
    let t_us = parse_uint(fields[3], u32::MAX as u64)?;
    if fields[4].len() != 2 {
        return Err(RejectReason::BadNumber);
    }
    let fl = u8::from_str_radix(fields[4], 16).map_err(|_| RejectReason::BadNumber)?;
    let mut nodes = [None, None];
    for (k, node) in nodes.iter_mut().enumerate() {
        let q = &fields[5 + 4 * k..9 + 4 * k];
        let present = fl & (1 << k) != 0;
        if !present {
            if q.iter().any(|f| !f.is_empty()) {
                return Err(RejectReason::FieldCount);
            }
            continue;
        }
        let mut c = [0.0f64; 4];
        for (slot, f) in c.iter_mut().zip(q) {
            *slot = parse_decimal(f)?;
        }
        let norm = c.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !norm.is_finite() || (norm - 1.0).abs() > 0.01 {
            return Err(RejectReason::BadQuaternion);
        }
        *node = Some(Orientation::Quat { w: c[0], x: c[1], y: c[2], z: c[3] });
    }
    Ok(ParsedLine {
        format: LineFormat::V2,
        sou: fields[1].to_string(),
        device: Some(DeviceStamp { seq, t_us, flags: fl }),
        nodes,
        text: text.to_string(),
    })
}

/// CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor); check("123456789") = 0x29B1.
pub fn crc16_ccitt_false(data: &[u8]) -> u16 {
    let mut crc: u16 = 0xffff;
    for &b in data {
        crc ^= (b as u16) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 { (crc << 1) ^ 0x1021 } else { crc << 1 };
        }
    }
    crc
}

/// Formats a v1 line (no line ending) the way the Arduino sketch prints it: two decimals.
pub fn format_v1(sou: &str, n0: [f64; 3], n1: [f64; 3]) -> String {
    format!("{sou},{:.2},{:.2},{:.2},{:.2},{:.2},{:.2}", n0[0], n0[1], n0[2], n1[0], n1[1], n1[2])
}

/// Formats a v2 line (no line ending); quaternions with five decimals, `None` for a missing sensor.
pub fn format_v2(sou: &str, seq: u32, t_us: u32, mag_flags: u8, q: [Option<[f64; 4]>; 2]) -> String {
    let mut fl = mag_flags & (flags::NODE0_MAG | flags::NODE1_MAG);
    let mut body = String::with_capacity(128);
    for (k, n) in q.iter().enumerate() {
        match n {
            Some(c) => {
                fl |= 1 << k;
                for v in c {
                    // Avoid "-0.00000", which is legal but wastes a byte.
                    let v = if v.abs() < 5e-6 { 0.0 } else { *v };
                    body.push_str(&format!(",{v:.5}"));
                }
            }
            None => body.push_str(",,,,"),
        }
    }
    let payload = format!("2,{sou},{seq},{t_us},{fl:02X}{body}");
    format!("${payload}*{:04X}", crc16_ccitt_false(payload.as_bytes()))
}

#[cfg(test)]
#[allow(clippy::approx_constant, reason = "0.70711 is a five-decimal wire value, not an approximation of 1/√2")]
mod tests {
    use super::*;

    fn reject(s: &str) -> RejectReason {
        parse_line(s.as_bytes()).unwrap_err()
    }

    #[test]
    fn crc_check_value() {
        assert_eq!(crc16_ccitt_false(b"123456789"), 0x29b1);
    }

    #[test]
    fn v1_accepts_the_thesis_line() {
        let p = parse_line(b"N1,359.99,-12.50,170.25,0.00,90.00,-180.00").unwrap().unwrap();
        assert_eq!(p.format, LineFormat::V1);
        assert_eq!(p.sou, "N1");
        assert_eq!(p.nodes[0], Some(Orientation::SouEuler { yaw: 359.99, pitch: -12.5, roll: 170.25 }));
        assert_eq!(p.nodes[1], Some(Orientation::SouEuler { yaw: 0.0, pitch: 90.0, roll: -180.0 }));
    }

    #[test]
    fn v1_range_ends_are_included() {
        assert!(parse_line(b"N0,360.00,-90.00,180.00,0,90,-180").unwrap().is_some());
    }

    #[test]
    fn each_rejection_reason() {
        assert_eq!(reject(""), RejectReason::Empty);
        assert_eq!(reject("N1,1,2,3\x01,4,5,6"), RejectReason::NotText);
        assert_eq!(reject("N1,1,2,3,4,5"), RejectReason::FieldCount);
        assert_eq!(reject("N1,1,2,3,4,5,6,7"), RejectReason::FieldCount);
        for bad in ["-", "1.2.3", "nan", "inf", "-inf", "+1", "1e3", ".5", "5.", "", " 1", "0x1"] {
            assert_eq!(reject(&format!("N1,{bad},2,3,4,5,6")), RejectReason::BadNumber, "{bad:?}");
        }
        assert_eq!(reject("N1,360.01,0,0,0,0,0"), RejectReason::OutOfRange);
        assert_eq!(reject("N1,-0.01,0,0,0,0,0"), RejectReason::OutOfRange);
        assert_eq!(reject("N1,0,90.5,0,0,0,0"), RejectReason::OutOfRange);
        assert_eq!(reject("N1,0,0,0,0,0,-180.5"), RejectReason::OutOfRange);
        assert_eq!(reject(",0,0,0,0,0,0"), RejectReason::BadSouId);
        assert_eq!(reject("N-1,0,0,0,0,0,0"), RejectReason::BadSouId);
        assert_eq!(reject("N12345678901234567,0,0,0,0,0,0"), RejectReason::BadSouId);
        assert_eq!(reject("$3,N1*0000"), RejectReason::BadFrame);
        assert_eq!(reject("$2,N1,1,2,03,1,0,0,0,1,0,0,0"), RejectReason::BadFrame);
    }

    #[test]
    fn fast_decimal_equals_std_parse() {
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        for i in 0..200_000u64 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let int = x % 100_000;
            let decimals = (i % 9) as usize;
            let frac = (x >> 20) % 10u64.pow(decimals as u32);
            let sign = if x & 1 == 0 { "" } else { "-" };
            let text = if decimals == 0 { format!("{sign}{int}") } else { format!("{sign}{int}.{frac:0decimals$}") };
            assert_eq!(parse_decimal(&text).unwrap().to_bits(), text.parse::<f64>().unwrap().to_bits(), "{text}");
        }
        for t in ["0", "-0", "360.00", "-180.00", "0.70711", "123456789012345", "0.00000000000001"] {
            assert_eq!(parse_decimal(t).unwrap().to_bits(), t.parse::<f64>().unwrap().to_bits(), "{t}");
        }
    }

    #[test]
    fn diagnostics_are_not_samples() {
        assert_eq!(parse_line(b"# MPU-9250 at 0x69: no answer").unwrap(), None);
    }

    #[test]
    fn v2_round_trip_and_checksum() {
        let line = format_v2("N3", 41, 4_000_000_123, flags::NODE0_MAG, [Some([0.70711, 0.0, 0.0, 0.70711]), Some([1.0, 0.0, 0.0, 0.0])]);
        let p = parse_line(line.as_bytes()).unwrap().unwrap();
        assert_eq!(p.format, LineFormat::V2);
        assert_eq!(p.sou, "N3");
        assert_eq!(p.device, Some(DeviceStamp { seq: 41, t_us: 4_000_000_123, flags: 0x07 }));
        assert_eq!(p.nodes[0], Some(Orientation::Quat { w: 0.70711, x: 0.0, y: 0.0, z: 0.70711 }));
        // Flip one digit: the CRC catches it.
        let torn = line.replacen("0.70711", "0.70712", 1);
        assert_eq!(reject(&torn), RejectReason::BadChecksum);
        // A torn line (two halves of different lines) too.
        let other = format_v2("N3", 42, 5, 0, [Some([1.0, 0.0, 0.0, 0.0]), None]);
        let spliced = format!("{}{}", &line[..30], &other[30..]);
        assert_eq!(reject(&spliced), RejectReason::BadChecksum);
    }

    #[test]
    fn v2_missing_sensor() {
        let line = format_v2("N3", 1, 2, 0, [None, Some([1.0, 0.0, 0.0, 0.0])]);
        let p = parse_line(line.as_bytes()).unwrap().unwrap();
        assert_eq!(p.nodes[0], None);
        assert!(p.nodes[1].is_some());
    }

    #[test]
    fn v2_bad_quaternion() {
        let payload = "2,N3,1,2,01,0.5,0.0,0.0,0.0,,,,";
        let line = format!("${payload}*{:04X}", crc16_ccitt_false(payload.as_bytes()));
        assert_eq!(reject(&line), RejectReason::BadQuaternion);
        let payload = "2,N3,1,2,01,nan,0.0,0.0,0.0,,,,";
        let line = format!("${payload}*{:04X}", crc16_ccitt_false(payload.as_bytes()));
        assert_eq!(reject(&line), RejectReason::BadNumber);
        let payload = "2,N3,99999999999,2,01,1,0,0,0,,,,";
        let line = format!("${payload}*{:04X}", crc16_ccitt_false(payload.as_bytes()));
        assert_eq!(reject(&line), RejectReason::BadNumber);
    }
}
