//! A simulated Crazyflie on loopback, speaking CRTP over UDP as cflib's simulator
//! convention does (one CRTP packet per datagram, nothing added).
//!
//! Owns: the firmware behaviour the gateway relies on — generic setpoints (velocity-world,
//! hover, stop), the commander watchdog (level out after 500 ms without a setpoint, motors
//! off after 2 s), notify-setpoint-stop handing control to the high-level commander,
//! high-level takeoff / land / stop / go-to, emergency stop and its watchdog, external
//! position input and the link echo. Physics runs at 100 Hz on [`Vehicle`] in simulated
//! time (ticks × 10 ms) and writes the true state into the [`Registry`] every tick.
//! It also serves what cflib's `Crazyflie` and crazyflie-lib ask at connection and for
//! logging ([`services`]: platform version, memories, log and parameter TOCs, log blocks,
//! parameter reads and writes), with the supervisor's state bits (`supervisor.info`:
//! armed, flying, locked after an emergency stop, crashed after falling with its motors
//! off) and the battery (`pm.vbat`) taken from the simulated state.
//! Must not touch: the gateway (it only sees the socket).
//!
//! Packets are decoded with the gateway's own pure codec
//! ([`crate::link::crtp::packet::decode`]); the interop tests check those layouts against
//! cflib, so the sim and the real peer agree.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rand::SeedableRng;
use tokio::net::UdpSocket;
use tokio::sync::watch;

use super::dynamics::{DynamicsParams, Vehicle};
use super::{BodyState, Faults, Registry, Way};
use crate::frames::Arena3;
use crate::link::crtp::packet::{self, Incoming};
use crate::link::crtp::supervisor::SupervisorBits;

pub mod services;
use services::Services;

/// Physics step (s): 100 Hz.
pub const DT: f64 = 0.01;
/// A low-level setpoint older than this makes the commander level out (s).
pub const WATCHDOG_LEVEL_OUT: f64 = 0.5;
/// ... and older than this cuts the motors (s).
pub const WATCHDOG_SHUTDOWN: f64 = 2.0;
/// Once armed, the emergency-stop watchdog trips after this gap (s).
pub const ESTOP_WATCHDOG: f64 = 1.0;
/// Position-hold gain of the simulated controllers (1/s).
const HOLD_KP: f64 = 2.0;
/// Below this height the vehicle counts as on the ground (m).
const GROUND: f64 = 0.02;
/// Battery: full charge (V), drain while the motors run (V/s), and the floor (V).
const VBAT_FULL: f64 = 4.15;
const VBAT_DRAIN: f64 = 0.002;
const VBAT_EMPTY: f64 = 3.0;

/// Options of a simulated Crazyflie.
#[derive(Debug, Clone)]
pub struct SimCfOptions {
    /// Mocap body name it registers under.
    pub name: String,
    /// Where it starts (on the ground).
    pub start: Arena3,
}

