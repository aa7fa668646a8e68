//! The exclusive right to drive one run: at most one coordinator decides a run's iterations.
//!
//! Locks are bound to the holder's process (or connection), never to a lease that must expire:
//! a coordinator killed with `kill -9` releases its run at once, so a resume right after a
//! crash is not refused, while a second coordinator started by mistake on a live run is.
//!
//! - **Postgres**: a session-level advisory lock (`pg_try_advisory_lock`) held on a connection
//!   taken out of the pool for the lock's lifetime. The server releases it when that
//!   connection closes, which a dying process's kernel does for it.
//! - **SQLite file**: an OS file lock (`flock` on Unix) on `<database>.locks/run-<id>.lock`,
//!   released by the kernel when the process exits. Two opens of the file in one process
//!   conflict too (the lock belongs to the open file description), so two stores in one test
//!   process behave as two coordinators would.
//! - **SQLite in memory**: only this process can see the database; a set of locked run ids
//!   shared by the store's clones.
//!
//! A lock can be lost while its holder lives: a Postgres server restarted, the lock's
//! connection cut or terminated (`pg_terminate_backend`), or a SQLite lock directory deleted
//! (a second opener would then lock a new file). [`RunLock::ensure_held`] tells, and the
//! driver asks it before every decision it writes, so a coordinator that has lost its run
//! stops instead of writing beside the next holder. The iteration-conflict check of
//! `insert_iteration` stays as the second line of defence (for a loss between the two).

use std::collections::HashSet;
use std::fs::{File, OpenOptions, TryLockError};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use crate::error::{CoordinatorError, Result};

/// Advisory-lock key space of dexopt runs: ASCII "dexp" in the high half, the run id in the
/// low half (run ids are database serials, far below 2^32).
const PG_LOCK_BASE: i64 = 0x6465_7870_i64 << 32;

/// The Postgres advisory-lock key of a run.
pub(super) fn pg_key(run_id: i64) -> i64 {
    PG_LOCK_BASE ^ (run_id & 0xffff_ffff)
}

/// A held run lock; dropping it releases the run.
#[derive(Debug)]
pub struct RunLock {
    run_id: i64,
    held: Held,
}

#[derive(Debug)]
enum Held {
    /// The advisory lock lives as long as this connection (closed on drop).
    Postgres(tokio::sync::Mutex<sqlx::PgConnection>),
    /// The OS lock lives as long as this open file, found at `path` while nobody removes it.
    File {
        file: File,
        path: PathBuf,
    },
    Memory(Arc<Mutex<HashSet<i64>>>),
}

/// The advisory lock of `$1` (a `bigint` key: its high and low halves as `classid` and
/// `objid`, `objsubid` 1) held by this very connection.
const PG_HOLDS_LOCK: &str = "SELECT EXISTS (SELECT 1 FROM pg_locks WHERE locktype = 'advisory' \
     AND granted AND pid = pg_backend_pid() AND objsubid = 1 \
     AND classid::bigint = ($1::bigint >> 32) AND objid::bigint = ($1::bigint & 4294967295))";

impl RunLock {
    pub fn run_id(&self) -> i64 {
        self.run_id
    }

    pub(super) fn postgres(run_id: i64, conn: sqlx::PgConnection) -> Self {
        Self {
            run_id,
            held: Held::Postgres(tokio::sync::Mutex::new(conn)),
        }
    }

    /// Takes the file lock of `run_id` next to the SQLite database at `db`; `None` if another
    /// holder has it.
    pub(super) fn file(db: &Path, run_id: i64) -> Result<Option<Self>> {
        let mut dir = db.as_os_str().to_owned();
        dir.push(".locks");
        let dir = std::path::PathBuf::from(dir);
        let io = |path: &Path, e: std::io::Error| CoordinatorError::Io {
            path: path.display().to_string(),
            reason: e.to_string(),
        };
        std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
        let path = dir.join(format!("run-{run_id}.lock"));
        // The file is never removed: deleting a lock file races with a second opener.
        let file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|e| io(&path, e))?;
        match file.try_lock() {
            Ok(()) => Ok(Some(Self {
                run_id,
                held: Held::File { file, path },
            })),
            Err(TryLockError::WouldBlock) => Ok(None),
            Err(TryLockError::Error(e)) => Err(io(&path, e)),
        }
    }

    /// Takes `run_id` in an in-process set; `None` if it is taken.
    pub(super) fn memory(set: &Arc<Mutex<HashSet<i64>>>, run_id: i64) -> Option<Self> {
        let mut s = set.lock().unwrap_or_else(|e| e.into_inner());
        s.insert(run_id).then(|| Self {
            run_id,
            held: Held::Memory(set.clone()),
        })
    }

    /// Whether the lock is still held; [`CoordinatorError::RunLockLost`] if not (or if that
    /// cannot be told: a Postgres lock whose connection fails is as good as gone).
    pub async fn ensure_held(&self) -> Result<()> {
        let lost = |reason: String| CoordinatorError::RunLockLost {
            run_id: self.run_id,
            reason,
        };
        match &self.held {
            Held::Postgres(conn) => {
                let mut conn = conn.lock().await;
                let held: bool = sqlx::query_scalar(PG_HOLDS_LOCK)
                    .bind(pg_key(self.run_id))
                    .fetch_one(&mut *conn)
                    .await
                    .map_err(|e| lost(format!("its Postgres connection failed: {e}")))?;
                if held {
                    Ok(())
                } else {
                    Err(lost("its Postgres connection no longer holds it".into()))
                }
            }
            Held::File { file, path } => same_file(file, path).map_err(lost),
            Held::Memory(_) => Ok(()),
        }
    }
}

/// Whether `path` still names the open `file` (else a new opener could lock another file).
#[cfg(unix)]
fn same_file(file: &File, path: &Path) -> std::result::Result<(), String> {
    use std::os::unix::fs::MetadataExt;
    let open = file.metadata().map_err(|e| e.to_string())?;
    match std::fs::metadata(path) {
        Ok(m) if m.dev() == open.dev() && m.ino() == open.ino() => Ok(()),
        Ok(_) => Err(format!("{} was replaced by another file", path.display())),
        Err(e) => Err(format!("{} is gone: {e}", path.display())),
    }
}

#[cfg(not(unix))]
fn same_file(_file: &File, path: &Path) -> std::result::Result<(), String> {
    if path.exists() {
        Ok(())
    } else {
        Err(format!("{} is gone", path.display()))
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        if let Held::Memory(set) = &self.held {
            set.lock()
                .unwrap_or_else(|e| e.into_inner())
                .remove(&self.run_id);
        }
    }
}
