//! Sessions on disk: creating one, recording frames and images into it,
//! ending and resuming runs, and opening one to read (replay, HTTP) or to
//! continue (resume after a crash).
//!
//! One process writes a session at a time: [`SessionWriter`] holds an
//! exclusive `flock` on the session's hidden `.lock` file, which the kernel
//! releases when the process dies, however it dies. Readers take no lock;
//! every file they can see under its final name is complete.

use super::atomic::{
    create_dir_durable, orphan_temps, remove_orphan_temps, sync_dir, write_atomic_durable,
};
use super::channels::{check_hdr, check_separated};
use super::error::{Result, SessionError};
use super::exr_io::{
    decode_planes, encode_planes, encode_raw, read_raw_file, PlaneCompression, Planes,
    RawCompression,
};
use super::journal::{
    check_record, parse_journal, FrameRecord, JournalWriter, ParsedJournal, TornTail, JOURNAL_FILE,
};
use super::manifest::{
    read_manifest, write_manifest, CaptureRecord, Manifest, ReplayFrom, Rig, Run, SessionKind,
    Status, FORMAT_VERSION, MANIFEST_FILE,
};
use super::names::{
    hdr_name, raw_frame_name, separated_name, validate_component, validate_relative_path,
};
use chrono::{DateTime, Utc};
use scatterscan_types::estimate::EstimatorParams;
use scatterscan_types::frame::{PixelFormat, RawFrame};
use scatterscan_types::image::Plane;
use std::collections::HashMap;
use std::fs::{self, File, OpenOptions};
use std::io;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

const LOCK_FILE: &str = ".lock";
/// Space held back so the stop record can still be written when captured
/// images fill the disk (a manifest is a few KB; 10 000 patterns ~300 KB).
const RESERVE_FILE: &str = ".reserve";
const RESERVE_BYTES: usize = 512 * 1024;
/// Subdirectories made at creation.
const SUBDIRS: [&str; 4] = ["raw", "hdr", "separated", "results"];
/// How deep temp-file scans and file listings go below the session root.
const MAX_SCAN_DEPTH: usize = 4;

/// What the per-frame writes survive. Every write is atomic either way; the
/// difference is the flushes (about 3 per frame), which cost milliseconds on
/// slow or virtual disks (see `docs/session-format.md` for measurements).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Durability {
    /// Flush image, directory and journal line before `record_frame`
    /// returns: a recorded frame survives a power cut.
    #[default]
    PowerLoss,
    /// No flushes: a recorded frame survives the process being killed (the
    /// kernel still holds the data), not a power cut or kernel crash. For
    /// simulated rigs and tests.
    ProcessCrash,
}

/// What a new session is.
#[derive(Clone, Debug, PartialEq)]
pub struct SessionStart {
    /// Directory name; see [`new_session_id`].
    pub id: String,
    pub kind: SessionKind,
    /// Reference session id; required for a material session.
    pub reference: Option<String>,
    pub created: DateTime<Utc>,
    pub rig: Rig,
    pub plan: Vec<String>,
    /// See [`Manifest::plan_exposures`].
    pub plan_exposures: Option<Vec<Vec<usize>>>,
    pub replay_from: ReplayFrom,
    pub label: Option<String>,
    pub capture: Option<CaptureRecord>,
    pub estimator: Option<EstimatorParams>,
    pub replayed_from: Option<String>,
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// One frame the plan calls for.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct PlannedFrame {
    pub pattern: String,
    pub exposure_index: usize,
}

/// What opening a session found left over from a crash.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Recovery {
    /// An incomplete last journal line, ignored (and cut off by a writer).
    pub torn_tail: Option<TornTail>,
    /// Temporary files of writes that never completed, ignored (and removed
    /// by a writer).
    pub orphan_temp_files: Vec<PathBuf>,
}

/// A new session id: `ref-` or `mat-`, the UTC time to the second and 8 hex
/// digits: 24 bits hashed from the clock's nanoseconds and the process id
/// (apart across processes), then a per-process counter byte (so 256
/// consecutive ids of one process always differ).
pub fn new_session_id(kind: SessionKind, at: DateTime<Utc>) -> String {
    static N: AtomicU64 = AtomicU64::new(0);
    let prefix = match kind {
        SessionKind::Reference => "ref",
        SessionKind::Material => "mat",
    };
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    let n = N.fetch_add(1, Ordering::Relaxed);
    let mut z = u64::from(nanos) ^ (u64::from(std::process::id()) << 32) ^ ((n >> 8) << 56);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    let suffix = ((z >> 40) << 8) | (n & 0xff);
    format!("{prefix}-{}-{suffix:08x}", at.format("%Y%m%dT%H%M%SZ"))
}

fn lock_exclusive(path: &Path) -> Result<File> {
    let file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(path)
        .map_err(|e| SessionError::io(path, "open lock file", e))?;
    // SAFETY: flock on a valid, owned descriptor; no memory is shared.
    let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if rc != 0 {
        let e = io::Error::last_os_error();
        return Err(if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
            SessionError::Locked {
                path: path.parent().unwrap_or(path).to_path_buf(),
            }
        } else {
            SessionError::io(path, "lock", e)
        });
    }
    Ok(file)
}

