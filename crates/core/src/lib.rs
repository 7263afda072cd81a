//! scatterscan: structured-light acquisition and separable-kernel estimation
//! of heterogeneous subsurface scattering. This is the daemon's library;
//! the `scatterscan` binary (the root crate) parses the command line over
//! it. See `docs/architecture.md`.

pub mod alignment;
pub mod authority;
pub mod camera;
pub mod clock;
pub mod config;
pub mod engine;
pub mod exposure_plan;
pub mod hdr;
pub mod http;
pub mod light;
pub mod live;
pub mod metrics;
pub mod notify;
pub mod patterns;
pub mod preview;
pub mod projector;
pub mod rig;
pub mod separation;
pub mod truth;

// The pure parts and the session format live in crates of their own (the
// layering is a Cargo fact); these re-exports keep one path for them across
// the daemon.
pub use scatterscan_estimator as estimator;
pub use scatterscan_session as session;
pub use scatterscan_types::{frame, image};
