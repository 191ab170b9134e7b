//! `dacoop train`: a short run end to end (curve, plot, exports that the runtime flies),
//! determinism for a seed, exact resumption, the paper's comparisons, and bad input.

mod common;

use std::path::Path;

use common::{assert_one_line_error, dacoop, json, stderr, stdout, write};

/// A few episodes, a small memory, learning from the first round.
const SMALL: &str = "[train]
episodes = 4
parallel_episodes = 2
memory = 3000
learning_starts = 500
learn_steps_per_episode = 15
batch = 32
validate_every = 2
validation_episodes = 4
epsilon_decay = 0.2
";

fn train(dir: &Path, config: &str, out: &str, extra: &[&str]) -> std::process::Output {
    let cfg = write(dir, "train.toml", config);
    let out = dir.join(out);
    let mut args = vec!["train", "--config", &cfg, "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    dacoop(&args)
}

fn ok(o: &std::process::Output) {
    assert!(o.status.success(), "train failed: {}", stderr(o));
}

/// The curve without its wall-clock column.
fn curve_without_time(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("curve.csv")).unwrap();
    text.lines()
        .map(|l| {
            let mut f: Vec<&str> = l.split(',').collect();
            f.remove(4);
            f.join(",")
        })
        .collect()
}

#[test]
fn a_short_run_writes_its_curve_plot_and_a_policy_the_runtime_flies() {
    let dir = tempfile::tempdir().unwrap();
    let o = train(dir.path(), SMALL, "run", &["--json"]);
    ok(&o);
    let s = json(&o);
    let run = dir.path().join("run");
    assert_eq!(s["episodes"], 4);
    assert_eq!(s["algo"], "dacoop-a");
    assert!(s["env_steps_per_s"].as_f64().unwrap() > 0.0);
    assert!(s["learning_steps_per_s"].as_f64().unwrap() > 0.0);

    let text = std::fs::read_to_string(run.join("curve.csv")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 3, "header and two checkpoints: {text}");
    let header: Vec<&str> = lines[0].split(',').collect();
    let col = |row: &str, name: &str| -> f64 {
        let i = header.iter().position(|h| *h == name).unwrap();
        row.split(',').nth(i).unwrap().parse().unwrap()
    };
    assert_eq!(col(lines[1], "episode"), 2.0);
    assert_eq!(col(lines[2], "episode"), 4.0);
    // ε after episodes 1 and 3 (0-based), 0.2 per episode.
    assert!((col(lines[1], "epsilon") - 0.8).abs() < 1e-9);
    assert!((col(lines[2], "epsilon") - 0.4).abs() < 1e-9);
    // Two rounds of two episodes, 15 learning steps per episode each once the memory
    // holds 500 transitions (the first round already does: 3 pursuers, ≥ 200 steps).
    assert_eq!(col(lines[2], "learning_steps"), 60.0);
    assert_eq!(s["learning_steps"], 60);
    assert!(col(lines[2], "loss").is_finite());
    let v = col(lines[2], "val_success")
        + col(lines[2], "val_collision")
        + col(lines[2], "val_timeout");
    assert!((v - 1.0).abs() < 1e-9, "validation outcomes add up: {v}");

    // The csv crate reads the curve back as the run's rows.
    let rows = dacoop::train::read_curve_csv(&run.join("curve.csv")).unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!((rows[0].episode, rows[1].episode), (2, 4));
    assert_eq!(rows[1].learning_steps, 60);
    assert!((rows[1].val_success - col(lines[2], "val_success")).abs() < 1e-12);

    // The plot is a real PNG of the promised size.
    let decoder = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(run.join("curve.png")).unwrap(),
    ));
    let reader = decoder.read_info().unwrap();
    assert_eq!((reader.info().width, reader.info().height), (900, 600));

    // The exports load in the runtime and fly validation episodes.
    for model in ["policy.onnx", "best.onnx", "checkpoints/ep-000002.onnx"] {
        let p = run.join(model);
        let v = json(&dacoop(&[
            "validate",
            "--policy",
            p.to_str().unwrap(),
            "--episodes",
            "8",
            "--json",
        ]));
        assert_eq!(v["episodes"], 8, "{model}");
        let total = v["successes"].as_u64().unwrap()
            + v["collisions"].as_u64().unwrap()
            + v["timeouts"].as_u64().unwrap();
        assert_eq!(total, 8);
    }
    // The export is the trained network, not its initialisation.
    let trained = dacoop::policy::export::read_onnx_weights(&run.join("policy.onnx")).unwrap();
    let first =
        dacoop::policy::export::read_onnx_weights(&run.join("checkpoints/ep-000002.onnx")).unwrap();
    assert_ne!(trained, first);
    assert_ne!(trained, dacoop::policy::export::NetWeights::random(1));
}

