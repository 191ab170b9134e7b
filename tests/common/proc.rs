//! A `dacoop` process under test: its output collected line by line, signals, its exit.

use std::io::{BufRead, Read};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;

/// A `dacoop` process whose stdout and stderr lines are collected as they come.
pub struct Proc {
    pub child: Child,
    /// Its stdout and stderr lines so far.
    pub out: Arc<Mutex<Vec<String>>>,
    pub err: Arc<Mutex<Vec<String>>>,
}

impl Proc {
    pub fn spawn(dir: &Path, args: &[&str]) -> Proc {
        let mut child = Command::new(env!("CARGO_BIN_EXE_dacoop"))
            .args(args)
            .current_dir(dir)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start dacoop");
        let collect = |r: Box<dyn Read + Send>| {
            let lines: Arc<Mutex<Vec<String>>> = Arc::default();
            let sink = lines.clone();
            std::thread::spawn(move || {
                for l in std::io::BufReader::new(r).lines().map_while(Result::ok) {
                    sink.lock().unwrap().push(l);
                }
            });
            lines
        };
        let out = collect(Box::new(child.stdout.take().unwrap()));
        let err = collect(Box::new(child.stderr.take().unwrap()));
        Proc { child, out, err }
    }

    pub fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([&format!("-{sig}"), &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(ok.success(), "kill -{sig}");
    }

    pub fn wait_exit(&mut self, within: Duration) -> std::process::ExitStatus {
        let t = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                // Let the reader threads take the last lines.
                std::thread::sleep(Duration::from_millis(100));
                return s;
            }
            assert!(
                t.elapsed() < within,
                "still running after {within:?}; stderr: {:?}",
                self.err.lock().unwrap()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    pub fn stdout(&self) -> String {
        self.out.lock().unwrap().join("\n")
    }

    /// The simulated fleet's report, printed as the process exits.
    pub fn sim_report(&self) -> Vec<Value> {
        let err = self.err.lock().unwrap();
        let line = err
            .iter()
            .find_map(|l| l.strip_prefix("simulated fleet at exit: "))
            .unwrap_or_else(|| panic!("no simulated fleet report in {err:?}"));
        serde_json::from_str::<Vec<Value>>(line).expect("the report is JSON")
    }

    /// `http://127.0.0.1:PORT` once `serve` has printed it.
    pub fn url(&self) -> String {
        wait(Duration::from_secs(30), "the server's URL", || {
            self.out
                .lock()
                .unwrap()
                .iter()
                .any(|l| l.contains("http://"))
        });
        let out = self.out.lock().unwrap();
        let line = out.iter().find(|l| l.contains("http://")).unwrap();
        line.split_whitespace()
            .find(|w| w.starts_with("http://"))
            .unwrap()
            .trim_end_matches('/')
            .to_string()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn wait(within: Duration, what: &str, mut cond: impl FnMut() -> bool) {
    let t = Instant::now();
    while !cond() {
        assert!(t.elapsed() < within, "{what}: not within {within:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}
