//! The daemon's integration tests, one binary: each runs the real
//! `scatterscan serve` (or the staged install of it) on the simulated rig
//! and drives it as its clients and its service manager do: over loopback
//! HTTP, with `scatterscan scan`, through a notify socket and a journal
//! socket.
//!
//! The tests share this process and run in parallel threads (two at a time
//! on the 2-core CI machines). One of them measures wall time against
//! itself: `api_under_load` compares a capture under load with the same
//! capture unloaded, and a sibling test starting or ending between the two
//! would be measured instead. So it runs alone: it holds [`alone`] for its
//! whole length, and every other test here holds [`beside_others`] (its
//! first line: `let _running = crate::beside_others();`), so `alone` waits
//! for the running ones to end and holds back the rest until it is done. A
//! test added here without it could run beside `api_under_load`.
//!
//! libtest starts the tests in the order of their names, and the binary
//! ends when its last test does; two module names are chosen for that
//! order. `api_under_load` sorts first, so it starts before any long test
//! has (at most the first test after it, seconds long, gets its read guard
//! before it) instead of waiting, its thread idle, for a long test
//! to end. `end_to_end` (the service's longest capture and fit, a
//! reference and a scan on a 64-pixel ROI with three exposures) sorts
//! soon after (only the console's browser tests come between: three of
//! seconds, then `console::workflow`'s scan from the page, about 25 s,
//! named to sort after them so that it is not the test that can take its
//! read guard before `api_under_load`, and `console_results`, the results
//! view with its own quick-rig scan, about half a minute), so the long
//! tests start early and the short ones fill the threads
//! at the end instead of one thread waiting for a long test that started
//! last.

// The guards below order whole tests; they protect no data. An async test
// holds one across its awaits on purpose, on its own thread and runtime.
#![allow(clippy::await_holding_lock)]

#[path = "../engine_support/mod.rs"]
mod engine_support;
#[path = "../service_support/mod.rs"]
mod service_support;
#[path = "../skip_support/mod.rs"]
mod skip_support;

mod api_under_load;
mod console;
mod console_results;
mod end_to_end;
mod exposures;
mod http_browser;
mod http_contract;
mod http_fuzz;
mod journald;
mod lab_setup;
mod memory_limit;
mod notify;
mod scan_cli;
mod service_control;
mod service_http;
mod service_resume;

use std::sync::{PoisonError, RwLock, RwLockReadGuard, RwLockWriteGuard};

/// Who runs: any number of tests beside each other, or one alone.
static RUNNING: RwLock<()> = RwLock::new(());

/// Held by a test that must have the machine to itself among this binary's
/// tests (`api_under_load`): waits until no other test runs, and keeps any
/// from starting until it is dropped.
pub fn alone() -> RwLockWriteGuard<'static, ()> {
    // A test that panicked while holding the lock has failed on its own;
    // it must not fail the others.
    RUNNING.write().unwrap_or_else(PoisonError::into_inner)
}

/// Held by every other test of this binary for its whole length.
pub fn beside_others() -> RwLockReadGuard<'static, ()> {
    RUNNING.read().unwrap_or_else(PoisonError::into_inner)
}
