//! A pseudo-terminal standing in for a serial device: the code under test
//! opens `path` like a tty, the test writes the device's bytes to `master`.

use nix::pty::openpty;
use std::fs::File;
use std::os::fd::{AsRawFd, OwnedFd};

/// An open pseudo-terminal pair.
pub struct Pty {
    /// The side the test writes the device's output to.
    pub master: File,
    /// The side the code under test opens by `path`, kept open so the
    /// terminal stays configured between opens.
    _slave: OwnedFd,
    /// The slave's device path, e.g. `/dev/pts/3`.
    pub path: String,
}

impl Pty {
    /// Opens a new pair.
    pub fn open() -> Pty {
        let pair = openpty(None, None).expect("openpty");
        let path = std::fs::read_link(format!("/proc/self/fd/{}", pair.slave.as_raw_fd()))
            .expect("pty name")
            .to_string_lossy()
            .into_owned();
        Pty {
            master: File::from(pair.master),
            _slave: pair.slave,
            path,
        }
    }
}
