//! State shared by the gRPC service and the run driver.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use dexopt_worker::convert::JobSpec;
use tokio::sync::mpsc;

use crate::asa::evaluation_seed;
use crate::scheduler::Scheduler;
use crate::settings::RunSettings;
use crate::storage::EvaluationRecord;

/// What the service tells the driver.
#[derive(Debug)]
pub enum DriverEvent {
    /// A new evaluation was stored.
    Evaluated(Box<EvaluationRecord>),
    /// A job failed for good.
    JobFailed {
        job_id: String,
        attempts: u32,
        error: String,
    },
    /// A worker registered or leases expired: re-check the speculation depth.
    Capacity,
}

/// A snapshot for `GetStatus`, logs and metrics.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Progress {
    pub iteration: u64,
    pub iterations: u64,
    pub best_objective: f64,
    pub best_design: [f64; 3],
    pub current_design: [f64; 3],
    pub temperature: f64,
    pub acceptance_temperature: f64,
    pub evaluations: u64,
    pub evaluations_per_s: f64,
    pub accepted: u64,
}

/// The candidate number of every (iteration, design key): the order in which designs of an
/// iteration were first generated (or, for a result of a job this coordinator does not hold,
/// first seen), loaded from the store on resume, so one design keeps one number.
#[derive(Debug, Default)]
pub struct CandidateNumbers {
    by_design: HashMap<(u64, String), u64>,
    next: HashMap<u64, u64>,
}

impl CandidateNumbers {
    /// A stored number (resume).
    pub fn record(&mut self, iteration: u64, design_key: &str, n: u64) {
        self.by_design
            .entry((iteration, design_key.to_string()))
            .or_insert(n);
        let next = self.next.entry(iteration).or_default();
        *next = (*next).max(n + 1);
    }

    /// The design's number, assigning the next one if it has none.
    pub fn number(&mut self, iteration: u64, design_key: &str) -> u64 {
        if let Some(&n) = self.by_design.get(&(iteration, design_key.to_string())) {
            return n;
        }
        let next = self.next.entry(iteration).or_default();
        let n = *next;
        *next += 1;
        self.by_design
            .insert((iteration, design_key.to_string()), n);
        n
    }
}

/// Called after every decided iteration.
pub type ProgressFn = Box<dyn Fn(&Progress) + Send>;

pub struct Hub {
    pub run_id: i64,
    pub run_name: String,
    /// Prefix of this run's job ids ([`run_tag`]): a result or heartbeat for another run's
    /// job is refused, not stored under this one.
    pub run_tag: String,
    pub settings: RunSettings,
    /// Anatomy blobs by hash, in run order.
    pub anatomies: Vec<(String, Arc<Vec<u8>>)>,
    pub scheduler: Mutex<Scheduler>,
    pub events: mpsc::UnboundedSender<DriverEvent>,
    pub finished: AtomicBool,
    /// Set by the driver once it has loaded the stored run (`decided`, candidate numbers):
    /// until then a submission could not tell a discarded candidate or number a design, so
    /// it is refused as `unavailable` (workers retry).
    pub loaded: AtomicBool,
    /// The decided candidate of every decided iteration (design key), for marking late
    /// results of discarded candidates as speculative.
    pub decided: Mutex<HashMap<u64, String>>,
    /// Held for reading by a submission from its `is_discarded` test to its insert, and for
    /// writing by the driver while it stores a decision and records it in `decided`: so a
    /// result is either stored before the decision's transaction (which marks it
    /// speculative) or tested after `decided` has the decision.
    pub decision: tokio::sync::RwLock<()>,
    pub candidates: Mutex<CandidateNumbers>,
    pub progress: Mutex<Progress>,
    pub heartbeat_ms: u64,
    /// The heartbeat interval stored for the run when this coordinator opened it (0 if none):
    /// a predecessor's busy workers first call back at that interval, so the reconnect window
    /// covers it until [`Hub::heartbeat_to_settle`].
    pub predecessor_heartbeat_ms: u64,
    /// [`crate::run::Timing::remote_workers`].
    pub settles_heartbeat: bool,
    /// [`crate::run::Timing::lock_check_ms`].
    pub lock_check_ms: u64,
    /// This coordinator's exclusive right to the run, taken by `open_run`: the driver holds
    /// it while it runs (so a driver that ends or is aborted releases the run), the hub
    /// until then.
    pub lock: Mutex<Option<crate::storage::RunLock>>,
}

impl Hub {
    pub fn anatomy_position(&self, hash: &str) -> Option<usize> {
        self.anatomies.iter().position(|(h, _)| h == hash)
    }

