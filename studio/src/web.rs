//! The HTTP side: the embedded page, `/ws`, `/healthz`, `/stats`, and who may use them.
//!
//! * **Token.** With a token (always on a non-loopback address), every route but `/healthz` needs it:
//!   `?token=…` in the URL once — the page then answers with a redirect to the same URL without it
//!   and sets an HttpOnly, SameSite=Strict cookie (`__Host-` and `Secure` under HTTPS), so the
//!   token leaves the address bar, the history and the WebSocket URL — or that cookie. Non-browser
//!   clients may keep sending `?token=` on `/ws` and `/stats`. A missing or wrong token is 401; an
//!   address that sent [`crate::Limits::wrong_token_burst`] wrong tokens gets 429 until its
//!   allowance refills (one more per `wrong_token_every`), whatever it sends, and is logged.
//! * **Host.** Without a token (loopback only), the Host header must be a loopback name, so a page
//!   elsewhere cannot reach the studio through a DNS name re-pointed at 127.0.0.1 (rebinding).
//!   `/healthz` has the Host check in both modes (with a token: a loopback name, an IP address, or
//!   this machine's host name, with or without `.local`). Otherwise 403.
//! * **Origin.** A WebSocket upgrade whose Origin is not this studio's own (`http(s)://<Host>`) is
//!   403: another site open in the same browser cannot drive the controls. Clients that send no
//!   Origin (not browsers) are let through the Origin check; they still need the token when one is set.
//! * **Headers.** Every response, refusals and 404s included, carries a Content Security Policy
//!   without `unsafe-inline` or `unsafe-eval` (scripts only from the studio itself, plus the hash of
//!   the page's one inline import map), `X-Frame-Options: DENY` and `frame-ancestors 'none'`,
//!   `Referrer-Policy: no-referrer` and `X-Content-Type-Options: nosniff`.

use std::net::{IpAddr, SocketAddr};
use std::sync::{Arc, OnceLock};

use axum::extract::ws::WebSocketUpgrade;
use axum::extract::{ConnectInfo, Request, State};
use axum::http::{header, HeaderMap, HeaderName, HeaderValue, StatusCode, Uri};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use base64::Engine;
use serde_json::json;

use crate::hub::Hub;

/// The largest WebSocket message the transport accepts at all; the commands' own limit
/// ([`crate::command::MAX_MESSAGE`]) is smaller, so a message between the two gets a clear error.
pub const MAX_WS_MESSAGE: usize = 64 * 1024;

pub fn router(hub: Arc<Hub>) -> Router {
    Router::new()
        .route("/ws", get(ws))
        .route("/healthz", get(healthz))
        .route("/stats", get(stats))
        .fallback(get(asset))
        .layer(axum::middleware::from_fn(security_headers))
        .with_state(hub)
}

/// The Content Security Policy of every response. The only inline script is the page's import
/// map (three.js's addons import the bare name `three`), allowed by its hash.
pub fn content_security_policy() -> &'static str {
    static CSP: OnceLock<String> = OnceLock::new();
    CSP.get_or_init(|| {
        let hashes: String = inline_scripts(crate::assets::INDEX_HTML)
            .iter()
            .map(|s| {
                let d = ring::digest::digest(&ring::digest::SHA256, s.as_bytes());
                format!(" 'sha256-{}'", base64::engine::general_purpose::STANDARD.encode(d.as_ref()))
            })
            .collect();
        format!(
            "default-src 'none'; script-src 'self'{hashes}; style-src 'self'; img-src 'self' data:; connect-src 'self'; \
             base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
        )
    })
}

/// The bodies of the inline `<script>` elements of a page (those without `src`).
fn inline_scripts(html: &str) -> Vec<&str> {
    let mut out = Vec::new();
    let mut rest = html;
    while let Some(i) = rest.find("<script") {
        let after = &rest[i..];
        let Some(open_end) = after.find('>') else { break };
        let tag = &after[..open_end];
        let body_start = open_end + 1;
        let Some(close) = after[body_start..].find("</script>") else { break };
        if !tag.contains(" src=") {
            out.push(&after[body_start..body_start + close]);
        }
        rest = &after[body_start + close..];
    }
    out
}

