//! Errors that name the file, the line and the field.

use std::path::PathBuf;

/// A problem with an input file, located as precisely as possible.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    // The I/O error is part of the message, not a separate source, so that a
    // chain of errors prints it once.
    #[error("{}: cannot read: {error}", path.display())]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{}: cannot write: {error}", path.display())]
    Write {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{}: empty file (expected frames of {expected} comma-separated numbers)", path.display())]
    Empty { path: PathBuf, expected: usize },
    #[error("{}:{line}: expected {expected} columns, found {found}", path.display())]
    ColumnCount {
        path: PathBuf,
        line: usize,
        expected: usize,
        found: usize,
    },
    #[error("{}:{line}: column {column}: expected a number, found {text:?}", path.display())]
    NotANumber {
        path: PathBuf,
        line: usize,
        column: usize,
        text: String,
    },
    #[error("{}:{line}: column {column}: value {text:?} is not finite", path.display())]
    NotFinite {
        path: PathBuf,
        line: usize,
        column: usize,
        text: String,
    },
    #[error("{}:{line}: column {column}: value {text:?} is beyond ±{limit:e} (rotations in radians, positions in mm)", path.display())]
    OutOfRange {
        path: PathBuf,
        line: usize,
        column: usize,
        text: String,
        limit: f64,
    },
    #[error("{}:{line}: {field}: {message}", path.display())]
    Field {
        path: PathBuf,
        line: usize,
        field: String,
        message: String,
    },
    #[error("{}: {message}", path.display())]
    Invalid { path: PathBuf, message: String },
}

impl DataError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.into(),
            error: source,
        }
    }
    pub fn write(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Write {
            path: path.into(),
            error: source,
        }
    }
    pub fn field(
        path: impl Into<PathBuf>,
        line: usize,
        field: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        DataError::Field {
            path: path.into(),
            line,
            field: field.into(),
            message: message.into(),
        }
    }
    pub fn invalid(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        DataError::Invalid {
            path: path.into(),
            message: message.into(),
        }
    }
}
