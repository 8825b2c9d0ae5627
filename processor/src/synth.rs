//! A known-truth generator for tests and benchmarks: known joint motion rendered as the raw log an SOU
//! rig would produce.
//!
//! Every joint follows a sum of sines on all three ZYX axes (compound rotations), after a still T-pose
//! at the start and a smooth ramp. The body faces `heading_deg` (NWU); with 180° the anchor's reported
//! yaw wraps through 0/360 as it turns. Each sensor sits on its segment with a mounting rotation (the
//! anchor's only tilted, never turned: it defines the heading). Each SOU samples at a jittered ~26 Hz
//! with its own phase, every reading gets rotation noise, and lines carry two decimals like the sketch.

use mocap_body::rotation::{from_euler_zyx, to_sou_euler, EulerZyx};
use mocap_body::{Body, Rot};
use nalgebra::{UnitQuaternion, Vector3};

/// A small deterministic random generator (the fusion crate's SplitMix64), so fixtures are the same
/// on every machine. Its normals are Box–Muller without the spare value, as the fixtures were made.
#[derive(Debug, Clone)]
pub struct Rng(mocap_fusion::synth::SplitMix64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(mocap_fusion::synth::SplitMix64::new(seed ^ 0x9e37_79b9_7f4a_7c15))
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        self.0.uniform()
    }
    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        self.0.range(lo, hi)
    }
    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// What the synthetic rig does.
#[derive(Debug, Clone)]
pub struct SynthConfig {
    pub seconds: f64,
    /// Mean sample rate of each SOU (Hz).
    pub rate_hz: f64,
    /// Each interval is 1000/rate ± jitter ms (uniform), rounded to whole ms.
    pub jitter_ms: f64,
    /// Standard deviation of the rotation noise per axis and sample (degrees).
    pub noise_deg: f64,
    /// The wearer stands still in the T-pose for this long at the start (s).
    pub tpose_s: f64,
    /// Then blends into the motion over this long (s).
    pub ramp_s: f64,
    /// Which way the body faces (NWU yaw, degrees).
    pub heading_deg: f64,
    /// Largest mounting rotation of a sensor on its segment (degrees); 0: perfectly aligned.
    pub mounting_deg: f64,
    /// Scale of every joint's motion amplitude (1 = the built-in "realistic" amplitudes).
    pub amplitude: f64,
    /// Scale of every joint's motion frequency.
    pub speed: f64,
    /// Time stamp (ms) of the earliest possible line.
    pub start_ms: f64,
    pub seed: u64,
    /// Write the recorder's header line first.
    pub header: bool,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            seconds: 60.0,
            rate_hz: 26.0,
            jitter_ms: 8.0,
            noise_deg: 0.3,
            tpose_s: 3.0,
            ramp_s: 1.0,
            heading_deg: 180.0,
            mounting_deg: 15.0,
            amplitude: 1.0,
            speed: 1.0,
            start_ms: 12_345.0,
            seed: 1,
            header: false,
        }
    }
}

/// One axis of a joint's motion: a sum of two sines (amplitude °, frequency Hz, phase rad).
#[derive(Debug, Clone, Copy)]
struct Axis([(f64, f64, f64); 2]);

impl Axis {
    fn at(&self, t: f64) -> f64 {
        self.0.iter().map(|(a, f, p)| a * (2.0 * std::f64::consts::PI * f * t + p).sin()).sum()
    }
}

/// The synthetic rig: truth and rendering.
#[derive(Debug, Clone)]
pub struct Synth {
    pub body: Body,
    pub config: SynthConfig,
    /// Per node: motion of yaw, pitch, roll.
    motion: Vec<[Axis; 3]>,
    /// Per node: sensor mounting `m` (sensor frame in the segment frame).
    pub mounting: Vec<Rot>,
    heading: Rot,
}

/// Typical joint amplitudes (degrees: yaw, pitch, roll) by segment name; others get a default.
fn amplitudes(segment: &str) -> [f64; 3] {
    match segment {
        "pelvis" => [50.0, 10.0, 8.0],
        "chest" => [20.0, 15.0, 10.0],
        s if s.ends_with("upper_arm") => [50.0, 40.0, 35.0],
        s if s.ends_with("forearm") => [20.0, 45.0, 25.0],
        s if s.ends_with("thigh") => [10.0, 35.0, 10.0],
        s if s.ends_with("shank") => [5.0, 40.0, 5.0],
        "neck" => [25.0, 15.0, 10.0],
        "head" => [20.0, 15.0, 10.0],
        _ => [20.0, 20.0, 20.0],
    }
}

