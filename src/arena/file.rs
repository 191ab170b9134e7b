//! Arena files: TOML in metres, validated, converted to the millimetre [`Arena`].

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;

use super::{Arena, Circle, Rect, Region, Shape, Spawn, START_CLEARANCE_MM};
use crate::geom::{dist, Vec2};

/// Built-in arenas, by name (the files in `configs/arenas/`, compiled in so names work from
/// any directory).
const BUILTIN: &[(&str, &str)] = &[
    (
        "training",
        include_str!("../../configs/arenas/training.toml"),
    ),
    (
        "boundary-only",
        include_str!("../../configs/arenas/boundary-only.toml"),
    ),
    ("circle", include_str!("../../configs/arenas/circle.toml")),
];

/// Largest side of an arena's boundary (m). A large motion-capture hall is 50 m across;
/// beyond this the sample index (0.1 m cells) would take more memory than a gateway should.
pub const MAX_SIDE_M: f64 = 100.0;
/// Largest coordinate, radius or clearance magnitude anywhere in an arena file (m), so that
/// every value stays finite once converted to millimetres.
pub const MAX_COORD_M: f64 = 1000.0;
/// Most surface samples (boundary and obstacles together) an arena may have: 32 MB.
pub const MAX_SAMPLES: usize = 2_000_000;
/// Most circles `random_circles` may place.
pub const MAX_RANDOM_CIRCLES: usize = 1000;

/// Why an arena could not be loaded. Every variant names the file it came from.
#[derive(Debug, thiserror::Error)]
pub enum ArenaError {
    #[error("cannot read arena file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("arena file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("arena file {path}: {key}: {message}")]
    Invalid {
        path: PathBuf,
        key: String,
        message: String,
    },
    #[error("unknown arena '{name}': not a file, and not one of the built-in arenas ({known})")]
    Unknown { name: String, known: String },
}

/// The file format. All lengths in metres.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArenaFile {
    /// A short name; defaults to the file stem.
    pub name: Option<String>,
    /// Spacing of the boundary samples (m); the reference uses 0.051.
    #[serde(default = "default_boundary_spacing")]
    pub boundary_spacing: f64,
    /// Spacing of obstacle samples (m); the reference uses 0.011.
    #[serde(default = "default_obstacle_spacing")]
    pub obstacle_spacing: f64,
    pub boundary: RectSpec,
    #[serde(default)]
    pub obstacles: Vec<ObstacleSpec>,
    /// Circles placed pseudo-randomly from a seed (the paper's "circle" arena).
    pub random_circles: Option<RandomCircles>,
    #[serde(default)]
    pub spawn: SpawnSpec,
}

fn default_boundary_spacing() -> f64 {
    0.051
}
fn default_obstacle_spacing() -> f64 {
    0.011
}

#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RectSpec {
    pub min: [f64; 2],
    pub max: [f64; 2],
}

#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum ObstacleSpec {
    Rect { min: [f64; 2], max: [f64; 2] },
    Circle { center: [f64; 2], radius: f64 },
}

/// `count` circles of `radius`, centres drawn uniformly in `[region_min, region_max]` from
/// `seed`, each kept only if its surface is at least `clearance` from every other circle.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomCircles {
    pub count: usize,
    pub radius: f64,
    pub seed: u64,
    pub clearance: f64,
    pub region_min: [f64; 2],
    pub region_max: [f64; 2],
}

#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpawnSpec {
    #[serde(default = "default_pursuer_region")]
    pub pursuers: RegionSpec,
    #[serde(default = "default_spacing")]
    pub pursuer_spacing: f64,
    #[serde(default = "default_evader_region")]
    pub evader: RegionSpec,
}

impl Default for SpawnSpec {
    fn default() -> Self {
        SpawnSpec {
            pursuers: default_pursuer_region(),
            pursuer_spacing: default_spacing(),
            evader: default_evader_region(),
        }
    }
}

#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegionSpec {
    pub min: [f64; 2],
    pub max: [f64; 2],
}

fn default_pursuer_region() -> RegionSpec {
    RegionSpec {
        min: [0.2, 0.2],
        max: [3.4, 0.8],
    }
}
fn default_evader_region() -> RegionSpec {
    RegionSpec {
        min: [0.2, 4.2],
        max: [3.4, 4.8],
    }
}
fn default_spacing() -> f64 {
    0.4
}

/// Metres to millimetres, rounded to the micrometre so that 3.6 m is exactly 3600 mm.
fn mm(m: f64) -> f64 {
    (m * 1e6).round() / 1e3
}
fn mm2(v: [f64; 2]) -> Vec2 {
    Vec2::new(mm(v[0]), mm(v[1]))
}

