//! Positioning: bringing every commanded drone from where it is to its mission start
//! before the pursuit, without two drones ever coming closer than the separation.
//!
//! Owns: the plan ([`plan`]) that brings drones from where they are to their starts, and
//! following it ([`Executor`]: a velocity setpoint per drone and per tick, which the caller
//! still passes through the safety filter). Pure: no links, no mocap, no clocks; the
//! mission runner, the end-game's routes, the property tests and anything that simulates
//! a mission call the same code. Must not touch: the pursuit, links, HTTP, the mission's
//! config (resolving and checking a mission's `start` is the gateway's, `gateway::starts`).
//!
//! ## How conflicts are avoided: stages of moves whose paths are kept apart as sets
//!
//! The plan is a list of *stages*. In a stage some drones move, each along a polyline
//! path from where it is to its start, and every other drone holds where it is. The plan
//! is built so that, within a stage,
//! - any two moving paths (as whole sets of points) are at least `separation + buffer`
//!   apart, and
//! - every moving path stays at least `separation` (preferably `separation + buffer`)
//!   from every drone at rest (a drone that began closer than that is never brought any
//!   closer than it began),
//! - and every path keeps the safety filter's wall and obstacle margins.
//!
//! Since whole paths are apart, the guarantee holds whatever the timing: a drone that
//! lags, stalls, or is slowed by the safety filter cannot meet another, so no clock or
//! velocity schedule has to be trusted. A stage ends when every mover is within 5 cm of
//! the end of its path; the next stage plans from there. Drones are tried longest move
//! first and join a stage when a path exists under those rules; a drone whose start is
//! taken (another drone sits on or near it) waits for a later stage, and if no drone can
//! move at all one of the blockers is first flown to a parking point clear of every
//! start. Paths come from A* on a 5 cm grid, straightened by line-of-sight shortcuts that
//! keep the same clearances.
//!
//! Altitude layers were rejected: the safety filter and the pursuit model are planar (the
//! filter separates drones by their distance in the plane, whatever their heights), so a
//! drone passing above another would be stopped by the filter, and one multirotor flying
//! over another upsets it with its downwash.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use super::SafetyRules;
use crate::arena::Arena;
use crate::geom::Vec2;

/// A point or a velocity in the plane, arena metres (m/s).
pub type P2 = [f64; 2];

/// A drone is at its start when its pose is this close (m).
pub const TOLERANCE_M: f64 = 0.05;
/// Clearance (m) kept beyond the separation where there is room: the tracking error of a
/// lagging vehicle, so that the safety filter rarely has to intervene.
pub const BUFFER_M: f64 = 0.10;
/// Clearance (m) kept beyond the wall and obstacle margins where there is room.
const ENV_BUFFER_M: f64 = 0.03;
/// Grid cell of the path search (m).
const CELL_M: f64 = 0.05;
/// Path segments are checked against the arena on samples this far apart (m).
const SAMPLE_M: f64 = 0.01;
/// The exact start and goal connect to grid cells within this distance (m).
const CONNECT_M: f64 = 0.15;
/// A drone this close to its start (m) needs no move (holding trims the rest).
const DONE_M: f64 = 0.02;
/// Proportional gain of path following and holding (1/s).
const KP: f64 = 1.5;
/// Path following aims this far ahead along the path (m).
const LOOKAHEAD_M: f64 = 0.2;

/// Why no plan could be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("{0}")]
    BadInput(String),
    /// No conflict-free way was found to bring these drones (by index) to their starts.
    #[error("no conflict-free way to bring drones {0:?} to their starts")]
    Stuck(Vec<usize>),
}

/// The distances the plan keeps, from the safety filter's rules.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clearances {
    /// Between any two drones (m): the larger of the safety filter's separations.
    pub separation_m: f64,
    pub geofence_margin_m: f64,
    pub obstacle_margin_m: f64,
}

impl Clearances {
    pub fn from_safety(s: &SafetyRules) -> Clearances {
        Clearances {
            separation_m: s.min_separation_m.max(s.evader_separation_m),
            geofence_margin_m: s.geofence_margin_m,
            obstacle_margin_m: s.obstacle_margin_m,
        }
    }
}

/// How far `p` is inside the margins (m): the smaller of its distance to the boundary minus
/// the geofence margin and its distance to the nearest arena sample (what the safety
/// filter's standoff measures) minus the obstacle margin. −∞ outside the arena or inside an
/// obstacle.
pub fn env_clearance(arena: &Arena, rules: &Clearances, p: P2) -> f64 {
    if !(p[0].is_finite() && p[1].is_finite()) {
        return f64::NEG_INFINITY;
    }
    let (lo, hi) = (arena.boundary.min / 1000.0, arena.boundary.max / 1000.0);
    let wall = (p[0] - lo.x)
        .min(hi.x - p[0])
        .min(p[1] - lo.y)
        .min(hi.y - p[1]);
    let at = Vec2::new(p[0] * 1000.0, p[1] * 1000.0);
    if wall < 0.0 || !arena.is_free(at) {
        return f64::NEG_INFINITY;
    }
    let (_, d_mm) = arena.nearest_sample(at);
    (wall - rules.geofence_margin_m).min(d_mm / 1000.0 - rules.obstacle_margin_m)
}

