//! The safety filter: the last word on every velocity setpoint before it reaches a link.
//!
//! Owns: the rules a setpoint must obey near the walls, the obstacles and the other drones.
//! Must not touch: links, mocap, clocks. It is a pure function of poses, setpoints and its
//! [`Rules`], so the mission runner, `dacoop validate --vehicle` and the property tests below run
//! the same code.
//!
//! What it guarantees, in the order it decides. "Hovers" means `hover[i] = true` and a zero
//! setpoint; `hover` flags set by the caller (stale mocap) are kept, and such a drone counts
//! as standing still.
//!
//! 1. **Bad input hovers.** A drone whose position is missing or not finite (NaN, ±∞)
//!    makes *every* drone hover: it could be anywhere, next to any of them, so no
//!    separation can be promised. A drone whose setpoint is not finite, whose role the
//!    rules do not give, that is outside the arena or inside an obstacle hovers. Slices
//!    of different lengths, or rules whose safety distances, rate or speeds are not
//!    finite and non-negative, make every drone hover.
//! 2. **Speed.** The horizontal speed never exceeds the input's, nor the role's configured
//!    speed (`pursuer_speed_mps`; `evader_speed_mps` for the evader): the filter only
//!    scales down and removes components. The vertical component is kept as given (the
//!    links hold the altitude themselves) or zeroed by a hover.
//! 3. **Obstacle standoff.** Inside `obstacle_margin_m` of the nearest arena sample (an
//!    obstacle's or the boundary's, the samples the pursuit core measures collisions
//!    against) the setpoint has no component towards that sample. Outside the margin, its
//!    component towards the nearest sample is at most `(d − margin) / lifetime`, where
//!    `lifetime` is the longest a setpoint may run ([`SETPOINT_LIFETIME_PERIODS`] control
//!    periods: ticks that come late, then the fleet's watchdog): whatever a late tick
//!    does, no setpoint carries the drone into the margin before it is replaced.
//! 4. **Separation.** Two airborne drones (z > 5 cm) closer in the plane than their
//!    separation — `min_separation_m` between teammates, `evader_separation_m` between a
//!    pursuer and the evader — each have no component towards the other, so the distance
//!    does not shrink; inside half of it a pursuer hovers. Outside it, teammates each close
//!    at most `(d − sep) / (2 · lifetime)`: held for a setpoint's lifetime, they do not
//!    reach it. A pursuer and the evader also
//!    look one control period ahead: if their filtered setpoints close at speed `c` and
//!    `d − c / rate_hz` would end inside the separation, the same rule applies. Two drones
//!    at the same spot both hover.
//! 5. **Geofence, last.** Inside `geofence_margin_m` of a boundary wall the setpoint has no
//!    component out through that wall.
//!
//! Steps 3–5 are one problem, not three passes: each drone's setpoint is projected onto
//! the set of velocities that satisfy all its constraints at once (half-planes through
//! zero, so the projection only shortens it), and then the geofence is applied once more,
//! literally, so that nothing after it can add outward motion. Projected one after
//! another, a later step could undo an earlier one (separation used to push a drone out
//! through the margin). Every constraint is then checked again and a drone that fails any
//! (only possible by rounding) hovers; since filtered setpoints change closing speeds,
//! the look-ahead is judged on the outputs, adding constraints until nothing changes.

use super::{Role, Rules};
use crate::arena::Arena;
use crate::frames::Arena3;

/// Below this height (m) a drone is on the ground, and separation leaves it out.
const AIRBORNE_Z_M: f64 = 0.05;
/// Closer than this in the plane (m), two drones have no direction between them.
const SAME_SPOT_M: f64 = 1e-9;

/// A plane velocity or unit direction (m/s or unitless), arena frame.
type V2 = [f64; 2];

/// A half-plane of velocities, `w · n ≤ c`: a unit normal `n` and `c ≥ 0` (m/s).
type Half = (V2, f64);

/// The longest a velocity setpoint may run, in control periods: the fleet's watchdog
/// replaces one older than 3 periods with a hover, and looks once a period.
pub const SETPOINT_LIFETIME_PERIODS: f64 = 4.0;

/// Filters every drone's setpoint in place (see the module header for what it guarantees).
/// `positions`, `setpoints` and `hover` follow `rules.drones`; a `hover` flag already set is
/// kept. On return every hovering drone's setpoint is zero.
pub fn safety_filter(
    arena: &Arena,
    rules: &Rules,
    positions: &[Option<Arena3>],
    setpoints: &mut [Arena3],
    hover: &mut [bool],
) {
    let n = setpoints.len();
    if positions.len() != n || hover.len() != n || !usable(rules) {
        return hover_all(setpoints, hover);
    }
    // 1. Bad input.
    let mut pos = Vec::with_capacity(n);
    for p in positions {
        match p {
            Some(p) if finite(p) => pos.push(*p),
            _ => return hover_all(setpoints, hover),
        }
    }
    let role = |i: usize| rules.roles.get(i).copied();
    let mut input: Vec<V2> = vec![[0.0; 2]; n];
    let mut walls: Vec<Vec<Half>> = vec![Vec::new(); n];
    for i in 0..n {
        let max_speed = rules.max_speed(i);
        let (Some(max_speed), Some(w), true) = (
            max_speed,
            standoff(arena, rules, pos[i], max_speed.unwrap_or(0.0)),
            finite(&setpoints[i]),
        ) else {
            hover[i] = true;
            continue;
        };
        // 2. Speed.
        input[i] = cap([setpoints[i].x, setpoints[i].y], max_speed);
        walls[i] = w;
    }
    // 4. Separation: the pairs, and those constrained whatever the setpoints.
    let s = &rules.safety;
    let horizon = 1.0 / rules.rate_hz;
    let mut pairs = Vec::new();
    for i in 0..n {
        for j in i + 1..n {
            let (a, b) = (pos[i], pos[j]);
            if a.z <= AIRBORNE_Z_M || b.z <= AIRBORNE_Z_M {
                continue;
            }
            let (dx, dy) = (b.x - a.x, b.y - a.y);
            let d = dx.hypot(dy);
            if d < SAME_SPOT_M {
                hover[i] = true;
                hover[j] = true;
                continue;
            }
            let (ri, rj) = (role(i), role(j));
            let pursuer = |r: Option<Role>| r == Some(Role::Pursuer);
            // A drone of unknown role hovers anyway; its neighbours keep the wider distance.
            let (sep, chase) = match (ri, rj) {
                (Some(_), Some(_)) if pursuer(ri) != pursuer(rj) => (s.evader_separation_m, true),
                (Some(_), Some(_)) => (s.min_separation_m, false),
                _ => (s.min_separation_m.max(s.evader_separation_m), true),
            };
            if d < sep / 2.0 {
                hover[i] |= pursuer(ri);
                hover[j] |= pursuer(rj);
            }
            // Teammates outside their separation share what a setpoint's lifetime allows:
            // each closes at most (d − sep) / (2 · lifetime), so that together they do not
            // reach it before the watchdog could hover them.
            let lifetime = SETPOINT_LIFETIME_PERIODS / rules.rate_hz;
            let budget =
                (!chase && d >= sep && lifetime > 0.0).then(|| (d - sep) / (2.0 * lifetime));
            pairs.push(Pair {
                i,
                j,
                d,
                u: [dx / d, dy / d],
                sep,
                chase,
                active: d < sep,
                budget,
            });
        }
    }
    // 3–5 together, then the look-ahead on the outputs until no pair is added.
    let mut out: Vec<V2> = vec![[0.0; 2]; n];
    loop {
        for i in 0..n {
            if hover[i] {
                out[i] = [0.0; 2];
                continue;
            }
            let mut normals = walls[i].clone();
            for p in &pairs {
                let c = match (p.active, p.budget) {
                    (true, _) => 0.0,
                    (false, Some(c)) => c,
                    (false, None) => continue,
                };
                if p.i == i {
                    normals.push((p.u, c));
                } else if p.j == i {
                    normals.push(([-p.u[0], -p.u[1]], c));
                }
            }
            match constrain(input[i], &normals, &geofence(arena, rules, pos[i])) {
                Some(v) => out[i] = v,
                None => {
                    hover[i] = true;
                    out[i] = [0.0; 2];
                }
            }
        }
        let mut added = false;
        for p in pairs.iter_mut().filter(|p| p.chase && !p.active) {
            let closing = dot(out[p.i], p.u) - dot(out[p.j], p.u);
            if closing > 0.0 && p.d - closing * horizon < p.sep {
                p.active = true;
                added = true;
            }
        }
        if !added {
            break;
        }
    }
    for i in 0..n {
        setpoints[i] = if hover[i] {
            Arena3::default()
        } else {
            Arena3::new(out[i][0], out[i][1], setpoints[i].z)
        };
    }
}

