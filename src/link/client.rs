//! A small ground station for the parameter protocol (`piflow param`):
//! finds the sensor by its HEARTBEAT, then lists, reads and sets
//! parameters with timeouts and retries.

use std::fmt;
use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::dialects::common::{
    MavMessage, MavParamType, HEARTBEAT_DATA, PARAM_REQUEST_LIST_DATA, PARAM_REQUEST_READ_DATA,
    PARAM_SET_DATA,
};

use super::hub::{Hub, Identity, Sink};
use super::signing::SigningKey;
use super::transport::LinkUrl;
use crate::platform::rt::ThreadRt;

/// Our own ids: a ground station (MAV_COMP_ID_MISSIONPLANNER).
const GCS_SYSTEM: u8 = 255;
const GCS_COMPONENT: u8 = 190;
/// Attempts per request.
const RETRIES: u32 = 3;

/// A ground-station operation failed.
#[derive(Debug)]
pub enum ClientError {
    /// The link could not be opened.
    Link(String),
    /// No answer in time.
    Timeout(String),
    /// The sensor refused a set (its STATUSTEXT, if any).
    Rejected(String),
    /// The value given is not a number or the name is too long.
    Input(String),
}

impl fmt::Display for ClientError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Link(s) => write!(f, "link: {s}"),
            Self::Timeout(s) => write!(f, "timeout: {s}"),
            Self::Rejected(s) => write!(f, "rejected: {s}"),
            Self::Input(s) => write!(f, "{s}"),
        }
    }
}

impl std::error::Error for ClientError {}

/// One parameter as reported by the sensor.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamEntry {
    /// Index in the sensor's table.
    pub index: u16,
    /// Name.
    pub name: String,
    /// Value (C-cast: integers as their float value).
    pub value: f32,
    /// MAVLink type.
    pub kind: MavParamType,
}

impl fmt::Display for ParamEntry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.kind == MavParamType::MAV_PARAM_TYPE_REAL32 {
            write!(f, "{:<16} {}", self.name, self.value)
        } else {
            write!(f, "{:<16} {}", self.name, self.value as i64)
        }
    }
}

/// A connection to one sensor.
pub struct Client {
    hub: Hub,
    target: (u8, u8),
    timeout: Duration,
    /// The last STATUSTEXT received (explains rejections).
    last_text: Option<String>,
}

impl Client {
    /// Opens `url` and waits up to `timeout` for the sensor's HEARTBEAT
    /// (answers from `component`, or the first component that beats if 0).
    pub fn connect(url: &LinkUrl, component: u8, timeout: Duration) -> Result<Self, ClientError> {
        Self::connect_signed(url, component, timeout, None)
    }

    /// Like [`Client::connect`], signing with `key` when given (for a
    /// sensor that has signing on).
    pub fn connect_signed(
        url: &LinkUrl,
        component: u8,
        timeout: Duration,
        key: Option<&SigningKey>,
    ) -> Result<Self, ClientError> {
        let identity = Arc::new(Identity::new(GCS_SYSTEM, GCS_COMPONENT));
        let hub = Hub::open_signed(
            std::slice::from_ref(url),
            115_200,
            identity,
            ThreadRt::default(),
            key,
        )
        .map_err(|e| ClientError::Link(e.to_string()))?;
        let mut client = Self {
            hub,
            target: (0, component),
            timeout,
            last_text: None,
        };
        let deadline = Instant::now() + timeout;
        let mut next_beat = Instant::now();
        while Instant::now() < deadline {
            if Instant::now() >= next_beat {
                client.send(&gcs_heartbeat());
                next_beat += Duration::from_secs(1);
            }
            if let Some(r) = client.hub.recv(Duration::from_millis(100)) {
                let (sys, comp) = (r.header.system_id as u8, r.header.component_id);
                if matches!(r.decoded(), Some(MavMessage::HEARTBEAT(_)))
                    && sys != GCS_SYSTEM
                    && (component == 0 || comp == component)
                {
                    client.target = (sys, comp);
                    return Ok(client);
                }
            }
        }
        Err(ClientError::Timeout(format!(
            "no HEARTBEAT from a sensor on {url} within {timeout:?}"
        )))
    }

    /// The (system, component) id of the sensor.
    pub fn target(&self) -> (u8, u8) {
        self.target
    }

    fn send(&mut self, m: &MavMessage) {
        self.hub.outbox().send(0, m);
    }

    /// Waits for a message from the sensor matching `pick`.
    fn wait_for<T>(
        &mut self,
        wait: Duration,
        mut pick: impl FnMut(&MavMessage) -> Option<T>,
    ) -> Option<T> {
        let deadline = Instant::now() + wait;
        while let Some(left) = deadline.checked_duration_since(Instant::now()) {
            let Some(r) = self.hub.recv(left.min(Duration::from_millis(100))) else {
                continue;
            };
            if (r.header.system_id as u8, r.header.component_id) != self.target {
                continue;
            }
            let Some(message) = r.decoded() else {
                continue;
            };
            if let MavMessage::STATUSTEXT(t) = message {
                self.last_text = t.text.to_str().ok().map(str::to_string);
            }
            if let Some(v) = pick(message) {
                return Some(v);
            }
        }
        None
    }

