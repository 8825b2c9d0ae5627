//! `sou-sim`: SOUs without hardware. Each simulated unit owns a pseudo-terminal pair; its slave end
//! is linked as `DIR/ttySOU<i>` so the bridge opens it through its real serial path. A unit prints a
//! Nano's start-up diagnostics, then ~26 lines/s (jittered, like an Arduino loop) of a moving body
//! seen by two sensors with noise and mounting offsets, and optionally misbehaves (`Faults`).
//!
//! Writes never block: with nobody reading, a real serial adapter just loses bytes, and so do we.

pub mod motion;

use std::fs::File;
use std::io::Write;
use std::os::fd::{AsRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use mocap_body::rotation::{from_euler_zyx, to_sou_euler, to_wxyz, EulerZyx, Rot};
use mocap_body::Body;
use mocap_wire::line::{flags, format_v1, format_v2};
use rand::{Rng, SeedableRng};
use serde::Serialize;

use motion::Motion;

/// Which line format the simulated firmware prints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SimFormat {
    V1,
    V2,
}

/// How a simulated unit turns the true motion into the orientation it prints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SensorModel {
    /// What the firmware does: synthetic MPU-9250 gyro/accelerometer/magnetometer samples (noise,
    /// bias, bias drift; `mocap_fusion::ImuSynth`) at 104 Hz through a Madgwick MARG filter
    /// (`mocap_fusion`, paper mode, f32, β 0.1), started from the first sample's acc/mag orientation.
    Madgwick,
    /// The true orientation with Gaussian angle noise (`--noise`): exact, for tests that need truth.
    Direct,
}

/// Misbehaviour to inject.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Faults {
    /// Bursts of random bytes every ~10 s per unit.
    pub garbage: bool,
    /// Lines cut short every ~5 s per unit (always before the last field, so a v1 reader can tell).
    pub torn: bool,
    /// Every `unplug_every`, one unit (round robin) vanishes for 2 s and comes back on a new pty.
    pub unplug: bool,
}

impl std::str::FromStr for Faults {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let mut f = Faults::default();
        for w in s.split(',').map(str::trim).filter(|w| !w.is_empty()) {
            match w {
                "garbage" => f.garbage = true,
                "torn" => f.torn = true,
                "unplug" => f.unplug = true,
                "all" => f = Faults { garbage: true, torn: true, unplug: true },
                "none" => f = Faults::default(),
                _ => return Err(format!("unknown fault {w:?}; expected garbage, torn, unplug, all or none")),
            }
        }
        Ok(f)
    }
}

#[derive(Debug, Clone)]
pub struct SimConfig {
    pub count: usize,
    pub dir: PathBuf,
    /// Lines per second per unit.
    pub rate: f64,
    pub format: SimFormat,
    pub faults: Faults,
    pub unplug_every: Duration,
    pub unplug_for: Duration,
    pub seed: u64,
    /// Angle noise (standard deviation, degrees) of each sensor.
    pub noise_deg: f64,
    /// Largest mounting rotation of a sensor on its segment (degrees).
    pub mounting_deg: f64,
    /// Seconds between the start-up diagnostics and the first line (the firmware's calibration).
    pub boot: Duration,
    pub duration: Option<Duration>,
    /// Record every valid line written to this file (`<unix_us> <line>`), for tests.
    pub truth: Option<PathBuf>,
    pub body: Body,
    pub sensor: SensorModel,
}

impl SimConfig {
    pub fn new(count: usize, dir: PathBuf) -> Self {
        SimConfig {
            count,
            dir,
            rate: 26.0,
            format: SimFormat::V1,
            faults: Faults::default(),
            unplug_every: Duration::from_secs(15),
            unplug_for: Duration::from_secs(2),
            seed: 1,
            noise_deg: 0.3,
            mounting_deg: 8.0,
            boot: Duration::from_millis(500),
            duration: None,
            truth: None,
            body: Body::table1(),
            sensor: SensorModel::Madgwick,
        }
    }
}