/// Two airborne drones, `i < j`, and the separation rule between them.
struct Pair {
    i: usize,
    j: usize,
    /// Plane distance (m).
    d: f64,
    /// Unit direction from `i` to `j`.
    u: V2,
    sep: f64,
    /// A pursuer and the evader: the look-ahead applies.
    chase: bool,
    /// Neither may move towards the other.
    active: bool,
    /// Teammates outside the separation: each may close on the other at most this fast
    /// (m/s).
    budget: Option<f64>,
}

/// Every drone hovers.
fn hover_all(setpoints: &mut [Arena3], hover: &mut [bool]) {
    setpoints.fill(Arena3::default());
    hover.fill(true);
}

fn finite(v: &Arena3) -> bool {
    v.x.is_finite() && v.y.is_finite() && v.z.is_finite()
}

/// Whether the rules' numbers can be trusted by the comparisons below.
fn usable(rules: &Rules) -> bool {
    let s = &rules.safety;
    let horizon = 1.0 / rules.rate_hz;
    [
        s.geofence_margin_m,
        s.min_separation_m,
        s.evader_separation_m,
        s.obstacle_margin_m,
        rules.pursuer_speed_mps,
        rules.evader_speed_mps,
        horizon,
    ]
    .iter()
    .all(|v| v.is_finite() && *v >= 0.0)
}

fn dot(a: V2, b: V2) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

fn norm(v: V2) -> f64 {
    v[0].hypot(v[1])
}

/// `v` scaled down to at most `max` (m/s).
fn cap(v: V2, max: f64) -> V2 {
    let s = norm(v);
    if s > max {
        let k = max / s;
        [v[0] * k, v[1] * k]
    } else {
        v
    }
}

/// The outward normals of the walls whose margin band `p` is in.
fn geofence(arena: &Arena, rules: &Rules, p: Arena3) -> Vec<V2> {
    let m = rules.safety.geofence_margin_m;
    let (lo, hi) = (arena.boundary.min / 1000.0, arena.boundary.max / 1000.0);
    let mut n = Vec::new();
    if p.x < lo.x + m {
        n.push([-1.0, 0.0]);
    }
    if p.x > hi.x - m {
        n.push([1.0, 0.0]);
    }
    if p.y < lo.y + m {
        n.push([0.0, -1.0]);
    }
    if p.y > hi.y - m {
        n.push([0.0, 1.0]);
    }
    n
}

/// The constraints of where `p` stands: the geofence walls, and towards the nearest
/// sample none inside the obstacle margin, at most what reaches the margin within a
/// setpoint's lifetime outside it (for a drone as fast as `max_speed`, only where that can
/// bind). `None` when the drone must hover: outside the arena, inside an obstacle, or on a
/// sample.
fn standoff(arena: &Arena, rules: &Rules, p: Arena3, max_speed: f64) -> Option<Vec<Half>> {
    let (lo, hi) = (arena.boundary.min / 1000.0, arena.boundary.max / 1000.0);
    if !((lo.x..=hi.x).contains(&p.x) && (lo.y..=hi.y).contains(&p.y)) {
        return None;
    }
    let at = p.plane_mm();
    if arena.obstacles.iter().any(|o| o.contains(at)) {
        return None;
    }
    let mut n: Vec<Half> = geofence(arena, rules, p)
        .into_iter()
        .map(|w| (w, 0.0))
        .collect();
    let margin = rules.safety.obstacle_margin_m;
    let lifetime = SETPOINT_LIFETIME_PERIODS / rules.rate_hz;
    if margin > 0.0 {
        let reach = if lifetime > 0.0 {
            max_speed * lifetime
        } else {
            0.0
        };
        let (k, d_mm) = arena.nearest_sample(at);
        let near = |_: &_| d_mm < (margin + reach) * 1000.0;
        if let Some(q) = arena.samples().get(k).filter(near) {
            let t = [q.x / 1000.0 - p.x, q.y / 1000.0 - p.y];
            let d = norm(t);
            if d < SAME_SPOT_M {
                return None;
            }
            let c = if d < margin || lifetime <= 0.0 {
                0.0
            } else {
                (d - margin) / lifetime
            };
            n.push(([t[0] / d, t[1] / d], c));
        }
    }
    Some(n)
}

/// `v` projected onto {w : w·n ≤ c for every (n, c) in `halves`} (the nearest such
/// velocity), then the geofence applied literally, then checked: `None` if anything still
/// fails.
fn constrain(v: V2, halves: &[Half], fence: &[V2]) -> Option<V2> {
    let speed = norm(v);
    let tol = 1e-12 * speed.max(1.0);
    let ok = |w: V2, tol: f64| halves.iter().all(|(n, c)| dot(w, *n) <= c + tol);
    let mut w = v;
    if !ok(v, tol) {
        // The set is a convex polygon holding zero (every c ≥ 0): its nearest point to v
        // is zero, the projection onto one constraint line, or where two lines meet. Try
        // each; keep the nearest that satisfies every constraint.
        w = [0.0; 2];
        let dist = |c: V2| (c[0] - v[0]).powi(2) + (c[1] - v[1]).powi(2);
        let mut best = speed * speed;
        let mut try_point = |c: V2, w: &mut V2| {
            if c.iter().all(|x| x.is_finite()) && dist(c) < best && ok(c, tol) {
                best = dist(c);
                *w = c;
            }
        };
        for (k, (n, c)) in halves.iter().enumerate() {
            let a = dot(v, *n) - c;
            try_point([v[0] - a * n[0], v[1] - a * n[1]], &mut w);
            for (m, c2) in &halves[k + 1..] {
                let det = n[0] * m[1] - n[1] * m[0];
                if det.abs() > 1e-9 {
                    let x = (c * m[1] - c2 * n[1]) / det;
                    let y = (n[0] * c2 - m[0] * c) / det;
                    try_point([x, y], &mut w);
                }
            }
        }
    }
    // The geofence, last and literally: no outward component at all.
    for n in fence {
        if n[0] * w[0] > 0.0 {
            w[0] = 0.0;
        }
        if n[1] * w[1] > 0.0 {
            w[1] = 0.0;
        }
    }
    let s = norm(w);
    if s > speed {
        w = [w[0] * speed / s, w[1] * speed / s];
    }
    let fenced = fence
        .iter()
        .all(|n| n[0] * w[0] <= 0.0 && n[1] * w[1] <= 0.0);
    (ok(w, 4.0 * tol) && fenced && norm(w) <= speed && w.iter().all(|x| x.is_finite())).then_some(w)
}

