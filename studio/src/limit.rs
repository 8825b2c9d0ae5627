//! What one client, one address and everyone together may take of the studio: connections,
//! WebSockets, wrong tokens and commands.
//!
//! Every limit refuses with a reply that says which limit and when to try again (or, for
//! connections over the cap, closes the new connection at once), so one hostile or broken client
//! cannot exhaust file descriptors, guess tokens at full speed, or pulse a unit's DTR line again and
//! again; a normal client is never affected by another address's excess. Addresses are counted per
//! IPv4 address and per IPv6 /64 (one host usually owns a whole /64).

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mocap_node::ratelimit::Every;

use crate::command::Command;

/// The limits; `Limits::default()` is what the binary uses.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Open TCP connections (HTTP and WebSocket), in total and from one address.
    pub max_connections: usize,
    pub max_connections_per_addr: usize,
    /// Open WebSockets, in total and from one address.
    pub max_websockets: usize,
    pub max_websockets_per_addr: usize,
    /// A request's header must arrive within this (also the wait for the next request on a kept-alive connection).
    pub header_read_timeout: Duration,
    /// A WebSocket that sends nothing for this long is closed (the page pings every 2 s).
    pub idle_timeout: Duration,
    /// A TLS handshake must finish within this.
    pub tls_handshake_timeout: Duration,
    /// Control commands of one connection: rate (per second) and burst.
    pub commands_per_s: f64,
    pub command_burst: f64,
    /// Control commands of all connections together.
    pub global_commands_per_s: f64,
    pub global_command_burst: f64,
    /// Messages of any kind from one WebSocket (pings, acks, selects …): rate and burst. The page
    /// acknowledges every message it handles (up to `pose_hz` + `panel_hz` a second, 70 by default).
    pub messages_per_s: f64,
    pub message_burst: f64,
    /// `reset all` and `tpose` of one rig: at most one per this.
    pub drastic_every: Duration,
    /// Wrong tokens from one address: burst, then one more per this.
    pub wrong_token_burst: f64,
    pub wrong_token_every: Duration,
}

impl Default for Limits {
    fn default() -> Limits {
        Limits {
            max_connections: 256,
            max_connections_per_addr: 32,
            max_websockets: 64,
            max_websockets_per_addr: 8,
            header_read_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(60),
            tls_handshake_timeout: Duration::from_secs(10),
            commands_per_s: 2.0,
            command_burst: 8.0,
            global_commands_per_s: 10.0,
            global_command_burst: 20.0,
            messages_per_s: 300.0,
            message_burst: 600.0,
            drastic_every: Duration::from_secs(1),
            wrong_token_burst: 5.0,
            wrong_token_every: Duration::from_secs(5),
        }
    }
}

/// A token bucket: `burst` tokens, refilled at `rate` a second.
#[derive(Debug, Clone)]
pub struct Bucket {
    tokens: f64,
    at: Instant,
    rate: f64,
    burst: f64,
}

impl Bucket {
    pub fn new(rate: f64, burst: f64) -> Bucket {
        Bucket { tokens: burst, at: Instant::now(), rate, burst }
    }

    fn refill(&mut self, now: Instant) {
        self.tokens = (self.tokens + now.saturating_duration_since(self.at).as_secs_f64() * self.rate).min(self.burst);
        self.at = now;
    }

    /// Takes one token, or says how long until one is there.
    pub fn take(&mut self, now: Instant) -> Result<(), Duration> {
        self.refill(now);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            Ok(())
        } else {
            Err(Duration::from_secs_f64((1.0 - self.tokens) / self.rate.max(1e-9)))
        }
    }

    /// Whether a token is there, without taking it.
    pub fn peek(&mut self, now: Instant) -> Result<(), Duration> {
        self.refill(now);
        if self.tokens >= 1.0 {
            Ok(())
        } else {
            Err(Duration::from_secs_f64((1.0 - self.tokens) / self.rate.max(1e-9)))
        }
    }

    fn full(&mut self, now: Instant) -> bool {
        self.refill(now);
        self.tokens >= self.burst
    }
}

/// The address limits are counted by: an IPv4 address, an IPv6 /64.
pub fn addr_key(ip: IpAddr) -> IpAddr {
    match ip {
        IpAddr::V4(_) => ip,
        IpAddr::V6(v6) => match v6.to_ipv4_mapped() {
            Some(v4) => IpAddr::V4(v4),
            None => {
                let s = v6.segments();
                IpAddr::V6(std::net::Ipv6Addr::new(s[0], s[1], s[2], s[3], 0, 0, 0, 0))
            }
        },
    }
}

