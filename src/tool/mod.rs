//! Subcommands of the host tool `piflow`.

pub mod bench;
pub mod param;
pub mod sim;
