//! Everything that can go wrong reading or writing a session. Every variant
//! names the file (and where it applies the field, line or channel) at fault,
//! because the person reading the message is usually looking at a session
//! directory they built or copied by hand.

use std::io;
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("{path}: cannot {action}: {source}")]
    Io {
        path: PathBuf,
        action: &'static str,
        #[source]
        source: io::Error,
    },

    #[error(
        "{path}: disk full (ENOSPC) while writing it; nothing was written under that name \
         and the previous version, if any, is intact"
    )]
    NoSpace { path: PathBuf },

    #[error("{path}: missing ({what})")]
    Missing { path: PathBuf, what: String },

    /// Not JSON at all, or JSON of the wrong shape; `field` is the path to the
    /// offending value when serde could tell (e.g. `rig.exposure_bracket_s[2]`).
    #[error(
        "{path}: line {line}, column {column}{}: {message}",
        field_suffix(field)
    )]
    Json {
        path: PathBuf,
        line: usize,
        column: usize,
        field: Option<String>,
        message: String,
    },

    #[error("{path}: format_version {found} is not supported (this build reads 1, 2 and {supported}, and writes {supported})")]
    UnsupportedVersion {
        path: PathBuf,
        found: String,
        supported: u32,
    },

    /// Well-formed JSON whose value makes no sense (a negative exposure, a
    /// ROI outside the sensor, an id that does not match its directory).
    #[error("{path}: field `{field}`: {problem}")]
    Field {
        path: PathBuf,
        field: String,
        problem: String,
    },

    /// A frame journal line that parses but is inconsistent with the manifest.
    #[error("{path}: line {line}: field `{field}`: {problem}")]
    JournalField {
        path: PathBuf,
        line: usize,
        field: String,
        problem: String,
    },

    #[error("{path}: not a readable OpenEXR image: {message}")]
    Exr { path: PathBuf, message: String },

    #[error("{path}: image is {got_width}x{got_height} but {expected_from} says {want}")]
    SizeMismatch {
        path: PathBuf,
        got_width: usize,
        got_height: usize,
        want: String,
        expected_from: String,
    },

    #[error("{path}: channel `{channel}`: {problem}")]
    Channel {
        path: PathBuf,
        channel: String,
        problem: String,
    },

    #[error("{name:?} is not an acceptable {what}: {why}")]
    UnsafeName {
        name: String,
        what: &'static str,
        why: &'static str,
    },

    #[error("{path}: a session with this id already exists")]
    AlreadyExists { path: PathBuf },

    #[error("{path}: another process is writing this session (its lock is held)")]
    Locked { path: PathBuf },

    /// A request that does not fit the session (a pattern that is not in the
    /// plan, a frame whose size differs from the ROI, finishing as `running`).
    #[error("session {session}: {problem}")]
    Invalid { session: String, problem: String },
}

fn field_suffix(field: &Option<String>) -> String {
    match field {
        Some(f) if !f.is_empty() && f != "." => format!(", field `{f}`"),
        _ => String::new(),
    }
}

impl SessionError {
    /// Maps an I/O error on `path`, turning ENOSPC (and EDQUOT, the same
    /// thing for a user over quota) into [`SessionError::NoSpace`].
    pub(crate) fn io(path: impl Into<PathBuf>, action: &'static str, source: io::Error) -> Self {
        let path = path.into();
        if is_no_space(&source) {
            SessionError::NoSpace { path }
        } else {
            SessionError::Io {
                path,
                action,
                source,
            }
        }
    }

    pub(crate) fn field(
        path: impl Into<PathBuf>,
        field: impl Into<String>,
        problem: impl Into<String>,
    ) -> Self {
        SessionError::Field {
            path: path.into(),
            field: field.into(),
            problem: problem.into(),
        }
    }
}

fn is_no_space(e: &io::Error) -> bool {
    matches!(e.raw_os_error(), Some(code) if code == libc::ENOSPC || code == libc::EDQUOT)
        || e.kind() == io::ErrorKind::StorageFull
}

pub type Result<T, E = SessionError> = std::result::Result<T, E>;
