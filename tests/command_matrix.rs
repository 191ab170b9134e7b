//! Every command in every phase, under every fault: the command × phase × fault matrix.
//!
//! Each cell is one `dacoop serve --sim` process: it is brought into a phase (a mission
//! taking off, a campaign predicting, a landing nobody confirms, a shutdown in progress,
//! …), a fault may be injected through `POST /api/v1/sim/faults` or `prlimit` (a stalled
//! policy, a dead radio, a mocap blackout, a recording that cannot be written, a safety
//! pilot's takeover, a failsafe of the vehicle's own, a radio dead for 1.2 s) or by
//! stopping the gateway's process (SIGSTOP for 1.5 s or 7 s, then SIGCONT; the fleet then
//! flies on in a separate `dacoop sim --report-ms`, whose reports are the true state), and one
//! command is given: abort, land, takeoff, start, emergency stop, the two releases, SIGTERM
//! or SIGINT. The cell asserts the command's answer (status and error code), what the
//! simulated vehicles then do (read from `GET /api/v1/sim`, their true state, not the
//! gateway's belief), and that a SIGTERM afterwards (or the signal that was the command)
//! ends the process within `land_timeout_s + 5 s` with every live vehicle down and
//! disarmed under command. Cells run in parallel (`DACOOP_MATRIX_JOBS`, default 4); the
//! test prints the cell count, the failures and the wall time, and fails listing every
//! failed cell. `DACOOP_MATRIX_ONLY="under LinkFlap|Abort in Idle"` runs the cells whose
//! names contain one of the `|`-separated parts.
//!
//! A cell's phase is reached as a user would: by the API, the simulated fleet's true state
//! and the process's own output; the waits are polls with bounds, never sleeps.

mod common;

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::proc::Proc;
use serde_json::{json, Value};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Cmd {
    Abort,
    Land,
    Takeoff,
    Start,
    Estop,
    ReleaseEstop,
    ReleaseHold,
    Term,
    Int,
}

const COMMANDS: [Cmd; 9] = [
    Cmd::Abort,
    Cmd::Land,
    Cmd::Takeoff,
    Cmd::Start,
    Cmd::Estop,
    Cmd::ReleaseEstop,
    Cmd::ReleaseHold,
    Cmd::Term,
    Cmd::Int,
];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// On the ground, a mission created but not started.
    Idle,
    /// A mission started while mocap is dark: it waits for every body.
    Connecting,
    TakingOff,
    /// A mission with `start = "reset"` flies to its start.
    Positioning,
    Pursuing,
    /// A campaign's first trial is over and the next one flies to its start. (A campaign's
    /// `hovering` between trials lasts no time at all: the next trial begins as soon as
    /// the last has its outcome, so "between trials" is the next trial's positioning.)
    BetweenTrials,
    /// A campaign of 1000 trials predicts its outcomes while a manual takeoff hovers.
    Predicting,
    /// A mission aborted mid-pursuit, landing.
    Landing,
    /// A manual landing from 1.5 m with `land_timeout_s = 0.5`: the fleet holds.
    LandingTimeout,
    /// A manual takeoff, then the emergency stop.
    EmergencyStopped,
    /// SIGTERM mid-pursuit (from 1.5 m, so that the landing lasts): landing to exit.
    ShuttingDown,
}

const PHASES: [Phase; 11] = [
    Phase::Idle,
    Phase::Connecting,
    Phase::TakingOff,
    Phase::Positioning,
    Phase::Pursuing,
    Phase::BetweenTrials,
    Phase::Predicting,
    Phase::Landing,
    Phase::LandingTimeout,
    Phase::EmergencyStopped,
    Phase::ShuttingDown,
];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Fault {
    None,
    /// Every policy decision blocks from now on (an inference that never returns).
    PolicyStall,
    /// p1's radio is dead: it neither sends nor hears.
    LinkDead,
    /// The mocap server goes dark.
    MocapDead,
    /// The process may write no more bytes to any file (RLIMIT_FSIZE): the recording fails.
    RecordingError,
    /// p1's safety pilot takes it (the simulated PX4 switches to POSCTL and holds): the
    /// pilot's from then on, sent nothing by the gateway, not even Land.
    PilotTakeover,
    /// p1's own failsafe (low battery: STATUSTEXT, then AUTO.LAND).
    VehicleFailsafe,
    /// p1's radio dead for 1.2 s (less than `link_loss_s`), then back: its PX4 trips its
    /// offboard-loss failsafe meanwhile and lands by itself.
    LinkFlap,
    /// The gateway's process stopped (SIGSTOP) for 1.5 s, then continued, the fleet flying
    /// on in a separate `dacoop sim`: the PX4s' offboard-loss failsafes land them.
    Freeze1500,
    /// The same for 7 s: the Crazyflie's watchdog cuts its motors too.
    Freeze7000,
}

