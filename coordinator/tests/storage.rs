//! One storage test suite, run against SQLite and a real Postgres server; each test gets its
//! own fresh database.

mod common;

use std::sync::Arc;

use dexopt_coordinator::error::CoordinatorError;
use dexopt_coordinator::storage::{EvaluationRecord, Inserted, IterationRecord, Storage};

fn eval(
    run_id: i64,
    iteration: u64,
    design: [f64; 3],
    anatomy: &str,
    value: f64,
) -> EvaluationRecord {
    EvaluationRecord {
        run_id,
        iteration,
        candidate: 0,
        anatomy_hash: anatomy.to_string(),
        budget: 1000 + iteration,
        seed: u64::MAX - iteration,
        design,
        rvdsa_sr: value,
        voxel_coverage: 0.5,
        left_rvdsa_sr: value,
        right_rvdsa_sr: value,
        left_voxel: 0.25,
        right_voxel: 0.75,
        speculative: false,
        worker: "w1".into(),
        elapsed_s: 1.5,
        result: "{}".into(),
        created_ms: 1,
    }
}

fn iteration(run_id: i64, i: u64, candidate: [f64; 3]) -> IterationRecord {
    IterationRecord {
        run_id,
        iteration: i,
        candidate,
        objective: 0.1 * i as f64,
        accepted: i.is_multiple_of(2),
        current: candidate,
        current_objective: 0.3,
        best: candidate,
        best_objective: 0.4,
        budget: 2000,
        temperature: 0.5,
        acceptance_temperature: 0.05,
        state: format!("{{\"i\":{i}}}"),
        created_ms: 2,
    }
}

