//! The peers a `udpin` link serves: every address that has sent a valid
//! MAVLink frame (CRC right and, with signing on, signature right) within
//! [`PEER_EXPIRY`], at most [`MAX_PEERS`] of them. Junk, bad CRCs and
//! refused signatures never make an address a peer, so they can neither
//! take the stream away from a ground station nor stall it.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

/// Most peers one `udpin` link serves at once. While all slots hold live
/// peers a new address is refused: its frames are dropped and counted
/// (`LinkStats::rx_peer_refused`) until a slot expires.
pub const MAX_PEERS: usize = 8;

/// A peer that has sent no valid frame for this long is no longer served
/// and its slot is free. Ground stations send HEARTBEAT at 1 Hz, so ten
/// missed beats.
pub const PEER_EXPIRY: Duration = Duration::from_secs(10);

#[derive(Clone, Copy, Debug)]
struct Peer {
    addr: SocketAddr,
    heard: Instant,
}

/// A fixed table of peers; no allocation.
#[derive(Debug, Default)]
pub struct PeerTable {
    slots: [Option<Peer>; MAX_PEERS],
}

impl PeerTable {
    fn live_at(peer: &Peer, now: Instant) -> bool {
        now.saturating_duration_since(peer.heard) < PEER_EXPIRY
    }

    /// Records a valid frame from `addr` at `now`: refreshes a known peer or
    /// takes a free (or expired) slot. False when the table is full of live
    /// peers and `addr` is not one of them.
    pub fn admit(&mut self, addr: SocketAddr, now: Instant) -> bool {
        if let Some(peer) = self.slots.iter_mut().flatten().find(|p| p.addr == addr) {
            peer.heard = peer.heard.max(now);
            return true;
        }
        let free = self
            .slots
            .iter_mut()
            .find(|s| s.is_none_or(|p| !Self::live_at(&p, now)));
        match free {
            Some(slot) => {
                *slot = Some(Peer { addr, heard: now });
                true
            }
            None => false,
        }
    }

    /// The peers live at `now`, in slot order (fixed size, no allocation).
    pub fn live(&self, now: Instant) -> [Option<SocketAddr>; MAX_PEERS] {
        self.slots
            .map(|s| s.filter(|p| Self::live_at(p, now)).map(|p| p.addr))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn addr(port: u16) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, 1], port))
    }

    fn live(t: &PeerTable, now: Instant) -> Vec<u16> {
        t.live(now).iter().flatten().map(|a| a.port()).collect()
    }

    #[test]
    fn peers_are_served_until_they_fall_silent() {
        let t0 = Instant::now();
        let mut t = PeerTable::default();
        assert!(live(&t, t0).is_empty(), "nobody before a valid frame");
        assert!(t.admit(addr(1), t0));
        assert!(t.admit(addr(2), t0 + Duration::from_secs(5)));
        assert_eq!(live(&t, t0 + Duration::from_secs(9)), vec![1, 2]);
        assert_eq!(live(&t, t0 + PEER_EXPIRY), vec![2], "1 expired");
        // A refreshed peer stays.
        assert!(t.admit(addr(2), t0 + Duration::from_secs(14)));
        assert_eq!(live(&t, t0 + Duration::from_secs(20)), vec![2]);
    }

    #[test]
    fn a_full_table_refuses_newcomers_until_a_slot_expires() {
        let t0 = Instant::now();
        let mut t = PeerTable::default();
        for p in 0..MAX_PEERS as u16 {
            assert!(t.admit(addr(100 + p), t0));
        }
        assert!(!t.admit(addr(999), t0 + Duration::from_secs(1)));
        assert!(
            t.admit(addr(100), t0 + Duration::from_secs(1)),
            "members stay"
        );
        let later = t0 + PEER_EXPIRY;
        assert!(t.admit(addr(999), later), "an expired slot is reused");
        assert_eq!(live(&t, later), vec![100, 999]);
    }
}
