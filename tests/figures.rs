//! CSV and figures from the commands: `dacoop export` (CSV any CSV reader takes back,
//! whatever the names; distance and attention plots), `validate --plot` and
//! `campaign --dry-run --plot`. Each figure is opened as a PNG of the size promised.

mod common;

use std::path::Path;

use serde_json::{json, Value};

use common::{dacoop, python, skip, stderr, stdout};

/// A drone name that broke the hand-written CSV: a comma and quotes.
const AWKWARD: &str = "a,\"b\"";

const TICKS: usize = 30;

/// A mission recording as the gateway writes one (header, ticks, events, summary): three
/// pursuers, the first named [`AWKWARD`], and an evader; returns its path and its lines
/// as read back.
fn recording(dir: &Path) -> (std::path::PathBuf, Vec<Value>) {
    let names = [AWKWARD, "p2", "p3", "e"];
    let mut lines = vec![
        json!({"kind": "header", "t_s": 0.0, "id": "m", "arena": "training",
        "drones": names.iter().enumerate().map(|(i, n)| json!({"name": n,
            "role": if i < 3 { "pursuer" } else { "evader" }, "link": "udp://x", "body": n}))
            .collect::<Vec<_>>()}),
    ];
    lines.push(json!({"kind": "event", "t_s": 0.05, "event": "connecting",
        "detail": {"note": "a, \"quoted\" detail", "n": 3}}));
    for k in 0..TICKS {
        let t = 0.1 * k as f64;
        let drones: Vec<Value> = names
            .iter()
            .enumerate()
            .map(|(i, n)| {
                let x = 0.5 + 0.0137 * (k * (i + 1)) as f64;
                let y = 1.0 / (1.0 + i as f64) + 0.021 * k as f64;
                json!({"name": n, "position": [x, y, 0.5],
                    "pose_age_ms": if k == 3 { Value::Null } else { json!(1.25 + i as f64) },
                    "setpoint": [0.3 * (i as f64).cos(), -0.1], "command": "velocity"})
            })
            .collect();
        let pursuers: Vec<Value> = (0..3)
            .map(|i| {
                let a = 0.2 + 0.6 * ((k + i) % 5) as f64 / 4.0;
                json!({"action": (k + i) % 24, "lambda": 1000.0 / 7.0, "eta": 1e7,
                    "attention": [a, 1.0 - a]})
            })
            .collect();
        lines.push(
            json!({"kind": "tick", "t_s": t, "step": k, "drones": drones, "pursuers": pursuers}),
        );
    }
    lines.push(json!({"kind": "event", "t_s": 3.0, "event": "captured", "detail": null}));
    lines.push(json!({"kind": "summary", "t_s": 3.1, "summary": {"outcome": "captured"}}));
    let path = dir.join("mission-1.jsonl");
    let text: String = lines.iter().map(|l| format!("{l}\n")).collect();
    std::fs::write(&path, text).unwrap();
    // The values as the recording holds them: serde_json's default float parsing may
    // differ from the written value in the last bit, and the CSV carries what it read.
    let read = dacoop::record::read(&path).unwrap();
    assert_eq!(read.len(), lines.len());
    (path, read)
}

fn ticks(lines: &[Value]) -> Vec<&Value> {
    lines.iter().filter(|l| l["kind"] == "tick").collect()
}

/// Width and height from a PNG's header, after checking it decodes.
fn png_size(path: &Path) -> (u32, u32) {
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut r = png::Decoder::new(std::io::BufReader::new(f))
        .read_info()
        .unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    (info.width, info.height)
}

