//! The gateway's configuration file (TOML, SI units), validated with errors that name the
//! key and the file.

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

pub use crate::control::limits::LimitsConfig;
pub use crate::control::{ControlConfig, Role};

use crate::frames::{Arena3, AxisConvention, UpAxis};

/// Built-in default: three pursuers and an evader drone in the training arena on the
/// simulated fleet.
pub const DEFAULT_CONFIG: &str = include_str!("../../configs/default.toml");

/// Why a configuration could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("config {path}: {key}: {message}")]
    Invalid {
        path: PathBuf,
        key: String,
        message: String,
    },
}

/// One drone (or tracked evader) of the fleet.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct DroneConfig {
    pub name: String,
    pub role: Role,
    /// Link URI (`udpin:…`, `udpout:…`, `serial:…` for MAVLink; `radio://…`, `udp://…` for
    /// CRTP). Not used for a tracked evader.
    #[serde(default)]
    pub link: Option<String>,
    /// Mocap rigid-body name; defaults to `name`.
    #[serde(default)]
    pub body: Option<String>,
    /// Simulated fleet only: where it starts, arena metres [x, y]; defaults to the arena's
    /// reset rule.
    #[serde(default)]
    pub start: Option<[f64; 2]>,
}

impl DroneConfig {
    /// The mocap body name.
    pub fn body(&self) -> &str {
        self.body.as_deref().unwrap_or(&self.name)
    }
}

#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct MocapConfig {
    /// `vrpn://host:3883`, `vrpn+tcp://host:3883` or `natnet://host`.
    pub uri: String,
    /// `z-up` or `y-up` (Motive's default).
    #[serde(default)]
    pub up: UpAxis,
    /// Added to every position after the axis conversion (arena metres).
    #[serde(default)]
    pub offset: [f64; 3],
    /// A body unseen for this long is stale (ms).
    #[serde(default = "default_stale_ms")]
    pub stale_ms: u64,
    /// Simulated mocap: publish rate (Hz), position noise (m, standard deviation),
    /// latency (ms) and the probability a body is missing from a frame.
    #[serde(default = "default_sim_rate")]
    pub sim_rate_hz: f64,
    #[serde(default)]
    pub sim_noise_m: f64,
    #[serde(default)]
    pub sim_latency_ms: u64,
    #[serde(default)]
    pub sim_dropout: f64,
    /// Simulated NatNet version, 3.1 or 4.1.
    #[serde(default = "default_natnet_version")]
    pub sim_natnet_version: String,
}

fn default_stale_ms() -> u64 {
    100
}
fn default_sim_rate() -> f64 {
    120.0
}
fn default_natnet_version() -> String {
    "4.1".into()
}

#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct SafetyConfig {
    /// A drone whose mocap is stale hovers, and lands after this long (s).
    #[serde(default = "default_stale_land")]
    pub stale_land_s: f64,
    /// Setpoints never lead closer than this to the boundary (m).
    #[serde(default = "crate::control::safety::defaults::geofence_margin_m")]
    pub geofence_margin_m: f64,
    /// Inside this distance (m) two airborne pursuers may not close in on each other; inside
    /// half of it both hover. The core's 0.2 m teammate collision distance plus a braking
    /// distance.
    #[serde(default = "crate::control::safety::defaults::min_separation_m")]
    pub min_separation_m: f64,
    /// The same between a pursuer and the evader (m). Below the 0.2 m capture radius, or
    /// no pursuer could ever capture.
    #[serde(default = "crate::control::safety::defaults::evader_separation_m")]
    pub evader_separation_m: f64,
    /// Inside this distance (m) of an obstacle (or wall) sample, a drone may not move
    /// towards it. The core's 0.1 m obstacle collision distance plus a braking distance;
    /// 0 turns the standoff off.
    #[serde(default = "crate::control::safety::defaults::obstacle_margin_m")]
    pub obstacle_margin_m: f64,
    /// A link unheard for this long is lost (s): the mission aborts.
    #[serde(default = "default_link_loss")]
    pub link_loss_s: f64,
    /// Connecting and taking off must finish within this long (s).
    #[serde(default = "default_setup_timeout")]
    pub setup_timeout_s: f64,
    /// Positioning (flying every drone to its mission start) must finish within this long
    /// (s); past it the mission fails safe (hover, land, `failed`).
    #[serde(default = "default_positioning_timeout")]
    pub positioning_timeout_s: f64,
    /// Every drone must confirm it is down within this long after the land command (s);
    /// past it the mission ends `landing_timeout` and nothing takes off until an operator
    /// releases the hold.
    #[serde(default = "default_land_timeout")]
    pub land_timeout_s: f64,
    /// A control tick's decision (policy inference and the end-game's planning) must come
    /// within this many control periods; past it every drone hovers at once and the
    /// mission fails (lands, `failed`), and the late decision is dropped. The setpoint
    /// watchdog hovers a drone whose setpoint is 3 periods old, so the default (3) fails
    /// the mission as the watchdog takes over.
    #[serde(default = "default_decision_deadline")]
    pub decision_deadline_periods: f64,
    /// A control tick that runs this many control periods later than it should (the
    /// gateway was frozen: a suspended laptop, a stopped process) ends the mission
    /// (`gateway_stalled`): the vehicles have very likely acted on their own meanwhile,
    /// so nothing is sent from the state held before the gap; the links read every
    /// vehicle afresh and what still flies lands.
    #[serde(default = "default_stall_periods")]
    pub stall_periods: f64,
    /// What a mission does when one of its drones is lost to it (a failsafe, a disarm,
    /// its safety pilot's takeover): `land_all` (the rest of the fleet lands) or
    /// `continue` (the rest flies on without it, while a pursuer is still commanded).
    #[serde(default)]
    pub on_vehicle_lost: OnVehicleLost,
    /// Pre-flight: the least link quality (0 to 1, as the dashboard shows it) a drone may
    /// take off with.
    #[serde(default = "default_min_link_quality")]
    pub min_link_quality: f64,
    /// Pre-flight: the least battery voltage a drone may take off with, per kind of
    /// vehicle (0: not checked). A Crazyflie has one cell; a PX4's or ArduPilot's pack
    /// depends on the vehicle (and its own battery failsafe watches it in flight), so it
    /// is off unless set.
    #[serde(default)]
    pub min_battery_v: BatteryVolts,
    /// In flight: a drone whose battery falls below this (per kind; 0: not watched) is
    /// landed by the gateway and lost to the mission (reason `battery`). A PX4's or
    /// ArduPilot's own battery failsafe lands it too (a `failsafe` loss), so it is off for
    /// them unless set.
    #[serde(default = "default_land_battery_v")]
    pub land_battery_v: BatteryVolts,
}

