//! The schema migrations, embedded in the binary.
//!
//! Built from `include_str!` instead of `sqlx::migrate!`: the macro needs sqlx's `macros`
//! feature, whose proc-macro compiles a second, host-profile copy of sqlx with both drivers
//! and the bundled SQLite, a large share of every clean build (and of clippy, which must build
//! proc-macros too). The migrations come out as the macro makes them: version and description
//! from the file name, the same SHA-384 checksum of the file's text (so databases migrated by
//! earlier builds validate), one transaction each. A test holds this list to the files in
//! `migrations/`, so a migration added there and not here fails it.

use sqlx::SqlSafeStr;
use sqlx::migrate::{MigrateError, Migration, MigrationType, Migrator};

use crate::error::{CoordinatorError, Result};

/// One migration file: version, description (the file name's after the version, `_` as
/// space, without `.sql`), and its text.
type Source = (i64, &'static str, &'static str);

/// `migrations/sqlite`, in version order.
const SQLITE: &[Source] = &[
    (
        1,
        "init",
        include_str!("../../../migrations/sqlite/0001_init.sql"),
    ),
    (
        2,
        "serving heartbeat",
        include_str!("../../../migrations/sqlite/0002_serving_heartbeat.sql"),
    ),
];

/// `migrations/postgres`, the same versions.
const POSTGRES: &[Source] = &[
    (
        1,
        "init",
        include_str!("../../../migrations/postgres/0001_init.sql"),
    ),
    (
        2,
        "serving heartbeat",
        include_str!("../../../migrations/postgres/0002_serving_heartbeat.sql"),
    ),
];

fn migrator(sources: &[Source]) -> Migrator {
    Migrator::with_migrations(
        sources
            .iter()
            .map(|&(version, description, sql)| {
                Migration::new(
                    version,
                    description.into(),
                    MigrationType::Simple,
                    sql.into_sql_str(),
                    false,
                )
            })
            .collect(),
    )
}

/// Runs `migrator` on `pool`; a database that holds a version this build does not know
/// (written by a newer dexopt) is a clear error, not sqlx's "previously applied but missing".
pub(crate) async fn run<'a, A>(migrator: &Migrator, pool: A) -> Result<()>
where
    A: sqlx::Acquire<'a>,
    <A::Connection as std::ops::Deref>::Target: sqlx::migrate::Migrate,
{
    let known = migrator.iter().map(|m| m.version).max().unwrap_or(0);
    migrator.run(pool).await.map_err(|e| match e {
        MigrateError::VersionMissing(version) if version > known => {
            CoordinatorError::NewerSchema { version, known }
        }
        e => CoordinatorError::Migration(e),
    })
}

/// For a command that only reads: the database must be at exactly this build's schema,
/// since migrating it would write, and a dexopt of the version that wrote it could then no
/// longer open it. `applied` is its highest applied version (`Some(None)` where none
/// succeeded), `None` where it holds no migrations table: no dexopt schema at all
/// ([`CoordinatorError::NoSchema`]).
pub(crate) fn check_current(migrator: &Migrator, applied: Option<Option<i64>>) -> Result<()> {
    let known = migrator.iter().map(|m| m.version).max().unwrap_or(0);
    // A migrations table with no successful row: a first migration that failed.
    let version = applied.ok_or(CoordinatorError::NoSchema)?.unwrap_or(0);
    match version.cmp(&known) {
        std::cmp::Ordering::Less => Err(CoordinatorError::OlderSchema { version, known }),
        std::cmp::Ordering::Greater => Err(CoordinatorError::NewerSchema { version, known }),
        std::cmp::Ordering::Equal => Ok(()),
    }
}

/// The highest migration applied, from sqlx's own table (`SELECT` only).
pub(crate) const APPLIED_VERSION: &str = "SELECT MAX(version) FROM _sqlx_migrations WHERE success";

/// [`check_current`] on `pool` with `migrator`, `table_exists` the dialect's query for whether
/// sqlx's table exists: `SELECT`s only. (A macro: the two dialects' pools and row types differ,
/// the steps do not.)
macro_rules! check_schema {
    ($pool:expr, $table_exists:expr, $migrator:expr) => {{
        let has_table: bool = sqlx::query_scalar($table_exists).fetch_one($pool).await?;
        let applied: Option<Option<i64>> = if has_table {
            Some(
                sqlx::query_scalar($crate::storage::migrations::APPLIED_VERSION)
                    .fetch_one($pool)
                    .await?,
            )
        } else {
            None
        };
        $crate::storage::migrations::check_current(&$migrator, applied)
    }};
}
pub(crate) use check_schema;

/// The SQLite dialect's migrator.
pub(crate) fn sqlite() -> Migrator {
    migrator(SQLITE)
}

/// The Postgres dialect's migrator.
pub(crate) fn postgres() -> Migrator {
    migrator(POSTGRES)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    /// The embedded list equals what `sqlx::migrate!` makes of the folder: its own resolver,
    /// field by field (the checksum is what an earlier build stored in every database).
    fn matches_folder(dialect: &str, embedded: Migrator) {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../migrations")
            .join(dialect);
        let resolved = sqlx::migrate::resolve_blocking(&dir).unwrap();
        let embedded: Vec<&Migration> = embedded.iter().collect();
        assert_eq!(
            embedded.len(),
            resolved.len(),
            "migrations/{dialect} and the embedded list differ in length"
        );
        for (ours, (theirs, path)) in embedded.into_iter().zip(&resolved) {
            let at = path.display();
            assert_eq!(ours.version, theirs.version, "{at}");
            assert_eq!(ours.description, theirs.description, "{at}");
            assert_eq!(ours.migration_type, theirs.migration_type, "{at}");
            assert_eq!(ours.sql.as_str(), theirs.sql.as_str(), "{at}");
            assert_eq!(ours.checksum, theirs.checksum, "{at}");
            assert_eq!(ours.no_tx, theirs.no_tx, "{at}");
        }
    }

    #[test]
    fn embedded_migrations_are_the_folders() {
        matches_folder("sqlite", sqlite());
        matches_folder("postgres", postgres());
        let versions = |s: &[Source]| s.iter().map(|m| m.0).collect::<Vec<_>>();
        assert_eq!(versions(SQLITE), versions(POSTGRES));
    }
}
