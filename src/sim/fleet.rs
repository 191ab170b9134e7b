//! The whole simulated fleet: one simulated vehicle per drone (MAVLink or CRTP by its link
//! URI), the simulated mocap server (VRPN or NatNet by the mocap URI) publishing the
//! registry at the configured rate with noise, latency, dropouts and the faults the tests
//! inject, and a walker for a tracked (marker-carrying) evader. It takes its own
//! [`FleetConfig`]; `loopback` makes one from a gateway config.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::crazyflie::{SimCf, SimCfOptions, SupervisorFault};
use super::px4::{SimMav, SimMavOptions};
use super::{BodyState, Faults, Registry, SimTuning};
use crate::arena::Arena;
use crate::control::Role;
use crate::frames::{Arena3, AxisConvention};
use crate::mocap::natnet::{NatNetServer, NatNetServerOptions};
use crate::mocap::vrpn::VrpnServer;
use crate::mocap::RigidBody;
use crate::pursuit::{EnvConfig, World};

/// Why the simulated fleet could not start.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("simulated {what}: cannot bind {addr}: {source}")]
    Bind {
        what: String,
        addr: String,
        source: std::io::Error,
    },
    #[error("simulated fleet: {0}")]
    Config(String),
}

/// What the simulated fleet simulates.
#[derive(Debug, Clone)]
pub struct FleetConfig {
    pub drones: Vec<SimDroneConfig>,
    /// The mocap server: `vrpn://`, `vrpn+tcp://` or `natnet://`, and where it binds
    /// (unless the fleet binds loopback ports of its own).
    pub mocap_uri: String,
    /// The NatNet version a NatNet server speaks: (3, 1) or (4, 1).
    pub natnet_version: (u8, u8),
    /// How mocap axes relate to the arena frame (what the server publishes in).
    pub axes: AxisConvention,
    pub tuning: SimTuning,
    /// Seeds the start draw, the mocap noise and the tracked evader's zigzag.
    pub seed: u64,
    /// The tracked evader's escape speeds (m/s).
    pub pursuer_speed_mps: f64,
    pub evader_speed_mps: f64,
}

/// One drone of a [`FleetConfig`].
#[derive(Debug, Clone)]
pub struct SimDroneConfig {
    pub name: String,
    /// Its mocap body name.
    pub body: String,
    pub role: Role,
    /// MAVLink (`udpin:`, `udpout:`, `serial:`) or CRTP (`radio://`, `udp://`) URI; `None`
    /// for a tracked evader, which walks instead.
    pub link: Option<String>,
    /// Where it starts (arena m); `None` for the arena's reset rule.
    pub start: Option<[f64; 2]>,
}

/// One simulated drone.
pub struct SimDrone {
    pub name: String,
    pub body: String,
    /// Faults of its radio (and, when dead, of the vehicle).
    pub faults: Arc<Faults>,
    pub addr: Option<SocketAddr>,
}

/// A running simulated fleet.
pub struct SimFleet {
    pub registry: Registry,
    pub drones: Vec<SimDrone>,
    /// Mocap faults: `dead` is a blackout, loss drops whole frames.
    pub mocap_faults: Arc<Faults>,
    /// Per drone of the config, in its order: the URI a gateway reaches it at (`None` for
    /// a tracked evader).
    pub links: Vec<Option<String>>,
    /// The URI of the mocap server.
    pub mocap_uri: String,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    vehicles: Vec<(String, Box<dyn std::any::Any + Send + Sync>)>,
}

