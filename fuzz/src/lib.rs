//! The bodies of the fuzz targets: each takes the bytes a fuzzer made,
//! runs them through the code that reads that input in the shipped program
//! and checks what must hold, panicking when it does not.
//!
//! Shared by the libFuzzer targets (`fuzz/fuzz_targets/`) and by the corpus
//! replay of the main crate's tests (`tests/fuzz_corpus.rs` includes this
//! file), so that what `cargo test` replays is what the fuzzer ran.

use std::path::Path;

use mavlink::dialects::common::{MavMessage, MavResult};
use mavlink::{MavHeader, MavlinkReader, Message};

use piflow::app::config::{resolve, ConfigFile, Overrides};
use piflow::camera::{ReplayBackend, VideoBackend, VideoFrame};
use piflow::dataset::{Dataset, DatasetFiles};
use piflow::drivers::hrlv::{
    AlphaBetaGains, FilterMode, HrlvFrame, HrlvParser, RangeFilter, RangeTracker,
};
use piflow::estimation::flow::cme::{self, CmeFlow, ImvFile, Selection};
use piflow::estimation::flow::{FlowEstimator, MotionField, Payload};
use piflow::estimation::frame::SensorFrame;
use piflow::link::frame::{scan_datagram, Frame, StreamParser};
use piflow::link::hub::{decode, Identity, Inbound, Received, Sink};
use piflow::link::raw::RawCommandAck;
use piflow::link::service::Service;
use piflow::params::{self, ParamLayer, Params, TABLE};

/// A target: its name (the directory under `fuzz/corpus/`) and its body.
pub type Target = (&'static str, fn(&[u8]));

/// Every target.
pub const TARGETS: &[Target] = &[
    ("mavlink_in", mavlink_in),
    ("sonar", sonar),
    ("imv", imv),
    ("config", config),
    ("params_store", params_store),
    ("dataset", dataset),
];

// ---------------------------------------------------------------- MAVLink

/// What the parameter service sent: `(None, m)` for a broadcast,
/// `(Some(link), m)` for a reply on one link.
#[derive(Default)]
struct Recorder {
    sent: Vec<(Option<usize>, MavMessage)>,
    raw_acks: Vec<(usize, RawCommandAck)>,
}

impl Sink for Recorder {
    fn broadcast(&mut self, message: &MavMessage) {
        self.sent.push((None, message.clone()));
    }

    fn send(&mut self, link: usize, message: &MavMessage) {
        self.sent.push((Some(link), message.clone()));
    }

    fn send_command_ack(&mut self, link: usize, ack: &RawCommandAck) {
        self.raw_acks.push((link, *ack));
    }
}

/// Bytes arriving on a MAVLink link, read the way the link reader threads
/// read them (`link::frame`: per datagram on UDP, as a stream on serial
/// links; then `link::hub::decode`), each decoded message handed to the
/// parameter and command service.
///
/// The first byte selects the mode: bit 0 set → every frame found in the
/// rest gets a correct CRC before it is read (so that mutated payloads
/// reach the decoder and the service), clear → the bytes as they are
/// (framing, CRC rejection, resynchronisation); bit 1 set → the rest is a
/// byte stream, clear → datagrams; the other bits give the chunk length
/// (datagrams, or the reads of the stream).
pub fn mavlink_in(data: &[u8]) {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let bytes = if mode & 1 == 1 {
        with_valid_crcs(rest)
    } else {
        rest.to_vec()
    };
    let chunk = 1 + usize::from(mode >> 2) * 8;
    let identity = std::sync::Arc::new(Identity::new(0, 0));
    let mut service = Service::new(Params::default(), None, identity.clone());
    let (mut frames, mut frame_bytes, mut junk) = (0usize, 0usize, 0usize);
    let mut on_frame = |frame: Frame<'_>| {
        frames += 1;
        frame_bytes += frame.bytes().len();
        let header = MavHeader {
            system_id: u32::from(frame.system_id()),
            component_id: frame.component_id(),
            sequence: frame.sequence(),
        };
        if let Some(message) = decode(&frame) {
            let inbound = Inbound {
                link: frames % 2,
                header,
                message,
            };
            handle_checked(&mut service, &identity, &inbound);
        }
    };
    if mode & 2 == 0 {
        for datagram in bytes.chunks(chunk) {
            let scan = scan_datagram(datagram, &mut on_frame);
            assert_eq!(scan.consumed, datagram.len(), "a datagram is read whole");
            junk += scan.junk;
        }
    } else {
        let mut parser = StreamParser::new();
        for read in bytes.chunks(chunk) {
            junk += parser.push(read, &mut on_frame);
        }
    }
    // Every byte is a frame's or junk (a stream may hold an incomplete
    // frame at its end).
    assert!(
        frame_bytes + junk <= bytes.len(),
        "{frame_bytes} frame bytes + {junk} junk of {}",
        bytes.len()
    );
    if mode & 2 == 0 {
        assert_eq!(
            frame_bytes + junk,
            bytes.len(),
            "datagrams leave nothing over"
        );
    }
    drain_streams(&mut service);
}

