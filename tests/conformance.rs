//! `dacoop conformance` against the reference vectors recorded from the authors'
//! environment, and proof that it notices a difference.

mod common;

use common::{dacoop, stdout};

use serde_json::Value;

fn episodes(fx: &std::path::Path) -> Vec<Value> {
    let v: Value =
        serde_json::from_str(&std::fs::read_to_string(fx.join("reference/episode.json")).unwrap())
            .unwrap();
    v["cases"].as_array().unwrap().clone()
}

/// A directory holding only `episode.json` with these cases.
fn episode_dir(cases: &[Value]) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(
        tmp.path().join("episode.json"),
        serde_json::json!({ "cases": cases }).to_string(),
    )
    .unwrap();
    tmp
}

fn fails(text: &str) -> Vec<&str> {
    text.lines().filter(|l| l.starts_with("FAIL")).collect()
}

fn case_count(path: &std::path::Path) -> usize {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    v["cases"].as_array().unwrap().len()
}

#[test]
fn every_reference_case_passes_with_the_authors_policy() {
    let fx = need_fixtures!();
    let dir = fx.join("reference");
    let total: usize = [
        "observation.json",
        "apf.json",
        "evader.json",
        "policy.json",
        "episode.json",
    ]
    .iter()
    .map(|f| case_count(&dir.join(f)))
    .sum();
    // With a policy, every episode not flown with random actions is checked in closed
    // loop as well.
    let closed_loop = episodes(&fx)
        .iter()
        .filter(|c| c["style"] != "noisy")
        .count();
    let total = total + closed_loop;
    let model = fx.join("policies/dacoop_a_authors.onnx");
    let out = dacoop(&[
        "conformance",
        dir.to_str().unwrap(),
        "--policy",
        model.to_str().unwrap(),
    ]);
    let text = stdout(&out);
    assert!(out.status.success(), "conformance failed:\n{text}");
    assert_eq!(
        text.lines().last().unwrap(),
        format!("{total} passed, 0 failed")
    );
}

#[test]
fn the_any_k_export_matches_the_policy_vectors_too() {
    let fx = need_fixtures!();
    let dir = fx.join("reference");
    let model = fx.join("policies/dacoop_a_authors_anyk.onnx");
    let out = dacoop(&[
        "conformance",
        dir.to_str().unwrap(),
        "--policy",
        model.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stdout(&out));
    assert!(stdout(&out).ends_with(" passed, 0 failed\n"));
}

#[test]
fn a_perturbed_case_is_reported_by_file_index_and_difference() {
    let fx = need_fixtures!();
    let tmp = tempfile::tempdir().unwrap();
    let mut apf: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fx.join("reference/apf.json")).unwrap())
            .unwrap();
    let x = apf["cases"][3]["force"][1][0].as_f64().unwrap();
    apf["cases"][3]["force"][1][0] = (x + 2e-3).into();
    std::fs::write(tmp.path().join("apf.json"), apf.to_string()).unwrap();
    let out = dacoop(&["conformance", tmp.path().to_str().unwrap()]);
    let text = stdout(&out);
    assert!(!out.status.success());
    let n = apf["cases"].as_array().unwrap().len();
    assert_eq!(
        text.lines().last().unwrap(),
        format!("{} passed, 1 failed", n - 1)
    );
    let fail = text.lines().find(|l| l.starts_with("FAIL")).unwrap();
    assert!(
        fail.contains("apf.json case 3") && fail.contains("force[1].x"),
        "{fail}"
    );
    assert!(
        fail.contains("2.000e-3"),
        "largest difference not reported: {fail}"
    );
}

#[test]
fn policy_cases_without_a_policy_are_skipped_and_said_so() {
    let fx = need_fixtures!();
    let tmp = tempfile::tempdir().unwrap();
    std::fs::copy(
        fx.join("reference/policy.json"),
        tmp.path().join("policy.json"),
    )
    .unwrap();
    let out = dacoop(&["conformance", tmp.path().to_str().unwrap()]);
    let text = stdout(&out);
    assert!(
        text.contains("skipped policy.json: needs --policy"),
        "{text}"
    );
    assert_eq!(text.lines().last().unwrap(), "0 passed, 0 failed");
}

