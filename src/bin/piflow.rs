//! `piflow`: the host tool (simulate, replay, evaluate, benchmark, parameters).
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use piflow::tool;

/// piflow host tool.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Benchmark the per-frame estimation on synthetic fields.
    Bench(tool::bench::BenchArgs),
    /// Simulate a sensor rig and write a dataset.
    Sim(tool::sim::SimArgs),
    /// Describe, list, get or set the sensor's parameters.
    Param(tool::param::ParamArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result: Result<(), Box<dyn std::error::Error>> = match cli.command {
        Command::Bench(args) => tool::bench::run(&args).map_err(Into::into),
        Command::Sim(args) => tool::sim::run(&args).map_err(Into::into),
        Command::Param(args) => tool::param::run(&args).map_err(Into::into),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("piflow: {e}");
            ExitCode::FAILURE
        }
    }
}
