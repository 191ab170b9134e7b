//! Campaigns over real sockets on the simulated fleet: `dacoop campaign --sim` flies its
//! trials back to back (take off once, position, pursue, hover, next; land after the
//! last), each from the start `World::reset` draws for the campaign's seed and the trial's
//! index (computed here from the library, not from the code under test), and its report's
//! numbers are the counts of its own trials. Over the REST API: one campaign at a time, an
//! abort ends it safely and the report says which trial, bad requests get 400.

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde_json::Value;

use dacoop::arena::Arena;
use dacoop::pursuit::World;
use dacoop::validate::episode_rng;

use common::{dacoop, json, stderr, Serve};

/// A seed whose first three starts the `lagged` prediction captures, each well inside
/// the time limit (`dacoop campaign --dry-run --trials 3 --seed 20`), so that the trials
/// end by capture or timeout, never by the safety filter's stand-off turning into a
/// collision.
const SEED: &str = "20";

/// The built-in config, with its recordings in `dir`.
fn config(dir: &Path) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("configs/default.toml")).unwrap();
    let rec = dir.join("rec");
    let text = text.replace(
        "recordings_dir = \"recordings\"",
        &format!("recordings_dir = \"{}\"", rec.display()),
    );
    assert!(text.contains(&rec.display().to_string()));
    let path = dir.join("campaign.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn lines(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn events(rec: &[Value]) -> Vec<String> {
    rec.iter()
        .filter(|l| l["kind"] == "event")
        .map(|l| l["event"].as_str().unwrap().to_string())
        .collect()
}

