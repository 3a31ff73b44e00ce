//! A UDP socket on 127.0.0.1 for a test to receive what the daemon sends.

use std::net::UdpSocket;
use std::time::Duration;

/// A socket on a free port of 127.0.0.1 whose reads give up after
/// `timeout`, and its port.
pub fn listener(timeout: Duration) -> (UdpSocket, u16) {
    let socket = UdpSocket::bind("127.0.0.1:0").expect("bind 127.0.0.1");
    socket
        .set_read_timeout(Some(timeout))
        .expect("read timeout");
    let port = socket.local_addr().expect("local address").port();
    (socket, port)
}
