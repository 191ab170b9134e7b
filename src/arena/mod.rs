//! Arena geometry: the boundary, the obstacles, and the surface sample points that every
//! "distance to the nearest obstacle" in the pursuit model is measured against.
//!
//! Owns: shapes and their sampling (exactly as `REFERENCE.md` states), the spatial index
//! over the samples, spawn regions, and arena files (`configs/arenas/*.toml`, in metres).
//! Must not touch: robots, policies, I/O other than reading an arena file.
//!
//! Everything inside this module is in millimetres, like the reference environment; arena
//! files are in metres and are converted once, when they are read.

mod file;
mod grid;
mod shape;

pub use file::{ArenaError, ArenaFile};
pub use grid::SampleGrid;
pub use shape::{Circle, Rect, Shape};

use crate::geom::Vec2;

/// Default spacing of boundary samples (mm), as in the reference.
pub const BOUNDARY_SPACING_MM: f64 = 51.0;
/// Default spacing of obstacle samples (mm), as in the reference.
pub const OBSTACLE_SPACING_MM: f64 = 11.0;

/// An axis-aligned region robots are placed in at reset.
#[derive(Debug, Clone, PartialEq)]
pub struct Region {
    pub min: Vec2,
    pub max: Vec2,
}

/// Where robots start an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Spawn {
    /// The region the whole pursuer formation must lie in.
    pub pursuers: Region,
    /// Distance between neighbouring pursuers in the start formation (mm).
    pub pursuer_spacing: f64,
    /// The region the evader starts in.
    pub evader: Region,
}

impl Default for Spawn {
    /// The training arena's reset rule: base x in [200, 2600] for three pursuers 400 apart,
    /// i.e. a formation inside x in [200, 3400], y in [200, 800]; evader in
    /// [200, 3400] x [4200, 4800].
    fn default() -> Self {
        Spawn {
            pursuers: Region {
                min: Vec2::new(200.0, 200.0),
                max: Vec2::new(3400.0, 800.0),
            },
            pursuer_spacing: 400.0,
            evader: Region {
                min: Vec2::new(200.0, 4200.0),
                max: Vec2::new(3400.0, 4800.0),
            },
        }
    }
}

/// How close to a wall or an obstacle any start position may be (mm): outside the
/// reference's 150 mm proximity band, where a pursuer is already penalised.
pub const START_CLEARANCE_MM: f64 = 150.0;

/// The start formation of a team: rows of up to `per_row` pursuers `spacing` apart, rows
/// `row_pitch` apart, the whole grid inside the pursuer region wherever its base point
/// falls. Pursuer `i` sits in row `i / per_row`, column `i % per_row`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Formation {
    pub per_row: usize,
    pub rows: usize,
    /// Distance between neighbours in a row (mm): the spawn's `pursuer_spacing`.
    pub spacing: f64,
    /// Distance between rows (mm): the spacing, or less when that many rows at the spacing
    /// would not fit the region's height (then the rows share the height evenly).
    pub row_pitch: f64,
    /// The range the base point (pursuer 0) is drawn from, per axis.
    pub base_x: (f64, f64),
    pub base_y: (f64, f64),
}

impl Formation {
    /// Pursuer `i`'s offset from the base point.
    pub fn offset(&self, i: usize) -> Vec2 {
        Vec2::new(
            self.spacing * (i % self.per_row) as f64,
            self.row_pitch * (i / self.per_row) as f64,
        )
    }
}

impl Spawn {
    /// The formation of `n` pursuers. As wide a row as the region allows; rows that would
    /// overflow the region's height are brought closer together instead (the reference
    /// never wraps: three pursuers are one row).
    pub fn formation(&self, n: usize) -> Formation {
        let reg = &self.pursuers;
        let s = self.pursuer_spacing;
        let (width, height) = (reg.max.x - reg.min.x, reg.max.y - reg.min.y);
        let per_row = (((width / s).floor() as usize) + 1).max(1).min(n.max(1));
        let rows = n.div_ceil(per_row).max(1);
        let row_pitch = if rows > 1 && s * (rows - 1) as f64 > height {
            height / (rows - 1) as f64
        } else {
            s
        };
        Formation {
            per_row,
            rows,
            spacing: s,
            row_pitch,
            base_x: (
                reg.min.x,
                (reg.max.x - s * (per_row - 1) as f64).max(reg.min.x),
            ),
            base_y: (
                reg.min.y,
                (reg.max.y - row_pitch * (rows - 1) as f64).max(reg.min.y),
            ),
        }
    }
}

/// A pursuit arena, ready for queries.
#[derive(Debug, Clone)]
pub struct Arena {
    /// Short name (the file stem for arena files).
    pub name: String,
    /// The outer wall.
    pub boundary: Rect,
    /// Obstacles inside the boundary.
    pub obstacles: Vec<Shape>,
    /// Start regions.
    pub spawn: Spawn,
    /// Boundary then obstacle samples, in the reference's order.
    samples: Vec<Vec2>,
    /// How many of `samples` are the boundary's.
    boundary_samples: usize,
    /// Where each obstacle's samples start in `samples`.
    obstacle_starts: Vec<usize>,
    grid: SampleGrid,
}

