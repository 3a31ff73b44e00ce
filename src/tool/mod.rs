//! Subcommands of the host tool `piflow`.

pub mod bench;
#[cfg(feature = "sim")]
pub mod dataset_bench;
pub mod eval;
#[cfg(feature = "sim")]
pub mod flow_bench;
pub mod h264;
pub mod param;
pub mod replay;
#[cfg(feature = "sim")]
pub mod sim;
