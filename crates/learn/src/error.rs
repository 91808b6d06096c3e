//! The errors of the learned-fluids crate: model and golden files that cannot be
//! read or do not fit the architecture. Each message is one line; a file's path
//! is added by [`LearnError::in_file`].

use std::path::{Path, PathBuf};

/// What can go wrong reading models, checkpoints and golden vectors.
#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    /// A file could not be read or written.
    #[error("{}: {error}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The system's error.
        error: std::io::Error,
    },
    /// Bytes that are not a safetensors file.
    #[error("not a safetensors file ({0})")]
    Safetensors(String),
    /// A tensor of a dtype we do not read.
    #[error("tensor {name}: unsupported dtype {dtype}")]
    Dtype {
        /// Tensor name.
        name: String,
        /// The file's dtype.
        dtype: String,
    },
    /// A tensor the architecture needs is absent.
    #[error("missing tensor {0:?}")]
    MissingTensor(String),
    /// A tensor of the wrong shape.
    #[error("tensor {name:?} has shape {found:?}, expected {expected:?}")]
    Shape {
        /// Tensor name.
        name: String,
        /// Its shape in the file.
        found: Vec<usize>,
        /// The shape the architecture needs.
        expected: Vec<usize>,
    },
    /// Metadata that is absent, malformed or contradicts the tensors.
    #[error("{0}")]
    Metadata(String),
    /// A golden-vector file whose contents do not describe a known case.
    #[error("{0}")]
    Reference(String),
    /// A precision name other than `f32` or `bf16`.
    #[error("unknown precision {0:?} (expected f32 or bf16)")]
    Precision(String),
    /// Any of the above, in a named file.
    #[error("{}: {error}", path.display())]
    InFile {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        error: Box<LearnError>,
    },
}

impl LearnError {
    /// This error as one in `path` (a file already named keeps its name).
    pub fn in_file(self, path: &Path) -> LearnError {
        match self {
            e @ (LearnError::Io { .. } | LearnError::InFile { .. }) => e,
            e => LearnError::InFile {
                path: path.to_owned(),
                error: Box::new(e),
            },
        }
    }
}
