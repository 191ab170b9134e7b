//! The pursuit model: observations, action decoding, APF-A, the evader's escape policy and
//! the episode rules, exactly as `REFERENCE.md` states them.
//!
//! Owns: the state of one pursuit and the pure, deterministic step function over it.
//! Must not touch: clocks, sockets, threads, policies (decisions come in as plain numbers),
//! files. The simulator, validator, trainer and live gateway all call these functions.
//!
//! Units: millimetres, seconds, radians, as in the reference.

pub mod apf;
pub mod draws;
pub mod episode;
pub mod evader;
pub mod observation;
pub mod rule;

pub use apf::{
    action_heading, apf_heading, decode_action, turn_limit, ApfInput, ApfOutput, ApfParams,
};
pub use draws::{episode_rng, DrawKind, Draws, Tape, TapeFault};
pub use episode::{
    Collision, CollisionKind, Judgement, Mode, Outcome, PursuerStatus, StepReport, World,
};
pub use evader::{evader_decision, EvaderDecision, EvaderForces, EvaderMemory};
pub use observation::{obs_width, observe_into};
pub use rule::CaptureRule;

/// Constants of the pursuit model. `Default` is the reference environment.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvConfig {
    /// Pursuer speed (mm/s).
    pub pursuer_speed: f64,
    /// Evader speed (mm/s).
    pub evader_speed: f64,
    /// Step length (s).
    pub dt: f64,
    /// Episode length in steps.
    pub max_steps: u32,
    /// Range within which pursuers see teammates (mm).
    pub perception: f64,
    /// Capture radius (mm), and the larger one once any pursuer has captured.
    pub capture_radius: f64,
    pub capture_radius_after_first: f64,
    /// A pursuer closer than this to an obstacle sample has collided (mm).
    pub obstacle_collision: f64,
    /// Pursuers closer than this to each other have collided (mm).
    pub teammate_collision: f64,
    /// Maximum heading change per step (rad).
    pub turn_limit: f64,
    /// When captures end an episode and who counts in the teammate-collision test.
    pub rule: CaptureRule,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            pursuer_speed: 300.0,
            evader_speed: 600.0,
            dt: 0.1,
            max_steps: 1000,
            perception: 2000.0,
            capture_radius: 200.0,
            capture_radius_after_first: 300.0,
            obstacle_collision: 100.0,
            teammate_collision: 200.0,
            turn_limit: 30f64.to_radians(),
            rule: CaptureRule::REFERENCE,
        }
    }
}

/// Number of discrete actions (8 λ × 3 η).
pub const NUM_ACTIONS: usize = 24;
/// Observation entries about the pursuer itself, the obstacle and the evader.
pub const LOCAL_OBS: usize = 5;