async fn suite<S: Storage>(s: S) {
    // Runs.
    let r = s.get_or_create_run("alpha", "{\"a\":1}").await.unwrap();
    assert_eq!(r.status, "running");
    let again = s.get_or_create_run("alpha", "{\"a\":2}").await.unwrap();
    assert_eq!(
        (again.id, again.settings.as_str()),
        (r.id, "{\"a\":1}"),
        "existing settings win"
    );
    let b = s.get_or_create_run("beta", "{}").await.unwrap();
    assert_ne!(b.id, r.id);
    assert_eq!(s.list_runs().await.unwrap().len(), 2);
    assert!(s.get_run("gamma").await.unwrap().is_none());
    s.set_run_status(r.id, "failed", Some("boom"))
        .await
        .unwrap();
    let r2 = s.get_run("alpha").await.unwrap().unwrap();
    assert_eq!(
        (r2.status.as_str(), r2.error.as_deref()),
        ("failed", Some("boom"))
    );
    // The heartbeat its coordinators gave the run's workers: not known until written.
    assert_eq!(r.serving_heartbeat_ms, None);
    s.set_serving_heartbeat(r.id, 20_000).await.unwrap();
    assert_eq!(
        s.get_run("alpha")
            .await
            .unwrap()
            .unwrap()
            .serving_heartbeat_ms,
        Some(20_000)
    );
    s.set_serving_heartbeat(r.id, 100).await.unwrap();
    let listed: Vec<Option<u64>> = s
        .list_runs()
        .await
        .unwrap()
        .iter()
        .map(|r| r.serving_heartbeat_ms)
        .collect();
    assert_eq!(listed, vec![Some(100), None], "only that run");
    s.set_run_settings(r.id, "{\"a\":3}").await.unwrap();
    let r3 = s.get_run("alpha").await.unwrap().unwrap();
    assert_eq!((r3.id, r3.settings.as_str()), (r.id, "{\"a\":3}"));
    assert_eq!(
        s.get_run("beta").await.unwrap().unwrap().settings,
        "{}",
        "only that run"
    );

    // Anatomies.
    let blob: Vec<u8> = (0..100_000u32).map(|i| (i * 7 % 251) as u8).collect();
    s.put_anatomy("h1", "synthetic-0", &blob).await.unwrap();
    s.put_anatomy("h1", "synthetic-0", &blob).await.unwrap();
    assert_eq!(s.get_anatomy("h1").await.unwrap().unwrap(), blob);
    assert!(s.get_anatomy("nope").await.unwrap().is_none());

    // Evaluations: exact values, one per (iteration, design, anatomy).
    let d = [1.0 / 3.0, 50.0, f64::MIN_POSITIVE];
    let e = eval(r.id, 1, d, "h1", 0.1234567890123456);
    assert_eq!(s.insert_evaluation(&e).await.unwrap(), Inserted::New);
    match s
        .insert_evaluation(&eval(r.id, 1, d, "h1", 0.9))
        .await
        .unwrap()
    {
        Inserted::Existing(old) => {
            assert_eq!(*old, e);
            assert!(!old.same_scores(&eval(r.id, 1, d, "h1", 0.9)));
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(
        s.insert_evaluation(&eval(r.id, 1, d, "h2", 0.2))
            .await
            .unwrap(),
        Inserted::New
    );
    assert_eq!(
        s.insert_evaluation(&eval(r.id, 2, d, "h1", 0.2))
            .await
            .unwrap(),
        Inserted::New
    );
    let d2 = [d[0], d[1], 2.0 * f64::MIN_POSITIVE];
    assert_eq!(
        s.insert_evaluation(&eval(r.id, 1, d2, "h1", 0.3))
            .await
            .unwrap(),
        Inserted::New
    );
    assert_eq!(
        s.insert_evaluation(&eval(b.id, 1, d, "h1", 0.3))
            .await
            .unwrap(),
        Inserted::New
    );
    let all = s.evaluations(r.id).await.unwrap();
    assert_eq!(all.len(), 4);
    // The listing leaves the result JSON out; the full read has it, the rest equal.
    let full = s.evaluations_with_results(r.id).await.unwrap();
    assert_eq!(full.len(), 4);
    for (a, f) in all.iter().zip(&full) {
        assert!(a.result.is_empty());
        assert!(!f.result.is_empty());
        assert_eq!(
            *a,
            EvaluationRecord {
                result: String::new(),
                ..f.clone()
            }
        );
    }
    assert_eq!(full[0], e);
    assert_eq!(all[0].seed, u64::MAX - 1);
    assert_eq!(all[0].rvdsa_sr.to_bits(), 0.1234567890123456_f64.to_bits());
    assert_eq!(all[0].design.map(f64::to_bits), d.map(f64::to_bits));

    // Deciding iteration 1 for design d marks the other candidate of iteration 1 speculative.
    s.insert_iteration(&iteration(r.id, 1, d)).await.unwrap();
    s.insert_iteration(&iteration(r.id, 0, d2)).await.unwrap();
    let all = s.evaluations(r.id).await.unwrap();
    let spec: Vec<bool> = all.iter().map(|e| e.speculative).collect();
    assert_eq!(spec.iter().filter(|x| **x).count(), 1);
    assert!(
        all.iter()
            .any(|e| e.speculative && e.design == d2 && e.iteration == 1)
    );
    let its = s.iterations(r.id).await.unwrap();
    assert_eq!(
        its.iter().map(|i| i.iteration).collect::<Vec<_>>(),
        vec![0, 1]
    );
    // The same decision again (a restarted coordinator) is accepted; another is refused.
    let mut again = iteration(r.id, 1, d);
    again.created_ms = 99;
    s.insert_iteration(&again).await.unwrap();
    let err = s
        .insert_iteration(&iteration(r.id, 1, d2))
        .await
        .unwrap_err();
    assert!(
        matches!(
            err,
            dexopt_coordinator::error::CoordinatorError::IterationConflict { iteration: 1, .. }
        ),
        "{err}"
    );
    assert_eq!(s.iterations(r.id).await.unwrap()[1].candidate, d);
    assert_eq!(its[1], iteration(r.id, 1, d));
    assert!(s.iterations(b.id).await.unwrap().is_empty());

    // A result stored after its iteration was decided for another design is marked
    // speculative by the insert itself, whatever its writer thought (a coordinator that lost
    // its lock sees stale decisions); the decided design's own result is not, and neither is
    // one of an undecided iteration. The smallest subnormals tell the designs apart.
    for (design, anatomy, iteration, want) in [
        (d2, "h3", 1, true),
        (d, "h3", 1, false),
        (d2, "h3", 7, false),
    ] {
        let e = eval(r.id, iteration, design, anatomy, 0.4);
        assert_eq!(s.insert_evaluation(&e).await.unwrap(), Inserted::New);
        let stored = s.evaluations(r.id).await.unwrap();
        let got = stored
            .iter()
            .find(|x| x.design == design && x.anatomy_hash == anatomy && x.iteration == iteration)
            .unwrap();
        assert_eq!(got.speculative, want, "{design:?} at {iteration}");
    }
}

/// Many concurrent writers (the service handles submissions concurrently): no "database is
/// locked", nothing lost.
async fn concurrent<S: Storage>(s: S) {
    let s = Arc::new(s);
    let run = s.get_or_create_run("c", "{}").await.unwrap();
    let mut tasks = Vec::new();
    for w in 0..50u64 {
        let s = s.clone();
        tasks.push(tokio::spawn(async move {
            for j in 0..20u64 {
                let e = eval(run.id, j, [w as f64, 1.0, 2.0], "h", 0.01 * j as f64);
                assert_eq!(s.insert_evaluation(&e).await.unwrap(), Inserted::New);
                assert!(matches!(
                    s.insert_evaluation(&e).await.unwrap(),
                    Inserted::Existing(_)
                ));
            }
        }));
    }
    for t in tasks {
        t.await.unwrap();
    }
    assert_eq!(s.evaluations(run.id).await.unwrap().len(), 1000);
}

#[tokio::test]
async fn sqlite_suite() {
    suite(common::sqlite().await.0).await;
}

#[tokio::test]
async fn postgres_suite() {
    if let Some((s, _)) = common::postgres().await {
        suite(s).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sqlite_concurrent_writers() {
    concurrent(common::sqlite().await.0).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn postgres_concurrent_writers() {
    if let Some((s, _)) = common::postgres().await {
        concurrent(s).await;
    }
}

#[tokio::test]
async fn sqlite_corrupt_serving_heartbeat_is_an_error() {
    let (s, url) = common::sqlite().await;
    let r = s.get_or_create_run("odd", "{}").await.unwrap();
    let pool = sqlx::SqlitePool::connect(&url).await.unwrap();
    for bad in [0i64, -5, 600_001] {
        sqlx::query("UPDATE runs SET serving_heartbeat_ms = ? WHERE id = ?")
            .bind(bad)
            .bind(r.id)
            .execute(&pool)
            .await
            .unwrap();
        let err = s.get_run("odd").await.expect_err("a corrupt heartbeat");
        assert!(
            matches!(err, dexopt_coordinator::CoordinatorError::Corrupt(_))
                && err.to_string().contains("serving_heartbeat_ms"),
            "{bad}: {err}"
        );
    }
    pool.close().await;
}

/// Rows read back are checked as the service checks what it stores: a negative count, a
/// score outside its range or an infinite value is reported as corrupt (an infinite score
/// would otherwise be accepted by the optimiser, a candidate of -1 wrap to 2^64 - 1).
#[tokio::test]
async fn sqlite_corrupt_evaluation_and_iteration_rows_are_errors() {
    let (s, url) = common::sqlite().await;
    let r = s.get_or_create_run("odd", "{}").await.unwrap();
    s.insert_evaluation(&eval(r.id, 0, [1.0, 2.0, 3.0], "h", 0.5))
        .await
        .unwrap();
    s.insert_iteration(&iteration(r.id, 0, [1.0, 2.0, 3.0]))
        .await
        .unwrap();
    assert_eq!(s.evaluations(r.id).await.unwrap().len(), 1);
    let pool = sqlx::SqlitePool::connect(&url).await.unwrap();
    let set = |table: &'static str, column: &'static str, v: f64, pool: sqlx::SqlitePool| async move {
        // (Names from the table below, not from input.)
        sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE {table} SET {column} = ?"
        )))
        .bind(v)
        .execute(&pool)
        .await
        .unwrap();
    };
    let cases: [(&str, &str, f64, f64); 8] = [
        ("evaluations", "candidate", -1.0, 0.0),
        ("evaluations", "budget", -5.0, 1000.0),
        ("evaluations", "rvdsa_sr", f64::INFINITY, 0.5),
        ("evaluations", "left_rvdsa_sr", -0.25, 0.5),
        ("evaluations", "right_voxel", 1.5, 0.75),
        ("iterations", "best_objective", f64::NEG_INFINITY, 0.4),
        ("iterations", "temperature", -1.0, 0.5),
        ("iterations", "c2", f64::INFINITY, 2.0),
    ];
    for (table, column, bad, good) in cases {
        set(table, column, bad, pool.clone()).await;
        let err = if table == "evaluations" {
            s.evaluations(r.id).await.map(|_| ())
        } else {
            s.iterations(r.id).await.map(|_| ())
        }
        .expect_err(column);
        assert!(
            matches!(err, CoordinatorError::Corrupt(_)) && err.to_string().contains(column),
            "{table}.{column} = {bad}: {err}"
        );
        set(table, column, good, pool.clone()).await;
    }
    assert_eq!(s.evaluations(r.id).await.unwrap().len(), 1);
    assert_eq!(s.iterations(r.id).await.unwrap().len(), 1);
    pool.close().await;
}

#[tokio::test]
async fn sqlite_survives_reopening() {
    let (s, url) = common::sqlite().await;
    let r = s.get_or_create_run("persist", "{}").await.unwrap();
    s.insert_evaluation(&eval(r.id, 3, [1.0, 2.0, 3.0], "h", 0.5))
        .await
        .unwrap();
    drop(s);
    let s = dexopt_coordinator::storage::AnyStore::connect(&url)
        .await
        .unwrap();
    assert_eq!(s.evaluations(r.id).await.unwrap().len(), 1);
}

/// Evaluates `$body` with `$pool` a raw sqlx pool on the database at `$url` (either dialect;
/// a missing SQLite file is created), then closes the pool.
macro_rules! with_pool {
    ($url:expr, |$pool:ident| $body:expr) => {
        if $url.starts_with("sqlite") {
            let opts: sqlx::sqlite::SqliteConnectOptions = $url.parse().unwrap();
            let $pool = sqlx::SqlitePool::connect_with(opts.create_if_missing(true))
                .await
                .unwrap();
            let v = $body;
            $pool.close().await;
            v
        } else {
            let $pool = sqlx::PgPool::connect($url).await.unwrap();
            let v = $body;
            $pool.close().await;
            v
        }
    };
}

/// A database that a newer dexopt migrated further is refused with a message that says so
/// (sqlx alone says "migration 999 was previously applied but is missing"), on both.
async fn newer_schema_is_named(url: &str, insert: &str) {
    use dexopt_coordinator::CoordinatorError;
    raw(url, insert, false).await;
    let err = dexopt_coordinator::storage::AnyStore::connect(url)
        .await
        .expect_err("a newer schema");
    assert!(
        matches!(
            err,
            CoordinatorError::NewerSchema {
                version: 999,
                known: 2
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("newer dexopt"), "{err}");
}

#[tokio::test]
async fn sqlite_newer_schema_is_named() {
    let (s, url) = common::sqlite().await;
    drop(s);
    newer_schema_is_named(
        &url,
        "INSERT INTO _sqlx_migrations (version, description, success, checksum, execution_time) \
         VALUES (999, 'future', 1, x'00', 0)",
    )
    .await;
}

#[tokio::test]
async fn postgres_newer_schema_is_named() {
    if let Some((s, url)) = common::postgres().await {
        drop(s);
        newer_schema_is_named(
            &url,
            "INSERT INTO _sqlx_migrations (version, description, success, checksum, execution_time) \
             VALUES (999, 'future', true, '\\x00'::bytea, 0)",
        )
        .await;
    }
}

/// Runs `sql` on the database at `url` (either dialect), returning the first column of the
/// first row if `fetch` (a highest migration version), else nothing.
async fn raw(url: &str, sql: &str, fetch: bool) -> Option<i64> {
    let sql = sqlx::AssertSqlSafe(sql.to_string());
    with_pool!(url, |pool| if fetch {
        sqlx::query_scalar(sql).fetch_one(&pool).await.unwrap()
    } else {
        sqlx::query(sql).execute(&pool).await.unwrap();
        None
    })
}

/// A command that only reads (`runs`, `report run`) does not migrate a database of an older
/// schema (migrating would write, and the dexopt that wrote it could then no longer open it),
/// nor one that holds no dexopt schema (perhaps not the database meant): each is refused with
/// a message that says so, and its schema is left as it was. Once a writing command has
/// migrated it, it opens. On both.
async fn read_only_open_leaves_an_older_schema(url: &str, dialect: &str) {
    use dexopt_coordinator::CoordinatorError;
    use dexopt_coordinator::storage::AnyStore;
    let read_only = || async { AnyStore::connect_existing(url).await };
    if dialect == "sqlite" {
        // An empty file: no dexopt schema at all.
        raw(url, "SELECT 1", false).await;
    }
    let err = read_only().await.expect_err("no schema");
    assert!(matches!(err, CoordinatorError::NoSchema), "{err}");
    assert!(err.to_string().contains("no dexopt schema"), "{err}");
    // The schema of the first release: its migration alone.
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../migrations")
        .join(dialect);
    let all: Vec<sqlx::migrate::Migration> = sqlx::migrate::resolve_blocking(&dir)
        .unwrap()
        .into_iter()
        .map(|(m, _)| m)
        .collect();
    let known = all.iter().map(|m| m.version).max().unwrap();
    assert!(known >= 2, "the test needs a migration after the first");
    let first: Vec<sqlx::migrate::Migration> = all.into_iter().filter(|m| m.version == 1).collect();
    let older = sqlx::migrate::Migrator::with_migrations(first);
    with_pool!(url, |pool| older.run(&pool).await.unwrap());
    let version = "SELECT MAX(version) FROM _sqlx_migrations WHERE success";
    let err = read_only().await.expect_err("an older schema");
    assert!(
        matches!(err, CoordinatorError::OlderSchema { version: 1, known: k } if k == known),
        "{err}"
    );
    assert!(err.to_string().contains("only reads"), "{err}");
    assert_eq!(raw(url, version, true).await, Some(1), "left as it was");
    // A writing command migrates it; then reading works.
    let s = AnyStore::connect(url).await.unwrap();
    s.get_or_create_run("r", "{}").await.unwrap();
    drop(s);
    assert_eq!(raw(url, version, true).await, Some(known));
    let s = read_only().await.unwrap();
    assert_eq!(s.list_runs().await.unwrap().len(), 1);
}

#[tokio::test]
async fn sqlite_read_only_open_leaves_an_older_schema() {
    read_only_open_leaves_an_older_schema(&common::sqlite_path(), "sqlite").await;
}

#[tokio::test]
async fn postgres_read_only_open_leaves_an_older_schema() {
    if let Some(url) = common::postgres_empty().await {
        read_only_open_leaves_an_older_schema(&url, "postgres").await;
    }
}

/// Run locks: `a` and `b` are two handles on one database, as two coordinators would hold.
async fn locks<S: Storage>(a: S, b: S) {
    let r1 = a.get_or_create_run("locked", "{}").await.unwrap();
    let r2 = a.get_or_create_run("other", "{}").await.unwrap();
    let l1 = a.lock_run(r1.id).await.unwrap().expect("a free run locks");
    assert_eq!(l1.run_id(), r1.id);
    assert!(
        b.lock_run(r1.id).await.unwrap().is_none(),
        "a second holder"
    );
    assert!(
        a.lock_run(r1.id).await.unwrap().is_none(),
        "the same handle again"
    );
    // Another run of the same database is independent.
    let l2 = b.lock_run(r2.id).await.unwrap().expect("another run locks");
    drop(l1);
    // Postgres releases a closed connection's locks as the server notices it: poll.
    let t0 = std::time::Instant::now();
    let again = loop {
        if let Some(l) = b.lock_run(r1.id).await.unwrap() {
            break l;
        }
        assert!(
            t0.elapsed() < std::time::Duration::from_secs(60),
            "a dropped lock was never released"
        );
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    };
    assert!(a.lock_run(r1.id).await.unwrap().is_none());
    drop((again, l2));
}

#[tokio::test]
async fn sqlite_run_locks() {
    let (a, url) = common::sqlite().await;
    let b = dexopt_coordinator::storage::SqliteStore::connect(&url)
        .await
        .unwrap();
    locks(a, b).await;
}

/// Two names of one database file (here a symlink beside it) share its locks: they live
/// beside the real path (without that, `other.db.locks/` and `test.db.locks/` differ).
#[cfg(unix)]
#[tokio::test]
async fn sqlite_run_locks_through_a_symlink() {
    let (a, url) = common::sqlite().await;
    let path = std::path::PathBuf::from(url.trim_start_matches("sqlite://"));
    let link = path.with_file_name("other.db");
    std::os::unix::fs::symlink(&path, &link).unwrap();
    let other = format!("sqlite://{}", link.display());
    let b = dexopt_coordinator::storage::SqliteStore::connect(&other)
        .await
        .unwrap();
    locks(a, b).await;
}

#[tokio::test]
async fn sqlite_in_memory_run_locks() {
    let a = dexopt_coordinator::storage::SqliteStore::connect("sqlite::memory:")
        .await
        .unwrap();
    locks(a.clone(), a).await;
}

/// A lock file removed under a live holder: a second coordinator could now lock a new file,
/// so the first must learn that its lock is gone.
#[tokio::test]
async fn sqlite_lost_run_lock_is_detected() {
    let (a, url) = common::sqlite().await;
    let run = a.get_or_create_run("lost", "{}").await.unwrap();
    let lock = a.lock_run(run.id).await.unwrap().expect("a free run locks");
    lock.ensure_held().await.expect("a fresh lock is held");
    let db = url.strip_prefix("sqlite://").unwrap();
    std::fs::remove_dir_all(format!("{db}.locks")).unwrap();
    let err = lock.ensure_held().await.expect_err("the lock file is gone");
    assert!(
        matches!(err, CoordinatorError::RunLockLost { run_id, .. } if run_id == run.id),
        "{err}"
    );
    let b = dexopt_coordinator::storage::SqliteStore::connect(&url)
        .await
        .unwrap();
    let other = b.lock_run(run.id).await.unwrap().expect("a new file locks");
    other.ensure_held().await.unwrap();
    assert!(
        lock.ensure_held().await.is_err(),
        "replaced by another file"
    );
}

/// A Postgres lock whose connection the server ended (a restart, `pg_terminate_backend`).
#[tokio::test]
async fn postgres_lost_run_lock_is_detected() {
    let Some((a, url)) = common::postgres().await else {
        return;
    };
    let run = a.get_or_create_run("lost", "{}").await.unwrap();
    let lock = a.lock_run(run.id).await.unwrap().expect("a free run locks");
    lock.ensure_held().await.expect("a fresh lock is held");
    let admin = sqlx::PgPool::connect(&url).await.unwrap();
    let ended: Vec<bool> = sqlx::query_scalar(
        "SELECT pg_terminate_backend(pid) FROM pg_locks WHERE locktype = 'advisory' \
         AND classid = 1684371568 AND objid::bigint = $1",
    )
    .bind(run.id)
    .fetch_all(&admin)
    .await
    .unwrap();
    assert_eq!(ended, vec![true], "one lock connection ended");
    let err = lock
        .ensure_held()
        .await
        .expect_err("its connection is gone");
    assert!(
        matches!(err, CoordinatorError::RunLockLost { run_id, .. } if run_id == run.id),
        "{err}"
    );
    // The run is free for the next coordinator.
    let b = dexopt_coordinator::storage::PgStore::connect(&url)
        .await
        .unwrap();
    let t0 = std::time::Instant::now();
    while b.lock_run(run.id).await.unwrap().is_none() {
        assert!(t0.elapsed() < std::time::Duration::from_secs(60));
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    admin.close().await;
}

#[tokio::test]
async fn postgres_run_locks() {
    if let Some((a, url)) = common::postgres().await {
        let b = dexopt_coordinator::storage::PgStore::connect(&url)
            .await
            .unwrap();
        locks(a, b).await;
    }
}
