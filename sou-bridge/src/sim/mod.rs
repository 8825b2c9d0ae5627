//! `sou-sim`: SOUs without hardware. Each simulated unit owns a pseudo-terminal pair; its slave end
//! is linked as `DIR/ttySOU<i>` so the bridge opens it through its real serial path. A unit prints a
//! Nano's start-up diagnostics, then ~26 lines/s (jittered, like an Arduino loop) of a moving body
//! seen by two sensors with noise and mounting offsets, and optionally misbehaves (`Faults`). A
//! raw-mode unit (`SimFormat::V3`) sends v3 frames of synthetic MPU-9250 counts instead ([`v3`]).
//!
//! Writes never block: with nobody reading, a real serial adapter just loses bytes, and so do we.

pub mod magnet;
pub mod motion;
pub mod v3;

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
    /// Raw mode: v3 frames of both sensors' counts (the firmware's `LINE=v3`); no fusion on the unit.
    V3,
}

impl SimFormat {
    pub fn name(self) -> &'static str {
        match self {
            SimFormat::V1 => "v1",
            SimFormat::V2 => "v2",
            SimFormat::V3 => "v3",
        }
    }

    /// Lines (frames) per second a unit of this format sends by default.
    pub fn default_rate(self) -> f64 {
        match self {
            SimFormat::V3 => 200.0,
            _ => 26.0,
        }
    }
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
    /// Record every valid line written to this file (`<unix_us> <line>`; for v3 one
    /// [`v3::truth_line`] per frame), for tests.
    pub truth: Option<PathBuf>,
    pub body: Body,
    pub sensor: SensorModel,
    /// v3: the largest error of a unit's oscillator, percent. Each unit runs off by a random amount
    /// between a quarter of this and all of it, either way (0: exact clocks).
    pub clock_error_pct: f64,
    /// v3: fields fixed in a sensor's frame ([`magnet::Magnet`]).
    pub magnets: Vec<magnet::Magnet>,
    /// v3: dipoles fixed in the world ([`magnet::Dipole`]).
    pub dipoles: Vec<magnet::Dipole>,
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
            clock_error_pct: 2.0,
            magnets: Vec::new(),
            dipoles: Vec::new(),
        }
    }
}

/// What each unit did, printed as JSON when the simulator stops.
#[derive(Debug, Default, Clone, Serialize)]
pub struct UnitReport {
    pub sou: String,
    pub link: PathBuf,
    pub lines: u64,
    /// Lines or frames not written: the port's buffer was full (nobody reading fast enough), or,
    /// counted in `late` too, the simulator itself ran too late to send them.
    pub dropped: u64,
    /// v3: frames dropped because the simulator ran over 250 ms late for them (a starved machine),
    /// as an overrun unit would.
    pub late: u64,
    /// Lines or frames dropped while no program had the port open (also in `dropped`): the pty's
    /// buffer (≈ 19 KB) filled before the bridge opened it or between an unplug and the reopen,
    /// as bytes pile up in an adapter nobody reads.
    pub unheard: u64,
    /// Stretches of such drops. A reader that then opens the port first reads the frames the
    /// buffer held from before the stretch, so each can leave one gap in the unit's counter that
    /// is nobody's fault.
    pub unheard_runs: u64,
    pub garbage_bursts: u64,
    pub torn: u64,
    pub unplugs: u64,
    pub diagnostics: u64,
    /// Unix µs of the simulator's start: motion time t = 0 (see [`motion::Motion`]).
    pub start_us: u64,
    /// "v1", "v2" or "v3".
    pub format: &'static str,
    /// v3: the unit's oscillator, unit µs per true µs (the bridge should estimate its inverse).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub clock_ratio: Option<f64>,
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

/// Whether no program has the pty's slave end open (the master then polls as hung up).
fn unheard(master: &File) -> bool {
    use nix::poll::{poll, PollFd, PollFlags, PollTimeout};
    use std::os::fd::AsFd;
    let mut fds = [PollFd::new(master.as_fd(), PollFlags::POLLOUT)];
    poll(&mut fds, PollTimeout::ZERO).is_ok() && fds[0].revents().is_some_and(|r| r.contains(PollFlags::POLLHUP))
}

impl UnitReport {
    /// Counts a line or frame the port did not take.
    fn count_drop(&mut self, master: &File, streak: &mut bool) {
        self.dropped += 1;
        if unheard(master) {
            self.unheard += 1;
            self.unheard_runs += u64::from(!std::mem::replace(streak, true));
        } else {
            *streak = false;
        }
    }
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
        from_euler_zyx(EulerZyx { yaw: self.normal() * sigma_deg, pitch: self.normal() * sigma_deg, roll: self.normal() * sigma_deg })
    }
}