/// `[safety] min_battery_v = { crazyflie = 3.5, mavlink = 14.0 }`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct BatteryVolts {
    #[serde(default = "default_crazyflie_min_v")]
    pub crazyflie: f64,
    #[serde(default)]
    pub mavlink: f64,
}

impl Default for BatteryVolts {
    fn default() -> Self {
        BatteryVolts {
            crazyflie: default_crazyflie_min_v(),
            mavlink: 0.0,
        }
    }
}

/// A Crazyflie 2.x's single cell, charged enough to fly a trial (Bitcraze's client warns
/// at 3.2 V under load; at rest 3.5 V leaves a few minutes).
fn default_crazyflie_min_v() -> f64 {
    3.5
}

/// A Crazyflie's cell under load: Bitcraze's firmware calls 3.0 V critical and lands
/// itself there; 3.1 V leaves the gateway's landing a margin.
fn default_land_battery_v() -> BatteryVolts {
    BatteryVolts {
        crazyflie: 3.1,
        mavlink: 0.0,
    }
}

fn default_min_link_quality() -> f64 {
    0.5
}

/// `[safety] on_vehicle_lost`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum OnVehicleLost {
    /// The mission ends `vehicle_lost` and every drone still the gateway's lands.
    #[default]
    LandAll,
    /// The mission goes on with the drones still the gateway's (the lost one stays in the
    /// policy's view where mocap sees it); with no pursuer left it ends as `land_all`.
    Continue,
}

fn default_stall_periods() -> f64 {
    10.0
}

fn default_decision_deadline() -> f64 {
    3.0
}

fn default_stale_land() -> f64 {
    1.0
}
fn default_link_loss() -> f64 {
    2.0
}
fn default_setup_timeout() -> f64 {
    30.0
}
fn default_land_timeout() -> f64 {
    30.0
}
fn default_positioning_timeout() -> f64 {
    120.0
}

impl Default for SafetyConfig {
    fn default() -> Self {
        SafetyConfig {
            stale_land_s: default_stale_land(),
            geofence_margin_m: crate::control::safety::defaults::geofence_margin_m(),
            min_separation_m: crate::control::safety::defaults::min_separation_m(),
            evader_separation_m: crate::control::safety::defaults::evader_separation_m(),
            obstacle_margin_m: crate::control::safety::defaults::obstacle_margin_m(),
            link_loss_s: default_link_loss(),
            setup_timeout_s: default_setup_timeout(),
            positioning_timeout_s: default_positioning_timeout(),
            land_timeout_s: default_land_timeout(),
            decision_deadline_periods: default_decision_deadline(),
            stall_periods: default_stall_periods(),
            on_vehicle_lost: OnVehicleLost::default(),
            min_link_quality: default_min_link_quality(),
            min_battery_v: BatteryVolts::default(),
            land_battery_v: default_land_battery_v(),
        }
    }
}

/// Dynamics of the simulated vehicles (`--sim` and `dacoop sim` only).
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// Velocity-tracking time constant (s).
    #[serde(default = "default_tau")]
    pub tau_s: f64,
    /// Acceleration limit (m/s²).
    #[serde(default = "default_accel")]
    pub accel_limit_mps2: f64,
}

