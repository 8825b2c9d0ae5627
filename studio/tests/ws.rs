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
    let (studio_session, publisher) = zenoh_pair().await;
    let listen = "127.0.0.1:0".parse().unwrap();
    let config = StudioConfig::new(listen, token.map(str::to_string), Some(rig.to_string()), Body::table1());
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
                format: WIRE_VERSION, sou: "N1".into(), epoch: 5, seq, t_us: 1_000_000 + seq * 20_000, device: None,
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
