//! `piflowd`: the sensor daemon (PID 1 on the image, an ordinary process elsewhere).
use clap::Parser;

/// piflow sensor daemon.
#[derive(Parser)]
#[command(version, about)]
struct Cli {}

fn main() {
    let _cli = Cli::parse();
}
