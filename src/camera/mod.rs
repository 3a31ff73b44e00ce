//! Frame sources for the daemon: simulated rig, dataset replay, MMAL, V4L2.