    pub fn anatomy_blob(&self, hash: &str) -> Option<Arc<Vec<u8>>> {
        self.anatomies
            .iter()
            .find(|(h, _)| h == hash)
            .map(|(_, b)| b.clone())
    }

    pub fn is_loaded(&self) -> bool {
        self.loaded.load(Ordering::SeqCst)
    }

    pub fn is_finished(&self) -> bool {
        self.finished.load(Ordering::SeqCst)
    }

    /// After the run is over: waits until every live worker has been told so by a lease
    /// reply (busy workers learn of their cancelled jobs at their next heartbeat, stop within
    /// one planner batch and then poll), or until `max` has passed. A worker that never hears
    /// it would wait for a coordinator that is gone.
    ///
    /// Two workers must not be missed. One that has not called yet: a coordinator restarted
    /// on a run whose remaining evaluations were all stored can finish before its workers,
    /// backing off, call again; so the wait lasts at least the reconnect window
    /// ([`dexopt_worker::job_loop::reconnect_window`]) from `serving_since`, when the server
    /// began to listen. And one that is slow: a worker counts as live for the lease timeout
    /// plus that window since it was last heard from, not the lease timeout alone, because
    /// on a loaded machine a live worker's heartbeats can come late.
    ///
    /// The window covers a predecessor whose connections were reset (a killed process, a
    /// restarted container): a busy worker first calls at its next heartbeat, at the interval
    /// it was given before, which the run's stored heartbeat keeps (so a restart with a shorter
    /// `--heartbeat-ms` waits for the longer one). After the loss of a host, whose connections
    /// hang until HTTP/2 keep-alive gives up (about 40 s), a worker can still miss the end; it
    /// then retries until it is stopped (docs/DEPLOY.md, "Stopping").
    pub async fn wait_until_workers_told(
        &self,
        serving_since: std::time::Instant,
        max: std::time::Duration,
    ) {
        let window = self.reconnect_window();
        let live = window + self.scheduler.lock().unwrap().lease_timeout();
        let start = std::time::Instant::now();
        loop {
            let now = std::time::Instant::now();
            let told = now.duration_since(serving_since) >= window
                && self.scheduler.lock().unwrap().all_told_finished(now, live);
            if told || start.elapsed() >= max {
                return;
            }
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
    }

    /// The longest [`Hub::wait_until_workers_told`] should wait at the end of a run: the lease
    /// timeout plus two reconnect windows plus 5 s. It only matters for a worker that calls
    /// but is never told; a killed one stops counting as live after the lease timeout plus
    /// the reconnect window.
    pub fn end_wait_bound(&self) -> std::time::Duration {
        let lease = self.scheduler.lock().unwrap().lease_timeout();
        lease + 2 * self.reconnect_window() + std::time::Duration::from_secs(5)
    }

    /// [`dexopt_worker::job_loop::reconnect_window`] for the longer of this coordinator's
    /// heartbeat interval and its predecessor's.
    pub fn reconnect_window(&self) -> std::time::Duration {
        dexopt_worker::job_loop::reconnect_window(std::time::Duration::from_millis(
            self.heartbeat_ms.max(self.predecessor_heartbeat_ms),
        ))
    }

    /// The heartbeat interval to store for the run once this coordinator has served for
    /// `serving_for`: its own, when the predecessor's was longer (stored at the start) and
    /// no worker can still be calling at the predecessor's interval. A busy worker of the
    /// predecessor calls within the reconnect window, registers again, and from then on
    /// calls at this coordinator's interval (a worker of an earlier build only after one more
    /// call at the old one, hence the extra interval). `None`: nothing to change (yet), or a
    /// coordinator that a predecessor's workers cannot reach ([`Hub::settles_heartbeat`]).
    pub fn heartbeat_to_settle(&self, serving_for: std::time::Duration) -> Option<u64> {
        let settled = self.reconnect_window()
            + std::time::Duration::from_millis(self.predecessor_heartbeat_ms);
        (self.settles_heartbeat
            && self.predecessor_heartbeat_ms > self.heartbeat_ms
            && serving_for >= settled)
            .then_some(self.heartbeat_ms)
    }

    /// The job that evaluates `design` on anatomy `pos` for `iteration`.
    pub fn job(
        &self,
        iteration: u64,
        candidate: u64,
        design: dexopt_common::robot::Design,
        pos: usize,
    ) -> JobSpec {
        let key = EvaluationRecord::design_key(&design.to_array());
        JobSpec {
            job_id: self.job_id(iteration, pos, &key),
            run: self.run_name.clone(),
            iteration,
            candidate,
            anatomy_hash: self.anatomies[pos].0.clone(),
            request: dexopt_worker::EvalRequest {
                design,
                budget: self.settings.budget.at(iteration),
                seed: evaluation_seed(self.settings.seed, iteration),
                planner: self.settings.planner,
                objective: self.settings.objective,
            },
            robot: self.settings.robot,
        }
    }

    /// The id of the job for `(iteration, anatomy position, design key)`.
    pub fn job_id(&self, iteration: u64, pos: usize, design_key: &str) -> String {
        job_id(&self.run_tag, iteration, pos, design_key)
    }

    /// Whether a result for `(iteration, design)` belongs to a discarded candidate.
    pub fn is_discarded(&self, iteration: u64, design_key: &str) -> bool {
        self.decided
            .lock()
            .unwrap()
            .get(&iteration)
            .is_some_and(|k| k != design_key)
    }
}

/// `r` and 12 hex digits of SHA-256 over the run's name and the identity of its settings
/// (all but the iteration count, which a resume may extend): the same for every restart of
/// one run, different for another run on the same deployment (another name, or other
/// settings), whose jobs can otherwise have the same iteration, anatomy and design.
pub fn run_tag(name: &str, settings: &RunSettings) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update(name.as_bytes());
    h.update([0]);
    h.update(serde_json::to_string(&settings.identity()).expect("settings serialise"));
    let d = h.finalize();
    format!("r{}", hex::encode(&d[..6]))
}

