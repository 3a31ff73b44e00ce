//! The MAVLink parameter protocol and the commands piflow answers.
//!
//! - PARAM_REQUEST_LIST: every parameter in index order, paced (one per
//!   [`Service::poll_stream`] call per link), on the link that asked.
//! - PARAM_REQUEST_READ: by index, or by name when the index is −1.
//! - PARAM_SET: answered with PARAM_VALUE carrying the current value, also
//!   when the set is refused (a STATUSTEXT then says why). An accepted value
//!   joins the values set over MAVLink, which are stored; its PARAM_VALUE
//!   leaves once the store holding it is fsync'd (see [`super::saver`]), and
//!   any answer to a later set waits behind it. Unknown names get no
//!   PARAM_VALUE (there is no value to report), only a STATUSTEXT.
//! - Requests are honoured when addressed to our system (or 0) and to our
//!   component or MAV_COMP_ID_ALL (0); all others are ignored and counted.
//! - COMMAND_LONG / COMMAND_INT: PREFLIGHT_STORAGE, PREFLIGHT_REBOOT_SHUTDOWN,
//!   REQUEST_MESSAGE (AUTOPILOT_VERSION, PROTOCOL_VERSION, HEARTBEAT,
//!   PARAM_VALUE), REQUEST_AUTOPILOT_CAPABILITIES; others → UNSUPPORTED,
//!   also command ids the dialect lacks (acknowledged with the raw id).

use std::sync::atomic::Ordering;
use std::sync::Arc;

use mavlink::dialects::common::{
    MavCmd, MavMessage, MavParamType, MavResult, MavSeverity, COMMAND_ACK_DATA,
};
use mavlink::{MavHeader, Message};

use super::hub::{Identity, Inbound, Received, Sink};
use super::messages;
use super::raw::{RawCommand, RawCommandAck};
use super::saver::{Echo, Persistence};
use crate::params::{self, ParamError, ParamId, ParamLayer, ParamSources, Params, COUNT, TABLE};
use crate::platform::log::REPORTED;

/// Why the daemon should leave its main loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExitRequest {
    /// MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN with 1: restart.
    Reboot,
    /// MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN with 2: stop.
    Shutdown,
}

/// A check of a set beyond the table's ranges, against the hardware
/// found: given the index set and the values it would give, `Err(why)`
/// refuses the set.
pub type ParamCheck = Box<dyn Fn(usize, &Params) -> Result<(), String> + Send>;

/// One link's pending PARAM_REQUEST_LIST.
#[derive(Clone, Copy, Debug)]
struct ListStream {
    link: usize,
    next: usize,
}

/// Parameter and command service state.
pub struct Service {
    params: Params,
    /// Where the values come from; `stored` holds the values set over MAVLink.
    sources: ParamSources,
    persistence: Option<Persistence>,
    identity: Arc<Identity>,
    streams: Vec<ListStream>,
    exit: Option<ExitRequest>,
    ignored: u64,
    check: Option<ParamCheck>,
}

impl Service {
    /// A service over `params`, persisting through `persistence` if given.
    pub fn new(params: Params, persistence: Option<Persistence>, identity: Arc<Identity>) -> Self {
        Self::from_sources(ParamSources::configured(&params), persistence, identity)
    }

    /// A service over the values `sources` give, storing the values set over
    /// MAVLink through `persistence` if given.
    pub fn from_sources(
        sources: ParamSources,
        persistence: Option<Persistence>,
        identity: Arc<Identity>,
    ) -> Self {
        let service = Self {
            params: sources.resolve(),
            sources,
            persistence,
            identity,
            streams: Vec::new(),
            exit: None,
            ignored: 0,
            check: None,
        };
        service.publish_identity();
        service
    }

    /// Checks every later PARAM_SET with `check` too.
    pub fn set_check(&mut self, check: ParamCheck) {
        self.check = Some(check);
    }

    /// The current parameters.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// A pending reboot or shutdown, if one was commanded.
    pub fn exit_request(&self) -> Option<ExitRequest> {
        self.exit
    }

    /// Requests addressed to other systems or components so far.
    pub fn ignored_requests(&self) -> u64 {
        self.ignored
    }