#[test]
fn a_seed_gives_the_same_policy_whatever_the_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    ok(&train(dir.path(), SMALL, "a", &[]));
    ok(&train(dir.path(), SMALL, "b", &["--threads", "1"]));
    ok(&train(dir.path(), SMALL, "c", &["--seed", "2"]));
    let bytes = |run: &str| std::fs::read(dir.path().join(run).join("policy.onnx")).unwrap();
    assert_eq!(bytes("a"), bytes("b"));
    assert_ne!(bytes("a"), bytes("c"));
    assert_eq!(
        curve_without_time(&dir.path().join("a")),
        curve_without_time(&dir.path().join("b"))
    );
}

#[test]
fn an_interrupted_run_resumes_exactly_where_it_stopped() {
    let dir = tempfile::tempdir().unwrap();
    ok(&train(dir.path(), SMALL, "straight", &[]));
    let o = train(dir.path(), SMALL, "cut", &["--stop-after", "2", "--json"]);
    ok(&o);
    assert_eq!(json(&o)["episodes"], 2);
    let cut = dir.path().join("cut");
    assert!(cut.join("checkpoint.safetensors").exists());
    assert!(!cut.join("policy.onnx").exists(), "no final policy yet");

    // Not without --resume, and not with another config.
    let o = train(dir.path(), SMALL, "cut", &[]);
    assert_one_line_error(&o, &["--resume", "cut"]);
    let o = train(dir.path(), SMALL, "cut", &["--resume", "--seed", "9"]);
    assert_one_line_error(&o, &["config differs", "seed"]);

    let o = train(dir.path(), SMALL, "cut", &["--resume", "--json"]);
    ok(&o);
    assert_eq!(json(&o)["resumed_from"], 2);
    let bytes = |run: &str| std::fs::read(dir.path().join(run).join("policy.onnx")).unwrap();
    assert_eq!(bytes("straight"), bytes("cut"));
    assert_eq!(
        curve_without_time(&dir.path().join("straight")),
        curve_without_time(&cut)
    );
    // The per-episode log (returns, and the attention KL of the learning steps) too.
    let log = |run: &Path| std::fs::read_to_string(run.join("episodes.csv")).unwrap();
    let straight = log(&dir.path().join("straight"));
    assert_eq!(
        straight.lines().count(),
        1 + 4,
        "a row per episode: {straight}"
    );
    assert!(
        straight.lines().skip(1).any(|l| !l.ends_with("NaN")),
        "learning steps logged their KL: {straight}"
    );
    assert_eq!(straight, log(&cut));

    // A finished run can be extended, not shortened, under a config that agrees with
    // what it did: here β must keep the horizon it had (4 episodes), and a new learning
    // rate may start where the run stopped, not before.
    let o = train(dir.path(), SMALL, "cut", &["--resume", "--episodes", "1"]);
    assert_one_line_error(&o, &["1 episodes", "4"]);
    let o = train(dir.path(), SMALL, "cut", &["--resume", "--episodes", "6"]);
    assert_one_line_error(&o, &["config differs", "beta_episodes"]);
    let longer = format!("{SMALL}beta_episodes = 4\nlr_after = [[2, 1e-4]]\n");
    let o = train(dir.path(), &longer, "cut", &["--resume", "--episodes", "6"]);
    assert_one_line_error(&o, &["config differs", "lr_after", "episode 2"]);
    let longer = format!("{SMALL}beta_episodes = 4\nlr_after = [[4, 1e-4]]\n");
    let o = train(
        dir.path(),
        &longer,
        "cut",
        &["--resume", "--episodes", "6", "--json"],
    );
    ok(&o);
    assert_eq!(json(&o)["episodes"], 6);
    let rows = curve_without_time(&cut);
    assert_eq!(rows.len(), 4, "checkpoints at 2, 4 and 6: {rows:?}");
    assert!(rows[3].starts_with("6,"));
    assert_ne!(
        bytes("straight"),
        bytes("cut"),
        "policy.onnx is now episode 6's"
    );
}

