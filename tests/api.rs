//! The REST API and live stream (`src/server`), against a real gateway fleet connected to
//! the loopback simulated fleet. Requests go through the real router in process
//! (`tower::ServiceExt::oneshot`); `tests/api_http.rs` covers real sockets.

mod common;

use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::http::{header, Method, Request, StatusCode};
use axum::Router;
use http_body_util::BodyExt;
use serde_json::{json, Value};
use tower::ServiceExt;

use dacoop::arena::Arena;
use dacoop::gateway::config::GatewayConfig;
use dacoop::gateway::Fleet;
use dacoop::server::App;
use dacoop::sim::fleet::SimFleet;

struct Server {
    sim: SimFleet,
    app: Arc<App>,
    router: Router,
    _producer: tokio::task::JoinHandle<()>,
    _dir: tempfile::TempDir,
}

/// The address the in-process router answers to, as if it listened there; every request
/// names it in `Host`, as a client of a real server would.
const HOST: &str = "127.0.0.1:8080";

/// The built-in fleet (three pursuers, an evader drone) on the simulated fleet, and the
/// API over it.
async fn server(token: Option<&str>) -> Server {
    server_with(token, |_, _| {}).await
}

/// The same, with the config edited first (`edit` gets the server's temporary directory).
async fn server_with(
    token: Option<&str>,
    edit: impl FnOnce(&mut GatewayConfig, &std::path::Path),
) -> Server {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = GatewayConfig::builtin();
    cfg.recordings_dir = dir.path().join("rec");
    cfg.safety.setup_timeout_s = 20.0;
    edit(&mut cfg, dir.path());
    let arena = Arc::new(Arena::load(&cfg.arena).unwrap());
    let (sim, cfg) = dacoop::loopback::start(&cfg, &arena, true).await.unwrap();
    let fleet = Fleet::connect(&cfg).await.unwrap();
    let app = App::new(cfg, arena, fleet, token.map(String::from));
    app.listening_on(HOST.parse().unwrap());
    let producer = tokio::spawn(dacoop::server::live_producer(app.clone()));
    Server {
        sim,
        router: dacoop::server::router(app.clone()),
        app,
        _producer: producer,
        _dir: dir,
    }
}

struct Reply {
    status: StatusCode,
    content_type: String,
    body: Vec<u8>,
}

impl Reply {
    fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {:?}", String::from_utf8_lossy(&self.body)))
    }
    /// A JSON error with this status and code, whose message mentions `needle`.
    fn assert_error(&self, status: StatusCode, code: &str, needle: &str) {
        assert_eq!(
            self.status,
            status,
            "{}",
            String::from_utf8_lossy(&self.body)
        );
        assert!(
            self.content_type.starts_with("application/json"),
            "{}",
            self.content_type
        );
        let v = self.json();
        assert_eq!(v["error"]["code"], code, "{v}");
        let msg = v["error"]["message"].as_str().unwrap_or_default();
        assert!(msg.contains(needle), "'{msg}' does not mention '{needle}'");
    }
}

async fn call(r: &Router, method: Method, path: &str, body: Option<(&str, &str)>) -> Reply {
    call_with(r, method, path, body, None).await
}

async fn call_with(
    r: &Router,
    method: Method,
    path: &str,
    body: Option<(&str, &str)>,
    token: Option<&str>,
) -> Reply {
    let mut b = Request::builder()
        .method(method.clone())
        .uri(path)
        .header(header::HOST, HOST);
    if let Some(t) = token {
        b = b.header(header::AUTHORIZATION, format!("Bearer {t}"));
    }
    let req = match body {
        Some((ct, text)) => b
            .header(header::CONTENT_TYPE, ct)
            .body(Body::from(text.to_string())),
        // As curl -H 'Content-Type: application/json' sends it: state-changing requests
        // must say JSON, even without a body.
        None if method != Method::GET => b.header(header::CONTENT_TYPE, JSON).body(Body::empty()),
        None => b.body(Body::empty()),
    }
    .unwrap();
    send(r, req).await
}

/// Any request, headers as given.
async fn send(r: &Router, req: Request<Body>) -> Reply {
    let resp = r.clone().oneshot(req).await.unwrap();
    let status = resp.status();
    let content_type = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    let body = resp
        .into_body()
        .collect()
        .await
        .unwrap()
        .to_bytes()
        .to_vec();
    Reply {
        status,
        content_type,
        body,
    }
}

const JSON: &str = "application/json";

async fn get(r: &Router, path: &str) -> Value {
    let rep = call(r, Method::GET, path, None).await;
    assert_eq!(rep.status, StatusCode::OK, "GET {path}");
    rep.json()
}

