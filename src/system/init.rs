//! PID 1: brings the board up, then supervises the daemon forever —
//! reaping children, feeding the watchdog, turning signals into an orderly
//! reboot or power-off.

use super::config::{self, SystemConfig};
use super::modules;
use super::mounts::{self, DataState};
use super::supervisor::{Event, Supervisor, Verdict};
use super::watchdog::Watchdog;
use crate::platform::log as system_log;
use nix::poll::{poll, PollFd, PollFlags, PollTimeout};
use nix::sys::reboot::RebootMode;
use nix::sys::signal::{SigSet, SigmaskHow, Signal};
use nix::sys::signalfd::SignalFd;
use nix::sys::wait::{waitpid, WaitPidFlag, WaitStatus};
use std::os::fd::AsFd;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Whether this process is the system's init.
pub fn is_pid1() -> bool {
    nix::unistd::getpid().as_raw() == 1
}

/// Asks PID 1 for an orderly reboot (state flushed first); an ordinary
/// process asks itself, which ends it through its own SIGTERM handling.
pub fn request_reboot() {
    let _ = nix::sys::signal::kill(nix::unistd::getpid(), Signal::SIGTERM);
}

/// Asks PID 1 for an orderly power-off.
pub fn request_power_off() {
    let _ = nix::sys::signal::kill(nix::unistd::getpid(), Signal::SIGPWR);
}

/// How long devices may take to appear after their driver is loaded.
const DEVICE_WAIT: Duration = Duration::from_secs(5);
/// How often the log file is flushed to the data partition.
const LOG_SYNC_PERIOD: Duration = Duration::from_secs(5);
/// How long workers get to save their state when the system goes down.
const STOP_GRACE: Duration = Duration::from_secs(5);

/// The signals PID 1 acts on; blocked in every thread and read from a signalfd.
fn handled_signals() -> SigSet {
    let mut set = SigSet::empty();
    for signal in [
        Signal::SIGCHLD,
        Signal::SIGTERM,
        Signal::SIGINT,
        Signal::SIGPWR,
        Signal::SIGUSR2,
        Signal::SIGHUP,
    ] {
        set.add(signal);
    }
    set
}

/// Gives stdin/stdout/stderr to /dev/console if the kernel left them closed.
pub(crate) fn ensure_console() {
    use std::os::fd::AsRawFd;
    if nix::fcntl::fcntl(std::io::stderr().as_fd(), nix::fcntl::FcntlArg::F_GETFD).is_ok() {
        return;
    }
    if let Ok(console) = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open("/dev/console")
    {
        for fd in 0..3 {
            // SAFETY: dup2 onto the standard descriptors, which are closed.
            unsafe { nix::libc::dup2(console.as_raw_fd(), fd) };
        }
    }
}

/// The booted system: its configuration and the resources the main loop uses.
pub struct Pid1 {
    pub config: SystemConfig,
    /// How the data partition came up.
    pub data: DataState,
    watchdog: Option<Watchdog>,
    signals: Option<SignalFd>,
}

impl Pid1 {
    /// Mounts, loads modules, arms the watchdog. Never fails: every problem
    /// is logged and the system comes up with what works. Call before any
    /// thread is started (the signal mask is inherited).
    pub fn boot() -> Self {
        let mount_errors = mounts::mount_kernel_filesystems();
        ensure_console();
        log::info!("running as PID 1");
        for error in mount_errors {
            log::error!("{error}");
        }
        let signals = block_signals();
        let config = load_system_config();
        load_modules(&config.modules);
        load_cmdline_modules();
        let mut watchdog = open_watchdog(&config);
        log::info!(
            "checking data partition {}",
            config.data.partition.device.display()
        );
        // Recreating the partition writes it in synced chunks, each one
        // progress: the watchdog is fed after each (a hang still resets).
        let mut progress = || feed(&mut watchdog);
        let data = mounts::mount_data(&config.data, DEVICE_WAIT, &mut progress);
        feed(&mut watchdog);
        report_data_state(&data, &config);
        attach_log_file(&config);
        if !mounts::wait_for_device(&config.boot.device, DEVICE_WAIT) {
            log::error!(
                "boot partition {} did not appear",
                config.boot.device.display()
            );
        } else if let Err(error) = mounts::mount_boot(&config.boot) {
            log::error!("{error}: piflow.toml is not available, defaults are used");
        }
        log_mount_table();
        Self {
            config,
            data,
            watchdog,
            signals,
        }
    }

    /// The daemon's command line from the system configuration.
    pub fn daemon_args(&self) -> &[String] {
        &self.config.daemon.args
    }

