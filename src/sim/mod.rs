//! The simulated rig: textured ground, trajectories, sensor models, CME emulator, ground truth.
