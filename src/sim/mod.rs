//! The loopback simulated fleet: drones that speak MAVLink and CRTP and a mocap server that
//! speaks VRPN and NatNet, all on 127.0.0.1, so the gateway's own code runs in CI.
//!
//! Owns: vehicle dynamics, the simulated vehicles' protocol behaviour (PX4-like MAVLink
//! vehicles, Crazyflies), feeding the mocap servers (`mocap::vrpn`, `mocap::natnet`), and
//! fault injection for all of them. Must not touch: the gateway (it only sees sockets; the
//! fleet takes its own [`fleet::FleetConfig`], which `loopback` makes from a gateway
//! config).
//!
//! Every simulated drone writes its true state into a shared [`Registry`]; the simulated
//! mocap server reads it.

pub mod crazyflie;
pub mod dynamics;
pub mod fleet;
pub mod px4;
pub mod stall;

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

use crate::frames::Arena3;

/// How the simulated vehicles and mocap behave: the vehicles' velocity lag, and the mocap
/// server's rate, latency, noise and dropouts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimTuning {
    /// Velocity-tracking time constant (s).
    pub tau_s: f64,
    /// Acceleration limit (m/s²).
    pub accel_limit_mps2: f64,
    /// Frames published per second.
    pub mocap_rate_hz: f64,
    /// Added before each frame is sent (ms).
    pub mocap_latency_ms: u64,
    /// Position noise, standard deviation per axis (m).
    pub mocap_noise_m: f64,
    /// The probability that a body is missing from a frame.
    pub mocap_dropout: f64,
}

impl Default for SimTuning {
    /// The gateway config's defaults (`[sim]`, `[mocap] sim_*`).
    fn default() -> Self {
        SimTuning {
            tau_s: 0.1,
            accel_limit_mps2: 4.0,
            mocap_rate_hz: 120.0,
            mocap_latency_ms: 0,
            mocap_noise_m: 0.0,
            mocap_dropout: 0.0,
        }
    }
}

/// The true state of one simulated body, in the arena frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyState {
    pub position: Arena3,
    pub velocity: Arena3,
    /// Quaternion x, y, z, w.
    pub orientation: [f64; 4],
    /// Motors running.
    pub armed: bool,
}

/// Shared true states of every simulated body, by mocap body name.
#[derive(Debug, Clone, Default)]
pub struct Registry {
    inner: Arc<Mutex<BTreeMap<String, BodyState>>>,
}

impl Registry {
    pub fn new() -> Registry {
        Registry::default()
    }
    /// Sets a body's state.
    pub fn set(&self, name: &str, state: BodyState) {
        self.inner
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(name.to_string(), state);
    }
    /// Removes a body (it no longer reflects markers).
    pub fn remove(&self, name: &str) {
        self.inner
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(name);
    }
    /// A copy of every body's state.
    pub fn snapshot(&self) -> Vec<(String, BodyState)> {
        self.inner
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .map(|(k, v)| (k.clone(), *v))
            .collect()
    }
    pub fn get(&self, name: &str) -> Option<BodyState> {
        self.inner
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(name)
            .copied()
    }
}

/// Faults injected into a simulated component, shared with the test that drives them.
#[derive(Debug, Default)]
pub struct Faults {
    /// Probability, in parts per million, that a packet (either direction) is dropped.
    pub loss_ppm: std::sync::atomic::AtomicU32,
    /// Latency added to every packet the component sends (ms).
    pub latency_ms: std::sync::atomic::AtomicU32,
    /// A dead component neither sends nor answers (a drone that died, a mocap blackout).
    pub dead: std::sync::atomic::AtomicBool,
    /// Packets dropped by `loss_ppm` so far.
    pub dropped: std::sync::atomic::AtomicU64,
}

impl Faults {
    pub fn new() -> Arc<Faults> {
        Arc::new(Faults::default())
    }
    /// Sets the packet loss probability (0..1).
    pub fn set_loss(&self, p: f64) {
        let ppm = (p.clamp(0.0, 1.0) * 1e6) as u32;
        self.loss_ppm
            .store(ppm, std::sync::atomic::Ordering::Relaxed);
    }
    pub fn set_latency(&self, d: std::time::Duration) {
        self.latency_ms
            .store(d.as_millis() as u32, std::sync::atomic::Ordering::Relaxed);
    }
    pub fn set_dead(&self, dead: bool) {
        self.dead.store(dead, std::sync::atomic::Ordering::Relaxed);
    }
    pub fn is_dead(&self) -> bool {
        self.dead.load(std::sync::atomic::Ordering::Relaxed)
    }
    pub fn latency(&self) -> std::time::Duration {
        std::time::Duration::from_millis(
            self.latency_ms.load(std::sync::atomic::Ordering::Relaxed) as u64
        )
    }
    /// Whether to drop this packet (draws from `rng`).
    pub fn drop_packet<R: rand::Rng + ?Sized>(&self, rng: &mut R) -> bool {
        let ppm = self.loss_ppm.load(std::sync::atomic::Ordering::Relaxed);
        let drop = ppm > 0 && rng.random_range(0..1_000_000u32) < ppm;
        if drop {
            self.dropped
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        drop
    }
    /// Packets dropped by the loss probability so far.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(std::sync::atomic::Ordering::Relaxed)
    }
}