async fn security_headers(req: Request, next: Next) -> Response {
    let mut resp = next.run(req).await;
    let h = resp.headers_mut();
    if let Ok(v) = HeaderValue::from_str(content_security_policy()) {
        h.insert(header::CONTENT_SECURITY_POLICY, v);
    }
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(header::REFERRER_POLICY, HeaderValue::from_static("no-referrer"));
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    h.insert(HeaderName::from_static("cross-origin-opener-policy"), HeaderValue::from_static("same-origin"));
    h.insert(HeaderName::from_static("cross-origin-resource-policy"), HeaderValue::from_static("same-origin"));
    if !h.contains_key(header::CACHE_CONTROL) {
        h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    }
    resp
}

/// Why a token cannot be used: too short or long, characters outside `[A-Za-z0-9_-]`, or too easy
/// to guess (fewer than 8 distinct characters, or under 64 bits by [`entropy_bits`]).
pub fn check_token_text(t: &str) -> Result<(), String> {
    if t.len() < 16 || t.len() > 128 || !t.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_') {
        return Err("a token is 16–128 letters, digits, '-' or '_'".into());
    }
    let distinct = t.bytes().collect::<std::collections::BTreeSet<u8>>().len();
    let bits = entropy_bits(t);
    if distinct < 8 || bits < 64.0 {
        return Err(format!(
            "this token is too easy to guess ({distinct} distinct characters, about {bits:.0} bits; at least 8 and 64 needed): \
             use a random one, e.g. `openssl rand -hex 16`"
        ));
    }
    Ok(())
}

/// An upper estimate of a token's entropy in bits: the characters that do not continue a run
/// (`abcd`, `4321`, `aaaa` count as one) times log2 of the alphabet its character classes imply
/// (hex digits 16; else lower case 26, upper case 26, digits 10, `-_` 2, summed).
fn entropy_bits(t: &str) -> f64 {
    let b = t.as_bytes();
    let mut counted = 0usize;
    for i in 0..b.len() {
        let step = |j: usize| b[j] as i16 - b[j - 1] as i16;
        let in_run = i >= 1 && (-1..=1).contains(&step(i)) && (i < 2 || step(i) == step(i - 1));
        counted += usize::from(!in_run);
    }
    let has = |f: fn(&u8) -> bool| b.iter().any(f);
    let alphabet = if b.iter().all(u8::is_ascii_hexdigit) && !(has(u8::is_ascii_lowercase) && has(u8::is_ascii_uppercase)) {
        16
    } else {
        26 * usize::from(has(u8::is_ascii_lowercase))
            + 26 * usize::from(has(u8::is_ascii_uppercase))
            + 10 * usize::from(has(u8::is_ascii_digit))
            + 2 * usize::from(has(|c| *c == b'-' || *c == b'_'))
    };
    counted as f64 * (alphabet.max(1) as f64).log2()
}

/// A fresh random token (128 bits from the OS, hex).
pub fn generate_token() -> std::io::Result<String> {
    use std::io::Read;
    let mut b = [0u8; 16];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut b)?;
    Ok(b.iter().map(|x| format!("{x:02x}")).collect())
}

/// The URL a person opens.
pub fn url_for(addr: SocketAddr, token: Option<&str>, https: bool) -> String {
    let host = if addr.ip().is_unspecified() {
        mocap_node::host_name()
    } else if addr.is_ipv6() {
        format!("[{}]", addr.ip())
    } else {
        addr.ip().to_string()
    };
    let scheme = if https { "https" } else { "http" };
    match token {
        Some(t) => format!("{scheme}://{host}:{}/?token={t}", addr.port()),
        None => format!("{scheme}://{host}:{}/", addr.port()),
    }
}

/// The cookie's name. Cookies ignore ports, so two studios on one host must not share one; under
/// HTTPS the `__Host-` prefix makes the browser refuse it from plain HTTP or for another domain.
fn cookie_name(hub: &Hub) -> String {
    match hub.config.tls {
        Some(_) => format!("__Host-mocap_studio_{}", hub.addr.port()),
        None => format!("mocap_studio_{}", hub.addr.port()),
    }
}

fn query_param<'a>(uri: &'a Uri, name: &str) -> Option<&'a str> {
    uri.query()?.split('&').find_map(|kv| kv.strip_prefix(name)?.strip_prefix('='))
}

