//! Simple multirotor dynamics: velocity tracking with a first-order time constant and an
//! acceleration limit; the ground at z = 0.

use crate::frames::Arena3;

/// Parameters of the vehicle model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DynamicsParams {
    /// Velocity time constant (s).
    pub tau: f64,
    /// Acceleration limit (m/s²).
    pub accel_limit: f64,
    /// Speed limit (m/s).
    pub max_speed: f64,
}

impl Default for DynamicsParams {
    fn default() -> Self {
        DynamicsParams {
            tau: 0.1,
            accel_limit: 4.0,
            max_speed: 2.0,
        }
    }
}

/// One vehicle's kinematic state, arena frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Vehicle {
    pub position: Arena3,
    pub velocity: Arena3,
}

impl Vehicle {
    pub fn at(position: Arena3) -> Vehicle {
        Vehicle {
            position,
            velocity: Arena3::default(),
        }
    }

    /// Advances `dt` seconds towards velocity `target` (clamped to the speed limit). On
    /// the ground (z ≤ 0) it cannot go lower.
    pub fn step(&mut self, target: Arena3, dt: f64, p: &DynamicsParams) {
        let mut t = target;
        let s = t.norm();
        if s > p.max_speed {
            let k = p.max_speed / s;
            t = Arena3::new(t.x * k, t.y * k, t.z * k);
        }
        let alpha = if p.tau > 0.0 {
            (dt / p.tau).min(1.0)
        } else {
            1.0
        };
        let mut a = Arena3::new(
            (t.x - self.velocity.x) * alpha / dt,
            (t.y - self.velocity.y) * alpha / dt,
            (t.z - self.velocity.z) * alpha / dt,
        );
        let an = a.norm();
        if an > p.accel_limit {
            let k = p.accel_limit / an;
            a = Arena3::new(a.x * k, a.y * k, a.z * k);
        }
        self.velocity = Arena3::new(
            self.velocity.x + a.x * dt,
            self.velocity.y + a.y * dt,
            self.velocity.z + a.z * dt,
        );
        self.position = Arena3::new(
            self.position.x + self.velocity.x * dt,
            self.position.y + self.velocity.y * dt,
            self.position.z + self.velocity.z * dt,
        );
        if self.position.z <= 0.0 {
            self.position.z = 0.0;
            if self.velocity.z < 0.0 {
                self.velocity.z = 0.0;
            }
        }
    }

    /// Drops to the ground (motors off).
    pub fn fall(&mut self, dt: f64) {
        self.velocity = Arena3::new(0.0, 0.0, self.velocity.z - 9.81 * dt);
        self.position.z += self.velocity.z * dt;
        if self.position.z <= 0.0 {
            self.position.z = 0.0;
            self.velocity = Arena3::default();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tracks_a_velocity_within_a_few_time_constants_and_respects_the_accel_limit() {
        let p = DynamicsParams::default();
        let mut v = Vehicle::at(Arena3::new(0.0, 0.0, 1.0));
        let dt = 0.01;
        let mut prev = v.velocity;
        for _ in 0..100 {
            v.step(Arena3::new(0.3, 0.0, 0.0), dt, &p);
            let dv = ((v.velocity.x - prev.x).powi(2) + (v.velocity.y - prev.y).powi(2)).sqrt();
            assert!(dv <= p.accel_limit * dt + 1e-12);
            prev = v.velocity;
        }
        assert!((v.velocity.x - 0.3).abs() < 1e-3, "{:?}", v.velocity);
        assert!(v.position.x > 0.2 && v.position.x < 0.3);
        assert!((v.position.z - 1.0).abs() < 1e-12);
    }

    #[test]
    fn the_ground_stops_a_descent() {
        let mut v = Vehicle::at(Arena3::new(0.0, 0.0, 0.05));
        for _ in 0..100 {
            v.step(
                Arena3::new(0.0, 0.0, -1.0),
                0.01,
                &DynamicsParams::default(),
            );
        }
        assert_eq!(v.position.z, 0.0);
        let mut f = Vehicle::at(Arena3::new(0.0, 0.0, 1.0));
        for _ in 0..100 {
            f.fall(0.01);
        }
        assert_eq!(f.position.z, 0.0);
    }
}