/// Polls the mission until `pred` holds on it (or panics after `within`).
async fn wait_mission(
    r: &Router,
    id: &str,
    within: Duration,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    let end = std::time::Instant::now() + within;
    loop {
        let m = get(r, &format!("/api/v1/missions/{id}")).await;
        if pred(&m) {
            return m;
        }
        assert!(
            std::time::Instant::now() < end,
            "mission never got there: {m:#}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// The first `n` `frame` events of the live stream.
async fn live_frames(r: &Router, query: &str, n: usize, token: Option<&str>) -> Vec<Value> {
    let mut b = Request::builder()
        .uri(format!("/api/v1/live{query}"))
        .header(header::HOST, HOST);
    if let Some(t) = token {
        b = b.header(header::AUTHORIZATION, format!("Bearer {t}"));
    }
    let resp = r
        .clone()
        .oneshot(b.body(Body::empty()).unwrap())
        .await
        .unwrap();
    assert_eq!(resp.status(), StatusCode::OK);
    assert!(resp.headers()[header::CONTENT_TYPE]
        .to_str()
        .unwrap()
        .starts_with("text/event-stream"));
    let mut body = resp.into_body();
    let mut text = String::new();
    let mut frames = Vec::new();
    while frames.len() < n {
        let f = tokio::time::timeout(Duration::from_secs(5), body.frame())
            .await
            .expect("a live frame within 5 s")
            .expect("the stream ended")
            .unwrap();
        if let Ok(d) = f.into_data() {
            text.push_str(&String::from_utf8_lossy(&d));
        }
        while let Some(end) = text.find("\n\n") {
            let ev: String = text.drain(..end + 2).collect();
            if ev.lines().any(|l| l == "event: frame") {
                let data: String = ev
                    .lines()
                    .filter_map(|l| l.strip_prefix("data: "))
                    .collect();
                frames.push(serde_json::from_str(&data).unwrap());
            }
        }
    }
    frames
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn state_endpoints_describe_the_fleet_arena_policy_and_config() {
    let s = server(None).await;
    let r = &s.router;
    let h = get(r, "/api/v1/health").await;
    assert_eq!(h["status"], "ok");
    assert_eq!(h["version"], env!("CARGO_PKG_VERSION"));

    let arena = get(r, "/api/v1/arena").await;
    let training = Arena::training();
    assert_eq!(arena["name"], "training");
    assert_eq!(
        arena["boundary"]["max"][0].as_f64().unwrap(),
        training.boundary.max.x / 1000.0
    );
    assert_eq!(
        arena["obstacles"].as_array().unwrap().len(),
        training.obstacles.len()
    );
    assert_eq!(
        arena["samples"].as_array().unwrap().len(),
        training.samples().len()
    );

    let p = get(r, "/api/v1/policy").await;
    assert_eq!(p["kind"], "onnx");
    assert_eq!(p["spec"], "default");
    let c = get(r, "/api/v1/config").await;
    assert_eq!(c["drone"].as_array().unwrap().len(), 4);
    assert_eq!(c["rate_hz"], 10.0);

    // Every drone is connected and tracked at the simulated mocap's rate.
    let ok = common::wait_until(Duration::from_secs(10), || {
        let d: Vec<_> = (0..4).map(|i| dacoop_drone(&s.app, i)).collect();
        d.iter()
            .all(|v| v["connected"] == true && v["pose_rate_hz"].as_f64().unwrap_or(0.0) > 50.0)
    })
    .await;
    assert!(ok, "{:#}", get(r, "/api/v1/fleet").await);
    let fleet = get(r, "/api/v1/fleet").await;
    let names: Vec<&str> = fleet["drones"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["p1", "p2", "p3", "evader"]);
    let p1 = get(r, "/api/v1/fleet/p1").await;
    assert_eq!(p1["role"], "pursuer");
    assert_eq!(p1["armed"], false);
    let z = p1["position"][2].as_f64().unwrap();
    assert!(z.abs() < 0.05, "on the ground: {p1}");
    assert!(
        p1["battery_v"].as_f64().is_some(),
        "the simulated PX4 reports its battery"
    );
    assert!(fleet["mocap"]["frames"].as_u64().unwrap() > 10);
}

/// One drone's view, as the API builds it (through the router, synchronously).
fn dacoop_drone(app: &Arc<App>, i: usize) -> Value {
    serde_json::to_value(dacoop::server::drone_state(app, i)).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_get_json_4xx_errors() {
    let s = server(None).await;
    let r = &s.router;
    use Method as M;
    use StatusCode as S;
    let missions = "/api/v1/missions";
    call(r, M::POST, missions, Some((JSON, "{\"seed\": 1,")))
        .await
        .assert_error(S::BAD_REQUEST, "bad_request", "body");
    call(r, M::POST, missions, Some((JSON, "{\"seed\": \"one\"}")))
        .await
        .assert_error(S::BAD_REQUEST, "bad_request", "seed: invalid type");
    call(r, M::POST, missions, Some((JSON, "{\"speed\": 1}")))
        .await
        .assert_error(S::BAD_REQUEST, "bad_request", "speed");
    call(r, M::POST, missions, Some((JSON, "[1, 2]")))
        .await
        .assert_error(S::BAD_REQUEST, "bad_request", "body");
    call(
        r,
        M::POST,
        missions,
        Some((JSON, "{\"max_duration_s\": -1}")),
    )
    .await
    .assert_error(S::BAD_REQUEST, "bad_request", "max_duration_s");
    call(r, M::POST, missions, Some((JSON, "{\"rate_hz\": 1000}")))
        .await
        .assert_error(S::BAD_REQUEST, "bad_request", "rate_hz");
    call(
        r,
        M::POST,
        missions,
        Some((JSON, "{\"policy\": \"/nonexistent/model.onnx\"}")),
    )
    .await
    .assert_error(S::BAD_REQUEST, "bad_request", "policy");
    call(r, M::POST, missions, Some(("text/plain", "seed=1")))
        .await
        .assert_error(S::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type", "JSON");
    let big = format!("{{\"policy\": \"{}\"}}", "x".repeat(100_000));
    call(r, M::POST, missions, Some((JSON, &big)))
        .await
        .assert_error(S::PAYLOAD_TOO_LARGE, "payload_too_large", "");
    call(r, M::GET, "/api/v1/missions/mission-0", None)
        .await
        .assert_error(S::NOT_FOUND, "not_found", "mission-0");
    call(r, M::POST, "/api/v1/missions/mission-0/start", None)
        .await
        .assert_error(S::NOT_FOUND, "not_found", "mission-0");
    call(r, M::POST, "/api/v1/missions/mission-0/abort", None)
        .await
        .assert_error(S::NOT_FOUND, "not_found", "mission-0");
    call(r, M::GET, "/api/v1/fleet/p9", None)
        .await
        .assert_error(S::NOT_FOUND, "not_found", "p9");
    call(r, M::POST, "/api/v1/fleet/p9/takeoff", None)
        .await
        .assert_error(S::NOT_FOUND, "not_found", "p9");
    call(r, M::POST, "/api/v1/fleet/p9/land", None)
        .await
        .assert_error(S::NOT_FOUND, "not_found", "p9");
    call(
        r,
        M::POST,
        "/api/v1/fleet/p1/takeoff",
        Some((JSON, "{\"altitude_m\": 99}")),
    )
    .await
    .assert_error(S::BAD_REQUEST, "bad_request", "altitude_m");
    call(
        r,
        M::POST,
        "/api/v1/fleet/takeoff",
        Some((JSON, "{\"altitude_m\": \"high\"}")),
    )
    .await
    .assert_error(S::BAD_REQUEST, "bad_request", "altitude");
    call(r, M::GET, "/api/v1/recordings/nope", None)
        .await
        .assert_error(S::NOT_FOUND, "not_found", "nope");
    call(r, M::GET, "/api/v1/recordings/..%2F..%2Fetc%2Fpasswd", None)
        .await
        .assert_error(S::BAD_REQUEST, "bad_request", "not a recording id");
    call(r, M::DELETE, "/api/v1/recordings/nope", None)
        .await
        .assert_error(S::NOT_FOUND, "not_found", "nope");
    call(r, M::GET, "/api/v1/live?hz=0", None)
        .await
        .assert_error(S::BAD_REQUEST, "bad_request", "hz");
    call(r, M::GET, "/api/v1/nothing-here", None)
        .await
        .assert_error(S::NOT_FOUND, "not_found", "/api/v1/nothing-here");
    call(r, M::DELETE, "/api/v1/health", None)
        .await
        .assert_error(S::METHOD_NOT_ALLOWED, "method_not_allowed", "DELETE");
    call(r, M::PUT, missions, Some((JSON, "{}")))
        .await
        .assert_error(S::METHOD_NOT_ALLOWED, "method_not_allowed", "PUT");
    // A created mission that is not flying cannot be aborted; nothing was left half-made.
    let m = call(r, M::POST, missions, Some((JSON, "{}"))).await;
    assert_eq!(m.status, S::CREATED);
    let id = m.json()["id"].as_str().unwrap().to_string();
    call(r, M::POST, &format!("/api/v1/missions/{id}/abort"), None)
        .await
        .assert_error(S::CONFLICT, "conflict", "not flying");
    let list = get(r, missions).await;
    assert_eq!(
        list["missions"].as_array().unwrap().len(),
        1,
        "only the good request made a mission"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mission_over_rest_flies_streams_and_leaves_a_recording() {
    let s = server(None).await;
    let r = &s.router;
    let m = call(
        r,
        Method::POST,
        "/api/v1/missions",
        Some((
            JSON,
            "{\"policy\": \"apf\", \"max_duration_s\": 6, \"seed\": 4}",
        )),
    )
    .await;
    assert_eq!(m.status, StatusCode::CREATED);
    let m = m.json();
    assert_eq!(m["phase"], "created");
    assert_eq!(m["params"]["max_duration_s"], 6.0);
    assert_eq!(m["params"]["pursuer_speed_mps"], 0.3, "defaults filled in");
    let id = m["id"].as_str().unwrap().to_string();
    let started = call(
        r,
        Method::POST,
        &format!("/api/v1/missions/{id}/start"),
        None,
    )
    .await;
    assert_eq!(started.status, StatusCode::ACCEPTED);
    call(
        r,
        Method::POST,
        &format!("/api/v1/missions/{id}/start"),
        None,
    )
    .await
    .assert_error(StatusCode::CONFLICT, "conflict", "already started");
    // One mission at a time; no manual takeoff under a mission.
    let other = call(r, Method::POST, "/api/v1/missions", None).await.json();
    let oid = other["id"].as_str().unwrap();
    call(
        r,
        Method::POST,
        &format!("/api/v1/missions/{oid}/start"),
        None,
    )
    .await
    .assert_error(StatusCode::CONFLICT, "conflict", &id);
    call(r, Method::POST, "/api/v1/fleet/takeoff", None)
        .await
        .assert_error(StatusCode::CONFLICT, "conflict", &id);

    wait_mission(r, &id, Duration::from_secs(30), |m| {
        m["phase"] == "pursuing"
    })
    .await;
    // The live stream: every drone, and each pursuer's decision with its teammates' names.
    let frames = live_frames(r, "", 3, None).await;
    let f = frames.last().unwrap();
    assert_eq!(f["mission"]["id"], id.as_str());
    assert_eq!(f["mission"]["phase"], "pursuing");
    assert_eq!(f["drones"].as_array().unwrap().len(), 4);
    let ps = f["pursuers"].as_array().unwrap();
    assert_eq!(ps.len(), 3);
    for p in ps {
        let to: Vec<&str> = p["attention"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a["to"].as_str().unwrap())
            .collect();
        assert_eq!(to.len(), 2);
        assert!(
            !to.contains(&p["name"].as_str().unwrap()),
            "no attention on itself: {p}"
        );
        let h = &p["heading"];
        let n = (h[0].as_f64().unwrap().powi(2) + h[1].as_f64().unwrap().powi(2)).sqrt();
        assert!(
            (n - 1.0).abs() < 1e-2,
            "a unit heading (rounded as the reference): {p}"
        );
    }
    let t: Vec<f64> = frames.iter().map(|f| f["t_s"].as_f64().unwrap()).collect();
    assert!(t.windows(2).all(|w| w[1] > w[0]));
    assert!(f["drones"]
        .as_array()
        .unwrap()
        .iter()
        .all(|d| d["command"] == "velocity" || d["command"] == "hover"));

    let done = wait_mission(r, &id, Duration::from_secs(40), |m| m["phase"] == "landed").await;
    assert_eq!(
        done["outcome"], "timeout",
        "the apf baseline does not capture in 6 s: {done:#}"
    );
    assert_eq!(done["summary"]["pursuit_steps"], 60);
    let hist: Vec<&str> = done["history"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| h[0].as_str().unwrap())
        .collect();
    assert_eq!(
        hist,
        [
            "connecting",
            "ready",
            "taking_off",
            "pursuing",
            "timeout",
            "landing",
            "landed"
        ]
    );
    let list = get(r, "/api/v1/missions").await;
    assert_eq!(list["missions"][1]["id"], id.as_str(), "newest first");

    // Its recording: listed, downloadable as JSON lines, deletable.
    let recs = get(r, "/api/v1/recordings").await;
    let rec = recs["recordings"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["id"] == id.as_str())
        .expect("listed")
        .clone();
    assert_eq!(rec["mission"], id.as_str());
    let dl = call(r, Method::GET, &format!("/api/v1/recordings/{id}"), None).await;
    assert_eq!(dl.status, StatusCode::OK);
    assert_eq!(dl.content_type, "application/x-ndjson");
    assert_eq!(dl.body.len() as u64, rec["bytes"].as_u64().unwrap());
    let lines: Vec<Value> = String::from_utf8(dl.body)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines[0]["kind"], "header");
    assert_eq!(lines.last().unwrap()["kind"], "summary");
    assert_eq!(lines.iter().filter(|l| l["kind"] == "tick").count(), 60);
    // Its MCAP copy: downloadable, a whole file (magic at both ends), the size listed.
    let mcap = call(
        r,
        Method::GET,
        &format!("/api/v1/recordings/{id}/mcap"),
        None,
    )
    .await;
    assert_eq!(mcap.status, StatusCode::OK);
    assert_eq!(mcap.content_type, "application/octet-stream");
    assert_eq!(mcap.body.len() as u64, rec["mcap_bytes"].as_u64().unwrap());
    assert!(mcap.body.starts_with(b"\x89MCAP0\r\n"));
    assert!(mcap.body.ends_with(b"\x89MCAP0\r\n"), "a finished file");
    let del = call(r, Method::DELETE, &format!("/api/v1/recordings/{id}"), None).await;
    assert_eq!(del.status, StatusCode::NO_CONTENT);
    call(r, Method::GET, &format!("/api/v1/recordings/{id}"), None)
        .await
        .assert_error(StatusCode::NOT_FOUND, "not_found", &id);
    call(
        r,
        Method::GET,
        &format!("/api/v1/recordings/{id}/mcap"),
        None,
    )
    .await
    .assert_error(StatusCode::NOT_FOUND, "not_found", &id);
    assert!(
        std::fs::read_dir(s._dir.path().join("rec"))
            .unwrap()
            .flatten()
            .all(|e| !e.file_name().to_string_lossy().starts_with(&id)),
        "both files of the recording are gone"
    );
    // The fleet stayed connected: the next mission can fly.
    let again = call(
        r,
        Method::POST,
        &format!("/api/v1/missions/{oid}/start"),
        None,
    )
    .await;
    assert_eq!(again.status, StatusCode::ACCEPTED);
    wait_mission(r, oid, Duration::from_secs(30), |m| {
        m["phase"] == "pursuing"
    })
    .await;
    let ab = call(
        r,
        Method::POST,
        &format!("/api/v1/missions/{oid}/abort"),
        None,
    )
    .await;
    assert_eq!(ab.status, StatusCode::ACCEPTED);
    let m = wait_mission(r, oid, Duration::from_secs(30), |m| m["phase"] == "landed").await;
    assert_eq!(m["outcome"], "aborted");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn emergency_stop_over_rest_stops_every_drone() {
    let s = server(None).await;
    let r = &s.router;
    let id = call(r, Method::POST, "/api/v1/missions", None).await.json()["id"]
        .as_str()
        .unwrap()
        .to_string();
    call(
        r,
        Method::POST,
        &format!("/api/v1/missions/{id}/start"),
        None,
    )
    .await;
    wait_mission(r, &id, Duration::from_secs(30), |m| {
        m["phase"] == "pursuing"
    })
    .await;
    assert!(s.sim.registry.snapshot().iter().all(|(_, b)| b.armed));
    let e = call(r, Method::POST, "/api/v1/emergency-stop", None).await;
    assert_eq!(e.status, StatusCode::OK);
    assert_eq!(e.json()["stopped"], json!(["p1", "p2", "p3", "evader"]));
    let off = common::wait_until(Duration::from_secs(2), || {
        s.sim.registry.snapshot().iter().all(|(_, b)| !b.armed)
    })
    .await;
    assert!(off, "still armed: {:?}", s.sim.registry.snapshot());
    let m = wait_mission(r, &id, Duration::from_secs(10), |m| {
        m["outcome"].is_string()
    })
    .await;
    assert_eq!(m["phase"], "emergency_stopped");
    assert_eq!(m["summary"]["emergency_stopped"], true);
    // With nothing flying, it still answers (and stops everything again).
    assert_eq!(
        call(r, Method::POST, "/api/v1/emergency-stop", None)
            .await
            .status,
        StatusCode::OK
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn manual_takeoff_and_land_per_drone_and_for_all() {
    let s = server(None).await;
    let r = &s.router;
    let z = |name: &str| s.sim.registry.get(name).map_or(0.0, |b| b.position.z);
    assert!(
        common::wait_until(Duration::from_secs(10), || dacoop_drone(&s.app, 0)
            ["connected"]
            == true)
        .await
    );
    let t = call(
        r,
        Method::POST,
        "/api/v1/fleet/p1/takeoff",
        Some((JSON, "{\"altitude_m\": 0.7}")),
    )
    .await;
    assert_eq!(
        t.status,
        StatusCode::ACCEPTED,
        "{}",
        String::from_utf8_lossy(&t.body)
    );
    assert_eq!(t.json()["drones"], json!(["p1"]));
    assert!(
        common::wait_until(Duration::from_secs(15), || z("p1") > 0.6).await,
        "p1 at {}",
        z("p1")
    );
    assert!(z("p2") < 0.05, "only p1 took off");
    let all = call(r, Method::POST, "/api/v1/fleet/takeoff", None).await;
    assert_eq!(all.status, StatusCode::ACCEPTED);
    assert!(
        common::wait_until(Duration::from_secs(15), || ["p2", "p3", "evader"]
            .iter()
            .all(|n| z(n) > 0.4))
        .await
    );
    let l = call(r, Method::POST, "/api/v1/fleet/p3/land", None).await;
    assert_eq!(l.status, StatusCode::ACCEPTED);
    assert!(
        common::wait_until(Duration::from_secs(15), || z("p3") < 0.05).await,
        "p3 at {}",
        z("p3")
    );
    assert!(z("p2") > 0.4, "only p3 landed");
    assert_eq!(
        call(r, Method::POST, "/api/v1/fleet/land", None)
            .await
            .status,
        StatusCode::ACCEPTED
    );
    assert!(
        common::wait_until(Duration::from_secs(20), || ["p1", "p2", "evader"]
            .iter()
            .all(|n| z(n) < 0.05))
        .await
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_a_token_mutations_and_the_live_stream_need_it() {
    let s = server(Some("s3cret")).await;
    let r = &s.router;
    use Method as M;
    for (m, path) in [
        (M::POST, "/api/v1/missions"),
        (M::POST, "/api/v1/emergency-stop"),
        (M::POST, "/api/v1/fleet/land"),
        (M::POST, "/api/v1/fleet/p1/takeoff"),
        (M::DELETE, "/api/v1/recordings/x"),
        (M::GET, "/api/v1/live"),
    ] {
        call(r, m.clone(), path, None).await.assert_error(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            "token",
        );
        call_with(r, m, path, None, Some("wrong"))
            .await
            .assert_error(StatusCode::UNAUTHORIZED, "unauthorized", "token");
    }
    // Reads need none; the right token passes; the live stream also takes it as a query.
    assert_eq!(
        call(r, M::GET, "/api/v1/fleet", None).await.status,
        StatusCode::OK
    );
    assert_eq!(
        call_with(r, M::POST, "/api/v1/missions", None, Some("s3cret"))
            .await
            .status,
        StatusCode::CREATED
    );
    assert_eq!(
        live_frames(r, "?token=s3cret&hz=10", 1, None).await.len(),
        1
    );
    assert_eq!(live_frames(r, "", 1, Some("s3cret")).await.len(), 1);
}

#[tokio::test]
async fn a_non_loopback_bind_without_a_token_refuses_to_start() {
    let o = common::dacoop(&["serve", "--sim", "--bind", "0.0.0.0:0"]);
    common::assert_one_line_error(&o, &["0.0.0.0:0", "token"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_openapi_document_matches_the_routes() {
    let s = server(None).await;
    let r = &s.router;
    let doc = get(r, "/api/v1/openapi.json").await;
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    let paths = doc["paths"].as_object().unwrap();
    // Every documented operation is routed (a request reaches its handler: no "no route",
    // no 405), and every route of docs/api.md is documented.
    let mut ops = Vec::new();
    for (path, item) in paths {
        for method in ["get", "post", "delete", "put", "patch"] {
            if item.get(method).is_some() {
                ops.push(format!("{} {path}", method.to_uppercase()));
            }
        }
    }
    for op in &ops {
        let (m, path) = op.split_once(' ').unwrap();
        let concrete = path.replace("{name}", "nobody").replace("{id}", "nothing");
        if concrete.ends_with("/live") {
            continue; // a stream; covered above
        }
        let rep = call(r, m.parse().unwrap(), &concrete, None).await;
        let v: Value = serde_json::from_slice(&rep.body).unwrap_or(Value::Null);
        let msg = v["error"]["message"].as_str().unwrap_or("");
        assert!(
            !msg.starts_with("no route") && rep.status != StatusCode::METHOD_NOT_ALLOWED,
            "{op} documented but not routed: {msg}"
        );
    }
    let table =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/api.md")).unwrap();
    let mut documented = 0;
    for line in table
        .lines()
        .filter(|l| l.starts_with("| GET") || l.starts_with("| POST") || l.starts_with("| DELETE"))
    {
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        let op = format!("{} {}", cells[1], cells[2].trim_matches('`'));
        if op.ends_with("openapi.json") {
            continue;
        }
        assert!(
            ops.contains(&op),
            "docs/api.md lists {op}, the OpenAPI document does not"
        );
        documented += 1;
    }
    assert_eq!(
        documented,
        ops.len(),
        "docs/api.md and the OpenAPI document list the same operations"
    );
    // Valid OpenAPI, by a third-party validator.
    if common::require_python("openapi_spec_validator", "openapi-spec-validator") {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("openapi.json");
        std::fs::write(&f, serde_json::to_vec(&doc).unwrap()).unwrap();
        let o = std::process::Command::new(common::python())
            .args(["-c", "import sys, json; from openapi_spec_validator import validate; validate(json.load(open(sys.argv[1]))); print('valid')"])
            .arg(&f)
            .output()
            .unwrap();
        assert!(
            o.status.success() && String::from_utf8_lossy(&o.stdout).contains("valid"),
            "{}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
}

/// A request with exactly these headers (no defaults added).
fn raw(method: Method, path: &str, headers: &[(&str, &str)], body: &str) -> Request<Body> {
    let mut b = Request::builder().method(method).uri(path);
    for (k, v) in headers {
        b = b.header(*k, *v);
    }
    b.body(Body::from(body.to_string())).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cross_site_requests_get_403_and_nothing_takes_off() {
    let s = server(None).await;
    let r = &s.router;
    use StatusCode as S;
    let takeoff = "/api/v1/fleet/takeoff";
    // The form post from another site: no preflight, an empty body.
    let form = [
        ("host", HOST),
        ("origin", "http://evil.example"),
        ("content-type", "application/x-www-form-urlencoded"),
    ];
    send(r, raw(Method::POST, takeoff, &form, ""))
        .await
        .assert_error(S::FORBIDDEN, "forbidden", "Origin 'http://evil.example'");
    // A foreign Origin even with a JSON body; `null` (sandboxed frames, file://) too.
    for origin in ["http://evil.example", "null", "http://127.0.0.1:8081"] {
        let h = [("host", HOST), ("origin", origin), ("content-type", JSON)];
        send(r, raw(Method::POST, takeoff, &h, "{}"))
            .await
            .assert_error(S::FORBIDDEN, "forbidden", origin);
    }
    // DNS rebinding: the browser thinks it talks to evil.example, so says so in Host;
    // reads are refused too.
    for (m, path) in [(Method::POST, takeoff), (Method::GET, "/api/v1/fleet")] {
        let h = [("host", "evil.example:8080"), ("content-type", JSON)];
        send(r, raw(m, path, &h, "")).await.assert_error(
            S::FORBIDDEN,
            "forbidden",
            "Host 'evil.example:8080'",
        );
    }
    send(r, raw(Method::GET, "/api/v1/fleet", &[], ""))
        .await
        .assert_error(S::FORBIDDEN, "forbidden", "no Host");
    // A form without an Origin (or any other body type) is not JSON: 415, before the
    // handler; the same for the emergency stop and DELETE.
    for (m, path) in [
        (Method::POST, takeoff),
        (Method::POST, "/api/v1/emergency-stop"),
        (Method::DELETE, "/api/v1/emergency-stop"),
        (Method::POST, "/api/v1/missions"),
    ] {
        for ct in [
            None,
            Some("application/x-www-form-urlencoded"),
            Some("text/plain"),
        ] {
            let mut h = vec![("host", HOST)];
            if let Some(ct) = ct {
                h.push(("content-type", ct));
            }
            send(r, raw(m.clone(), path, &h, "")).await.assert_error(
                S::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                "JSON",
            );
        }
    }
    assert!(
        !s.app.estop_latched(),
        "the refused emergency stops did nothing"
    );
    assert_eq!(get(r, "/api/v1/missions").await["missions"], json!([]));

    // What the dashboard sends (its own Origin, JSON) and what curl sends (no Origin)
    // work, under any of the loopback names.
    let z = |name: &str| s.sim.registry.get(name).map_or(0.0, |b| b.position.z);
    assert!(
        common::wait_until(Duration::from_secs(10), || dacoop_drone(&s.app, 0)
            ["connected"]
            == true)
        .await
    );
    let dash = [
        ("host", "localhost:8080"),
        ("origin", "http://localhost:8080"),
        ("content-type", "application/json; charset=utf-8"),
    ];
    let t = send(r, raw(Method::POST, "/api/v1/fleet/p1/takeoff", &dash, "")).await;
    assert_eq!(
        t.status,
        S::ACCEPTED,
        "{}",
        String::from_utf8_lossy(&t.body)
    );
    let curl = [("host", "[::1]:8080"), ("content-type", JSON)];
    let m = send(r, raw(Method::POST, "/api/v1/missions", &curl, "{}")).await;
    assert_eq!(m.status, S::CREATED, "{}", String::from_utf8_lossy(&m.body));
    // p1 climbs on the accepted takeoff; had any refused fleet takeoff (sent before it)
    // gone through, the others would be climbing too.
    assert!(
        common::wait_until(Duration::from_secs(15), || z("p1") > 0.4).await,
        "p1 at {}",
        z("p1")
    );
    for (name, b) in s.sim.registry.snapshot() {
        if name != "p1" {
            assert!(!b.armed && b.position.z < 0.05, "{name} took off: {b:?}");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_foreign_origin_is_refused_even_with_the_token() {
    let s = server(Some("s3cret")).await;
    let h = [
        ("host", HOST),
        ("origin", "https://evil.example"),
        ("content-type", JSON),
        ("authorization", "Bearer s3cret"),
    ];
    send(
        &s.router,
        raw(Method::POST, "/api/v1/fleet/takeoff", &h, ""),
    )
    .await
    .assert_error(StatusCode::FORBIDDEN, "forbidden", "Origin");
    let h = [
        ("host", HOST),
        ("content-type", JSON),
        ("authorization", "Bearer s3cret"),
    ];
    let ok = send(&s.router, raw(Method::POST, "/api/v1/missions", &h, "")).await;
    assert_eq!(ok.status, StatusCode::CREATED);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn out_of_range_flight_parameters_get_400_naming_the_field_and_its_limit() {
    let s = server(None).await;
    let r = &s.router;
    let l = get(r, "/api/v1/config").await["limits"].clone();
    let lim = |k: &str| l[k].as_f64().unwrap_or_else(|| panic!("limits.{k} in {l}"));
    let (ceiling, min_alt) = (lim("ceiling_m"), lim("min_altitude_m"));
    let (vp, ve, tmax) = (
        lim("max_pursuer_speed_mps"),
        lim("max_evader_speed_mps"),
        lim("max_mission_s"),
    );
    let missions = "/api/v1/missions";
    for (body, field, limit) in [
        // The request.
        (
            json!({"altitude_m": 50, "pursuer_speed_mps": 1000, "max_duration_s": 1e12}),
            "altitude_m",
            format!("ceiling_m = {ceiling}"),
        ),
        (
            json!({"altitude_m": ceiling + 0.01}),
            "altitude_m",
            format!("ceiling_m = {ceiling}"),
        ),
        (
            json!({"altitude_m": min_alt / 2.0}),
            "altitude_m",
            format!("min_altitude_m = {min_alt}"),
        ),
        (
            json!({"pursuer_speed_mps": vp * 2.0}),
            "pursuer_speed_mps",
            format!("max_pursuer_speed_mps = {vp}"),
        ),
        (
            json!({"evader_speed_mps": ve + 1.0}),
            "evader_speed_mps",
            format!("max_evader_speed_mps = {ve}"),
        ),
        (
            json!({"max_duration_s": 1e12}),
            "max_duration_s",
            format!("max_mission_s = {tmax}"),
        ),
        (
            json!({"max_duration_s": tmax + 1.0}),
            "max_duration_s",
            format!("max_mission_s = {tmax}"),
        ),
    ] {
        let rep = call(r, Method::POST, missions, Some((JSON, &body.to_string()))).await;
        rep.assert_error(StatusCode::BAD_REQUEST, "bad_request", field);
        rep.assert_error(StatusCode::BAD_REQUEST, "bad_request", &limit);
    }
    assert_eq!(
        get(r, missions).await["missions"],
        json!([]),
        "none was made"
    );
    // At the limits themselves a mission is made.
    let edge = json!({"altitude_m": ceiling, "pursuer_speed_mps": vp, "evader_speed_mps": ve, "max_duration_s": tmax});
    let ok = call(r, Method::POST, missions, Some((JSON, &edge.to_string()))).await;
    assert_eq!(
        ok.status,
        StatusCode::CREATED,
        "{}",
        String::from_utf8_lossy(&ok.body)
    );
    // One rule for takeoffs.
    for path in ["/api/v1/fleet/takeoff", "/api/v1/fleet/p2/takeoff"] {
        for (alt, limit) in [
            (ceiling * 2.0, format!("ceiling_m = {ceiling}")),
            (min_alt / 2.0, format!("min_altitude_m = {min_alt}")),
        ] {
            let body = json!({ "altitude_m": alt }).to_string();
            let rep = call(r, Method::POST, path, Some((JSON, &body))).await;
            rep.assert_error(StatusCode::BAD_REQUEST, "bad_request", "altitude_m");
            rep.assert_error(StatusCode::BAD_REQUEST, "bad_request", &limit);
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mission_policies_are_model_names_under_the_policies_directory() {
    let outside = tempfile::tempdir().unwrap();
    let secret = outside.path().join("secret.onnx");
    std::fs::write(&secret, b"not for missions").unwrap();
    let secret2 = secret.clone();
    let s = server_with(None, move |cfg, dir| {
        let p = dir.join("policies");
        std::fs::create_dir(&p).unwrap();
        let model = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/fixtures/policies/default.onnx"
        );
        std::fs::copy(model, p.join("mine.onnx")).unwrap();
        std::fs::create_dir(p.join("sub.onnx")).unwrap();
        std::os::unix::fs::symlink(&secret2, p.join("link.onnx")).unwrap();
        let fifo = std::process::Command::new("mkfifo")
            .arg(p.join("fifo.onnx"))
            .status()
            .unwrap();
        assert!(fifo.success());
        cfg.server.policies_dir = p;
    })
    .await;
    let r = &s.router;
    let create = |policy: String| async move {
        let body = json!({ "policy": policy }).to_string();
        // A FIFO opened for reading would block until a writer comes: bound the wait so
        // that a regression fails instead of hanging.
        tokio::time::timeout(
            Duration::from_secs(20),
            call(r, Method::POST, "/api/v1/missions", Some((JSON, &body))),
        )
        .await
        .expect("an answer, not a thread blocked on the file")
    };
    for ok in ["mine.onnx", "./mine.onnx", "default", "apf"] {
        let m = create(ok.into()).await;
        assert_eq!(
            m.status,
            StatusCode::CREATED,
            "{ok}: {}",
            String::from_utf8_lossy(&m.body)
        );
        assert_eq!(m.json()["params"]["policy"], ok);
    }
    for (bad, why) in [
        (secret.display().to_string(), "absolute"),
        ("/etc/passwd".into(), "absolute"),
        ("../secret.onnx".into(), "'..'"),
        ("sub.onnx/../mine.onnx".into(), "'..'"),
        ("sub.onnx".into(), "not a regular file"),
        ("fifo.onnx".into(), "not a regular file"),
        ("link.onnx".into(), "outside the policies directory"),
        ("missing.onnx".into(), "no such model"),
    ] {
        create(bad.clone())
            .await
            .assert_error(StatusCode::BAD_REQUEST, "bad_request", why);
        // Refused names say nothing of files outside the directory.
        let rep = create(bad.clone()).await;
        assert!(!String::from_utf8_lossy(&rep.body).contains("not for missions"));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn missions_beyond_the_cap_are_forgotten_oldest_first_but_never_the_flying_one() {
    let s = server_with(None, |cfg, _| cfg.server.max_missions_kept = 3).await;
    let r = &s.router;
    let create = || async move {
        let body = "{\"policy\": \"apf\", \"max_duration_s\": 30}";
        let m = call(r, Method::POST, "/api/v1/missions", Some((JSON, body))).await;
        assert_eq!(m.status, StatusCode::CREATED);
        m.json()["id"].as_str().unwrap().to_string()
    };
    let ids = |v: Value| -> Vec<String> {
        v["missions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|m| m["id"].as_str().unwrap().to_string())
            .collect()
    };
    let mut made = Vec::new();
    for _ in 0..5 {
        made.push(create().await);
    }
    let newest_first: Vec<String> = made.iter().rev().take(3).cloned().collect();
    assert_eq!(ids(get(r, "/api/v1/missions").await), newest_first);
    call(
        r,
        Method::GET,
        &format!("/api/v1/missions/{}", made[0]),
        None,
    )
    .await
    .assert_error(StatusCode::NOT_FOUND, "not_found", &made[0]);
    // The oldest kept one flies; three more are made: it stays, with the two newest.
    let flying = made[2].clone();
    let st = call(
        r,
        Method::POST,
        &format!("/api/v1/missions/{flying}/start"),
        None,
    )
    .await;
    assert_eq!(st.status, StatusCode::ACCEPTED);
    let mut later = Vec::new();
    for _ in 0..3 {
        later.push(create().await);
    }
    let kept = ids(get(r, "/api/v1/missions").await);
    assert_eq!(kept, [later[2].clone(), later[1].clone(), flying.clone()]);
    call(
        r,
        Method::POST,
        &format!("/api/v1/missions/{flying}/abort"),
        None,
    )
    .await;
    // Once it has ended it may be forgotten like any other.
    wait_mission(r, &flying, Duration::from_secs(40), |m| {
        m["outcome"].is_string() || m["error"].is_string()
    })
    .await;
    create().await;
    assert!(!ids(get(r, "/api/v1/missions").await).contains(&flying));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_latched_emergency_stop_answers_409_until_released() {
    let s = server(None).await;
    let r = &s.router;
    let e = call(r, Method::POST, "/api/v1/emergency-stop", None).await;
    assert_eq!(e.status, StatusCode::OK);
    assert_eq!(
        get(r, "/api/v1/fleet").await["emergency_stop_latched"],
        true
    );
    let id = call(
        r,
        Method::POST,
        "/api/v1/missions",
        Some((JSON, "{\"policy\": \"apf\"}")),
    )
    .await
    .json()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let start = format!("/api/v1/missions/{id}/start");
    for path in [
        start.as_str(),
        "/api/v1/fleet/takeoff",
        "/api/v1/fleet/p1/takeoff",
    ] {
        call(r, Method::POST, path, None).await.assert_error(
            StatusCode::CONFLICT,
            "emergency_stop_latched",
            "DELETE /api/v1/emergency-stop",
        );
    }
    assert!(s.sim.registry.snapshot().iter().all(|(_, b)| !b.armed));
    let rel = call(r, Method::DELETE, "/api/v1/emergency-stop", None).await;
    assert_eq!(rel.status, StatusCode::OK);
    assert_eq!(rel.json()["emergency_stop_latched"], false);
    assert_eq!(
        get(r, "/api/v1/fleet").await["emergency_stop_latched"],
        false
    );
    let st = call(r, Method::POST, &start, None).await;
    assert_eq!(
        st.status,
        StatusCode::ACCEPTED,
        "{}",
        String::from_utf8_lossy(&st.body)
    );
    call(
        r,
        Method::POST,
        &format!("/api/v1/missions/{id}/abort"),
        None,
    )
    .await;
}