/// One drone's move in a stage: along `path`, from its first point to its last.
#[derive(Debug, Clone, PartialEq)]
pub struct Move {
    /// Index into the drones the plan was made for.
    pub drone: usize,
    pub path: Vec<P2>,
    /// A move out of the way, to a point clear of every start (not to its own start).
    pub parking: bool,
}

/// Moves made together; every other drone holds.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Stage {
    pub moves: Vec<Move>,
}

/// Stages, in order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Plan {
    pub stages: Vec<Stage>,
}

/// What a path must keep clear of.
struct Limits<'a> {
    /// Smallest [`env_clearance`] allowed along the path.
    env_min: f64,
    /// Drones at rest: position and the smallest distance allowed.
    statics: Vec<(P2, f64)>,
    /// Paths of the drones moving in the same stage, and the smallest distance allowed.
    movers: &'a [Vec<P2>],
    mover_min: f64,
}

/// The search grid over the arena, with the clearance at every cell's centre.
struct Grid<'a> {
    arena: &'a Arena,
    rules: Clearances,
    lo: P2,
    nx: usize,
    ny: usize,
    env: Vec<f64>,
}

impl<'a> Grid<'a> {
    fn new(arena: &'a Arena, rules: Clearances) -> Grid<'a> {
        let (lo, hi) = (arena.boundary.min / 1000.0, arena.boundary.max / 1000.0);
        let nx = (((hi.x - lo.x) / CELL_M).ceil().max(1.0) as usize).min(4000);
        let ny = (((hi.y - lo.y) / CELL_M).ceil().max(1.0) as usize).min(4000);
        let mut g = Grid {
            arena,
            rules,
            lo: [lo.x, lo.y],
            nx,
            ny,
            env: Vec::with_capacity(nx * ny),
        };
        for k in 0..nx * ny {
            let c = g.centre(k);
            g.env.push(env_clearance(arena, &rules, c));
        }
        g
    }

    fn centre(&self, k: usize) -> P2 {
        let (ix, iy) = (k % self.nx, k / self.nx);
        [
            self.lo[0] + (ix as f64 + 0.5) * CELL_M,
            self.lo[1] + (iy as f64 + 0.5) * CELL_M,
        ]
    }

    fn env(&self, p: P2) -> f64 {
        env_clearance(self.arena, &self.rules, p)
    }

    /// Cells whose centres are within `r` of `p`.
    fn near(&self, p: P2, r: f64) -> Vec<usize> {
        let (fx, fy) = ((p[0] - self.lo[0]) / CELL_M, (p[1] - self.lo[1]) / CELL_M);
        let k = (r / CELL_M).ceil() as i64 + 1;
        let (cx, cy) = (fx.floor() as i64, fy.floor() as i64);
        let mut out = Vec::new();
        for iy in cy - k..=cy + k {
            for ix in cx - k..=cx + k {
                if ix < 0 || iy < 0 || ix >= self.nx as i64 || iy >= self.ny as i64 {
                    continue;
                }
                let c = ix as usize + iy as usize * self.nx;
                if dist(self.centre(c), p) <= r {
                    out.push(c);
                }
            }
        }
        out
    }

    /// Whether the segment `a`–`b` keeps every limit. `env_ends` are the clearances at the
    /// ends when known (grid cells), so that most short segments need no sampling.
    fn segment_ok(&self, a: P2, b: P2, l: &Limits, env_ends: Option<(f64, f64)>) -> bool {
        for (p, min) in &l.statics {
            if point_segment(*p, a, b) < *min {
                return false;
            }
        }
        for path in l.movers {
            for w in path.windows(2) {
                if segment_segment(a, b, w[0], w[1]) < l.mover_min {
                    return false;
                }
            }
            if let [p] = path.as_slice() {
                if point_segment(*p, a, b) < l.mover_min {
                    return false;
                }
            }
        }
        let len = dist(a, b);
        // Clearance changes by at most the distance moved: a segment whose ends clear the
        // limit by half its length clears it everywhere.
        if let Some((ea, eb)) = env_ends {
            if ea.min(eb) - len / 2.0 >= l.env_min {
                return true;
            }
        }
        let n = (len / SAMPLE_M).ceil().max(1.0) as usize;
        (0..=n).all(|k| {
            let t = k as f64 / n as f64;
            self.env([a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]) >= l.env_min
        })
    }

    /// A* from `from` to `goal` (or, with `goal = None`, Dijkstra to the nearest cell
    /// `accept` takes) under `l`; the path straightened.
    fn search(
        &self,
        from: P2,
        goal: Option<P2>,
        l: &Limits,
        accept: &dyn Fn(P2) -> bool,
    ) -> Option<Vec<P2>> {
        if let Some(g) = goal {
            if self.segment_ok(from, g, l, None) {
                return Some(vec![from, g]);
            }
        }
        let h = |p: P2| goal.map_or(0.0, |g| dist(p, g));
        let n = self.nx * self.ny;
        let mut cost = vec![f64::INFINITY; n];
        let mut prev: Vec<Option<usize>> = vec![None; n];
        let mut heap = BinaryHeap::new();
        for c in self.near(from, CONNECT_M) {
            let p = self.centre(c);
            if self.segment_ok(from, p, l, None) {
                cost[c] = dist(from, p);
                heap.push(Reverse((key(cost[c] + h(p)), c)));
            }
        }
        let mut end = None;
        while let Some(Reverse((_, c))) = heap.pop() {
            let p = self.centre(c);
            let done = match goal {
                Some(g) => dist(p, g) <= CONNECT_M && self.segment_ok(p, g, l, None),
                None => accept(p),
            };
            if done {
                end = Some(c);
                break;
            }
            let (ix, iy) = ((c % self.nx) as i64, (c / self.nx) as i64);
            for (dx, dy) in [
                (1, 0),
                (-1, 0),
                (0, 1),
                (0, -1),
                (1, 1),
                (1, -1),
                (-1, 1),
                (-1, -1),
            ] {
                let (jx, jy) = (ix + dx, iy + dy);
                if jx < 0 || jy < 0 || jx >= self.nx as i64 || jy >= self.ny as i64 {
                    continue;
                }
                let j = jx as usize + jy as usize * self.nx;
                let q = self.centre(j);
                let step = dist(p, q);
                let c2 = cost[c] + step;
                if c2 >= cost[j] {
                    continue;
                }
                if !self.segment_ok(p, q, l, Some((self.env[c], self.env[j]))) {
                    continue;
                }
                cost[j] = c2;
                prev[j] = Some(c);
                heap.push(Reverse((key(c2 + h(q)), j)));
            }
        }
        let end = end?;
        let mut cells = vec![end];
        let mut c = end;
        while let Some(p) = prev[c] {
            cells.push(p);
            c = p;
        }
        cells.reverse();
        let mut pts = vec![from];
        pts.extend(cells.iter().map(|&c| self.centre(c)));
        if let Some(g) = goal {
            pts.push(g);
        }
        Some(self.straighten(&pts, l))
    }

    /// Line-of-sight shortcuts that keep the same limits.
    fn straighten(&self, pts: &[P2], l: &Limits) -> Vec<P2> {
        let mut out = vec![pts[0]];
        let mut i = 0;
        while i + 1 < pts.len() {
            let mut j = i + 1;
            while j + 1 < pts.len() && self.segment_ok(pts[i], pts[j + 1], l, None) {
                j += 1;
            }
            out.push(pts[j]);
            i = j;
        }
        out
    }
}

/// Orders non-negative distances in the heap.
fn key(x: f64) -> u64 {
    x.max(0.0).to_bits()
}

pub fn dist(a: P2, b: P2) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Distance from `p` to the segment `a`–`b`.
pub fn point_segment(p: P2, a: P2, b: P2) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    dist(p, [a[0] + t * dx, a[1] + t * dy])
}

