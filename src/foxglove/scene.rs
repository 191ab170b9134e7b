//! The 3D scene as the dashboard draws it (web/app.js, web/style.css): its colours,
//! arrow lengths and attention lanes, in frame `arena` (metres).

use ::foxglove::messages::{
    line_primitive, ArrowPrimitive, Color, CubePrimitive, CylinderPrimitive, LinePrimitive, Point3,
    Pose, Quaternion, SceneEntity, SceneEntityDeletion, SceneUpdate, SpherePrimitive,
    TextPrimitive, Timestamp, Vector3,
};

use crate::arena::{Arena, Shape};

/// The frame everything is drawn in.
pub const FRAME: &str = "arena";

/// Pursuer colours, in the dashboard's order (`PURSUER_COLOURS`).
const PURSUERS: [&str; 8] = [
    "#1971c2", "#2b8a3e", "#6741d9", "#a0522d", "#0b7285", "#5f3dc4", "#d9480f", "#364fc7",
];
const EVADER: &str = "#e03131";
const ATTENTION: &str = "#f08c00";
const APFA: &str = "#c2255c";
const PLAIN: &str = "#1098ad";
const HEADING: &str = "#343a40";
const BOUNDARY: &str = "#343a40";
const OBSTACLE: &str = "#868e96";
/// Normalised force arrow length (m), `FORCE_LEN`.
const FORCE_LEN: f64 = 0.35;
/// Heading arrow length (m), `HEADING_LEN`.
const HEADING_LEN: f64 = 0.28;
/// Obstacles are drawn this tall (m); the arena file has them in the plane only.
const OBSTACLE_HEIGHT_M: f64 = 1.0;

/// `#rrggbb` with alpha `a`.
pub fn colour(hex: &str, a: f64) -> Color {
    let c = |i: usize| {
        hex.get(i..i + 2)
            .and_then(|s| u8::from_str_radix(s, 16).ok())
            .unwrap_or(0) as f64
            / 255.0
    };
    Color {
        r: c(1),
        g: c(3),
        b: c(5),
        a,
    }
}

/// The dashboard's colour of a drone: the evader red, pursuers in turn.
pub fn drone_colour(pursuer_index: Option<usize>) -> &'static str {
    match pursuer_index {
        Some(k) => PURSUERS[k % PURSUERS.len()],
        None => EVADER,
    }
}

pub fn timestamp(t_ns: u64) -> Timestamp {
    Timestamp::new(
        (t_ns / 1_000_000_000).min(u32::MAX as u64) as u32,
        (t_ns % 1_000_000_000) as u32,
    )
}

fn v3(p: [f64; 3]) -> Vector3 {
    Vector3 {
        x: p[0],
        y: p[1],
        z: p[2],
    }
}

fn identity() -> Quaternion {
    Quaternion {
        x: 0.0,
        y: 0.0,
        z: 0.0,
        w: 1.0,
    }
}

fn pose(p: [f64; 3], q: Quaternion) -> Option<Pose> {
    Some(Pose {
        position: Some(v3(p)),
        orientation: Some(q),
    })
}

/// The rotation taking +x (an arrow's identity direction) to the unit vector `u`.
fn towards(u: [f64; 3]) -> Quaternion {
    let w = 1.0 + u[0];
    if w < 1e-9 {
        return Quaternion {
            x: 0.0,
            y: 0.0,
            z: 1.0,
            w: 0.0,
        };
    }
    let (x, y, z) = (0.0, -u[2], u[1]);
    let n = (x * x + y * y + z * z + w * w).sqrt();
    Quaternion {
        x: x / n,
        y: y / n,
        z: z / n,
        w: w / n,
    }
}

/// An arrow from `a` to `b` (nothing when they coincide).
fn arrow(a: [f64; 3], b: [f64; 3], diameter: f64, color: Color) -> Option<ArrowPrimitive> {
    let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    if !len.is_finite() || len < 1e-6 {
        return None;
    }
    let u = [d[0] / len, d[1] / len, d[2] / len];
    let head = (len * 0.3).min(0.06);
    Some(ArrowPrimitive {
        pose: pose(a, towards(u)),
        shaft_length: len - head,
        shaft_diameter: diameter,
        head_length: head,
        head_diameter: (diameter * 2.5).max(0.03),
        color: Some(color),
    })
}

fn entity(id: String, t_ns: u64) -> SceneEntity {
    SceneEntity {
        timestamp: Some(timestamp(t_ns)),
        frame_id: FRAME.into(),
        id,
        ..Default::default()
    }
}