fn make_reserve(dir: &Path) -> Result<()> {
    let path = dir.join(RESERVE_FILE);
    if path
        .metadata()
        .is_ok_and(|m| m.len() >= RESERVE_BYTES as u64)
    {
        return Ok(());
    }
    let made = File::create(&path)
        .and_then(|mut f| std::io::Write::write_all(&mut f, &vec![0u8; RESERVE_BYTES]));
    if let Err(e) = made {
        let _ = fs::remove_file(&path);
        return Err(SessionError::io(&path, "write space reserve", e));
    }
    Ok(())
}

/// Writes the manifest; if the disk is full, gives up the reserve and tries
/// once more, so a scan that filled the disk can still record that it failed.
fn write_manifest_reserved(dir: &Path, manifest: &Manifest) -> Result<()> {
    match write_manifest(dir, manifest) {
        Err(SessionError::NoSpace { .. }) if dir.join(RESERVE_FILE).exists() => {
            let reserve = dir.join(RESERVE_FILE);
            fs::remove_file(&reserve).map_err(|e| SessionError::io(&reserve, "remove", e))?;
            tracing::warn!(dir = %dir.display(), "disk full: released the space reserve to write the manifest");
            write_manifest(dir, manifest)
        }
        other => other,
    }
}

/// Renames `from` to `to`, failing if `to` exists (even as an empty dir).
fn rename_no_replace(from: &Path, to: &Path) -> io::Result<()> {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    let c = |p: &Path| {
        CString::new(p.as_os_str().as_bytes())
            .map_err(|_| io::Error::from(io::ErrorKind::InvalidInput))
    };
    let (cf, ct) = (c(from)?, c(to)?);
    // SAFETY: both are valid NUL-terminated paths that outlive the call.
    let rc = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            cf.as_ptr(),
            libc::AT_FDCWD,
            ct.as_ptr(),
            libc::RENAME_NOREPLACE,
        )
    };
    if rc == 0 {
        return Ok(());
    }
    let e = io::Error::last_os_error();
    match e.raw_os_error() {
        // Filesystems without RENAME_NOREPLACE: check, then rename (a rename
        // onto a non-empty directory still fails).
        Some(libc::EINVAL) | Some(libc::ENOSYS) => {
            if to.exists() {
                Err(io::Error::from(io::ErrorKind::AlreadyExists))
            } else {
                fs::rename(from, to)
            }
        }
        _ => Err(e),
    }
}

fn walk_temps(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<()> {
    out.extend(orphan_temps(dir)?);
    if depth == 0 {
        return Ok(());
    }
    let Ok(entries) = fs::read_dir(dir) else {
        return Ok(());
    };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let visible = name.to_str().is_some_and(|n| !n.starts_with('.'));
        if visible && entry.file_type().is_ok_and(|t| t.is_dir()) {
            walk_temps(&entry.path(), depth - 1, out)?;
        }
    }
    Ok(())
}

/// Sizes a processed (HDR, separated) image may have: the ROI, or for a
/// Bayer sensor also half of it (one sample per 2x2 cell).
fn processed_sizes(rig: &Rig) -> Vec<(usize, usize)> {
    let (w, h) = (rig.roi.width, rig.roi.height);
    match rig.camera.pixel_format {
        Some(PixelFormat::Bayer { .. }) => vec![(w, h), (w / 2, h / 2)],
        Some(PixelFormat::Mono { .. }) | None => vec![(w, h)],
    }
}

/// The rig's raw pixel format; its absence is an error naming the manifest
/// (only sessions built from processed images may leave it out, and those
/// have no raw frames).
fn raw_format(dir: &Path, rig: &Rig) -> Result<PixelFormat> {
    rig.camera.pixel_format.ok_or_else(|| {
        SessionError::field(
            dir.join(MANIFEST_FILE),
            "rig.camera.pixel_format",
            "is missing; raw frames need it",
        )
    })
}

fn check_processed_size(path: &Path, rig: &Rig, w: usize, h: usize) -> Result<()> {
    let sizes = processed_sizes(rig);
    if sizes.contains(&(w, h)) {
        return Ok(());
    }
    let want: Vec<String> = sizes.iter().map(|(a, b)| format!("{a}x{b}")).collect();
    Err(SessionError::SizeMismatch {
        path: path.to_path_buf(),
        got_width: w,
        got_height: h,
        want: want.join(" or "),
        expected_from: format!("rig.roi in {MANIFEST_FILE}"),
    })
}

/// A session opened for reading.
#[derive(Clone, Debug)]
pub struct Session {
    dir: PathBuf,
    manifest: Manifest,
    records: Vec<FrameRecord>,
    /// (pattern, exposure index) -> index into `records`.
    by_frame: HashMap<(String, usize), usize>,
    recovery: Recovery,
    journal: ParsedJournal,
}

