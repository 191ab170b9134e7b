//! `dacoop serve --sim` over real sockets: docs/api.md's scripting example
//! (`examples/mission.py`, on the Python client `clients/python`) flies a mission
//! and downloads its recording; the dashboard's files are served; callers from other
//! sites are refused; the header timeout, the connection cap (with the emergency stop
//! still answered, even against connections that trickle their requests), the
//! per-client connection limit and the memory of many missions.

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use common::Serve;

/// A plain HTTP/1.0 GET: (status line, headers and body as text).
fn get(url: &str, path: &str) -> (String, String) {
    let addr = url.trim_start_matches("http://");
    let mut s = TcpStream::connect(addr).unwrap();
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    let status = text.lines().next().unwrap_or("").to_string();
    (status, text)
}

/// One request on its own connection, `head` being extra header lines (each ending in
/// CRLF): (status code, body).
fn request(url: &str, method: &str, path: &str, head: &str, body: &str) -> (u16, String) {
    let addr = url.trim_start_matches("http://");
    let s = TcpStream::connect(addr).unwrap();
    try_request(s, method, path, head, body).unwrap()
}

/// [`request`] on a connected stream; an error when the server resets or closes it
/// without an answer.
fn try_request(
    mut s: TcpStream,
    method: &str,
    path: &str,
    head: &str,
    body: &str,
) -> std::io::Result<(u16, String)> {
    s.set_read_timeout(Some(Duration::from_secs(30)))?;
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nConnection: close\r\n{head}Content-Length: {}\r\n\r\n{body}",
        body.len()
    )?;
    let mut text = String::new();
    s.read_to_string(&mut text)?;
    let code = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| std::io::Error::other(format!("no status line in {text:?}")))?;
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default();
    Ok((code, body))
}

/// The `Host` line a client of `url` sends.
fn host(url: &str) -> String {
    format!("Host: {}\r\n", url.trim_start_matches("http://"))
}

/// `GET /api/v1/fleet` as JSON.
fn fleet(url: &str) -> serde_json::Value {
    let (code, body) = request(url, "GET", "/api/v1/fleet", &host(url), "");
    assert_eq!(code, 200, "{body}");
    serde_json::from_str(&body).unwrap()
}

/// A config file: the built-in one with each `(from, to)` line replaced, written into
/// `dir`.
fn config(dir: &Path, edits: &[(&str, &str)]) -> String {
    let mut text = dacoop::gateway::config::DEFAULT_CONFIG.to_string();
    for (from, to) in edits {
        assert!(text.contains(from), "the built-in config has no '{from}'");
        text = text.replace(from, to);
    }
    common::write(dir, "gateway.toml", &text)
}

#[test]
fn the_scripting_example_flies_a_mission_and_downloads_its_recording() {
    if !common::python_has("dacoop_client") {
        return common::skip(
            "the_scripting_example_flies_a_mission_and_downloads_its_recording",
            "the Python client is not installed (pip install ./clients/python)",
        );
    }
    let work = tempfile::tempdir().unwrap();
    let serve = Serve::start(work.path(), &[]);
    let url = serve.url.clone();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/mission.py");
    let out = Command::new(common::python())
        .arg(&script)
        .args(["--url", &url, "--max-duration", "5", "--out"])
        .arg(work.path())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("outcome timeout"), "{text}");
    let rec = text
        .lines()
        .find_map(|l| l.strip_prefix("recording "))
        .expect("the recording's path");
    let lines = dacoop::record::read(Path::new(rec)).unwrap();
    assert_eq!(lines.first().unwrap()["kind"], "header");
    assert_eq!(lines.last().unwrap()["kind"], "summary");
    assert_eq!(lines.last().unwrap()["summary"]["outcome"], "timeout");
    assert_eq!(lines.iter().filter(|l| l["kind"] == "tick").count(), 50);

    // The dashboard is embedded: its page, script and style.
    let (st, page) = get(&url, "/");
    assert!(st.contains("200"), "{st}");
    assert!(
        page.contains("text/html") && page.contains("/app.js"),
        "{page}"
    );
    for (path, ty) in [("/app.js", "text/javascript"), ("/style.css", "text/css")] {
        let (st, body) = get(&url, path);
        assert!(st.contains("200") && body.contains(ty), "{path}: {st}");
    }
    // An error from the script's point of view: a clear message, non-zero exit.
    let bad = Command::new(common::python())
        .arg(&script)
        .args(["--url", &url, "--policy", "/nonexistent.onnx"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        err.contains("400 bad_request") && err.contains("policy"),
        "{err}"
    );
}