/// A copy of `bytes` in which every complete MAVLink 1 or 2 frame found by
/// a left-to-right scan carries the CRC its header and payload call for.
pub fn with_valid_crcs(bytes: &[u8]) -> Vec<u8> {
    let mut out = bytes.to_vec();
    let mut at = 0;
    while at + 1 < out.len() {
        let len = out[at + 1] as usize;
        let layout = match out[at] {
            0xFE => Some((5, 0)),
            0xFD => out.get(at + 2).map(|&flags| {
                let header = if flags & 0x02 != 0 { 12 } else { 9 };
                let signature = if flags & 0x01 != 0 { 13 } else { 0 };
                (header, signature)
            }),
            _ => None,
        };
        let Some((header, signature)) = layout else {
            at += 1;
            continue;
        };
        let crc_at = at + 1 + header + len;
        if crc_at + 2 + signature > out.len() {
            at += 1;
            continue;
        }
        let id = if out[at] == 0xFE {
            u32::from(out[at + 5])
        } else {
            let i = at + header - 2;
            u32::from_le_bytes([out[i], out[i + 1], out[i + 2], 0])
        };
        let crc = mavlink::calculate_crc(&out[at + 1..crc_at], MavMessage::extra_crc(id));
        out[crc_at..crc_at + 2].copy_from_slice(&crc.to_le_bytes());
        at = crc_at + 2 + signature;
    }
    out
}

