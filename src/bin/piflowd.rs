//! `piflowd`: the sensor daemon (PID 1 on the image, an ordinary process elsewhere).
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use clap::Parser;
use nix::sys::signal::{self, SigHandler, Signal};
use piflow::app::{config, run_daemon, ConfigFile, Exit, Overrides};
use piflow::platform::log as system_log;
use piflow::system::supervisor::{RestartPolicy, Supervisor, WorkerBody};
use piflow::system::{self, Pid1};

/// piflow sensor daemon: optical flow, gyro and distance over MAVLink.
///
/// Settings are taken, lowest to highest precedence, from the built-in
/// defaults, the TOML config file (--config), the values set over MAVLink
/// (stored in --data-dir, which holds only those) and the command line
/// (--set). `piflow param describe` lists every parameter.
///
/// As PID 1 (on the SD image) it first brings the system up and takes its
/// command line from `/etc/piflow/system.toml` (`[daemon] args`).
#[derive(Parser)]
#[command(version, about, long_about)]
struct Cli {
    /// TOML config file: `source`, `flow`, `links`, `data_dir`, `sonar`, `gyro`,
    /// `record`, `record_limit_mib` and a `[params]` table.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Frame source: `replay:DIR` plays a recorded dataset in a loop;
    /// `h264:FILE` plays a recorded H.264 stream (CAVLC) once, its vectors
    /// as flow, with the capture times in `FILE.pts` (timecode format v2,
    /// as `raspivid --save-pts` writes);
    /// `sim:TRAJECTORY[,texture=X,noise=L,seed=N,altitude=M,fps=F,size=WxH,duration=S,rest=S]`
    /// (squares, circles, hover-yaw, flight) runs the simulated rig in real
    /// time (builds with the `sim` feature, the default; not the card's);
    /// `mmal[:width=W,height=H,fps=F]` is the Raspberry Pi camera's encoder
    /// vectors (builds with the `mmal` feature; unset options come from
    /// IMAGE_WIDTH, IMAGE_HEIGHT and CAM_FPS);
    /// `v4l2:/dev/videoN[,width=W,height=H,fps=F,format=GREY|YUYV|NV12|YU12,exposure=US,ctrl.NAME=V]`
    /// is a V4L2 capture device (USB cameras too) read with `--flow sad`
    /// or `--flow lk`;
    /// `v4l2m2m:/dev/videoN[,capture=/dev/videoM,input=NV12|YU12,gop=N,level=L,bitrate=BPS,…]`
    /// feeds that capture device (default /dev/video0, with its options)
    /// into a V4L2 H.264 encoder (the Pi's is /dev/video11) and reads the
    /// encoder's motion vectors.
    #[arg(long, value_name = "SOURCE")]
    source: Option<String>,
    /// Flow estimator: `cme` (the encoder's vectors, the default), `sad`
    /// (CPU block matching) or `lk` (CPU pyramidal Lucas-Kanade); the CPU
    /// estimators read luma planes (`sim:` renders them, `replay:` needs
    /// the dataset's luma.raw).
    #[arg(long, value_name = "FLOW")]
    flow: Option<String>,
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
    /// Record what the sensors produce (CME buffers, frame times, gyro,
    /// range) as datasets for `piflow replay`, each in a new numbered
    /// directory under DIR (e.g. /data/rec).
    #[arg(long, value_name = "DIR")]
    record: Option<PathBuf>,
    /// Most MiB the recording directory may hold (default 256); recording
    /// stops cleanly when the next frame would exceed it.
    #[arg(long, value_name = "MIB")]
    record_limit: Option<u64>,
}

impl Cli {
    fn overrides(&self) -> Result<Overrides, String> {
        let duration = match self.duration {
            Some(s) if s.is_finite() && s > 0.0 => Some(Duration::from_secs_f64(s)),
            Some(s) => {
                return Err(format!(
                    "--duration {s}: expected a positive number of seconds"
                ))
            }
            None => None,
        };
        Ok(Overrides {
            source: self.source.clone(),
            flow: self.flow.clone(),
            links: self.links.clone(),
            data_dir: self.data_dir.clone(),
            duration,
            params: self.set.clone(),
            sonar: self.sonar.clone(),
            gyro: self.gyro.clone(),
            record: self.record.clone(),
            record_limit_mib: self.record_limit,
        })
    }

