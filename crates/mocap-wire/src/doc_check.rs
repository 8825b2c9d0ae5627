//! docs/wire.md's annotated golden vectors held against the Rust encoder, the Rust decoder and
//! docs/golden/payloads.txt: a page an outside team implements from must say what the code does.
//!
//! A block is a fenced code block opened by ```` ```golden <name> <Type> ````; each line is
//! `<hex bytes> <path> <encoding> <value>` (see the page, §3). Every line's bytes must decode, by its
//! encoding alone, to its value; the value must be the Rust example's at that path (its serde JSON
//! form); every leaf of the example must be annotated; and the bytes, concatenated, must be the golden
//! vector and the Rust encoding of the example.

use serde_json::Value;

use crate::frame::tests::golden_frame;
use crate::payload::tests::{example_joint, example_pose, example_raw, example_v1, example_v2};
use crate::payload::{decode, encode};
use crate::sample::{JointSample, PoseFrame, RawSample, SouSample};

pub(crate) const DOC: &str = include_str!("../../../docs/wire.md");
pub(crate) const GOLDEN: &str = include_str!("../../../docs/golden/payloads.txt");

/// One annotated line.
#[derive(Debug)]
pub(crate) struct Field {
    pub line: usize,
    pub bytes: Vec<u8>,
    pub path: String,
    pub kind: String,
    pub value: String,
}

#[derive(Debug)]
pub(crate) struct Block {
    /// `golden` (a postcard payload), `golden-frame` (a v3 frame's bytes) or `golden-wire` (bytes only).
    pub flavor: String,
    pub line: usize,
    pub name: String,
    pub ty: String,
    pub fields: Vec<Field>,
}

fn is_hex_byte(t: &str) -> bool {
    t.len() == 2 && t.bytes().all(|b| b.is_ascii_hexdigit() && !b.is_ascii_uppercase())
}

/// The golden blocks of a page.
pub(crate) fn blocks(doc: &str) -> Result<Vec<Block>, String> {
    let mut out = Vec::new();
    let mut cur: Option<Block> = None;
    for (i, raw) in doc.lines().enumerate() {
        let n = i + 1;
        if let Some(b) = cur.as_mut() {
            if raw.trim_start().starts_with("```") {
                out.push(cur.take().unwrap());
                continue;
            }
            if raw.trim().is_empty() {
                continue;
            }
            let toks: Vec<&str> = raw.split_whitespace().collect();
            let nhex = toks.iter().take_while(|t| is_hex_byte(t)).count();
            if b.flavor == "golden-wire" {
                if nhex == 0 || nhex != toks.len() {
                    return Err(format!("wire.md:{n}: a golden-wire line holds hex bytes only: {raw:?}"));
                }
                let bytes = toks.iter().map(|t| u8::from_str_radix(t, 16).unwrap()).collect();
                b.fields.push(Field { line: n, bytes, path: String::new(), kind: String::new(), value: String::new() });
                continue;
            }
            if nhex == 0 || toks.len() < nhex + 3 {
                return Err(format!("wire.md:{n}: expected `<hex bytes> <path> <encoding> <value>`: {raw:?}"));
            }
            let bytes = toks[..nhex].iter().map(|t| u8::from_str_radix(t, 16).unwrap()).collect();
            // The value is the rest of the line after the encoding token (it may hold spaces).
            let kind_at = raw.find(&format!(" {} ", toks[nhex + 1])).map(|p| p + 1).unwrap_or(0);
            let after = &raw[kind_at + toks[nhex + 1].len()..];
            b.fields.push(Field {
                line: n,
                bytes,
                path: toks[nhex].to_string(),
                kind: toks[nhex + 1].to_string(),
                value: after.trim().to_string(),
            });
        } else if let Some(rest) = raw.trim_start().strip_prefix("```golden") {
            let (flavor, rest) = match rest.split_once(char::is_whitespace) {
                Some((f, r)) => (format!("golden{f}"), r),
                None => (format!("golden{rest}"), ""),
            };
            let t: Vec<&str> = rest.split_whitespace().collect();
            let want = if flavor == "golden-wire" { 1 } else { 2 };
            if !["golden", "golden-frame", "golden-wire"].contains(&flavor.as_str()) || t.len() != want {
                return Err(format!("wire.md:{n}: a golden block opens with ```golden <name> <Type>, ```golden-frame <name> <Type> or ```golden-wire <name>"));
            }
            let ty = t.get(1).map(|s| s.to_string()).unwrap_or_default();
            cur = Some(Block { flavor, line: n, name: t[0].into(), ty, fields: vec![] });
        }
    }
    if let Some(b) = cur {
        return Err(format!("wire.md:{}: golden block {} is not closed", b.line, b.name));
    }
    Ok(out)
}

