//! Bad input anywhere gives one clear error line and a non-zero exit, never a panic.

mod common;

use common::{assert_one_line_error, dacoop, write};

#[test]
fn malformed_arena_toml_names_the_file_and_the_place() {
    let tmp = tempfile::tempdir().unwrap();
    let p = write(
        tmp.path(),
        "broken.toml",
        "name = \"x\"\n[boundary\nmin = [0, 0]\n",
    );
    let out = dacoop(&["validate", "--arena", &p, "--episodes", "1"]);
    assert_one_line_error(&out, &["broken.toml", "line 2"]);
}

#[test]
fn an_obstacle_outside_the_boundary_names_the_obstacle() {
    let tmp = tempfile::tempdir().unwrap();
    let p = write(
        tmp.path(),
        "out.toml",
        "[boundary]\nmin = [0.0, 0.0]\nmax = [3.0, 3.0]\n[[obstacles]]\nkind = \"circle\"\ncenter = [2.9, 1.0]\nradius = 0.5\n[spawn]\npursuers = { min = [0.2, 0.2], max = [2.8, 0.8] }\nevader = { min = [0.2, 2.2], max = [2.8, 2.8] }\n",
    );
    let out = dacoop(&["validate", "--arena", &p, "--episodes", "1"]);
    assert_one_line_error(&out, &["out.toml", "obstacles[0]", "outside the boundary"]);
}

#[test]
fn a_start_region_touching_an_obstacle_is_refused_with_the_distance() {
    let tmp = tempfile::tempdir().unwrap();
    // The pursuer region reaches 0.05 m below the obstacle at y = 1.0 m.
    let p = write(
        tmp.path(),
        "tight.toml",
        "[boundary]\nmin = [0.0, 0.0]\nmax = [3.6, 5.0]\n[[obstacles]]\nkind = \"rect\"\nmin = [0.9, 1.0]\nmax = [1.55, 1.1]\n[spawn]\npursuers = { min = [0.2, 0.2], max = [3.4, 0.95] }\nevader = { min = [0.2, 4.2], max = [3.4, 4.8] }\n",
    );
    let out = dacoop(&["validate", "--arena", &p, "--episodes", "1"]);
    assert_one_line_error(
        &out,
        &["tight.toml", "spawn.pursuers", "0.050 m", "obstacles[0]"],
    );
    // And one whose rows would not fit: 21 pursuers 0.7 m apart in a 0.6 m tall region.
    let p = write(
        tmp.path(),
        "rows.toml",
        "[boundary]\nmin = [0.0, 0.0]\nmax = [3.6, 5.0]\n[spawn]\npursuer_spacing = 0.7\n",
    );
    let out = dacoop(&[
        "validate",
        "--arena",
        &p,
        "--episodes",
        "1",
        "--pursuers",
        "21",
    ]);
    assert_one_line_error(&out, &["21 pursuers", "pursuers 0 and 5", "0.150 m apart"]);
}

#[test]
fn unknown_keys_and_wrong_types_in_an_arena_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let p = write(
        tmp.path(),
        "typo.toml",
        "[boundary]\nmin = [0.0, 0.0]\nmax = [3.6, 5.0]\nobstacle_spacin = 0.01\n",
    );
    assert_one_line_error(
        &dacoop(&["validate", "--arena", &p, "--episodes", "1"]),
        &["typo.toml", "obstacle_spacin"],
    );
    let p = write(
        tmp.path(),
        "types.toml",
        "[boundary]\nmin = \"origin\"\nmax = [3.6, 5.0]\n",
    );
    assert_one_line_error(
        &dacoop(&["validate", "--arena", &p, "--episodes", "1"]),
        &["types.toml", "min"],
    );
    let p = write(
        tmp.path(),
        "inverted.toml",
        "[boundary]\nmin = [3.6, 5.0]\nmax = [0.0, 0.0]\n",
    );
    assert_one_line_error(
        &dacoop(&["validate", "--arena", &p, "--episodes", "1"]),
        &["inverted.toml", "boundary"],
    );
}

