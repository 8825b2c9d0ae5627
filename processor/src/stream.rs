//! `mocap-process stream`: the causal stages, live. Where a sample is smoothed on the network.
//!
//! [`Streamer`] is the whole engine and touches neither the network nor the clock: time comes from
//! the samples (the bridge's arrival stamps), so replaying the same samples gives the same frames.
//!
//! Each input sample updates its nodes' short histories of world orientations. Frames are made on a
//! uniform clock (`rate`) at `T = newest sample time − delay`: every node's world orientation is
//! SLERP-interpolated at `T` between its bracketing samples (SOUs are not synchronised; the delay
//! lets the slower ones catch up), then optionally T-pose calibrated ([`Calibration`]), then turned
//! into relative rotations `q_parent⁻¹ ⊗ q_child` over the body tree, then optionally smoothed per
//! node (one-euro: no lag; quat-gaussian: a fixed lag of ⌊4σ+½⌋ frames).
//!
//! Inputs are raw [`SouSample`]s (`mocap/<rig>/sou/*`) or the [`PoseFrame`]s of another processor
//! (`<prefix>/pose`), so processors chain: smoother → T-pose → anything else.

use std::collections::VecDeque;

use mocap_body::rotation::{from_orientation, from_wxyz, Rot};
use mocap_body::{node_id, Body};
use mocap_wire::{JointSample, PoseFrame, PoseJoint, SouSample, WIRE_VERSION};

use crate::interp::slerp;
use crate::smooth::{OneEuroRot, QuatGaussianLag};
use crate::tpose::Calibration;

/// A live smoothing stage.
#[derive(Debug, Clone, PartialEq)]
pub enum LiveSmooth {
    None,
    OneEuro {
        mincutoff: f64,
        beta: f64,
        dcutoff: f64,
    },
    /// Fixed lag: σ in frames.
    QuatGaussian {
        sigma: f64,
    },
}

impl LiveSmooth {
    /// From a `--smooth` spec; only the causal ones are accepted live.
    pub fn from_spec(spec: &crate::SmoothSpec) -> Result<LiveSmooth, String> {
        match spec {
            crate::SmoothSpec::None => Ok(LiveSmooth::None),
            crate::SmoothSpec::OneEuro { mincutoff, beta, dcutoff } => {
                Ok(LiveSmooth::OneEuro { mincutoff: *mincutoff, beta: *beta, dcutoff: *dcutoff })
            }
            crate::SmoothSpec::QuatGaussian { sigma } => Ok(LiveSmooth::QuatGaussian { sigma: *sigma }),
            other => Err(format!("{other:?} is not causal; live smoothing is one-euro, quat-gaussian or none")),
        }
    }
}

enum Smoother {
    None,
    OneEuro(OneEuroRot),
    Lag(QuatGaussianLag),
}

/// How far behind the newest sample frames are made.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Delay {
    /// A fixed delay, µs.
    Fixed(u64),
    /// Follows the inputs ([`DelayEstimator`]): the 99th percentile of how far the slowest node's
    /// newest sample trails the newest sample of all, over the last 10 s, plus a margin, within
    /// [`AUTO_MIN_US`, `AUTO_MAX_US`].
    Auto,
}

/// Bounds of [`Delay::Auto`], µs.
pub const AUTO_MIN_US: u64 = 5_000;
pub const AUTO_MAX_US: u64 = 250_000;
/// [`Delay::Auto`] before it has a second of inputs.
pub const AUTO_START_US: u64 = 60_000;

/// The automatic alignment delay: per input sample, how far the node that is furthest behind
/// trails the newest sample (time stamps only: no clock is read), kept as a histogram of 1 ms bins
/// per second of stamp time over the last 10 s. Nodes silent for over a second do not count (a
/// unit that is gone must not hold every frame back).
#[derive(Debug, Clone)]
pub struct DelayEstimator {
    /// Per second slot: (slot index, histogram of 1 ms bins up to AUTO_MAX).
    slots: VecDeque<(u64, Vec<u32>)>,
    current_us: u64,
    last_update: u64,
}