#[test]
fn an_empty_directory_is_an_error_not_a_pass() {
    let tmp = tempfile::tempdir().unwrap();
    let out = dacoop(&["conformance", tmp.path().to_str().unwrap()]);
    common::assert_one_line_error(&out, &["none of observation.json"]);
}

#[test]
fn every_reference_episode_replays_draw_for_draw_from_its_file_alone() {
    let fx = need_fixtures!();
    let cases = episodes(&fx);
    assert_eq!(cases.len(), 40);
    let tmp = episode_dir(&cases);
    let out = dacoop(&["conformance", tmp.path().to_str().unwrap()]);
    let text = stdout(&out);
    assert!(out.status.success(), "{text}");
    assert_eq!(text.lines().last().unwrap(), "40 passed, 0 failed");
}

#[test]
fn in_closed_loop_the_authors_policy_chooses_the_recorded_actions() {
    let fx = need_fixtures!();
    let cases: Vec<Value> = episodes(&fx)
        .into_iter()
        .filter(|c| c["style"] == "policy")
        .collect();
    let steps: u64 = cases.iter().map(|c| c["steps_run"].as_u64().unwrap()).sum();
    let tmp = episode_dir(&cases);
    let model = fx.join("policies/dacoop_a_authors.onnx");
    let out = dacoop(&[
        "conformance",
        tmp.path().to_str().unwrap(),
        "--policy",
        model.to_str().unwrap(),
    ]);
    let text = stdout(&out);
    assert!(out.status.success(), "{text}");
    let n = cases.len();
    assert_eq!(
        text.lines().last().unwrap(),
        format!("{} passed, 0 failed", 2 * n)
    );
    let tally = text
        .lines()
        .find(|l| l.starts_with("closed loop: "))
        .expect(&text);
    assert!(
        tally.contains(&format!(
            "{n} episodes; with the recorded attention the policy's actions agree on \
             {steps} of {steps} steps ({n} episodes whole"
        )),
        "{tally}"
    );
}

#[test]
fn an_altered_draw_is_reported_at_the_step_that_took_it() {
    let fx = need_fixtures!();
    let cases = episodes(&fx);
    // The reset's draws, in the order REFERENCE.md gives: the evader's x = 200 + 3200·u
    // first, the pursuers' base x = 200 + 2400·u third.
    let mut c = cases[0].clone();
    c["uniform"][0] = (c["uniform"][0].as_f64().unwrap() + 1e-4).into();
    let mut d = cases[0].clone();
    d["uniform"][2] = (d["uniform"][2].as_f64().unwrap() + 1e-4).into();
    // The last uniform draw of an episode ends a run of tries, so the evader flew it: a
    // zigzag leg along θ = 2π·u − π. Altered, the replay parts at the step that drew it,
    // where the reference zigzagged along the recorded angle and we along the altered one.
    let angle = |u: f64| 2.0 * std::f64::consts::PI * u - std::f64::consts::PI;
    let mut zigzags = Vec::new();
    let mut drawn = Vec::new();
    for case in &cases[2..12] {
        let mut z = case.clone();
        let u = z["uniform"].as_array_mut().unwrap();
        let last = u.last_mut().unwrap();
        let was = last.as_f64().unwrap();
        *last = (was - 1e-3).into();
        drawn.push((angle(was), angle(was - 1e-3)));
        zigzags.push(z);
    }
    let mut all = vec![c, d];
    all.extend(zigzags);
    let tmp = episode_dir(&all);
    let out = dacoop(&["conformance", tmp.path().to_str().unwrap()]);
    let text = stdout(&out);
    assert!(!out.status.success());
    assert_eq!(
        text.lines().last().unwrap(),
        "0 passed, 12 failed",
        "{text}"
    );
    let f = fails(&text);
    assert!(
        f[0].starts_with("FAIL episode.json case 0 step 0: evader.x differs by 3.200e-1"),
        "{}",
        f[0]
    );
    assert!(
        f[1].starts_with("FAIL episode.json case 1 step 0: pursuers[")
            && f[1].contains("].x differs by 2.400e-1"),
        "{}",
        f[1]
    );
    let mut named = 0;
    for (i, (line, (theirs, ours))) in f[2..].iter().zip(&drawn).enumerate() {
        let head = format!("FAIL episode.json case {} step ", i + 2);
        assert!(line.starts_with(&head), "{line}");
        let rest = &line[head.len()..];
        let step: u32 = rest[..rest.find(':').unwrap()].parse().unwrap();
        assert!(step >= 1, "{line}");
        assert!(
            rest.contains(": evader"),
            "a zigzag draw moves the evader first: {line}"
        );
        if line.contains("evader: reference zigzag along") {
            assert!(
                line.contains(&format!("θ = {theirs:.6} rad (ours θ = {ours:.6})")),
                "{line}"
            );
            named += 1;
        }
    }
    assert!(named > 0, "no zigzag leg named its angles:\n{text}");
}

