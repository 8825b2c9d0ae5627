//! deploy/launch/*.sh with simulated SOUs: they start their nodes, report each one up, stop them all
//! (at the end, on SIGINT, when a node dies) and leave no process behind; two rigs recorded side by
//! side on one Zenoh network do not see each other's samples.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use mocap_tests::bin;

fn script(name: &str) -> PathBuf {
    mocap_tests::workspace().join("deploy").join("launch").join(name)
}

/// A launch script running with MOCAP_BIN = the directory of the binaries under test; its stdout
/// lines arrive on a channel (and are kept).
struct Launch {
    child: Child,
    lines: mpsc::Receiver<String>,
    seen: Vec<String>,
}

impl Launch {
    fn start(name: &str, args: &[&str], stderr: &Path) -> Launch {
        use std::os::unix::process::CommandExt;
        let bin_dir = bin("sou-bridge").parent().unwrap().to_path_buf();
        let mut cmd = Command::new("bash");
        // A shell cannot trap a signal that was ignored when it started, and a test run started
        // in the background of a non-interactive shell (`cmd &`, `nohup`) inherits SIGINT and
        // SIGQUIT ignored: the script's Ctrl-C handling, tested below, would be switched off by
        // how the tests were started. Give the script the disposition a terminal gives it.
        // SAFETY: between fork and exec only `signal`, which is async-signal-safe, is called.
        unsafe {
            cmd.pre_exec(|| {
                use nix::sys::signal::{signal, SigHandler, Signal};
                signal(Signal::SIGINT, SigHandler::SigDfl).map_err(std::io::Error::from)?;
                signal(Signal::SIGQUIT, SigHandler::SigDfl).map_err(std::io::Error::from)?;
                Ok(())
            });
        }
        let mut child = cmd
            .arg(script(name))
            .args(args)
            .env("MOCAP_BIN", &bin_dir)
            .env("RUST_LOG", "info,zenoh=warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(stderr).unwrap())
            .spawn()
            .expect("bash");
        let out = child.stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                if tx.send(l).is_err() {
                    break;
                }
            }
        });
        Launch { child, lines: rx, seen: Vec::new() }
    }

    /// Waits for a stdout line containing `what` (false after `within`).
    fn wait_line(&mut self, what: &str, within: Duration) -> bool {
        let deadline = Instant::now() + within;
        if self.seen.iter().any(|l| l.contains(what)) {
            return true;
        }
        while let Some(left) = deadline.checked_duration_since(Instant::now()) {
            match self.lines.recv_timeout(left) {
                Ok(l) => {
                    let hit = l.contains(what);
                    self.seen.push(l);
                    if hit {
                        return true;
                    }
                }
                Err(_) => return false,
            }
        }
        false
    }

    /// Waits for the script to exit (killing it after `within`); returns its exit code and all stdout.
    fn finish(mut self, within: Duration) -> (Option<i32>, Vec<String>) {
        let deadline = Instant::now() + within;
        let code = loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                break st.code();
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                let _ = self.child.wait();
                break None;
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        // The reader thread ends at EOF.
        while let Ok(l) = self.lines.recv_timeout(Duration::from_secs(2)) {
            self.seen.push(l);
        }
        if code.is_none() {
            // The script hung: never leave its nodes running for the next tests.
            kill_nodes(&self.seen);
        }
        (code, std::mem::take(&mut self.seen))
    }

    fn signal(&self, sig: nix::sys::signal::Signal) {
        let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(self.child.id() as i32), sig);
    }
}

impl Drop for Launch {
    /// A test that fails half-way must not leave the script or its nodes (own sessions) behind.
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
        while let Ok(l) = self.lines.try_recv() {
            self.seen.push(l);
        }
        kill_nodes(&self.seen);
    }
}

fn kill_nodes(lines: &[String]) {
    for (_, pid) in pids(lines) {
        if alive(pid) {
            let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), nix::sys::signal::Signal::SIGKILL);
        }
    }
}

/// The "launch: pid NAME PID" lines.
fn pids(lines: &[String]) -> Vec<(String, i32)> {
    lines
        .iter()
        .filter_map(|l| l.strip_prefix("launch: pid "))
        .map(|r| {
            let (n, p) = r.rsplit_once(' ').unwrap();
            (n.to_string(), p.trim().parse().unwrap())
        })
        .collect()
}

fn alive(pid: i32) -> bool {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), None).is_ok()
}

/// No process whose command line mentions `dir` (every sou-sim and bridge of a launch does: its
/// ptys live there), and none of the printed PIDs alive.
fn assert_nothing_left(lines: &[String], dir: &Path) {
    for (name, pid) in pids(lines) {
        assert!(!alive(pid), "{name} (pid {pid}) is still running after the launch script ended");
    }
    let o = Command::new("pgrep").args(["-f", dir.to_str().unwrap()]).output();
    if let Ok(o) = o {
        let left = String::from_utf8_lossy(&o.stdout).trim().to_string();
        assert!(left.is_empty(), "processes left behind mentioning {}: {left}", dir.display());
    }
}