impl Session {
    /// Opens and checks the session in `dir`: the manifest, every journal
    /// line, and that every journalled frame's image exists. A torn last
    /// journal line and temporary files are reported in [`Session::recovery`]
    /// and otherwise ignored; nothing on disk is changed.
    pub fn open(dir: &Path) -> Result<Session> {
        let _span = tracing::debug_span!("session.open", dir = %dir.display()).entered();
        let manifest = read_manifest(dir)?;
        let journal_path = dir.join(JOURNAL_FILE);
        let bytes = match fs::read(&journal_path) {
            Ok(b) => b,
            Err(e)
                if e.kind() == io::ErrorKind::NotFound
                    && manifest.replay_from != ReplayFrom::Raw =>
            {
                Vec::new()
            }
            Err(e) if e.kind() == io::ErrorKind::NotFound => {
                return Err(SessionError::Missing {
                    path: journal_path,
                    what: "frame journal (required when replay_from is \"raw\")".into(),
                })
            }
            Err(e) => return Err(SessionError::io(&journal_path, "read", e)),
        };
        let journal = parse_journal(&journal_path, &bytes, &manifest)?;
        for (record, &line) in journal.records.iter().zip(&journal.lines) {
            let image = dir.join(&record.file);
            if !image.is_file() {
                return Err(SessionError::JournalField {
                    path: journal_path.clone(),
                    line,
                    field: "file".into(),
                    problem: format!("refers to missing image {}", image.display()),
                });
            }
        }
        let mut temps = Vec::new();
        walk_temps(dir, MAX_SCAN_DEPTH, &mut temps)?;
        let records = journal.records.clone();
        let by_frame = records
            .iter()
            .enumerate()
            .map(|(i, r)| ((r.pattern.clone(), r.exposure_index), i))
            .collect();
        Ok(Session {
            dir: dir.to_path_buf(),
            manifest,
            records,
            by_frame,
            recovery: Recovery {
                torn_tail: journal.torn.clone(),
                orphan_temp_files: temps,
            },
            journal,
        })
    }

    /// Opens session `id` (checked: it may come from an HTTP path) under `root`.
    pub fn open_in(root: &Path, id: &str) -> Result<Session> {
        validate_component(id, "session id")?;
        Session::open(&root.join(id))
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn id(&self) -> &str {
        &self.manifest.id
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    pub fn status(&self) -> &Status {
        &self.manifest.status
    }

    pub fn rig(&self) -> &Rig {
        &self.manifest.rig
    }

    /// Every journal record, in the order taken.
    pub fn journal(&self) -> &[FrameRecord] {
        &self.records
    }

    /// The record of one frame, if taken.
    pub fn frame(&self, pattern: &str, exposure_index: usize) -> Option<&FrameRecord> {
        self.by_frame
            .get(&(pattern.to_string(), exposure_index))
            .map(|&i| &self.records[i])
    }

    /// Every frame the plan calls for, in capture order: each pattern of the
    /// plan at each of its exposures.
    pub fn planned_frames(&self) -> Vec<PlannedFrame> {
        let m = &self.manifest;
        m.plan
            .iter()
            .enumerate()
            .flat_map(|(i, p)| {
                m.exposures_of(i).into_iter().map(move |k| PlannedFrame {
                    pattern: p.clone(),
                    exposure_index: k,
                })
            })
            .collect()
    }

    /// Seconds of exposure the capture's plan takes, the metering frames
    /// an adaptive plan was chosen from included
    /// (`capture.metering_exposure_s`).
    pub fn planned_exposure_s(&self) -> f64 {
        let m = &self.manifest;
        let frames: f64 = self
            .planned_frames()
            .iter()
            .filter_map(|f| m.rig.exposure_bracket_s.get(f.exposure_index))
            .sum();
        let metering = m.capture.as_ref().and_then(|c| c.metering_exposure_s);
        frames + metering.unwrap_or(0.0)
    }

    /// Planned frames with no record yet, in capture order: what a resume
    /// must capture.
    pub fn missing_frames(&self) -> Vec<PlannedFrame> {
        self.planned_frames()
            .into_iter()
            .filter(|f| self.frame(&f.pattern, f.exposure_index).is_none())
            .collect()
    }

    /// (recorded, planned): how many planned frames the journal holds, of
    /// how many.
    pub fn frame_counts(&self) -> (usize, usize) {
        let planned = self.planned_frames();
        let recorded = planned
            .iter()
            .filter(|f| self.frame(&f.pattern, f.exposure_index).is_some())
            .count();
        (recorded, planned.len())
    }

    pub fn recovery(&self) -> &Recovery {
        &self.recovery
    }

    /// True while some process holds the session's writer lock. A session
    /// whose status is `running` but has no live writer was cut short.
    pub fn writer_alive(&self) -> bool {
        let path = self.dir.join(LOCK_FILE);
        let Ok(file) = File::open(&path) else {
            return false;
        };
        // SAFETY: flock on a valid, owned descriptor.
        let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_SH | libc::LOCK_NB) };
        // Closing `file` drops the probe lock.
        rc != 0 && io::Error::last_os_error().raw_os_error() == Some(libc::EWOULDBLOCK)
    }

    /// Reads a journalled frame's image back, with the record's metadata.
    pub fn read_raw_frame(&self, record: &FrameRecord) -> Result<RawFrame> {
        let _span = tracing::trace_span!("session.read_raw_frame", pattern = %record.pattern, exposure = record.exposure_index).entered();
        let rig = &self.manifest.rig;
        let format = raw_format(&self.dir, rig)?;
        let path = self.dir.join(&record.file);
        let from = format!("rig.roi in {}", self.dir.join(MANIFEST_FILE).display());
        let pixels = read_raw_file(
            &path,
            (rig.roi.width, rig.roi.height),
            &from,
            format.max_value(),
        )?;
        Ok(RawFrame {
            width: rig.roi.width,
            height: rig.roi.height,
            format,
            pixels,
            meta: record.meta.clone(),
        })
    }

