//! The hardware watchdog (`/dev/watchdog`): once opened, the board resets
//! unless it is fed within the timeout, so a hung PID 1 cannot leave the
//! sensor dead in the air.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::Path;

nix::ioctl_readwrite!(wdioc_settimeout, b'W', 6, nix::libc::c_int);

/// An armed watchdog.
#[derive(Debug)]
pub struct Watchdog {
    device: File,
    /// The timeout the driver accepted (it may round or clamp the request).
    pub timeout_s: u32,
}

impl Watchdog {
    /// Opens (arms) the watchdog and asks for `timeout_s`.
    pub fn open(path: &Path, timeout_s: u32) -> std::io::Result<Self> {
        let device = OpenOptions::new().write(true).open(path)?;
        let mut timeout = nix::libc::c_int::try_from(timeout_s).unwrap_or(nix::libc::c_int::MAX);
        // SAFETY: the descriptor is a watchdog device and `timeout` outlives the call.
        let accepted = match unsafe {
            wdioc_settimeout(std::os::fd::AsRawFd::as_raw_fd(&device), &mut timeout)
        } {
            Ok(_) => u32::try_from(timeout).unwrap_or(timeout_s),
            Err(_) => 0,
        };
        Ok(Self {
            device,
            timeout_s: accepted,
        })
    }

    /// Restarts the countdown.
    pub fn feed(&mut self) -> std::io::Result<()> {
        self.device.write_all(b"\0")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_feed_is_one_write_to_the_device() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("watchdog");
        std::fs::write(&path, b"").unwrap();
        let mut watchdog = Watchdog::open(&path, 15).unwrap();
        // A plain file takes no ioctl: the timeout is reported as unknown.
        assert_eq!(watchdog.timeout_s, 0);
        for _ in 0..3 {
            watchdog.feed().unwrap();
        }
        assert_eq!(std::fs::read(&path).unwrap(), b"\0\0\0");
        assert!(Watchdog::open(&dir.path().join("missing"), 15).is_err());
    }
}