/// Hands one message to the service and checks its answer against the
/// protocol: replies go back on the link the request came from; every
/// command addressed to us gets exactly one COMMAND_ACK for that command,
/// addressed to the sender; a set of a known parameter is echoed exactly
/// once; requests for others are counted, not answered; every outgoing
/// message encodes and decodes again; every value stays valid.
fn handle_checked(service: &mut Service, identity: &Identity, inbound: &Inbound) {
    let (sys, comp) = identity.get();
    let ignored_before = service.ignored_requests();
    let mut sink = Recorder::default();
    service.handle(inbound, &mut sink);
    let m = match &inbound.message {
        Received::Message(m) => m,
        Received::UnknownCommand(c) => {
            let ours = (c.target_system == sys || c.target_system == 0)
                && (c.target_component == comp || c.target_component == 0);
            let ignored = service.ignored_requests() - ignored_before;
            assert_eq!(ignored, u64::from(!ours), "ignored count of {c:?}");
            assert!(sink.sent.is_empty(), "answered {c:?}: {:?}", sink.sent);
            let expected = RawCommandAck {
                command: c.command,
                result: MavResult::MAV_RESULT_UNSUPPORTED,
                target_system: inbound.header.system_id as u8,
                target_component: inbound.header.component_id,
            };
            let acks: &[(usize, RawCommandAck)] = if ours {
                &[(inbound.link, expected)]
            } else {
                &[]
            };
            assert_eq!(sink.raw_acks, acks, "acks of {c:?}");
            return;
        }
    };
    assert!(sink.raw_acks.is_empty(), "raw ack for {m:?}");
    let request = matches!(
        m,
        MavMessage::PARAM_REQUEST_LIST(_)
            | MavMessage::PARAM_REQUEST_READ(_)
            | MavMessage::PARAM_SET(_)
            | MavMessage::COMMAND_LONG(_)
            | MavMessage::COMMAND_INT(_)
    );
    let ours = match (m.target_system_id(), m.target_component_id()) {
        (Some(s), Some(c)) => (s == sys || s == 0) && (c == comp || c == 0),
        _ => false,
    };
    let ignored = service.ignored_requests() - ignored_before;
    assert_eq!(
        ignored,
        u64::from(request && !ours),
        "ignored count of {m:?}"
    );
    if !(request && ours) {
        assert!(sink.sent.is_empty(), "answered {m:?}: {:?}", sink.sent);
    }
    for (link, reply) in &sink.sent {
        if let Some(link) = link {
            assert_eq!(*link, inbound.link, "reply to {m:?} on another link");
        }
        assert_round_trip(reply);
    }
    let acks: Vec<_> = sink
        .sent
        .iter()
        .filter_map(|(_, r)| match r {
            MavMessage::COMMAND_ACK(a) => Some(a),
            _ => None,
        })
        .collect();
    let command = match m {
        MavMessage::COMMAND_LONG(c) => Some(c.command),
        MavMessage::COMMAND_INT(c) => Some(c.command),
        _ => None,
    };
    match command {
        Some(command) if ours => {
            assert_eq!(acks.len(), 1, "acks of {m:?}: {:?}", sink.sent);
            assert_eq!(acks[0].command, command);
            assert_eq!(acks[0].target_system, inbound.header.system_id as u8);
            assert_eq!(acks[0].target_component, inbound.header.component_id);
        }
        _ => assert!(acks.is_empty(), "ack for {m:?}"),
    }
    if let (MavMessage::PARAM_SET(set), true) = (m, ours) {
        let name = set.param_id.to_str().unwrap_or("");
        let echoes = sink
            .sent
            .iter()
            .filter(|(_, r)| matches!(r, MavMessage::PARAM_VALUE(v) if v.param_id.to_str().ok() == Some(name)))
            .count();
        let expected = usize::from(params::lookup(name).is_some());
        assert_eq!(echoes, expected, "echoes of {m:?}: {:?}", sink.sent);
    }
    assert_valid(service.params());
}

/// Runs pending parameter lists to their end: each must finish within one
/// poll per parameter.
fn drain_streams(service: &mut Service) {
    let mut sink = Recorder::default();
    for _ in 0..params::COUNT {
        service.poll_stream(&mut sink);
    }
    assert!(!service.streaming(), "a parameter list never ends");
    let values = sink
        .sent
        .iter()
        .filter(|(_, r)| matches!(r, MavMessage::PARAM_VALUE(_)))
        .count();
    assert_eq!(values, sink.sent.len());
}

/// `message` as a MAVLink 2 frame reads back as the same message.
fn assert_round_trip(message: &MavMessage) {
    let header = MavHeader {
        system_id: 81,
        component_id: 50,
        sequence: 7,
    };
    let mut wire = Vec::new();
    mavlink::write_v2_msg(&mut wire, header, message).expect("encode");
    let (read_header, read): (MavHeader, MavMessage) = MavlinkReader::new(&wire[..])
        .read_any_message()
        .expect("our own frame reads back");
    assert_eq!(read_header, header);
    let mut again = Vec::new();
    mavlink::write_v2_msg(&mut again, header, &read).expect("encode");
    assert_eq!(wire, again, "{message:?} changed on the wire");
}

/// Every parameter holds a value its definition accepts.
fn assert_valid(p: &Params) {
    for (i, def) in TABLE.iter().enumerate() {
        let v = p.value(i).expect("every index has a value");
        assert!(params::validate(def, v).is_ok(), "{} = {v}", def.name);
    }
}

// ---------------------------------------------------------------- sonar

/// Serial time of one byte at 9600 8N1, µs.
const BYTE_US: u64 = 1_042;

