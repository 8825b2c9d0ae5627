//! Helpers for the workspace's end-to-end tests (tests/tests/e2e): find the real binaries, run them
//! as child processes that are always cleaned up, open a Zenoh session on loopback, make ptys.

use std::os::fd::OwnedFd;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The workspace root (the repository). From `CARGO_MANIFEST_DIR` as cargo sets it when it runs the
/// tests, else as it was at compile time: a shared build directory may hold test binaries compiled
/// in another checkout of the same code.
pub fn workspace() -> PathBuf {
    let here = std::env::var_os("CARGO_MANIFEST_DIR").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")));
    here.parent().expect("tests/ is inside the workspace").to_path_buf()
}

/// Whether `openssl` cannot run (the secure-profile tests then skip).
pub fn openssl_missing() -> bool {
    Command::new("openssl").arg("version").output().map(|o| !o.status.success()).unwrap_or(true)
}

/// Certificates and configs for `nodes` from deploy/zenoh/make-certs.sh into `out` (hub on `port`;
/// `profile`: a profile file in deploy/zenoh instead of the default one).
pub fn make_certs(out: &Path, port: u16, profile: Option<&str>, nodes: &[&str]) {
    let zenoh_dir = workspace().join("deploy").join("zenoh");
    let mut cmd = Command::new("bash");
    cmd.arg(zenoh_dir.join("make-certs.sh")).args(["--port", &port.to_string()]);
    if let Some(p) = profile {
        cmd.args(["--profile", zenoh_dir.join(p).to_str().unwrap()]);
    }
    let o = cmd.arg(out.to_str().unwrap()).args(nodes).output().expect("running make-certs.sh");
    assert!(o.status.success(), "make-certs.sh failed: {}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
}

/// The path of a workspace binary built next to this test executable (`cargo test --workspace`
/// builds every binary before running tests).
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("current_exe");
    // target/<profile>/deps/e2e-xxxx → target/<profile>/<name>
    let dir = exe.parent().and_then(Path::parent).expect("target dir");
    let p = dir.join(name);
    assert!(
        p.exists(),
        "{} is not built: run the tests with `cargo test --workspace` (or `cargo build --workspace --bins` first)",
        p.display()
    );
    p
}

/// A child process that is stopped (SIGTERM, then SIGKILL) when dropped, with its stderr in a file.
pub struct Proc {
    pub child: std::process::Child,
    pub name: String,
    pub stderr: PathBuf,
}

impl Proc {
    /// Starts `bin(name)` with `args`; stdout is piped (read it with [`Proc::wait_output`]).
    pub fn start(name: &str, args: &[&str], log_dir: &Path) -> Proc {
        Proc::start_in(None, name, args, log_dir)
    }

