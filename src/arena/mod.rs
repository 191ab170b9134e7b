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
        for o in &obstacles {
            samples.extend(o.samples(obstacle_spacing));
        }
        let grid = SampleGrid::new(&samples, 100.0);
        Arena {
            name: name.into(),
            boundary,
            obstacles,
            spawn,
            samples,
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

    /// The nearest sample to `p`: its index and distance. Ties go to the lower index, as
    /// `numpy.argmin` does.
    pub fn nearest_sample(&self, p: Vec2) -> (usize, f64) {
        self.grid.nearest(&self.samples, p)
    }

    /// The `K` nearest samples to `p`, nearest first (ties by lower index).
    pub fn k_nearest<const K: usize>(&self, p: Vec2) -> [(usize, f64); K] {
        self.grid.k_nearest::<K>(&self.samples, p)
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
        let arena = Arena::training();
        let mut state = 12345u64;
        for _ in 0..2000 {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let x = (state >> 33) as f64 / (1u64 << 31) as f64 * 4000.0 - 200.0;
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let y = (state >> 33) as f64 / (1u64 << 31) as f64 * 5400.0 - 200.0;
            let p = Vec2::new(x, y);
            let scan = arena
                .samples()
                .iter()
                .enumerate()
                .map(|(i, s)| (i, crate::geom::dist(*s, p)))
                .fold(
                    (usize::MAX, f64::INFINITY),
                    |b, c| if c.1 < b.1 { c } else { b },
                );
            assert_eq!(arena.nearest_sample(p), scan, "at {p:?}");
            let mut all: Vec<(usize, f64)> = arena
                .samples()
                .iter()
                .enumerate()
                .map(|(i, s)| (i, crate::geom::dist(*s, p)))
                .collect();
            all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
            assert_eq!(
                arena.k_nearest::<10>(p).to_vec(),
                all[..10].to_vec(),
                "at {p:?}"
            );
        }
    }
}
