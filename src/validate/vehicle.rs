//! How the validator's vehicles answer their setpoints: the reference's ideal kinematics,
//! or the gateway's own control tick and safety filter flying the simulated fleet's
//! vehicle model (`--vehicle ideal|lagged|FILE`).
//!
//! A vehicle file is TOML in SI units; every key is optional and defaults to the
//! simulated fleet's value (`lagged`):
//!
//! ```toml
//! name = "crazyflie-2.1"
//! tau_s = 0.1               # velocity time constant
//! accel_limit_mps2 = 4.0
//! max_speed_mps = 2.0
//! mocap_rate_hz = 120.0     # poses are the latest frame at this rate
//! mocap_latency_ms = 0.0    # frame age when it reaches the gateway
//! mocap_noise_m = 0.001     # standard deviation per axis
//! setpoint_jitter_ms = 20.0 # a tick's setpoints take effect 0..this late
//! evader_lags = true        # the evader is a drone with the same model
//! ```

use std::path::Path;

use serde::Deserialize;

use crate::sim::dynamics::DynamicsParams;
use crate::sim::SimTuning;

/// The vehicle model of a flown validation.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleModel {
    /// What reports call it: `ideal`, `lagged` or the file's `name` (else its path).
    #[serde(default)]
    pub name: String,
    pub tau_s: f64,
    pub accel_limit_mps2: f64,
    pub max_speed_mps: f64,
    pub mocap_rate_hz: f64,
    pub mocap_latency_ms: f64,
    pub mocap_noise_m: f64,
    pub setpoint_jitter_ms: f64,
    pub evader_lags: bool,
}

/// Why a vehicle model could not be had.
#[derive(Debug, thiserror::Error)]
pub enum VehicleError {
    #[error("cannot read vehicle file {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("vehicle file {path}: {message}")]
    Parse { path: String, message: String },
    #[error("vehicle {name}: {key} = {value} is outside {range}")]
    Range {
        name: String,
        key: &'static str,
        value: f64,
        range: &'static str,
    },
}

/// Keys a file may leave out take the simulated fleet's values.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct VehicleFile {
    name: Option<String>,
    tau_s: Option<f64>,
    accel_limit_mps2: Option<f64>,
    max_speed_mps: Option<f64>,
    mocap_rate_hz: Option<f64>,
    mocap_latency_ms: Option<f64>,
    mocap_noise_m: Option<f64>,
    setpoint_jitter_ms: Option<f64>,
    evader_lags: Option<bool>,
}

/// Tick jitter of the live gateway on the simulated fleet: a tick's setpoints reach the
/// vehicles 0–20 ms after its poses were taken (scheduling, inference, the links).
const SIM_SETPOINT_JITTER_MS: f64 = 20.0;
/// Pose noise the lag study measured with (the simulated mocap's default is none).
const SIM_MOCAP_NOISE_M: f64 = 0.001;

impl VehicleModel {
    /// Vehicles that follow their setpoints at once, poses exact and fresh: what is left is
    /// the gateway's tick and safety filter.
    pub fn ideal() -> VehicleModel {
        VehicleModel {
            name: "ideal".into(),
            tau_s: 0.0,
            accel_limit_mps2: f64::INFINITY,
            max_speed_mps: DynamicsParams::default().max_speed,
            mocap_rate_hz: 0.0,
            mocap_latency_ms: 0.0,
            mocap_noise_m: 0.0,
            setpoint_jitter_ms: 0.0,
            evader_lags: false,
        }
    }

    /// The simulated fleet's vehicles as `sim` tunes them (a gateway config's `[sim]` and
    /// `[mocap] sim_*`, by `loopback::tuning`).
    pub fn lagged(sim: &SimTuning) -> VehicleModel {
        VehicleModel {
            name: "lagged".into(),
            tau_s: sim.tau_s,
            accel_limit_mps2: sim.accel_limit_mps2,
            max_speed_mps: DynamicsParams::default().max_speed,
            mocap_rate_hz: sim.mocap_rate_hz,
            mocap_latency_ms: sim.mocap_latency_ms as f64,
            mocap_noise_m: sim.mocap_noise_m.max(SIM_MOCAP_NOISE_M),
            setpoint_jitter_ms: SIM_SETPOINT_JITTER_MS,
            evader_lags: true,
        }
    }

    /// `ideal`, `lagged`, or a vehicle file (keys it leaves out are `lagged`'s).
    pub fn from_spec(spec: &str, sim: &SimTuning) -> Result<VehicleModel, VehicleError> {
        let model = match spec {
            "ideal" => VehicleModel::ideal(),
            "lagged" => VehicleModel::lagged(sim),
            path => VehicleModel::load(Path::new(path), sim)?,
        };
        model.check()?;
        Ok(model)
    }

