//! `dacoop analyse`: the paper's attention and formation analyses. The simulated episodes
//! are validation's own (the same steps as `dacoop validate` for the seed), every pursuer
//! state is counted once, the α0 selections nest, and a flight's recording is analysed
//! tick by tick; a policy without a value stream is refused.

mod common;

use serde_json::Value;

use common::{dacoop, json, stderr};

fn n(v: &Value) -> u64 {
    v.as_u64().unwrap_or_else(|| panic!("not a count: {v}"))
}

#[test]
fn simulated_analyses_count_every_state_of_validations_episodes() {
    let fixtures = need_fixtures!();
    let authors = fixtures.join("policies/dacoop_a_authors.onnx");
    let authors = authors.to_str().unwrap();
    let out = dacoop(&[
        "analyse",
        "--policy",
        authors,
        "--episodes",
        "40",
        "--seed",
        "4",
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let r = json(&out);
    let v = dacoop(&[
        "validate",
        "--policy",
        authors,
        "--episodes",
        "40",
        "--seed",
        "4",
        "--json",
    ]);
    let v = json(&v);
    // One state per pursuer per decision: validation's steps, three pursuers.
    assert_eq!(n(&r["states"]), 3 * n(&v["steps"]));
    let e = &r["events"];
    assert_eq!(
        n(&e["e1"]) + n(&e["e2"]) + n(&e["skipped"]),
        n(&r["states"])
    );
    let rate = r["e1_rate"].as_f64().unwrap();
    assert!((rate - n(&e["e1"]) as f64 / (n(&e["e1"]) + n(&e["e2"])) as f64).abs() < 1e-12);
    // A larger α0 selects a subset of the states a smaller one does.
    let f = r["formation"].as_array().unwrap();
    assert_eq!(f.len(), 5);
    for w in f.windows(2) {
        assert!(n(&w[1]["selected"]) <= n(&w[0]["selected"]), "{w:?}");
    }
    for x in f {
        assert!(n(&x["apfa_greater"]) <= n(&x["selected"]));
    }
    assert!(
        n(&f[0]["selected"]) > 0,
        "no state selected at α0 = 0.5 in 40 episodes"
    );
    // The same seed gives the same counts.
    let again = json(&dacoop(&[
        "analyse",
        "--policy",
        authors,
        "--episodes",
        "40",
        "--seed",
        "4",
        "--json",
    ]));
    assert_eq!(again["events"], r["events"]);
    assert_eq!(again["formation"], r["formation"]);
}

#[test]
fn a_recording_is_analysed_tick_by_tick_and_apf_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("episodes");
    let out = dacoop(&[
        "validate",
        "--episodes",
        "1",
        "--record",
        rec.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let ep = rec.join("episode-000000.jsonl");
    let steps = std::fs::read_to_string(&ep)
        .unwrap()
        .lines()
        .filter(|l| l.contains("\"actions\":["))
        .count() as u64;
    let out = dacoop(&["analyse", ep.to_str().unwrap(), "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let r = json(&out);
    assert_eq!(n(&r["states"]), 3 * steps);
    let e = &r["events"];
    assert_eq!(n(&e["e1"]) + n(&e["e2"]) + n(&e["skipped"]), 3 * steps);
    let o = dacoop(&["analyse", "--policy", "apf", "--episodes", "1"]);
    common::assert_one_line_error(&o, &["apf", "value stream"]);
    let me = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/policies/me.onnx");
    let o = dacoop(&["analyse", "--policy", me, "--episodes", "1"]);
    common::assert_one_line_error(&o, &["me.onnx", "picks headings", "analyse"]);
}
