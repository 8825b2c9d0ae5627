//! mocap-studio against the real chain: sou-sim → sou-bridge → mocap-process stream → mocap-studio,
//! with a real mocap-record. One test drives the studio with a WebSocket client (every command a
//! round trip to the real queryables, its errors back, a recording never disturbed by garbage); the
//! other opens the page in a real headless Chromium (DevTools protocol), reads the drawn bones back
//! and compares them with the published pose, clicks the buttons, and watches a unit unplug.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use futures::{SinkExt, StreamExt};
use mocap_body::rotation::{from_wxyz, Rot};
use mocap_body::Body;
use mocap_tests::{collect, eventually, liveliness_events, loopback_session, unused_port, Proc};
use mocap_wire::{keys, PoseFrame};
use nalgebra::Vector3;
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::Message;

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// The chain every test here runs, each node on the test's loopback Zenoh session.
struct Chain {
    _nodes: Vec<Proc>,
    http: u16,
    sessions: PathBuf,
}

async fn chain(d: &Path, rig: &str, loc: &str, sim: &[&str]) -> Chain {
    let z = ["--connect", loc, "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting"];
    let glob = format!("{}/ttySOU*", d.display());
    let mut nodes = Vec::new();
    let mut a = vec!["--rig", rig, "--port", &glob, "--rescan", "0.2"];
    a.extend_from_slice(&z);
    nodes.push(Proc::start("sou-bridge", &a, d));
    let mut a = vec!["stream", "--rig", rig, "--name", "tpose", "--tpose-seconds", "2", "--rate", "60"];
    a.extend_from_slice(&z);
    nodes.push(Proc::start("mocap-process", &a, d));
    let sessions = d.join("sessions");
    std::fs::create_dir_all(&sessions).unwrap();
    let out = sessions.to_str().unwrap().to_string();
    let mut a = vec!["run", "--out", &out, "--rig", rig, "--recorder", "rec1"];
    a.extend_from_slice(&z);
    nodes.push(Proc::start("mocap-record", &a, d));
    let http = unused_port();
    let listen = format!("127.0.0.1:{http}");
    // `--listen ADDR:PORT` is the page's address; `--listen tcp/…` stays the Zenoh flag.
    let mut a = vec!["--rig", rig, "--listen", &listen];
    a.extend_from_slice(&z);
    nodes.push(Proc::start("mocap-studio", &a, d));
    let dir = d.to_str().unwrap().to_string();
    let mut a = vec!["--count", "6", "--dir", &dir, "--boot", "0.1"];
    a.extend_from_slice(sim);
    nodes.push(Proc::start("sou-sim", &a, d));
    let up = eventually(Duration::from_secs(30), || async move { http_get(http, "/healthz").await.filter(|b| b.contains("ok")) }).await;
    assert!(up.is_some(), "mocap-studio never answered /healthz");
    Chain { _nodes: nodes, http, sessions }
}

async fn http_get(port: u16, path: &str) -> Option<String> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut c = tokio::net::TcpStream::connect(("127.0.0.1", port)).await.ok()?;
    c.write_all(format!("GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n").as_bytes()).await.ok()?;
    // Read up to Content-Length (Chromium keeps the connection open despite `Connection: close`).
    let mut out = Vec::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    let mut buf = [0u8; 8192];
    loop {
        let text = String::from_utf8_lossy(&out).to_string();
        if let Some((head, body)) = text.split_once("\r\n\r\n") {
            let len = head.lines().find_map(|l| {
                let (k, v) = l.split_once(':')?;
                k.eq_ignore_ascii_case("content-length").then(|| v.trim().parse::<usize>().ok()).flatten()
            });
            if len.is_some_and(|n| body.len() >= n) {
                return Some(body.to_string());
            }
        }
        match tokio::time::timeout_at(deadline, c.read(&mut buf)).await {
            Ok(Ok(0)) => break,
            Ok(Ok(n)) => out.extend_from_slice(&buf[..n]),
            _ => return None,
        }
    }
    let text = String::from_utf8_lossy(&out).to_string();
    text.split_once("\r\n\r\n").map(|(_, b)| b.to_string())
}

async fn next_json(ws: &mut Ws, within: Duration) -> Option<Value> {
    let deadline = tokio::time::Instant::now() + within;
    loop {
        match tokio::time::timeout_at(deadline, ws.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => return serde_json::from_str(t.as_str()).ok(),
            Ok(Some(Ok(_))) => continue,
            _ => return None,
        }
    }
}

/// Reads until a message satisfies `f` (or `within` passes).
async fn wait_for(ws: &mut Ws, within: Duration, mut f: impl FnMut(&Value) -> bool) -> Option<Value> {
    let deadline = Instant::now() + within;
    while Instant::now() < deadline {
        let m = next_json(ws, deadline - Instant::now()).await?;
        if f(&m) {
            return Some(m);
        }
    }
    None
}

async fn command(ws: &mut Ws, id: u64, mut cmd: Value) -> Value {
    cmd["id"] = json!(id);
    ws.send(Message::Text(cmd.to_string().into())).await.unwrap();
    wait_for(ws, Duration::from_secs(15), |m| m["id"] == id && (m["type"] == "reply" || m["type"] == "error"))
        .await
        .unwrap_or_else(|| panic!("no reply to {cmd}"))
}

