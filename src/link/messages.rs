//! Building the outgoing MAVLink messages (DESIGN.md §4 wire conventions).

use mavlink::dialects::common::{
    MavAutopilot, MavDistanceSensor, MavMessage, MavModeFlag, MavParamType, MavProtocolCapability,
    MavSensorOrientation, MavSeverity, MavState, MavType, AUTOPILOT_VERSION_DATA,
    DISTANCE_SENSOR_DATA, HEARTBEAT_DATA, NAMED_VALUE_INT_DATA, OPTICAL_FLOW_DATA,
    OPTICAL_FLOW_RAD_DATA, PARAM_VALUE_DATA, STATUSTEXT_DATA,
};

use std::sync::atomic::{AtomicU16, Ordering};

use super::flow_window::FlowWindow;
use crate::estimation::time::Micros;
use crate::estimation::{RangeLimits, RangeSample};
use crate::params::{ParamKind, Params, COUNT, TABLE};

/// Parameter encoding advertised in AUTOPILOT_VERSION: values are C-cast to
/// float (an INT32 of 12 travels as 12.0).
pub const PARAM_ENCODING: MavProtocolCapability =
    MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST;

/// What the flow messages need besides the integrated window.
#[derive(Clone, Copy, Debug)]
pub struct FlowContext {
    /// Send time, CLOCK_MONOTONIC µs.
    pub now_us: Micros,
    /// sensor_id field.
    pub sensor_id: u8,
    /// Focal length along x and y (px), for the dpix fields of OPTICAL_FLOW.
    pub focal_px: [f32; 2],
    /// The newest range reading, if any.
    pub range: Option<RangeSample>,
    /// Age after which a range reading counts as lost (µs).
    pub range_timeout_us: Micros,
    /// Readings outside these are not distances (SONAR_MIN/MAX).
    pub range_limits: RangeLimits,
    /// Sensor temperature, if known.
    pub temperature_c: Option<f32>,
}

impl FlowContext {
    /// The range reading if it is fresh and within the sensor's limits.
    pub fn valid_range(&self) -> Option<RangeSample> {
        let r = self.range?;
        let age = self.now_us.saturating_sub(r.t_us);
        let in_limits = self.range_limits.accepts(r.distance_m);
        (age <= self.range_timeout_us && in_limits).then_some(r)
    }

    fn time_usec(&self, w: &FlowWindow) -> u64 {
        w.newest_frame_us.unwrap_or(self.now_us)
    }
}

/// OPTICAL_FLOW_RAD (PX4): uncompensated flow angles with the gyro angles
/// beside them; NaN gyro without gyro, distance −1 when unknown.
pub fn optical_flow_rad(w: &FlowWindow, ctx: &FlowContext) -> MavMessage {
    let gyro = w.gyro_rad.unwrap_or([f32::NAN; 3]);
    let range = ctx.valid_range();
    MavMessage::OPTICAL_FLOW_RAD(OPTICAL_FLOW_RAD_DATA {
        time_usec: ctx.time_usec(w),
        integration_time_us: w.integration_time_us,
        integrated_x: w.flow_rad[0],
        integrated_y: w.flow_rad[1],
        integrated_xgyro: gyro[0],
        integrated_ygyro: gyro[1],
        integrated_zgyro: gyro[2],
        time_delta_distance_us: range
            .map(|r| ctx.now_us.saturating_sub(r.t_us).min(u32::MAX as u64) as u32)
            .unwrap_or(0),
        distance: range.map(|r| r.distance_m).unwrap_or(-1.0),
        temperature: ctx
            .temperature_c
            .map(|c| (c * 100.0).clamp(i16::MIN as f32, i16::MAX as f32) as i16)
            .unwrap_or(0),
        sensor_id: ctx.sensor_id,
        quality: w.quality,
    })
}

/// The window's mean flow rate about x and y (rad/s); 0 without an
/// integrated frame.
pub fn flow_rate(w: &FlowWindow) -> [f32; 2] {
    let dt = w.integration_time_us as f32 * 1e-6;
    if dt > 0.0 {
        [w.flow_rad[0] / dt, w.flow_rad[1] / dt]
    } else {
        [0.0; 2]
    }
}

/// `flow_x/y` as the MAVLink spec defines them: the window's flow in
/// deci-pixels (angle × focal length × 10).
pub fn deci_pixels(w: &FlowWindow, ctx: &FlowContext) -> [i16; 2] {
    let dpix = |angle: f32, f: f32| (angle * f * 10.0).round().clamp(-32768.0, 32767.0) as i16;
    [
        dpix(w.flow_rad[0], ctx.focal_px[1]),
        dpix(w.flow_rad[1], ctx.focal_px[0]),
    ]
}

