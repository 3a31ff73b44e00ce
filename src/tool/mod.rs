//! Subcommands of the host tool `piflow`.

pub mod sim;
