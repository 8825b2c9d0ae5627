//! The thesis's data summary (section 7.4.2), printed when a session stops.

use std::collections::BTreeMap;

/// `Time Frame / Node Count / Node: …|Data Count|MeanDelT|MinDelT|MaxDelT` for (SOU, t_ms) rows.
pub fn thesis_summary(rows: &[(String, u64)]) -> String {
    let mut per: BTreeMap<&str, Vec<u64>> = BTreeMap::new();
    for (sou, t) in rows {
        per.entry(sou.as_str()).or_default().push(*t);
    }
    let (first, last) = rows.iter().fold((u64::MAX, 0), |(a, b), (_, t)| (a.min(*t), b.max(*t)));
    let frame = if rows.is_empty() { 0.0 } else { (last - first) as f64 / 1000.0 };
    let mut out = format!("Time Frame: {frame:.3} seconds\nNode Count: {}\n", per.len());
    for (sou, mut ts) in per {
        ts.sort_unstable();
        let d: Vec<f64> = ts.windows(2).map(|w| (w[1] - w[0]) as f64).collect();
        let (mean, min, max) = if d.is_empty() {
            (0.0, 0.0, 0.0)
        } else {
            (d.iter().sum::<f64>() / d.len() as f64, d.iter().cloned().fold(f64::MAX, f64::min), d.iter().cloned().fold(0.0, f64::max))
        };
        out.push_str(&format!("Node: {sou}|Data Count: {}|MeanDelT: {mean:.6}|MinDelT: {min:.2}|MaxDelT: {max:.2}\n", ts.len()));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout() {
        let rows: Vec<(String, u64)> =
            [("N1", 1000), ("N0", 1000), ("N0", 1038), ("N0", 1090), ("N1", 1040)].iter().map(|(s, t)| (s.to_string(), *t)).collect();
        assert_eq!(
            thesis_summary(&rows),
            "Time Frame: 0.090 seconds\nNode Count: 2\n\
             Node: N0|Data Count: 3|MeanDelT: 45.000000|MinDelT: 38.00|MaxDelT: 52.00\n\
             Node: N1|Data Count: 2|MeanDelT: 40.000000|MinDelT: 40.00|MaxDelT: 40.00\n"
        );
    }
}
