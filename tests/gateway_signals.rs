//! Shutdown lands: SIGTERM and SIGINT to `dacoop serve --sim`, `dacoop run --sim` and
//! `dacoop campaign --sim`,
//! after a manual takeoff and during a mission, make the gateway land every drone under
//! command and exit 0; a second signal is the emergency stop. What the simulated vehicles
//! did is read from the report the process prints as it exits (height, motors, and which
//! of the vehicles' own failsafes fired: none, when the gateway landed them).

mod common;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use common::proc::{wait, Proc};

use serde_json::Value;

fn config(dir: &Path) -> String {
    let p = dir.join("gateway.toml");
    std::fs::write(&p, common::four_drone_config(dir, "")).unwrap();
    p.to_string_lossy().into_owned()
}

/// One HTTP/1.1 request as curl sends it: (status, JSON body).
fn request(url: &str, method: &str, path: &str, body: &str) -> (u16, Value) {
    common::http(url, method, path, Some(body))
}

fn all_airborne(url: &str) -> bool {
    let (_, fleet) = request(url, "GET", "/api/v1/fleet", "");
    fleet["drones"].as_array().is_some_and(|ds| {
        ds.iter()
            .all(|d| d["position"][2].as_f64().is_some_and(|z| z > 0.4))
    })
}

/// Every vehicle down, motors off, and none of their own failsafes fired.
fn landed_under_command(report: &[Value]) {
    assert_eq!(report.len(), 4, "{report:?}");
    for v in report {
        assert!(v["z_m"].as_f64().unwrap() < 0.05, "{v}");
        assert_eq!(v["armed"], false, "{v}");
        assert_eq!(v["failsafes"], serde_json::json!([]), "{v}");
        assert_eq!(v["emergency_stopped"], false, "{v}");
    }
}

#[test]
fn sigterm_after_a_manual_takeoff_lands_every_drone_and_exits_0() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let mut serve = Proc::spawn(
        dir.path(),
        &["serve", "--sim", "--config", &cfg, "--bind", "127.0.0.1:0"],
    );
    let url = serve.url();
    let (code, body) = request(&url, "POST", "/api/v1/fleet/takeoff", "{}");
    assert_eq!(code, 202, "{body}");
    wait(Duration::from_secs(20), "every drone airborne", || {
        all_airborne(&url)
    });
    serve.signal("TERM");
    let status = serve.wait_exit(Duration::from_secs(45));
    assert!(status.success(), "{status:?}");
    landed_under_command(&serve.sim_report());
}

#[test]
fn sigint_during_a_mission_lands_every_drone_and_exits_0() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let mut serve = Proc::spawn(
        dir.path(),
        &["serve", "--sim", "--config", &cfg, "--bind", "127.0.0.1:0"],
    );
    let url = serve.url();
    let (code, m) = request(&url, "POST", "/api/v1/missions", "{}");
    assert_eq!(code, 201, "{m}");
    let id = m["id"].as_str().unwrap().to_string();
    let (code, _) = request(&url, "POST", &format!("/api/v1/missions/{id}/start"), "");
    assert_eq!(code, 202);
    wait(Duration::from_secs(30), "pursuing", || {
        request(&url, "GET", &format!("/api/v1/missions/{id}"), "").1["phase"] == "pursuing"
    });
    serve.signal("INT");
    let status = serve.wait_exit(Duration::from_secs(45));
    assert!(status.success(), "{status:?}");
    landed_under_command(&serve.sim_report());
    // The mission ended aborted and landed, and its recording says so.
    let rec = dir.path().join("rec").join(format!("{id}.jsonl"));
    let lines = dacoop::record::read(&rec).unwrap();
    let last = lines.last().unwrap();
    assert_eq!(last["kind"], "summary", "{last}");
    assert_eq!(last["summary"]["outcome"], "aborted");
    let phases = last["summary"]["phases"].as_array().unwrap();
    assert_eq!(phases.last().unwrap()[0], "landed", "{phases:?}");
}

#[test]
fn a_second_signal_is_the_emergency_stop() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let mut serve = Proc::spawn(
        dir.path(),
        &["serve", "--sim", "--config", &cfg, "--bind", "127.0.0.1:0"],
    );
    let url = serve.url();
    let (code, _) = request(&url, "POST", "/api/v1/fleet/takeoff", "{}");
    assert_eq!(code, 202);
    wait(Duration::from_secs(20), "every drone airborne", || {
        all_airborne(&url)
    });
    serve.signal("TERM");
    wait(Duration::from_secs(5), "the landing to begin", || {
        serve
            .err
            .lock()
            .unwrap()
            .iter()
            .any(|l| l.contains("landing"))
    });
    serve.signal("TERM");
    let status = serve.wait_exit(Duration::from_secs(20));
    // 4: the emergency stop cut motors in the air (0 is "landed under command" only).
    assert_eq!(status.code(), Some(4), "{status:?}");
    assert!(
        serve
            .err
            .lock()
            .unwrap()
            .iter()
            .any(|l| l.contains("cut the motors of") && l.contains("p1")),
        "stderr does not name the drones"
    );
    for v in serve.sim_report() {
        assert_eq!(v["emergency_stopped"], true, "{v}");
        assert_eq!(v["armed"], false, "{v}");
    }
}

