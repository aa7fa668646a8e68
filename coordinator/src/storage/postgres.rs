//! Postgres storage, for clusters with a database server.

use std::time::Duration;

use sqlx::postgres::{PgPool, PgPoolOptions};

use super::lock::{RunLock, pg_key};
use super::migrations;
use super::rows;
use super::sql::impl_sql_storage;
use crate::error::{CoordinatorError, Result};

#[derive(Clone, Debug)]
pub struct PgStore {
    pool: PgPool,
}

impl PgStore {
    /// Connects to and migrates a Postgres database (`postgres://user:pass@host/db`).
    pub async fn connect(url: &str) -> Result<Self> {
        let pool = PgPoolOptions::new()
            .max_connections(4)
            .acquire_timeout(Duration::from_secs(30))
            .connect(url)
            .await
            .map_err(|error| CoordinatorError::Database {
                url: redact(url),
                error,
            })?;
        migrations::run(&migrations::postgres(), &pool).await?;
        Ok(Self { pool })
    }

    /// A session advisory lock on a connection of its own, out of the pool: the server
    /// releases it when that connection closes (the lock dropped, or the process gone).
    async fn take_run_lock(&self, run_id: i64) -> Result<Option<RunLock>> {
        let mut conn = self.pool.acquire().await?;
        let got: bool = sqlx::query_scalar(rows::TRY_ADVISORY_LOCK)
            .bind(pg_key(run_id))
            .fetch_one(&mut *conn)
            .await?;
        // Only a connection that holds the lock leaves the pool (a refused one goes back).
        Ok(got.then(|| RunLock::postgres(run_id, conn.detach())))
    }
}

/// The URL without its password, for messages.
pub fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(s), Some(at)) if at > s => {
            let creds = &url[s + 3..at];
            let user = creds.split(':').next().unwrap_or("");
            format!("{}{}:***{}", &url[..s + 3], user, &url[at..])
        }
        _ => url.to_string(),
    }
}

impl_sql_storage!(PgStore, rows::dollar);
