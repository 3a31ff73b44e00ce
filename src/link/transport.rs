//! Byte transports under MAVLink links: UDP (client and server) and serial
//! ports (raw termios). Framing and CRC are [`super::frame`]'s; this module
//! only moves bytes (datagrams for UDP, a byte stream otherwise), with a
//! stop flag so that reader threads end promptly.

use std::fmt;
use std::fs::File;
use std::io::{self, Read, Write};
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::os::fd::AsFd;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use nix::poll::{poll, PollFd, PollFlags, PollTimeout};

use super::peers::PeerTable;
use crate::platform::bridge::{open_link, BridgeSpec};
use crate::platform::tty;

/// How often blocked reads look at the stop flag.
const STOP_POLL: Duration = Duration::from_millis(100);

/// A link address as given on the command line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum LinkUrl {
    /// `udpout:HOST:PORT` — send to a fixed peer, accept its replies.
    UdpOut(String),
    /// `udpin:HOST:PORT` — listen; serve every peer that sent a valid
    /// frame lately (see [`super::peers`]).
    UdpIn(String),
    /// `serial:/dev/ttyX[:BAUD]` — a tty in raw 8N1 mode.
    Serial(PathBuf, Option<u32>),
    /// `sc16is752:/dev/spidevB.C[:BAUD[:A|B[:IRQ_GPIO]]]` — an SC16IS752
    /// UART driven from user space over spidev (kernels without sc16is7xx).
    Sc16is752(BridgeSpec),
}

/// A link URL that cannot be understood.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UrlError(pub String);

impl fmt::Display for UrlError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "bad link {:?}: expected udpout:HOST:PORT, udpin:HOST:PORT, serial:/dev/ttyX:BAUD or sc16is752:/dev/spidevB.C[:BAUD[:A|B[:IRQ_GPIO]]]",
            self.0
        )
    }
}

impl std::error::Error for UrlError {}

impl std::str::FromStr for LinkUrl {
    type Err = UrlError;

    fn from_str(s: &str) -> Result<Self, UrlError> {
        let err = || UrlError(s.to_string());
        let (scheme, rest) = s.split_once(':').ok_or_else(err)?;
        match scheme {
            "udpout" | "udpin" => {
                let (host, port) = rest.rsplit_once(':').ok_or_else(err)?;
                if host.is_empty() || port.parse::<u16>().is_err() {
                    return Err(err());
                }
                Ok(if scheme == "udpout" {
                    Self::UdpOut(rest.to_string())
                } else {
                    Self::UdpIn(rest.to_string())
                })
            }
            "serial" => {
                if rest.is_empty() {
                    return Err(err());
                }
                match rest.rsplit_once(':') {
                    Some((path, baud)) => {
                        let baud = baud.parse::<u32>().map_err(|_| err())?;
                        Ok(Self::Serial(PathBuf::from(path), Some(baud)))
                    }
                    None => Ok(Self::Serial(PathBuf::from(rest), None)),
                }
            }
            "sc16is752" => BridgeSpec::parse(s).map(Self::Sc16is752).map_err(|_| err()),
            _ => Err(err()),
        }
    }
}

impl fmt::Display for LinkUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::UdpOut(a) => write!(f, "udpout:{a}"),
            Self::UdpIn(a) => write!(f, "udpin:{a}"),
            Self::Serial(p, Some(b)) => write!(f, "serial:{}:{b}", p.display()),
            Self::Serial(p, None) => write!(f, "serial:{}", p.display()),
            Self::Sc16is752(spec) => write!(f, "{spec}"),
        }
    }
}

/// Opening a link failed.
#[derive(Debug)]
pub struct OpenError {
    /// The link that failed.
    pub url: String,
    /// What went wrong.
    pub source: io::Error,
}

impl fmt::Display for OpenError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "cannot open link {}: {}", self.url, self.source)
    }
}

impl std::error::Error for OpenError {}

/// Receiving half of a stream transport: a byte stream that reports end of
/// stream (`Ok(0)`) once `stop` is set.
pub type ByteSource = Box<dyn Read + Send>;

