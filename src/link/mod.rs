//! MAVLink: message building, parameter service, commands, transports.
//!
//! Data flow: estimates → [`flow_window`] (integration over one output
//! period) → [`messages`] → [`hub`] (per-link queues and threads) →
//! [`transport`] (UDP, serial). What goes out depends on the [`autopilot`]
//! heard. Requests come back through [`frame`] (frame boundaries and CRC),
//! [`signing`] and [`peers`] (who is served on `udpin`) to the [`service`]
//! (parameter protocol, commands; [`raw`] for command ids the dialect
//! lacks), which persists through [`saver`]. Every STATUSTEXT passes the
//! hub's one rate limit ([`statustext`]). [`client`] is the small ground
//! station of `piflow param`.

pub mod autopilot;
pub mod client;
pub mod flow_window;
pub mod frame;
pub mod hub;
pub mod messages;
pub mod peers;
pub mod raw;
pub mod saver;
pub mod service;
pub mod signing;
pub mod statustext;
pub mod transport;
