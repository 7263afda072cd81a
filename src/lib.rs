//! scatterscan: structured-light acquisition and separable-kernel estimation
//! of heterogeneous subsurface scattering. See `docs/architecture.md`.

pub mod camera;
pub mod cli;
pub mod clock;
pub mod config;
pub mod engine;
pub mod hdr;
pub mod http;
pub mod light;
pub mod metrics;
pub mod notify;
pub mod patterns;
pub mod projector;
pub mod rig;
pub mod separation;
pub mod session;
pub mod truth;

// The pure parts live in crates of their own (the layering is a Cargo
// fact); these re-exports keep one path for them across the daemon.
pub use scatterscan_estimator as estimator;
pub use scatterscan_types::image;
