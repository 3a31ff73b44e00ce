//! Camera model, undistortion, gyro derotation and the robust similarity fit.