    /// Runs the main loop forever: feeds the watchdog, reaps children,
    /// restarts failed workers and acts on signals. `stop` is raised to ask
    /// workers to save their state and end before the system goes down.
    /// The loop turning is what the watchdog is fed for: a loop that stops
    /// gets the board reset, whatever the workers still do.
    pub fn supervise(mut self, mut workers: Supervisor, stop: Arc<AtomicBool>) -> ! {
        self.hang_if_tested();
        let tick = self.tick();
        let mut last_log_sync = Instant::now();
        loop {
            self.feed_watchdog();
            if last_log_sync.elapsed() >= LOG_SYNC_PERIOD {
                system_log::sync();
                last_log_sync = Instant::now();
            }
            if let Some(mode) = self.wait_for_signal(tick) {
                self.go_down(mode, &mut workers, &stop);
            }
            for event in workers.poll(Instant::now()) {
                log_worker_event(&event);
            }
            if workers.gave_up() {
                let delay =
                    Duration::from_secs(u64::from(self.config.daemon.fatal_reboot_delay_s.max(1)));
                log::error!(
                    "unrecoverable: a worker keeps failing; rebooting in {} s",
                    delay.as_secs()
                );
                self.sleep_feeding(delay);
                self.go_down(RebootMode::RB_AUTOBOOT, &mut workers, &stop);
            }
        }
    }

    /// The watchdog boot test's fault (`[watchdog] test_hang_file`, set
    /// only in the emulated board's system.toml): when the file exists, the
    /// main loop stops for good right after a last feed, while the workers
    /// go on. Nothing else feeds the watchdog, so it resets the board one
    /// timeout later.
    fn hang_if_tested(&mut self) {
        let Some(file) = self.config.watchdog.test_hang_file.clone() else {
            return;
        };
        if !file.exists() {
            return;
        }
        log::warn!(
            "watchdog test: {} exists: the main loop stops now (no more feeding, reaping or restarts)",
            file.display()
        );
        self.feed_watchdog();
        system_log::sync();
        loop {
            std::thread::park();
        }
    }

    /// The main loop's period: well inside the watchdog timeout.
    fn tick(&self) -> Duration {
        let timeout = self.watchdog.as_ref().map_or(0, |w| w.timeout_s);
        if timeout >= 3 {
            Duration::from_secs(1)
        } else {
            Duration::from_millis(250)
        }
    }

    fn feed_watchdog(&mut self) {
        feed(&mut self.watchdog);
    }

    fn sleep_feeding(&mut self, delay: Duration) {
        let end = Instant::now() + delay;
        while Instant::now() < end {
            self.feed_watchdog();
            std::thread::sleep(Duration::from_millis(500).min(end - Instant::now()));
        }
    }

    /// Waits up to `timeout` for signals; reaps children; returns the
    /// shutdown requested, if any.
    fn wait_for_signal(&mut self, timeout: Duration) -> Option<RebootMode> {
        let Some(signals) = self.signals.as_mut() else {
            std::thread::sleep(timeout);
            reap_children();
            return None;
        };
        let millis = u16::try_from(timeout.as_millis()).unwrap_or(u16::MAX);
        let mut fds = [PollFd::new(signals.as_fd(), PollFlags::POLLIN)];
        if !matches!(poll(&mut fds, PollTimeout::from(millis)), Ok(n) if n > 0) {
            return None;
        }
        let mut request = None;
        while let Ok(Some(info)) = signals.read_signal() {
            match Signal::try_from(info.ssi_signo as i32) {
                Ok(Signal::SIGCHLD) => reap_children(),
                Ok(signal @ (Signal::SIGTERM | Signal::SIGINT)) => {
                    log::info!("{signal}: rebooting");
                    request = Some(RebootMode::RB_AUTOBOOT);
                }
                Ok(signal @ (Signal::SIGPWR | Signal::SIGUSR2)) => {
                    log::info!("{signal}: powering off");
                    request = Some(RebootMode::RB_POWER_OFF);
                }
                Ok(signal) => log::info!("{signal} ignored"),
                Err(_) => {}
            }
        }
        request
    }

    /// Stops the workers (they save their state), flushes the log and the
    /// data partition, then reboots or powers off. Never returns.
    fn go_down(&mut self, mode: RebootMode, workers: &mut Supervisor, stop: &AtomicBool) -> ! {
        stop.store(true, Ordering::SeqCst);
        let end = Instant::now() + STOP_GRACE;
        while Instant::now() < end && !workers.join_all(Duration::from_millis(200)) {
            self.feed_watchdog();
        }
        if !workers.join_all(Duration::ZERO) {
            log::warn!("workers did not stop in time");
        }
        log::info!(
            "{}",
            match mode {
                RebootMode::RB_POWER_OFF => "powering off",
                _ => "rebooting",
            }
        );
        system_log::sync();
        mounts::release_data(&self.config.data.partition.mount_point);
        loop {
            let Err(errno) = nix::sys::reboot::reboot(mode);
            log::error!("reboot(2) failed: {errno}");
            self.sleep_feeding(Duration::from_secs(5));
        }
    }
}

/// Restarts the watchdog's countdown, if there is one.
fn feed(watchdog: &mut Option<Watchdog>) {
    if let Some(watchdog) = watchdog.as_mut() {
        if let Err(error) = watchdog.feed() {
            log::error!("feeding the watchdog: {error}");
        }
    }
}

