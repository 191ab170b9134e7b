//! The gateway's command line: config errors, and `dacoop run` on the built-in default.

mod common;

use common::{assert_one_line_error, dacoop, write};

const GOOD: &str = include_str!("../configs/default.toml");

#[test]
fn bad_configs_name_the_key_and_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let cases = [
        (
            "syntax.toml",
            "rate_hz = \n".to_string(),
            vec!["syntax.toml"],
        ),
        (
            "rate.toml",
            GOOD.replace("rate_hz = 10.0", "rate_hz = -3"),
            vec!["rate.toml", "rate_hz"],
        ),
        (
            "uri.toml",
            GOOD.replace("udpout:127.0.0.1:14602", "tcp://nowhere"),
            vec!["uri.toml", "drone[1].link"],
        ),
        (
            "mocap.toml",
            GOOD.replace("vrpn://127.0.0.1:3883", "optitrack://x"),
            vec!["mocap.toml", "mocap.uri"],
        ),
        (
            "typo.toml",
            GOOD.replace("altitude_m", "altitud_m"),
            vec!["typo.toml", "altitud_m"],
        ),
        (
            "gzip.toml",
            format!("{GOOD}\n[recording]\ncompression = \"gzip\"\n"),
            vec!["gzip.toml", "gzip", "zstd", "lz4", "none"],
        ),
        (
            "dup.toml",
            GOOD.replace("name = \"p2\"", "name = \"p1\""),
            vec!["dup.toml", "drone[1].name"],
        ),
        (
            "noevader.toml",
            GOOD.replace("role = \"evader\"", "role = \"pursuer\""),
            vec!["noevader.toml", "evader"],
        ),
        (
            "nocapture.toml",
            GOOD.replace("evader_separation_m = 0.12", "evader_separation_m = 0.25"),
            vec![
                "nocapture.toml",
                "safety.evader_separation_m",
                "capture radius",
            ],
        ),
        (
            "negmargin.toml",
            GOOD.replace("obstacle_margin_m = 0.15", "obstacle_margin_m = -1"),
            vec!["negmargin.toml", "safety.obstacle_margin_m"],
        ),
        (
            "streams.toml",
            GOOD.replace(
                "# max_live_streams_per_client = 24",
                "max_live_streams_per_client = 32",
            ),
            vec![
                "streams.toml",
                "server.max_live_streams_per_client",
                "server.max_connections_per_client (32)",
            ],
        ),
        (
            "proxy.toml",
            GOOD.replace("trusted_proxies = []", "trusted_proxies = [\"proxy.lab\"]"),
            vec!["proxy.toml", "trusted_proxies"],
        ),
        (
            "landv.toml",
            GOOD.replace(
                "land_battery_v = { crazyflie = 3.1",
                "land_battery_v = { crazyflie = 3.6",
            ),
            vec![
                "landv.toml",
                "safety.land_battery_v.crazyflie",
                "min_battery_v.crazyflie (3.5 V)",
            ],
        ),
        (
            "lead.toml",
            GOOD.replace("lead_s = 0.12", "lead_s = -0.1"),
            vec!["lead.toml", "control.lead_s"],
        ),
        (
            "ring.toml",
            GOOD.replace("endgame_ring_m = 0.2", "endgame_ring_m = 0.4"),
            vec!["ring.toml", "control.endgame_ring_m", "capture radius"],
        ),
        (
            "accel.toml",
            GOOD.replace("max_accel_mps2 = 0.0", "max_accel_mps2 = nan"),
            vec!["accel.toml", "control.max_accel_mps2"],
        ),
    ];
    for (name, text, needles) in cases {
        let p = write(tmp.path(), name, &text);
        assert_one_line_error(&dacoop(&["run", "--config", &p, "--sim"]), &needles);
    }
    assert_one_line_error(
        &dacoop(&["run", "--config", "/nonexistent/gw.toml"]),
        &["/nonexistent/gw.toml"],
    );
}

#[test]
fn the_built_in_default_config_is_valid() {
    let cfg = dacoop::gateway::config::GatewayConfig::builtin();
    assert_eq!(cfg.drones.len(), 4);
    assert_eq!(
        cfg.policy, "default",
        "the project's own policy, never the authors' model"
    );
    let roles: Vec<_> = cfg.drones.iter().map(|d| d.role).collect();
    use dacoop::gateway::config::Role::*;
    assert_eq!(roles, [Pursuer, Pursuer, Pursuer, Evader]);
}

#[test]
fn run_on_the_simulated_fleet_prints_a_json_summary() {
    let tmp = tempfile::tempdir().unwrap();
    let text = GOOD
        .replace("max_duration_s = 100.0", "max_duration_s = 4.0")
        .replace(
            "recordings_dir = \"recordings\"",
            &format!("recordings_dir = \"{}\"", tmp.path().join("rec").display()),
        );
    let p = write(tmp.path(), "short.toml", &text);
    let out = dacoop(&["run", "--config", &p, "--sim"]);
    assert!(out.status.success(), "{}", common::stderr(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    assert!(
        ["captured", "timeout", "collision", "aborted"].contains(&v["outcome"].as_str().unwrap()),
        "{v}"
    );
    for k in ["duration_s", "capture_time_s", "drones"] {
        assert!(v.get(k).is_some(), "missing {k}");
    }
    assert_eq!(v["drones"].as_array().unwrap().len(), 4);
    assert!(std::path::Path::new(v["recording"].as_str().unwrap()).exists());
}