/// Bytes from the HRLV-EZ4's serial port through the parser and the range
/// tracker, as the sonar thread runs them. The first byte picks the filter
/// (mod 3) and stretches time (bits 2–7: µs per byte = 1042 × that), so
/// that readings also time out and arrive in bursts.
///
/// Checks: every byte is accounted for by the counters; only ranges of
/// 300–4999 mm come out; raw and median readings stay within them; the
/// frames found, written back as the sensor writes them, parse to the same
/// frames with no error.
pub fn sonar(data: &[u8]) {
    let Some((&mode, bytes)) = data.split_first() else {
        return;
    };
    let filter = FilterMode::from_index(mode % 3).expect("0..3 are modes");
    let step_us = BYTE_US * u64::from(mode >> 2);
    let mut tracker =
        RangeTracker::new(RangeFilter::new(filter, AlphaBetaGains::default()), 500_000);
    let mut parser = HrlvParser::new();
    let mut frames = Vec::new();
    for (k, &b) in bytes.iter().enumerate() {
        let Some(frame) = parser.push(b) else {
            continue;
        };
        frames.push(frame);
        let t = k as u64 * step_us;
        let sample = tracker.on_frame(t, frame);
        check_sample(filter, frame, sample.map(|s| s.distance_m));
        assert_eq!(
            tracker.current(t).map(|s| s.distance_m),
            sample.map(|s| s.distance_m)
        );
    }
    let c = parser.counters();
    assert_eq!(c.frames as usize, frames.len());
    let consumed =
        6 * (c.frames + c.out_of_range) as usize + (c.bad_frames + c.skipped_bytes) as usize;
    assert!(consumed <= bytes.len(), "{c:?} from {} bytes", bytes.len());

    let mut wire = Vec::new();
    for f in &frames {
        let mm = match f {
            HrlvFrame::Range(mm) => *mm,
            HrlvFrame::NoTarget => 5000,
        };
        wire.extend_from_slice(format!("R{mm:04}\r").as_bytes());
    }
    let mut again = HrlvParser::new();
    let reread: Vec<HrlvFrame> = wire.iter().filter_map(|&b| again.push(b)).collect();
    assert_eq!(reread, frames);
    let c = again.counters();
    assert_eq!((c.bad_frames, c.out_of_range, c.skipped_bytes), (0, 0, 0));
}

fn check_sample(filter: FilterMode, frame: HrlvFrame, distance: Option<f32>) {
    match frame {
        HrlvFrame::NoTarget => assert_eq!(distance, None),
        HrlvFrame::Range(mm) => {
            assert!((300..5000).contains(&mm), "{mm} mm");
            let d = distance.expect("a range gives a sample");
            assert!(d.is_finite(), "{d}");
            if filter != FilterMode::Median3AlphaBeta {
                assert!((0.3..5.0).contains(&d), "{filter:?} gave {d} m");
            }
        }
    }
}

// ---------------------------------------------------------------- .imv

/// A `.imv` motion file as `piflow replay` reads it: 2 bytes width,
/// 2 bytes height, 2 bytes SAD threshold (little-endian), then the file.
/// Every frame goes through the CME flow estimator.
///
/// Checks: the file splits into whole frames or is refused; each frame's
/// selection accounts for its macroblocks; every vector kept lies inside
/// the frame, within the CME range and under the threshold.
pub fn imv(data: &[u8]) {
    if data.len() < 6 {
        return;
    }
    let word = |i: usize| u16::from_le_bytes([data[i], data[i + 1]]);
    let (width, height, max_sad) = (u32::from(word(0)), u32::from(word(2)), word(4));
    let bytes = &data[6..];
    let frame_bytes = cme::frame_bytes(width, height);
    let Ok(file) = ImvFile::parse(bytes, width, height) else {
        assert!(width == 0 || height == 0 || !bytes.len().is_multiple_of(frame_bytes));
        return;
    };
    assert_eq!(file.len() * frame_bytes, bytes.len());
    let mut flow = CmeFlow::new(max_sad);
    let mut field = Box::new(MotionField::new(0, 0));
    let mut count = 0;
    for (frame, chunk) in file.frames().zip(bytes.chunks_exact(frame_bytes)) {
        count += 1;
        let payload = Payload::Cme {
            bytes: chunk,
            width,
            height,
        };
        flow.estimate(payload, &mut field).expect("a whole frame");
        let blocks = frame.block_cols() * frame.block_rows();
        check_field(&field, flow.last, blocks, max_sad);
    }
    assert_eq!(count, file.len());
}