impl Drop for SimFleet {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

/// `host:port` from a URI after its scheme (`udpout:127.0.0.1:14601`, `udp://h:p`).
fn addr_of(uri: &str) -> Option<String> {
    let rest = uri
        .split_once("://")
        .map(|(_, r)| r)
        .or_else(|| uri.split_once(':').map(|(_, r)| r))?;
    let rest = rest.split(['/', '?']).next()?;
    let rest = rest.rsplit_once('@').map(|(_, r)| r).unwrap_or(rest);
    Some(rest.to_string())
}

fn resolve(addr: &str, default_port: u16) -> Option<SocketAddr> {
    use std::net::ToSocketAddrs;
    let with_port = if addr.contains(':') {
        addr.to_string()
    } else {
        format!("{addr}:{default_port}")
    };
    with_port.to_socket_addrs().ok()?.next()
}

impl SimFleet {
    /// Starts the fleet. With `loopback`, everything binds 127.0.0.1 on ports the OS picks
    /// and [`SimFleet::links`] and [`SimFleet::mocap_uri`] name them; without, each component binds
    /// the address its URI names (for `dacoop sim` beside a separate `dacoop serve`).
    pub async fn start(
        cfg: &FleetConfig,
        arena: &Arena,
        loopback: bool,
    ) -> Result<SimFleet, SimError> {
        let registry = Registry::new();
        let mut links: Vec<Option<String>> = cfg.drones.iter().map(|d| d.link.clone()).collect();
        let mut drones = Vec::new();
        let mut vehicles: Vec<(String, Box<dyn std::any::Any + Send + Sync>)> = Vec::new();
        let mut tasks = Vec::new();

        // Start positions: given, or the arena's reset rule from the seed.
        let n_p = cfg
            .drones
            .iter()
            .filter(|d| d.role == Role::Pursuer)
            .count();
        let reset = World::reset(arena, n_p, &mut crate::pursuit::episode_rng(cfg.seed, 0));
        let mut next_p = 0;
        let local = |port: u16| SocketAddr::from(([127, 0, 0, 1], port));
        let dynamics = super::dynamics::DynamicsParams {
            tau: cfg.tuning.tau_s,
            accel_limit: cfg.tuning.accel_limit_mps2,
            ..Default::default()
        };
        for (i, d) in cfg.drones.iter().enumerate() {
            let start_mm = match d.role {
                Role::Pursuer => {
                    next_p += 1;
                    reset.positions[next_p - 1]
                }
                _ => reset.evader,
            };
            let start = d
                .start
                .map(|s| Arena3::new(s[0], s[1], 0.0))
                .unwrap_or(Arena3::new(start_mm.x / 1000.0, start_mm.y / 1000.0, 0.0));
            let body = d.body.clone();
            let Some(uri) = d.link.clone() else {
                // A tracked evader: walks by the escape policy, in the simulated fleet.
                let faults = Faults::new();
                registry.set(
                    &body,
                    BodyState {
                        position: start,
                        velocity: Arena3::default(),
                        orientation: [0.0, 0.0, 0.0, 1.0],
                        armed: false,
                    },
                );
                tasks.push(tokio::spawn(walk_evader(
                    registry.clone(),
                    arena.clone(),
                    cfg.clone(),
                    body.clone(),
                    start,
                )));
                drones.push(SimDrone {
                    name: d.name.clone(),
                    body,
                    faults,
                    addr: None,
                });
                continue;
            };
            let bind = if loopback {
                local(0)
            } else {
                addr_of(&uri).and_then(|a| resolve(&a, 0)).ok_or_else(|| {
                    SimError::Config(format!(
                        "drone '{}': cannot read an address in '{uri}'",
                        d.name
                    ))
                })?
            };
            let bind_err = |source| SimError::Bind {
                what: format!("drone '{}'", d.name),
                addr: bind.to_string(),
                source,
            };
            let (addr, faults, new_uri): (SocketAddr, Arc<Faults>, String) = if uri
                .starts_with("udpin:")
                || uri.starts_with("udpout:")
                || uri.starts_with("serial:")
            {
                let tuning = super::px4::SimMavTuning {
                    dynamics,
                    ..Default::default()
                };
                let v = SimMav::spawn_with(
                    bind,
                    SimMavOptions {
                        name: body.clone(),
                        system_id: (i + 1) as u8,
                        start,
                        ardupilot: false,
                    },
                    tuning,
                    registry.clone(),
                )
                .await
                .map_err(bind_err)?;
                let out = (v.addr, v.faults.clone(), format!("udpout:{}", v.addr));
                vehicles.push((body.clone(), Box::new(v)));
                out
            } else {
                let v = SimCf::spawn_with_dynamics(
                    bind,
                    SimCfOptions {
                        name: body.clone(),
                        start,
                    },
                    registry.clone(),
                    dynamics,
                )
                .await
                .map_err(bind_err)?;
                let out = (v.addr, v.faults.clone(), format!("udp://{}", v.addr));
                vehicles.push((body.clone(), Box::new(v)));
                out
            };
            if loopback {
                links[i] = Some(new_uri);
            }
            drones.push(SimDrone {
                name: d.name.clone(),
                body,
                faults,
                addr: Some(addr),
            });
        }

        let mocap_faults = Faults::new();
        let uri = &cfg.mocap_uri;
        let mut mocap_uri = uri.clone();
        let vrpn = uri.starts_with("vrpn");
        let default_port = if vrpn { 3883 } else { 1510 };
        let bind = if loopback {
            local(0)
        } else {
            addr_of(uri)
                .and_then(|a| resolve(&a, default_port))
                .ok_or_else(|| {
                    SimError::Config(format!("cannot read an address in mocap URI '{uri}'"))
                })?
        };
        let bind_err = |source| SimError::Bind {
            what: "mocap server".into(),
            addr: bind.to_string(),
            source,
        };
        let publisher: Arc<dyn Publish> = if vrpn {
            let s = VrpnServer::bind(bind).await.map_err(bind_err)?;
            if loopback {
                let scheme = if uri.starts_with("vrpn+tcp://") {
                    "vrpn+tcp"
                } else {
                    "vrpn"
                };
                mocap_uri = format!("{scheme}://{}", s.addr);
            }
            Arc::new(s)
        } else {
            let s = NatNetServer::bind(
                bind,
                NatNetServerOptions {
                    version: cfg.natnet_version,
                    multicast: None,
                },
            )
            .await
            .map_err(bind_err)?;
            if loopback {
                mocap_uri = format!("natnet://{}", s.addr);
            }
            Arc::new(s)
        };
        tasks.push(tokio::spawn(publish_loop(
            publisher,
            registry.clone(),
            cfg.clone(),
            mocap_faults.clone(),
        )));
        Ok(SimFleet {
            registry,
            drones,
            mocap_faults,
            links,
            mocap_uri,
            tasks,
            vehicles,
        })
    }