/// `[safety]`'s defaults for the distances the filter keeps (m), which the gateway's config
/// also defaults to.
pub mod defaults {
    pub fn geofence_margin_m() -> f64 {
        0.15
    }
    /// The core's 0.2 m teammate collision distance plus a braking distance.
    pub fn min_separation_m() -> f64 {
        0.25
    }
    /// Below the 0.2 m capture radius, or no pursuer could ever capture.
    pub fn evader_separation_m() -> f64 {
        0.12
    }
    /// The core's 0.1 m obstacle collision distance plus a braking distance.
    pub fn obstacle_margin_m() -> f64 {
        0.15
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_geofence_removes_outward_motion_and_close_drones_hover() {
        let arena = Arena::training();
        let cfg = Rules::team(3);
        let positions = [
            Some(Arena3::new(0.05, 2.0, 0.5)), // inside the margin at the west wall
            Some(Arena3::new(1.8, 2.0, 0.5)),
            Some(Arena3::new(1.9, 2.0, 0.5)), // 0.1 m from the previous one
            Some(Arena3::new(4.0, 2.0, 0.5)), // outside the arena
        ];
        let mut sp = [
            Arena3::new(-0.2, 0.1, 0.0),
            Arena3::new(0.3, 0.0, 0.0),
            Arena3::new(0.0, 0.3, 0.0),
            Arena3::new(0.3, 0.0, 0.0),
        ];
        let mut hover = [false; 4];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert_eq!(
            sp[0],
            Arena3::new(0.0, 0.1, 0.0),
            "westward component removed, northward kept"
        );
        assert_eq!(hover, [false, true, true, true]);
        assert_eq!(
            sp[1..],
            [Arena3::default(); 3],
            "hovering means a zero setpoint"
        );
    }

    /// On the ground in the training arena's evader start region, clear of every wall and
    /// obstacle: a drone that takes no part.
    fn aside(k: usize) -> Option<Arena3> {
        Some(Arena3::new(0.5 + 0.3 * k as f64, 4.6, 0.0))
    }

    #[test]
    fn no_setpoint_leads_towards_an_obstacle_inside_the_margin() {
        let arena = Arena::training();
        let cfg = Rules::team(3);
        // Beside an obstacle's corner sample (outside it), well inside the arena.
        let q = arena.samples()[arena.samples().len() - 1] / 1000.0;
        let p = Arena3::new(q.x - 0.06, q.y - 0.05, 0.5);
        let (k, d) = arena.nearest_sample(p.plane_mm());
        assert!(d < cfg.safety.obstacle_margin_m * 1000.0);
        let near = arena.samples()[k] / 1000.0;
        let (tx, ty) = (near.x - p.x, near.y - p.y);
        let positions = [Some(p), aside(0), aside(1), aside(2)];
        // Straight at it: stopped. Away from it: untouched.
        let mut sp = [
            Arena3::new(tx * 3.0, ty * 3.0, 0.0),
            Arena3::default(),
            Arena3::default(),
            Arena3::default(),
        ];
        let mut hover = [false; 4];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert!(sp[0].x * tx + sp[0].y * ty <= 1e-12, "{:?}", sp[0]);
        let away = Arena3::new(-tx * 3.0, -ty * 3.0, 0.0);
        sp[0] = away;
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert_eq!(sp[0], away);
        assert_eq!(hover, [false; 4]);
    }

    /// Issue 22, reproduction 7: with ticks 0.7 s late, a pursuer 0.150 m from an obstacle
    /// got a setpoint straight at it and was 0.058 m away a step later. Just outside the
    /// margin, the setpoint towards the nearest sample is now slow enough that over its
    /// whole lifetime (until the watchdog hovers it) the drone stays outside the margin.
    #[test]
    fn regression_a_setpoint_that_runs_until_the_watchdog_stays_outside_the_margin() {
        let arena = Arena::training();
        let cfg = Rules::team(3);
        let margin = cfg.safety.obstacle_margin_m;
        let q = arena.samples()[arena.samples().len() - 1] / 1000.0;
        let lifetime = SETPOINT_LIFETIME_PERIODS / cfg.rate_hz;
        for gap in [0.001, 0.02, 0.05, 0.1] {
            // Outside the obstacle's corner sample, `margin + gap` from it.
            let r = (margin + gap) / 2f64.sqrt();
            let p = Arena3::new(q.x - r, q.y - r, 0.5);
            let (k, d) = arena.nearest_sample(p.plane_mm());
            assert!(d >= margin * 1000.0, "{d} mm");
            let near = arena.samples()[k] / 1000.0;
            let t = [near.x - p.x, near.y - p.y];
            let u = [t[0] / norm(t), t[1] / norm(t)];
            let at = cfg.pursuer_speed_mps;
            let mut sp = [
                Arena3::new(u[0] * at, u[1] * at, 0.0),
                Arena3::default(),
                Arena3::default(),
                Arena3::default(),
            ];
            let mut hover = [false; 4];
            let positions = [Some(p), aside(0), aside(1), aside(2)];
            safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
            assert!(!hover[0]);
            let end = [p.x + sp[0].x * lifetime, p.y + sp[0].y * lifetime];
            let left = (end[0] - near.x).hypot(end[1] - near.y);
            assert!(
                left >= margin - 1e-9,
                "gap {gap}: {:?} for {lifetime} s ends {left:.3} m from the sample",
                sp[0]
            );
            // It still closes, as fast as that allows: the pursuit is slowed, not stopped.
            let towards = sp[0].x * u[0] + sp[0].y * u[1];
            assert!(
                (towards - (d / 1000.0 - margin) / lifetime).abs() < 1e-9,
                "{towards}"
            );
        }
    }

    #[test]
    fn a_pursuer_may_close_to_capture_range_but_not_onto_the_evader_or_a_teammate() {
        let arena = Arena::training();
        // p1, p2, p3 pursuers; the evader last.
        let cfg = Rules::team(3);
        // Somewhere clear of obstacles, so that only the drones matter.
        let (ox, oy) = (0..40)
            .flat_map(|i| (0..50).map(move |j| (0.1 * i as f64, 0.1 * j as f64)))
            .find(|&(x, y)| {
                (0..=3).all(|k| {
                    let p = Arena3::new(x + 0.1 * k as f64, y, 0.5).plane_mm();
                    arena.is_free(p) && arena.nearest_sample(p).1 > 500.0
                })
            })
            .expect("a clear spot");
        let at = |x: f64, y: f64| Some(Arena3::new(ox + x - 1.5, oy + y - 2.5, 0.5));
        // The pursuers not in play stand on the ground, far away.
        let east = Arena3::new(0.3, 0.0, 0.0);
        // 0.18 m from a hovering evader: inside the 0.2 m capture radius is allowed.
        let positions = [at(1.62, 2.5), aside(0), aside(1), at(1.8, 2.5)];
        let mut sp = [east, east, east, Arena3::default()];
        let mut hover = [false; 4];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert_eq!(sp[0], east);
        // 0.1 m away: no further.
        let positions = [at(1.7, 2.5), aside(0), aside(1), at(1.8, 2.5)];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert!(sp[0].x.abs() < 1e-12, "{:?}", sp[0]);
        // 0.18 m away but closing at 0.9 m/s: the next period would end inside 0.12 m.
        let positions = [at(1.62, 2.5), aside(0), aside(1), at(1.8, 2.5)];
        let mut sp = [east, east, east, Arena3::new(-0.6, 0.0, 0.0)];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert!(sp[0].x.abs() < 1e-12, "{sp:?}");
        assert!(
            sp[3].x.abs() < 1e-12,
            "the evader may not close in either: {sp:?}"
        );
        // Two pursuers 0.2 m apart may not close in, but may part.
        let positions = [at(1.6, 2.5), at(1.8, 2.5), aside(0), aside(1)];
        let mut sp = [east, east, east, Arena3::default()];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert!(sp[0].x.abs() < 1e-12, "{:?}", sp[0]);
        assert_eq!(sp[1], east);
        assert_eq!(hover, [false; 4]);
    }

    /// Issue 11: a NaN pose made every comparison false, and the geofence and separation
    /// were skipped for everyone.
    #[test]
    fn regression_a_nan_pose_hovers_every_drone_instead_of_skipping_the_checks() {
        let arena = Arena::training();
        let cfg = Rules::team(3);
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            for k in 0..3 {
                let mut p = Arena3::new(0.05, 2.0, 0.5);
                match k {
                    0 => p.x = bad,
                    1 => p.y = bad,
                    _ => p.z = bad,
                }
                let positions = [
                    Some(p),
                    Some(Arena3::new(1.8, 2.0, 0.5)),
                    Some(Arena3::new(2.0, 2.0, 0.5)),
                    Some(Arena3::new(3.0, 3.0, 0.5)),
                ];
                let mut sp = [Arena3::new(-0.3, 0.1, 0.0); 4];
                let mut hover = [false; 4];
                safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
                assert_eq!(hover, [true; 4], "{p:?}");
                assert_eq!(sp, [Arena3::default(); 4], "{p:?}");
            }
        }
        // A missing pose is no better: nobody knows where that drone is.
        let positions = [Some(Arena3::new(1.0, 2.0, 0.5)), None, None, None];
        let mut sp = [Arena3::new(0.3, 0.0, 0.0); 4];
        let mut hover = [false; 4];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert_eq!((hover, sp), ([true; 4], [Arena3::default(); 4]));
    }

