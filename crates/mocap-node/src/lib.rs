//! What every mocap binary shares: the Zenoh command-line arguments (converted into a
//! [`zenoh::Config`] here and nowhere else), tracing setup, and clean shutdown on SIGINT/SIGTERM.
//!
//! A binary's `main` is: parse its args (flattening [`ZenohArgs`]), call [`init_tracing`], open the
//! session with [`ZenohArgs::open`], and hand a [`shutdown_token`] to its library's `run`.

pub mod one_node;
pub mod ratelimit;

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use tokio_util::sync::CancellationToken;

/// Zenoh connection flags, identical for every node. Flags override the config file.
#[derive(Debug, Clone, Default, Args)]
pub struct ZenohArgs {
    /// A Zenoh configuration file (JSON5), e.g. one of deploy/zenoh/*.json5.
    #[arg(short = 'c', long = "config", value_name = "FILE.json5")]
    pub config: Option<PathBuf>,
    /// Endpoint to connect to, e.g. tcp/192.168.1.20:7447 (repeatable).
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable).
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Zenoh session mode.
    #[arg(long = "mode", value_enum)]
    pub mode: Option<Mode>,
    /// Disable multicast scouting (peers on the LAN are then only found through --connect).
    #[arg(long = "no-multicast-scouting")]
    pub no_multicast_scouting: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Mode {
    Peer,
    Client,
}

impl ZenohArgs {
    /// Builds the Zenoh configuration: the file (if any), then the flags.
    pub fn to_config(&self) -> anyhow::Result<zenoh::Config> {
        let mut config = match &self.config {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| anyhow::anyhow!("{}: invalid Zenoh config: {e}", path.display()))?,
            None => zenoh::Config::default(),
        };
        let set = |config: &mut zenoh::Config, key: &str, value: serde_json::Value| {
            config.insert_json5(key, &value.to_string()).map_err(|e| anyhow::anyhow!("Zenoh option {key} = {value}: {e}"))
        };
        if let Some(mode) = self.mode {
            let m = match mode {
                Mode::Peer => "peer",
                Mode::Client => "client",
            };
            set(&mut config, "mode", serde_json::json!(m))?;
        }
        if !self.connect.is_empty() {
            set(&mut config, "connect/endpoints", serde_json::json!(self.connect))?;
        }
        if !self.listen.is_empty() {
            set(&mut config, "listen/endpoints", serde_json::json!(self.listen))?;
        }
        if self.no_multicast_scouting {
            set(&mut config, "scouting/multicast/enabled", serde_json::json!(false))?;
        }
        Ok(config)
    }

    /// Opens the Zenoh session.
    pub async fn open(&self) -> anyhow::Result<zenoh::Session> {
        open_session(self.to_config()?).await
    }

    /// Opens the Zenoh session unless `shutdown` comes first (a client config may retry its
    /// router for ever; a signal must still stop the node).
    pub async fn open_until(&self, shutdown: &CancellationToken) -> anyhow::Result<zenoh::Session> {
        self.open_adjusted_until(shutdown, |_| Ok(())).await
    }

    /// [`ZenohArgs::open_until`] with the configuration adjusted by the node first (a node's own
    /// defaults for Zenoh settings, applied after the file and the flags).
    pub async fn open_adjusted_until(
        &self,
        shutdown: &CancellationToken,
        adjust: impl FnOnce(&mut zenoh::Config) -> anyhow::Result<()>,
    ) -> anyhow::Result<zenoh::Session> {
        let mut config = self.to_config()?;
        adjust(&mut config)?;
        tokio::select! {
            s = open_session(config) => s,
            _ = shutdown.cancelled() => anyhow::bail!("stopped before the Zenoh session opened"),
        }
    }
}

async fn open_session(config: zenoh::Config) -> anyhow::Result<zenoh::Session> {
    zenoh::open(config).await.map_err(|e| anyhow::anyhow!("cannot open the Zenoh session: {e}"))
}

/// How often one library warning (one callsite) may be logged; the rest are counted.
pub const FOREIGN_WARN_EVERY: std::time::Duration = std::time::Duration::from_secs(5);

/// Logs to stderr; the level comes from `RUST_LOG` (default `info`, Zenoh itself at `warn`).
/// Warnings of libraries (Zenoh) are limited to one line per cause per [`FOREIGN_WARN_EVERY`].
pub fn init_tracing() {
    use tracing_subscriber::{fmt, EnvFilter};
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info,zenoh=warn,zenoh_ext=warn"));
    let format = ratelimit::RateLimited::new(fmt::format().with_target(false), FOREIGN_WARN_EVERY);
    let _ = fmt().with_env_filter(filter).with_writer(std::io::stderr).event_format(format).try_init();
}

/// A token cancelled on the first SIGINT or SIGTERM. A second signal exits at once.
pub fn shutdown_token() -> anyhow::Result<CancellationToken> {
    use tokio::signal::unix::{signal, SignalKind};
    let token = CancellationToken::new();
    let mut int = signal(SignalKind::interrupt()).context("installing the SIGINT handler")?;
    let mut term = signal(SignalKind::terminate()).context("installing the SIGTERM handler")?;
    let t = token.clone();
    tokio::spawn(async move {
        let name = tokio::select! {
            _ = int.recv() => "SIGINT",
            _ = term.recv() => "SIGTERM",
        };
        tracing::info!("{name}: shutting down");
        t.cancel();
        tokio::select! {
            _ = int.recv() => {},
            _ = term.recv() => {},
        }
        tracing::warn!("second signal: exiting now");
        std::process::exit(130);
    });
    Ok(token)
}

/// Ends a binary: prints the error chain (`error: …: …`) without a backtrace and exits 1.
pub fn exit_code(result: anyhow::Result<()>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// The machine's host name, for default rig and recorder names.
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "rig".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        z: ZenohArgs,
    }

    #[test]
    fn flags_land_in_the_config() {
        let cli = Cli::parse_from([
            "x",
            "--mode",
            "client",
            "--connect",
            "tcp/127.0.0.1:7447",
            "--listen",
            "tcp/127.0.0.1:0",
            "--no-multicast-scouting",
        ]);
        let c = cli.z.to_config().unwrap();
        let s = format!("{c}");
        assert!(s.contains("127.0.0.1:7447"), "{s}");
        assert!(c.get_json("mode").unwrap().contains("client"));
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
    }

    #[test]
    fn a_bad_config_file_is_named() {
        let dir = std::env::temp_dir().join(format!("mocap-node-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("bad.json5");
        std::fs::write(&f, "{ mode: 'sideways' }").unwrap();
        let cli = Cli::parse_from(["x", "-c", f.to_str().unwrap()]);
        let e = cli.z.to_config().unwrap_err().to_string();
        assert!(e.contains("bad.json5"), "{e}");
        let bad = Cli::parse_from(["x", "--connect", "nonsense"]);
        assert!(bad.z.to_config().is_err());
    }
}
