//! `dacoop validate`: fidelity to the reference outcome, determinism, swarm sizes, arenas
//! and recordings.

mod common;

use common::{dacoop, json, stderr};

fn model(fx: &std::path::Path, name: &str) -> String {
    fx.join("policies").join(name).to_str().unwrap().to_string()
}

#[test]
fn authors_policy_reproduces_the_reference_success_rate() {
    let fx = need_fixtures!();
    let m = model(&fx, "dacoop_a_authors.onnx");
    let v = json(&dacoop(&[
        "validate",
        "--policy",
        &m,
        "--episodes",
        "1000",
        "--seed",
        "0",
        "--arena",
        "training",
        "--json",
    ]));
    let s = v["success_rate"].as_f64().unwrap();
    let c = v["collision_rate"].as_f64().unwrap();
    let t = v["mean_capture_time_s"].as_f64().unwrap();
    // Reference: 0.905 success, 0.068 collisions, 35.8 s mean capture on its seed; 0.894
    // and 0.075 pooled over four seeds (REFERENCE.md).
    assert!((0.87..=0.94).contains(&s), "success rate {s}");
    assert!((0.03..=0.11).contains(&c), "collision rate {c}");
    assert!((32.0..=40.0).contains(&t), "mean capture time {t}");
    assert_eq!(v["episodes"], 1000);
    let sum = v["successes"].as_u64().unwrap()
        + v["collisions"].as_u64().unwrap()
        + v["timeouts"].as_u64().unwrap();
    assert_eq!(sum, 1000);
    // And exactly what this seed gave before validation batched its inference across
    // episodes and ran concrete-batch plans (issue 26): speed may not change a result.
    let got = ["successes", "collisions", "timeouts", "steps"].map(|k| v[k].as_u64().unwrap());
    assert_eq!(got, [883, 80, 37, 386_096]);
}

#[test]
fn several_seeds_pool_into_one_sample() {
    let fx = need_fixtures!();
    let m = model(&fx, "dacoop_a_authors.onnx");
    let run = |seed: &str, seeds: &str| {
        json(&dacoop(&[
            "validate",
            "--policy",
            &m,
            "--episodes",
            "40",
            "--seed",
            seed,
            "--seeds",
            seeds,
            "--json",
        ]))
    };
    let pooled = run("5", "3");
    let singles: Vec<_> = ["5", "6", "7"].iter().map(|s| run(s, "1")).collect();
    let per_seed = pooled["per_seed"].as_array().unwrap();
    assert_eq!(per_seed.len(), 3);
    let p = &pooled["pooled"];
    assert_eq!(p["episodes"], 120);
    assert_eq!(p["seeds"], serde_json::json!([5, 6, 7]));
    for key in ["successes", "collisions", "timeouts", "steps"] {
        let sum: u64 = singles.iter().map(|v| v[key].as_u64().unwrap()).sum();
        assert_eq!(p[key].as_u64().unwrap(), sum, "{key}");
        for (one, single) in per_seed.iter().zip(&singles) {
            assert_eq!(one[key], single[key], "{key} of seed {}", single["seed"]);
        }
    }
    let k = p["successes"].as_f64().unwrap();
    let rate = p["success_rate"].as_f64().unwrap();
    assert!((rate - k / 120.0).abs() < 1e-12);
    let ci = p["success_ci95"].as_array().unwrap();
    assert!(ci[0].as_f64().unwrap() < rate && rate < ci[1].as_f64().unwrap());
    // The pooled interval is narrower than any one seed's.
    let width = |v: &serde_json::Value| {
        let c = v["success_ci95"].as_array().unwrap();
        c[1].as_f64().unwrap() - c[0].as_f64().unwrap()
    };
    assert!(singles.iter().all(|s| width(s) > width(p)));
}