/// `flow_x/y` for ArduPilot's MAVLink flow driver as every 4.6 release has
/// it: it reads only these two fields and takes `flow_x × dt` as the flow
/// rate in rad/s, with `dt` the time between the arrivals of the messages.
/// So each message carries `rate / interval` counts, `interval` being the
/// time since the previous OPTICAL_FLOW. One count is `interval` rad/s
/// (0.05 rad/s at 20 Hz); the rounding residual is carried into the next
/// message, so the rate ArduPilot sees has no bias and its mean over `n`
/// messages is within `interval / n` of the truth. Saturation (beyond
/// ±32767 × interval rad/s) drops the residual.
#[derive(Clone, Copy, Debug, Default)]
pub struct ArduPilotFlow {
    /// Rate not yet delivered by the rounding (rad/s).
    carry: [f32; 2],
}

impl ArduPilotFlow {
    /// The counts that make ArduPilot see `rate` (rad/s) for a message
    /// sent `interval_s` after the previous one.
    pub fn counts(&mut self, rate: [f32; 2], interval_s: f32) -> [i16; 2] {
        let mut out = [0i16; 2];
        if interval_s.is_nan() || interval_s <= 0.0 {
            return out;
        }
        for ((o, carry), r) in out.iter_mut().zip(&mut self.carry).zip(rate) {
            let wanted = r + *carry;
            let n = (wanted / interval_s).round();
            if n.abs() > f32::from(i16::MAX) || !n.is_finite() {
                *o = n.clamp(-f32::from(i16::MAX), f32::from(i16::MAX)) as i16;
                *carry = 0.0;
            } else {
                *o = n as i16;
                *carry = wanted - n * interval_s;
            }
        }
        out
    }
}

/// OPTICAL_FLOW (ArduPilot): flow rates in the MAVLink 2 extension fields
/// (rad/s, same axes and signs as OPTICAL_FLOW_RAD), metric velocity in
/// `flow_comp_m_x/y` (0 without a range), and `flow_xy` in `flow_x/y`
/// ([`deci_pixels`] or [`ArduPilotFlow`]).
pub fn optical_flow(w: &FlowWindow, ctx: &FlowContext, flow_xy: [i16; 2]) -> MavMessage {
    let rate = flow_rate(w);
    MavMessage::OPTICAL_FLOW(OPTICAL_FLOW_DATA {
        time_usec: ctx.time_usec(w),
        flow_comp_m_x: w.velocity[0],
        flow_comp_m_y: w.velocity[1],
        ground_distance: ctx.valid_range().map(|r| r.distance_m).unwrap_or(-1.0),
        flow_x: flow_xy[0],
        flow_y: flow_xy[1],
        sensor_id: ctx.sensor_id,
        quality: w.quality,
        flow_rate_x: rate[0],
        flow_rate_y: rate[1],
    })
}

/// When DISTANCE_SENSOR goes out: once per new reading, so an autopilot
/// fuses every reading exactly once, and once when the range becomes
/// unknown (sent as invalid), then not again until a reading arrives. A
/// reading is new only if it is newer than the last one sent: when the
/// range vote falls back to an older reading (the newest voted out as an
/// outlier), nothing is sent again.
#[derive(Clone, Copy, Debug, Default)]
pub struct DistanceCadence {
    last_sent_us: Option<Micros>,
    unknown_sent: bool,
}

impl DistanceCadence {
    /// Whether to send DISTANCE_SENSOR now, for the valid reading `range`
    /// ([`FlowContext::valid_range`]).
    pub fn due(&mut self, range: Option<RangeSample>) -> bool {
        match range {
            Some(r) if self.last_sent_us.is_none_or(|last| r.t_us > last) => {
                self.last_sent_us = Some(r.t_us);
                self.unknown_sent = false;
                true
            }
            Some(_) => false,
            None => !std::mem::replace(&mut self.unknown_sent, true),
        }
    }
}

/// A distance in whole centimetres, as DISTANCE_SENSOR carries it.
fn centimetres(m: f32) -> u16 {
    (m * 100.0).round().clamp(0.0, f32::from(u16::MAX)) as u16
}

