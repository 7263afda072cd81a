//! hw-sim: a simulated projector-camera rig for scatterscan's tests and demo.
//!
//! It models the physics (scene, optics, sensor, clock, faults) and knows
//! nothing of scatterscan; scatterscan adapts it behind its own camera and
//! projector abstractions.

pub mod clock;
mod convolution;
pub mod faults;
pub mod geometry;
pub mod optics;
pub mod raster;
pub mod rig;
pub mod scene;
pub mod sensor;
pub mod synthetic;

pub use clock::SimClock;
pub use faults::{FaultPlan, FrameSelect};
pub use geometry::{Homography, Rect};
pub use raster::{GreyRaster, ProjectorView};
pub use rig::{BufferStatus, Frame, Rig, RigConfig, RigError, SceneTruth, Truth};
pub use scene::Target;
pub use sensor::{Cfa, SensorConfig, SensorSettings};