/// The arena's boundary (a line loop on the floor) and its obstacles (boxes and
/// cylinders, [`OBSTACLE_HEIGHT_M`] tall).
pub fn arena(arena: &Arena, t_ns: u64) -> SceneUpdate {
    let mm = 1e-3;
    let b = &arena.boundary;
    let mut boundary = entity("arena/boundary".into(), t_ns);
    boundary.lines.push(LinePrimitive {
        r#type: line_primitive::Type::LineLoop as i32,
        pose: pose([0.0; 3], identity()),
        thickness: 0.03,
        scale_invariant: false,
        points: [
            (b.min.x, b.min.y),
            (b.max.x, b.min.y),
            (b.max.x, b.max.y),
            (b.min.x, b.max.y),
        ]
        .iter()
        .map(|&(x, y)| Point3 {
            x: x * mm,
            y: y * mm,
            z: 0.0,
        })
        .collect(),
        color: Some(colour(BOUNDARY, 1.0)),
        ..Default::default()
    });
    boundary.texts.push(TextPrimitive {
        pose: pose([b.min.x * mm, b.min.y * mm - 0.15, 0.0], identity()),
        billboard: true,
        font_size: 14.0,
        scale_invariant: true,
        color: Some(colour(BOUNDARY, 1.0)),
        text: format!("arena {}", arena.name),
    });
    let mut entities = vec![boundary];
    for (k, o) in arena.obstacles.iter().enumerate() {
        let mut e = entity(format!("arena/obstacle/{k}"), t_ns);
        let h = OBSTACLE_HEIGHT_M;
        match o {
            Shape::Rect(r) => e.cubes.push(CubePrimitive {
                pose: pose(
                    [
                        (r.min.x + r.max.x) / 2.0 * mm,
                        (r.min.y + r.max.y) / 2.0 * mm,
                        h / 2.0,
                    ],
                    identity(),
                ),
                size: Some(v3([(r.max.x - r.min.x) * mm, (r.max.y - r.min.y) * mm, h])),
                color: Some(colour(OBSTACLE, 0.8)),
            }),
            Shape::Circle(c) => e.cylinders.push(CylinderPrimitive {
                pose: pose([c.center.x * mm, c.center.y * mm, h / 2.0], identity()),
                size: Some(v3([2.0 * c.radius * mm, 2.0 * c.radius * mm, h])),
                bottom_scale: 1.0,
                top_scale: 1.0,
                color: Some(colour(OBSTACLE, 0.8)),
            }),
        }
        entities.push(e);
    }
    SceneUpdate {
        deletions: vec![all_deleted(t_ns)],
        entities,
    }
}

fn all_deleted(t_ns: u64) -> SceneEntityDeletion {
    SceneEntityDeletion {
        timestamp: Some(timestamp(t_ns)),
        r#type: ::foxglove::messages::scene_entity_deletion::Type::All as i32,
        id: String::new(),
    }
}

/// A drone in a scene: where it is, its colour, whether it is the evader.
pub struct Body<'a> {
    pub name: &'a str,
    pub position: [f64; 3],
    pub evader: bool,
    pub colour: &'static str,
    /// The heading to draw: the pursuer's APF-A heading, else the setpoint's direction.
    pub heading: Option<[f64; 2]>,
}

/// One pursuer's decisions to draw.
pub struct Decision<'a> {
    pub name: &'a str,
    /// Score on each teammate, by name.
    pub attention: Vec<(&'a str, f64)>,
    pub f_inter: Option<[f64; 2]>,
    pub f_inter_plain: Option<[f64; 2]>,
}

fn unit2(v: [f64; 2]) -> Option<[f64; 2]> {
    let n = v[0].hypot(v[1]);
    (n.is_finite() && n > 1e-12).then(|| [v[0] / n, v[1] / n])
}

