//! The safety filter every setpoint passes before it reaches a link.
//!
//! Owns: the geofence, the obstacle standoff, the separation between drones. Must not
//! touch: links, the mission, the pursuit.

use super::config::{GatewayConfig, Role};
use crate::arena::Arena;
use crate::frames::Arena3;

/// Never lead a drone out of the geofence (the boundary shrunk by the margin): the outward
/// component is removed near it, and a drone already outside hovers. Never lead a drone
/// towards an obstacle inside the obstacle margin. Never let two airborne drones close in
/// on each other inside their minimum separation (pursuers among themselves, and a pursuer
/// and the evader); inside half of it, the pursuer hovers. `positions` and `setpoints`
/// follow `cfg.drones`.
pub fn safety_filter(
    arena: &Arena,
    cfg: &GatewayConfig,
    positions: &[Option<Arena3>],
    setpoints: &mut [Arena3],
    hover: &mut [bool],
) {
    let s = &cfg.safety;
    let m = s.geofence_margin_m;
    let (lo, hi) = (arena.boundary.min / 1000.0, arena.boundary.max / 1000.0);
    for (i, p) in positions.iter().enumerate() {
        let Some(p) = p else { continue };
        let v = &mut setpoints[i];
        if p.x < lo.x + m && v.x < 0.0 || p.x > hi.x - m && v.x > 0.0 {
            v.x = 0.0;
        }
        if p.y < lo.y + m && v.y < 0.0 || p.y > hi.y - m && v.y > 0.0 {
            v.y = 0.0;
        }
        if p.x < lo.x || p.x > hi.x || p.y < lo.y || p.y > hi.y {
            hover[i] = true;
        }
        if s.obstacle_margin_m > 0.0 && !arena.samples().is_empty() {
            let (k, d) = arena.nearest_sample(p.plane_mm());
            if d < s.obstacle_margin_m * 1000.0 {
                let q = arena.samples()[k] / 1000.0;
                remove_approach(v, q.x - p.x, q.y - p.y);
            }
        }
    }
    let role = |i: usize| cfg.drones.get(i).map(|d| d.role);
    let horizon = cfg.period().as_secs_f64();
    for i in 0..positions.len() {
        for j in 0..positions.len() {
            let (Some(a), Some(b)) = (positions[i], positions[j]) else {
                continue;
            };
            if i == j || a.z <= 0.05 || b.z <= 0.05 {
                continue;
            }
            let chase = (role(i) == Some(Role::Pursuer)) != (role(j) == Some(Role::Pursuer));
            let sep = if chase {
                s.evader_separation_m
            } else {
                s.min_separation_m
            };
            let (dx, dy) = (b.x - a.x, b.y - a.y);
            let d = (dx * dx + dy * dy).sqrt();
            if d == 0.0 {
                continue;
            }
            // Between pursuer and evader the separation is small and the closing speed
            // high: look ahead by a control period (a setpoint acts until the next tick).
            let (vi, vj) = (setpoints[i], setpoints[j]);
            let closing = ((vi.x - vj.x) * dx + (vi.y - vj.y) * dy) / d;
            let ahead = if chase {
                closing.max(0.0) * horizon
            } else {
                0.0
            };
            if d - ahead >= sep {
                continue;
            }
            if d < sep / 2.0 && role(i) == Some(Role::Pursuer) {
                hover[i] = true;
                continue;
            }
            remove_approach(&mut setpoints[i], dx, dy);
        }
    }
}

/// Removes the component of `v` along (dx, dy), if it points that way.
fn remove_approach(v: &mut Arena3, dx: f64, dy: f64) {
    let d = (dx * dx + dy * dy).sqrt();
    if d == 0.0 {
        return;
    }
    let (ux, uy) = (dx / d, dy / d);
    let towards = v.x * ux + v.y * uy;
    if towards > 0.0 {
        v.x -= towards * ux;
        v.y -= towards * uy;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_geofence_removes_outward_motion_and_close_drones_hover() {
        let arena = Arena::training();
        let cfg = GatewayConfig::builtin();
        let positions = [
            Some(Arena3::new(0.05, 2.0, 0.5)), // inside the margin at the west wall
            Some(Arena3::new(1.8, 2.0, 0.5)),
            Some(Arena3::new(1.9, 2.0, 0.5)), // 0.1 m from the previous one
            Some(Arena3::new(4.0, 2.0, 0.5)), // outside the arena
        ];
        let mut sp = [
            Arena3::new(-0.3, 0.1, 0.0),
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
        assert_eq!(sp[3].x, 0.0);
    }

    #[test]
    fn no_setpoint_leads_towards_an_obstacle_inside_the_margin() {
        let arena = Arena::training();
        let cfg = GatewayConfig::builtin();
        // Beside an obstacle sample, well inside the arena.
        let q = arena.samples()[arena.samples().len() - 1] / 1000.0;
        let p = Arena3::new(q.x + 0.06, q.y + 0.05, 0.5);
        let (k, d) = arena.nearest_sample(p.plane_mm());
        assert!(d < cfg.safety.obstacle_margin_m * 1000.0);
        let near = arena.samples()[k] / 1000.0;
        let (tx, ty) = (near.x - p.x, near.y - p.y);
        let far = [None, None, None, None];
        let mut positions = far;
        positions[0] = Some(p);
        // Straight at it: stopped. Away from it: untouched.
        let mut sp = [
            Arena3::new(tx * 3.0, ty * 3.0, 0.0),
            Arena3::default(),
            Arena3::default(),
            Arena3::default(),
        ];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut [false; 4]);
        assert!(sp[0].x * tx + sp[0].y * ty <= 1e-12, "{:?}", sp[0]);
        let away = Arena3::new(-tx * 3.0, -ty * 3.0, 0.0);
        sp[0] = away;
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut [false; 4]);
        assert_eq!(sp[0], away);
    }

    #[test]
    fn a_pursuer_may_close_to_capture_range_but_not_onto_the_evader_or_a_teammate() {
        let arena = Arena::training();
        let cfg = GatewayConfig::builtin(); // p1, p2, p3 pursuers; the evader last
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
        let east = Arena3::new(0.3, 0.0, 0.0);
        // 0.18 m from a hovering evader: inside the 0.2 m capture radius is allowed.
        let positions = [at(1.62, 2.5), None, None, at(1.8, 2.5)];
        let mut sp = [east, east, east, Arena3::default()];
        let mut hover = [false; 4];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert_eq!(sp[0], east);
        // 0.1 m away: no further.
        let positions = [at(1.7, 2.5), None, None, at(1.8, 2.5)];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert!(sp[0].x.abs() < 1e-12, "{:?}", sp[0]);
        // 0.18 m away but closing at 0.9 m/s: the next period would end inside 0.12 m.
        let positions = [at(1.62, 2.5), None, None, at(1.8, 2.5)];
        let mut sp = [east, east, east, Arena3::new(-0.6, 0.0, 0.0)];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert!(sp[0].x.abs() < 1e-12, "{sp:?}");
        // Two pursuers 0.2 m apart may not close in, but may part.
        let positions = [at(1.6, 2.5), at(1.8, 2.5), None, None];
        let mut sp = [east, east, east, Arena3::default()];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert!(sp[0].x.abs() < 1e-12, "{:?}", sp[0]);
        assert_eq!(sp[1], east);
        assert_eq!(hover, [false; 4]);
    }
}
