//! SQLite storage, the embedded default: WAL journal, full fsync, one connection (the
//! coordinator is the only writer, so writes never contend and never see "database is
//! locked").

use std::str::FromStr;
use std::time::Duration;

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};

use super::rows;
use super::sql::impl_sql_storage;
use crate::error::{CoordinatorError, Result};

#[derive(Clone, Debug)]
pub struct SqliteStore {
    pool: SqlitePool,
}

impl SqliteStore {
    /// Opens (creating if needed) and migrates a SQLite database: `sqlite://PATH`,
    /// `sqlite:PATH` or `sqlite::memory:`.
    pub async fn connect(url: &str) -> Result<Self> {
        let err = |source| CoordinatorError::Database {
            url: url.to_string(),
            source,
        };
        let opts = SqliteConnectOptions::from_str(url)
            .map_err(err)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full)
            .busy_timeout(Duration::from_secs(60))
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new()
            .max_connections(1)
            .acquire_timeout(Duration::from_secs(120))
            .connect_with(opts)
            .await
            .map_err(err)?;
        sqlx::migrate!("../migrations/sqlite").run(&pool).await?;
        Ok(Self { pool })
    }
}

impl_sql_storage!(SqliteStore, |s: &str| s.to_string());
