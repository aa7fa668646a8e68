//! Setting up a run: resolving its anatomies, creating it in the database or resuming it
//! (refusing conflicting settings), and the hub its service and driver share.

use std::collections::HashMap;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use dexopt_common::anatomy;
use tokio::sync::mpsc;

use crate::error::{CoordinatorError, Result};
use crate::hub::{DriverEvent, Hub, Progress};
use crate::scheduler::Scheduler;
use crate::settings::{RunAnatomy, RunSettings};
use crate::storage::{RunLock, Storage};

/// The longest heartbeat interval a coordinator may ask for (and the longest a run's stored
/// one may be: `storage::rows::run`).
pub const MAX_HEARTBEAT_MS: u64 = 600_000;

/// Service timing: heartbeats, and leases that expire after this many missed heartbeats.
#[derive(Clone, Copy, Debug)]
pub struct Timing {
    pub heartbeat_ms: u64,
    pub missed_heartbeats: u32,
    pub max_failures: u32,
    /// How long a starting coordinator waits for the run's lock before giving up: a resume
    /// right after a crash may find the database not yet done releasing it.
    pub lock_wait_ms: u64,
    /// How often the driver makes sure it still holds the run's lock while it waits for
    /// results (it also does before every decision it writes).
    pub lock_check_ms: u64,
    /// Whether a predecessor's workers can reach this coordinator (`dexopt coordinator`).
    /// `dexopt optimize`'s in-process workers talk to a private port that no other worker
    /// finds, so such a coordinator never lowers the run's stored heartbeat interval
    /// ([`Hub::heartbeat_to_settle`]).
    pub remote_workers: bool,
}

impl Default for Timing {
    fn default() -> Self {
        Self {
            heartbeat_ms: 2_000,
            missed_heartbeats: 3,
            max_failures: 3,
            lock_wait_ms: 5_000,
            lock_check_ms: 30_000,
            remote_workers: true,
        }
    }
}

impl Timing {
    /// Bounds that keep every lease and wait representable (a heartbeat of hours would
    /// also make a lost worker's job wait that long).
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: &str| {
            Err(CoordinatorError::InvalidSetting {
                field,
                reason: reason.to_string(),
            })
        };
        if !(1..=MAX_HEARTBEAT_MS).contains(&self.heartbeat_ms) {
            return bad("heartbeat_ms", "must be in 1 ..= 600000 (10 minutes)");
        }
        if !(1..=1000).contains(&self.missed_heartbeats) {
            return bad("missed_heartbeats", "must be in 1 ..= 1000");
        }
        if self.max_failures == 0 {
            return bad("max_failures", "must be at least 1");
        }
        if self.lock_wait_ms > 86_400_000 || !(1..=86_400_000).contains(&self.lock_check_ms) {
            return bad(
                "lock_wait_ms",
                "waits must be at most a day (lock_check_ms at least 1)",
            );
        }
        Ok(())
    }
}

/// Loads anatomies by name (synthetic-N, manifests, blobs) into `(RunAnatomy, blob)`.
pub fn resolve_anatomies(names: &[String]) -> Result<Vec<(RunAnatomy, Vec<u8>)>> {
    resolve_anatomies_for(names, &dexopt_common::robot::RobotModel::default())
}

/// [`resolve_anatomies`] for a run of `robot`: each anatomy must have been preprocessed for
/// a robot of its reach and tube radii (see `PreprocessSettings::admits`).
pub fn resolve_anatomies_for(
    names: &[String],
    robot: &dexopt_common::robot::RobotModel,
) -> Result<Vec<(RunAnatomy, Vec<u8>)>> {
    names
        .iter()
        .map(|n| {
            let a = anatomy::load(n)?;
            a.settings
                .admits(robot)
                .map_err(|reason| CoordinatorError::InvalidSetting {
                    field: "robot",
                    reason: format!("{reason} (anatomy '{n}')"),
                })?;
            Ok((
                RunAnatomy {
                    name: n.clone(),
                    hash: a.hash.clone(),
                },
                a.to_bytes(),
            ))
        })
        .collect()
}