impl Arena {
    /// Builds an arena and its sample index from shapes given in millimetres.
    pub fn new(
        name: impl Into<String>,
        boundary: Rect,
        boundary_spacing: f64,
        obstacles: Vec<Shape>,
        obstacle_spacing: f64,
        spawn: Spawn,
    ) -> Arena {
        let mut samples = boundary.samples(boundary_spacing);
        let boundary_samples = samples.len();
        let mut obstacle_starts = Vec::with_capacity(obstacles.len());
        for o in &obstacles {
            obstacle_starts.push(samples.len());
            samples.extend(o.samples(obstacle_spacing));
        }
        let grid = SampleGrid::new(&samples, 50.0);
        Arena {
            name: name.into(),
            boundary,
            obstacles,
            spawn,
            samples,
            boundary_samples,
            obstacle_starts,
            grid,
        }
    }

    /// The paper's training arena (REFERENCE.md, "Arena").
    pub fn training() -> Arena {
        let r = |x1: f64, y1: f64, x2: f64, y2: f64| {
            Shape::Rect(Rect {
                min: Vec2::new(x1, y1),
                max: Vec2::new(x2, y2),
            })
        };
        Arena::new(
            "training",
            Rect {
                min: Vec2::new(0.0, 0.0),
                max: Vec2::new(3600.0, 5000.0),
            },
            BOUNDARY_SPACING_MM,
            vec![
                r(900.0, 1000.0, 1550.0, 1100.0),
                r(2050.0, 1000.0, 2700.0, 1100.0),
                r(1400.0, 2450.0, 2200.0, 2550.0),
                r(900.0, 3900.0, 1550.0, 4000.0),
                r(2050.0, 3900.0, 2700.0, 4000.0),
            ],
            OBSTACLE_SPACING_MM,
            Spawn::default(),
        )
    }

    /// Every surface sample point, boundary first.
    pub fn samples(&self) -> &[Vec2] {
        &self.samples
    }

    /// Whether sample `index` lies on the outer wall (else on an obstacle).
    pub fn is_wall_sample(&self, index: usize) -> bool {
        index < self.boundary_samples
    }

    /// The nearest sample to `p`: its index and distance. Ties go to the lower index, as
    /// `numpy.argmin` does.
    pub fn nearest_sample(&self, p: Vec2) -> (usize, f64) {
        self.grid.nearest(&self.samples, p)
    }

    /// The `K` nearest samples to `p`, nearest first (ties by lower index).
    pub fn k_nearest<const K: usize>(&self, p: Vec2) -> [(usize, f64); K] {
        self.grid.k_nearest::<K>(&self.samples, p)
    }

    /// The nearest wall or obstacle sample to any point of `rect` (or to a region wholly
    /// inside an obstacle, distance 0): its index and distance.
    pub fn clearance(&self, rect: &Region) -> (usize, f64) {
        let centre = (rect.min + rect.max) / 2.0;
        let (best, d) = self
            .samples
            .iter()
            .enumerate()
            .map(|(i, q)| {
                let c = Vec2::new(
                    q.x.clamp(rect.min.x, rect.max.x),
                    q.y.clamp(rect.min.y, rect.max.y),
                );
                (i, crate::geom::dist(c, *q))
            })
            .fold(
                (usize::MAX, f64::INFINITY),
                |b, c| if c.1 < b.1 { c } else { b },
            );
        if self.obstacles.iter().any(|o| o.contains(centre)) {
            return (best, 0.0);
        }
        (best, d)
    }

    /// What sample `index` belongs to, for messages: `the wall` or `obstacle 3`.
    pub fn sample_owner(&self, index: usize) -> String {
        if self.is_wall_sample(index) {
            return "the wall".into();
        }
        let k = self
            .obstacle_starts
            .partition_point(|&start| start <= index);
        format!("obstacles[{}]", k.saturating_sub(1))
    }