#[test]
fn results_for_a_seed_do_not_depend_on_the_thread_count() {
    let fx = need_fixtures!();
    let m = model(&fx, "dacoop_a_authors.onnx");
    let run = |threads: &str| {
        let tmp = tempfile::tempdir().unwrap();
        let rec = tmp.path().join("rec");
        let out = dacoop(&[
            "validate",
            "--policy",
            &m,
            "--episodes",
            "60",
            "--seed",
            "7",
            "--threads",
            threads,
            "--json",
            "--record",
            rec.to_str().unwrap(),
        ]);
        let mut v = json(&out);
        for k in ["wall_s", "steps_per_s", "threads"] {
            v.as_object_mut().unwrap().remove(k);
        }
        let mut files: Vec<_> = std::fs::read_dir(&rec)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        files.sort();
        let content: Vec<String> = files
            .iter()
            .map(|f| std::fs::read_to_string(f).unwrap())
            .collect();
        (v, content)
    };
    let (a, ra) = run("1");
    let (b, rb) = run("2");
    assert_eq!(a, b);
    assert_eq!(ra.len(), 60);
    assert!(ra == rb, "recordings differ between 1 and 2 threads");
    // And a different seed gives different episodes.
    let other = json(&dacoop(&[
        "validate",
        "--policy",
        &m,
        "--episodes",
        "60",
        "--seed",
        "8",
        "--json",
    ]));
    assert_ne!(other["steps"], a["steps"]);
}

#[test]
fn json_output_has_the_documented_fields() {
    let v = json(&dacoop(&[
        "validate",
        "--policy",
        "apf",
        "--episodes",
        "20",
        "--json",
    ]));
    for k in [
        "episodes",
        "success_rate",
        "collision_rate",
        "timeout_rate",
        "mean_capture_time_s",
        "steps",
        "wall_s",
    ] {
        assert!(v.get(k).is_some(), "missing {k} in {v}");
    }
    assert_eq!(v["episodes"], 20);
    let rates: f64 = ["success_rate", "collision_rate", "timeout_rate"]
        .iter()
        .map(|k| v[k].as_f64().unwrap())
        .sum();
    assert!((rates - 1.0).abs() < 1e-12);
    assert!(v["steps"].as_u64().unwrap() >= 20);
}

#[test]
fn collisions_are_broken_down_and_the_rule_is_named() {
    let fx = need_fixtures!();
    let m = model(&fx, "dacoop_a_authors_anyk.onnx");
    let run = |rule: &str| {
        json(&dacoop(&[
            "validate",
            "--policy",
            &m,
            "--pursuers",
            "5",
            "--episodes",
            "150",
            "--capture-rule",
            rule,
            "--json",
        ]))
    };
    let reference = run("reference");
    let exempt = run("exempt-captured");
    for v in [&reference, &exempt] {
        let b = &v["collision_breakdown"];
        let sum: u64 = ["captured_pursuer", "active_pursuer", "obstacle", "wall"]
            .iter()
            .map(|k| b[k].as_u64().unwrap())
            .sum();
        assert_eq!(sum, v["collisions"].as_u64().unwrap(), "{b}");
        // Every success had a first capture.
        assert!(v["first_captures"].as_u64() >= v["successes"].as_u64());
    }
    assert_eq!(reference["rule"], "reference");
    assert_eq!(exempt["rule"], "exempt-captured");
    // Five pursuers under the reference rule mostly collide with one that has captured;
    // the exempt rule has no such collision, and first captures do not change.
    assert!(
        reference["collision_breakdown"]["captured_pursuer"]
            .as_u64()
            .unwrap()
            > 30
    );
    assert_eq!(exempt["collision_breakdown"]["captured_pursuer"], 0);
    assert_eq!(reference["first_captures"], exempt["first_captures"]);
    assert!(exempt["successes"].as_u64() > reference["successes"].as_u64());
    // The default rule is the reference's: unchanged results.
    let plain = json(&dacoop(&[
        "validate",
        "--policy",
        &m,
        "--pursuers",
        "5",
        "--episodes",
        "150",
        "--json",
    ]));
    assert_eq!(plain["successes"], reference["successes"]);
    assert_eq!(plain["steps"], reference["steps"]);
}