    #[test]
    fn a_setpoint_that_is_not_finite_hovers_that_drone_only() {
        let arena = Arena::training();
        let cfg = Rules::team(3);
        let positions = [
            Some(Arena3::new(0.5, 0.5, 0.5)),
            Some(Arena3::new(1.5, 0.5, 0.5)),
            Some(Arena3::new(2.5, 0.5, 0.5)),
            Some(Arena3::new(1.0, 4.5, 0.5)),
        ];
        let north = Arena3::new(0.0, 0.3, 0.0);
        let mut sp = [
            Arena3::new(f64::NAN, 0.1, 0.0),
            north,
            Arena3::new(0.0, 0.0, f64::INFINITY),
            north,
        ];
        let mut hover = [false; 4];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert_eq!(hover, [true, false, true, false]);
        assert_eq!(sp, [Arena3::default(), north, Arena3::default(), north]);
    }

    /// Issue 11: separation ran after the geofence, and removing the approach towards a
    /// teammate could add outward motion inside the margin.
    #[test]
    fn regression_separation_cannot_push_a_drone_out_through_the_geofence_margin() {
        let arena = Arena::training();
        let cfg = Rules::team(3);
        // p1 in the west band, p2 0.2 m away to its north-east, p1 heading north-west.
        let p1 = Arena3::new(0.1, 2.0, 0.5);
        let p2 = Arena3::new(0.1 + 0.12, 2.0 + 0.16, 0.5);
        let positions = [Some(p1), Some(p2), aside(0), aside(1)];
        let mut sp = [
            Arena3::new(-0.2, 0.22, 0.0),
            Arena3::default(),
            Arena3::default(),
            Arena3::default(),
        ];
        let mut hover = [false; 4];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert!(
            sp[0].x >= 0.0,
            "outward through the west margin: {:?}",
            sp[0]
        );
        let towards = sp[0].x * 0.6 + sp[0].y * 0.8;
        assert!(towards <= 1e-12, "towards the teammate: {:?}", sp[0]);
        assert!(!hover[0]);
    }

    /// Found while reasoning about the order: the obstacle standoff also ran after the
    /// geofence, and an obstacle near a wall could bend the setpoint out through it.
    #[test]
    fn regression_the_obstacle_standoff_cannot_lead_out_through_the_geofence_margin() {
        use crate::arena::{Rect, Shape, Spawn, BOUNDARY_SPACING_MM, OBSTACLE_SPACING_MM};
        use crate::geom::Vec2;
        let rect = |x1, y1, x2, y2| Rect {
            min: Vec2::new(x1, y1),
            max: Vec2::new(x2, y2),
        };
        // The training boundary, and a post 0.2 m from the west wall.
        let arena = Arena::new(
            "post by the wall",
            rect(0.0, 0.0, 3600.0, 5000.0),
            BOUNDARY_SPACING_MM,
            vec![Shape::Rect(rect(200.0, 2000.0, 400.0, 2100.0))],
            OBSTACLE_SPACING_MM,
            Spawn::default(),
        );
        let cfg = Rules::team(3);
        // In the west band, the post's corner sample to the north-east.
        let p = Arena3::new(0.14, 1.95, 0.5);
        let (k, d) = arena.nearest_sample(p.plane_mm());
        assert!(d < cfg.safety.obstacle_margin_m * 1000.0);
        let q = arena.samples()[k] / 1000.0;
        let t = [q.x - p.x, q.y - p.y];
        assert!(
            t[0] > 0.0 && t[1] > 0.0,
            "the nearest sample is north-east: {t:?}"
        );
        // Heading north-west. Geofence then standoff gave (0, 0.2) and then (-0.1, 0.12).
        let positions = [Some(p), aside(0), aside(1), aside(2)];
        let mut sp = [Arena3::default(); 4];
        sp[0] = Arena3::new(-0.3, 0.2, 0.0);
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut [false; 4]);
        assert!(
            sp[0].x >= 0.0,
            "outward through the west margin: {:?}",
            sp[0]
        );
        assert!(sp[0].x * t[0] + sp[0].y * t[1] <= 1e-12, "{:?}", sp[0]);
    }

    #[test]
    fn drones_inside_an_obstacle_at_one_spot_or_unknown_to_the_config_hover() {
        let arena = Arena::training();
        let mut cfg = Rules::team(3);
        let inside = arena.obstacles[0];
        let crate::arena::Shape::Rect(r) = inside else {
            panic!("the training obstacles are rectangles")
        };
        let c = (r.min + r.max) / 2000.0;
        let positions = [
            Some(Arena3::new(c.x, c.y, 0.5)), // inside an obstacle
            Some(Arena3::new(1.0, 3.0, 0.5)),
            Some(Arena3::new(1.0, 3.0, 0.5)), // on top of the previous one (in the plane)
            Some(Arena3::new(3.0, 3.0, 0.5)),
        ];
        let mut sp = [Arena3::new(0.1, 0.1, 0.0); 4];
        let mut hover = [false; 4];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert_eq!(hover, [true, true, true, false]);
        // A drone past the end of the config's list: its role and speed are unknown.
        cfg.roles.truncate(3);
        let mut sp = [Arena3::new(0.1, 0.1, 0.0); 4];
        let mut hover = [false; 4];
        let positions = [
            Some(Arena3::new(0.5, 3.0, 0.5)),
            Some(Arena3::new(1.5, 3.0, 0.5)),
            Some(Arena3::new(2.5, 3.0, 0.5)),
            Some(Arena3::new(3.0, 4.5, 0.5)),
        ];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert_eq!(hover, [false, false, false, true]);
    }

    #[test]
    fn slices_of_different_lengths_or_an_unusable_config_hover_everyone_without_a_panic() {
        let arena = Arena::training();
        let cfg = Rules::team(3);
        let positions = [Some(Arena3::new(1.0, 3.0, 0.5)); 3];
        let mut sp = [Arena3::new(0.1, 0.0, 0.0); 4];
        let mut hover = [false; 4];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert_eq!((hover, sp), ([true; 4], [Arena3::default(); 4]));
        let mut sp = [Arena3::new(0.1, 0.0, 0.0); 3];
        let mut hover = [false; 2];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert_eq!((hover, sp), ([true; 2], [Arena3::default(); 3]));
        for broken in [f64::NAN, -0.1, f64::INFINITY] {
            let mut c = cfg.clone();
            c.safety.geofence_margin_m = broken;
            let positions = [Some(Arena3::new(1.0, 3.0, 0.5)); 4];
            let mut sp = [Arena3::new(0.1, 0.0, 0.0); 4];
            let mut hover = [false; 4];
            safety_filter(&arena, &c, &positions, &mut sp, &mut hover);
            assert_eq!((hover, sp), ([true; 4], [Arena3::default(); 4]), "{broken}");
        }
    }

    #[test]
    fn setpoints_are_capped_at_the_roles_configured_speed() {
        let arena = Arena::training();
        let cfg = Rules::team(3);
        let positions = [
            Some(Arena3::new(0.5, 3.0, 0.5)),
            Some(Arena3::new(1.5, 3.0, 0.5)),
            Some(Arena3::new(2.5, 3.0, 0.5)),
            Some(Arena3::new(3.0, 4.5, 0.5)),
        ];
        let fast = Arena3::new(3.0, 4.0, 0.0); // 5 m/s
        let mut sp = [fast; 4];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut [false; 4]);
        for (i, v) in sp.iter().enumerate() {
            let max = if i < 3 {
                cfg.pursuer_speed_mps
            } else {
                cfg.evader_speed_mps
            };
            assert!((v.x.hypot(v.y) - max).abs() < 1e-12, "{i}: {v:?}");
            assert!(
                (v.x * 4.0 - v.y * 3.0).abs() < 1e-12,
                "same direction: {v:?}"
            );
        }
    }
}

