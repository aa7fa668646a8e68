//! The worker crate's error type.

use dexopt_common::ModelError;

#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("invalid setting {field}: {reason}")]
    InvalidSetting { field: &'static str, reason: String },
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("cannot build the thread pool: {0}")]
    ThreadPool(String),
    #[error("cannot write {path}: {reason}")]
    Write { path: String, reason: String },
    #[error("the evaluation was cancelled")]
    Cancelled,
}

pub type Result<T, E = WorkerError> = std::result::Result<T, E>;