#[test]
fn with_a_token_the_script_needs_it() {
    if !common::python_has("dacoop_client") {
        return common::skip(
            "with_a_token_the_script_needs_it",
            "the Python client is not installed (pip install ./clients/python)",
        );
    }
    let work = tempfile::tempdir().unwrap();
    let serve = Serve::start(work.path(), &["--token", "t0ken"]);
    let url = serve.url.clone();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/mission.py");
    let out = Command::new(common::python())
        .arg(&script)
        .args(["--url", &url, "--max-duration", "1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("401 unauthorized"), "{err}");
    // Reads are open.
    let (st, _) = get(&url, "/api/v1/fleet");
    assert!(st.contains("200"), "{st}");
    let _ = std::io::stdout().flush();
}

#[test]
fn cross_site_form_posts_and_rebound_hosts_are_refused_and_nothing_takes_off() {
    let work = tempfile::tempdir().unwrap();
    let serve = Serve::start(work.path(), &[]);
    let url = serve.url.clone();
    let h = host(&url);
    // The issue's request, byte for byte what a cross-site form sends.
    let (code, body) = request(
        &url,
        "POST",
        "/api/v1/fleet/takeoff",
        &format!(
            "{h}Origin: http://evil.example\r\nContent-Type: application/x-www-form-urlencoded\r\n"
        ),
        "",
    );
    assert_eq!(code, 403, "{body}");
    assert!(
        body.contains("\"forbidden\"") && body.contains("evil.example"),
        "{body}"
    );
    let (code, body) = request(
        &url,
        "POST",
        "/api/v1/fleet/takeoff",
        "Host: evil.example:8080\r\nContent-Type: application/json\r\n",
        "",
    );
    assert_eq!(code, 403, "{body}");
    let (code, _) = request(&url, "GET", "/api/v1/fleet", "Host: evil.example\r\n", "");
    assert_eq!(code, 403, "DNS rebinding reads are refused too");
    // curl-style JSON still flies: one drone takes off, the rest stayed down.
    let json = format!("{h}Content-Type: application/json\r\n");
    let end = Instant::now() + Duration::from_secs(20);
    while fleet(&url)["drones"][0]["connected"] != true && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(100));
    }
    let (code, body) = request(&url, "POST", "/api/v1/fleet/p1/takeoff", &json, "");
    assert_eq!(code, 202, "{body}");
    let end = Instant::now() + Duration::from_secs(20);
    let z = |f: &serde_json::Value, i: usize| f["drones"][i]["position"][2].as_f64().unwrap_or(0.0);
    let f = loop {
        let f = fleet(&url);
        if z(&f, 0) > 0.4 || Instant::now() > end {
            break f;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(z(&f, 0) > 0.4, "p1 did not climb: {f}");
    for (i, d) in f["drones"].as_array().unwrap().iter().enumerate().skip(1) {
        assert!(
            z(&f, i) < 0.05 && d["armed"] != true,
            "{} took off: {d}",
            d["name"]
        );
    }
}

#[test]
fn a_header_sent_halfway_is_closed_after_the_header_timeout() {
    let work = tempfile::tempdir().unwrap();
    let cfg = config(
        work.path(),
        &[("header_timeout_s = 10.0", "header_timeout_s = 1.0")],
    );
    let serve = Serve::start(work.path(), &["--config", &cfg]);
    let addr = serve.url.trim_start_matches("http://").to_string();
    let mut s = TcpStream::connect(&addr).unwrap();
    write!(s, "GET /api/v1/health HTTP/1.1\r\nHost: {addr}\r\n").unwrap();
    // Far beyond the 1 s timeout: a read that returns means the server closed it.
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let mut got = Vec::new();
    let r = s.read_to_end(&mut got);
    assert!(r.is_ok(), "the connection was not closed: {r:?}");
    let text = String::from_utf8_lossy(&got);
    assert!(
        text.is_empty() || text.starts_with("HTTP/1.1 408"),
        "{text}"
    );
    // A whole request is still answered.
    let (code, _) = request(&serve.url, "GET", "/api/v1/health", &host(&serve.url), "");
    assert_eq!(code, 200);
}

#[test]
fn at_the_connection_cap_the_operators_lane_still_answers() {
    let work = tempfile::tempdir().unwrap();
    let cfg = config(
        work.path(),
        &[
            ("max_connections = 256", "max_connections = 4"),
            ("header_timeout_s = 10.0", "header_timeout_s = 120.0"),
        ],
    );
    let serve = Serve::start(work.path(), &["--config", &cfg]);
    let url = serve.url.clone();
    let addr = url.trim_start_matches("http://").to_string();
    let h = host(&url);
    // Four idle connections fill the cap.
    let idle: Vec<TcpStream> = (0..4).map(|_| TcpStream::connect(&addr).unwrap()).collect();
    let end = Instant::now() + Duration::from_secs(20);
    let (code, body) = loop {
        let (code, body) = request(&url, "GET", "/api/v1/health", &h, "");
        if code == 503 || Instant::now() > end {
            break (code, body);
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(code, 503, "the cap was never reached: {body}");
    assert!(
        body.contains("\"unavailable\"") && body.contains("safety commands"),
        "{body}"
    );
    // The operator's lane: land (any body, as the e-stop), one drone's land and an abort
    // are served beyond the cap, while others are refused.
    let json = format!("{h}Content-Type: application/json\r\n");
    let (code, body) = request(&url, "POST", "/api/v1/fleet/land", &json, "{not json");
    assert_eq!(code, 202, "{body}");
    assert!(body.contains("\"drones\""), "{body}");
    let (code, body) = request(&url, "POST", "/api/v1/fleet/p1/land", &json, "");
    assert_eq!(code, 202, "{body}");
    // Served by the router (404: no such mission), not refused at the door.
    let (code, body) = request(&url, "POST", "/api/v1/missions/m-none/abort", &json, "");
    assert_eq!(code, 404, "{body}");
    let (code, _) = request(&url, "POST", "/api/v1/fleet/takeoff", &json, "");
    assert_eq!(code, 503);
    // A new connection can still emergency-stop.
    let (code, body) = request(&url, "POST", "/api/v1/emergency-stop", &json, "");
    assert_eq!(code, 200, "{body}");
    assert!(body.contains("\"stopped\""), "{body}");
    let (code, _) = request(&url, "POST", "/api/v1/missions", &json, "");
    assert_eq!(code, 503);
    // The spare connection went through the same checks: a foreign Origin is refused.
    let (code, _) = request(
        &url,
        "POST",
        "/api/v1/emergency-stop",
        &format!("{json}Origin: http://evil.example\r\n"),
        "",
    );
    assert_eq!(code, 403);
    drop(idle);
    let end = Instant::now() + Duration::from_secs(20);
    let f = loop {
        let (code, body) = request(&url, "GET", "/api/v1/fleet", &h, "");
        if code == 200 || Instant::now() > end {
            break serde_json::from_str::<serde_json::Value>(&body).unwrap_or_default();
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(
        f["emergency_stop_latched"], true,
        "the stop took effect: {f}"
    );
}

/// A connection from `from` (any address of the loopback network) to `addr`.
fn connect_from(from: std::net::IpAddr, addr: std::net::SocketAddr) -> std::io::Result<TcpStream> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let sock = tokio::net::TcpSocket::new_v4()?;
        sock.bind(std::net::SocketAddr::new(from, 0))?;
        let s = tokio::time::timeout(Duration::from_secs(5), sock.connect(addr))
            .await
            .map_err(|_| std::io::Error::other("connect timed out"))??;
        let s = s.into_std()?;
        s.set_nonblocking(false)?;
        Ok(s)
    })
}

/// `n` connections from `from` that each send a request head one byte every 100 ms and
/// never finish it (slowloris); a connection the server closes is opened again.
struct Trickler {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<u64>>,
}

impl Trickler {
    fn start(addr: std::net::SocketAddr, from: std::net::IpAddr, n: usize) -> Trickler {
        use std::sync::atomic::{AtomicBool, Ordering};
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap();
            rt.block_on(async move {
                let text = b"GET /api/v1/health HTTP/1.1\r\nX-Slow: ";
                let mut conns: Vec<Option<(tokio::net::TcpStream, usize)>> =
                    (0..n).map(|_| None).collect();
                let mut opened = 0u64;
                while !flag.load(Ordering::SeqCst) {
                    for c in conns.iter_mut() {
                        match c {
                            None => {
                                let Ok(sock) = tokio::net::TcpSocket::new_v4() else {
                                    continue;
                                };
                                if sock.bind(std::net::SocketAddr::new(from, 0)).is_err() {
                                    continue;
                                }
                                let conn = tokio::time::timeout(
                                    Duration::from_millis(200),
                                    sock.connect(addr),
                                );
                                if let Ok(Ok(s)) = conn.await {
                                    opened += 1;
                                    *c = Some((s, 0));
                                }
                            }
                            Some((s, at)) => {
                                let b = text.get(*at).copied().unwrap_or(b'a');
                                match s.try_write(&[b]) {
                                    Ok(_) => *at += 1,
                                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                                    Err(_) => *c = None,
                                }
                            }
                        }
                    }
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
                opened
            })
        });
        Trickler {
            stop,
            thread: Some(thread),
        }
    }

    /// Closes every connection; how many were opened in all.
    fn stop(mut self) -> u64 {
        self.stop.store(true, std::sync::atomic::Ordering::SeqCst);
        self.thread.take().map_or(0, |t| t.join().unwrap_or(0))
    }
}

impl Drop for Trickler {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::SeqCst);
    }
}