/// `(name, hex)` of the golden file.
pub(crate) fn golden_file(text: &str) -> Vec<(String, String)> {
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .filter_map(|l| l.split_once(' ').map(|(n, h)| (n.to_string(), h.trim().to_string())))
        .collect()
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Shortest-form LEB128 over all of `b`, or why not.
fn varint(b: &[u8]) -> Result<u64, String> {
    let mut v: u64 = 0;
    for (i, &c) in b.iter().enumerate() {
        if i >= 10 || (i == 9 && c > 1) {
            return Err("varint longer than 64 bits".into());
        }
        v |= ((c & 0x7f) as u64) << (7 * i);
        let last = c & 0x80 == 0;
        if last != (i + 1 == b.len()) {
            return Err("the varint's continuation bits do not end at the line's last byte".into());
        }
    }
    if b.is_empty() || (b.len() > 1 && b[b.len() - 1] == 0) {
        return Err("not a shortest-form varint".into());
    }
    Ok(v)
}

fn int(s: &str) -> Result<i128, String> {
    let r = match s.strip_prefix("0x") {
        Some(h) => i128::from_str_radix(h, 16),
        None => s.parse(),
    };
    r.map_err(|_| format!("{s:?} is not an integer"))
}

/// The value at a path like `nodes[0].SouEuler.yaw` or `joints[1].q[3]`.
fn at<'a>(v: &'a Value, path: &str) -> Option<&'a Value> {
    let mut cur = v;
    for part in path.split('.') {
        let (name, idx) = match part.split_once('[') {
            Some((n, rest)) => (n, rest.trim_end_matches(']').split("][").map(|i| i.parse::<usize>().ok()).collect::<Option<Vec<_>>>()?),
            None => (part, vec![]),
        };
        if !name.is_empty() {
            cur = cur.get(name)?;
        }
        for i in idx {
            cur = cur.get(i)?;
        }
    }
    Some(cur)
}

