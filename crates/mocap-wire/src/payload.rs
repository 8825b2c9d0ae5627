//! Postcard encoding of every payload: one [`encode`] and one [`decode`] for all of them.
//!
//! Decoding is strict, in this order (docs/wire.md §3 "Decoding"): the first byte must be
//! [`WIRE_VERSION`], the bytes must parse, the whole buffer must be consumed (no trailing bytes),
//! every varint must be in its shortest form (one encoding per value, so a payload re-encodes to the
//! same bytes), and each type's own checks ([`Payload::validate`]) must pass. The first rule broken
//! names the refusal ([`DecodeError::reason`]); every other decoder (the Python package) reports the
//! same reason for the same bytes. Lengths are bounded by the buffer itself, so a hostile length
//! prefix cannot make us allocate.

use serde::{de::DeserializeOwned, Serialize};

use crate::frame::{flags, ranges};
use crate::sample::{clipped, JointSample, Orientation, PoseFrame, RawSample, SouSample, MAX_SOU_ID, WIRE_VERSION};

/// A type that travels as a postcard payload.
pub trait Payload: Serialize + DeserializeOwned {
    /// The payload's format byte (its first field).
    fn format(&self) -> u8;
    /// Checks beyond the encoding itself; the message names the field.
    fn validate(&self) -> Result<(), String> {
        Ok(())
    }
}

/// Why a payload was refused. Checked in the order of the variants; [`DecodeError::reason`] is the
/// name every decoder reports.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DecodeError {
    #[error("empty payload")]
    Empty,
    #[error("payload format {found}, this build reads format {WIRE_VERSION}")]
    Version { found: u8 },
    #[error("malformed payload: {0}")]
    Malformed(String),
    #[error("{0} trailing bytes after the payload")]
    Trailing(usize),
    /// A varint longer than needed (e.g. `80 00` for 0): the first byte that differs from the
    /// shortest encoding.
    #[error("varint not in its shortest form (byte {at})")]
    NonCanonical { at: usize },
    #[error("invalid payload: {0}")]
    Invalid(String),
}

impl DecodeError {
    /// Every refusal reason, in the order they are checked.
    pub const REASONS: [&'static str; 6] = ["empty", "version", "malformed", "trailing", "non_canonical", "invalid"];

    /// The refusal's name, as in docs/wire.md and the Python decoder (`DecodeError.reason`).
    pub fn reason(&self) -> &'static str {
        match self {
            DecodeError::Empty => "empty",
            DecodeError::Version { .. } => "version",
            DecodeError::Malformed(_) => "malformed",
            DecodeError::Trailing(_) => "trailing",
            DecodeError::NonCanonical { .. } => "non_canonical",
            DecodeError::Invalid(_) => "invalid",
        }
    }
}

/// Encodes a payload.
pub fn encode<T: Payload>(value: &T) -> Vec<u8> {
    // Serialising our own plain structs into a Vec cannot fail.
    postcard::serialize_with_flavor(value, Presized(Vec::with_capacity(ENCODE_CAPACITY))).unwrap_or_default()
}

/// Bytes reserved up front for an encoded payload: every sample and raw frame fits (a v3 fused
/// sample is about 100 bytes), so encoding allocates once instead of growing its buffer 8 → 128
/// (measured: the growth was a quarter of the bridge's encoding time).
const ENCODE_CAPACITY: usize = 128;

/// postcard's `AllocVec` flavor, starting from a buffer with room.
struct Presized(Vec<u8>);

impl postcard::ser_flavors::Flavor for Presized {
    type Output = Vec<u8>;

    fn try_extend(&mut self, data: &[u8]) -> postcard::Result<()> {
        self.0.extend_from_slice(data);
        Ok(())
    }

    fn try_push(&mut self, data: u8) -> postcard::Result<()> {
        self.0.push(data);
        Ok(())
    }

    fn finalize(self) -> postcard::Result<Vec<u8>> {
        Ok(self.0)
    }
}