fn reader(path: &Path) -> csv::Reader<std::fs::File> {
    csv::Reader::from_path(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn num(field: &str) -> Option<f64> {
    (!field.is_empty()).then(|| field.parse().unwrap())
}

#[test]
fn a_drone_named_with_a_comma_and_quotes_round_trips_through_export_and_a_csv_reader() {
    let dir = tempfile::tempdir().unwrap();
    let (rec, lines) = recording(dir.path());
    let out = dir.path().join("csv");
    let o = dacoop(&[
        "export",
        rec.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let ticks = ticks(&lines);

    let mut poses = reader(&out.join("poses.csv"));
    assert_eq!(
        poses.headers().unwrap(),
        vec!["t_s", "step", "drone", "x_m", "y_m", "z_m", "age_ms"]
    );
    let rows: Vec<csv::StringRecord> = poses.records().map(Result::unwrap).collect();
    let want: Vec<&Value> = ticks
        .iter()
        .flat_map(|t| t["drones"].as_array().unwrap())
        .collect();
    assert_eq!(rows.len(), want.len(), "one row per drone per tick");
    let per_tick = ticks
        .iter()
        .flat_map(|&t| t["drones"].as_array().unwrap().iter().map(move |_| t));
    for ((row, d), t) in rows.iter().zip(&want).zip(per_tick) {
        assert_eq!(row.len(), 7, "{row:?}");
        assert_eq!(&row[2], d["name"].as_str().unwrap());
        assert_eq!(num(&row[0]), t["t_s"].as_f64());
        assert_eq!(num(&row[1]), t["step"].as_f64());
        for (i, c) in [3, 4, 5].into_iter().enumerate() {
            assert_eq!(num(&row[c]), d["position"][i].as_f64(), "{row:?}");
        }
        assert_eq!(num(&row[6]), d["pose_age_ms"].as_f64(), "{row:?}");
    }
    assert_eq!(rows.iter().filter(|r| &r[2] == AWKWARD).count(), TICKS);

    let mut sp = reader(&out.join("setpoints.csv"));
    assert_eq!(
        sp.headers().unwrap(),
        vec!["t_s", "step", "drone", "vx_mps", "vy_mps", "command"]
    );
    let rows: Vec<csv::StringRecord> = sp.records().map(Result::unwrap).collect();
    assert_eq!(rows.len(), want.len());
    for (row, d) in rows.iter().zip(&want) {
        assert_eq!(&row[2], d["name"].as_str().unwrap());
        assert_eq!(num(&row[3]), d["setpoint"][0].as_f64());
        assert_eq!(num(&row[4]), d["setpoint"][1].as_f64());
        assert_eq!(&row[5], "velocity");
    }

    let mut att = reader(&out.join("attention.csv"));
    assert_eq!(
        att.headers().unwrap(),
        vec![
            "t_s",
            "step",
            "pursuer",
            "action",
            "lambda",
            "eta",
            "attention"
        ]
    );
    let rows: Vec<csv::StringRecord> = att.records().map(Result::unwrap).collect();
    assert_eq!(rows.len(), 3 * TICKS);
    for (row, (t, i)) in rows
        .iter()
        .zip(ticks.iter().flat_map(|t| (0..3).map(move |i| (*t, i))))
    {
        let p = &t["pursuers"][i];
        assert_eq!(&row[2], i.to_string());
        assert_eq!(num(&row[3]), p["action"].as_f64());
        assert_eq!(num(&row[4]), p["lambda"].as_f64());
        assert_eq!(num(&row[5]), p["eta"].as_f64());
        let scores: Vec<f64> = row[6].split(';').map(|s| s.parse().unwrap()).collect();
        let want: Vec<f64> = p["attention"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(scores, want);
    }

    let mut ev = reader(&out.join("events.csv"));
    assert_eq!(ev.headers().unwrap(), vec!["t_s", "event", "detail"]);
    let rows: Vec<csv::StringRecord> = ev.records().map(Result::unwrap).collect();
    let want: Vec<&Value> = lines.iter().filter(|l| l["kind"] == "event").collect();
    assert_eq!(rows.len(), want.len());
    for (row, e) in rows.iter().zip(&want) {
        assert_eq!(&row[1], e["event"].as_str().unwrap());
        let detail: Value = serde_json::from_str(&row[2]).unwrap();
        assert_eq!(
            detail, e["detail"],
            "the detail is its JSON, commas and quotes kept"
        );
    }

    // Python's csv module reads the same names and row counts.
    let script = "import csv, json, sys\n\
        d = sys.argv[1]\n\
        out = {}\n\
        for f in ['poses', 'setpoints', 'attention', 'events']:\n\
        \x20   with open(f'{d}/{f}.csv', newline='') as h:\n\
        \x20       out[f] = list(csv.DictReader(h))\n\
        print(json.dumps({'rows': {k: len(v) for k, v in out.items()},\n\
        \x20   'drones': [r['drone'] for r in out['poses']],\n\
        \x20   'x': [float(r['x_m']) for r in out['poses']],\n\
        \x20   'detail': [json.loads(r['detail']) for r in out['events']]}))\n";
    let py = std::process::Command::new(python())
        .args(["-c", script, out.to_str().unwrap()])
        .output();
    let py = match py {
        Ok(o) if o.status.success() => o,
        Ok(o) => panic!("python: {}", String::from_utf8_lossy(&o.stderr)),
        Err(e) => {
            return skip(
                &common::test_name(),
                &format!("{} cannot run ({e}): install python3", python().display()),
            )
        }
    };
    let got: Value = serde_json::from_str(&stdout(&py)).unwrap();
    let drones: Vec<&Value> = ticks
        .iter()
        .flat_map(|t| t["drones"].as_array().unwrap())
        .collect();
    assert_eq!(got["rows"]["poses"], drones.len());
    assert_eq!(got["rows"]["setpoints"], drones.len());
    assert_eq!(got["rows"]["attention"], 3 * TICKS);
    assert_eq!(got["rows"]["events"], want.len());
    let names: Vec<&Value> = drones.iter().map(|d| &d["name"]).collect();
    assert_eq!(
        got["drones"].as_array().unwrap().iter().collect::<Vec<_>>(),
        names
    );
    let xs: Vec<&Value> = drones.iter().map(|d| &d["position"][0]).collect();
    assert_eq!(got["x"].as_array().unwrap().iter().collect::<Vec<_>>(), xs);
    let details: Vec<&Value> = want.iter().map(|e| &e["detail"]).collect();
    assert_eq!(
        got["detail"].as_array().unwrap().iter().collect::<Vec<_>>(),
        details
    );
}

#[test]
fn export_plot_draws_each_pursuers_distance_to_the_evader_and_its_attention() {
    let dir = tempfile::tempdir().unwrap();
    let (rec, lines) = recording(dir.path());
    let figs = dir.path().join("figs");
    let o = dacoop(&[
        "export",
        rec.to_str().unwrap(),
        "--plot",
        figs.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(png_size(&figs.join("distance.png")), (900, 400));
    assert_eq!(png_size(&figs.join("attention.png")), (900, 3 * 260));
    // --plot alone writes no CSV (neither there nor in the working directory's place).
    assert!(!figs.join("poses.csv").exists());
    assert!(
        stdout(&o).lines().all(|l| l.ends_with(".png")),
        "{}",
        stdout(&o)
    );

    // The plotted data: distances in the plane to the evader, attention on teammates in
    // the header's order, counted here by hand from the recording.
    let tr = dacoop::record::trace(&rec, &dacoop::record::read(&rec).unwrap()).unwrap();
    assert_eq!(tr.evader, "e");
    let names: Vec<&str> = tr.pursuers.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(names, [AWKWARD, "p2", "p3"]);
    let ticks = ticks(&lines);
    for (i, p) in tr.pursuers.iter().enumerate() {
        assert_eq!(p.distance_m.len(), TICKS);
        for (&(t, d), tick) in p.distance_m.iter().zip(&ticks) {
            let pos = |j: usize| {
                let q = &tick["drones"][j]["position"];
                (q[0].as_f64().unwrap(), q[1].as_f64().unwrap())
            };
            let (a, e) = (pos(i), pos(3));
            assert_eq!(t, tick["t_s"].as_f64().unwrap());
            assert!((d - ((a.0 - e.0).powi(2) + (a.1 - e.1).powi(2)).sqrt()).abs() < 1e-12);
        }
        let teammates: Vec<&str> = p.attention.iter().map(|(n, _)| n.as_str()).collect();
        let want: Vec<&str> = names.iter().copied().filter(|n| *n != p.name).collect();
        assert_eq!(teammates, want);
        for (k, (_, s)) in p.attention.iter().enumerate() {
            for (&(_, v), tick) in s.iter().zip(&ticks) {
                assert_eq!(Some(v), tick["pursuers"][i]["attention"][k].as_f64());
            }
        }
    }

    // A recording without a header cannot say who pursues: an error naming the file.
    let bad = dir.path().join("headless.jsonl");
    let text: String = lines[1..].iter().map(|l| format!("{l}\n")).collect();
    std::fs::write(&bad, text).unwrap();
    let o = dacoop(&[
        "export",
        bad.to_str().unwrap(),
        "--plot",
        figs.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("headless.jsonl") && err.contains("header"),
        "{err}"
    );
}

#[test]
fn validate_plot_draws_the_outcome_bars() {
    let dir = tempfile::tempdir().unwrap();
    for (name, extra) in [("one.png", &[][..]), ("seeds.png", &["--seeds", "2"][..])] {
        let p = dir.path().join(name);
        let mut args = vec![
            "validate",
            "--policy",
            "apf",
            "--episodes",
            "6",
            "--plot",
            p.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let o = dacoop(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(png_size(&p), (900, 500), "{name}");
    }
    // A plot that cannot be written is an error naming it.
    let p = dir.path().join("missing/dir/x.png");
    let o = dacoop(&[
        "validate",
        "--policy",
        "apf",
        "--episodes",
        "2",
        "--plot",
        p.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("missing/dir/x.png"), "{}", stderr(&o));
}

#[test]
fn a_campaign_dry_run_plots_its_predictions() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("campaign.png");
    let o = dacoop(&[
        "campaign",
        "--trials",
        "2",
        "--policy",
        "apf",
        "--dry-run",
        "--json",
        "--plot",
        p.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // stdout stays one JSON document.
    let r: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(r["trials"].as_array().unwrap().len(), 2);
    assert_eq!(png_size(&p), (900, 500));
}