fn stderr_of(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_default()
}

#[test]
fn live_chain_starts_reports_and_stops_after_its_time() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    let err = dir.path().join("live.stderr");
    let l =
        Launch::start("live.sh", &["--sim", "3", "--local", "--seconds", "6", "--rig", "ltest1", "--logs", logs.to_str().unwrap()], &err);
    let (code, lines) = l.finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "live.sh failed; stdout:\n{}\nstderr:\n{}", lines.join("\n"), stderr_of(&err));
    for n in ["sou-bridge", "smooth", "tpose", "studio"] {
        assert!(lines.iter().any(|l| l == &format!("launch: up {n}")), "{n} not reported up:\n{}", lines.join("\n"));
        assert!(lines.iter().any(|l| l == &format!("launch: stopped {n} 0")), "{n} did not stop cleanly:\n{}", lines.join("\n"));
    }
    assert_eq!(pids(&lines).len(), 5, "sou-sim, bridge, two processors and the studio: {lines:?}");
    // The studio's URL is printed, and it served the page while the chain ran.
    let url = lines.iter().find_map(|l| l.strip_prefix("launch: studio ")).expect("the studio's URL");
    assert!(url.starts_with("http://127.0.0.1:") && url.ends_with('/'), "{url}");
    // The T-pose processor really got the smoother's frames (it calibrates on them).
    let tpose_log = std::fs::read_to_string(logs.join("tpose.log")).unwrap();
    assert!(tpose_log.contains("T-pose calibrated"), "the T-pose stage saw no frames:\n{tpose_log}");
    assert_nothing_left(&lines, dir.path());
}

#[test]
fn live_chain_stops_everything_on_sigint_and_when_a_node_dies() {
    // Ctrl-C (SIGINT to the script): every node stops, exit 130.
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    let err = dir.path().join("live.stderr");
    let mut l = Launch::start("live.sh", &["--sim", "3", "--local", "--rig", "ltest2", "--logs", logs.to_str().unwrap()], &err);
    assert!(l.wait_line("launch: ready", Duration::from_secs(60)), "never ready:\n{}\n{}", l.seen.join("\n"), stderr_of(&err));
    l.signal(nix::sys::signal::Signal::SIGINT);
    let (code, lines) = l.finish(Duration::from_secs(120));
    assert_eq!(code, Some(130), "live.sh on SIGINT: {lines:?}\n{}", stderr_of(&err));
    assert!(lines.iter().filter(|l| l.starts_with("launch: stopped ")).count() == 5, "{lines:?}");
    assert_nothing_left(&lines, dir.path());

    // A node dies: the script stops the others and exits 1.
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    let err = dir.path().join("live.stderr");
    let mut l = Launch::start("live.sh", &["--sim", "3", "--local", "--rig", "ltest3", "--logs", logs.to_str().unwrap()], &err);
    assert!(l.wait_line("launch: ready", Duration::from_secs(60)), "never ready:\n{}\n{}", l.seen.join("\n"), stderr_of(&err));
    let smooth = pids(&l.seen).into_iter().find(|(n, _)| n == "smooth").unwrap().1;
    let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(smooth), nix::sys::signal::Signal::SIGKILL);
    let (code, lines) = l.finish(Duration::from_secs(120));
    assert_eq!(code, Some(1), "live.sh after a node died: {lines:?}\n{}", stderr_of(&err));
    assert!(stderr_of(&err).contains("smooth (pid"), "the death is reported: {}", stderr_of(&err));
    assert_nothing_left(&lines, dir.path());
}

#[test]
fn nodes_stop_when_the_launch_script_is_killed() {
    // SIGKILL gives the script no chance to stop anything: the kernel's parent-death signal must.
    if Command::new("setpriv").arg("--help").output().is_err() {
        eprintln!("SKIP: setpriv (util-linux) not found; launch scripts then cannot stop nodes on their own death");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    let err = dir.path().join("live.stderr");
    let mut l = Launch::start("live.sh", &["--sim", "3", "--local", "--rig", "ltest4", "--logs", logs.to_str().unwrap()], &err);
    assert!(l.wait_line("launch: ready", Duration::from_secs(60)), "never ready:\n{}\n{}", l.seen.join("\n"), stderr_of(&err));
    let nodes = pids(&l.seen);
    assert_eq!(nodes.len(), 5, "{:?}", l.seen);
    l.signal(nix::sys::signal::Signal::SIGKILL);
    let deadline = Instant::now() + Duration::from_secs(20);
    while nodes.iter().any(|(_, p)| alive(*p)) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
    }
    let left: Vec<&(String, i32)> = nodes.iter().filter(|(_, p)| alive(*p)).collect();
    assert!(left.is_empty(), "nodes still running 20 s after their launch script was killed: {left:?}");
    // They stopped cleanly (SIGTERM is their clean stop): the bridge says so in its log.
    let bridge_log = std::fs::read_to_string(logs.join("sou-bridge.log")).unwrap_or_default();
    assert!(bridge_log.to_lowercase().contains("stop"), "the bridge's log shows no clean stop:\n{bridge_log}");
    let (_, lines) = l.finish(Duration::from_secs(10));
    assert_nothing_left(&lines, dir.path());
}

