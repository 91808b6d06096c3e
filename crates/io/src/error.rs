//! The errors of the files-and-pictures crate besides [`crate::RecordError`]:
//! one line each, naming the file at fault.

use std::path::{Path, PathBuf};

/// What can go wrong reading or writing frames, rollouts and pictures.
#[derive(Debug, thiserror::Error)]
pub enum IoError {
    /// A record file.
    #[error(transparent)]
    Record(#[from] crate::RecordError),
    /// A file or folder could not be read or written.
    #[error("{}: {error}", path.display())]
    File {
        /// The path.
        path: PathBuf,
        /// The system's error.
        error: std::io::Error,
    },
    /// Bytes that are not a frame file we read (PLY), or a record payload that
    /// does not decode.
    #[error("{0}")]
    Format(String),
    /// A picture that could not be encoded.
    #[error("{0}")]
    Encode(String),
    /// A rollout that cannot be loaded or written as asked.
    #[error("{0}")]
    Rollout(String),
    /// Any of the above, in a named file.
    #[error("{}: {error}", path.display())]
    InFile {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        error: Box<IoError>,
    },
}

impl IoError {
    /// This error as one in `path` (errors that name their file keep it).
    pub fn in_file(self, path: &Path) -> IoError {
        match self {
            e @ (IoError::File { .. } | IoError::InFile { .. } | IoError::Record(_)) => e,
            e => IoError::InFile {
                path: path.to_owned(),
                error: Box::new(e),
            },
        }
    }

    /// A [`IoError::File`] for `path`.
    pub fn file(path: &Path, error: std::io::Error) -> IoError {
        IoError::File {
            path: path.to_owned(),
            error,
        }
    }
}