    /// True while a parameter list is being streamed.
    pub fn streaming(&self) -> bool {
        !self.streams.is_empty()
    }

    fn publish_identity(&self) {
        let id = &self.identity;
        id.system_id
            .store(self.params.int(ParamId::SysId) as u8, Ordering::Relaxed);
        id.component_id
            .store(self.params.int(ParamId::SysCompId) as u8, Ordering::Relaxed);
    }

    fn addressed_to_us(&self, target_system: u8, target_component: u8) -> bool {
        let (sys, comp) = self.identity.get();
        (target_system == sys || target_system == 0)
            && (target_component == comp || target_component == 0)
    }

    /// Handles one incoming message; replies go to `sink`.
    pub fn handle(&mut self, inbound: &Inbound, sink: &mut dyn Sink) {
        let link = inbound.link;
        let message = match &inbound.message {
            Received::Message(m) => m,
            Received::UnknownCommand(c) => {
                return self.unknown_command(link, &inbound.header, c, sink)
            }
        };
        let ours = matches!(
            message,
            MavMessage::PARAM_REQUEST_LIST(_)
                | MavMessage::PARAM_REQUEST_READ(_)
                | MavMessage::PARAM_SET(_)
                | MavMessage::COMMAND_LONG(_)
                | MavMessage::COMMAND_INT(_)
        );
        let target = (message.target_system_id(), message.target_component_id());
        let (true, (Some(sys), Some(comp))) = (ours, target) else {
            return;
        };
        if !self.accept(sys, comp) {
            return;
        }
        match message {
            MavMessage::PARAM_REQUEST_LIST(_) => {
                self.streams.retain(|s| s.link != link);
                self.streams.push(ListStream { link, next: 0 });
            }
            MavMessage::PARAM_REQUEST_READ(m) => {
                self.read(link, m.param_index, m.param_id.to_str().unwrap_or(""), sink);
            }
            MavMessage::PARAM_SET(m) => {
                let name = m.param_id.to_str().unwrap_or("");
                self.set(link, name, m.param_value, m.param_type, sink);
            }
            MavMessage::COMMAND_LONG(m) => {
                let p = [m.param1, m.param2, m.param3, m.param4];
                self.command(link, &inbound.header, m.command, p, sink);
            }
            MavMessage::COMMAND_INT(m) => {
                let p = [m.param1, m.param2, m.param3, m.param4];
                self.command(link, &inbound.header, m.command, p, sink);
            }
            _ => {}
        }
    }

    fn accept(&mut self, target_system: u8, target_component: u8) -> bool {
        let ok = self.addressed_to_us(target_system, target_component);
        if !ok {
            self.ignored += 1;
        }
        ok
    }

    /// Sends the next parameter of every pending list; call at the pacing
    /// interval.
    pub fn poll_stream(&mut self, sink: &mut dyn Sink) {
        for s in &mut self.streams {
            if let Some(m) = messages::param_value(&self.params, s.next) {
                sink.send(s.link, &m);
            }
            s.next += 1;
        }
        self.streams.retain(|s| s.next < COUNT);
    }

    /// PARAM_REQUEST_READ: by name when `index` is −1 (the protocol's only
    /// "use the id" value), by index otherwise.
    fn read(&mut self, link: usize, index: i16, name: &str, sink: &mut dyn Sink) {
        let by_name = index == -1;
        let found = if by_name {
            params::lookup(name)
        } else {
            usize::try_from(index).ok().filter(|&i| i < COUNT)
        };
        match found.and_then(|i| messages::param_value(&self.params, i)) {
            Some(m) => sink.send(link, &m),
            None => {
                let why = if by_name {
                    ParamError::Unknown(name.to_string())
                } else {
                    ParamError::BadIndex(i64::from(index))
                };
                warn(sink, link, &why.to_string());
            }
        }
    }