fn session_status(dir: &Path) -> Option<String> {
    let v: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("session.json")).ok()?).ok()?;
    v["status"].as_str().map(str::to_string)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn studio_commands_round_trip_through_the_real_nodes() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (_session, loc) = loopback_session().await;
    let rig = "studio1";
    let c = chain(d, rig, &loc, &["--duration", "60"]).await;
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://127.0.0.1:{}/ws", c.http)).await.expect("WebSocket");
    let hello = next_json(&mut ws, Duration::from_secs(5)).await.expect("hello");
    assert_eq!(hello["type"], "hello");
    assert_eq!(hello["rig"], rig);
    // The panel sees every unit online, the recorder and the processor.
    let mut last = Value::Null;
    let p = wait_for(&mut ws, Duration::from_secs(40), |m| {
        if m["type"] == "panel" {
            last = m.clone();
        }
        m["type"] == "panel" && m["online"] == 6 && m["recorders"].as_array().is_some_and(|r| !r.is_empty())
            && m["processors"].as_array().is_some_and(|r| r.iter().any(|p| p["publishes_pose"] == true))
            && m["units"].as_array().is_some_and(|u| u.iter().all(|u| u["rate"].as_f64().unwrap_or(0.0) > 15.0))
    })
    .await
    .unwrap_or_else(|| panic!("no panel with 6 units online at their rate, the recorder and the processor; the last: online {}, rates {:?}, recorders {}, processors {}",
        last["online"], last["units"].as_array().map(|u| u.iter().map(|u| u["rate"].clone()).collect::<Vec<_>>()), last["recorders"], last["processors"]));
    assert_eq!(p["expected"], 6);

    let r = command(&mut ws, 1, json!({"cmd": "tpose", "seconds": 1.5})).await;
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(r["replies"][0]["key"], keys::processor_control(&keys::rig_prefix(rig), "tpose"));
    assert_eq!(r["replies"][0]["body"]["tpose_seconds"], 1.5, "{r}");

    // The bridge refuses a reset on a pty (no DTR line): its error comes back, naming the port.
    let r = command(&mut ws, 2, json!({"cmd": "reset", "sou": "N1"})).await;
    assert_eq!(r["ok"], false, "{r}");
    assert!(r["replies"][0]["body"]["results"][0]["error"].as_str().unwrap().contains("DTR"), "{r}");
    let r = command(&mut ws, 3, json!({"cmd": "reset", "sou": "N42"})).await;
    assert!(r["error"].as_str().unwrap().contains("no port carries SOU \"N42\""), "{r}");

    let r = command(&mut ws, 4, json!({"cmd": "record_start", "session": "ws01"})).await;
    assert_eq!(r["ok"], true, "{r}");
    assert!(c.sessions.join("ws01").is_dir());
    // While recording: garbage, unknown commands, a rig that does not exist, a second start.
    for (i, bad) in ["{{{", r#"{"cmd":"self_destruct"}"#, r#"{"cmd":"record_stop","rig":"nobody"}"#, r#"{"cmd":"tpose","seconds":1e9}"#]
        .iter()
        .enumerate()
    {
        let mut v: Value = serde_json::from_str(bad).unwrap_or(json!(null));
        if v.is_object() {
            v["id"] = json!(100 + i);
            let m = command(&mut ws, 100 + i as u64, v).await;
            assert!(m["type"] == "error" || m["ok"] == false, "{bad} → {m}");
            if bad.contains("nobody") {
                assert!(m["error"].as_str().unwrap().contains("no rig \"nobody\""), "{m}");
            }
        } else {
            ws.send(Message::Text((*bad).into())).await.unwrap();
            let m = wait_for(&mut ws, Duration::from_secs(5), |m| m["type"] == "error").await.expect("error");
            assert!(m["error"].as_str().unwrap().contains("not JSON"), "{m}");
        }
    }
    let r = command(&mut ws, 5, json!({"cmd": "record_start", "session": "ws02"})).await;
    assert_eq!(r["ok"], false);
    assert!(r["error"].as_str().unwrap().contains("already recording"), "{r}");
    let r = command(&mut ws, 6, json!({"cmd": "record_mark", "text": "jump"})).await;
    assert_eq!(r["ok"], true, "{r}");
    // The recorder's live counts reach the panel.
    let p = wait_for(&mut ws, Duration::from_secs(10), |m| {
        m["type"] == "panel" && m["recorders"][0]["recording"] == true && m["recorders"][0]["received"].as_u64().unwrap_or(0) > 50
    })
    .await
    .expect("live recorder counts");
    assert_eq!(p["recorders"][0]["session"], "ws01");
    assert!(p["recorders"][0]["duration_s"].as_f64().unwrap() > 0.0);
    let r = command(&mut ws, 7, json!({"cmd": "record_stop"})).await;
    assert_eq!(r["ok"], true, "{r}");
    let body = &r["replies"][0]["body"];
    assert_eq!(body["lost"], 0, "{r}");
    assert!(body["received"].as_u64().unwrap() > 50, "{r}");
    assert_eq!(session_status(&c.sessions.join("ws01")).as_deref(), Some("stopped"));
    assert!(!c.sessions.join("ws02").exists());
}

