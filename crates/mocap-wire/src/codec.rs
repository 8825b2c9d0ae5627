//! The serial framing of an SOU port as a [`tokio_util::codec::Decoder`].
//!
//! Invariants: the decoder never holds more than [`MAX_LINE`] bytes of an unfinished line (a longer
//! one is reported once as [`RejectReason::TooLong`] and skipped up to the next newline); it never
//! fails on content — every bad line becomes a [`SouLine::Rejected`] and decoding goes on; and once a
//! valid line has named the port's SOU, lines naming another SOU are rejected
//! ([`RejectReason::SouIdChanged`]). One decoder per open of a port.

use bytes::{Buf, BytesMut};
use tokio_util::codec::Decoder;

use crate::line::{parse_line, ParsedLine, RejectReason};

/// Longest line accepted, in bytes, without its line ending. A v2 line is ≤ 120 bytes.
pub const MAX_LINE: usize = 256;

/// What the decoder yields for each line.
#[derive(Debug, Clone, PartialEq)]
pub enum SouLine {
    Sample(ParsedLine),
    /// A `#` line, without the `#` and surrounding blanks.
    Diagnostic(String),
    Rejected(Rejection),
}

/// A rejected line: why, and a printable excerpt for the log.
#[derive(Debug, Clone, PartialEq)]
pub struct Rejection {
    pub reason: RejectReason,
    pub excerpt: String,
}

/// Decoder state for one port.
#[derive(Debug, Default)]
pub struct SouLineCodec {
    /// Bytes of the buffer already known to hold no newline.
    scanned: usize,
    /// Skipping the rest of an over-long line.
    discarding: bool,
    /// The SOU id this port has been sending.
    sou: Option<String>,
}

impl SouLineCodec {
    pub fn new() -> Self {
        Self::default()
    }

    /// The SOU id this port has sent, once a valid line has named it.
    pub fn sou(&self) -> Option<&str> {
        self.sou.as_deref()
    }

    fn classify(&mut self, line: &[u8]) -> SouLine {
        match parse_line(line) {
            Ok(Some(p)) => match &self.sou {
                Some(s) if *s != p.sou => reject(RejectReason::SouIdChanged, line),
                _ => {
                    if self.sou.is_none() {
                        self.sou = Some(p.sou.clone());
                    }
                    SouLine::Sample(p)
                }
            },
            Ok(None) => SouLine::Diagnostic(String::from_utf8_lossy(&line[1..]).trim().to_string()),
            Err(reason) => reject(reason, line),
        }
    }
}

fn reject(reason: RejectReason, bytes: &[u8]) -> SouLine {
    SouLine::Rejected(Rejection { reason, excerpt: excerpt(bytes) })
}

/// The first bytes of a line, escaped so a log line stays printable.
pub fn excerpt(bytes: &[u8]) -> String {
    let mut s = String::new();
    for &b in bytes.iter().take(48) {
        if (0x20..=0x7e).contains(&b) {
            s.push(b as char);
        } else {
            s.push_str(&format!("\\x{b:02x}"));
        }
    }
    if bytes.len() > 48 {
        s.push('…');
    }
    s
}

impl Decoder for SouLineCodec {
    type Item = SouLine;
    type Error = std::io::Error;

    fn decode(&mut self, buf: &mut BytesMut) -> Result<Option<SouLine>, std::io::Error> {
        loop {
            match buf[self.scanned..].iter().position(|&b| b == b'\n') {
                Some(off) => {
                    let end = self.scanned + off;
                    self.scanned = 0;
                    let line = buf.split_to(end + 1);
                    if std::mem::take(&mut self.discarding) {
                        continue; // the tail of an over-long line, already reported
                    }
                    let mut body = &line[..end];
                    if let [rest @ .., b'\r'] = body {
                        body = rest;
                    }
                    if body.len() > MAX_LINE {
                        return Ok(Some(reject(RejectReason::TooLong, body)));
                    }
                    return Ok(Some(self.classify(body)));
                }
                None => {
                    self.scanned = buf.len();
                    // +1: room for the CR of a CR LF ending on a line of exactly MAX_LINE bytes.
                    if buf.len() > MAX_LINE + 1 {
                        let first = self.discarding;
                        let item = (!first).then(|| reject(RejectReason::TooLong, &buf[..]));
                        buf.advance(buf.len());
                        self.scanned = 0;
                        self.discarding = true;
                        if item.is_some() {
                            return Ok(item);
                        }
                    }
                    return Ok(None);
                }
            }
        }
    }