#[test]
fn recordings_mark_the_pair_that_collided() {
    let fx = need_fixtures!();
    let m = model(&fx, "dacoop_a_authors_anyk.onnx");
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("rec");
    let v = json(&dacoop(&[
        "validate",
        "--policy",
        &m,
        "--pursuers",
        "5",
        "--episodes",
        "20",
        "--json",
        "--record",
        rec.to_str().unwrap(),
    ]));
    let mut pairs = 0;
    for i in 0..20 {
        let lines = read_recording(&rec.join(format!("episode-{i:06}.jsonl")));
        assert_eq!(lines[0]["rule"], "reference");
        let end = lines.last().unwrap();
        if end["outcome"] != "collision" {
            assert!(end["collision"].is_null());
            continue;
        }
        let kind = end["collision"]["kind"].as_str().unwrap();
        let who: Vec<usize> = end["collision"]["pursuers"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p.as_u64().unwrap() as usize)
            .collect();
        // The last step lists the same collision, and a pair stands within 0.2 m.
        let last = &lines[lines.len() - 2];
        assert!(last["collisions"]
            .as_array()
            .unwrap()
            .iter()
            .any(|c| c["kind"] == kind && c["pursuer"] == who[0]));
        if kind.ends_with("_pursuer") {
            assert_eq!(who.len(), 2);
            let p = |k: usize| {
                let q = &last["pursuers"][k];
                (q[0].as_f64().unwrap(), q[1].as_f64().unwrap())
            };
            let (a, b) = (p(who[0]), p(who[1]));
            assert!(((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt() <= 0.2 + 1e-9);
            if kind == "captured_pursuer" {
                assert_eq!(last["status"][who[1]], "captured");
            }
            pairs += 1;
        }
    }
    assert!(pairs > 0, "{v}");
}

#[test]
fn table_output_reports_rates_with_intervals() {
    let out = dacoop(&[
        "validate",
        "--policy",
        "apf",
        "--episodes",
        "20",
        "--seed",
        "3",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = common::stdout(&out);
    for label in ["success", "collision", "timeout", "capture", "95% ["] {
        assert!(text.contains(label), "missing {label} in:\n{text}");
    }
}

/// Reads a recording: every line parsed.
fn read_recording(path: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn the_any_k_model_flies_five_and_eight_pursuers() {
    let fx = need_fixtures!();
    let m = model(&fx, "dacoop_a_authors_anyk.onnx");
    for n in [5usize, 8] {
        let tmp = tempfile::tempdir().unwrap();
        let rec = tmp.path().join("rec");
        let ns = n.to_string();
        let v = json(&dacoop(&[
            "validate",
            "--policy",
            &m,
            "--pursuers",
            &ns,
            "--episodes",
            "8",
            "--json",
            "--record",
            rec.to_str().unwrap(),
        ]));
        assert_eq!(v["pursuers"], n);
        let lines = read_recording(&rec.join("episode-000000.jsonl"));
        let step = &lines[1];
        assert_eq!(step["pursuers"].as_array().unwrap().len(), n);
        let att = step["attention"].as_array().unwrap();
        assert_eq!(att.len(), n);
        for row in att {
            let row: Vec<f64> = row
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            assert_eq!(row.len(), n - 1);
            // Softmax over the neighbours.
            assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-4, "{row:?}");
        }
    }
}

#[test]
fn a_fixed_k_model_refuses_another_swarm_size_clearly() {
    let fx = need_fixtures!();
    let m = model(&fx, "dacoop_a_authors.onnx");
    let out = dacoop(&[
        "validate",
        "--policy",
        &m,
        "--pursuers",
        "5",
        "--episodes",
        "3",
    ]);
    common::assert_one_line_error(&out, &["K = 2", "5 pursuers"]);
}

#[test]
fn validation_arenas_run_and_the_policy_still_captures() {
    let fx = need_fixtures!();
    let m = model(&fx, "dacoop_a_authors.onnx");
    for arena in ["boundary-only", "circle"] {
        let v = json(&dacoop(&[
            "validate",
            "--policy",
            &m,
            "--arena",
            arena,
            "--episodes",
            "100",
            "--json",
        ]));
        assert_eq!(v["arena"], arena);
        let s = v["success_rate"].as_f64().unwrap();
        assert!(s > 0.4, "{arena}: success {s}");
    }
}

#[test]
fn an_arena_file_written_by_a_user_works_like_a_built_in_one() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("mine.toml");
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/arenas/training.toml"
    ))
    .unwrap();
    std::fs::write(&path, text).unwrap();
    let a = json(&dacoop(&[
        "validate",
        "--episodes",
        "30",
        "--seed",
        "4",
        "--arena",
        path.to_str().unwrap(),
        "--json",
    ]));
    let b = json(&dacoop(&[
        "validate",
        "--episodes",
        "30",
        "--seed",
        "4",
        "--arena",
        "training",
        "--json",
    ]));
    assert_eq!(a["steps"], b["steps"]);
    assert_eq!(a["successes"], b["successes"]);
}

#[test]
fn recordings_hold_each_episode_with_its_outcome() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("rec");
    let v = json(&dacoop(&[
        "validate",
        "--episodes",
        "12",
        "--seed",
        "5",
        "--json",
        "--record",
        rec.to_str().unwrap(),
    ]));
    let mut outcomes = std::collections::HashMap::new();
    let mut steps = 0u64;
    for i in 0..12 {
        let lines = read_recording(&rec.join(format!("episode-{i:06}.jsonl")));
        let last = lines.last().unwrap();
        *outcomes
            .entry(last["outcome"].as_str().unwrap().to_string())
            .or_insert(0u64) += 1;
        let n_steps = last["steps"].as_u64().unwrap();
        steps += n_steps;
        // Header, one line per step, outcome.
        assert_eq!(lines.len() as u64, n_steps + 2);
        assert_eq!(lines[lines.len() - 2]["t"].as_u64().unwrap(), n_steps);
        for l in &lines[1..lines.len() - 1] {
            for key in [
                "pursuers",
                "headings",
                "evader",
                "actions",
                "attention",
                "status",
            ] {
                assert!(l.get(key).is_some(), "missing {key}");
            }
        }
    }
    assert_eq!(steps, v["steps"].as_u64().unwrap());
    assert_eq!(
        *outcomes.get("captured").unwrap_or(&0),
        v["successes"].as_u64().unwrap()
    );
    assert_eq!(
        *outcomes.get("collision").unwrap_or(&0),
        v["collisions"].as_u64().unwrap()
    );
}