/// What each unit did, printed as JSON when the simulator stops.
#[derive(Debug, Default, Clone, Serialize)]
pub struct UnitReport {
    pub sou: String,
    pub link: PathBuf,
    pub lines: u64,
    pub dropped: u64,
    pub garbage_bursts: u64,
    pub torn: u64,
    pub unplugs: u64,
    pub diagnostics: u64,
    /// Unix µs of the simulator's start: motion time t = 0 (see [`motion::Motion`]).
    pub start_us: u64,
}

/// One pseudo-terminal: we keep the master; the slave's path is what the link points to.
struct Pty {
    master: File,
    slave_path: PathBuf,
}

fn open_pty() -> anyhow::Result<Pty> {
    use nix::sys::termios;
    let pair = nix::pty::openpty(None, None).context("openpty")?;
    let slave: OwnedFd = pair.slave;
    let mut t = termios::tcgetattr(&slave).context("tcgetattr")?;
    termios::cfmakeraw(&mut t);
    termios::tcsetattr(&slave, termios::SetArg::TCSANOW, &t).context("tcsetattr")?;
    let slave_path = nix::unistd::ttyname(&slave).context("ttyname")?;
    // Close our slave fd: the bridge must be the one that opens it (it locks it exclusively).
    drop(slave);
    let master = File::from(pair.master);
    let fd = master.as_raw_fd();
    let fl = nix::fcntl::fcntl(fd, nix::fcntl::FcntlArg::F_GETFL).context("F_GETFL")?;
    let fl = nix::fcntl::OFlag::from_bits_truncate(fl) | nix::fcntl::OFlag::O_NONBLOCK;
    nix::fcntl::fcntl(fd, nix::fcntl::FcntlArg::F_SETFL(fl)).context("F_SETFL")?;
    Ok(Pty { master, slave_path })
}

/// Points `link` at `target`, atomically (a temporary link renamed over it).
fn relink(link: &Path, target: &Path) -> std::io::Result<()> {
    let tmp = link.with_extension("tmp");
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp)?;
    std::fs::rename(&tmp, link)
}

/// Writes all of `bytes` or gives up after a short while (nobody reading). Returns whether all went.
fn write_nonblocking(f: &mut File, bytes: &[u8]) -> bool {
    let mut done = 0;
    let deadline = Instant::now() + Duration::from_millis(20);
    while done < bytes.len() {
        match f.write(&bytes[done..]) {
            Ok(0) => return false,
            Ok(n) => done += n,
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                // Nothing went: like bytes into an unread USB adapter. Part went: finish the line
                // if the reader catches up soon, so we never tear a line ourselves.
                if done == 0 || Instant::now() > deadline {
                    return false;
                }
                std::thread::sleep(Duration::from_micros(200));
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(_) => return false,
        }
    }
    true
}

struct Gauss {
    rng: rand::rngs::StdRng,
}