/// Decodes a payload strictly.
pub fn decode<T: Payload>(bytes: &[u8]) -> Result<T, DecodeError> {
    match bytes.first() {
        None => return Err(DecodeError::Empty),
        Some(&v) if v != WIRE_VERSION => return Err(DecodeError::Version { found: v }),
        _ => {}
    }
    let (value, rest): (T, &[u8]) = postcard::take_from_bytes(bytes).map_err(|e| DecodeError::Malformed(e.to_string()))?;
    if !rest.is_empty() {
        return Err(DecodeError::Trailing(rest.len()));
    }
    // Every other field has one encoding, so a longer-than-shortest varint is exactly a size mismatch.
    if postcard::serialize_with_flavor::<T, postcard::ser_flavors::Size, usize>(&value, Default::default()).ok() != Some(bytes.len()) {
        let again = encode(&value);
        let at = again.iter().zip(bytes).position(|(a, b)| a != b).unwrap_or(again.len().min(bytes.len()));
        return Err(DecodeError::NonCanonical { at });
    }
    value.validate().map_err(DecodeError::Invalid)?;
    Ok(value)
}

fn check_sou(sou: &str) -> Result<(), String> {
    if sou.is_empty() || sou.len() > MAX_SOU_ID || !sou.bytes().all(|b| b.is_ascii_alphanumeric()) {
        return Err(format!("sou {sou:?} is not 1–{MAX_SOU_ID} letters and digits"));
    }
    Ok(())
}

impl Payload for SouSample {
    fn format(&self) -> u8 {
        self.format
    }

    fn validate(&self) -> Result<(), String> {
        check_sou(&self.sou)?;
        for (k, n) in self.nodes.iter().enumerate() {
            match n {
                Some(Orientation::SouEuler { yaw, pitch, roll })
                    if !(0.0..=360.0).contains(yaw) || !(-90.0..=90.0).contains(pitch) || !(-180.0..=180.0).contains(roll) =>
                {
                    return Err(format!("nodes[{k}]: angles ({yaw}, {pitch}, {roll}) out of range"));
                }
                Some(Orientation::SouEuler { .. }) => {}
                Some(Orientation::Quat { w, x, y, z }) => {
                    let n = (w * w + x * x + y * y + z * z).sqrt();
                    if !n.is_finite() || (n - 1.0).abs() > 0.01 {
                        return Err(format!("nodes[{k}]: quaternion norm {n} is not 1"));
                    }
                }
                None => {}
            }
        }
        Ok(())
    }
}

impl Payload for RawSample {
    fn format(&self) -> u8 {
        self.format
    }

    fn validate(&self) -> Result<(), String> {
        check_sou(&self.sou)?;
        let fl = self.device.flags;
        if fl & flags::RESERVED != 0 {
            return Err(format!("device.flags {fl:#04x}: reserved bits 6–7 set"));
        }
        if self.ranges & ranges::RESERVED != 0 {
            return Err(format!("ranges {:#04x}: reserved bits 4–7 set", self.ranges));
        }
        for (k, s) in self.sensors.iter().enumerate() {
            let present = fl & flags::present(k) != 0;
            if present != s.is_some() {
                return Err(format!(
                    "sensors[{k}]: present bit {} but the sensor is {}",
                    present as u8,
                    if s.is_some() { "there" } else { "None" }
                ));
            }
            if !present && fl & (flags::mag_fresh(k) | flags::mag_overflow(k)) != 0 {
                return Err(format!("sensors[{k}]: absent, yet its magnetometer bits are set in device.flags {fl:#04x}"));
            }
        }
        let want = clipped::of(&self.sensors);
        if self.clipped != want {
            return Err(format!("clipped {:#04x} does not match the counts (saturated: {want:#04x})", self.clipped));
        }
        Ok(())
    }
}

fn check_unit(what: &str, q: &[f64; 4]) -> Result<(), String> {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !n.is_finite() || (n - 1.0).abs() > 1e-3 {
        return Err(format!("{what}: quaternion norm {n} is not 1"));
    }
    Ok(())
}

fn check_node(what: &str, id: &str) -> Result<(), String> {
    if id.is_empty() || id.len() > 32 || !id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_') {
        return Err(format!("{what}: node id {id:?} is not 1–32 of [A-Za-z0-9_]"));
    }
    Ok(())
}

