//! Subcommands of the host tool `piflow`.