/// Takes run `run_id`'s lock, polling for up to `wait_ms`.
async fn lock_run<S: Storage>(store: &S, run_id: i64, name: &str, wait_ms: u64) -> Result<RunLock> {
    let deadline = tokio::time::Instant::now() + Duration::from_millis(wait_ms);
    loop {
        if let Some(lock) = store.lock_run(run_id).await? {
            return Ok(lock);
        }
        if tokio::time::Instant::now() >= deadline {
            return Err(CoordinatorError::RunLocked {
                run: name.to_string(),
            });
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// The last decided iteration of run `run_id` (0 also before any decision: iteration 0 is the
/// initial design's evaluation, not a design iteration).
pub async fn last_decided<S: Storage>(store: &S, run_id: i64) -> Result<u64> {
    Ok(store
        .iterations(run_id)
        .await?
        .iter()
        .map(|r| r.iteration)
        .max()
        .unwrap_or(0))
}

/// Creates or resumes the run `name`; returns its hub and the driver's event receiver.
pub async fn open_run<S: Storage>(
    store: &S,
    name: &str,
    settings: RunSettings,
    blobs: Vec<Vec<u8>>,
    timing: Timing,
) -> Result<(Arc<Hub>, mpsc::UnboundedReceiver<DriverEvent>)> {
    settings.validate()?;
    timing.validate()?;
    if settings.budget.step == 0 {
        tracing::warn!(
            "budget step 0: every iteration evaluates at the same node budget, so the \
             optimiser loses the asymptotic guarantee of a growing budget (SPEC section 6)"
        );
    }
    if settings.asa.uniform_probability == 0.0 {
        tracing::warn!(
            "uniform probability 0: no uniform candidates, so not every neighbourhood is \
             sampled infinitely often (SPEC section 6)"
        );
    }
    if name.is_empty() || name.len() > 200 {
        return Err(CoordinatorError::InvalidSetting {
            field: "run",
            reason: "a run name of 1 to 200 characters is needed".into(),
        });
    }
    let json = serde_json::to_string(&settings).expect("settings serialise");
    let created = store.get_or_create_run(name, &json).await?;
    // Before anything is written: a second coordinator must not touch a live run.
    let lock = lock_run(store, created.id, name, timing.lock_wait_ms).await?;
    // Read again under the lock: the previous holder may have changed the status or the
    // settings while this one waited.
    let rec = store
        .get_run(name)
        .await?
        .ok_or_else(|| CoordinatorError::UnknownRun(name.to_string()))?;
    let stored: RunSettings = serde_json::from_str(&rec.settings)
        .map_err(|e| CoordinatorError::Corrupt(format!("run '{name}' settings: {e}")))?;
    if let Some(detail) = stored.conflict(&settings) {
        return Err(CoordinatorError::SettingsConflict {
            run: name.to_string(),
            detail,
        });
    }
    if settings.iterations < stored.iterations {
        // Fewer iterations than before: refused below what is already decided, which the
        // driver would otherwise take for a finished run (and tell the workers so).
        let decided = last_decided(store, rec.id).await?;
        if settings.iterations < decided {
            return Err(CoordinatorError::SettingsConflict {
                run: name.to_string(),
                detail: format!(
                    "iterations: {decided} are already decided, so the run cannot end at {} \
                     (it was started with {}; ask for at least {decided})",
                    settings.iterations, stored.iterations
                ),
            });
        }
    }
    if stored.iterations != settings.iterations {
        // A resume with another iteration count (the identity matched): the report and a
        // later resume read the count from here.
        store.set_run_settings(rec.id, &json).await?;
    }
    if rec.status != "running" {
        store.set_run_status(rec.id, "running", None).await?;
    }
    // Busy workers of a predecessor with a longer heartbeat first call back at that interval:
    // keep the longer one stored until they have had the time to (`driver::drive` lowers it),
    // so that a coordinator restarted again meanwhile waits for it too.
    let predecessor_heartbeat_ms = rec.serving_heartbeat_ms.unwrap_or(0);
    let stored_heartbeat = predecessor_heartbeat_ms.max(timing.heartbeat_ms);
    if rec.serving_heartbeat_ms != Some(stored_heartbeat) {
        store
            .set_serving_heartbeat(rec.id, stored_heartbeat)
            .await?;
    }
    let mut anatomies = Vec::new();
    for (a, blob) in settings.anatomies.iter().zip(blobs) {
        store.put_anatomy(&a.hash, &a.name, &blob).await?;
        anatomies.push((a.hash.clone(), Arc::new(blob)));
    }
    let (tx, rx) = mpsc::unbounded_channel();
    let lease =
        Duration::from_millis(timing.heartbeat_ms * u64::from(timing.missed_heartbeats.max(1)));
    let hub = Hub {
        run_id: rec.id,
        run_name: name.to_string(),
        run_tag: crate::hub::run_tag(name, &settings),
        settings,
        anatomies,
        scheduler: Mutex::new(Scheduler::new(lease, timing.max_failures)),
        events: tx,
        finished: AtomicBool::new(false),
        loaded: AtomicBool::new(false),
        decided: Mutex::new(HashMap::new()),
        decision: tokio::sync::RwLock::new(()),
        candidates: Mutex::new(Default::default()),
        progress: Mutex::new(Progress::default()),
        heartbeat_ms: timing.heartbeat_ms,
        predecessor_heartbeat_ms,
        settles_heartbeat: timing.remote_workers,
        lock_check_ms: timing.lock_check_ms,
        lock: Mutex::new(Some(lock)),
    };
    Ok((Arc::new(hub), rx))
}