const BINS: usize = (AUTO_MAX_US / 1000) as usize + 1;
/// Added to the percentile: the frame must fall strictly inside a bracket.
const AUTO_MARGIN_US: u64 = 2_000;

impl Default for DelayEstimator {
    fn default() -> Self {
        DelayEstimator { slots: VecDeque::new(), current_us: AUTO_START_US, last_update: 0 }
    }
}

impl DelayEstimator {
    /// The delay to use now, µs.
    pub fn delay_us(&self) -> u64 {
        self.current_us
    }

    /// One observation at stamp time `newest_us`: the slowest active node trails by `behind_us`.
    pub fn observe(&mut self, newest_us: u64, behind_us: u64) {
        let slot = newest_us / 1_000_000;
        if self.slots.back().is_none_or(|(s, _)| *s != slot) {
            self.slots.push_back((slot, vec![0; BINS]));
            while self.slots.front().is_some_and(|(s, _)| *s + 10 < slot) {
                self.slots.pop_front();
            }
        }
        let bin = ((behind_us / 1000) as usize).min(BINS - 1);
        if let Some((_, h)) = self.slots.back_mut() {
            h[bin] += 1;
        }
        if newest_us >= self.last_update + 500_000 {
            self.last_update = newest_us;
            self.update();
        }
    }

    fn update(&mut self) {
        if self.slots.len() < 2 {
            return;
        }
        let mut total = [0u64; BINS];
        for (_, h) in &self.slots {
            for (t, x) in total.iter_mut().zip(h) {
                *t += *x as u64;
            }
        }
        let n: u64 = total.iter().sum();
        let want = n - n / 100;
        let mut acc = 0;
        let mut q99 = BINS - 1;
        for (i, c) in total.iter().enumerate() {
            acc += c;
            if acc >= want {
                q99 = i;
                break;
            }
        }
        // Bin i holds [i, i+1) ms: its upper end, plus the margin.
        let d = (q99 as u64 + 1) * 1000 + AUTO_MARGIN_US;
        self.current_us = d.clamp(AUTO_MIN_US, AUTO_MAX_US);
    }
}

#[derive(Debug, Clone)]
pub struct StreamSettings {
    /// Frames per second.
    pub rate: f64,
    /// How far behind the newest sample frames are made.
    pub delay: Delay,
    /// Calibrate on the T-pose over this many seconds from the first frame.
    pub tpose_leading_s: Option<f64>,
    pub smooth: LiveSmooth,
}

/// T-pose collection in progress: frames until `until_us`, world orientations per node.
struct Collecting {
    until_us: u64,
    samples: Vec<Vec<Rot>>,
}

/// The streaming engine.
pub struct Streamer {
    body: Body,
    settings: StreamSettings,
    epoch: u64,
    /// Per node (body order): recent (t_us, world rotation).
    hist: Vec<VecDeque<(u64, Rot)>>,
    newest_us: u64,
    next_frame_us: Option<u64>,
    seq: u64,
    calibration: Option<Calibration>,
    collecting: Option<Collecting>,
    tpose_requested: Option<f64>,
    smoothers: Vec<Smoother>,
    /// Frames waiting for a lagging smoother: (t_us).
    lag_times: VecDeque<u64>,
    pub unknown_nodes: u64,
    /// Newest stamp of each node (body order).
    latest: Vec<u64>,
    auto: DelayEstimator,
}

impl Streamer {
    pub fn new(body: Body, settings: StreamSettings, epoch: u64) -> Streamer {
        let n = body.nodes().len();
        let smoothers = (0..n)
            .map(|_| match &settings.smooth {
                LiveSmooth::None => Smoother::None,
                LiveSmooth::OneEuro { mincutoff, beta, dcutoff } => Smoother::OneEuro(OneEuroRot::new(*mincutoff, *beta, *dcutoff)),
                LiveSmooth::QuatGaussian { sigma } => Smoother::Lag(QuatGaussianLag::new(*sigma)),
            })
            .collect();
        let tpose_requested = settings.tpose_leading_s;
        Streamer {
            body,
            settings,
            epoch,
            hist: vec![VecDeque::new(); n],
            newest_us: 0,
            next_frame_us: None,
            seq: 0,
            calibration: None,
            collecting: None,
            tpose_requested,
            smoothers,
            lag_times: VecDeque::new(),
            unknown_nodes: 0,
            latest: vec![0; n],
            auto: DelayEstimator::default(),
        }
    }

