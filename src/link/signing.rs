//! Optional MAVLink 2 message signing
//! (<https://mavlink.io/en/guide/message_signing.html>).
//!
//! Signing is on when the data directory holds [`KEY_FILE`]: the 32-byte
//! secret key, either as 32 raw bytes or as 64 hexadecimal digits (ASCII,
//! surrounding white space ignored, e.g. `openssl rand -hex 32`). Then
//! every outgoing frame is signed (link id = the link's index, timestamp in
//! 10 µs units since 2015-01-01, strictly increasing) and every incoming
//! frame must carry a valid signature with a timestamp newer than the last
//! one of its stream (link id, system, component); MAVLink 1 and unsigned
//! frames are refused. The hashing and the replay rules are the `mavlink`
//! crate's `SigningData`.
//!
//! The sensor has no real-time clock: its outgoing timestamps follow the
//! system clock and jump forward to the newest valid signed timestamp
//! received, so once the autopilot or ground station has been heard they
//! are never older than the peer's.

use std::fmt;
use std::io;
use std::path::{Path, PathBuf};

use mavlink::{MAVLinkV2MessageRaw, SigningConfig, SigningData};

use super::frame::Frame;
use crate::platform::files::read_bounded;

/// File name of the key in the data directory.
pub const KEY_FILE: &str = "signing.key";

/// Largest key file read (64 hex digits and some white space).
const KEY_FILE_MAX: u64 = 256;

/// A MAVLink 2 signing secret.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; 32]);

impl fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("SigningKey(..)")
    }
}

impl SigningKey {
    /// A key from its 32 bytes.
    pub fn new(bytes: [u8; 32]) -> Self {
        Self(bytes)
    }

    /// A key from a key file's contents: exactly 32 bytes, or 64 hex digits
    /// with optional surrounding white space.
    pub fn parse(bytes: &[u8]) -> Result<Self, String> {
        if let Ok(raw) = <[u8; 32]>::try_from(bytes) {
            return Ok(Self(raw));
        }
        let text = bytes.trim_ascii();
        if text.len() != 64 {
            return Err(format!(
                "{} bytes: expected 32 raw bytes or 64 hex digits",
                bytes.len()
            ));
        }
        let mut key = [0; 32];
        for (out, pair) in key.iter_mut().zip(text.chunks_exact(2)) {
            let digits = std::str::from_utf8(pair).ok();
            *out = digits
                .and_then(|d| u8::from_str_radix(d, 16).ok())
                .ok_or("not a hex digit in 64 characters")?;
        }
        Ok(Self(key))
    }
}

/// A key file that exists but cannot be used.
#[derive(Debug)]
pub struct KeyError {
    /// The file.
    pub path: PathBuf,
    /// Why.
    pub reason: String,
    /// The file does not exist.
    pub not_found: bool,
}

impl fmt::Display for KeyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.reason)
    }
}

impl std::error::Error for KeyError {}

/// The key in `data_dir`, `None` when there is no key file.
pub fn load_key(data_dir: &Path) -> Result<Option<SigningKey>, KeyError> {
    match read_key_file(&data_dir.join(KEY_FILE)) {
        Err(e) if e.not_found => Ok(None),
        other => other.map(Some),
    }
}

/// The key in the file `path` (a regular file of at most 256 bytes).
pub fn read_key_file(path: &Path) -> Result<SigningKey, KeyError> {
    let fail = |reason: String, not_found| KeyError {
        path: path.to_path_buf(),
        reason,
        not_found,
    };
    match read_bounded(path, KEY_FILE_MAX) {
        Ok(bytes) => SigningKey::parse(&bytes).map_err(|r| fail(r, false)),
        Err(e) => Err(fail(e.to_string(), e.kind() == io::ErrorKind::NotFound)),
    }
}

/// The key for the daemon: none without a data directory or key file; a
/// key file that is present but unusable leaves signing off and is
/// returned as a notice to report (the sensor keeps talking, as with a
/// broken `piflow.toml`).
pub fn startup_key(data_dir: Option<&Path>) -> (Option<SigningKey>, Option<String>) {
    match data_dir.map(load_key) {
        Some(Ok(key)) => (key, None),
        Some(Err(e)) => (None, Some(format!("MAVLink signing OFF: {e}"))),
        None => (None, None),
    }
}

/// Why an incoming frame was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Refusal {
    /// MAVLink 1 or MAVLink 2 without signature.
    Unsigned,
    /// Wrong signature, or a timestamp not newer than its stream's last.
    BadSignature,
}

/// One link's signing state (shared by its reader and writer, so that
/// outgoing timestamps follow the newest incoming one).
pub struct LinkSigning {
    data: SigningData,
}

impl LinkSigning {
    /// Signing with `key` on the link numbered `link_id`.
    pub fn new(key: &SigningKey, link_id: u8) -> Self {
        let config = SigningConfig::new(key.0, link_id, true, false);
        Self {
            data: SigningData::from_config(config),
        }
    }