    fn load(path: &Path, sim: &SimTuning) -> Result<VehicleModel, VehicleError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| VehicleError::Read {
            path: shown.clone(),
            source,
        })?;
        let f: VehicleFile = toml::from_str(&text).map_err(|e| VehicleError::Parse {
            path: shown.clone(),
            message: e.to_string().trim_end().replace('\n', " "),
        })?;
        let d = VehicleModel::lagged(sim);
        Ok(VehicleModel {
            name: f.name.unwrap_or(shown),
            tau_s: f.tau_s.unwrap_or(d.tau_s),
            accel_limit_mps2: f.accel_limit_mps2.unwrap_or(d.accel_limit_mps2),
            max_speed_mps: f.max_speed_mps.unwrap_or(d.max_speed_mps),
            mocap_rate_hz: f.mocap_rate_hz.unwrap_or(d.mocap_rate_hz),
            mocap_latency_ms: f.mocap_latency_ms.unwrap_or(d.mocap_latency_ms),
            mocap_noise_m: f.mocap_noise_m.unwrap_or(d.mocap_noise_m),
            setpoint_jitter_ms: f.setpoint_jitter_ms.unwrap_or(d.setpoint_jitter_ms),
            evader_lags: f.evader_lags.unwrap_or(d.evader_lags),
        })
    }

    /// Every number in a range the model can run with.
    fn check(&self) -> Result<(), VehicleError> {
        let range = |key: &'static str, value: f64, lo: f64, hi: f64, range: &'static str| {
            if (lo..=hi).contains(&value) {
                Ok(())
            } else {
                Err(VehicleError::Range {
                    name: self.name.clone(),
                    key,
                    value,
                    range,
                })
            }
        };
        range("tau_s", self.tau_s, 0.0, 2.0, "0..2 s")?;
        if self.accel_limit_mps2 != f64::INFINITY {
            range(
                "accel_limit_mps2",
                self.accel_limit_mps2,
                0.1,
                100.0,
                "0.1..100 m/s²",
            )?;
        }
        range(
            "max_speed_mps",
            self.max_speed_mps,
            0.1,
            20.0,
            "0.1..20 m/s",
        )?;
        if self.mocap_rate_hz != 0.0 {
            range(
                "mocap_rate_hz",
                self.mocap_rate_hz,
                10.0,
                1000.0,
                "10..1000 Hz (0: every pose fresh)",
            )?;
        }
        range(
            "mocap_latency_ms",
            self.mocap_latency_ms,
            0.0,
            500.0,
            "0..500 ms",
        )?;
        range("mocap_noise_m", self.mocap_noise_m, 0.0, 0.1, "0..0.1 m")?;
        range(
            "setpoint_jitter_ms",
            self.setpoint_jitter_ms,
            0.0,
            100.0,
            "0..100 ms",
        )
    }

    /// The dynamics a vehicle flies with: the pursuers always, the evader when it lags.
    pub fn dynamics(&self) -> DynamicsParams {
        DynamicsParams {
            tau: self.tau_s,
            accel_limit: self.accel_limit_mps2,
            max_speed: self.max_speed_mps,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lagged_is_the_simulated_fleets_model_and_a_file_overrides_only_what_it_names() {
        let cfg = SimTuning {
            tau_s: 0.07,
            ..SimTuning::default()
        };
        let lagged = VehicleModel::from_spec("lagged", &cfg).unwrap();
        assert_eq!(lagged.tau_s, 0.07);
        assert_eq!(lagged.accel_limit_mps2, cfg.accel_limit_mps2);
        assert_eq!(lagged.mocap_rate_hz, cfg.mocap_rate_hz);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("slow.toml");
        std::fs::write(&path, "tau_s = 0.3\nmocap_latency_ms = 40\n").unwrap();
        let slow = VehicleModel::from_spec(path.to_str().unwrap(), &cfg).unwrap();
        assert_eq!(slow.tau_s, 0.3);
        assert_eq!(slow.mocap_latency_ms, 40.0);
        assert_eq!(slow.accel_limit_mps2, lagged.accel_limit_mps2);
        assert_eq!(slow.name, path.display().to_string());
    }

    #[test]
    fn a_bad_vehicle_file_says_what_and_where() {
        let cfg = SimTuning::default();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.toml");
        std::fs::write(&path, "tau_s = 0.1\nlag = 2\n").unwrap();
        let e = VehicleModel::from_spec(path.to_str().unwrap(), &cfg)
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad.toml") && e.contains("lag"), "{e}");
        std::fs::write(&path, "tau_s = -1\n").unwrap();
        let e = VehicleModel::from_spec(path.to_str().unwrap(), &cfg)
            .unwrap_err()
            .to_string();
        assert!(e.contains("tau_s = -1") && e.contains("0..2 s"), "{e}");
        let e = VehicleModel::from_spec("/no/such/vehicle.toml", &cfg)
            .unwrap_err()
            .to_string();
        assert!(e.contains("/no/such/vehicle.toml"), "{e}");
    }
}
