//! MAVLink: message building, parameter service, commands, transports.
//!
//! Data flow: estimates → [`flow_window`] (integration over one output
//! period) → [`messages`] → [`hub`] (per-link queues and threads) →
//! [`transport`] (UDP, serial). Requests come back through the hub to the
//! [`service`] (parameter protocol, commands), which persists through
//! [`saver`]. [`daemon`] ties it together
//! with the frame source; [`config`] resolves what it runs with; [`client`]
//! is the small ground station of `piflow param`.

pub mod client;
pub mod config;
pub mod daemon;
pub mod flow_window;
pub mod hub;
pub mod messages;
pub mod saver;
pub mod service;
pub mod transport;

pub use config::{ConfigFile, DaemonConfig, Overrides};
pub use daemon::{run_daemon, run_with_source, Exit};
