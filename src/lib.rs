//! piflow: optical-flow odometry for drones, a drop-in PX4Flow replacement.
//!
//! The data flow of one frame (see `docs/` and the README):
//! [`flow`] (motion fields from CME buffers and CPU sources) → [`motion`]
//! (undistortion, derotation, robust similarity fit) → [`odometry`]
//! (metric velocity, yaw, quality, position) → outputs ([`link`]).
//!
//! The estimation core (`flow`, `motion`, `odometry`, `sensors`) builds
//! without `std` (`--no-default-features`).
#![cfg_attr(not(feature = "std"), no_std)]

pub mod flow;
pub mod motion;
pub mod odometry;
pub mod sensors;
pub mod time;

#[cfg(feature = "std")]
pub mod camera;
#[cfg(feature = "std")]
pub mod dataset;
#[cfg(feature = "std")]
pub mod link;
#[cfg(feature = "std")]
pub mod params;
#[cfg(feature = "std")]
pub mod sim;
#[cfg(feature = "std")]
pub mod system;
/// The host tool's subcommands (its `eval` draws plots).
#[cfg(feature = "plot")]
pub mod tool;