    /// The simulated drone called `name`.
    pub fn drone(&self, name: &str) -> Option<&SimDrone> {
        self.drones.iter().find(|d| d.name == name)
    }

    /// The simulated vehicle (a `SimMav` or a `SimCf`) of drone `name`.
    fn vehicle(&self, name: &str) -> Option<&(dyn std::any::Any + Send + Sync)> {
        let body = &self.drone(name)?.body;
        let (_, v) = self.vehicles.iter().find(|(b, _)| b == body)?;
        Some(v.as_ref())
    }

    /// The simulated MAVLink vehicle of drone `name`, if it flies one.
    pub fn mav(&self, name: &str) -> Option<&SimMav> {
        self.vehicle(name)?.downcast_ref::<SimMav>()
    }

    /// Injects a fault of its own into the vehicle of drone `name`; false if there is
    /// none by that name.
    pub fn vehicle_fault(&self, name: &str, fault: VehicleFault) -> bool {
        let Some(v) = self.vehicle(name) else {
            return false;
        };
        if let Some(m) = v.downcast_ref::<SimMav>() {
            match fault {
                VehicleFault::PilotTakeover => m.pilot_takeover(),
                VehicleFault::Failsafe => m.battery_failsafe(),
                VehicleFault::BatteryV(volts) => m.set_battery_v(volts),
            }
            true
        } else if let Some(c) = v.downcast_ref::<SimCf>() {
            match fault {
                VehicleFault::PilotTakeover => c.supervisor_fault(SupervisorFault::Locked),
                VehicleFault::Failsafe => c.supervisor_fault(SupervisorFault::Tumbled),
                VehicleFault::BatteryV(volts) => c.set_battery_v(volts),
            }
            true
        } else {
            false
        }
    }

    /// How every simulated vehicle fares: where it is, whether its motors run, and which
    /// of its own failsafes fired (none, when the gateway commanded everything it did).
    pub fn report(&self) -> Vec<VehicleReport> {
        self.vehicles
            .iter()
            .filter_map(|(name, v)| {
                if let Some(m) = v.downcast_ref::<SimMav>() {
                    let o = m.observed();
                    let p = m.position();
                    Some(VehicleReport {
                        name: name.clone(),
                        z_m: p.z,
                        armed: o.armed,
                        failsafes: o.failsafes,
                        emergency_stopped: o.kill_at.is_some(),
                        mode: o.mode,
                        setpoints_rx: o.setpoints,
                        battery_v: o.battery_v,
                        pilot: o.pilot_takeover_at.is_some(),
                    })
                } else if let Some(c) = v.downcast_ref::<SimCf>() {
                    let s = c.status();
                    Some(VehicleReport {
                        name: name.clone(),
                        z_m: s.position.z,
                        armed: s.armed,
                        failsafes: s
                            .failsafes
                            .iter()
                            .map(|(what, z)| format!("{what} at {z:.2} m"))
                            .collect(),
                        emergency_stopped: s.emergency_stopped,
                        mode: s.mode.to_string(),
                        setpoints_rx: s.setpoints,
                        battery_v: s.battery_v,
                        pilot: false,
                    })
                } else {
                    None
                }
            })
            .collect()
    }
}

/// One simulated vehicle's state, for tests and `serve --sim`'s exit report.
#[derive(Debug, Clone, serde::Serialize)]
pub struct VehicleReport {
    /// Its mocap body name.
    pub name: String,
    /// Height (m).
    pub z_m: f64,
    pub armed: bool,
    /// The vehicle's own failsafes that fired (what the gateway did not command).
    pub failsafes: Vec<String>,
    pub emergency_stopped: bool,
    /// Its flight mode as its own ground station shows it (PX4, ArduPilot), or its
    /// supervisor's state (Crazyflie).
    pub mode: String,
    /// Flight setpoints it has received from the gateway so far.
    pub setpoints_rx: u64,
    pub battery_v: f64,
    /// Its safety pilot has it.
    pub pilot: bool,
}

/// A fault of a simulated vehicle's own (`POST /api/v1/sim/faults`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum VehicleFault {
    /// Its safety pilot takes it by an RC mode switch (PX4 POSCTL, ArduPilot LOITER) and
    /// holds it where it is. A Crazyflie has no RC: its supervisor locks (motors off).
    PilotTakeover,
    /// A failsafe of its own: PX4 and ArduPilot a low battery's (STATUSTEXT, then land);
    /// a Crazyflie's supervisor reports it tumbled (motors off).
    Failsafe,
    /// Its battery reads this voltage from now on (and drains on while it flies).
    BatteryV(f64),
}

