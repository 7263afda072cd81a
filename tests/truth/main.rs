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

/// Asserts that `session`'s first raw frame and its HDR image are stored
/// uncompressed: the physics tests store images as they are
/// (`capture.raw_compression` and `capture.plane_compression` = "none"),
/// and this shows the settings reached the writers. `how` names how the
/// settings were given.
fn assert_stored_uncompressed(session: &scatterscan::session::Session, how: &str) {
    let raw = session.dir().join(&session.journal()[0].file);
    let hdr = std::fs::read_dir(session.dir().join("hdr"))
        .unwrap()
        .map(|entry| entry.unwrap().path())
        .min()
        .expect("an HDR image");
    for file in [raw, hdr] {
        let meta = exr::meta::MetaData::read_from_file(&file, false).unwrap();
        assert_eq!(
            meta.headers[0].compression,
            exr::compression::Compression::Uncompressed,
            "{}: {how}",
            file.display()
        );
    }
}