fn default_tau() -> f64 {
    0.1
}
fn default_accel() -> f64 {
    4.0
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            tau_s: default_tau(),
            accel_limit_mps2: default_accel(),
        }
    }
}

/// The whole file.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct GatewayConfig {
    /// A built-in arena name or an arena file (relative paths are relative to this file).
    #[serde(default = "default_arena")]
    pub arena: String,
    /// An ONNX model path, or `apf` for the fixed-parameter baseline.
    #[serde(default = "default_policy")]
    pub policy: String,
    /// λ and η of the `apf` baseline.
    #[serde(default = "default_lambda")]
    pub apf_lambda: f64,
    #[serde(default = "default_eta")]
    pub apf_eta: f64,
    /// Control rate (Hz); the policy's step is 1/rate.
    #[serde(default = "default_rate")]
    pub rate_hz: f64,
    /// Flight altitude (m).
    #[serde(default = "default_altitude")]
    pub altitude_m: f64,
    #[serde(default = "default_pursuer_speed")]
    pub pursuer_speed_mps: f64,
    #[serde(default = "default_evader_speed")]
    pub evader_speed_mps: f64,
    /// A pursuit longer than this is a timeout (s).
    #[serde(default = "default_max_duration")]
    pub max_duration_s: f64,
    /// Seed for the evader's zigzag and the simulated fleet's start positions.
    #[serde(default)]
    pub seed: u64,
    /// Where missions are recorded.
    #[serde(default = "default_recordings")]
    pub recordings_dir: PathBuf,
    pub mocap: MocapConfig,
    #[serde(default)]
    pub safety: SafetyConfig,
    /// Lag compensation, the end-game rule and setpoint shaping.
    #[serde(default)]
    pub control: ControlConfig,
    /// The simulated vehicles' dynamics.
    #[serde(default)]
    pub sim: SimConfig,
    /// The web server of `dacoop serve`.
    #[serde(default)]
    pub server: ServerConfig,
    /// The flight envelope the config, takeoffs and missions must stay inside.
    #[serde(default)]
    pub limits: LimitsConfig,
    /// Where the pursuit starts.
    #[serde(default)]
    pub mission: MissionConfig,
    /// What a mission is recorded as, besides its JSON lines.
    #[serde(default)]
    pub recording: RecordingConfig,
    /// How a campaign's predictions are bounded.
    #[serde(default)]
    pub campaign: CampaignConfig,
    #[serde(rename = "drone")]
    pub drones: Vec<DroneConfig>,
}

/// `[campaign]`: the bound on a campaign's predictions (the validator flies every trial's
/// start twice before anything takes off).
#[derive(Debug, Clone, Deserialize, serde::Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CampaignConfig {
    /// The predictions must be done within this long (s); past it they are cancelled and
    /// the campaign fails, nothing having flown (a policy that stalls, a huge campaign on
    /// a slow machine).
    #[serde(default = "default_predict_timeout")]
    pub predict_timeout_s: f64,
}

impl Default for CampaignConfig {
    fn default() -> Self {
        CampaignConfig {
            predict_timeout_s: default_predict_timeout(),
        }
    }
}

fn default_predict_timeout() -> f64 {
    120.0
}

/// `[recording]`: the files a mission writes to `recordings_dir`.
#[derive(Debug, Clone, Deserialize, serde::Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RecordingConfig {
    /// `<id>.mcap` beside `<id>.jsonl`, for Foxglove (default true).
    #[serde(default = "default_true")]
    pub mcap: bool,
    /// How the MCAP file's chunks are compressed: `zstd` (default), `lz4` or `none`.
    #[serde(default)]
    pub compression: crate::record::Compression,
}

impl Default for RecordingConfig {
    fn default() -> Self {
        RecordingConfig {
            mcap: true,
            compression: crate::record::Compression::default(),
        }
    }
}

fn default_true() -> bool {
    true
}

/// `[mission]`: where the pursuit starts (see [`crate::gateway::starts`] and [`crate::control::positioning`]).
#[derive(Debug, Clone, Deserialize, serde::Serialize, Default, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MissionConfig {
    /// `current` (where the drones are after takeoff), `reset` (drawn from the arena's
    /// reset rule with `seed` and `episode`), or a start per commanded drone.
    #[serde(default)]
    pub start: Start,
    /// With `start = "reset"`: which episode of `seed` (the start of `dacoop validate
    /// --seed S` episode `episode`).
    #[serde(default)]
    pub episode: u64,
}

/// Where a mission's pursuit starts.
#[derive(Debug, Clone, Default, PartialEq)]
pub enum Start {
    /// Wherever the drones are after takeoff (no positioning).
    #[default]
    Current,
    /// Pursuers and evader from `World::reset` with the mission's seed and episode.
    Reset,
    /// Arena metres [x, y] per drone name: every commanded drone must have one.
    Positions(std::collections::BTreeMap<String, [f64; 2]>),
}