    fn set(
        &mut self,
        link: usize,
        name: &str,
        value: f32,
        kind: MavParamType,
        sink: &mut dyn Sink,
    ) {
        let Some(index) = params::lookup(name) else {
            warn(
                sink,
                link,
                &ParamError::Unknown(name.to_string()).to_string(),
            );
            return;
        };
        let def = &TABLE[index];
        let result = if kind != messages::param_type(def.kind) {
            Err(ParamError::WrongType {
                name: def.name,
                expected: def.kind,
            })
        } else {
            self.try_set(index, value as f64)
        };
        if result.is_ok() {
            // Valid: `Params::set` just took it.
            let _ = self.sources.stored.set(index, value as f64);
            if index == ParamId::SysId as usize || index == ParamId::SysCompId as usize {
                self.publish_identity();
            }
        }
        self.echo(link, index, result.is_ok(), sink);
        if let Err(e) = result {
            warn(sink, link, &format!("rejected: {e}"));
        }
    }

    /// Takes `value` for the parameter at `index` if the table and the
    /// check accept it.
    fn try_set(&mut self, index: usize, value: f64) -> Result<(), ParamError> {
        let mut candidate = self.params.clone();
        candidate.set(index, value)?;
        if let Some(check) = &self.check {
            check(index, &candidate).map_err(|why| ParamError::Refused {
                name: TABLE[index].name,
                why,
            })?;
        }
        self.params = candidate;
        Ok(())
    }

    /// Answers a set of the parameter at `index` with its current value:
    /// an accepted value on every link once stored, a refusal on `link`
    /// once every earlier value is stored.
    fn echo(&mut self, link: usize, index: usize, accepted: bool, sink: &mut dyn Sink) {
        let Some(message) = messages::param_value(&self.params, index) else {
            return;
        };
        let echo = Echo {
            index,
            link: (!accepted).then_some(link),
            message,
        };
        match (&self.persistence, accepted) {
            (None, _) => echo.send(sink),
            (Some(persistence), false) => persistence.after_saves(echo, sink),
            (Some(persistence), true) => {
                if let Err(e) = persistence.autosave(&self.sources.stored, echo, sink) {
                    let text = format!("save failed: {e}");
                    log::warn!(target: REPORTED, "{text}");
                    warn(sink, link, &text);
                }
            }
        }
    }

