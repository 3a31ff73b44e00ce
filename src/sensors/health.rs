//! Sensor health shared between a sensor thread and the daemon, and a watcher
//! that reports each change once (for a single STATUSTEXT per event).

use crate::estimation::time::Micros;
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
    /// When a sensor never seen counts as missing (None: no such check, or done).
    missing_at_us: Option<Micros>,
}

impl HealthWatch {
    /// Watches `sensor` ("gyro", "sonar"), starting from [`Health::Absent`].
    pub fn new(sensor: &'static str) -> HealthWatch {
        HealthWatch {
            sensor,
            reported: Health::Absent,
            missing_at_us: None,
        }
    }

    /// Also tells, once, about a sensor still [`Health::Absent`] at
    /// `t_us` (CLOCK_MONOTONIC µs); see [`HealthWatch::check_missing`].
    pub fn missing_after(mut self, t_us: Micros) -> HealthWatch {
        self.missing_at_us = Some(t_us);
        self
    }

    /// True once if the sensor has never been seen by the time set with
    /// [`HealthWatch::missing_after`]; it then counts as lost, so finding
    /// it later reads as "back".
    pub fn check_missing(&mut self, now: Health, t_us: Micros) -> bool {
        let Some(at) = self.missing_at_us else {
            return false;
        };
        if now != Health::Absent {
            self.missing_at_us = None;
            return false;
        }
        if t_us < at {
            return false;
        }
        self.missing_at_us = None;
        self.reported = Health::Lost;
        true
    }

    /// The sensor watched ("gyro", "sonar").
    pub fn sensor(&self) -> &'static str {
        self.sensor
    }

    /// True while the state last told is "lost" (or "missing"): until the
    /// sensor is back.
    pub fn down(&self) -> bool {
        self.reported == Health::Lost
    }

    /// A message for the operator when the state changed in a way worth telling.
    pub fn check(&mut self, now: Health) -> Option<String> {
        // Starting is transitional: Lost → Starting → Ok reads as "back";
        // so is Absent after Lost (a sensor being looked for again).
        let searching = now == Health::Absent && self.reported == Health::Lost;
        if now == self.reported || now == Health::Starting || searching {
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
    fn a_sensor_never_seen_is_missing_once_then_back() {
        let mut watch = HealthWatch::new("sonar").missing_after(1_000);
        assert!(!watch.check_missing(Health::Absent, 999));
        assert!(watch.check_missing(Health::Absent, 1_000));
        assert!(!watch.check_missing(Health::Absent, 2_000));
        assert_eq!(watch.check(Health::Absent), None);
        assert_eq!(watch.check(Health::Ok).as_deref(), Some("sonar back"));

        let mut found = HealthWatch::new("gyro").missing_after(1_000);
        assert!(!found.check_missing(Health::Starting, 500));
        assert!(!found.check_missing(Health::Absent, 1_500));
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
