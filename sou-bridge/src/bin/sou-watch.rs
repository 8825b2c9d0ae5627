//! `sou-watch`: a live view of the samples arriving per SOU, and a client for the bridge's status
//! and control queryables. Works from any machine on the Zenoh network.

use std::collections::BTreeMap;
use std::io::Write;
use std::time::{Duration, Instant};

use clap::Parser;
use mocap_node::ZenohArgs;
use mocap_wire::{decode, keys, Orientation, SouSample};

/// Shows samples per SOU with rates, sequence gaps and latency; or queries a bridge.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Cli {
    /// Rig to watch (`*` = every rig).
    #[arg(long, default_value = "*")]
    rig: String,
    /// Print the bridge's status JSON and exit.
    #[arg(long, conflicts_with = "control")]
    status: bool,
    /// Send a control command to the bridge (e.g. "reset N1", "reset all") and exit.
    #[arg(long, value_name = "COMMAND")]
    control: Option<String>,
    /// Query any key (e.g. a processor's <prefix>/processor/<name>/control), print the replies, exit.
    #[arg(long, value_name = "KEY", conflicts_with_all = ["status", "control"])]
    query: Option<String>,
    /// The payload of --query (e.g. "status").
    #[arg(long, requires = "query")]
    payload: Option<String>,
    /// Stop after this many seconds and print a JSON summary.
    #[arg(long)]
    duration: Option<f64>,
    /// Refresh period of the table, seconds.
    #[arg(long, default_value_t = 1.0)]
    every: f64,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[derive(Default)]
struct Seen {
    count: u64,
    window: u64,
    gaps: u64,
    missing: u64,
    last: Option<SouSample>,
    latency_ms: f64,
}

fn unix_us() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_micros() as u64).unwrap_or(0)
}

/// Queries `key` and prints every reply. `once`: the key is answered with one reply per node (a
/// command, a status), so on an exact key two replies are two nodes.
async fn query(session: &zenoh::Session, key: &str, payload: Option<&str>, once: bool) -> anyhow::Result<()> {
    // Every reply from every queryable on the key: Zenoh's default consolidation keeps one reply per
    // key, which would hide a second node answering the same exact key.
    let replies = mocap_node::one_node::get_all(session, key, payload, Duration::from_secs(3)).await?;
    if replies.is_empty() {
        anyhow::bail!("no bridge answered on {key} within 3 s (is it running, and on this rig?)");
    }
    // One name, one node: on an exact key (a command, one bridge's status), two replies are two
    // nodes, and neither is the answer. A wildcard key may be answered by many.
    let path = key.split('?').next().unwrap_or(key);
    let exact = zenoh::key_expr::KeyExpr::try_from(path).map(|k| !k.is_wild()).unwrap_or(false);
    if exact && once {
        mocap_node::one_node::one_reply(path, &replies)?;
    } else if exact {
        mocap_node::one_node::one_responder(path, &replies)?;
    }
    let mut failed = false;
    for reply in replies {
        let (text, ok) = match reply.result() {
            Ok(s) => (s.payload().try_to_string().map(|s| s.to_string()).unwrap_or_default(), true),
            Err(e) => (e.payload().try_to_string().map(|s| s.to_string()).unwrap_or_default(), false),
        };
        failed |= !ok;
        match serde_json::from_str::<serde_json::Value>(&text) {
            Ok(v) => println!("{}", serde_json::to_string_pretty(&v)?),
            Err(_) => println!("{text}"),
        }
    }
    if failed {
        anyhow::bail!("the bridge refused the command");
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    mocap_node::exit_code(real_main())
}

#[tokio::main]
async fn real_main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    mocap_node::init_tracing();
    let shutdown = mocap_node::shutdown_token()?;
    let session = cli.zenoh.open_until(&shutdown).await?;
    if let Some(key) = &cli.query {
        // A control or status key is answered once per node; other keys (history pages) may get many replies.
        let path = key.split('?').next().unwrap_or(key);
        let once = path.ends_with("/control") || path.ends_with("/status");
        return query(&session, key, cli.payload.as_deref(), once).await;
    }
    if cli.status {
        return query(&session, &keys::bridge_status(&cli.rig), None, true).await;
    }
    if let Some(cmd) = &cli.control {
        // A command goes to one bridge's exact control key (a wildcard query carries none).
        keys::check_chunk("--rig", &cli.rig).map_err(|e| anyhow::anyhow!("--control needs one rig: {e}"))?;
        return query(&session, &keys::bridge_control(&cli.rig), Some(cmd), true).await;
    }
    let sub = session.declare_subscriber(keys::sou_all(&cli.rig)).await.map_err(|e| anyhow::anyhow!("subscribe: {e}"))?;
    let mut seen: BTreeMap<(String, String), Seen> = BTreeMap::new();
    let mut undecodable = 0u64;
    let start = Instant::now();
    let every = Duration::from_secs_f64(cli.every.max(0.1));
    let mut tick = tokio::time::interval(every);
    let deadline = cli.duration.map(|d| start + Duration::from_secs_f64(d.max(0.0)));
    let tty = std::io::IsTerminal::is_terminal(&std::io::stdout());
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => break,
            _ = tick.tick() => {
                if deadline.is_some_and(|d| Instant::now() >= d) {
                    break;
                }
                if deadline.is_none() || tty {
                    print_table(&mut seen, undecodable, every, tty);
                }
            }
            s = sub.recv_async() => {
                let Ok(s) = s else { break };
                let rig = s.key_expr().as_str().split('/').nth(1).unwrap_or("?").to_string();
                match decode::<SouSample>(&s.payload().to_bytes()) {
                    Ok(sample) => {
                        let e = seen.entry((rig, sample.sou.clone())).or_default();
                        if let Some(prev) = &e.last {
                            if prev.epoch == sample.epoch && sample.seq > prev.seq + 1 {
                                e.gaps += 1;
                                e.missing += sample.seq - prev.seq - 1;
                            }
                        }
                        e.count += 1;
                        e.window += 1;
                        e.latency_ms = unix_us().saturating_sub(sample.t_us) as f64 / 1000.0;
                        e.last = Some(sample);
                    }
                    Err(err) => {
                        undecodable += 1;
                        tracing::warn!("{}: undecodable payload: {err}", s.key_expr());
                    }
                }
            }
        }
    }
    let summary: Vec<_> = seen
        .iter()
        .map(|((rig, sou), s)| {
            serde_json::json!({
                "rig": rig, "sou": sou, "received": s.count, "gaps": s.gaps, "missing": s.missing,
                "last_seq": s.last.as_ref().map(|l| l.seq),
            })
        })
        .collect();
    println!("{}", serde_json::json!({ "sous": summary, "undecodable": undecodable }));
    Ok(())
}

