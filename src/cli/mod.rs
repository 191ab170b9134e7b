//! The commands of the `dacoop` binary, one a file: each owns its arguments and its `run`.

pub mod analyse;
pub mod bench_api;
pub mod bench_loop;
pub mod campaign;
pub mod conformance;
pub mod export;
pub mod generalise;
pub mod load;
pub mod mocap;
pub mod replay;
pub mod run;
pub mod serve;
pub mod shared;
pub mod sim;
pub mod sweep;
pub mod train;
pub mod validate;
