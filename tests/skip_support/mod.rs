//! Skipping a test whose prerequisite this machine lacks, where that is
//! allowed: never under CI (`CI` set, as CI services and `.ci/run` set it).
//! There a missing prerequisite is a broken machine, and a skip would let
//! the suite pass without checking what it claims to.

/// Whether a missing prerequisite fails the test.
fn under_ci() -> bool {
    std::env::var_os("CI").is_some_and(|v| !v.is_empty())
}

/// Say why `what` is not checked here; under CI, fail saying it.
pub fn skip(what: &str, why: &str) {
    if under_ci() {
        panic!("{what}: {why}; under CI (`CI` is set) this is a failure, not a skip (scripts/install-deps.sh installs every prerequisite)");
    }
    eprintln!("SKIPPED: {what}: {why}");
}