    /// Like [`Proc::start`], inside network namespace `netns` (`ip netns exec`) when given.
    pub fn start_in(netns: Option<&str>, name: &str, args: &[&str], log_dir: &Path) -> Proc {
        let stderr = log_dir.join(format!("{name}-{}.stderr", std::process::id()));
        let stderr = unique(&stderr);
        let err = std::fs::File::create(&stderr).expect("stderr file");
        let mut cmd = match netns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns]).arg(bin(name));
                c
            }
            None => Command::new(bin(name)),
        };
        let child = cmd
            .args(args)
            .env("RUST_LOG", std::env::var("RUST_LOG").unwrap_or_else(|_| "info,zenoh=warn".into()))
            .env_remove("RUST_BACKTRACE")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("starting {name}: {e}"));
        Proc { child, name: name.into(), stderr }
    }

    pub fn signal(&self, sig: nix::sys::signal::Signal) {
        let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(self.child.id() as i32), sig);
    }

    /// Sends SIGINT and waits (up to `within`) for the exit; returns (success, stdout).
    pub fn interrupt(mut self, within: Duration) -> (bool, String) {
        self.signal(nix::sys::signal::Signal::SIGINT);
        self.wait_output(within)
    }

    /// Waits for the process to exit on its own (up to `within`; then kills it).
    pub fn wait_output(&mut self, within: Duration) -> (bool, String) {
        let deadline = Instant::now() + within;
        loop {
            match self.child.try_wait() {
                Ok(Some(status)) => {
                    let mut out = String::new();
                    if let Some(mut o) = self.child.stdout.take() {
                        use std::io::Read;
                        let _ = o.read_to_string(&mut out);
                    }
                    return (status.success(), out);
                }
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
                _ => {
                    let _ = self.child.kill();
                    let _ = self.child.wait();
                    return (false, String::new());
                }
            }
        }
    }

    pub fn stderr_text(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            self.signal(nix::sys::signal::Signal::SIGTERM);
            let deadline = Instant::now() + Duration::from_secs(3);
            while Instant::now() < deadline {
                if let Ok(Some(_)) = self.child.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn unique(p: &Path) -> PathBuf {
    let mut n = 0;
    loop {
        let c = if n == 0 { p.to_path_buf() } else { p.with_extension(format!("{n}.stderr")) };
        if !c.exists() {
            return c;
        }
        n += 1;
    }
}

/// A loopback TCP port that is free now and lies below the kernel's ephemeral range (32768–60999 by
/// default), so that no outgoing connection of a parallel test can be given it between this check and
/// the bind of the node started right after (an ephemeral port from `bind(0)` could be).
pub fn unused_port() -> u16 {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
    let mut x = (std::process::id() as u64) << 32 | nanos as u64;
    for _ in 0..2000 {
        x = x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        let port = 20_000 + ((x >> 33) % 12_000) as u16;
        if std::net::TcpListener::bind(("127.0.0.1", port)).is_ok() {
            return port;
        }
    }
    panic!("no free loopback port in 20000..32000");
}

/// A Zenoh peer on loopback (multicast scouting off, an ephemeral port) and the locator others
/// connect to.
pub async fn loopback_session() -> (zenoh::Session, String) {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"peer\"").unwrap();
    c.insert_json5("listen/endpoints", "[\"tcp/127.0.0.1:0\"]").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let s = zenoh::open(c).await.expect("zenoh session");
    let loc = s.info().locators().await.into_iter().next().expect("a listening locator").to_string();
    (s, loc)
}

/// A Zenoh client's configuration that connects to `endpoint` only (multicast scouting off).
pub fn client_config(endpoint: &str) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"client\"").unwrap();
    c.insert_json5("connect/endpoints", &format!("[\"{endpoint}\"]")).unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    c
}

/// Collects every payload of type `T` published on `key`, in arrival order (undecodable ones are
/// dropped; compare counts to catch them).
pub async fn collect<T: mocap_wire::Payload + Send + 'static>(
    session: &zenoh::Session,
    key: &str,
) -> std::sync::Arc<std::sync::Mutex<Vec<T>>> {
    let got = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let g = got.clone();
    session
        .declare_subscriber(key.to_string())
        .callback(move |s| {
            if let Ok(x) = mocap_wire::decode::<T>(&s.payload().to_bytes()) {
                g.lock().unwrap_or_else(|p| p.into_inner()).push(x);
            }
        })
        .background()
        .await
        .expect("subscriber");
    got
}

/// Samples `from..=to` from a bridge's history queryable `key` (`keys::bridge_history` or
/// `keys::bridge_raw_history` of one SOU), following its pages, as a recorder fills a gap.
pub async fn history<T: mocap_wire::Payload>(session: &zenoh::Session, key: &str, epoch: u64, mut from: u64, to: u64) -> Vec<T> {
    let mut out = Vec::new();
    loop {
        let sel = format!("{key}?epoch={epoch};from={from};to={to}");
        // Every reply is on the one key: without this, Zenoh keeps only the last (the page's summary).
        let replies = session
            .get(sel)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(Duration::from_secs(30))
            .await
            .expect("history query");
        let mut next = None;
        while let Ok(r) = replies.recv_async().await {
            let Ok(s) = r.result() else { panic!("history error reply on {key}") };
            let bytes = s.payload().to_bytes();
            match mocap_wire::decode::<T>(&bytes) {
                Ok(x) => out.push(x),
                Err(_) => {
                    let v: serde_json::Value = serde_json::from_slice(&bytes).expect("history page trailer");
                    next = v["next"].as_u64();
                }
            }
        }
        match next {
            Some(n) if n <= to => from = n,
            _ => return out,
        }
    }
}