/// Distance between the segments `a`–`b` and `c`–`d`.
pub fn segment_segment(a: P2, b: P2, c: P2, d: P2) -> f64 {
    let cross = |o: P2, p: P2, q: P2| (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0]);
    let (d1, d2) = (cross(c, d, a), cross(c, d, b));
    let (d3, d4) = (cross(a, b, c), cross(a, b, d));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return 0.0;
    }
    point_segment(a, c, d)
        .min(point_segment(b, c, d))
        .min(point_segment(c, a, b))
        .min(point_segment(d, a, b))
}

/// Distance between two polylines (a single point is a polyline too).
pub fn path_distance(p: &[P2], q: &[P2]) -> f64 {
    let segs = |v: &[P2]| -> Vec<(P2, P2)> {
        if v.len() == 1 {
            vec![(v[0], v[0])]
        } else {
            v.windows(2).map(|w| (w[0], w[1])).collect()
        }
    };
    let mut best = f64::INFINITY;
    for (a, b) in segs(p) {
        for (c, d) in segs(q) {
            best = best.min(segment_segment(a, b, c, d));
        }
    }
    best
}

/// A plan that brings every drone from `from[i]` to `to[i]` (see the module header for
/// the rules it keeps). `from` and `to` are the drones to position, in one order; any other
/// body (a tracked evader) is the safety filter's business.
pub fn plan(arena: &Arena, rules: &Clearances, from: &[P2], to: &[P2]) -> Result<Plan, PlanError> {
    let n = from.len();
    if to.len() != n {
        return Err(PlanError::BadInput(format!(
            "{} positions for {} starts",
            n,
            to.len()
        )));
    }
    for (i, p) in from.iter().enumerate() {
        if env_clearance(arena, rules, *p) == f64::NEG_INFINITY {
            return Err(PlanError::BadInput(format!(
                "drone {i} at ({:.3}, {:.3}) m is outside the arena or inside an obstacle",
                p[0], p[1]
            )));
        }
    }
    let grid = Grid::new(arena, *rules);
    let sep = rules.separation_m;
    let mut pos = from.to_vec();
    let mut remaining: Vec<usize> = (0..n).filter(|&i| dist(from[i], to[i]) > DONE_M).collect();
    let mut stages = Vec::new();
    let mut parks = 0;
    let tiers = [(ENV_BUFFER_M, true), (0.0, true), (0.0, false)];
    while !remaining.is_empty() {
        if stages.len() > 4 * n + 4 {
            return Err(PlanError::Stuck(remaining));
        }
        // Longest moves first: they set the stage's duration.
        remaining.sort_by(|&a, &b| dist(pos[b], to[b]).total_cmp(&dist(pos[a], to[a])));
        let mut moves: Vec<Move> = Vec::new();
        let mut paths: Vec<Vec<P2>> = Vec::new();
        for &i in &remaining {
            let found = tiers.iter().find_map(|&(env_min, buffered)| {
                let l = limits(&grid, sep, i, &pos, Some(to[i]), &paths, env_min, buffered);
                grid.search(pos[i], Some(to[i]), &l, &|_| false)
            });
            if let Some(path) = found {
                paths.push(path.clone());
                moves.push(Move {
                    drone: i,
                    path,
                    parking: false,
                });
            }
        }
        if moves.is_empty() {
            // Nobody can move: fly a blocker (one near someone's start first) out of the way.
            if parks >= 2 * n {
                return Err(PlanError::Stuck(remaining));
            }
            let blocks = |i: usize| {
                remaining
                    .iter()
                    .any(|&r| r != i && dist(pos[i], to[r]) < sep + BUFFER_M)
            };
            let mut order = remaining.clone();
            order.sort_by_key(|&i| !blocks(i));
            let clear = sep + BUFFER_M;
            let parked = order.iter().find_map(|&i| {
                let here = pos[i];
                let accept = |p: P2| {
                    dist(p, here) > 2.0 * clear
                        && grid.env(p) >= ENV_BUFFER_M
                        && remaining.iter().all(|&r| r == i || dist(p, to[r]) >= clear)
                        && (0..n).all(|j| j == i || dist(p, pos[j]) >= clear)
                };
                [true, false]
                    .iter()
                    .find_map(|&buffered| {
                        let l = limits(&grid, sep, i, &pos, None, &[], 0.0, buffered);
                        grid.search(here, None, &l, &accept)
                    })
                    .map(|path| Move {
                        drone: i,
                        path,
                        parking: true,
                    })
            });
            let Some(m) = parked else {
                return Err(PlanError::Stuck(remaining));
            };
            parks += 1;
            if let Some(end) = m.path.last() {
                pos[m.drone] = *end;
            }
            stages.push(Stage { moves: vec![m] });
            continue;
        }
        for m in &moves {
            pos[m.drone] = to[m.drone];
        }
        remaining.retain(|i| !moves.iter().any(|m| m.drone == *i));
        stages.push(Stage { moves });
    }
    Ok(Plan { stages })
}

