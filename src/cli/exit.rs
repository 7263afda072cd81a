//! The exit status of `scatterscan`, so a script can tell kinds of failure
//! apart (table: `docs/cli.md`). A command marks an error with its kind
//! where it knows it ([`ExitContext::exit_with`]); the mark survives any
//! context added later, and an unmarked error exits [`Exit::Error`].

use std::fmt;

/// Why a command failed, as its exit status.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Exit {
    /// Anything not below: an I/O error, a fault of the service (5xx), ...
    Error = 1,
    /// The command line or an input it names: a missing or invalid file, a
    /// setting out of range, a request the service refused as invalid.
    /// Also what clap exits with for a bad command line.
    Usage = 2,
    /// The service could not be reached, or its event stream could not be
    /// reopened.
    Unreachable = 3,
    /// The service is busy: a capture is already running (`409 busy`).
    Busy = 4,
    /// The work itself did not succeed: a job that ended failed, cancelled
    /// or interrupted; a replay that failed while processing.
    Failed = 5,
    /// `replay` completed, but a file compared differs from the recording.
    Differs = 6,
}

impl Exit {
    /// The exit status `err` calls for: its outermost mark.
    pub fn of(err: &anyhow::Error) -> Exit {
        err.downcast_ref::<Marked>().map_or(Exit::Error, |m| m.exit)
    }
}

/// An error marked with its exit status; displays as the error itself.
#[derive(Debug)]
struct Marked {
    exit: Exit,
    error: anyhow::Error,
}

impl fmt::Display for Marked {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(&self.error, f)
    }
}

impl std::error::Error for Marked {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        self.error.source()
    }
}

/// `error`, marked to end the command with `exit`.
pub fn mark(error: impl Into<anyhow::Error>, exit: Exit) -> anyhow::Error {
    anyhow::Error::new(Marked {
        exit,
        error: error.into(),
    })
}

pub trait ExitContext<T> {
    /// Mark the error to end the command with `exit`.
    fn exit_with(self, exit: Exit) -> anyhow::Result<T>;
}

impl<T, E: Into<anyhow::Error>> ExitContext<T> for Result<T, E> {
    fn exit_with(self, exit: Exit) -> anyhow::Result<T> {
        self.map_err(|e| mark(e, exit))
    }
}
