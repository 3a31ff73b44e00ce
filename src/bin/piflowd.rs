//! `piflowd`: the sensor daemon (PID 1 on the image, an ordinary process elsewhere).
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use clap::Parser;
use nix::sys::signal::{self, SigHandler, Signal};
use piflow::link::{config, run_daemon, ConfigFile, Exit, Overrides};

/// piflow sensor daemon: optical flow, gyro and distance over MAVLink.
///
/// Settings are taken, lowest to highest precedence, from the built-in
/// defaults, the TOML config file (--config), the parameters persisted in
/// --data-dir (written on every accepted PARAM_SET) and the command line
/// (--set). `piflow param describe` lists every parameter.
#[derive(Parser)]
#[command(version, about, long_about)]
struct Cli {
    /// TOML config file: `source`, `links`, `data_dir`, `sonar`, `gyro` and a `[params]` table.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Frame source: `sim:TRAJECTORY[,texture=X,noise=L,seed=N,altitude=M,fps=F,size=WxH,duration=S]`
    /// (squares, circles, hover-yaw, flight) runs the simulated rig in real
    /// time; `replay:DIR` plays a recorded dataset in a loop.
    #[arg(long, value_name = "SOURCE")]
    source: Option<String>,
    /// MAVLink link, repeatable: `udpout:HOST:PORT`, `udpin:HOST:PORT`,
    /// `serial:/dev/ttyX[:BAUD]` (e.g. the kernel's SC16IS752 /dev/ttySC0),
    /// `sc16is752:/dev/spidevB.C[:BAUD[:A|B[:IRQ_GPIO]]]` (the bridge driven
    /// from user space; needs --features rpi or linux-hal). Every link gets
    /// every message; requests are answered on the link they came from.
    #[arg(long = "link", value_name = "URL")]
    links: Vec<String>,
    /// Directory of the persisted parameters (params.txt).
    #[arg(long, value_name = "DIR")]
    data_dir: Option<PathBuf>,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long, value_name = "S")]
    duration: Option<f64>,
    /// Parameter override NAME=VALUE, repeatable (not persisted).
    #[arg(long = "set", value_name = "NAME=VALUE")]
    set: Vec<String>,
    /// HRLV-EZ4 sonar on this serial device (9600 8N1), e.g. /dev/ttyAMA0;
    /// replaces the frame source's range (SONAR_* parameters apply).
    #[arg(long, value_name = "TTY")]
    sonar: Option<String>,
    /// L3GD20H gyro: `i2c:BUS[:GPIO]` with INT2 on GPIO (polled without);
    /// replaces the frame source's gyro (GYRO_* parameters apply; needs a
    /// build with --features rpi or linux-hal).
    #[arg(long, value_name = "SPEC")]
    gyro: Option<String>,
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: nix::libc::c_int) {
    STOP.store(true, Ordering::Relaxed);
}

fn install_signal_handlers() {
    for sig in [Signal::SIGINT, Signal::SIGTERM] {
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
        if let Err(e) = unsafe { signal::signal(sig, SigHandler::Handler(on_signal)) } {
            eprintln!("piflowd: cannot handle {sig}: {e}");
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let duration = match cli.duration {
        Some(s) if s.is_finite() && s > 0.0 => Some(Duration::from_secs_f64(s)),
        Some(s) => {
            eprintln!("piflowd: --duration {s}: expected a positive number of seconds");
            return ExitCode::FAILURE;
        }
        None => None,
    };
    install_signal_handlers();
    piflow::system::rt::lock_memory();
    let overrides = Overrides {
        source: cli.source,
        links: cli.links,
        data_dir: cli.data_dir,
        duration,
        params: cli.set,
        sonar: cli.sonar,
        gyro: cli.gyro,
    };
    loop {
        let mut notices = Vec::new();
        let file = cli
            .config
            .as_ref()
            .and_then(|path| match ConfigFile::load(path) {
                Ok(f) => Some(f),
                Err(e) => {
                    notices.push(format!("config ignored: {e}"));
                    None
                }
            });
        let (daemon_config, warnings) = config::resolve(file.as_ref(), &overrides);
        notices.extend(warnings);
        let result = run_daemon(&daemon_config, &notices, &STOP);
        match result {
            Ok(Exit::Reboot) if !STOP.load(Ordering::Relaxed) => {
                eprintln!("piflowd: restarting");
                continue;
            }
            Ok(_) => return ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("piflowd: {e}");
                return ExitCode::FAILURE;
            }
        }
    }
}
