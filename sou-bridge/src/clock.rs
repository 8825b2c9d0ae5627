//! The bridge's time base: a monotonic clock anchored to UTC once, at start, with µs resolution.
//!
//! Arrival times never go backwards even if NTP steps the wall clock mid-session; they drift from
//! UTC only by the monotonic clock's rate error.

use std::time::{Instant, SystemTime, UNIX_EPOCH};

#[derive(Debug, Clone, Copy)]
pub struct UtcClock {
    anchor_utc_us: u64,
    anchor: Instant,
}

impl UtcClock {
    pub fn new() -> Self {
        let anchor = Instant::now();
        let utc = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_micros() as u64).unwrap_or(0);
        UtcClock { anchor_utc_us: utc, anchor }
    }

    /// Unix time in µs now.
    pub fn now_us(&self) -> u64 {
        self.at(Instant::now())
    }

    /// Unix time in µs of an instant (instants before the anchor map to the anchor).
    pub fn at(&self, i: Instant) -> u64 {
        self.anchor_utc_us + i.saturating_duration_since(self.anchor).as_micros() as u64
    }

    /// The UTC time of the anchor, µs: the bridge's epoch.
    pub fn anchor_us(&self) -> u64 {
        self.anchor_utc_us
    }
}

impl Default for UtcClock {
    fn default() -> Self {
        Self::new()
    }
}

/// Extends a device's 32-bit `micros()` to 64 bits across wraps (every 71.6 min).
#[derive(Debug, Default, Clone, Copy)]
pub struct DeviceClock {
    last: Option<u32>,
    high: u64,
}

impl DeviceClock {
    pub fn unwrap(&mut self, raw: u32) -> u64 {
        if let Some(last) = self.last {
            // A wrap: the counter went down by more than half its range. A smaller step back is a
            // device reset, which starts its clock again; we keep the high part as it is.
            if raw < last && last - raw > u32::MAX / 2 {
                self.high += 1 << 32;
            }
        }
        self.last = Some(raw);
        self.high + raw as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_and_anchored() {
        let c = UtcClock::new();
        let a = c.now_us();
        let b = c.now_us();
        assert!(b >= a && a >= c.anchor_us());
        // Anchored near the wall clock.
        let wall = SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_micros() as u64;
        assert!(wall.abs_diff(a) < 1_000_000);
    }

    #[test]
    fn device_clock_unwraps() {
        let mut d = DeviceClock::default();
        assert_eq!(d.unwrap(u32::MAX - 10), (u32::MAX - 10) as u64);
        assert_eq!(d.unwrap(5), (1u64 << 32) + 5);
        assert_eq!(d.unwrap(100), (1u64 << 32) + 100);
    }
}