#[derive(Debug, Default)]
struct Counts {
    total: usize,
    per_addr: HashMap<IpAddr, usize>,
}

/// Open connections or WebSockets, counted in total and per address.
#[derive(Debug)]
pub struct Counter {
    what: &'static str,
    max: usize,
    max_per_addr: usize,
    counts: Mutex<Counts>,
}

/// One admitted connection or WebSocket; counted until dropped.
#[derive(Debug)]
pub struct Permit {
    counter: Arc<Counter>,
    addr: IpAddr,
}

impl Drop for Permit {
    fn drop(&mut self) {
        let mut c = self.counter.counts.lock().unwrap_or_else(|p| p.into_inner());
        c.total = c.total.saturating_sub(1);
        if let Some(n) = c.per_addr.get_mut(&self.addr) {
            *n -= 1;
            if *n == 0 {
                c.per_addr.remove(&self.addr);
            }
        }
    }
}

impl Counter {
    fn new(what: &'static str, max: usize, max_per_addr: usize) -> Arc<Counter> {
        Arc::new(Counter { what, max, max_per_addr, counts: Mutex::new(Counts::default()) })
    }

    /// Admits one more from `ip`, or says which cap it hit.
    pub fn admit(self: &Arc<Counter>, ip: IpAddr) -> Result<Permit, String> {
        let addr = addr_key(ip);
        let mut c = self.counts.lock().unwrap_or_else(|p| p.into_inner());
        let mine = c.per_addr.get(&addr).copied().unwrap_or(0);
        if mine >= self.max_per_addr {
            return Err(format!("{} {} from {addr} already open (at most {})", mine, self.what, self.max_per_addr));
        }
        if c.total >= self.max {
            return Err(format!("{} {} already open (at most {} in all)", c.total, self.what, self.max));
        }
        c.total += 1;
        *c.per_addr.entry(addr).or_insert(0) += 1;
        Ok(Permit { counter: self.clone(), addr })
    }

    pub fn open(&self) -> usize {
        self.counts.lock().unwrap_or_else(|p| p.into_inner()).total
    }
}

/// Most addresses whose wrong tokens are remembered (the oldest full buckets go first).
const MAX_TOKEN_ADDRS: usize = 4096;

/// The studio's limits and what they have counted.
#[derive(Debug)]
pub struct Guard {
    pub limits: Limits,
    pub connections: Arc<Counter>,
    pub websockets: Arc<Counter>,
    wrong_tokens: Mutex<HashMap<IpAddr, Bucket>>,
    commands: Mutex<Bucket>,
    drastic: Mutex<HashMap<(String, &'static str), Instant>>,
    pub refused: Mutex<RefusedCounts>,
    warn_tokens: Every,
    warn_commands: Every,
    warn_connections: Every,
}

/// What the limits refused since the studio started (for `/stats` and the log's summaries).
#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct RefusedCounts {
    pub connections: u64,
    pub websockets: u64,
    pub wrong_tokens: u64,
    pub throttled_tokens: u64,
    pub commands: u64,
    pub messages: u64,
}

impl Guard {
    pub fn new(limits: Limits) -> Guard {
        Guard {
            connections: Counter::new("connections", limits.max_connections, limits.max_connections_per_addr),
            websockets: Counter::new("WebSockets", limits.max_websockets, limits.max_websockets_per_addr),
            wrong_tokens: Mutex::new(HashMap::new()),
            commands: Mutex::new(Bucket::new(limits.global_commands_per_s, limits.global_command_burst)),
            drastic: Mutex::new(HashMap::new()),
            refused: Mutex::new(RefusedCounts::default()),
            warn_tokens: Every::new(Duration::from_secs(5)),
            warn_commands: Every::new(Duration::from_secs(5)),
            warn_connections: Every::new(Duration::from_secs(5)),
            limits,
        }
    }

    fn count(&self, f: impl FnOnce(&mut RefusedCounts)) -> RefusedCounts {
        let mut r = self.refused.lock().unwrap_or_else(|p| p.into_inner());
        f(&mut r);
        r.clone()
    }

    /// A new TCP connection from `ip`, or `None` when it must be closed at once.
    pub fn connection(&self, ip: IpAddr) -> Option<Permit> {
        match self.connections.admit(ip) {
            Ok(p) => Some(p),
            Err(e) => {
                let n = self.count(|r| r.connections += 1).connections;
                if let Some(more) = self.warn_connections.admit() {
                    tracing::warn!("connection refused: {e} ({n} refused so far, +{more} since the last such warning)");
                }
                None
            }
        }
    }