impl Gauss {
    fn new(seed: u64) -> Self {
        Gauss { rng: rand::rngs::StdRng::seed_from_u64(seed) }
    }
    fn normal(&mut self) -> f64 {
        // Box–Muller.
        let u1: f64 = self.rng.gen_range(f64::EPSILON..1.0);
        let u2: f64 = self.rng.gen();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
    fn small_rotation(&mut self, sigma_deg: f64) -> Rot {
        from_euler_zyx(EulerZyx {
            yaw: self.normal() * sigma_deg,
            pitch: self.normal() * sigma_deg,
            roll: self.normal() * sigma_deg,
        })
    }
}

/// Runs the simulator until `stop` is set (or `config.duration` passes). Returns per-unit reports.
pub fn run(config: SimConfig, stop: Arc<AtomicBool>) -> anyhow::Result<Vec<UnitReport>> {
    std::fs::create_dir_all(&config.dir).with_context(|| format!("--dir {}", config.dir.display()))?;
    if config.rate <= 0.0 || !config.rate.is_finite() {
        anyhow::bail!("--rate {}: must be a positive number of lines per second", config.rate);
    }
    let sous = config.body.sou_ids();
    if config.count > sous.len() && config.count > 0 {
        tracing::warn!("--count {} > {} SOUs in the body; the extra units carry body SOUs again", config.count, sous.len());
    }
    let truth: Option<Arc<Mutex<std::io::BufWriter<File>>>> = match &config.truth {
        Some(p) => Some(Arc::new(Mutex::new(std::io::BufWriter::new(
            File::create(p).with_context(|| format!("--truth {}", p.display()))?,
        )))),
        None => None,
    };
    let start = Instant::now();
    let wall0 = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_micros() as u64).unwrap_or(0);
    let motion = Arc::new(Motion::new(config.body.clone()));
    let config = Arc::new(config);
    let mut handles = Vec::new();
    for i in 0..config.count {
        let sou = if i < sous.len() { sous[i].clone() } else { format!("N{i}") };
        let link = config.dir.join(format!("ttySOU{i}"));
        let pty = open_pty()?;
        relink(&link, &pty.slave_path).with_context(|| format!("linking {}", link.display()))?;
        let (config, motion, stop, truth) = (config.clone(), motion.clone(), stop.clone(), truth.clone());
        handles.push(
            std::thread::Builder::new()
                .name(format!("sim-{sou}"))
                .spawn(move || unit(i, sou, link, pty, &config, &motion, &stop, truth, start, wall0))?,
        );
    }
    let mut reports = Vec::new();
    for h in handles {
        if let Ok(r) = h.join() {
            reports.push(r);
        }
    }
    if let Some(t) = truth {
        let _ = t.lock().map(|mut w| w.flush());
    }
    Ok(reports)
}

