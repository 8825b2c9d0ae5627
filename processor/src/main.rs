//! `mocap-process`: the thesis's post-processing from the command line. See the README.

use std::io::{IsTerminal, Write};
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use mocap_body::Body;
use mocap_process::clean::{clean_reader, raw_path, CleanOptions, Cleaned};
use mocap_process::error_budget::{error_budget, format_table, MADGWICK_DYNAMIC, MADGWICK_STATIC};
use mocap_process::fuse::{fuse_csv, Filter, FuseCsvOptions};
use mocap_process::pipeline::{process, PipelineConfig, Progress, RelativeMode};
use mocap_process::smooth::SmoothSpec;
use mocap_process::{bounded, output, plot, summary};

#[derive(Parser)]
#[command(
    name = "mocap-process",
    version,
    about = "Post-processing of thesis-format SOU logs: clean, summarise, relative rotations, T-pose, smoothing, resampling"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// The thesis's data summary (time frame, SOUs, sample counts and intervals).
    Summary {
        #[command(flatten)]
        input: InputArgs,
    },
    /// The offline pipeline: relative rotations, T-pose, smoothing, resampling, unwrap → CSV.
    Run {
        #[command(flatten)]
        input: InputArgs,
        #[command(flatten)]
        pipe: PipeArgs,
        /// Output CSV (`-` for stdout).
        #[arg(short, long)]
        output: PathBuf,
    },
    /// The thesis's Table 7: chain length × per-axis sensor error (pitch, roll, yaw), static and dynamic.
    ErrorBudget {
        /// Body file (JSON, layout of crates/mocap-body/bodies/human12.json); default: the thesis's Table 1.
        #[arg(long)]
        body: Option<PathBuf>,
        /// Static error per axis in degrees, PITCH,ROLL,YAW (default: Table 5, Madgwick).
        #[arg(long = "static", value_parser = parse_triple)]
        static_err: Option<[f64; 3]>,
        /// Dynamic error per axis in degrees, PITCH,ROLL,YAW (default: Table 6, Madgwick).
        #[arg(long = "dynamic", value_parser = parse_triple)]
        dynamic_err: Option<[f64; 3]>,
    },
    /// Live: subscribe to raw SOU samples (or another processor's frames), publish relative-rotation
    /// frames on <output>/pose and <output>/joint/<node>. Chains: smoother → T-pose → anything.
    Stream {
        /// Rig whose samples to read (default input mocap/<rig>/sou/*, output mocap/<rig>). Default:
        /// this host's name.
        #[arg(long)]
        rig: Option<String>,
        /// Key expression(s) to read instead: raw `mocap/<rig>/sou/*` or a processor's `<prefix>/pose`.
        #[arg(long)]
        input: Vec<String>,
        /// Prefix to publish under (`<prefix>/pose`, `<prefix>/joint/<node>`).
        #[arg(long)]
        output: Option<String>,
        /// This processor's name: its control key is <output>/processor/<name>/control.
        #[arg(long, default_value = "stream")]
        name: String,
        /// Body file (JSON); default: the thesis's Table 1.
        #[arg(long)]
        body: Option<PathBuf>,
        /// one-euro:mincutoff=F,beta=B[,dcutoff=D] | quat-gaussian:sigma=S (fixed lag ⌊4S+½⌋ frames) | none.
        #[arg(long, default_value = "none")]
        smooth: SmoothSpec,
        /// Frames per second.
        #[arg(long, default_value_t = 60.0)]
        rate: f64,
        /// Frames are made this far behind the newest sample (ms), so every SOU's samples bracket
        /// them: `auto` (default) follows the units' measured timing (200 Hz raw-mode units ≈ 10 ms,
        /// 26 Hz v1 units ≈ 60 ms; bounded to 5–250 ms), or a fixed number of ms.
        #[arg(long, default_value = "auto")]
        delay_ms: String,
        /// Calibrate on the T-pose over the first S seconds (also on command: `tpose [S]`).
        #[arg(long)]
        tpose_seconds: Option<f64>,
        /// Do not publish the per-node <output>/joint/<node> samples.
        #[arg(long)]
        no_joints: bool,
        #[command(flatten)]
        zenoh: mocap_node::ZenohArgs,
    },
    /// An orientation filter over a raw 9-axis log (columns gyr_x..z rad/s, acc_x..z m/s², mag_x..z)
    /// → qw,qx,qy,qz (sensor → NWU) per row: Madgwick, VQF, or offline VQF. Or, given a recorded
    /// session directory, its raw channels fused again into a new session directory.
    Fuse {
        /// `.csv` or `.csv.gz` with a header naming the columns (extra columns ignored), or a
        /// session directory recorded with raw-mode (v3) units.
        input: PathBuf,
        /// Output CSV (`qw,qx,qy,qz` per input row); for a session, the new session directory.
        #[arg(short, long)]
        output: PathBuf,
        /// Sample rate of the log, Hz (dt = 1/rate). CSV only: a session's Δt comes from the units'
        /// clocks.
        #[arg(long, allow_negative_numbers = true)]
        rate: Option<f64>,
        /// madgwick, vqf (the online filter the bridge runs), vqf-offline (forward-backward over the
        /// whole log). Default: madgwick for a CSV, vqf-offline for a session.
        #[arg(long, value_enum)]
        filter: Option<FilterArg>,
        /// Madgwick's gain β (default 0.1).
        #[arg(long)]
        beta: Option<f64>,
        /// Madgwick: reproduce x-io's MadgwickAHRS.c (the Arduino library), quirks included, in f32.
        #[arg(long)]
        xio: bool,
        /// IMU only (gyro + accelerometer; Madgwick takes its initial heading from the magnetometer).
        #[arg(long)]
        imu: bool,
        /// Session only: the bridge's calibration file (JSON) to apply to the raw counts.
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// Session only: where the heading comes from. mag: each sensor's own 9D fusion;
        /// constraints: 9D, but each hinge joint's child (elbows, knees) follows its parent's
        /// heading through the joint, its magnetometer unused; constraints-only: no magnetometer
        /// anywhere (6D fusion, every sensor's heading aligned to the anchor's in the T-pose, hinge
        /// children corrected through their parents). The constraint modes need --tpose.
        #[arg(long, value_enum, default_value = "mag")]
        heading: HeadingArg,
        /// Session only: T-pose interval START:END in seconds of the session (as `run --tpose`),
        /// for the joint axes in the sensors' frames (--heading constraints*).
        #[arg(long, value_parser = parse_interval)]
        tpose: Option<(f64, f64)>,
        /// Session only: body file (JSON) whose hinge joints are corrected; default: the built-in
        /// human12.json.
        #[arg(long)]
        body: Option<PathBuf>,
    },
    /// Magnetometer calibration without MagMaster: fit an ellipsoid to raw samples of a figure-8
    /// motion. From a CSV (columns mag_x,mag_y,mag_z): the firmware's mag_cal.h. From a recorded
    /// session with `--sou N3`: hard and soft iron per sensor of that raw-mode unit, written into the
    /// bridge's calibration file (other sensors' entries kept).
    Magcal {
        /// CSV (header naming mag_x,mag_y,mag_z; extra columns ignored), or a session directory.
        input: PathBuf,
        /// CSV: the header to write (firmware/sou/mag_cal.h is the default the firmware builds
        /// with). Session: the calibration file to write or update (default: print it to stdout).
        #[arg(short, long)]
        output: Option<PathBuf>,
        /// Session only: the raw-mode unit to calibrate (both of its sensors).
        #[arg(long)]
        sou: Option<String>,
        /// Session only: the rig, when several recorded that SOU id.
        #[arg(long)]
        rig: Option<String>,
    },
    /// SVG plots: raw vs processed per node and axis, amplitude spectra, per-SOU rates.
    Plot {
        #[command(flatten)]
        input: InputArgs,
        #[command(flatten)]
        pipe: PipeArgs,
        /// Output directory (created).
        #[arg(short, long)]
        output: PathBuf,
    },
}

