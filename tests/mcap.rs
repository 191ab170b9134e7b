//! Missions as MCAP, read back with PyPI's `mcap` reader (not our writer's crate): the
//! live recording of a simulated mission, what a `kill -9` leaves of one, and
//! `dacoop export --mcap` of a `validate --record` episode.

mod common;

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::{dacoop, four_drone_config, require_python, write};
use serde_json::Value;

/// Reads an MCAP file and prints one JSON object: for every channel its schema, encoding
/// and messages' log times; the decoded poses; the JSON channels' payloads. `seek`: the
/// seeking reader (needs the summary) and a check that the summary's counts agree;
/// `stream`: the non-seeking reader, which stops at a broken tail (`stopped` says why).
const READER: &str = r#"
import json, sys
from mcap.reader import make_reader, NonSeekingReader
from mcap_protobuf.decoder import DecoderFactory

path, mode = sys.argv[1], sys.argv[2]
out = {"channels": {}, "poses": {}, "json": {}, "stopped": None, "summary_counts": None}
f = open(path, "rb")
dec = DecoderFactory()
decoders = {}
if mode == "seek":
    reader = make_reader(f, decoder_factories=[dec])
    s = reader.get_summary()
    out["summary_counts"] = {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}
    out["compressions"] = sorted({ci.compression for ci in s.chunk_indexes})
else:
    reader = NonSeekingReader(f)
# In the file's order: a log-time order would hold everything back until the end.
it = reader.iter_messages(log_time_order=(mode == "seek"))
while True:
    try:
        schema, channel, message = next(it)
    except StopIteration:
        break
    except Exception as e:
        out["stopped"] = type(e).__name__ + ": " + str(e)
        break
    c = out["channels"].setdefault(channel.topic, {
        "schema": schema.name if schema else None,
        "schema_encoding": schema.encoding if schema else None,
        "encoding": channel.message_encoding, "log_times": []})
    c["log_times"].append(message.log_time)
    if channel.message_encoding == "json":
        out["json"].setdefault(channel.topic, []).append(json.loads(message.data))
    elif channel.topic.endswith("/pose"):
        if schema.id not in decoders:
            decoders[schema.id] = dec.decoder_for("protobuf", schema)
        p = decoders[schema.id](message.data)
        out["poses"].setdefault(channel.topic, []).append({
            "log_time": message.log_time, "frame": p.frame_id,
            "stamp": p.timestamp.seconds * 1000000000 + p.timestamp.nanos,
            "xyz": [p.pose.position.x, p.pose.position.y, p.pose.position.z]})
print(json.dumps(out))
"#;

fn read_mcap(path: &Path, mode: &str) -> Value {
    let out = Command::new(common::python())
        .args(["-c", READER])
        .arg(path)
        .arg(mode)
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "reading {}: {}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the reader's JSON")
}

fn have_python() -> bool {
    require_python("mcap", "mcap") && require_python("mcap_protobuf", "mcap-protobuf-support")
}

fn count(m: &Value, topic: &str) -> usize {
    m["channels"][topic]["log_times"]
        .as_array()
        .map_or(0, Vec::len)
}