/// Limits for drone `i` leaving `pos[i]` (for `goal`, if it has one). Every drone at rest
/// is kept `sep` away, or as far as the drone already is if that is less (it is never
/// brought closer); with `buffered`, also the buffer beyond, as far as the two ends of the
/// move allow (a start next to a resting drone is reached, but nothing on the way comes
/// closer than that end does).
#[allow(clippy::too_many_arguments)]
fn limits<'a>(
    grid: &Grid,
    sep: f64,
    i: usize,
    pos: &[P2],
    goal: Option<P2>,
    movers: &'a [Vec<P2>],
    env_min: f64,
    buffered: bool,
) -> Limits<'a> {
    let here = pos[i];
    let statics = (0..pos.len())
        .filter(|&j| j != i)
        .map(|j| {
            let began = dist(here, pos[j]);
            let floor = sep.min(began);
            let want = if buffered {
                (sep + BUFFER_M)
                    .min(began)
                    .min(goal.map_or(f64::INFINITY, |g| dist(g, pos[j])))
            } else {
                floor
            };
            (pos[j], want.max(floor) - 1e-6)
        })
        .collect();
    Limits {
        env_min: env_min.min(grid.env(here) - 1e-6),
        statics,
        movers,
        mover_min: sep + BUFFER_M,
    }
}

