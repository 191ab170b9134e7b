//! `serve --sim`'s own endpoints: the simulated vehicles' true state (what a test asserts
//! an end state on) and fault injection (a dead drone or radio, a mocap blackout, a
//! stalled policy), so that a lab's CI can try its procedures against the faults the
//! gateway must survive. Absent (404) without `--sim`.

use std::sync::Arc;

use axum::extract::State;
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::views::Body;
use super::{ApiError, App};
use crate::sim::fleet::{SimFleet, VehicleFault};
use crate::sim::stall::Stall;

type AppState = State<Arc<App>>;
type ApiResult<T> = Result<T, ApiError>;

/// What `serve --sim` hands the server: its simulated fleet and the policy stall switch
/// every mission's policy is wrapped in.
pub struct SimControl {
    pub fleet: Arc<SimFleet>,
    pub stall: Arc<Stall>,
}

/// One simulated vehicle's true state.
#[derive(Serialize, ToSchema)]
pub struct SimVehicle {
    /// Its mocap body name.
    name: String,
    /// Height (m).
    z_m: f64,
    armed: bool,
    /// The vehicle's own failsafes that fired (what the gateway did not command).
    failsafes: Vec<String>,
    emergency_stopped: bool,
    /// Its own flight mode (PX4, ArduPilot) or its supervisor's state (Crazyflie).
    mode: String,
    /// Flight setpoints received from the gateway so far: a test sees by it that the
    /// gateway stopped commanding a drone.
    setpoints_rx: u64,
    battery_v: f64,
    /// Its (simulated) safety pilot has it.
    pilot: bool,
}

/// The faults injected now.
#[derive(Serialize, Deserialize, Default, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SimFaults {
    /// Every mission's policy decision blocks (a hung inference) while true.
    policy_stall: Option<bool>,
    /// The simulated mocap server sends nothing (a blackout) while true.
    mocap_dead: Option<bool>,
    /// These drones (by name) neither send nor answer: a dead radio or vehicle. Replaces
    /// the set; `[]` revives every drone.
    link_dead: Option<Vec<String>>,
    /// These drones' safety pilots take them, once: a PX4 switches to POSCTL (ArduPilot
    /// to LOITER) as an RC mode switch would and holds where it is; a Crazyflie, which
    /// has no RC, locks (motors off).
    pilot_takeover: Option<Vec<String>>,
    /// A failsafe of these drones' own, once: PX4 and ArduPilot a low battery's
    /// (STATUSTEXT, then land); a Crazyflie's supervisor reports it tumbled.
    vehicle_failsafe: Option<Vec<String>>,
    /// Sets these drones' battery voltages (V), e.g. `{"p3": 3.0}`.
    battery_v: Option<std::collections::BTreeMap<String, f64>>,
}

#[derive(Serialize, ToSchema)]
pub struct SimView {
    vehicles: Vec<SimVehicle>,
    faults: SimFaults,
}

pub(super) fn routes(
    r: utoipa_axum::router::OpenApiRouter<Arc<App>>,
) -> utoipa_axum::router::OpenApiRouter<Arc<App>> {
    use utoipa_axum::routes;
    r.routes(routes!(sim)).routes(routes!(set_faults))
}

fn control(app: &App) -> ApiResult<&SimControl> {
    app.sim.get().ok_or_else(|| {
        ApiError::not_found("no simulated fleet: this server was not started with --sim")
    })
}

fn view(c: &SimControl) -> SimView {
    SimView {
        vehicles: c
            .fleet
            .report()
            .into_iter()
            .map(|v| SimVehicle {
                name: v.name,
                z_m: v.z_m,
                armed: v.armed,
                failsafes: v.failsafes,
                emergency_stopped: v.emergency_stopped,
                mode: v.mode,
                setpoints_rx: v.setpoints_rx,
                battery_v: v.battery_v,
                pilot: v.pilot,
            })
            .collect(),
        faults: SimFaults {
            policy_stall: Some(c.stall.is_on()),
            mocap_dead: Some(c.fleet.mocap_faults.is_dead()),
            link_dead: Some(
                c.fleet
                    .drones
                    .iter()
                    .filter(|d| d.faults.is_dead())
                    .map(|d| d.name.clone())
                    .collect(),
            ),
            pilot_takeover: None,
            vehicle_failsafe: None,
            battery_v: None,
        },
    }
}

/// The simulated vehicles' true state and the faults injected now (`serve --sim` only).
#[utoipa::path(get, path = "/api/v1/sim",
    responses((status = 200, body = SimView), (status = 404, body = super::ErrorBody)))]
async fn sim(State(app): AppState) -> ApiResult<Json<SimView>> {
    Ok(Json(view(control(&app)?)))
}

/// Injects faults into the simulated fleet (`serve --sim` only): the fields given are set,
/// the others left as they are.
#[utoipa::path(post, path = "/api/v1/sim/faults", request_body(content = SimFaults),
    responses((status = 200, body = SimView), (status = 400, body = super::ErrorBody),
        (status = 404, body = super::ErrorBody)))]
async fn set_faults(State(app): AppState, body: Body) -> ApiResult<Json<SimView>> {
    let c = control(&app)?;
    let f: SimFaults = body.parse()?;
    // Every name and value is checked before any fault is set: a bad request sets none.
    let named = [
        (
            "link_dead",
            f.link_dead.iter().flatten().collect::<Vec<_>>(),
        ),
        (
            "pilot_takeover",
            f.pilot_takeover.iter().flatten().collect(),
        ),
        (
            "vehicle_failsafe",
            f.vehicle_failsafe.iter().flatten().collect(),
        ),
        (
            "battery_v",
            f.battery_v.iter().flat_map(|m| m.keys()).collect(),
        ),
    ];
    for (field, names) in named {
        if let Some(n) = names.iter().find(|n| c.fleet.drone(n).is_none()) {
            return Err(ApiError::bad_request(format!(
                "body: {field}: no simulated drone '{n}'"
            )));
        }
    }
    if let Some((n, v)) = f
        .battery_v
        .iter()
        .flatten()
        .find(|(_, v)| !(v.is_finite() && (0.0..=60.0).contains(*v)))
    {
        return Err(ApiError::bad_request(format!(
            "body: battery_v: {n}: {v} V is not a voltage in 0..60"
        )));
    }
    if let Some(on) = f.policy_stall {
        c.stall.set(on);
        tracing::warn!(on, "simulated fault: policy stall");
    }
    if let Some(on) = f.mocap_dead {
        c.fleet.mocap_faults.set_dead(on);
        tracing::warn!(on, "simulated fault: mocap blackout");
    }
    if let Some(names) = &f.link_dead {
        for d in &c.fleet.drones {
            d.faults.set_dead(names.contains(&d.name));
        }
        tracing::warn!(?names, "simulated fault: dead links");
    }
    for n in f.pilot_takeover.iter().flatten() {
        tracing::warn!(drone = %n, "simulated fault: the safety pilot takes it");
        c.fleet.vehicle_fault(n, VehicleFault::PilotTakeover);
    }
    for n in f.vehicle_failsafe.iter().flatten() {
        tracing::warn!(drone = %n, "simulated fault: a failsafe of the vehicle's own");
        c.fleet.vehicle_fault(n, VehicleFault::Failsafe);
    }
    for (n, v) in f.battery_v.iter().flatten() {
        tracing::warn!(drone = %n, volts = v, "simulated fault: battery voltage");
        c.fleet.vehicle_fault(n, VehicleFault::BatteryV(*v));
    }
    Ok(Json(view(c)))
}