/// A snapshot of the simulated firmware, for tests and logs.
#[derive(Debug, Clone, PartialEq)]
pub struct SimCfStatus {
    /// "idle", "setpoint", "level-out", "hl-takeoff", "hl-hold", "hl-land", "hl-goto",
    /// "motors-off" (falling) or "emergency-stopped".
    pub mode: &'static str,
    pub armed: bool,
    pub emergency_stopped: bool,
    /// Simulated seconds since spawn.
    pub sim_time: f64,
    pub position: Arena3,
    pub velocity: Arena3,
    /// Datagrams taken in (after injected loss), malformed ones among them, and
    /// well-formed packets it does not act on (legacy setpoint types, other ports).
    pub packets_in: u64,
    pub packets_malformed: u64,
    pub packets_ignored: u64,
    /// Low-level setpoints acted on.
    pub setpoints: u64,
    /// External positions received, and the last one.
    pub extpos_count: u64,
    pub last_extpos: Option<Arena3>,
    /// A setpoint arrived before any external position (it still flew).
    pub setpoint_without_extpos: bool,
    /// Simulated time the emergency stop arrived, and the motors stopped.
    pub estop_at: Option<f64>,
    pub motors_off_at: Option<f64>,
    /// Who it last heard from (it answers that address).
    pub last_peer: Option<SocketAddr>,
    /// The firmware's own failsafes that fired, with the height (m) they fired at: the
    /// commander watchdog cutting the motors, the emergency-stop watchdog.
    pub failsafes: Vec<(&'static str, f64)>,
    /// It hit the ground with its motors off (cleared by the next flight command, unless
    /// emergency-stopped: then only a restart clears it).
    pub crashed: bool,
    /// What its supervisor reports (`supervisor.info`), and its battery (`pm.vbat`, V).
    pub supervisor_info: u16,
    pub battery_v: f64,
    /// Its supervisor found it tumbled (cleared by the next flight command).
    pub tumbled: bool,
}

/// A fault of the Crazyflie's supervisor, injected by a test.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SupervisorFault {
    /// Locked, as after an emergency stop: only a restart frees it.
    Locked,
    /// Tumbled: motors off until the next flight command.
    Tumbled,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum LowLevel {
    Velocity(Arena3),
    /// vx, vy (body = world, yaw 0), height.
    Hover {
        vx: f64,
        vy: f64,
        z: f64,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Ctl {
    Idle,
    /// Streaming low-level setpoints; `level_z` is the height held once levelled out.
    Setpoint {
        sp: LowLevel,
        at: f64,
        level_z: Option<f64>,
    },
    HlTakeoff {
        z: f64,
        rate: f64,
    },
    HlHold {
        pos: Arena3,
    },
    HlLand {
        z: f64,
        rate: f64,
    },
    HlGoTo {
        from: Arena3,
        to: Arena3,
        t0: f64,
        duration: f64,
    },
    /// Motors off, falling until the ground.
    MotorsOff,
}

struct Cf {
    name: String,
    dynamics: DynamicsParams,
    vehicle: Vehicle,
    ctl: Ctl,
    status: SimCfStatus,
    estop_wd_last: Option<f64>,
    /// Log blocks and parameters.
    services: Services,
    /// The motors went off in the air: it is falling.
    falling: bool,
}

impl Cf {
    fn now(&self) -> f64 {
        self.status.sim_time
    }

    fn motors_off(&mut self) {
        if self.ctl != Ctl::MotorsOff {
            self.falling = self.airborne();
            self.ctl = Ctl::MotorsOff;
            self.status.armed = false;
            self.status.motors_off_at = Some(self.now());
        }
    }

    fn emergency_stop(&mut self, why: &str) {
        if !self.status.emergency_stopped {
            tracing::warn!(name = %self.name, why, "sim Crazyflie emergency stop");
            self.status.emergency_stopped = true;
            self.status.estop_at = Some(self.now());
        }
        self.motors_off();
    }

    fn airborne(&self) -> bool {
        self.vehicle.position.z > GROUND
    }

    /// Whether the motors run under a controller ("is flying" to the supervisor).
    fn flying(&self) -> bool {
        self.status.armed && !matches!(self.ctl, Ctl::Idle | Ctl::MotorsOff)
    }

    /// The supervisor's state bits, from the simulated state (no auto-arm: "armed" is
    /// set by a flight command and cleared when the motors stop).
    fn supervisor_info(&self) -> u16 {
        let locked = self.status.emergency_stopped;
        let mut b = 0;
        if !locked && !self.status.crashed {
            b |= SupervisorBits::CAN_BE_ARMED | SupervisorBits::CAN_FLY;
        }
        if self.status.armed {
            b |= SupervisorBits::IS_ARMED;
        }
        if self.flying() {
            b |= SupervisorBits::IS_FLYING;
        }
        if locked {
            b |= SupervisorBits::IS_LOCKED;
        }
        if self.status.crashed {
            b |= SupervisorBits::IS_CRASHED;
        }
        if self.status.tumbled {
            b |= SupervisorBits::IS_TUMBLED;
        }
        b
    }

    /// The log variables now.
    fn sample(&self) -> services::Sample {
        services::Sample {
            supervisor_info: self.status.supervisor_info,
            vbat: self.status.battery_v as f32,
            z: self.vehicle.position.z as f32,
        }
    }

    /// Applies one decoded packet; returns whether it was acted on.
    fn apply(&mut self, pk: Incoming) -> bool {
        let t = self.now();
        if self.status.emergency_stopped {
            // Latched until restart: only the link layer still answers.
            return false;
        }
        let low_level = matches!(self.ctl, Ctl::Setpoint { .. });
        match pk {
            Incoming::VelocityWorld { v, .. } => {
                let v = Arena3::new(v[0] as f64, v[1] as f64, v[2] as f64);
                self.setpoint(LowLevel::Velocity(v), t);
            }
            Incoming::Hover { vx, vy, z, .. } => {
                let sp = LowLevel::Hover {
                    vx: vx as f64,
                    vy: vy as f64,
                    z: z as f64,
                };
                self.setpoint(sp, t);
            }
            Incoming::Stop => {
                self.status.setpoints += 1;
                self.motors_off();
            }
            Incoming::NotifySetpointStop { .. } => {
                if low_level {
                    self.ctl = if self.airborne() {
                        Ctl::HlHold {
                            pos: self.vehicle.position,
                        }
                    } else {
                        Ctl::Idle
                    };
                }
            }
            // Low-level setpoints outrank the high-level commander until notify-stop.
            Incoming::HlTakeoff { .. } | Incoming::HlLand { .. } | Incoming::HlGoTo { .. }
                if low_level =>
            {
                return false
            }
            Incoming::HlTakeoff {
                height, duration, ..
            } => {
                let z = height as f64;
                if !z.is_finite() {
                    return false;
                }
                let rate = vertical_rate(z - self.vehicle.position.z, duration);
                self.status.armed = true;
                self.status.crashed = false;
                self.ctl = Ctl::HlTakeoff { z, rate };
            }
            Incoming::HlLand {
                height, duration, ..
            } => {
                let z = height as f64;
                if !z.is_finite() || !self.status.armed {
                    return false;
                }
                let rate = vertical_rate(self.vehicle.position.z - z, duration);
                self.ctl = Ctl::HlLand { z, rate };
            }
            Incoming::HlGoTo {
                relative,
                pos,
                duration,
                ..
            } => {
                let p = Arena3::new(pos[0] as f64, pos[1] as f64, pos[2] as f64);
                if !(p.norm().is_finite() && self.status.armed) {
                    return false;
                }
                let here = self.vehicle.position;
                let to = if relative {
                    Arena3::new(here.x + p.x, here.y + p.y, here.z + p.z)
                } else {
                    p
                };
                let duration = if duration.is_finite() {
                    (duration as f64).max(0.1)
                } else {
                    1.0
                };
                self.ctl = Ctl::HlGoTo {
                    from: here,
                    to,
                    t0: t,
                    duration,
                };
            }
            Incoming::HlStop { .. } => self.motors_off(),
            Incoming::ExtPos { pos } | Incoming::ExtPose { pos, .. } => {
                self.status.extpos_count += 1;
                self.status.last_extpos =
                    Some(Arena3::new(pos[0] as f64, pos[1] as f64, pos[2] as f64));
            }
            Incoming::EmergencyStop => self.emergency_stop("emergency-stop packet"),
            Incoming::EmergencyStopWatchdog => self.estop_wd_last = Some(t),
            Incoming::OtherSetpoint { .. }
            | Incoming::HlOther { .. }
            | Incoming::LocOther { .. }
            | Incoming::PackedExtPos { .. }
            | Incoming::Unhandled { .. }
            | Incoming::Echo
            | Incoming::Null => return false,
        }
        true
    }

    fn setpoint(&mut self, sp: LowLevel, t: f64) {
        let finite = match sp {
            LowLevel::Velocity(v) => v.norm().is_finite(),
            LowLevel::Hover { vx, vy, z } => (vx + vy + z).is_finite(),
        };
        if !finite {
            return;
        }
        self.status.setpoints += 1;
        if self.status.extpos_count == 0 && !self.status.setpoint_without_extpos {
            self.status.setpoint_without_extpos = true;
            tracing::warn!(name = %self.name, "setpoint before any external position");
        }
        self.status.armed = true;
        self.status.crashed = false;
        self.status.tumbled = false;
        self.ctl = Ctl::Setpoint {
            sp,
            at: t,
            level_z: None,
        };
    }

    /// One 10 ms physics step.
    fn step(&mut self) {
        self.status.sim_time += DT;
        let t = self.now();
        if let Some(last) = self.estop_wd_last {
            if t - last > ESTOP_WATCHDOG && !self.status.emergency_stopped {
                let z = self.vehicle.position.z;
                self.status.failsafes.push(("emergency-stop watchdog", z));
                self.emergency_stop("emergency-stop watchdog");
            }
        }
        let here = self.vehicle.position;
        let hold = |p: Arena3| {
            Arena3::new(
                HOLD_KP * (p.x - here.x),
                HOLD_KP * (p.y - here.y),
                HOLD_KP * (p.z - here.z),
            )
        };
        let target = match self.ctl {
            Ctl::Idle | Ctl::MotorsOff => None,
            Ctl::Setpoint { sp, at, level_z } => {
                let age = t - at;
                if age > WATCHDOG_SHUTDOWN {
                    tracing::warn!(name = %self.name, "commander watchdog: motors off");
                    self.status
                        .failsafes
                        .push(("commander watchdog: motors off", here.z));
                    self.motors_off();
                    None
                } else if age > WATCHDOG_LEVEL_OUT {
                    let z = level_z.unwrap_or(here.z);
                    self.ctl = Ctl::Setpoint {
                        sp,
                        at,
                        level_z: Some(z),
                    };
                    Some(Arena3::new(0.0, 0.0, HOLD_KP * (z - here.z)))
                } else {
                    Some(match sp {
                        LowLevel::Velocity(v) => v,
                        LowLevel::Hover { vx, vy, z } => {
                            Arena3::new(vx, vy, (HOLD_KP * (z - here.z)).clamp(-1.0, 1.0))
                        }
                    })
                }
            }
            Ctl::HlTakeoff { z, rate } => {
                if (z - here.z).abs() < 0.01 {
                    self.ctl = Ctl::HlHold {
                        pos: Arena3::new(here.x, here.y, z),
                    };
                }
                Some(Arena3::new(
                    0.0,
                    0.0,
                    (HOLD_KP * (z - here.z)).clamp(-rate, rate),
                ))
            }
            Ctl::HlHold { pos } => Some(hold(pos)),
            Ctl::HlLand { z, rate } => {
                if here.z <= z + 0.01 || here.z <= GROUND {
                    if z <= 0.05 {
                        // Landed: motors off, disarmed, on the ground.
                        self.vehicle.position.z = 0.0;
                        self.vehicle.velocity = Arena3::default();
                        self.ctl = Ctl::Idle;
                        self.status.armed = false;
                        self.status.motors_off_at = Some(t);
                        None
                    } else {
                        self.ctl = Ctl::HlHold {
                            pos: Arena3::new(here.x, here.y, z),
                        };
                        Some(Arena3::default())
                    }
                } else {
                    Some(Arena3::new(0.0, 0.0, -rate))
                }
            }
            Ctl::HlGoTo {
                from,
                to,
                t0,
                duration,
            } => {
                let s = ((t - t0) / duration).clamp(0.0, 1.0);
                let p = Arena3::new(
                    from.x + (to.x - from.x) * s,
                    from.y + (to.y - from.y) * s,
                    from.z + (to.z - from.z) * s,
                );
                if s >= 1.0 {
                    self.ctl = Ctl::HlHold { pos: to };
                }
                Some(hold(p))
            }
        };
        match target {
            Some(v) => self.vehicle.step(v, DT, &self.dynamics),
            None => self.vehicle.fall(DT),
        }
        if self.falling && self.vehicle.position.z <= 0.0 {
            self.falling = false;
            self.status.crashed = true;
        }
        if self.ctl == Ctl::MotorsOff
            && self.vehicle.position.z <= 0.0
            && !self.status.emergency_stopped
        {
            self.ctl = Ctl::Idle;
        }
        if self.flying() {
            self.status.battery_v = (self.status.battery_v - VBAT_DRAIN * DT).max(VBAT_EMPTY);
        }
        self.status.supervisor_info = self.supervisor_info();
        self.status.position = self.vehicle.position;
        self.status.velocity = self.vehicle.velocity;
        self.status.mode = self.mode();
    }

    fn mode(&self) -> &'static str {
        if self.status.emergency_stopped {
            return "emergency-stopped";
        }
        match self.ctl {
            Ctl::Idle => "idle",
            Ctl::Setpoint {
                level_z: Some(_), ..
            } => "level-out",
            Ctl::Setpoint { .. } => "setpoint",
            Ctl::HlTakeoff { .. } => "hl-takeoff",
            Ctl::HlHold { .. } => "hl-hold",
            Ctl::HlLand { .. } => "hl-land",
            Ctl::HlGoTo { .. } => "hl-goto",
            Ctl::MotorsOff => "motors-off",
        }
    }

    fn body(&self) -> BodyState {
        BodyState {
            position: self.vehicle.position,
            velocity: self.vehicle.velocity,
            orientation: [0.0, 0.0, 0.0, 1.0],
            armed: self.status.armed,
        }
    }
}

/// Climb or descent rate for `dist` metres in `duration` seconds (m/s, 0.05..=1.0).
fn vertical_rate(dist: f64, duration: f32) -> f64 {
    let d = duration as f64;
    let r = if d.is_finite() && d > 0.0 {
        dist.abs() / d
    } else {
        0.3
    };
    if r.is_finite() {
        r.clamp(0.05, 1.0)
    } else {
        0.3
    }
}

/// A running simulated Crazyflie.
pub struct SimCf {
    /// The UDP address it listens on (give the gateway `udp://` this address).
    pub addr: SocketAddr,
    pub faults: Arc<Faults>,
    cf: Arc<Mutex<Cf>>,
    stop: watch::Sender<bool>,
}

impl SimCf {
    /// Binds `bind` (port 0 for any) and starts the vehicle's tasks.
    pub async fn spawn(
        bind: SocketAddr,
        opts: SimCfOptions,
        registry: Registry,
    ) -> std::io::Result<SimCf> {
        SimCf::spawn_with_dynamics(bind, opts, registry, DynamicsParams::default()).await
    }

    /// [`SimCf::spawn`] with a chosen vehicle model.
    pub async fn spawn_with_dynamics(
        bind: SocketAddr,
        opts: SimCfOptions,
        registry: Registry,
        dynamics: DynamicsParams,
    ) -> std::io::Result<SimCf> {
        let sock = Arc::new(UdpSocket::bind(bind).await?);
        let addr = sock.local_addr()?;
        let faults = Faults::new();
        let start = Arena3::new(opts.start.x, opts.start.y, opts.start.z.max(0.0));
        let cf = Cf {
            name: opts.name.clone(),
            dynamics,
            vehicle: Vehicle::at(start),
            ctl: Ctl::Idle,
            status: SimCfStatus {
                mode: "idle",
                armed: false,
                emergency_stopped: false,
                sim_time: 0.0,
                position: start,
                velocity: Arena3::default(),
                packets_in: 0,
                packets_malformed: 0,
                packets_ignored: 0,
                setpoints: 0,
                extpos_count: 0,
                last_extpos: None,
                setpoint_without_extpos: false,
                estop_at: None,
                motors_off_at: None,
                last_peer: None,
                failsafes: Vec::new(),
                crashed: false,
                supervisor_info: SupervisorBits::CAN_BE_ARMED | SupervisorBits::CAN_FLY,
                battery_v: VBAT_FULL,
                tumbled: false,
            },
            estop_wd_last: None,
            services: Services::default(),
            falling: false,
        };
        registry.set(&opts.name, cf.body());
        let cf = Arc::new(Mutex::new(cf));
        let (stop, _) = watch::channel(false);
        tokio::spawn(physics(cf.clone(), registry, stop.subscribe()));
        tokio::spawn(logger(
            cf.clone(),
            sock.clone(),
            faults.clone(),
            stop.subscribe(),
            addr.port(),
        ));
        tokio::spawn(radio(
            cf.clone(),
            sock,
            faults.clone(),
            stop.subscribe(),
            addr.port(),
        ));
        tracing::info!(name = %opts.name, %addr, "sim Crazyflie up");
        Ok(SimCf {
            addr,
            faults,
            cf,
            stop,
        })
    }

    /// A fault its supervisor reports (motors off at once).
    pub fn supervisor_fault(&self, fault: SupervisorFault) {
        let mut cf = lock(&self.cf);
        let z = cf.vehicle.position.z;
        match fault {
            SupervisorFault::Locked => {
                cf.status.failsafes.push(("supervisor locked", z));
                cf.emergency_stop("supervisor locked");
            }
            SupervisorFault::Tumbled => {
                tracing::warn!(name = %cf.name, "sim Crazyflie tumbled: motors off");
                cf.status.failsafes.push(("supervisor: tumbled", z));
                cf.status.tumbled = true;
                cf.motors_off();
            }
        }
    }

    /// Sets its battery's voltage (`pm.vbat`; it drains on from there while flying).
    pub fn set_battery_v(&self, v: f64) {
        lock(&self.cf).status.battery_v = v;
    }

    /// The firmware's state now.
    pub fn status(&self) -> SimCfStatus {
        lock(&self.cf).status.clone()
    }

    /// The `udp://` URI the gateway should use.
    pub fn uri(&self) -> String {
        format!("udp://{}", self.addr)
    }

    /// Stops the vehicle's tasks (the body stays in the registry where it was).
    pub fn shutdown(&self) {
        self.stop.send_replace(true);
    }
}

impl Drop for SimCf {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn lock(cf: &Mutex<Cf>) -> std::sync::MutexGuard<'_, Cf> {
    cf.lock().unwrap_or_else(|p| p.into_inner())
}

async fn until_stopped(mut rx: watch::Receiver<bool>) {
    let _ = rx.wait_for(|s| *s).await.map(|_| ());
}

async fn physics(cf: Arc<Mutex<Cf>>, registry: Registry, stop: watch::Receiver<bool>) {
    let stop = until_stopped(stop);
    tokio::pin!(stop);
    let mut tick = tokio::time::interval(Duration::from_secs_f64(DT));
    loop {
        tokio::select! {
            _ = &mut stop => break,
            _ = tick.tick() => {}
        }
        let mut c = lock(&cf);
        c.step();
        registry.set(&c.name, c.body());
    }
}

/// Sends the started log blocks' data to whoever the vehicle last heard, every 10 ms of
/// wall time at each block's period in simulated time.
async fn logger(
    cf: Arc<Mutex<Cf>>,
    sock: Arc<UdpSocket>,
    faults: Arc<Faults>,
    stop: watch::Receiver<bool>,
    seed: u16,
) {
    let stop = until_stopped(stop);
    tokio::pin!(stop);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0x05EE_D106 ^ u64::from(seed));
    let mut tick = tokio::time::interval(Duration::from_secs_f64(DT));
    loop {
        tokio::select! {
            _ = &mut stop => break,
            _ = tick.tick() => {}
        }
        let (peer, packets) = {
            let mut c = lock(&cf);
            let (now, sample) = (c.now(), c.sample());
            (c.status.last_peer, c.services.due(now, &sample))
        };
        let Some(peer) = peer else { continue };
        if faults.is_dead() {
            continue;
        }
        for pk in packets {
            if !faults.drop_packet(&mut rng, Way::Out, crtp_kind(&pk)) {
                let _ = sock.send_to(&pk, peer).await;
            }
        }
    }
}

/// A CRTP packet's port and channel (its header without the link bits), for the loss
/// faults' count per kind.
fn crtp_kind(packet: &[u8]) -> u32 {
    packet.first().map_or(0x100, |h| u32::from(h & 0xF3))
}

async fn radio(
    cf: Arc<Mutex<Cf>>,
    sock: Arc<UdpSocket>,
    faults: Arc<Faults>,
    stop: watch::Receiver<bool>,
    seed: u16,
) {
    let stop = until_stopped(stop);
    tokio::pin!(stop);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0x5EED_CF00 ^ seed as u64);
    let mut buf = [0u8; 2048];
    loop {
        let (n, src) = tokio::select! {
            _ = &mut stop => break,
            r = sock.recv_from(&mut buf) => match r {
                Ok(x) => x,
                Err(e) => {
                    // ICMP errors from a vanished peer: keep listening.
                    tracing::debug!(error = %e, "sim Crazyflie receive error");
                    continue;
                }
            },
        };
        let kind = crtp_kind(buf.get(..n).unwrap_or_default());
        if faults.is_dead() || faults.drop_packet(&mut rng, Way::In, kind) {
            continue;
        }
        let bytes = buf.get(..n).unwrap_or_default();
        let service = bytes
            .split_first()
            .filter(|_| packet::well_formed(bytes))
            .map(|(h, d)| (packet::split_header(*h), d))
            .filter(|((port, channel), _)| Services::serves(*port, *channel));
        let replies = {
            let mut c = lock(&cf);
            c.status.packets_in += 1;
            c.status.last_peer = Some(src);
            if let Some(((port, channel), d)) = service {
                let now = c.now();
                c.services.handle(port, channel, d, now)
            } else {
                match packet::decode(bytes) {
                    Err(e) => {
                        c.status.packets_malformed += 1;
                        tracing::debug!(error = %e, %src, "sim Crazyflie dropped a malformed packet");
                        vec![]
                    }
                    // The link layer answers: echo back, and answer the null probe.
                    Ok(Incoming::Echo) | Ok(Incoming::Null) => vec![bytes.to_vec()],
                    Ok(pk) => {
                        if !c.apply(pk) {
                            c.status.packets_ignored += 1;
                        }
                        vec![]
                    }
                }
            }
        };
        for reply in replies {
            if faults.drop_packet(&mut rng, Way::Out, crtp_kind(&reply)) {
                continue;
            }
            let latency = faults.latency();
            if latency.is_zero() {
                let _ = sock.send_to(&reply, src).await;
            } else {
                let sock = sock.clone();
                tokio::spawn(async move {
                    tokio::time::sleep(latency).await;
                    let _ = sock.send_to(&reply, src).await;
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cf() -> Cf {
        Cf {
            name: "t".into(),
            dynamics: DynamicsParams::default(),
            vehicle: Vehicle::at(Arena3::default()),
            ctl: Ctl::Idle,
            status: SimCfStatus {
                mode: "idle",
                armed: false,
                emergency_stopped: false,
                sim_time: 0.0,
                position: Arena3::default(),
                velocity: Arena3::default(),
                packets_in: 0,
                packets_malformed: 0,
                packets_ignored: 0,
                setpoints: 0,
                extpos_count: 0,
                last_extpos: None,
                setpoint_without_extpos: false,
                estop_at: None,
                motors_off_at: None,
                last_peer: None,
                failsafes: Vec::new(),
                crashed: false,
                supervisor_info: SupervisorBits::CAN_BE_ARMED | SupervisorBits::CAN_FLY,
                battery_v: VBAT_FULL,
                tumbled: false,
            },
            estop_wd_last: None,
            services: Services::default(),
            falling: false,
        }
    }

    fn feed(c: &mut Cf, pk: Vec<u8>) -> bool {
        c.apply(packet::decode(&pk).expect("valid packet"))
    }

    fn run(c: &mut Cf, seconds: f64) {
        for _ in 0..(seconds / DT).round() as usize {
            c.step();
        }
    }

    #[test]
    fn takeoff_hold_land_disarm() {
        let mut c = cf();
        assert!(feed(&mut c, packet::hl_takeoff(0, 1.0, 0.0, true, 2.0)));
        run(&mut c, 4.0);
        assert!(
            (c.vehicle.position.z - 1.0).abs() < 0.03,
            "{:?}",
            c.vehicle.position
        );
        assert_eq!(c.mode(), "hl-hold");
        assert!(feed(&mut c, packet::hl_land(0, 0.0, 0.0, true, 2.0)));
        run(&mut c, 5.0);
        assert_eq!(c.vehicle.position.z, 0.0);
        assert!(!c.status.armed);
        assert_eq!(c.mode(), "idle");
    }

    #[test]
    fn hover_setpoint_and_the_commander_watchdog() {
        let mut c = cf();
        for _ in 0..300 {
            feed(&mut c, packet::hover(0.3, 0.0, 0.0, 0.8));
            run(&mut c, 0.01);
        }
        assert!(
            (c.vehicle.position.z - 0.8).abs() < 0.05,
            "{:?}",
            c.vehicle.position
        );
        assert!(c.vehicle.position.x > 0.4);
        assert!(c.status.setpoint_without_extpos);
        run(&mut c, 0.6);
        assert_eq!(c.mode(), "level-out");
        let z = c.vehicle.position.z;
        run(&mut c, 1.0);
        assert!(c.vehicle.velocity.x.abs() < 0.05 && (c.vehicle.position.z - z).abs() < 0.05);
        run(&mut c, 0.5);
        assert!(!c.status.armed);
        run(&mut c, 1.0);
        assert_eq!(c.vehicle.position.z, 0.0);
    }

    #[test]
    fn emergency_stop_latches_and_its_watchdog_trips() {
        let mut c = cf();
        feed(&mut c, packet::hl_takeoff(0, 1.0, 0.0, true, 2.0));
        run(&mut c, 3.0);
        feed(&mut c, packet::emergency_stop_watchdog());
        run(&mut c, 0.9);
        assert!(!c.status.emergency_stopped);
        run(&mut c, 0.2);
        assert!(c.status.emergency_stopped && !c.status.armed);
        assert!(!feed(&mut c, packet::hl_takeoff(0, 1.0, 0.0, true, 2.0)));
        run(&mut c, 2.0);
        assert_eq!(c.vehicle.position.z, 0.0);
        assert_eq!(c.mode(), "emergency-stopped");
    }

    #[test]
    fn notify_stop_hands_control_to_the_high_level_commander() {
        let mut c = cf();
        for _ in 0..200 {
            feed(&mut c, packet::velocity_world(0.0, 0.0, 0.5, 0.0));
            run(&mut c, 0.01);
        }
        // High-level commands are outranked while setpoints stream.
        assert!(!feed(&mut c, packet::hl_land(0, 0.0, 0.0, true, 2.0)));
        assert!(feed(&mut c, packet::notify_setpoint_stop(0)));
        assert_eq!(c.mode(), "hl-hold");
        assert!(feed(&mut c, packet::hl_land(0, 0.0, 0.0, true, 2.0)));
        run(&mut c, 5.0);
        assert_eq!(c.mode(), "idle");
        assert!(!c.status.armed);
    }
}
