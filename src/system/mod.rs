//! PID-1 duties: mounts, modules, watchdog, supervision.
//!
//! On the image `piflowd` is the init process: [`Pid1::boot`] mounts the
//! file systems, loads kernel modules and arms the watchdog, then
//! [`Pid1::supervise`] keeps the daemon's workers alive forever. Started as
//! an ordinary process (`!is_pid1()`), none of this runs.
//!
//! Data flow at boot: kernel → ([`stage1`] from an initramfs, emulated
//! board only) → [`Pid1::boot`] ([`config`] → [`modules`] → [`watchdog`] →
//! [`mounts`] → [`crate::platform::log`] file) → daemon workers under [`supervisor`].

pub mod config;
mod init;
pub mod modules;
pub mod mounts;
pub mod stage1;
pub mod supervisor;
pub mod watchdog;

pub use init::{is_pid1, request_power_off, request_reboot, Pid1};