    /// Checks an incoming frame.
    pub fn verify(&self, frame: &Frame<'_>) -> Result<(), Refusal> {
        if !frame.is_signed() {
            return Err(Refusal::Unsigned);
        }
        let mut raw = MAVLinkV2MessageRaw::new();
        let bytes = frame.bytes();
        // A frame is at most MAX_FRAME_LEN, the size of the raw buffer.
        let room = raw.as_mut_slice();
        if bytes.len() > room.len() {
            return Err(Refusal::BadSignature);
        }
        room[..bytes.len()].copy_from_slice(bytes);
        if self.data.verify_signature(&raw) {
            Ok(())
        } else {
            Err(Refusal::BadSignature)
        }
    }

    /// Signs `raw`, which was serialised with the signed flag set.
    pub fn sign(&self, raw: &mut MAVLinkV2MessageRaw) {
        self.data.sign_message(raw);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::frame::{scan_datagram, IFLAG_SIGNED};
    use mavlink::dialects::common::{MavMessage, HEARTBEAT_DATA};
    use mavlink::MavHeader;

    /// A HEARTBEAT frame, signed by `signer` when given.
    fn heartbeat(signer: Option<&LinkSigning>) -> Vec<u8> {
        let mut raw = MAVLinkV2MessageRaw::new();
        if signer.is_some() {
            *raw.incompatibility_flags_mut() = IFLAG_SIGNED;
        }
        let header = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        };
        raw.serialize_message(header, &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()));
        if let Some(s) = signer {
            s.sign(&mut raw);
        }
        raw.raw_bytes().to_vec()
    }

    fn verdicts(checker: &LinkSigning, frames: &[Vec<u8>]) -> Vec<Result<(), Refusal>> {
        let mut out = Vec::new();
        for bytes in frames {
            scan_datagram(bytes, |f| out.push(checker.verify(&f)));
        }
        out
    }

    #[test]
    fn signed_frames_pass_once_and_only_with_the_key() {
        let key = SigningKey::new([7; 32]);
        let (peer, us) = (LinkSigning::new(&key, 3), LinkSigning::new(&key, 0));
        let first = heartbeat(Some(&peer));
        let second = heartbeat(Some(&peer));
        let stranger = heartbeat(Some(&LinkSigning::new(&SigningKey::new([8; 32]), 3)));
        let mut tampered = heartbeat(Some(&peer));
        tampered[12] ^= 1; // a payload byte, CRC fixed below
        let crc_at = tampered.len() - 13 - 2;
        let crc = mavlink::calculate_crc(&tampered[1..crc_at], 50);
        tampered[crc_at..crc_at + 2].copy_from_slice(&crc.to_le_bytes());
        use Refusal::*;
        assert_eq!(
            verdicts(
                &us,
                &[
                    first.clone(),
                    second,
                    first,
                    heartbeat(None),
                    stranger,
                    tampered
                ]
            ),
            vec![
                Ok(()),
                Ok(()),
                Err(BadSignature),
                Err(Unsigned),
                Err(BadSignature),
                Err(BadSignature)
            ],
            "valid, valid, replayed, unsigned, other key, altered"
        );
    }

    #[test]
    fn key_files_raw_or_hex() {
        let raw: Vec<u8> = (0..32).collect();
        assert_eq!(
            SigningKey::parse(&raw).unwrap(),
            SigningKey::new(raw.clone().try_into().unwrap())
        );
        let hex: String = raw.iter().map(|b| format!("{b:02X}")).collect();
        assert_eq!(
            SigningKey::parse(format!("  {hex}\n").as_bytes()).unwrap(),
            SigningKey::parse(&raw).unwrap()
        );
        for bad in [
            &b""[..],
            &[0; 31],
            &[0; 33],
            &[b'g'; 64],
            "é".repeat(32).as_bytes(),
        ] {
            assert!(SigningKey::parse(bad).is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn key_file_absent_valid_or_reported() {
        let dir = tempfile::tempdir().unwrap();
        assert!(load_key(dir.path()).unwrap().is_none());
        std::fs::write(dir.path().join(KEY_FILE), "00".repeat(32)).unwrap();
        assert_eq!(
            load_key(dir.path()).unwrap(),
            Some(SigningKey::new([0; 32]))
        );
        std::fs::write(dir.path().join(KEY_FILE), "short").unwrap();
        let err = load_key(dir.path()).unwrap_err();
        assert!(err.to_string().contains(KEY_FILE), "{err}");
        std::fs::remove_file(dir.path().join(KEY_FILE)).unwrap();
        std::fs::create_dir(dir.path().join(KEY_FILE)).unwrap();
        assert!(load_key(dir.path()).is_err(), "a directory");
    }
}