#[test]
fn an_unknown_arena_name_lists_the_built_in_ones() {
    let out = dacoop(&["validate", "--arena", "trainign", "--episodes", "1"]);
    assert_one_line_error(&out, &["trainign", "training", "boundary-only", "circle"]);
}

#[test]
fn a_missing_model_file_says_so() {
    let out = dacoop(&[
        "validate",
        "--policy",
        "/nonexistent/model.onnx",
        "--episodes",
        "1",
    ]);
    assert_one_line_error(&out, &["/nonexistent/model.onnx"]);
}

#[test]
fn garbage_and_truncated_model_files_are_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let p = write(
        tmp.path(),
        "garbage.onnx",
        "this is not a protobuf at all \u{1}\u{2}\u{3}",
    );
    assert_one_line_error(
        &dacoop(&["validate", "--policy", &p, "--episodes", "1"]),
        &["garbage.onnx"],
    );
    if let Some(fx) = common::fixtures() {
        let bytes = std::fs::read(fx.join("policies/dacoop_a_authors.onnx")).unwrap();
        let p = tmp.path().join("truncated.onnx");
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        assert_one_line_error(
            &dacoop(&[
                "validate",
                "--policy",
                p.to_str().unwrap(),
                "--episodes",
                "1",
            ]),
            &["truncated.onnx"],
        );
    }
}

#[test]
fn a_model_with_the_wrong_input_width_names_the_input() {
    let fx = need_fixtures!();
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("wide.onnx");
    common::onnx_variant(&fx.join("policies/dacoop_a_authors.onnx"), &p, |m| {
        let g = m.graph.as_mut().unwrap();
        common::set_dims(&mut g.input[0], &[Err("batch"), Ok(10)]);
    });
    let out = dacoop(&[
        "validate",
        "--policy",
        p.to_str().unwrap(),
        "--episodes",
        "1",
    ]);
    assert_one_line_error(&out, &["wide.onnx", "input 'obs'", "width 10"]);
}

#[test]
fn a_model_with_one_output_says_what_is_missing() {
    let fx = need_fixtures!();
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("one_output.onnx");
    common::onnx_variant(&fx.join("policies/dacoop_a_authors.onnx"), &p, |m| {
        m.graph.as_mut().unwrap().output.truncate(1);
    });
    let out = dacoop(&[
        "validate",
        "--policy",
        p.to_str().unwrap(),
        "--episodes",
        "1",
    ]);
    assert_one_line_error(
        &out,
        &["one_output.onnx", "1 output", "Q-values and attention"],
    );
}

#[test]
fn bad_flags_give_one_line() {
    assert_one_line_error(&dacoop(&["validate", "--episodes", "many"]), &["many"]);
    assert_one_line_error(&dacoop(&["validate", "--frobnicate"]), &["--frobnicate"]);
    assert_one_line_error(
        &dacoop(&["validate", "--pursuers", "1", "--episodes", "1"]),
        &["--pursuers 1"],
    );
    assert_one_line_error(&dacoop(&["validate", "--episodes", "0"]), &["--episodes"]);
    assert_one_line_error(
        &dacoop(&["validate", "--threads", "0", "--episodes", "1"]),
        &["--threads"],
    );
    assert_one_line_error(
        &dacoop(&["validate", "--policy", "apf", "--eta=-1", "--episodes", "1"]),
        &["η"],
    );
    assert_one_line_error(
        &dacoop(&[
            "validate",
            "--policy",
            "apf",
            "--plain-apf",
            "--episodes",
            "1",
        ]),
        &["--plain-apf"],
    );
    assert_one_line_error(
        &dacoop(&["validate", "--eta", "1", "--episodes", "1"]),
        &["--eta", "apf", "default"],
    );
    assert_one_line_error(&dacoop(&["frobnicate"]), &["frobnicate"]);
}

#[test]
fn malformed_reference_json_names_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    write(tmp.path(), "apf.json", "{\"cases\": [ {\"pursuers\": 3} ]}");
    let out = dacoop(&["conformance", tmp.path().to_str().unwrap()]);
    assert_one_line_error(&out, &["apf.json"]);
}
