//! Plain data shared by every scatterscan stage, below all of them in
//! `docs/architecture.md`'s layering: no I/O, no hardware, no async.

pub mod estimate;
pub mod frame;
pub mod image;
pub mod pattern;
pub mod projector_image;