impl std::fmt::Display for Start {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Start::Current => f.write_str("current"),
            Start::Reset => f.write_str("reset"),
            Start::Positions(m) => {
                let parts: Vec<String> = m
                    .iter()
                    .map(|(n, p)| format!("{n}={},{}", p[0], p[1]))
                    .collect();
                f.write_str(&parts.join(";"))
            }
        }
    }
}

impl std::str::FromStr for Start {
    type Err = String;
    /// `current`, `reset`, or `NAME=X,Y;NAME=X,Y;…` (arena metres), as `dacoop run --start`
    /// takes it.
    fn from_str(s: &str) -> Result<Start, String> {
        match s.trim() {
            "current" => return Ok(Start::Current),
            "reset" => return Ok(Start::Reset),
            _ => {}
        }
        let mut m = std::collections::BTreeMap::new();
        for part in s.split(';').map(str::trim).filter(|p| !p.is_empty()) {
            let bad = || {
                format!(
                    "'{part}': expected NAME=X,Y (arena metres); the start is `current`, \
                     `reset` or NAME=X,Y;NAME=X,Y;…"
                )
            };
            let (name, xy) = part.split_once('=').ok_or_else(bad)?;
            let (x, y) = xy.split_once(',').ok_or_else(bad)?;
            let num = |v: &str| v.trim().parse::<f64>().map_err(|_| bad());
            let p = [num(x)?, num(y)?];
            if m.insert(name.trim().to_string(), p).is_some() {
                return Err(format!("'{}' is given two starts", name.trim()));
            }
        }
        if m.is_empty() {
            return Err(format!(
                "'{s}': the start is `current`, `reset` or NAME=X,Y;NAME=X,Y;…"
            ));
        }
        Ok(Start::Positions(m))
    }
}

impl serde::Serialize for Start {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Start::Current => s.serialize_str("current"),
            Start::Reset => s.serialize_str("reset"),
            Start::Positions(m) => m.serialize(s),
        }
    }
}

impl<'de> Deserialize<'de> for Start {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Start, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Start;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str(
                    "\"current\", \"reset\", or a table of drone name to [x, y] (arena metres)",
                )
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Start, E> {
                match v {
                    "current" => Ok(Start::Current),
                    "reset" => Ok(Start::Reset),
                    _ => Err(E::invalid_value(serde::de::Unexpected::Str(v), &self)),
                }
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut a: A) -> Result<Start, A::Error> {
                let mut m = std::collections::BTreeMap::new();
                while let Some((k, v)) = a.next_entry::<String, [f64; 2]>()? {
                    if m.insert(k.clone(), v).is_some() {
                        return Err(serde::de::Error::custom(format!(
                            "'{k}' is given two starts"
                        )));
                    }
                }
                Ok(Start::Positions(m))
            }
        }
        d.deserialize_any(V)
    }
}

/// `[server]`: access to the REST API and dashboard.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct ServerConfig {
    /// Required for mutating requests and the live stream when bound to a non-loopback
    /// address (never shown by the API).
    #[serde(default, skip_serializing)]
    pub token: Option<String>,
    /// Extra names the server answers to (`Host` and `Origin`), besides its bound address
    /// (and `localhost` on loopback): e.g. `["gcs.lab.example"]`. Anything else gets 403,
    /// against DNS rebinding.
    #[serde(default)]
    pub hosts: Vec<String>,
    /// Where mission `policy` model names are looked up (relative to the working
    /// directory); `serve --policies DIR` overrides it.
    #[serde(default = "default_policies_dir")]
    pub policies_dir: PathBuf,
    /// Missions kept in memory; beyond it the oldest that is not flying is forgotten (its
    /// recording stays).
    #[serde(default = "default_missions_kept")]
    pub max_missions_kept: usize,
    /// Connections served at once; a few more are kept for the emergency stop alone.
    #[serde(default = "default_max_connections")]
    pub max_connections: usize,
    /// Connections one client (an IPv4 address, or an IPv6 /64) may hold at once: one
    /// client cannot take every slot. Beyond it, as beyond `max_connections`, a connection
    /// is read first and answered only if it is the emergency stop.
    #[serde(default = "default_max_connections_per_client")]
    pub max_connections_per_client: usize,
    /// Live streams (`GET /api/v1/live`) one client may hold at once; below
    /// `max_connections_per_client`, so that viewers alone (many tabs, every user behind
    /// one proxy) never take the connections that land, abort and release need. Beyond it
    /// a stream gets 429 `too_many_streams`. Default: three quarters of
    /// `max_connections_per_client` (24 of 32); see [`ServerConfig::live_streams_per_client`].
    #[serde(default)]
    pub max_live_streams_per_client: Option<usize>,
    /// Reverse proxies (IP addresses) whose `Forwarded` / `X-Forwarded-For` name the
    /// client; from any other address those headers are ignored. A proxy's connections
    /// count against `max_connections` only, not a client's share.
    #[serde(default)]
    pub trusted_proxies: Vec<std::net::IpAddr>,
    /// A client must send a request's whole header within this long (s), or the
    /// connection is closed; idle keep-alive connections close after it too.
    #[serde(default = "default_header_timeout")]
    pub header_timeout_s: f64,
    /// Where the Foxglove live view (Foxglove WebSocket protocol) listens, e.g.
    /// `"127.0.0.1:8765"`; off when absent. `serve --foxglove` overrides it. Beyond
    /// loopback it needs the token, as the API does.
    #[serde(default)]
    pub foxglove: Option<std::net::SocketAddr>,
    /// Web apps (origins, `https://host[:port]`) whose pages may open the Foxglove live
    /// view, besides this server's own; any other `Origin` gets 403, so that no other web
    /// page in the operator's browser can read the view. Clients that send no `Origin`
    /// (Foxglove's desktop app, scripts) are not concerned.
    #[serde(default = "default_foxglove_origins")]
    pub foxglove_origins: Vec<String>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            token: None,
            hosts: Vec::new(),
            policies_dir: default_policies_dir(),
            max_missions_kept: default_missions_kept(),
            max_connections: default_max_connections(),
            max_connections_per_client: default_max_connections_per_client(),
            max_live_streams_per_client: None,
            trusted_proxies: Vec::new(),
            header_timeout_s: default_header_timeout(),
            foxglove: None,
            foxglove_origins: default_foxglove_origins(),
        }
    }
}