    /// The alignment delay in use now, µs.
    pub fn delay_us(&self) -> u64 {
        match self.settings.delay {
            Delay::Fixed(d) => d,
            Delay::Auto => self.auto.delay_us(),
        }
    }

    /// After an input: how far the slowest node that is still delivering trails the newest sample.
    fn observe_lag(&mut self) {
        if self.settings.delay != Delay::Auto {
            return;
        }
        let newest = self.newest_us;
        let behind = self
            .latest
            .iter()
            .filter(|&&l| l > 0 && newest.saturating_sub(l) <= 1_000_000)
            .map(|&l| newest.saturating_sub(l))
            .max()
            .unwrap_or(0);
        self.auto.observe(newest, behind);
    }

    pub fn body(&self) -> &Body {
        &self.body
    }

    /// Calibrate on the T-pose over the next `seconds` of frames (the wearer stands still in it).
    pub fn request_tpose(&mut self, seconds: f64) {
        self.tpose_requested = Some(seconds.max(0.1));
    }

    pub fn calibrated(&self) -> Option<&Calibration> {
        self.calibration.as_ref()
    }

    pub fn collecting_tpose(&self) -> bool {
        self.collecting.is_some() || self.tpose_requested.is_some()
    }

    fn period_us(&self) -> u64 {
        (1e6 / self.settings.rate).round().max(1.0) as u64
    }

    fn record(&mut self, i: usize, t_us: u64, q: Rot) {
        let h = &mut self.hist[i];
        // Keep time order (a sample older than the newest is placed where it belongs).
        let pos = h.iter().rposition(|(t, _)| *t <= t_us).map(|p| p + 1).unwrap_or(0);
        if pos > 0 && h[pos - 1].0 == t_us {
            h[pos - 1].1 = q;
        } else {
            h.insert(pos, (t_us, q));
        }
        self.newest_us = self.newest_us.max(t_us);
        self.latest[i] = self.latest[i].max(t_us);
    }

    /// Feeds one raw SOU sample; returns the frames that became due.
    pub fn push_sou(&mut self, s: &SouSample) -> Vec<PoseFrame> {
        for (k, n) in s.nodes.iter().enumerate() {
            let Some(o) = n else { continue };
            let Some(i) = self.body.index_of(&node_id(&s.sou, k)) else {
                self.unknown_nodes += 1;
                continue;
            };
            if let Some(q) = from_orientation(o) {
                self.record(i, s.t_us, q);
            }
        }
        self.observe_lag();
        self.frames()
    }

    /// Feeds a frame of another processor (relative rotations); returns the frames that became due.
    pub fn push_pose(&mut self, f: &PoseFrame) -> Vec<PoseFrame> {
        // Forward kinematics back to world orientations.
        let n = self.body.nodes().len();
        let mut world: Vec<Option<Rot>> = vec![None; n];
        let rel: std::collections::HashMap<&str, Rot> = f.joints.iter().filter_map(|j| Some((j.node.as_str(), from_wxyz(j.q)?))).collect();
        for i in 0..n {
            let id = self.body.nodes()[i].id.as_str();
            let Some(r) = rel.get(id) else {
                self.unknown_nodes += 1;
                continue;
            };
            world[i] = match self.body.parent_index(i) {
                None => Some(*r),
                Some(p) => world[p].map(|wp| wp * r),
            };
        }
        for (i, w) in world.into_iter().enumerate() {
            if let Some(w) = w {
                self.record(i, f.t_us, w);
            }
        }
        self.observe_lag();
        self.frames()
    }

