//! The Foxglove live view (`serve --foxglove`): a WebSocket client speaking the Foxglove
//! subprotocol (tokio-tungstenite, the SDK server's own WebSocket library) gets the
//! recording's channels advertised, subscribes, and receives every control tick of a
//! mission; with a token, a viewer without it is refused, no other port of the process
//! serves the view, a page of another site is refused, idle connections cannot take the
//! viewers' places; beyond loopback without a token the server does not start.

mod common;

use std::collections::HashMap;
use std::time::Duration;

use common::{http, Serve};
use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::{self, Message};

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// The subprotocol of Foxglove's SDK server (it refuses a connection offering none).
const SUBPROTOCOL: &str = "foxglove.sdk.v1";

/// `ws://…/` from the server's "Foxglove live view at" line.
fn live_url(serve: &mut Serve) -> String {
    loop {
        let line = serve.next_line();
        assert!(!line.is_empty(), "serve ended without a Foxglove line");
        if let Some(u) = line.split_whitespace().find(|w| w.starts_with("ws://")) {
            return u.to_string();
        }
    }
}

async fn connect(url: &str) -> Result<Ws, tungstenite::Error> {
    connect_with(url, &[]).await
}

/// [`connect`] with extra request headers (e.g. `Origin`), within 10 s.
async fn connect_with(
    url: &str,
    headers: &[(&'static str, &str)],
) -> Result<Ws, tungstenite::Error> {
    let mut req = url.into_client_request()?;
    req.headers_mut()
        .insert("sec-websocket-protocol", SUBPROTOCOL.parse().unwrap());
    for (k, v) in headers {
        req.headers_mut()
            .insert(*k, tungstenite::http::HeaderValue::from_str(v).unwrap());
    }
    tokio::time::timeout(
        Duration::from_secs(10),
        tokio_tungstenite::connect_async(req),
    )
    .await
    .map_err(|_| tungstenite::Error::ConnectionClosed)?
    .map(|(ws, _)| ws)
}

/// The HTTP status a refused connection got (0 when it was not refused with one).
fn refused_with(r: Result<Ws, tungstenite::Error>) -> u16 {
    match r {
        Err(tungstenite::Error::Http(resp)) => resp.status().as_u16(),
        Err(_) => 0,
        Ok(_) => 101,
    }
}

/// The TCP ports process `pid` listens on (from /proc: its socket inodes, then the
/// kernel's tables of TCP sockets).
fn listening_ports(pid: u32) -> Vec<u16> {
    let inodes: Vec<String> = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .flatten()
        .filter_map(|e| std::fs::read_link(e.path()).ok())
        .filter_map(|l| {
            let l = l.to_string_lossy().into_owned();
            l.strip_prefix("socket:[")
                .and_then(|r| r.strip_suffix(']'))
                .map(String::from)
        })
        .collect();
    let mut ports = Vec::new();
    for table in ["tcp", "tcp6"] {
        let text = std::fs::read_to_string(format!("/proc/{pid}/net/{table}")).unwrap_or_default();
        for line in text.lines().skip(1) {
            let f: Vec<&str> = line.split_whitespace().collect();
            // local_address, st (0A: LISTEN), inode.
            if f.len() > 9 && f[3] == "0A" && inodes.iter().any(|i| i == f[9]) {
                let port = f[1].rsplit(':').next().unwrap_or_default();
                ports.push(u16::from_str_radix(port, 16).unwrap());
            }
        }
    }
    ports.sort();
    ports.dedup();
    ports
}

/// The next message, with a deadline (a stalled server fails the test, not hangs it).
async fn next(ws: &mut Ws) -> Message {
    tokio::time::timeout(Duration::from_secs(30), ws.next())
        .await
        .expect("a message within 30 s")
        .expect("the connection open")
        .expect("a well-formed message")
}

/// Channel advertisements until every channel of `want` is known: topic → (id, schema name,
/// encoding).
async fn advertised(ws: &mut Ws, want: &[&str]) -> HashMap<String, (u64, String, String)> {
    let mut channels = HashMap::new();
    while !want.iter().all(|t| channels.contains_key(*t)) {
        if let Message::Text(t) = next(ws).await {
            let v: Value = serde_json::from_str(&t).unwrap();
            if v["op"] == "advertise" {
                for c in v["channels"].as_array().unwrap() {
                    channels.insert(
                        c["topic"].as_str().unwrap().to_string(),
                        (
                            c["id"].as_u64().unwrap(),
                            c["schemaName"].as_str().unwrap_or_default().to_string(),
                            c["encoding"].as_str().unwrap_or_default().to_string(),
                        ),
                    );
                }
            }
        }
    }
    channels
}

/// A binary message-data frame: (subscription id, log time ns, payload).
fn message_data(b: &[u8]) -> Option<(u32, u64, &[u8])> {
    (b.len() >= 13 && b[0] == 1).then(|| {
        (
            u32::from_le_bytes(b[1..5].try_into().unwrap()),
            u64::from_le_bytes(b[5..13].try_into().unwrap()),
            &b[13..],
        )
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_viewer_gets_the_channels_and_every_control_tick_of_a_mission() {
    let work = tempfile::tempdir().unwrap();
    let mut serve = Serve::start(work.path(), &["--foxglove", "127.0.0.1:0"]);
    let url = live_url(&mut serve);
    let mut ws = connect(&url).await.expect("the live view accepts a viewer");
    let want = [
        "/arena",
        "/scene",
        "/tf",
        "/log",
        "/drones/p1/pose",
        "/drones/evader/pose",
        "/dacoop/tick",
        "/dacoop/mission",
    ];
    let ch = advertised(&mut ws, &want).await;
    for (topic, schema) in [
        ("/arena", "foxglove.SceneUpdate"),
        ("/scene", "foxglove.SceneUpdate"),
        ("/tf", "foxglove.FrameTransforms"),
        ("/log", "foxglove.Log"),
        ("/drones/p1/pose", "foxglove.PoseInFrame"),
    ] {
        assert_eq!(ch[topic].1, schema, "{topic}");
        assert_eq!(ch[topic].2, "protobuf", "{topic}");
    }
    assert_eq!(ch["/dacoop/tick"].2, "json");

    let subs = [
        ("/scene", 1),
        ("/drones/p1/pose", 2),
        ("/dacoop/tick", 3),
        ("/dacoop/mission", 4),
    ];
    let subscriptions: Vec<Value> = subs
        .iter()
        .map(|(t, id)| json!({"id": id, "channelId": ch[*t].0}))
        .collect();
    ws.send(Message::text(
        json!({"op": "subscribe", "subscriptions": subscriptions}).to_string(),
    ))
    .await
    .unwrap();

    // Between missions: the fleet's poses.
    let mut poses = Vec::new();
    while poses.len() < 3 {
        if let Message::Binary(b) = next(&mut ws).await {
            if let Some((2, t, payload)) = message_data(&b) {
                assert!(!payload.is_empty());
                poses.push(t);
            }
        }
    }

    // A mission: every control tick, in order, a control period apart.
    let (st, m) = http(
        &serve.url,
        "POST",
        "/api/v1/missions",
        Some(r#"{"max_duration_s": 30, "policy": "apf"}"#),
    );
    assert_eq!(st, 201, "{m}");
    let id = m["id"].as_str().unwrap().to_string();
    let (st, _) = http(
        &serve.url,
        "POST",
        &format!("/api/v1/missions/{id}/start"),
        None,
    );
    assert_eq!(st, 202);
    let (mut ticks, mut scenes, mut pose_times) = (Vec::new(), 0, Vec::new());
    let mut header = None;
    while ticks.len() < 30 {
        let Message::Binary(b) = next(&mut ws).await else {
            continue;
        };
        let Some((sub, t, payload)) = message_data(&b) else {
            continue;
        };
        match sub {
            1 => scenes += usize::from(!ticks.is_empty()),
            2 => pose_times.push(t),
            3 => {
                let line: Value = serde_json::from_slice(payload).unwrap();
                assert_eq!(line["kind"], "tick");
                ticks.push((line["step"].as_u64().unwrap(), t));
            }
            4 => header = Some(serde_json::from_slice::<Value>(payload).unwrap()),
            other => panic!("a message for subscription {other}, never made"),
        }
    }
    let header = header.expect("the mission's header line, before its ticks");
    assert_eq!(header["kind"], "header");
    assert_eq!(header["id"], id.as_str());
    for w in ticks.windows(2) {
        assert_eq!(w[1].0, w[0].0 + 1, "a tick missed between {w:?}");
    }
    let mut gaps: Vec<u64> = ticks.windows(2).map(|w| w[1].1 - w[0].1).collect();
    gaps.sort();
    let median = gaps[gaps.len() / 2] as f64 / 1e9;
    assert!(
        (0.08..=0.12).contains(&median),
        "ticks are logged {median} s apart, the control period is 0.1 s"
    );
    assert!(
        scenes >= ticks.len() - 2,
        "{scenes} scenes for {} ticks",
        ticks.len()
    );
    assert!(
        pose_times.windows(2).all(|w| w[1] >= w[0]),
        "{pose_times:?}"
    );
    let (st, _) = http(
        &serve.url,
        "POST",
        &format!("/api/v1/missions/{id}/abort"),
        None,
    );
    assert_eq!(st, 202);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn beyond_loopback_a_viewer_needs_the_token() {
    let work = tempfile::tempdir().unwrap();
    // Beyond loopback (every address of the machine), as a lab would serve it.
    let mut serve = Serve::start(
        work.path(),
        &["--token", "s3cret", "--foxglove", "0.0.0.0:0"],
    );
    let url = live_url(&mut serve);
    assert!(url.starts_with("ws://0.0.0.0:"), "{url}");
    let url = url.replace("0.0.0.0", "127.0.0.1");
    for bad in [url.clone(), format!("{url}?token=wrong")] {
        match connect(&bad).await {
            Err(tungstenite::Error::Http(r)) => assert_eq!(r.status(), 401, "{bad}"),
            Err(e) => panic!("{bad}: refused with {e}, not 401"),
            Ok(_) => panic!("{bad}: a viewer without the token was let in"),
        }
    }
    let mut ws = connect(&format!("{url}?token=s3cret"))
        .await
        .expect("the token lets a viewer in");
    let ch = advertised(&mut ws, &["/scene"]).await;
    assert_eq!(ch["/scene"].1, "foxglove.SceneUpdate");
}

/// Issue 22, reproduction 8: with a token, the SDK's server listened on a loopback port of
/// its own behind the token check, reachable without a token (and from any web page in a
/// browser on the machine). Now the process has no port but the API's and the view's
/// that serves the view: every other port it listens on refuses a Foxglove viewer.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_other_port_of_the_process_serves_the_view_without_the_token() {
    let work = tempfile::tempdir().unwrap();
    let mut serve = Serve::start(
        work.path(),
        &["--token", "s3cret", "--foxglove", "127.0.0.1:0"],
    );
    let url = live_url(&mut serve);
    let front: u16 = url
        .trim_start_matches("ws://127.0.0.1:")
        .trim_end_matches('/')
        .parse()
        .unwrap();
    let api: u16 = serve.url.rsplit(':').next().unwrap().parse().unwrap();
    let ports = listening_ports(serve.pid());
    assert!(ports.contains(&front) && ports.contains(&api), "{ports:?}");
    for port in ports.into_iter().filter(|p| *p != front && *p != api) {
        let other = format!("ws://127.0.0.1:{port}/");
        let got = connect(&other).await;
        assert!(
            got.is_err(),
            "port {port} serves the live view without the token"
        );
    }
    assert_eq!(refused_with(connect(&url).await), 401);
}

/// Issue 22, reproduction 8: the SDK's server accepted any `Origin`, so a page of any site
/// open in the operator's browser could read the view. Now another site's page gets 403,
/// on loopback without a token too; this server's own origin and Foxglove's web app pass.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_page_of_another_site_cannot_open_the_view() {
    let work = tempfile::tempdir().unwrap();
    let mut serve = Serve::start(work.path(), &["--foxglove", "127.0.0.1:0"]);
    let url = live_url(&mut serve);
    let own = url.trim_end_matches('/').replace("ws://", "http://");
    for (origin, want) in [
        ("http://evil.example", 403),
        ("null", 403),
        (own.as_str(), 101),
        ("https://app.foxglove.dev", 101),
    ] {
        let got = refused_with(connect_with(&url, &[("origin", origin)]).await);
        assert_eq!(got, want, "Origin {origin}");
    }
    // DNS rebinding: a page whose name now points here still names itself in Host.
    let rebound = connect_with(&url, &[("host", "evil.example:8765")]).await;
    assert_eq!(refused_with(rebound), 403);
}

/// Issue 22, reproduction 8: 16 idle unauthenticated sockets took every viewer's place, so
/// the token holder got 503. Now only viewers that passed the checks take a place (16),
/// and a socket that sends no upgrade request is closed after a short timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_connections_cannot_take_the_viewers_places() {
    use tokio::io::AsyncReadExt;
    let work = tempfile::tempdir().unwrap();
    let mut serve = Serve::start(
        work.path(),
        &["--token", "s3cret", "--foxglove", "127.0.0.1:0"],
    );
    let url = live_url(&mut serve);
    let addr = url
        .trim_start_matches("ws://")
        .trim_end_matches('/')
        .to_string();
    let mut idle = Vec::new();
    for _ in 0..40 {
        idle.push(tokio::net::TcpStream::connect(&addr).await.unwrap());
    }
    let with_token = format!("{url}?token=s3cret");
    let mut viewers = Vec::new();
    for i in 0..16 {
        match connect(&with_token).await {
            Ok(ws) => viewers.push(ws),
            Err(e) => panic!("viewer {i} with the token was refused: {e}"),
        }
    }
    assert_eq!(
        refused_with(connect(&with_token).await),
        503,
        "16 viewers at most"
    );
    drop(viewers.pop());
    // The place is given back once the server has seen the close.
    let end = std::time::Instant::now() + Duration::from_secs(10);
    let again = loop {
        match connect(&with_token).await {
            Ok(ws) => break ws,
            Err(_) if std::time::Instant::now() < end => {
                tokio::time::sleep(Duration::from_millis(50)).await
            }
            Err(e) => panic!("the freed place was not given again: {e}"),
        }
    };
    drop(again);
    // The idle sockets were closed by the server (EOF or reset), within the timeout.
    let mut s = idle.pop().unwrap();
    let mut b = [0u8; 16];
    let r = tokio::time::timeout(Duration::from_secs(10), s.read(&mut b)).await;
    assert!(
        matches!(r, Ok(Ok(0)) | Ok(Err(_))),
        "an idle socket was not closed: {r:?}"
    );
}

#[test]
fn beyond_loopback_without_a_token_the_live_view_does_not_start() {
    let out = common::dacoop(&[
        "serve",
        "--sim",
        "--bind",
        "127.0.0.1:0",
        "--foxglove",
        "0.0.0.0:0",
    ]);
    assert!(!out.status.success());
    common::assert_one_line_error(&out, &["Foxglove", "0.0.0.0:0", "token"]);
}

#[test]
fn the_config_can_ask_for_the_live_view_and_is_held_to_the_same_rule() {
    let work = tempfile::tempdir().unwrap();
    let text = include_str!("../configs/default.toml").replace(
        "header_timeout_s = 10.0\n",
        "header_timeout_s = 10.0\nfoxglove = \"0.0.0.0:0\"\n",
    );
    assert!(text.contains("foxglove = \"0.0.0.0:0\""));
    let cfg = common::write(work.path(), "gw.toml", &text);
    let out = common::dacoop(&["serve", "--sim", "--bind", "127.0.0.1:0", "--config", &cfg]);
    assert!(!out.status.success());
    common::assert_one_line_error(&out, &["Foxglove", "0.0.0.0:0", "token"]);
}