fn default_policies_dir() -> PathBuf {
    PathBuf::from("policies")
}
fn default_missions_kept() -> usize {
    100
}
fn default_max_connections() -> usize {
    256
}
/// A dashboard holds a few (a browser opens up to six per host, plus the live stream);
/// scripts and a benchmark's clients more.
fn default_max_connections_per_client() -> usize {
    32
}
impl ServerConfig {
    /// The live streams one client may hold: `max_live_streams_per_client`, or three
    /// quarters of `max_connections_per_client` (at least one).
    pub fn live_streams_per_client(&self) -> usize {
        self.max_live_streams_per_client
            .unwrap_or((self.max_connections_per_client * 3 / 4).max(1))
    }
}

/// Foxglove's own web app.
fn default_foxglove_origins() -> Vec<String> {
    vec!["https://app.foxglove.dev".into()]
}
fn default_header_timeout() -> f64 {
    10.0
}

fn default_arena() -> String {
    "training".into()
}
fn default_policy() -> String {
    crate::policy::DEFAULT_SPEC.into()
}
fn default_lambda() -> f64 {
    4000.0 / 7.0
}
fn default_eta() -> f64 {
    1e7
}
fn default_rate() -> f64 {
    crate::control::DEFAULT_RATE_HZ
}
fn default_altitude() -> f64 {
    0.5
}
fn default_pursuer_speed() -> f64 {
    crate::control::DEFAULT_PURSUER_SPEED_MPS
}
fn default_evader_speed() -> f64 {
    crate::control::DEFAULT_EVADER_SPEED_MPS
}
fn default_max_duration() -> f64 {
    100.0
}
fn default_recordings() -> PathBuf {
    PathBuf::from("recordings")
}

