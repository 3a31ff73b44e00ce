//! `piflow`: the host tool (simulate, replay, evaluate, benchmark, parameters).
use clap::Parser;

/// piflow host tool.
#[derive(Parser)]
#[command(version, about)]
struct Cli {}

fn main() {
    let _cli = Cli::parse();
}
