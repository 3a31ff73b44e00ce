//! The first stage, for kernels whose SD-card and squashfs drivers are
//! modules (the generic Debian kernel used on the emulated board): run as
//! `/init` from a tiny initramfs holding only `piflowd` and those modules,
//! it loads them, mounts the root named by `root=`/`rootfstype=` read-only,
//! frees the initramfs, moves /dev over, switches root and executes
//! `init=` (normally `/sbin/piflowd` again, as the real PID 1).
//!
//! The production kernel has these drivers built in and boots straight
//! from the root partition, without this stage.

use super::config::{self, kernel_param, Stage1Config};
use super::modules;
use super::mounts::wait_for_device;
use nix::mount::{mount, umount2, MntFlags, MsFlags};
use std::ffi::CString;
use std::fmt;
use std::os::unix::fs::MetadataExt;
use std::path::Path;
use std::time::Duration;

/// Where the root is mounted before the switch.
const NEW_ROOT: &str = "/newroot";

/// Whether this process is the first stage (PID 1 inside the initramfs).
pub fn is_stage1() -> bool {
    super::is_pid1() && Path::new(config::STAGE1_CONFIG).exists()
}

/// A step of the first stage that failed.
#[derive(Debug)]
struct StageError(String);

impl fmt::Display for StageError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

fn step<T, E: fmt::Display>(what: &str, result: Result<T, E>) -> Result<T, StageError> {
    result.map_err(|error| StageError(format!("{what}: {error}")))
}

/// Runs the first stage; on failure logs why and reboots after a delay.
pub fn run() -> ! {
    let error = match switch_to_root() {
        Ok(never) => match never {},
        Err(error) => error,
    };
    log::error!("first stage failed: {error}; rebooting in 10 s");
    std::thread::sleep(Duration::from_secs(10));
    let _ = nix::sys::reboot::reboot(nix::sys::reboot::RebootMode::RB_AUTOBOOT);
    loop {
        std::thread::sleep(Duration::from_secs(3600));
    }
}

fn switch_to_root() -> Result<std::convert::Infallible, StageError> {
    let secure = MsFlags::MS_NOSUID | MsFlags::MS_NODEV | MsFlags::MS_NOEXEC;
    step(
        "mounting /proc",
        mount(Some("proc"), "/proc", Some("proc"), secure, None::<&str>),
    )?;
    step(
        "mounting /sys",
        mount(Some("sysfs"), "/sys", Some("sysfs"), secure, None::<&str>),
    )?;
    step(
        "mounting /dev",
        mount(
            Some("devtmpfs"),
            "/dev",
            Some("devtmpfs"),
            MsFlags::MS_NOSUID,
            Some("mode=0755"),
        ),
    )?;
    super::init::ensure_console();
    log::info!("first stage: loading the root file system's drivers");

    let settings: Stage1Config =
        config::load(Path::new(config::STAGE1_CONFIG)).unwrap_or_else(|error| {
            log::error!("{error}; using defaults");
            Stage1Config::default()
        });
    let dir = modules::running_kernel_dir();
    let report = step(
        "loading modules",
        modules::load_modules(&dir, &settings.modules),
    )?;
    log::info!("first stage: modules loaded: {}", report.loaded.join(" "));

    let cmdline = step(
        "reading /proc/cmdline",
        std::fs::read_to_string("/proc/cmdline"),
    )?;
    let root = kernel_param(&cmdline, "root")
        .ok_or_else(|| StageError("no root= on the kernel command line".into()))?;
    let fstype = kernel_param(&cmdline, "rootfstype").unwrap_or("squashfs");
    let init = kernel_param(&cmdline, "init").unwrap_or("/sbin/piflowd");
    let wait = Duration::from_secs(u64::from(settings.root_wait_s));
    if !wait_for_device(Path::new(root), wait) {
        return Err(StageError(format!(
            "root device {root} did not appear within {} s",
            settings.root_wait_s
        )));
    }
    step("creating /newroot", std::fs::create_dir_all(NEW_ROOT))?;
    let flags = MsFlags::MS_RDONLY | MsFlags::MS_NODEV | MsFlags::MS_NOSUID;
    step(
        &format!("mounting {root} ({fstype})"),
        mount(Some(root), NEW_ROOT, Some(fstype), flags, None::<&str>),
    )?;
    log::info!("first stage: {root} mounted read-only; starting {init}");

    free_initramfs();
    step(
        "moving /dev",
        mount(
            Some("/dev"),
            "/newroot/dev",
            None::<&str>,
            MsFlags::MS_MOVE,
            None::<&str>,
        ),
    )?;
    let _ = umount2("/proc", MntFlags::MNT_DETACH);
    let _ = umount2("/sys", MntFlags::MNT_DETACH);
    step("entering /newroot", nix::unistd::chdir(NEW_ROOT))?;
    step(
        "moving the root",
        mount(Some("."), "/", None::<&str>, MsFlags::MS_MOVE, None::<&str>),
    )?;
    step("chroot", nix::unistd::chroot("."))?;
    step("chdir /", nix::unistd::chdir("/"))?;
    let program = step("init path", CString::new(init))?;
    step(
        &format!("executing {init}"),
        nix::unistd::execv(&program, &[&program]),
    )
}

/// Deletes the initramfs' files (its memory is not freed otherwise),
/// staying on the initramfs' own file system.
fn free_initramfs() {
    let Ok(root) = std::fs::symlink_metadata("/") else {
        return;
    };
    remove_tree(Path::new("/"), root.dev());
}

fn remove_tree(dir: &Path, device: u64) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        let Ok(meta) = std::fs::symlink_metadata(&path) else {
            continue;
        };
        if meta.dev() != device {
            continue;
        }
        if meta.is_dir() {
            remove_tree(&path, device);
            let _ = std::fs::remove_dir(&path);
        } else {
            let _ = std::fs::remove_file(&path);
        }
    }
}
