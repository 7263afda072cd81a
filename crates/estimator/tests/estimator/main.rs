//! The estimator's integration tests, one binary: it links only the
//! estimator, its shared types and hw-sim (the independent truth), never
//! the daemon's framework stack.

mod determinism;
mod errors;
mod export;
mod gradients;
mod recovery;
