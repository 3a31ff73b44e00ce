//! Serial devices in raw mode: 8N1, no flow control, no line discipline,
//! reads that return what has arrived. Shared by the MAVLink serial links
//! and the sonar thread.

use std::fs::{File, OpenOptions};
use std::io;
use std::os::fd::AsFd;
use std::os::unix::fs::OpenOptionsExt;
use std::path::Path;

use nix::sys::termios::{self, BaudRate, ControlFlags, SetArg, SpecialCharacterIndices};

/// The termios speed for `baud`, or an error naming an unsupported rate.
pub fn baud_rate(baud: u32) -> io::Result<BaudRate> {
    Ok(match baud {
        1200 => BaudRate::B1200,
        2400 => BaudRate::B2400,
        4800 => BaudRate::B4800,
        9600 => BaudRate::B9600,
        19200 => BaudRate::B19200,
        38400 => BaudRate::B38400,
        57600 => BaudRate::B57600,
        115200 => BaudRate::B115200,
        230400 => BaudRate::B230400,
        460800 => BaudRate::B460800,
        500000 => BaudRate::B500000,
        921600 => BaudRate::B921600,
        1000000 => BaudRate::B1000000,
        1500000 => BaudRate::B1500000,
        2000000 => BaudRate::B2000000,
        3000000 => BaudRate::B3000000,
        _ => {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("unsupported baud rate {baud}"),
            ))
        }
    })
}

/// Opens the tty at `path` raw 8N1 at `baud`, without flow control and
/// without becoming its controlling terminal; `nonblocking` opens it with
/// O_NONBLOCK. Errors name the device.
pub fn open_raw(path: &Path, baud: u32, nonblocking: bool) -> io::Result<File> {
    let context = |e: io::Error| io::Error::new(e.kind(), format!("{}: {e}", path.display()));
    let rate = baud_rate(baud).map_err(context)?;
    let mut flags = nix::libc::O_NOCTTY | nix::libc::O_CLOEXEC;
    if nonblocking {
        flags |= nix::libc::O_NONBLOCK;
    }
    let file = OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(flags)
        .open(path)
        .map_err(context)?;
    let mut tio = termios::tcgetattr(file.as_fd()).map_err(|e| context(e.into()))?;
    termios::cfmakeraw(&mut tio);
    set_speed(&mut tio, rate);
    tio.control_flags |= ControlFlags::CLOCAL | ControlFlags::CREAD;
    tio.control_flags &= !(ControlFlags::CRTSCTS | ControlFlags::CSTOPB);
    tio.control_chars[SpecialCharacterIndices::VMIN as usize] = 0;
    tio.control_chars[SpecialCharacterIndices::VTIME as usize] = 0;
    termios::tcsetattr(file.as_fd(), SetArg::TCSANOW, &tio).map_err(|e| context(e.into()))?;
    Ok(file)
}

/// Sets input and output speed in the control flags, as glibc's cfsetspeed
/// does on Linux. (The libc crate binds cfsetspeed on 32-bit ARM glibc to
/// the versioned symbol `cfsetspeed@GLIBC_2.4`, which the fully static
/// image build cannot link.)
pub fn set_speed(tio: &mut termios::Termios, rate: BaudRate) {
    tio.control_flags &= !(ControlFlags::CBAUD | ControlFlags::CIBAUD);
    tio.control_flags |= ControlFlags::from_bits_retain(rate as nix::libc::tcflag_t);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unsupported_baud_is_an_error() {
        assert!(baud_rate(12345).is_err());
        assert!(baud_rate(115200).is_ok());
    }

    #[test]
    fn speed_set_in_the_flags_is_what_the_kernel_reports() {
        let pty = nix::pty::openpty(None, None).unwrap();
        for baud in [9600, 57600, 115_200, 921_600] {
            let rate = baud_rate(baud).unwrap();
            let mut tio = termios::tcgetattr(pty.slave.as_fd()).unwrap();
            set_speed(&mut tio, rate);
            termios::tcsetattr(pty.slave.as_fd(), SetArg::TCSANOW, &tio).unwrap();
            let back = termios::tcgetattr(pty.slave.as_fd()).unwrap();
            assert_eq!(termios::cfgetospeed(&back), rate, "{baud}");
            assert_eq!(termios::cfgetispeed(&back), rate, "{baud}");
        }
    }
}