    /// Downloads the whole table in index order; missing entries are
    /// requested again one by one.
    pub fn list(&mut self) -> Result<Vec<ParamEntry>, ClientError> {
        let (sys, comp) = self.target;
        self.send(&MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: sys,
            target_component: comp,
        }));
        let mut entries: Vec<Option<ParamEntry>> = Vec::new();
        let quiet = Duration::from_millis(500);
        let mut wait = self.timeout;
        while let Some((count, entry)) = self.wait_for(wait, value_of) {
            if entries.len() != count as usize {
                entries.resize(count as usize, None);
            }
            let i = entry.index as usize;
            if i < entries.len() {
                entries[i] = Some(entry);
            }
            if entries.iter().all(Option::is_some) {
                break;
            }
            wait = quiet;
        }
        if entries.is_empty() {
            return Err(ClientError::Timeout(
                "no PARAM_VALUE in reply to the list request".into(),
            ));
        }
        for (i, slot) in entries.iter_mut().enumerate() {
            if slot.is_none() {
                *slot = Some(self.read(i as i16, "")?);
            }
        }
        Ok(entries.into_iter().flatten().collect())
    }

    /// Reads one parameter by name.
    pub fn get(&mut self, name: &str) -> Result<ParamEntry, ClientError> {
        check_name(name)?;
        self.read(-1, name)
    }

    fn read(&mut self, index: i16, name: &str) -> Result<ParamEntry, ClientError> {
        let (sys, comp) = self.target;
        let request = MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: index,
            target_system: sys,
            target_component: comp,
            param_id: name.into(),
        });
        for _ in 0..RETRIES {
            self.send(&request);
            let want = |e: &ParamEntry| {
                if index >= 0 {
                    e.index as i16 == index
                } else {
                    e.name == name
                }
            };
            let wait = self.timeout / RETRIES;
            if let Some(e) = self.wait_for(wait, |m| value_of(m).map(|(_, e)| e).filter(want)) {
                return Ok(e);
            }
        }
        let what = if index >= 0 {
            format!("index {index}")
        } else {
            name.to_string()
        };
        let why = self
            .last_text
            .take()
            .map(|t| format!(" ({t})"))
            .unwrap_or_default();
        Err(ClientError::Timeout(format!("no value for {what}{why}")))
    }

    /// Sets a parameter (with the type the sensor reports for it) and
    /// returns the value the sensor then holds; a refused set is an error
    /// carrying the sensor's reason.
    pub fn set(&mut self, name: &str, text: &str) -> Result<ParamEntry, ClientError> {
        let value: f32 = text
            .trim()
            .parse()
            .map_err(|_| ClientError::Input(format!("{text:?} is not a number")))?;
        let current = self.get(name)?;
        let (sys, comp) = self.target;
        let request = MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: value,
            target_system: sys,
            target_component: comp,
            param_id: name.into(),
            param_type: current.kind,
        });
        self.last_text = None;
        for _ in 0..RETRIES {
            self.send(&request);
            let wait = self.timeout / RETRIES;
            let reply = self.wait_for(wait, |m| {
                value_of(m).map(|(_, e)| e).filter(|e| e.name == name)
            });
            if let Some(e) = reply {
                if e.value == value {
                    return Ok(e);
                }
                // A refusal comes with a STATUSTEXT right after the echo.
                self.wait_for(Duration::from_millis(300), |m| {
                    matches!(m, MavMessage::STATUSTEXT(_)).then_some(())
                });
                let why = self
                    .last_text
                    .take()
                    .unwrap_or_else(|| "no reason given".into());
                return Err(ClientError::Rejected(format!(
                    "{name} stays {} ({why})",
                    e.value
                )));
            }
        }
        Err(ClientError::Timeout(format!(
            "no PARAM_VALUE after setting {name}"
        )))
    }
}

fn check_name(name: &str) -> Result<(), ClientError> {
    if name.is_empty() || name.len() > 16 {
        return Err(ClientError::Input(format!(
            "parameter names have 1 to 16 characters, {name:?} has {}",
            name.len()
        )));
    }
    Ok(())
}

/// (param_count, entry) of a PARAM_VALUE.
fn value_of(m: &MavMessage) -> Option<(u16, ParamEntry)> {
    match m {
        MavMessage::PARAM_VALUE(v) => Some((
            v.param_count,
            ParamEntry {
                index: v.param_index,
                name: v.param_id.to_str().unwrap_or("").to_string(),
                value: v.param_value,
                kind: v.param_type,
            },
        )),
        _ => None,
    }
}

fn gcs_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: mavlink::dialects::common::MavType::MAV_TYPE_GCS,
        autopilot: mavlink::dialects::common::MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: mavlink::dialects::common::MavModeFlag::empty(),
        system_status: mavlink::dialects::common::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}