/// record.sh for two rigs on one network (rig B joins rig A's), then offline.sh on rig A's session:
/// each recorder holds only its own rig's samples, and the offline chain leaves its outputs.
#[test]
fn two_rigs_record_side_by_side_then_offline_exports() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (err_a, err_b) = (d.join("a.stderr"), d.join("b.stderr"));
    let mut a = Launch::start(
        "record.sh",
        &[
            "--sim",
            "6",
            "--local",
            "--seconds",
            "18",
            "--rig",
            "rigA",
            "--session",
            "a1",
            "--out",
            d.join("sessA").to_str().unwrap(),
            "--logs",
            d.join("logsA").to_str().unwrap(),
        ],
        &err_a,
    );
    assert!(a.wait_line("launch: ready", Duration::from_secs(60)), "rig A never ready:\n{}\n{}", a.seen.join("\n"), stderr_of(&err_a));
    let ep = a.seen.iter().find_map(|l| l.strip_prefix("launch: zenoh ")).expect("rig A's endpoint").to_string();
    let b = Launch::start(
        "record.sh",
        &[
            "--sim",
            "3",
            "--join",
            &ep,
            "--seconds",
            "6",
            "--rig",
            "rigB",
            "--session",
            "b1",
            "--out",
            d.join("sessB").to_str().unwrap(),
            "--logs",
            d.join("logsB").to_str().unwrap(),
        ],
        &err_b,
    );
    let (code_b, lines_b) = b.finish(Duration::from_secs(120));
    assert_eq!(code_b, Some(0), "rig B: {lines_b:?}\n{}", stderr_of(&err_b));
    let (code_a, lines_a) = a.finish(Duration::from_secs(120));
    assert_eq!(code_a, Some(0), "rig A: {lines_a:?}\n{}", stderr_of(&err_a));
    assert_nothing_left(&lines_a, d);
    assert_nothing_left(&lines_b, d);

    for (rig, session, n) in [("rigA", d.join("sessA/a1"), 6), ("rigB", d.join("sessB/b1"), 3)] {
        let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(session.join("session.json")).unwrap()).unwrap();
        let streams = meta["streams"].as_array().unwrap();
        assert_eq!(streams.len(), n, "{rig}: {meta}");
        for s in streams {
            assert_eq!(s["rig"], rig, "{rig}'s recorder holds a stream of another rig: {s}");
            assert!(s["received"].as_u64().unwrap() > 50, "{rig}: {s}");
        }
        assert_eq!(meta["rigs"], serde_json::json!([rig]), "{meta}");
    }

    // Offline: process and export rig A's session.
    let err = d.join("offline.stderr");
    let off = Launch::start("offline.sh", &[d.join("sessA/a1").to_str().unwrap(), "--out", d.join("exportA").to_str().unwrap()], &err);
    let (code, lines) = off.finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "offline.sh: {lines:?}\n{}", stderr_of(&err));
    for f in ["processed.csv", "session.bvh", "anim.py"] {
        let p = d.join("exportA").join(f);
        assert!(std::fs::metadata(&p).map(|m| m.len() > 0).unwrap_or(false), "{} missing or empty", p.display());
    }
    let bvh = std::fs::read_to_string(d.join("exportA/session.bvh")).unwrap();
    assert!(bvh.starts_with("HIERARCHY") && bvh.contains("MOTION"), "not a BVH file");
    assert_nothing_left(&lines, d);
}

#[test]
fn launch_scripts_document_their_arguments() {
    for s in ["live.sh", "record.sh", "offline.sh"] {
        let o = Command::new("bash").arg(script(s)).arg("-h").output().unwrap();
        assert!(o.status.success(), "{s} -h failed");
        let t = String::from_utf8_lossy(&o.stdout);
        assert!(t.contains("MOCAP_BIN") && t.contains("deploy/launch/"), "{s} -h:\n{t}");
        let bad = Command::new("bash").arg(script(s)).arg("--no-such-flag").output().unwrap();
        assert_eq!(bad.status.code(), Some(2), "{s} with a bad flag");
    }
}