/// The same path and query without `token=…` (where a page is sent after the token was taken).
fn without_token(uri: &Uri) -> String {
    let rest: Vec<&str> = uri.query().unwrap_or("").split('&').filter(|kv| !kv.is_empty() && !kv.starts_with("token=")).collect();
    if rest.is_empty() {
        uri.path().to_string()
    } else {
        format!("{}?{}", uri.path(), rest.join("&"))
    }
}

fn cookie<'a>(headers: &'a HeaderMap, name: &str) -> Option<&'a str> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .find_map(|c| c.trim().strip_prefix(name)?.strip_prefix('='))
}

/// Compares in time independent of where the strings differ.
fn constant_time_eq(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// How a request passed the access check.
enum Access {
    /// Allowed; `true` when the token came in the URL (a page then sets the cookie and redirects).
    Ok(bool),
    Refused(Response),
}

fn refuse(code: StatusCode, text: String) -> Response {
    (code, [(header::CONTENT_TYPE, "text/plain; charset=utf-8")], text + "\n").into_response()
}

fn host_header(headers: &HeaderMap) -> &str {
    headers.get(header::HOST).and_then(|h| h.to_str().ok()).unwrap_or("")
}

/// The name part of a Host header (`[::1]:8080` → `::1`).
fn host_name(host: &str) -> &str {
    if let Some(rest) = host.strip_prefix('[') {
        rest.split(']').next().unwrap_or("")
    } else {
        host.rsplit_once(':').map(|(h, _)| h).unwrap_or(host)
    }
}

fn is_loopback_host(host: &str) -> bool {
    let name = host_name(host);
    name.eq_ignore_ascii_case("localhost") || name.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// The Host check of `/healthz` on a studio with a token: a name that cannot be someone else's
/// DNS name re-pointed here.
fn is_own_host(host: &str) -> bool {
    let name = host_name(host);
    if is_loopback_host(host) || name.parse::<IpAddr>().is_ok() {
        return true;
    }
    let me = mocap_node::host_name();
    let bare = name.strip_suffix(".local").unwrap_or(name);
    !me.is_empty() && bare.eq_ignore_ascii_case(&me)
}

fn access(hub: &Hub, peer: IpAddr, headers: &HeaderMap, uri: &Uri) -> Access {
    match hub.token() {
        Some(token) => {
            let in_url = query_param(uri, "token");
            let in_cookie = cookie(headers, &cookie_name(hub));
            if in_url.is_none() && in_cookie.is_none() {
                return Access::Refused(refuse(
                    StatusCode::UNAUTHORIZED,
                    "mocap-studio: this studio needs its access token: open the URL it printed at start (…/?token=…)".into(),
                ));
            }
            if let Err(wait) = hub.guard.token_allowed(peer) {
                let mut r = refuse(
                    StatusCode::TOO_MANY_REQUESTS,
                    format!("mocap-studio: too many wrong access tokens from this address; try again in {} s", wait.as_secs() + 1),
                );
                if let Ok(v) = HeaderValue::from_str(&(wait.as_secs() + 1).to_string()) {
                    r.headers_mut().insert(header::RETRY_AFTER, v);
                }
                return Access::Refused(r);
            }
            match (in_url, in_cookie) {
                (Some(t), _) if constant_time_eq(t, token) => Access::Ok(true),
                (None, Some(t)) if constant_time_eq(t, token) => Access::Ok(false),
                _ => {
                    hub.guard.wrong_token(peer);
                    Access::Refused(refuse(StatusCode::UNAUTHORIZED, "mocap-studio: wrong access token".into()))
                }
            }
        }
        None => {
            let host = host_header(headers);
            if is_loopback_host(host) {
                Access::Ok(false)
            } else {
                Access::Refused(refuse(
                    StatusCode::FORBIDDEN,
                    format!("mocap-studio: Host {host:?} is not a loopback name; this studio listens without a token on loopback only"),
                ))
            }
        }
    }
}

/// The Origin check of a WebSocket upgrade: absent, or `<scheme>://<the Host header>`.
fn origin_ok(headers: &HeaderMap, https: bool) -> Result<(), String> {
    let Some(origin) = headers.get(header::ORIGIN) else { return Ok(()) };
    let origin = origin.to_str().map_err(|_| "Origin is not text".to_string())?;
    let host = host_header(headers);
    let scheme = if https { "https://" } else { "http://" };
    match origin.strip_prefix(scheme) {
        Some(h) if !host.is_empty() && h.eq_ignore_ascii_case(host) => Ok(()),
        _ => Err(format!("Origin {origin:?} is not this studio ({scheme}{host})")),
    }
}

async fn healthz(State(hub): State<Arc<Hub>>, headers: HeaderMap) -> Response {
    let host = host_header(&headers);
    let ok = if hub.token().is_some() { is_own_host(host) } else { is_loopback_host(host) };
    if !ok {
        return refuse(StatusCode::FORBIDDEN, format!("mocap-studio: Host {host:?} is not this studio's name"));
    }
    (StatusCode::OK, [(header::CONTENT_TYPE, "text/plain; charset=utf-8")], "ok\n").into_response()
}

async fn asset(State(hub): State<Arc<Hub>>, ConnectInfo(peer): ConnectInfo<SocketAddr>, headers: HeaderMap, uri: Uri) -> Response {
    let from_url = match access(&hub, peer.ip(), &headers, &uri) {
        Access::Ok(u) => u,
        Access::Refused(r) => return r,
    };
    if from_url {
        // Take the token out of the address bar (and so out of the history and the page's reach):
        // the cookie carries it from now on.
        let mut resp = (StatusCode::SEE_OTHER, [(header::LOCATION, without_token(&uri))]).into_response();
        if let Some(t) = hub.token() {
            let secure = if hub.config.tls.is_some() { "; Secure" } else { "" };
            let c = format!("{}={t}; Path=/; HttpOnly; SameSite=Strict{secure}", cookie_name(&hub));
            if let Ok(v) = HeaderValue::from_str(&c) {
                resp.headers_mut().insert(header::SET_COOKIE, v);
            }
        }
        return resp;
    }
    let Some((ctype, body)) = crate::assets::find(uri.path()) else {
        return refuse(StatusCode::NOT_FOUND, format!("mocap-studio: no such page {}", uri.path()));
    };
    let mut resp = (StatusCode::OK, [(header::CONTENT_TYPE, ctype)], body).into_response();
    resp.headers_mut().insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    resp
}

async fn stats(State(hub): State<Arc<Hub>>, ConnectInfo(peer): ConnectInfo<SocketAddr>, headers: HeaderMap, uri: Uri) -> Response {
    if let Access::Refused(r) = access(&hub, peer.ip(), &headers, &uri) {
        return r;
    }
    let s = hub.stats.lock().unwrap_or_else(|p| p.into_inner());
    let mut lat: Vec<u32> = s.pose_latency_us.iter().copied().collect();
    lat.sort_unstable();
    let pct = |p: f64| lat.get(((lat.len() as f64 - 1.0) * p).round() as usize).copied();
    let refused = hub.guard.refused.lock().unwrap_or_else(|p| p.into_inner()).clone();
    let body = json!({
        "clients": s.clients, "pose_sent": s.pose_sent, "pose_skipped": s.pose_skipped, "panels_sent": s.panels_sent,
        "replies_dropped": s.replies_dropped, "clients_closed_slow": s.clients_closed_slow, "bad_messages": s.bad_messages,
        "unknown_rig": s.unknown_rig, "malformed": s.malformed,
        "connections_open": hub.guard.connections.open(), "websockets_open": hub.guard.websockets.open(), "refused": refused,
        "pose_latency_us": {"n": lat.len(), "p50": pct(0.5), "p99": pct(0.99), "max": lat.last()},
        "rigs": hub.rigs(), "three": crate::assets::THREE_VERSION.trim(),
    });
    ([(header::CONTENT_TYPE, "application/json")], body.to_string()).into_response()
}

async fn ws(
    State(hub): State<Arc<Hub>>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: HeaderMap,
    uri: Uri,
    upgrade: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> Response {
    let ip = peer.ip();
    if let Access::Refused(r) = access(&hub, ip, &headers, &uri) {
        return r;
    }
    if let Err(e) = origin_ok(&headers, hub.config.tls.is_some()) {
        tracing::warn!("WebSocket refused: {e}");
        return refuse(StatusCode::FORBIDDEN, format!("mocap-studio: {e}"));
    }
    let upgrade = match upgrade {
        Ok(u) => u,
        Err(e) => return e.into_response(),
    };
    let permit = match hub.guard.websocket(ip) {
        Ok(p) => p,
        Err(e) => return refuse(StatusCode::SERVICE_UNAVAILABLE, format!("mocap-studio: {e}")),
    };
    let rig = query_param(&uri, "rig").map(str::to_string);
    upgrade
        .max_message_size(MAX_WS_MESSAGE)
        .max_frame_size(MAX_WS_MESSAGE)
        .on_upgrade(move |socket| crate::client::serve(hub, socket, rig, ip, permit))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_hosts() {
        for h in ["localhost:8080", "127.0.0.1:8080", "127.3.4.5", "[::1]:8080", "LOCALHOST"] {
            assert!(is_loopback_host(h), "{h}");
        }
        for h in ["evil.example:8080", "192.168.1.2:8080", "", "[::2]:80", "localhost.evil.example"] {
            assert!(!is_loopback_host(h), "{h}");
        }
        assert!(is_own_host("192.168.1.2:8080") && is_own_host("[fe80::1]:80"));
        assert!(is_own_host(&format!("{}.local:8080", mocap_node::host_name())));
        assert!(!is_own_host("evil.example:8080") && !is_own_host(""));
    }

    #[test]
    fn origins() {
        let mut h = HeaderMap::new();
        h.insert(header::HOST, HeaderValue::from_static("127.0.0.1:8080"));
        assert!(origin_ok(&h, false).is_ok());
        h.insert(header::ORIGIN, HeaderValue::from_static("http://127.0.0.1:8080"));
        assert!(origin_ok(&h, false).is_ok());
        assert!(origin_ok(&h, true).is_err(), "plain-HTTP origin on an HTTPS studio");
        h.insert(header::ORIGIN, HeaderValue::from_static("http://evil.example"));
        assert!(origin_ok(&h, false).unwrap_err().contains("evil.example"));
        h.insert(header::ORIGIN, HeaderValue::from_static("null"));
        assert!(origin_ok(&h, false).is_err());
        h.insert(header::ORIGIN, HeaderValue::from_static("http://127.0.0.1:8081"));
        assert!(origin_ok(&h, false).is_err());
    }

    #[test]
    fn tokens() {
        let t = generate_token().unwrap();
        assert_eq!(t.len(), 32);
        assert!(check_token_text(&t).is_ok());
        assert_ne!(t, generate_token().unwrap());
        assert!(check_token_text("short").is_err());
        assert!(check_token_text("with space and long enough").is_err());
        for weak in [
            "aaaaaaaaaaaaaaaaaaaa",
            "abcdefghijklmnopqrstuvwxyz",
            "0123456789012345678901234",
            "abababababababababababab",
            "passwordpassword",
            "mocapmocapmocap1",
            "abcdefghABCDEFGH0123",
        ] {
            assert!(check_token_text(weak).unwrap_err().contains("too easy to guess"), "{weak}");
        }
        for strong in ["Zq3-vT9_kLp2xWm8RbN4", "k2J9xQ7mWv3Lp8Zt5Rn1Yb6c"] {
            assert!(check_token_text(strong).is_ok(), "{strong}: {:.0} bits", entropy_bits(strong));
        }
        assert!(constant_time_eq("abc", "abc") && !constant_time_eq("abc", "abd") && !constant_time_eq("abc", "ab"));
    }

    #[test]
    fn the_token_leaves_the_url() {
        let u: Uri = "/?token=abc&rig=demo".parse().unwrap();
        assert_eq!(without_token(&u), "/?rig=demo");
        let u: Uri = "/app.js?token=abc".parse().unwrap();
        assert_eq!(without_token(&u), "/app.js");
    }

    #[test]
    fn the_policy_allows_the_import_map_by_hash_and_nothing_inline() {
        let csp = content_security_policy();
        assert!(!csp.contains("unsafe-inline") && !csp.contains("unsafe-eval"), "{csp}");
        assert!(csp.contains("script-src 'self' 'sha256-"), "{csp}");
        assert!(csp.contains("frame-ancestors 'none'"));
        let scripts = inline_scripts(crate::assets::INDEX_HTML);
        assert_eq!(scripts.len(), 1, "the page has one inline script, its import map");
        assert!(scripts[0].contains("\"imports\""));
        assert_eq!(inline_scripts("<script src=\"a.js\"></script><script>x()</script>"), vec!["x()"]);
    }
}