/// Liveliness events per SOU of `rig`, in arrival order: (SOU id, Put = appeared / Delete = gone,
/// when).
pub type AliveEvents = std::sync::Arc<std::sync::Mutex<Vec<(String, zenoh::sample::SampleKind, Instant)>>>;

/// Subscribes to the liveliness tokens of `rig`'s SOUs (`keys::alive_all`) and records each event.
pub async fn liveliness_events(session: &zenoh::Session, rig: &str) -> AliveEvents {
    let alive: AliveEvents = Default::default();
    let a = alive.clone();
    session
        .liveliness()
        .declare_subscriber(mocap_wire::keys::alive_all(rig))
        .callback(move |s| {
            let sou = s.key_expr().as_str().rsplit('/').next().unwrap_or("").to_string();
            a.lock().unwrap_or_else(|p| p.into_inner()).push((sou, s.kind(), Instant::now()));
        })
        .background()
        .await
        .expect("liveliness subscriber");
    alive
}

/// Queries `key` once and returns the first reply's payload as JSON (None if nobody answered).
pub async fn query_json(session: &zenoh::Session, key: &str, payload: Option<&str>) -> Option<serde_json::Value> {
    let mut get = session.get(key).timeout(Duration::from_secs(2));
    if let Some(p) = payload {
        get = get.payload(p.to_string());
    }
    let replies = get.await.ok()?;
    let reply = replies.recv_async().await.ok()?;
    let bytes = match reply.result() {
        Ok(s) => s.payload().to_bytes().to_vec(),
        Err(e) => e.payload().to_bytes().to_vec(),
    };
    serde_json::from_slice(&bytes).ok()
}

