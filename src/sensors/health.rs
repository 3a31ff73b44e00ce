//! Sensor health shared between a sensor thread and the daemon, and a watcher
//! that reports each change once (for a single STATUSTEXT per event).

use std::sync::atomic::{AtomicU8, Ordering};

/// State of a sensor as seen by its reader thread.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Health {
    /// Not found yet (or not configured).
    Absent,
    /// Found, being configured or calibrated.
    Starting,
    /// Delivering data.
    Ok,
    /// Was delivering data, now failing; being re-detected.
    Lost,
}

impl Health {
    fn from_u8(v: u8) -> Health {
        match v {
            1 => Health::Starting,
            2 => Health::Ok,
            3 => Health::Lost,
            _ => Health::Absent,
        }
    }

    fn to_u8(self) -> u8 {
        match self {
            Health::Absent => 0,
            Health::Starting => 1,
            Health::Ok => 2,
            Health::Lost => 3,
        }
    }
}

/// A [`Health`] readable from any thread.
#[derive(Debug, Default)]
pub struct HealthCell(AtomicU8);

impl HealthCell {
    /// Sets the state.
    pub fn set(&self, health: Health) {
        self.0.store(health.to_u8(), Ordering::Release);
    }

    /// Reads the state.
    pub fn get(&self) -> Health {
        Health::from_u8(self.0.load(Ordering::Acquire))
    }
}

/// Remembers the last state reported and tells about changes once.
#[derive(Debug)]
pub struct HealthWatch {
    sensor: &'static str,
    reported: Health,
}

impl HealthWatch {
    /// Watches `sensor` ("gyro", "sonar"), starting from [`Health::Absent`].
    pub fn new(sensor: &'static str) -> HealthWatch {
        HealthWatch {
            sensor,
            reported: Health::Absent,
        }
    }

    /// A message for the operator when the state changed in a way worth telling.
    pub fn check(&mut self, now: Health) -> Option<String> {
        // Starting is transitional: Lost → Starting → Ok reads as "back".
        if now == self.reported || now == Health::Starting {
            return None;
        }
        let before = std::mem::replace(&mut self.reported, now);
        match (before, now) {
            (_, Health::Lost) => Some(format!("{} lost", self.sensor)),
            (Health::Lost, Health::Ok) => Some(format!("{} back", self.sensor)),
            (_, Health::Ok) => Some(format!("{} ok", self.sensor)),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_change_is_reported_once() {
        let mut watch = HealthWatch::new("gyro");
        assert_eq!(watch.check(Health::Absent), None);
        assert_eq!(watch.check(Health::Ok).as_deref(), Some("gyro ok"));
        assert_eq!(watch.check(Health::Ok), None);
        assert_eq!(watch.check(Health::Lost).as_deref(), Some("gyro lost"));
        assert_eq!(watch.check(Health::Lost), None);
        assert_eq!(watch.check(Health::Starting), None);
        assert_eq!(watch.check(Health::Ok).as_deref(), Some("gyro back"));
    }

    #[test]
    fn cell_round_trips_every_state() {
        let cell = HealthCell::default();
        for h in [Health::Absent, Health::Starting, Health::Ok, Health::Lost] {
            cell.set(h);
            assert_eq!(cell.get(), h);
        }
    }
}