#[test]
fn the_shipped_default_policy_captures_in_at_least_85_percent_of_1000_episodes() {
    // No --policy: the project's own policy, trained by `dacoop train` (docs/training.md,
    // "The default policy"), built into the binary. Seed 0 is not among the trainer's
    // checkpoint validation episodes (seed 1000003), so the checkpoint was not picked on
    // these.
    // Measured: 0.867 (95% [0.845, 0.887]); the target is 0.85 (issue 5).
    let v = json(&dacoop(&["validate", "--episodes", "1000", "--json"]));
    assert!(
        v["policy"].as_str().unwrap().contains("default.onnx"),
        "{v}"
    );
    assert_eq!(v["arena"], "training");
    assert_eq!(v["episodes"], 1000);
    let s = v["success_rate"].as_f64().unwrap();
    assert!(
        s >= 0.85,
        "default policy success {s} over 1000 episodes: {v}"
    );
}

#[test]
fn the_shipped_comparison_policies_capture_with_their_own_actions() {
    // ME and D3QN-att, trained by `dacoop train --algo me|d3qn-att` at the default
    // policy's budget and picked on seed 1000003 (docs/training.md, "The comparison
    // policies"). Measured on seed 0: ME 0.865, D3QN-att 0.841; held to 0.80.
    for name in ["me.onnx", "d3qn-att.onnx"] {
        let p = format!("{}/fixtures/policies/{name}", env!("CARGO_MANIFEST_DIR"));
        let v = json(&dacoop(&[
            "validate",
            "--policy",
            &p,
            "--episodes",
            "1000",
            "--json",
        ]));
        assert_eq!(v["action_space"], "headings", "{name}");
        let s = v["success_rate"].as_f64().unwrap();
        assert!(s >= 0.80, "{name}: success {s} over 1000 episodes: {v}");
    }
}