#[allow(clippy::too_many_arguments)]
fn unit(
    index: usize,
    sou: String,
    link: PathBuf,
    mut pty: Pty,
    config: &SimConfig,
    motion: &Motion,
    stop: &AtomicBool,
    truth: Option<Arc<Mutex<std::io::BufWriter<File>>>>,
    start: Instant,
    wall0: u64,
) -> UnitReport {
    let mut rep = UnitReport { sou: sou.clone(), link: link.clone(), start_us: wall0, ..Default::default() };
    let mut g = Gauss::new(config.seed.wrapping_mul(1000).wrapping_add(index as u64));
    let body = motion.body();
    let nodes: Vec<usize> = (0..2).filter_map(|k| body.index_of(&mocap_body::node_id(&sou, k))).collect();
    // Fixed mounting rotation of each sensor on its segment (sensors are never strapped on flat).
    let mount: Vec<Rot> = (0..2).map(|_| g.small_rotation(config.mounting_deg / 2.5)).collect();
    let period = 1.0 / config.rate;
    let device_offset_us: u32 = g.rng.gen();
    let mut seq: u32 = 0;
    let mut next_garbage = start + Duration::from_secs_f64(g.rng.gen_range(5.0..12.0));
    let mut next_torn = start + Duration::from_secs_f64(g.rng.gen_range(2.0..6.0));
    let unplug_slot = config.unplug_every.mul_f64(1.0 + index as f64);
    let mut next_unplug = start + unplug_slot;
    let mut fusion: Vec<Option<FusedSensor>> = (0..2)
        .map(|k| (config.sensor == SensorModel::Madgwick && k < nodes.len()).then(|| FusedSensor::new(config.seed ^ ((index as u64) << 8) ^ k as u64)))
        .collect();
    let mut next_line = boot(&mut pty, &sou, config, &mut rep) + Duration::from_secs_f64(g.rng.gen_range(0.0..period));
    let mut calibrating = true;
    loop {
        if stop.load(Ordering::Relaxed) || config.duration.is_some_and(|d| start.elapsed() >= d) {
            break;
        }
        let now = Instant::now();
        if config.faults.unplug && now >= next_unplug {
            // Unplug: the device node disappears, then a new one appears under the same name.
            rep.unplugs += 1;
            let _ = std::fs::remove_file(&link);
            drop(std::mem::replace(&mut pty.master, File::open("/dev/null").expect("/dev/null")));
            let back = Instant::now() + config.unplug_for;
            while Instant::now() < back && !stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(20));
            }
            match open_pty() {
                Ok(p) => {
                    pty = p;
                    if let Err(e) = relink(&link, &pty.slave_path) {
                        tracing::error!("{}: cannot relink: {e}", link.display());
                        break;
                    }
                }
                Err(e) => {
                    tracing::error!("cannot open a new pty: {e:#}");
                    break;
                }
            }
            next_line = boot(&mut pty, &sou, config, &mut rep);
            calibrating = true;
            next_unplug = Instant::now() + config.unplug_every.mul_f64(config.count.max(1) as f64);
            continue;
        }
        if config.faults.garbage && now >= next_garbage {
            let n = g.rng.gen_range(20..400);
            let mut junk: Vec<u8> = (0..n).map(|_| g.rng.gen()).collect();
            junk.push(b'\n');
            write_nonblocking(&mut pty.master, &junk);
            rep.garbage_bursts += 1;
            next_garbage = now + Duration::from_secs_f64(g.rng.gen_range(8.0..12.0));
        }
        if now < next_line {
            std::thread::sleep((next_line - now).min(Duration::from_millis(5)));
            continue;
        }
        if std::mem::take(&mut calibrating) && write_nonblocking(&mut pty.master, b"# calibration done\r\n") {
            rep.diagnostics += 1;
        }
        let t = start.elapsed().as_secs_f64();
        let world = motion.world(t);
        let q: Vec<Option<Rot>> = (0..2)
            .map(|k| {
                let i = *nodes.get(k)?;
                let truth = world[i] * mount[k];
                Some(match &mut fusion[k] {
                    Some(f) => f.advance(motion, i, &mount[k], t),
                    None => truth * g.small_rotation(config.noise_deg),
                })
            })
            .collect();
        let line = match config.format {
            SimFormat::V1 => {
                let e = |k: usize| q[k].map(|q| to_sou_euler(&q)).map(|e| [e.yaw, e.pitch, e.roll]).unwrap_or([180.0, 0.0, 0.0]);
                format_v1(&sou, e(0), e(1))
            }
            SimFormat::V2 => {
                let dev_us = device_offset_us.wrapping_add((t * 1e6) as u32);
                format_v2(&sou, seq, dev_us, flags::NODE0_MAG | flags::NODE1_MAG, [q[0].map(|q| to_wxyz(&q)), q[1].map(|q| to_wxyz(&q))])
            }
        };
        seq = seq.wrapping_add(1);
        if config.faults.torn && now >= next_torn {
            // Cut before the last comma: the line is short a field, which a v1 reader detects.
            let cut = line.rfind(',').unwrap_or(1);
            let cut = g.rng.gen_range(1..cut.max(2));
            let mut bytes = line.as_bytes()[..cut].to_vec();
            bytes.push(b'\n');
            write_nonblocking(&mut pty.master, &bytes);
            rep.torn += 1;
            next_torn = now + Duration::from_secs_f64(g.rng.gen_range(4.0..6.0));
        } else if write_nonblocking(&mut pty.master, format!("{line}\r\n").as_bytes()) {
            rep.lines += 1;
            if let Some(tr) = &truth {
                let us = wall0 + start.elapsed().as_micros() as u64;
                if let Ok(mut w) = tr.lock() {
                    let _ = writeln!(w, "{us} {line}");
                }
            }
        } else {
            rep.dropped += 1;
        }
        let jitter = g.rng.gen_range(-0.2..0.2);
        next_line += Duration::from_secs_f64(period * (1.0 + jitter));
        if next_line + Duration::from_secs(1) < Instant::now() {
            next_line = Instant::now(); // fell far behind (machine busy): do not burst
        }
    }
    rep
}

