//! A small structure-aware mutation fuzzer that runs on stable Rust.
//!
//! Each parser gets seeds (valid inputs built by the project's own encoders) and a
//! mutator; every input is derived from `(seed, index)` alone, so any input can be
//! regenerated from the numbers the report prints. The decoder runs under
//! [`std::panic::catch_unwind`]; a watchdog thread aborts the process, naming the input,
//! when one input runs for longer than the stall limit. The decoder reports how deep the
//! input got ([`Depth`]), so a run whose mutations stopped reaching the body parser fails.
//!
//! Environment: `DACOOP_FUZZ_INPUTS` (inputs per parser, default 100 000),
//! `DACOOP_FUZZ_SEED` (default 1), `DACOOP_FUZZ_STALL_S` (default 30),
//! `DACOOP_FUZZ_TRACE` (set: print every input before it runs).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The per-input random source.
pub type FuzzRng = ChaCha8Rng;

/// How far an input got.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Depth {
    /// Refused by the framing: length, size, start byte, CRC, TOML syntax.
    Framing,
    /// Past the framing, refused by the body parser or the validator.
    Body,
    /// Decoded (and, for files, validated) without error.
    Accepted,
}

/// The numbers one run produced.
#[derive(Debug)]
pub struct Report {
    pub name: &'static str,
    pub seed: u64,
    pub inputs: u64,
    pub framing: u64,
    pub body: u64,
    pub accepted: u64,
    pub crashes: Vec<Crash>,
    pub elapsed: Duration,
    /// The slowest single input and its index.
    pub slowest: (Duration, u64),
}

/// An input that made the decoder panic.
#[derive(Debug)]
pub struct Crash {
    pub index: u64,
    pub message: String,
    pub input: Vec<u8>,
}

impl Report {
    pub fn accepted_frac(&self) -> f64 {
        self.accepted as f64 / self.inputs.max(1) as f64
    }
    pub fn body_frac(&self) -> f64 {
        self.body as f64 / self.inputs.max(1) as f64
    }

    /// Fails (naming every crashing input in hex) on a crash, and when fewer than
    /// `min_body` of the inputs were refused by the body parser or fewer than
    /// `min_accepted` were accepted.
    pub fn check(&self, min_body: f64, min_accepted: f64) {
        if !self.crashes.is_empty() {
            let mut msg = format!(
                "{}: {} crash(es) (seed {}):\n",
                self.name,
                self.crashes.len(),
                self.seed
            );
            for c in &self.crashes {
                msg.push_str(&format!(
                    "  input #{}: {}\n    hex {}\n",
                    c.index,
                    c.message,
                    hex(&c.input)
                ));
            }
            panic!("{msg}");
        }
        assert!(
            self.body_frac() >= min_body,
            "{}: only {:.1} % of inputs reached the body parser and were refused there (want ≥ {:.1} %): {self:?}",
            self.name,
            100.0 * self.body_frac(),
            100.0 * min_body
        );
        assert!(
            self.accepted_frac() >= min_accepted,
            "{}: only {:.1} % of inputs were accepted (want ≥ {:.1} %): {self:?}",
            self.name,
            100.0 * self.accepted_frac(),
            100.0 * min_accepted
        );
    }
}

/// Lower-case hex of `b`.
pub fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn env_u64(name: &str, default: u64) -> u64 {
    match std::env::var(name) {
        Ok(v) => v
            .trim()
            .replace('_', "")
            .parse()
            .unwrap_or_else(|_| panic!("{name}={v}: expected a whole number")),
        Err(_) => default,
    }
}

/// Inputs per parser (`DACOOP_FUZZ_INPUTS`, default 100 000).
pub fn inputs() -> u64 {
    env_u64("DACOOP_FUZZ_INPUTS", 100_000)
}

/// The run's seed (`DACOOP_FUZZ_SEED`, default 1).
pub fn seed() -> u64 {
    env_u64("DACOOP_FUZZ_SEED", 1)
}

/// The random source of input `index` of a run with `seed`: one ChaCha stream per input.
pub fn rng_for(seed: u64, index: u64) -> FuzzRng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(index);
    r
}

