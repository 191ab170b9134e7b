//! Counterfactual replay (`dacoop replay`): a mission flown over sockets on the simulated
//! fleet, replayed with the policy that flew it, agrees on every action and heading; with
//! another policy, the report's counts are those of a hand count made here with the
//! library's ONNX runtime on the recorded observations. A `validate --record` episode
//! replays the same way; a file that is no recording gets a one-line error.

mod common;

use std::path::{Path, PathBuf};

use serde_json::Value;

use dacoop::policy::{Decisions, OnnxPolicy, Policy};

use common::{dacoop, json, stderr};

/// A short mission of the default policy on the simulated fleet; its recording.
fn fly(dir: &Path) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("configs/default.toml"))
        .unwrap()
        .replace(
            "recordings_dir = \"recordings\"",
            &format!("recordings_dir = \"{}\"", dir.join("rec").display()),
        )
        .replace("max_duration_s = 100.0", "max_duration_s = 6.0");
    let cfg = dir.join("mission.toml");
    std::fs::write(&cfg, text).unwrap();
    let out = dacoop(&["run", "--sim", "--config", cfg.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    PathBuf::from(json(&out)["recording"].as_str().unwrap())
}

fn lines(p: &Path) -> Vec<Value> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .filter(|l| !l.is_empty())
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn a_mission_replays_with_its_own_policy_exactly_and_another_policy_is_counted_right() {
    let fixtures = need_fixtures!();
    let dir = tempfile::tempdir().unwrap();
    let rec = fly(dir.path());
    let recorded = lines(&rec);
    let ticks: Vec<&Value> = recorded.iter().filter(|l| l["kind"] == "tick").collect();
    assert!(ticks.len() > 20, "{} ticks", ticks.len());

    // The policy that flew it: every action, and (in the state the tick decided in) every
    // heading.
    let out = dacoop(&[
        "replay",
        rec.to_str().unwrap(),
        "--policy",
        "default",
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let r = json(&out);
    assert_eq!(r["kind"], "mission");
    assert_eq!(r["ticks"], ticks.len());
    assert_eq!(r["decisions"], ticks.len() * 3);
    assert_eq!(r["compared_actions"], ticks.len() * 3);
    assert_eq!(r["action_agreement"], 1.0);
    let worst = r["heading_diff_max_deg"].as_f64().unwrap();
    assert!(worst < 1e-6, "headings differ by up to {worst}°");

    // The authors' policy: counted here, tick by tick, from the recorded observations.
    let authors = fixtures.join("policies/dacoop_a_authors.onnx");
    let cf = dir.path().join("cf");
    let out = dacoop(&[
        "replay",
        rec.to_str().unwrap(),
        "--policy",
        authors.to_str().unwrap(),
        "--json",
        "--out",
        cf.to_str().unwrap(),
        "--top",
        "5",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let r = json(&out);
    let policy = OnnxPolicy::load(authors.to_str().unwrap()).unwrap();
    let mut runner = policy.runner(2).unwrap();
    let (mut compared, mut agreeing) = (0, 0);
    let mut per_tick = Vec::new();
    for t in &ticks {
        let obs: Vec<f32> = t["pursuers"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|p| p["observation"].as_array().unwrap().iter())
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
        let mut d = Decisions::default();
        runner.decide(&obs, &mut d).unwrap();
        for (i, p) in t["pursuers"].as_array().unwrap().iter().enumerate() {
            let flown = p["action"].as_u64().map(|a| a as u8);
            if let (Some(a), Some(b)) = (flown, d.actions[i]) {
                compared += 1;
                agreeing += (a == b) as usize;
            }
            per_tick.push((
                t["step"].as_u64().unwrap(),
                d.actions[i],
                d.params[i].lambda,
            ));
        }
    }
    assert_eq!(r["compared_actions"], compared);
    assert_eq!(r["agreeing_actions"], agreeing);
    assert!(
        agreeing < compared,
        "two different policies, the same actions throughout?"
    );
    let rate = r["action_agreement"].as_f64().unwrap();
    assert!((rate - agreeing as f64 / compared as f64).abs() < 1e-12);
    // Every decision is in the file, with what the authors' policy chose.
    let written = lines(&cf.join("counterfactual.jsonl"));
    assert_eq!(written.len(), per_tick.len());
    for (w, (step, action, lambda)) in written.iter().zip(&per_tick) {
        assert_eq!(w["step"], *step);
        assert_eq!(
            w["counterfactual"]["action"].as_u64().map(|a| a as u8),
            *action
        );
        assert_eq!(w["counterfactual"]["lambda"].as_f64().unwrap(), *lambda);
        let same = w["flown"]["action"] == w["counterfactual"]["action"];
        assert_eq!(w["same_action"], same);
    }
    // The worst listed are the largest heading differences of the file, in order.
    let mut diffs: Vec<f64> = written
        .iter()
        .map(|w| w["heading_diff_deg"].as_f64().unwrap())
        .collect();
    diffs.sort_by(|a, b| b.total_cmp(a));
    let listed: Vec<f64> = r["worst"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w["heading_diff_deg"].as_f64().unwrap())
        .collect();
    assert_eq!(listed, diffs[..5].to_vec());
}

#[test]
fn a_validation_episode_replays_with_its_own_policy_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("episodes");
    let out = dacoop(&[
        "validate",
        "--policy",
        "default",
        "--episodes",
        "2",
        "--seed",
        "3",
        "--record",
        rec.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let ep = rec.join("episode-000001.jsonl");
    let steps = lines(&ep)
        .iter()
        .filter(|l| l["actions"].is_array())
        .count();
    let out = dacoop(&[
        "replay",
        ep.to_str().unwrap(),
        "--policy",
        "default",
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let r = json(&out);
    assert_eq!(r["kind"], "episode");
    assert_eq!(r["ticks"], steps);
    assert_eq!(r["action_agreement"], 1.0);
    assert!(r["heading_diff_max_deg"].as_f64().unwrap() < 1e-6, "{r}");
}

#[test]
fn a_file_that_is_no_recording_is_a_one_line_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = common::write(dir.path(), "notes.txt", "hello\nworld\n");
    let o = dacoop(&["replay", &p, "--policy", "apf"]);
    common::assert_one_line_error(&o, &["notes.txt", "line 1"]);
    let p = common::write(
        dir.path(),
        "short.jsonl",
        "{\"kind\":\"header\",\"arena\":\"training\"}\n\
         {\"kind\":\"tick\",\"step\":1,\"pursuers\":[{\"observation\":[1,2]},{\"observation\":[1,2]}]}\n",
    );
    let o = dacoop(&["replay", &p, "--policy", "apf"]);
    common::assert_one_line_error(&o, &["short.jsonl", "step 1", "observation has 2 numbers"]);
}
