//! `mocap-studio`: one HTTP server that serves one page and one WebSocket per browser, showing a
//! rig's body in 3D, every unit's health, and the calibration and recording controls.
//!
//! The studio speaks only the documented keys and payloads (docs/wire.md): it subscribes to
//! `mocap/*/sou/*`, `mocap/*/pose` and the liveliness tokens `mocap/*/alive/*`, polls the status
//! queryables, and sends the page's commands to the control queryables, showing their replies.
//!
//! * [`hub`] — what the studio knows of every rig, fed by Zenoh callbacks that never block;
//! * [`status`] — status and command replies parsed into typed, bounded views (nothing from the
//!   network reaches a browser as it came);
//! * [`server`] — the accept loop: connection caps, TLS, header-read timeouts;
//! * [`web`] — the HTTP side: routes, the embedded page, the access token, Host and Origin checks,
//!   the security headers of every response;
//! * [`limit`] — connection, WebSocket, wrong-token and command limits;
//! * [`client`] — one browser: throttled frames, a bounded reply queue, its commands;
//! * [`command`] — the page's commands, checked, turned into Zenoh queries.
//!
//! The page protocol (JSON text messages) is documented in studio/README.md.

pub mod assets;
pub mod client;
pub mod command;
pub mod hub;
pub mod limit;
pub mod server;
pub mod status;
pub mod web;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use mocap_body::Body;
use tokio_util::sync::CancellationToken;

pub use hub::Hub;
pub use limit::Limits;
pub use server::TlsFiles;

/// How the studio runs; built by `main` from the command line, by tests directly.
#[derive(Debug, Clone)]
pub struct StudioConfig {
    /// HTTP address (default 127.0.0.1:8080).
    pub listen: SocketAddr,
    /// The access token browsers must present; `None` only on a loopback address.
    pub token: Option<String>,
    /// The rig shown first (others are selectable when they publish).
    pub rig: Option<String>,
    /// The body model drawn (bones from its segments), sent to the page as JSON.
    pub body: Body,
    /// Most pose frames per second sent to one browser.
    pub pose_hz: f64,
    /// Most panel updates per second sent to one browser.
    pub panel_hz: f64,
    /// How often the status queryables are polled.
    pub status_every: Duration,
    /// How long a command waits for its replies.
    pub command_timeout: Duration,
    /// Connection, WebSocket, token and command limits.
    pub limits: Limits,
    /// Serve HTTPS with this certificate and key (PEM) instead of plain HTTP.
    pub tls: Option<TlsFiles>,
    /// A rig whose units' tokens all went and whose bridge stopped answering is forgotten after this.
    pub rig_expire: Duration,
}

impl StudioConfig {
    pub fn new(listen: SocketAddr, token: Option<String>, rig: Option<String>, body: Body) -> StudioConfig {
        StudioConfig {
            listen,
            token,
            rig,
            body,
            pose_hz: 60.0,
            panel_hz: 10.0,
            status_every: Duration::from_secs(1),
            command_timeout: Duration::from_secs(5),
            limits: Limits::default(),
            tls: None,
            rig_expire: hub::RIG_EXPIRE,
        }
    }
}

/// Why the configuration cannot run.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error(
        "--listen {0}: a non-loopback address needs an access token (one is generated unless --token-file or MOCAP_STUDIO_TOKEN gives one)"
    )]
    NoToken(SocketAddr),
    #[error("access token: {0}")]
    BadToken(String),
    #[error("--rig {0:?}: {1}")]
    BadRig(String, String),
    #[error("--pose-hz / --panel-hz must be positive and at most 1000, got {0}")]
    BadRate(f64),
    #[error(transparent)]
    Tls(#[from] server::TlsError),
}

impl StudioConfig {
    /// Checks the combination once, before anything binds.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !self.listen.ip().is_loopback() && self.token.is_none() {
            return Err(ConfigError::NoToken(self.listen));
        }
        if let Some(t) = &self.token {
            web::check_token_text(t).map_err(ConfigError::BadToken)?;
        }
        if let Some(r) = &self.rig {
            mocap_wire::keys::check_chunk("rig", r).map_err(|e| ConfigError::BadRig(r.clone(), e))?;
        }
        for hz in [self.pose_hz, self.panel_hz] {
            if !(hz.is_finite() && hz > 0.0 && hz <= 1000.0) {
                return Err(ConfigError::BadRate(hz));
            }
        }
        Ok(())
    }
}

/// A running studio: where it listens and how to open it.
pub struct Running {
    pub addr: SocketAddr,
    pub hub: Arc<Hub>,
    pub task: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl Running {
    /// The URL to open (with the token when one is required).
    pub fn url(&self) -> String {
        web::url_for(self.addr, self.hub.token(), self.hub.config.tls.is_some())
    }
}

/// Binds, subscribes and serves until `shutdown`; returns once listening (tests read `addr`).
pub async fn start(config: StudioConfig, session: zenoh::Session, shutdown: CancellationToken) -> anyhow::Result<Running> {
    config.validate()?;
    let tls = config.tls.as_ref().map(server::load_tls).transpose().map_err(ConfigError::from)?;
    let listener =
        tokio::net::TcpListener::bind(config.listen).await.map_err(|e| anyhow::anyhow!("cannot listen on {}: {e}", config.listen))?;
    let addr = listener.local_addr()?;
    let hub = Hub::new(config, session, addr, shutdown.clone());
    hub::start_feeds(&hub).await?;
    let app = web::router(hub.clone());
    let (h, sd) = (hub.clone(), shutdown.clone());
    let task = tokio::spawn(async move {
        server::serve(listener, app, h, tls, sd).await;
        Ok(())
    });
    Ok(Running { addr, hub, task })
}

/// Runs until `shutdown`: [`start`], print the URL, wait.
pub async fn run(config: StudioConfig, session: zenoh::Session, shutdown: CancellationToken) -> anyhow::Result<()> {
    let running = start(config, session, shutdown.clone()).await?;
    println!("mocap-studio: open {}", running.url());
    if !running.addr.ip().is_loopback() && running.hub.config.tls.is_none() {
        tracing::warn!(
            "serving plain HTTP on {}: the access token and every command cross the network unencrypted; \
             give --tls-cert/--tls-key for HTTPS (studio/README.md, 'HTTPS on a LAN')",
            running.addr
        );
    }
    if running.addr.ip().is_unspecified() {
        println!(
            "mocap-studio: listening on every interface; from another machine use this host's address instead of {}",
            running.addr.ip()
        );
    }
    tracing::info!("mocap-studio listening on {}", running.addr);
    shutdown.cancelled().await;
    // Browsers holding a WebSocket open must not keep the node alive: the clients watch `shutdown`.
    match tokio::time::timeout(Duration::from_secs(5), running.task).await {
        Ok(Ok(r)) => r,
        Ok(Err(e)) => Err(anyhow::anyhow!("HTTP server task: {e}")),
        Err(_) => {
            tracing::warn!("HTTP server did not stop within 5 s");
            Ok(())
        }
    }
}