    /// A new WebSocket from `ip`, or the refusal to answer with.
    pub fn websocket(&self, ip: IpAddr) -> Result<Permit, String> {
        self.websockets.admit(ip).inspect_err(|e| {
            let n = self.count(|r| r.websockets += 1).websockets;
            if let Some(more) = self.warn_connections.admit() {
                tracing::warn!("WebSocket refused: {e} ({n} refused so far, +{more} since the last such warning)");
            }
        })
    }

    /// Before a token is compared: `Err(wait)` while `ip` has used up its wrong tokens.
    pub fn token_allowed(&self, ip: IpAddr) -> Result<(), Duration> {
        let addr = addr_key(ip);
        let mut m = self.wrong_tokens.lock().unwrap_or_else(|p| p.into_inner());
        let Some(b) = m.get_mut(&addr) else { return Ok(()) };
        let r = b.peek(Instant::now());
        drop(m);
        if r.is_err() {
            self.count(|r| r.throttled_tokens += 1);
        }
        r
    }

    /// A wrong token from `ip`: counted against its allowance, logged (rate-limited).
    pub fn wrong_token(&self, ip: IpAddr) {
        let addr = addr_key(ip);
        let now = Instant::now();
        let mut m = self.wrong_tokens.lock().unwrap_or_else(|p| p.into_inner());
        if m.len() >= MAX_TOKEN_ADDRS && !m.contains_key(&addr) {
            m.retain(|_, b| !b.full(now));
            if m.len() >= MAX_TOKEN_ADDRS {
                // Every slot is an address still being throttled; the oldest goes.
                if let Some(k) = m.iter().min_by_key(|(_, b)| b.at).map(|(k, _)| *k) {
                    m.remove(&k);
                }
            }
        }
        let rate = 1.0 / self.limits.wrong_token_every.as_secs_f64().max(1e-3);
        let b = m.entry(addr).or_insert_with(|| Bucket::new(rate, self.limits.wrong_token_burst));
        let _ = b.take(now);
        drop(m);
        let n = self.count(|r| r.wrong_tokens += 1).wrong_tokens;
        if let Some(more) = self.warn_tokens.admit() {
            tracing::warn!("wrong access token from {addr} ({n} wrong so far, +{more} since the last such warning)");
        }
    }

    /// Whether `cmd` (a control command for `rig`) may run now, given this connection's bucket.
    pub fn command(&self, conn: &mut Bucket, cmd: &Command, rig: Option<&str>, from: IpAddr) -> Result<(), String> {
        let now = Instant::now();
        let refuse = |why: String| {
            let n = self.count(|r| r.commands += 1).commands;
            if let Some(more) = self.warn_commands.admit() {
                tracing::warn!(
                    "command refused by the rate limit from {}: {why} ({n} refused so far, +{more} since the last such warning)",
                    addr_key(from)
                );
            }
            Err(why)
        };
        let drastic = match cmd {
            Command::Tpose { .. } => Some("tpose"),
            Command::Reset { sou, .. } if sou == "all" => Some("reset all"),
            _ => None,
        };
        let drastic_key = drastic.map(|kind| (rig.unwrap_or("").to_string(), kind));
        if let Some(key) = &drastic_key {
            let kind = key.1;
            let d = self.drastic.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(t) = d.get(key) {
                let since = now.saturating_duration_since(*t);
                if since < self.limits.drastic_every {
                    let wait = self.limits.drastic_every - since;
                    drop(d);
                    return refuse(format!(
                        "{kind}: at most once per {:?} for a rig; try again in {:.1} s",
                        self.limits.drastic_every,
                        wait.as_secs_f64()
                    ));
                }
            }
        }
        if let Err(wait) = conn.take(now) {
            return refuse(format!(
                "too many commands from this page (at most {} a second, bursts of {}); try again in {:.1} s",
                self.limits.commands_per_s,
                self.limits.command_burst,
                wait.as_secs_f64()
            ));
        }
        let global = self.commands.lock().unwrap_or_else(|p| p.into_inner()).take(now);
        if let Err(wait) = global {
            return refuse(format!(
                "too many commands from all pages together (at most {} a second); try again in {:.1} s",
                self.limits.global_commands_per_s,
                wait.as_secs_f64()
            ));
        }
        if let Some(key) = drastic_key {
            // Remembered per rig and kind (rigs are capped), so the map stays small.
            let mut d = self.drastic.lock().unwrap_or_else(|p| p.into_inner());
            if d.len() > 1024 {
                d.retain(|_, t| now.saturating_duration_since(*t) < self.limits.drastic_every);
            }
            d.insert(key, now);
        }
        Ok(())
    }