    /// Every node's world orientation at `t`: SLERP between bracketing samples, the nearest sample
    /// outside them, or (no sample yet) its parent's orientation.
    fn world_at(&self, t: u64) -> Vec<Rot> {
        let mut out: Vec<Rot> = Vec::with_capacity(self.hist.len());
        for (i, h) in self.hist.iter().enumerate() {
            let after = h.iter().position(|(ts, _)| *ts >= t);
            let q = match (after, h.len()) {
                (_, 0) => match self.body.parent_index(i) {
                    Some(p) => out[p],
                    None => Rot::identity(),
                },
                (Some(0), _) => h[0].1,
                (Some(j), _) => {
                    let (t0, q0) = h[j - 1];
                    let (t1, q1) = h[j];
                    let s = if t1 > t0 { (t - t0) as f64 / (t1 - t0) as f64 } else { 1.0 };
                    slerp(&q0, &q1, s)
                }
                (None, len) => h[len - 1].1,
            };
            out.push(q);
        }
        out
    }

    fn frames(&mut self) -> Vec<PoseFrame> {
        let mut out = Vec::new();
        let period = self.period_us();
        let horizon = self.newest_us.saturating_sub(self.delay_us());
        let mut next = match self.next_frame_us {
            Some(n) => n,
            None => {
                // The first frame once every node has been seen (or 2 s of data passed without some).
                let first = self.hist.iter().filter_map(|h| h.front().map(|x| x.0)).min().unwrap_or(0);
                let all = self.hist.iter().all(|h| !h.is_empty());
                if !all && self.newest_us < first + 2_000_000 {
                    return out;
                }
                let start = self.hist.iter().filter_map(|h| h.front().map(|x| x.0)).max().unwrap_or(first);
                start.div_ceil(period) * period
            }
        };
        while next <= horizon {
            if let Some(f) = self.frame(next) {
                out.push(f);
            }
            next += period;
        }
        self.next_frame_us = Some(next);
        // Forget what no future frame needs (keep the last sample at or before the next frame).
        for h in &mut self.hist {
            while h.len() > 1 && h[1].0 <= next {
                h.pop_front();
            }
        }
        out
    }

    fn frame(&mut self, t: u64) -> Option<PoseFrame> {
        let mut world = self.world_at(t);
        // T-pose: collect, then calibrate.
        if let Some(secs) = self.tpose_requested.take() {
            self.collecting = Some(Collecting { until_us: t + (secs * 1e6) as u64, samples: vec![Vec::new(); world.len()] });
        }
        if let Some(c) = &mut self.collecting {
            for (i, q) in world.iter().enumerate() {
                c.samples[i].push(*q);
            }
            if t >= c.until_us {
                let c = self.collecting.take().expect("collecting");
                let refs: Vec<&[Rot]> = c.samples.iter().map(|v| v.as_slice()).collect();
                match Calibration::from_samples(&refs) {
                    Ok(cal) => {
                        let worst = cal.spread_deg.iter().cloned().fold(0.0, f64::max);
                        tracing::info!("T-pose calibrated over {} frames (largest movement {worst:.1}°)", c.samples[0].len());
                        self.calibration = Some(cal);
                    }
                    Err(i) => tracing::warn!("T-pose calibration failed: no samples for node {}", self.body.nodes()[i].id),
                }
            }
        }
        if let Some(cal) = &self.calibration {
            for (i, q) in world.iter_mut().enumerate() {
                *q = cal.apply(i, q);
            }
        }
        let rel: Vec<Rot> = (0..world.len())
            .map(|i| match self.body.parent_index(i) {
                Some(p) => world[p].inverse() * world[i],
                None => world[i],
            })
            .collect();
        let t_s = t as f64 / 1e6;
        let lagging = matches!(self.settings.smooth, LiveSmooth::QuatGaussian { .. });
        if lagging {
            self.lag_times.push_back(t);
        }
        // Every node's smoother sees every frame; a lagging one answers for an earlier frame (all
        // nodes alike), or not yet.
        let outs: Vec<Option<Rot>> = rel
            .iter()
            .zip(self.smoothers.iter_mut())
            .map(|(q, sm)| match sm {
                Smoother::None => Some(*q),
                Smoother::OneEuro(f) => Some(f.update(t_s, q)),
                Smoother::Lag(f) => f.push(t_s, q).map(|(_, q)| q),
            })
            .collect();
        if outs.iter().any(Option::is_none) {
            return None;
        }
        let smoothed: Vec<Rot> = outs.into_iter().flatten().collect();
        let lag_t = if lagging { self.lag_times.pop_front() } else { None };
        let t_out = lag_t.unwrap_or(t);
        let joints =
            self.body.nodes().iter().zip(&smoothed).map(|(n, q)| PoseJoint { node: n.id.clone(), q: [q.w, q.i, q.j, q.k] }).collect();
        let f = PoseFrame { format: WIRE_VERSION, epoch: self.epoch, seq: self.seq, t_us: t_out, joints };
        self.seq += 1;
        Some(f)
    }

