//! scatterscan: structured-light acquisition and separable-kernel estimation
//! of heterogeneous subsurface scattering. See `docs/architecture.md`.

pub mod camera;
pub mod cli;
pub mod clock;
pub mod config;
pub mod engine;
pub mod estimator;
pub mod hdr;
pub mod http;
pub mod image;
pub mod metrics;
pub mod notify;
pub mod patterns;
pub mod projector;
pub mod rig;
pub mod separation;
pub mod session;