/// Property tests: thousands of random states in and around every built-in arena, with
/// NaN and infinities among the poses and setpoints, and each guarantee of the module
/// header checked on every output. A failure is a bug in the filter: fix it and keep the
/// case as a named unit test above.
#[cfg(test)]
mod properties {
    use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
    use std::sync::OnceLock;

    use proptest::prelude::*;
    use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};

    use super::*;

    /// Cases per property (each takes microseconds).
    const CASES: u32 = 3000;
    /// Rounding allowance on a component (m/s); the filter's own is ~1e-12.
    const TOL: f64 = 1e-9;

    fn arenas() -> &'static [Arena] {
        static A: OnceLock<Vec<Arena>> = OnceLock::new();
        A.get_or_init(|| {
            std::iter::once(Arena::training())
                .chain(Arena::builtin_names().map(|n| Arena::load(n).expect("built-in arena")))
                .collect()
        })
    }

    fn base_config() -> &'static Rules {
        static C: OnceLock<Rules> = OnceLock::new();
        C.get_or_init(|| Rules::team(3))
    }

    /// Where a drone is, relative to things that matter to the filter.
    #[derive(Debug, Clone)]
    enum Place {
        /// Fractions of the arena's width and length, a little beyond it on every side.
        Anywhere(f64, f64),
        /// Near an arena sample (index wrapped): angle, distance (m).
        NearSample(usize, f64, f64),
        /// Near an earlier drone (index wrapped): angle, distance (m).
        NearDrone(usize, f64, f64),
        /// Near a wall (W, E, S, N): fraction along it, depth inside (m; < 0 is outside).
        NearWall(u8, f64, f64),
        Missing,
        /// Component 0–2 set to NaN, +∞ or −∞ (0–2).
        NonFinite(u8, u8),
    }

    #[derive(Debug, Clone)]
    enum Velocity {
        /// Angle, speed (m/s).
        Polar(f64, f64),
        Zero,
        /// Angle, log10 of the speed.
        Huge(f64, f64),
        NonFinite(u8, u8),
    }

    #[derive(Debug, Clone)]
    struct Drone {
        role: Role,
        place: Place,
        z: f64,
        velocity: Velocity,
        vz: f64,
        hover: bool,
    }

    #[derive(Debug, Clone)]
    struct Recipe {
        arena: usize,
        drones: Vec<Drone>,
        /// Geofence, teammate, evader and obstacle distances (m); `None`: the built-in's.
        safety: Option<[f64; 4]>,
        rate_hz: f64,
        /// Pursuer and evader speeds (m/s); `None`: the built-in's.
        speeds: Option<(f64, f64)>,
    }

    fn bad(k: u8) -> f64 {
        [f64::NAN, f64::INFINITY, f64::NEG_INFINITY][k as usize % 3]
    }

    fn with_bad(mut v: Arena3, c: u8, k: u8) -> Arena3 {
        match c % 3 {
            0 => v.x = bad(k),
            1 => v.y = bad(k),
            _ => v.z = bad(k),
        }
        v
    }

    fn drone() -> impl Strategy<Value = Drone> {
        use std::f64::consts::TAU;
        let role = prop_oneof![
            5 => Just(Role::Pursuer),
            2 => Just(Role::Evader),
            1 => Just(Role::EvaderTracked),
        ];
        let place = prop_oneof![
            20 => (-0.1..1.1f64, -0.1..1.1f64).prop_map(|(a, b)| Place::Anywhere(a, b)),
            20 => (any::<usize>(), 0.0..TAU, 0.0..0.3f64)
                .prop_map(|(k, a, r)| Place::NearSample(k, a, r)),
            30 => (any::<usize>(), 0.0..TAU, 0.0..0.45f64)
                .prop_map(|(k, a, r)| Place::NearDrone(k, a, r)),
            20 => (0..4u8, 0.0..1.0f64, -0.05..0.3f64)
                .prop_map(|(w, f, d)| Place::NearWall(w, f, d)),
            1 => Just(Place::Missing),
            1 => (0..3u8, 0..3u8).prop_map(|(c, k)| Place::NonFinite(c, k)),
        ];
        let z =
            prop_oneof![3 => Just(0.5), 1 => Just(0.0), 1 => Just(AIRBORNE_Z_M), 2 => 0.0..1.5f64];
        let velocity = prop_oneof![
            40 => (0.0..TAU, 0.0..1.2f64).prop_map(|(a, s)| Velocity::Polar(a, s)),
            2 => Just(Velocity::Zero),
            2 => (0.0..TAU, 1.0..300.0f64).prop_map(|(a, e)| Velocity::Huge(a, e)),
            1 => (0..3u8, 0..3u8).prop_map(|(c, k)| Velocity::NonFinite(c, k)),
        ];
        let vz = prop_oneof![4 => Just(0.0), 1 => -1.0..1.0f64];
        (role, place, z, velocity, vz, prop::bool::weighted(0.1)).prop_map(
            |(role, place, z, velocity, vz, hover)| Drone {
                role,
                place,
                z,
                velocity,
                vz,
                hover,
            },
        )
    }

    fn recipe() -> impl Strategy<Value = Recipe> {
        let safety = prop_oneof![
            1 => Just(None),
            1 => (0.0..0.4f64, 0.0..0.5f64, 0.0..0.2f64, prop_oneof![Just(0.0), 0.0..0.3f64])
                .prop_map(|(g, m, e, o)| Some([g, m, e, o])),
        ];
        let speeds = prop_oneof![
            1 => Just(None),
            1 => (0.05..1.5f64, 0.05..2.0f64).prop_map(Some),
        ];
        (
            0..arenas().len(),
            prop::collection::vec(drone(), 2..=8),
            safety,
            prop_oneof![Just(10.0), 1.0..50.0f64],
            speeds,
        )
            .prop_map(|(arena, drones, safety, rate_hz, speeds)| Recipe {
                arena,
                drones,
                safety,
                rate_hz,
                speeds,
            })
    }

    /// One filter call: its inputs and what it returned.
    struct Case {
        arena: &'static Arena,
        cfg: Rules,
        positions: Vec<Option<Arena3>>,
        input: Vec<Arena3>,
        hover_in: Vec<bool>,
        out: Vec<Arena3>,
        hover: Vec<bool>,
    }

    fn run(r: &Recipe) -> Case {
        let arena = &arenas()[r.arena % arenas().len()];
        let (lo, hi) = (arena.boundary.min / 1000.0, arena.boundary.max / 1000.0);
        let centre = Arena3::new((lo.x + hi.x) / 2.0, (lo.y + hi.y) / 2.0, 0.5);
        let mut positions: Vec<Option<Arena3>> = Vec::new();
        for (i, d) in r.drones.iter().enumerate() {
            let at = |x: f64, y: f64| Some(Arena3::new(x, y, d.z));
            let p = match d.place {
                Place::Anywhere(a, b) => at(lo.x + a * (hi.x - lo.x), lo.y + b * (hi.y - lo.y)),
                Place::NearSample(k, a, dist) => {
                    let q = arena.samples()[k % arena.samples().len()] / 1000.0;
                    at(q.x + dist * a.cos(), q.y + dist * a.sin())
                }
                Place::NearDrone(k, a, dist) => {
                    let o = (i > 0)
                        .then(|| positions[k % i])
                        .flatten()
                        .filter(finite)
                        .unwrap_or(centre);
                    at(o.x + dist * a.cos(), o.y + dist * a.sin())
                }
                Place::NearWall(w, f, depth) => match w {
                    0 => at(lo.x + depth, lo.y + f * (hi.y - lo.y)),
                    1 => at(hi.x - depth, lo.y + f * (hi.y - lo.y)),
                    2 => at(lo.x + f * (hi.x - lo.x), lo.y + depth),
                    _ => at(lo.x + f * (hi.x - lo.x), hi.y - depth),
                },
                Place::Missing => None,
                Place::NonFinite(c, k) => Some(with_bad(centre, c, k)),
            };
            positions.push(p);
        }
        let input: Vec<Arena3> = r
            .drones
            .iter()
            .map(|d| match d.velocity {
                Velocity::Polar(a, s) => Arena3::new(s * a.cos(), s * a.sin(), d.vz),
                Velocity::Zero => Arena3::new(0.0, 0.0, d.vz),
                Velocity::Huge(a, e) => {
                    let s = 10f64.powf(e);
                    Arena3::new(s * a.cos(), s * a.sin(), d.vz)
                }
                Velocity::NonFinite(c, k) => with_bad(Arena3::new(0.2, -0.1, 0.0), c, k),
            })
            .collect();
        let mut cfg = base_config().clone();
        cfg.roles = r.drones.iter().map(|d| d.role).collect();
        if let Some([g, m, e, o]) = r.safety {
            cfg.safety.geofence_margin_m = g;
            cfg.safety.min_separation_m = m;
            cfg.safety.evader_separation_m = e;
            cfg.safety.obstacle_margin_m = o;
        }
        cfg.rate_hz = r.rate_hz;
        if let Some((p, e)) = r.speeds {
            cfg.pursuer_speed_mps = p;
            cfg.evader_speed_mps = e;
        }
        let hover_in: Vec<bool> = r.drones.iter().map(|d| d.hover).collect();
        let mut out = input.clone();
        let mut hover = hover_in.clone();
        safety_filter(arena, &cfg, &positions, &mut out, &mut hover);
        Case {
            arena,
            cfg,
            positions,
            input,
            hover_in,
            out,
            hover,
        }
    }

    impl Case {
        /// Every position, if all are known and finite.
        fn known(&self) -> Option<Vec<Arena3>> {
            self.positions.iter().map(|p| p.filter(finite)).collect()
        }
        fn max_speed(&self, i: usize) -> f64 {
            match self.cfg.roles[i] {
                Role::Pursuer => self.cfg.pursuer_speed_mps,
                _ => self.cfg.evader_speed_mps,
            }
        }
        fn xy(v: Arena3) -> V2 {
            [v.x, v.y]
        }
        /// The separation, and whether the look-ahead applies, as the module header
        /// defines them.
        fn separation(&self, i: usize, j: usize) -> (f64, bool) {
            let pursuer = |k: usize| self.cfg.roles[k] == Role::Pursuer;
            if pursuer(i) != pursuer(j) {
                (self.cfg.safety.evader_separation_m, true)
            } else {
                (self.cfg.safety.min_separation_m, false)
            }
        }
        /// Airborne pairs: (i, j, plane distance, unit direction i → j).
        fn pairs(&self, pos: &[Arena3]) -> Vec<(usize, usize, f64, V2)> {
            let mut v = Vec::new();
            for i in 0..pos.len() {
                for j in i + 1..pos.len() {
                    let (a, b) = (pos[i], pos[j]);
                    if a.z > AIRBORNE_Z_M && b.z > AIRBORNE_Z_M {
                        let t = [b.x - a.x, b.y - a.y];
                        let d = norm(t);
                        v.push((i, j, d, [t[0] / d, t[1] / d]));
                    }
                }
            }
            v
        }
        fn bands(&self, p: Arena3) -> [bool; 4] {
            let m = self.cfg.safety.geofence_margin_m;
            let (lo, hi) = (
                self.arena.boundary.min / 1000.0,
                self.arena.boundary.max / 1000.0,
            );
            [
                p.x < lo.x + m,
                p.x > hi.x - m,
                p.y < lo.y + m,
                p.y > hi.y - m,
            ]
        }
        fn outside(&self, p: Arena3) -> bool {
            let (lo, hi) = (
                self.arena.boundary.min / 1000.0,
                self.arena.boundary.max / 1000.0,
            );
            !((lo.x..=hi.x).contains(&p.x) && (lo.y..=hi.y).contains(&p.y))
        }
        fn in_obstacle(&self, p: Arena3) -> bool {
            self.arena
                .obstacles
                .iter()
                .any(|o| o.contains(p.plane_mm()))
        }
        /// The direction (not unit) to the nearest sample, if inside the obstacle margin.
        fn near_sample(&self, p: Arena3) -> Option<V2> {
            let margin = self.cfg.safety.obstacle_margin_m;
            let (k, d) = self.arena.nearest_sample(p.plane_mm());
            (margin > 0.0 && d < margin * 1000.0).then(|| {
                let q = self.arena.samples()[k] / 1000.0;
                [q.x - p.x, q.y - p.y]
            })
        }
    }

    impl Case {
        /// Whether drone `i`'s input, held for a setpoint's lifetime, would end inside the
        /// obstacle margin of the nearest sample (from outside it).
        fn approaching_the_margin(&self, p: Arena3, i: usize) -> bool {
            let margin = self.cfg.safety.obstacle_margin_m;
            let lifetime = SETPOINT_LIFETIME_PERIODS / self.cfg.rate_hz;
            let (k, d) = self.arena.nearest_sample(p.plane_mm());
            if margin <= 0.0 || d < margin * 1000.0 {
                return false;
            }
            let q = self.arena.samples()[k] / 1000.0;
            let v = cap(Case::xy(self.input[i]), self.max_speed(i));
            let u = [(q.x - p.x) * 1000.0 / d, (q.y - p.y) * 1000.0 / d];
            dot(v, u) > (d / 1000.0 - margin) / lifetime
        }
    }

    /// Always: finite outputs; a hover is kept and means a zero setpoint.
    fn outputs_are_finite_and_hovers_are_still(c: &Case) -> Result<(), TestCaseError> {
        for i in 0..c.out.len() {
            prop_assert!(finite(&c.out[i]), "drone {i}: {:?}", c.out[i]);
            prop_assert!(!c.hover_in[i] || c.hover[i], "drone {i}: hover dropped");
            prop_assert!(
                !c.hover[i] || c.out[i] == Arena3::default(),
                "drone {i} hovers with {:?}",
                c.out[i]
            );
        }
        Ok(())
    }

    /// (4) A missing or non-finite pose anywhere: everyone hovers. A non-finite setpoint:
    /// that drone hovers.
    fn bad_input_hovers(c: &Case) -> Result<(), TestCaseError> {
        if c.known().is_none() {
            prop_assert!(c.hover.iter().all(|&h| h), "{:?}", c.hover);
            prop_assert!(c.out.iter().all(|v| *v == Arena3::default()));
        }
        for i in 0..c.out.len() {
            if !finite(&c.input[i]) {
                prop_assert!(c.hover[i] && c.out[i] == Arena3::default(), "drone {i}");
            }
        }
        Ok(())
    }

    /// (3) Never faster than the input, nor than the role's configured speed.
    fn never_faster(c: &Case) -> Result<(), TestCaseError> {
        for i in 0..c.out.len() {
            let (o, v) = (Case::xy(c.out[i]), Case::xy(c.input[i]));
            if finite(&c.input[i]) {
                prop_assert!(norm(o) <= norm(v), "drone {i}: {o:?} from {v:?}");
                prop_assert!(c.out[i].z == c.input[i].z || c.hover[i], "drone {i}");
                prop_assert!(c.out[i].norm() <= c.input[i].norm(), "drone {i}");
            }
            let max = c.max_speed(i);
            prop_assert!(
                norm(o) <= max * (1.0 + 1e-12),
                "drone {i}: {} m/s over {max}",
                norm(o)
            );
        }
        Ok(())
    }

    /// (1) Outside the arena: hover. In a wall's margin band: no component out through it.
    fn nothing_leads_out_of_the_geofence(c: &Case) -> Result<(), TestCaseError> {
        let Some(pos) = c.known() else { return Ok(()) };
        for (i, &p) in pos.iter().enumerate() {
            let o = c.out[i];
            if c.outside(p) {
                prop_assert!(c.hover[i], "drone {i} outside at {p:?}");
                continue;
            }
            let [w, e, s, n] = c.bands(p);
            prop_assert!(!w || o.x >= 0.0, "drone {i} at {p:?}: {o:?} out west");
            prop_assert!(!e || o.x <= 0.0, "drone {i} at {p:?}: {o:?} out east");
            prop_assert!(!s || o.y >= 0.0, "drone {i} at {p:?}: {o:?} out south");
            prop_assert!(!n || o.y <= 0.0, "drone {i} at {p:?}: {o:?} out north");
        }
        Ok(())
    }

    /// (5) Inside an obstacle: hover. Within the obstacle margin of the nearest sample: no
    /// component towards it.
    fn nothing_leads_towards_an_obstacle(c: &Case) -> Result<(), TestCaseError> {
        let Some(pos) = c.known() else { return Ok(()) };
        for (i, &p) in pos.iter().enumerate() {
            if c.outside(p) {
                continue;
            }
            if c.in_obstacle(p) {
                prop_assert!(c.hover[i], "drone {i} inside an obstacle at {p:?}");
                continue;
            }
            if let Some(t) = c.near_sample(p) {
                let o = Case::xy(c.out[i]);
                prop_assert!(dot(o, t) <= TOL, "drone {i} at {p:?}: {o:?} towards {t:?}");
            }
        }
        Ok(())
    }

    /// (5) Outside the obstacle margin: held for a setpoint's whole lifetime (late ticks,
    /// then the watchdog), no output carries a drone into the margin of its nearest sample.
    fn no_stale_setpoint_reaches_the_obstacle_margin(c: &Case) -> Result<(), TestCaseError> {
        let Some(pos) = c.known() else { return Ok(()) };
        let margin = c.cfg.safety.obstacle_margin_m;
        let lifetime = SETPOINT_LIFETIME_PERIODS / c.cfg.rate_hz;
        for (i, &p) in pos.iter().enumerate() {
            if margin <= 0.0 || c.outside(p) || c.in_obstacle(p) || c.hover[i] {
                continue;
            }
            let (k, d) = c.arena.nearest_sample(p.plane_mm());
            if d < margin * 1000.0 {
                continue;
            }
            let q = c.arena.samples()[k] / 1000.0;
            let o = Case::xy(c.out[i]);
            let end = [p.x + o[0] * lifetime - q.x, p.y + o[1] * lifetime - q.y];
            prop_assert!(
                norm(end) >= margin - 1e-9,
                "drone {i} at {p:?}, {d:.1} mm from a sample: {o:?} for {lifetime} s ends \
                 {:.1} mm from it, inside the {margin} m margin",
                norm(end) * 1000.0
            );
        }
        Ok(())
    }

    /// (2) Two airborne drones inside their separation: neither moves towards the other
    /// (so the distance does not shrink), and inside half of it a pursuer hovers. A pursuer
    /// and the evader: if the outputs close at `c > 0`, then `d − c / rate_hz ≥ sep`.
    fn nothing_closes_inside_the_separation(c: &Case) -> Result<(), TestCaseError> {
        let Some(pos) = c.known() else { return Ok(()) };
        let horizon = 1.0 / c.cfg.rate_hz;
        for (i, j, d, u) in c.pairs(&pos) {
            let (oi, oj) = (Case::xy(c.out[i]), Case::xy(c.out[j]));
            if d < SAME_SPOT_M {
                prop_assert!(c.hover[i] && c.hover[j], "{i} and {j} at one spot");
                continue;
            }
            let (sep, chase) = c.separation(i, j);
            if d < sep {
                prop_assert!(dot(oi, u) <= TOL, "{i} moves towards {j}: {oi:?}, d {d}");
                prop_assert!(dot(oj, u) >= -TOL, "{j} moves towards {i}: {oj:?}, d {d}");
            }
            if d < sep / 2.0 {
                for k in [i, j] {
                    let pursuer = c.cfg.roles[k] == Role::Pursuer;
                    prop_assert!(!pursuer || c.hover[k], "pursuer {k} inside half, d {d}");
                }
            }
            let closing = dot(oi, u) - dot(oj, u);
            let lifetime = SETPOINT_LIFETIME_PERIODS / c.cfg.rate_hz;
            if !chase && d >= sep && !c.hover[i] && !c.hover[j] {
                prop_assert!(
                    d - closing * lifetime >= sep - 1e-9,
                    "teammates {i} and {j} close at {closing} m/s from {d} m: inside {sep} m \
                     within a setpoint's lifetime"
                );
            }
            if chase && closing > TOL {
                prop_assert!(
                    d - closing * horizon >= sep,
                    "{i} and {j} close at {closing} m/s from {d} m, inside {sep} m next period"
                );
            }
        }
        Ok(())
    }

    /// (6) Liveness: a drone with nothing near it gets its setpoint through unchanged (but
    /// for the speed cap), so the properties above are not met by hovering everyone.
    fn a_free_drone_is_left_alone(c: &Case) -> Result<(), TestCaseError> {
        let Some(pos) = c.known() else { return Ok(()) };
        let horizon = 1.0 / c.cfg.rate_hz;
        for (i, &p) in pos.iter().enumerate() {
            let free = !c.hover_in[i]
                && finite(&c.input[i])
                && !c.outside(p)
                && !c.in_obstacle(p)
                && c.bands(p).iter().all(|b| !b)
                && c.near_sample(p).is_none()
                && !c.approaching_the_margin(p, i)
                && c.pairs(&pos).iter().all(|&(a, b, d, _)| {
                    let k = if a == i {
                        b
                    } else if b == i {
                        a
                    } else {
                        return true;
                    };
                    let (sep, chase) = c.separation(a, b);
                    let lifetime = SETPOINT_LIFETIME_PERIODS / c.cfg.rate_hz;
                    let reach = if chase {
                        (c.max_speed(i) + c.max_speed(k)) * horizon
                    } else {
                        2.0 * c.max_speed(i) * lifetime
                    };
                    d >= sep + reach
                });
            if free {
                let want = cap(Case::xy(c.input[i]), c.max_speed(i));
                prop_assert!(!c.hover[i], "free drone {i} at {p:?} hovers");
                prop_assert_eq!(Case::xy(c.out[i]), want, "free drone {}", i);
            }
        }
        Ok(())
    }

    fn config() -> Config {
        Config {
            cases: CASES,
            failure_persistence: None,
            ..Config::default()
        }
    }

    proptest! {
        #![proptest_config(config())]

        #[test]
        fn every_output_is_finite_and_every_hover_is_still(r in recipe()) {
            outputs_are_finite_and_hovers_are_still(&run(&r))?;
        }

        #[test]
        fn nan_and_infinite_input_hovers(r in recipe()) {
            bad_input_hovers(&run(&r))?;
        }

        #[test]
        fn no_output_is_faster_than_its_input_or_the_configured_speed(r in recipe()) {
            never_faster(&run(&r))?;
        }

        #[test]
        fn no_output_leads_out_through_the_geofence_margin(r in recipe()) {
            nothing_leads_out_of_the_geofence(&run(&r))?;
        }

        #[test]
        fn no_output_leads_towards_an_obstacle_inside_the_margin(r in recipe()) {
            nothing_leads_towards_an_obstacle(&run(&r))?;
        }

        #[test]
        fn no_output_held_past_late_ticks_reaches_the_obstacle_margin(r in recipe()) {
            no_stale_setpoint_reaches_the_obstacle_margin(&run(&r))?;
        }

        #[test]
        fn no_output_closes_on_another_drone_inside_the_separation(r in recipe()) {
            nothing_closes_inside_the_separation(&run(&r))?;
        }

        #[test]
        fn a_drone_with_nothing_near_keeps_its_setpoint(r in recipe()) {
            a_free_drone_is_left_alone(&run(&r))?;
        }
    }

    /// The random states reach every rule, and often: otherwise the properties above could
    /// pass without ever meeting the situations they are about. Counts over a fixed seed.
    #[test]
    fn the_random_states_reach_every_rule() {
        let cases = 2000;
        let names = [
            "unknown pose",
            "non-finite setpoint",
            "over the speed",
            "outward in a wall band",
            "towards an obstacle sample",
            "approaching inside the separation",
            "look-ahead beyond the separation",
            "two or more rules on one drone",
            "constrained but still moving",
            "approaching the obstacle margin too fast for late ticks",
        ];
        let counts: Vec<AtomicUsize> = names.iter().map(|_| AtomicUsize::new(0)).collect();
        let hit = |k: usize| counts[k].fetch_add(1, Relaxed);
        let mut runner = TestRunner::new_with_rng(
            Config {
                cases,
                failure_persistence: None,
                ..Config::default()
            },
            TestRng::deterministic_rng(RngAlgorithm::ChaCha),
        );
        runner
            .run(&recipe(), |r| {
                let c = run(&r);
                let mut seen = [false; 10];
                let Some(pos) = c.known() else {
                    hit(0);
                    return Ok(());
                };
                let horizon = 1.0 / c.cfg.rate_hz;
                let mut rules = vec![0usize; pos.len()];
                for (i, &p) in pos.iter().enumerate() {
                    let v = Case::xy(c.input[i]);
                    if !finite(&c.input[i]) {
                        seen[1] = true;
                        continue;
                    }
                    seen[2] |= norm(v) > c.max_speed(i);
                    if c.outside(p) || c.in_obstacle(p) || c.hover_in[i] {
                        continue;
                    }
                    let [w, e, s, n] = c.bands(p);
                    if (w && v[0] < 0.0)
                        || (e && v[0] > 0.0)
                        || (s && v[1] < 0.0)
                        || (n && v[1] > 0.0)
                    {
                        seen[3] = true;
                        rules[i] += 1;
                    }
                    if c.near_sample(p).is_some_and(|t| dot(v, t) > 0.0) {
                        seen[4] = true;
                        rules[i] += 1;
                    }
                    if c.approaching_the_margin(p, i) {
                        seen[9] = true;
                        rules[i] += 1;
                    }
                }
                for (i, j, d, u) in c.pairs(&pos) {
                    let (vi, vj) = (Case::xy(c.input[i]), Case::xy(c.input[j]));
                    let (sep, chase) = c.separation(i, j);
                    if d < sep && (dot(vi, u) > 0.0 || dot(vj, u) < 0.0) {
                        seen[5] = true;
                        rules[i] += 1;
                        rules[j] += 1;
                    }
                    let closing = dot(vi, u) - dot(vj, u);
                    if chase && d >= sep && closing > 0.0 && d - closing * horizon < sep {
                        seen[6] = true;
                    }
                }
                seen[7] = rules.iter().any(|&n| n >= 2);
                seen[8] = (0..pos.len()).any(|i| rules[i] > 0 && norm(Case::xy(c.out[i])) > 0.01);
                for (k, s) in seen.iter().enumerate() {
                    if *s {
                        hit(k);
                    }
                }
                Ok(())
            })
            .expect("the counting run has no assertions");
        let counts: Vec<usize> = counts.iter().map(|c| c.load(Relaxed)).collect();
        for (name, n) in names.iter().zip(&counts) {
            eprintln!("{name}: {n} of {cases} cases");
        }
        for (name, n) in names.iter().zip(&counts) {
            assert!(
                *n >= cases as usize / 50,
                "{name}: only {n} of {cases} cases"
            );
        }
    }
}