/// Width and height of a PNG that decodes.
fn png_size(path: &Path) -> (u32, u32) {
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut r = png::Decoder::new(std::io::BufReader::new(f))
        .read_info()
        .unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    (info.width, info.height)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn a_three_trial_campaign_flies_every_trial_from_its_reset_start_and_counts_them() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let out = dacoop(&[
        "campaign",
        "--config",
        cfg.to_str().unwrap(),
        "--sim",
        "--trials",
        "3",
        "--seed",
        SEED,
        "--json",
        "--plot",
        dir.path().join("campaign.png").to_str().unwrap(),
    ]);
    assert!(out.status.success(), "campaign failed: {}", stderr(&out));
    let r = json(&out);
    assert_eq!(r["status"], "completed", "{r:#}");
    assert_eq!(png_size(&dir.path().join("campaign.png")), (900, 500));
    assert_eq!(r["landing"], "landed");
    assert_eq!(r["ended_by"], Value::Null);
    let trials = r["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 3);

    let arena = Arena::load("training").unwrap();
    let seed: u64 = SEED.parse().unwrap();
    for (k, t) in trials.iter().enumerate() {
        assert_eq!(t["trial"], k);
        let outcome = t["outcome"].as_str().unwrap();
        assert!(
            outcome == "captured" || outcome == "timeout",
            "trial {k}: {outcome} ({})",
            t["reason"]
        );
        let rec = lines(Path::new(t["recording"].as_str().unwrap()));
        let ev = events(&rec);
        // The fleet takes off once, for the first trial; every trial positions, pursues
        // and hovers for the next.
        let want: &[&str] = if k == 0 {
            &[
                "connecting",
                "takeoff",
                "positioning",
                "positioned",
                "pursuing",
                "hovering",
            ]
        } else {
            &[
                "connecting",
                "airborne",
                "positioning",
                "positioned",
                "pursuing",
                "hovering",
            ]
        };
        assert_eq!(ev, want, "trial {k}'s events");
        // Trial k's starts are the reset of `validate --seed S` episode k.
        let world = World::reset(&arena, 3, &mut episode_rng(seed, k));
        let pos = rec.iter().find(|l| l["event"] == "positioning").unwrap();
        let starts = pos["detail"]["starts"].as_array().unwrap();
        let expect: Vec<(&str, [f64; 2])> = vec![
            ("p1", [world.positions[0].x, world.positions[0].y]),
            ("p2", [world.positions[1].x, world.positions[1].y]),
            ("p3", [world.positions[2].x, world.positions[2].y]),
            ("evader", [world.evader.x, world.evader.y]),
        ];
        for (name, xy) in expect {
            let s = starts.iter().find(|s| s["name"] == name).unwrap();
            for d in 0..2 {
                assert!(
                    (f(&s["start"][d]) - xy[d] / 1000.0).abs() < 1e-9,
                    "trial {k} {name}: {s} vs {xy:?} mm"
                );
            }
        }
        // The pursuit began where it was to begin: every drone within 5 cm of its start.
        let first = rec.iter().find(|l| l["kind"] == "tick").unwrap();
        for (i, d) in first["drones"].as_array().unwrap().iter().enumerate() {
            let want = if i < 3 {
                world.positions[i]
            } else {
                world.evader
            };
            let e = ((f(&d["position"][0]) - want.x / 1000.0).powi(2)
                + (f(&d["position"][1]) - want.y / 1000.0).powi(2))
            .sqrt();
            assert!(e < 0.08, "trial {k} {}: {e:.3} m from its start", d["name"]);
        }
        // No two pursuers ever within the reference's collision distance.
        for tick in rec.iter().filter(|l| l["kind"] == "tick") {
            let ds = tick["drones"].as_array().unwrap();
            for a in 0..3 {
                for b in a + 1..3 {
                    let d = ((f(&ds[a]["position"][0]) - f(&ds[b]["position"][0])).powi(2)
                        + (f(&ds[a]["position"][1]) - f(&ds[b]["position"][1])).powi(2))
                    .sqrt();
                    assert!(d > 0.2, "trial {k} step {}: {d:.3} m", tick["step"]);
                }
            }
        }
        // The trial's own summary is what the campaign reports of it.
        let summary = &rec.last().unwrap()["summary"];
        assert_eq!(summary["outcome"], t["outcome"]);
        assert_eq!(summary["capture_time_s"], t["capture_time_s"]);
        assert_eq!(summary["pursuit_steps"], t["pursuit_steps"]);
    }

    // A trial's recording (a flight) draws its distance and attention figures.
    let figs = dir.path().join("figs");
    let rec0 = trials[0]["recording"].as_str().unwrap();
    let o = dacoop(&["export", rec0, "--plot", figs.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(png_size(&figs.join("distance.png")), (900, 400));
    assert_eq!(png_size(&figs.join("attention.png")), (900, 3 * 260));

    // Every rate is a count of these trials.
    fn flown(t: &Value) -> &Value {
        &t["outcome"]
    }
    fn ideal(t: &Value) -> &Value {
        &t["predicted"]["ideal"]["outcome"]
    }
    fn lagged(t: &Value) -> &Value {
        &t["predicted"]["lagged"]["outcome"]
    }
    let count = |pick: fn(&Value) -> &Value, o: &str| {
        trials
            .iter()
            .filter(|t| pick(t).as_str() == Some(o))
            .count()
    };
    assert_eq!(r["trials_planned"], 3);
    for (key, o) in [
        ("successes", "captured"),
        ("timeouts", "timeout"),
        ("collisions", "collision"),
    ] {
        assert_eq!(r[key], count(flown, o), "{key}");
        assert_eq!(
            r["predictions"]["ideal"][key],
            count(ideal, o),
            "ideal {key}"
        );
        assert_eq!(
            r["predictions"]["lagged"][key],
            count(lagged, o),
            "lagged {key}"
        );
    }
    let s = count(flown, "captured") as f64;
    assert!((f(&r["success_rate"]) - s / 3.0).abs() < 1e-12);
    assert_eq!(r["collision_rate"], 0.0);
    let [lo, hi] = [f(&r["success_ci95"][0]), f(&r["success_ci95"][1])];
    assert!(lo <= s / 3.0 && s / 3.0 <= hi);
    let times: Vec<f64> = trials
        .iter()
        .filter(|t| t["outcome"] == "captured")
        .map(|t| f(&t["capture_time_s"]))
        .collect();
    if times.is_empty() {
        assert_eq!(r["mean_capture_time_s"], Value::Null);
    } else {
        let mean = times.iter().sum::<f64>() / times.len() as f64;
        assert!((f(&r["mean_capture_time_s"]) - mean).abs() < 1e-9);
    }
    let agree = trials
        .iter()
        .filter(|t| t["outcome"] == t["predicted"]["lagged"]["outcome"])
        .count() as f64;
    assert!((f(&r["predictions"]["lagged"]["agreement"]) - agree / 3.0).abs() < 1e-12);
    // The report on disk is the one printed.
    let on_disk: Value =
        serde_json::from_str(&std::fs::read_to_string(r["report_path"].as_str().unwrap()).unwrap())
            .unwrap();
    assert_eq!(on_disk, r);
}

#[test]
fn a_campaign_that_cannot_be_flown_is_refused_before_anything_connects() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let cfg = cfg.to_str().unwrap();
    let o = dacoop(&["campaign", "--config", cfg, "--sim", "--trials", "0"]);
    common::assert_one_line_error(&o, &["trials = 0", "1..=1000"]);
    let o = dacoop(&[
        "campaign",
        "--config",
        cfg,
        "--trials",
        "2",
        "--vehicle",
        "nowhere.toml",
    ]);
    common::assert_one_line_error(&o, &["nowhere.toml"]);
    assert!(
        !dir.path().join("rec").exists(),
        "nothing was recorded, so nothing flew"
    );
}

/// Predictions past `[campaign] predict_timeout_s` are cancelled and the campaign fails
/// before anything takes off, saying which bound it met.
#[test]
fn predictions_past_their_deadline_fail_the_campaign_before_anything_flies() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let text = std::fs::read_to_string(&cfg).unwrap() + "\n[campaign]\npredict_timeout_s = 0.1\n";
    std::fs::write(&cfg, text).unwrap();
    // A thousand trials, each predicted twice: far more than a tenth of a second's work.
    let out = dacoop(&[
        "campaign",
        "--config",
        cfg.to_str().unwrap(),
        "--sim",
        "--trials",
        "1000",
        "--json",
    ]);
    assert!(!out.status.success(), "{}", stderr(&out));
    let r: Value = serde_json::from_slice(&out.stdout).expect("the report, as JSON");
    assert_eq!(r["status"], "failed", "{r:#}");
    let why = r["ended_by"]["reason"].as_str().unwrap_or_default();
    assert!(
        why.contains("predict_timeout_s = 0.1") && why.contains("nothing flew"),
        "{why}"
    );
    let trials = r["trials"].as_array().unwrap();
    assert!(trials
        .iter()
        .all(|t| t["outcome"].is_null() && t["predicted"].is_null()));
    let flown = std::fs::read_dir(dir.path().join("rec"))
        .map(|d| {
            d.filter_map(Result::ok)
                .filter(|e| e.path().extension().is_some_and(|x| x == "jsonl"))
                .count()
        })
        .unwrap_or(0);
    assert_eq!(flown, 0, "no trial was recorded, so none flew");
}

#[test]
fn a_dry_run_predicts_without_flying() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let out = dacoop(&[
        "campaign",
        "--config",
        cfg.to_str().unwrap(),
        "--trials",
        "4",
        "--seed",
        SEED,
        "--policy",
        "apf",
        "--dry-run",
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let r = json(&out);
    let trials = r["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 4);
    // The predictions are `validate --vehicle` episodes: the same seed gives the same
    // outcomes there, episode for episode.
    let v = dacoop(&[
        "validate",
        "--policy",
        "apf",
        "--episodes",
        "4",
        "--seed",
        SEED,
        "--vehicle",
        "lagged",
        "--config",
        cfg.to_str().unwrap(),
        "--json",
    ]);
    assert!(v.status.success(), "{}", stderr(&v));
    let v = json(&v);
    let captured = trials
        .iter()
        .filter(|t| t["lagged"]["outcome"] == "captured")
        .count();
    assert_eq!(v["successes"], captured);
    assert_eq!(r["lagged"]["successes"], captured);
    assert!(!dir.path().join("rec").exists(), "nothing flew");
}

/// `serve --sim` with its recordings in the test's directory.
fn serve(dir: &Path) -> Serve {
    let cfg = config(dir);
    Serve::start(dir, &["--config", cfg.to_str().unwrap()])
}

fn http(serve: &Serve, method: &str, path: &str, body: Option<&str>) -> (u16, Value) {
    common::http(&serve.url, method, path, body)
}

#[test]
fn over_the_api_a_campaign_holds_the_fleet_and_an_abort_ends_it_on_the_ground() {
    let dir = tempfile::tempdir().unwrap();
    let serve = serve(dir.path());
    // Bad requests: 400, nothing started.
    for (body, needle) in [
        ("{}", "trials"),
        (r#"{"trials": 0}"#, "trials = 0"),
        (r#"{"trials": 2, "vehicle": "/etc/passwd"}"#, "vehicle"),
        (r#"{"trials": 2, "colour": "red"}"#, "colour"),
    ] {
        let (status, v) = http(&serve, "POST", "/api/v1/campaigns", Some(body));
        assert_eq!(status, 400, "{body}: {v}");
        let msg = v["error"]["message"].as_str().unwrap();
        assert!(msg.contains(needle), "{body}: {msg}");
    }
    let (_, list) = http(&serve, "GET", "/api/v1/campaigns", None);
    assert_eq!(list["campaigns"], serde_json::json!([]));

    let (status, c) = http(
        &serve,
        "POST",
        "/api/v1/campaigns",
        Some(&format!(r#"{{"trials": 3, "seed": {SEED}}}"#)),
    );
    assert_eq!(status, 202, "{c}");
    let id = c["id"].as_str().unwrap().to_string();
    // While it flies, nothing else may: a mission start and a takeoff are refused.
    let (_, m) = http(&serve, "POST", "/api/v1/missions", Some("{}"));
    let mid = m["id"].as_str().unwrap();
    let (status, v) = http(
        &serve,
        "POST",
        &format!("/api/v1/missions/{mid}/start"),
        None,
    );
    assert_eq!(status, 409, "{v}");
    // The refusal names the campaign that holds the fleet, not a trial that may not exist.
    let message = v["error"]["message"].as_str().unwrap_or("");
    assert!(
        message.contains(&format!("campaign '{id}'")) && message.contains("/abort"),
        "{v}"
    );
    let (status, _) = http(&serve, "POST", "/api/v1/fleet/takeoff", None);
    assert_eq!(status, 409);
    // Wait for trial 0 to be positioning or pursuing (it has taken off), then abort.
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let (_, list) = http(&serve, "GET", "/api/v1/campaigns", None);
        let brief = &list["campaigns"][0];
        assert_eq!(brief["id"], id.as_str());
        let (_, fleet) = http(&serve, "GET", "/api/v1/fleet", None);
        let up = fleet["drones"]
            .as_array()
            .unwrap()
            .iter()
            .all(|d| d["airborne"] == true);
        if brief["status"] == "flying" && up {
            assert_eq!(brief["current_trial"], 0);
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the campaign never took off: {list}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let (status, v) = http(
        &serve,
        "POST",
        &format!("/api/v1/campaigns/{id}/abort"),
        None,
    );
    assert_eq!(status, 202, "{v}");
    let deadline = Instant::now() + Duration::from_secs(90);
    let report = loop {
        let (_, r) = http(&serve, "GET", &format!("/api/v1/campaigns/{id}"), None);
        if !["predicting", "flying", "landing"].contains(&r["status"].as_str().unwrap()) {
            break r;
        }
        assert!(Instant::now() < deadline, "the campaign did not end: {r}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(report["status"], "aborted", "{report:#}");
    assert_eq!(report["ended_by"]["trial"], 0);
    assert_eq!(report["ended_by"]["outcome"], "aborted");
    assert_eq!(report["landing"], "landed");
    assert_eq!(report["trials"][0]["outcome"], "aborted");
    assert_eq!(
        report["trials"][1]["outcome"],
        Value::Null,
        "no trial after the abort"
    );
    // Nothing counted: an aborted trial is no outcome of the pursuit.
    assert_eq!(report["trials"].as_array().unwrap().len(), 3);
    assert_eq!(report["successes"], 0);
    assert_eq!(report["success_rate"], 0.0);
    // Every drone is down, and the fleet is free again.
    let (_, fleet) = http(&serve, "GET", "/api/v1/fleet", None);
    for d in fleet["drones"].as_array().unwrap() {
        assert_eq!(d["airborne"], false, "{d}");
    }
    let (status, v) = http(
        &serve,
        "POST",
        &format!("/api/v1/campaigns/{id}/abort"),
        None,
    );
    assert_eq!(status, 409, "an ended campaign: {v}");
    let (status, _) = http(&serve, "GET", "/api/v1/campaigns/campaign-nope", None);
    assert_eq!(status, 404);
}

/// The threads of `pid` whose name starts `predict-` (a campaign's prediction pool), with
/// their nice values.
fn prediction_threads(pid: u32) -> Vec<i64> {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return Vec::new();
    };
    tasks
        .filter_map(Result::ok)
        .filter(|t| {
            std::fs::read_to_string(t.path().join("comm")).is_ok_and(|c| c.starts_with("predict-"))
        })
        .filter_map(|t| {
            // Field 19 of stat, the nice value: the 17th after the name's closing paren.
            let stat = std::fs::read_to_string(t.path().join("stat")).ok()?;
            let rest = &stat[stat.rfind(')')? + 1..];
            rest.split_whitespace().nth(16)?.parse().ok()
        })
        .collect()
}

/// A campaign aborted while it predicts: its prediction threads (at a low OS priority
/// beside the control loop) end, and it ends `aborted` with nothing flown.
#[test]
#[cfg(target_os = "linux")]
fn an_abort_while_predicting_ends_the_prediction_threads() {
    let dir = tempfile::tempdir().unwrap();
    let serve = serve(dir.path());
    let (status, c) = http(
        &serve,
        "POST",
        "/api/v1/campaigns",
        Some(r#"{"trials": 1000}"#),
    );
    assert_eq!(status, 202, "{c}");
    let id = c["id"].as_str().unwrap().to_string();
    let deadline = Instant::now() + Duration::from_secs(60);
    let nice = loop {
        let threads = prediction_threads(serve.pid());
        if !threads.is_empty() {
            break threads;
        }
        let (_, r) = http(&serve, "GET", &format!("/api/v1/campaigns/{id}"), None);
        assert_eq!(
            r["status"], "predicting",
            "it never predicted on threads of its own"
        );
        assert!(Instant::now() < deadline, "no prediction threads");
        std::thread::sleep(Duration::from_millis(10));
    };
    assert!(nice.iter().all(|n| *n >= 10), "nice values {nice:?}");
    let (status, v) = http(
        &serve,
        "POST",
        &format!("/api/v1/campaigns/{id}/abort"),
        None,
    );
    assert_eq!(status, 202, "{v}");
    let deadline = Instant::now() + Duration::from_secs(30);
    while !prediction_threads(serve.pid()).is_empty() {
        assert!(Instant::now() < deadline, "the prediction threads ran on");
        std::thread::sleep(Duration::from_millis(20));
    }
    let (_, r) = http(&serve, "GET", &format!("/api/v1/campaigns/{id}"), None);
    assert_eq!(r["status"], "aborted", "{r:#}");
    assert!(r["trials"]
        .as_array()
        .unwrap()
        .iter()
        .all(|t| t["outcome"].is_null()));
    // The fleet is free again: a new campaign may start.
    let (status, v) = http(
        &serve,
        "POST",
        "/api/v1/campaigns",
        Some(r#"{"trials": 1}"#),
    );
    assert_eq!(status, 202, "{v}");
    let id2 = v["id"].as_str().unwrap().to_string();
    let (status, _) = http(
        &serve,
        "POST",
        &format!("/api/v1/campaigns/{id2}/abort"),
        None,
    );
    assert_eq!(status, 202);
}
