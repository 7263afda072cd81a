//! The measurement chain against hw-sim's ground truth, one binary: the
//! real `demo` end to end, direct/global separation, the fit margin, and
//! the adaptive exposures' HDR noise, each a full reference and material
//! scan on the simulated rig (virtual clock), all but the last followed by
//! the estimator.
//!
//! These are the suite's heaviest tests (a minute or more each in a test
//! build). They share this process and run in parallel threads, each on its
//! own rig in its own temporary directory; their bounds are on errors
//! against the truth, never on time, so running side by side only makes
//! each take longer.

#[path = "../engine_support/mod.rs"]
mod engine_support;

mod exposure_truth;
mod margin_capture;
mod pipeline_truth;
mod separation_truth;

/// Asserts that `session`'s first raw frame is stored uncompressed: the
/// physics tests store raw frames as they are (`capture.raw_compression =
/// "none"`), and this shows the setting reached the writer. `how` names
/// how the setting was given.
fn assert_raw_frames_uncompressed(session: &scatterscan::session::Session, how: &str) {
    let first = &session.journal()[0].file;
    let meta = exr::meta::MetaData::read_from_file(session.dir().join(first), false).unwrap();
    assert_eq!(
        meta.headers[0].compression,
        exr::compression::Compression::Uncompressed,
        "{first}: {how}"
    );
}