/// Polls `GET /api/v1/health` (from `from`) until it gets 503, for at most 20 s: the
/// limits are reached. Its body.
fn until_unavailable(url: &str, from: std::net::IpAddr) -> String {
    let addr = url.trim_start_matches("http://").parse().unwrap();
    let end = Instant::now() + Duration::from_secs(20);
    loop {
        let got = connect_from(from, addr)
            .and_then(|s| try_request(s, "GET", "/api/v1/health", &host(url), ""));
        match got {
            Ok((503, body)) => return body,
            other if Instant::now() > end => panic!("the limits were never reached: {other:?}"),
            _ => std::thread::sleep(Duration::from_millis(50)),
        }
    }
}

/// After the connections are gone: `GET /api/v1/fleet` once it answers again (20 s at
/// most).
fn fleet_when_free(url: &str) -> serde_json::Value {
    let addr = url.trim_start_matches("http://");
    let end = Instant::now() + Duration::from_secs(20);
    loop {
        let got = TcpStream::connect(addr)
            .and_then(|s| try_request(s, "GET", "/api/v1/fleet", &host(url), ""));
        match got {
            Ok((200, body)) => return serde_json::from_str(&body).unwrap(),
            other if Instant::now() > end => panic!("the server never answered again: {other:?}"),
            _ => std::thread::sleep(Duration::from_millis(50)),
        }
    }
}