#[test]
fn a_tape_that_runs_out_or_is_left_over_fails() {
    let fx = need_fixtures!();
    let cases = episodes(&fx);
    let mut short = cases[0].clone();
    short["randint"].as_array_mut().unwrap().pop();
    let mut long = cases[1].clone();
    long["uniform"].as_array_mut().unwrap().push(0.5.into());
    let run = long["steps_run"].as_u64().unwrap();
    let tmp = episode_dir(&[short, long]);
    let out = dacoop(&["conformance", tmp.path().to_str().unwrap()]);
    let text = stdout(&out);
    assert_eq!(text.lines().last().unwrap(), "0 passed, 2 failed", "{text}");
    let f = fails(&text);
    assert!(f[0].contains("draws: the randint tape ran out"), "{}", f[0]);
    assert!(
        f[1].starts_with(&format!(
            "FAIL episode.json case 1 step {run}: draws: 1 uniform and 0 randint draws left over"
        )),
        "{}",
        f[1]
    );
}

#[test]
fn an_altered_trajectory_is_reported_at_its_step_with_both_values() {
    let fx = need_fixtures!();
    let cases = episodes(&fx);
    let mut c = cases[5].clone();
    let x = c["steps"][100]["pursuers"][1][0].as_f64().unwrap();
    c["steps"][100]["pursuers"][1][0] = (x + 1e-5).into();
    let mut d = cases[6].clone();
    let last = d["steps"].as_array().unwrap().len() - 1;
    d["steps"][last]["done"][2] = 0.into();
    let mut e = cases[7].clone();
    e["outcome"] = "timeout".into();
    let tmp = episode_dir(&[c, d, e]);
    let out = dacoop(&["conformance", tmp.path().to_str().unwrap()]);
    let text = stdout(&out);
    assert_eq!(text.lines().last().unwrap(), "0 passed, 3 failed", "{text}");
    let f = fails(&text);
    assert!(
        f[0].starts_with("FAIL episode.json case 0 step 100: pursuers[1].x differs by 1.000e-5"),
        "{}",
        f[0]
    );
    assert!(
        f[0].contains(&format!("reference ({:.9}, ", x + 1e-5))
            && f[0].contains(&format!("ours ({x:.9}, ")),
        "{}",
        f[0]
    );
    assert!(
        f[1].starts_with(&format!(
            "FAIL episode.json case 1 step {last}: done[2] (reference 0, ours "
        )),
        "{}",
        f[1]
    );
    assert!(
        f[2].contains("outcome: reference timeout, ours success"),
        "{}",
        f[2]
    );
}

#[test]
fn a_malformed_episode_names_its_case_and_what_is_wrong() {
    let fx = need_fixtures!();
    let mut c = episodes(&fx)[0].clone();
    c["steps"].as_array_mut().unwrap().truncate(100);
    let tmp = episode_dir(&[c]);
    let out = dacoop(&["conformance", tmp.path().to_str().unwrap()]);
    common::assert_one_line_error(&out, &["episode.json: case 0: steps_run is", "100 states"]);
}