    /// Loads the config file and runs the daemon once; the configuration's
    /// problems are logged and sent as STATUSTEXT.
    fn run_once(&self, overrides: &Overrides, stop: &AtomicBool) -> Result<Exit, String> {
        let mut notices = Vec::new();
        let file = self
            .config
            .as_ref()
            .and_then(|path| match ConfigFile::load(path) {
                Ok(f) => Some(f),
                Err(e) => {
                    notices.push(format!("config ignored: {e}"));
                    None
                }
            });
        let (daemon_config, warnings) = config::resolve(file.as_ref(), overrides);
        notices.extend(warnings);
        run_daemon(&daemon_config, &notices, stop).map_err(|e| e.to_string())
    }
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: nix::libc::c_int) {
    STOP.store(true, Ordering::Relaxed);
}

fn install_signal_handlers() {
    for sig in [Signal::SIGINT, Signal::SIGTERM] {
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
        if let Err(e) = unsafe { signal::signal(sig, SigHandler::Handler(on_signal)) } {
            log::error!("cannot handle {sig}: {e}");
        }
    }
}

/// The daemon as PID 1's worker: a commanded reboot or shutdown goes to
/// PID 1, which flushes and unmounts before resetting the board. What PID 1
/// logged as warnings or errors the daemon forwards as STATUSTEXT.
fn daemon_worker(cli: &Cli, overrides: &Overrides, stop: &AtomicBool) -> Result<(), String> {
    match cli.run_once(overrides, stop)? {
        Exit::Reboot => system::request_reboot(),
        Exit::Shutdown => system::request_power_off(),
        Exit::Stopped | Exit::Elapsed => {}
    }
    Ok(())
}

/// As PID 1: bring the system up, then keep the daemon running forever.
fn run_as_init() -> ! {
    let pid1 = Pid1::boot();
    piflow::platform::rt::lock_memory();
    let args = std::iter::once("piflowd".to_string()).chain(pid1.daemon_args().iter().cloned());
    let cli = Cli::try_parse_from(args).unwrap_or_else(|error| {
        log::error!("daemon arguments in the system configuration: {error}; using none");
        Cli::parse_from(["piflowd"])
    });
    let overrides = cli.overrides().unwrap_or_else(|error| {
        log::error!("daemon arguments: {error}; ignoring them");
        Overrides::default()
    });
    let stop = Arc::new(AtomicBool::new(false));
    let worker_stop = Arc::clone(&stop);
    let body: WorkerBody = Arc::new(move || daemon_worker(&cli, &overrides, &worker_stop));
    let mut workers = Supervisor::new(RestartPolicy::default());
    if let Err(error) = workers.spawn("daemon", body) {
        log::error!("starting the daemon thread: {error}");
    }
    pid1.supervise(workers, stop)
}

fn main() -> ExitCode {
    system_log::install();
    if system::stage1::is_stage1() {
        system::stage1::run();
    }
    if system::is_pid1() {
        run_as_init();
    }
    let cli = Cli::parse();
    let overrides = match cli.overrides() {
        Ok(overrides) => overrides,
        Err(error) => {
            log::error!("{error}");
            return ExitCode::FAILURE;
        }
    };
    install_signal_handlers();
    piflow::platform::rt::lock_memory();
    loop {
        match cli.run_once(&overrides, &STOP) {
            Ok(Exit::Reboot) if !STOP.load(Ordering::Relaxed) => {
                log::info!("restarting");
                continue;
            }
            Ok(_) => return ExitCode::SUCCESS,
            Err(e) => {
                log::error!("{e}");
                return ExitCode::FAILURE;
            }
        }
    }
}
