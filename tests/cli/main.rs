//! The offline commands and the session store, one binary: `patterns`,
//! `calibrate`, `render`, `export-sss` and `replay` run as the real binary
//! on files (hand-built sessions, or one recorded by a short-lived `serve`
//! first), the example configuration against the parser, and the session
//! store's files, crash recovery and path safety through the library.
//!
//! The tests share this process and run in parallel threads; none of them
//! compares wall times. What used to be process-wide is per test: every
//! test works in its own temporary directory, and the session store's
//! SIGKILL tests start this binary again on one test by its full name
//! (`session_store::NAME`), with the child's settings in the child's
//! environment only.

#[path = "../service_support/mod.rs"]
mod service_support;
#[path = "../skip_support/mod.rs"]
mod skip_support;

mod calibrate_cli;
mod example_config;
mod patterns_cli;
mod render_cli;
mod replay_errors;
mod replay_hand_built;
mod session_store;

use serde_json::Value;
use std::path::Path;

/// The JSON block after `marker` in docs/session-format.md (the example
/// manifests), as text and parsed.
pub fn doc_manifest(marker: &str) -> (String, Value) {
    let doc = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/docs/session-format.md"
    ))
    .unwrap();
    let at = doc
        .find(marker)
        .unwrap_or_else(|| panic!("docs/session-format.md has no {marker}"));
    let after = &doc[at + marker.len()..];
    let start = after.find("```json\n").unwrap() + "```json\n".len();
    let text = after[start..start + after[start..].find("```").unwrap()].to_string();
    let value = serde_json::from_str(&text).expect("the example manifest is JSON");
    (text, value)
}

/// Edit the JSON file at `path` in place, as a hand edit would.
pub fn edit_json(path: &Path, f: impl FnOnce(&mut Value)) {
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}
