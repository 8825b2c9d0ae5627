//! `sou-sim`: simulated SOUs on pseudo-terminals, for running the bridge without hardware.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use clap::Parser;
use sou_bridge::sim::{self, Faults, SensorModel, SimConfig, SimFormat};

/// Creates N pseudo-terminal SOUs (DIR/ttySOU0..N-1) streaming a moving body, like real units.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Cli {
    /// Number of SOUs (the default body has 6: N0..N5).
    #[arg(long, default_value_t = 6)]
    count: usize,
    /// Directory for the ttySOU<i> links.
    #[arg(long, default_value = "/tmp/sou-sim")]
    dir: PathBuf,
    /// Lines (v3: frames) per second per SOU [default: 26 for v1/v2, 200 for v3].
    #[arg(long)]
    rate: Option<f64>,
    /// What the simulated firmware sends: v1/v2 lines of its own Madgwick orientation, or v3 raw
    /// frames of both sensors' counts (±2000 dps, ±16 g, 0.15 µT) for the bridge to fuse. Read v3
    /// units with `sou-bridge --port 'DIR/ttySOU*@500000'` (a pty ignores the rate; a real raw-mode
    /// unit runs at 500000 baud).
    #[arg(long, value_enum, default_value = "v1")]
    format: SimFormat,
    /// v3: largest error of a unit's oscillator, percent; each unit runs off by a random 1/4–1 of
    /// it, faster or slower, from a random micros() offset (0: exact clocks).
    #[arg(long, default_value_t = 2.0, value_name = "PCT")]
    clock_error: f64,
    /// Faults to inject: garbage, torn, unplug (comma separated), all, none.
    #[arg(long, default_value = "none")]
    faults: Faults,
    /// Seconds between unplugs (round robin over the units).
    #[arg(long, default_value_t = 15.0)]
    unplug_every: f64,
    /// Seconds a unit stays unplugged.
    #[arg(long, default_value_t = 2.0)]
    unplug_for: f64,
    /// madgwick: synthetic MPU-9250 data through the firmware's Madgwick filter (realistic noise,
    /// bias, drift, filter lag); direct: the true orientation plus --noise (for exact comparisons).
    /// v1/v2 only [default: madgwick].
    #[arg(long, value_enum)]
    sensor: Option<SensorModel>,
    /// Angle noise per sensor with --sensor direct (degrees, standard deviation).
    #[arg(long, default_value_t = 0.3)]
    noise: f64,
    /// Largest sensor mounting misalignment (degrees).
    #[arg(long, default_value_t = 8.0)]
    mounting: f64,
    /// Seconds of start-up calibration before the first line.
    #[arg(long, default_value_t = 0.5)]
    boot: f64,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    duration: Option<f64>,
    /// Random seed (noise, jitter, faults).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Body model file (default: the thesis's 12-node body).
    #[arg(long)]
    body: Option<PathBuf>,
    /// v3: a magnet worn on a segment: a field fixed in sensor NODE's frame (µT, the MPU's axes) from
    /// T0 to T1 s after the start, ramping in over its first second and out over its last.
    /// Repeatable. E.g. `--magnet N1_1:10:60:20,-15,10` (a watch on the right forearm).
    #[arg(long, value_name = "NODE:T0:T1:BX,BY,BZ")]
    magnet: Vec<sim::magnet::Magnet>,
    /// v3: a magnetic dipole fixed in the room at X,Y,Z metres (the body's frame at the start: x
    /// forward, y left, z up, the pelvis joint at the origin), moment MX,MY,MZ A·m², for the whole
    /// run or from T0 to T1 s. Every sensor feels it by its distance. Repeatable.
    #[arg(long, value_name = "X,Y,Z:MX,MY,MZ[:T0:T1]")]
    dipole: Vec<sim::magnet::Dipole>,
    /// Write every valid line sent, with its send time in Unix µs, to FILE; for v3, one line per
    /// frame sent: `<unix_us> v3 <SOU> <seq> <t_us> <w,x,y,z> <w,x,y,z>` with the true time of the
    /// frame's reads and each sensor's true orientation (sensor → NWU; `-` if absent).
    #[arg(long, value_name = "FILE")]
    truth: Option<PathBuf>,
}

