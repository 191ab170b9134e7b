//! The loopback fleet for a gateway config: what the simulated fleet is told to simulate
//! when it stands in for a lab's hardware, and the config that points the gateway at it.
//!
//! Owns: converting a [`GatewayConfig`] into the simulated fleet's own [`FleetConfig`] and
//! [`SimTuning`], and back (the URIs the fleet bound). Must not touch: what either side
//! does. The gateway and the simulated fleet know nothing of each other; they meet on the
//! wire, and here, in wiring that sees both (the CLI, the server, the tests).

use crate::arena::Arena;
use crate::gateway::config::GatewayConfig;
use crate::sim::fleet::{FleetConfig, SimDroneConfig, SimError, SimFleet};
use crate::sim::SimTuning;

/// How `cfg` has its simulated vehicles and mocap behave (`[sim]`, `[mocap] sim_*`).
pub fn tuning(cfg: &GatewayConfig) -> SimTuning {
    SimTuning {
        tau_s: cfg.sim.tau_s,
        accel_limit_mps2: cfg.sim.accel_limit_mps2,
        mocap_rate_hz: cfg.mocap.sim_rate_hz,
        mocap_latency_ms: cfg.mocap.sim_latency_ms,
        mocap_noise_m: cfg.mocap.sim_noise_m,
        mocap_dropout: cfg.mocap.sim_dropout,
    }
}

/// The simulated fleet that stands in for `cfg`'s drones and mocap.
pub fn fleet_config(cfg: &GatewayConfig) -> FleetConfig {
    FleetConfig {
        drones: cfg
            .drones
            .iter()
            .map(|d| SimDroneConfig {
                name: d.name.clone(),
                body: d.body().to_string(),
                role: d.role,
                link: d.link.clone(),
                start: d.start,
            })
            .collect(),
        mocap_uri: cfg.mocap.uri.clone(),
        natnet_version: if cfg.mocap.sim_natnet_version == "3.1" {
            (3, 1)
        } else {
            (4, 1)
        },
        axes: cfg.axes(),
        tuning: tuning(cfg),
        seed: cfg.seed,
        pursuer_speed_mps: cfg.pursuer_speed_mps,
        evader_speed_mps: cfg.evader_speed_mps,
    }
}

/// `cfg` with every drone's link and the mocap URI pointing at `fleet`.
pub fn pointed_at(cfg: &GatewayConfig, fleet: &SimFleet) -> GatewayConfig {
    let mut out = cfg.clone();
    for (d, link) in out.drones.iter_mut().zip(&fleet.links) {
        d.link.clone_from(link);
    }
    out.mocap.uri.clone_from(&fleet.mocap_uri);
    out
}

/// Starts the simulated fleet for `cfg` ([`SimFleet::start`]) and returns it with the
/// config that points at it: with `loopback`, everything on 127.0.0.1 on ports the OS
/// picks; without, on the addresses `cfg`'s URIs name.
pub async fn start(
    cfg: &GatewayConfig,
    arena: &Arena,
    loopback: bool,
) -> Result<(SimFleet, GatewayConfig), SimError> {
    let fleet = SimFleet::start(&fleet_config(cfg), arena, loopback).await?;
    let pointed = pointed_at(cfg, &fleet);
    Ok((fleet, pointed))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn the_loopback_config_points_every_drone_and_the_mocap_at_the_fleet() {
        let cfg = GatewayConfig::builtin();
        let arena = Arena::training();
        let (fleet, pointed) = start(&cfg, &arena, true).await.unwrap();
        assert_eq!(fleet.drones.len(), cfg.drones.len());
        for (d, sim) in pointed.drones.iter().zip(&fleet.drones) {
            let addr = sim.addr.expect("a commanded drone has an address");
            let link = d.link.as_deref().unwrap();
            assert!(link.ends_with(&addr.to_string()), "{link} vs {addr}");
            assert_eq!(addr.ip().to_string(), "127.0.0.1");
        }
        assert!(pointed.mocap.uri.starts_with("vrpn://127.0.0.1:"));
        assert_ne!(pointed.mocap.uri, cfg.mocap.uri, "the OS picked the port");
        // Everything else is the config as given.
        assert_eq!(pointed.seed, cfg.seed);
        assert_eq!(pointed.drones[0].name, cfg.drones[0].name);
    }

    #[test]
    fn the_simulated_fleets_defaults_are_the_gateway_configs() {
        // The built-in config leaves `[sim]` and `[mocap] sim_*` at their defaults.
        assert_eq!(tuning(&GatewayConfig::builtin()), SimTuning::default());
        let mut cfg = GatewayConfig::builtin();
        cfg.sim.tau_s = 0.2;
        cfg.mocap.sim_latency_ms = 30;
        cfg.mocap.sim_natnet_version = "3.1".into();
        let f = fleet_config(&cfg);
        assert_eq!((f.tuning.tau_s, f.tuning.mocap_latency_ms), (0.2, 30));
        assert_eq!(f.natnet_version, (3, 1));
        assert_eq!(f.drones.len(), cfg.drones.len());
        assert_eq!(f.drones[3].role, cfg.drones[3].role);
    }
}