impl Arena {
    /// Loads a built-in arena by name, or an arena file by path.
    pub fn load(name_or_path: &str) -> Result<Arena, ArenaError> {
        let path = Path::new(name_or_path);
        if path.exists() || name_or_path.ends_with(".toml") || name_or_path.contains('/') {
            let text = std::fs::read_to_string(path).map_err(|source| ArenaError::Read {
                path: path.to_path_buf(),
                source,
            })?;
            let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned());
            return Arena::from_toml(&text, path, stem.as_deref().unwrap_or("arena"));
        }
        match BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            Some((n, text)) => Arena::from_toml(text, Path::new(&format!("<built-in {n}>")), n),
            None => Err(ArenaError::Unknown {
                name: name_or_path.to_string(),
                known: BUILTIN
                    .iter()
                    .map(|(n, _)| *n)
                    .collect::<Vec<_>>()
                    .join(", "),
            }),
        }
    }

    /// Names of the built-in arenas.
    pub fn builtin_names() -> impl Iterator<Item = &'static str> {
        BUILTIN.iter().map(|(n, _)| *n)
    }

    /// Parses and validates arena TOML; `path` is used in error messages only.
    pub fn from_toml(text: &str, path: &Path, default_name: &str) -> Result<Arena, ArenaError> {
        let spec: ArenaFile = toml::from_str(text).map_err(|e| ArenaError::Parse {
            path: path.to_path_buf(),
            message: e.to_string().trim_end().replace('\n', " "),
        })?;
        spec.build(path, default_name)
    }
}

impl ArenaFile {
    fn build(&self, path: &Path, default_name: &str) -> Result<Arena, ArenaError> {
        let bad = |key: &str, message: String| ArenaError::Invalid {
            path: path.to_path_buf(),
            key: key.to_string(),
            message,
        };
        let finite = |key: &str, vals: &[f64]| {
            if vals.iter().all(|v| v.is_finite() && v.abs() <= MAX_COORD_M) {
                Ok(())
            } else {
                Err(bad(
                    key,
                    format!("must be a finite number within ±{MAX_COORD_M} m"),
                ))
            }
        };
        let rect = |key: &str, min: [f64; 2], max: [f64; 2]| -> Result<Rect, ArenaError> {
            finite(key, &[min[0], min[1], max[0], max[1]])?;
            if !(min[0] < max[0] && min[1] < max[1]) {
                return Err(bad(
                    key,
                    format!("min {min:?} must be below and left of max {max:?}"),
                ));
            }
            Ok(Rect {
                min: mm2(min),
                max: mm2(max),
            })
        };
        for (key, s) in [
            ("boundary_spacing", self.boundary_spacing),
            ("obstacle_spacing", self.obstacle_spacing),
        ] {
            if !(s.is_finite() && (0.001..=MAX_SIDE_M).contains(&s)) {
                return Err(bad(
                    key,
                    format!("{s} m: a sample spacing must be between 0.001 m and {MAX_SIDE_M} m"),
                ));
            }
        }
        let boundary = rect("boundary", self.boundary.min, self.boundary.max)?;
        let (w, h) = (
            self.boundary.max[0] - self.boundary.min[0],
            self.boundary.max[1] - self.boundary.min[1],
        );
        if w > MAX_SIDE_M || h > MAX_SIDE_M {
            return Err(bad(
                "boundary",
                format!("{w} m × {h} m: an arena's sides are at most {MAX_SIDE_M} m"),
            ));
        }
        let mut obstacles = Vec::new();
        for (i, o) in self.obstacles.iter().enumerate() {
            let key = format!("obstacles[{i}]");
            let shape = match *o {
                ObstacleSpec::Rect { min, max } => Shape::Rect(rect(&key, min, max)?),
                ObstacleSpec::Circle { center, radius } => {
                    finite(&key, &[center[0], center[1], radius])?;
                    if radius <= 0.0 {
                        return Err(bad(&key, format!("radius {radius} m must be positive")));
                    }
                    Shape::Circle(Circle {
                        center: mm2(center),
                        radius: mm(radius),
                    })
                }
            };
            if !shape_inside(&shape, &boundary) {
                return Err(bad(&key, "lies outside the boundary".into()));
            }
            obstacles.push(shape);
        }
        if let Some(rc) = &self.random_circles {
            obstacles.extend(place_circles(rc, &boundary).map_err(|m| bad("random_circles", m))?);
        }
        let region = |key: &str, r: RegionSpec| -> Result<Region, ArenaError> {
            let r = rect(key, r.min, r.max)?;
            if !(boundary.contains(r.min) && boundary.contains(r.max)) {
                return Err(bad(key, "lies outside the boundary".into()));
            }
            Ok(Region {
                min: r.min,
                max: r.max,
            })
        };
        let (bs, os) = (mm(self.boundary_spacing), mm(self.obstacle_spacing));
        let samples = sample_count(&Shape::Rect(boundary), bs)
            + obstacles.iter().map(|o| sample_count(o, os)).sum::<f64>();
        if samples > MAX_SAMPLES as f64 {
            return Err(bad(
                "obstacle_spacing",
                format!(
                    "the boundary and obstacles at these spacings make {samples} surface \
                     samples, more than {MAX_SAMPLES}: use wider spacings or fewer obstacles"
                ),
            ));
        }
        let spawn = Spawn {
            pursuers: region("spawn.pursuers", self.spawn.pursuers)?,
            pursuer_spacing: mm(self.spawn.pursuer_spacing),
            evader: region("spawn.evader", self.spawn.evader)?,
        };
        if !(spawn.pursuer_spacing.is_finite() && spawn.pursuer_spacing > 200.0) {
            return Err(bad(
                "spawn.pursuer_spacing",
                format!(
                    "{} m: pursuers closer than 0.2 m start in collision",
                    self.spawn.pursuer_spacing
                ),
            ));
        }
        let arena = Arena::new(
            self.name
                .clone()
                .unwrap_or_else(|| default_name.to_string()),
            boundary,
            bs,
            obstacles,
            os,
            spawn,
        );
        for (key, region) in [
            ("spawn.pursuers", &arena.spawn.pursuers),
            ("spawn.evader", &arena.spawn.evader),
        ] {
            let (sample, d) = arena.clearance(region);
            if d < START_CLEARANCE_MM {
                let q = arena.samples()[sample];
                return Err(bad(
                    key,
                    format!(
                        "the region comes within {:.3} m of {} (at [{:.3}, {:.3}]); a start \
                         region must keep {:.3} m from walls and obstacles",
                        d / 1000.0,
                        arena.sample_owner(sample),
                        q.x / 1000.0,
                        q.y / 1000.0,
                        START_CLEARANCE_MM / 1000.0
                    ),
                ));
            }
        }
        Ok(arena)
    }
}

