//! piflow: optical-flow odometry for drones, a drop-in PX4Flow replacement.
//!
//! The modules form layers; a module only imports from layers below its own
//! (`tests/layers.rs` checks it):
//!
//! | layer | modules |
//! |---|---|
//! | estimation core (no_std) | [`estimation`]: flow fields, motion fit, odometry, the frame processor |
//! | drivers (no_std) | [`drivers`]: L3GD20H, HRLV-EZ4, SC16IS752 |
//! | platform (Linux) | [`platform`] (clock, tty, I2C/SPI/GPIO, files, real time, log) |
//! | parameters | [`params`] (the table, validation, the store) |
//! | services | [`sensors`] (reader threads), [`link`] (MAVLink), [`dataset`] (recordings) |
//! | video | [`camera`] (video backends) |
//! | simulation | `sim` (the simulated rig and chip models; feature `sim`, absent from the card's build) |
//! | application | [`app`] (the daemon) |
//! | entry points | [`system`] (PID 1), [`tool`] (host subcommands) |
//!
//! The estimation core and the drivers build without `std`
//! (`--no-default-features`).
#![cfg_attr(not(feature = "std"), no_std)]

// The CPU flow estimators allocate their frame buffers once, when they are
// created (`estimation::flow::luma`); nothing in the core allocates per frame.
extern crate alloc;

pub mod drivers;
pub mod estimation;

#[cfg(feature = "std")]
pub mod app;
#[cfg(feature = "std")]
pub mod camera;
#[cfg(feature = "std")]
pub mod dataset;
#[cfg(feature = "std")]
pub mod link;
#[cfg(feature = "std")]
pub mod params;
#[cfg(feature = "std")]
pub mod platform;
#[cfg(feature = "std")]
pub mod sensors;
#[cfg(feature = "sim")]
pub mod sim;
#[cfg(feature = "std")]
pub mod system;
/// The host tool's subcommands (its `eval` draws plots).
#[cfg(feature = "plot")]
pub mod tool;