fn random_rotation(rng: &mut Rng, max_deg: f64) -> Rot {
    let axis = Vector3::new(rng.normal(), rng.normal(), rng.normal());
    let angle = rng.range(0.0, max_deg).to_radians();
    match nalgebra::Unit::try_new(axis, 1e-9) {
        Some(a) => UnitQuaternion::from_axis_angle(&a, angle),
        None => Rot::identity(),
    }
}

impl Synth {
    pub fn new(body: Body, config: SynthConfig) -> Synth {
        let mut rng = Rng::new(config.seed);
        let motion = body
            .nodes()
            .iter()
            .map(|n| {
                let a = amplitudes(&n.segment);
                std::array::from_fn(|k| {
                    let amp = a[k] * config.amplitude;
                    Axis([
                        (0.75 * amp, config.speed * rng.range(0.15, 0.6), rng.range(0.0, std::f64::consts::TAU)),
                        (0.25 * amp, config.speed * rng.range(0.6, 1.5), rng.range(0.0, std::f64::consts::TAU)),
                    ])
                })
            })
            .collect();
        let mounting = body
            .nodes()
            .iter()
            .enumerate()
            .map(|(i, _)| {
                if i == 0 {
                    // The anchor is mounted facing forward: tilted, never turned.
                    let (p, r) = (rng.range(-1.0, 1.0) * config.mounting_deg, rng.range(-1.0, 1.0) * config.mounting_deg);
                    from_euler_zyx(EulerZyx { yaw: 0.0, pitch: p, roll: r })
                } else {
                    random_rotation(&mut rng, config.mounting_deg)
                }
            })
            .collect();
        let heading = from_euler_zyx(EulerZyx { yaw: config.heading_deg, pitch: 0.0, roll: 0.0 });
        Synth { body, config, motion, mounting, heading }
    }

    fn envelope(&self, t: f64) -> f64 {
        let c = &self.config;
        if t <= c.tpose_s {
            0.0
        } else if c.ramp_s <= 0.0 || t >= c.tpose_s + c.ramp_s {
            1.0
        } else {
            let x = (t - c.tpose_s) / c.ramp_s;
            x * x * (3.0 - 2.0 * x)
        }
    }

    /// The true joint rotation of node `i` at `t` seconds after the start: relative to its parent's
    /// segment, or for the anchor its rotation in the body frame of the T-pose (what the pipeline with
    /// `--tpose` should output).
    pub fn truth(&self, i: usize, t: f64) -> Rot {
        let env = self.envelope(t);
        let m = &self.motion[i];
        from_euler_zyx(EulerZyx { yaw: env * m[0].at(t), pitch: env * m[1].at(t), roll: env * m[2].at(t) })
    }

    /// The segment's world (NWU) rotation.
    pub fn segment_world(&self, i: usize, t: f64) -> Rot {
        match self.body.parent_index(i) {
            None => self.heading * self.truth(i, t),
            Some(p) => self.segment_world(p, t) * self.truth(i, t),
        }
    }

    /// What the sensor of node `i` measures (noise-free).
    pub fn sensor_world(&self, i: usize, t: f64) -> Rot {
        self.segment_world(i, t) * self.mounting[i]
    }

    /// One SOU's reading at `secs`: both nodes' sensors with rotation noise, as the SOU prints them.
    fn reading(&self, slots: &[Option<usize>; 2], secs: f64, rng: &mut Rng) -> ([f64; 3], [f64; 3]) {
        let c = &self.config;
        let one = |k: usize, rng: &mut Rng| -> [f64; 3] {
            let q = match slots[k] {
                Some(i) => self.sensor_world(i, secs),
                None => Rot::identity(),
            };
            let s = c.noise_deg.to_radians();
            let noise = UnitQuaternion::from_scaled_axis(Vector3::new(rng.normal() * s, rng.normal() * s, rng.normal() * s));
            let e = to_sou_euler(&(q * noise));
            [e.yaw, e.pitch, e.roll]
        };
        let a = one(0, rng);
        (a, one(1, rng))
    }

