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
    /// Run the estimation pipeline on a dataset and write per-frame estimates.
    Replay(piflow::tool::replay::ReplayArgs),
    /// Replay a dataset and compare the estimates with its ground truth.
    Eval(piflow::tool::eval::EvalArgs),
    /// Benchmark the per-frame estimation on synthetic fields.
    Bench(piflow::tool::bench::BenchArgs),
    /// Read (and time) the motion vectors of an H.264 stream.
    H264(piflow::tool::h264::H264Args),
    /// Describe, list, get or set the sensor's parameters.
    Param(piflow::tool::param::ParamArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result: Result<(), Box<dyn std::error::Error>> = match cli.command {
        Command::Sim(args) => piflow::tool::sim::run(&args).map_err(Into::into),
        Command::Replay(args) => piflow::tool::replay::run(&args).map_err(Into::into),
        Command::Eval(args) => piflow::tool::eval::run(&args).map_err(Into::into),
        Command::Bench(args) => piflow::tool::bench::run(&args).map_err(Into::into),
        Command::H264(args) => piflow::tool::h264::run(&args).map_err(Into::into),
        Command::Param(args) => piflow::tool::param::run(&args).map_err(Into::into),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("piflow: {e}");
            ExitCode::FAILURE
        }
    }
}