/// Runs `n` inputs: `generate` builds input `i` from its own random source, `decode`
/// decodes it and says how deep it got. At most 10 crashes are collected.
pub fn run(
    name: &'static str,
    n: u64,
    seed: u64,
    mut generate: impl FnMut(&mut FuzzRng) -> Vec<u8>,
    mut decode: impl FnMut(&[u8]) -> Depth,
) -> Report {
    let stall = Duration::from_secs(env_u64("DACOOP_FUZZ_STALL_S", 30));
    // Names each input before it runs: for an input that aborts the process (an
    // allocation too large to satisfy), which no watchdog can report.
    let trace = std::env::var_os("DACOOP_FUZZ_TRACE").is_some();
    let progress = Arc::new(AtomicU64::new(0));
    let current = Arc::new(Mutex::new(Vec::new()));
    let done = Arc::new(AtomicBool::new(false));
    let watchdog = {
        let (progress, current, done) = (progress.clone(), current.clone(), done.clone());
        std::thread::spawn(move || {
            let mut last = (0, Instant::now());
            while !done.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(50));
                let p = progress.load(Ordering::Relaxed);
                if p != last.0 {
                    last = (p, Instant::now());
                } else if last.1.elapsed() > stall {
                    let input = current.lock().map(|c| hex(&c)).unwrap_or_default();
                    eprintln!(
                        "fuzz {name}: input #{p} (seed {seed}) has not finished after {stall:?}; \
                         aborting.\n  hex {input}"
                    );
                    std::process::abort();
                }
            }
        })
    };
    let start = Instant::now();
    let mut r = Report {
        name,
        seed,
        inputs: 0,
        framing: 0,
        body: 0,
        accepted: 0,
        crashes: Vec::new(),
        elapsed: Duration::ZERO,
        slowest: (Duration::ZERO, 0),
    };
    for i in 0..n {
        let mut rng = rng_for(seed, i);
        let input = generate(&mut rng);
        if let Ok(mut c) = current.lock() {
            c.clear();
            c.extend_from_slice(&input);
        }
        if trace {
            eprintln!("fuzz {name}: input #{i}: {}", hex(&input));
        }
        let t = Instant::now();
        let got = catch_unwind(AssertUnwindSafe(|| decode(&input)));
        let took = t.elapsed();
        if took > r.slowest.0 {
            r.slowest = (took, i);
        }
        r.inputs += 1;
        progress.store(i + 1, Ordering::Relaxed);
        match got {
            Ok(Depth::Framing) => r.framing += 1,
            Ok(Depth::Body) => r.body += 1,
            Ok(Depth::Accepted) => r.accepted += 1,
            Err(p) => {
                let message = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "non-string panic".into());
                if r.crashes.len() < 10 {
                    r.crashes.push(Crash {
                        index: i,
                        message,
                        input,
                    });
                }
            }
        }
    }
    r.elapsed = start.elapsed();
    done.store(true, Ordering::Relaxed);
    let _ = watchdog.join();
    eprintln!(
        "fuzz {name}: {} inputs in {:.2} s (seed {seed}): {:.1} % refused by the framing, \
         {:.1} % refused by the body parser, {:.1} % accepted; slowest input #{} took {:?}; \
         {} crash(es)",
        r.inputs,
        r.elapsed.as_secs_f64(),
        100.0 * r.framing as f64 / r.inputs.max(1) as f64,
        100.0 * r.body_frac(),
        100.0 * r.accepted_frac(),
        r.slowest.1,
        r.slowest.0,
        r.crashes.len(),
    );
    r
}

/// Byte values mutations like to write.
pub const INTERESTING_U8: [u8; 10] = [0, 1, 2, 0x7f, 0x80, 0xfe, 0xff, 0x10, 0x20, 0x40];

/// 32-bit values that make counts and lengths interesting.
pub const INTERESTING_I32: [i32; 16] = [
    0,
    1,
    2,
    -1,
    -2,
    7,
    8,
    38,
    255,
    256,
    10_000,
    10_001,
    65_535,
    65_536,
    i32::MAX,
    i32::MIN,
];

