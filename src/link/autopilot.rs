//! Which flight stack is listening, told by the HEARTBEATs it sends.
//!
//! PX4 and ArduPilot read different flow messages (PX4 OPTICAL_FLOW_RAD,
//! ArduPilot OPTICAL_FLOW) and ArduPilot's older driver reads OPTICAL_FLOW's
//! `flow_x/y` in its own way (see [`crate::link::messages::ArduPilotFlow`]),
//! so what the sensor sends depends on who receives it.

use mavlink::dialects::common::{MavAutopilot, MavType, HEARTBEAT_DATA};

/// The flight stack on the other end of the links.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Autopilot {
    /// None heard yet, or several different ones.
    Unknown,
    /// PX4 (MAV_AUTOPILOT_PX4).
    Px4,
    /// ArduPilot (MAV_AUTOPILOT_ARDUPILOTMEGA).
    ArduPilot,
    /// Another autopilot; OPTICAL_FLOW is filled as the MAVLink spec says.
    Other,
}

impl Autopilot {
    /// The name for messages.
    pub fn name(self) -> &'static str {
        match self {
            Self::Unknown => "unknown",
            Self::Px4 => "PX4",
            Self::ArduPilot => "ArduPilot",
            Self::Other => "another autopilot",
        }
    }

    /// Whether the peer is, or may be, ArduPilot (its OPTICAL_FLOW reading
    /// then decides how `flow_x/y` are filled).
    pub fn may_be_ardupilot(self) -> bool {
        matches!(self, Self::ArduPilot | Self::Unknown)
    }

    /// The autopilot a HEARTBEAT comes from; `None` for senders that are no
    /// autopilot (ground stations, companions, other sensors).
    pub fn of_heartbeat(h: &HEARTBEAT_DATA) -> Option<Autopilot> {
        if h.mavtype == MavType::MAV_TYPE_GCS {
            return None;
        }
        match h.autopilot {
            MavAutopilot::MAV_AUTOPILOT_INVALID => None,
            MavAutopilot::MAV_AUTOPILOT_PX4 => Some(Self::Px4),
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => Some(Self::ArduPilot),
            _ => Some(Self::Other),
        }
    }
}

/// LINK_AUTOPILOT: detect the autopilot, or take the one configured.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AutopilotMode {
    /// From the HEARTBEATs received (0).
    Detect,
    /// As configured (1 PX4, 2 ArduPilot, 3 other).
    Fixed(Autopilot),
}

impl AutopilotMode {
    /// From the parameter's value; out-of-range values detect.
    pub fn from_param(value: i64) -> Self {
        match value {
            1 => Self::Fixed(Autopilot::Px4),
            2 => Self::Fixed(Autopilot::ArduPilot),
            3 => Self::Fixed(Autopilot::Other),
            _ => Self::Detect,
        }
    }
}

/// Collects the autopilots heard. One kind heard → that one; none or
/// several different ones → [`Autopilot::Unknown`] (everything is sent).
#[derive(Clone, Copy, Debug, Default)]
pub struct AutopilotDetector {
    heard: [bool; 3],
}

impl AutopilotDetector {
    /// Notes one HEARTBEAT. Returns the new verdict when it changed.
    pub fn heartbeat(&mut self, h: &HEARTBEAT_DATA) -> Option<Autopilot> {
        let slot = match Autopilot::of_heartbeat(h)? {
            Autopilot::Px4 => 0,
            Autopilot::ArduPilot => 1,
            _ => 2,
        };
        let before = self.verdict();
        self.heard[slot] = true;
        let after = self.verdict();
        (after != before).then_some(after)
    }

    /// The autopilot as far as heard.
    pub fn verdict(&self) -> Autopilot {
        match self.heard {
            [true, false, false] => Autopilot::Px4,
            [false, true, false] => Autopilot::ArduPilot,
            [false, false, true] => Autopilot::Other,
            _ => Autopilot::Unknown,
        }
    }

    /// The autopilot to serve under `mode`.
    pub fn resolve(&self, mode: AutopilotMode) -> Autopilot {
        match mode {
            AutopilotMode::Detect => self.verdict(),
            AutopilotMode::Fixed(a) => a,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{MavModeFlag, MavState};

    fn heartbeat(mavtype: MavType, autopilot: MavAutopilot) -> HEARTBEAT_DATA {
        HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype,
            autopilot,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }
    }

    #[test]
    fn ground_stations_and_sensors_are_no_autopilot() {
        let mut d = AutopilotDetector::default();
        let gcs = heartbeat(MavType::MAV_TYPE_GCS, MavAutopilot::MAV_AUTOPILOT_GENERIC);
        let sensor = heartbeat(
            MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            MavAutopilot::MAV_AUTOPILOT_INVALID,
        );
        assert_eq!(d.heartbeat(&gcs), None);
        assert_eq!(d.heartbeat(&sensor), None);
        assert_eq!(d.verdict(), Autopilot::Unknown);
    }

    #[test]
    fn one_autopilot_is_detected_once_and_two_make_it_unknown() {
        let mut d = AutopilotDetector::default();
        let ap = heartbeat(
            MavType::MAV_TYPE_QUADROTOR,
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        );
        let px4 = heartbeat(MavType::MAV_TYPE_QUADROTOR, MavAutopilot::MAV_AUTOPILOT_PX4);
        assert_eq!(d.heartbeat(&ap), Some(Autopilot::ArduPilot));
        assert_eq!(d.heartbeat(&ap), None);
        assert_eq!(d.heartbeat(&px4), Some(Autopilot::Unknown));
        assert_eq!(
            d.resolve(AutopilotMode::from_param(1)),
            Autopilot::Px4,
            "a configured autopilot wins"
        );
        assert_eq!(d.resolve(AutopilotMode::from_param(0)), Autopilot::Unknown);
    }

    #[test]
    fn only_ardupilot_or_unknown_may_be_ardupilot() {
        assert!(Autopilot::Unknown.may_be_ardupilot());
        assert!(Autopilot::ArduPilot.may_be_ardupilot());
        assert!(!Autopilot::Px4.may_be_ardupilot());
        assert!(!Autopilot::Other.may_be_ardupilot());
    }
}
