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
        Self::open(url, true).await
    }

    /// Connects to a Postgres database for commands that only read: the schema is checked,
    /// not migrated ([`CoordinatorError::OlderSchema`] for an older one,
    /// [`CoordinatorError::NoSchema`] for none).
    pub async fn connect_existing(url: &str) -> Result<Self> {
        Self::open(url, false).await
    }

    async fn open(url: &str, migrate: bool) -> Result<Self> {
        let pool = PgPoolOptions::new()
            .max_connections(4)
            .acquire_timeout(Duration::from_secs(30))
            .connect(url)
            .await
            .map_err(|error| CoordinatorError::Database {
                url: redact(url),
                error,
            })?;
        if migrate {
            migrations::run(&migrations::postgres(), &pool).await?;
        } else {
            migrations::check_schema!(
                &pool,
                "SELECT to_regclass('_sqlx_migrations') IS NOT NULL",
                migrations::postgres()
            )?;
        }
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
        if got {
            // The lock lives as long as this session. The server notices a dead peer only by
            // TCP keepalive, after about 2 h 11 min with Linux's defaults, and until then a
            // coordinator whose host lost power would keep every resume out. These settings
            // (open to any user, for this session only) end it within about 30 s; a live
            // holder cut off that long loses the lock and stops, as when the server restarts.
            // One by one: a server without one of them (`tcp_user_timeout` is PostgreSQL 12's)
            // still takes the others.
            for set in rows::LOCK_KEEPALIVES {
                if let Err(e) = sqlx::raw_sql(set).execute(&mut *conn).await {
                    tracing::warn!(
                        error = %e,
                        "could not shorten the run lock's keepalive ({set}): a lost host may \
                         keep the lock until the server's TCP keepalive ends its session"
                    );
                }
            }
        }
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