    fn decode_eof(&mut self, buf: &mut BytesMut) -> Result<Option<SouLine>, std::io::Error> {
        if let Some(item) = self.decode(buf)? {
            return Ok(Some(item));
        }
        self.scanned = 0;
        if buf.is_empty() || std::mem::take(&mut self.discarding) {
            buf.clear();
            return Ok(None);
        }
        let item = reject(RejectReason::Incomplete, &buf[..]);
        buf.clear();
        Ok(Some(item))
    }
}

#[cfg(test)]
#[allow(clippy::approx_constant, reason = "0.70711 is a five-decimal wire value, not an approximation of 1/√2")]
mod tests {
    use super::*;
    use crate::line::format_v2;
    use proptest::prelude::*;

    /// Feeds `input` in chunks of the given sizes (cycled) and collects every item, including EOF.
    fn run(input: &[u8], chunks: &[usize]) -> (Vec<SouLine>, usize) {
        let mut codec = SouLineCodec::new();
        let mut buf = BytesMut::new();
        let mut out = Vec::new();
        let mut max_buf = 0;
        let mut pos = 0;
        let mut i = 0;
        while pos < input.len() {
            let n = chunks[i % chunks.len()].max(1).min(input.len() - pos);
            buf.extend_from_slice(&input[pos..pos + n]);
            pos += n;
            i += 1;
            while let Some(item) = codec.decode(&mut buf).unwrap() {
                out.push(item);
            }
            max_buf = max_buf.max(buf.len());
        }
        while let Some(item) = codec.decode_eof(&mut buf).unwrap() {
            out.push(item);
        }
        (out, max_buf)
    }

    fn reasons(items: &[SouLine]) -> Vec<RejectReason> {
        items
            .iter()
            .filter_map(|i| match i {
                SouLine::Rejected(r) => Some(r.reason),
                _ => None,
            })
            .collect()
    }

