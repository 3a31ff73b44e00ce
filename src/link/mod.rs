//! MAVLink: message building, parameter service, commands, transports.
//!
//! Data flow: estimates → [`flow_window`] (integration over one output
//! period) → [`messages`] → [`hub`] (per-link queues and threads) →
//! [`transport`] (UDP, serial). Requests come back through the hub to the
//! [`service`] (parameter protocol, commands), which persists through
//! [`saver`]. Every STATUSTEXT passes the hub's one rate limit
//! ([`statustext`]). [`client`] is the small ground station of `piflow param`.

pub mod client;
pub mod flow_window;
pub mod hub;
pub mod messages;
pub mod saver;
pub mod service;
pub mod statustext;
pub mod transport;
