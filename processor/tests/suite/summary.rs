//! The summary reproduces the thesis's example (7.4.2) on a fixture built to have its statistics.

use mocap_process::clean::{clean_bytes, CleanOptions};
use mocap_process::summary::summarize;

/// Time stamps starting at `start` with the given intervals.
fn stamps(start: u64, intervals: &[u64]) -> Vec<u64> {
    let mut t = vec![start];
    for d in intervals {
        t.push(t.last().unwrap() + d);
    }
    t
}

/// `n` intervals: one `min`, one `max`, the rest `a` or `a + 1`, summing to `total`.
fn intervals(n: usize, total: u64, min: u64, max: u64, a: u64) -> Vec<u64> {
    let rest = n - 2;
    let extra = total - min - max - a * rest as u64;
    assert!(extra <= rest as u64);
    let mut v = vec![min];
    v.extend((0..rest).map(|i| if (i as u64) < extra { a + 1 } else { a }));
    v.push(max);
    v
}

#[test]
fn reproduces_the_thesis_example() {
    // The thesis's three SOUs: counts 2336/2350/2353, spans chosen so the means are its means.
    let n0 = stamps(0, &intervals(2335, 90036, 7, 50, 38));
    let n1 = stamps(5, &intervals(2349, 90070, 29, 47, 38));
    let n2 = stamps(10, &intervals(2352, 89879, 34, 42, 38));
    let mut lines: Vec<(u64, String)> = Vec::new();
    for (id, ts) in [("N0", &n0), ("N1", &n1), ("N2", &n2)] {
        for t in ts.iter() {
            lines.push((*t + 1000, format!("{},{id},180.00,1.00,-2.00,359.99,-89.50,179.25", t + 1000)));
        }
    }
    lines.sort();
    let text: String = lines.into_iter().map(|(_, l)| l + "\n").collect();
    let c = clean_bytes(text.as_bytes(), "fixture", &CleanOptions::default()).unwrap();
    let got = summarize(&c).to_string();
    // The layout: the thesis's, without its stray space after "7.00".
    let want = "Time Frame: 90.075 seconds\n\
                Node Count: 3\n\
                Node: N0|Data Count: 2336|MeanDelT: 38.559315|MinDelT: 7.00|MaxDelT: 50.00\n\
                Node: N1|Data Count: 2350|MeanDelT: 38.343976|MinDelT: 29.00|MaxDelT: 47.00\n\
                Node: N2|Data Count: 2353|MeanDelT: 38.213861|MinDelT: 34.00|MaxDelT: 42.00\n";
    assert_eq!(got, want);
}

#[test]
fn statistics_are_computed_from_clean_samples_only() {
    // N10 sorts after N2; the bad and duplicate lines do not count; the time is re-based.
    let text = "t_ms,SOU,yaw1,pitch1,roll1,yaw2,pitch2,roll2\n\
                500,N10,1,2,3,4,5,6\n\
                510,N2,1,2,3,4,5,6\n\
                530,N10,1,2,3,4,5,6\n\
                530,N10,9,9,9,9,9,9\n\
                540,N10,1,-,3,4,5,6\n\
                561,N10,1,2,3,4,5,6\n\
                575,N2,1,2,3,4,5,6\n";
    let c = clean_bytes(text.as_bytes(), "f", &CleanOptions::default()).unwrap();
    let s = summarize(&c);
    let got = s.to_string();
    // Independently: N2 at 10, 75 (one interval 65); N10 at 0, 30, 61 (30 and 31: mean 30.5).
    let want = "Time Frame: 0.075 seconds\nNode Count: 2\n\
                Node: N2|Data Count: 2|MeanDelT: 65.000000|MinDelT: 65.00|MaxDelT: 65.00\n\
                Node: N10|Data Count: 3|MeanDelT: 30.500000|MinDelT: 30.00|MaxDelT: 31.00\n";
    assert_eq!(got, want);
}