/// Follows a plan: a velocity per drone per tick, stage after stage.
#[derive(Debug, Clone)]
pub struct Executor {
    plan: Plan,
    targets: Vec<P2>,
    speeds: Vec<f64>,
    /// Where each drone not moving holds.
    hold: Vec<P2>,
    stage: usize,
    /// Arc length reached along the drone's move in this stage (m).
    progress: Vec<f64>,
}

impl Executor {
    /// `from`, `targets` and `speeds` (m/s) follow the drones the plan was made for.
    pub fn new(plan: Plan, from: &[P2], targets: &[P2], speeds: &[f64]) -> Executor {
        let n = targets.len();
        let moved = |i: usize| {
            plan.stages
                .iter()
                .any(|s| s.moves.iter().any(|m| m.drone == i))
        };
        // A drone with no move is at its start already: it holds there.
        let hold = (0..n)
            .map(|i| {
                if moved(i) {
                    from.get(i).copied().unwrap_or(targets[i])
                } else {
                    targets[i]
                }
            })
            .collect();
        Executor {
            plan,
            targets: targets.to_vec(),
            speeds: speeds.to_vec(),
            hold,
            stage: 0,
            progress: vec![0.0; n],
        }
    }

    /// The stage flying now (0-based), and how many there are.
    pub fn stage(&self) -> (usize, usize) {
        (self.stage, self.plan.stages.len())
    }

    /// Every stage is done: each drone now holds at its start.
    pub fn finished(&self) -> bool {
        self.stage >= self.plan.stages.len()
    }

    /// The drones (by index) moving in this stage.
    pub fn moving(&self) -> Vec<usize> {
        self.plan
            .stages
            .get(self.stage)
            .map(|s| s.moves.iter().map(|m| m.drone).collect())
            .unwrap_or_default()
    }

    /// Whether every drone is within `tol` of its start.
    pub fn arrived(&self, pos: &[P2], tol: f64) -> bool {
        pos.len() == self.targets.len()
            && pos
                .iter()
                .zip(&self.targets)
                .all(|(p, t)| dist(*p, *t) <= tol)
    }

    /// One control tick: the velocity (m/s) for every drone at `pos`. Ends the stage when
    /// every mover is within [`TOLERANCE_M`] of the end of its path.
    pub fn tick(&mut self, pos: &[P2]) -> Vec<P2> {
        let n = self.targets.len();
        if pos.len() != n {
            return vec![[0.0; 2]; n];
        }
        if let Some(s) = self.plan.stages.get(self.stage) {
            let done = s.moves.iter().all(|m| {
                m.path
                    .last()
                    .is_some_and(|e| dist(pos[m.drone], *e) <= TOLERANCE_M)
            });
            if done {
                for m in &s.moves {
                    if let Some(e) = m.path.last() {
                        self.hold[m.drone] = *e;
                    }
                }
                self.stage += 1;
                self.progress.fill(0.0);
            }
        }
        let mut v: Vec<P2> = (0..n)
            .map(|i| hold(pos[i], self.hold[i], self.speeds[i]))
            .collect();
        if let Some(s) = self.plan.stages.get(self.stage) {
            for m in &s.moves {
                let i = m.drone;
                let (vel, s2) = follow(&m.path, self.progress[i], pos[i], self.speeds[i]);
                v[i] = vel;
                self.progress[i] = s2;
            }
        }
        v
    }
}

/// Proportional hold of `target` from `p`, at most `speed`.
pub fn hold(p: P2, target: P2, speed: f64) -> P2 {
    cap([(target[0] - p[0]) * KP, (target[1] - p[1]) * KP], speed)
}

fn cap(v: P2, max: f64) -> P2 {
    let s = v[0].hypot(v[1]);
    if s > max && s > 0.0 {
        [v[0] * max / s, v[1] * max / s]
    } else {
        v
    }
}