/// Receiving half of a transport.
pub enum Receiver {
    /// Serial ports and bridges: bytes without boundaries.
    Stream(ByteSource),
    /// UDP: each datagram is one unit.
    Datagrams(DatagramSource),
}

/// Sending half of a transport: each `write` call sends one whole frame.
pub type ByteSink = Box<dyn Write + Send>;

/// Opens `url`; `default_baud` applies to serial links given without speed.
pub fn open(
    url: &LinkUrl,
    default_baud: u32,
    stop: Arc<AtomicBool>,
) -> Result<(Receiver, ByteSink), OpenError> {
    let fail = |source| OpenError {
        url: url.to_string(),
        source,
    };
    match url {
        LinkUrl::UdpOut(addr) => {
            let peer = resolve(addr).map_err(fail)?;
            let bind: SocketAddr = if peer.is_ipv4() {
                "0.0.0.0:0".parse().map_err(|_| fail(invalid("bind")))?
            } else {
                "[::]:0".parse().map_err(|_| fail(invalid("bind")))?
            };
            let socket = UdpSocket::bind(bind).map_err(fail)?;
            udp_pair(socket, Peers::Fixed(peer), stop).map_err(fail)
        }
        LinkUrl::UdpIn(addr) => {
            let socket = UdpSocket::bind(resolve(addr).map_err(fail)?).map_err(fail)?;
            let table = Arc::new(Mutex::new(PeerTable::default()));
            udp_pair(socket, Peers::Table(table), stop).map_err(fail)
        }
        LinkUrl::Serial(path, baud) => {
            let file = tty::open_raw(path, baud.unwrap_or(default_baud), false).map_err(fail)?;
            let file = Arc::new(file);
            let source = TtySource {
                file: Arc::clone(&file),
                stop,
            };
            Ok((Receiver::Stream(Box::new(source)), Box::new(TtySink(file))))
        }
        LinkUrl::Sc16is752(spec) => open_link(spec, stop)
            .map(|(source, sink)| (Receiver::Stream(source), sink))
            .map_err(fail),
    }
}

fn invalid(what: &str) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidInput, what.to_string())
}

fn resolve(addr: &str) -> io::Result<SocketAddr> {
    addr.to_socket_addrs()?
        .next()
        .ok_or_else(|| invalid("address does not resolve"))
}

/// Whom a UDP link sends to.
#[derive(Clone)]
enum Peers {
    /// `udpout`: the configured address, always.
    Fixed(SocketAddr),
    /// `udpin`: the live peers of the table.
    Table(Arc<Mutex<PeerTable>>),
}

/// Largest UDP payload.
pub const MAX_DATAGRAM: usize = 65536;

fn udp_pair(
    socket: UdpSocket,
    peers: Peers,
    stop: Arc<AtomicBool>,
) -> io::Result<(Receiver, ByteSink)> {
    socket.set_read_timeout(Some(STOP_POLL))?;
    let socket = Arc::new(socket);
    let source = DatagramSource {
        socket: Arc::clone(&socket),
        peers: peers.clone(),
        stop,
    };
    Ok((
        Receiver::Datagrams(source),
        Box::new(UdpSink { socket, peers }),
    ))
}

/// The receiving half of a UDP link: whole datagrams and their senders.
pub struct DatagramSource {
    socket: Arc<UdpSocket>,
    peers: Peers,
    stop: Arc<AtomicBool>,
}

