//! A raw-mode unit's clock on the bridge's: the offset and rate that map the unit's `micros()` to
//! the bridge's µs, estimated from arrivals.
//!
//! A frame's arrival is its time of validity plus a delay that is never negative: the reads, the
//! UART, and a USB adapter that delivers in bursts (up to 16 ms with FTDI's default latency timer).
//! So the mapping is the *lower envelope* of (unit time, arrival time): per block of 0.5 s of unit
//! time the earliest arrival relative to the current line is kept, and a line is fitted to the last
//! 60 blocks (30 s), trimmed of blocks that sit far above it (a busy bridge). The unit's oscillator
//! is off by up to 2 % (10 % over temperature), which its own Δt cannot show; the fitted rate is
//! what the gyro integration multiplies the unit's Δt by. What the envelope cannot know is the
//! minimum delay itself (≈ 1–2 ms: reads + UART + one USB poll): every unit's mapped times carry
//! it, so units on the same kind of adapter line up with each other to well under a millisecond.
//!
//! Invariants: mapped times are strictly increasing; the estimate never yields NaN (a degenerate fit
//! keeps the previous line).

use std::collections::VecDeque;

/// Unit time per envelope block, µs.
const BLOCK_US: f64 = 500_000.0;
/// Blocks in the fit (30 s).
const BLOCKS: usize = 60;
/// Blocks this far (µs) above the first fit are left out of the second.
const TRIM_US: f64 = 2_000.0;

/// The estimate of one unit's clock.
#[derive(Debug, Clone)]
pub struct UnitClock {
    /// The first sample: unit µs (unwrapped) and arrival µs. Everything is relative to it, in f64.
    origin: Option<(u64, u64)>,
    /// Bridge µs per unit µs.
    rate: f64,
    /// Bridge µs (relative to the origin's arrival) at unit µs 0 (relative to the origin).
    offset: f64,
    /// Completed blocks' envelope points (x = unit µs, y = arrival µs, both relative).
    blocks: VecDeque<(f64, f64)>,
    /// The current block: its index and its best point so far.
    current: Option<(i64, f64, f64)>,
    last_mapped: Option<u64>,
    /// How many times the fit has been updated.
    pub fits: u64,
}

impl Default for UnitClock {
    fn default() -> Self {
        UnitClock { origin: None, rate: 1.0, offset: 0.0, blocks: VecDeque::new(), current: None, last_mapped: None, fits: 0 }
    }
}

impl UnitClock {
    /// Bridge µs per unit µs (1.0 until the first fit).
    pub fn rate(&self) -> f64 {
        self.rate
    }

    /// Seconds of unit time the estimate spans.
    pub fn span_s(&self) -> f64 {
        match (self.blocks.front(), self.current) {
            (Some(f), Some((_, x, _))) => (x - f.0) / 1e6,
            _ => 0.0,
        }
    }

    /// Starts again (the unit reset, or its clock jumped); mapped times still never go back.
    pub fn reset(&mut self) {
        let (fits, last_mapped) = (self.fits, self.last_mapped);
        *self = UnitClock { fits, last_mapped, ..UnitClock::default() };
    }

    /// Takes one frame (unit µs unwrapped, arrival µs on the bridge's clock) and returns the frame's
    /// time of validity on the bridge's clock.
    pub fn observe(&mut self, unit_us: u64, arrival_us: u64) -> u64 {
        let (u0, a0) = *self.origin.get_or_insert((unit_us, arrival_us));
        let x = unit_us as f64 - u0 as f64;
        let y = arrival_us as f64 - a0 as f64;
        if self.blocks.is_empty() && self.current.is_none() {
            self.offset = y - x;
        }
        let block = (x / BLOCK_US).floor() as i64;
        match self.current {
            Some((b, _, _)) if b != block => {
                let (_, bx, by) = self.current.take().expect("matched Some");
                self.blocks.push_back((bx, by));
                while self.blocks.len() > BLOCKS {
                    self.blocks.pop_front();
                }
                self.fit();
                self.current = Some((block, x, y));
            }
            Some((b, bx, by)) => {
                if y - self.rate * x < by - self.rate * bx {
                    self.current = Some((b, x, y));
                }
            }
            None => self.current = Some((block, x, y)),
        }
        // Before the first fit the line follows the earliest arrival seen.
        if self.blocks.len() < 2 {
            self.offset = self.offset.min(y - self.rate * x);
        }
        let t = a0 as f64 + self.offset + self.rate * x;
        let mut t = if t.is_finite() && t > 0.0 { t.round() as u64 } else { arrival_us };
        // A time of validity is never after the arrival, and never repeats.
        t = t.min(arrival_us);
        if let Some(l) = self.last_mapped {
            t = t.max(l + 1);
        }
        self.last_mapped = Some(t);
        t
    }