/// Issue 22, reproduction 6: connections that trickle their request heads used to hold
/// every slot and every spare (the spares were handed out before anything was read), so
/// every emergency stop was reset. Now a connection beyond the limits is read first and
/// only an emergency stop is served; slow senders are closed or replaced.
#[test]
fn trickled_connections_cannot_starve_the_emergency_stop() {
    let work = tempfile::tempdir().unwrap();
    let cfg = config(
        work.path(),
        &[("max_connections = 256", "max_connections = 8")],
    );
    let serve = Serve::start(work.path(), &["--config", &cfg]);
    let url = serve.url.clone();
    let addr: std::net::SocketAddr = url.trim_start_matches("http://").parse().unwrap();
    let loopback: std::net::IpAddr = [127, 0, 0, 1].into();
    // Far more than the 8 slots and the 8 spares there were, from the operator's own
    // address (loopback is one client).
    let trickler = Trickler::start(addr, loopback, 150);
    let body = until_unavailable(&url, loopback);
    assert!(
        body.contains("\"unavailable\"") && body.contains("safety commands"),
        "{body}"
    );
    let json = format!("{}Content-Type: application/json\r\n", host(&url));
    for attempt in 0..5 {
        let got = TcpStream::connect(addr)
            .and_then(|s| try_request(s, "POST", "/api/v1/emergency-stop", &json, ""));
        match got {
            Ok((200, body)) => assert!(body.contains("\"stopped\""), "{body}"),
            other => panic!("emergency stop {attempt} did not get through: {other:?}"),
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let opened = trickler.stop();
    assert!(
        opened > 150,
        "the slow connections were never closed: {opened}"
    );
    let f = fleet_when_free(&url);
    assert_eq!(f["emergency_stop_latched"], true, "the fleet latched: {f}");
}

/// Issue 22, build item 5: one client (here 127.0.0.2, another address of the loopback
/// network) holds at most `[server] max_connections_per_client`; another client is
/// served as usual, and the first can still emergency-stop.
#[test]
fn one_client_holds_its_share_of_connections_and_no_more() {
    let work = tempfile::tempdir().unwrap();
    let cfg = config(
        work.path(),
        &[
            ("max_connections = 256", "max_connections = 16"),
            (
                "max_connections_per_client = 32",
                "max_connections_per_client = 4",
            ),
        ],
    );
    let serve = Serve::start(work.path(), &["--config", &cfg]);
    let url = serve.url.clone();
    let addr: std::net::SocketAddr = url.trim_start_matches("http://").parse().unwrap();
    let other: std::net::IpAddr = [127, 0, 0, 2].into();
    let trickler = Trickler::start(addr, other, 40);
    let body = until_unavailable(&url, other);
    assert!(body.contains("max_connections_per_client = 4"), "{body}");
    // The server is not full: 127.0.0.1 is served.
    for _ in 0..20 {
        let (code, body) = request(&url, "GET", "/api/v1/fleet", &host(&url), "");
        assert_eq!(code, 200, "{body}");
    }
    let json = format!("{}Content-Type: application/json\r\n", host(&url));
    let got = connect_from(other, addr)
        .and_then(|s| try_request(s, "POST", "/api/v1/emergency-stop", &json, ""));
    assert!(
        matches!(&got, Ok((200, b)) if b.contains("\"stopped\"")),
        "{got:?}"
    );
    trickler.stop();
    assert_eq!(fleet_when_free(&url)["emergency_stop_latched"], true);
}

/// VmRSS of a process, in MB.
fn rss_mb(pid: u32) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS in /proc/PID/status");
    kb / 1024.0
}

#[test]
fn a_thousand_missions_keep_the_server_under_60_mb() {
    let work = tempfile::tempdir().unwrap();
    let serve = Serve::start(work.path(), &[]);
    let url = serve.url.clone();
    let json = format!("{}Content-Type: application/json\r\n", host(&url));
    let before = rss_mb(serve.pid());
    for i in 0..1000 {
        let (code, body) = request(&url, "POST", "/api/v1/missions", &json, "{}");
        assert_eq!(code, 201, "mission {i}: {body}");
    }
    let after = rss_mb(serve.pid());
    println!("dacoop serve VmRSS: {before:.1} MB before, {after:.1} MB after 1000 missions");
    let (code, body) = request(&url, "GET", "/api/v1/missions", &host(&url), "");
    assert_eq!(code, 200);
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    let kept = v["missions"].as_array().unwrap().len();
    let cap = dacoop::gateway::config::GatewayConfig::builtin()
        .server
        .max_missions_kept;
    assert_eq!(kept, cap, "the newest {cap} are kept");
    assert!(after < 60.0, "{after:.1} MB after 1000 missions");
}

/// A recording in `dir/recordings` (where `serve` run in `dir` finds them): a short mission
/// flown by `dacoop run --sim`, its ticks repeated `times` over (a replay runs one decision
/// per tick, so a long recording is a long replay). Its id.
fn long_recording(dir: &Path, times: usize) -> String {
    let rec_dir = dir.join("recordings");
    let cfg = config(
        dir,
        &[
            (
                "recordings_dir = \"recordings\"",
                &format!("recordings_dir = \"{}\"", rec_dir.display()),
            ),
            ("max_duration_s = 100.0", "max_duration_s = 3.0"),
        ],
    );
    let out = common::dacoop(&["run", "--sim", "--config", &cfg]);
    assert!(out.status.success(), "{}", common::stderr(&out));
    let flown = std::path::PathBuf::from(common::json(&out)["recording"].as_str().unwrap());
    let text = std::fs::read_to_string(&flown).unwrap();
    let ticks: Vec<&str> = text
        .lines()
        .filter(|l| l.contains("\"kind\":\"tick\""))
        .collect();
    assert!(ticks.len() > 10, "{} ticks", ticks.len());
    let mut long = String::new();
    for l in text.lines().filter(|l| !l.contains("\"kind\":\"tick\"")) {
        if l.contains("\"kind\":\"summary\"") {
            for _ in 0..times {
                for t in &ticks {
                    long.push_str(t);
                    long.push('\n');
                }
            }
        }
        long.push_str(l);
        long.push('\n');
    }
    std::fs::write(rec_dir.join("long.jsonl"), long).unwrap();
    "long".into()
}

/// Issue 22, reproduction 9: a counterfactual replay (seconds of inference) needed no
/// token on a token server, and any number ran at once beside the control loop. Now with
/// a token it needs it (other reads do not), and replays run one at a time with a bounded
/// queue: a burst of them gets 503 `busy` for those beyond it, never a pile-up, and the
/// server answers replays again afterwards.
#[test]
fn counterfactual_replays_need_the_token_and_beyond_their_queue_get_busy() {
    let work = tempfile::tempdir().unwrap();
    let id = long_recording(work.path(), 200);
    let serve = Serve::start(work.path(), &["--token", "t0ken"]);
    let url = serve.url.clone();
    let path = format!("/api/v1/recordings/{id}/counterfactual?policy=default");
    let (code, body) = request(&url, "GET", &path, &host(&url), "");
    assert_eq!(code, 401, "{body}");
    assert!(body.contains("\"unauthorized\""), "{body}");
    let (code, body) = request(
        &url,
        "GET",
        &format!("/api/v1/recordings/{id}"),
        &host(&url),
        "",
    );
    assert_eq!(code, 200, "other reads need no token: {body}");
    let authed = format!("{}Authorization: Bearer t0ken\r\n", host(&url));
    let started = Instant::now();
    let (code, body) = request(&url, "GET", &path, &authed, "");
    let one = started.elapsed();
    assert_eq!(code, 200, "{body}");
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["action_agreement"], 1.0, "the policy that flew it");
    println!("one replay of the long recording: {one:?}");
    // Bursts of 8 at once: 1 runs and 2 wait, the rest are refused at once. (Retried a few
    // times in case a burst happened to be spread out over the replays' time.)
    let mut seen_busy = false;
    for _ in 0..5 {
        let gate = std::sync::Arc::new(std::sync::Barrier::new(8));
        let burst: Vec<_> = (0..8)
            .map(|_| {
                let (url, path, authed, gate) =
                    (url.clone(), path.clone(), authed.clone(), gate.clone());
                std::thread::spawn(move || {
                    let s = TcpStream::connect(url.trim_start_matches("http://")).unwrap();
                    gate.wait();
                    try_request(s, "GET", &path, &authed, "").unwrap()
                })
            })
            .collect();
        let answers: Vec<(u16, String)> = burst.into_iter().map(|t| t.join().unwrap()).collect();
        let ok = answers.iter().filter(|(c, _)| *c == 200).count();
        let busy = answers
            .iter()
            .filter(|(c, b)| *c == 503 && b.contains("\"busy\""))
            .count();
        assert_eq!(
            ok + busy,
            8,
            "only 200 or 503 busy: {:?}",
            answers.iter().map(|a| a.0).collect::<Vec<_>>()
        );
        assert!(ok >= 1, "one replay at least is run");
        assert!(ok <= 8 - busy);
        if busy > 0 {
            assert!(
                busy <= 5,
                "1 running and 2 waiting are served: {busy} refused"
            );
            seen_busy = true;
            break;
        }
    }
    assert!(seen_busy, "8 replays at once, none refused");
    // The queue drains: replays are served again.
    let (code, body) = request(&url, "GET", &path, &authed, "");
    assert_eq!(code, 200, "{body}");
}

