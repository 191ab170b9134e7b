//! Placeholder until the MCAP translator lands (branch `mcap`).
use std::sync::Arc;

pub struct Publisher;

impl Publisher {
    pub fn new(
        _ctx: &Arc<foxglove::Context>,
        _arena: &crate::arena::Arena,
        _drones: &[(String, crate::gateway::config::Role)],
    ) -> Publisher {
        Publisher
    }
    pub fn arena(&self, _t_ns: u64) {}
    pub fn line(&mut self, _line: &serde_json::Value, _base_ns: u64) {}
}
