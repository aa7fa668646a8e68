//! Helpers shared by the coordinator's integration tests.
#![allow(dead_code)]

use std::sync::atomic::{AtomicU32, Ordering};

use dexopt_coordinator::storage::{PgStore, SqliteStore};

static COUNTER: AtomicU32 = AtomicU32::new(0);

fn unique(prefix: &str) -> String {
    format!(
        "{prefix}_{}_{}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::SeqCst)
    )
}

/// A fresh SQLite database file.
pub async fn sqlite() -> (SqliteStore, String) {
    let url = sqlite_path();
    (SqliteStore::connect(&url).await.unwrap(), url)
}

/// The Postgres server of the test run (`DEXOPT_TEST_POSTGRES`, set by `.ci/run`), if any.
pub fn postgres_admin() -> Option<String> {
    std::env::var("DEXOPT_TEST_POSTGRES")
        .ok()
        .filter(|s| !s.is_empty())
}

/// A fresh Postgres database on the test server.
pub async fn postgres() -> Option<(PgStore, String)> {
    let url = postgres_empty().await?;
    Some((PgStore::connect(&url).await.unwrap(), url))
}

/// The URL of a fresh, empty Postgres database on the test server (no schema).
pub async fn postgres_empty() -> Option<String> {
    let Some(admin) = postgres_admin() else {
        eprintln!("DEXOPT_TEST_POSTGRES is not set: skipping the Postgres half (.ci/run sets it)");
        return None;
    };
    let db = unique("dexopt_test");
    let pool = sqlx::PgPool::connect(&admin)
        .await
        .expect("connect to the test Postgres");
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {db}")))
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;
    let base = admin
        .rsplit_once('/')
        .map_or(admin.as_str(), |(b, _)| b)
        .to_string();
    Some(format!("{base}/{db}"))
}

/// The URL of a fresh SQLite database file that does not exist yet.
pub fn sqlite_path() -> String {
    let dir = std::env::temp_dir().join(unique("dexopt_sqlite"));
    std::fs::create_dir_all(&dir).unwrap();
    format!("sqlite://{}", dir.join("test.db").display())
}