    /// Reads the recorded frame of `pattern` at `exposure_index`.
    pub fn read_raw(&self, pattern: &str, exposure_index: usize) -> Result<RawFrame> {
        let record = self.frame(pattern, exposure_index).ok_or_else(|| SessionError::Missing {
            path: self.dir.join(raw_frame_name(pattern, exposure_index)),
            what: format!("no frame of pattern {pattern:?} at exposure {exposure_index} in {JOURNAL_FILE}"),
        })?;
        self.read_raw_frame(record)
    }

    /// Absolute path of a file inside the session, for serving it: `name` is
    /// checked (no `..`, no absolute path, no hidden file), the file must be
    /// a regular file, and its real path (symlinks resolved) must lie inside
    /// the session directory.
    pub fn file_path(&self, name: &str) -> Result<PathBuf> {
        validate_relative_path(name)?;
        let path = self.dir.join(name);
        let missing = || SessionError::Missing {
            path: path.clone(),
            what: "file in session".into(),
        };
        let real = fs::canonicalize(&path).map_err(|_| missing())?;
        let root =
            fs::canonicalize(&self.dir).map_err(|e| SessionError::io(&self.dir, "resolve", e))?;
        if !real.starts_with(&root) {
            return Err(SessionError::UnsafeName {
                name: name.to_string(),
                what: "file name inside a session",
                why: "it resolves outside the session directory",
            });
        }
        if !real.is_file() {
            return Err(missing());
        }
        Ok(real)
    }

    /// Relative names of the session's visible regular files, sorted (what
    /// [`Session::file_path`] accepts).
    pub fn files(&self) -> Result<Vec<String>> {
        fn walk(dir: &Path, prefix: &str, depth: usize, out: &mut Vec<String>) -> Result<()> {
            let entries =
                fs::read_dir(dir).map_err(|e| SessionError::io(dir, "list directory", e))?;
            for entry in entries {
                let entry = entry.map_err(|e| SessionError::io(dir, "list directory", e))?;
                let Some(name) = entry.file_name().to_str().map(str::to_string) else {
                    continue;
                };
                if validate_component(&name, "file").is_err() {
                    continue;
                }
                let rel = format!("{prefix}{name}");
                let ty = entry
                    .file_type()
                    .map_err(|e| SessionError::io(entry.path(), "stat", e))?;
                if ty.is_file() {
                    out.push(rel);
                } else if ty.is_dir() && depth > 1 {
                    walk(&entry.path(), &format!("{rel}/"), depth - 1, out)?;
                }
            }
            Ok(())
        }
        let mut out = Vec::new();
        walk(&self.dir, "", MAX_SCAN_DEPTH, &mut out)?;
        out.sort();
        Ok(out)
    }

    /// Reads named f32 planes from `name` inside the session.
    pub fn read_planes(&self, name: &str) -> Result<Planes> {
        validate_relative_path(name)?;
        let path = self.dir.join(name);
        let bytes = read_existing(&path, "EXR image")?;
        decode_planes(&path, &bytes, None)
    }

    fn read_processed(&self, name: &str) -> Result<(PathBuf, Planes)> {
        let path = self.dir.join(name);
        let bytes = read_existing(&path, "EXR image")?;
        let planes = decode_planes(&path, &bytes, None)?;
        check_processed_size(&path, &self.manifest.rig, planes.width, planes.height)?;
        Ok((path, planes))
    }

    pub fn has_hdr(&self, pattern: &str) -> bool {
        hdr_exists(&self.dir, pattern)
    }

    /// Reads and checks `hdr/<pattern>.exr` (see `channels`).
    pub fn read_hdr(&self, pattern: &str) -> Result<Planes> {
        validate_component(pattern, "pattern id")?;
        let (path, planes) = self.read_processed(&hdr_name(pattern))?;
        check_hdr(&path, &planes, self.manifest.rig.exposure_bracket_s.len())?;
        Ok(planes)
    }

    pub fn has_separated(&self, estimation_pattern: &str) -> bool {
        validate_component(estimation_pattern, "pattern id").is_ok()
            && self.dir.join(separated_name(estimation_pattern)).is_file()
    }

    /// Reads and checks `separated/<estimation_pattern>.exr`.
    pub fn read_separated(&self, estimation_pattern: &str) -> Result<Planes> {
        validate_component(estimation_pattern, "pattern id")?;
        let (path, planes) = self.read_processed(&separated_name(estimation_pattern))?;
        check_separated(&path, &planes)?;
        Ok(planes)
    }

    /// Reads a JSON file inside the session (e.g. estimator results).
    pub fn read_json<T: serde::de::DeserializeOwned>(&self, name: &str) -> Result<T> {
        validate_relative_path(name)?;
        let path = self.dir.join(name);
        let bytes = read_existing(&path, "JSON file")?;
        let mut de = serde_json::Deserializer::from_slice(&bytes);
        serde_path_to_error::deserialize(&mut de).map_err(|e| {
            let field = e.path().to_string();
            super::manifest::json_error(&path, e.inner(), Some(field))
        })
    }
}

fn read_existing(path: &Path, what: &str) -> Result<Vec<u8>> {
    fs::read(path).map_err(|e| {
        if e.kind() == io::ErrorKind::NotFound {
            SessionError::Missing {
                path: path.to_path_buf(),
                what: what.to_string(),
            }
        } else {
            SessionError::io(path, "read", e)
        }
    })
}

