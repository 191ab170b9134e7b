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
    /// Drop exactly every n-th packet of each kind in each direction (0: off): a loss
    /// rate with no bursts, so that a test of a lossy link does not also test, by chance,
    /// a run of losses longer than a vehicle's own timeout. Counted per kind (a MAVLink
    /// message id, a CRTP port): counted over all packets, a stream interleaved with
    /// others (setpoints between mocap poses, ten to one) can fall in step with the count
    /// and lose every one of its packets.
    pub loss_every: std::sync::atomic::AtomicU32,
    /// Packets seen in each direction of each kind, for `loss_every`.
    seen: Mutex<std::collections::HashMap<(Way, u32), u64>>,
    /// Packets dropped by `loss_ppm` or `loss_every` so far.
    pub dropped: std::sync::atomic::AtomicU64,
}

/// Which way a packet goes, seen from the simulated component.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Way {
    In = 0,
    Out = 1,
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
    /// Drops every `n`-th packet of each kind in each direction (0 turns it off), beside
    /// `set_loss`.
    pub fn set_loss_every(&self, n: u32) {
        self.loss_every
            .store(n, std::sync::atomic::Ordering::Relaxed);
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
    /// Whether to drop this packet of `kind` (the component's own: a message id, a port)
    /// going `way` (draws from `rng`).
    pub fn drop_packet<R: rand::Rng + ?Sized>(&self, rng: &mut R, way: Way, kind: u32) -> bool {
        use std::sync::atomic::Ordering::Relaxed;
        let ppm = self.loss_ppm.load(Relaxed);
        let every = u64::from(self.loss_every.load(Relaxed));
        let nth = {
            let mut seen = self.seen.lock().unwrap_or_else(|p| p.into_inner());
            let n = seen.entry((way, kind)).or_insert(0);
            *n += 1;
            *n
        };
        let drop = (every > 0 && nth.is_multiple_of(every))
            || (ppm > 0 && rng.random_range(0..1_000_000u32) < ppm);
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn loss_every_drops_exactly_every_nth_packet_each_way() {
        let f = Faults::new();
        f.set_loss_every(5);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        // Interleave the two directions unevenly: each keeps its own count.
        let mut dropped = [Vec::new(), Vec::new()];
        for i in 1..=30u32 {
            if f.drop_packet(&mut rng, Way::Out, 0) {
                dropped[1].push(i);
            }
            if i % 2 == 0 && f.drop_packet(&mut rng, Way::In, 0) {
                dropped[0].push(i / 2);
            }
        }
        assert_eq!(dropped[1], vec![5, 10, 15, 20, 25, 30]);
        assert_eq!(dropped[0], vec![5, 10, 15]);
        assert_eq!(f.dropped(), 9);
        f.set_loss_every(0);
        assert!((0..100).all(|_| !f.drop_packet(&mut rng, Way::Out, 0)));
    }

    #[test]
    fn loss_every_never_falls_in_step_with_an_interleaved_stream() {
        // Four poses to each setpoint: counted over all packets, every fifth packet is
        // the setpoint, and every setpoint would be lost. Counted per kind, one in five.
        let f = Faults::new();
        f.set_loss_every(5);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let (pose, setpoint) = (102, 84);
        let mut lost = Vec::new();
        for i in 1..=20u32 {
            for _ in 0..4 {
                f.drop_packet(&mut rng, Way::In, pose);
            }
            if f.drop_packet(&mut rng, Way::In, setpoint) {
                lost.push(i);
            }
        }
        assert_eq!(lost, vec![5, 10, 15, 20]);
        assert_eq!(f.dropped(), 16 + 4);
    }
}