fn check_field(field: &MotionField, selection: Option<Selection>, blocks: usize, max_sad: u16) {
    match selection.expect("estimate selects") {
        Selection::NoMotionInfo => assert!(field.vectors.is_empty()),
        Selection::Vectors {
            kept,
            over_sad,
            outside,
        } => {
            assert_eq!(kept, field.vectors.len());
            let full = kept == field.vectors.capacity();
            let seen = kept + over_sad + outside;
            assert!(
                seen == blocks || (full && seen <= blocks),
                "{seen} of {blocks}"
            );
        }
    }
    let (w, h) = (field.width as f32, field.height as f32);
    for v in &field.vectors {
        let [x, y] = v.cur;
        assert!(
            (0.0..=w - 1.0).contains(&x) && (0.0..=h - 1.0).contains(&y),
            "{v:?}"
        );
        let d = [v.prev[0] - x, v.prev[1] - y];
        assert!(d.iter().all(|c| (-128.0..=127.0).contains(c)), "{v:?}");
        assert!(v.cost <= u32::from(max_sad), "{v:?}");
    }
}

// ---------------------------------------------------------------- config

/// A data directory that does not exist: no store is read or moved.
const NO_DATA_DIR: &str = "/proc/self/piflow-fuzz-absent";

/// A `piflow.toml` as the daemon reads it (UTF-8 text, TOML), resolved to
/// the daemon's settings.
///
/// Checks: every parameter holds a valid value; each `[params]` entry
/// costs at most one warning; every link given is either taken or
/// reported; every link taken prints as a URL that parses back to it; the
/// resolved parameters, written back as a `[params]` table, resolve to
/// themselves.
pub fn config(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(file) = ConfigFile::parse(text) else {
        return;
    };
    let cli = Overrides {
        data_dir: Some(NO_DATA_DIR.into()),
        ..Overrides::default()
    };
    let (config, warnings) = resolve(Some(&file), &cli);
    assert_valid(&config.params());
    let given_links = file.links.as_ref().map_or(0, Vec::len);
    let bad_links = given_links - config.links.len();
    let bad_source = usize::from(file.source.is_some() && config.source.is_none());
    let bad_gyro = usize::from(file.gyro.is_some() && config.sensors.gyro.is_none());
    let entries = file.params.as_ref().map_or(0, |t| t.len());
    let others = bad_links + bad_source + bad_gyro;
    assert!(
        warnings.len() >= others && warnings.len() - others <= entries,
        "{warnings:?}"
    );
    for url in &config.links {
        let text = url.to_string();
        assert_eq!(text.parse().ok().as_ref(), Some(url), "{text}");
    }
    let mut table = toml::Table::new();
    for (i, def) in TABLE.iter().enumerate() {
        let v = config.params().value(i).expect("every index has a value");
        if !def.read_only {
            let value = match def.kind {
                params::ParamKind::Int => toml::Value::Integer(v as i64),
                params::ParamKind::Real => toml::Value::Float(v),
            };
            table.insert(def.name.to_string(), value);
        }
    }
    let written = toml::to_string(&toml::Table::from_iter([(
        "params".to_string(),
        toml::Value::Table(table),
    )]))
    .expect("a table of numbers is TOML");
    let reread = ConfigFile::parse(&written).expect("written TOML parses");
    let (again, warnings) = resolve(Some(&reread), &cli);
    assert!(warnings.is_empty(), "{warnings:?} from\n{written}");
    assert_eq!(again.params(), config.params(), "from\n{written}");
}

// ---------------------------------------------------------------- params.txt