    // REQUEST_AUTOPILOT_CAPABILITIES is superseded but still sent by ground stations.
    #[allow(deprecated)]
    fn command(
        &mut self,
        link: usize,
        from: &MavHeader,
        command: MavCmd,
        p: [f32; 4],
        sink: &mut dyn Sink,
    ) {
        let result = match command {
            MavCmd::MAV_CMD_PREFLIGHT_STORAGE => self.storage(link, p[0], sink),
            MavCmd::MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN => self.reboot_shutdown(p[0], p[1]),
            MavCmd::MAV_CMD_REQUEST_MESSAGE => {
                return self.request_message(link, from, command, p, sink);
            }
            MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => {
                ack(sink, link, from, command, MavResult::MAV_RESULT_ACCEPTED);
                sink.send(link, &self.autopilot_version());
                return;
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        };
        ack(sink, link, from, command, result);
    }

    /// A command id outside the dialect: UNSUPPORTED, when addressed to us.
    fn unknown_command(
        &mut self,
        link: usize,
        from: &MavHeader,
        command: &RawCommand,
        sink: &mut dyn Sink,
    ) {
        if !self.accept(command.target_system, command.target_component) {
            return;
        }
        let ack = RawCommandAck {
            command: command.command,
            result: MavResult::MAV_RESULT_UNSUPPORTED,
            target_system: from.system_id as u8,
            target_component: from.component_id,
        };
        sink.send_command_ack(link, &ack);
    }

    /// MAV_CMD_PREFLIGHT_STORAGE on the values set over MAVLink: 0 takes
    /// them from the store again (nothing stored: none), 1 writes them, 2
    /// and 4 forget them and empty the store; every other parameter has its
    /// config-file value (or default).
    fn storage(&mut self, link: usize, action: f32, sink: &mut dyn Sink) -> MavResult {
        let Some(action @ (0 | 1 | 2 | 4)) = whole(action) else {
            return MavResult::MAV_RESULT_DENIED;
        };
        // Taken out for the duration, so that the values can change meanwhile.
        let Some(persistence) = self.persistence.take() else {
            warn(sink, link, "no data directory: storage unavailable");
            return MavResult::MAV_RESULT_FAILED;
        };
        let outcome = match action {
            0 => persistence.load().map(|loaded| {
                let (stored, notes) = loaded.unwrap_or_default();
                for n in notes {
                    warn(sink, link, &n);
                }
                self.use_stored(stored);
            }),
            1 => persistence.save(&self.sources.stored),
            _ => {
                self.use_stored(ParamLayer::default());
                persistence.save(&self.sources.stored)
            }
        };
        self.persistence = Some(persistence);
        match outcome {
            Ok(()) => MavResult::MAV_RESULT_ACCEPTED,
            Err(e) => {
                warn(sink, link, &format!("storage: {e}"));
                MavResult::MAV_RESULT_FAILED
            }
        }
    }

    /// Makes `stored` the values set over MAVLink: the config file's values
    /// (or the defaults) apply to every other parameter.
    fn use_stored(&mut self, stored: ParamLayer) {
        self.sources.stored = stored;
        self.params = self.sources.resolve();
        self.publish_identity();
    }

    fn reboot_shutdown(&mut self, autopilot: f32, computer: f32) -> MavResult {
        let (Some(autopilot), Some(computer)) = (whole(autopilot), whole(computer)) else {
            return MavResult::MAV_RESULT_DENIED;
        };
        match autopilot.max(computer) {
            0 => MavResult::MAV_RESULT_ACCEPTED,
            1 => {
                self.exit = Some(ExitRequest::Reboot);
                MavResult::MAV_RESULT_ACCEPTED
            }
            2 => {
                self.exit = Some(ExitRequest::Shutdown);
                MavResult::MAV_RESULT_ACCEPTED
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        }
    }

    fn request_message(
        &mut self,
        link: usize,
        from: &MavHeader,
        command: MavCmd,
        p: [f32; 4],
        sink: &mut dyn Sink,
    ) {
        let reply = match whole(p[0]) {
            Some(0) => Some(messages::heartbeat(true)),
            Some(22) => whole(p[1])
                .and_then(|i| usize::try_from(i).ok())
                .and_then(|i| messages::param_value(&self.params, i)),
            Some(148) => Some(self.autopilot_version()),
            Some(300) => Some(messages::protocol_version()),
            _ => None,
        };
        match reply {
            Some(m) => {
                ack(sink, link, from, command, MavResult::MAV_RESULT_ACCEPTED);
                sink.send(link, &m);
            }
            None => ack(sink, link, from, command, MavResult::MAV_RESULT_DENIED),
        }
    }

    fn autopilot_version(&self) -> MavMessage {
        let (sys, comp) = self.identity.get();
        let sw = self.params.int(ParamId::SysSwVer) as u32;
        messages::autopilot_version(sw, ((sys as u64) << 8) | comp as u64)
    }
}

/// A command parameter that stands for a whole number (an action, a
/// message id): `None` unless finite and integral, so 2.5 or NaN selects
/// nothing.
fn whole(value: f32) -> Option<i32> {
    let fits = value.is_finite() && value.fract() == 0.0 && value.abs() <= i32::MAX as f32;
    fits.then_some(value as i32)
}

fn warn(sink: &mut dyn Sink, link: usize, text: &str) {
    sink.statustext(Some(link), MavSeverity::MAV_SEVERITY_WARNING, text);
}

fn ack(sink: &mut dyn Sink, link: usize, to: &MavHeader, command: MavCmd, result: MavResult) {
    let m = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command,
        result,
        progress: 0,
        result_param2: 0,
        target_system: to.system_id as u8,
        target_component: to.component_id,
    });
    sink.send(link, &m);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Store;
    use mavlink::dialects::common::{
        COMMAND_LONG_DATA, PARAM_REQUEST_LIST_DATA, PARAM_REQUEST_READ_DATA, PARAM_SET_DATA,
    };

    #[derive(Default)]
    struct Recorder {
        sent: Vec<(Option<usize>, MavMessage)>,
        raw_acks: Vec<(usize, RawCommandAck)>,
    }

    impl Sink for Recorder {
        fn broadcast(&mut self, m: &MavMessage) {
            self.sent.push((None, m.clone()));
        }
        fn send(&mut self, link: usize, m: &MavMessage) {
            self.sent.push((Some(link), m.clone()));
        }
        fn send_command_ack(&mut self, link: usize, ack: &RawCommandAck) {
            self.raw_acks.push((link, *ack));
        }
    }

