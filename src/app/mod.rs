//! The daemon: configuration resolution ([`config`]), the frame sources
//! ([`source`]), the real sensors seen by the frame loop ([`inputs`]) and
//! the main loop that ties them to the MAVLink link ([`daemon`]), and the
//! frame-synchronous flow output ([`output`]), and the recording of what
//! the sensors produced ([`record`]).

pub mod config;
pub mod daemon;
pub mod inputs;
pub mod output;
pub mod record;
pub mod settings;
pub mod source;

pub use config::{ConfigFile, DaemonConfig, Overrides};
pub use daemon::{run_daemon, run_with_source, Exit};