    /// The per-node samples of a frame, for `<prefix>/joint/<node>`.
    pub fn joints_of(&self, f: &PoseFrame) -> Vec<JointSample> {
        f.joints
            .iter()
            .enumerate()
            .map(|(i, j)| JointSample {
                format: WIRE_VERSION,
                epoch: f.epoch,
                seq: f.seq,
                t_us: f.t_us,
                node: j.node.clone(),
                parent: self.body.parent_index(i).map(|p| self.body.nodes()[p].id.clone()),
                q: j.q,
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocap_body::rotation::{from_euler_zyx, to_sou_euler, EulerZyx};
    use mocap_wire::Orientation;

    fn sample(sou: &str, seq: u64, t_us: u64, q0: Rot, q1: Rot) -> SouSample {
        let e = |q: Rot| {
            let e = to_sou_euler(&q);
            Some(Orientation::SouEuler { yaw: e.yaw, pitch: e.pitch, roll: e.roll })
        };
        SouSample { format: WIRE_VERSION, sou: sou.into(), epoch: 1, seq, t_us, device: None, nodes: [e(q0), e(q1)] }
    }

    fn yaw(d: f64) -> Rot {
        from_euler_zyx(EulerZyx { yaw: d, pitch: 0.0, roll: 0.0 })
    }

    fn settings(smooth: LiveSmooth) -> StreamSettings {
        StreamSettings { rate: 100.0, delay: Delay::Fixed(50_000), tpose_leading_s: None, smooth }
    }

    /// Two unsynchronised SOUs of a 4-node chain; the child SOU lags its parent by 13 ms.
    fn chain() -> Body {
        let n = |id: &str, p: Option<&str>| mocap_body::Node {
            id: id.into(),
            parent: p.map(Into::into),
            segment: id.into(),
            offset: [0.0; 3],
            direction: [0.0, 0.0, 1.0],
            length: 0.1,
        };
        Body::new(
            "chain".into(),
            String::new(),
            vec![n("A0_0", None), n("A0_1", Some("A0_0")), n("A1_0", Some("A0_1")), n("A1_1", Some("A1_0"))],
            "t",
        )
        .unwrap()
    }

    #[test]
    fn relative_rotations_with_parent_interpolated_in_time() {
        // A0 turns at 90°/s; A1_0 is fixed 30° ahead of A0_1 in yaw. Samples at 40 ms, offset 13 ms.
        let mut s = Streamer::new(chain(), settings(LiveSmooth::None), 7);
        let mut frames = Vec::new();
        for k in 0..100u64 {
            let ta = k * 40_000;
            let tb = ta + 13_000;
            let ya = 90.0 * ta as f64 / 1e6;
            let yb = 90.0 * tb as f64 / 1e6;
            frames.extend(s.push_sou(&sample("A0", k, ta, yaw(ya), yaw(ya))));
            frames.extend(s.push_sou(&sample("A1", k, tb, yaw(yb + 30.0), yaw(yb + 30.0))));
        }
        assert!(frames.len() > 300, "{} frames", frames.len());
        assert!(frames.windows(2).all(|w| w[1].t_us - w[0].t_us == 10_000 && w[1].seq == w[0].seq + 1));
        for f in &frames {
            let rel = from_wxyz(f.joints[2].q).unwrap();
            // Without interpolation of the parent this would be off by 90°/s × 13 ms ≈ 1.2°.
            assert!((rel.angle().to_degrees() - 30.0).abs() < 0.05, "t {} rel {:.3}°", f.t_us, rel.angle().to_degrees());
            let anchor = from_wxyz(f.joints[0].q).unwrap();
            let want = yaw(90.0 * f.t_us as f64 / 1e6);
            assert!(anchor.angle_to(&want).to_degrees() < 0.05);
        }
    }

    /// Two units at `hz`: raw-mode units (`arrival_stamps` false) stamp each frame with its time
    /// of validity on a steady clock and their frames reach the processor up to `jitter_us` late;
    /// v1 units (true) are stamped at arrival, their line intervals jittered by up to `jitter_us`
    /// (the Arduino loop). The automatic delay settles where every frame is bracketed, and frames
    /// are then exact.
    fn auto_delay_run(hz: f64, jitter_us: u64, arrival_stamps: bool) -> (u64, f64) {
        let mut rng = mocap_fusion::synth::SplitMix64::new(hz as u64);
        let mut st = settings(LiveSmooth::None);
        st.delay = Delay::Auto;
        let mut s = Streamer::new(chain(), st, 7);
        let period = (1e6 / hz) as u64;
        // (arrival, stamp, unit) for 20 s, the second unit offset by a third of a period.
        let mut inputs: Vec<(u64, u64, usize)> = Vec::new();
        for u in 0..2 {
            let mut t_line = u as u64 * period / 3;
            for k in 0..(20.0 * hz) as u64 {
                if arrival_stamps {
                    t_line += period - jitter_us + rng.next_u64() % (2 * jitter_us + 1);
                    inputs.push((t_line, t_line, u));
                } else {
                    let t = k * period + u as u64 * period / 3;
                    inputs.push((t + rng.next_u64() % (jitter_us + 1), t, u));
                }
            }
        }
        inputs.sort();
        let mut worst: f64 = 0.0;
        for (_, t, u) in inputs {
            let y = 90.0 * t as f64 / 1e6;
            let sou = if u == 0 { "A0" } else { "A1" };
            for f in s.push_sou(&sample(sou, 0, t, yaw(y), yaw(y))) {
                if f.t_us > 5_000_000 {
                    // Every node turns together: the relative rotations are identity when the
                    // frame is bracketed for every node, off by up to 90°/s × period otherwise.
                    for j in &f.joints[1..] {
                        worst = worst.max(from_wxyz(j.q).unwrap().angle().to_degrees());
                    }
                }
            }
        }
        (s.delay_us(), worst)
    }

    #[test]
    fn the_automatic_delay_follows_the_units_timing() {
        let (d200, e200) = auto_delay_run(200.0, 3_000, false);
        // The thesis's units: 26 lines/s, intervals ±20 % (sou-sim's model of the Arduino loop).
        let (d26, e26) = auto_delay_run(26.0, 7_700, true);
        // 200 Hz with ms jitter waits about a period plus the jitter; 26 Hz about a period and a half.
        eprintln!("auto delay: 200 Hz raw-mode {d200} µs (worst {e200:.4}°), 26 Hz v1 {d26} µs (worst {e26:.4}°)");
        assert!((6_000..=14_000).contains(&d200), "200 Hz: {d200} µs");
        assert!((40_000..=80_000).contains(&d26), "26 Hz: {d26} µs");
        assert!(e200 < 0.05 && e26 < 0.05, "frames not bracketed: {e200:.3}° at 200 Hz, {e26:.3}° at 26 Hz");
    }

    #[test]
    fn a_silent_unit_does_not_hold_the_delay_at_its_bound() {
        let mut st = settings(LiveSmooth::None);
        st.delay = Delay::Auto;
        let mut s = Streamer::new(chain(), st, 7);
        for k in 0..4000u64 {
            let t = k * 5_000;
            s.push_sou(&sample("A0", k, t, yaw(0.0), yaw(0.0)));
            // A1 stops after 2 s.
            if t < 2_000_000 {
                s.push_sou(&sample("A1", k, t + 1_000, yaw(0.0), yaw(0.0)));
            }
        }
        assert!(s.delay_us() <= 10_000, "delay {} µs with one unit gone", s.delay_us());
    }

    #[test]
    fn leading_tpose_removes_mounting() {
        let mut st = settings(LiveSmooth::None);
        st.tpose_leading_s = Some(0.5);
        let mut s = Streamer::new(chain(), st, 7);
        let mount = [
            yaw(0.0),
            from_euler_zyx(EulerZyx { yaw: 5.0, pitch: 10.0, roll: -7.0 }),
            yaw(20.0),
            from_euler_zyx(EulerZyx { yaw: 0.0, pitch: -12.0, roll: 4.0 }),
        ];
        let heading = yaw(40.0);
        let mut last = None;
        for k in 0..100u64 {
            let t = k * 20_000;
            // Still in the T-pose for 1 s, then A1_1 bends 45° about y.
            let bend = if t > 1_000_000 { from_euler_zyx(EulerZyx { yaw: 0.0, pitch: 45.0, roll: 0.0 }) } else { Rot::identity() };
            let seg = [heading, heading, heading, heading * bend];
            let sensors: Vec<Rot> = seg.iter().zip(&mount).map(|(g, m)| g * m).collect();
            for f in s
                .push_sou(&sample("A0", k, t, sensors[0], sensors[1]))
                .into_iter()
                .chain(s.push_sou(&sample("A1", k, t, sensors[2], sensors[3])))
            {
                last = Some(f);
            }
        }
        assert!(s.calibrated().is_some());
        let f = last.unwrap();
        for (i, want) in [0.0, 0.0, 0.0, 45.0].iter().enumerate() {
            let got = from_wxyz(f.joints[i].q).unwrap().angle().to_degrees();
            assert!((got - want).abs() < 0.1, "joint {i}: {got:.3}° want {want}°");
        }
    }

    #[test]
    fn lagging_smoother_keeps_frame_times_and_chained_input_round_trips() {
        let mut s = Streamer::new(chain(), settings(LiveSmooth::QuatGaussian { sigma: 2.0 }), 7);
        let mut frames = Vec::new();
        for k in 0..60u64 {
            let t = k * 10_000;
            frames.extend(s.push_sou(&sample("A0", k, t, yaw(k as f64), yaw(k as f64 + 10.0))));
            frames.extend(s.push_sou(&sample("A1", k, t, yaw(k as f64 + 20.0), yaw(k as f64 + 20.0))));
        }
        assert!(frames.windows(2).all(|w| w[1].t_us == w[0].t_us + 10_000));
        // A pure linear motion is unchanged by a symmetric kernel, at the frame's own time.
        for f in &frames[10..] {
            let a = from_wxyz(f.joints[0].q).unwrap();
            assert!(a.angle_to(&yaw(f.t_us as f64 / 10_000.0)).to_degrees() < 0.05, "{}", f.t_us);
        }
        // A second processor fed these frames (no smoothing) reproduces them.
        let mut s2 = Streamer::new(chain(), settings(LiveSmooth::None), 8);
        let mut again = Vec::new();
        for f in &frames {
            again.extend(s2.push_pose(f));
        }
        assert!(!again.is_empty());
        for g in &again {
            let f = frames.iter().find(|f| f.t_us == g.t_us).expect("same clock");
            for (a, b) in f.joints.iter().zip(&g.joints) {
                assert!(from_wxyz(a.q).unwrap().angle_to(&from_wxyz(b.q).unwrap()) < 1e-9);
            }
        }
    }
}