    fn service(store: Option<Store>) -> Service {
        let persistence = store.map(Persistence::Sync);
        Service::new(
            Params::default(),
            persistence,
            Arc::new(Identity::new(0, 0)),
        )
    }

    fn inbound(link: usize, message: MavMessage) -> Inbound {
        received(link, Received::Message(message))
    }

    fn received(link: usize, message: Received) -> Inbound {
        Inbound {
            link,
            header: MavHeader {
                system_id: 255,
                component_id: 190,
                sequence: 0,
            },
            message,
        }
    }

    fn set_msg(name: &str, value: f32, kind: MavParamType, comp: u8) -> MavMessage {
        MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: value,
            target_system: 81,
            target_component: comp,
            param_id: name.into(),
            param_type: kind,
        })
    }

    fn values(r: &Recorder) -> Vec<(String, f32)> {
        r.sent
            .iter()
            .filter_map(|(_, m)| match m {
                MavMessage::PARAM_VALUE(v) => {
                    Some((v.param_id.to_str().unwrap_or("").to_string(), v.param_value))
                }
                _ => None,
            })
            .collect()
    }

    fn statustexts(r: &Recorder) -> usize {
        r.sent
            .iter()
            .filter(|(_, m)| matches!(m, MavMessage::STATUSTEXT(_)))
            .count()
    }

    #[test]
    fn list_is_paced_complete_and_ordered() {
        let mut s = service(None);
        let mut r = Recorder::default();
        let req = MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: 81,
            target_component: 0,
        });
        s.handle(&inbound(1, req), &mut r);
        assert!(r.sent.is_empty(), "list must not be sent in one burst");
        for _ in 0..COUNT + 5 {
            s.poll_stream(&mut r);
        }
        let names: Vec<String> = values(&r).into_iter().map(|(n, _)| n).collect();
        let expected: Vec<&str> = TABLE.iter().map(|d| d.name).collect();
        assert_eq!(names, expected);
        assert!(r.sent.iter().all(|(l, _)| *l == Some(1)));
        assert!(!s.streaming());
    }

    #[test]
    fn read_by_index_and_name() {
        let mut s = service(None);
        let mut r = Recorder::default();
        let read = |index: i16, name: &str| {
            MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
                param_index: index,
                target_system: 81,
                target_component: 50,
                param_id: name.into(),
            })
        };
        s.handle(&inbound(0, read(2, "")), &mut r);
        s.handle(&inbound(0, read(-1, "BFLOW_RATE")), &mut r);
        assert_eq!(
            values(&r),
            vec![
                ("SYS_SENSOR_ID".to_string(), 77.0),
                ("BFLOW_RATE".to_string(), 20.0)
            ]
        );
        s.handle(&inbound(0, read(-1, "NO_SUCH")), &mut r);
        s.handle(&inbound(0, read(COUNT as i16, "")), &mut r);
        // Only −1 means "by name": other negative indices are bad indices.
        s.handle(&inbound(0, read(-2, "BFLOW_RATE")), &mut r);
        s.handle(&inbound(0, read(i16::MIN, "BFLOW_RATE")), &mut r);
        assert_eq!(values(&r).len(), 2);
        assert_eq!(statustexts(&r), 4);
    }

    #[test]
    fn set_accepts_rejects_and_echoes_current_value() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::new(dir.path());
        let mut s = service(Some(store.clone()));
        let mut r = Recorder::default();
        let real = MavParamType::MAV_PARAM_TYPE_REAL32;
        let int = MavParamType::MAV_PARAM_TYPE_INT32;
        s.handle(&inbound(0, set_msg("BFLOW_RATE", 40.0, real, 50)), &mut r);
        s.handle(&inbound(0, set_msg("BFLOW_RATE", 400.0, real, 50)), &mut r);
        s.handle(&inbound(0, set_msg("BFLOW_RATE", 30.0, int, 50)), &mut r);
        s.handle(&inbound(0, set_msg("SYS_SW_VER", 5.0, int, 50)), &mut r);
        s.handle(&inbound(0, set_msg("NO_SUCH", 5.0, int, 50)), &mut r);
        assert_eq!(
            values(&r),
            vec![
                ("BFLOW_RATE".to_string(), 40.0),
                ("BFLOW_RATE".to_string(), 40.0),
                ("BFLOW_RATE".to_string(), 40.0),
                ("SYS_SW_VER".to_string(), 100.0),
            ]
        );
        assert_eq!(statustexts(&r), 4);
        let (stored, _) = store.load().unwrap().unwrap();
        assert_eq!(
            stored.get(ParamId::BflowRate as usize),
            Some(40.0),
            "accepted set autosaved"
        );
    }

    #[test]
    fn a_check_refuses_what_the_hardware_cannot_do_with_the_current_value() {
        let mut s = service(None);
        s.set_check(Box::new(|index, p: &Params| {
            let fps = ParamId::CamFps as usize;
            match (index == fps, p.int(ParamId::CamFps)) {
                (true, f) if f > 60 => Err(format!("{f} fps: the camera stops at 60")),
                _ => Ok(()),
            }
        }));
        let mut r = Recorder::default();
        let int = MavParamType::MAV_PARAM_TYPE_INT32;
        s.handle(&inbound(0, set_msg("CAM_FPS", 50.0, int, 50)), &mut r);
        s.handle(&inbound(0, set_msg("CAM_FPS", 90.0, int, 50)), &mut r);
        s.handle(&inbound(0, set_msg("SYS_ID", 12.0, int, 50)), &mut r);
        assert_eq!(
            values(&r),
            vec![
                ("CAM_FPS".to_string(), 50.0),
                ("CAM_FPS".to_string(), 50.0),
                ("SYS_ID".to_string(), 12.0),
            ]
        );
        assert_eq!(
            s.params().int(ParamId::CamFps),
            50,
            "refused set changed it"
        );
        let texts: Vec<String> = r
            .sent
            .iter()
            .filter_map(|(_, m)| match m {
                MavMessage::STATUSTEXT(t) => Some(t.text.to_str().unwrap_or("").to_string()),
                _ => None,
            })
            .collect();
        assert_eq!(
            texts,
            ["rejected: CAM_FPS: 90 fps: the camera stops at 60"],
            "one refusal, saying why"
        );
    }

    fn configured_bflow_rate_10(store: &Store) -> Service {
        let mut sources = ParamSources::default();
        sources.file.set_text("BFLOW_RATE", "10").unwrap();
        let persistence = Some(Persistence::Sync(store.clone()));
        Service::from_sources(sources, persistence, Arc::new(Identity::new(0, 0)))
    }

    #[test]
    fn the_store_keeps_only_the_values_set_over_mavlink() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::new(dir.path());
        let mut s = configured_bflow_rate_10(&store);
        let mut r = Recorder::default();
        let int = MavParamType::MAV_PARAM_TYPE_INT32;
        s.handle(&inbound(0, set_msg("SYS_SENSOR_ID", 12.0, int, 50)), &mut r);
        assert_eq!(s.params().f32(ParamId::BflowRate), 10.0);
        let (stored, _) = store.load().unwrap().unwrap();
        let names: Vec<&str> = stored.entries().map(|(i, _)| TABLE[i].name).collect();
        assert_eq!(names, ["SYS_SENSOR_ID"]);
    }

    #[test]
    fn storage_commands_act_on_the_values_set_over_mavlink() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::new(dir.path());
        let mut s = configured_bflow_rate_10(&store);
        let mut r = Recorder::default();
        let storage = |action: f32| {
            inbound(
                0,
                command(MavCmd::MAV_CMD_PREFLIGHT_STORAGE, action, 0.0, 50),
            )
        };
        // Nothing stored yet: loading applies no value.
        s.handle(&storage(0.0), &mut r);
        let real = MavParamType::MAV_PARAM_TYPE_REAL32;
        s.handle(&inbound(0, set_msg("BFLOW_RATE", 40.0, real, 50)), &mut r);
        s.handle(&inbound(0, set_msg("CAM_FX", 600.0, real, 50)), &mut r);
        s.handle(&storage(1.0), &mut r);
        // Reset: the config file's value again, nothing stored.
        s.handle(&storage(2.0), &mut r);
        assert_eq!(s.params().f32(ParamId::BflowRate), 10.0);
        assert_eq!(s.params().f32(ParamId::CamFx), 531.97);
        assert!(store.load().unwrap().unwrap().0.is_empty());
        // Load brings back what the store holds.
        s.handle(&inbound(0, set_msg("CAM_FX", 610.0, real, 50)), &mut r);
        s.handle(&storage(0.0), &mut r);
        assert_eq!(s.params().f32(ParamId::CamFx), 610.0);
        assert_eq!(s.params().f32(ParamId::BflowRate), 10.0);
        let results: Vec<MavResult> = acks(&r).into_iter().map(|(_, result)| result).collect();
        assert_eq!(results, vec![MavResult::MAV_RESULT_ACCEPTED; 4]);
    }

    #[test]
    fn other_components_are_ignored() {
        let mut s = service(None);
        let mut r = Recorder::default();
        let real = MavParamType::MAV_PARAM_TYPE_REAL32;
        s.handle(&inbound(0, set_msg("BFLOW_RATE", 40.0, real, 51)), &mut r);
        assert!(r.sent.is_empty());
        assert_eq!(s.params().f32(ParamId::BflowRate), 20.0);
        assert_eq!(s.ignored_requests(), 1);
        s.handle(&inbound(0, set_msg("BFLOW_RATE", 40.0, real, 0)), &mut r);
        assert_eq!(
            s.params().f32(ParamId::BflowRate),
            40.0,
            "MAV_COMP_ID_ALL honoured"
        );
    }

    #[test]
    fn sys_id_change_is_live() {
        let identity = Arc::new(Identity::new(0, 0));
        let mut s = Service::new(Params::default(), None, Arc::clone(&identity));
        assert_eq!(identity.get(), (81, 50));
        let mut r = Recorder::default();
        let int = MavParamType::MAV_PARAM_TYPE_INT32;
        s.handle(&inbound(0, set_msg("SYS_ID", 82.0, int, 50)), &mut r);
        assert_eq!(identity.get(), (82, 50));
    }

    fn command(cmd: MavCmd, p1: f32, p2: f32, comp: u8) -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p1,
            param2: p2,
            param3: 0.0,
            param4: 0.0,
            param5: 0.0,
            param6: 0.0,
            param7: 0.0,
            command: cmd,
            target_system: 81,
            target_component: comp,
            confirmation: 0,
        })
    }

    fn acks(r: &Recorder) -> Vec<(MavCmd, MavResult)> {
        r.sent
            .iter()
            .filter_map(|(_, m)| match m {
                MavMessage::COMMAND_ACK(a) => Some((a.command, a.result)),
                _ => None,
            })
            .collect()
    }

    #[test]
    #[allow(deprecated)] // PROTOCOL_VERSION is still answered.
    fn commands_are_acknowledged() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::new(dir.path());
        let mut s = service(Some(store.clone()));
        let mut r = Recorder::default();
        let real = MavParamType::MAV_PARAM_TYPE_REAL32;
        s.handle(&inbound(0, set_msg("BFLOW_RATE", 40.0, real, 50)), &mut r);
        // Reset to defaults, then load the (now default) store.
        s.handle(
            &inbound(0, command(MavCmd::MAV_CMD_PREFLIGHT_STORAGE, 2.0, 0.0, 50)),
            &mut r,
        );
        assert_eq!(s.params().f32(ParamId::BflowRate), 20.0);
        s.handle(
            &inbound(0, command(MavCmd::MAV_CMD_PREFLIGHT_STORAGE, 0.0, 0.0, 50)),
            &mut r,
        );
        s.handle(
            &inbound(0, command(MavCmd::MAV_CMD_REQUEST_MESSAGE, 148.0, 0.0, 50)),
            &mut r,
        );
        s.handle(
            &inbound(0, command(MavCmd::MAV_CMD_REQUEST_MESSAGE, 300.0, 0.0, 0)),
            &mut r,
        );
        s.handle(
            &inbound(0, command(MavCmd::MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 50)),
            &mut r,
        );
        s.handle(
            &inbound(
                0,
                command(MavCmd::MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1.0, 0.0, 7),
            ),
            &mut r,
        );
        assert_eq!(
            s.exit_request(),
            None,
            "reboot for another component ignored"
        );
        s.handle(
            &inbound(
                0,
                command(MavCmd::MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1.0, 0.0, 50),
            ),
            &mut r,
        );
        use MavResult::*;
        assert_eq!(
            acks(&r),
            vec![
                (MavCmd::MAV_CMD_PREFLIGHT_STORAGE, MAV_RESULT_ACCEPTED),
                (MavCmd::MAV_CMD_PREFLIGHT_STORAGE, MAV_RESULT_ACCEPTED),
                (MavCmd::MAV_CMD_REQUEST_MESSAGE, MAV_RESULT_ACCEPTED),
                (MavCmd::MAV_CMD_REQUEST_MESSAGE, MAV_RESULT_ACCEPTED),
                (MavCmd::MAV_CMD_NAV_TAKEOFF, MAV_RESULT_UNSUPPORTED),
                (
                    MavCmd::MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN,
                    MAV_RESULT_ACCEPTED
                ),
            ]
        );
        assert_eq!(s.exit_request(), Some(ExitRequest::Reboot));
        assert!(r.sent.iter().any(|(_, m)| matches!(
            m,
            MavMessage::AUTOPILOT_VERSION(v) if v.capabilities.contains(messages::PARAM_ENCODING)
        )));
        assert!(r
            .sent
            .iter()
            .any(|(_, m)| matches!(m, MavMessage::PROTOCOL_VERSION(_))));
    }

    #[test]
    fn whole_number_parameters_must_be_whole() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = service(Some(Store::new(dir.path())));
        let mut r = Recorder::default();
        let real = MavParamType::MAV_PARAM_TYPE_REAL32;
        s.handle(&inbound(0, set_msg("BFLOW_RATE", 40.0, real, 50)), &mut r);
        let before = r.sent.len();
        let storage = MavCmd::MAV_CMD_PREFLIGHT_STORAGE;
        let reboot = MavCmd::MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN;
        let request = MavCmd::MAV_CMD_REQUEST_MESSAGE;
        for (cmd, p1, p2) in [
            (storage, 2.5, 0.0),
            (storage, 4.9, 0.0),
            (storage, f32::NAN, 0.0),
            (reboot, 1.5, 0.0),
            (reboot, 0.0, f32::INFINITY),
            (request, f32::NAN, 0.0),
            (request, 22.0, 1.5),
        ] {
            s.handle(&inbound(0, command(cmd, p1, p2, 50)), &mut r);
        }
        let results: Vec<MavResult> = acks(&r).into_iter().map(|(_, result)| result).collect();
        assert_eq!(results, vec![MavResult::MAV_RESULT_DENIED; 7]);
        assert_eq!(s.params().f32(ParamId::BflowRate), 40.0, "nothing reset");
        assert_eq!(s.exit_request(), None, "no restart");
        let replies = &r.sent[before..];
        assert!(
            replies
                .iter()
                .all(|(_, m)| matches!(m, MavMessage::COMMAND_ACK(_))),
            "nothing but the refusals was sent"
        );
    }

    #[test]
    fn unknown_command_ids_are_unsupported_when_addressed_to_us() {
        let mut s = service(None);
        let mut r = Recorder::default();
        let unknown = |target_component| {
            Received::UnknownCommand(RawCommand {
                command: 65000,
                target_system: 81,
                target_component,
            })
        };
        s.handle(&received(2, unknown(50)), &mut r);
        s.handle(&received(2, unknown(0)), &mut r);
        s.handle(&received(2, unknown(51)), &mut r);
        let expected = RawCommandAck {
            command: 65000,
            result: MavResult::MAV_RESULT_UNSUPPORTED,
            target_system: 255,
            target_component: 190,
        };
        assert_eq!(r.raw_acks, vec![(2, expected), (2, expected)]);
        assert_eq!(s.ignored_requests(), 1, "another component's command");
        assert!(r.sent.is_empty());
    }

    #[test]
    fn storage_without_data_dir_fails_cleanly() {
        let mut s = service(None);
        let mut r = Recorder::default();
        s.handle(
            &inbound(0, command(MavCmd::MAV_CMD_PREFLIGHT_STORAGE, 1.0, 0.0, 50)),
            &mut r,
        );
        assert_eq!(
            acks(&r),
            vec![(
                MavCmd::MAV_CMD_PREFLIGHT_STORAGE,
                MavResult::MAV_RESULT_FAILED
            )]
        );
    }
}