/// Most joints a frame may carry (a bound for hostile input; bodies are far smaller).
pub const MAX_JOINTS: usize = 256;

impl Payload for PoseFrame {
    fn format(&self) -> u8 {
        self.format
    }
    fn validate(&self) -> Result<(), String> {
        if self.joints.len() > MAX_JOINTS {
            return Err(format!("{} joints > {MAX_JOINTS}", self.joints.len()));
        }
        for (i, j) in self.joints.iter().enumerate() {
            check_node(&format!("joints[{i}]"), &j.node)?;
            check_unit(&format!("joints[{i}] ({})", j.node), &j.q)?;
        }
        Ok(())
    }
}

impl Payload for JointSample {
    fn format(&self) -> u8 {
        self.format
    }
    fn validate(&self) -> Result<(), String> {
        check_node("node", &self.node)?;
        if let Some(p) = &self.parent {
            check_node("parent", p)?;
        }
        check_unit("q", &self.q)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::sample::DeviceStamp;
    use proptest::prelude::*;

    pub(crate) fn example_v1() -> SouSample {
        SouSample {
            format: WIRE_VERSION,
            sou: "N3".into(),
            epoch: 1_765_000_000_000_000,
            seq: 300,
            t_us: 1_765_000_012_345_678,
            device: None,
            nodes: [
                Some(Orientation::SouEuler { yaw: 359.99, pitch: -12.5, roll: 170.25 }),
                Some(Orientation::SouEuler { yaw: 180.0, pitch: 0.0, roll: -0.5 }),
            ],
        }
    }

    pub(crate) fn example_v2() -> SouSample {
        SouSample {
            format: WIRE_VERSION,
            sou: "N0".into(),
            epoch: 1,
            seq: 0,
            t_us: 2,
            device: Some(DeviceStamp { seq: 4_294_967_295, t_us: 4_294_967_296, flags: 0x0a }),
            nodes: [None, Some(Orientation::Quat { w: 1.0, x: 0.0, y: 0.0, z: 0.0 })],
        }
    }

    pub(crate) fn example_pose() -> PoseFrame {
        PoseFrame {
            format: WIRE_VERSION,
            epoch: 7,
            seq: 129,
            t_us: 1_765_000_000_000_001,
            joints: vec![
                crate::sample::PoseJoint { node: "N0_0".into(), q: [1.0, 0.0, 0.0, 0.0] },
                crate::sample::PoseJoint { node: "N0_1".into(), q: [0.5, 0.5, -0.5, 0.5] },
            ],
        }
    }

    pub(crate) fn example_joint() -> JointSample {
        JointSample {
            format: WIRE_VERSION,
            epoch: 7,
            seq: 3,
            t_us: 1000,
            node: "N1_1".into(),
            parent: Some("N1_0".into()),
            q: [0.0, 1.0, 0.0, 0.0],
        }
    }

    /// A raw-mode sample: the golden v3 frame's counts with sensor 1 present and saturated.
    pub(crate) fn example_raw() -> RawSample {
        let s0 = crate::RawImu::from_counts([2048, -1, 0, 164, -164, 0, 133, -200, -300]);
        let s1 = crate::RawImu::from_counts([-32768, 0, 2048, 32767, 0, -16, 0, 0, 0]);
        RawSample {
            format: WIRE_VERSION,
            sou: "N3".into(),
            epoch: 1_765_000_000_000_000,
            seq: 70_000,
            t_us: 1_765_000_350_000_125,
            arrival_us: 1_765_000_350_004_000,
            device: DeviceStamp { seq: 0x0102_0304, t_us: 0x1_FFFF_FFF0, flags: 0x17 },
            ranges: 0x0F,
            clipped: clipped::S1_ACC | clipped::S1_GYR,
            sensors: [Some(s0), Some(s1)],
        }
    }

    #[test]
    fn raw_samples_are_checked() {
        let good = example_raw();
        assert_eq!(decode::<RawSample>(&encode(&good)).unwrap(), good);
        let bad = |f: &dyn Fn(&mut RawSample)| {
            let mut r = example_raw();
            f(&mut r);
            match decode::<RawSample>(&encode(&r)) {
                Err(DecodeError::Invalid(m)) => m,
                other => panic!("expected Invalid, got {other:?}"),
            }
        };
        assert!(bad(&|r| r.device.flags |= 0x40).contains("reserved"));
        assert!(bad(&|r| r.ranges |= 0x20).contains("reserved"));
        assert!(bad(&|r| r.sensors[1] = None).contains("present bit"));
        assert!(bad(&|r| r.device.flags &= !0x01).contains("present bit"));
        assert!(bad(&|r| r.clipped = 0).contains("clipped"));
        assert!(bad(&|r| r.sou = "N 3".into()).contains("sou"));
        let m = bad(&|r| {
            r.sensors[1] = None;
            r.device.flags = 0x01 | 0x08;
            r.clipped = 0;
        });
        assert!(m.contains("absent"), "{m}");
    }

    fn hex(b: &[u8]) -> String {
        b.iter().map(|x| format!("{x:02x}")).collect()
    }

    fn unhex(s: &str) -> Vec<u8> {
        let s: String = s.split_whitespace().collect();
        (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
    }

    /// The golden vectors of docs/wire.md, which the Python decoder and the firmware tests share.
    fn golden() -> Vec<(String, String)> {
        let text = include_str!("../../../docs/golden/payloads.txt");
        text.lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
            .map(|l| {
                let (name, h) = l.split_once(' ').expect("golden line: <name> <hex>");
                (name.to_string(), h.trim().to_string())
            })
            .collect()
    }

    #[test]
    fn golden_vectors_are_pinned() {
        let g = golden();
        let find = |n: &str| g.iter().find(|(k, _)| k == n).map(|(_, h)| h.clone()).unwrap_or_else(|| panic!("no golden {n}"));
        assert_eq!(hex(&encode(&example_v1())), find("v1_euler"));
        assert_eq!(hex(&encode(&example_v2())), find("v2_quat_missing_node0"));
        assert_eq!(decode::<SouSample>(&unhex(&find("v1_euler"))).unwrap(), example_v1());
        assert_eq!(decode::<SouSample>(&unhex(&find("v2_quat_missing_node0"))).unwrap(), example_v2());
        assert_eq!(hex(&encode(&example_pose())), find("pose_frame"));
        assert_eq!(decode::<PoseFrame>(&unhex(&find("pose_frame"))).unwrap(), example_pose());
        assert_eq!(hex(&encode(&example_joint())), find("joint_sample"));
        assert_eq!(decode::<JointSample>(&unhex(&find("joint_sample"))).unwrap(), example_joint());
        assert_eq!(hex(&encode(&example_raw())), find("raw_sample"));
        assert_eq!(decode::<RawSample>(&unhex(&find("raw_sample"))).unwrap(), example_raw());
    }

    #[test]
    fn pose_frames_are_checked() {
        let mut p = example_pose();
        p.joints[1].q = [2.0, 0.0, 0.0, 0.0];
        assert!(matches!(decode::<PoseFrame>(&encode(&p)), Err(DecodeError::Invalid(_))));
        let mut p = example_pose();
        p.joints[0].node = "N0/0".into();
        assert!(matches!(decode::<PoseFrame>(&encode(&p)), Err(DecodeError::Invalid(_))));
    }

    #[test]
    fn strict_decoding() {
        let mut b = encode(&example_v1());
        assert_eq!(decode::<SouSample>(&[]), Err(DecodeError::Empty));
        b.push(0);
        assert_eq!(decode::<SouSample>(&b), Err(DecodeError::Trailing(1)));
        b.pop();
        b[0] = 9;
        assert_eq!(decode::<SouSample>(&b), Err(DecodeError::Version { found: 9 }));
        b[0] = WIRE_VERSION;
        assert!(matches!(decode::<SouSample>(&b[..b.len() - 3]), Err(DecodeError::Malformed(_))));
        let mut bad = example_v1();
        bad.nodes[0] = Some(Orientation::SouEuler { yaw: 400.0, pitch: 0.0, roll: 0.0 });
        assert!(matches!(decode::<SouSample>(&encode(&bad)), Err(DecodeError::Invalid(_))));
        let mut bad = example_v1();
        bad.sou = "N/3".into();
        assert!(matches!(decode::<SouSample>(&encode(&bad)), Err(DecodeError::Invalid(_))));
    }

    /// LEB128 written out independently of postcard: 7 bits a byte, low first, shortest form.
    fn leb128(mut v: u64) -> Vec<u8> {
        let mut out = Vec::new();
        loop {
            let b = (v & 0x7f) as u8;
            v >>= 7;
            if v == 0 {
                out.push(b);
                return out;
            }
            out.push(b | 0x80);
        }
    }

    /// A JointSample with `epoch` as its only variable field: `01 <epoch> 00 00 01 41 00 <q>`.
    fn joint_with_epoch(epoch: u64) -> JointSample {
        JointSample { epoch, seq: 0, t_us: 0, node: "A".into(), parent: None, q: [1.0, 0.0, 0.0, 0.0], ..example_joint() }
    }

    #[test]
    fn encoder_writes_shortest_varints() {
        for v in [0, 1, 127, 128, 300, 16_383, 16_384, u32::MAX as u64, 1 << 56, u64::MAX] {
            let b = encode(&joint_with_epoch(v));
            let want = leb128(v);
            assert_eq!(&b[1..1 + want.len()], &want[..], "epoch {v}");
            assert_eq!(b.len(), 1 + want.len() + 4 + 1 + 32, "epoch {v}");
            assert_eq!(want.len(), (64 - v.leading_zeros() as usize).div_ceil(7).max(1));
        }
    }

    #[test]
    fn postcard_alone_accepts_longer_varints_so_we_check() {
        // The same JointSample with epoch 5 written `85 00` instead of `05`.
        let good = encode(&joint_with_epoch(5));
        let mut long = vec![good[0], 0x85, 0x00];
        long.extend_from_slice(&good[2..]);
        // postcard's own decoder takes it (it only bounds the length and the last byte) …
        let (v, rest): (JointSample, &[u8]) = postcard::take_from_bytes(&long).unwrap();
        assert!(rest.is_empty());
        assert_eq!(v, joint_with_epoch(5));
        // … ours refuses it, naming the first byte that differs from the shortest form.
        assert_eq!(decode::<JointSample>(&long), Err(DecodeError::NonCanonical { at: 1 }));
        assert_eq!(decode::<JointSample>(&long).unwrap_err().reason(), "non_canonical");
        // The longest legal u64 varint is 10 bytes with a last byte ≤ 0x01; zero written in 10 bytes
        // parses (postcard) but is not shortest.
        let mut ten = vec![good[0]];
        ten.extend_from_slice(&[0x80; 9]);
        ten.push(0x00);
        ten.extend_from_slice(&encode(&joint_with_epoch(0))[2..]);
        assert!(matches!(decode::<JointSample>(&ten), Err(DecodeError::NonCanonical { at: 1 })));
        let mut max = vec![good[0]];
        max.extend_from_slice(&[0xff; 9]);
        max.push(0x01);
        max.extend_from_slice(&good[2..]);
        assert_eq!(decode::<JointSample>(&max).unwrap().epoch, u64::MAX);
        max[10] = 0x02; // 2^64: too big for u64
        assert!(matches!(decode::<JointSample>(&max), Err(DecodeError::Malformed(_))));
        let mut eleven = vec![good[0]];
        eleven.extend_from_slice(&[0x80; 10]);
        eleven.push(0x00);
        eleven.extend_from_slice(&good[2..]);
        assert!(matches!(decode::<JointSample>(&eleven), Err(DecodeError::Malformed(_))));
        // A u32 (device.seq) has at most 5 bytes, the last ≤ 0x0f.
        let v2 = encode(&example_v2());
        let at = 1 + 3 + 1 + 1 + 1; // format, sou "N0", epoch 1, seq 0, t_us 2, then Some
        assert_eq!(&v2[at..at + 6], &[0x01, 0xff, 0xff, 0xff, 0xff, 0x0f]);
        let mut over = v2.clone();
        over[at + 5] = 0x1f;
        assert!(matches!(decode::<SouSample>(&over), Err(DecodeError::Malformed(_))));
    }

    #[test]
    fn refusals_are_checked_in_order() {
        // Trailing bytes are reported before a long varint, a long varint before a failed check.
        let mut b = encode(&joint_with_epoch(5));
        b.insert(2, 0x00);
        b[1] = 0x85;
        let mut t = b.clone();
        t.push(0);
        assert_eq!(decode::<JointSample>(&t), Err(DecodeError::Trailing(1)));
        let mut bad = joint_with_epoch(5);
        bad.q = [2.0, 0.0, 0.0, 0.0];
        let mut nb = encode(&bad);
        nb.insert(2, 0x00);
        nb[1] = 0x85;
        assert_eq!(decode::<JointSample>(&nb), Err(DecodeError::NonCanonical { at: 1 }));
        assert!(matches!(decode::<JointSample>(&encode(&bad)), Err(DecodeError::Invalid(_))));
        let names: Vec<&str> = [
            DecodeError::Empty,
            DecodeError::Version { found: 0 },
            DecodeError::Malformed(String::new()),
            DecodeError::Trailing(0),
            DecodeError::NonCanonical { at: 0 },
            DecodeError::Invalid(String::new()),
        ]
        .iter()
        .map(|e| e.reason())
        .collect();
        assert_eq!(names, DecodeError::REASONS);
    }

    proptest! {
        #[test]
        fn encoded_payloads_are_canonical(epoch in any::<u64>(), seq in any::<u64>(), t in any::<u64>(), dseq in any::<u32>(), dt in any::<u64>(), fl in any::<u8>()) {
            let mut s = example_v2();
            (s.epoch, s.seq, s.t_us) = (epoch, seq, t);
            s.device = Some(DeviceStamp { seq: dseq, t_us: dt, flags: fl });
            let b = encode(&s);
            prop_assert_eq!(decode::<SouSample>(&b).unwrap(), s);
            // The same bytes with the first varint lengthened by one byte are refused as non-canonical.
            let e = leb128(epoch);
            let mut long = b[..4].to_vec(); // format, "N0"
            long.extend_from_slice(&e[..e.len() - 1]);
            long.push(e[e.len() - 1] | 0x80);
            long.push(0x00);
            long.extend_from_slice(&b[4 + e.len()..]);
            let r = decode::<SouSample>(&long);
            if e.len() < 10 {
                prop_assert_eq!(r, Err(DecodeError::NonCanonical { at: 3 + e.len() }));
            } else {
                prop_assert!(matches!(r, Err(DecodeError::Malformed(_))));
            }
        }

        #[test]
        fn arbitrary_bytes_never_panic(b in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = decode::<SouSample>(&b);
        }

        #[test]
        fn round_trip(seq in any::<u64>(), t in any::<u64>(), yaw in 0.0f64..=360.0, dseq in any::<u32>()) {
            let mut s = example_v1();
            s.seq = seq;
            s.t_us = t;
            s.nodes[1] = Some(Orientation::SouEuler { yaw, pitch: 1.0, roll: 2.0 });
            s.device = Some(DeviceStamp { seq: dseq, t_us: t, flags: 3 });
            prop_assert_eq!(decode::<SouSample>(&encode(&s)).unwrap(), s);
        }
    }

    /// Prints the golden vectors (run with --ignored --nocapture to regenerate docs/golden).
    #[test]
    #[ignore]
    fn print_golden() {
        println!("v1_euler {}", hex(&encode(&example_v1())));
        println!("v2_quat_missing_node0 {}", hex(&encode(&example_v2())));
        println!("pose_frame {}", hex(&encode(&example_pose())));
        println!("joint_sample {}", hex(&encode(&example_joint())));
        println!("raw_sample {}", hex(&encode(&example_raw())));
    }
}