/// The faults, each in the phases where it matters.
const FAULTS: [(Fault, &[Phase]); 9] = [
    (Fault::Freeze1500, &[Phase::Pursuing]),
    (Fault::Freeze7000, &[Phase::Pursuing]),
    (Fault::PilotTakeover, &[Phase::TakingOff, Phase::Pursuing]),
    (Fault::VehicleFailsafe, &[Phase::Pursuing]),
    (Fault::LinkFlap, &[Phase::Pursuing]),
    (Fault::PolicyStall, &[Phase::Pursuing, Phase::Predicting]),
    (Fault::LinkDead, &[Phase::Pursuing, Phase::Landing]),
    (
        Fault::MocapDead,
        &[Phase::TakingOff, Phase::Pursuing, Phase::Landing],
    ),
    (
        Fault::RecordingError,
        &[Phase::Positioning, Phase::Pursuing],
    ),
];

#[derive(Debug, Clone, Copy)]
struct Cell {
    cmd: Cmd,
    phase: Phase,
    fault: Fault,
}

impl Cell {
    fn name(&self) -> String {
        match self.fault {
            Fault::None => format!("{:?} in {:?}", self.cmd, self.phase),
            f => format!("{:?} in {:?} under {:?}", self.cmd, self.phase, f),
        }
    }

    fn land_timeout_s(&self) -> f64 {
        if self.phase == Phase::LandingTimeout {
            0.5
        } else {
            10.0
        }
    }

    fn altitude_m(&self) -> f64 {
        match self.phase {
            Phase::LandingTimeout | Phase::ShuttingDown => 1.5,
            _ => 0.5,
        }
    }

    /// How long the gateway's process is stopped, for a freeze.
    fn freeze(&self) -> Option<Duration> {
        match self.fault {
            Fault::Freeze1500 => Some(Duration::from_millis(1500)),
            Fault::Freeze7000 => Some(Duration::from_millis(7000)),
            _ => None,
        }
    }

    /// The drone whose radio is dead, whose own failsafes then land it.
    fn dead(&self) -> Option<&'static str> {
        (self.fault == Fault::LinkDead).then_some("p1")
    }

    /// The drone that is not the gateway's once the fault came (its radio dead, its pilot
    /// or its own failsafe has it): no landing under command is asked of it; where it
    /// can hear, the emergency stop still reaches it.
    fn theirs(&self) -> Option<&'static str> {
        matches!(
            self.fault,
            Fault::LinkDead | Fault::PilotTakeover | Fault::VehicleFailsafe | Fault::LinkFlap
        )
        .then_some("p1")
    }

    /// A mission or a campaign claims the fleet when the command comes.
    fn running(&self) -> bool {
        matches!(
            self.phase,
            Phase::Connecting
                | Phase::TakingOff
                | Phase::Positioning
                | Phase::Pursuing
                | Phase::BetweenTrials
                | Phase::Predicting
                | Phase::Landing
        )
    }

    /// Whether the vehicles are on the ground, motors off, when the command comes: an
    /// emergency stop then has nothing to stop (a disarmed PX4 is sent no kill).
    fn grounded(&self) -> bool {
        matches!(self.phase, Phase::Idle | Phase::Connecting)
    }

    /// Whether the vehicles end emergency-stopped.
    fn stopped(&self) -> bool {
        self.cmd == Cmd::Estop
            || self.phase == Phase::EmergencyStopped
            || (self.phase == Phase::ShuttingDown && matches!(self.cmd, Cmd::Term | Cmd::Int))
    }

    /// Whether a mission that a fault ends may already be over when the command comes, or
    /// a flight that ends by itself (a shutdown, a landing) may be.
    fn may_have_ended(&self) -> bool {
        self.fault != Fault::None || matches!(self.phase, Phase::Landing | Phase::ShuttingDown)
    }

    /// The answers the command may get, and the error code of a refusal.
    fn expected(&self) -> (Vec<u16>, Option<&'static str>) {
        let refusal = || match self.phase {
            Phase::ShuttingDown => Some("shutting_down"),
            Phase::EmergencyStopped => Some("emergency_stop_latched"),
            Phase::LandingTimeout => Some("landing_unconfirmed"),
            _ => None,
        };
        match self.cmd {
            Cmd::Estop => (vec![200], None),
            Cmd::Land => (vec![202], None),
            Cmd::Abort if self.may_have_ended() && self.running() => (vec![202, 409], None),
            Cmd::Abort if self.phase == Phase::ShuttingDown => (vec![202, 409], None),
            Cmd::Abort if self.running() => (vec![202], None),
            Cmd::Abort => (vec![409], None),
            Cmd::Takeoff | Cmd::Start if self.phase == Phase::Idle => (vec![202], None),
            Cmd::Takeoff | Cmd::Start => (vec![409], refusal()),
            Cmd::ReleaseEstop | Cmd::ReleaseHold if self.may_have_ended() => (vec![200, 409], None),
            Cmd::ReleaseEstop | Cmd::ReleaseHold if self.running() => (vec![409], None),
            Cmd::ReleaseEstop | Cmd::ReleaseHold => (vec![200], None),
            Cmd::Term | Cmd::Int => (vec![], None),
        }
    }
}

