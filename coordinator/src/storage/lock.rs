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
//! The iteration-conflict check of `insert_iteration` stays as the second line of defence
//! (a Postgres connection lost to the network drops its lock silently).

use std::collections::HashSet;
use std::fs::{File, OpenOptions, TryLockError};
use std::path::Path;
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
    Postgres(#[allow(dead_code)] Mutex<sqlx::PgConnection>),
    /// The OS lock lives as long as this open file.
    File(#[allow(dead_code)] File),
    Memory(Arc<Mutex<HashSet<i64>>>),
}

impl RunLock {
    pub fn run_id(&self) -> i64 {
        self.run_id
    }

    pub(super) fn postgres(run_id: i64, conn: sqlx::PgConnection) -> Self {
        Self {
            run_id,
            held: Held::Postgres(Mutex::new(conn)),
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
                held: Held::File(file),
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
