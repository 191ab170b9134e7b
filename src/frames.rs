//! Reference frames and units at the edges.
//!
//! The arena frame is right-handed, in metres: x along the arena's width (east), y along
//! its length (north), z up. The pursuit core works in millimetres in the same x/y axes.
//! MAVLink's local NED frame is north = arena y, east = arena x, down = −z.

use serde::{Deserialize, Serialize};

/// A point or vector in the arena frame (metres; z up).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Arena3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Arena3 {
    pub const fn new(x: f64, y: f64, z: f64) -> Arena3 {
        Arena3 { x, y, z }
    }
    /// The plane position in the pursuit core's millimetres.
    pub fn plane_mm(&self) -> crate::geom::Vec2 {
        crate::geom::Vec2::new(self.x * 1000.0, self.y * 1000.0)
    }
    /// To MAVLink local NED (metres).
    pub fn to_ned(&self) -> Ned {
        Ned {
            n: self.y,
            e: self.x,
            d: -self.z,
        }
    }
    pub fn norm(&self) -> f64 {
        (self.x * self.x + self.y * self.y + self.z * self.z).sqrt()
    }
}

/// A MAVLink local NED vector (metres or metres per second).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Ned {
    pub n: f64,
    pub e: f64,
    pub d: f64,
}

impl Ned {
    /// Back to the arena frame.
    pub fn to_arena(&self) -> Arena3 {
        Arena3 {
            x: self.e,
            y: self.n,
            z: -self.d,
        }
    }
}

/// How a motion-capture system's axes map to the arena frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum UpAxis {
    /// Mocap x, y, z = arena x, y, z.
    #[default]
    ZUp,
    /// Motive's default: mocap x = arena x, mocap y = arena up, mocap z = −arena y.
    YUp,
}

/// Mocap-to-arena conversion: axis convention, then an offset (arena metres) added.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct AxisConvention {
    pub up: UpAxis,
    pub offset: Arena3,
}

impl AxisConvention {
    /// A mocap position (metres, the system's own axes) in the arena frame.
    pub fn to_arena(&self, p: [f64; 3]) -> Arena3 {
        let a = match self.up {
            UpAxis::ZUp => Arena3::new(p[0], p[1], p[2]),
            UpAxis::YUp => Arena3::new(p[0], -p[2], p[1]),
        };
        Arena3::new(
            a.x + self.offset.x,
            a.y + self.offset.y,
            a.z + self.offset.z,
        )
    }
    /// The inverse: an arena position in the mocap system's axes (what a simulated mocap
    /// server publishes).
    pub fn from_arena(&self, a: Arena3) -> [f64; 3] {
        let a = Arena3::new(
            a.x - self.offset.x,
            a.y - self.offset.y,
            a.z - self.offset.z,
        );
        match self.up {
            UpAxis::ZUp => [a.x, a.y, a.z],
            UpAxis::YUp => [a.x, a.z, -a.y],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axis_conventions_round_trip_and_y_up_maps_height_to_mocap_y() {
        for up in [UpAxis::ZUp, UpAxis::YUp] {
            let c = AxisConvention {
                up,
                offset: Arena3::new(1.5, -0.25, 0.1),
            };
            let a = Arena3::new(0.7, 2.3, 1.1);
            let back = c.to_arena(c.from_arena(a));
            assert!(
                (back.x - a.x).abs() < 1e-12
                    && (back.y - a.y).abs() < 1e-12
                    && (back.z - a.z).abs() < 1e-12
            );
        }
        let y_up = AxisConvention {
            up: UpAxis::YUp,
            offset: Arena3::default(),
        };
        assert_eq!(
            y_up.from_arena(Arena3::new(1.0, 2.0, 3.0)),
            [1.0, 3.0, -2.0]
        );
        assert_eq!(
            Arena3::new(1.0, 2.0, 3.0).to_ned(),
            Ned {
                n: 2.0,
                e: 1.0,
                d: -3.0
            }
        );
    }
}