    /// Writes a log like [`Synth::render`]'s (same motion, rates, jitter, noise and line layout) in
    /// time order without holding it, for logs of any length: every SOU draws from a random stream
    /// of its own, so the lines are not those of `render`. Returns the bytes written.
    pub fn render_to(&self, w: &mut dyn std::io::Write) -> std::io::Result<u64> {
        use std::io::Write as _;
        let c = &self.config;
        let period = 1000.0 / c.rate_hz;
        struct Unit {
            sou: String,
            slots: [Option<usize>; 2],
            rng: Rng,
            t: f64,
        }
        let mut units: Vec<Unit> = self
            .body
            .sou_ids()
            .into_iter()
            .enumerate()
            .map(|(si, sou)| {
                let mut rng = Rng::new(c.seed.wrapping_mul(31).wrapping_add(7 + 1000 * si as u64));
                let t = rng.range(0.0, period);
                let slots = std::array::from_fn(|k| self.body.index_of(&mocap_body::node_id(&sou, k)));
                Unit { sou, slots, rng, t }
            })
            .collect();
        let mut out = std::io::BufWriter::with_capacity(1 << 16, w);
        let mut bytes = 0u64;
        if c.header {
            writeln!(out, "{}", crate::clean::HEADER)?;
            bytes += crate::clean::HEADER.len() as u64 + 1;
        }
        let mut line = String::with_capacity(128);
        // The unit with the earliest next stamp (ties: the first SOU, as `render` sorts them).
        while let Some(u) = units.iter_mut().filter(|u| u.t <= c.seconds * 1000.0).min_by(|a, b| a.t.round().total_cmp(&b.t.round())) {
            let ts = u.t.round();
            let (a, b) = self.reading(&u.slots, ts / 1000.0, &mut u.rng);
            let stamp = (c.start_ms + ts) as u64;
            line.clear();
            use std::fmt::Write as _;
            let _ = writeln!(line, "{stamp},{}", mocap_wire::line::format_v1(&u.sou, a, b));
            out.write_all(line.as_bytes())?;
            bytes += line.len() as u64;
            u.t += period + u.rng.range(-c.jitter_ms, c.jitter_ms);
        }
        out.flush()?;
        Ok(bytes)
    }

    /// Renders the raw log (thesis format, LF line ends). Time stamps are whole ms from `start_ms`.
    pub fn render(&self) -> String {
        let c = &self.config;
        let mut rng = Rng::new(c.seed.wrapping_mul(31).wrapping_add(7));
        let sous = self.body.sou_ids();
        let mut lines: Vec<(u64, usize, String)> = Vec::new();
        let period = 1000.0 / c.rate_hz;
        for (si, sou) in sous.iter().enumerate() {
            let slots: [Option<usize>; 2] = std::array::from_fn(|k| self.body.index_of(&mocap_body::node_id(sou, k)));
            let mut t = rng.range(0.0, period);
            while t <= c.seconds * 1000.0 {
                let ts = t.round();
                let secs = ts / 1000.0;
                let reading = |k: usize, rng: &mut Rng| -> [f64; 3] {
                    let q = match slots[k] {
                        Some(i) => self.sensor_world(i, secs),
                        None => Rot::identity(),
                    };
                    let s = c.noise_deg.to_radians();
                    let noise = UnitQuaternion::from_scaled_axis(Vector3::new(rng.normal() * s, rng.normal() * s, rng.normal() * s));
                    let e = to_sou_euler(&(q * noise));
                    [e.yaw, e.pitch, e.roll]
                };
                let (a, b) = (reading(0, &mut rng), reading(1, &mut rng));
                let stamp = (c.start_ms + ts) as u64;
                lines.push((stamp, si, format!("{stamp},{}", mocap_wire::line::format_v1(sou, a, b))));
                t += period + rng.range(-c.jitter_ms, c.jitter_ms);
            }
        }
        lines.sort_by_key(|(t, s, _)| (*t, *s));
        let mut out = String::with_capacity(lines.len() * 60);
        if c.header {
            out.push_str(crate::clean::HEADER);
            out.push('\n');
        }
        for (_, _, l) in lines {
            out.push_str(&l);
            out.push('\n');
        }
        out
    }
}