/// A parameter store (`params.txt`) as `Store::load` reads it (UTF-8, then
/// the store's text form). The first byte selects the mode: odd → the last
/// line is replaced by the correct checksum of the rest (so that mutated
/// bodies reach the line parser), even → the bytes as they are.
///
/// Checks: an accepted store holds only valid values, warns at most once
/// per line, and its values written back read back identically, without
/// warnings.
pub fn params_store(data: &[u8]) {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let Ok(text) = std::str::from_utf8(rest) else {
        return;
    };
    let text = if mode & 1 == 1 {
        with_valid_checksum(text)
    } else {
        text.to_string()
    };
    let Ok((stored, warnings)) = ParamLayer::from_store_text(&text) else {
        return;
    };
    let mut applied = Params::default();
    stored.apply_to(&mut applied);
    assert_valid(&applied);
    assert!(warnings.len() <= text.lines().count(), "{warnings:?}");
    let written = stored.to_store_text();
    let (again, warnings) = ParamLayer::from_store_text(&written).expect("own store reads back");
    assert!(warnings.is_empty(), "{warnings:?}");
    assert_eq!(again, stored);
}

/// `text` with its last line replaced by the checksum line of the rest.
pub fn with_valid_checksum(text: &str) -> String {
    let body_end = text.trim_end_matches('\n').rfind('\n').map_or(0, |i| i + 1);
    let body = &text[..body_end];
    format!("{body}crc32 {:08x}\n", params::crc32(body.as_bytes()))
}

// ---------------------------------------------------------------- dataset

/// Separates the files of a dataset in a `dataset` input.
pub const SEPARATOR: &[u8] = b"\n%%\n";

/// A recorded dataset as `piflowd --source replay:DIR` reads it: the
/// input is `meta.json`, `frames.csv`, `gyro.csv`, `range.csv`,
/// `truth.csv` (empty: none) and `vectors.imv`, in that order, separated
/// by [`SEPARATOR`]. An accepted dataset is played through the replay
/// backend and the CME flow estimator, twice round.
///
/// Checks: an accepted dataset is consistent (one CME buffer and one time
/// per frame, times strictly increasing, truth matching the frames); its
/// CSVs written back in the writer's format read back identically; the
/// replay delivers every frame at its time plus whole passes, ending only
/// where that time would pass the clock's end, each frame with the samples
/// of its own interval.
pub fn dataset(data: &[u8]) {
    let parts = split(data, SEPARATOR, 6);
    let [meta_json, frames_csv, gyro_csv, range_csv, truth_csv, imv] = parts[..] else {
        return;
    };
    let files = DatasetFiles {
        meta_json,
        imv,
        frames_csv,
        gyro_csv,
        range_csv,
        truth_csv: (!truth_csv.is_empty()).then_some(truth_csv),
    };
    let Ok(ds) = Dataset::parse(Path::new("fuzz"), &files) else {
        return;
    };
    check_dataset(&ds);
    check_csv_round_trip(&ds, &files);
    if let Some(backend) = ReplayBackend::new(ds.clone()) {
        check_replay(backend, &ds);
    } else {
        assert!(ds.frame_times.is_empty());
    }
}

/// `data` cut at each `separator`, into at most `max` pieces.
fn split<'a>(data: &'a [u8], separator: &[u8], max: usize) -> Vec<&'a [u8]> {
    let mut parts = Vec::new();
    let mut rest = data;
    while parts.len() + 1 < max {
        let Some(at) = rest.windows(separator.len()).position(|w| w == separator) else {
            break;
        };
        parts.push(&rest[..at]);
        rest = &rest[at + separator.len()..];
    }
    parts.push(rest);
    parts
}

fn check_dataset(ds: &Dataset) {
    let frames = ds.meta.frames as usize;
    assert_eq!(ds.imv.len(), frames * ds.meta.cme_frame_bytes());
    assert_eq!(ds.frame_times.len(), frames);
    assert_eq!(ds.motion.len(), frames);
    assert!(ds.frame_times.windows(2).all(|w| w[0] < w[1]));
    assert!(ds.gyro.windows(2).all(|w| w[0].t_us < w[1].t_us));
    assert!(ds.range.windows(2).all(|w| w[0].t_us < w[1].t_us));
    assert!(ds.truth.is_empty() || ds.truth.len() == frames);
    for (i, (row, t)) in ds.truth.iter().zip(&ds.frame_times).enumerate() {
        assert_eq!((row.frame as usize, row.t_us), (i, *t));
    }
    for i in 0..frames {
        assert!(ds.cme_frame(i).is_some(), "frame {i}");
    }
    assert!(ds.cme_frame(frames).is_none());
}

