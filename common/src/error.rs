//! The error type of the domain crate: one enum, structured fields, messages fit for one line.

use std::path::PathBuf;

/// Result alias for the domain crate.
pub type Result<T, E = ModelError> = std::result::Result<T, E>;

/// Everything that can go wrong in the domain model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{what}: expected {expected} comma-separated values, got {got}")]
    WrongCount {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{what}: '{text}' is not a number")]
    NotANumber { what: &'static str, text: String },
    #[error("{what}: value #{index} is not finite ({value})")]
    NotFinite {
        what: &'static str,
        index: usize,
        value: f64,
    },
    #[error("design parameter d{index} = {value} mm is outside [{min}, {max}] mm")]
    DesignOutOfRange {
        index: usize,
        value: f64,
        min: f64,
        max: f64,
    },
    #[error("configuration q{index} = {value} is outside its joint limits [{min}, {max}]")]
    ConfigOutOfRange {
        index: usize,
        value: f64,
        min: f64,
        max: f64,
    },
    #[error("unknown arm '{0}' (expected 'left' or 'right')")]
    UnknownArm(String),
    /// (The I/O error is part of the message, not a `source`: reporters that print the
    /// chain would repeat it.)
    #[error("cannot read {path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("malformed {format} file {path}: {reason}")]
    Malformed {
        format: &'static str,
        path: PathBuf,
        reason: String,
    },
    #[error("unsupported {format} file {path}: {reason}")]
    Unsupported {
        format: &'static str,
        path: PathBuf,
        reason: String,
    },
    #[error("invalid anatomy manifest {path}: {reason}")]
    Manifest { path: PathBuf, reason: String },
    #[error(
        "unknown anatomy '{name}': expected synthetic-0 .. synthetic-4, synthetic-N, a path to a manifest (.toml) or to a prepared anatomy (.dxa)"
    )]
    UnknownAnatomy { name: String },
    #[error("invalid label map: {reason}")]
    LabelMap { reason: String },
    #[error("entry voxel {voxel:?} is outside the volume of dimensions {dims:?}")]
    EntryOutside { voxel: [i64; 3], dims: [usize; 3] },
    #[error("entry voxel {voxel:?} is not free space (label {label})")]
    EntryNotFree { voxel: [i64; 3], label: i64 },
    #[error("the polyp label {label} does not occur in the label map")]
    PolypMissing { label: i64 },
    #[error("no polyp voxel touches free space connected to the entry voxel")]
    PolypUnreachable,
    #[error("no scope pose: {reason}; give an explicit [scope] pose in the manifest")]
    NoScopePose { reason: String },
    #[error("invalid scope pose: {reason}")]
    BadScopePose { reason: String },
    #[error("invalid preprocessing settings: {reason}")]
    Preprocess { reason: String },
    #[error("anatomy blob: {reason}")]
    Blob { reason: String },
    #[error("cannot write {path}: {reason}")]
    Write { path: PathBuf, reason: String },
    #[error("invalid robot model: {reason}")]
    Robot { reason: String },
    #[error("invalid robot file {path}: {reason}")]
    RobotFile { path: PathBuf, reason: String },
}

impl ModelError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            error: source,
        }
    }
}

/// Parses a comma-separated list of exactly `N` finite numbers.
pub fn parse_list<const N: usize>(what: &'static str, text: &str) -> Result<[f64; N]> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    if parts.len() != N {
        return Err(ModelError::WrongCount {
            what,
            expected: N,
            got: parts.len(),
        });
    }
    let mut out = [0.0; N];
    for (i, p) in parts.iter().enumerate() {
        let v: f64 = p.parse().map_err(|_| ModelError::NotANumber {
            what,
            text: (*p).to_string(),
        })?;
        if !v.is_finite() {
            return Err(ModelError::NotFinite {
                what,
                index: i + 1,
                value: v,
            });
        }
        out[i] = v;
    }
    Ok(out)
}
