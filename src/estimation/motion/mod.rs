//! Camera model, undistortion, gyro derotation and the robust similarity fit.
//!
//! Data flow: raw pixels → [`camera`] (normalized ideal coordinates) →
//! [`gyro`] (derotation of the previous-frame points by the roll/pitch part
//! of the interval rotation) → [`ransac`] fit of a [`similarity`] transform
//! previous → current.

pub mod camera;
pub mod gyro;
pub mod ransac;
pub mod similarity;

pub use camera::{CameraModel, Distortion, Intrinsics};
pub use gyro::{Derotation, IntervalRotation};
pub use ransac::{Fit, Ransac, RansacConfig};
pub use similarity::Similarity;