fn leaves(v: &Value, prefix: &str, out: &mut Vec<String>) {
    match v {
        Value::Object(m) => {
            m.iter().for_each(|(k, x)| leaves(x, &if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") }, out))
        }
        Value::Array(a) => a.iter().enumerate().for_each(|(i, x)| leaves(x, &format!("{prefix}[{i}]"), out)),
        _ => out.push(prefix.to_string()),
    }
}

/// Checks one line's bytes against its value, and the value against the example's JSON.
fn check_field(f: &Field, json: &Value) -> Result<(), String> {
    let here = at(json, &f.path);
    let want = |ok: bool, what: &str| if ok { Ok(()) } else { Err(format!("{what}; the Rust example has {here:?}")) };
    match f.kind.as_str() {
        "u8" => {
            let v = int(&f.value)?;
            if f.bytes.len() != 1 || f.bytes[0] as i128 != v {
                return Err(format!("u8 {v} is not the byte {}", hex(&f.bytes)));
            }
            want(here.and_then(Value::as_u64) == Some(v as u64), "u8 value differs")
        }
        "varint" | "len" => {
            let v = varint(&f.bytes)? as i128;
            if v != int(&f.value)? {
                return Err(format!("the bytes are the varint {v}, not {}", f.value));
            }
            match f.kind.as_str() {
                "len" => want(here.and_then(Value::as_array).map(|a| a.len() as i128) == Some(v), "length differs"),
                _ => want(here.and_then(Value::as_u64).map(|x| x as i128) == Some(v), "varint value differs"),
            }
        }
        "zigzag" => {
            let u = varint(&f.bytes)? as i128;
            let v = (u >> 1) ^ -(u & 1);
            if v != int(&f.value)? {
                return Err(format!("the bytes are the zigzag {v}, not {}", f.value));
            }
            want(here.and_then(Value::as_i64).map(|x| x as i128) == Some(v), "zigzag value differs")
        }
        "f64" => {
            let v: f64 = f.value.parse().map_err(|_| format!("{:?} is not a number", f.value))?;
            if f.bytes.len() != 8 || f.bytes[..] != v.to_le_bytes() {
                return Err(format!("{v} is {}, not {}", hex(&v.to_le_bytes()), hex(&f.bytes)));
            }
            want(here.and_then(Value::as_f64).map(f64::to_bits) == Some(v.to_bits()), "f64 value differs")
        }
        "string" => {
            let s: String = serde_json::from_str(&f.value).map_err(|_| format!("{:?} is not a JSON string", f.value))?;
            let mut b = Vec::new();
            let mut n = s.len() as u64;
            loop {
                b.push((n & 0x7f) as u8 | if n > 0x7f { 0x80 } else { 0 });
                n >>= 7;
                if n == 0 {
                    break;
                }
            }
            b.extend_from_slice(s.as_bytes());
            if b != f.bytes {
                return Err(format!("{s:?} is {}, not {}", hex(&b), hex(&f.bytes)));
            }
            want(here.and_then(Value::as_str) == Some(s.as_str()), "string differs")
        }
        "option" => {
            let some = match (f.value.as_str(), &f.bytes[..]) {
                ("None", [0]) => false,
                ("Some", [1]) => true,
                _ => return Err(format!("option {} is not the byte {}", f.value, hex(&f.bytes))),
            };
            want(here.is_some_and(|h| h.is_null() != some), "presence differs")
        }
        "variant" => {
            let (i, name) = f.value.split_once(' ').ok_or("a variant's value is `<index> <Name>`")?;
            if varint(&f.bytes)? as i128 != int(i)? {
                return Err(format!("variant index {i} is not the bytes {}", hex(&f.bytes)));
            }
            want(here.and_then(Value::as_object).is_some_and(|o| o.len() == 1 && o.contains_key(name)), "variant differs")
        }
        "u32le" | "i16le" => {
            let v = int(&f.value)?;
            let b: Vec<u8> = if f.kind == "u32le" { (v as u32).to_le_bytes().to_vec() } else { (v as i16).to_le_bytes().to_vec() };
            if b != f.bytes {
                return Err(format!("{} {v} is {}, not {}", f.kind, hex(&b), hex(&f.bytes)));
            }
            want(here.and_then(Value::as_i64).map(|x| x as i128) == Some(v), "value differs")
        }
        "ascii" => {
            let s: String = serde_json::from_str(&f.value).map_err(|_| format!("{:?} is not a JSON string", f.value))?;
            if s.as_bytes() != f.bytes {
                return Err(format!("{s:?} is not the bytes {}", hex(&f.bytes)));
            }
            want(here.and_then(Value::as_str) == Some(s.as_str()), "string differs")
        }
        "zeros" => {
            if f.value != "None" || f.bytes.len() != 18 || f.bytes.iter().any(|&b| b != 0) {
                return Err("an absent sensor is 18 zero bytes, value None".into());
            }
            want(here.is_some_and(Value::is_null), "the sensor is not absent")
        }
        // The CRC's own check (over the bytes before it) is done in `check`.
        "crc16" => {
            let v = int(&f.value)?;
            if f.bytes != (v as u16).to_le_bytes() {
                return Err(format!("crc16 {v:#06x} is not the bytes {} (low byte first)", hex(&f.bytes)));
            }
            want(here.and_then(Value::as_u64) == Some(v as u64), "crc differs")
        }
        k => Err(format!("unknown encoding {k:?}")),
    }
}

/// The Rust example of a golden vector: (type name, its encoding, its JSON, does the decoder give it back).
fn example(name: &str) -> Option<(&'static str, Vec<u8>, Value, bool)> {
    fn of<T: crate::Payload + PartialEq>(ty: &'static str, x: T) -> (&'static str, Vec<u8>, Value, bool) {
        let b = encode(&x);
        let back = decode::<T>(&b).is_ok_and(|y| y == x);
        (ty, b, serde_json::to_value(&x).unwrap(), back)
    }
    Some(match name {
        "v1_euler" => of::<SouSample>("SouSample", example_v1()),
        "v2_quat_missing_node0" => of::<SouSample>("SouSample", example_v2()),
        "pose_frame" => of::<PoseFrame>("PoseFrame", example_pose()),
        "joint_sample" => of::<JointSample>("JointSample", example_joint()),
        "raw_sample" => of::<RawSample>("RawSample", example_raw()),
        _ => return None,
    })
}

/// The golden v3 frame: (its bytes, its wire form, its fields as JSON, does the parser give it back).
fn frame_example() -> (Vec<u8>, Vec<u8>, Value, bool) {
    let f = golden_frame();
    let b = f.to_bytes();
    let crc = u16::from_le_bytes([b[b.len() - 2], b[b.len() - 1]]);
    let json = serde_json::json!({
        "version": b[0], "len": f.sou.len(), "sou": f.sou, "seq": f.seq, "t_us": f.t_us, "flags": b[2 + f.sou.len() + 8],
        "ranges": f.ranges, "sensors": serde_json::to_value(f.sensors).unwrap(), "crc": crc,
    });
    let back = crate::frame::V3Frame::parse(&b) == Ok(Some(f.clone()));
    (b, f.to_wire(), json, back)
}

fn check_frame(b: &Block, errs: &mut Vec<String>) {
    let (bytes, wire, json, back) = frame_example();
    let all: Vec<u8> = b.fields.iter().flat_map(|f| f.bytes.iter().copied()).collect();
    if b.flavor == "golden-wire" {
        if all != wire {
            errs.push(format!("wire.md:{}: {} on the wire is {}, the Rust encoder writes {}", b.line, b.name, hex(&all), hex(&wire)));
        }
        return;
    }
    if b.ty != "V3Frame" {
        errs.push(format!("wire.md:{}: {} is a V3Frame, not a {}", b.line, b.name, b.ty));
    }
    if all != bytes {
        errs.push(format!("wire.md:{}: {}'s bytes are {}, the Rust encoder writes {}", b.line, b.name, hex(&all), hex(&bytes)));
    }
    if !back {
        errs.push(format!("{}: the Rust parser does not give the frame back", b.name));
    }
    let mut before = Vec::new();
    for f in &b.fields {
        if f.kind == "crc16" && f.bytes != crate::line::crc16_ccitt_false(&before).to_le_bytes() {
            errs.push(format!("wire.md:{}: {} crc is not the CRC-16/CCITT-FALSE of the bytes before it", f.line, b.name));
        }
        before.extend_from_slice(&f.bytes);
        if let Err(e) = check_field(f, &json) {
            errs.push(format!("wire.md:{}: {} {}: {e}", f.line, b.name, f.path));
        }
    }
    let mut want = Vec::new();
    leaves(&json, "", &mut want);
    for leaf in want {
        if !b.fields.iter().any(|f| f.path == leaf) {
            errs.push(format!("wire.md:{}: {} does not annotate {leaf}", b.line, b.name));
        }
    }
}

/// Every disagreement between a page and the code, one message each.
pub(crate) fn check(doc: &str, golden: &str) -> Vec<String> {
    let mut errs = Vec::new();
    let blocks = match blocks(doc) {
        Ok(b) => b,
        Err(e) => return vec![e],
    };
    let golden = golden_file(golden);
    for (name, _) in &golden {
        if !blocks.iter().any(|b| &b.name == name) {
            errs.push(format!("golden vector {name} has no annotated block in wire.md"));
        }
    }
    for name in ["v3_frame"] {
        for flavor in ["golden-frame", "golden-wire"] {
            if !blocks.iter().any(|b| b.name == name && b.flavor == flavor) {
                errs.push(format!("wire.md has no ```{flavor} {name} block"));
            }
        }
    }
    for b in &blocks {
        if b.flavor != "golden" {
            check_frame(b, &mut errs);
            continue;
        }
        let Some((ty, bytes, json, back)) = example(&b.name) else {
            errs.push(format!("wire.md:{}: no Rust example for golden block {}", b.line, b.name));
            continue;
        };
        if b.ty != ty {
            errs.push(format!("wire.md:{}: {} is a {ty}, not a {}", b.line, b.name, b.ty));
        }
        let all: Vec<u8> = b.fields.iter().flat_map(|f| f.bytes.iter().copied()).collect();
        if all != bytes {
            errs.push(format!("wire.md:{}: {}'s bytes are {}, the Rust encoder writes {}", b.line, b.name, hex(&all), hex(&bytes)));
        }
        match golden.iter().find(|(n, _)| n == &b.name) {
            Some((_, h)) if *h != hex(&all) => errs.push(format!("wire.md:{}: {} differs from docs/golden/payloads.txt", b.line, b.name)),
            None => errs.push(format!("wire.md:{}: {} is not in docs/golden/payloads.txt", b.line, b.name)),
            _ => {}
        }
        if !back {
            errs.push(format!("{}: the Rust decoder does not give the example back", b.name));
        }
        for f in &b.fields {
            if let Err(e) = check_field(f, &json) {
                errs.push(format!("wire.md:{}: {} {}: {e}", f.line, b.name, f.path));
            }
        }
        let mut want = Vec::new();
        leaves(&json, "", &mut want);
        for leaf in want {
            if !b.fields.iter().any(|f| f.path == leaf && (f.kind != "option" || at(&json, &leaf).is_some_and(Value::is_null))) {
                errs.push(format!("wire.md:{}: {} does not annotate {leaf}", b.line, b.name));
            }
        }
    }
    errs
}

pub(crate) const REFUSALS: &str = include_str!("../../../docs/golden/refusals.txt");

/// `(line, type, reason, bytes)` of docs/golden/refusals.txt.
pub(crate) fn refusals(text: &str) -> Vec<(usize, String, String, Vec<u8>)> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.starts_with('#') && !l.trim().is_empty())
        .map(|(i, l)| {
            let t: Vec<&str> = l.split("  #").next().unwrap_or("").split_whitespace().collect();
            assert_eq!(t.len(), 3, "refusals.txt:{}: <Type> <reason> <hex|->", i + 1);
            let b = if t[2] == "-" {
                vec![]
            } else {
                (0..t[2].len()).step_by(2).map(|k| u8::from_str_radix(&t[2][k..k + 2], 16).unwrap()).collect()
            };
            (i + 1, t[0].to_string(), t[1].to_string(), b)
        })
        .collect()
}