/// Writes processed images and results into a session. Cheap to clone and
/// usable from any thread, so HDR merge and separation workers can store
/// their output while the capture thread records frames.
#[derive(Clone, Debug)]
pub struct ImageWriter {
    dir: PathBuf,
    rig: Rig,
    sync: bool,
    compression: PlaneCompression,
}

impl ImageWriter {
    fn write_bytes(&self, path: &Path, bytes: &[u8]) -> Result<()> {
        write_atomic_durable(path, self.sync, |f| std::io::Write::write_all(f, bytes))
    }

    fn ensure_parent(&self, path: &Path) -> Result<()> {
        match path.parent() {
            Some(p) => create_dir_durable(p),
            None => Ok(()),
        }
    }

    fn write_encoded(
        &self,
        name: &str,
        planes: &[(&str, &Plane<f32>)],
        processed: bool,
    ) -> Result<PathBuf> {
        validate_relative_path(name)?;
        let path = self.dir.join(name);
        if processed {
            if let Some((_, p)) = planes.first() {
                check_processed_size(&path, &self.rig, p.width, p.height)?;
            }
        }
        // The setting is for the images a capture makes, pattern by
        // pattern; results are written once, ZIP as always.
        let compression = if processed {
            self.compression
        } else {
            PlaneCompression::default()
        };
        let bytes = encode_planes(&path, planes, compression)?;
        self.ensure_parent(&path)?;
        self.write_bytes(&path, &bytes)?;
        Ok(path)
    }

    /// Writes `hdr/<pattern>.exr` after checking its channels (see
    /// `channels`: `Y` or `R,G,B`, optional `valid`, `count`, ...) and its
    /// size (the ROI; half of it also for Bayer). Returns the relative name.
    pub fn write_hdr(&self, pattern: &str, planes: &[(&str, &Plane<f32>)]) -> Result<String> {
        validate_component(pattern, "pattern id")?;
        let name = hdr_name(pattern);
        check_hdr(
            &self.dir.join(&name),
            planes,
            self.rig.exposure_bracket_s.len(),
        )?;
        self.write_encoded(&name, planes, true)?;
        Ok(name)
    }

    /// Writes `separated/<estimation_pattern>.exr` after checking it
    /// (`global.Y` or `global.R,G,B`, optional `direct.*`, `valid`).
    pub fn write_separated(
        &self,
        estimation_pattern: &str,
        planes: &[(&str, &Plane<f32>)],
    ) -> Result<String> {
        validate_component(estimation_pattern, "pattern id")?;
        let name = separated_name(estimation_pattern);
        check_separated(&self.dir.join(&name), planes)?;
        self.write_encoded(&name, planes, true)?;
        Ok(name)
    }

    /// Writes any named f32 planes to `name` (relative, e.g.
    /// `results/weights.exr`), creating its directory.
    pub fn write_planes(&self, name: &str, planes: &[(&str, &Plane<f32>)]) -> Result<()> {
        self.write_encoded(name, planes, false).map(|_| ())
    }

    /// Writes `bytes` to `name` (relative, e.g. `results/estimate.sss`),
    /// atomically, creating its directory.
    pub fn write_file(&self, name: &str, bytes: &[u8]) -> Result<()> {
        validate_relative_path(name)?;
        let path = self.dir.join(name);
        self.ensure_parent(&path)?;
        self.write_bytes(&path, bytes)
    }

    /// Writes a JSON document to `name` (relative), atomically.
    pub fn write_json<T: serde::Serialize>(&self, name: &str, value: &T) -> Result<()> {
        validate_relative_path(name)?;
        let path = self.dir.join(name);
        let mut bytes = serde_json::to_vec_pretty(value)
            .map_err(|e| super::manifest::json_error(&path, &e, None))?;
        bytes.push(b'\n');
        self.ensure_parent(&path)?;
        self.write_bytes(&path, &bytes)
    }
}

/// A session opened for writing by this process (holding its lock).
#[derive(Debug)]
pub struct SessionWriter {
    session: Session,
    journal: JournalWriter,
    images: ImageWriter,
    raw_compression: RawCompression,
    _lock: File,
}

