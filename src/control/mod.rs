//! The control law: what the gateway commands, as a pure function of what it measured.
//!
//! Owns: the control tick ([`tick`]: poses in, the policy's and APF-A's setpoints out), the
//! safety filter ([`safety`]) that is the last word on every setpoint, lag compensation and
//! the end-game rule ([`lag`]), the positioning planner ([`positioning`]) and the flight
//! envelope an operator may ask for ([`limits`]). Must not touch: sockets, links, mocap,
//! clocks, files, the gateway's config. Everything here runs the same in the live gateway,
//! in `dacoop validate --vehicle` and in the property tests, so it takes its own small
//! parameter types ([`Rules`], [`SafetyRules`], [`ControlConfig`]); the gateway builds them
//! from its config (`GatewayConfig::rules`).

pub mod lag;
pub mod limits;
pub mod positioning;
pub mod safety;
pub mod tick;

pub use lag::{ControlConfig, Lag};
pub use safety::safety_filter;
pub use tick::{Pursuit, TickOutput};

/// A drone's part in the pursuit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Role {
    /// Flown by the policy and APF-A.
    Pursuer,
    /// A drone flown by the escape policy.
    Evader,
    /// Tracked only (a person or robot carrying markers); never commanded.
    EvaderTracked,
}

/// The distances the safety filter keeps (m): `[safety]`'s geometric half.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyRules {
    /// Setpoints never lead closer than this to the boundary.
    pub geofence_margin_m: f64,
    /// Inside this two airborne pursuers may not close in; inside half of it both hover.
    pub min_separation_m: f64,
    /// The same between a pursuer and the evader.
    pub evader_separation_m: f64,
    /// Inside this of an obstacle (or wall) sample a drone may not move towards it.
    pub obstacle_margin_m: f64,
}

impl Default for SafetyRules {
    /// The gateway's defaults (docs/operating.md, "Safety").
    fn default() -> Self {
        SafetyRules {
            geofence_margin_m: safety::defaults::geofence_margin_m(),
            min_separation_m: safety::defaults::min_separation_m(),
            evader_separation_m: safety::defaults::evader_separation_m(),
            obstacle_margin_m: safety::defaults::obstacle_margin_m(),
        }
    }
}

/// What the control law is told of a fleet: each drone's role, in the order every slice
/// of poses and setpoints follows, the control rate, the speeds, the safety distances and
/// the `[control]` handling.
#[derive(Debug, Clone, PartialEq)]
pub struct Rules {
    pub roles: Vec<Role>,
    /// Control rate (Hz).
    pub rate_hz: f64,
    pub pursuer_speed_mps: f64,
    pub evader_speed_mps: f64,
    pub safety: SafetyRules,
    pub control: ControlConfig,
}

/// The gateway's default control rate (Hz), the reference's 0.1 s step.
pub const DEFAULT_RATE_HZ: f64 = 10.0;
/// The gateway's default pursuer speed (m/s): the reference's 300 mm/s.
pub const DEFAULT_PURSUER_SPEED_MPS: f64 = 0.3;
/// The gateway's default evader speed (m/s): the reference's 600 mm/s.
pub const DEFAULT_EVADER_SPEED_MPS: f64 = 0.6;

impl Rules {
    /// `n` pursuers and then an evader drone, under the gateway's defaults (rate, speeds,
    /// `[safety]`, `[control]`): the fleet a flown validation and the property tests fly.
    pub fn team(n: usize) -> Rules {
        let mut roles = vec![Role::Pursuer; n];
        roles.push(Role::Evader);
        Rules {
            roles,
            rate_hz: DEFAULT_RATE_HZ,
            pursuer_speed_mps: DEFAULT_PURSUER_SPEED_MPS,
            evader_speed_mps: DEFAULT_EVADER_SPEED_MPS,
            safety: SafetyRules::default(),
            control: ControlConfig::default(),
        }
    }

    /// The fastest drone `i` may fly (m/s), `None` past the end of `roles`.
    pub fn max_speed(&self, i: usize) -> Option<f64> {
        self.roles.get(i).map(|r| match r {
            Role::Pursuer => self.pursuer_speed_mps,
            Role::Evader | Role::EvaderTracked => self.evader_speed_mps,
        })
    }
}
