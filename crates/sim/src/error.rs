//! The simulation layer's errors: those of the crates below it, and what can go
//! wrong in a rollout, a data set or a model file. One line each, naming the
//! file, frame or particle.

use std::path::PathBuf;

/// What can go wrong running, loading or writing a simulation.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A model, checkpoint or golden file.
    #[error(transparent)]
    Learn(#[from] micelle_learn::LearnError),
    /// A record, frame or picture file.
    #[error(transparent)]
    Io(#[from] micelle_io::IoError),
    /// A record file.
    #[error(transparent)]
    Record(#[from] micelle_io::RecordError),
    /// A scene file.
    #[error(transparent)]
    Scene(#[from] micelle_core::SceneError),
    /// A mesh file.
    #[error(transparent)]
    Mesh(#[from] micelle_core::MeshError),
    /// A random scene that could not be made.
    #[error(transparent)]
    RandomScene(#[from] micelle_core::random_scene::RandomSceneError),
    /// The DFSPH solver failed.
    #[error(transparent)]
    Dfsph(#[from] micelle_dfsph::DfsphError),
    /// The PBF solver refused its input or failed.
    #[error(transparent)]
    Pbf(#[from] micelle_pbf::PbfError),
    /// A thread pool could not be made.
    #[error(transparent)]
    ThreadPool(#[from] rayon::ThreadPoolBuildError),
    /// A file or folder of ours could not be read or written.
    #[error("{}: {error}", path.display())]
    File {
        /// The path.
        path: PathBuf,
        /// The system's error.
        error: std::io::Error,
    },
    /// Input that cannot be simulated, evaluated or trained on (the message names
    /// the file, frame or particle).
    #[error("{0}")]
    Input(String),
}

impl SimError {
    /// A [`SimError::File`] for `path`.
    pub fn file(path: impl Into<PathBuf>, error: std::io::Error) -> SimError {
        SimError::File {
            path: path.into(),
            error,
        }
    }
}
