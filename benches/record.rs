//! Criterion benches of a mission's recording, per control tick: the JSON lines alone,
//! and with the MCAP copy (the Foxglove channels, chunks compressed with zstd, lz4 or
//! not at all).
//!
//! - `record/tick_<N>/jsonl`, `record/tick_<N>/mcap_<compression>`: one tick line of N
//!   drones (N − 1 pursuers with their attention on every teammate, and an evader), as
//!   the gateway writes it at 10 Hz. A tick's cost in µs, divided by 1000, is the share
//!   of a core it takes at 10 Hz, in percent.

use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use dacoop::arena::Arena;
use dacoop::control::Role;
use dacoop::record::{Compression, Recorder};
use serde_json::{json, Value};

/// A tick line of `n` drones at step `step`, shaped as the gateway's (positions in m).
fn tick_line(n: usize, step: u64) -> Value {
    let mut x = step.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64
    };
    let k = n - 2;
    let drones: Vec<Value> = (0..n)
        .map(|i| {
            let name = if i + 1 == n {
                "evader".to_string()
            } else {
                format!("p{i}")
            };
            json!({"name": name, "command": "velocity", "pose_age_ms": 2.0 * next(),
                   "position": [14.0 * next(), 14.0 * next(), 0.5],
                   "setpoint": [next() - 0.5, next() - 0.5]})
        })
        .collect();
    let pursuers: Vec<Value> = (0..n - 1)
        .map(|_| {
            let raw: Vec<f64> = (0..k).map(|_| next()).collect();
            let sum: f64 = raw.iter().sum();
            let attention: Vec<f64> = raw.iter().map(|v| v / sum).collect();
            let observation: Vec<f64> = (0..5 + 2 * k).map(|_| next()).collect();
            json!({"action": 9, "attention": attention, "eta": 1e7, "lambda": 4000.0 / 7.0,
                   "f_attract": [next(), next()], "f_inter": [next(), next()],
                   "f_inter_plain": [next(), next()], "f_repulse": [next(), next()],
                   "heading": [next(), next()], "observation": observation,
                   "status": "active", "wall_following": false})
        })
        .collect();
    json!({"kind": "tick", "t_s": step as f64 * 0.1, "step": step, "drones": drones,
           "pursuers": pursuers})
}

/// Lines written to one file before the bench starts another, so that the files stay
/// small (opening one is not timed; finishing one, its last chunk, is).
const LINES_PER_FILE: u64 = 200;

fn bench_ticks(c: &mut Criterion, n: usize) {
    let arena = Arena::training();
    let roles: Vec<(String, Role)> = (0..n)
        .map(|i| {
            if i + 1 == n {
                ("evader".to_string(), Role::Evader)
            } else {
                (format!("p{i}"), Role::Pursuer)
            }
        })
        .collect();
    let lines: Vec<Value> = (1..=LINES_PER_FILE).map(|s| tick_line(n, s)).collect();
    let dir = tempfile::tempdir().expect("temp dir");
    let mut group = c.benchmark_group(format!("record/tick_{n}"));
    group.measurement_time(Duration::from_secs(4));
    for mode in ["jsonl", "mcap_zstd", "mcap_lz4", "mcap_none"] {
        let open = |id: u64| {
            let rec = Recorder::create(dir.path(), &format!("{mode}-{id}")).expect("recorder");
            match mode.strip_prefix("mcap_") {
                None => rec,
                Some(c) => rec
                    .with_mcap(&arena, &roles, 0, c.parse::<Compression>().expect("mode"))
                    .expect("mcap"),
            }
        };
        group.bench_function(BenchmarkId::from_parameter(mode), |b| {
            b.iter_custom(|iters| {
                let mut spent = Duration::ZERO;
                let mut file = 0;
                let mut rec = open(file);
                for i in 0..iters {
                    if i > 0 && i % LINES_PER_FILE == 0 {
                        let start = Instant::now();
                        rec.close().expect("close");
                        spent += start.elapsed();
                        file += 1;
                        rec = open(file);
                    }
                    let line = &lines[(i % LINES_PER_FILE) as usize];
                    let start = Instant::now();
                    rec.write(line).expect("write");
                    spent += start.elapsed();
                }
                let start = Instant::now();
                rec.close().expect("close");
                spent + start.elapsed()
            })
        });
    }
    group.finish();
}

fn record(c: &mut Criterion) {
    bench_ticks(c, 4);
    bench_ticks(c, 50);
}

criterion_group!(benches, record);
criterion_main!(benches);
