//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod proc;
pub mod slurm;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Whether `CI` is set (non-empty): there a missing fixture or peer fails the test.
pub fn in_ci() -> bool {
    std::env::var_os("CI").is_some_and(|v| !v.is_empty())
}

/// The running test's name (libtest names each test's thread after it).
pub fn test_name() -> String {
    std::thread::current()
        .name()
        .unwrap_or("unnamed test")
        .to_string()
}

/// A test that cannot run here because `why` (what is missing, and how to get it). Under
/// CI that is a failure; elsewhere it prints `SKIPPED <test>: <why>` to the process's
/// stderr, past libtest's capture (which takes only the print macros' output), so a plain
/// `cargo test` shows it. The caller returns right after.
pub fn skip(test: &str, why: &str) {
    if in_ci() {
        panic!("{test} cannot run: {why}; CI must provide it (.ci/run does)");
    }
    skipped(test, why);
}

/// The `SKIPPED` line alone, for a test whose missing piece is the machine's, not a
/// fixture or peer CI could install (so it does not fail under CI).
pub fn skipped(test: &str, why: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr().lock(), "SKIPPED {test}: {why}");
}

/// `../shared/fixtures`, or None (after [`skip`]) where it is missing.
pub fn fixtures() -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures");
    if p.join("policies/dacoop_a_authors.onnx").exists() {
        Some(p)
    } else {
        skip(
            &test_name(),
            &format!(
                "{} is missing (the authors' fixtures: check out ../shared beside the crate)",
                p.display()
            ),
        );
        None
    }
}

/// Returns early from a test when the fixtures are missing.
#[macro_export]
macro_rules! need_fixtures {
    () => {
        match common::fixtures() {
            Some(p) => p,
            None => return,
        }
    };
}

/// Runs the `dacoop` binary.
pub fn dacoop(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dacoop"))
        .args(args)
        .output()
        .expect("run dacoop")
}

/// stdout as text.
pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// stderr as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Asserts the command failed with exactly one non-empty stderr line starting with
/// "error" and containing every one of `needles`, and did not panic.
pub fn assert_one_line_error(o: &Output, needles: &[&str]) {
    let err = stderr(o);
    assert!(
        !o.status.success(),
        "expected failure, got success; stdout: {}",
        stdout(o)
    );
    assert!(!err.contains("panicked"), "panicked: {err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one error line, got: {err}");
    assert!(
        lines[0].starts_with("error"),
        "not an error line: {}",
        lines[0]
    );
    for n in needles {
        assert!(
            lines[0].contains(n),
            "error line {:?} does not mention {n:?}",
            lines[0]
        );
    }
}

/// Parses `dacoop validate --json` output.
pub fn json(o: &Output) -> serde_json::Value {
    assert!(o.status.success(), "dacoop failed: {}", stderr(o));
    serde_json::from_slice(&o.stdout).expect("one JSON object on stdout")
}

/// Writes a copy of the ONNX model `src` to `dst` after `edit` changes its protobuf.
pub fn onnx_variant(src: &Path, dst: &Path, edit: impl FnOnce(&mut tract_onnx::pb::ModelProto)) {
    use prost::Message;
    let bytes = std::fs::read(src).expect("read model");
    let mut model = tract_onnx::pb::ModelProto::decode(bytes.as_slice()).expect("decode model");
    edit(&mut model);
    std::fs::write(dst, model.encode_to_vec()).expect("write model");
}

/// Sets the dimensions of a value's tensor type (`Some(n)` fixed, `None` symbolic).
pub fn set_dims(v: &mut tract_onnx::pb::ValueInfoProto, dims: &[Result<i64, &str>]) {
    use tract_onnx::pb::tensor_shape_proto::{dimension::Value, Dimension};
    use tract_onnx::pb::type_proto;
    let Some(type_proto::Value::TensorType(t)) = v.r#type.as_mut().and_then(|t| t.value.as_mut())
    else {
        panic!("value {} has no tensor type", v.name)
    };
    let shape = t.shape.get_or_insert_with(Default::default);
    shape.dim = dims
        .iter()
        .map(|d| Dimension {
            denotation: String::new(),
            value: Some(match d {
                Ok(n) => Value::DimValue(*n),
                Err(s) => Value::DimParam(s.to_string()),
            }),
        })
        .collect();
}