impl DatagramSource {
    /// Waits for the next datagram into `buf` (room for [`MAX_DATAGRAM`]
    /// bytes): its length and sender, or `None` once the link is stopped.
    pub fn recv(&self, buf: &mut [u8]) -> io::Result<Option<(usize, SocketAddr)>> {
        loop {
            if self.stop.load(Ordering::Relaxed) {
                return Ok(None);
            }
            match self.socket.recv_from(buf) {
                Ok((n, from)) => return Ok(Some((n, from))),
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock
                            | io::ErrorKind::TimedOut
                            | io::ErrorKind::Interrupted
                            // ICMP port unreachable from an absent udpout peer.
                            | io::ErrorKind::ConnectionRefused
                    ) => {}
                Err(e) => return Err(e),
            }
        }
    }

    /// Records that `from` sent a valid frame. On `udpin` it becomes (or
    /// stays) a peer; false when the peer table is full (the frame is then
    /// not served). A `udpout` link accepts every sender.
    pub fn admit(&self, from: SocketAddr) -> bool {
        match &self.peers {
            Peers::Fixed(_) => true,
            Peers::Table(table) => table
                .lock()
                .map(|mut t| t.admit(from, Instant::now()))
                .unwrap_or(false),
        }
    }
}

/// Sends each write as one datagram to every peer (dropped silently while
/// a `udpin` link has none).
struct UdpSink {
    socket: Arc<UdpSocket>,
    peers: Peers,
}

impl UdpSink {
    fn send(&self, buf: &[u8], addr: SocketAddr) -> io::Result<()> {
        match self.socket.send_to(buf, addr) {
            Ok(_) => Ok(()),
            Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => Ok(()),
            Err(e) => Err(e),
        }
    }
}

impl Write for UdpSink {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        match &self.peers {
            Peers::Fixed(addr) => self.send(buf, *addr)?,
            Peers::Table(table) => {
                // Copied out, so that the reader is not held up by sends.
                let live = table.lock().map(|t| t.live(Instant::now()));
                let mut first_error = None;
                for addr in live.into_iter().flatten().flatten() {
                    if let Err(e) = self.send(buf, addr) {
                        first_error.get_or_insert(e);
                    }
                }
                if let Some(e) = first_error {
                    return Err(e);
                }
            }
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// Reads a tty, waking every [`STOP_POLL`] to look at the stop flag.
struct TtySource {
    file: Arc<File>,
    stop: Arc<AtomicBool>,
}

impl Read for TtySource {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        loop {
            if self.stop.load(Ordering::Relaxed) {
                return Ok(0);
            }
            let mut fds = [PollFd::new(self.file.as_fd(), PollFlags::POLLIN)];
            match poll(&mut fds, PollTimeout::from(STOP_POLL.as_millis() as u16)) {
                Ok(0) => continue,
                Ok(_) => {}
                Err(nix::errno::Errno::EINTR) => continue,
                Err(e) => return Err(e.into()),
            }
            match (&*self.file).read(buf) {
                Ok(0) => continue,
                Ok(n) => return Ok(n),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => continue,
                Err(e) => return Err(e),
            }
        }
    }
}

struct TtySink(Arc<File>);

impl Write for TtySink {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        (&*self.0).write(buf)
    }

    fn flush(&mut self) -> io::Result<()> {
        (&*self.0).flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_link_urls() {
        assert_eq!(
            "udpout:127.0.0.1:14550".parse(),
            Ok(LinkUrl::UdpOut("127.0.0.1:14550".into()))
        );
        assert_eq!(
            "udpin:0.0.0.0:14540".parse(),
            Ok(LinkUrl::UdpIn("0.0.0.0:14540".into()))
        );
        assert_eq!(
            "serial:/dev/ttyAMA0:115200".parse(),
            Ok(LinkUrl::Serial("/dev/ttyAMA0".into(), Some(115200)))
        );
        assert_eq!(
            "serial:/dev/ttySC0".parse(),
            Ok(LinkUrl::Serial("/dev/ttySC0".into(), None))
        );
        for bad in [
            "tcp:1.2.3.4:5",
            "udpout:1.2.3.4",
            "udpin::x",
            "serial:",
            "x",
        ] {
            assert!(bad.parse::<LinkUrl>().is_err(), "{bad} accepted");
        }
        let url: LinkUrl = "serial:/dev/ttyS1:57600".parse().unwrap();
        assert_eq!(url.to_string(), "serial:/dev/ttyS1:57600");
    }
}
