//! `dacoop serve --sim` over real sockets: the README's scripting example
//! (`examples/mission.py`, Python's standard library as the HTTP client) flies a mission
//! and downloads its recording; the dashboard's files are served.

mod common;

use std::io::{Read, Write};
use std::path::Path;
use std::process::Command;

use common::Serve;

/// A plain HTTP/1.0 GET: (status line, headers and body as text).
fn get(url: &str, path: &str) -> (String, String) {
    let addr = url.trim_start_matches("http://");
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    write!(s, "GET {path} HTTP/1.0\r\nHost: x\r\n\r\n").unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    let status = text.lines().next().unwrap_or("").to_string();
    (status, text)
}

#[test]
fn the_scripting_example_flies_a_mission_and_downloads_its_recording() {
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