fn print_table(seen: &mut BTreeMap<(String, String), Seen>, undecodable: u64, every: Duration, tty: bool) {
    let mut out = String::new();
    if tty {
        out.push_str("\x1b[2J\x1b[H");
    }
    out.push_str(&format!(
        "{:<10} {:<5} {:>8} {:>9} {:>6} {:>8} {:>8}  {}\n",
        "rig", "SOU", "lines/s", "received", "gaps", "seq", "age ms", "node 0 | node 1"
    ));
    for ((rig, sou), s) in seen.iter_mut() {
        let rate = s.window as f64 / every.as_secs_f64();
        s.window = 0;
        let nodes = s.last.as_ref().map(|l| l.nodes.iter().map(fmt_node).collect::<Vec<_>>().join(" | ")).unwrap_or_default();
        out.push_str(&format!(
            "{:<10} {:<5} {:>8.1} {:>9} {:>6} {:>8} {:>8.1}  {}\n",
            rig,
            sou,
            rate,
            s.count,
            s.gaps,
            s.last.as_ref().map(|l| l.seq).unwrap_or(0),
            s.latency_ms,
            nodes
        ));
    }
    if seen.is_empty() {
        out.push_str("(no samples yet)\n");
    }
    if undecodable > 0 {
        out.push_str(&format!("undecodable payloads: {undecodable}\n"));
    }
    let mut stdout = std::io::stdout().lock();
    let _ = stdout.write_all(out.as_bytes());
    let _ = stdout.flush();
}

fn fmt_node(n: &Option<Orientation>) -> String {
    match n {
        Some(Orientation::SouEuler { yaw, pitch, roll }) => format!("y{yaw:7.2} p{pitch:6.2} r{roll:7.2}"),
        Some(Orientation::Quat { w, x, y, z }) => format!("q[{w:.3} {x:.3} {y:.3} {z:.3}]"),
        None => "missing".into(),
    }
}