/// One generic byte-level mutation of `b` (any length; may empty it). `other` is a second
/// input to splice from.
pub fn mutate_bytes(rng: &mut FuzzRng, b: &mut Vec<u8>, other: &[u8]) {
    let len = b.len();
    match rng.random_range(0..12) {
        // Flip a bit.
        0 if len > 0 => {
            let i = rng.random_range(0..len);
            b[i] ^= 1 << rng.random_range(0..8);
        }
        // An interesting byte.
        1 if len > 0 => {
            let i = rng.random_range(0..len);
            b[i] = if rng.random_bool(0.2) {
                len as u8
            } else {
                INTERESTING_U8[rng.random_range(0..INTERESTING_U8.len())]
            };
        }
        // A random byte.
        2 if len > 0 => {
            let i = rng.random_range(0..len);
            b[i] = rng.random();
        }
        // An interesting 16- or 32-bit value, either byte order.
        3 if len >= 2 => {
            let v = INTERESTING_I32[rng.random_range(0..INTERESTING_I32.len())];
            let v = if rng.random_bool(0.2) { len as i32 } else { v };
            let le = rng.random_bool(0.5);
            let bytes: Vec<u8> = match (len >= 4 && rng.random_bool(0.6), le) {
                (true, true) => v.to_le_bytes().to_vec(),
                (true, false) => v.to_be_bytes().to_vec(),
                (false, true) => (v as i16).to_le_bytes().to_vec(),
                (false, false) => (v as i16).to_be_bytes().to_vec(),
            };
            let i = rng.random_range(0..=len - bytes.len());
            b[i..i + bytes.len()].copy_from_slice(&bytes);
        }
        // Insert a run of random bytes or of one repeated byte.
        4 => {
            let at = rng.random_range(0..=len);
            let n = rng.random_range(1..=16);
            let run: Vec<u8> = if rng.random_bool(0.5) {
                (0..n).map(|_| rng.random()).collect()
            } else {
                vec![rng.random(); n]
            };
            b.splice(at..at, run);
        }
        // Delete a run.
        5 if len > 0 => {
            let at = rng.random_range(0..len);
            let n = rng.random_range(1..=(len - at).min(16));
            b.drain(at..at + n);
        }
        // Duplicate a run in place.
        6 if len > 0 => {
            let at = rng.random_range(0..len);
            let n = rng.random_range(1..=(len - at).min(32));
            let run = b[at..at + n].to_vec();
            let to = rng.random_range(0..=len);
            b.splice(to..to, run);
        }
        // Splice: our head, the other's tail.
        7 if !other.is_empty() => {
            let cut = rng.random_range(0..=len);
            let from = rng.random_range(0..other.len());
            b.truncate(cut);
            b.extend_from_slice(&other[from..]);
        }
        // Truncate.
        8 if len > 0 => {
            let cut = rng.random_range(0..len);
            b.truncate(cut);
        }
        // Extend with random bytes or zeros.
        9 => {
            let n = rng.random_range(1..=64);
            if rng.random_bool(0.5) {
                b.extend((0..n).map(|_| rng.random::<u8>()));
            } else {
                b.resize(len + n, 0);
            }
        }
        // Overwrite a run with random bytes.
        10 if len > 0 => {
            let at = rng.random_range(0..len);
            let n = rng.random_range(1..=(len - at).min(8));
            for x in &mut b[at..at + n] {
                *x = rng.random();
            }
        }
        // Swap two bytes.
        _ if len >= 2 => {
            let (i, j) = (rng.random_range(0..len), rng.random_range(0..len));
            b.swap(i, j);
        }
        _ => b.push(rng.random()),
    }
}

/// 1 to `max` stacked byte-level mutations.
pub fn mutate_bytes_n(rng: &mut FuzzRng, b: &mut Vec<u8>, other: &[u8], max: usize) {
    for _ in 0..rng.random_range(1..=max) {
        mutate_bytes(rng, b, other);
    }
}

/// Writes an interesting i32 (or, half the time, a small random count) at a random
/// offset, little- or big-endian: how counts and length fields get large or negative
/// while the framing around them stays valid.
pub fn set_count(rng: &mut FuzzRng, b: &mut [u8], little_endian: bool) {
    if b.len() < 4 {
        return;
    }
    let v = if rng.random_bool(0.5) {
        rng.random_range(0..6)
    } else {
        INTERESTING_I32[rng.random_range(0..INTERESTING_I32.len())]
    };
    let bytes = if little_endian {
        v.to_le_bytes()
    } else {
        v.to_be_bytes()
    };
    let i = rng.random_range(0..=b.len() - 4);
    b[i..i + 4].copy_from_slice(&bytes);
}

/// Picks one element.
pub fn pick<'a, T>(rng: &mut FuzzRng, v: &'a [T]) -> &'a T {
    &v[rng.random_range(0..v.len())]
}