#[test]
fn sigterm_during_dacoop_run_lands_every_drone_and_exits_0() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let mut run = Proc::spawn(dir.path(), &["run", "--sim", "--config", &cfg]);
    // Pursuing: the recording has tick lines.
    wait(Duration::from_secs(40), "the pursuit", || {
        // The mission's lines (its .mcap twin is beside them).
        std::fs::read_dir(dir.path().join("rec"))
            .ok()
            .and_then(|d| {
                d.filter_map(|e| e.ok())
                    .find(|e| e.path().extension().is_some_and(|x| x == "jsonl"))
            })
            .and_then(|e| std::fs::read_to_string(e.path()).ok())
            .is_some_and(|t| t.contains("\"pursuing\""))
    });
    run.signal("TERM");
    let status = run.wait_exit(Duration::from_secs(45));
    assert!(status.success(), "{status:?}");
    let summary: Value = serde_json::from_str(&run.stdout()).expect("the summary");
    assert_eq!(summary["outcome"], "aborted", "{summary}");
    landed_under_command(&run.sim_report());
}

#[test]
fn sigterm_during_a_campaign_ends_it_on_the_ground_and_names_the_trial() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let mut run = Proc::spawn(
        dir.path(),
        &[
            "campaign", "--sim", "--config", &cfg, "--trials", "3", "--json",
        ],
    );
    // Trial 0 pursuing: its recording has the event.
    let trial0 = || {
        std::fs::read_dir(dir.path().join("rec"))
            .ok()?
            .filter_map(|e| e.ok())
            .find(|e| {
                e.file_name()
                    .to_string_lossy()
                    .ends_with("-trial-000.jsonl")
            })
            .and_then(|e| std::fs::read_to_string(e.path()).ok())
    };
    wait(Duration::from_secs(120), "trial 0's pursuit", || {
        trial0().is_some_and(|t| t.contains("\"pursuing\""))
    });
    run.signal("TERM");
    let status = run.wait_exit(Duration::from_secs(45));
    assert!(status.success(), "{status:?}");
    let report: Value = serde_json::from_str(&run.stdout()).expect("the report");
    assert_eq!(report["status"], "aborted", "{report}");
    assert_eq!(report["ended_by"]["trial"], 0);
    assert_eq!(report["landing"], "landed");
    assert_eq!(report["trials"][0]["outcome"], "aborted");
    assert_eq!(report["trials"][1]["outcome"], Value::Null);
    landed_under_command(&run.sim_report());
}

#[test]
fn a_file_size_limit_fails_the_mission_safely_instead_of_killing_the_gateway() {
    // The reproduction: `ulimit -f 40` (40 KiB) under `dacoop run`. The recording
    // outgrows it mid-pursuit; the mission fails and lands, and the process lives to say so.
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let script = format!(
        "ulimit -f 40 && exec '{}' run --sim --config '{cfg}'",
        env!("CARGO_BIN_EXE_dacoop")
    );
    let out = Command::new("bash")
        .args(["-c", &script])
        .current_dir(dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let summary: Value = serde_json::from_str(&stdout)
        .unwrap_or_else(|e| panic!("no summary ({e}); status {:?}; stderr {stderr}", out.status));
    assert_eq!(summary["outcome"], "failed", "{summary}");
    assert!(
        summary["error"]
            .as_str()
            .unwrap_or("")
            .contains("recording"),
        "{summary}"
    );
    let phases: Vec<&str> = summary["phases"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|p| p[0].as_str())
        .collect();
    assert!(phases.contains(&"pursuing"), "{phases:?}");
    assert_eq!(phases.last(), Some(&"failed"), "{phases:?}");
    assert_eq!(out.status.code(), Some(1), "a failed mission exits 1");
    let report = stderr
        .lines()
        .find_map(|l| l.strip_prefix("simulated fleet at exit: "))
        .unwrap_or_else(|| panic!("no report in {stderr}"));
    landed_under_command(&serde_json::from_str::<Vec<Value>>(report).unwrap());
}