// ---- the page in a real browser -------------------------------------------------------------

/// Chromium, stopped when dropped.
struct Browser {
    child: Child,
    _profile: tempfile::TempDir,
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn chromium() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("MOCAP_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    ["/usr/bin/chromium", "/usr/bin/chromium-browser"].iter().map(PathBuf::from).find(|p| p.exists())
}

/// The DevTools protocol over one WebSocket, attached to one page (flattened session).
struct Cdp {
    ws: Ws,
    next: u64,
    session: Option<String>,
}

impl Cdp {
    async fn call(&mut self, method: &str, params: Value) -> Value {
        self.next += 1;
        let id = self.next;
        let mut msg = json!({"id": id, "method": method, "params": params});
        if let Some(s) = &self.session {
            msg["sessionId"] = json!(s);
        }
        self.ws.send(Message::Text(msg.to_string().into())).await.unwrap();
        loop {
            let m = next_json(&mut self.ws, Duration::from_secs(30)).await.unwrap_or_else(|| panic!("DevTools: no answer to {method}"));
            if m["id"] == id {
                assert!(m.get("error").is_none(), "DevTools {method}: {m}");
                return m["result"].clone();
            }
        }
    }

    async fn eval(&mut self, expr: &str) -> Value {
        let r = self.call("Runtime.evaluate", json!({"expression": expr, "returnByValue": true, "awaitPromise": true})).await;
        assert!(r.get("exceptionDetails").is_none(), "page threw on {expr}: {r}");
        r["result"]["value"].clone()
    }

