//! Errors of cloud reading and writing, each naming the file and the position.

use std::fmt;
use std::path::PathBuf;

/// Where in a file a problem was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Position {
    /// A 1-based line of a text header or body.
    Line(u64),
    /// A 0-based byte offset in a binary body.
    Byte(u64),
    /// The file as a whole (its name, size or format).
    File,
}

impl fmt::Display for Position {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Line(line) => write!(f, "line {line}"),
            Self::Byte(byte) => write!(f, "byte {byte}"),
            Self::File => f.write_str("file"),
        }
    }
}

/// What is wrong with a cloud file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReadProblem {
    /// The operating system refused or failed the read.
    #[error("cannot read: {0}")]
    Io(#[source] std::io::Error),
    /// The file's extension or magic is not a cloud format mobiscan reads.
    #[error("unknown cloud format (expected .ply, .pcd, .xyz or .xyzn)")]
    UnknownFormat,
    /// The header is malformed.
    #[error("bad header: {0}")]
    Header(String),
    /// A field or property type mobiscan does not know.
    #[error("unsupported type: {0}")]
    UnsupportedType(String),
    /// The header declares more data than the file holds.
    #[error("truncated: {0}")]
    Truncated(String),
    /// A value in the body could not be parsed.
    #[error("bad value: {0}")]
    Value(String),
    /// The compressed body does not decompress.
    #[error("corrupt compressed data: {0}")]
    Compressed(String),
    /// The file has no x, y and z coordinates.
    #[error("no x/y/z coordinates: {0}")]
    NoCoordinates(String),
    /// The file holds more than the process may allocate.
    #[error("too large: {0}")]
    OutOfMemory(String),
}

/// A cloud file could not be read.
#[derive(Debug, thiserror::Error)]
#[error("{}: {position}: {problem}", path.display())]
pub struct ReadCloudError {
    /// The file.
    pub path: PathBuf,
    /// Where in it.
    pub position: Position,
    /// What is wrong.
    #[source]
    pub problem: ReadProblem,
}

/// A cloud file could not be written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WriteCloudError {
    /// The extension does not name a format mobiscan writes.
    #[error("{}: unknown cloud format (expected .ply, .pcd, .xyz or .xyzn)", path.display())]
    UnknownFormat {
        /// The file.
        path: PathBuf,
    },
    /// The operating system refused or failed the write. Any file that
    /// existed at `path` before is left as it was.
    #[error("{}: cannot write: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The failure.
        #[source]
        source: std::io::Error,
    },
}

/// A problem at a position, before the file name is known to the caller.
#[derive(Debug)]
pub(crate) struct Located {
    pub position: Position,
    pub problem: ReadProblem,
}

impl Located {
    pub(crate) fn at(position: Position, problem: ReadProblem) -> Self {
        Self { position, problem }
    }

    pub(crate) fn in_file(self, path: PathBuf) -> ReadCloudError {
        ReadCloudError {
            path,
            position: self.position,
            problem: self.problem,
        }
    }
}

pub(crate) type ReadResult<T> = Result<T, Located>;

/// Shorthand constructors used by the format readers.
pub(crate) fn header(position: Position, message: impl Into<String>) -> Located {
    Located::at(position, ReadProblem::Header(message.into()))
}

pub(crate) fn truncated(position: Position, message: impl Into<String>) -> Located {
    Located::at(position, ReadProblem::Truncated(message.into()))
}

pub(crate) fn value(position: Position, message: impl Into<String>) -> Located {
    Located::at(position, ReadProblem::Value(message.into()))
}

pub(crate) fn io(position: Position, error: std::io::Error) -> Located {
    if error.kind() == std::io::ErrorKind::UnexpectedEof {
        return truncated(position, "file ends early");
    }
    Located::at(position, ReadProblem::Io(error))
}
