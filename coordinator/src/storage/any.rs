//! A store chosen at run time from the database URL.

use super::{
    EvaluationRecord, Inserted, IterationRecord, PgStore, RunLock, RunRecord, SqliteStore, Storage,
};
use crate::error::{CoordinatorError, Result};

#[derive(Clone, Debug)]
pub enum AnyStore {
    Sqlite(SqliteStore),
    Postgres(PgStore),
}

impl AnyStore {
    /// `sqlite://PATH` (or a bare path) or `postgres://...`.
    pub async fn connect(url: &str) -> Result<Self> {
        Self::open(url, true).await
    }

    /// [`Self::connect`] for commands that only read (`runs`, `report run`): a SQLite file
    /// that does not exist is an error instead of a new empty database (a Postgres database
    /// is never created by connecting), and the schema is checked, not migrated: a database
    /// of an older schema is [`CoordinatorError::OlderSchema`] and one with none
    /// [`CoordinatorError::NoSchema`], left as they are.
    pub async fn connect_existing(url: &str) -> Result<Self> {
        Self::open(url, false).await
    }

    async fn open(url: &str, create: bool) -> Result<Self> {
        if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            Ok(Self::Postgres(if create {
                PgStore::connect(url).await?
            } else {
                PgStore::connect_existing(url).await?
            }))
        } else if url.starts_with("sqlite:") {
            Ok(Self::Sqlite(SqliteStore::open(url, create).await?))
        } else if !url.contains("://") {
            Ok(Self::Sqlite(
                SqliteStore::open(&format!("sqlite://{url}"), create).await?,
            ))
        } else {
            Err(CoordinatorError::DatabaseUrl(url.to_string()))
        }
    }
}

macro_rules! dispatch {
    ($self:ident, $s:ident => $e:expr) => {
        match $self {
            AnyStore::Sqlite($s) => $e,
            AnyStore::Postgres($s) => $e,
        }
    };
}

impl Storage for AnyStore {
    async fn get_or_create_run(&self, name: &str, settings: &str) -> Result<RunRecord> {
        dispatch!(self, s => s.get_or_create_run(name, settings).await)
    }
    async fn get_run(&self, name: &str) -> Result<Option<RunRecord>> {
        dispatch!(self, s => s.get_run(name).await)
    }
    async fn list_runs(&self) -> Result<Vec<RunRecord>> {
        dispatch!(self, s => s.list_runs().await)
    }
    async fn set_run_status(&self, run_id: i64, status: &str, error: Option<&str>) -> Result<()> {
        dispatch!(self, s => s.set_run_status(run_id, status, error).await)
    }
    async fn set_run_settings(&self, run_id: i64, settings: &str) -> Result<()> {
        dispatch!(self, s => s.set_run_settings(run_id, settings).await)
    }
    async fn set_serving_heartbeat(&self, run_id: i64, heartbeat_ms: u64) -> Result<()> {
        dispatch!(self, s => s.set_serving_heartbeat(run_id, heartbeat_ms).await)
    }
    async fn put_anatomy(&self, hash: &str, name: &str, blob: &[u8]) -> Result<()> {
        dispatch!(self, s => s.put_anatomy(hash, name, blob).await)
    }
    async fn get_anatomy(&self, hash: &str) -> Result<Option<Vec<u8>>> {
        dispatch!(self, s => s.get_anatomy(hash).await)
    }
    async fn insert_evaluation(&self, rec: &EvaluationRecord) -> Result<Inserted> {
        dispatch!(self, s => s.insert_evaluation(rec).await)
    }
    async fn evaluations(&self, run_id: i64) -> Result<Vec<EvaluationRecord>> {
        dispatch!(self, s => s.evaluations(run_id).await)
    }
    async fn evaluations_with_results(&self, run_id: i64) -> Result<Vec<EvaluationRecord>> {
        dispatch!(self, s => s.evaluations_with_results(run_id).await)
    }
    async fn insert_iteration(&self, rec: &IterationRecord) -> Result<()> {
        dispatch!(self, s => s.insert_iteration(rec).await)
    }
    async fn iterations(&self, run_id: i64) -> Result<Vec<IterationRecord>> {
        dispatch!(self, s => s.iterations(run_id).await)
    }
    async fn lock_run(&self, run_id: i64) -> Result<Option<RunLock>> {
        dispatch!(self, s => s.lock_run(run_id).await)
    }
}