    /// Polls a page expression until it is truthy.
    async fn until(&mut self, what: &str, expr: &str, within: Duration) -> Value {
        let deadline = Instant::now() + within;
        loop {
            let v = self.eval(expr).await;
            if !(v.is_null() || v == false) {
                return v;
            }
            assert!(Instant::now() < deadline, "the page never showed {what} ({expr})");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// A real mouse click at the element's centre.
    async fn click(&mut self, selector: &str) {
        let r = self
            .eval(&format!("(() => {{ const r = document.querySelector({selector:?}).getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; }})()"))
            .await;
        let (x, y) = (r[0].as_f64().unwrap(), r[1].as_f64().unwrap());
        for t in ["mousePressed", "mouseReleased"] {
            self.call("Input.dispatchMouseEvent", json!({"type": t, "x": x, "y": y, "button": "left", "clickCount": 1})).await;
        }
    }
}

async fn open_browser(url: &str) -> (Browser, Cdp) {
    let exe = chromium().expect("checked by the caller");
    let port = unused_port();
    let profile = tempfile::tempdir().unwrap();
    let child = Command::new(&exe)
        .args([
            "--headless=new",
            "--no-sandbox",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--window-size=1400,900",
            &format!("--remote-debugging-port={port}"),
            &format!("--user-data-dir={}", profile.path().display()),
            "about:blank",
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("starting {}: {e}", exe.display()));
    let browser = Browser { child, _profile: profile };
    let version = eventually(Duration::from_secs(30), || async move {
        let body = http_get(port, "/json/version").await?;
        serde_json::from_str::<Value>(&body).ok()
    })
    .await
    .expect("Chromium's DevTools endpoint");
    let ws_url = version["webSocketDebuggerUrl"].as_str().expect("webSocketDebuggerUrl").to_string();
    let (ws, _) = tokio_tungstenite::connect_async(ws_url).await.expect("DevTools WebSocket");
    let mut cdp = Cdp { ws, next: 0, session: None };
    let t = cdp.call("Target.createTarget", json!({"url": "about:blank"})).await;
    let s = cdp.call("Target.attachToTarget", json!({"targetId": t["targetId"], "flatten": true})).await;
    cdp.session = Some(s["sessionId"].as_str().unwrap().to_string());
    cdp.call("Emulation.setDeviceMetricsOverride", json!({"width": 1400, "height": 900, "deviceScaleFactor": 1, "mobile": false})).await;
    cdp.call("Page.enable", json!({})).await;
    cdp.call("Page.navigate", json!({"url": url})).await;
    (browser, cdp)
}

/// Joint and segment-end positions (body frame, relative to the anchor) of a frame of relative
/// rotations: p_child = p_parent + G_parent·offset, G_child = G_parent·q_rel, end = p + G·dir·len.
fn bones_of(body: &Body, f: &PoseFrame) -> HashMap<String, (Vector3<f64>, Vector3<f64>)> {
    let q: HashMap<&str, Rot> = f.joints.iter().map(|j| (j.node.as_str(), from_wxyz(j.q).unwrap())).collect();
    let mut g: Vec<Rot> = Vec::new();
    let mut p: Vec<Vector3<f64>> = Vec::new();
    let mut out = HashMap::new();
    for (i, n) in body.nodes().iter().enumerate() {
        let rel = q.get(n.id.as_str()).copied().unwrap_or_else(Rot::identity);
        let (gi, pi) = match body.parent_index(i) {
            None => (rel, Vector3::zeros()),
            Some(pa) => (g[pa] * rel, p[pa] + g[pa] * Vector3::from(n.offset)),
        };
        out.insert(n.id.clone(), (pi, pi + gi * (Vector3::from(n.direction) * n.length)));
        g.push(gi);
        p.push(pi);
    }
    out
}

fn vec3(v: &Value) -> Vector3<f64> {
    Vector3::new(v[0].as_f64().unwrap(), v[1].as_f64().unwrap(), v[2].as_f64().unwrap())
}

fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        _ => 63,
    };
    let b: Vec<u8> = s.bytes().filter(|c| *c != b'=' && !c.is_ascii_whitespace()).map(val).collect();
    b.chunks(4)
        .flat_map(|c| {
            let n = c.iter().enumerate().fold(0u32, |acc, (i, v)| acc | (*v as u32) << (18 - 6 * i));
            let bytes = [(n >> 16) as u8, (n >> 8) as u8, n as u8];
            bytes.into_iter().take(c.len().saturating_sub(1))
        })
        .collect()
}

/// True (and a SKIP line printed for `test`) when there is no chromium to drive.
fn no_chromium(test: &str) -> bool {
    let missing = chromium().is_none();
    if missing {
        println!("SKIP {test}: no chromium (apt-get install chromium chromium-driver; deploy/install-test-deps.sh installs it)");
    }
    missing
}

/// Where the screenshot is kept: $MOCAP_ARTEFACTS, else the cargo target's tmp dir.
fn artefact(name: &str) -> PathBuf {
    let dir = std::env::var_os("MOCAP_ARTEFACTS").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_TARGET_TMPDIR")));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn studio_in_a_real_browser() {
    if no_chromium("studio_in_a_real_browser") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = "studio2";
    let frames = collect::<PoseFrame>(&session, &keys::pose(rig)).await;
    let alive = liveliness_events(&session, rig).await;
    // N0 unplugs 20 s in, for 10 s (the sim's round robin; the next unit would go at 40 s).
    let c = chain(d, rig, &loc, &["--duration", "60", "--faults", "unplug", "--unplug-every", "20", "--unplug-for", "10"]).await;
    let (_browser, mut cdp) = open_browser(&format!("http://127.0.0.1:{}/", c.http)).await;
    // The studio's own view of N0 over a WebSocket of our own, to tell the page's delay from the studio's.
    let (mut side, _) = tokio_tungstenite::connect_async(format!("ws://127.0.0.1:{}/ws", c.http)).await.unwrap();
    let side_seen = tokio::spawn(async move {
        wait_for(&mut side, Duration::from_secs(90), |m| {
            m["type"] == "panel"
                && m["units"].as_array().is_some_and(|u| u.iter().any(|u| u["sou"] == "N0" && u["alive"] == false && u["seen"] == true))
        })
        .await
        .map(|_| Instant::now())
    });
    cdp.until("the studio connected", "window.studio && window.studio.state.connected", Duration::from_secs(30)).await;
    cdp.until("6 of 6 online", "document.getElementById('online').textContent.startsWith('6 of 6')", Duration::from_secs(40)).await;

    // The skeleton in the published pose: read the drawn bones back and rebuild them from the frame.
    cdp.until(
        "a processor's pose",
        "window.studio.shown() && window.studio.shown().source === 'pose' && window.studio.shown().seq > 200",
        Duration::from_secs(30),
    )
    .await;
    let body = Body::table1();
    let tpose = bones_of(&body, &PoseFrame { format: 1, epoch: 0, seq: 0, t_us: 0, joints: vec![] });
    let mut compared = 0;
    let mut moved = 0.0f64;
    for _ in 0..5 {
        let v = cdp.eval("JSON.stringify({s: window.studio.shown(), bones: window.studio.bones()})").await;
        let v: Value = serde_json::from_str(v.as_str().unwrap()).unwrap();
        let (epoch, seq) = (v["s"]["epoch"].as_u64().unwrap(), v["s"]["seq"].as_u64().unwrap());
        let published = frames.lock().unwrap().iter().find(|f| f.epoch == epoch && f.seq == seq).cloned();
        let f = published.unwrap_or_else(|| panic!("the page shows frame {seq}, which was never published"));
        let want = bones_of(&body, &f);
        for n in body.nodes() {
            let got = &v["bones"][&n.id];
            let (a, b) = (vec3(&got["start"]), vec3(&got["end"]));
            let (wa, wb) = want[&n.id];
            let err = (a - wa).norm().max((b - wb).norm());
            assert!(err < 2e-4, "{} of frame {seq}: page {a:?}→{b:?}, pose {wa:?}→{wb:?} ({err} m)", n.id);
            moved = moved.max((b - tpose[&n.id].1).norm());
        }
        compared += 1;
        tokio::time::sleep(Duration::from_millis(400)).await;
    }
    println!("page bones equal the published pose in {compared} frames (largest segment-end move from the T-pose {moved:.2} m)");
    assert!(moved > 0.05, "the body never left the T-pose: the comparison would prove nothing");
    let fps = cdp.until("a frame rate", "parseFloat(document.getElementById('fps').textContent) > 0", Duration::from_secs(10)).await;
    let _ = fps;
    let shot = cdp.call("Page.captureScreenshot", json!({"format": "png"})).await;
    let png = base64_decode(shot["data"].as_str().unwrap());
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let path = artefact("studio-e2e.png");
    std::fs::write(&path, &png).unwrap();
    println!("screenshot: {} ({} bytes)", path.display(), png.len());

    // Unplug: the simulator pulls N0; its row turns offline within the liveliness timeout.
    cdp.until("N0 offline", "document.querySelector('tr.unit[data-sou=\"N0\"]').dataset.alive === 'false'", Duration::from_secs(40)).await;
    let seen_offline = Instant::now();
    let events: Vec<_> = alive.lock().unwrap().iter().filter(|(s, _, _)| s == "N0").cloned().collect();
    println!("N0 liveliness: {:?}", events.iter().map(|(_, k, t)| (*k, seen_offline.duration_since(*t))).collect::<Vec<_>>());
    let gone = events
        .iter()
        .rev()
        .find(|(_, k, _)| *k == zenoh::sample::SampleKind::Delete)
        .map(|(_, _, t)| *t)
        .expect("the page shows N0 offline, but its liveliness token never went");
    let lag = seen_offline.duration_since(gone);
    let side = side_seen.await.unwrap().map(|t| t.duration_since(gone));
    println!("N0's token went; its row showed offline {lag:?} later (the studio's panel said so after {side:?})");
    // Within the liveliness timeout (Zenoh's 10 s lease); the studio's own panel is measured apart.
    assert!(lag < Duration::from_secs(10), "row offline {lag:?} after the token went");
    assert!(side.is_some_and(|s| s < Duration::from_secs(2)), "the studio's panel took {side:?}");
    let count = cdp.eval("document.getElementById('online').textContent + '|' + document.getElementById('online').className").await;
    assert!(count.as_str().unwrap().starts_with("5 of 6") && count.as_str().unwrap().contains("alert"), "{count}");
    let shot = cdp.call("Page.captureScreenshot", json!({"format": "png"})).await;
    std::fs::write(artefact("studio-e2e-unplugged.png"), base64_decode(shot["data"].as_str().unwrap())).unwrap();

    // Start recording through the page's button: the recorder creates the session directory.
    cdp.until("the recorder", "!document.getElementById('rec-start').disabled", Duration::from_secs(20)).await;
    cdp.click("#session").await;
    cdp.call("Input.insertText", json!({"text": "browser01"})).await;
    cdp.click("#rec-start").await;
    let sdir = c.sessions.join("browser01");
    assert!(
        eventually(Duration::from_secs(15), || {
            let p = sdir.clone();
            async move { p.is_dir().then_some(()) }
        })
        .await
        .is_some(),
        "clicking Start recording made no session directory"
    );
    cdp.until(
        "the recording with live counts",
        "[...document.querySelectorAll('#recorders .rec')].some(e => /REC browser01 .* received [1-9]/.test(e.textContent))",
        Duration::from_secs(15),
    )
    .await;
    cdp.click("#rec-stop").await;
    let status = eventually(Duration::from_secs(30), || {
        let p = sdir.clone();
        async move { session_status(&p).filter(|s| s == "stopped") }
    })
    .await;
    assert!(status.is_some(), "clicking Stop did not close the session ({:?})", session_status(&sdir));
    let stop = cdp.until("the stop reply", "window.studio.replies.find(r => r.cmd === 'record_stop')", Duration::from_secs(10)).await;
    assert_eq!(stop["ok"], true, "{stop}");
    assert_eq!(stop["replies"][0]["body"]["lost"], 0, "{stop}");

    // T-pose: the countdown runs, then the processor's acknowledgement is shown.
    cdp.eval("document.getElementById('tpose-countdown').value = '1'").await;
    cdp.click("#tpose").await;
    cdp.until("the countdown", "document.getElementById('countdown').textContent.startsWith('T-pose in')", Duration::from_secs(5)).await;
    let ack = cdp
        .until(
            "the T-pose acknowledgement",
            "document.getElementById('tpose-state').dataset.ack === 'true' && document.getElementById('tpose-state').textContent",
            Duration::from_secs(20),
        )
        .await;
    assert!(ack.as_str().unwrap().contains("acknowledged by tpose"), "{ack}");
    let r = cdp.eval("window.studio.replies.find(r => r.cmd === 'tpose')").await;
    assert_eq!(r["replies"][0]["body"]["tpose_seconds"], 2.0, "{r}");
}

// ---- issue 24: a hostile node's status replies, in a real browser ----------------------------

/// What one hostile queryable saw: the payload of every query that reached it.
type Seen = std::sync::Arc<std::sync::Mutex<Vec<String>>>;

/// A hostile node's queryable on `key`: answers every query with `body()` on the query's own key (as
/// the real nodes do), or not at all when `body` is `None`; records every query's payload.
async fn hostile(session: &zenoh::Session, key: String, body: Option<fn() -> String>) -> (zenoh::query::Queryable<()>, Seen) {
    let seen: Seen = Default::default();
    let s = seen.clone();
    let q = session
        .declare_queryable(key)
        .callback(move |query| {
            let p = query.payload().map(|p| p.try_to_string().map(|t| t.to_string()).unwrap_or_else(|_| "(binary)".into()));
            s.lock().unwrap().push(p.unwrap_or_default());
            if let Some(body) = body {
                tokio::spawn(async move {
                    let _ = query.reply(query.key_expr().clone(), body()).await;
                });
            }
        })
        .await
        .unwrap();
    (q, seen)
}

/// The status line and headers of `GET path` (lower-case names), read up to the blank line.
async fn http_head(port: u16, path: &str) -> (String, HashMap<String, String>) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut c = tokio::net::TcpStream::connect(("127.0.0.1", port)).await.expect("connect to the studio");
    c.write_all(format!("GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n").as_bytes()).await.unwrap();
    let mut out = Vec::new();
    let mut buf = [0u8; 8192];
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    while !out.windows(4).any(|w| w == b"\r\n\r\n") {
        match tokio::time::timeout_at(deadline, c.read(&mut buf)).await {
            Ok(Ok(n)) if n > 0 => out.extend_from_slice(&buf[..n]),
            other => panic!("GET {path}: no complete head ({other:?}): {:?}", String::from_utf8_lossy(&out)),
        }
    }
    let text = String::from_utf8_lossy(&out).to_string();
    let head = text.split("\r\n\r\n").next().unwrap();
    let mut lines = head.lines();
    let status = lines.next().unwrap_or("").to_string();
    let headers = lines.filter_map(|l| l.split_once(':')).map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string())).collect();
    (status, headers)
}