/// Either mocap server.
trait Publish: Send + Sync {
    fn publish<'a>(
        &'a self,
        bodies: &'a [RigidBody],
    ) -> std::pin::Pin<Box<dyn std::future::Future<Output = ()> + Send + 'a>>;
}

impl Publish for VrpnServer {
    fn publish<'a>(
        &'a self,
        bodies: &'a [RigidBody],
    ) -> std::pin::Pin<Box<dyn std::future::Future<Output = ()> + Send + 'a>> {
        Box::pin(VrpnServer::publish(self, bodies))
    }
}

impl Publish for NatNetServer {
    fn publish<'a>(
        &'a self,
        bodies: &'a [RigidBody],
    ) -> std::pin::Pin<Box<dyn std::future::Future<Output = ()> + Send + 'a>> {
        Box::pin(NatNetServer::publish(self, bodies))
    }
}

/// A standard normal draw (Box–Muller).
fn gauss<R: Rng>(rng: &mut R) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-12);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

async fn publish_loop(
    server: Arc<dyn Publish>,
    registry: Registry,
    cfg: FleetConfig,
    faults: Arc<Faults>,
) {
    let axes = cfg.axes;
    let t = cfg.tuning;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x6d6f636170);
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / t.mocap_rate_hz));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let latency = Duration::from_millis(t.mocap_latency_ms);
    loop {
        tick.tick().await;
        if faults.is_dead() || faults.drop_packet(&mut rng, crate::sim::Way::Out, 0) {
            continue;
        }
        let mut bodies = Vec::new();
        for (name, s) in registry.snapshot() {
            if t.mocap_dropout > 0.0 && rng.random::<f64>() < t.mocap_dropout {
                continue;
            }
            let n = t.mocap_noise_m;
            let p = Arena3::new(
                s.position.x + n * gauss(&mut rng),
                s.position.y + n * gauss(&mut rng),
                s.position.z + n * gauss(&mut rng),
            );
            bodies.push(RigidBody {
                name,
                position: axes.from_arena(p),
                orientation: s.orientation,
            });
        }
        let extra = latency + faults.latency();
        if extra.is_zero() {
            server.publish(&bodies).await;
        } else {
            let server = server.clone();
            tokio::spawn(async move {
                tokio::time::sleep(extra).await;
                server.publish(&bodies).await;
            });
        }
    }
}

/// Moves a marker-carrying evader by the escape policy at 10 Hz, fleeing the other bodies.
async fn walk_evader(
    registry: Registry,
    arena: Arena,
    cfg: FleetConfig,
    body: String,
    start: Arena3,
) {
    let env = EnvConfig {
        evader_speed: cfg.evader_speed_mps * 1000.0,
        pursuer_speed: cfg.pursuer_speed_mps * 1000.0,
        dt: 0.1,
        ..EnvConfig::default()
    };
    let mut mem = crate::pursuit::EvaderMemory::new();
    let mut rng = crate::pursuit::episode_rng(cfg.seed, 1);
    let mut pos = start.plane_mm();
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    loop {
        tick.tick().await;
        let others: Vec<crate::geom::Vec2> = registry
            .snapshot()
            .into_iter()
            .filter(|(n, s)| *n != body && s.position.z > 0.2)
            .map(|(_, s)| s.position.plane_mm())
            .collect();
        if others.is_empty() {
            continue;
        }
        let d = crate::pursuit::evader_decision(
            &arena,
            &others,
            pos,
            env.evader_speed,
            env.pursuer_speed,
            &mut mem,
            &mut rng,
        );
        let caught = others.iter().any(|o| (o - pos).norm() < env.capture_radius);
        if !caught && d.nearest_obstacle >= 30.0 {
            pos += d.velocity * env.dt;
            mem.heading = d.velocity;
        }
        registry.set(
            &body,
            BodyState {
                position: Arena3::new(pos.x / 1000.0, pos.y / 1000.0, 0.0),
                velocity: Arena3::new(d.velocity.x / 1000.0, d.velocity.y / 1000.0, 0.0),
                orientation: [0.0, 0.0, 0.0, 1.0],
                armed: false,
            },
        );
    }
}