/// Polls `f` every 50 ms until it returns `Some` or `within` passes.
pub async fn eventually<T, F, Fut>(within: Duration, mut f: F) -> Option<T>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Option<T>>,
{
    let deadline = Instant::now() + within;
    loop {
        if let Some(v) = f().await {
            return Some(v);
        }
        if Instant::now() >= deadline {
            return None;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// A raw pseudo-terminal whose slave is linked at `link`: write into `master` to play a device.
pub struct TestPty {
    pub master: std::fs::File,
    pub slave_path: PathBuf,
}

pub fn test_pty(link: &Path) -> TestPty {
    use nix::sys::termios;
    let pair = nix::pty::openpty(None, None).expect("openpty");
    let slave: OwnedFd = pair.slave;
    let mut t = termios::tcgetattr(&slave).expect("tcgetattr");
    termios::cfmakeraw(&mut t);
    termios::tcsetattr(&slave, termios::SetArg::TCSANOW, &t).expect("tcsetattr");
    let slave_path = nix::unistd::ttyname(&slave).expect("ttyname");
    drop(slave);
    let _ = std::fs::remove_file(link);
    std::os::unix::fs::symlink(&slave_path, link).expect("symlink");
    TestPty { master: std::fs::File::from(pair.master), slave_path }
}

/// Runs a command to completion; panics with its output if it fails.
pub fn sh(args: &[&str]) -> String {
    let out = Command::new(args[0]).args(&args[1..]).output().unwrap_or_else(|e| panic!("{args:?}: {e}"));
    assert!(out.status.success(), "{args:?} failed: {}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Why a root-only test cannot run here, if it cannot (not root, or a tool is missing).
pub fn root_test_unavailable(tools: &[&str]) -> Option<String> {
    if !nix::unistd::geteuid().is_root() {
        return Some("needs root (network namespaces / mounts)".into());
    }
    for t in tools {
        let found = Command::new("sh").args(["-c", &format!("command -v {t}")]).output().map(|o| o.status.success()).unwrap_or(false);
        if !found {
            return Some(format!("needs `{t}` (bash .ci/run installs it)"));
        }
    }
    None
}

/// Two network namespaces joined by a veth pair: `a` at 10.77.<n>.1, `b` at 10.77.<n>.2. Removed on drop.
pub struct NetPair {
    pub a: String,
    pub b: String,
    pub ip_a: String,
    pub ip_b: String,
}

impl NetPair {
    pub fn new(tag: &str) -> NetPair {
        let n = std::process::id() % 200 + 20;
        let (a, b) = (format!("mocap-{tag}-a-{n}"), format!("mocap-{tag}-b-{n}"));
        let _ = Command::new("ip").args(["netns", "del", &a]).output();
        let _ = Command::new("ip").args(["netns", "del", &b]).output();
        sh(&["ip", "netns", "add", &a]);
        sh(&["ip", "netns", "add", &b]);
        let (va, vb) = (format!("va{n}{}", &tag[..1]), format!("vb{n}{}", &tag[..1]));
        sh(&["ip", "link", "add", &va, "netns", &a, "type", "veth", "peer", "name", &vb, "netns", &b]);
        let (ip_a, ip_b) = (format!("10.77.{n}.1"), format!("10.77.{n}.2"));
        sh(&["ip", "-n", &a, "addr", "add", &format!("{ip_a}/24"), "dev", &va]);
        sh(&["ip", "-n", &b, "addr", "add", &format!("{ip_b}/24"), "dev", &vb]);
        for (ns, dev) in [(&a, &va), (&b, &vb)] {
            sh(&["ip", "-n", ns, "link", "set", dev, "up"]);
            sh(&["ip", "-n", ns, "link", "set", "lo", "up"]);
        }
        NetPair { a, b, ip_a, ip_b }
    }

    /// Drops `percent` % of the packets each side sends (nftables, random), or all with 100.
    pub fn loss(&self, percent: u32) {
        for ns in [&self.a, &self.b] {
            let _ = Command::new("ip").args(["netns", "exec", ns, "nft", "delete", "table", "inet", "mocaploss"]).output();
            if percent == 0 {
                continue;
            }
            sh(&["ip", "netns", "exec", ns, "nft", "add", "table", "inet", "mocaploss"]);
            sh(&["ip", "netns", "exec", ns, "nft", "add chain inet mocaploss out { type filter hook output priority 0 ; }"]);
            if percent >= 100 {
                sh(&["ip", "netns", "exec", ns, "nft", "add", "rule", "inet", "mocaploss", "out", "oifname", "!=", "lo", "drop"]);
            } else {
                sh(&[
                    "ip",
                    "netns",
                    "exec",
                    ns,
                    "nft",
                    "add",
                    "rule",
                    "inet",
                    "mocaploss",
                    "out",
                    "oifname",
                    "!=",
                    "lo",
                    "numgen",
                    "random",
                    "mod",
                    "100",
                    "<",
                    &percent.to_string(),
                    "drop",
                ]);
            }
        }
    }
}

impl Drop for NetPair {
    fn drop(&mut self) {
        let _ = Command::new("ip").args(["netns", "del", &self.a]).output();
        let _ = Command::new("ip").args(["netns", "del", &self.b]).output();
    }
}

/// A body of two units (N0: pelvis and chest, N1: the right arm), for tests that simulate two SOUs.
pub const TWO_UNIT_BODY: &str = r#"{
  "name": "two-units",
  "description": "N0 and N1 of the thesis's body (Table 1): pelvis, chest, right upper arm, right forearm.",
  "nodes": [
    { "id": "N0_0", "parent": null,   "segment": "pelvis",          "offset": [0.0,  0.00,  0.00], "direction": [0, 0, 1],  "length": 0.25 },
    { "id": "N0_1", "parent": "N0_0", "segment": "chest",           "offset": [0.0,  0.00,  0.25], "direction": [0, 0, 1],  "length": 0.25 },
    { "id": "N1_0", "parent": "N0_1", "segment": "right_upper_arm", "offset": [0.0, -0.18,  0.22], "direction": [0, -1, 0], "length": 0.30 },
    { "id": "N1_1", "parent": "N1_0", "segment": "right_forearm",   "offset": [0.0, -0.30,  0.00], "direction": [0, -1, 0], "length": 0.27 }
  ]
}
"#;