impl SessionWriter {
    /// Creates `root/<start.id>` with its manifest (status `running`, one
    /// run started at `start.created`) and an empty journal. The directory
    /// is assembled under a hidden name and renamed into place, so a crash
    /// during creation leaves no half-made session.
    pub fn create(root: &Path, start: SessionStart) -> Result<SessionWriter> {
        let _span = tracing::info_span!("session.create", id = %start.id).entered();
        validate_component(&start.id, "session id")?;
        let manifest = Manifest {
            format_version: FORMAT_VERSION,
            id: start.id.clone(),
            kind: start.kind,
            reference: start.reference,
            created: start.created,
            finished: None,
            status: Status::Running,
            runs: vec![Run {
                started: start.created,
                ended: None,
                exit: None,
            }],
            replay_from: start.replay_from,
            rig: start.rig,
            plan: start.plan,
            plan_exposures: start.plan_exposures,
            label: start.label,
            capture: start.capture,
            estimator: start.estimator,
            replayed_from: start.replayed_from,
            extra: start.extra,
        };
        let final_dir = root.join(&start.id);
        manifest.validate(&final_dir.join(MANIFEST_FILE), None)?;
        create_dir_durable(root)?;
        if final_dir.exists() {
            return Err(SessionError::AlreadyExists { path: final_dir });
        }
        static N: AtomicU64 = AtomicU64::new(0);
        let staging = root.join(format!(
            ".{}.creating-{}-{}",
            start.id,
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        let built = (|| -> Result<File> {
            fs::create_dir(&staging)
                .map_err(|e| SessionError::io(&staging, "create directory", e))?;
            let lock = lock_exclusive(&staging.join(LOCK_FILE))?;
            for sub in SUBDIRS {
                let d = staging.join(sub);
                fs::create_dir(&d).map_err(|e| SessionError::io(&d, "create directory", e))?;
            }
            write_manifest(&staging, &manifest)?;
            make_reserve(&staging)?;
            let journal = staging.join(JOURNAL_FILE);
            File::create(&journal)
                .and_then(|f| f.sync_all())
                .map_err(|e| SessionError::io(&journal, "create", e))?;
            sync_dir(&staging)?;
            Ok(lock)
        })();
        let lock = match built {
            Ok(lock) => lock,
            Err(e) => {
                let _ = fs::remove_dir_all(&staging);
                return Err(e);
            }
        };
        if let Err(e) = rename_no_replace(&staging, &final_dir) {
            let _ = fs::remove_dir_all(&staging);
            return Err(
                if e.kind() == io::ErrorKind::AlreadyExists
                    || e.raw_os_error() == Some(libc::ENOTEMPTY)
                {
                    SessionError::AlreadyExists { path: final_dir }
                } else {
                    SessionError::io(&final_dir, "move into place", e)
                },
            );
        }
        sync_dir(root)?;
        let journal = JournalWriter::open(
            &final_dir.join(JOURNAL_FILE),
            &ParsedJournal {
                records: Vec::new(),
                lines: Vec::new(),
                good_len: 0,
                needs_newline: false,
                torn: None,
            },
        )?;
        let session = Session::open(&final_dir)?;
        Ok(SessionWriter {
            images: ImageWriter {
                dir: final_dir,
                rig: session.manifest.rig.clone(),
                sync: true,
                compression: PlaneCompression::default(),
            },
            session,
            journal,
            raw_compression: RawCompression::default(),
            _lock: lock,
        })
    }

    /// Opens an existing session to continue writing it (resume, or adding
    /// results): takes its lock (failing with [`SessionError::Locked`] if a
    /// live process holds it), cuts a torn last journal line and removes
    /// temporary files left by a killed writer. The status is not changed:
    /// call [`SessionWriter::start_run`] to capture again, or
    /// [`SessionWriter::finish`] to record how the last run ended.
    pub fn reopen(dir: &Path) -> Result<SessionWriter> {
        let _span = tracing::info_span!("session.reopen", dir = %dir.display()).entered();
        let lock = lock_exclusive(&dir.join(LOCK_FILE))?;
        let mut session = Session::open(dir)?;
        let journal = JournalWriter::open(&dir.join(JOURNAL_FILE), &session.journal)?;
        for temp in &session.recovery.orphan_temp_files {
            if let Some(parent) = temp.parent() {
                remove_orphan_temps(parent)?;
            }
        }
        if let Some(torn) = &session.recovery.torn_tail {
            tracing::warn!(session = %session.id(), dropped_bytes = torn.dropped_bytes, "dropped a torn last journal line");
        }
        session.journal.good_len = journal.len();
        session.journal.needs_newline = false;
        session.journal.torn = None;
        Ok(SessionWriter {
            images: ImageWriter {
                dir: dir.to_path_buf(),
                rig: session.manifest.rig.clone(),
                sync: true,
                compression: PlaneCompression::default(),
            },
            session,
            journal,
            raw_compression: RawCompression::default(),
            _lock: lock,
        })
    }

    pub fn session(&self) -> &Session {
        &self.session
    }

    /// Whether frames, images and journal lines written from now on are
    /// flushed to the disk (default [`Durability::PowerLoss`]). Manifest
    /// writes (start and end of runs) are always flushed.
    pub fn set_durability(&mut self, durability: Durability) {
        let sync = durability == Durability::PowerLoss;
        self.images.sync = sync;
        self.journal.sync = sync;
    }

    /// How raw frames written from now on are compressed (default
    /// [`RawCompression::Auto`]).
    pub fn set_raw_compression(&mut self, compression: RawCompression) {
        self.raw_compression = compression;
    }

    /// How the HDR and separated images written from now on are
    /// compressed, by this writer and the handles [`Self::images`] gives
    /// after the call (default [`PlaneCompression::Zip`]; results stay ZIP).
    pub fn set_plane_compression(&mut self, compression: PlaneCompression) {
        self.images.compression = compression;
    }

    /// A handle for writing HDR, separated and result images from other threads.
    pub fn images(&self) -> ImageWriter {
        self.images.clone()
    }

    /// Starts a new run (a resume): the status becomes `running`. If the
    /// previous run never recorded its end (the process died), it is closed
    /// as interrupted with an unknown end time.
    pub fn start_run(&mut self, at: DateTime<Utc>) -> Result<()> {
        let m = &mut self.session.manifest;
        let mut next = m.clone();
        if let Some(last) = next.runs.last_mut() {
            if last.exit.is_none() {
                last.exit = Some(Status::Interrupted {
                    reason: "the process ended without recording how the run ended".into(),
                });
            }
        }
        next.runs.push(Run {
            started: at,
            ended: None,
            exit: None,
        });
        next.status = Status::Running;
        next.finished = None;
        write_manifest_reserved(&self.session.dir, &next)?;
        // A run needs its reserve back (an earlier one may have used it).
        if let Err(e) = make_reserve(&self.session.dir) {
            tracing::warn!(error = %e, "could not restore the space reserve");
        }
        *m = next;
        Ok(())
    }

    /// Records how the current run ended (any status but `running`; the
    /// session must be running). A
    /// session can be `completed` only when every planned frame is recorded
    /// (or, when it replays from HDR or separated images, always).
    pub fn finish(&mut self, status: Status, at: DateTime<Utc>) -> Result<()> {
        let _span = tracing::info_span!("session.finish", id = %self.session.id()).entered();
        if status.is_running() {
            return Err(SessionError::Invalid {
                session: self.session.id().to_string(),
                problem: "finish needs a final status, not running".into(),
            });
        }
        if !self.session.manifest.status.is_running() {
            return Err(SessionError::Invalid {
                session: self.session.id().to_string(),
                problem: format!(
                    "the session already ended as {:?}; start a run before finishing again",
                    self.session.manifest.status
                ),
            });
        }
        if status == Status::Completed && self.session.manifest.replay_from == ReplayFrom::Raw {
            let missing = self.session.missing_frames();
            if let Some(first) = missing.first() {
                return Err(SessionError::Invalid {
                    session: self.session.id().to_string(),
                    problem: format!(
                        "cannot mark completed: {} planned frames are missing, the first is {:?} at exposure {}",
                        missing.len(),
                        first.pattern,
                        first.exposure_index
                    ),
                });
            }
        }
        let mut next = self.session.manifest.clone();
        if next.runs.is_empty() {
            next.runs.push(Run {
                started: next.created,
                ended: None,
                exit: None,
            });
        }
        if let Some(last) = next.runs.last_mut() {
            last.ended = Some(at);
            last.exit = Some(status.clone());
        }
        next.finished = Some(at);
        next.status = status;
        write_manifest_reserved(&self.session.dir, &next)?;
        self.session.manifest = next;
        Ok(())
    }

    /// Stores one frame: its image `raw/<pattern>.e<k>.exr` (atomically),
    /// then its journal line (flushed). Returns the record. A frame is
    /// recorded once; recording it again is refused (an image left by a
    /// write whose journal line was lost to a crash is simply replaced).
    pub fn record_frame(
        &mut self,
        pattern: &str,
        exposure_index: usize,
        frame: &RawFrame,
    ) -> Result<&FrameRecord> {
        let _span = tracing::debug_span!(
            "session.record_frame",
            pattern,
            exposure = exposure_index,
            frame_id = frame.meta.frame_id
        )
        .entered();
        let s = &self.session;
        let invalid = |problem: String| SessionError::Invalid {
            session: s.id().to_string(),
            problem,
        };
        let rig = &s.manifest.rig;
        if !s.manifest.status.is_running() {
            return Err(invalid(format!(
                "frames can only be recorded while running; status is {:?}",
                s.manifest.status
            )));
        }
        if s.manifest.plan_index(pattern).is_none() {
            return Err(invalid(format!("pattern {pattern:?} is not in the plan")));
        }
        if exposure_index >= rig.exposure_bracket_s.len() {
            return Err(invalid(format!(
                "exposure index {exposure_index} is out of range: the bracket has {}",
                rig.exposure_bracket_s.len()
            )));
        }
        if s.frame(pattern, exposure_index).is_some() {
            return Err(invalid(format!(
                "pattern {pattern:?} at exposure {exposure_index} is already recorded"
            )));
        }
        if (frame.width, frame.height) != (rig.roi.width, rig.roi.height)
            || frame.pixels.len() != frame.width * frame.height
        {
            return Err(invalid(format!(
                "frame is {}x{} with {} samples but the ROI is {}x{}",
                frame.width,
                frame.height,
                frame.pixels.len(),
                rig.roi.width,
                rig.roi.height
            )));
        }
        if Some(frame.format) != rig.camera.pixel_format {
            return Err(invalid(format!(
                "frame format {:?} differs from the rig's {:?}",
                frame.format, rig.camera.pixel_format
            )));
        }
        let max = frame.format.max_value();
        if let Some(i) = frame.pixels.iter().position(|&v| v > max) {
            return Err(invalid(format!(
                "sample {} at x={}, y={} exceeds the {}-bit maximum {max}",
                frame.pixels[i],
                i % frame.width,
                i / frame.width,
                frame.format.bits()
            )));
        }
        let file = raw_frame_name(pattern, exposure_index);
        let record = FrameRecord {
            seq: s.records.len() as u64,
            run: s.manifest.runs.len().saturating_sub(1) as u32,
            pattern: pattern.to_string(),
            exposure_index,
            file: file.clone(),
            meta: frame.meta.clone(),
        };
        let journal_path = s.dir.join(JOURNAL_FILE);
        check_record(
            &journal_path,
            s.journal.lines.last().map_or(1, |l| l + 1),
            s.records.len(),
            &record,
            &s.manifest,
        )?;
        let path = s.dir.join(&file);
        let bytes = encode_raw(
            &path,
            frame.width,
            frame.height,
            &frame.pixels,
            self.raw_compression,
        )?;
        write_atomic_durable(&path, self.images.sync, |f| {
            std::io::Write::write_all(f, &bytes)
        })?;
        self.journal.append(&record)?;
        let s = &mut self.session;
        let line = s.journal.lines.last().map_or(1, |l| l + 1);
        s.journal.lines.push(line);
        s.by_frame
            .insert((record.pattern.clone(), exposure_index), s.records.len());
        s.records.push(record);
        Ok(&s.records[s.records.len() - 1])
    }

    pub fn write_hdr(&self, pattern: &str, planes: &[(&str, &Plane<f32>)]) -> Result<String> {
        self.images.write_hdr(pattern, planes)
    }

    pub fn write_separated(
        &self,
        estimation_pattern: &str,
        planes: &[(&str, &Plane<f32>)],
    ) -> Result<String> {
        self.images.write_separated(estimation_pattern, planes)
    }

    pub fn write_planes(&self, name: &str, planes: &[(&str, &Plane<f32>)]) -> Result<()> {
        self.images.write_planes(name, planes)
    }

    pub fn write_json<T: serde::Serialize>(&self, name: &str, value: &T) -> Result<()> {
        self.images.write_json(name, value)
    }
}

/// Whether the session in `dir` holds `hdr/<pattern>.exr`.
fn hdr_exists(dir: &Path, pattern: &str) -> bool {
    validate_component(pattern, "pattern id").is_ok() && dir.join(hdr_name(pattern)).is_file()
}

/// A session found by [`list_sessions`].
#[derive(Clone, Debug, PartialEq)]
pub struct SessionSummary {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

impl SessionSummary {
    /// [`Session::has_hdr`], without opening the session.
    pub fn has_hdr(&self, pattern: &str) -> bool {
        hdr_exists(&self.dir, pattern)
    }
}

/// Everything under a sessions directory.
#[derive(Debug, Default)]
pub struct SessionList {
    /// Sorted by creation time, then id.
    pub sessions: Vec<SessionSummary>,
    /// Directories whose manifest could not be read, with the reason.
    pub unreadable: Vec<(PathBuf, SessionError)>,
}

/// Lists the sessions directly under `root` (reading manifests only).
/// Hidden entries (sessions being created) are skipped; a missing `root` is
/// an empty list.
pub fn list_sessions(root: &Path) -> Result<SessionList> {
    let mut list = SessionList::default();
    let entries = match fs::read_dir(root) {
        Ok(e) => e,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(list),
        Err(e) => return Err(SessionError::io(root, "list directory", e)),
    };
    for entry in entries {
        let entry = entry.map_err(|e| SessionError::io(root, "list directory", e))?;
        let Some(name) = entry.file_name().to_str().map(str::to_string) else {
            continue;
        };
        if validate_component(&name, "session id").is_err()
            || !entry.file_type().is_ok_and(|t| t.is_dir())
        {
            continue;
        }
        let dir = entry.path();
        match read_manifest(&dir) {
            Ok(manifest) => list.sessions.push(SessionSummary { dir, manifest }),
            Err(e) => list.unreadable.push((dir, e)),
        }
    }
    list.sessions.sort_by(|a, b| {
        (a.manifest.created, &a.manifest.id).cmp(&(b.manifest.created, &b.manifest.id))
    });
    list.unreadable.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(list)
}

/// For a daemon starting up: marks every session under `root` whose status
/// is `running` but that no live process is writing as
/// `interrupted { reason }`, so it shows as resumable. Returns their ids.
/// A session that cannot be reopened (corrupt files) is left as it is and
/// logged; opening it reports the fault.
pub fn interrupt_orphaned_runs(
    root: &Path,
    reason: &str,
    at: DateTime<Utc>,
) -> Result<Vec<String>> {
    let mut marked = Vec::new();
    for summary in list_sessions(root)?.sessions {
        if !summary.manifest.status.is_running() {
            continue;
        }
        let mut writer = match SessionWriter::reopen(&summary.dir) {
            Ok(w) => w,
            Err(SessionError::Locked { .. }) => continue,
            Err(e) => {
                tracing::warn!(session = %summary.manifest.id, error = %e, "cannot mark an orphaned run as interrupted");
                continue;
            }
        };
        // The real end is unknown; `at` is when the interruption was noticed
        // (not earlier than the run's start, whatever the clocks say).
        let started = summary.manifest.runs.last().map(|r| r.started);
        let ended = at.max(summary.manifest.created).max(started.unwrap_or(at));
        writer.finish(
            Status::Interrupted {
                reason: reason.to_string(),
            },
            ended,
        )?;
        marked.push(summary.manifest.id);
    }
    Ok(marked)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn session_ids_are_valid_names_and_distinct_within_a_second() {
        let at = DateTime::parse_from_rfc3339("2025-03-04T05:06:07Z")
            .unwrap()
            .with_timezone(&Utc);
        let ids: std::collections::HashSet<String> = (0..200)
            .map(|_| new_session_id(SessionKind::Material, at))
            .collect();
        assert_eq!(ids.len(), 200);
        for id in &ids {
            validate_component(id, "session id").unwrap();
            assert!(id.starts_with("mat-20250304T050607Z-"), "{id}");
        }
        assert!(new_session_id(SessionKind::Reference, at).starts_with("ref-"));
    }
}
