//! Cleaning: strict fields, ranges, duplicates, fixed-length skips, re-basing, the report, bad input.

use mocap_process::clean::{clean_bytes, fast_v1, CleanError, CleanOptions, DropReason};
use mocap_wire::line::{parse_line, RejectReason};
use mocap_wire::sample::Orientation;

fn clean(text: &str) -> mocap_process::Cleaned {
    clean_bytes(text.as_bytes(), "in.csv", &CleanOptions::default()).unwrap()
}

fn reasons(c: &mocap_process::Cleaned) -> Vec<(usize, String)> {
    c.dropped.iter().map(|d| (d.line, d.reason.to_string())).collect()
}

#[test]
fn header_is_optional_and_time_is_rebased() {
    let body = "1000,N0,10,1,2,3,4,5\n1038,N0,11,1,2,3,4,5\n1020,N1,0,0,0,0,0,0\n";
    let a = clean(body);
    let b = clean(&format!("t_ms,SOU,yaw1,pitch1,roll1,yaw2,pitch2,roll2\n{body}"));
    for c in [&a, &b] {
        assert!(c.dropped.is_empty());
        assert_eq!(c.t0_ms, 1000.0);
        assert_eq!(c.sou("N0").unwrap().t_ms, vec![0.0, 38.0]);
        assert_eq!(c.sou("N1").unwrap().t_ms, vec![20.0]);
        assert_eq!(c.sou("N0").unwrap().angles[1], [11.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
    }
    // Line numbers count the header.
    assert_eq!(b.sou("N1").unwrap().line, vec![4]);
}

#[test]
fn dynamic_cleaning_is_strict_where_the_thesis_regex_is_not() {
    // Each of these matches ^[0-9]+,[a-zA-Z0-9]+(,[\-0-9\.]+){6}$ but is not a reading.
    let text = "0,N0,1,2,3,4,5,6\n\
                10,N0,-,2,3,4,5,6\n\
                20,N0,1.2.3,2,3,4,5,6\n\
                30,N0,1,2,3,4,5,--6\n\
                40,N0,361,2,3,4,5,6\n\
                50,N0,1,90.01,3,4,5,6\n\
                60,N0,1,2,-180.5,4,5,6\n\
                70,N0,1,2,3,4,5\n\
                80,N0,nan,2,3,4,5,6\n\
                x,N0,1,2,3,4,5,6\n\
                -5,N0,1,2,3,4,5,6\n\
                90,N-0,1,2,3,4,5,6\n\
                # MPU at 0x69 not found\n\
                \n\
                100,#debug\n\
                110,N0,360,-90,180,0,90,-180\n";
    let c = clean(text);
    assert_eq!(
        reasons(&c),
        vec![
            (2, "bad_number".into()),
            (3, "bad_number".into()),
            (4, "bad_number".into()),
            (5, "out_of_range".into()),
            (6, "out_of_range".into()),
            (7, "out_of_range".into()),
            (8, "field_count".into()),
            (9, "bad_number".into()),
            (10, "bad_time".into()),
            (11, "bad_time".into()),
            (12, "bad_sou_id".into()),
            (13, "field_count".into()),
            (14, "empty".into()),
            (15, "diagnostic".into()),
        ]
    );
    assert_eq!(c.sou("N0").unwrap().t_ms, vec![0.0, 110.0]);
    let report = c.report();
    assert!(report.contains("in.csv:3: bad_number: 20,N0,1.2.3,2,3,4,5,6"), "{report}");
    assert!(report.contains("16 lines read, 2 clean samples, 14 dropped"), "{report}");
}

#[test]
fn repeated_sou_and_time_keeps_the_first() {
    let c = clean("0,N0,1,0,0,0,0,0\n0,N0,2,0,0,0,0,0\n0,N1,3,0,0,0,0,0\n40,N0,4,0,0,0,0,0\n");
    assert_eq!(reasons(&c), vec![(2, "duplicate".into())]);
    let n0 = c.sou("N0").unwrap();
    assert_eq!(n0.angles.iter().map(|a| a[0]).collect::<Vec<_>>(), vec![1.0, 4.0]);
}

#[test]
fn fixed_length_cleaning() {
    let text = "t_ms,SOU,yaw1,pitch1,roll1,yaw2,pitch2,roll2\n\
                garbage from the serial port\n\
                5000,N0,1,0,0,0,0,0\n\
                5500,N1,1,0,0,0,0,0\n\
                6000,N0,1,0,0,0,0,0\n\
                7100,N1,1,0,0,0,0,0\n";
    let opts = CleanOptions { skip_lines: 1, skip_seconds: 1.0, ..Default::default() };
    let c = clean_bytes(text.as_bytes(), "in.csv", &opts).unwrap();
    // Line 2 by --skip-lines; 5000 and 5500 are before 5000 + 1 s.
    assert_eq!(reasons(&c), vec![(2, "skip_lines".into()), (3, "skip_seconds".into()), (4, "skip_seconds".into())]);
    assert_eq!(c.t0_ms, 6000.0);
    assert_eq!(c.sou("N0").unwrap().t_ms, vec![0.0]);
    assert_eq!(c.sou("N1").unwrap().t_ms, vec![1100.0]);
}

#[test]
fn crlf_and_incomplete_last_line() {
    let c = clean("0,N0,1,0,0,0,0,0\r\n40,N0,1,0,0,0,0,0\r\n80,N0,1,0,0,0,0,0");
    assert_eq!(c.sou("N0").unwrap().t_ms.len(), 2);
    assert_eq!(reasons(&c), vec![(3, "incomplete".into())]);
}

#[test]
fn bad_input_is_a_clear_error() {
    let e = clean_bytes(b"", "empty.csv", &CleanOptions::default()).unwrap_err().to_string();
    assert!(e.contains("empty.csv") && e.contains("no clean samples"), "{e}");
    let e = clean_bytes(b"junk\nnan,N0,1,2,3,4,5,6\n", "bad.csv", &CleanOptions::default()).unwrap_err().to_string();
    assert!(e.contains("bad.csv") && e.contains("2 dropped: 1 field_count, 1 bad_time; the first, line 1: \"junk\""), "{e}");
    let back = "100,N0,1,0,0,0,0,0\n140,N0,1,0,0,0,0,0\n120,N0,1,0,0,0,0,0\n";
    let e = clean_bytes(back.as_bytes(), "back.csv", &CleanOptions::default()).unwrap_err();
    assert!(matches!(e, CleanError::Backwards { line: 3, .. }), "{e:?}");
    let msg = e.to_string();
    assert!(msg.contains("back.csv:3") && msg.contains("N0") && msg.contains("backwards"), "{msg}");
    let c = clean_bytes(back.as_bytes(), "back.csv", &CleanOptions { drop_backwards: true, ..Default::default() }).unwrap();
    assert_eq!(c.dropped[0].reason, DropReason::TimeBackwards);
    assert!(clean_bytes(b"0,N0,1,0,0,0,0,0\n", "x", &CleanOptions { skip_seconds: f64::NAN, ..Default::default() }).is_err());
}

/// The fast path accepts exactly what the wire crate's parser accepts, with the same numbers.
#[test]
fn fast_path_agrees_with_the_wire_parser() {
    let base =
        ["N1,359.99,-12.50,170.25,0.00,90.00,-180.00", "N0,360,-90,180,0,90,-180", "A7b,1,2,3,4,5,6", "N1234567890123456,1,2,3,4,5,6"];
    let junk = ["", "-", ".", "1", "9", ",", "e", "x", " ", "+", "\t", "#", "$", "0.", "-0", "360.001", "\u{e9}"];
    let mut rng = mocap_process::synth::Rng::new(3);
    let mut checked = 0;
    for b in base {
        for _ in 0..3000 {
            let mut s: Vec<char> = b.chars().collect();
            for _ in 0..1 + rng.next_u64() % 3 {
                let pos = (rng.next_u64() as usize) % (s.len() + 1);
                match rng.next_u64() % 3 {
                    0 if pos < s.len() => {
                        s.remove(pos);
                    }
                    1 if pos < s.len() => s[pos] = junk[rng.next_u64() as usize % junk.len()].chars().next().unwrap_or('1'),
                    _ => {
                        for c in junk[rng.next_u64() as usize % junk.len()].chars().rev() {
                            s.insert(pos, c);
                        }
                    }
                }
            }
            let line: String = s.into_iter().collect();
            let fast = fast_v1(line.as_bytes());
            let slow = parse_line(line.as_bytes());
            match (&fast, &slow) {
                (Some((sou, a)), Ok(Some(p))) => {
                    assert_eq!(*sou, p.sou, "{line:?}");
                    let Some(Orientation::SouEuler { yaw, pitch, roll }) = p.nodes[1] else { panic!() };
                    assert_eq!([a[3], a[4], a[5]], [yaw, pitch, roll], "{line:?}");
                }
                (None, Err(_)) | (None, Ok(None)) => {}
                (None, Ok(Some(p))) => {
                    assert_ne!(p.format, mocap_wire::LineFormat::V1, "fast path rejects a valid line {line:?}")
                }
                (Some(_), _) => panic!("fast path accepts {line:?}, the wire parser says {slow:?}"),
            }
            checked += 1;
        }
    }
    assert_eq!(checked, 12000);
    assert_eq!(parse_line(b"N1,1,2,3,4,5").unwrap_err(), RejectReason::FieldCount);
}
