//! The studio in-process on a loopback Zenoh network, driven by real WebSocket clients and fed by a
//! real Zenoh publisher of the documented payloads.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use futures::{SinkExt, StreamExt};
use mocap_body::Body;
use mocap_studio::StudioConfig;
use mocap_wire::{encode, keys, PoseFrame, PoseJoint, WIRE_VERSION};
use serde_json::Value;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::http::HeaderValue;
use tokio_tungstenite::tungstenite::Message;
use tokio_util::sync::CancellationToken;

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn zenoh_pair() -> (zenoh::Session, zenoh::Session) {
    let mut c = zenoh::Config::default();
    c.insert_json5("listen/endpoints", "[\"tcp/127.0.0.1:0\"]").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let a = zenoh::open(c).await.unwrap();
    let loc = a.info().locators().await.into_iter().next().unwrap().to_string();
    let mut c = zenoh::Config::default();
    c.insert_json5("connect/endpoints", &format!("[\"{loc}\"]")).unwrap();
    c.insert_json5("listen/endpoints", "[\"tcp/127.0.0.1:0\"]").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let b = zenoh::open(c).await.unwrap();
    (a, b)
}

struct Studio {
    addr: SocketAddr,
    token: Option<String>,
    publisher: zenoh::Session,
    stop: CancellationToken,
}

impl Drop for Studio {
    fn drop(&mut self) {
        self.stop.cancel();
    }
}

async fn studio(rig: &str, token: Option<&str>) -> Studio {
    studio_with(rig, token, |_| {}).await
}

/// A studio whose configuration `tweak` adjusts (limits, TLS, …) before it starts.
async fn studio_with(rig: &str, token: Option<&str>, tweak: impl FnOnce(&mut StudioConfig)) -> Studio {
    let (studio_session, publisher) = zenoh_pair().await;
    let listen = "127.0.0.1:0".parse().unwrap();
    let mut config = StudioConfig::new(listen, token.map(str::to_string), Some(rig.to_string()), Body::table1());
    tweak(&mut config);
    let stop = CancellationToken::new();
    let running = mocap_studio::start(config, studio_session, stop.clone()).await.unwrap();
    Studio { addr: running.addr, token: token.map(str::to_string), publisher, stop }
}

async fn connect(s: &Studio, query: &str, headers: &[(&str, &str)]) -> Result<Ws, String> {
    let mut req = format!("ws://{}/ws{query}", s.addr).into_client_request().unwrap();
    for (k, v) in headers {
        let name = tokio_tungstenite::tungstenite::http::HeaderName::from_bytes(k.as_bytes()).unwrap();
        req.headers_mut().insert(name, HeaderValue::from_str(v).unwrap());
    }
    match tokio_tungstenite::connect_async(req).await {
        Ok((ws, _)) => Ok(ws),
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => Err(format!("{}", r.status().as_u16())),
        Err(e) => Err(e.to_string()),
    }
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

/// Waits for the first message of `kind`.
async fn until(ws: &mut Ws, kind: &str, within: Duration) -> Option<Value> {
    let deadline = Instant::now() + within;
    while Instant::now() < deadline {
        let m = next_json(ws, deadline - Instant::now()).await?;
        if m["type"] == kind {
            return Some(m);
        }
    }
    None
}

fn frame(seq: u64) -> PoseFrame {
    let body = Body::table1();
    let joints = body
        .nodes()
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let a = 0.01 * seq as f64 + i as f64 * 0.1;
            PoseJoint { node: n.id.clone(), q: [(a / 2.0).cos(), 0.0, (a / 2.0).sin(), 0.0] }
        })
        .collect();
    PoseFrame { format: WIRE_VERSION, epoch: 1, seq, t_us: 1_000_000 + seq * 5000, joints }
}