fn block_signals() -> Option<SignalFd> {
    let set = handled_signals();
    if let Err(errno) = nix::sys::signal::pthread_sigmask(SigmaskHow::SIG_BLOCK, Some(&set), None) {
        log::error!("blocking signals: {errno}");
        return None;
    }
    match SignalFd::with_flags(
        &set,
        nix::sys::signalfd::SfdFlags::SFD_NONBLOCK | nix::sys::signalfd::SfdFlags::SFD_CLOEXEC,
    ) {
        Ok(fd) => Some(fd),
        Err(errno) => {
            log::error!("signalfd: {errno}; signals will not be handled");
            None
        }
    }
}

fn reap_children() {
    loop {
        match waitpid(None, Some(WaitPidFlag::WNOHANG)) {
            Ok(WaitStatus::StillAlive) | Err(_) => return,
            Ok(status) => log::info!("reaped {status:?}"),
        }
    }
}

fn load_system_config() -> SystemConfig {
    match config::load(Path::new(config::SYSTEM_CONFIG)) {
        Ok(config) => config,
        Err(error) => {
            log::error!("{error}; using built-in defaults");
            SystemConfig::default()
        }
    }
}

fn load_modules(wanted: &[String]) {
    if wanted.is_empty() {
        return;
    }
    let dir = modules::running_kernel_dir();
    match modules::load_modules(&dir, wanted) {
        Ok(report) => log::info!(
            "modules loaded: {} (already present: {})",
            report.loaded.join(" "),
            report.present.join(" ")
        ),
        Err(error) => log::error!("kernel modules from {}: {error}", dir.display()),
    }
}

/// Loads the modules the kernel command line asks for (`modules-load=`),
/// after the system's own, so that a wrong name there cannot keep those
/// from loading.
fn load_cmdline_modules() {
    let cmdline = std::fs::read_to_string("/proc/cmdline").unwrap_or_default();
    let (names, bad) = config::cmdline_modules(&cmdline);
    if !bad.is_empty() {
        log::error!("kernel command line: modules-load: not module names: {bad:?}");
    }
    load_modules(&names);
}

fn open_watchdog(config: &SystemConfig) -> Option<Watchdog> {
    let device = &config.watchdog.device;
    if !config.watchdog.enabled {
        log::warn!("watchdog disabled in the system configuration");
        return None;
    }
    if !mounts::wait_for_device(device, DEVICE_WAIT) {
        log::warn!("no watchdog: {} did not appear", device.display());
        return None;
    }
    log::info!("arming watchdog {}", device.display());
    match Watchdog::open(device, config.watchdog.timeout_s) {
        Ok(watchdog) => {
            log::info!(
                "watchdog {} armed, timeout {} s",
                device.display(),
                watchdog.timeout_s
            );
            Some(watchdog)
        }
        Err(error) => {
            log::warn!("no watchdog: {}: {error}", device.display());
            None
        }
    }
}

fn report_data_state(state: &DataState, config: &SystemConfig) {
    let part = &config.data.partition;
    let (device, mount_point) = (part.device.display(), part.mount_point.display());
    match state {
        DataState::Mounted => log::info!("data partition {device} mounted read-write on {mount_point}"),
        DataState::Recreated { reason, kept: false } => log::warn!(
            "data partition RECREATED: {reason}; {device} now holds an empty file system, parameters are back to defaults"
        ),
        DataState::Recreated { reason, kept: true } => log::warn!(
            "data partition RECREATED: {reason}; {device} now holds a new file system with the parameters salvaged from the old one"
        ),
        DataState::InRam(reason) => log::error!(
            "data partition UNUSABLE: {reason}; {mount_point} is in RAM, nothing will persist until it is repaired"
        ),
    }
}

fn attach_log_file(config: &SystemConfig) {
    let path = config.data.partition.mount_point.join(&config.log.file);
    match system_log::RotatingFile::open(&path, config.log.max_bytes, config.log.keep) {
        Ok(file) => system_log::attach_file(file),
        Err(error) => log::error!("log file {}: {error}", path.display()),
    }
}

/// One line listing what is mounted where, read-only or read-write.
fn log_mount_table() {
    let Ok(table) = std::fs::read_to_string("/proc/self/mounts") else {
        log::error!("cannot read /proc/self/mounts");
        return;
    };
    let entries: Vec<String> = table
        .lines()
        .filter_map(|line| {
            let fields: Vec<&str> = line.split_whitespace().collect();
            let mode = fields.get(3)?.split(',').next()?;
            Some(format!("{}={}:{}", fields.get(1)?, fields.get(2)?, mode))
        })
        .collect();
    log::info!("mounts: {}", entries.join(" "));
}

fn log_worker_event(event: &Event) {
    match event {
        Event::Ended {
            worker,
            reason,
            verdict: Verdict::RestartAfter(delay),
        } => log::error!(
            "worker {worker} ended ({reason}); restarting in {} ms",
            delay.as_millis()
        ),
        Event::Ended {
            worker,
            reason,
            verdict: Verdict::GiveUp,
        } => log::error!("worker {worker} ended ({reason}); it failed too often"),
        Event::Restarted { worker } => log::info!("worker {worker} restarted"),
    }
}
