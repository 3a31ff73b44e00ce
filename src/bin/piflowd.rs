//! `piflowd`: the sensor daemon (PID 1 on the image, an ordinary process elsewhere).
use clap::Parser;
use piflow::system::supervisor::{RestartPolicy, Supervisor, WorkerBody};
use piflow::system::{self, log, Pid1};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// piflow sensor daemon.
#[derive(Parser, Clone)]
#[command(version, about)]
struct Cli {}

/// Runs the daemon until `stop` is raised.
fn run_daemon(_cli: &Cli, stop: &AtomicBool) -> Result<(), String> {
    while !stop.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(100));
    }
    Ok(())
}

/// As PID 1: bring the system up, then keep the daemon running forever.
fn run_as_init() -> ! {
    let pid1 = Pid1::boot();
    let args = std::iter::once("piflowd".to_string()).chain(pid1.daemon_args().iter().cloned());
    let cli = match Cli::try_parse_from(args) {
        Ok(cli) => cli,
        Err(error) => {
            log::error(&format!(
                "daemon arguments in the system configuration: {error}; using none"
            ));
            Cli::parse_from(["piflowd"])
        }
    };
    let stop = Arc::new(AtomicBool::new(false));
    let worker_stop = Arc::clone(&stop);
    let body: WorkerBody = Arc::new(move || run_daemon(&cli, &worker_stop));
    let mut workers = Supervisor::new(RestartPolicy::default());
    if let Err(error) = workers.spawn("daemon", body) {
        log::error(&format!("starting the daemon thread: {error}"));
    }
    pid1.supervise(workers, stop)
}

fn main() {
    if system::stage1::is_stage1() {
        system::stage1::run();
    }
    if system::is_pid1() {
        run_as_init();
    }
    let cli = Cli::parse();
    let stop = AtomicBool::new(false);
    if let Err(error) = run_daemon(&cli, &stop) {
        eprintln!("piflowd: {error}");
        std::process::exit(1);
    }
}