    /// A message over a connection's message rate (counted; the caller answers it).
    pub fn message_refused(&self) {
        self.count(|r| r.messages += 1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ip(s: &str) -> IpAddr {
        s.parse().unwrap()
    }

    #[test]
    fn buckets_allow_bursts_then_the_rate() {
        let mut b = Bucket::new(10.0, 3.0);
        let t = Instant::now();
        assert!((0..3).all(|_| b.take(t).is_ok()));
        let wait = b.take(t).unwrap_err();
        assert!(wait <= Duration::from_millis(101) && wait >= Duration::from_millis(99), "{wait:?}");
        assert!(b.take(t + Duration::from_millis(101)).is_ok());
    }

    #[test]
    fn counters_cap_per_address_and_in_all_and_release_on_drop() {
        let c = Counter::new("connections", 3, 2);
        let a1 = c.admit(ip("10.0.0.1")).unwrap();
        let _a2 = c.admit(ip("10.0.0.1")).unwrap();
        assert!(c.admit(ip("10.0.0.1")).unwrap_err().contains("from 10.0.0.1"));
        let _b = c.admit(ip("10.0.0.2")).unwrap();
        assert!(c.admit(ip("10.0.0.3")).unwrap_err().contains("in all"));
        drop(a1);
        assert!(c.admit(ip("10.0.0.3")).is_ok());
        // One IPv6 host, many addresses of its /64.
        let c = Counter::new("connections", 10, 1);
        let _x = c.admit(ip("2001:db8::1")).unwrap();
        assert!(c.admit(ip("2001:db8::2")).is_err());
        assert!(c.admit(ip("2001:db8:0:1::2")).is_ok());
    }

    #[test]
    fn wrong_tokens_are_throttled_per_address() {
        let limits = Limits { wrong_token_burst: 3.0, wrong_token_every: Duration::from_secs(60), ..Limits::default() };
        let g = Guard::new(limits);
        for _ in 0..3 {
            assert!(g.token_allowed(ip("10.0.0.9")).is_ok());
            g.wrong_token(ip("10.0.0.9"));
        }
        assert!(g.token_allowed(ip("10.0.0.9")).unwrap_err() > Duration::from_secs(50));
        assert!(g.token_allowed(ip("10.0.0.10")).is_ok(), "another address is not affected");
        assert_eq!(g.refused.lock().unwrap().wrong_tokens, 3);
    }

    #[test]
    fn drastic_commands_once_per_second_per_rig() {
        let g = Guard::new(Limits::default());
        let mut conn = Bucket::new(100.0, 100.0);
        let all = Command::Reset { id: None, rig: None, sou: "all".into() };
        let one = Command::Reset { id: None, rig: None, sou: "N1".into() };
        let from = ip("127.0.0.1");
        assert!(g.command(&mut conn, &all, Some("a"), from).is_ok());
        let e = g.command(&mut conn, &all, Some("a"), from).unwrap_err();
        assert!(e.contains("reset all: at most once per"), "{e}");
        assert!(g.command(&mut conn, &all, Some("b"), from).is_ok(), "another rig");
        assert!(g.command(&mut conn, &one, Some("a"), from).is_ok(), "one unit's reset is not drastic");
    }

    #[test]
    fn a_connection_and_everyone_have_their_own_rates() {
        let limits = Limits {
            command_burst: 2.0,
            commands_per_s: 0.001,
            global_command_burst: 3.0,
            global_commands_per_s: 0.001,
            ..Limits::default()
        };
        let g = Guard::new(limits.clone());
        let stop = Command::RecordStop { id: None, rig: None, recorder: None };
        let from = ip("127.0.0.1");
        let mut c1 = Bucket::new(limits.commands_per_s, limits.command_burst);
        let mut c2 = Bucket::new(limits.commands_per_s, limits.command_burst);
        assert!(g.command(&mut c1, &stop, Some("a"), from).is_ok());
        assert!(g.command(&mut c1, &stop, Some("a"), from).is_ok());
        assert!(g.command(&mut c1, &stop, Some("a"), from).unwrap_err().contains("from this page"));
        assert!(g.command(&mut c2, &stop, Some("a"), from).is_ok());
        assert!(g.command(&mut c2, &stop, Some("a"), from).unwrap_err().contains("all pages"));
    }
}
