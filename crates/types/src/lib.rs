//! Plain data shared by every scatterscan stage, below all of them in
//! `docs/architecture.md`'s layering: it depends on nothing but serde.

pub mod image;
