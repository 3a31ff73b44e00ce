//! Commands whose id the dialect does not know. The `mavlink` crate's
//! `MavCmd` cannot hold such an id, so COMMAND_LONG / COMMAND_INT carrying
//! one do not decode; the protocol still wants a COMMAND_ACK with
//! MAV_RESULT_UNSUPPORTED for them. These types read the few fields needed
//! straight from the payload and serialise the ACK with the raw id.

use mavlink::dialects::common::{
    MavMessage, MavResult, COMMAND_ACK_DATA, COMMAND_INT_DATA, COMMAND_LONG_DATA,
};
use mavlink::error::ParserError;
use mavlink::{MavlinkVersion, MessageData};

/// Offset of `command` (uint16) in both COMMAND_LONG and COMMAND_INT: after
/// seven 4-byte fields, as MAVLink orders fields by size.
const COMMAND_AT: usize = 28;

/// The addressing and id of a command the dialect cannot name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RawCommand {
    /// The command id as sent.
    pub command: u16,
    /// Addressed system (0: all).
    pub target_system: u8,
    /// Addressed component (0: all).
    pub target_component: u8,
}

impl RawCommand {
    /// The command of a COMMAND_LONG / COMMAND_INT payload (`message_id`
    /// 76 / 75) that failed to decode because of `error`, if the cause is an
    /// unknown command id; `None` for any other message or cause.
    pub fn unknown(message_id: u32, payload: &[u8], error: &ParserError) -> Option<Self> {
        let is_command = message_id == COMMAND_LONG_DATA::ID || message_id == COMMAND_INT_DATA::ID;
        let unknown_id = matches!(
            error,
            ParserError::InvalidEnum {
                enum_type: "MavCmd",
                ..
            }
        );
        if !(is_command && unknown_id) {
            return None;
        }
        // MAVLink 2 drops trailing zero bytes: missing bytes read as 0.
        let byte = |i: usize| payload.get(COMMAND_AT + i).copied().unwrap_or(0);
        Some(Self {
            command: u16::from_le_bytes([byte(0), byte(1)]),
            target_system: byte(2),
            target_component: byte(3),
        })
    }
}

/// COMMAND_ACK for a raw command id.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RawCommandAck {
    /// The command id being acknowledged.
    pub command: u16,
    /// The result.
    pub result: MavResult,
    /// The system that sent the command.
    pub target_system: u8,
    /// The component that sent the command.
    pub target_component: u8,
}

impl MessageData for RawCommandAck {
    type Message = MavMessage;

    const ID: u32 = COMMAND_ACK_DATA::ID;
    const NAME: &'static str = COMMAND_ACK_DATA::NAME;
    const EXTRA_CRC: u8 = COMMAND_ACK_DATA::EXTRA_CRC;
    const ENCODED_LEN: usize = COMMAND_ACK_DATA::ENCODED_LEN;

    /// command (u16), result (u8), then the MAVLink 2 extensions progress
    /// (u8), result_param2 (i32), target_system, target_component; trailing
    /// zeros dropped as MAVLink 2 does. Needs 10 bytes.
    fn ser(&self, version: MavlinkVersion, payload: &mut [u8]) -> usize {
        let [lo, hi] = self.command.to_le_bytes();
        let full = [
            lo,
            hi,
            self.result as u8,
            0,
            0,
            0,
            0,
            0,
            self.target_system,
            self.target_component,
        ];
        let len = match version {
            MavlinkVersion::V1 => 3,
            MavlinkVersion::V2 => full.iter().rposition(|&b| b != 0).map_or(1, |i| i + 1),
        };
        payload[..len].copy_from_slice(&full[..len]);
        len
    }

    /// Outgoing only: incoming COMMAND_ACKs decode as [`COMMAND_ACK_DATA`].
    fn deser(_: MavlinkVersion, _: &[u8]) -> Result<Self, ParserError> {
        Err(ParserError::UnknownMessage { id: Self::ID })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{MavCmd, COMMAND_LONG_DATA};
    use mavlink::{MAVLinkV2MessageRaw, MavHeader, Message};

    /// A COMMAND_LONG payload with a command id the dialect lacks.
    fn long_payload(command: u16) -> Vec<u8> {
        let known = COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_NAV_TAKEOFF,
            target_system: 81,
            target_component: 50,
            ..COMMAND_LONG_DATA::DEFAULT
        };
        let mut payload = vec![0; 255];
        let len = MavMessage::COMMAND_LONG(known).ser(MavlinkVersion::V2, &mut payload);
        payload.truncate(len);
        payload[COMMAND_AT..COMMAND_AT + 2].copy_from_slice(&command.to_le_bytes());
        payload
    }

    #[test]
    fn unknown_command_ids_are_read_from_the_payload() {
        let payload = long_payload(65000);
        let error = MavMessage::parse(MavlinkVersion::V2, 76, &payload).unwrap_err();
        assert_eq!(
            RawCommand::unknown(76, &payload, &error),
            Some(RawCommand {
                command: 65000,
                target_system: 81,
                target_component: 50
            })
        );
        // Other messages, other causes: not an unknown command.
        assert_eq!(RawCommand::unknown(77, &payload, &error), None);
        let size = ParserError::UnknownMessage { id: 76 };
        assert_eq!(RawCommand::unknown(76, &payload, &size), None);
        // A truncated payload: absent bytes are zeros.
        let short = &payload[..29];
        let raw = RawCommand::unknown(76, short, &error).unwrap();
        assert_eq!((raw.command & 0xFF, raw.target_system), (65000 & 0xFF, 0));
    }

    #[test]
    fn the_ack_decodes_as_command_ack_with_the_raw_id() {
        let ack = RawCommandAck {
            command: 31000,
            result: MavResult::MAV_RESULT_UNSUPPORTED,
            target_system: 255,
            target_component: 190,
        };
        let mut raw = MAVLinkV2MessageRaw::new();
        let header = MavHeader {
            system_id: 81,
            component_id: 50,
            sequence: 3,
        };
        raw.serialize_message_data(header, &ack);
        assert!(raw.has_valid_crc::<MavMessage>());
        assert_eq!(raw.payload().len(), 10);
        // 31000 is MAV_CMD_WAYPOINT_USER_1 in the dialect: the crate reads
        // back exactly what a known id would give.
        let MavMessage::COMMAND_ACK(back) =
            MavMessage::parse(MavlinkVersion::V2, raw.message_id(), raw.payload()).unwrap()
        else {
            panic!("not a COMMAND_ACK");
        };
        assert_eq!(back.command, MavCmd::MAV_CMD_WAYPOINT_USER_1);
        assert_eq!(back.result, MavResult::MAV_RESULT_UNSUPPORTED);
        assert_eq!((back.target_system, back.target_component), (255, 190));
    }
}