/// One simulated MPU-9250 and the firmware's Madgwick filter fed from it.
struct FusedSensor {
    synth: mocap_fusion::ImuSynth,
    filter: Option<mocap_fusion::Madgwick<f32>>,
    /// Motion time of the last IMU sample, and the true orientation then.
    last: Option<(f64, mocap_fusion::Quat<f64>)>,
}

/// The IMU sample rate of a simulated unit (the MPU-9250's data-ready rate in the firmware).
const IMU_HZ: f64 = 104.0;

fn to_fq(q: &Rot) -> mocap_fusion::Quat<f64> {
    mocap_fusion::Quat::new(q.w, q.i, q.j, q.k)
}

impl FusedSensor {
    fn new(seed: u64) -> Self {
        FusedSensor { synth: mocap_fusion::ImuSynth::new(mocap_fusion::SynthConfig::mpu9250(), seed), filter: None, last: None }
    }

    /// Runs the IMU and the filter up to motion time `t`; returns the filter's orientation.
    fn advance(&mut self, motion: &Motion, node: usize, mount: &Rot, t: f64) -> Rot {
        let truth_at = |t: f64| to_fq(&(motion.world(t)[node] * mount));
        let step = 1.0 / IMU_HZ;
        let (mut t0, mut q0) = self.last.unwrap_or((t - step, truth_at(t - step)));
        while t0 + step <= t + 1e-9 {
            let t1 = t0 + step;
            let q1 = truth_at(t1);
            let raw = self.synth.sample(q0, q1, step);
            let f32v = |v: [f64; 3]| [v[0] as f32, v[1] as f32, v[2] as f32];
            match &mut self.filter {
                None => {
                    let start = mocap_fusion::from_acc_mag(raw.acc, raw.mag).unwrap_or(q1);
                    self.filter = Some(mocap_fusion::Madgwick::with_quaternion(0.1f32, mocap_fusion::Mode::Paper, start.cast::<f32>()));
                }
                Some(f) => {
                    f.update_marg(f32v(raw.gyr), f32v(raw.acc), f32v(raw.mag), step as f32);
                }
            }
            t0 = t1;
            q0 = q1;
        }
        self.last = Some((t0, q0));
        let q = self.filter.as_ref().map(|f| f.quaternion().cast::<f64>()).unwrap_or(q0);
        mocap_body::rotation::from_wxyz([q.w, q.x, q.y, q.z]).unwrap_or_else(Rot::identity)
    }
}

/// A Nano's start-up: diagnostics, then a pause (its calibration). Returns when lines may start.
fn boot(pty: &mut Pty, sou: &str, config: &SimConfig, rep: &mut UnitReport) -> Instant {
    let fmt = match config.format {
        SimFormat::V1 => "v1",
        SimFormat::V2 => "v2",
    };
    let lines = [
        format!("# SOU {sou} sou-sim {} ({fmt} lines)", env!("CARGO_PKG_VERSION")),
        "# MPU-9250 0x68 WHO_AM_I=0x71 ok, AK8963 ok".to_string(),
        "# MPU-9250 0x69 WHO_AM_I=0x71 ok, AK8963 ok".to_string(),
        format!("# calibrating gyro/accel bias: hold the T-pose ({:.1} s)", config.boot.as_secs_f64()),
    ];
    for l in &lines {
        if write_nonblocking(&mut pty.master, format!("{l}\r\n").as_bytes()) {
            rep.diagnostics += 1;
        }
    }
    Instant::now() + config.boot
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faults_parse() {
        assert_eq!("garbage,unplug".parse::<Faults>().unwrap(), Faults { garbage: true, torn: false, unplug: true });
        assert_eq!("all".parse::<Faults>().unwrap(), Faults { garbage: true, torn: true, unplug: true });
        assert!("fire".parse::<Faults>().unwrap_err().contains("fire"));
    }
}