/// Runs the simulator until `stop` is set (or `config.duration` passes). Returns per-unit reports.
pub fn run(config: SimConfig, stop: Arc<AtomicBool>) -> anyhow::Result<Vec<UnitReport>> {
    std::fs::create_dir_all(&config.dir).with_context(|| format!("--dir {}", config.dir.display()))?;
    if config.rate <= 0.0 || !config.rate.is_finite() {
        anyhow::bail!("--rate {}: must be a positive number of lines per second", config.rate);
    }
    if config.format == SimFormat::V3 {
        if !(1.0..=2000.0).contains(&config.rate) {
            anyhow::bail!("--rate {}: a raw-mode (v3) unit sends 1–2000 frames per second", config.rate);
        }
        if config.sensor == SensorModel::Direct {
            anyhow::bail!("--sensor direct: a raw-mode (v3) unit sends sensor counts, not orientations; drop --sensor or --format v3");
        }
    }
    if !(0.0..50.0).contains(&config.clock_error_pct) {
        anyhow::bail!("--clock-error {}: must be a percentage in [0, 50)", config.clock_error_pct);
    }
    let sous = config.body.sou_ids();
    if config.count > sous.len() && config.count > 0 {
        tracing::warn!("--count {} > {} SOUs in the body; the extra units carry body SOUs again", config.count, sous.len());
    }
    let truth: Option<Arc<Mutex<std::io::BufWriter<File>>>> = match &config.truth {
        Some(p) => {
            Some(Arc::new(Mutex::new(std::io::BufWriter::new(File::create(p).with_context(|| format!("--truth {}", p.display()))?))))
        }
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
        let name = format!("sim-{sou}");
        let body = move || match config.format {
            SimFormat::V3 => unit_v3(i, sou, link, pty, &config, &motion, &stop, truth, start, wall0),
            _ => unit(i, sou, link, pty, &config, &motion, &stop, truth, start, wall0),
        };
        handles.push(std::thread::Builder::new().name(name).spawn(body)?);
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
    let mut rep = UnitReport { sou: sou.clone(), link: link.clone(), start_us: wall0, format: config.format.name(), ..Default::default() };
    let mut unheard_streak = false;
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
        .map(|k| {
            (config.sensor == SensorModel::Madgwick && k < nodes.len())
                .then(|| FusedSensor::new(config.seed ^ ((index as u64) << 8) ^ k as u64))
        })
        .collect();
    let mut next_line = boot(&mut pty, &sou, config, &mut rep) + Duration::from_secs_f64(g.rng.gen_range(0.0..period));
    let mut calibrating = true;
    loop {
        if stop.load(Ordering::Relaxed) || config.duration.is_some_and(|d| start.elapsed() >= d) {
            break;
        }
        let now = Instant::now();
        if config.faults.unplug && now >= next_unplug {
            if unplug(&mut pty, &link, config, stop, &mut rep).is_err() {
                break;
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
            // v3 units run in `unit_v3`; this loop prints lines.
            SimFormat::V2 | SimFormat::V3 => {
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
            unheard_streak = false;
            if let Some(tr) = &truth {
                let us = wall0 + start.elapsed().as_micros() as u64;
                if let Ok(mut w) = tr.lock() {
                    let _ = writeln!(w, "{us} {line}");
                }
            }
        } else {
            rep.count_drop(&pty.master, &mut unheard_streak);
        }
        let jitter = g.rng.gen_range(-0.2..0.2);
        next_line += Duration::from_secs_f64(period * (1.0 + jitter));
        if next_line + Duration::from_secs(1) < Instant::now() {
            next_line = Instant::now(); // fell far behind (machine busy): do not burst
        }
    }
    linger();
    rep
}

/// The run is over, not the unit unplugged: give the reader time to take what is still in the
/// pty's buffer before the master closes (which discards it).
fn linger() {
    std::thread::sleep(Duration::from_millis(250));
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
    let lines = match config.format {
        SimFormat::V3 => vec![
            format!("# SOU firmware, line v3, id {sou} (sou-sim {})", env!("CARGO_PKG_VERSION")),
            format!("# MPU-9250 0x68 ({sou}_0): WHO_AM_I=0x71 ok, AK8963 ok (through its I2C master)"),
            format!("# MPU-9250 0x69 ({sou}_1): WHO_AM_I=0x71 ok, AK8963 ok (through its I2C master)"),
            format!("# raw frames: {} per s, +-2000 dps, +-16 g, AK8963 16-bit 100 Hz", config.rate),
        ],
        f => vec![
            format!("# SOU {sou} sou-sim {} ({} lines)", env!("CARGO_PKG_VERSION"), f.name()),
            "# MPU-9250 0x68 WHO_AM_I=0x71 ok, AK8963 ok".to_string(),
            "# MPU-9250 0x69 WHO_AM_I=0x71 ok, AK8963 ok".to_string(),
            format!("# calibrating gyro/accel bias: hold the T-pose ({:.1} s)", config.boot.as_secs_f64()),
        ],
    };
    // A v3 unit ends each text line with a 0x00 too, so the bridge's 0x00 split keeps it whole.
    let end: &[u8] = if config.format == SimFormat::V3 { b"\r\n\0" } else { b"\r\n" };
    for l in &lines {
        if write_nonblocking(&mut pty.master, &[l.as_bytes(), end].concat()) {
            rep.diagnostics += 1;
        }
    }
    Instant::now() + config.boot
}

/// Unplug: the device node disappears for `unplug_for`, then a new pty appears under the same name.
/// `Err` if no new one could be made (the unit then ends).
fn unplug(pty: &mut Pty, link: &Path, config: &SimConfig, stop: &AtomicBool, rep: &mut UnitReport) -> Result<(), ()> {
    rep.unplugs += 1;
    let _ = std::fs::remove_file(link);
    match File::open("/dev/null") {
        Ok(null) => drop(std::mem::replace(&mut pty.master, null)),
        Err(e) => {
            tracing::error!("cannot open /dev/null: {e}");
            return Err(());
        }
    }
    let back = Instant::now() + config.unplug_for;
    while Instant::now() < back && !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(20));
    }
    match open_pty() {
        Ok(p) => {
            *pty = p;
            relink(link, &pty.slave_path).map_err(|e| tracing::error!("{}: cannot relink: {e}", link.display()))
        }
        Err(e) => {
            tracing::error!("cannot open a new pty: {e:#}");
            Err(())
        }
    }
}

/// A frame written this late (the simulator could not keep up) is dropped, as an overrun serial
/// buffer would; the unit's clock and motion go on regardless.
const V3_LATE_DROP: Duration = Duration::from_millis(250);

/// One raw-mode unit: v3 frames on its own (drifting) clock. See [`v3`].
#[allow(clippy::too_many_arguments)]
fn unit_v3(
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
    let mut rep = UnitReport { sou: sou.clone(), link: link.clone(), start_us: wall0, format: "v3", ..Default::default() };
    let mut unheard_streak = false;
    let mut g = Gauss::new(config.seed.wrapping_mul(1000).wrapping_add(index as u64));
    let body = motion.body();
    let mount: Vec<Rot> = (0..2).map(|_| g.small_rotation(config.mounting_deg / 2.5)).collect();
    let nodes = [0, 1].map(|k| body.index_of(&mocap_body::node_id(&sou, k)).map(|i| (i, mount[k])));
    let e = config.clock_error_pct / 100.0;
    let ratio = if e > 0.0 {
        let sign = if g.rng.gen::<bool>() { 1.0 } else { -1.0 };
        1.0 + sign * g.rng.gen_range(e / 4.0..=e)
    } else {
        1.0
    };
    rep.clock_ratio = Some(ratio);
    let mut u = v3::V3Unit::new(&sou, nodes, config.rate, ratio, config.seed ^ ((index as u64) << 8))
        .with_disturbances(&config.magnets, &config.dipoles);
    let mut next_garbage = start + Duration::from_secs_f64(g.rng.gen_range(5.0..12.0));
    let mut next_torn = start + Duration::from_secs_f64(g.rng.gen_range(2.0..6.0));
    let mut next_unplug = start + config.unplug_every.mul_f64(1.0 + index as f64);
    let at = |t: f64| start + Duration::from_secs_f64(t.max(0.0));
    let reboot = |u: &mut v3::V3Unit, g: &mut Gauss, first: Instant| {
        // micros() counts from power-on; a random start so that some units wrap during a run.
        u.boot(first.saturating_duration_since(start).as_secs_f64(), g.rng.gen());
    };
    let first = boot(&mut pty, &sou, config, &mut rep);
    reboot(&mut u, &mut g, first);
    loop {
        if stop.load(Ordering::Relaxed) || config.duration.is_some_and(|d| start.elapsed() >= d) {
            break;
        }
        let now = Instant::now();
        if config.faults.unplug && now >= next_unplug {
            if unplug(&mut pty, &link, config, stop, &mut rep).is_err() {
                break;
            }
            // Plugging a Nano in powers it up again: new boot, frame counter from 0, a new micros().
            let first = boot(&mut pty, &sou, config, &mut rep);
            reboot(&mut u, &mut g, first);
            next_unplug = Instant::now() + config.unplug_every.mul_f64(config.count.max(1) as f64);
            continue;
        }
        if config.faults.garbage && now >= next_garbage {
            // Noise between frames; the 0x00 ends it, so the next frame is whole.
            let n = g.rng.gen_range(20..400);
            let mut junk: Vec<u8> = (0..n).map(|_| g.rng.gen()).collect();
            junk.push(0);
            write_nonblocking(&mut pty.master, &junk);
            rep.garbage_bursts += 1;
            next_garbage = now + Duration::from_secs_f64(g.rng.gen_range(8.0..12.0));
        }
        let due = at(u.next_time());
        if now < due {
            std::thread::sleep((due - now).min(Duration::from_millis(5)));
            continue;
        }
        let f = u.next_frame(motion);
        if now > due + V3_LATE_DROP {
            rep.dropped += 1;
            rep.late += 1;
            continue;
        }
        let wire = f.frame.to_wire();
        if config.faults.torn && now >= next_torn {
            // Bytes lost inside the frame: what is left up to its 0x00 is no frame.
            let cut = g.rng.gen_range(1..wire.len() - 1);
            let mut bytes = wire[..cut].to_vec();
            bytes.push(0);
            write_nonblocking(&mut pty.master, &bytes);
            rep.torn += 1;
            next_torn = now + Duration::from_secs_f64(g.rng.gen_range(4.0..6.0));
        } else if write_nonblocking(&mut pty.master, &wire) {
            rep.lines += 1;
            unheard_streak = false;
            if let Some(tr) = &truth {
                let us = wall0 + (f.t * 1e6).round() as u64;
                if let Ok(mut w) = tr.lock() {
                    let _ = writeln!(w, "{}", v3::truth_line(us, &f));
                }
            }
        } else {
            rep.count_drop(&pty.master, &mut unheard_streak);
        }
    }
    linger();
    rep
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

    /// Frames the pty drops before anyone opens it are told apart from those a slow reader loses,
    /// and the reader that opens it late first reads what the buffer held from before the drops.
    #[test]
    fn drops_before_the_port_is_opened_are_unheard_and_the_buffer_keeps_the_older_frames() {
        let mut pty = open_pty().unwrap();
        let (mut rep, mut streak) = (UnitReport::default(), false);
        let frame = [0x55u8; 55];
        let mut written = 0usize;
        for _ in 0..1000 {
            if write_nonblocking(&mut pty.master, &frame) {
                written += 1;
                streak = false;
            } else {
                rep.count_drop(&pty.master, &mut streak);
            }
        }
        assert!(written > 100 && rep.dropped > 0, "written {written}, dropped {}", rep.dropped);
        assert_eq!((rep.unheard, rep.unheard_runs), (rep.dropped, 1), "{rep:?}");
        // Opened now: the buffer's older frames are there to read.
        let mut port = std::fs::OpenOptions::new().read(true).write(true).open(&pty.slave_path).unwrap();
        let mut buf = [0u8; 4096];
        let n = std::io::Read::read(&mut port, &mut buf).unwrap();
        assert!(n >= frame.len() && buf[..n].iter().all(|&b| b == 0x55), "read {n} bytes after the open");
        // With a reader that does not read, drops are a slow reader's, not unheard.
        for _ in 0..1000 {
            if !write_nonblocking(&mut pty.master, &frame) {
                rep.count_drop(&pty.master, &mut streak);
            }
        }
        assert!(rep.dropped > rep.unheard, "{rep:?}");
        assert_eq!(rep.unheard_runs, 1, "{rep:?}");
        drop(port);
        // Closed again (an unplug): a new stretch.
        for _ in 0..2000 {
            if !write_nonblocking(&mut pty.master, &frame) {
                rep.count_drop(&pty.master, &mut streak);
            }
        }
        assert_eq!(rep.unheard_runs, 2, "{rep:?}");
    }
}
