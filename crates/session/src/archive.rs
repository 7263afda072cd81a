//! A whole session as one tar archive, written file by file into any
//! writer, so a download streams it instead of holding the session (a scan
//! of raw frames is hundreds of megabytes) in memory.

use crate::error::SessionError;
use crate::store::Session;
use std::fs::File;
use std::io::{Read, Write};

/// Writes `session` to `out` as a tar archive (ustar/GNU, no compression:
/// the EXRs are compressed already): every file [`Session::files`] lists,
/// each under `<session id>/<name>`, so unpacking makes the session's
/// directory. Returns `out` once the archive's end is written.
///
/// Files are read as they stand when reached. Under its final name a file
/// is complete and only replaced whole, and the frame journal only grows:
/// each entry takes the length the file had when opened, so a scan still
/// recording leaves a consistent (if older) archive.
pub fn write_tar<W: Write>(session: &Session, out: W) -> Result<W, SessionError> {
    let root = session.id().to_string();
    let dir = session.dir();
    let written = |e| SessionError::io(dir, "write the session archive", e);
    let mut tar = tar::Builder::new(out);
    for name in session.files()? {
        let path = dir.join(&name);
        let file = File::open(&path).map_err(|e| SessionError::io(&path, "open", e))?;
        let meta = file
            .metadata()
            .map_err(|e| SessionError::io(&path, "stat", e))?;
        let mut header = tar::Header::new_gnu();
        header.set_entry_type(tar::EntryType::Regular);
        header.set_size(meta.len());
        header.set_mode(0o644);
        let mtime = meta
            .modified()
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok());
        header.set_mtime(mtime.map_or(0, |d| d.as_secs()));
        tar.append_data(&mut header, format!("{root}/{name}"), file.take(meta.len()))
            .map_err(written)?;
    }
    tar.into_inner().map_err(written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::manifest::{CameraRecord, ProjectorRecord, ReplayFrom, Rig, SessionKind};
    use crate::store::{SessionStart, SessionWriter};
    use scatterscan_types::frame::PixelFormat;
    use scatterscan_types::image::Rect;

    fn start() -> SessionStart {
        let rig = Rig {
            camera: CameraRecord {
                vendor: "sim".into(),
                model: "hw-sim".into(),
                serial: "0".into(),
                backend: "sim".into(),
                sensor_width: 64,
                sensor_height: 64,
                pixel_format: Some(PixelFormat::Mono { bits: 12 }),
                black_level: None,
            },
            projector: ProjectorRecord {
                output: "memory".into(),
                width: 64,
                height: 64,
            },
            pattern_region: Rect::new(0, 0, 64, 64),
            roi: Rect::new(0, 0, 8, 8),
            reported_roi: None,
            exposure_bracket_s: vec![0.01],
            gain: 1.0,
            plate_albedo: 0.99,
            pixel_pitch_mm: 0.1,
            projector_black_leakage: 0.0,
            sensor_model: serde_json::json!({}),
            software_version: "test".into(),
            projector_calibration: None,
        };
        SessionStart {
            id: "ref-archive".into(),
            kind: SessionKind::Reference,
            reference: None,
            created: chrono::Utc::now(),
            rig,
            plan: vec!["white".into()],
            plan_exposures: None,
            replay_from: ReplayFrom::Raw,
            label: None,
            capture: None,
            estimator: None,
            replayed_from: None,
            extra: serde_json::Map::new(),
        }
    }

    #[test]
    fn the_archive_holds_every_file_of_the_session_under_its_id() {
        let dir = tempfile::tempdir().unwrap();
        let writer = SessionWriter::create(dir.path(), start()).unwrap();
        writer
            .images()
            .write_file("results/preview/albedo.png", b"not really a png")
            .unwrap();
        let session = writer.session();
        let bytes = write_tar(session, Vec::new()).unwrap();

        let mut archive = tar::Archive::new(std::io::Cursor::new(bytes));
        let mut entries: Vec<(String, Vec<u8>)> = archive
            .entries()
            .unwrap()
            .map(|e| {
                let mut e = e.unwrap();
                let name = e.path().unwrap().display().to_string();
                let mut data = Vec::new();
                e.read_to_end(&mut data).unwrap();
                (name, data)
            })
            .collect();
        entries.sort();
        let mut want = session.files().unwrap();
        want.sort();
        let id = session.id();
        let names: Vec<String> = entries.iter().map(|(n, _)| n.clone()).collect();
        let want_names: Vec<String> = want.iter().map(|n| format!("{id}/{n}")).collect();
        assert_eq!(names, want_names);
        assert!(want.iter().any(|n| n == "manifest.json"), "{want:?}");
        for (name, data) in &entries {
            let rel = name.strip_prefix(&format!("{id}/")).unwrap();
            assert_eq!(
                data,
                &std::fs::read(session.dir().join(rel)).unwrap(),
                "{name}"
            );
        }
    }
}
