//! `mocap-record`: records sessions of SOU samples, started and stopped from any machine.

use std::path::PathBuf;
use std::time::Duration;

use clap::{Parser, Subcommand};
use mocap_node::ZenohArgs;
use mocap_record::RecorderConfig;

#[derive(Parser, Debug)]
#[command(version, about = "Lossless recording of SOU streams: run a recorder, control it, verify or repair a session.")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run a recorder: subscribe and record sessions into DIR/<session>/.
    Run {
        /// Directory that holds the sessions.
        #[arg(long)]
        out: PathBuf,
        /// Rig(s) to record (mocap/<rig>/sou/*). Default: this host's name, unless --key is given.
        #[arg(long)]
        rig: Vec<String>,
        /// Key expression(s) to record instead, e.g. 'mocap/*/sou/*'.
        #[arg(long)]
        key: Vec<String>,
        /// Start this session at once (otherwise wait for `ctl start`).
        #[arg(long)]
        name: Option<String>,
        /// This recorder's name on the network. Default: this host's name.
        #[arg(long)]
        recorder: Option<String>,
        /// Body model stored in session.json (default: the thesis's 12-node body).
        #[arg(long)]
        body: Option<PathBuf>,
        /// Seconds a stop waits for missing samples before declaring them lost.
        #[arg(long, default_value_t = 15.0)]
        stop_timeout: f64,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
    /// Send a command to a running recorder from any machine.
    Ctl {
        /// start <session> | stop | mark <text…> | status
        #[arg(required = true, num_args = 1..)]
        command: Vec<String>,
        /// The rig the recorder serves. Default: this host's name.
        #[arg(long)]
        rig: Option<String>,
        /// The recorder's name ('*' = every recorder of the rig). Default: '*'.
        #[arg(long, default_value = "*")]
        recorder: String,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
    /// Check a session: checksums, sequence gaps, counts, CSV against the binary log.
    Verify { session: PathBuf },
    /// Settle a session that did not close cleanly (truncate a torn tail, rewrite the totals).
    Repair { session: PathBuf },
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    mocap_node::init_tracing();
    match cli.cmd {
        Cmd::Verify { session } => match mocap_record::verify::verify(&session) {
            Ok(r) => {
                print!("{}", r.print());
                if r.ok() {
                    std::process::ExitCode::SUCCESS
                } else {
                    std::process::ExitCode::FAILURE
                }
            }
            Err(e) => mocap_node::exit_code(Err(e)),
        },
        Cmd::Repair { session } => mocap_node::exit_code(mocap_record::verify::repair(&session).map(|did| {
            for d in did {
                println!("  {d}");
            }
        })),
        cmd => mocap_node::exit_code(async_main(cmd)),
    }
}

#[tokio::main]
async fn async_main(cmd: Cmd) -> anyhow::Result<()> {
    let host = mocap_wire::keys::sanitize_chunk(&mocap_node::host_name());
    match cmd {
        Cmd::Run { out, rig, key, name, recorder, body, stop_timeout, zenoh } => {
            let rigs = if rig.is_empty() && key.is_empty() { vec![host.clone()] } else { rig };
            let body = match body {
                Some(p) => mocap_body::Body::load(&p)?,
                None => mocap_body::Body::table1(),
            };
            let config = RecorderConfig {
                out,
                name: recorder.unwrap_or(host),
                rigs,
                keys: key,
                start: name,
                body: body.to_json(),
                stop_timeout: Duration::try_from_secs_f64(stop_timeout)
                    .map_err(|_| anyhow::anyhow!("--stop-timeout {stop_timeout}: not a number of seconds"))?,
                gap_grace: Duration::from_secs(1),
            };
            let shutdown = mocap_node::shutdown_token()?;
            let session = zenoh.open_until(&shutdown).await?;
            let stopped = mocap_record::run(config, session.clone(), shutdown).await;
            let _ = session.close().await;
            for s in stopped? {
                let (received, recovered, lost) = s.meta.totals();
                println!("session {} ({}): {}", s.meta.name, s.dir.display(), s.meta.status);
                println!("received {received} recovered {recovered} lost {lost}");
                print!("{}", s.summary);
            }
            Ok(())
        }
        Cmd::Ctl { command, rig, recorder, zenoh } => {
            let rig = rig.unwrap_or(host);
            let session = zenoh.open().await?;
            let replies = mocap_record::control(&session, &rig, &recorder, &command.join(" "), Duration::from_secs(5)).await?;
            let _ = session.close().await;
            anyhow::ensure!(!replies.is_empty(), "no recorder {recorder:?} of rig {rig:?} answered");
            let mut all_ok = true;
            for (ok, v) in replies {
                all_ok &= ok;
                println!("{}", serde_json::to_string_pretty(&v)?);
            }
            anyhow::ensure!(all_ok, "the recorder refused the command");
            Ok(())
        }
        Cmd::Verify { .. } | Cmd::Repair { .. } => unreachable!("handled without a runtime"),
    }
}