/// Renames graph value `from` to `to` everywhere it appears.
pub fn rename_value(g: &mut tract_onnx::pb::GraphProto, from: &str, to: &str) {
    for v in g
        .input
        .iter_mut()
        .chain(g.output.iter_mut())
        .chain(g.value_info.iter_mut())
    {
        if v.name == from {
            v.name = to.to_string();
        }
    }
    for n in &mut g.node {
        for s in n.input.iter_mut().chain(n.output.iter_mut()) {
            if s == from {
                *s = to.to_string();
            }
        }
    }
}

/// Writes `text` to `dir/name` and returns the path as a string.
pub fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("write test file");
    p.to_str().expect("utf-8 path").to_string()
}

/// The cargo target directory: `CARGO_TARGET_DIR` (relative to the crate) or `target/`.
pub fn target_dir() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    match std::env::var_os("CARGO_TARGET_DIR").filter(|v| !v.is_empty()) {
        Some(d) => root.join(d),
        None => root.join("target"),
    }
}

/// The Python interpreter that runs the peers: `DACOOP_PYTHON` when set, else the virtual
/// environment `.ci/run` makes (`target/pyenv/bin/python3`) when it exists, else
/// `python3` on the PATH.
pub fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("DACOOP_PYTHON").filter(|v| !v.is_empty()) {
        return PathBuf::from(p);
    }
    let venv = target_dir().join("pyenv/bin/python3");
    if venv.exists() {
        return venv;
    }
    PathBuf::from("python3")
}

