//! Obstacle shapes and how their surfaces are sampled.

use crate::geom::Vec2;

/// An axis-aligned rectangle given by its lower-left and upper-right corners (mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    pub min: Vec2,
    pub max: Vec2,
}

impl Rect {
    /// Surface samples exactly as the reference generates them: xs = x1, x1+s, … while
    /// < x2+1 (likewise ys); then (x, y1) for x in xs, (x2, y) for y in ys, (x, y2) for x in
    /// xs reversed, (x1, y) for y in ys reversed.
    pub fn samples(&self, spacing: f64) -> Vec<Vec2> {
        let xs = arange(self.min.x, self.max.x + 1.0, spacing);
        let ys = arange(self.min.y, self.max.y + 1.0, spacing);
        let mut out = Vec::with_capacity(2 * (xs.len() + ys.len()));
        out.extend(xs.iter().map(|&x| Vec2::new(x, self.min.y)));
        out.extend(ys.iter().map(|&y| Vec2::new(self.max.x, y)));
        out.extend(xs.iter().rev().map(|&x| Vec2::new(x, self.max.y)));
        out.extend(ys.iter().rev().map(|&y| Vec2::new(self.min.x, y)));
        out
    }

    /// Whether `p` lies inside or on the rectangle.
    pub fn contains(&self, p: Vec2) -> bool {
        p.x >= self.min.x && p.x <= self.max.x && p.y >= self.min.y && p.y <= self.max.y
    }
}

/// A circular obstacle (mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Circle {
    pub center: Vec2,
    pub radius: f64,
}

impl Circle {
    /// `ceil(2πr / s)` points evenly spaced around the circumference, starting at angle 0
    /// and going anticlockwise, so neighbouring samples are at most `spacing` apart.
    pub fn samples(&self, spacing: f64) -> Vec<Vec2> {
        let n = ((std::f64::consts::TAU * self.radius) / spacing)
            .ceil()
            .max(3.0) as usize;
        (0..n)
            .map(|k| {
                let a = std::f64::consts::TAU * k as f64 / n as f64;
                self.center + Vec2::new(a.cos(), a.sin()) * self.radius
            })
            .collect()
    }
}

/// An obstacle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    Rect(Rect),
    Circle(Circle),
}

impl Shape {
    /// Surface samples with the given spacing (mm).
    pub fn samples(&self, spacing: f64) -> Vec<Vec2> {
        match self {
            Shape::Rect(r) => r.samples(spacing),
            Shape::Circle(c) => c.samples(spacing),
        }
    }

    /// Whether `p` is inside or on the shape.
    pub fn contains(&self, p: Vec2) -> bool {
        match self {
            Shape::Rect(r) => r.contains(p),
            Shape::Circle(c) => (p - c.center).norm() <= c.radius,
        }
    }
}

/// `numpy.arange(start, stop, step)`: start + i·step for i = 0, 1, … while < stop.
fn arange(start: f64, stop: f64, step: f64) -> Vec<f64> {
    let n = ((stop - start) / step).ceil().max(0.0) as usize;
    (0..n).map(|i| start + i as f64 * step).collect()
}