/// The CSV files of `ds` in the format `DatasetWriter` writes.
fn csv_texts(ds: &Dataset) -> [String; 4] {
    let mut frames = String::from("frame,t_us,motion\n");
    for (i, (t, motion)) in ds.frame_times.iter().zip(&ds.motion).enumerate() {
        frames += &format!("{i},{t},{}\n", u8::from(*motion));
    }
    let mut gyro = String::from("t_us,wx,wy,wz\n");
    for g in &ds.gyro {
        gyro += &format!("{},{},{},{}\n", g.t_us, g.rate[0], g.rate[1], g.rate[2]);
    }
    let mut range = String::from("t_us,distance_m\n");
    for r in &ds.range {
        range += &format!("{},{}\n", r.t_us, r.distance_m);
    }
    let mut truth = String::from("frame,t_us,x,y,altitude,roll,pitch,yaw,vx,vy,yaw_rate\n");
    for t in &ds.truth {
        let p = &t.pose;
        truth += &format!(
            "{},{},{},{},{},{},{},{},{},{},{}\n",
            t.frame, t.t_us, p.x, p.y, p.altitude, p.roll, p.pitch, p.yaw, t.vx, t.vy, t.yaw_rate
        );
    }
    [frames, gyro, range, truth]
}

fn check_csv_round_trip(ds: &Dataset, files: &DatasetFiles<'_>) {
    let written = csv_texts(ds);
    let [frames, gyro, range, truth] = &written;
    let again = DatasetFiles {
        frames_csv: frames.as_bytes(),
        gyro_csv: gyro.as_bytes(),
        range_csv: range.as_bytes(),
        truth_csv: files.truth_csv.map(|_| truth.as_bytes()),
        ..*files
    };
    let reread = Dataset::parse(Path::new("fuzz"), &again).expect("written CSVs read back");
    assert_eq!(csv_texts(&reread), written);
}

fn check_replay(mut backend: ReplayBackend, ds: &Dataset) {
    let mut video = VideoFrame::with_capacity(backend.kind(), backend.max_frame_bytes());
    let mut samples = SensorFrame::boxed();
    let mut flow = CmeFlow::new(u16::MAX);
    let mut field = Box::new(MotionField::new(0, 0));
    let mut last: Option<u64> = None;
    let t = &ds.frame_times;
    let n = t.len();
    let interval = (1e6 / ds.meta.fps.max(1.0) as f64) as u128;
    let pass = u128::from(t[n - 1] - t[0]) + interval;
    for k in 0..(2 * n).min(64) {
        // Pass after pass, times continue; none goes past the clock's end.
        let expected = u128::from(t[k % n]) + (k / n) as u128 * pass;
        let more = backend.next(&mut video, &mut samples).expect("replay");
        if expected > u128::from(piflow::camera::replay::MAX_T_US) {
            assert!(!more, "frame {k} at {expected} µs delivered");
            return;
        }
        assert!(more, "frame {k} at {expected} µs withheld");
        assert_eq!(u128::from(video.t_us), expected);
        assert_eq!(samples.t_us, video.t_us);
        // The first frame of a pass takes every sample up to its time.
        let since = last.filter(|_| k % n != 0);
        let times = samples.gyro.iter().map(|g| g.t_us);
        for t in times.chain(samples.range.iter().map(|r| r.t_us)) {
            assert!(
                t <= samples.t_us && since.is_none_or(|l| t > l),
                "sample at {t}"
            );
        }
        last = Some(video.t_us);
        assert_eq!(video.motion, ds.motion[k % n], "frame {k}");
        if video.motion {
            flow.estimate(video.payload(), &mut field)
                .expect("a whole frame");
        }
    }
}
