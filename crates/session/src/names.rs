//! Names that become paths: session ids, pattern ids and file names inside a
//! session. Many arrive from outside (HTTP paths, hand-edited manifests), so
//! they are checked against a small allowed alphabet instead of being
//! sanitised: nothing that passes can name a parent, an absolute path, a
//! hidden file (temporary files and the lock are hidden) or a device.

use super::error::{Result, SessionError};

/// Longest accepted name component, in bytes (well under every filesystem's
/// limit, leaving room for the `.e<k>.exr` and temp-file decorations).
pub const MAX_COMPONENT_LEN: usize = 160;

/// Most path components a relative file name inside a session may have.
const MAX_DEPTH: usize = 4;

/// Checks one path component: 1 to [`MAX_COMPONENT_LEN`] bytes of
/// `A-Z a-z 0-9 . _ + - =`, not starting with `.` (so no `.`, `..` or hidden
/// files) and not starting with `-` (so it is never mistaken for an option).
pub fn validate_component(name: &str, what: &'static str) -> Result<()> {
    let bad = |why| {
        Err(SessionError::UnsafeName {
            name: name.to_string(),
            what,
            why,
        })
    };
    if name.is_empty() {
        return bad("it is empty");
    }
    if name.len() > MAX_COMPONENT_LEN {
        return bad("it is longer than 160 bytes");
    }
    if name.starts_with('.') {
        return bad("it starts with '.' (hidden, '.' or '..')");
    }
    if name.starts_with('-') {
        return bad("it starts with '-'");
    }
    if name.contains('/') || name.contains('\\') {
        return bad("it contains a path separator");
    }
    if !name
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'+' | b'-' | b'='))
    {
        return bad("only A-Z a-z 0-9 . _ + - = are allowed");
    }
    Ok(())
}

/// Checks a file name relative to the session directory: up to 4 components
/// joined by `/`, each passing [`validate_component`]. Rejects absolute
/// paths, `..`, empty components and backslashes.
pub fn validate_relative_path(name: &str) -> Result<()> {
    let bad = |why| {
        Err(SessionError::UnsafeName {
            name: name.to_string(),
            what: "file name inside a session",
            why,
        })
    };
    if name.starts_with('/') {
        return bad("it is an absolute path");
    }
    let parts: Vec<&str> = name.split('/').collect();
    if parts.len() > MAX_DEPTH {
        return bad("it has more than 4 path components");
    }
    for part in parts {
        if part.is_empty() {
            return bad("it has an empty path component");
        }
        if part == ".." || part == "." {
            return bad("it contains '.' or '..'");
        }
        validate_component(part, "file name inside a session").map_err(|_| {
            SessionError::UnsafeName {
                name: name.to_string(),
                what: "file name inside a session",
                why: "each component must be 1-160 bytes of A-Z a-z 0-9 . _ + - =, \
                      not starting with '.' or '-'",
            }
        })?;
    }
    Ok(())
}

/// Where the raw frame of `pattern_id` at exposure `exposure_index` lives.
pub fn raw_frame_name(pattern_id: &str, exposure_index: usize) -> String {
    format!("raw/{pattern_id}.e{exposure_index}.exr")
}

/// Where the HDR image of `pattern_id` lives.
pub fn hdr_name(pattern_id: &str) -> String {
    format!("hdr/{pattern_id}.exr")
}

/// Where the separated (global/direct) image of an estimation pattern lives.
pub fn separated_name(estimation_pattern_id: &str) -> String {
    format!("separated/{estimation_pattern_id}.exr")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pattern_and_session_ids_pass() {
        for ok in [
            "est-x-c04-p000+sep-s090",
            "black",
            "ref-20250101T120000Z-1a2b",
            "w0.Y",
            "a=b",
        ] {
            validate_component(ok, "id").unwrap();
        }
    }

    #[test]
    fn escapes_are_refused() {
        for bad in [
            "",
            ".",
            "..",
            ".lock",
            "../etc",
            "a/b",
            "a\\b",
            "/etc/passwd",
            "-rf",
            "a b",
            "a\0b",
            "café",
            "a:b",
            "%2e%2e",
        ] {
            assert!(validate_component(bad, "id").is_err(), "{bad:?} accepted");
        }
        let long = "a".repeat(161);
        assert!(validate_component(&long, "id").is_err());
    }

    #[test]
    fn relative_paths() {
        for ok in ["manifest.json", "raw/black.e0.exr", "results/fit/w.exr"] {
            validate_relative_path(ok).unwrap();
        }
        for bad in [
            "",
            "/abs",
            "../x",
            "raw/../../x",
            "raw//x",
            "raw/./x",
            "raw/",
            "raw\\x",
            ".tmp",
            "raw/.black.e0.exr.tmp-1-2",
            "a/b/c/d/e",
        ] {
            assert!(validate_relative_path(bad).is_err(), "{bad:?} accepted");
        }
    }
}