/// Whether the Python interpreter can import `module`.
pub fn python_has(module: &str) -> bool {
    Command::new(python())
        .args(["-c", &format!("import {module}")])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// True when the Python peer `module` (PyPI package `pip`) is importable; otherwise
/// [`skip`]s the running test and returns false.
pub fn require_python(module: &str, pip: &str) -> bool {
    if python_has(module) {
        return true;
    }
    skip(
        &test_name(),
        &format!(
            "{} cannot import {module} (PyPI {pip}); `.ci/run` installs tests/requirements.txt \
             into target/pyenv, or set DACOOP_PYTHON to a Python that has it",
            python().display()
        ),
    );
    false
}

/// A Python peer script whose stdout JSON lines are collected as they arrive; killed
/// however the test ends.
pub struct PythonPeer {
    child: std::process::Child,
    lines: std::sync::Arc<std::sync::Mutex<Vec<serde_json::Value>>>,
}

impl PythonPeer {
    /// Starts `tests/support/<script>` with `args`.
    pub fn spawn(script: &str, args: &[&str]) -> PythonPeer {
        use std::io::BufRead;
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/support")
            .join(script);
        let mut child = Command::new(python())
            .arg(path)
            .args(args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| panic!("start {}: {e}", python().display()));
        let stdout = child.stdout.take().expect("stdout");
        let lines: std::sync::Arc<std::sync::Mutex<Vec<serde_json::Value>>> = Default::default();
        let sink = lines.clone();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stdout)
                .lines()
                .map_while(Result::ok)
            {
                if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) {
                    sink.lock().unwrap_or_else(|p| p.into_inner()).push(v);
                }
            }
        });
        PythonPeer { child, lines }
    }

    /// The JSON lines received so far.
    pub fn lines(&self) -> Vec<serde_json::Value> {
        self.lines.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

impl Drop for PythonPeer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The fixed-parameter APF policy (the paper's λ, η), for flights that test the gateway
/// rather than a learned policy.
pub fn apf() -> std::sync::Arc<dyn dacoop::policy::Policy> {
    dacoop::policy::from_spec("apf", 4000.0 / 7.0, 1e7, false).unwrap()
}

/// Polls `cond` every 20 ms until it holds, or fails the test naming `what` after
/// `within`.
pub async fn until(within: std::time::Duration, what: &str, mut cond: impl FnMut() -> bool) {
    let t = std::time::Instant::now();
    while !cond() {
        assert!(t.elapsed() < within, "{what}: not within {within:?}");
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
}

/// Polls `cond` every 10 ms until it holds (true) or `timeout` passes (false).
pub async fn wait_until(timeout: std::time::Duration, mut cond: impl FnMut() -> bool) -> bool {
    let end = std::time::Instant::now() + timeout;
    loop {
        if cond() {
            return true;
        }
        if std::time::Instant::now() > end {
            return false;
        }
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
}

/// One HTTP/1.1 request as curl sends it (JSON content type, the body if any):
/// (status, JSON body or null).
pub fn http(url: &str, method: &str, path: &str, body: Option<&str>) -> (u16, serde_json::Value) {
    try_http(url, method, path, body).unwrap_or_else(|e| panic!("{method} {path} to {url}: {e}"))
}

/// [`http`], or the I/O error when the server cannot be reached or hangs up (a server that
/// has exited).
pub fn try_http(
    url: &str,
    method: &str,
    path: &str,
    body: Option<&str>,
) -> std::io::Result<(u16, serde_json::Value)> {
    use std::io::{Read, Write};
    let host = url.trim_start_matches("http://");
    let body = body.unwrap_or("");
    let mut s = std::net::TcpStream::connect(host)?;
    s.set_read_timeout(Some(std::time::Duration::from_secs(30)))?;
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n\
         Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )?;
    let mut text = String::new();
    s.read_to_string(&mut text)?;
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let json = text
        .split_once("\r\n\r\n")
        .and_then(|(_, b)| serde_json::from_str(b).ok())
        .unwrap_or(serde_json::Value::Null);
    Ok((status, json))
}

/// A `dacoop serve --sim` process on a free loopback port, killed when dropped.
pub struct Serve {
    child: std::process::Child,
    /// `http://127.0.0.1:PORT`, as the server printed it.
    pub url: String,
    /// The rest of its stdout (kept open: a closed pipe would fail its next print).
    out: std::io::BufReader<std::process::ChildStdout>,
}

impl Serve {
    /// Starts it in `dir` (its recordings go there) with `extra` arguments.
    pub fn start(dir: &Path, extra: &[&str]) -> Serve {
        use std::io::BufRead;
        let mut child = Command::new(env!("CARGO_BIN_EXE_dacoop"))
            .args(["serve", "--sim", "--bind", "127.0.0.1:0"])
            .args(extra)
            .current_dir(dir)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("start dacoop serve");
        // The first stdout line names the URL.
        let mut line = String::new();
        let mut out = std::io::BufReader::new(child.stdout.take().expect("piped stdout"));
        out.read_line(&mut line)
            .expect("read the server's first line");
        let url = line
            .split_whitespace()
            .find(|w| w.starts_with("http://"))
            .unwrap_or_else(|| panic!("no URL in {line:?}"))
            .trim_end_matches('/')
            .to_string();
        Serve { child, url, out }
    }

    /// The next line the server prints on stdout ("" at its end).
    pub fn next_line(&mut self) -> String {
        use std::io::BufRead;
        let mut line = String::new();
        let _ = self.out.read_line(&mut line);
        line
    }

    /// The process id (to read its memory from /proc).
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Whether the process is still running.
    pub fn running(&mut self) -> bool {
        self.child.try_wait().is_ok_and(|s| s.is_none())
    }
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Four drones for the simulated fleet (two PX4s and a Crazyflie pursuing, a PX4 evader,
/// spread over the training arena) flying the apf baseline for up to 60 s, recording under
/// `dir/rec`; `safety` adds keys to `[safety]`. The link URIs are placeholders: `--sim`
/// points them at the simulated fleet.
pub fn four_drone_config(dir: &Path, safety: &str) -> String {
    format!(
        r#"
arena = "training"
policy = "apf"
max_duration_s = 60.0
seed = 3
recordings_dir = "{rec}"
[mocap]
uri = "vrpn://127.0.0.1:3883"
sim_rate_hz = 100.0
[safety]
setup_timeout_s = 20.0
link_loss_s = 1.5
{safety}
[[drone]]
name = "p1"
role = "pursuer"
link = "udpout:127.0.0.1:14601"
start = [0.5, 0.5]
[[drone]]
name = "p2"
role = "pursuer"
link = "udpout:127.0.0.1:14602"
start = [1.5, 0.5]
[[drone]]
name = "p3"
role = "pursuer"
link = "udp://127.0.0.1:19850"
start = [2.5, 0.5]
[[drone]]
name = "evader"
role = "evader"
link = "udpout:127.0.0.1:14603"
start = [1.8, 4.5]
"#,
        rec = dir.join("rec").display()
    )
}