/// DISTANCE_SENSOR: downward ultrasound; a lost or out-of-range reading is
/// sent with signal_quality 1 ("invalid").
pub fn distance_sensor(ctx: &FlowContext) -> MavMessage {
    let range = ctx.valid_range();
    let (current, quality) = match range {
        Some(r) => (centimetres(r.distance_m), 100),
        None => (0, 1),
    };
    MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
        time_boot_ms: (range.map(|r| r.t_us).unwrap_or(ctx.now_us) / 1000) as u32,
        min_distance: centimetres(ctx.range_limits.min_m),
        max_distance: centimetres(ctx.range_limits.max_m),
        current_distance: current,
        mavtype: MavDistanceSensor::MAV_DISTANCE_SENSOR_ULTRASOUND,
        id: ctx.sensor_id,
        orientation: MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270,
        // 1 cm² variance: the HRLV-EZ4 resolves 1 mm and is specified to ~1 %.
        covariance: 1,
        horizontal_fov: 0.0,
        vertical_fov: 0.0,
        quaternion: [0.0; 4],
        signal_quality: quality,
    })
}

/// HEARTBEAT of an onboard sensor that is no autopilot.
pub fn heartbeat(healthy: bool) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: if healthy {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_CRITICAL
        },
        mavlink_version: 3,
    })
}

/// Longest text sent as STATUSTEXT (four chunks of 50 characters).
pub const STATUSTEXT_MAX: usize = 200;
const CHUNK: usize = 50;

static STATUSTEXT_ID: AtomicU16 = AtomicU16::new(1);

/// `text` as STATUSTEXT messages: one message if it fits in 50 bytes,
/// otherwise MAVLink 2 chunks sharing a non-zero `id` and numbered by
/// `chunk_seq`, the last one shorter than 50 bytes (an empty one if needed)
/// so that receivers see the end. Longer texts are cut at
/// [`STATUSTEXT_MAX`]; cuts fall on character boundaries.
pub fn statustext_chunks(
    severity: MavSeverity,
    text: &str,
) -> impl Iterator<Item = MavMessage> + '_ {
    let text = &text[..floor_char_boundary(text, STATUSTEXT_MAX)];
    let id = if text.len() <= CHUNK {
        0
    } else {
        match STATUSTEXT_ID.fetch_add(1, Ordering::Relaxed) {
            0 => STATUSTEXT_ID.fetch_add(1, Ordering::Relaxed),
            id => id,
        }
    };
    let mut rest = Some(text);
    let mut seq = 0u8;
    std::iter::from_fn(move || {
        let current = rest?;
        let end = floor_char_boundary(current, CHUNK);
        let (chunk, tail) = current.split_at(end);
        // A chunk of exactly 50 bytes needs a (possibly empty) successor.
        rest = (id != 0 && chunk.len() == CHUNK).then_some(tail);
        let m = MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity,
            text: chunk.into(),
            id,
            chunk_seq: seq,
        });
        seq = seq.wrapping_add(1);
        Some(m)
    })
}

/// The largest `i <= max` that is a character boundary of `s`.
fn floor_char_boundary(s: &str, max: usize) -> usize {
    let mut end = s.len().min(max);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    end
}

/// NAMED_VALUE_INT carrying one counter.
pub fn named_int(time_boot_ms: u32, name: &str, value: i64) -> MavMessage {
    MavMessage::NAMED_VALUE_INT(NAMED_VALUE_INT_DATA {
        time_boot_ms,
        value: value.clamp(i32::MIN as i64, i32::MAX as i64) as i32,
        name: name.into(),
    })
}

/// MAVLink type of a parameter on the wire.
pub fn param_type(kind: ParamKind) -> MavParamType {
    match kind {
        ParamKind::Int => MavParamType::MAV_PARAM_TYPE_INT32,
        ParamKind::Real => MavParamType::MAV_PARAM_TYPE_REAL32,
    }
}

/// PARAM_VALUE for the parameter at `index` (C-cast encoding).
pub fn param_value(params: &Params, index: usize) -> Option<MavMessage> {
    let def = TABLE.get(index)?;
    Some(MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
        param_value: params.value(index)? as f32,
        param_count: COUNT as u16,
        param_index: index as u16,
        param_id: def.name.into(),
        param_type: param_type(def.kind),
    }))
}

/// AUTOPILOT_VERSION: MAVLink 2, C-cast parameters, software version.
pub fn autopilot_version(sw_version: u32, uid: u64) -> MavMessage {
    MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
        capabilities: PARAM_ENCODING
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        uid,
        flight_sw_version: sw_version,
        middleware_sw_version: 0,
        os_sw_version: 0,
        board_version: 0,
        vendor_id: 0,
        product_id: 0,
        flight_custom_version: [0; 8],
        middleware_custom_version: [0; 8],
        os_custom_version: [0; 8],
        uid2: [0; 18],
    })
}

