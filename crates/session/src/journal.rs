//! The frame journal (`frames.jsonl`): one JSON object per line, one line per
//! frame, appended and flushed (fdatasync) as each frame is stored, after its
//! image is safely in place. Appending a ~400-byte line costs one small
//! write and one flush, where rewriting a manifest holding all frames would
//! grow to ~300 KB per frame by the end of an 800-frame scan.
//!
//! A crash can leave only the line being appended incomplete. On open the
//! bytes after the last newline are kept if they parse as a whole record (a
//! hand-written file may lack the final newline), and otherwise dropped as a
//! torn tail; a writer truncates them away before appending. A bad line
//! anywhere before that is corruption and an error naming its line.

use super::error::{Result, SessionError};
use super::manifest::{json_error, json_message, Manifest};
use super::names::raw_frame_name;
use scatterscan_types::frame::FrameMeta;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

pub const JOURNAL_FILE: &str = "frames.jsonl";

/// One captured frame as the journal records it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameRecord {
    /// Position in the journal, from 0.
    pub seq: u64,
    /// Index into the manifest's `runs` (0 for the first run).
    #[serde(default)]
    pub run: u32,
    pub pattern: String,
    pub exposure_index: usize,
    /// Image file relative to the session: `raw/<pattern>.e<exposure_index>.exr`.
    pub file: String,
    pub meta: FrameMeta,
}

/// What [`parse_journal`] had to drop.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TornTail {
    /// Length of the journal's good prefix, bytes.
    pub kept_len: u64,
    /// Bytes after it that did not form a whole record.
    pub dropped_bytes: u64,
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct ParsedJournal {
    pub records: Vec<FrameRecord>,
    /// Line number (from 1) of each record.
    pub lines: Vec<usize>,
    /// Length of the valid content.
    pub good_len: u64,
    /// The last record is valid but has no newline after it.
    pub needs_newline: bool,
    pub torn: Option<TornTail>,
}

fn line_error(path: &Path, line: usize, field: &str, problem: String) -> SessionError {
    SessionError::JournalField {
        path: path.to_path_buf(),
        line,
        field: field.to_string(),
        problem,
    }
}

fn parse_line(path: &Path, line_no: usize, text: &[u8]) -> Result<FrameRecord> {
    let mut de = serde_json::Deserializer::from_slice(text);
    let record: FrameRecord = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let field = e.path().to_string();
        let inner = e.inner();
        SessionError::Json {
            path: path.to_path_buf(),
            line: line_no,
            column: inner.column(),
            field: Some(field),
            message: json_message(inner),
        }
    })?;
    de.end().map_err(|e| SessionError::Json {
        path: path.to_path_buf(),
        line: line_no,
        column: e.column(),
        field: None,
        message: "more than one JSON value on the line".into(),
    })?;
    Ok(record)
}

/// Checks a record against the manifest. `index` is its position among the
/// records (its expected `seq`).
pub(crate) fn check_record(
    path: &Path,
    line: usize,
    index: usize,
    r: &FrameRecord,
    manifest: &Manifest,
) -> Result<()> {
    let err = |field: &str, problem: String| Err(line_error(path, line, field, problem));
    if r.seq != index as u64 {
        return err(
            "seq",
            format!("is {} but this is record {index} (counting from 0)", r.seq),
        );
    }
    if manifest.plan_index(&r.pattern).is_none() {
        return err(
            "pattern",
            format!("{:?} is not in the manifest's plan", r.pattern),
        );
    }
    let n = manifest.rig.exposure_bracket_s.len();
    if r.exposure_index >= n {
        return err(
            "exposure_index",
            format!(
                "{} is out of range: the bracket has {n} exposures",
                r.exposure_index
            ),
        );
    }
    let want = raw_frame_name(&r.pattern, r.exposure_index);
    if r.file != want {
        return err(
            "file",
            format!("is {:?}; frames are stored as {want:?}", r.file),
        );
    }
    if !manifest.runs.is_empty() && r.run as usize >= manifest.runs.len() {
        return err(
            "run",
            format!(
                "{} but the manifest lists {} runs",
                r.run,
                manifest.runs.len()
            ),
        );
    }
    let m = &r.meta;
    for (field, v) in [
        ("meta.exposure_requested_s", m.exposure_requested_s),
        ("meta.exposure_s", m.exposure_s),
        ("meta.gain", m.gain),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return err(field, format!("{v} must be a finite number > 0"));
        }
    }
    Ok(())
}

/// Each frame is recorded once: its image file is named by pattern and
/// exposure, so a second record would describe an image that the first no
/// longer matches.
fn check_unique(
    path: &Path,
    line: usize,
    r: &FrameRecord,
    seen: &mut HashMap<(String, usize), usize>,
) -> Result<()> {
    match seen.insert((r.pattern.clone(), r.exposure_index), line) {
        None => Ok(()),
        Some(first) => Err(line_error(
            path,
            line,
            "pattern",
            format!(
                "{:?} at exposure {} was already recorded on line {first}",
                r.pattern, r.exposure_index
            ),
        )),
    }
}