fn secs(name: &str, v: f64) -> anyhow::Result<Duration> {
    Duration::try_from_secs_f64(v).map_err(|_| anyhow::anyhow!("--{name} {v}: must be a non-negative number of seconds"))
}

fn main() -> std::process::ExitCode {
    mocap_node::exit_code(real_main())
}

fn real_main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    mocap_node::init_tracing();
    let mut c = SimConfig::new(cli.count, cli.dir.clone());
    c.rate = cli.rate.unwrap_or(cli.format.default_rate());
    c.format = cli.format;
    c.clock_error_pct = cli.clock_error;
    c.faults = cli.faults;
    c.unplug_every = secs("unplug-every", cli.unplug_every)?;
    c.unplug_for = secs("unplug-for", cli.unplug_for)?;
    c.noise_deg = cli.noise;
    c.sensor = cli.sensor.unwrap_or(SensorModel::Madgwick);
    c.mounting_deg = cli.mounting;
    c.boot = secs("boot", cli.boot)?;
    c.duration = cli.duration.map(|d| secs("duration", d)).transpose()?;
    c.seed = cli.seed;
    c.truth = cli.truth.clone();
    if (!cli.magnet.is_empty() || !cli.dipole.is_empty()) && c.format != SimFormat::V3 {
        anyhow::bail!("--magnet/--dipole disturb the raw magnetometer, which only raw-mode units send: add --format v3");
    }
    c.magnets = cli.magnet.clone();
    c.dipoles = cli.dipole.clone();
    if let Some(b) = &cli.body {
        c.body = mocap_body::Body::load(b)?;
    }
    for m in &c.magnets {
        if c.body.index_of(&m.node).is_none() {
            anyhow::bail!(
                "--magnet {}: the body has no node {:?} (its nodes: {:?})",
                m.node,
                m.node,
                c.body.nodes().iter().map(|n| n.id.as_str()).collect::<Vec<_>>()
            );
        }
    }
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook_consts::SIGINT, signal_hook_consts::SIGTERM] {
        let s = stop.clone();
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
        unsafe { register(sig, s) }?;
    }
    eprintln!(
        "sou-sim: {} {} SOUs at {} {}/s in {} (links {}/ttySOU0..{}), faults {:?}",
        c.count,
        c.format.name(),
        c.rate,
        if c.format == SimFormat::V3 { "frames" } else { "lines" },
        c.dir.display(),
        c.dir.display(),
        c.count.saturating_sub(1),
        c.faults
    );
    let reports = sim::run(c, stop)?;
    println!("{}", serde_json::to_string(&reports)?);
    Ok(())
}

mod signal_hook_consts {
    pub const SIGINT: nix::sys::signal::Signal = nix::sys::signal::Signal::SIGINT;
    pub const SIGTERM: nix::sys::signal::Signal = nix::sys::signal::Signal::SIGTERM;
}

static STOP: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();

extern "C" fn on_signal(_: nix::libc::c_int) {
    if let Some(s) = STOP.get() {
        s.store(true, Ordering::Relaxed);
    }
}

unsafe fn register(sig: nix::sys::signal::Signal, stop: Arc<AtomicBool>) -> anyhow::Result<()> {
    use nix::sys::signal::{sigaction, SaFlags, SigAction, SigHandler, SigSet};
    let _ = STOP.set(stop);
    let action = SigAction::new(SigHandler::Handler(on_signal), SaFlags::empty(), SigSet::empty());
    sigaction(sig, &action).map(|_| ()).map_err(|e| anyhow::anyhow!("installing a {sig} handler: {e}"))
}