fn shape_inside(shape: &Shape, boundary: &Rect) -> bool {
    match shape {
        Shape::Rect(r) => boundary.contains(r.min) && boundary.contains(r.max),
        Shape::Circle(c) => {
            let r = Vec2::new(c.radius, c.radius);
            boundary.contains(c.center - r) && boundary.contains(c.center + r)
        }
    }
}

/// How many samples [`Shape::samples`] makes at `spacing` (mm), without making them.
fn sample_count(shape: &Shape, spacing: f64) -> f64 {
    match shape {
        Shape::Rect(r) => {
            let n = |lo: f64, hi: f64| ((hi + 1.0 - lo) / spacing).ceil().max(0.0);
            2.0 * (n(r.min.x, r.max.x) + n(r.min.y, r.max.y))
        }
        Shape::Circle(c) => (std::f64::consts::TAU * c.radius / spacing).ceil().max(3.0),
    }
}

/// Rejection-samples circle centres; deterministic for a seed.
fn place_circles(rc: &RandomCircles, boundary: &Rect) -> Result<Vec<Shape>, String> {
    let vals = [
        rc.radius,
        rc.clearance,
        rc.region_min[0],
        rc.region_min[1],
        rc.region_max[0],
        rc.region_max[1],
    ];
    if !vals.iter().all(|v| v.is_finite() && v.abs() <= MAX_COORD_M)
        || rc.radius <= 0.0
        || rc.clearance < 0.0
    {
        return Err(format!(
            "radius must be positive and clearance non-negative, all finite and within \
             ±{MAX_COORD_M} m"
        ));
    }
    if rc.count > MAX_RANDOM_CIRCLES {
        return Err(format!(
            "count {}: at most {MAX_RANDOM_CIRCLES} circles",
            rc.count
        ));
    }
    let (lo, hi) = (mm2(rc.region_min), mm2(rc.region_max));
    if !(lo.x < hi.x && lo.y < hi.y) {
        return Err(format!(
            "region_min {:?} must be below and left of region_max {:?}",
            rc.region_min, rc.region_max
        ));
    }
    let (r, gap) = (mm(rc.radius), mm(rc.clearance));
    let mut rng = ChaCha8Rng::seed_from_u64(rc.seed);
    let mut out: Vec<Circle> = Vec::with_capacity(rc.count);
    for _ in 0..100_000 {
        if out.len() == rc.count {
            break;
        }
        let c = Vec2::new(rng.random_range(lo.x..=hi.x), rng.random_range(lo.y..=hi.y));
        let cand = Circle {
            center: c,
            radius: r,
        };
        if shape_inside(&Shape::Circle(cand), boundary)
            && out.iter().all(|o| dist(o.center, c) >= 2.0 * r + gap)
        {
            out.push(cand);
        }
    }
    if out.len() < rc.count {
        return Err(format!(
            "could place only {} of {} circles of radius {} m with clearance {} m in the region",
            out.len(),
            rc.count,
            rc.radius,
            rc.clearance
        ));
    }
    Ok(out.into_iter().map(Shape::Circle).collect())
}
