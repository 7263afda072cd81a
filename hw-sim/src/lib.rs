//! hw-sim: a simulated projector-camera rig for scatterscan's tests and demo.
//!
//! It models the physics (scene, optics, sensor, clock, faults) and knows
//! nothing of scatterscan; scatterscan adapts it behind its own camera and
//! projector abstractions.

pub mod synthetic;
