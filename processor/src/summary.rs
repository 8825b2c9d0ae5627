//! The thesis's data summary (7.4.2): the time frame, the SOU count and, per SOU, the sample count and
//! the mean, min and max of consecutive time-stamp differences.

use crate::clean::Cleaned;

/// Per-SOU figures of the summary.
#[derive(Debug, Clone, PartialEq)]
pub struct SouSummary {
    pub id: String,
    pub count: usize,
    /// NaN when the SOU has a single sample.
    pub mean_dt_ms: f64,
    pub min_dt_ms: f64,
    pub max_dt_ms: f64,
}

impl SouSummary {
    /// Mean sample rate in Hz (NaN for a single sample).
    pub fn rate_hz(&self) -> f64 {
        1000.0 / self.mean_dt_ms
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// (last − first clean time stamp) in seconds.
    pub time_frame_s: f64,
    pub sous: Vec<SouSummary>,
}

pub fn summarize(c: &Cleaned) -> Summary {
    let last = c.sous.iter().filter_map(|s| s.t_ms.last().copied()).fold(0.0f64, f64::max);
    let sous = c
        .sous
        .iter()
        .map(|s| {
            let (mut sum, mut min, mut max) = (0.0, f64::INFINITY, f64::NEG_INFINITY);
            for w in s.t_ms.windows(2) {
                let d = w[1] - w[0];
                sum += d;
                min = min.min(d);
                max = max.max(d);
            }
            let n = s.t_ms.len().saturating_sub(1);
            let (mean, min, max) = if n == 0 { (f64::NAN, f64::NAN, f64::NAN) } else { (sum / n as f64, min, max) };
            SouSummary { id: s.id.clone(), count: s.t_ms.len(), mean_dt_ms: mean, min_dt_ms: min, max_dt_ms: max }
        })
        .collect();
    // Time is re-based, so the first clean stamp is 0.
    Summary { time_frame_s: last / 1000.0, sous }
}

impl std::fmt::Display for Summary {
    /// Exactly the layout of the issue (the thesis's, without its stray space after MinDelT).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "Time Frame: {:.3} seconds", self.time_frame_s)?;
        writeln!(f, "Node Count: {}", self.sous.len())?;
        for s in &self.sous {
            writeln!(
                f,
                "Node: {}|Data Count: {}|MeanDelT: {:.6}|MinDelT: {:.2}|MaxDelT: {:.2}",
                s.id, s.count, s.mean_dt_ms, s.min_dt_ms, s.max_dt_ms
            )?;
        }
        Ok(())
    }
}
