//! The coordinator crate's error type.

use dexopt_common::ModelError;
use dexopt_worker::WorkerError;

#[derive(Debug, thiserror::Error)]
pub enum CoordinatorError {
    #[error("invalid setting {field}: {reason}")]
    InvalidSetting { field: &'static str, reason: String },
    #[error(
        "run '{run}' exists with different settings ({detail}); use another --run name or the same settings"
    )]
    SettingsConflict { run: String, detail: String },
    #[error("no run named '{0}'")]
    UnknownRun(String),
    /// (The sqlx error is part of the message, not a `source`, so that a printed chain does
    /// not repeat it.)
    #[error("database {url}: {error}")]
    Database { url: String, error: sqlx::Error },
    #[error("database: {0}")]
    Sql(#[from] sqlx::Error),
    #[error("database migration: {0}")]
    Migration(#[from] sqlx::migrate::MigrateError),
    #[error(
        "the database's schema is at version {version}, newer than this dexopt knows (up to {known}): it was written by a newer dexopt; use that version or newer"
    )]
    NewerSchema { version: i64, known: i64 },
    #[error(
        "the database's schema is at version {version}, older than this dexopt's ({known}): a command that only reads does not upgrade it; re-run the run's own `dexopt optimize` or `dexopt coordinator` command (same run name and settings) with this dexopt, which upgrades it and resumes the run, or read it with the dexopt that wrote it"
    )]
    OlderSchema { version: i64, known: i64 },
    #[error(
        "the database holds no dexopt schema (no migrations table): is it the database meant? A command that only reads does not create one"
    )]
    NoSchema,
    #[error("unsupported database URL '{0}' (expected sqlite://PATH or postgres://...)")]
    DatabaseUrl(String),
    #[error("stored data is corrupt: {0}")]
    Corrupt(String),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Worker(#[from] WorkerError),
    #[error("network: {0}")]
    Transport(String),
    #[error("cannot read {path}: {reason}")]
    Io { path: String, reason: String },
    #[error(
        "iteration {iteration} of run {run_id} is already stored with another decision: a second coordinator is writing this run"
    )]
    IterationConflict { run_id: i64, iteration: u64 },
    #[error(
        "run '{run}' is being driven by another coordinator (it holds the run's lock: a Postgres advisory lock, or a file lock beside a SQLite database); stop that one first: a run has one coordinator at a time"
    )]
    RunLocked { run: String },
    #[error(
        "this coordinator lost the lock of run {run_id} ({reason}); it stops so that it cannot write beside another coordinator: start it again to resume the run"
    )]
    RunLockLost { run_id: i64, reason: String },
    #[error(
        "no database at {path} (a run's database is made by `dexopt optimize` or `dexopt coordinator`; give it with --db)"
    )]
    NoDatabase { path: String },
    #[error("job {job} failed {attempts} times: {error}")]
    JobFailed {
        job: String,
        attempts: u32,
        error: String,
    },
}

impl CoordinatorError {
    /// Whether a driver that stopped with this error has ended its run for good, so that
    /// workers should be told the run is over. A lost lock, a second coordinator, or a
    /// database or network failure does not: the run resumes when its coordinator is started
    /// again (a restart policy does that), and workers told "finished" would have exited and
    /// left it none.
    pub fn ends_run(&self) -> bool {
        match self {
            Self::JobFailed { .. }
            | Self::Corrupt(_)
            | Self::InvalidSetting { .. }
            | Self::SettingsConflict { .. }
            | Self::UnknownRun(_)
            | Self::Model(_)
            | Self::Worker(_) => true,
            Self::Database { .. }
            | Self::Sql(_)
            | Self::Migration(_)
            | Self::NewerSchema { .. }
            | Self::OlderSchema { .. }
            | Self::NoSchema
            | Self::DatabaseUrl(_)
            | Self::Transport(_)
            | Self::Io { .. }
            | Self::IterationConflict { .. }
            | Self::RunLocked { .. }
            | Self::RunLockLost { .. }
            | Self::NoDatabase { .. } => false,
        }
    }
}

pub type Result<T, E = CoordinatorError> = std::result::Result<T, E>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_errors_of_the_run_itself_end_it() {
        let failed = CoordinatorError::JobFailed {
            job: "j".into(),
            attempts: 3,
            error: "boom".into(),
        };
        assert!(failed.ends_run());
        assert!(CoordinatorError::Corrupt("state".into()).ends_run());
        for e in [
            CoordinatorError::RunLockLost {
                run_id: 1,
                reason: "gone".into(),
            },
            CoordinatorError::IterationConflict {
                run_id: 1,
                iteration: 2,
            },
            CoordinatorError::Sql(sqlx::Error::PoolTimedOut),
            CoordinatorError::Transport("reset".into()),
        ] {
            assert!(!e.ends_run(), "{e}");
        }
    }
}
