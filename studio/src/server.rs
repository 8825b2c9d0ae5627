//! The accept loop: each TCP connection admitted against the connection caps, optionally wrapped in
//! TLS, then served as HTTP/1.1 with a header-read timeout (which also bounds how long a kept-alive
//! connection may sit idle), WebSocket upgrades allowed.
//!
//! `axum::serve` has neither a header timeout nor a connection cap: half-sent requests stayed open
//! forever, so anyone who reached the port could exhaust file descriptors. Here a connection over a
//! cap is closed at once, one that does not finish its TLS handshake or its request header in time is
//! closed, and the peer's address travels with each request (for the per-address limits).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use axum::extract::ConnectInfo;
use axum::Router;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::net::{TcpListener, TcpStream};
use tokio_rustls::rustls;
use tokio_rustls::TlsAcceptor;
use tokio_util::sync::CancellationToken;
use tower::ServiceExt;

use crate::hub::Hub;

/// The certificate and key files of `--tls-cert` / `--tls-key` (PEM).
#[derive(Debug, Clone, PartialEq)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
}

/// Why TLS cannot start; names the file and what was wrong with it.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error("--tls-cert {0}: {1}")]
    Cert(PathBuf, String),
    #[error("--tls-key {0}: {1}")]
    Key(PathBuf, String),
    #[error("--tls-cert/--tls-key: the key does not fit the certificate, or TLS refused them: {0}")]
    Config(String),
}

/// Loads the PEM files into a TLS server configuration (HTTP/1.1 only, TLS 1.2 and 1.3).
pub fn load_tls(files: &TlsFiles) -> Result<Arc<rustls::ServerConfig>, TlsError> {
    use rustls::pki_types::pem::PemObject;
    use rustls::pki_types::{CertificateDer, PrivateKeyDer};
    let read = |p: &Path| std::fs::read(p).map_err(|e| e.to_string());
    let cert_pem = read(&files.cert).map_err(|e| TlsError::Cert(files.cert.clone(), e))?;
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_slice_iter(&cert_pem)
        .collect::<Result<_, _>>()
        .map_err(|e| TlsError::Cert(files.cert.clone(), format!("not a PEM certificate chain: {e}")))?;
    if certs.is_empty() {
        return Err(TlsError::Cert(files.cert.clone(), "no certificate in it (expected -----BEGIN CERTIFICATE-----)".into()));
    }
    let key_pem = read(&files.key).map_err(|e| TlsError::Key(files.key.clone(), e))?;
    let key =
        PrivateKeyDer::from_pem_slice(&key_pem).map_err(|e| TlsError::Key(files.key.clone(), format!("no PEM private key in it: {e}")))?;
    // ring, not aws-lc-rs: zenoh's TLS already builds ring, and aws-lc-rs needs cmake and a C build.
    // Its provider lacks post-quantum key exchange, which a LAN control page can do without.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let mut config = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| TlsError::Config(e.to_string()))?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .map_err(|e| TlsError::Config(e.to_string()))?;
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(Arc::new(config))
}

/// Accepts and serves connections until `shutdown`; returns once every connection has ended (or
/// after a grace period).
pub async fn serve(listener: TcpListener, app: Router, hub: Arc<Hub>, tls: Option<Arc<rustls::ServerConfig>>, shutdown: CancellationToken) {
    let tls = tls.map(TlsAcceptor::from);
    let tracker = tokio_util::task::TaskTracker::new();
    let accept_errors = mocap_node::ratelimit::Every::new(Duration::from_secs(5));
    loop {
        let (tcp, peer) = tokio::select! {
            _ = shutdown.cancelled() => break,
            r = listener.accept() => match r {
                Ok(x) => x,
                Err(e) => {
                    // Out of file descriptors and the like: wait a little instead of spinning.
                    if let Some(n) = accept_errors.admit() {
                        tracing::warn!("accepting a connection failed: {e} (+{n} more)");
                    }
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
        };
        let Some(permit) = hub.guard.connection(peer.ip()) else {
            drop(tcp);
            continue;
        };
        let _ = tcp.set_nodelay(true);
        let (app, tls, hub, sd) = (app.clone(), tls.clone(), hub.clone(), shutdown.clone());
        tracker.spawn(async move {
            let _permit = permit;
            connection(tcp, peer, app, &hub, tls, sd).await;
        });
    }
    tracker.close();
    if tokio::time::timeout(Duration::from_secs(3), tracker.wait()).await.is_err() {
        tracing::debug!("{} connections still open at shutdown", tracker.len());
    }
}

async fn connection(tcp: TcpStream, peer: SocketAddr, app: Router, hub: &Hub, tls: Option<TlsAcceptor>, shutdown: CancellationToken) {
    let limits = &hub.guard.limits;
    match tls {
        None => http(tcp, peer, app, limits.header_read_timeout, shutdown).await,
        Some(acceptor) => match tokio::time::timeout(limits.tls_handshake_timeout, acceptor.accept(tcp)).await {
            Ok(Ok(stream)) => http(stream, peer, app, limits.header_read_timeout, shutdown).await,
            Ok(Err(e)) => tracing::debug!("TLS handshake with {peer} failed: {e}"),
            Err(_) => tracing::debug!("TLS handshake with {peer} did not finish within {:?}", limits.tls_handshake_timeout),
        },
    }
}

async fn http<S>(io: S, peer: SocketAddr, app: Router, header_timeout: Duration, shutdown: CancellationToken)
where
    S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    let service = hyper::service::service_fn(move |mut req: hyper::Request<Incoming>| {
        req.extensions_mut().insert(ConnectInfo(peer));
        app.clone().oneshot(req)
    });
    let conn = hyper::server::conn::http1::Builder::new()
        .timer(TokioTimer::new())
        .header_read_timeout(header_timeout)
        .max_buf_size(16 * 1024)
        .keep_alive(true)
        .serve_connection(TokioIo::new(io), service)
        .with_upgrades();
    tokio::pin!(conn);
    tokio::select! {
        r = conn.as_mut() => {
            if let Err(e) = r {
                tracing::debug!("HTTP connection from {peer}: {e}");
            }
        }
        _ = shutdown.cancelled() => {
            conn.as_mut().graceful_shutdown();
            let _ = tokio::time::timeout(Duration::from_secs(2), conn).await;
        }
    }
}