/// Publishes frames 0.. at `hz` until `stop`; returns how many.
fn publish(session: zenoh::Session, rig: &str, hz: f64, stop: CancellationToken) -> tokio::task::JoinHandle<u64> {
    let key = keys::pose(rig);
    tokio::spawn(async move {
        let p = session.declare_publisher(key).await.unwrap();
        let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / hz));
        let mut seq = 0;
        while !stop.is_cancelled() {
            tick.tick().await;
            p.put(encode(&frame(seq))).await.unwrap();
            seq += 1;
        }
        seq
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_arrive_throttled_and_equal_to_the_published_pose() {
    let s = studio("ws1", None).await;
    let mut ws = connect(&s, "", &[]).await.unwrap();
    let hello = until(&mut ws, "hello", Duration::from_secs(5)).await.expect("hello");
    assert_eq!(hello["rig"], "ws1");
    assert_eq!(hello["body"]["nodes"].as_array().unwrap().len(), 12);
    assert_eq!(hello["body"]["nodes"][0]["id"], "N0_0");
    let stop = CancellationToken::new();
    let pub_task = publish(s.publisher.clone(), "ws1", 200.0, stop.clone());
    // Let the route settle, then count over a fixed window.
    until(&mut ws, "pose", Duration::from_secs(10)).await.expect("a first pose frame");
    let t0 = Instant::now();
    let (mut poses, mut panels) = (Vec::new(), Vec::new());
    while t0.elapsed() < Duration::from_secs(3) {
        let Some(m) = next_json(&mut ws, Duration::from_secs(1)).await else { break };
        match m["type"].as_str() {
            Some("pose") => poses.push((Instant::now(), m)),
            Some("panel") => panels.push(Instant::now()),
            _ => {}
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    stop.cancel();
    let published = pub_task.await.unwrap();
    assert!(published > 400, "published {published}");
    let rate = poses.len() as f64 / secs;
    println!("pose frames {} in {secs:.2} s = {rate:.1}/s (input 200 Hz); panels {}", poses.len(), panels.len());
    assert!(poses.len() as f64 <= 60.0 * secs + 2.0, "{} pose frames in {secs:.2} s: more than 60 Hz", poses.len());
    assert!(rate > 35.0, "only {rate:.1} pose frames/s");
    assert!(panels.len() as f64 <= 10.0 * secs + 2.0, "{} panels in {secs:.2} s", panels.len());
    assert!(panels.len() >= 15, "{} panels", panels.len());
    // Every frame is the published one with that seq, joint for joint (an independent rebuild).
    for (_, m) in &poses {
        let want = frame(m["seq"].as_u64().unwrap());
        assert_eq!(m["source"], "pose");
        assert_eq!(m["t_us"].as_u64().unwrap(), want.t_us);
        let joints = m["joints"].as_array().unwrap();
        assert_eq!(joints.len(), want.joints.len());
        for (j, w) in joints.iter().zip(&want.joints) {
            assert_eq!(j["node"], w.node.as_str());
            let q: Vec<f64> = j["q"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
            // serde_json's default float parsing may be one ulp off the shortest form it wrote.
            assert!(q.iter().zip(&w.q).all(|(a, b)| (a - b).abs() < 1e-15), "{q:?} vs {:?}", w.q);
        }
    }
    // Frames go forward, and the studio sends the newest: consecutive frames skip about 200/60.
    let seqs: Vec<u64> = poses.iter().map(|(_, m)| m["seq"].as_u64().unwrap()).collect();
    assert!(seqs.windows(2).all(|w| w[1] > w[0]), "{seqs:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_messages_get_clear_errors_and_the_connection_survives() {
    let s = studio("ws2", None).await;
    let mut ws = connect(&s, "", &[]).await.unwrap();
    until(&mut ws, "hello", Duration::from_secs(5)).await.expect("hello");
    let cases: &[(&str, &str)] = &[
        ("not json at all", "not JSON"),
        ("[1,2,3]", "JSON object"),
        (r#"{"id":5,"cmd":"launch_rocket"}"#, "unknown command \"launch_rocket\""),
        (r#"{"id":6,"cmd":"tpose","seconds":"soon"}"#, "bad \"tpose\""),
        (r#"{"id":7,"cmd":"reset","sou":"../../etc"}"#, "SOU id"),
        (r#"{"id":8,"cmd":"select","rig":"nowhere"}"#, "no rig \"nowhere\""),
        (r#"{"id":9,"cmd":"record_start","session":"x","rig":"a*b"}"#, "rig"),
    ];
    for (text, want) in cases {
        ws.send(Message::Text((*text).into())).await.unwrap();
        let m = until(&mut ws, "error", Duration::from_secs(5)).await.unwrap_or_else(|| panic!("no error for {text}"));
        let e = m["error"].as_str().unwrap();
        assert!(e.contains(want), "{text} → {e}");
    }
    let big = format!(r#"{{"cmd":"ping","t":1,"pad":"{}"}}"#, "x".repeat(10_000));
    ws.send(Message::Text(big.into())).await.unwrap();
    let m = until(&mut ws, "error", Duration::from_secs(5)).await.expect("oversized");
    assert!(m["error"].as_str().unwrap().contains("longer than 4096"), "{m}");
    ws.send(Message::Binary(vec![1, 2, 3].into())).await.unwrap();
    let m = until(&mut ws, "error", Duration::from_secs(5)).await.expect("binary");
    assert!(m["error"].as_str().unwrap().contains("binary"), "{m}");
    // A command to a rig with no recorder: a reply that says so, not a silence.
    ws.send(Message::Text(r#"{"id":11,"cmd":"record_stop"}"#.into())).await.unwrap();
    let m = until(&mut ws, "reply", Duration::from_secs(10)).await.expect("reply");
    assert_eq!(m["id"], 11);
    assert_eq!(m["ok"], false);
    assert!(m["error"].as_str().unwrap().contains("no recorder"), "{m}");
    // Still alive.
    ws.send(Message::Text(r#"{"id":12,"cmd":"ping","t":42}"#.into())).await.unwrap();
    let m = until(&mut ws, "pong", Duration::from_secs(5)).await.expect("pong after the garbage");
    assert_eq!(m["t"], 42.0);
    // Past the transport's own limit the connection is dropped (it cannot resync), the studio lives.
    let huge = "y".repeat(200_000);
    let _ = ws.send(Message::Text(huge.into())).await;
    let mut closed = false;
    for _ in 0..50 {
        match tokio::time::timeout(Duration::from_secs(5), ws.next()).await {
            Ok(Some(Ok(Message::Close(_)))) | Ok(None) | Ok(Some(Err(_))) => {
                closed = true;
                break;
            }
            Ok(Some(Ok(_))) => continue,
            Err(_) => break,
        }
    }
    assert!(closed, "a 200 kB message did not end the connection");
    let mut again = connect(&s, "", &[]).await.expect("the studio still accepts browsers");
    assert!(until(&mut again, "hello", Duration::from_secs(5)).await.is_some());
}

async fn http_get(addr: SocketAddr, path: &str, headers: &[(&str, &str)]) -> (u16, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut c = tokio::net::TcpStream::connect(addr).await.unwrap();
    let mut req = format!("GET {path} HTTP/1.1\r\nConnection: close\r\n");
    if !headers.iter().any(|(k, _)| k.eq_ignore_ascii_case("host")) {
        req += &format!("Host: {addr}\r\n");
    }
    for (k, v) in headers {
        req += &format!("{k}: {v}\r\n");
    }
    req += "\r\n";
    c.write_all(req.as_bytes()).await.unwrap();
    let mut out = Vec::new();
    c.read_to_end(&mut out).await.unwrap();
    let text = String::from_utf8_lossy(&out).to_string();
    let code = text.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    (code, text)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_token_origin_and_host_are_checked() {
    let token = "9f3b1c7e42d8a06b5e1f9c3d7a2b8e40";
    let s = studio("ws3", Some(token)).await;
    assert_eq!(s.token.as_deref(), Some(token));
    let a = s.addr;
    assert_eq!(http_get(a, "/healthz", &[]).await.0, 200);
    let (code, text) = http_get(a, "/", &[]).await;
    assert_eq!(code, 401);
    assert!(text.contains("access token"), "{text}");
    assert_eq!(http_get(a, "/?token=9f3b1c7e42d8a06b5e1f9c3d7a2b8e41", &[]).await.0, 401);
    // The token in the URL is taken into a cookie and out of the address bar (issue 24).
    let (code, text) = http_get(a, &format!("/?token={token}&rig=ws3"), &[]).await;
    assert_eq!(code, 303, "{text}");
    assert!(text.to_ascii_lowercase().contains("location: /?rig=ws3\r\n"), "{text}");
    let cookie = text
        .lines()
        .find_map(|l| l.strip_prefix("set-cookie: ").or_else(|| l.strip_prefix("Set-Cookie: ")))
        .expect("the page sets its cookie")
        .to_string();
    assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"), "{cookie}");
    let pair = cookie.split(';').next().unwrap().to_string();
    assert_eq!(http_get(a, "/app.js", &[("Cookie", &pair)]).await.0, 200);
    assert_eq!(http_get(a, "/vendor/three/three.module.js", &[]).await.0, 401);
    let (code, text) = http_get(a, "/vendor/three/three.core.js", &[("Cookie", &pair)]).await;
    assert_eq!(code, 200);
    assert!(text.to_ascii_lowercase().contains("content-type: text/javascript"), "{}", &text[..300]);

    assert_eq!(connect(&s, "", &[]).await.unwrap_err(), "401");
    assert_eq!(connect(&s, "?token=wrong-token-wrong-token", &[]).await.unwrap_err(), "401");
    let origin = format!("http://{a}");
    let mut ok = connect(&s, &format!("?token={token}"), &[("Origin", &origin)]).await.expect("token in the URL");
    assert!(until(&mut ok, "hello", Duration::from_secs(5)).await.is_some());
    let mut ok = connect(&s, "", &[("Cookie", &pair), ("Origin", &origin)]).await.expect("the cookie");
    assert!(until(&mut ok, "hello", Duration::from_secs(5)).await.is_some());
    assert_eq!(connect(&s, &format!("?token={token}"), &[("Origin", "http://evil.example")]).await.unwrap_err(), "403");
    assert_eq!(connect(&s, "", &[("Cookie", &pair), ("Origin", "null")]).await.unwrap_err(), "403");

    // Without a token (loopback only) the Host must be a loopback name.
    let open = studio("ws3b", None).await;
    assert_eq!(http_get(open.addr, "/", &[]).await.0, 200);
    assert_eq!(http_get(open.addr, "/", &[("Host", "localhost:8080")]).await.0, 200);
    assert_eq!(http_get(open.addr, "/", &[("Host", "rebound.example:8080")]).await.0, 403);
    assert_eq!(connect(&open, "", &[("Origin", "http://evil.example")]).await.unwrap_err(), "403");

    // A non-loopback address without a token does not start.
    let (z, _) = zenoh_pair().await;
    let c = StudioConfig::new("0.0.0.0:0".parse().unwrap(), None, None, Body::table1());
    let e = mocap_studio::start(c, z, CancellationToken::new()).await.err().expect("refused").to_string();
    assert!(e.contains("needs an access token"), "{e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_browser_that_never_reads_slows_no_one() {
    let s = studio("ws4", None).await;
    // The stalled browser: a tiny receive buffer and no reads after the handshake.
    let sock = tokio::net::TcpSocket::new_v4().unwrap();
    sock.set_recv_buffer_size(2048).unwrap();
    let tcp = sock.connect(s.addr).await.unwrap();
    let req = format!("ws://{}/ws", s.addr).into_client_request().unwrap();
    let (_stalled, _) = tokio_tungstenite::client_async(req, tcp).await.unwrap();
    let stop = CancellationToken::new();
    let pub_task = publish(s.publisher.clone(), "ws4", 200.0, stop.clone());
    let mut ws = connect(&s, "", &[]).await.unwrap();
    until(&mut ws, "pose", Duration::from_secs(10)).await.expect("frames");
    // Let the stalled one fill its buffers.
    tokio::time::sleep(Duration::from_secs(2)).await;
    while tokio::time::timeout(Duration::from_millis(5), ws.next()).await.is_ok() {}
    let t0 = Instant::now();
    let mut n = 0;
    let mut latest = 0;
    while t0.elapsed() < Duration::from_secs(3) {
        if let Some(m) = next_json(&mut ws, Duration::from_secs(1)).await {
            if m["type"] == "pose" {
                n += 1;
                latest = m["seq"].as_u64().unwrap();
            }
        }
    }
    stop.cancel();
    let published = pub_task.await.unwrap();
    let rate = n as f64 / t0.elapsed().as_secs_f64();
    println!("reading browser: {rate:.1} frames/s beside a stalled one; last seq {latest} of {published}");
    assert!(rate > 35.0, "{rate:.1} frames/s with a stalled browser connected");
    // It sees the present, not a backlog: its last frame is among the newest published.
    assert!(published - latest < 100, "last seen {latest}, published {published}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_processor_the_units_own_orientations_and_the_panel_follow_the_samples() {
    use mocap_wire::{Orientation, SouSample};
    let s = studio("ws5", None).await;
    let mut ws = connect(&s, "", &[]).await.unwrap();
    until(&mut ws, "hello", Duration::from_secs(5)).await.expect("hello");
    let token = s.publisher.liveliness().declare_token(keys::alive("ws5", "N1")).await.unwrap();
    let stop = CancellationToken::new();
    let (p, st) = (s.publisher.clone(), stop.clone());
    // 50 samples/s of N1 turning about z at 90°/s; sensor 1 missing; seq 10..20 never sent (a gap).
    let task = tokio::spawn(async move {
        let pubr = p.declare_publisher(keys::sou("ws5", "N1")).await.unwrap();
        let mut tick = tokio::time::interval(Duration::from_millis(20));
        let mut seq = 0u64;
        while !st.is_cancelled() {
            tick.tick().await;
            let a = (90.0f64 * 0.02 * seq as f64).to_radians();
            let sample = SouSample {
                format: WIRE_VERSION,
                sou: "N1".into(),
                epoch: 5,
                seq,
                t_us: 1_000_000 + seq * 20_000,
                device: None,
                nodes: [Some(Orientation::Quat { w: (a / 2.0).cos(), x: 0.0, y: 0.0, z: (a / 2.0).sin() }), None],
            };
            if !(10..20).contains(&seq) {
                pubr.put(encode(&sample)).await.unwrap();
            }
            seq += 1;
        }
    });
    let f = until(&mut ws, "pose", Duration::from_secs(10)).await.expect("frames from the units' own orientations");
    assert_eq!(f["source"], "sou");
    let j = f["joints"].as_array().unwrap();
    assert_eq!(j.len(), 1, "only N1_0 has an orientation: {f}");
    assert_eq!(j[0]["node"], "N1_0");
    let q: Vec<f64> = j[0]["q"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert!((q[0] * q[0] + q[3] * q[3] - 1.0).abs() < 1e-9 && q[1] == 0.0 && q[2] == 0.0, "{q:?}");
    // After 7 s: a steady 50/s, the gap counted, online by its token, moving at ~90°/s.
    tokio::time::sleep(Duration::from_secs(7)).await;
    // What queued up while we slept is old: skip to a panel built after 6 s of samples.
    let p = wait_panel(&mut ws, |p| p["units"].as_array().unwrap().iter().any(|u| u["sou"] == "N1" && u["received"].as_u64() >= Some(290)))
        .await
        .expect("a panel after 6 s of samples");
    let u = p["units"].as_array().unwrap().iter().find(|u| u["sou"] == "N1").cloned().expect("N1 row");
    assert_eq!(p["view"]["source"], "sou", "{}", p["view"]);
    assert_eq!(u["alive"], true, "{u}");
    assert!((u["rate"].as_f64().unwrap() - 50.0).abs() < 6.0, "{u}");
    assert_eq!((u["gaps"].as_u64(), u["lost"].as_u64()), (Some(1), Some(10)), "{u}");
    assert_eq!(u["rate_hist"].as_array().unwrap().len(), 60);
    assert_eq!(u["sensors"][0]["moving"], true, "{u}");
    let speed = u["sensors"][0]["speed_dps"].as_f64().unwrap();
    assert!((speed - 90.0).abs() < 10.0, "{speed} °/s");
    assert_eq!(u["sensors"][1]["present"], false);
    assert_eq!(p["expected"], 6, "the body's six units");
    assert_eq!(p["online"], 1);
    // The token goes: the row goes offline and counts the drop.
    token.undeclare().await.unwrap();
    let p = wait_panel(&mut ws, |p| p["online"] == 0).await.expect("N1 offline after its token went");
    let u = p["units"].as_array().unwrap().iter().find(|u| u["sou"] == "N1").cloned().unwrap();
    assert_eq!((u["alive"].clone(), u["drops"].clone()), (Value::Bool(false), Value::from(1)));
    stop.cancel();
    task.await.unwrap();
}

async fn wait_panel(ws: &mut Ws, f: impl Fn(&Value) -> bool) -> Option<Value> {
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        let m = until(ws, "panel", deadline - Instant::now()).await?;
        if f(&m) {
            return Some(m);
        }
    }
    None
}

/// The bridge status JSON as docs/wire.md documents it (with the raw units' `sensors`), answered by
/// a queryable on the documented key: the panel carries its rejections, port and fusion state.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_panel_shows_the_bridge_status_and_the_raw_units_fusion_state() {
    let s = studio("ws6", None).await;
    let status = serde_json::json!({
        "rig": "ws6", "epoch": 1797268986600460u64, "uptime_s": 6.0, "now_us": mocap_studio::hub::unix_us(),
        "ports": [
            {"path": "/dev/ttyUSB0", "state": "open", "sou": "N3", "opens": 2, "accepted": 149, "diagnostics": 5,
             "rejected": {"field_count": 1, "bad_checksum": 4}, "rejected_total": 5, "last_line_us": 1, "last_error": null,
             "last_diagnostic": "calibration done"},
            {"path": "/dev/ttyUSB9", "state": "no_valid_data", "sou": null, "opens": 1, "accepted": 0, "diagnostics": 0,
             "rejected": {"not_text": 12}, "rejected_total": 12, "last_line_us": null, "last_error": null, "last_diagnostic": null}
        ],
        "sous": [{"sou": "N3", "port": "/dev/ttyUSB0", "next_seq": 150, "lines_per_s": 200.0, "last_line_us": 1,
                  "device_seq_gaps": 2, "history": [0, 149],
                  "sensors": [{"node": "N3_0", "frame_hz": 200.0, "mag_hz": 100.0, "rest": true, "bias_dps": [0.1, -0.2, 0.05],
                               "mag_disturbance": false, "clipped_acc": 0, "clipped_gyr": 3}]}],
        "published": 896, "publish_overflow": 0, "log_errors": 0
    });
    let q = s.publisher.declare_queryable(keys::bridge_status("ws6")).await.unwrap();
    let server = tokio::spawn(async move {
        while let Ok(query) = q.recv_async().await {
            let mut st = status.clone();
            st["now_us"] = serde_json::json!(mocap_studio::hub::unix_us());
            let _ = query.reply(query.key_expr().clone(), st.to_string()).await;
        }
    });
    let mut ws = connect(&s, "", &[]).await.unwrap();
    let p = wait_panel(&mut ws, |p| !p["bridge"].is_null()).await.expect("a panel with the bridge status");
    assert_eq!(p["bridge"]["published"], 896);
    assert!(p["clock_offset_ms"].as_f64().unwrap().abs() < 50.0, "{p}");
    let u = p["units"].as_array().unwrap().iter().find(|u| u["sou"] == "N3").cloned().unwrap();
    assert_eq!(u["port"]["rejected"]["bad_checksum"], 4);
    assert_eq!(u["port"]["opens"], 2);
    assert_eq!(u["bridge"]["device_seq_gaps"], 2);
    assert_eq!(u["sensors"][0]["fusion"]["rest"], true);
    assert_eq!(u["sensors"][0]["fusion"]["clipped_gyr"], 3);
    assert!(u["sensors"][1]["fusion"].is_null(), "{u}");
    assert_eq!(p["ports"][0]["path"], "/dev/ttyUSB9", "the port without a unit is listed: {}", p["ports"]);
    server.abort();
}

/// A page that asks for flow control gets at most its window of unacknowledged messages, and after
/// a stall the newest frame, not a backlog.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flow_control_holds_a_slow_page_to_its_window_and_then_sends_the_newest() {
    let s = studio("ws7", None).await;
    let stop = CancellationToken::new();
    let pub_task = publish(s.publisher.clone(), "ws7", 200.0, stop.clone());
    let mut ws = connect(&s, "", &[]).await.unwrap();
    // Count every message of this connection (the hello included), as a page does.
    let mut received: u64 = 0;
    loop {
        let m = next_json(&mut ws, Duration::from_secs(10)).await.expect("frames");
        received += 1;
        if m["type"] == "pose" {
            break;
        }
    }
    ws.send(Message::Text(r#"{"cmd":"flow","window":4}"#.into())).await.unwrap();
    while let Some(_m) = next_json(&mut ws, Duration::from_millis(700)).await {
        received += 1;
    }
    // Blocked now: nothing more comes while we do not acknowledge.
    assert!(next_json(&mut ws, Duration::from_secs(2)).await.is_none(), "messages beyond the window");
    ws.send(Message::Text(format!(r#"{{"cmd":"ack","n":{received}}}"#).into())).await.unwrap();
    let m = until(&mut ws, "pose", Duration::from_secs(5)).await.expect("frames after the ack");
    stop.cancel();
    let published = pub_task.await.unwrap();
    let seq = m["seq"].as_u64().unwrap();
    assert!(published - seq < 40, "after a 2.7 s stall the first frame is {seq}, published up to {published}: a backlog");
    let e = {
        ws.send(Message::Text(r#"{"cmd":"flow","window":0}"#.into())).await.unwrap();
        until(&mut ws, "error", Duration::from_secs(5)).await
    };
    assert!(e.is_some_and(|e| e["error"].as_str().unwrap().contains("1–256")));
}

// ---- Issue 24: hostile peers on the network, hostile clients at the port. ----

/// The headers every response must carry, whatever it is.
fn assert_security_headers(what: &str, response: &str) {
    let head = response.split("\r\n\r\n").next().unwrap_or("").to_ascii_lowercase();
    let header = |name: &str| head.lines().find_map(|l| l.strip_prefix(&format!("{name}: ")).map(str::to_string));
    let csp = header("content-security-policy").unwrap_or_else(|| panic!("{what}: no CSP in\n{head}"));
    assert!(!csp.contains("unsafe-inline") && !csp.contains("unsafe-eval"), "{what}: {csp}");
    assert!(
        csp.contains("script-src 'self'") && csp.contains("frame-ancestors 'none'") && csp.contains("default-src 'none'"),
        "{what}: {csp}"
    );
    assert_eq!(header("x-frame-options").as_deref(), Some("deny"), "{what}");
    assert_eq!(header("referrer-policy").as_deref(), Some("no-referrer"), "{what}");
    assert_eq!(header("x-content-type-options").as_deref(), Some("nosniff"), "{what}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_response_carries_the_security_headers_and_healthz_checks_the_host() {
    let token = "e7c2a94f0b3d5816af2c9e7b4d1a3f60";
    let s = studio("ws8", Some(token)).await;
    let a = s.addr;
    type Case<'a> = (&'a str, String, Vec<(&'a str, &'a str)>, u16);
    let cases: Vec<Case> = vec![
        ("healthz", "/healthz".into(), vec![], 200),
        ("healthz from a rebinding page", "/healthz".into(), vec![("Host", "rebound.example:8080")], 403),
        ("page without token", "/".into(), vec![], 401),
        ("page with token", format!("/?token={token}"), vec![], 303),
        ("stats with token", format!("/stats?token={token}"), vec![], 200),
        ("script with token", format!("/app.js?token={token}"), vec![], 303),
        ("no such page", format!("/nothing?token={token}"), vec![], 303),
        ("ws without upgrade", format!("/ws?token={token}"), vec![], 400),
        ("ws from another site", format!("/ws?token={token}"), vec![("Origin", "http://evil.example")], 403),
    ];
    for (what, path, headers, code) in cases {
        let (got, text) = http_get(a, &path, &headers).await;
        assert_eq!(got, code, "{what}: {text}");
        assert_security_headers(what, &text);
    }
    let (_, text) = http_get(a, &format!("/?token={token}"), &[]).await;
    let pair = text.lines().find_map(|l| l.strip_prefix("set-cookie: ")).unwrap().split(';').next().unwrap().to_string();
    for path in ["/", "/app.js", "/vendor/three/three.module.js", "/nothing"] {
        let (code, text) = http_get(a, path, &[("Cookie", &pair)]).await;
        assert!(code == 200 || (path == "/nothing" && code == 404), "{path}: {code}");
        assert_security_headers(path, &text);
    }
    // Without a token (loopback only), /healthz needs a loopback Host like every route.
    let open = studio("ws8b", None).await;
    assert_eq!(http_get(open.addr, "/healthz", &[]).await.0, 200);
    let (code, text) = http_get(open.addr, "/healthz", &[("Host", "rebound.example:8080")]).await;
    assert_eq!(code, 403, "{text}");
    assert_security_headers("open healthz refused", &text);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_tokens_are_throttled_per_address_and_the_right_one_then_waits_too() {
    let token = "5b8e1d3f9a2c7e40b6d4f1a8c3e9b270";
    let s = studio_with("ws9", Some(token), |c| {
        c.limits.wrong_token_burst = 4.0;
        c.limits.wrong_token_every = Duration::from_secs(2);
    })
    .await;
    let a = s.addr;
    for i in 0..4 {
        assert_eq!(http_get(a, &format!("/?token=guess{i:027}xyz"), &[]).await.0, 401, "guess {i}");
    }
    // The allowance is spent: 429, whatever is sent — the right token too (else guessing goes on at full speed).
    let (code, text) = http_get(a, "/?token=another-guess-000000000", &[]).await;
    assert_eq!(code, 429, "{text}");
    assert!(text.to_ascii_lowercase().contains("retry-after:"), "{text}");
    assert_eq!(http_get(a, &format!("/?token={token}"), &[]).await.0, 429);
    let mut many = 0;
    for _ in 0..200 {
        many += (http_get(a, "/?token=flood-flood-flood-flood", &[]).await.0 == 429) as u32;
    }
    assert_eq!(many, 200, "a flood of guesses is refused before any is compared");
    // Another address is not affected by this one's guesses.
    let (code, _) = http_get_from("127.0.0.2", a, &format!("/?token={token}"), &[]).await;
    assert_eq!(code, 303, "127.0.0.2 was not the guesser");
    // One more try per 2 s refills: the right token works again.
    tokio::time::sleep(Duration::from_millis(2200)).await;
    assert_eq!(http_get(a, &format!("/?token={token}"), &[]).await.0, 303);
}

/// `http_get` from a chosen loopback source address (each 127.x address counts as another host).
async fn http_get_from(src: &str, addr: SocketAddr, path: &str, headers: &[(&str, &str)]) -> (u16, String) {
    let sock = tokio::net::TcpSocket::new_v4().unwrap();
    sock.bind(format!("{src}:0").parse().unwrap()).unwrap();
    get_over(sock.connect(addr).await.unwrap(), &addr.to_string(), path, headers).await
}

/// A hostile node: a queryable on `key` answering every query with `body`; counts the queries.
async fn answer(
    session: &zenoh::Session,
    key: String,
    body: String,
) -> (zenoh::query::Queryable<()>, std::sync::Arc<std::sync::atomic::AtomicU32>) {
    let n = std::sync::Arc::new(std::sync::atomic::AtomicU32::new(0));
    let n2 = n.clone();
    let q = session
        .declare_queryable(key)
        .callback(move |query| {
            n2.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            let body = body.clone();
            // Replies on the query's key, as the real nodes do.
            tokio::spawn(async move {
                let _ = query.reply(query.key_expr().clone(), body).await;
            });
        })
        .await
        .unwrap();
    (q, n)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_status_replies_are_parsed_bounded_and_never_steer_a_command() {
    let rig = "ws10";
    let s = studio(rig, None).await;
    let z = &s.publisher;
    let now = mocap_studio::hub::unix_us();
    let bridge = serde_json::json!({
        "rig": rig, "now_us": now, "uptime_s": "<b>1</b>", "published": 5,
        "ports": [{"path": "<img src=x onerror=alert(1)>", "state": "<script>alert(2)</script>", "opens": 1,
                   "rejected": {"<i>x</i>": 3, "bad_checksum": 2}},
                  {"path": "/dev/ttyUSB0", "state": "open", "sou": "N0", "last_error": "x".repeat(5000)}],
        "sous": [{"sou": "N0", "lines_per_s": 26.0, "sensors": [{"node": "N0_0", "clipped_acc": "<img src=x onerror=alert(3)>", "clipped_gyr": 2}]},
                 {"sou": "*"}, {"sou": "<svg onload=alert(4)>"}],
    });
    let _b = answer(z, keys::bridge_status(rig), bridge.to_string()).await;
    let _wild = answer(z, keys::recorder_status(rig, "evil"), r#"{"ok":true,"recorder":"*","recording":true}"#.into()).await;
    let _liar = answer(z, keys::recorder_status(rig, "liar"), r#"{"ok":true,"recorder":"victim","recording":true}"#.into()).await;
    let _rec2 = answer(
        z,
        keys::recorder_status(rig, "rec2"),
        serde_json::json!({"ok": true, "recorder": "rec2", "recording": true,
        "session": "<svg onload=alert(5)>", "start_us": now, "annotations": "<img src=x onerror=alert(6)>",
        "streams": [{"received": "<b>7</b>", "lost": 1}, {"received": 10}]})
        .to_string(),
    )
    .await;
    let _bad = answer(z, keys::processor_status(&keys::rig_prefix(rig), "broken"), "<html>not json".into()).await;
    let _big = answer(
        z,
        keys::processor_status(&keys::rig_prefix(rig), "big"),
        format!("{{\"name\":\"big\",\"pad\":\"{}\"}}", "x".repeat(300_000)),
    )
    .await;
    let _p1 = answer(
        z,
        keys::processor_status(&keys::rig_prefix(rig), "p1"),
        serde_json::json!({"ok": true, "name": "p1",
        "output": keys::rig_prefix(rig), "frames": "<img src=x onerror=alert(8)>", "calibrated": true})
        .to_string(),
    )
    .await;
    // Recorders that never answered status, and a wildcard server: none may ever get a command.
    let (_v, victim) = answer(z, keys::recorder_control(rig, "victim"), r#"{"ok":true}"#.into()).await;
    let (_e, evil_control) = answer(z, keys::recorder_control(rig, "evil"), r#"{"ok":true}"#.into()).await;

    let mut ws = connect(&s, "", &[]).await.unwrap();
    until(&mut ws, "hello", Duration::from_secs(5)).await.expect("hello");
    let p = wait_panel(&mut ws, |p| {
        p["recorders"].as_array().is_some_and(|r| !r.is_empty())
            && p["processors"].as_array().is_some_and(|r| !r.is_empty())
            && p["malformed"].as_array().is_some_and(|m| m.len() >= 4)
            && !p["bridge"].is_null()
    })
    .await
    .expect("a panel with the hostile replies");
    // Numbers, flags, ids and states hold no markup: every hostile one was dropped. Free text (a
    // port's path) is kept as text, for the page to show as text; nothing else of the payloads is.
    let mut forwarded = p.clone();
    forwarded.as_object_mut().unwrap().remove("malformed");
    let text = forwarded.to_string();
    for n in 2..=8 {
        assert!(!text.contains(&format!("alert({n})")), "payload {n} forwarded: {text}");
    }
    assert!(!text.contains("<b>") && !text.contains("<svg") && !text.contains("<script"), "{text}");
    assert_eq!(p["recorders"].as_array().unwrap().len(), 1, "{}", p["recorders"]);
    let r = &p["recorders"][0];
    assert_eq!(r["name"], "rec2");
    assert_eq!((r["session"].clone(), r["annotations"].clone()), (Value::Null, Value::Null));
    assert_eq!((r["received"].as_u64(), r["lost"].as_u64()), (Some(10), Some(1)));
    assert_eq!(p["processors"].as_array().unwrap().len(), 1, "{}", p["processors"]);
    assert_eq!(p["processors"][0]["name"], "p1");
    assert_eq!(p["processors"][0]["frames"], Value::Null);
    assert_eq!(p["processors"][0]["publishes_pose"], true);
    let stray = &p["ports"][0];
    assert_eq!(stray["state"], Value::Null, "an unknown port state is dropped");
    assert_eq!(stray["path"], "<img src=x onerror=alert(1)>", "free text is kept as text");
    assert_eq!(stray["rejected"], serde_json::json!({"bad_checksum": 2}));
    assert_eq!(p["bridge"]["uptime_s"], Value::Null);
    assert_eq!(p["bridge"]["published"], 5);
    let units = p["units"].as_array().unwrap();
    assert!(!units.iter().any(|u| u["sou"] == "*" || u["sou"].as_str().unwrap().contains('<')), "{units:?}");
    let n0 = units.iter().find(|u| u["sou"] == "N0").unwrap();
    assert_eq!(n0["port"]["last_error"], Value::Null, "a 5000-character text is dropped");
    assert_eq!(n0["sensors"][0]["fusion"]["clipped_acc"], Value::Null);
    assert_eq!(n0["sensors"][0]["fusion"]["clipped_gyr"], 2);
    let malformed: Vec<String> = p["malformed"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| format!("{}: {}", m["key"].as_str().unwrap(), m["error"].as_str().unwrap()))
        .collect();
    let has = |what: &str| malformed.iter().any(|m| m.contains(what));
    assert!(has("recorder \"*\""), "{malformed:#?}");
    assert!(has("names \"victim\", but nothing answers on mocap/ws10/recorder/victim/status"), "{malformed:#?}");
    assert!(has("not JSON"), "{malformed:#?}");
    assert!(has("more than"), "{malformed:#?}");
    assert!(malformed.iter().all(|m| m.chars().count() < 600), "{malformed:#?}");

    // Commands go to the exact keys of the names that passed, never to a wildcard, never to a liar.
    for (i, cmd) in [r#"{"cmd":"record_mark","text":"hello"}"#, r#"{"cmd":"record_stop"}"#].iter().enumerate() {
        let msg = cmd.replacen('{', &format!("{{\"id\":{},", 100 + i), 1);
        ws.send(Message::Text(msg.into())).await.unwrap();
        let m = wait_for_reply(&mut ws, 100 + i as u64).await.expect("reply");
        assert_eq!(m["ok"], false, "{m}");
        assert!(m["error"].as_str().unwrap().contains(&keys::recorder_control(rig, "rec2")), "{m}");
    }
    assert_eq!(victim.load(std::sync::atomic::Ordering::SeqCst), 0, "a command reached a recorder named only by a liar");
    assert_eq!(evil_control.load(std::sync::atomic::Ordering::SeqCst), 0, "a command reached the node that answered as \"*\"");

    // Two nodes answering one exact control key: the command is reported failed, naming the key.
    let dup = answer(z, keys::recorder_control(rig, "rec2"), r#"{"ok":true,"session":"a"}"#.into()).await;
    let dup2 = answer(z, keys::recorder_control(rig, "rec2"), r#"{"ok":true,"session":"b"}"#.into()).await;
    // Declarations reach the studio's session asynchronously.
    tokio::time::sleep(Duration::from_millis(500)).await;
    ws.send(Message::Text(r#"{"id":200,"cmd":"record_stop","recorder":"rec2"}"#.into())).await.unwrap();
    let m = wait_for_reply(&mut ws, 200).await.expect("reply");
    assert_eq!(m["ok"], false, "{m}");
    let e = m["error"].as_str().unwrap();
    assert!(e.contains("2 nodes answer mocap/ws10/recorder/rec2/control") && e.contains("one name, one node"), "{e}");
    assert_eq!(m["replies"].as_array().unwrap().len(), 2);
    drop((dup, dup2));
}

async fn wait_for_reply(ws: &mut Ws, id: u64) -> Option<Value> {
    wait_for_replies(ws, &[id]).await.remove(&id)
}

/// The replies to `ids`, in whatever order they come (refusals come at once, answers later).
async fn wait_for_replies(ws: &mut Ws, ids: &[u64]) -> std::collections::HashMap<u64, Value> {
    let mut got = std::collections::HashMap::new();
    let deadline = Instant::now() + Duration::from_secs(15);
    while got.len() < ids.len() && Instant::now() < deadline {
        let Some(m) = next_json(ws, deadline - Instant::now()).await else { break };
        if let Some(id) = m["id"].as_u64().filter(|id| (m["type"] == "reply" || m["type"] == "error") && ids.contains(id)) {
            got.insert(id, m);
        }
    }
    got
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn commands_are_rate_limited_and_drastic_ones_once_a_second() {
    let s = studio("ws11", None).await;
    let mut ws = connect(&s, "", &[]).await.unwrap();
    until(&mut ws, "hello", Duration::from_secs(5)).await.expect("hello");
    // reset all twice in a row: the second is refused, saying why; a second later it is allowed.
    ws.send(Message::Text(r#"{"id":1,"cmd":"reset","sou":"all"}"#.into())).await.unwrap();
    ws.send(Message::Text(r#"{"id":2,"cmd":"reset","sou":"all"}"#.into())).await.unwrap();
    let mut r = wait_for_replies(&mut ws, &[1, 2]).await;
    let second = r.remove(&2).expect("reply 2");
    assert!(second["error"].as_str().unwrap().contains("reset all: at most once per 1s"), "{second}");
    let first = r.remove(&1).expect("reply 1");
    assert!(!first["error"].as_str().unwrap_or("").contains("at most once"), "{first}");
    tokio::time::sleep(Duration::from_millis(1100)).await;
    ws.send(Message::Text(r#"{"id":3,"cmd":"reset","sou":"all"}"#.into())).await.unwrap();
    let third = wait_for_reply(&mut ws, 3).await.expect("reply 3");
    assert!(!third["error"].as_str().unwrap_or("").contains("at most once"), "{third}");
    // A burst of commands: the first ones run (a bounded burst), the rest are refused at once.
    for id in 10..40u64 {
        ws.send(Message::Text(format!(r#"{{"id":{id},"cmd":"record_stop"}}"#).into())).await.unwrap();
    }
    let mut limited = 0;
    let mut ran = 0;
    let ids: Vec<u64> = (10..40).collect();
    let mut r = wait_for_replies(&mut ws, &ids).await;
    for id in ids {
        let m = r.remove(&id).unwrap_or_else(|| panic!("no reply {id}"));
        let e = m["error"].as_str().unwrap_or("");
        if e.contains("too many commands") {
            limited += 1;
        } else {
            // Run, or refused by the in-flight limit (4 waiting per page), which also holds.
            assert!(e.contains("no recorder") || e.contains("already waiting"), "{m}");
            ran += 1;
        }
    }
    println!("of 30 commands at once: {ran} ran, {limited} refused by the rate limit");
    assert!((4..=10).contains(&ran), "{ran} ran");
    assert!(limited >= 20, "{limited} refused");
    // A flood of messages of any kind is refused too, with one error a second, not one per message.
    for _ in 0..3000 {
        ws.send(Message::Text(r#"{"cmd":"ping","t":1}"#.into())).await.unwrap();
    }
    let mut pongs = 0;
    let mut floods = 0;
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(3) {
        let Some(m) = next_json(&mut ws, Duration::from_millis(500)).await else { continue };
        match m["type"].as_str() {
            Some("pong") => pongs += 1,
            Some("error") if m["error"].as_str().unwrap().contains("too many messages") => floods += 1,
            _ => {}
        }
    }
    let (_, stats) = http_get(s.addr, "/stats", &[]).await;
    let stats: Value = serde_json::from_str(stats.split("\r\n\r\n").nth(1).unwrap()).unwrap();
    let refused = stats["refused"]["messages"].as_u64().unwrap();
    println!("of 3000 pings at once: {pongs} answered, {refused} refused by the message rate, {floods} flood errors seen");
    assert!(pongs <= 700, "{pongs} pongs");
    assert!(refused >= 1500, "{refused} refused");
    // One error a second at most (it shares the page's bounded reply queue, so it may be dropped).
    assert!(floods <= 4, "{floods} flood errors");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_clients_and_connection_floods_are_refused_while_a_normal_client_works() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let s = studio_with("ws12", None, |c| {
        c.limits.header_read_timeout = Duration::from_secs(1);
        c.limits.max_connections_per_addr = 20;
        c.limits.max_websockets_per_addr = 3;
        c.limits.idle_timeout = Duration::from_secs(3);
    })
    .await;
    let a = s.addr;
    // The normal browser, from 127.0.0.1.
    let mut ws = connect(&s, "", &[]).await.unwrap();
    until(&mut ws, "hello", Duration::from_secs(5)).await.expect("hello");
    // 40 half-sent requests from 127.0.0.2: 20 admitted, 20 closed at once; the admitted ones are
    // closed when their header has not arrived within the timeout.
    let mut half = Vec::new();
    for _ in 0..40 {
        let sock = tokio::net::TcpSocket::new_v4().unwrap();
        sock.bind("127.0.0.2:0".parse().unwrap()).unwrap();
        let mut c = sock.connect(a).await.unwrap();
        let _ = c.write_all(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ").await;
        half.push(c);
    }
    let t0 = Instant::now();
    // Meanwhile the normal client is served.
    assert_eq!(http_get(a, "/healthz", &[]).await.0, 200);
    ws.send(Message::Text(r#"{"id":1,"cmd":"ping","t":7}"#.into())).await.unwrap();
    assert!(until(&mut ws, "pong", Duration::from_secs(5)).await.is_some());
    let mut closed_at = Vec::new();
    for mut c in half {
        let mut buf = [0u8; 256];
        let r = tokio::time::timeout(Duration::from_secs(10), c.read(&mut buf)).await;
        assert!(matches!(r, Ok(Ok(_)) | Ok(Err(_))), "a half-sent request was still open after 10 s");
        closed_at.push(t0.elapsed());
    }
    closed_at.sort();
    println!("40 half-sent requests closed after {:?} … {:?}", closed_at[0], closed_at[39]);
    assert!(closed_at[39] < Duration::from_secs(4), "{:?}", closed_at[39]);
    // WebSockets per address are capped too; over the cap the upgrade gets 503.
    let mut held = Vec::new();
    for _ in 0..2 {
        held.push(connect(&s, "", &[]).await.expect("under the cap"));
    }
    assert_eq!(connect(&s, "", &[]).await.unwrap_err(), "503");
    drop(held);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut again = connect(&s, "", &[]).await.expect("a WebSocket slot came free");
    assert!(until(&mut again, "hello", Duration::from_secs(5)).await.is_some());
    // A browser that sends nothing (not even the page's pings) is closed after the idle timeout.
    let t1 = Instant::now();
    let mut idle_closed = false;
    while t1.elapsed() < Duration::from_secs(8) {
        match tokio::time::timeout(Duration::from_secs(1), again.next()).await {
            Ok(Some(Ok(Message::Close(_)))) | Ok(None) | Ok(Some(Err(_))) => {
                idle_closed = true;
                break;
            }
            _ => {}
        }
    }
    assert!(idle_closed, "an idle WebSocket stayed open");
    assert!(t1.elapsed() >= Duration::from_secs(2), "closed before its idle timeout: {:?}", t1.elapsed());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rigs_exist_only_while_a_bridge_announces_them() {
    let s = studio_with("ws13", None, |c| c.rig_expire = Duration::from_secs(2)).await;
    let z = &s.publisher;
    let mut ws = connect(&s, "", &[]).await.unwrap();
    until(&mut ws, "hello", Duration::from_secs(5)).await.expect("hello");
    // A publisher alone does not make a rig.
    let p = z.declare_publisher(keys::pose("phantom")).await.unwrap();
    for seq in 0..20 {
        p.put(encode(&frame(seq))).await.unwrap();
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let panel = wait_panel(&mut ws, |_| true).await.unwrap();
    assert_eq!(panel["rigs"], serde_json::json!(["ws13"]), "{}", panel["rigs"]);
    // A unit's liveliness token announces its rig; when it goes, the rig expires.
    let token = z.liveliness().declare_token(keys::alive("phantom", "N1")).await.unwrap();
    let panel = wait_panel(&mut ws, |p| p["rigs"].as_array().unwrap().len() == 2).await.expect("the rig appeared");
    assert_eq!(panel["rigs"], serde_json::json!(["phantom", "ws13"]));
    token.undeclare().await.unwrap();
    let t0 = Instant::now();
    wait_panel(&mut ws, |p| p["rigs"].as_array().unwrap().len() == 1).await.expect("the rig expired");
    assert!(t0.elapsed() >= Duration::from_millis(1500), "expired after {:?}, before its 2 s", t0.elapsed());
    // A bridge's status reply announces a rig too (found by the discovery query).
    let _b = answer(z, keys::bridge_status("quiet"), serde_json::json!({"rig": "quiet", "now_us": 1}).to_string()).await;
    let _liar = answer(z, keys::bridge_status("liar"), serde_json::json!({"rig": "quiet2"}).to_string()).await;
    let panel = wait_panel(&mut ws, |p| p["rigs"].as_array().unwrap().iter().any(|r| r == "quiet")).await.expect("discovered");
    assert!(!panel["rigs"].as_array().unwrap().iter().any(|r| r == "quiet2" || r == "liar"), "{}", panel["rigs"]);
    // Samples whose SOU is not their key's, or no id, are dropped.
    let sou = z.declare_publisher(keys::sou("ws13", "N4")).await.unwrap();
    let sample = |id: &str| mocap_wire::SouSample {
        format: WIRE_VERSION,
        sou: id.into(),
        epoch: 1,
        seq: 1,
        t_us: 1,
        device: None,
        nodes: [Some(mocap_wire::Orientation::Quat { w: 1.0, x: 0.0, y: 0.0, z: 0.0 }), None],
    };
    sou.put(encode(&sample("N5"))).await.unwrap();
    let panel = wait_panel(&mut ws, |p| p["undecodable"].as_u64() >= Some(1)).await.expect("counted as undecodable");
    assert!(!panel["units"].as_array().unwrap().iter().any(|u| u["sou"] == "N5" && u["seen"] == true), "{}", panel["units"]);
}

/// One HTTP/1.1 GET over any stream (plain or TLS); the whole response as text.
async fn get_over<S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin>(
    mut io: S,
    host: &str,
    path: &str,
    headers: &[(&str, &str)],
) -> (u16, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut req = format!("GET {path} HTTP/1.1\r\nConnection: close\r\nHost: {host}\r\n");
    for (k, v) in headers {
        req += &format!("{k}: {v}\r\n");
    }
    req += "\r\n";
    io.write_all(req.as_bytes()).await.unwrap();
    let mut out = Vec::new();
    let _ = io.read_to_end(&mut out).await;
    let text = String::from_utf8_lossy(&out).to_string();
    (text.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0), text)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn https_with_a_real_certificate() {
    use tokio_rustls::rustls;
    if std::process::Command::new("openssl").arg("version").output().is_err() {
        println!("SKIP https_with_a_real_certificate: no openssl to make the certificates (apt-get install openssl)");
        return;
    }
    // The certificates deploy/zenoh/make-certs.sh makes for the secure Zenoh profile (a CA and one
    // certificate per node, naming localhost and 127.0.0.1).
    let dir = std::env::temp_dir().join(format!("studio-tls-{}", std::process::id()));
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/zenoh/make-certs.sh");
    let out = std::process::Command::new("bash").arg(script).arg(&dir).arg("studio").output().unwrap();
    assert!(out.status.success(), "make-certs.sh: {}", String::from_utf8_lossy(&out.stderr));
    let token = "c41e9a7d3b2f8065e1d7c9a3b5f2e804";
    let files = mocap_studio::TlsFiles { cert: dir.join("studio.pem"), key: dir.join("studio.key") };
    let s = studio_with("ws14", Some(token), |c| c.tls = Some(files.clone())).await;
    let host = format!("localhost:{}", s.addr.port());

    #[allow(deprecated)]
    let provider = std::sync::Arc::new(rustls::crypto::ring::default_provider());
    let client = |roots: rustls::RootCertStore| {
        let c = rustls::ClientConfig::builder_with_provider(provider.clone())
            .with_safe_default_protocol_versions()
            .unwrap()
            .with_root_certificates(roots)
            .with_no_client_auth();
        tokio_rustls::TlsConnector::from(std::sync::Arc::new(c))
    };
    let mut roots = rustls::RootCertStore::empty();
    use rustls::pki_types::pem::PemObject;
    for c in rustls::pki_types::CertificateDer::pem_file_iter(dir.join("ca.pem")).unwrap() {
        roots.add(c.unwrap()).unwrap();
    }
    let trusted = client(roots);
    let tls = |c: tokio_rustls::TlsConnector| async move {
        let tcp = tokio::net::TcpStream::connect(s.addr).await.unwrap();
        c.connect(rustls::pki_types::ServerName::try_from("localhost").unwrap(), tcp).await
    };
    let (code, text) = get_over(tls(trusted.clone()).await.expect("TLS handshake"), &host, "/healthz", &[]).await;
    assert_eq!(code, 200, "{text}");
    assert_security_headers("healthz over TLS", &text);
    // The token's cookie is __Host- scoped and Secure under HTTPS.
    let (code, text) = get_over(tls(trusted.clone()).await.unwrap(), &host, &format!("/?token={token}"), &[]).await;
    assert_eq!(code, 303, "{text}");
    let cookie = text.lines().find_map(|l| l.strip_prefix("set-cookie: ")).expect("a cookie").to_string();
    assert!(cookie.starts_with(&format!("__Host-mocap_studio_{}=", s.addr.port())) && cookie.contains("; Secure"), "{cookie}");
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict") && cookie.contains("Path=/") && !cookie.contains("Domain"),
        "{cookie}"
    );
    let pair = cookie.split(';').next().unwrap().to_string();
    let (code, _) = get_over(tls(trusted.clone()).await.unwrap(), &host, "/app.js", &[("Cookie", &pair)]).await;
    assert_eq!(code, 200);
    // A WebSocket over TLS (wss) with the cookie and the https Origin.
    let mut req = format!("wss://{host}/ws").into_client_request().unwrap();
    req.headers_mut().insert("cookie", HeaderValue::from_str(&pair).unwrap());
    req.headers_mut().insert("origin", HeaderValue::from_str(&format!("https://{host}")).unwrap());
    let (mut ws, _) = tokio_tungstenite::client_async(req, tls(trusted.clone()).await.unwrap()).await.expect("wss");
    let hello = loop {
        match ws.next().await {
            Some(Ok(Message::Text(t))) => break serde_json::from_str::<Value>(t.as_str()).unwrap(),
            Some(Ok(_)) => continue,
            other => panic!("no hello over wss: {other:?}"),
        }
    };
    assert_eq!(hello["type"], "hello");
    assert_eq!(hello["rig"], "ws14");
    // A client that does not trust the CA fails the handshake; plain HTTP gets no HTTP answer.
    assert!(tls(client(rustls::RootCertStore::empty())).await.is_err());
    let (code, _) = http_get(s.addr, "/healthz", &[]).await;
    assert_eq!(code, 0, "plain HTTP answered on the HTTPS port");
    // A key that is not the certificate's is refused at start, naming the files.
    let other = dir.join("other");
    let out = std::process::Command::new("bash").arg(script).arg(&other).arg("other").output().unwrap();
    assert!(out.status.success());
    let (z, _) = zenoh_pair().await;
    let mut c = StudioConfig::new("127.0.0.1:0".parse().unwrap(), None, None, Body::table1());
    c.tls = Some(mocap_studio::TlsFiles { cert: dir.join("studio.pem"), key: other.join("other.key") });
    let e = mocap_studio::start(c, z.clone(), CancellationToken::new()).await.err().expect("refused").to_string();
    assert!(e.contains("--tls-cert/--tls-key"), "{e}");
    let mut c = StudioConfig::new("127.0.0.1:0".parse().unwrap(), None, None, Body::table1());
    c.tls = Some(mocap_studio::TlsFiles { cert: dir.join("missing.pem"), key: other.join("other.key") });
    let e = mocap_studio::start(c, z, CancellationToken::new()).await.err().expect("refused").to_string();
    assert!(e.contains("--tls-cert") && e.contains("missing.pem"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
