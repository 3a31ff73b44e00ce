//! `piflow`: the host tool (simulate, replay, evaluate, benchmark, parameters).
use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// piflow host tool.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate a sensor rig and write a dataset.
    Sim(piflow::tool::sim::SimArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result: Result<(), Box<dyn std::error::Error>> = match cli.command {
        Command::Sim(args) => piflow::tool::sim::run(&args).map_err(Into::into),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("piflow: {e}");
            ExitCode::FAILURE
        }
    }
}
