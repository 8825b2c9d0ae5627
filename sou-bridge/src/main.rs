//! `sou-bridge`: reads SOU serial ports and publishes each SOU on `mocap/<rig>/sou/<SOU>`.

use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;
use mocap_node::ZenohArgs;
use sou_bridge::BridgeConfig;

/// Reads every SOU's serial stream, time-stamps each line and republishes it on its own Zenoh key.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Cli {
    /// Serial port path or shell glob (repeatable), optionally with its own baud rate:
    /// `--port '/dev/sou/raw-*@500000'` (raw-mode v3 units) beside `--port '/dev/sou/*'`.
    /// Default: /dev/ttyUSB* and /dev/ttyACM*.
    #[arg(long = "port", value_name = "PATH|GLOB[@BAUD]")]
    ports: Vec<String>,
    /// Baud rate of the ports given without one (v1/v2 units: 115200; raw-mode v3 units: 500000).
    #[arg(long, default_value_t = 115_200)]
    baud: u32,
    /// Per-sensor calibration of raw-mode units (JSON: gyro bias start value, accelerometer
    /// offset/scale, magnetometer hard and soft iron; `mocap-process magcal` writes it). Reload
    /// it without a restart with the control command `calibration reload`.
    #[arg(long, value_name = "FILE.json")]
    calibration: Option<PathBuf>,
    /// Rig name: the <rig> of mocap/<rig>/… keys. Default: this host's name.
    #[arg(long)]
    rig: Option<String>,
    /// Append every accepted line to FILE in the thesis's Table 4 format (local safety log).
    #[arg(long, value_name = "FILE")]
    log: Option<PathBuf>,
    /// Seconds of samples each stream's recovery cache answers zenoh-ext's queries from (served
    /// from the history, so never more than --history-seconds)...
    #[arg(long, default_value_t = 60.0)]
    cache_seconds: f64,
    /// ...at up to this many lines per second per SOU (raw-mode units send 200).
    #[arg(long, default_value_t = 200.0)]
    cache_rate: f64,
    /// Seconds of samples the history queryable serves (gap filling by recorders).
    #[arg(long, default_value_t = 300.0)]
    history_seconds: f64,
    /// Seconds between rescans of the port globs (hot-plug).
    #[arg(long, default_value_t = 2.0)]
    rescan: f64,
    /// Seconds without a valid line before an SOU's liveliness token is dropped.
    #[arg(long, default_value_t = 3.0)]
    silence: f64,
    /// Milliseconds a reply or declaration may wait for room on a stalled link before Zenoh
    /// closes that link (its `wait_before_close`; Zenoh's own default is 5000). It bounds how
    /// long a stalled querier holds up the bridge's query threads, and a port announcing its unit
    /// (a declaration) on a stalled link (a pty buffers 1.7 s of raw-mode frames).
    /// Default 500, unless the --config file sets its own.
    #[arg(long, value_name = "MS", value_parser = clap::value_parser!(u64).range(1..=60_000))]
    stalled_link_ms: Option<u64>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

fn secs(name: &str, v: f64) -> anyhow::Result<Duration> {
    Duration::try_from_secs_f64(v).map_err(|_| anyhow::anyhow!("--{name} {v}: must be a non-negative number of seconds"))
}

fn main() -> std::process::ExitCode {
    mocap_node::exit_code(real_main())
}

#[tokio::main]
async fn real_main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    mocap_node::init_tracing();
    let rig = cli.rig.clone().unwrap_or_else(|| mocap_wire::keys::sanitize_chunk(&mocap_node::host_name()));
    let mut config = BridgeConfig::new(&rig);
    if !cli.ports.is_empty() {
        config.ports = cli.ports.clone();
    }
    config.baud = cli.baud;
    config.log = cli.log.clone();
    config.calibration = cli.calibration.clone();
    config.cache_samples = ((cli.cache_seconds * cli.cache_rate).ceil() as usize).max(1);
    let history = secs("history-seconds", cli.history_seconds)?;
    config.history_for = history;
    config.history_max = ((cli.history_seconds * cli.cache_rate.max(250.0)).ceil() as usize).max(1);
    config.rescan = secs("rescan", cli.rescan)?.max(Duration::from_millis(50));
    config.silence = secs("silence", cli.silence)?;
    let shutdown = mocap_node::shutdown_token()?;
    let wait = cli.stalled_link_ms.map(Duration::from_millis);
    let session = cli.zenoh.open_adjusted_until(&shutdown, |c| sou_bridge::bound_stalled_link_wait(c, wait)).await?;
    let result = sou_bridge::run(config, session.clone(), shutdown).await;
    let _ = session.close().await;
    result
}