#[derive(Args)]
struct InputArgs {
    /// A thesis-format raw log (`t_ms,SOU,yaw1,pitch1,roll1,yaw2,pitch2,roll2`, header optional) or a
    /// recorder session directory (its raw.csv is read).
    input: PathBuf,
    /// Drop the first N data lines (fixed-length cleaning; a header line is not counted).
    #[arg(long, default_value_t = 0)]
    skip_lines: usize,
    /// Drop the first S seconds after the first clean sample.
    #[arg(long, default_value_t = 0.0)]
    skip_seconds: f64,
    /// List every dropped line (line number and reason) on stderr.
    #[arg(long)]
    report: bool,
    /// Drop a line older than its SOU's previous one instead of failing.
    #[arg(long)]
    drop_backwards: bool,
    /// auto: logs above 64 MB are read in several passes in bounded memory (run, summary; the same
    /// output), smaller ones held whole (faster); whole: hold the log whole (about 4× its size in
    /// memory); bounded: always the passes.
    #[arg(long, value_enum, default_value = "auto")]
    memory: MemoryArg,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum MemoryArg {
    Auto,
    Whole,
    Bounded,
}

/// `--memory auto` reads a log larger than this in bounded memory.
const AUTO_BOUNDED_ABOVE: u64 = 64_000_000;
/// `--memory auto` refuses to hold a log larger than this whole (for what the bounded passes cannot
/// do: `--smooth fft`, `--relative euler`, `plot`): the in-memory path's peak RSS is about 200 bytes
/// per sample, 3.5–4 bytes per byte of log, so this keeps it near 1 GB.
const WHOLE_LIMIT: u64 = 256_000_000;

#[derive(Clone, Copy, ValueEnum)]
enum FilterArg {
    Madgwick,
    Vqf,
    VqfOffline,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum HeadingArg {
    Mag,
    Constraints,
    ConstraintsOnly,
}

impl HeadingArg {
    fn mode(self) -> mocap_process::session_heading::HeadingMode {
        use mocap_process::session_heading::HeadingMode as H;
        match self {
            HeadingArg::Mag => H::Mag,
            HeadingArg::Constraints => H::Constraints,
            HeadingArg::ConstraintsOnly => H::ConstraintsOnly,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum RelArg {
    Quat,
    Euler,
}

#[derive(Args)]
struct PipeArgs {
    /// Body file (JSON); default: the thesis's Table 1.
    #[arg(long)]
    body: Option<PathBuf>,
    /// quat: q_parent⁻¹⊗q_child, parent SLERP-interpolated at the child's stamp; euler: the thesis's
    /// per-axis subtraction (wrong for compound rotations, for comparison).
    #[arg(long, value_enum, default_value = "quat")]
    relative: RelArg,
    /// T-pose interval START:END in seconds (re-based time): calibrate sensor mountings.
    #[arg(long, value_parser = parse_interval)]
    tpose: Option<(f64, f64)>,
    /// gaussian:sigma=SX,SY,SZ | fft:threshold=T,keep=K | quat-gaussian:sigma=S |
    /// one-euro:mincutoff=F,beta=B[,dcutoff=D] | none. Sigmas in samples. Default: quat-gaussian:sigma=1
    /// (with --relative euler: gaussian:sigma=1).
    #[arg(long)]
    smooth: Option<SmoothSpec>,
    /// Resample every node to a uniform clock at HZ (SLERP).
    #[arg(long)]
    rate: Option<f64>,
}

fn parse_triple(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> =
        s.split(',').map(|x| x.trim().parse::<f64>().map_err(|_| format!("{x:?} is not a number"))).collect::<Result<_, _>>()?;
    match v.as_slice() {
        [a, b, c] if v.iter().all(|x| x.is_finite() && *x >= 0.0) => Ok([*a, *b, *c]),
        _ => Err(format!("{s:?}: want three finite numbers ≥ 0, PITCH,ROLL,YAW")),
    }
}

fn parse_interval(s: &str) -> Result<(f64, f64), String> {
    let (a, b) = s.split_once(':').ok_or_else(|| format!("{s:?}: want START:END in seconds"))?;
    let p = |x: &str| x.trim().parse::<f64>().map_err(|_| format!("{x:?} is not a number of seconds"));
    let (a, b) = (p(a)?, p(b)?);
    if !(a.is_finite() && b.is_finite() && 0.0 <= a && a <= b) {
        return Err(format!("{s:?}: need 0 ≤ START ≤ END"));
    }
    Ok((a, b))
}

/// A progress bar on stderr, only when both stdout and stderr are terminals.
struct Bar(Option<indicatif::ProgressBar>);

impl Bar {
    fn new() -> Bar {
        let on = std::io::stderr().is_terminal() && std::io::stdout().is_terminal();
        Bar(on.then(|| {
            let b = indicatif::ProgressBar::new(0);
            b.set_style(
                indicatif::ProgressStyle::with_template("{msg:>9} [{bar:40}] {pos}/{len} ({elapsed})")
                    .expect("the template is valid")
                    .progress_chars("=> "),
            );
            b
        }))
    }
    fn finish(&self) {
        if let Some(b) = &self.0 {
            b.finish_and_clear();
        }
    }
}

impl Progress for Bar {
    fn stage(&mut self, name: &str, total: u64) {
        if let Some(b) = &self.0 {
            b.set_message(name.to_string());
            b.set_length(total);
            b.set_position(0);
        }
    }
    fn advance(&mut self, n: u64) {
        if let Some(b) = &self.0 {
            b.inc(n);
        }
    }
}

/// Whether to read INPUT in bounded-memory passes. `bounded`: whether the passes can do the job
/// (else why not).
fn use_bounded(input: &InputArgs, bounded: Result<(), String>) -> Result<bool> {
    let path = raw_path(&input.input);
    let origin = path.display().to_string();
    // An unreadable input: the whole path names the problem.
    let Ok(meta) = std::fs::metadata(&path) else { return Ok(false) };
    let regular = meta.is_file();
    match input.memory {
        MemoryArg::Whole => Ok(false),
        MemoryArg::Bounded => {
            anyhow::ensure!(regular, "{origin}: --memory bounded reads the log several times: it must be a regular file");
            bounded.map_err(|e| anyhow::anyhow!("--memory bounded: {e}"))?;
            Ok(true)
        }
        MemoryArg::Auto if !regular || meta.len() <= AUTO_BOUNDED_ABOVE => Ok(false),
        MemoryArg::Auto => match bounded {
            Ok(()) => Ok(true),
            Err(why) if meta.len() > WHOLE_LIMIT => anyhow::bail!(
                "{origin}: {:.0} MB: {why}, and holding a log above {:.0} MB is refused (it takes about 4 times its size in memory); pass --memory whole to allow it",
                meta.len() as f64 / 1e6,
                WHOLE_LIMIT as f64 / 1e6
            ),
            Err(_) => Ok(false),
        },
    }
}

fn clean_options(input: &InputArgs) -> CleanOptions {
    CleanOptions { skip_lines: input.skip_lines, skip_seconds: input.skip_seconds, drop_backwards: input.drop_backwards }
}

/// The bounded-memory scan of INPUT, with the report or the dropped-lines note as `load` prints them.
fn scan(input: &InputArgs, tracked: &[String], summary: bool, bar: &mut Bar) -> Result<(bounded::Scan, Option<summary::Summary>)> {
    let path = raw_path(&input.input);
    let origin = path.display().to_string();
    let size = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    if input.report {
        // The report is printed during the scans.
        bar.finish();
    }
    bar.stage("scan", size);
    let mut done = 0u64;
    let stderr = std::io::stderr();
    let mut report = std::io::BufWriter::new(stderr.lock());
    let r = bounded::scan(
        &path,
        &origin,
        &clean_options(input),
        tracked,
        input.report.then_some(&mut report as &mut dyn Write),
        summary,
        bounded::Tuning::default(),
        &mut |pos| {
            bar.advance((pos as u64).saturating_sub(done));
            done = done.max(pos as u64);
        },
    );
    let (scan, sum) = r?;
    if input.report {
        bar.finish();
        report.write_all(bounded::report_footer(&scan).as_bytes())?;
        report.flush()?;
    } else if scan.dropped > 0 {
        eprintln!("mocap-process: {origin}: {} lines dropped (list them with --report)", scan.dropped);
    }
    Ok((scan, sum))
}

fn load(input: &InputArgs, bar: &mut Bar) -> Result<Cleaned> {
    let path = raw_path(&input.input);
    let origin = path.display().to_string();
    let mut file = std::fs::File::open(&path).with_context(|| format!("{origin}: cannot read"))?;
    let size = file.metadata().map(|m| m.len()).unwrap_or(0);
    let opts = clean_options(input);
    bar.stage("clean", size);
    let mut done = 0u64;
    let cleaned = clean_reader(&mut file, &origin, &opts, &mut |pos| {
        bar.advance((pos as u64).saturating_sub(done));
        done = done.max(pos as u64);
    });
    let cleaned = cleaned?;
    if input.report {
        bar.finish();
        eprint!("{}", cleaned.report());
    } else if !cleaned.dropped.is_empty() {
        eprintln!("mocap-process: {origin}: {} lines dropped (list them with --report)", cleaned.dropped.len());
    }
    Ok(cleaned)
}

fn body(path: &Option<PathBuf>) -> Result<Body> {
    Ok(match path {
        Some(p) => Body::load(p)?,
        None => Body::table1(),
    })
}

fn config(p: &PipeArgs, keep_raw: bool) -> PipelineConfig {
    let relative = match p.relative {
        RelArg::Quat => RelativeMode::Quat,
        RelArg::Euler => RelativeMode::Euler,
    };
    let smooth = p.smooth.clone().unwrap_or_else(|| match (relative, SmoothSpec::default_spec()) {
        (RelativeMode::Euler, SmoothSpec::QuatGaussian { sigma }) => SmoothSpec::Gaussian { x: sigma, y: sigma, z: sigma },
        (_, s) => s,
    });
    PipelineConfig { relative, tpose: p.tpose, smooth, rate: p.rate, keep_raw }
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mocap-process: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    let mut bar = Bar::new();
    match cli.cmd {
        Cmd::Summary { input } => {
            if use_bounded(&input, Ok(()))? {
                let (_, sum) = scan(&input, &[], true, &mut bar)?;
                bar.finish();
                print!("{}", sum.expect("a summary was asked for"));
            } else {
                let c = load(&input, &mut bar)?;
                bar.finish();
                print!("{}", summary::summarize(&c));
            }
        }
        Cmd::Run { input, pipe, output: out } => {
            let b = body(&pipe.body)?;
            let cfg = config(&pipe, false);
            if use_bounded(&input, bounded::supports(&cfg))? {
                return run_bounded(&input, &b, &cfg, &out, &mut bar);
            }
            let c = load(&input, &mut bar)?;
            let p = process(&c, &b, &cfg, &mut bar)?;
            warn_ignored(&p.ignored_sous, &c.origin);
            warn_spread(p.calibration.as_ref(), &b);
            let rows: u64 = p.nodes.iter().map(|n| n.t_ms.len() as u64).sum();
            bar.stage("write", rows);
            let mut last = 0u64;
            let mut tick = |k: u64| {
                bar.advance(k - last);
                last = k;
            };
            if out.as_os_str() == "-" {
                let stdout = std::io::stdout();
                let mut w = stdout.lock();
                output::write_csv(&p, &mut w, &mut tick).context("writing stdout")?;
            } else {
                let mut f =
                    std::io::BufWriter::new(std::fs::File::create(&out).with_context(|| format!("{}: cannot create", out.display()))?);
                output::write_csv(&p, &mut f, &mut tick).with_context(|| format!("{}: cannot write", out.display()))?;
                f.flush()?;
            }
            bar.finish();
        }
        Cmd::Stream { rig, input, output, name, body: bp, smooth, rate, delay_ms, tpose_seconds, no_joints, zenoh } => {
            let b = body(&bp)?;
            let rig = rig.unwrap_or_else(|| mocap_wire::keys::sanitize_chunk(&mocap_node::host_name()));
            mocap_wire::keys::check_chunk("--rig", &rig).map_err(anyhow::Error::msg)?;
            mocap_wire::keys::check_chunk("--name", &name).map_err(anyhow::Error::msg)?;
            anyhow::ensure!(rate.is_finite() && rate > 0.0, "--rate {rate}: must be a positive number of frames per second");
            let delay = match delay_ms.as_str() {
                "auto" => mocap_process::stream::Delay::Auto,
                ms => match ms.parse::<f64>() {
                    Ok(v) if v.is_finite() && (0.0..=10_000.0).contains(&v) => mocap_process::stream::Delay::Fixed((v * 1000.0) as u64),
                    _ => anyhow::bail!("--delay-ms {ms:?}: must be `auto` or a number of milliseconds in 0–10000"),
                },
            };
            let smooth = mocap_process::stream::LiveSmooth::from_spec(&smooth).map_err(anyhow::Error::msg)?;
            let settings = mocap_process::stream::StreamSettings { rate, delay, tpose_leading_s: tpose_seconds, smooth };
            let epoch = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_micros() as u64).unwrap_or(0);
            let streamer = mocap_process::stream::Streamer::new(b, settings, epoch);
            let config = mocap_process::live::LiveConfig {
                input: if input.is_empty() { vec![mocap_wire::keys::sou_all(&rig)] } else { input },
                output: output.unwrap_or_else(|| mocap_wire::keys::rig_prefix(&rig)),
                name,
                joints: !no_joints,
            };
            mocap_node::init_tracing();
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(async {
                let shutdown = mocap_node::shutdown_token()?;
                let session = zenoh.open_until(&shutdown).await?;
                let r = mocap_process::live::run(config, streamer, session.clone(), shutdown).await;
                let _ = session.close().await;
                r
            })?;
        }
        Cmd::Fuse { input, output: out, rate, filter, beta, xio, imu, calibration, heading, tpose, body: bp } => {
            let filter = filter.map(|f| match f {
                FilterArg::Madgwick => Filter::Madgwick,
                FilterArg::Vqf => Filter::Vqf,
                FilterArg::VqfOffline => Filter::VqfOffline,
            });
            if input.is_dir() {
                let h = HeadingOpts { mode: heading.mode(), tpose, body: bp.as_ref().map(|p| body(&Some(p.clone()))).transpose()? };
                fuse_session(&input, &out, rate, filter.unwrap_or(Filter::VqfOffline), beta, xio, imu, calibration, h)?;
                return Ok(());
            }
            anyhow::ensure!(calibration.is_none(), "--calibration applies to a session directory, not to a CSV log");
            anyhow::ensure!(
                heading == HeadingArg::Mag && tpose.is_none() && bp.is_none(),
                "--heading, --tpose and --body apply to a session directory, not to a CSV log"
            );
            let rate = rate.ok_or_else(|| anyhow::anyhow!("--rate HZ is required for a CSV log"))?;
            let filter = filter.unwrap_or(Filter::Madgwick);
            let r = fuse_csv(&input, &FuseCsvOptions { filter, rate_hz: rate, beta, xio, imu })?;
            mocap_fusion::write_quaternions_file(&out, &r.quats).map_err(|e| anyhow::anyhow!("{e}"))?;
            eprintln!("mocap-process: fused {} rows into {}", r.quats.len(), out.display());
            if let Some(note) = r.summary {
                eprintln!("mocap-process: {note}");
            }
        }
        Cmd::Magcal { input, output: out, sou, rig } => {
            if input.is_dir() {
                let sou = sou.ok_or_else(|| anyhow::anyhow!("{}: a session directory: name the unit with --sou N3", input.display()))?;
                magcal_session(&input, &sou, rig.as_deref(), out.as_deref())?;
                return Ok(());
            }
            anyhow::ensure!(sou.is_none() && rig.is_none(), "--sou and --rig apply to a session directory, not to a CSV file");
            let out = out.ok_or_else(|| anyhow::anyhow!("-o mag_cal.h is required for a CSV file"))?;
            let cal = mocap_magcal::fit_file(&input).map_err(|e| anyhow::anyhow!("{e}"))?;
            std::fs::write(&out, cal.to_c_header()).with_context(|| format!("{}: cannot write", out.display()))?;
            eprintln!("mocap-process: wrote {} (build the firmware with MAG_CAL={})", out.display(), out.display());
        }
        Cmd::ErrorBudget { body: bp, static_err, dynamic_err } => {
            let b = body(&bp)?;
            let rows = error_budget(&b, static_err.unwrap_or(MADGWICK_STATIC), dynamic_err.unwrap_or(MADGWICK_DYNAMIC));
            print!("{}", format_table(&rows));
        }
        Cmd::Plot { input, pipe, output: dir } => {
            let b = body(&pipe.body)?;
            let cfg = config(&pipe, true);
            use_bounded(&input, Err("plots need the whole series (spectra, raw and processed curves)".into()))?;
            let c = load(&input, &mut bar)?;
            let p = process(&c, &b, &cfg, &mut bar)?;
            bar.finish();
            warn_ignored(&p.ignored_sous, &c.origin);
            let files = plot::plot_all(&c, &p, &dir).with_context(|| format!("{}: cannot write plots", dir.display()))?;
            eprintln!("mocap-process: wrote {} SVG files and index.html to {}", files, dir.display());
        }
    }
    Ok(())
}

/// `fuse`'s heading options for a session.
struct HeadingOpts {
    mode: mocap_process::session_heading::HeadingMode,
    tpose: Option<(f64, f64)>,
    body: Option<Body>,
}

#[allow(clippy::too_many_arguments)]
fn fuse_session(
    input: &std::path::Path,
    out: &std::path::Path,
    rate: Option<f64>,
    filter: Filter,
    beta: Option<f64>,
    xio: bool,
    imu: bool,
    calibration: Option<PathBuf>,
    h: HeadingOpts,
) -> Result<()> {
    anyhow::ensure!(rate.is_none(), "--rate applies to a CSV log: a session's Δt comes from each unit's clock");
    if filter != Filter::Madgwick {
        anyhow::ensure!(beta.is_none(), "--beta applies to --filter madgwick only, not {}", filter.name());
        anyhow::ensure!(!xio, "--xio applies to --filter madgwick only, not {}", filter.name());
    }
    if let Some(b) = beta {
        anyhow::ensure!(b.is_finite() && b >= 0.0, "--beta {b}: must be ≥ 0");
    }
    let calibration = match calibration {
        Some(p) => {
            let text = std::fs::read_to_string(&p).with_context(|| format!("--calibration {}", p.display()))?;
            let c =
                mocap_wire::calibration::Calibration::parse(&text).map_err(|e| anyhow::anyhow!("--calibration {}: {e}", p.display()))?;
            Some((p, c))
        }
        None => None,
    };
    let opts = mocap_process::session_fuse::SessionFuseOptions {
        filter,
        beta,
        xio,
        imu,
        calibration,
        heading: h.mode,
        tpose: h.tpose,
        body: h.body,
    };
    let r = mocap_process::session_fuse::fuse_session(input, out, &opts)?;
    for l in r.summary() {
        eprintln!("mocap-process: {l}");
    }
    eprintln!("mocap-process: wrote {} in {} (--filter {})", r.files.join(", "), out.display(), r.filter);
    Ok(())
}

fn magcal_session(input: &std::path::Path, sou: &str, rig: Option<&str>, out: Option<&std::path::Path>) -> Result<()> {
    use mocap_process::session_magcal as m;
    let r = m::fit_session(input, sou, rig)?;
    if let Some(t) = &r.torn {
        eprintln!("mocap-process: warning: {}: the log is cut short ({t}); everything before was used", input.display());
    }
    let mut fits = Vec::new();
    let mut refused = Vec::new();
    for s in &r.sensors {
        match s {
            Ok(f) => {
                eprintln!("mocap-process: {}", f.describe());
                fits.push(f);
            }
            Err(e) => refused.push(e.clone()),
        }
    }
    let fatal = refused.iter().filter(|e| !e.absent).count();
    for e in &refused {
        eprintln!("mocap-process: {}{}", e.message, if e.absent { " (skipped)" } else { "" });
    }
    anyhow::ensure!(fatal == 0 && !fits.is_empty(), "{}/{sou}: no calibration written", r.rig);
    match out {
        Some(p) => {
            m::write_file(p, &fits)?;
            let nodes: Vec<&str> = fits.iter().map(|f| f.node.as_str()).collect();
            eprintln!(
                "mocap-process: wrote {} ({}); load it with `sou-bridge --calibration {}` or, on a running bridge, `sou-watch --rig {} --control \"calibration reload\"`",
                p.display(),
                nodes.join(", "),
                p.display(),
                r.rig
            );
        }
        None => print!("{}", m::update(mocap_wire::calibration::Calibration::default(), &fits).to_json()),
    }
    Ok(())
}

fn warn_ignored(ignored: &[String], origin: &str) {
    if !ignored.is_empty() {
        eprintln!("mocap-process: warning: {origin}: SOUs {ignored:?} are not in the body and were ignored");
    }
}

/// `run` in bounded memory: the same checks, warnings and output as the in-memory path.
fn run_bounded(input: &InputArgs, b: &Body, cfg: &PipelineConfig, out: &std::path::Path, bar: &mut Bar) -> Result<()> {
    let (scan, _) = scan(input, &b.sou_ids(), false, bar)?;
    let origin = scan.origin.clone();
    let plan = bounded::plan(scan, b, cfg)?;
    warn_ignored(&plan.ignored_sous, &origin);
    warn_spread(plan.calibration.as_ref(), b);
    bar.stage("write", plan.rows());
    if out.as_os_str() == "-" {
        let stdout = std::io::stdout();
        let mut w = std::io::BufWriter::with_capacity(1 << 16, stdout.lock());
        bounded::write(plan, &mut w, bar).context("writing stdout")?;
        w.flush()?;
    } else {
        let mut f = std::io::BufWriter::with_capacity(
            1 << 16,
            std::fs::File::create(out).with_context(|| format!("{}: cannot create", out.display()))?,
        );
        bounded::write(plan, &mut f, bar).with_context(|| format!("{}: cannot write", out.display()))?;
        f.flush()?;
    }
    bar.finish();
    Ok(())
}

fn warn_spread(cal: Option<&mocap_process::tpose::Calibration>, b: &Body) {
    if let Some(cal) = cal {
        for (i, s) in cal.spread_deg.iter().enumerate() {
            if *s > 10.0 {
                eprintln!(
                    "mocap-process: warning: node {} moved {s:.1}° during --tpose: the wearer was not still, calibration is doubtful",
                    b.nodes()[i].id
                );
            }
        }
    }
}
