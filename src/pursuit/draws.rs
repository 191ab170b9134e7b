//! The random numbers of an episode (REFERENCE.md, "Random draws"): where the pursuit core
//! gets them, and a tape that plays back the numbers a reference episode drew.
//!
//! Only two things draw: the reset (four uniform draws) and the evader's zigzag (an integer
//! draw each zigzag step, then uniform draws for the angle when a new leg starts). The
//! core asks [`Draws`] for exactly those, in the reference's order, so a [`Tape`] of the
//! reference's numbers replays its episode draw for draw, and any seeded generator runs
//! the same code with fresh numbers.

/// Where the pursuit core takes its random numbers.
pub trait Draws {
    /// A uniform draw in [0, 1).
    fn uniform(&mut self) -> f64;
    /// A uniform integer in `lo..=hi`.
    fn integer(&mut self, lo: u32, hi: u32) -> u32;
}

/// Every seeded generator (validation's per-episode ChaCha streams, the simulator's, the
/// trainer's) draws through `rand`: 53-bit uniform floats and unbiased integer ranges.
impl<R: rand::RngCore + ?Sized> Draws for R {
    fn uniform(&mut self) -> f64 {
        rand::Rng::random::<f64>(self)
    }

    fn integer(&mut self, lo: u32, hi: u32) -> u32 {
        rand::Rng::random_range(self, lo..=hi)
    }
}

/// The random stream of episode `index` under `seed`: every simulated episode's draws
/// (validation, training, the gateway's starts and the simulated evader) come from it, so
/// that one seed and index are one episode wherever it is played.
pub fn episode_rng(seed: u64, index: usize) -> rand_chacha::ChaCha8Rng {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index as u64);
    rng
}

/// Which of the two kinds of draw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DrawKind {
    Uniform,
    Integer,
}

impl std::fmt::Display for DrawKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            DrawKind::Uniform => "uniform",
            DrawKind::Integer => "randint",
        })
    }
}

/// What went wrong with a tape: the core asked for more numbers than it holds, or an
/// integer on it lies outside the range asked for.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TapeFault {
    #[error("the {kind} tape ran out: it holds {index} draws and one more was asked for")]
    RanOut { kind: DrawKind, index: usize },
    #[error("randint draw {index} is {value}, outside {lo}..={hi}")]
    OutOfRange {
        index: usize,
        value: i64,
        lo: u32,
        hi: u32,
    },
    #[error("uniform draw {index} is {value}, outside [0, 1)")]
    NotUnit { index: usize, value: f64 },
}

/// Recorded draws played back in order. A tape never panics: past its end (or on a value
/// that cannot be what was asked for) it hands out a harmless number and remembers the
/// first [`TapeFault`], which the replay reports at the step it happened.
#[derive(Debug, Clone)]
pub struct Tape {
    uniform: Vec<f64>,
    integers: Vec<i64>,
    next_uniform: usize,
    next_integer: usize,
    fault: Option<TapeFault>,
}

impl Tape {
    pub fn new(uniform: Vec<f64>, integers: Vec<i64>) -> Tape {
        Tape {
            uniform,
            integers,
            next_uniform: 0,
            next_integer: 0,
            fault: None,
        }
    }

    /// The first fault, if any.
    pub fn fault(&self) -> Option<&TapeFault> {
        self.fault.as_ref()
    }

    /// Draws taken so far: (uniform, integer).
    pub fn used(&self) -> (usize, usize) {
        (self.next_uniform, self.next_integer)
    }

    /// Draws recorded but not taken: (uniform, integer).
    pub fn left_over(&self) -> (usize, usize) {
        (
            self.uniform.len().saturating_sub(self.next_uniform),
            self.integers.len().saturating_sub(self.next_integer),
        )
    }

    fn note(&mut self, fault: TapeFault) {
        self.fault.get_or_insert(fault);
    }
}

impl Draws for Tape {
    fn uniform(&mut self) -> f64 {
        let index = self.next_uniform;
        self.next_uniform += 1;
        match self.uniform.get(index) {
            Some(&u) if (0.0..1.0).contains(&u) => u,
            Some(&value) => {
                self.note(TapeFault::NotUnit { index, value });
                0.5
            }
            None => {
                self.note(TapeFault::RanOut {
                    kind: DrawKind::Uniform,
                    index,
                });
                0.5
            }
        }
    }

    fn integer(&mut self, lo: u32, hi: u32) -> u32 {
        let index = self.next_integer;
        self.next_integer += 1;
        match self.integers.get(index) {
            Some(&v) if (lo as i64..=hi as i64).contains(&v) => v as u32,
            Some(&value) => {
                self.note(TapeFault::OutOfRange {
                    index,
                    value,
                    lo,
                    hi,
                });
                lo
            }
            None => {
                self.note(TapeFault::RanOut {
                    kind: DrawKind::Integer,
                    index,
                });
                lo
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tape_plays_back_in_order_and_notes_the_first_fault() {
        let mut t = Tape::new(vec![0.25, 0.75], vec![12]);
        assert_eq!(t.uniform(), 0.25);
        assert_eq!(t.integer(10, 14), 12);
        assert_eq!(t.left_over(), (1, 0));
        assert_eq!(t.uniform(), 0.75);
        assert!(t.fault().is_none());
        t.integer(10, 14);
        t.uniform();
        assert_eq!(
            t.fault(),
            Some(&TapeFault::RanOut {
                kind: DrawKind::Integer,
                index: 1
            })
        );
        assert_eq!(t.used(), (3, 2));
    }

    #[test]
    fn a_recorded_integer_outside_the_range_is_a_fault() {
        let mut t = Tape::new(vec![], vec![15]);
        assert_eq!(t.integer(10, 14), 10);
        assert!(matches!(
            t.fault(),
            Some(TapeFault::OutOfRange { value: 15, .. })
        ));
    }

    #[test]
    fn seeded_generators_draw_through_the_same_trait() {
        use rand::SeedableRng;
        let mut a = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut b = a.clone();
        let u = Draws::uniform(&mut a);
        assert!((0.0..1.0).contains(&u));
        assert_eq!(u, rand::Rng::random::<f64>(&mut b));
        for _ in 0..200 {
            assert!((10..=14).contains(&Draws::integer(&mut a, 10, 14)));
        }
    }
}