#[test]
fn the_paper_budget_policy_captures_in_at_least_87_percent_of_1000_episodes() {
    // DACOOP-A at the paper's budget (configs/train/paper-budget.toml, episode 3520, picked
    // on seed 1000003; docs/training.md, "The paper-budget run"). Measured on seed 0:
    // 0.905 (the default policy: 0.867); 0.8952 over 10 000 episodes of seed 20261225.
    let p = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/fixtures/policies/paper-budget.onnx"
    );
    let v = json(&dacoop(&[
        "validate",
        "--policy",
        p,
        "--episodes",
        "1000",
        "--json",
    ]));
    assert_eq!(v["action_space"], "apf-a");
    let s = v["success_rate"].as_f64().unwrap();
    assert!(
        s >= 0.87,
        "paper-budget policy success {s} over 1000 episodes: {v}"
    );
}

/// The built-in gateway config with every safety distance at zero and speed limits above
/// the policy's, so the safety filter never changes a setpoint, and `[control]` off (no
/// prediction, no end-game rule, no shaping).
fn inactive_filter_config(dir: &std::path::Path) -> String {
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/default.toml"),
    )
    .unwrap();
    let text: String = text
        .lines()
        .map(|l| {
            for key in [
                "min_separation_m",
                "obstacle_margin_m",
                "evader_separation_m",
                "geofence_margin_m",
            ] {
                if l.starts_with(&format!("{key} =")) {
                    return format!("{key} = 0.0");
                }
            }
            if l.starts_with("lead_s =") {
                return "lead_s = 0.0".into();
            }
            if l.starts_with("endgame =") {
                return "endgame = false".into();
            }
            if l.starts_with("pursuer_speed_mps =") {
                return "pursuer_speed_mps = 0.31".into();
            }
            if l.starts_with("evader_speed_mps =") {
                return "evader_speed_mps = 0.62".into();
            }
            l.to_string()
        })
        .collect::<Vec<_>>()
        .join("\n");
    common::write(dir, "inactive.toml", &text)
}

#[test]
fn flown_with_ideal_vehicles_and_an_idle_filter_the_gateway_tick_is_the_reference() {
    let fx = need_fixtures!();
    ideal_flights_are_the_reference(&model(&fx, "dacoop_a_authors.onnx"), "apf-a");
}

/// A heading model (ME) flown through the gateway's tick turns as the validator turns it.
#[test]
fn a_heading_model_flown_with_ideal_vehicles_is_the_reference() {
    let me = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/policies/me.onnx");
    ideal_flights_are_the_reference(me, "headings");
}

fn ideal_flights_are_the_reference(m: &str, action_space: &str) {
    let m = m.to_string();
    let tmp = tempfile::tempdir().unwrap();
    let cfg = inactive_filter_config(tmp.path());
    let base = [
        "validate",
        "--policy",
        &m,
        "--episodes",
        "60",
        "--seed",
        "3",
        "--json",
    ];
    let reference = json(&dacoop(&base));
    let mut args = base.to_vec();
    args.extend(["--vehicle", "ideal", "--config", &cfg]);
    let flown = json(&dacoop(&args));
    assert_eq!(reference["vehicle"], "reference");
    assert_eq!(flown["vehicle"], "ideal");
    assert_eq!(flown["action_space"], action_space);
    // The same starts, the same draws, the same decisions: the same outcomes.
    for key in ["successes", "collisions", "timeouts"] {
        assert_eq!(flown[key], reference[key], "{key}");
    }
    // The tick judges the poses it receives, which show a step's capture or collision one
    // tick later; a timeout is judged at the same tick count.
    let ended =
        reference["successes"].as_u64().unwrap() + reference["collisions"].as_u64().unwrap();
    assert_eq!(
        flown["steps"].as_u64().unwrap(),
        reference["steps"].as_u64().unwrap() + ended
    );
}