/// `<run tag>-i<iteration>-a<anatomy position>-<design key>`: stable across coordinator
/// restarts.
pub fn job_id(run_tag: &str, iteration: u64, pos: usize, design_key: &str) -> String {
    format!("{run_tag}-i{iteration}-a{pos}-{design_key}")
}

/// A parsed job id.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct JobKey {
    pub run_tag: String,
    pub iteration: u64,
    pub pos: usize,
    pub design_key: String,
}

/// Parses a job id (see [`job_id`]).
pub fn parse_job_id(id: &str) -> Option<JobKey> {
    let (tag, rest) = id.split_once('-')?;
    // Lower-case, as `run_tag` and `design_key` write them.
    let hex = |s: &str, n: usize| {
        s.len() == n && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
    };
    if !tag.strip_prefix('r').is_some_and(|t| hex(t, 12)) {
        return None;
    }
    let rest = rest.strip_prefix('i')?;
    let (it, rest) = rest.split_once("-a")?;
    let (pos, key) = rest.split_once('-')?;
    if !hex(key, 48) {
        return None;
    }
    let parsed = JobKey {
        run_tag: tag.to_string(),
        iteration: it.parse().ok()?,
        pos: pos.parse().ok()?,
        design_key: key.to_string(),
    };
    // Only the spelling `job_id` writes: an alias (`i+7`, `i007`, upper-case hex) would store
    // the right row but never complete the job it names, which would be evaluated again.
    (job_id(
        &parsed.run_tag,
        parsed.iteration,
        parsed.pos,
        &parsed.design_key,
    ) == id)
        .then_some(parsed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_design_keeps_its_candidate_number() {
        let mut c = CandidateNumbers::default();
        // Loaded from the store: iteration 3 had designs numbered 0 and 2.
        c.record(3, "a", 0);
        c.record(3, "c", 2);
        c.record(3, "a", 5);
        assert_eq!(c.number(3, "a"), 0, "the first stored number stands");
        assert_eq!(c.number(3, "c"), 2);
        // After every stored number, even one a design no longer goes by.
        assert_eq!(
            c.number(3, "d"),
            6,
            "new designs come after the stored ones"
        );
        assert_eq!(c.number(3, "d"), 6);
        assert_eq!(c.number(4, "a"), 0, "numbers are per iteration");
    }

    #[test]
    fn job_ids_round_trip_and_carry_the_run() {
        let key = "0123456789abcdef".repeat(3);
        let id = job_id("r0123456789ab", 7, 2, &key);
        let k = parse_job_id(&id).unwrap();
        assert_eq!(
            (
                k.run_tag.as_str(),
                k.iteration,
                k.pos,
                k.design_key.as_str()
            ),
            ("r0123456789ab", 7, 2, key.as_str())
        );
        for bad in [
            format!("i7-a2-{key}"),
            format!("r0123-i7-a2-{key}"),
            format!("x0123456789ab-i7-a2-{key}"),
            format!("r0123456789ab-i7-a2-{}", &key[1..]),
            // Aliases of the same job: only the canonical spelling names it.
            format!("r0123456789ab-i+7-a2-{key}"),
            format!("r0123456789ab-i007-a2-{key}"),
            format!("r0123456789ab-i7-a02-{key}"),
            format!("r0123456789AB-i7-a2-{key}"),
            format!("r0123456789ab-i7-a2-{}", key.to_uppercase()),
        ] {
            assert!(parse_job_id(&bad).is_none(), "{bad}");
        }
    }
}