/// PROTOCOL_VERSION: MAVLink 2.0 only. (Deprecated in the common dialect
/// since 2025-11, still requested by ground stations in service.)
#[allow(deprecated)]
pub fn protocol_version() -> MavMessage {
    use mavlink::dialects::common::PROTOCOL_VERSION_DATA;
    MavMessage::PROTOCOL_VERSION(PROTOCOL_VERSION_DATA {
        version: 200,
        min_version: 200,
        max_version: 200,
        spec_version_hash: [0; 8],
        library_version_hash: [0; 8],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_reading_is_sent_once_and_a_loss_once() {
        let mut cadence = DistanceCadence::default();
        let reading = |t_us| RangeSample {
            t_us,
            distance_m: 1.0,
        };
        assert!(cadence.due(None), "unknown at start: said once");
        assert!(!cadence.due(None));
        assert!(cadence.due(Some(reading(100))));
        assert!(!cadence.due(Some(reading(100))), "the same reading again");
        assert!(cadence.due(Some(reading(200))));
        assert!(cadence.due(None), "lost: said once");
        assert!(!cadence.due(None));
        assert!(
            !cadence.due(Some(reading(200))),
            "never the same reading twice"
        );
        assert!(cadence.due(Some(reading(300))), "back with a new reading");
    }

    #[test]
    fn an_older_reading_voted_back_is_not_sent_again() {
        let mut cadence = DistanceCadence::default();
        let reading = |t_us| RangeSample {
            t_us,
            distance_m: 1.0,
        };
        assert!(cadence.due(Some(reading(100))));
        assert!(cadence.due(Some(reading(200))));
        // The reading at 300 was an outlier: the vote used the one at 200
        // or 100, both sent already.
        assert!(!cadence.due(Some(reading(200))));
        assert!(!cadence.due(Some(reading(100))));
        assert!(cadence.due(Some(reading(400))));
    }

    fn ctx(range: Option<RangeSample>) -> FlowContext {
        FlowContext {
            now_us: 10_000_000,
            sensor_id: 77,
            focal_px: [500.0, 500.0],
            range,
            range_timeout_us: 500_000,
            range_limits: RangeLimits::default(),
            temperature_c: Some(31.5),
        }
    }

    fn window() -> FlowWindow {
        FlowWindow {
            newest_frame_us: Some(9_990_000),
            integration_time_us: 50_000,
            flow_rad: [0.01, -0.02],
            gyro_rad: None,
            quality: 180,
            velocity: [0.4, 0.2],
            frames: 2,
            integrated_frames: 2,
        }
    }

    #[test]
    fn flow_rad_fields() {
        let r = RangeSample {
            t_us: 9_900_000,
            distance_m: 1.25,
        };
        let MavMessage::OPTICAL_FLOW_RAD(m) = optical_flow_rad(&window(), &ctx(Some(r))) else {
            panic!("wrong message");
        };
        assert_eq!(m.time_usec, 9_990_000);
        assert_eq!(m.integration_time_us, 50_000);
        assert_eq!(m.integrated_x, 0.01);
        assert!(m.integrated_xgyro.is_nan() && m.integrated_zgyro.is_nan());
        assert_eq!(m.distance, 1.25);
        assert_eq!(m.time_delta_distance_us, 100_000);
        assert_eq!(m.temperature, 3150);
        assert_eq!((m.sensor_id, m.quality), (77, 180));
    }

    #[test]
    fn stale_or_out_of_limits_range_is_unknown() {
        let stale = RangeSample {
            t_us: 1_000_000,
            distance_m: 1.0,
        };
        let MavMessage::OPTICAL_FLOW_RAD(m) = optical_flow_rad(&window(), &ctx(Some(stale))) else {
            panic!("wrong message");
        };
        assert_eq!(m.distance, -1.0);
        let far = RangeSample {
            t_us: 9_999_000,
            distance_m: 5.0,
        };
        let MavMessage::DISTANCE_SENSOR(d) = distance_sensor(&ctx(Some(far))) else {
            panic!("wrong message");
        };
        assert_eq!(d.signal_quality, 1);
        let MavMessage::OPTICAL_FLOW(f) = optical_flow(&window(), &ctx(None), [0; 2]) else {
            panic!("wrong message");
        };
        assert_eq!(f.ground_distance, -1.0);
    }

    #[test]
    fn optical_flow_rates() {
        let w = window();
        let dpix = deci_pixels(&w, &ctx(None));
        let MavMessage::OPTICAL_FLOW(f) = optical_flow(&w, &ctx(None), dpix) else {
            panic!("wrong message");
        };
        assert!((f.flow_rate_x - 0.2).abs() < 1e-6);
        assert!((f.flow_rate_y + 0.4).abs() < 1e-6);
        assert_eq!(f.flow_x, 50);
        assert_eq!(f.flow_y, -100);
        assert_eq!(f.flow_comp_m_x, 0.4);
    }

    /// What ArduPilot's 4.6 driver computes from one message: `flow_x × dt`.
    fn ardupilot_rate(counts: [i16; 2], dt: f32) -> [f32; 2] {
        counts.map(|c| f32::from(c) * dt)
    }

    #[test]
    fn ardupilot_counts_deliver_the_rate_without_bias() {
        let mut enc = ArduPilotFlow::default();
        let rate = [0.123, -0.0071];
        let dt = 0.05;
        let mut seen = [0.0f32; 2];
        let n = 400;
        for _ in 0..n {
            let r = ardupilot_rate(enc.counts(rate, dt), dt);
            for (s, v) in seen.iter_mut().zip(r) {
                *s += v;
            }
            assert!((r[0] - rate[0]).abs() <= dt, "within one count: {r:?}");
        }
        for (s, want) in seen.iter().zip(rate) {
            let mean = s / n as f32;
            assert!(
                (mean - want).abs() < dt / n as f32 * 2.0,
                "{mean} vs {want}"
            );
        }
    }

    #[test]
    fn ardupilot_counts_follow_the_message_interval() {
        let mut enc = ArduPilotFlow::default();
        // One and two frames at 30 fps: the same rate, twice the interval.
        assert_eq!(enc.counts([1.0, -2.0], 1.0 / 30.0), [30, -60]);
        assert_eq!(enc.counts([1.0, -2.0], 2.0 / 30.0), [15, -30]);
        assert_eq!(enc.counts([1.0, 1.0], 0.0), [0, 0], "no interval");
        assert_eq!(enc.counts([1e9, f32::NAN], 0.05), [i16::MAX, 0]);
        assert_eq!(
            enc.counts([0.0, 0.0], 0.05),
            [0, 0],
            "saturation leaves no carry"
        );
    }

    #[test]
    fn distance_sensor_fields() {
        let r = RangeSample {
            t_us: 9_950_000,
            distance_m: 0.46,
        };
        let MavMessage::DISTANCE_SENSOR(d) = distance_sensor(&ctx(Some(r))) else {
            panic!("wrong message");
        };
        assert_eq!(d.current_distance, 46);
        assert_eq!((d.min_distance, d.max_distance), (30, 500));
        assert_eq!(
            d.orientation,
            MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270
        );
        assert_eq!(d.mavtype, MavDistanceSensor::MAV_DISTANCE_SENSOR_ULTRASOUND);
        assert_eq!(d.signal_quality, 100);
        assert_eq!(d.time_boot_ms, 9_950);
    }

    fn texts(text: &str) -> Vec<(String, u16, u8)> {
        statustext_chunks(MavSeverity::MAV_SEVERITY_WARNING, text)
            .map(|m| match m {
                MavMessage::STATUSTEXT(s) => {
                    (s.text.to_str().unwrap().to_string(), s.id, s.chunk_seq)
                }
                _ => panic!("wrong message"),
            })
            .collect()
    }

    #[test]
    fn short_statustext_is_one_message() {
        assert_eq!(
            texts("camera lost"),
            vec![("camera lost".to_string(), 0, 0)]
        );
    }

    #[test]
    fn long_statustext_is_chunked_on_char_boundaries() {
        let long = "é".repeat(40); // 80 bytes
        let chunks = texts(&long);
        assert_eq!(chunks.len(), 2);
        assert_ne!(chunks[0].1, 0);
        assert_eq!(chunks[0].1, chunks[1].1);
        assert_eq!((chunks[0].2, chunks[1].2), (0, 1));
        assert_eq!(chunks[0].0.len(), 50);
        assert_eq!(format!("{}{}", chunks[0].0, chunks[1].0), long);
        let exact = "x".repeat(100);
        let chunks = texts(&exact);
        assert_eq!(chunks.len(), 3, "empty last chunk marks the end");
        assert_eq!(chunks[2].0, "");
        assert_eq!(texts(&"y".repeat(500)).len(), 5);
    }
}