    fn samples(items: &[SouLine]) -> Vec<String> {
        items
            .iter()
            .filter_map(|i| match i {
                SouLine::Sample(p) => Some(p.text.clone()),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn split_reads_give_the_same_lines() {
        let input = b"# boot\r\nN1,1.00,2.00,3.00,4.00,5.00,6.00\r\nN1,7.00,8.00,9.00,10.00,11.00,12.00\n";
        for chunk in [1, 2, 3, 7, 64] {
            let (items, _) = run(input, &[chunk]);
            assert_eq!(items.len(), 3, "chunk {chunk}");
            assert_eq!(items[0], SouLine::Diagnostic("boot".into()));
            assert_eq!(samples(&items), vec!["N1,1.00,2.00,3.00,4.00,5.00,6.00", "N1,7.00,8.00,9.00,10.00,11.00,12.00"]);
        }
    }

    #[test]
    fn megabytes_without_newline_are_bounded_and_resynchronise() {
        let mut input = vec![b'7'; 3_000_000];
        input.extend_from_slice(b"\nN2,1,2,3,4,5,6\n");
        let (items, max_buf) = run(&input, &[4096]);
        assert!(max_buf <= MAX_LINE + 4096, "buffered {max_buf} bytes");
        assert_eq!(reasons(&items), vec![RejectReason::TooLong]);
        assert_eq!(samples(&items), vec!["N2,1,2,3,4,5,6"]);
    }

    #[test]
    fn a_line_at_the_cap_is_accepted_and_one_over_is_not() {
        let ok = format!("#{}\r\n", "x".repeat(MAX_LINE - 1));
        let (items, _) = run(ok.as_bytes(), &[5]);
        assert!(matches!(items[..], [SouLine::Diagnostic(_)]), "{items:?}");
        let long = format!("#{}\n", "x".repeat(MAX_LINE));
        let (items, _) = run(long.as_bytes(), &[5]);
        assert_eq!(reasons(&items), vec![RejectReason::TooLong]);
        let (items, _) = run(long.as_bytes(), &[long.len()]);
        assert_eq!(reasons(&items), vec![RejectReason::TooLong]);
    }

    #[test]
    fn sou_id_change_on_a_port_is_rejected() {
        let (items, _) = run(b"N1,1,2,3,4,5,6\nN2,1,2,3,4,5,6\nN1,1,2,3,4,5,6\n", &[3]);
        assert_eq!(reasons(&items), vec![RejectReason::SouIdChanged]);
        assert_eq!(samples(&items).len(), 2);
    }

    #[test]
    fn torn_tail_at_eof_is_incomplete() {
        let (items, _) = run(b"N1,1,2,3,4,5,6\nN1,1,2,3", &[4]);
        assert_eq!(reasons(&items), vec![RejectReason::Incomplete]);
    }

    #[test]
    fn v1_and_v2_mix_per_port() {
        let v2 = format_v2("N1", 7, 1000, 0, [Some([1.0, 0.0, 0.0, 0.0]), Some([0.0, 1.0, 0.0, 0.0])]);
        let input = format!("N1,1,2,3,4,5,6\n{v2}\r\n");
        let (items, _) = run(input.as_bytes(), &[9]);
        assert_eq!(samples(&items), vec!["N1,1,2,3,4,5,6".to_string(), v2]);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        #[test]
        fn arbitrary_bytes_never_panic_nor_invent_samples(
            input in proptest::collection::vec(any::<u8>(), 0..2000),
            chunks in proptest::collection::vec(1usize..300, 1..8),
        ) {
            let (items, max_buf) = run(&input, &chunks);
            prop_assert!(max_buf <= MAX_LINE + 2 + 300);
            for s in samples(&items) {
                // Every sample is a whole line of the input.
                let framed_lf = format!("{s}\n");
                let found = input.windows(framed_lf.len()).any(|w| w == framed_lf.as_bytes())
                    || input.windows(framed_lf.len() + 1).any(|w| w == format!("{s}\r\n").as_bytes());
                prop_assert!(found, "sample {s:?} is not a line of the input");
            }
        }

        #[test]
        fn valid_lines_round_trip(
            lines in proptest::collection::vec(
                (0.0f64..=360.0, -90.0f64..=90.0, -180.0f64..=180.0, 0.0f64..=360.0, -90.0f64..=90.0, -180.0f64..=180.0),
                1..40),
            chunks in proptest::collection::vec(1usize..100, 1..5),
            crlf in any::<bool>(),
        ) {
            let texts: Vec<String> = lines
                .iter()
                .map(|&(a, b, c, d, e, f)| crate::line::format_v1("N4", [a, b, c], [d, e, f]))
                .collect();
            let end = if crlf { "\r\n" } else { "\n" };
            let input: String = texts.iter().map(|t| format!("{t}{end}")).collect();
            let (items, _) = run(input.as_bytes(), &chunks);
            prop_assert_eq!(samples(&items), texts.clone());
            for (item, &(a, _, _, _, _, f)) in items.iter().zip(&lines) {
                if let SouLine::Sample(p) = item {
                    if let Some(crate::Orientation::SouEuler { yaw, .. }) = p.nodes[0] {
                        prop_assert!((yaw - a).abs() <= 0.005 + 1e-9);
                    }
                    if let Some(crate::Orientation::SouEuler { roll, .. }) = p.nodes[1] {
                        prop_assert!((roll - f).abs() <= 0.005 + 1e-9);
                    }
                }
            }
        }
    }
}