fn cells() -> Vec<Cell> {
    let mut all = Vec::new();
    for phase in PHASES {
        for cmd in COMMANDS {
            all.push(Cell {
                cmd,
                phase,
                fault: Fault::None,
            });
        }
    }
    for (fault, phases) in FAULTS {
        for &phase in phases {
            for cmd in COMMANDS {
                all.push(Cell { cmd, phase, fault });
            }
        }
    }
    all
}

/// One HTTP request: (status, JSON body); status 0 when the server cannot be reached (it
/// has exited).
fn http(url: &str, method: &str, path: &str, body: &str) -> (u16, Value) {
    common::try_http(url, method, path, Some(body)).unwrap_or((0, Value::Null))
}

type Check = Result<(), String>;

/// Polls `cond` every 50 ms until it holds, or says what did not happen within `within`.
fn until(within: Duration, what: &str, mut cond: impl FnMut() -> bool) -> Check {
    let t = Instant::now();
    while !cond() {
        if t.elapsed() > within {
            return Err(format!("{what}: not within {within:?}"));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(())
}

/// A cell's process and what it has made so far.
struct Rig {
    proc: Proc,
    /// The simulated fleet in a process of its own (the freezes), printing its report.
    sim: Option<Proc>,
    url: String,
    /// The mission flying (or the campaign's id), and a created mission to start.
    flying: Option<String>,
    spare: Option<String>,
    /// Whether `flying` is a campaign.
    is_campaign: bool,
    _dir: tempfile::TempDir,
}

impl Rig {
    fn start(cell: &Cell) -> Result<Rig, String> {
        let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
        let safety = format!("land_timeout_s = {}\n", cell.land_timeout_s());
        let text = common::four_drone_config(dir.path(), &safety).replacen(
            "max_duration_s = 60.0",
            &format!(
                "max_duration_s = {}\naltitude_m = {}",
                if cell.phase == Phase::BetweenTrials {
                    2.0
                } else {
                    60.0
                },
                cell.altitude_m()
            ),
            1,
        );
        let cfg = dir.path().join("gateway.toml");
        let cfg_s = cfg.to_string_lossy().into_owned();
        let (proc, sim) = if cell.freeze().is_some() {
            // Ports of its own, chosen free a moment before `dacoop sim` binds them: should
            // another process take one meanwhile, the sim exits, and new ports are tried.
            let mut sim = None;
            for _ in 0..3 {
                std::fs::write(&cfg, own_ports(&text)?).map_err(|e| e.to_string())?;
                let mut p = Proc::spawn(
                    dir.path(),
                    &["sim", "--config", &cfg_s, "--report-ms", "100"],
                );
                let out = p.out.clone();
                let mut exited = false;
                until(Duration::from_secs(20), "dacoop sim up", || {
                    exited = matches!(p.child.try_wait(), Ok(Some(_)));
                    exited
                        || out
                            .lock()
                            .unwrap()
                            .iter()
                            .any(|l| l.starts_with("sim report: "))
                })?;
                if !exited {
                    sim = Some(p);
                    break;
                }
            }
            let sim = sim.ok_or("dacoop sim exited on three sets of free ports")?;
            let serve = Proc::spawn(
                dir.path(),
                &["serve", "--config", &cfg_s, "--bind", "127.0.0.1:0"],
            );
            (serve, Some(sim))
        } else {
            std::fs::write(&cfg, &text).map_err(|e| e.to_string())?;
            let serve = Proc::spawn(
                dir.path(),
                &[
                    "serve",
                    "--sim",
                    "--config",
                    &cfg_s,
                    "--bind",
                    "127.0.0.1:0",
                ],
            );
            (serve, None)
        };
        let url = proc.url();
        Ok(Rig {
            proc,
            sim,
            url,
            flying: None,
            spare: None,
            is_campaign: false,
            _dir: dir,
        })
    }

    fn call(&self, method: &str, path: &str, body: &str) -> (u16, Value) {
        http(&self.url, method, path, body)
    }

    /// POSTs and insists on `want`.
    fn must(&self, path: &str, body: &str, want: u16) -> Result<Value, String> {
        let (code, v) = self.call("POST", path, body);
        if code != want {
            return Err(format!("POST {path} {body}: {code} {v}, not {want}"));
        }
        Ok(v)
    }

    fn vehicles(&self) -> Vec<Value> {
        if let Some(sim) = &self.sim {
            return last_report(sim).1;
        }
        let (_, v) = self.call("GET", "/api/v1/sim", "");
        v["vehicles"].as_array().cloned().unwrap_or_default()
    }

    fn all_vehicles(&self, f: impl Fn(&Value) -> bool, skip: Option<&str>) -> bool {
        let vs = self.vehicles();
        !vs.is_empty()
            && vs
                .iter()
                .filter(|v| Some(v["name"].as_str().unwrap_or("")) != skip)
                .all(f)
    }

    fn airborne(&self) -> bool {
        self.all_vehicles(|v| v["z_m"].as_f64().unwrap_or(0.0) > 0.3, None)
    }

    fn mission_phase(&self, id: &str) -> String {
        let (_, v) = self.call("GET", &format!("/api/v1/missions/{id}"), "");
        v["phase"].as_str().unwrap_or("").to_string()
    }

    fn create(&self, params: Value) -> Result<String, String> {
        let v = self.must("/api/v1/missions", &params.to_string(), 201)?;
        v["id"]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| format!("no mission id in {v}"))
    }

    /// Starts a mission and waits for it to reach `phase`.
    fn fly_to(&mut self, params: Value, phase: &str) -> Check {
        let id = self.create(params)?;
        self.must(&format!("/api/v1/missions/{id}/start"), "", 202)?;
        until(Duration::from_secs(40), &format!("mission {phase}"), || {
            self.mission_phase(&id) == phase
        })?;
        self.flying = Some(id);
        Ok(())
    }

    fn take_off(&self) -> Check {
        self.must("/api/v1/fleet/takeoff", "{}", 202)?;
        until(Duration::from_secs(30), "every drone airborne", || {
            self.airborne()
        })
    }

    fn campaign(&self) -> Value {
        let id = self.flying.as_deref().unwrap_or("");
        self.call("GET", &format!("/api/v1/campaigns/{id}"), "").1
    }

    fn faults(&self, body: Value) -> Check {
        self.must("/api/v1/sim/faults", &body.to_string(), 200)
            .map(drop)
    }

    /// Brings the process into the cell's phase.
    fn reach(&mut self, phase: Phase) -> Check {
        self.spare = Some(self.create(json!({}))?);
        match phase {
            Phase::Idle => Ok(()),
            Phase::Connecting => {
                self.faults(json!({"mocap_dead": true}))?;
                self.fly_to(json!({}), "connecting")
            }
            Phase::TakingOff => self.fly_to(json!({}), "taking_off"),
            Phase::Positioning => self.fly_to(json!({"start": "reset"}), "positioning"),
            Phase::Pursuing => self.fly_to(json!({}), "pursuing"),
            Phase::BetweenTrials => {
                let v = self.must(
                    "/api/v1/campaigns",
                    &json!({"trials": 3, "policy": "apf"}).to_string(),
                    202,
                )?;
                self.flying = v["id"].as_str().map(str::to_string);
                self.is_campaign = true;
                until(Duration::from_secs(60), "the first trial's outcome", || {
                    let c = self.campaign();
                    c["status"] == "flying" && !c["trials"][0]["outcome"].is_null()
                })
            }
            Phase::Predicting => {
                self.take_off()?;
                let v = self.must(
                    "/api/v1/campaigns",
                    &json!({"trials": 1000, "policy": "apf"}).to_string(),
                    202,
                )?;
                self.flying = v["id"].as_str().map(str::to_string);
                self.is_campaign = true;
                if self.campaign()["status"] != "predicting" {
                    return Err(format!("not predicting: {}", self.campaign()));
                }
                Ok(())
            }
            Phase::Landing => {
                self.fly_to(json!({}), "pursuing")?;
                let id = self.flying.clone().unwrap_or_default();
                self.must(&format!("/api/v1/missions/{id}/abort"), "", 202)?;
                until(Duration::from_secs(10), "the mission landing", || {
                    self.mission_phase(&id) == "landing"
                })
            }
            Phase::LandingTimeout => {
                self.take_off()?;
                until(Duration::from_secs(20), "every drone at 1.5 m", || {
                    self.all_vehicles(|v| v["z_m"].as_f64().unwrap_or(0.0) > 1.3, None)
                })?;
                self.must("/api/v1/fleet/land", "{}", 202)?;
                until(Duration::from_secs(10), "the landing hold", || {
                    !self.call("GET", "/api/v1/fleet", "").1["landing_hold"].is_null()
                })
            }
            Phase::EmergencyStopped => {
                self.take_off()?;
                self.must("/api/v1/emergency-stop", "", 200)?;
                until(Duration::from_secs(5), "every vehicle stopped", || {
                    self.all_vehicles(
                        |v| v["emergency_stopped"] == true && v["armed"] == false,
                        None,
                    )
                })
            }
            Phase::ShuttingDown => {
                self.fly_to(json!({}), "pursuing")?;
                self.proc.signal("TERM");
                let err = self.proc.err.clone();
                until(Duration::from_secs(5), "the shutdown message", || {
                    err.lock()
                        .unwrap()
                        .iter()
                        .any(|l| l.contains("shutting down"))
                })
            }
        }
    }

    fn inject(&self, fault: Fault) -> Check {
        let cell = Cell {
            cmd: Cmd::Land,
            phase: Phase::Pursuing,
            fault,
        };
        if let Some(d) = cell.freeze() {
            self.proc.signal("STOP");
            // The freeze's length is the fault itself, not a wait for anything.
            std::thread::sleep(d);
            self.proc.signal("CONT");
            // The mission ends on its own word: the gap, in seconds.
            let id = self.flying.clone().unwrap_or_default();
            let mut last = Value::Null;
            until(
                Duration::from_secs(5),
                "the mission ended gateway_stalled",
                || {
                    last = self.call("GET", &format!("/api/v1/missions/{id}"), "").1;
                    last["outcome"] == "gateway_stalled"
                },
            )
            .map_err(|e| format!("{e}: {last}"))?;
            // The gap it names is the freeze's, give or take the signals' delivery and
            // the last tick before it.
            let reason = last["summary"]["reason"].as_str().unwrap_or("");
            let gap: Option<f64> = reason
                .split("stalled for ")
                .nth(1)
                .and_then(|r| r.split(" s").next())
                .and_then(|g| g.parse().ok());
            let d = d.as_secs_f64();
            if !gap.is_some_and(|g| (d - 0.5..=d + 1.0).contains(&g))
                || !reason.contains("stall_periods")
            {
                return Err(format!(
                    "the stall's reason names no gap near {d} s: {reason}"
                ));
            }
            return Ok(());
        }
        match fault {
            Fault::None => Ok(()),
            Fault::PolicyStall => self.faults(json!({"policy_stall": true})),
            Fault::LinkDead => self.faults(json!({"link_dead": ["p1"]})),
            Fault::MocapDead => self.faults(json!({"mocap_dead": true})),
            Fault::PilotTakeover => self.faults(json!({"pilot_takeover": ["p1"]})),
            Fault::VehicleFailsafe => self.faults(json!({"vehicle_failsafe": ["p1"]})),
            Fault::Freeze1500 | Fault::Freeze7000 => Ok(()),
            Fault::LinkFlap => {
                self.faults(json!({"link_dead": ["p1"]}))?;
                // The flap's length is the fault itself, not a wait for anything.
                std::thread::sleep(Duration::from_millis(1200));
                self.faults(json!({"link_dead": []}))
            }
            Fault::RecordingError => {
                let limit = libc::rlimit {
                    rlim_cur: 1,
                    rlim_max: libc::RLIM_INFINITY,
                };
                let pid = self.proc.child.id() as libc::pid_t;
                // SAFETY: prlimit with a valid rlimit and no old-limit pointer.
                let r =
                    unsafe { libc::prlimit(pid, libc::RLIMIT_FSIZE, &limit, std::ptr::null_mut()) };
                if r != 0 {
                    return Err(format!("prlimit: {}", std::io::Error::last_os_error()));
                }
                Ok(())
            }
        }
    }

    /// Gives the command: (status, body) for an HTTP command, or the signal sent.
    fn command(&self, cmd: Cmd) -> (u16, Value) {
        let flying = self.flying.clone().unwrap_or_default();
        let spare = self.spare.clone().unwrap_or_default();
        let abort = |campaign: bool| {
            if campaign {
                format!("/api/v1/campaigns/{flying}/abort")
            } else if flying.is_empty() {
                format!("/api/v1/missions/{spare}/abort")
            } else {
                format!("/api/v1/missions/{flying}/abort")
            }
        };
        match cmd {
            Cmd::Abort => self.call("POST", &abort(self.is_campaign), ""),
            Cmd::Land => self.call("POST", "/api/v1/fleet/land", "{}"),
            Cmd::Takeoff => self.call("POST", "/api/v1/fleet/takeoff", "{}"),
            Cmd::Start => self.call("POST", &format!("/api/v1/missions/{spare}/start"), ""),
            Cmd::Estop => self.call("POST", "/api/v1/emergency-stop", ""),
            Cmd::ReleaseEstop => self.call("DELETE", "/api/v1/emergency-stop", ""),
            Cmd::ReleaseHold => self.call("DELETE", "/api/v1/landing-timeout", ""),
            Cmd::Term => {
                self.proc.signal("TERM");
                (0, Value::Null)
            }
            Cmd::Int => {
                self.proc.signal("INT");
                (0, Value::Null)
            }
        }
    }
}

/// A separate simulated fleet's latest report: (how many it has printed, the vehicles).
fn last_report(sim: &Proc) -> (usize, Vec<Value>) {
    let out = sim.out.lock().unwrap();
    let reports: Vec<&String> = out
        .iter()
        .filter(|l| l.starts_with("sim report: "))
        .collect();
    let last = reports
        .last()
        .and_then(|l| serde_json::from_str::<Vec<Value>>(&l["sim report: ".len()..]).ok())
        .unwrap_or_default();
    (reports.len(), last)
}

/// The config with free loopback ports of its own for the mocap server and every drone
/// (cells run in parallel, each with its own `dacoop sim`).
fn own_ports(text: &str) -> Result<String, String> {
    let udp = || {
        std::net::UdpSocket::bind("127.0.0.1:0")
            .and_then(|s| s.local_addr())
            .map(|a| a.port())
            .map_err(|e| e.to_string())
    };
    let tcp = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .map_err(|e| e.to_string())?;
    let mut text = text.replace("127.0.0.1:3883", &format!("127.0.0.1:{tcp}"));
    for old in ["14601", "14602", "14603", "19850"] {
        text = text.replace(
            &format!("127.0.0.1:{old}"),
            &format!("127.0.0.1:{}", udp()?),
        );
    }
    Ok(text)
}

/// Every live vehicle on the ground and disarmed.
fn down(v: &Value) -> bool {
    v["z_m"].as_f64().unwrap_or(1.0) < 0.05 && v["armed"] == false
}

fn run(cell: Cell) -> Check {
    let mut rig = Rig::start(&cell)?;
    rig.reach(cell.phase)?;
    rig.inject(cell.fault)?;
    // A drone its pilot or its own failsafe has: once the gateway says so (the fleet's
    // `lost`), it gets no setpoint more, whatever the command (checked at exit).
    let setpoints_when_lost = match cell.theirs() {
        Some(n) if cell.fault != Fault::LinkDead => {
            until(
                Duration::from_secs(5),
                "the gateway's word that p1 is lost",
                || {
                    let (_, f) = rig.call("GET", "/api/v1/fleet", "");
                    f["drones"]
                        .as_array()
                        .is_some_and(|ds| ds.iter().any(|d| d["name"] == n && !d["lost"].is_null()))
                },
            )?;
            rig.vehicles()
                .iter()
                .find(|v| v["name"] == n)
                .and_then(|v| v["setpoints_rx"].as_u64())
        }
        _ => None,
    };
    let signalled = Instant::now();
    let (code, body) = rig.command(cell.cmd);
    let (allowed, refusal) = cell.expected();
    if !allowed.is_empty() {
        if !allowed.contains(&code) {
            return Err(format!("answered {code} {body}, not one of {allowed:?}"));
        }
        if let (409, Some(want)) = (code, refusal) {
            if body["error"]["code"] != want {
                return Err(format!("refused with {body}, not {want}"));
            }
        }
    }
    let dead = cell.dead();
    let theirs = cell.theirs();
    // What the command does to the vehicles.
    let settle = Duration::from_secs(25);
    match cell.cmd {
        Cmd::Estop => until(settle, "every vehicle emergency-stopped", || {
            rig.all_vehicles(
                |v| {
                    v["armed"] == false
                        && (v["emergency_stopped"] == true
                            || cell.grounded()
                            || (cell.freeze().is_some() && down(v)))
                },
                dead,
            )
        })?,
        Cmd::Land => until(settle, "every vehicle down", || {
            rig.all_vehicles(down, theirs)
        })?,
        Cmd::Abort if code == 202 && !cell.stopped() => {
            until(settle, "every vehicle down", || {
                rig.all_vehicles(down, theirs)
            })?
        }
        Cmd::Takeoff if code == 202 => until(settle, "every drone airborne", || rig.airborne())?,
        Cmd::Start if code == 202 => {
            let spare = rig.spare.clone().unwrap_or_default();
            until(settle, "the started mission flying", || {
                matches!(
                    rig.mission_phase(&spare).as_str(),
                    "taking_off" | "positioning" | "pursuing"
                )
            })?
        }
        Cmd::ReleaseEstop if code == 200 && cell.phase == Phase::EmergencyStopped => {
            let (_, f) = rig.call("GET", "/api/v1/fleet", "");
            if f["emergency_stop_latched"] != false {
                return Err(format!("still latched: {f}"));
            }
        }
        Cmd::ReleaseHold if code == 200 && cell.phase == Phase::LandingTimeout => {
            let (_, f) = rig.call("GET", "/api/v1/fleet", "");
            if !f["landing_hold"].is_null() {
                return Err(format!("still held: {f}"));
            }
        }
        _ => {}
    }
    // A fault that ends the flight lands every live drone by itself (a stalled prediction
    // ends nothing: the fleet hovers until told, which the shutdown below does).
    let ends = cell.fault != Fault::None && !(cell.phase == Phase::Predicting);
    if ends && !matches!(cell.cmd, Cmd::Estop | Cmd::Term | Cmd::Int) {
        until(settle, "the fault's landing", || {
            rig.all_vehicles(down, theirs)
        })?;
    }
    // Then the process is told to go (unless that was the command, or it is going).
    let signalled = match cell.cmd {
        Cmd::Term | Cmd::Int => signalled,
        _ if cell.phase == Phase::ShuttingDown => signalled,
        _ => {
            rig.proc.signal("TERM");
            Instant::now()
        }
    };
    let bound = Duration::from_secs_f64(cell.land_timeout_s() + 5.0);
    let status = loop {
        if let Some(s) = rig.proc.child.try_wait().map_err(|e| e.to_string())? {
            break s;
        }
        if signalled.elapsed() > bound {
            return Err(format!(
                "still running {bound:?} after the signal; stderr: {:?}",
                rig.proc.err.lock().unwrap()
            ));
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let unconfirmed_ok =
        theirs.is_some() || cell.freeze().is_some() || cell.phase == Phase::LandingTimeout;
    // Exit 4: an emergency stop cut motors in the air (still latched at exit). It must be
    // so where the fleet surely flew when it came; in a landing it may have been down.
    let cut_in_air =
        cell.stopped() && !cell.grounded() && !(cell.cmd == Cmd::ReleaseEstop && code == 200);
    let surely_up = cut_in_air
        && cell.fault == Fault::None
        && !matches!(cell.phase, Phase::Landing | Phase::LandingTimeout);
    match status.code() {
        Some(0) if !surely_up => {}
        Some(4) if cut_in_air => {}
        Some(3) if unconfirmed_ok => {}
        c => {
            return Err(format!(
                "exit {c:?}; stderr: {:?}",
                rig.proc.err.lock().unwrap()
            ))
        }
    }
    let report = if let Some(sim) = &rig.sim {
        // A report printed after the gateway's exit.
        let (n, _) = last_report(sim);
        until(Duration::from_secs(5), "a report after the exit", || {
            last_report(sim).0 > n
        })?;
        last_report(sim).1
    } else {
        // The reader thread takes the last lines once the pipe closes.
        let err = rig.proc.err.clone();
        until(
            Duration::from_secs(5),
            "the simulated fleet's report",
            || {
                err.lock()
                    .unwrap()
                    .iter()
                    .any(|l| l.starts_with("simulated fleet at exit: "))
            },
        )?;
        rig.proc.sim_report()
    };
    for v in &report {
        let name = v["name"].as_str().unwrap_or("");
        if Some(name) == dead {
            continue;
        }
        if let (true, Some(before)) = (Some(name) == theirs, setpoints_when_lost) {
            if v["setpoints_rx"].as_u64() != Some(before) {
                return Err(format!(
                    "{name} was sent setpoints after it was lost ({before} then): {v}"
                ));
            }
        }
        // The pilot's drone is where the pilot keeps it (hovering); a failsafe's lands by
        // itself, its failsafe on record.
        if Some(name) == theirs && !cell.stopped() {
            if cell.fault == Fault::PilotTakeover && v["pilot"] != true {
                return Err(format!("{name}: not in its pilot's hands at exit: {v}"));
            }
            continue;
        }
        if cell.stopped() && cell.grounded() {
            if v["armed"] != false || !down(v) {
                return Err(format!("not down at exit: {v}"));
            }
            continue;
        }
        // A stop at the last moment (the second signal) exits at once: the report may come
        // before a vehicle's next physics step has turned its motors' state off, but the
        // kill has been taken (emergency_stopped) and disarms it.
        // After a freeze, a vehicle its own failsafe put down needs no stop.
        if cell.stopped() && cell.freeze().is_some() && down(v) {
            continue;
        }
        if cell.stopped() {
            if v["emergency_stopped"] != true {
                return Err(format!(
                    "not emergency-stopped at exit: {v}; stderr: {:?}",
                    rig.proc.err.lock().unwrap()
                ));
            }
            continue;
        }
        if v["emergency_stopped"] != false {
            return Err(format!("emergency-stopped at exit: {v}"));
        }
        // A landing nobody confirmed in 0.5 s may still be on its way down at exit.
        if cell.phase != Phase::LandingTimeout && !down(v) {
            return Err(format!("not down at exit: {v}"));
        }
        // After a freeze the vehicles' own failsafes are expected: the PX4s' offboard loss.
        if v["failsafes"] != json!([]) && cell.freeze().is_none() {
            return Err(format!("its own failsafes fired: {v}"));
        }
    }
    Ok(())
}

#[test]
fn every_command_in_every_phase_under_every_fault() {
    let jobs: usize = std::env::var("DACOOP_MATRIX_JOBS")
        .ok()
        .and_then(|j| j.parse().ok())
        .unwrap_or(4);
    let only = std::env::var("DACOOP_MATRIX_ONLY").unwrap_or_default();
    let queue: VecDeque<Cell> = cells()
        .into_iter()
        .filter(|c| only.is_empty() || only.split('|').any(|o| c.name().contains(o)))
        .collect();
    let total = queue.len();
    let queue = Arc::new(Mutex::new(queue));
    let failures: Arc<Mutex<Vec<String>>> = Arc::default();
    let t = Instant::now();
    let workers: Vec<_> = (0..jobs)
        .map(|_| {
            let (queue, failures) = (queue.clone(), failures.clone());
            std::thread::spawn(move || loop {
                let Some(cell) = queue.lock().unwrap().pop_front() else {
                    return;
                };
                let started = Instant::now();
                let r = std::panic::catch_unwind(|| run(cell))
                    .unwrap_or_else(|_| Err("the cell panicked".into()));
                let took = started.elapsed().as_secs_f64();
                match r {
                    Ok(()) => eprintln!("ok   {:<45} {took:5.1} s", cell.name()),
                    Err(e) => {
                        eprintln!("FAIL {:<45} {took:5.1} s: {e}", cell.name());
                        failures
                            .lock()
                            .unwrap()
                            .push(format!("{}: {e}", cell.name()));
                    }
                }
            })
        })
        .collect();
    for w in workers {
        w.join().unwrap();
    }
    let failures = failures.lock().unwrap();
    eprintln!(
        "command matrix: {total} cells, {} failed, {:.0} s wall with {jobs} at once",
        failures.len(),
        t.elapsed().as_secs_f64()
    );
    assert!(
        failures.is_empty(),
        "{} cells failed:\n{}",
        failures.len(),
        failures.join("\n")
    );
}
