//! Plane vectors and the handful of operations the pursuit model is written in.
//!
//! The reference environment computes these with numpy; each helper here does the same
//! floating-point operations in the same order, so results agree to the last bits that
//! matter (the conformance tolerance is 1e-6).

/// A vector in the arena plane. Inside the core: millimetres (positions) or unitless
/// (headings, forces).
pub type Vec2 = nalgebra::Vector2<f64>;

/// Euclidean length, `sqrt(x² + y²)` as `numpy.linalg.norm` computes it.
#[inline]
pub fn norm(v: Vec2) -> f64 {
    (v.x * v.x + v.y * v.y).sqrt()
}

/// Distance between two points.
#[inline]
pub fn dist(a: Vec2, b: Vec2) -> f64 {
    norm(a - b)
}

/// `numpy.cross` of two plane vectors (the z component).
#[inline]
pub fn cross(a: Vec2, b: Vec2) -> f64 {
    a.x * b.y - a.y * b.x
}

/// Dot product.
#[inline]
pub fn dot(a: Vec2, b: Vec2) -> f64 {
    a.x * b.x + a.y * b.y
}

/// `v / |v|`; the zero vector stays zero instead of becoming NaN.
#[inline]
pub fn normalize(v: Vec2) -> Vec2 {
    let n = norm(v);
    if n > 0.0 {
        v / n
    } else {
        Vec2::zeros()
    }
}

/// The signed angle from heading `h` to `v`, divided by π: `arccos(clip(h·v / |v| / |h|))/π`,
/// positive when `cross(h, v) > 0`. A zero `v` gives 0.
#[inline]
pub fn signed_angle_over_pi(h: Vec2, v: Vec2) -> f64 {
    let c = dot(v, h) / norm(v) / norm(h);
    let c = if c.is_nan() { 1.0 } else { c.clamp(-1.0, 1.0) };
    let a = c.acos() / std::f64::consts::PI;
    if cross(h, v) > 0.0 {
        a
    } else {
        -a
    }
}

/// `v` rotated anticlockwise by `angle` radians (`[[cos, −sin], [sin, cos]] · v`).
#[inline]
pub fn rotate(v: Vec2, angle: f64) -> Vec2 {
    let (s, c) = (angle.sin(), angle.cos());
    Vec2::new(c * v.x - s * v.y, s * v.x + c * v.y)
}
