//! `mocap-studio`: the live web control room. See studio/README.md.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use mocap_body::Body;
use mocap_node::ZenohArgs;
use mocap_studio::StudioConfig;

#[derive(Parser, Debug)]
#[command(
    name = "mocap-studio",
    version,
    about = "A live web control room: the body in 3D, every unit's health, calibration and recording from any browser.",
    mut_arg("listen", |a| a
        .value_name("ADDR:PORT|ENDPOINT")
        .help("HTTP address ADDR:PORT for the page (default 127.0.0.1:8080; a non-loopback address needs a token). \
               A Zenoh endpoint (proto/addr:port, e.g. tcp/0.0.0.0:7447) is the Zenoh --listen flag every node has (repeatable)."))
)]
struct Cli {
    /// The rig shown first (default: the first that publishes; others are selectable in the page).
    #[arg(long)]
    rig: Option<String>,
    /// A file holding the access token (16–128 of [A-Za-z0-9_-], random: e.g. `openssl rand -hex 16`;
    /// one line). The environment variable MOCAP_STUDIO_TOKEN may hold it instead. Default on a
    /// non-loopback --listen: a random one, printed in the URL. Given on loopback, it is required there
    /// too. (There is no --token flag: a secret on the command line shows in `ps`.)
    #[arg(long, value_name = "FILE")]
    token_file: Option<PathBuf>,
    /// Serve HTTPS with this certificate chain (PEM), e.g. one that deploy/zenoh/make-certs.sh makes.
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The private key (PEM) of --tls-cert.
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Body file (JSON, layout of crates/mocap-body/bodies/human12.json); default: the thesis's Table 1.
    #[arg(long)]
    body: Option<PathBuf>,
    /// Most pose frames per second sent to each browser.
    #[arg(long, default_value_t = 60.0)]
    pose_hz: f64,
    /// Most panel updates per second sent to each browser.
    #[arg(long, default_value_t = 10.0)]
    panel_hz: f64,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

/// Splits `--listen` values: `ADDR:PORT` is the page's address, `proto/…` a Zenoh endpoint.
fn split_listen(values: Vec<String>) -> anyhow::Result<(Option<SocketAddr>, Vec<String>)> {
    let mut http = None;
    let mut zenoh = Vec::new();
    for v in values {
        if v.contains('/') {
            zenoh.push(v);
        } else {
            let a: SocketAddr = v.parse().with_context(|| {
                format!("--listen {v:?}: not ADDR:PORT (e.g. 127.0.0.1:8080, 0.0.0.0:8080, [::1]:8080) nor a Zenoh endpoint (tcp/…)")
            })?;
            anyhow::ensure!(http.replace(a).is_none(), "--listen: give one HTTP address ADDR:PORT");
        }
    }
    Ok((http, zenoh))
}

/// The token of `--token-file` or `MOCAP_STUDIO_TOKEN` (the file wins), checked.
fn given_token(file: Option<&std::path::Path>, env: Option<String>) -> anyhow::Result<Option<String>> {
    let (t, from) = match (file, env) {
        (Some(f), _) => {
            let text = std::fs::read_to_string(f).with_context(|| format!("--token-file {}", f.display()))?;
            warn_if_readable_by_others(f);
            (text.trim_end_matches(['\n', '\r']).to_string(), format!("--token-file {}", f.display()))
        }
        (None, Some(e)) if !e.is_empty() => (e, "MOCAP_STUDIO_TOKEN".to_string()),
        _ => return Ok(None),
    };
    mocap_studio::web::check_token_text(&t).map_err(|e| anyhow::anyhow!("{from}: {e}"))?;
    Ok(Some(t))
}

fn warn_if_readable_by_others(f: &std::path::Path) {
    use std::os::unix::fs::PermissionsExt;
    if let Ok(m) = std::fs::metadata(f) {
        if m.permissions().mode() & 0o077 != 0 {
            tracing::warn!(
                "--token-file {}: readable by other users (mode {:o}); chmod 600 it",
                f.display(),
                m.permissions().mode() & 0o777
            );
        }
    }
}

fn config(cli: &mut Cli) -> anyhow::Result<StudioConfig> {
    let (http, zenoh_listen) = split_listen(std::mem::take(&mut cli.zenoh.listen))?;
    cli.zenoh.listen = zenoh_listen;
    let listen = http.unwrap_or_else(|| SocketAddr::from(([127, 0, 0, 1], 8080)));
    let token = match given_token(cli.token_file.as_deref(), std::env::var("MOCAP_STUDIO_TOKEN").ok())? {
        Some(t) => Some(t),
        None if !listen.ip().is_loopback() => Some(mocap_studio::web::generate_token().context("generating the access token")?),
        None => None,
    };
    let body = match &cli.body {
        Some(p) => Body::load(p)?,
        None => Body::table1(),
    };
    let mut c = StudioConfig::new(listen, token, cli.rig.clone(), body);
    c.pose_hz = cli.pose_hz;
    c.panel_hz = cli.panel_hz;
    if let (Some(cert), Some(key)) = (&cli.tls_cert, &cli.tls_key) {
        c.tls = Some(mocap_studio::TlsFiles { cert: cert.clone(), key: key.clone() });
    }
    c.validate()?;
    Ok(c)
}

#[tokio::main]
async fn main() -> std::process::ExitCode {
    let mut cli = Cli::parse();
    mocap_node::init_tracing();
    mocap_node::exit_code(run(&mut cli).await)
}

async fn run(cli: &mut Cli) -> anyhow::Result<()> {
    let config = config(cli)?;
    let shutdown = mocap_node::shutdown_token()?;
    let session = cli.zenoh.open_until(&shutdown).await?;
    let r = mocap_studio::run(config, session.clone(), shutdown).await;
    let _ = session.close().await;
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listen_values_are_split() {
        let (h, z) = split_listen(vec!["0.0.0.0:8080".into(), "tcp/127.0.0.1:7447".into()]).unwrap();
        assert_eq!(h, Some("0.0.0.0:8080".parse().unwrap()));
        assert_eq!(z, vec!["tcp/127.0.0.1:7447"]);
        let e = split_listen(vec!["localhost".into()]).unwrap_err().to_string();
        assert!(e.contains("ADDR:PORT"), "{e}");
        assert!(split_listen(vec!["1.2.3.4:1".into(), "1.2.3.4:2".into()]).is_err());
    }

    #[test]
    fn a_lan_address_gets_a_token_and_a_bad_token_is_refused() {
        let mut cli = Cli::parse_from(["mocap-studio", "--listen", "0.0.0.0:8080", "--listen", "tcp/127.0.0.1:0"]);
        let c = config(&mut cli).unwrap();
        assert!(c.token.as_ref().is_some_and(|t| t.len() == 32));
        assert_eq!(cli.zenoh.listen, vec!["tcp/127.0.0.1:0"]);
        let dir = std::env::temp_dir().join(format!("mocap-studio-token-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("token");
        std::fs::write(&f, "short\n").unwrap();
        let mut cli = Cli::parse_from(["mocap-studio", "--token-file", f.to_str().unwrap()]);
        let e = config(&mut cli).unwrap_err().to_string();
        assert!(e.contains("16–128") && e.contains("--token-file"), "{e}");
        std::fs::write(&f, "passwordpassword\n").unwrap();
        let e = format!("{:#}", given_token(Some(&f), None).unwrap_err());
        assert!(e.contains("too easy to guess"), "{e}");
        std::fs::write(&f, "Zq3-vT9_kLp2xWm8RbN4\n").unwrap();
        assert_eq!(given_token(Some(&f), Some("ignored".into())).unwrap().as_deref(), Some("Zq3-vT9_kLp2xWm8RbN4"));
        assert_eq!(given_token(None, Some("k2J9xQ7mWv3Lp8Zt5Rn1Yb6c".into())).unwrap().as_deref(), Some("k2J9xQ7mWv3Lp8Zt5Rn1Yb6c"));
        assert!(format!("{:#}", given_token(None, Some("aaaaaaaaaaaaaaaaaaaa".into())).unwrap_err()).contains("MOCAP_STUDIO_TOKEN"));
        assert!(given_token(Some(&dir.join("missing")), None).is_err());
        assert!(Cli::try_parse_from(["mocap-studio", "--token", "Zq3-vT9_kLp2xWm8RbN4"]).is_err(), "no secret on the command line");
        assert!(Cli::try_parse_from(["mocap-studio", "--tls-cert", "c.pem"]).is_err(), "a certificate needs its key");
        std::fs::remove_dir_all(&dir).ok();
        let mut cli = Cli::parse_from(["mocap-studio"]);
        let c = config(&mut cli).unwrap();
        assert!(c.token.is_none());
        assert_eq!(c.listen, "127.0.0.1:8080".parse().unwrap());
    }
}
