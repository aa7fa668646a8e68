//! SQLite storage, the embedded default: WAL journal, full fsync, one connection (the
//! coordinator is the only writer, so writes never contend and never see "database is
//! locked").

use std::collections::HashSet;
use std::path::PathBuf;
use std::str::FromStr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};

use super::lock::RunLock;
use super::migrations;
use super::rows;
use super::sql::impl_sql_storage;
use crate::error::{CoordinatorError, Result};

#[derive(Clone, Debug)]
pub struct SqliteStore {
    pool: SqlitePool,
    /// The database file, for the run locks beside it; `None` in memory.
    file: Option<PathBuf>,
    /// Runs locked in an in-memory database (shared by clones).
    memory_locks: Arc<Mutex<HashSet<i64>>>,
}

impl SqliteStore {
    /// Opens (creating if needed) and migrates a SQLite database: `sqlite://PATH`,
    /// `sqlite:PATH` or `sqlite::memory:`.
    pub async fn connect(url: &str) -> Result<Self> {
        Self::open(url, true).await
    }

    /// Opens an existing SQLite database, for commands that only read: a path where there is
    /// none is [`CoordinatorError::NoDatabase`], not a new empty database, and the schema is
    /// checked, not migrated ([`CoordinatorError::OlderSchema`] for an older one,
    /// [`CoordinatorError::NoSchema`] for none).
    pub async fn connect_existing(url: &str) -> Result<Self> {
        Self::open(url, false).await
    }

    /// [`Self::connect`] (`create`) or [`Self::connect_existing`].
    pub(super) async fn open(url: &str, create: bool) -> Result<Self> {
        let err = |error| CoordinatorError::Database {
            url: url.to_string(),
            error,
        };
        let opts = SqliteConnectOptions::from_str(url)
            .map_err(err)?
            .create_if_missing(create)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full)
            .busy_timeout(Duration::from_secs(60))
            .foreign_keys(true);
        let in_memory = url.contains(":memory:") || url.contains("mode=memory");
        let file = (!in_memory).then(|| opts.get_filename().to_path_buf());
        if let Some(path) = &file
            && !create
            && !path.is_file()
        {
            return Err(CoordinatorError::NoDatabase {
                path: path.display().to_string(),
            });
        }
        let mut pool = SqlitePoolOptions::new()
            .max_connections(1)
            .acquire_timeout(Duration::from_secs(120));
        if in_memory {
            // An in-memory database lives only while a connection to it is open: the pool
            // must never close its one connection (sqlx closes idle ones after 10 minutes
            // and every one after 30 by default, and the next would open an empty database).
            pool = pool
                .idle_timeout(None)
                .max_lifetime(None)
                .min_connections(1);
        }
        let pool = pool.connect_with(opts).await.map_err(err)?;
        if create {
            migrations::run(&migrations::sqlite(), &pool).await?;
        } else {
            migrations::check_schema!(
                &pool,
                "SELECT COUNT(*) > 0 FROM sqlite_master \
                 WHERE type = 'table' AND name = '_sqlx_migrations'",
                migrations::sqlite()
            )?;
        }
        // The run locks live beside the database's real path, so that two spellings of one
        // file (a symlink, `./x.db` and `x.db` from elsewhere) share them; it exists now.
        let file = file.map(|p| p.canonicalize().unwrap_or(p));
        Ok(Self {
            pool,
            file,
            memory_locks: Arc::default(),
        })
    }

    /// A file lock beside the database, or an in-process lock in memory (`lock.rs`).
    async fn take_run_lock(&self, run_id: i64) -> Result<Option<RunLock>> {
        match &self.file {
            Some(db) => RunLock::file(db, run_id),
            None => Ok(RunLock::memory(&self.memory_locks, run_id)),
        }
    }
}

impl_sql_storage!(SqliteStore, |s: &str| s.to_string());

#[cfg(test)]
mod tests {
    use super::*;

    /// An in-memory database vanishes with its last connection: its pool never closes one.
    #[tokio::test]
    async fn in_memory_pools_keep_their_connection() {
        let s = SqliteStore::connect("sqlite::memory:").await.unwrap();
        let o = s.pool.options();
        assert_eq!(
            (
                o.get_idle_timeout(),
                o.get_max_lifetime(),
                o.get_min_connections()
            ),
            (None, None, 1)
        );
        let dir = std::env::temp_dir().join(format!("dexopt-pool-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let url = format!("sqlite://{}", dir.join("f.db").display());
        let f = SqliteStore::connect(&url).await.unwrap();
        assert!(f.pool.options().get_idle_timeout().is_some());
    }
}