    /// Fits the envelope line to the completed blocks.
    ///
    /// The reference is the line under every block that is highest at their mean unit time (the
    /// lower convex hull's edge across it: Moon, Skelly & Towsley, "Estimation and removal of clock
    /// skew from network delay measurements", 1999). Blocks that arrived late, however many and
    /// however they ramp, cannot lift or tilt it while on-time blocks lie on both sides of the
    /// middle; a least-squares line follows them (stretches 10 % behind tilted its rate by 9e-3 in
    /// `a_starved_bridge_does_not_tilt_the_rate`; this fit keeps it under 1e-4).
    /// The rate is then refined by least squares over the blocks within [`TRIM_US`] of that line,
    /// which averages the envelope's jitter, and shifted down under all of them.
    fn fit(&mut self) {
        if self.blocks.len() < 2 {
            return;
        }
        let pts: Vec<(f64, f64)> = self.blocks.iter().copied().collect();
        let Some((r, o)) = lower_envelope(&pts) else { return };
        let kept: Vec<(f64, f64)> = pts.iter().copied().filter(|&(x, y)| y - (o + r * x) < TRIM_US).collect();
        let (r, o) = if kept.len() >= 2 { line(&kept).unwrap_or((r, o)) } else { (r, o) };
        // The line must pass under every kept point: shift it down to the lowest residual.
        let low = kept.iter().map(|&(x, y)| y - (o + r * x)).fold(f64::INFINITY, f64::min);
        if r.is_finite() && o.is_finite() && low.is_finite() && (0.5..2.0).contains(&r) {
            self.rate = r;
            self.offset = o + low.min(0.0);
            self.fits += 1;
        }
    }
}

/// The line under every point of `pts` (sorted by x) that is highest at their mean x: the edge of
/// their lower convex hull that spans the mean. None if fewer than two distinct x.
fn lower_envelope(pts: &[(f64, f64)]) -> Option<(f64, f64)> {
    // Andrew's monotone chain, lower half: keep only left-to-right counter-clockwise turns.
    let mut hull: Vec<(f64, f64)> = Vec::with_capacity(pts.len());
    for &p in pts {
        if hull.last().is_some_and(|l| l.0 >= p.0) {
            // Not strictly increasing in x (never, for blocks): keep the lower point.
            let l = hull.pop().expect("checked");
            hull.push(if p.1 < l.1 { (l.0, p.1) } else { l });
            continue;
        }
        while hull.len() >= 2 {
            let (a, b) = (hull[hull.len() - 2], hull[hull.len() - 1]);
            let cross = (b.0 - a.0) * (p.1 - a.1) - (b.1 - a.1) * (p.0 - a.0);
            if cross <= 0.0 {
                hull.pop();
            } else {
                break;
            }
        }
        hull.push(p);
    }
    if hull.len() < 2 {
        return None;
    }
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / pts.len() as f64;
    let k = hull.windows(2).position(|w| w[1].0 >= mx).unwrap_or(hull.len() - 2);
    let (a, b) = (hull[k], hull[k + 1]);
    let r = (b.1 - a.1) / (b.0 - a.0);
    r.is_finite().then_some((r, a.1 - r * a.0))
}