/// Every channel's log times never go back; the poses' strictly increase.
fn assert_monotonic(m: &Value) {
    for (topic, c) in m["channels"].as_object().unwrap() {
        let t: Vec<u64> = c["log_times"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        for w in t.windows(2) {
            if topic.ends_with("/pose") {
                assert!(w[0] < w[1], "{topic}: {} then {}", w[0], w[1]);
            } else {
                assert!(w[0] <= w[1], "{topic}: {} then {}", w[0], w[1]);
            }
        }
    }
}

fn ns(base_ns: u64, t_s: f64) -> i128 {
    base_ns as i128 + (t_s * 1e9).round() as i128
}

/// The distinct mocap samples of `drone` in a recording: (receive time ns, position), a
/// new one whenever `t_s − pose_age_ms` moves on by more than a millisecond (a sample
/// repeated by the next tick has the same receive time to within rounding).
fn samples(lines: &[Value], base_ns: u64, drone: &str) -> Vec<(i128, [f64; 3])> {
    let mut out: Vec<(i128, [f64; 3])> = Vec::new();
    for l in lines
        .iter()
        .filter(|l| l["kind"] == "tick" || l["kind"] == "positioning")
    {
        let t = l["t_s"].as_f64().unwrap();
        let d = l["drones"]
            .as_array()
            .unwrap()
            .iter()
            .find(|d| d["name"] == drone)
            .unwrap();
        let Some(age) = d["pose_age_ms"].as_f64() else {
            continue;
        };
        let rx = ns(base_ns, t - age / 1000.0);
        if out.last().is_some_and(|(last, _)| rx - last < 1_000_000) {
            continue;
        }
        let p = &d["position"];
        out.push((
            rx,
            [
                p[0].as_f64().unwrap(),
                p[1].as_f64().unwrap(),
                p[2].as_f64().unwrap(),
            ],
        ));
    }
    out
}

const TOPICS: [(&str, &str, &str); 8] = [
    ("/arena", "foxglove.SceneUpdate", "protobuf"),
    ("/scene", "foxglove.SceneUpdate", "protobuf"),
    ("/tf", "foxglove.FrameTransforms", "protobuf"),
    ("/log", "foxglove.Log", "protobuf"),
    ("/dacoop/tick", "dacoop.Tick", "json"),
    ("/dacoop/mission", "dacoop.Mission", "json"),
    ("/drones/p1/pose", "foxglove.PoseInFrame", "protobuf"),
    ("/pursuers/p1/metrics", "dacoop.PursuerMetrics", "json"),
];

/// Six seconds of pursuit after positioning to the starts of a reset (positioning lines
/// too).
fn short_mission(dir: &Path) -> String {
    let text = four_drone_config(dir, "").replace("max_duration_s = 60.0", "max_duration_s = 6.0")
        + "[mission]\nstart = \"reset\"\n";
    write(dir, "gw.toml", &text)
}

#[test]
fn a_simulated_mission_is_recorded_as_mcap_with_every_tick_and_mocap_sample() {
    if !have_python() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let cfg = short_mission(dir.path());
    let out = dacoop(&["run", "--sim", "--config", &cfg]);
    assert!(out.status.success(), "{}", common::stderr(&out));
    let summary = common::json(&out);
    let jsonl = PathBuf::from(summary["recording"].as_str().unwrap());
    let mcap = jsonl.with_extension("mcap");
    assert!(mcap.is_file(), "no {}", mcap.display());
    let lines = dacoop::record::read(&jsonl).unwrap();
    let header = &lines[0];
    let base_ns = header["started_unix_ms"].as_u64().expect("started_unix_ms") * 1_000_000;
    let m = read_mcap(&mcap, "seek");
    assert_eq!(m["stopped"], Value::Null, "{}", m["stopped"]);
    // `[recording] compression` defaults to zstd: every chunk says so.
    assert_eq!(m["compressions"], serde_json::json!(["zstd"]));

    // The channels, their schemas and encodings.
    for (topic, schema, enc) in TOPICS {
        let c = &m["channels"][topic];
        assert_eq!(c["schema"], schema, "{topic}");
        assert_eq!(c["encoding"], enc, "{topic}");
        let want = if enc == "json" {
            "jsonschema"
        } else {
            "protobuf"
        };
        assert_eq!(c["schema_encoding"], want, "{topic}");
    }
    for d in ["p1", "p2", "p3", "evader"] {
        assert!(count(&m, &format!("/drones/{d}/setpoint")) > 0, "{d}");
    }
    assert_eq!(count(&m, "/pursuers/evader/metrics"), 0);
    // The summary's counts are the messages read.
    for (topic, n) in m["summary_counts"].as_object().unwrap() {
        assert_eq!(n.as_u64().unwrap() as usize, count(&m, topic), "{topic}");
    }
    assert_monotonic(&m);

    // A tick per tick line, verbatim, at the line's time.
    let ticks: Vec<&Value> = lines.iter().filter(|l| l["kind"] == "tick").collect();
    assert!(ticks.len() > 10, "only {} ticks", ticks.len());
    let recorded = m["json"]["/dacoop/tick"].as_array().unwrap();
    assert_eq!(recorded.len(), ticks.len());
    for (k, (a, b)) in recorded.iter().zip(&ticks).enumerate() {
        assert_eq!(a, *b, "tick {k}");
        let t = m["channels"]["/dacoop/tick"]["log_times"][k]
            .as_u64()
            .unwrap() as i128;
        assert!(
            (t - ns(base_ns, b["t_s"].as_f64().unwrap())).abs() <= 1,
            "tick {k}"
        );
    }
    let positioning = lines.iter().filter(|l| l["kind"] == "positioning").count();
    assert!(positioning > 0, "no positioning lines");
    assert_eq!(count(&m, "/dacoop/positioning"), positioning);
    assert_eq!(count(&m, "/scene"), ticks.len() + positioning);
    assert_eq!(count(&m, "/tf"), ticks.len() + positioning);
    assert_eq!(count(&m, "/dacoop/mission"), 2, "header and summary");
    let events = lines.iter().filter(|l| l["kind"] == "event").count();
    assert_eq!(count(&m, "/log"), events + 2);
    assert_eq!(count(&m, "/pursuers/p2/metrics"), ticks.len());

    // A pose per mocap sample, at its receive time, where the recording has it.
    for d in ["p1", "p2", "p3", "evader"] {
        let want = samples(&lines, base_ns, d);
        let got = m["poses"][format!("/drones/{d}/pose")].as_array().unwrap();
        assert_eq!(got.len(), want.len(), "{d}: poses vs distinct samples");
        for (g, (rx, p)) in got.iter().zip(&want) {
            let t = g["log_time"].as_u64().unwrap() as i128;
            assert!(
                (t - rx).abs() < 1000,
                "{d}: logged at {t}, received at {rx}"
            );
            assert_eq!(g["stamp"], g["log_time"], "{d}");
            assert_eq!(g["frame"], "arena");
            for i in 0..3 {
                let x = g["xyz"][i].as_f64().unwrap();
                assert!((x - p[i]).abs() < 1e-9, "{d}: {:?} vs {p:?}", g["xyz"]);
            }
        }
    }

    // Metrics: the distance to the evader as the recording's positions give it.
    let last = ticks.last().unwrap();
    let pos = |name: &str| {
        let d = last["drones"]
            .as_array()
            .unwrap()
            .iter()
            .find(|d| d["name"] == name)
            .unwrap();
        (
            d["position"][0].as_f64().unwrap(),
            d["position"][1].as_f64().unwrap(),
        )
    };
    let (a, e) = (pos("p1"), pos("evader"));
    let metrics = m["json"]["/pursuers/p1/metrics"].as_array().unwrap();
    let got = metrics.last().unwrap()["distance_m"].as_f64().unwrap();
    assert!((got - (a.0 - e.0).hypot(a.1 - e.1)).abs() < 1e-9, "{got}");
    let att = &metrics.last().unwrap()["attention"];
    assert_eq!(
        att.as_object().unwrap().keys().collect::<Vec<_>>(),
        ["p2", "p3"]
    );
    assert_eq!(att["p2"], last["pursuers"][0]["attention"][0]);

    // Converting the JSONL afterwards gives the same messages.
    let again = dir.path().join("again.mcap");
    let out = dacoop(&[
        "export",
        jsonl.to_str().unwrap(),
        "--mcap",
        again.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", common::stderr(&out));
    let m2 = read_mcap(&again, "seek");
    for (topic, c) in m["channels"].as_object().unwrap() {
        assert_eq!(
            c["log_times"], m2["channels"][topic]["log_times"],
            "{topic} differs between the live and the exported MCAP"
        );
    }
    for (topic, msgs) in m["json"].as_object().unwrap() {
        let again = m2["json"][topic].as_array().unwrap();
        assert_eq!(msgs.as_array().unwrap().len(), again.len(), "{topic}");
        for (k, (a, b)) in msgs.as_array().unwrap().iter().zip(again).enumerate() {
            if let Some(at) = differs(a, b, "") {
                panic!("{topic} message {k}: the live and the exported MCAP differ at {at}");
            }
        }
    }
}

/// Where two JSON values differ (numbers within 1e-12 relative are the same: serde_json
/// reads a few decimal floats an ulp off, and the export reads the lines back).
fn differs(a: &Value, b: &Value, at: &str) -> Option<String> {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            ((x - y).abs() > 1e-12 * x.abs().max(y.abs())).then(|| format!("{at}: {x} vs {y}"))
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => x
            .iter()
            .zip(y)
            .enumerate()
            .find_map(|(i, (x, y))| differs(x, y, &format!("{at}[{i}]"))),
        (Value::Object(x), Value::Object(y)) if x.len() == y.len() => x
            .iter()
            .find_map(|(k, v)| differs(v, y.get(k).unwrap_or(&Value::Null), &format!("{at}.{k}"))),
        _ => (a != b).then(|| format!("{at}: {a} vs {b}")),
    }
}

/// Reads the live stream until mission `id` is pursuing at step `at_least` or later
/// (within `limit`); returns that step.
fn wait_for_step(url: &str, id: &str, at_least: u64, limit: Duration) -> u64 {
    let host = url.trim_start_matches("http://");
    let mut s = std::net::TcpStream::connect(host).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        s,
        "GET /api/v1/live?hz=20 HTTP/1.1\r\nHost: {host}\r\nAccept: text/event-stream\r\n\r\n"
    )
    .unwrap();
    let mut r = BufReader::new(s);
    let end = Instant::now() + limit;
    let mut line = String::new();
    loop {
        assert!(Instant::now() < end, "no step {at_least} within {limit:?}");
        line.clear();
        if r.read_line(&mut line).unwrap() == 0 {
            panic!("the live stream ended");
        }
        let Some(data) = line.trim_end().strip_prefix("data:") else {
            continue;
        };
        let Ok(v) = serde_json::from_str::<Value>(data.trim()) else {
            continue;
        };
        let mission = &v["mission"];
        if mission["id"] == id && mission["phase"] == "pursuing" {
            let step = mission["step"].as_u64().unwrap_or(0);
            if step >= at_least {
                return step;
            }
        }
    }
}

#[test]
fn a_killed_gateway_leaves_an_mcap_whose_ticks_reach_the_last_second() {
    if !have_python() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let cfg = write(dir.path(), "gw.toml", &four_drone_config(dir.path(), ""));
    let mut serve = common::Serve::start(dir.path(), &["--config", &cfg]);
    let url = serve.url.clone();
    let (code, m) = common::http(&url, "POST", "/api/v1/missions", Some("{}"));
    assert_eq!(code, 201, "{m}");
    let id = m["id"].as_str().unwrap().to_string();
    let (code, _) = common::http(&url, "POST", &format!("/api/v1/missions/{id}/start"), None);
    assert_eq!(code, 202);
    // A few seconds of pursuit (10 Hz), then SIGKILL: no drop, no summary, no footer.
    let noted = wait_for_step(&url, &id, 35, Duration::from_secs(60));
    let pid = serve.pid() as i32;
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    while serve.running() {
        std::thread::sleep(Duration::from_millis(20));
    }
    let rec = dir.path().join("rec");
    let mcap = rec.join(format!("{id}.mcap"));
    let lines = dacoop::record::read(&rec.join(format!("{id}.jsonl"))).unwrap();
    assert!(
        lines.iter().all(|l| l["kind"] != "summary"),
        "it was killed"
    );
    let rate_hz = lines[0]["rate_hz"].as_f64().unwrap();
    let m = read_mcap(&mcap, "stream");
    assert!(
        m["stopped"].is_string(),
        "a killed writer leaves no footer: {}",
        m["stopped"]
    );
    let steps: Vec<u64> = m["json"]["/dacoop/tick"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["step"].as_u64().unwrap())
        .collect();
    let last = *steps.last().expect("some ticks");
    eprintln!("killed at step {noted} or later; the MCAP's ticks reach step {last}");
    // At most a second (and the tick that flushes) is lost.
    assert!(
        last + rate_hz as u64 + 1 >= noted,
        "the MCAP stops at step {last}, the mission was at {noted} before the kill"
    );
    // Every tick it has is one the mission flew, in order, none missing.
    let jsonl_steps: Vec<u64> = lines
        .iter()
        .filter(|l| l["kind"] == "tick")
        .map(|l| l["step"].as_u64().unwrap())
        .collect();
    assert_eq!(steps[..], jsonl_steps[..steps.len()]);
    assert_monotonic(&m);
    assert_eq!(count(&m, "/arena"), 1);
}

#[test]
fn export_mcap_of_a_validate_episode_has_a_message_per_line() {
    if !have_python() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("episodes");
    let out = dacoop(&[
        "validate",
        "--policy",
        "apf",
        "--episodes",
        "2",
        "--seed",
        "5",
        "--json",
        "--record",
        rec.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", common::stderr(&out));
    let mut files: Vec<PathBuf> = std::fs::read_dir(&rec)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "jsonl"))
        .collect();
    files.sort();
    assert_eq!(files.len(), 2, "{files:?}");
    // The first episode in each compression (the same messages, read back by the PyPI
    // reader); the default (zstd) for the second.
    for (f, compression) in files
        .iter()
        .take(1)
        .flat_map(|f| ["lz4", "none", "zstd"].map(|c| (f, Some(c))))
        .chain(files.iter().skip(1).map(|f| (f, None)))
    {
        let mut args = vec!["export", f.to_str().unwrap(), "--mcap"];
        args.extend(
            compression
                .map(|c| ["--compression", c])
                .into_iter()
                .flatten(),
        );
        let out = dacoop(&args);
        assert!(out.status.success(), "{}", common::stderr(&out));
        let mcap = f.with_extension("mcap");
        assert_eq!(common::stdout(&out).trim(), mcap.to_str().unwrap());
        let chunks = match compression.unwrap_or("zstd") {
            "none" => "",
            c => c,
        };
        let m = read_mcap(&mcap, "seek");
        assert_eq!(
            m["compressions"],
            serde_json::json!([chunks]),
            "{compression:?}"
        );
        let text = std::fs::read_to_string(f).unwrap();
        let raw: Vec<Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let steps: Vec<&Value> = raw.iter().filter(|l| l.get("actions").is_some()).collect();
        assert_eq!(count(&m, "/dacoop/tick"), steps.len());
        assert_eq!(count(&m, "/scene"), steps.len());
        assert_eq!(count(&m, "/dacoop/mission"), 2);
        assert_eq!(count(&m, "/arena"), 1);
        let n = raw[0]["pursuers"].as_array().unwrap().len();
        let mut drones: Vec<String> = (1..=n).map(|k| format!("p{k}")).collect();
        drones.push("evader".into());
        for (k, d) in drones.iter().enumerate() {
            let poses = m["poses"][format!("/drones/{d}/pose")].as_array().unwrap();
            assert_eq!(poses.len(), steps.len(), "{d}");
            // The last step's position, in metres, at the 0.5 m altitude.
            let want = if k < n {
                &steps.last().unwrap()["pursuers"][k]
            } else {
                &steps.last().unwrap()["evader"]
            };
            let got = &poses.last().unwrap()["xyz"];
            assert_eq!(got[0], want[0], "{d}");
            assert_eq!(got[1], want[1], "{d}");
            assert_eq!(got[2], 0.5);
        }
        // The ticks keep the episode's decisions.
        let tick = &m["json"]["/dacoop/tick"][0];
        assert_eq!(tick["pursuers"][0]["action"], steps[0]["actions"][0]);
        assert_eq!(tick["pursuers"][0]["lambda"], steps[0]["lambda"][0]);
        assert_eq!(tick["pursuers"][0]["attention"], steps[0]["attention"][0]);
        assert_monotonic(&m);
    }
}

#[test]
fn export_mcap_names_what_is_wrong_with_a_recording() {
    let dir = tempfile::tempdir().unwrap();
    let bad = write(dir.path(), "bad.jsonl", "{\"hello\": 1}\n");
    let out = dacoop(&["export", &bad, "--mcap"]);
    common::assert_one_line_error(&out, &["bad.jsonl", "neither a mission recording"]);
    let out = dacoop(&["export", &bad, "--mcap", "--compression", "gzip"]);
    assert!(!out.status.success());
    let e = common::stderr(&out);
    assert!(e.contains("gzip") && e.contains("zstd, lz4, none"), "{e}");
    let arena = write(
        dir.path(),
        "arena.jsonl",
        "{\"kind\":\"header\",\"t_s\":0.0,\"arena\":\"nowhere\",\"drones\":[{\"name\":\"p1\",\"role\":\"pursuer\"}]}\n",
    );
    let out = dacoop(&["export", &arena, "--mcap"]);
    common::assert_one_line_error(&out, &["arena.jsonl", "nowhere", "--arena"]);
}