/// Path following: aims [`LOOKAHEAD_M`] ahead of the closest point of the path at or after
/// arc length `s`, at `speed`, slowing in proportion to what is left. Returns the velocity
/// and the new arc length.
pub fn follow(path: &[P2], s: f64, p: P2, speed: f64) -> (P2, f64) {
    let Some(&end) = path.last() else {
        return ([0.0; 2], s);
    };
    let total: f64 = path.windows(2).map(|w| dist(w[0], w[1])).sum();
    // The closest point within the next half metre of arc.
    let (mut best, mut best_s, mut acc) = (f64::INFINITY, s, 0.0);
    let mut proj = end;
    for w in path.windows(2) {
        let l = dist(w[0], w[1]);
        if l > 0.0 && acc + l >= s && acc <= s + 0.5 {
            let (dx, dy) = (w[1][0] - w[0][0], w[1][1] - w[0][1]);
            let lo = ((s - acc) / l).clamp(0.0, 1.0);
            let hi = ((s + 0.5 - acc) / l).clamp(0.0, 1.0);
            let t = (((p[0] - w[0][0]) * dx + (p[1] - w[0][1]) * dy) / (l * l)).clamp(lo, hi);
            let q = [w[0][0] + t * dx, w[0][1] + t * dy];
            let d = dist(p, q);
            if d < best {
                best = d;
                best_s = acc + t * l;
                proj = q;
            }
        }
        acc += l;
    }
    let s = best_s.max(s).min(total);
    let carrot = point_at(path, s + LOOKAHEAD_M);
    let left = if best.is_finite() {
        (total - s) + dist(p, proj)
    } else {
        dist(p, end)
    };
    let to = [carrot[0] - p[0], carrot[1] - p[1]];
    let d = to[0].hypot(to[1]);
    if d < 1e-9 {
        return ([0.0; 2], s);
    }
    let k = speed.min(KP * left) / d;
    ([to[0] * k, to[1] * k], s)
}

