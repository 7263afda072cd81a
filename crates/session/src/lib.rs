//! The session store: a session is one directory holding everything a scan
//! took and made, readable by replay and by other tools. Format reference:
//! `docs/session-format.md`.
//!
//! - `manifest`: `manifest.json`, the versioned start and stop record (rig,
//!   plan, runs, status).
//! - `journal`: `frames.jsonl`, one flushed line per frame as it is taken.
//! - `exr_io`: OpenEXR coding of raw frames (lossless `U32`) and named f32
//!   planes.
//! - `channels`: channel names of HDR and separated images and their checks.
//! - `atomic`: crash-safe file replacement (temp, fsync, rename, fsync dir).
//! - `names`: names from outside that become paths, checked.
//! - `store`: [`Session`] (read), [`SessionWriter`] (create, record, finish,
//!   resume), [`ImageWriter`], listing.
//! - `archive`: a whole session as one tar archive, written as it is read.
//!
//! This module does storage only: no image math, no async.

pub mod archive;
pub mod atomic;
pub mod channels;
pub mod error;
pub mod exr_io;
pub mod journal;
pub mod manifest;
pub mod names;
pub mod store;

pub use error::SessionError;
pub use exr_io::{
    read_planes_file, write_planes_file, PlaneCompression, Planes, RawCompression, EXR_MAGIC,
};
pub use journal::{FrameRecord, TornTail, JOURNAL_FILE};
pub use manifest::{
    BracketMode, CameraRecord, CaptureRecord, Manifest, ProjectorRecord, ReplayFrom, Rig, Run,
    SessionKind, Status, FORMAT_VERSION, FORMAT_VERSION_1, FORMAT_VERSION_2, MANIFEST_FILE,
};
pub use names::{validate_component, validate_relative_path};
pub use store::{
    interrupt_orphaned_runs, list_sessions, new_session_id, Durability, ImageWriter, PlannedFrame,
    Recovery, Session, SessionList, SessionStart, SessionSummary, SessionWriter,
};