#[test]
fn lagged_vehicles_are_flown_and_their_results_do_not_depend_on_the_thread_count() {
    let fx = need_fixtures!();
    let m = model(&fx, "dacoop_a_authors.onnx");
    let run = |threads: &str, vehicle: &str| {
        let mut v = json(&dacoop(&[
            "validate",
            "--policy",
            &m,
            "--episodes",
            "24",
            "--seed",
            "2",
            "--vehicle",
            vehicle,
            "--threads",
            threads,
            "--json",
        ]));
        for k in ["wall_s", "steps_per_s", "threads"] {
            v.as_object_mut().unwrap().remove(k);
        }
        v
    };
    let a = run("1", "lagged");
    assert_eq!(a["vehicle"], "lagged");
    assert_eq!(a, run("2", "lagged"));
    // A much slower vehicle flies other trajectories.
    let tmp = tempfile::tempdir().unwrap();
    let slow = common::write(
        tmp.path(),
        "slow.toml",
        "name = \"slow\"\ntau_s = 0.8\naccel_limit_mps2 = 0.5\n",
    );
    let b = run("2", &slow);
    assert_eq!(b["vehicle"], "slow");
    assert_ne!(a["steps"], b["steps"]);
}

/// The built-in config with `[control]` off: the gateway before lag compensation and
/// the end-game rule.
fn control_off_config(dir: &std::path::Path) -> String {
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/default.toml"),
    )
    .unwrap()
    .replace("lead_s = 0.12", "lead_s = 0.0")
    .replace("endgame = true", "endgame = false");
    assert!(text.contains("lead_s = 0.0") && text.contains("endgame = false"));
    common::write(dir, "control-off.toml", &text)
}

/// Issue 13: with lagged vehicles the filter let drones coast into each other (≤ 0.2 m) and
/// the last pursuer was held off the evader after the first capture. With `[control]` at
/// its defaults the same episodes collide less and capture more. (Since issue 22 the
/// filter's lifetime rule — no approach that a setpoint held four periods would carry into
/// a margin — keeps even the `[control]`-off episodes from colliding, so the collisions
/// compare as no more.)
#[test]
fn regression_lagged_vehicles_collide_less_and_capture_more_with_the_control_defaults() {
    let fx = need_fixtures!();
    let m = model(&fx, "dacoop_a_authors.onnx");
    let tmp = tempfile::tempdir().unwrap();
    let off = control_off_config(tmp.path());
    let run = |config: Option<&str>| {
        let mut args = vec![
            "validate",
            "--policy",
            &m,
            "--episodes",
            "150",
            "--seed",
            "0",
            "--vehicle",
            "lagged",
            "--json",
        ];
        if let Some(c) = config {
            args.extend(["--config", c]);
        }
        json(&dacoop(&args))
    };
    let (before, after) = (run(Some(&off)), run(None));
    let count = |v: &serde_json::Value, k: &str| v[k].as_u64().unwrap();
    assert!(count(&before, "timeouts") > 0, "the premise: {before}");
    assert!(
        count(&after, "collisions") <= count(&before, "collisions"),
        "{before}\n{after}"
    );
    assert!(
        count(&after, "successes") > count(&before, "successes"),
        "{before}\n{after}"
    );
}

#[test]
fn a_bad_vehicle_is_refused_with_what_and_where() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = common::write(tmp.path(), "bad.toml", "tau_s = 0.1\nlagg = 3\n");
    let out = dacoop(&[
        "validate",
        "--policy",
        "apf",
        "--episodes",
        "2",
        "--vehicle",
        &bad,
    ]);
    common::assert_one_line_error(&out, &["bad.toml", "lagg"]);
    let neg = common::write(tmp.path(), "neg.toml", "mocap_latency_ms = -5\n");
    let out = dacoop(&[
        "validate",
        "--policy",
        "apf",
        "--episodes",
        "2",
        "--vehicle",
        &neg,
    ]);
    common::assert_one_line_error(&out, &["mocap_latency_ms = -5", "0..500 ms"]);
    let rec = tmp.path().join("rec");
    let out = dacoop(&[
        "validate",
        "--policy",
        "apf",
        "--episodes",
        "2",
        "--vehicle",
        "lagged",
        "--record",
        rec.to_str().unwrap(),
    ]);
    common::assert_one_line_error(&out, &["--record", "--vehicle"]);
    assert!(!rec.exists(), "nothing half-done");
}