impl GatewayConfig {
    /// Reads and validates a config file.
    pub fn load(path: &Path) -> Result<GatewayConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let mut cfg = GatewayConfig::parse(&text, path)?;
        // Relative arena and policy files are relative to the config file.
        let dir = path.parent().unwrap_or(Path::new("."));
        for f in [&mut cfg.arena, &mut cfg.policy] {
            if f.ends_with(".toml") || f.ends_with(".onnx") {
                let p = Path::new(f.as_str());
                if p.is_relative() && !p.exists() && dir.join(p).exists() {
                    *f = dir.join(p).to_string_lossy().into_owned();
                }
            }
        }
        Ok(cfg)
    }

    /// The built-in default config.
    pub fn builtin() -> GatewayConfig {
        match GatewayConfig::parse(DEFAULT_CONFIG, Path::new("<built-in default>")) {
            Ok(c) => c,
            Err(e) => unreachable!("the built-in config is tested: {e}"),
        }
    }

    /// Parses and validates config text; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<GatewayConfig, ConfigError> {
        let cfg: GatewayConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string().trim_end().replace('\n', " "),
        })?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// Checks every value; errors name the key.
    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let bad = |key: &str, message: String| ConfigError::Invalid {
            path: path.to_path_buf(),
            key: key.into(),
            message,
        };
        let positive = |key: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(bad(key, format!("{v}: must be a positive number")))
            }
        };
        // Rates and durations become `Duration`s: bounded, so that every one converts.
        let within = |key: &str, v: f64, lo: f64, hi: f64, unit: &str| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(bad(key, format!("{v}: between {lo} and {hi} {unit}")))
            }
        };
        within("rate_hz", self.rate_hz, 1.0, 100.0, "Hz")?;
        within(
            "mocap.sim_rate_hz",
            self.mocap.sim_rate_hz,
            1.0,
            1000.0,
            "Hz",
        )?;
        for (key, v) in [
            ("max_duration_s", self.max_duration_s),
            ("safety.stale_land_s", self.safety.stale_land_s),
            ("safety.link_loss_s", self.safety.link_loss_s),
            ("safety.setup_timeout_s", self.safety.setup_timeout_s),
            ("safety.land_timeout_s", self.safety.land_timeout_s),
            (
                "safety.positioning_timeout_s",
                self.safety.positioning_timeout_s,
            ),
        ] {
            within(key, v, 0.001, 86_400.0, "s")?;
        }
        within(
            "safety.decision_deadline_periods",
            self.safety.decision_deadline_periods,
            1.0,
            100.0,
            "control periods",
        )?;
        within(
            "safety.min_link_quality",
            self.safety.min_link_quality,
            0.0,
            1.0,
            "",
        )?;
        for (key, v) in [
            (
                "safety.min_battery_v.crazyflie",
                self.safety.min_battery_v.crazyflie,
            ),
            (
                "safety.min_battery_v.mavlink",
                self.safety.min_battery_v.mavlink,
            ),
            (
                "safety.land_battery_v.crazyflie",
                self.safety.land_battery_v.crazyflie,
            ),
            (
                "safety.land_battery_v.mavlink",
                self.safety.land_battery_v.mavlink,
            ),
        ] {
            within(key, v, 0.0, 100.0, "V")?;
        }
        for (kind, min, land) in [
            (
                "crazyflie",
                self.safety.min_battery_v.crazyflie,
                self.safety.land_battery_v.crazyflie,
            ),
            (
                "mavlink",
                self.safety.min_battery_v.mavlink,
                self.safety.land_battery_v.mavlink,
            ),
        ] {
            if min > 0.0 && land >= min {
                return Err(bad(
                    &format!("safety.land_battery_v.{kind}"),
                    format!(
                        "{land} V: must be below safety.min_battery_v.{kind} ({min} V), or a \
                         drone that may take off lands at once"
                    ),
                ));
            }
        }
        within(
            "campaign.predict_timeout_s",
            self.campaign.predict_timeout_s,
            0.1,
            86_400.0,
            "s",
        )?;
        within(
            "safety.stall_periods",
            self.safety.stall_periods,
            2.0,
            1000.0,
            "control periods",
        )?;
        if self.mocap.stale_ms > 60_000 {
            return Err(bad(
                "mocap.stale_ms",
                format!("{}: at most 60000 ms", self.mocap.stale_ms),
            ));
        }
        positive("altitude_m", self.altitude_m)?;
        positive("pursuer_speed_mps", self.pursuer_speed_mps)?;
        positive("evader_speed_mps", self.evader_speed_mps)?;
        positive("sim.accel_limit_mps2", self.sim.accel_limit_mps2)?;
        for (key, v) in [
            ("safety.geofence_margin_m", self.safety.geofence_margin_m),
            ("safety.min_separation_m", self.safety.min_separation_m),
            (
                "safety.evader_separation_m",
                self.safety.evader_separation_m,
            ),
            ("safety.obstacle_margin_m", self.safety.obstacle_margin_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(key, format!("{v}: must be ≥ 0")));
            }
        }
        if self.safety.evader_separation_m >= 0.2 {
            return Err(bad(
                "safety.evader_separation_m",
                format!(
                    "{}: must be below the 0.2 m capture radius, or no pursuer can capture",
                    self.safety.evader_separation_m
                ),
            ));
        }
        within("control.lead_s", self.control.lead_s, 0.0, 1.0, "s")?;
        within(
            "control.endgame_ring_m",
            self.control.endgame_ring_m,
            0.05,
            0.29,
            "m (inside the 0.3 m capture radius after the first capture)",
        )?;
        within(
            "control.endgame_reach_m",
            self.control.endgame_reach_m,
            0.0,
            100.0,
            "m",
        )?;
        within(
            "control.max_accel_mps2",
            self.control.max_accel_mps2,
            0.0,
            100.0,
            "m/s² (0: off)",
        )?;
        self.validate_limits(path)?;
        if !(self.sim.tau_s.is_finite() && self.sim.tau_s >= 0.0) {
            return Err(bad("sim.tau_s", format!("{}: must be ≥ 0", self.sim.tau_s)));
        }
        if !(self.mocap.sim_dropout >= 0.0 && self.mocap.sim_dropout < 1.0) {
            return Err(bad(
                "mocap.sim_dropout",
                format!("{}: a probability in [0, 1)", self.mocap.sim_dropout),
            ));
        }
        if !matches!(self.mocap.sim_natnet_version.as_str(), "3.1" | "4.1") {
            return Err(bad(
                "mocap.sim_natnet_version",
                format!("'{}': 3.1 or 4.1", self.mocap.sim_natnet_version),
            ));
        }
        if !(self.mocap.uri.starts_with("vrpn://")
            || self.mocap.uri.starts_with("vrpn+tcp://")
            || self.mocap.uri.starts_with("natnet://"))
        {
            return Err(bad(
                "mocap.uri",
                format!(
                    "'{}': expected vrpn://, vrpn+tcp:// or natnet://",
                    self.mocap.uri
                ),
            ));
        }
        let pursuers = self
            .drones
            .iter()
            .filter(|d| d.role == Role::Pursuer)
            .count();
        if pursuers < 2 {
            return Err(bad(
                "drone",
                format!("{pursuers} pursuer(s): DACOOP-A needs at least 2"),
            ));
        }
        let evaders = self
            .drones
            .iter()
            .filter(|d| d.role != Role::Pursuer)
            .count();
        if evaders != 1 {
            return Err(bad(
                "drone",
                format!(
                    "{evaders} evaders: exactly one drone must have role evader or evader-tracked"
                ),
            ));
        }
        let mut names = std::collections::HashSet::new();
        let mut bodies = std::collections::HashSet::new();
        for (i, d) in self.drones.iter().enumerate() {
            let key = format!("drone[{i}]");
            if d.name.is_empty() || !names.insert(d.name.clone()) {
                return Err(bad(
                    &format!("{key}.name"),
                    format!("'{}': names must be non-empty and unique", d.name),
                ));
            }
            if !bodies.insert(d.body().to_string()) {
                return Err(bad(
                    &format!("{key}.body"),
                    format!("'{}' is used by two drones", d.body()),
                ));
            }
            match (&d.link, d.role) {
                (None, Role::Pursuer | Role::Evader) => {
                    return Err(bad(
                        &format!("{key}.link"),
                        format!("drone '{}' needs a link URI", d.name),
                    ))
                }
                (Some(uri), _) => {
                    let ok = ["udpin:", "udpout:", "serial:", "radio://", "udp://"]
                        .iter()
                        .any(|s| uri.starts_with(s));
                    if !ok {
                        return Err(bad(
                            &format!("{key}.link"),
                            format!("'{uri}': expected udpin:, udpout:, serial: (MAVLink) or radio://, udp:// (CRTP)"),
                        ));
                    }
                }
                _ => {}
            }
            if let Some(s) = d.start {
                if !s.iter().all(|v| v.is_finite()) {
                    return Err(bad(&format!("{key}.start"), "must be finite".into()));
                }
            }
        }
        if let Start::Positions(m) = &self.mission.start {
            for (name, p) in m {
                let key = format!("mission.start.{name}");
                match self.drones.iter().find(|d| &d.name == name) {
                    None => {
                        let names: Vec<&str> =
                            self.drones.iter().map(|d| d.name.as_str()).collect();
                        return Err(bad(
                            &key,
                            format!("no drone '{name}' (drones: {})", names.join(", ")),
                        ));
                    }
                    Some(d) if d.role == Role::EvaderTracked => {
                        return Err(bad(
                            &key,
                            format!("'{name}' is tracked only: it cannot be flown to a start"),
                        ))
                    }
                    Some(_) => {}
                }
                if !p.iter().all(|v| v.is_finite()) {
                    return Err(bad(&key, format!("{p:?}: must be finite")));
                }
            }
            for d in &self.drones {
                if d.role != Role::EvaderTracked && !m.contains_key(&d.name) {
                    return Err(bad(
                        "mission.start",
                        format!(
                            "no start for '{}': give every commanded drone one, or use \
                             \"current\" or \"reset\"",
                            d.name
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// `[limits]` and `[server]` are sane, and the configured flight is inside the limits.
    fn validate_limits(&self, path: &Path) -> Result<(), ConfigError> {
        let bad = |key: &str, message: String| ConfigError::Invalid {
            path: path.to_path_buf(),
            key: key.into(),
            message,
        };
        let l = &self.limits;
        for (key, v) in [
            ("limits.ceiling_m", l.ceiling_m),
            ("limits.min_altitude_m", l.min_altitude_m),
            ("limits.max_pursuer_speed_mps", l.max_pursuer_speed_mps),
            ("limits.max_evader_speed_mps", l.max_evader_speed_mps),
            ("limits.max_mission_s", l.max_mission_s),
            ("server.header_timeout_s", self.server.header_timeout_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(key, format!("{v}: must be a positive number")));
            }
        }
        if l.min_altitude_m >= l.ceiling_m {
            return Err(bad(
                "limits.min_altitude_m",
                format!(
                    "{}: must be below limits.ceiling_m ({})",
                    l.min_altitude_m, l.ceiling_m
                ),
            ));
        }
        for (key, v) in [
            ("server.max_missions_kept", self.server.max_missions_kept),
            ("server.max_connections", self.server.max_connections),
            (
                "server.max_connections_per_client",
                self.server.max_connections_per_client,
            ),
        ] {
            if !(1..=100_000).contains(&v) {
                return Err(bad(key, format!("{v}: between 1 and 100000")));
            }
        }
        let conns = self.server.max_connections_per_client;
        if let Some(streams) = self
            .server
            .max_live_streams_per_client
            .filter(|&n| n == 0 || n >= conns)
        {
            return Err(bad(
                "server.max_live_streams_per_client",
                format!(
                    "{streams}: between 1 and server.max_connections_per_client ({conns}) - 1, \
                     so that live streams alone never fill a client's connections"
                ),
            ));
        }
        for (i, o) in self.server.foxglove_origins.iter().enumerate() {
            let rest = o
                .strip_prefix("https://")
                .or_else(|| o.strip_prefix("http://"));
            let ok = rest.is_some_and(|r| {
                let r = r.trim_end_matches('/');
                !r.is_empty()
                    && r.chars().all(|c| {
                        c.is_ascii_alphanumeric() || matches!(c, '-' | '.' | ':' | '[' | ']')
                    })
            });
            if !ok {
                return Err(bad(
                    &format!("server.foxglove_origins[{i}]"),
                    format!("'{o}': an origin, http(s)://host[:port] (no path)"),
                ));
            }
        }
        for (i, h) in self.server.hosts.iter().enumerate() {
            let ok = !h.is_empty()
                && h.chars()
                    .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '.' | ':' | '[' | ']'));
            if !ok {
                return Err(bad(
                    &format!("server.hosts[{i}]"),
                    format!(
                        "'{h}': a host name or address, optionally with :port (no scheme, no path)"
                    ),
                ));
            }
        }
        let flight = crate::control::limits::Flight {
            altitude_m: Some(self.altitude_m),
            pursuer_speed_mps: Some(self.pursuer_speed_mps),
            evader_speed_mps: Some(self.evader_speed_mps),
            max_duration_s: Some(self.max_duration_s),
        };
        crate::control::limits::check_flight(l, &flight)
            .map_err(|e| bad(e.field, format!("{}: {}", e.value, e.rule)))
    }

    /// What the control law is told of this config's fleet: roles in config order, rate,
    /// speeds, `[safety]`'s distances and `[control]`.
    pub fn rules(&self) -> crate::control::Rules {
        let s = &self.safety;
        crate::control::Rules {
            roles: self.drones.iter().map(|d| d.role).collect(),
            rate_hz: self.rate_hz,
            pursuer_speed_mps: self.pursuer_speed_mps,
            evader_speed_mps: self.evader_speed_mps,
            safety: crate::control::SafetyRules {
                geofence_margin_m: s.geofence_margin_m,
                min_separation_m: s.min_separation_m,
                evader_separation_m: s.evader_separation_m,
                obstacle_margin_m: s.obstacle_margin_m,
            },
            control: self.control.clone(),
        }
    }

    /// The mocap-to-arena conversion.
    pub fn axes(&self) -> AxisConvention {
        let o = self.mocap.offset;
        AxisConvention {
            up: self.mocap.up,
            offset: Arena3::new(o[0], o[1], o[2]),
        }
    }

    /// The control period.
    pub fn period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.rate_hz)
    }

    /// How late a control tick may run before the gateway counts as stalled
    /// (`[safety] stall_periods`).
    pub fn stall_limit(&self) -> Duration {
        self.period().mul_f64(self.safety.stall_periods)
    }

    /// How long a control tick's decision may take (`[safety] decision_deadline_periods`).
    pub fn decision_deadline(&self) -> Duration {
        self.period().mul_f64(self.safety.decision_deadline_periods)
    }

    /// The pursuit's environment for this config: its speeds (mm/s), control step and
    /// step limit, the reference's rules otherwise.
    pub fn env(&self) -> crate::pursuit::EnvConfig {
        crate::pursuit::EnvConfig {
            pursuer_speed: self.pursuer_speed_mps * 1000.0,
            evader_speed: self.evader_speed_mps * 1000.0,
            dt: 1.0 / self.rate_hz,
            max_steps: (self.max_duration_s * self.rate_hz).round() as u32,
            ..crate::pursuit::EnvConfig::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::Rules;

    #[test]
    fn the_built_in_configs_rules_are_the_control_laws_defaults() {
        // The control law's own tests fly `Rules::team(3)`: the shipped config's fleet.
        assert_eq!(GatewayConfig::builtin().rules(), Rules::team(3));
        let mut cfg = GatewayConfig::builtin();
        cfg.safety.min_separation_m = 0.4;
        cfg.control.lead_s = 0.0;
        cfg.drones[1].role = Role::EvaderTracked;
        let r = cfg.rules();
        assert_eq!(r.safety.min_separation_m, 0.4);
        assert_eq!(r.control.lead_s, 0.0);
        assert_eq!(r.roles[1], Role::EvaderTracked);
        assert_eq!(r.max_speed(1), Some(cfg.evader_speed_mps));
        assert_eq!(r.max_speed(4), None);
    }

    #[test]
    fn live_streams_take_three_quarters_of_a_clients_connections_unless_set() {
        let mut s = GatewayConfig::builtin().server;
        assert_eq!(s.live_streams_per_client(), 24);
        s.max_connections_per_client = 4;
        assert_eq!(s.live_streams_per_client(), 3);
        s.max_connections_per_client = 1;
        assert_eq!(s.live_streams_per_client(), 1);
        s.max_live_streams_per_client = Some(7);
        assert_eq!(s.live_streams_per_client(), 7);
    }
}
