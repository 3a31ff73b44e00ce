//! Persistence of the parameter table: atomic saves, damaged stores
//! detected, never a panic on any file content.

use piflow::params::{ParamId, ParamLayer, Store, StoreError, STORE_FILE};
use proptest::prelude::*;

/// Values as set over MAVLink.
fn changed() -> ParamLayer {
    let mut p = ParamLayer::default();
    p.set_text("SYS_ID", "42").unwrap();
    p.set_text("BFLOW_RATE", "12.5").unwrap();
    p.set_text("CAM_K1", "-0.125").unwrap();
    p
}

#[test]
fn save_load_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::new(dir.path().join("data"));
    assert!(store.load().unwrap().is_none(), "nothing stored yet");
    store.save(&changed()).unwrap();
    let (loaded, notes) = store.load().unwrap().unwrap();
    assert_eq!(loaded, changed());
    assert!(notes.is_empty());
    assert_eq!(loaded.get(ParamId::SysId as usize), Some(42.0));
    store.clear().unwrap();
    assert!(store.load().unwrap().is_none());
}

#[test]
fn interrupted_save_leaves_the_previous_set() {
    // A power cut during a save leaves at most a partial temporary file
    // beside the complete old one; the rename is the commit point.
    let dir = tempfile::tempdir().unwrap();
    let store = Store::new(dir.path());
    store.save(&ParamLayer::default()).unwrap();
    let partial = &changed().to_store_text()[..40];
    std::fs::write(dir.path().join(format!("{STORE_FILE}.tmp")), partial).unwrap();
    let (loaded, _) = store.load().unwrap().unwrap();
    assert_eq!(loaded, ParamLayer::default());
    // The next save replaces the leftover.
    store.save(&changed()).unwrap();
    assert_eq!(store.load().unwrap().unwrap().0, changed());
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(names, vec![STORE_FILE.to_string()]);
}

#[test]
fn unknown_names_in_a_valid_store_are_skipped_with_a_note() {
    let text = changed().to_store_text();
    // Rebuild a valid file (correct CRC) with an extra line from the future.
    let body: String = text
        .lines()
        .filter(|l| !l.starts_with("crc32"))
        .map(|l| format!("{l}\n"))
        .collect();
    let body = format!("{body}FUTURE_PARAM 3\n");
    let file = format!(
        "{body}crc32 {:08x}\n",
        piflow::params::crc32(body.as_bytes())
    );
    let (p, notes) = ParamLayer::from_store_text(&file).unwrap();
    assert_eq!(p, changed());
    assert_eq!(notes.len(), 1);
    assert!(notes[0].contains("FUTURE_PARAM"));
}

/// Changes the checksum line's parse would forgive: the property below
/// met the first by chance (1 run in about 20).
#[test]
fn a_checksum_line_changed_in_white_space_or_case_is_refused() {
    let text = changed().to_store_text();
    let tab_for_newline = format!("{}\t", text.trim_end_matches('\n'));
    let crc_at = text.rfind("crc32 ").unwrap() + "crc32 ".len();
    let upper = format!("{}{}", &text[..crc_at], text[crc_at..].to_ascii_uppercase());
    let crlf = text.replace('\n', "\r\n");
    for damaged in [tab_for_newline, upper, crlf] {
        assert_ne!(damaged, text);
        assert!(
            matches!(
                ParamLayer::from_store_text(&damaged),
                Err(StoreError::Corrupt(_))
            ),
            "{damaged:?} accepted"
        );
    }
}

proptest! {
    #[test]
    fn any_single_byte_change_is_detected(pos in 0usize..10_000, flip in 1u8..=255) {
        let mut bytes = changed().to_store_text().into_bytes();
        let pos = pos % bytes.len();
        bytes[pos] ^= flip;
        let result = String::from_utf8(bytes).map(|t| ParamLayer::from_store_text(&t));
        match result {
            Err(_) => {} // not UTF-8: Store::load reports it as corrupt
            Ok(r) => prop_assert!(matches!(r, Err(StoreError::Corrupt(_)) | Err(StoreError::UnknownVersion(_))), "change at {} accepted", pos),
        }
    }

    #[test]
    fn arbitrary_text_is_rejected_or_round_trips(text in ".{0,400}") {
        if let Ok((p, _)) = ParamLayer::from_store_text(&text) {
            let again = ParamLayer::from_store_text(&p.to_store_text()).map(|(q, _)| q).ok();
            prop_assert_eq!(again, Some(p));
        }
    }
}

#[test]
fn damaged_file_on_disk_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join(STORE_FILE), [0xff, 0xfe, 0x00]).unwrap();
    assert!(matches!(
        Store::new(dir.path()).load(),
        Err(StoreError::Corrupt(_))
    ));
}