/// record.sh with the secure profile: the bridge is the hub as `bridge`, the recorder records as
/// `recorder`, and the session is started and stopped by remote control as `operator` (the only
/// identity the ACL lets send commands). (Regression: issue 11.)
#[test]
fn record_sh_on_the_secure_profile_commands_as_the_operator() {
    if mocap_tests::openssl_missing() {
        eprintln!("SKIPPED secure launch test: openssl is not installed (apt-get install openssl)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let certs = d.join("certs");
    mocap_tests::make_certs(&certs, mocap_tests::unused_port(), None, &[]);
    let err = d.join("sec.stderr");
    let l = Launch::start(
        "record.sh",
        &[
            "--sim",
            "2",
            "--secure",
            certs.to_str().unwrap(),
            "--seconds",
            "6",
            "--rig",
            "secrig",
            "--session",
            "s1",
            "--out",
            d.join("sess").to_str().unwrap(),
            "--logs",
            d.join("logs").to_str().unwrap(),
        ],
        &err,
    );
    let (code, lines) = l.finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "record.sh --secure: {lines:?}\n{}", stderr_of(&err));
    assert_nothing_left(&lines, d);
    let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.join("sess/s1/session.json")).unwrap()).unwrap();
    assert_eq!(meta["recorder"], "recorder", "{meta}");
    assert_eq!(meta["status"], "stopped", "{meta}");
    let streams = meta["streams"].as_array().unwrap();
    assert_eq!(streams.len(), 2, "{meta}");
    assert!(streams.iter().all(|s| s["received"].as_u64().unwrap() > 50 && s["lost"] == 0), "{meta}");
    // The commands really went out as the operator: the script's ctl lines name its config.
    let ctl = std::fs::read_to_string(d.join("logs/ctl-stop.json")).unwrap();
    assert!(ctl.contains("\"ok\": true"), "{ctl}");
    assert!(
        lines.iter().any(|l| l.contains("operator.json5")),
        "the printed remote-control commands do not use the operator identity: {lines:?}"
    );
    // Bad --secure use is refused with a message.
    let o = Command::new("bash")
        .arg(script("record.sh"))
        .args(["--secure", d.join("nope").to_str().unwrap(), "--sim", "1"])
        .env("MOCAP_BIN", bin("sou-bridge").parent().unwrap())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("make-certs.sh"), "{}", String::from_utf8_lossy(&o.stderr));
}

/// live.sh with the secure profile: the processors run as `smooth` and `tpose` (they may publish
/// only under their own prefixes), come up on their status keys read as `watch`, and the studio runs
/// as the operator. Frames reach a reader on the rig's pose key. (Regression: issue 11.)
#[test]
fn live_sh_on_the_secure_profile_runs_each_node_as_its_identity() {
    if mocap_tests::openssl_missing() {
        eprintln!("SKIPPED secure live test: openssl is not installed (apt-get install openssl)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let certs = d.join("certs");
    mocap_tests::make_certs(&certs, mocap_tests::unused_port(), None, &[]);
    let err = d.join("live.stderr");
    let mut l = Launch::start(
        "live.sh",
        &[
            "--sim",
            "6",
            "--secure",
            certs.to_str().unwrap(),
            "--seconds",
            "12",
            "--rig",
            "seclive",
            "--studio",
            "127.0.0.1:0",
            "--logs",
            d.join("logs").to_str().unwrap(),
        ],
        &err,
    );
    assert!(
        l.wait_line("launch: ready", Duration::from_secs(90)),
        "live.sh --secure never ready:\n{}\n{}",
        l.seen.join("\n"),
        stderr_of(&err)
    );
    // A reader (blender's identity) receives T-pose frames on the rig's pose key.
    let rt = tokio::runtime::Runtime::new().unwrap();
    let frames = rt.block_on(async {
        let mut c = zenoh::Config::from_file(certs.join("blender.json5")).unwrap();
        c.insert_json5("connect/timeout_ms", "5000").unwrap();
        let s = zenoh::open(c).await.unwrap();
        let sub = s.declare_subscriber("mocap/seclive/pose").await.unwrap();
        let mut n = 0;
        let deadline = std::time::Instant::now() + Duration::from_secs(8);
        while std::time::Instant::now() < deadline {
            if let Ok(Ok(_)) = tokio::time::timeout(Duration::from_millis(500), sub.recv_async()).await {
                n += 1;
            }
        }
        n
    });
    let (code, lines) = l.finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "live.sh --secure: {lines:?}\n{}", stderr_of(&err));
    assert_nothing_left(&lines, d);
    assert!(frames > 50, "only {frames} pose frames reached a reader under the secure profile");
    assert!(lines.iter().any(|l| l.contains("operator.json5")), "the printed commands do not use the operator identity: {lines:?}");
}