    /// Whether a team of `n` pursuers starts safely here wherever the draws put it:
    /// neighbours farther apart than `teammate_collision` (mm), every pursuer at least
    /// [`START_CLEARANCE_MM`] from walls and obstacles. The error names the pursuers and
    /// the distance.
    pub fn check_team(&self, n: usize, teammate_collision: f64) -> Result<(), String> {
        let f = self.spawn.formation(n);
        let m = |mm: f64| mm / 1000.0;
        let what = format!("arena '{}', {n} pursuers", self.name);
        if f.per_row > 1 && f.spacing <= teammate_collision {
            return Err(format!(
                "{what}: pursuers 0 and 1 start {:.3} m apart, within the teammate-collision \
                 distance {:.3} m: use a larger spawn.pursuer_spacing",
                m(f.spacing),
                m(teammate_collision)
            ));
        }
        if f.rows > 1 && f.row_pitch <= teammate_collision {
            return Err(format!(
                "{what}: {} rows of {} do not fit the {:.3} m tall pursuer region: pursuers 0 \
                 and {} start {:.3} m apart, within the teammate-collision distance {:.3} m: \
                 use a wider or taller spawn.pursuers region, or fewer pursuers",
                f.rows,
                f.per_row,
                m(self.spawn.pursuers.max.y - self.spawn.pursuers.min.y),
                f.per_row,
                m(f.row_pitch),
                m(teammate_collision)
            ));
        }
        for i in 0..n {
            let o = f.offset(i);
            let reach = Region {
                min: Vec2::new(f.base_x.0, f.base_y.0) + o,
                max: Vec2::new(f.base_x.1, f.base_y.1) + o,
            };
            let (sample, d) = self.clearance(&reach);
            if d < START_CLEARANCE_MM {
                return Err(format!(
                    "{what}: pursuer {i} can start {:.3} m from {}; a start must be at least \
                     {:.3} m from walls and obstacles",
                    m(d),
                    self.sample_owner(sample),
                    m(START_CLEARANCE_MM)
                ));
            }
        }
        Ok(())
    }

    /// Whether `p` is inside the boundary and outside every obstacle.
    pub fn is_free(&self, p: Vec2) -> bool {
        self.boundary.contains(p) && !self.obstacles.iter().any(|o| o.contains(p))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn training_boundary_has_340_samples_as_the_reference_says() {
        let b = Rect {
            min: Vec2::new(0.0, 0.0),
            max: Vec2::new(3600.0, 5000.0),
        };
        let s = b.samples(BOUNDARY_SPACING_MM);
        assert_eq!(s.len(), 340);
        // 3600 and 5000 are not multiples of 51: the corner (3600, 5000) is never sampled.
        assert!(!s.iter().any(|p| p.x == 3600.0 && p.y == 5000.0));
        assert_eq!(s[0], Vec2::new(0.0, 0.0));
        assert_eq!(s[70], Vec2::new(3570.0, 0.0));
        // The second edge runs up x = x2 from y1; the third comes back along y = y2.
        assert_eq!(s[71], Vec2::new(3600.0, 0.0));
        assert_eq!(s[169], Vec2::new(3600.0, 4998.0));
        assert_eq!(s[170], Vec2::new(3570.0, 5000.0));
    }

    #[test]
    fn nearest_matches_a_full_scan() {
        // Random points in and around every built-in arena, and points on cell edges and
        // corners of the 100 mm grid (where a point's cell is decided by rounding).
        let mut arenas = vec![Arena::training()];
        arenas.extend(Arena::builtin_names().map(|n| Arena::load(n).expect("built-in arena")));
        for arena in &arenas {
            let mut state = 12345u64;
            let mut next = |span: f64| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (state >> 33) as f64 / (1u64 << 31) as f64 * span
            };
            let (lo, hi) = (arena.boundary.min, arena.boundary.max);
            let (w, h) = (hi.x - lo.x, hi.y - lo.y);
            let mut points: Vec<Vec2> = (0..2000)
                .map(|_| {
                    Vec2::new(
                        lo.x - 200.0 + next(w + 400.0),
                        lo.y - 200.0 + next(h + 400.0),
                    )
                })
                .collect();
            for k in 0..400 {
                let (gx, gy) = ((next(w / 100.0)).floor(), (next(h / 100.0)).floor());
                let at = Vec2::new(lo.x + gx * 100.0, lo.y + gy * 100.0);
                points.push(if k % 2 == 0 {
                    at
                } else {
                    Vec2::new(at.x, lo.y + next(h))
                });
            }
            points.extend([lo, hi, Vec2::new(lo.x, hi.y), Vec2::new(hi.x, lo.y)]);
            for p in points {
                let mut all: Vec<(usize, f64)> = arena
                    .samples()
                    .iter()
                    .enumerate()
                    .map(|(i, s)| (i, crate::geom::dist(*s, p)))
                    .collect();
                let scan = all
                    .iter()
                    .copied()
                    .fold(
                        (usize::MAX, f64::INFINITY),
                        |b, c| {
                            if c.1 < b.1 {
                                c
                            } else {
                                b
                            }
                        },
                    );
                assert_eq!(arena.nearest_sample(p), scan, "{} at {p:?}", arena.name);
                all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
                assert_eq!(
                    arena.k_nearest::<10>(p).to_vec(),
                    all[..10].to_vec(),
                    "{} at {p:?}",
                    arena.name
                );
                assert_eq!(arena.k_nearest::<3>(p).to_vec(), all[..3].to_vec());
                assert_eq!(arena.k_nearest::<12>(p).to_vec(), all[..12].to_vec());
            }
        }
    }
}