/// The reason the Rust decoder gives (`ok` when it accepts).
pub(crate) fn verdict(ty: &str, b: &[u8]) -> &'static str {
    let r = match ty {
        "SouSample" => decode::<SouSample>(b).map(|_| ()),
        "PoseFrame" => decode::<PoseFrame>(b).map(|_| ()),
        "JointSample" => decode::<JointSample>(b).map(|_| ()),
        "RawSample" => decode::<RawSample>(b).map(|_| ()),
        t => panic!("unknown payload type {t}"),
    };
    r.err().map(|e| e.reason()).unwrap_or("ok")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refusals_file_gives_each_reason() {
        let cases = refusals(REFUSALS);
        for (line, ty, reason, b) in &cases {
            assert_eq!(verdict(ty, b), reason, "refusals.txt:{line}");
        }
        for r in crate::DecodeError::REASONS {
            assert!(cases.iter().any(|c| c.2 == r), "no refusal with reason {r}");
        }
    }

    #[test]
    fn wire_md_annotations_agree_with_the_code() {
        let errs = check(DOC, GOLDEN);
        assert!(errs.is_empty(), "docs/wire.md disagrees with mocap-wire:\n{}", errs.join("\n"));
        assert_eq!(blocks(DOC).unwrap().iter().filter(|b| b.flavor == "golden").count(), golden_file(GOLDEN).len());
    }

    /// The check catches a wrong value, wrong bytes, a missing field and a missing block.
    #[test]
    fn the_check_can_fail() {
        let bad = |from: &str, to: &str| {
            assert!(DOC.contains(from), "{from}");
            let e = check(&DOC.replacen(from, to, 1), GOLDEN);
            assert!(!e.is_empty(), "{from} → {to} passed");
            e
        };
        bad("nodes[0].SouEuler.yaw      f64      359.99", "nodes[0].SouEuler.yaw      f64      359.98");
        bad(
            "ac 02                       seq                        varint   300",
            "ac 02                       seq                        varint   301",
        );
        bad("ac 02 ", "ad 02 ");
        bad(
            "0a                          device.flags               u8       0x0a",
            "0b                          device.flags               u8       0x0b",
        );
        bad(
            "07                          epoch                      varint   7\n03",
            "07                          epoch                      varint   7\n04",
        );
        bad("00                          device                     option   None\n", "");
        bad("```golden joint_sample JointSample", "```text");
        bad(
            "d4 fe                       sensors[0].mag[2]          i16le    -300",
            "d4 fe                       sensors[0].mag[2]          i16le    -301",
        );
        bad(
            "a6 73                       crc                        crc16    0x73a6",
            "a6 74                       crc                        crc16    0x74a6",
        );
        bad("01 01 03 a6 73 00", "01 01 03 a6 74 00");
        bad(
            "c8 02                       sensors[0].gyr[0]          zigzag   164",
            "c8 02                       sensors[0].gyr[0]          zigzag   -164",
        );
        let e = bad(
            "02 4e 33                    sou                        string   \"N3\"",
            "02 4e 33                    sou                        string   \"N4\"",
        );
        assert!(e.iter().any(|m| m.contains("sou")), "{e:?}");
    }
}