/// The point at arc length `s` along `path` (its end beyond it).
fn point_at(path: &[P2], s: f64) -> P2 {
    let mut acc = 0.0;
    for w in path.windows(2) {
        let l = dist(w[0], w[1]);
        if acc + l >= s && l > 0.0 {
            let t = ((s - acc) / l).clamp(0.0, 1.0);
            return [
                w[0][0] + t * (w[1][0] - w[0][0]),
                w[0][1] + t * (w[1][1] - w[0][1]),
            ];
        }
        acc += l;
    }
    path.last().copied().unwrap_or([0.0; 2])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{safety_filter, Rules};
    use crate::frames::Arena3;
    use crate::pursuit::World;
    use crate::sim::dynamics::{DynamicsParams, Vehicle};
    use rand::{Rng, SeedableRng};

    /// Three pursuers and an evader under the gateway's defaults.
    fn cfg() -> Rules {
        Rules::team(3)
    }

    /// The flight altitude of the flights below (m).
    const ALTITUDE_M: f64 = 0.5;

    /// A random position clear of the arena's margins by `extra` and at least `apart` from
    /// every point of `others`.
    fn random_free(
        rng: &mut impl Rng,
        arena: &Arena,
        rules: &Clearances,
        others: &[P2],
        apart: f64,
    ) -> P2 {
        loop {
            let p = [rng.random_range(0.0..3.6), rng.random_range(0.0..5.0)];
            if env_clearance(arena, rules, p) >= 0.0 && others.iter().all(|o| dist(*o, p) >= apart)
            {
                return p;
            }
        }
    }

    /// The plan's own promises, checked geometrically stage by stage: paths start where
    /// the drone is and end at its start (or a parking point), keep the margins on 1 cm
    /// samples, movers' paths are `sep + buffer` apart, and no path comes closer than the
    /// separation to a drone at rest (or closer than it began, when it began closer).
    fn check_plan(arena: &Arena, rules: &Clearances, from: &[P2], to: &[P2], plan: &Plan) {
        let sep = rules.separation_m;
        let mut pos = from.to_vec();
        for (k, st) in plan.stages.iter().enumerate() {
            assert!(!st.moves.is_empty(), "stage {k} is empty");
            for (a, m) in st.moves.iter().enumerate() {
                let path = &m.path;
                assert!(
                    dist(path[0], pos[m.drone]) < 1e-9,
                    "stage {k}: path starts elsewhere"
                );
                if !m.parking {
                    assert!(dist(*path.last().unwrap(), to[m.drone]) < 1e-9);
                }
                let start_env = env_clearance(arena, rules, pos[m.drone]);
                for w in path.windows(2) {
                    let n = (dist(w[0], w[1]) / 0.005).ceil() as usize;
                    for s in 0..=n {
                        let t = s as f64 / n.max(1) as f64;
                        let p = [
                            w[0][0] + t * (w[1][0] - w[0][0]),
                            w[0][1] + t * (w[1][1] - w[0][1]),
                        ];
                        let e = env_clearance(arena, rules, p);
                        assert!(
                            e >= start_env.min(0.0) - 0.005,
                            "stage {k}: {p:?} inside the margins ({e})"
                        );
                    }
                }
                for (j, p) in pos.iter().enumerate() {
                    if st.moves.iter().any(|o| o.drone == j) {
                        continue;
                    }
                    let d = path_distance(path, &[*p]);
                    let began = dist(pos[m.drone], *p);
                    assert!(
                        d >= sep.min(began) - 1e-6,
                        "stage {k}: drone {} passes {d} m from resting drone {j}",
                        m.drone
                    );
                }
                for o in &st.moves[a + 1..] {
                    let d = path_distance(path, &o.path);
                    assert!(
                        d >= sep + BUFFER_M - 1e-6,
                        "stage {k}: paths of {} and {} are {d} m apart",
                        m.drone,
                        o.drone
                    );
                }
            }
            for m in &st.moves {
                pos[m.drone] = *m.path.last().unwrap();
            }
        }
        for (p, t) in pos.iter().zip(to) {
            assert!(
                dist(*p, *t) <= DONE_M,
                "the plan ends with a drone {} m from its start",
                dist(*p, *t)
            );
        }
    }

    /// Flies a plan closed-loop: the executor's setpoints through the real safety filter,
    /// the simulated fleet's vehicle model (lag 0.1 s, 4 m/s²), control at the config's
    /// rate. Returns the smallest distance between two drones over the whole flight and
    /// whether every drone ended within 5 cm of its start.
    fn fly(arena: &Arena, cfg: &Rules, from: &[P2], to: &[P2], plan: Plan) -> (f64, bool, f64) {
        let n = from.len();
        let speeds: Vec<f64> = (0..n).filter_map(|i| cfg.max_speed(i)).collect();
        let mut ex = Executor::new(plan, from, to, &speeds);
        let alt = ALTITUDE_M;
        let mut v: Vec<Vehicle> = from
            .iter()
            .map(|p| Vehicle::at(Arena3::new(p[0], p[1], alt)))
            .collect();
        let dp = DynamicsParams::default();
        let dt = 0.01;
        let per_tick = (1.0 / cfg.rate_hz / dt).round() as usize;
        let mut min_d = f64::INFINITY;
        let mut sp = vec![Arena3::default(); n];
        let mut t = 0.0;
        let mut settled = 0.0;
        while t < 600.0 {
            let pos: Vec<P2> = v.iter().map(|x| [x.position.x, x.position.y]).collect();
            for i in 0..n {
                for j in i + 1..n {
                    min_d = min_d.min(dist(pos[i], pos[j]));
                }
            }
            if ((t / dt).round() as usize).is_multiple_of(per_tick) {
                let vel = ex.tick(&pos);
                let positions: Vec<Option<Arena3>> = v.iter().map(|x| Some(x.position)).collect();
                let mut hover = vec![false; n];
                sp = vel.iter().map(|w| Arena3::new(w[0], w[1], 0.0)).collect();
                safety_filter(arena, cfg, &positions, &mut sp, &mut hover);
                if ex.finished() && ex.arrived(&pos, TOLERANCE_M) {
                    settled += 1.0 / cfg.rate_hz;
                    if settled >= 1.0 {
                        return (min_d, true, t);
                    }
                } else {
                    settled = 0.0;
                }
            }
            for (x, s) in v.iter_mut().zip(&sp) {
                x.step(*s, dt, &dp);
                x.position.z = alt;
            }
            t += dt;
        }
        (min_d, false, t)
    }

    /// The reset start of `validate --seed S` episode `episode`, pursuers then the evader (m).
    fn positions(arena: &Arena, seed: u64, episode: u64) -> Vec<P2> {
        let w = World::reset(
            arena,
            3,
            &mut crate::pursuit::episode_rng(seed, episode as usize),
        );
        w.positions
            .iter()
            .chain(std::iter::once(&w.evader))
            .map(|p| [p.x / 1000.0, p.y / 1000.0])
            .collect()
    }

    #[test]
    fn ten_reset_formations_are_reached_from_random_positions_without_a_separation_violation() {
        let arena = Arena::training();
        let cfg = cfg();
        let rules = Clearances::from_safety(&cfg.safety);
        let sep = cfg.safety.min_separation_m;
        let mut longest: f64 = 0.0;
        for seed in 1..=10u64 {
            let to = positions(&arena, seed, seed * 7);
            for (i, t) in to.iter().enumerate() {
                assert!(
                    env_clearance(&arena, &rules, *t) >= 0.0,
                    "start {i} inside a margin"
                );
                for u in &to[i + 1..] {
                    assert!(dist(*t, *u) >= sep, "starts {t:?} and {u:?} too close");
                }
            }
            // Anywhere in the arena, at least the separation plus the buffer from each
            // other and from every start (so that nobody starts inside a limit).
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut from: Vec<P2> = Vec::new();
            for _ in 0..to.len() {
                let mut taken = from.clone();
                taken.extend(&to);
                from.push(random_free(
                    &mut rng,
                    &arena,
                    &rules,
                    &taken,
                    sep + BUFFER_M,
                ));
            }
            let plan =
                plan(&arena, &rules, &from, &to).unwrap_or_else(|e| panic!("seed {seed}: {e}"));
            let ex_stages = plan.stages.len();
            check_plan(&arena, &rules, &from, &to, &plan);
            let (min_d, arrived, t) = fly(&arena, &cfg, &from, &to, plan);
            assert!(
                arrived,
                "seed {seed}: not every drone reached its start within 600 s"
            );
            assert!(
                min_d >= sep,
                "seed {seed}: two drones came {min_d} m apart (separation {sep} m)"
            );
            longest = longest.max(t);
            eprintln!(
                "seed {seed}: {} stages, arrived after {t:.1} s, closest {min_d:.3} m",
                ex_stages
            );
        }
        assert!(longest > 0.0);
    }

    #[test]
    fn drones_on_each_others_starts_are_brought_home_by_parking_one() {
        // p1 sits on p2's start and p2 on p1's: a swap, which no single move can start.
        let arena = Arena::training();
        let cfg = cfg();
        let rules = Clearances::from_safety(&cfg.safety);
        let from = [[1.0, 2.0], [1.3, 2.0], [3.0, 4.5], [0.5, 4.5]];
        let to = [[1.3, 2.0], [1.0, 2.0], [3.0, 4.5], [0.5, 4.5]];
        let plan = plan(&arena, &rules, &from, &to).expect("a plan");
        assert!(
            plan.stages
                .iter()
                .any(|s| s.moves.iter().any(|m| m.parking)),
            "{plan:?}"
        );
        check_plan(&arena, &rules, &from, &to, &plan);
        let (min_d, arrived, _) = fly(&arena, &cfg, &from, &to, plan);
        assert!(arrived);
        assert!(min_d >= cfg.safety.min_separation_m, "{min_d}");
    }

    #[test]
    fn paths_go_round_the_obstacles() {
        let arena = Arena::training();
        let cfg = cfg();
        let rules = Clearances::from_safety(&cfg.safety);
        // Straight through the middle obstacle (1.4–2.2 × 2.45–2.55) otherwise.
        let from = [[1.8, 1.8], [0.3, 0.3], [3.3, 0.3], [0.3, 4.7]];
        let to = [[1.8, 3.2], [0.3, 0.3], [3.3, 0.3], [0.3, 4.7]];
        let plan = plan(&arena, &rules, &from, &to).expect("a plan");
        assert_eq!(plan.stages.len(), 1);
        assert!(plan.stages[0].moves[0].path.len() > 2, "{plan:?}");
        check_plan(&arena, &rules, &from, &to, &plan);
    }

    proptest::proptest! {
        #![proptest_config(proptest::test_runner::Config { cases: 16, failure_persistence: None, ..Default::default() })]
        /// Any valid starts from any positions clear of each other: a plan that keeps its
        /// promises.
        #[test]
        fn any_valid_formation_gets_a_plan_that_keeps_its_rules(seed in 0u64..u64::MAX) {
            let arena = Arena::training();
            let cfg = cfg();
            let rules = Clearances::from_safety(&cfg.safety);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut to: Vec<P2> = Vec::new();
            let mut from: Vec<P2> = Vec::new();
            for _ in 0..4 {
                let t = random_free(&mut rng, &arena, &rules, &to, cfg.safety.min_separation_m);
                to.push(t);
            }
            for _ in 0..4 {
                let f = random_free(&mut rng, &arena, &rules, &from, cfg.safety.min_separation_m);
                from.push(f);
            }
            let plan = plan(&arena, &rules, &from, &to).unwrap_or_else(|e| panic!("{e}"));
            check_plan(&arena, &rules, &from, &to, &plan);
        }
    }

    #[test]
    fn following_a_path_heads_along_it_and_stops_at_its_end() {
        let path = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]];
        let (v, s) = follow(&path, 0.0, [0.0, 0.0], 0.5);
        assert!((v[0] - 0.5).abs() < 1e-9 && v[1].abs() < 1e-9, "{v:?}");
        assert!(s.abs() < 1e-9);
        let (v, s) = follow(&path, 1.0, [1.0, 0.5], 0.5);
        assert!(
            v[1] > 0.4,
            "past the corner it heads up the second leg: {v:?}"
        );
        assert!((s - 1.5).abs() < 1e-9, "{s}");
        let (v, _) = follow(&path, 2.0, [1.0, 1.0], 0.5);
        assert!(v[0].hypot(v[1]) < 1e-9, "at the end it stops: {v:?}");
        let v = hold([0.0, 0.0], [0.02, 0.0], 0.5);
        assert!((v[0] - 0.03).abs() < 1e-9);
    }
}