/// Parses and checks journal bytes read from `path`.
pub(crate) fn parse_journal(
    path: &Path,
    bytes: &[u8],
    manifest: &Manifest,
) -> Result<ParsedJournal> {
    let (body, tail) = match bytes.iter().rposition(|&b| b == b'\n') {
        Some(i) => bytes.split_at(i + 1),
        None => bytes.split_at(0),
    };
    let mut records = Vec::new();
    let mut lines = Vec::new();
    let mut seen = HashMap::new();
    let mut line_no = 0;
    for line in body.split_inclusive(|&b| b == b'\n') {
        line_no += 1;
        let text = line.strip_suffix(b"\n").unwrap_or(line);
        if text.iter().all(u8::is_ascii_whitespace) {
            continue;
        }
        let record = parse_line(path, line_no, text)?;
        check_record(path, line_no, records.len(), &record, manifest)?;
        check_unique(path, line_no, &record, &mut seen)?;
        records.push(record);
        lines.push(line_no);
    }
    let mut parsed = ParsedJournal {
        records,
        lines,
        good_len: body.len() as u64,
        needs_newline: false,
        torn: None,
    };
    if tail.is_empty() {
        return Ok(parsed);
    }
    let dropped = |parsed: &mut ParsedJournal| {
        parsed.torn = Some(TornTail {
            kept_len: body.len() as u64,
            dropped_bytes: tail.len() as u64,
        })
    };
    if tail.iter().all(u8::is_ascii_whitespace) {
        dropped(&mut parsed);
        return Ok(parsed);
    }
    // A torn line never parses (it lacks at least the closing brace), so a
    // tail that parses is a whole record missing only its newline, and must
    // pass the same checks as any other line.
    match parse_line(path, line_no + 1, tail) {
        Ok(record) => {
            check_record(path, line_no + 1, parsed.records.len(), &record, manifest)?;
            check_unique(path, line_no + 1, &record, &mut seen)?;
            parsed.records.push(record);
            parsed.lines.push(line_no + 1);
            parsed.good_len = bytes.len() as u64;
            parsed.needs_newline = true;
        }
        Err(_) => dropped(&mut parsed),
    }
    Ok(parsed)
}

/// Appends records to the journal, one flushed line each.
#[derive(Debug)]
pub(crate) struct JournalWriter {
    file: File,
    path: PathBuf,
    len: u64,
    /// Flush each line to the disk (see `Durability`).
    pub sync: bool,
}

impl JournalWriter {
    /// Opens for appending after cutting the file back to `parsed.good_len`
    /// (dropping a torn tail) and ending the last record with a newline.
    pub fn open(path: &Path, parsed: &ParsedJournal) -> Result<Self> {
        let file = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(path)
            .map_err(|e| SessionError::io(path, "open for appending", e))?;
        let on_disk = file
            .metadata()
            .map_err(|e| SessionError::io(path, "stat", e))?
            .len();
        let mut w = JournalWriter {
            file,
            path: path.to_path_buf(),
            len: parsed.good_len,
            sync: true,
        };
        if on_disk != parsed.good_len {
            w.file
                .set_len(parsed.good_len)
                .map_err(|e| SessionError::io(path, "cut the torn last line from", e))?;
        }
        if parsed.needs_newline {
            w.append_bytes(b"\n")?;
        } else if on_disk != parsed.good_len {
            w.sync()?;
        }
        Ok(w)
    }

    fn sync(&self) -> Result<()> {
        self.file
            .sync_data()
            .map_err(|e| SessionError::io(&self.path, "flush", e))
    }

    fn append_bytes(&mut self, bytes: &[u8]) -> Result<()> {
        let sync = self.sync;
        let written =
            self.file
                .write_all(bytes)
                .and_then(|()| if sync { self.file.sync_data() } else { Ok(()) });
        if let Err(e) = written {
            // Leave no partial line behind (ENOSPC mid-write): cut back to the
            // last whole record. If even that fails, the next open drops it.
            if self.file.set_len(self.len).is_ok() {
                let _ = self.file.sync_data();
            }
            return Err(SessionError::io(&self.path, "append to", e));
        }
        self.len += bytes.len() as u64;
        Ok(())
    }

    /// Bytes of whole records in the file.
    pub fn len(&self) -> u64 {
        self.len
    }

    pub fn append(&mut self, record: &FrameRecord) -> Result<()> {
        let mut line = serde_json::to_vec(record).map_err(|e| json_error(&self.path, &e, None))?;
        line.push(b'\n');
        self.append_bytes(&line)
    }
}