#[test]
fn a_run_stopped_before_it_learned_resumes() {
    // The first checkpoint comes before any learning step: its mean loss is NaN, which
    // JSON cannot hold, and the resumed run must still read it back.
    let dir = tempfile::tempdir().unwrap();
    let cfg = SMALL
        .replace("memory = 3000", "memory = 20000")
        .replace("learning_starts = 500", "learning_starts = 10000");
    ok(&train(dir.path(), &cfg, "straight", &[]));
    ok(&train(dir.path(), &cfg, "cut", &["--stop-after", "2"]));
    let rows = curve_without_time(&dir.path().join("cut"));
    let first: Vec<&str> = rows[1].split(',').collect();
    assert_eq!(
        (first[2], first[7]),
        ("0", "NaN"),
        "no learning by episode 2: {rows:?}"
    );
    let o = train(dir.path(), &cfg, "cut", &["--resume", "--json"]);
    ok(&o);
    assert_eq!(json(&o)["resumed_from"], 2);
    assert_eq!(
        curve_without_time(&dir.path().join("straight")),
        curve_without_time(&dir.path().join("cut"))
    );
}

#[test]
fn every_comparison_trains_and_exports() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SMALL.replace("episodes = 4", "episodes = 2");
    for algo in [
        "dacoop-a",
        "dacoop",
        "no-kl",
        "dacoop-att",
        "me",
        "d3qn-att",
        "maac",
    ] {
        let o = train(dir.path(), &cfg, algo, &["--algo", algo, "--json"]);
        ok(&o);
        assert_eq!(json(&o)["algo"], algo);
        let w =
            dacoop::policy::export::read_onnx_weights(&dir.path().join(algo).join("policy.onnx"))
                .unwrap();
        let attention_zero = w.tensors["attention.weight"].1.iter().all(|&x| x == 0.0)
            && w.tensors["attention.bias"].1.iter().all(|&x| x == 0.0);
        // Heading policies are tagged: validation runs them with their own actions; the
        // gateway's loader, and a flown validation, refuse to fly them as APF-A.
        let model = dir.path().join(algo).join("policy.onnx");
        let m = model.to_str().unwrap();
        let v = dacoop(&["validate", "--policy", m, "--episodes", "2", "--json"]);
        assert!(v.status.success(), "{algo}: {}", stderr(&v));
        let headings = matches!(algo, "me" | "d3qn-att" | "maac");
        let want = if headings { "headings" } else { "apf-a" };
        assert_eq!(json(&v)["action_space"], want, "{algo}");
        // The gateway's loader takes either action space and knows which it has; the
        // tools that study (λ, η) refuse heading models, naming the algorithms.
        let gateway = dacoop::policy::from_spec(m, 0.0, 0.0, false).unwrap();
        assert_eq!(gateway.picks_headings(), headings, "{algo}");
        let apf_only = dacoop::policy::OnnxPolicy::load_apf(m);
        if headings {
            let e = apf_only.err().unwrap().to_string();
            assert!(
                e.contains("policy.onnx") && e.contains(algo_hint(algo)),
                "{e}"
            );
        } else {
            assert!(apf_only.is_ok(), "{algo}");
        }
        // Flown through the gateway's tick on vehicle models, each with its own actions.
        let flown = dacoop(&[
            "validate",
            "--policy",
            m,
            "--episodes",
            "2",
            "--vehicle",
            "ideal",
            "--json",
        ]);
        assert!(flown.status.success(), "{algo}: {}", stderr(&flown));
        assert_eq!(json(&flown)["action_space"], want, "{algo}");
        // Mean embedding is exported as attention with a uniform softmax.
        assert_eq!(
            attention_zero,
            matches!(algo, "dacoop" | "me" | "maac"),
            "{algo}: attention zeroed = {attention_zero}"
        );
    }
    // The comparisons differ from one another in what they learn.
    let bytes = |run: &str| std::fs::read(dir.path().join(run).join("policy.onnx")).unwrap();
    assert_ne!(bytes("dacoop-a"), bytes("no-kl"));
    assert_ne!(bytes("dacoop-a"), bytes("dacoop-att"));
    assert_ne!(bytes("me"), bytes("dacoop"));
    assert_ne!(bytes("me"), bytes("maac"));
}

fn algo_hint(algo: &str) -> &str {
    match algo {
        "me" => "--algo me",
        "maac" => "maac",
        _ => "d3qn-att",
    }
}

/// MAAC: two rounds of two episodes, two epochs of three minibatches each.
const MAAC: &str = "[train]
algo = \"maac\"
episodes = 4
parallel_episodes = 2
validate_every = 2
validation_episodes = 4

[train.maac]
epochs = 2
minibatches = 3
";

