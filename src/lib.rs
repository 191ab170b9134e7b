//! dacoop: a ground-control gateway, simulator and trainer for DACOOP-A cooperative
//! pursuit (several slow pursuers, one faster evader, obstacles).
//!
//! The pure pursuit core ([`arena`], [`pursuit`]) is shared by everything else: the
//! policy runtime ([`policy`]), the control law ([`control`]) that the gateway
//! ([`gateway`]) and headless validation ([`validate`]) both fly, and conformance checks
//! against the reference environment ([`conformance`]). ARCHITECTURE.md has the layers
//! and which module may import which.

pub mod analysis;
pub mod arena;
pub mod campaign;
pub mod conformance;
pub mod control;
pub mod counterfactual;
pub mod foxglove;
pub mod frames;
pub mod gateway;
pub mod generalise;
pub mod geom;
pub mod link;
pub mod loopback;
pub mod mocap;
pub mod plot;
pub mod policy;
pub mod priority;
pub mod pursuit;
pub mod record;
pub mod server;
pub mod sim;
pub mod sweep;
pub mod train;
pub mod validate;
