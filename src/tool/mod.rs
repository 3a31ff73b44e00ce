//! Subcommands of the host tool `piflow`.

pub mod bench;
pub mod eval;
pub mod replay;
pub mod sim;