#[test]
fn maac_learns_on_policy_resumes_exactly_and_whatever_the_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let o = train(dir.path(), MAAC, "straight", &["--json"]);
    ok(&o);
    let s = json(&o);
    assert_eq!(s["algo"], "maac");
    // Every round runs epochs × minibatches steps of both networks.
    assert_eq!(s["learning_steps"], 2 * 2 * 3);
    let rows = curve_without_time(&dir.path().join("straight"));
    assert_eq!(
        rows.len(),
        3,
        "a header and checkpoints at 2 and 4: {rows:?}"
    );
    for r in &rows[1..] {
        let loss: f64 = r.split(',').nth(7).unwrap().parse().unwrap();
        assert!(loss.is_finite(), "{r}");
    }
    // No replay memory: the checkpoint holds the actor, the critic and their optimisers.
    let ckpt = std::fs::read(dir.path().join("straight/checkpoint.safetensors")).unwrap();
    let names = safetensors::SafeTensors::deserialize(&ckpt)
        .unwrap()
        .names()
        .len();
    assert!(names > 4, "{names} tensors");
    assert!(safetensors::SafeTensors::deserialize(&ckpt)
        .unwrap()
        .tensor("extra/critic.params")
        .is_ok());
    // The policy moved from its initial weights.
    let w0 = dacoop::policy::export::NetWeights::random(1);
    let trained =
        dacoop::policy::export::read_onnx_weights(&dir.path().join("straight/policy.onnx"))
            .unwrap();
    assert_ne!(
        w0.tensors["layer5.weight"],
        trained.tensors["layer5.weight"]
    );

    ok(&train(dir.path(), MAAC, "one-thread", &["--threads", "1"]));
    ok(&train(dir.path(), MAAC, "cut", &["--stop-after", "2"]));
    assert!(!dir.path().join("cut/policy.onnx").exists());
    let o = train(dir.path(), MAAC, "cut", &["--resume", "--json"]);
    ok(&o);
    assert_eq!(json(&o)["resumed_from"], 2);
    let bytes = |run: &str| std::fs::read(dir.path().join(run).join("policy.onnx")).unwrap();
    assert_eq!(bytes("straight"), bytes("cut"));
    assert_eq!(bytes("straight"), bytes("one-thread"));
    let log =
        |run: &str| std::fs::read_to_string(dir.path().join(run).join("episodes.csv")).unwrap();
    assert_eq!(log("straight"), log("cut"));
    assert_eq!(
        curve_without_time(&dir.path().join("straight")),
        curve_without_time(&dir.path().join("cut"))
    );
    // A D3QN checkpoint is not a MAAC one, and the other way round.
    let o = train(
        dir.path(),
        &MAAC.replace("episodes = 4", "episodes = 6"),
        "cut",
        &["--resume", "--algo", "me"],
    );
    assert_one_line_error(&o, &["config differs", "algo"]);
    // Bad hyper-parameters are named.
    let o = train(
        dir.path(),
        &MAAC.replace("epochs = 2", "epochs = 0"),
        "bad",
        &[],
    );
    assert_one_line_error(&o, &["train.maac.epochs"]);
}

#[test]
fn bad_configs_and_checkpoints_get_one_clear_line() {
    let dir = tempfile::tempdir().unwrap();
    let o = train(dir.path(), "[train]\nepisods = 3\n", "x", &[]);
    assert_one_line_error(&o, &["train.toml", "episods"]);
    let o = train(dir.path(), "[train]\nlr = -1\n", "x", &[]);
    assert_one_line_error(&o, &["train.lr"]);
    let o = train(
        dir.path(),
        "[train]\ncapture_rule = \"quorum-4\"\n",
        "x",
        &[],
    );
    assert_one_line_error(&o, &["train.capture_rule", "never be reached by 3"]);
    let o = train(dir.path(), "[train]\ncapture_rule = \"all\"\n", "x", &[]);
    assert_one_line_error(&o, &["train.toml", "capture rule 'all'"]);
    let o = train(dir.path(), "[train]\npursuers = 28\n", "x", &[]);
    assert_one_line_error(&o, &["train.pursuers", "4 rows of 9"]);
    let o = train(dir.path(), "[train]\narena = \"nowhere\"\n", "x", &[]);
    assert_one_line_error(&o, &["nowhere"]);
    let o = dacoop(&["train", "--algo", "dqn", "--out", "x"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("dqn"), "{}", stderr(&o));

    // A damaged checkpoint is named, and nothing else in the run is touched.
    ok(&train(dir.path(), SMALL, "run", &["--stop-after", "2"]));
    let run = dir.path().join("run");
    let ckpt = run.join("checkpoint.safetensors");
    let curve = std::fs::read(run.join("curve.csv")).unwrap();
    std::fs::write(&ckpt, b"not a checkpoint").unwrap();
    let o = train(dir.path(), SMALL, "run", &["--resume"]);
    assert_one_line_error(&o, &["checkpoint", "checkpoint.safetensors"]);
    assert_eq!(std::fs::read(run.join("curve.csv")).unwrap(), curve);
    assert!(stdout(&o).is_empty());
}