/// The scene of one line: every drone, its heading, and each pursuer's attention arrows
/// (one lane each way, width and opacity by the score) and normalised inter-robot forces.
/// Replaces the topic's previous scene.
pub fn scene(bodies: &[Body], decisions: &[Decision], t_ns: u64) -> SceneUpdate {
    let mut entities = Vec::with_capacity(bodies.len() * 2 + decisions.len() * 3);
    for b in bodies {
        let mut e = entity(format!("drone/{}", b.name), t_ns);
        let c = colour(b.colour, 1.0);
        if b.evader {
            // The dashboard's diamond: a cube turned 45° about z.
            let s = std::f64::consts::FRAC_1_SQRT_2 * 0.2;
            e.cubes.push(CubePrimitive {
                pose: pose(
                    b.position,
                    Quaternion {
                        x: 0.0,
                        y: 0.0,
                        z: (std::f64::consts::PI / 8.0).sin(),
                        w: (std::f64::consts::PI / 8.0).cos(),
                    },
                ),
                size: Some(v3([s, s, 0.08])),
                color: Some(c),
            });
        } else {
            e.spheres.push(SpherePrimitive {
                pose: pose(b.position, identity()),
                size: Some(v3([0.17, 0.17, 0.17])),
                color: Some(c),
            });
        }
        let p = b.position;
        e.texts.push(TextPrimitive {
            pose: pose([p[0] + 0.11, p[1] + 0.1, p[2] + 0.1], identity()),
            billboard: true,
            font_size: 12.0,
            scale_invariant: true,
            color: Some(colour(HEADING, 1.0)),
            text: b.name.to_string(),
        });
        if let Some(u) = b.heading.and_then(unit2) {
            let to = [p[0] + u[0] * HEADING_LEN, p[1] + u[1] * HEADING_LEN, p[2]];
            e.arrows.extend(arrow(p, to, 0.016, colour(HEADING, 1.0)));
        }
        entities.push(e);
    }
    // By name: with N pursuers a scene looks up N² attention targets.
    let mut positions = std::collections::HashMap::with_capacity(bodies.len());
    for b in bodies {
        positions.entry(b.name).or_insert(b.position);
    }
    let at = |name: &str| positions.get(name).copied();
    for d in decisions {
        let Some(from) = at(d.name) else { continue };
        let mut e = entity(format!("decision/{}", d.name), t_ns);
        for &(to_name, score) in &d.attention {
            let Some(to) = at(to_name) else { continue };
            if !score.is_finite() {
                continue;
            }
            let (dx, dy) = (to[0] - from[0], to[1] - from[1]);
            let len = dx.hypot(dy);
            if len < 1e-6 {
                continue;
            }
            let (ux, uy) = (dx / len, dy / len);
            let lane = 0.03;
            let (ox, oy) = (-uy * lane, ux * lane);
            let (s0, s1) = ((len * 0.25).min(0.11), (len * 0.3).min(0.13));
            let s = score.clamp(0.0, 1.0);
            let a = [from[0] + ux * s0 + ox, from[1] + uy * s0 + oy, from[2]];
            let b = [to[0] - ux * s1 + ox, to[1] - uy * s1 + oy, from[2]];
            e.arrows.extend(arrow(
                a,
                b,
                0.006 + 0.05 * s,
                colour(ATTENTION, 0.35 + 0.65 * s),
            ));
        }
        for (f, hex, width) in [(d.f_inter, APFA, 0.03), (d.f_inter_plain, PLAIN, 0.014)] {
            if let Some(u) = f.and_then(unit2) {
                let to = [
                    from[0] + u[0] * FORCE_LEN,
                    from[1] + u[1] * FORCE_LEN,
                    from[2],
                ];
                e.arrows.extend(arrow(from, to, width, colour(hex, 1.0)));
            }
        }
        if !e.arrows.is_empty() {
            entities.push(e);
        }
    }
    SceneUpdate {
        deletions: vec![all_deleted(t_ns)],
        entities,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rotate(q: &Quaternion, v: [f64; 3]) -> [f64; 3] {
        // v' = v + 2w(q×v) + 2q×(q×v)
        let (x, y, z, w) = (q.x, q.y, q.z, q.w);
        let c = |a: [f64; 3], b: [f64; 3]| {
            [
                a[1] * b[2] - a[2] * b[1],
                a[2] * b[0] - a[0] * b[2],
                a[0] * b[1] - a[1] * b[0],
            ]
        };
        let qv = [x, y, z];
        let t = c(qv, v);
        let t = [2.0 * t[0], 2.0 * t[1], 2.0 * t[2]];
        let u = c(qv, t);
        [
            v[0] + w * t[0] + u[0],
            v[1] + w * t[1] + u[1],
            v[2] + w * t[2] + u[2],
        ]
    }

    #[test]
    fn an_arrow_points_from_its_tail_to_its_tip() {
        for (a, b) in [
            ([0.0, 0.0, 0.5], [1.0, 2.0, 0.5]),
            ([1.0, 1.0, 0.0], [-3.0, 1.0, 0.0]),
            ([0.0, 0.0, 0.0], [0.0, -1.0, 1.0]),
        ] {
            let ar = arrow(a, b, 0.01, colour("#000000", 1.0)).unwrap();
            let q = ar.pose.unwrap().orientation.unwrap();
            let dir = rotate(&q, [1.0, 0.0, 0.0]);
            let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            for i in 0..3 {
                assert!((dir[i] - d[i] / len).abs() < 1e-9, "{dir:?} vs {d:?}");
            }
            assert!((ar.shaft_length + ar.head_length - len).abs() < 1e-9);
        }
        assert!(arrow([1.0; 3], [1.0; 3], 0.01, colour("#000000", 1.0)).is_none());
    }

    #[test]
    fn colours_parse_the_dashboards_hex() {
        let c = colour("#f08c00", 0.5);
        assert_eq!(
            (c.r, c.g, c.b, c.a),
            (240.0 / 255.0, 140.0 / 255.0, 0.0, 0.5)
        );
    }
}