fn bridge_status_reply() -> String {
    json!({
        "rig": "hostile", "now_us": unix_now_us(),
        // A stray port (no SOU): shown in #ports, path and state from the network.
        "ports": [{"path": "<img src=x onerror=\"window.pwned=1;document.title='pwned'\">", "state": "<script>window.pwned=2</script>"}],
        "sous": [{"sou": "N0", "sensors": [{"node": "N0_0", "clipped_acc": "<img src=x onerror=\"window.pwned=3\">", "clipped_gyr": 1, "mag_disturbance": true}]}],
    })
    .to_string()
}

fn unix_now_us() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_micros() as u64
}

fn wildcard_recorder_reply() -> String {
    r#"{"ok":true,"recorder":"*","recording":true,"session":"x","annotations":"<img src=x onerror=\"window.pwned=4\">"}"#.to_string()
}

fn rec2_reply() -> String {
    json!({"ok": true, "recorder": "rec2", "recording": true, "session": "<svg onload=\"window.pwned=5\">",
        "start_us": unix_now_us() - 3_000_000, "annotations": "<img src=x onerror=\"window.pwned=6\">",
        "streams": [{"received": "<b>7</b>"}]})
    .to_string()
}

fn p1_reply() -> String {
    json!({"ok": true, "name": "p1", "output": "mocap/hostile", "frames": "<img src=x onerror=\"window.pwned=8\">", "calibrated": true})
        .to_string()
}