/// Polls `GET path` until `ok` holds of its JSON, within `within`.
fn poll(
    url: &str,
    path: &str,
    within: Duration,
    what: &str,
    ok: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let deadline = Instant::now() + within;
    loop {
        let (_, v) = common::http(url, "GET", path, None);
        if ok(&v) {
            return v;
        }
        assert!(Instant::now() < deadline, "{what}: {v:#}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The pre-flight check of `name`'s `check`, from the table.
fn preflight_check(v: &serde_json::Value, name: &str, check: &str) -> serde_json::Value {
    v["drones"]
        .as_array()
        .and_then(|d| d.iter().find(|d| d["name"] == name))
        .and_then(|d| {
            d["checks"]
                .as_array()?
                .iter()
                .find(|c| c["check"] == check)
                .cloned()
        })
        .unwrap_or_default()
}

/// Pre-flight: a Crazyflie whose battery is flat, or whose supervisor locked after an
/// emergency stop, keeps the whole fleet on the ground: a takeoff, a mission start and a
/// campaign are 409 `preflight_failed` naming the drone and the check, and no vehicle
/// gets a flight setpoint.
#[test]
fn a_drone_that_fails_preflight_keeps_the_fleet_on_the_ground() {
    let work = tempfile::tempdir().unwrap();
    let serve = Serve::start(work.path(), &[]);
    let url = serve.url.as_str();
    let v = poll(
        url,
        "/api/v1/preflight",
        Duration::from_secs(30),
        "every check passes",
        |v| v["ok"] == true,
    );
    assert_eq!(v["drones"].as_array().unwrap().len(), 4, "{v:#}");
    let (status, _) = common::http(
        url,
        "POST",
        "/api/v1/sim/faults",
        Some(r#"{"battery_v": {"p3": 3.0}}"#),
    );
    assert_eq!(status, 200);
    let v = poll(
        url,
        "/api/v1/preflight",
        Duration::from_secs(10),
        "p3's flat battery seen",
        |v| preflight_check(v, "p3", "battery")["ok"] == false,
    );
    assert_eq!(v["ok"], false);
    assert!(preflight_check(&v, "p1", "battery")["ok"] == true, "{v:#}");
    let refused = |method: &str, path: &str, body: Option<&str>, needle: &str| {
        let (status, e) = common::http(url, method, path, body);
        assert_eq!(status, 409, "{path}: {e}");
        assert_eq!(e["error"]["code"], "preflight_failed", "{path}: {e}");
        let msg = e["error"]["message"].as_str().unwrap_or_default();
        assert!(
            msg.contains(needle) && !msg.contains("p1:"),
            "{path}: {msg}"
        );
    };
    let needle = "p3: battery (3.00 V below min_battery_v.crazyflie 3.50 V)";
    refused("POST", "/api/v1/fleet/takeoff", None, needle);
    refused("POST", "/api/v1/fleet/p3/takeoff", None, needle);
    let (_, m) = common::http(url, "POST", "/api/v1/missions", Some("{}"));
    let start = format!("/api/v1/missions/{}/start", m["id"].as_str().unwrap());
    refused("POST", &start, None, needle);
    refused(
        "POST",
        "/api/v1/campaigns",
        Some(r#"{"trials": 1}"#),
        needle,
    );
    // Charged again, then an emergency stop: the Crazyflie's supervisor locks, and only a
    // restart frees it.
    let (status, _) = common::http(
        url,
        "POST",
        "/api/v1/sim/faults",
        Some(r#"{"battery_v": {"p3": 4.1}}"#),
    );
    assert_eq!(status, 200);
    poll(
        url,
        "/api/v1/preflight",
        Duration::from_secs(10),
        "p3 charged",
        |v| preflight_check(v, "p3", "battery")["ok"] == true,
    );
    assert_eq!(
        common::http(url, "POST", "/api/v1/emergency-stop", None).0,
        200
    );
    assert_eq!(
        common::http(url, "DELETE", "/api/v1/emergency-stop", None).0,
        200
    );
    poll(
        url,
        "/api/v1/preflight",
        Duration::from_secs(10),
        "p3's supervisor locked",
        |v| preflight_check(v, "p3", "ready")["ok"] == false,
    );
    refused("POST", &start, None, "p3: ready (supervisor locked");
    // Nothing was ever asked to fly.
    let (_, sim) = common::http(url, "GET", "/api/v1/sim", None);
    for v in sim["vehicles"].as_array().unwrap() {
        assert_eq!(v["setpoints_rx"], 0, "{v}");
        assert_eq!(v["armed"], false, "{v}");
    }
}

/// A live stream opened from `from`, with extra header lines `head`: (status code, the
/// response's head and whatever came with it, the open connection).
fn open_live(url: &str, from: std::net::IpAddr, head: &str) -> (u16, String, TcpStream) {
    let addr: std::net::SocketAddr = url.trim_start_matches("http://").parse().unwrap();
    let mut s = connect_from(from, addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        s,
        "GET /api/v1/live HTTP/1.1\r\n{}{head}Accept: text/event-stream\r\n\r\n",
        host(url)
    )
    .unwrap();
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    while !got.windows(4).any(|w| w == b"\r\n\r\n") {
        let n = s.read(&mut buf).expect("the live stream's response head");
        assert!(
            n > 0,
            "closed before a response head: {:?}",
            String::from_utf8_lossy(&got)
        );
        got.extend_from_slice(&buf[..n]);
    }
    let text = String::from_utf8_lossy(&got).into_owned();
    let code = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap();
    (code, text, s)
}

/// Issue 33, build item 4: viewers alone never fill a client's connections. A client
/// holds at most `[server] max_live_streams_per_client` live streams (429
/// `too_many_streams` beyond, naming the key); with them all open, land and health are
/// still served; a stream closed gives its place back. Behind a proxy of
/// `trusted_proxies`, `X-Forwarded-For` names the client (and the proxy's connections
/// hold no client's share); from any other address the header is ignored.
#[test]
fn live_streams_have_their_own_cap_per_client_and_proxies_name_their_clients() {
    let work = tempfile::tempdir().unwrap();
    let cfg = config(
        work.path(),
        &[
            (
                "max_connections_per_client = 32",
                "max_connections_per_client = 4",
            ),
            (
                "# max_live_streams_per_client = 24",
                "max_live_streams_per_client = 2",
            ),
            ("trusted_proxies = []", "trusted_proxies = [\"127.0.0.1\"]"),
        ],
    );
    let serve = Serve::start(work.path(), &["--config", &cfg]);
    let url = serve.url.clone();
    let proxy: std::net::IpAddr = [127, 0, 0, 1].into();
    let other: std::net::IpAddr = [127, 0, 0, 2].into();
    let xff = |c: &str| format!("X-Forwarded-For: {c}\r\n");

    // An untrusted address: its header is ignored, so its streams are its own.
    let (c1, t1, s1) = open_live(&url, other, &xff("10.0.0.5"));
    let (c2, t2, _s2) = open_live(&url, other, &xff("10.0.0.6"));
    assert_eq!((c1, c2), (200, 200), "{t1}\n{t2}");
    let (c3, t3, _) = open_live(&url, other, &xff("10.0.0.7"));
    assert_eq!(c3, 429, "{t3}");
    assert!(
        t3.contains("too_many_streams")
            && t3.contains("127.0.0.2")
            && t3.contains("max_live_streams_per_client"),
        "{t3}"
    );
    // With its streams open, the same client's commands are served.
    let addr: std::net::SocketAddr = url.trim_start_matches("http://").parse().unwrap();
    let json = format!("{}Content-Type: application/json\r\n", host(&url));
    let health = connect_from(other, addr)
        .and_then(|s| try_request(s, "GET", "/api/v1/health", &host(&url), ""));
    assert!(matches!(&health, Ok((200, _))), "{health:?}");
    let land = connect_from(other, addr)
        .and_then(|s| try_request(s, "POST", "/api/v1/fleet/land", &json, "not json"));
    assert!(matches!(&land, Ok((202, _))), "{land:?}");
    // A stream closed gives its place back (the server notices at its next frame).
    drop(s1);
    let t0 = Instant::now();
    let back = loop {
        let (c, t, s) = open_live(&url, other, "");
        if c == 200 {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the closed stream's place never came back: {t}"
        );
        std::thread::sleep(Duration::from_millis(50)); // poll interval
    };
    drop(back);

    // Through the trusted proxy: two streams per forwarded client.
    let mut held = Vec::new();
    for c in ["10.0.0.1", "10.0.0.1"] {
        let (code, t, s) = open_live(&url, proxy, &xff(c));
        assert_eq!(code, 200, "{c}: {t}");
        held.push(s);
    }
    let (code, t, _) = open_live(&url, proxy, &xff("10.0.0.1"));
    assert_eq!(code, 429, "{t}");
    assert!(
        t.contains("10.0.0.1"),
        "the refusal names the forwarded client: {t}"
    );
    // Other clients behind it are served, past the proxy's own address's connection
    // share (4): the proxy carries many clients.
    for c in ["10.0.0.2", "10.0.0.2", "10.0.0.3"] {
        let (code, t, s) = open_live(&url, proxy, &xff(c));
        assert_eq!(code, 200, "{c}: {t}");
        held.push(s);
    }
    assert_eq!(held.len(), 5);
    let (code, body) = request(&url, "GET", "/api/v1/health", &host(&url), "");
    assert_eq!(code, 200, "{body}");
}

/// A heading model (the paper's ME) named in a mission is flown as its headings: every
/// pursuer turns by its action's a·15° from its own heading (within the 30° turn limit),
/// the field planned with zero (λ, η), and the counterfactual replay of the same model
/// on its own recording agrees with every decision.
#[test]
fn a_heading_model_named_in_a_mission_is_flown_as_its_headings() {
    use dacoop::geom::Vec2;
    use dacoop::pursuit::{action_heading, turn_limit, EnvConfig};
    let work = tempfile::tempdir().unwrap();
    let policies = work.path().join("policies");
    std::fs::create_dir(&policies).unwrap();
    let me = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/policies/me.onnx");
    std::fs::copy(me, policies.join("me.onnx")).unwrap();
    let serve = Serve::start(work.path(), &[]);
    let url = serve.url.as_str();
    let (status, m) = common::http(
        url,
        "POST",
        "/api/v1/missions",
        Some(r#"{"policy": "me.onnx", "max_duration_s": 6}"#),
    );
    assert_eq!(status, 201, "{m}");
    let id = m["id"].as_str().unwrap().to_string();
    let (status, started) =
        common::http(url, "POST", &format!("/api/v1/missions/{id}/start"), None);
    assert_eq!(status, 202, "{started}");
    let done = poll(
        url,
        &format!("/api/v1/missions/{id}"),
        Duration::from_secs(90),
        "the mission lands",
        |v| v["phase"] == "landed",
    );
    let outcome = done["outcome"].as_str().unwrap_or_default();
    assert!(
        ["captured", "timeout", "collision"].contains(&outcome),
        "{done:#}"
    );
    let rec = done["recording"].as_str().expect("a recording id");
    let path = work.path().join("recordings").join(format!("{rec}.jsonl"));
    let lines = dacoop::record::read(&path).unwrap();
    let ticks: Vec<&serde_json::Value> = lines.iter().filter(|l| l["kind"] == "tick").collect();
    assert!(ticks.len() > 10, "{} ticks", ticks.len());
    let limit = EnvConfig::default().turn_limit;
    let v2 = |v: &serde_json::Value| Vec2::new(v[0].as_f64().unwrap(), v[1].as_f64().unwrap());
    let (mut checked, mut turned) = (0, 0);
    for pair in ticks.windows(2) {
        let (before, now) = (pair[0], pair[1]);
        if now["step"].as_u64() != before["step"].as_u64().map(|s| s + 1) {
            continue;
        }
        for (k, p) in now["pursuers"].as_array().unwrap().iter().enumerate() {
            assert_eq!(
                (p["lambda"].as_f64(), p["eta"].as_f64()),
                (Some(0.0), Some(0.0))
            );
            let own = v2(&before["pursuers"][k]["heading"]);
            let a = p["action"].as_u64().expect("an action") as u8;
            let want = turn_limit(own, action_heading(a, own), limit);
            let got = v2(&p["heading"]);
            assert!(
                (got - want).norm() < 1e-9,
                "step {} pursuer {k}: action {a} from {own:?} flies {want:?}, recorded {got:?}",
                now["step"]
            );
            checked += 1;
            turned += usize::from((got - own).norm() > 1e-3);
        }
    }
    assert!(
        checked > 30 && turned > 0,
        "{checked} checked, {turned} turned"
    );
    let (status, cf) = common::http(
        url,
        "GET",
        &format!("/api/v1/recordings/{rec}/counterfactual?policy=me.onnx"),
        None,
    );
    assert_eq!(status, 200, "{cf}");
    assert_eq!(cf["action_agreement"], 1.0, "{cf:#}");
    assert!(
        cf["heading_diff_max_deg"].as_f64().unwrap() < 1e-6,
        "{cf:#}"
    );
}