/// Least-squares line y = o + r·x through `pts`; None if degenerate.
fn line(pts: &[(f64, f64)]) -> Option<(f64, f64)> {
    let n = pts.len() as f64;
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    if sxx <= 0.0 || !sxx.is_finite() {
        return None;
    }
    let r = sxy / sxx;
    Some((r, my - r * mx))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A unit whose oscillator runs `1/rate` too fast, sampling at 200 Hz of its own time, delivered
    /// through an adapter that holds frames for up to `burst_us` (a latency timer) plus jitter.
    /// Returns, per frame: (unit µs, arrival µs, true bridge µs of the reads).
    fn unit(rate: f64, offset_us: f64, unit0: u64, burst_us: f64, seconds: f64, seed: u64) -> Vec<(u64, u64, f64)> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut out = Vec::new();
        let n = (seconds * 200.0) as usize;
        let mut next_flush = 0.0;
        for k in 0..n {
            let unit_us = unit0 + k as u64 * 5000;
            let truth = offset_us + rate * (k as f64 * 5000.0);
            // Reads + UART: at least 1.5 ms, then the adapter flushes on its timer.
            let ready = truth + 1500.0 + rng.gen_range(0.0..100.0);
            while next_flush < ready {
                next_flush += burst_us;
            }
            let arrival = next_flush + rng.gen_range(0.0..300.0);
            out.push((unit_us, arrival as u64, truth));
        }
        out
    }

    #[test]
    fn the_rate_of_a_drifting_unit_is_found_through_bursty_arrivals() {
        for (rate, burst, seed) in [(1.02, 16_000.0, 1), (0.98, 16_000.0, 2), (1.0001, 1_000.0, 3), (1.0, 4_000.0, 4)] {
            let frames = unit(rate, 5e6, 3_000_000_000, burst, 40.0, seed);
            let mut c = UnitClock::default();
            let mut worst = 0.0f64;
            for (k, &(u, a, truth)) in frames.iter().enumerate() {
                let t = c.observe(u, a);
                if k as f64 / 200.0 > 20.0 {
                    assert!(t <= a, "a time of validity after its arrival");
                    // The envelope sits at the minimum delay (1.5 ms) above the truth.
                    worst = worst.max((t as f64 - truth - 1500.0).abs());
                }
            }
            let err = (c.rate() - rate).abs();
            assert!(err < 2e-5, "rate {rate}, burst {burst}: estimated {} (error {err:e})", c.rate());
            assert!(worst < 600.0, "rate {rate}, burst {burst}: mapped time off the envelope by {worst} µs");
        }
    }

    #[test]
    fn two_units_with_different_clocks_line_up() {
        let a = unit(1.015, 7e6, 10, 16_000.0, 30.0, 5);
        let b = unit(0.99, 7e6 + 2_500.0, 4_000_000_000, 16_000.0, 30.0, 6);
        let (mut ca, mut cb) = (UnitClock::default(), UnitClock::default());
        let ma: Vec<(f64, f64)> = a.iter().map(|&(u, r, t)| (ca.observe(u, r) as f64, t)).collect();
        let mb: Vec<(f64, f64)> = b.iter().map(|&(u, r, t)| (cb.observe(u, r) as f64, t)).collect();
        // After the warm-up, the mapped-minus-true error of both units agrees within 0.5 ms.
        let tail = |m: &[(f64, f64)]| m[m.len() / 2..].iter().map(|(x, t)| x - t).sum::<f64>() / (m.len() - m.len() / 2) as f64;
        let (ea, eb) = (tail(&ma), tail(&mb));
        assert!((ea - eb).abs() < 500.0, "unit A maps {ea:.0} µs late, unit B {eb:.0} µs");
    }

    /// A starved bridge falls behind: it reads a port later and later (the port's buffer holds the
    /// frames) until it catches up. Arrivals in such a stretch are late by a ramp, up to 0.4 s (a
    /// pty's 4 KB of 52-byte frames), for seconds at a time.
    fn starved(frames: &mut [(u64, u64, f64)], stretches: &[(f64, f64)]) {
        for f in frames.iter_mut() {
            let s = f.2 / 1e6;
            for &(from, len) in stretches {
                if (from..from + len).contains(&s) {
                    // Behind by 10 % of real time, at most 0.4 s; caught up at the stretch's end.
                    f.1 += (((s - from) * 0.1).min(0.4) * 1e6) as u64;
                }
            }
        }
    }

    #[test]
    fn a_starved_bridge_does_not_tilt_the_rate() {
        for (rate, burst, seed) in [(1.015, 1_000.0, 11), (0.99, 16_000.0, 12), (1.0, 4_000.0, 13)] {
            let mut frames = unit(rate, 2e6, 7, burst, 60.0, seed);
            // From 8 s on; each stretch shorter than half the data before it (no estimator can tell
            // a longer one from the unit's clock slowing down).
            starved(&mut frames, &[(8.0, 3.5), (14.0, 6.0), (24.0, 3.0), (31.0, 8.0), (45.0, 5.0)]);
            let mut c = UnitClock::default();
            let mut worst = 0.0f64;
            for &(u, a, truth) in &frames {
                c.observe(u, a);
                if truth / 1e6 > 8.0 {
                    worst = worst.max((c.rate() - rate).abs());
                }
            }
            // 1e-4 of rate error moves a trial's orientation by up to 0.09° (issue 12).
            assert!(worst < 1e-4, "rate {rate}, burst {burst}: worst rate error {worst:e} while starved");
        }
    }

    #[test]
    fn a_busy_bridge_does_not_bend_the_line_and_times_stay_increasing() {
        let mut frames = unit(1.01, 1e6, 0, 1_000.0, 40.0, 7);
        // The bridge stalls for 300 ms twice: everything in those stalls arrives late.
        for f in frames.iter_mut() {
            let s = f.2 / 1e6;
            if (12.0..12.3).contains(&s) || (25.0..25.3).contains(&s) {
                f.1 += 300_000;
            }
        }
        let mut c = UnitClock::default();
        let mut last = 0;
        for &(u, a, _) in &frames {
            let t = c.observe(u, a);
            assert!(t > last);
            last = t;
        }
        assert!((c.rate() - 1.01).abs() < 5e-5, "rate {}", c.rate());
    }
}