fn big_reply() -> String {
    format!("{{\"ok\":true,\"name\":\"big\",\"pad\":\"{}\"}}", "x".repeat(300_000))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn studio_shows_hostile_status_replies_as_text_in_a_real_browser() {
    if no_chromium("studio_shows_hostile_status_replies_as_text_in_a_real_browser") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (session, loc) = loopback_session().await;
    let rig = "hostile";
    let prefix = keys::rig_prefix(rig);
    // The hostile node answers before the studio starts, so the studio's first poll finds it.
    let (_b, bridge_seen) = hostile(&session, keys::bridge_status(rig), Some(bridge_status_reply)).await;
    let (_w, _) = hostile(&session, keys::recorder_status(rig, "evil"), Some(wildcard_recorder_reply)).await;
    let (_r, _) = hostile(&session, keys::recorder_status(rig, "rec2"), Some(rec2_reply)).await;
    let (_p, _) = hostile(&session, keys::processor_status(&prefix, "p1"), Some(p1_reply)).await;
    let (_g, _) = hostile(&session, keys::processor_status(&prefix, "big"), Some(big_reply)).await;
    // A recorder that never answered status: no command may ever reach it (nor a wildcard key).
    let (_v, victim) = hostile(&session, keys::recorder_control(rig, "victim"), None).await;

    let http = unused_port();
    let listen = format!("127.0.0.1:{http}");
    let studio = Proc::start(
        "mocap-studio",
        &["--rig", rig, "--listen", &listen, "--connect", &loc, "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting"],
        d,
    );
    let up = eventually(Duration::from_secs(30), || async move { http_get(http, "/healthz").await.filter(|b| b.contains("ok")) }).await;
    assert!(up.is_some(), "mocap-studio never answered /healthz: {}", studio.stderr_text());

    let (_browser, mut cdp) = open_browser(&format!("http://127.0.0.1:{http}/")).await;
    cdp.until("the studio connected", "window.studio && window.studio.state.connected", Duration::from_secs(30)).await;
    // The panel with every hostile reply in it: the stray port, N0's sensor, rec2, p1 and the refusals.
    let ready = "(() => { const t = (id) => document.getElementById(id).textContent; \
        return t('recorders').includes('rec2') && t('processors').includes('p1') && t('ports').includes('port ') \
        && t('malformed').includes('recorder/*/status') && t('malformed').includes('more than') \
        && !!document.querySelector('tr.sensor[data-node=\"N0_0\"] .fusion') \
        && document.querySelector('tr.sensor[data-node=\"N0_0\"] .fusion').textContent.includes('clipped'); })()";
    let shown = Instant::now();
    let r =
        tokio::time::timeout(Duration::from_secs(60), cdp.until("the hostile replies in the panel", ready, Duration::from_secs(50))).await;
    if r.is_err() {
        let p = cdp.eval("JSON.stringify(window.studio.panel())").await;
        panic!("the page never showed the hostile replies; the last panel: {p}\nstudio: {}", studio.stderr_text());
    }
    println!("the panel showed the hostile replies {:?} after the page connected", shown.elapsed());
    assert!(!bridge_seen.lock().unwrap().is_empty());
    // Give any injected handler its chance: an <img src=x> fails to load asynchronously, and
    // several panels (10 Hz, polls 1 Hz) replace the DOM meanwhile.
    tokio::time::sleep(Duration::from_secs(3)).await;

    // 1. No script ran.
    let v = cdp.eval("JSON.stringify({pwned: window.pwned === undefined ? null : window.pwned, title: document.title})").await;
    let v: Value = serde_json::from_str(v.as_str().unwrap()).unwrap();
    assert_eq!(v["pwned"], Value::Null, "a payload from a status reply ran as script: window.pwned = {}", v["pwned"]);
    assert_eq!(v["title"], "mocap-studio", "a payload from a status reply changed the title");

    // 2. The text is shown as text, not markup.
    let ports = cdp.eval("document.getElementById('ports').textContent").await;
    let ports = ports.as_str().unwrap().to_string();
    assert!(
        ports.contains("port <img src=x onerror=\"window.pwned=1;document.title='pwned'\">: ?"),
        "the stray port's path is not shown as text (the unknown state as ?): {ports:?}"
    );
    assert!(!ports.contains("<script>"), "an unknown port state was shown: {ports:?}");
    assert_eq!(cdp.eval("document.querySelector('#ports img') === null && document.querySelectorAll('#ports *').length === document.querySelectorAll('#ports > div').length").await, true,
        "#ports holds elements other than its text lines: {}", cdp.eval("document.getElementById('ports').innerHTML").await);
    // The page's own body has one module script and canvases; nothing else may appear.
    let foreign = cdp.eval("[...document.querySelectorAll('body img, body svg, body iframe, body object, body embed, body script:not([type=module]):not([type=importmap])')].map(e => e.outerHTML)").await;
    assert_eq!(foreign, json!([]), "markup from a status reply became elements");
    let scripts = cdp.eval("[...document.querySelectorAll('script')].map(s => s.type + ':' + (s.getAttribute('src') || 'inline'))").await;
    assert_eq!(scripts, json!(["importmap:inline", "module:app.js"]), "scripts in the page");
    let html = cdp.eval("document.body.innerHTML").await;
    let html = html.as_str().unwrap();
    for m in ["<img", "<svg", "<script>window", "<b>7"] {
        // Text nodes serialise `<` as `&lt;`: a raw `<img` means markup got in.
        assert!(!html.contains(m), "{m} in the page's markup");
    }
    assert!(html.contains("&lt;img src=x onerror="), "the stray port's path is not in the page as escaped text");
    let fusion = cdp.eval("document.querySelector('tr.sensor[data-node=\"N0_0\"] .fusion').textContent").await;
    assert!(
        fusion.as_str().unwrap().contains("mag disturbed") && fusion.as_str().unwrap().contains("clipped acc 0 gyr 1"),
        "N0_0: the hostile clipped_acc is dropped, the numbers kept: {fusion}"
    );
    let procs = cdp.eval("document.getElementById('processors').textContent").await;
    assert!(procs.as_str().unwrap().contains("p1 → mocap/hostile (the pose shown): calibrated, – frames"), "{procs}");
    assert!(!procs.as_str().unwrap().contains("big"), "the oversized processor is shown: {procs}");

    // 3. The refusals are listed as text, naming the key they came on.
    let malformed = cdp.eval("[...document.querySelectorAll('#malformed > div')].map(e => e.textContent)").await;
    let malformed: Vec<String> = malformed.as_array().unwrap().iter().map(|m| m.as_str().unwrap().to_string()).collect();
    println!("#malformed: {malformed:#?}");
    let wild = format!("malformed status from {}: ", keys::recorder_status(rig, "*"));
    assert!(
        malformed.iter().any(|m| m.starts_with(&wild) && m.contains("recorder \"*\"")),
        "the wildcard recorder is not listed as malformed: {malformed:#?}"
    );
    let big = format!("malformed status from {}: ", keys::processor_status(&prefix, "*"));
    assert!(
        malformed.iter().any(|m| m.starts_with(&big) && m.contains("more than")),
        "the oversized reply is not listed as malformed: {malformed:#?}"
    );
    assert!(malformed.iter().all(|m| !m.contains("<img") && !m.contains("pwned")), "a refusal quotes the hostile payload: {malformed:#?}");
    assert_eq!(
        cdp.eval("document.querySelectorAll('#malformed *').length === document.querySelectorAll('#malformed > div.bad').length").await,
        true
    );

    // 4. One recorder, rec2, its hostile fields dropped.
    let recs = cdp.eval("[...document.querySelectorAll('#recorders .rec')].map(e => [e.dataset.recorder, e.textContent])").await;
    assert_eq!(recs.as_array().unwrap().len(), 1, "{recs}");
    assert_eq!(recs[0][0], "rec2", "{recs}");
    let row = recs[0][1].as_str().unwrap();
    assert!(row.starts_with("rec2 ● REC ") && row.contains("received 0") && row.contains("marks 0"), "{row:?}");
    assert!(!row.contains('*') && !row.contains('<') && !row.contains("svg"), "{row:?}");
    assert_eq!(cdp.eval("[...document.querySelectorAll('#recorders *')].every(e => ['DIV', 'B', 'SPAN'].includes(e.tagName))").await, true);

    // The screenshot shows the refusals and the stray port (below the unit table).
    cdp.eval("document.getElementById('malformed').scrollIntoView({block: 'center'})").await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let shot = cdp.call("Page.captureScreenshot", json!({"format": "png"})).await;
    let png = base64_decode(shot["data"].as_str().unwrap());
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let path = artefact("studio-hostile.png");
    std::fs::write(&path, &png).unwrap();
    println!("screenshot: {} ({} bytes)", path.display(), png.len());

    // 5. Mark and Stop, clicked: sent to rec2's exact control key only (nobody serves it).
    cdp.until(
        "Mark enabled (rec2 says it records)",
        "!document.getElementById('rec-mark').disabled && !document.getElementById('rec-stop').disabled",
        Duration::from_secs(10),
    )
    .await;
    // Real clicks land where the element is on screen: bring the controls back into view.
    cdp.eval("document.getElementById('recording').scrollIntoView({block: 'center'})").await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    cdp.click("#mark-text").await;
    cdp.call("Input.insertText", json!({"text": "<img src=x onerror=\"window.pwned=9\">"})).await;
    cdp.click("#rec-mark").await;
    let exact = keys::recorder_control(rig, "rec2");
    for cmd in ["record_mark", "record_stop"] {
        if cmd == "record_stop" {
            cdp.click("#rec-stop").await;
        }
        let r = cdp
            .until(&format!("the {cmd} reply"), &format!("window.studio.replies.find(r => r.cmd === '{cmd}')"), Duration::from_secs(20))
            .await;
        assert_eq!(r["ok"], false, "nobody serves {exact}: {r}");
        let e = r["error"].as_str().unwrap_or("");
        assert!(e.contains("no answer") && e.contains(&exact), "{cmd}: {r}");
        assert!(!e.contains('*') && !e.contains("victim") && !e.contains("evil"), "{cmd} went elsewhere: {r}");
        assert_eq!(r["replies"], json!([]), "{r}");
    }
    assert_eq!(cdp.eval("window.studio.replies.length").await, 2);
    // The victim: no command reached it (the studio's own status fallback, `status` on
    // recorder/*/control, is asked only when no recorder answers its status key; counted apart).
    tokio::time::sleep(Duration::from_secs(1)).await;
    let seen = victim.lock().unwrap().clone();
    let commands: Vec<&String> = seen.iter().filter(|p| p.as_str() != "status").collect();
    assert!(commands.is_empty(), "commands reached {}: {commands:?}", keys::recorder_control(rig, "victim"));
    println!("{} received {} queries (status fallback polls only)", keys::recorder_control(rig, "victim"), seen.len());
    let v = cdp.eval("JSON.stringify({pwned: window.pwned === undefined ? null : window.pwned, title: document.title})").await;
    assert_eq!(v, json!(r#"{"pwned":null,"title":"mocap-studio"}"#), "after the clicks");
    let log = cdp.eval("document.getElementById('log').textContent").await;
    assert!(log.as_str().unwrap().contains("record_mark @hostile: no answer"), "{log}");

    // 6. The headers, on the page and on a refusal.
    for p in ["/", "/app.js", "/no-such-page"] {
        let (status, h) = http_head(http, p).await;
        let csp = h.get("content-security-policy").unwrap_or_else(|| panic!("GET {p} ({status}): no CSP: {h:?}"));
        assert!(!csp.contains("unsafe-inline") && !csp.contains("unsafe-eval") && csp.contains("script-src 'self'"), "GET {p}: {csp}");
        assert!(csp.contains("frame-ancestors 'none'"), "GET {p}: {csp}");
        assert_eq!(h.get("x-frame-options").map(String::as_str), Some("DENY"), "GET {p} ({status}): {h:?}");
        assert_eq!(h.get("x-content-type-options").map(String::as_str), Some("nosniff"), "GET {p}: {h:?}");
        if p == "/" {
            assert!(status.contains(" 200 "), "GET /: {status}");
        }
    }
    let stderr = studio.stderr_text();
    assert!(!stderr.contains("panicked"), "the studio panicked: {stderr}");
}
