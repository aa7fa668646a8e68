//! The job table: queued jobs in priority order (earliest iteration first), leases with
//! heartbeat deadlines, registered workers. In memory; everything that must survive a crash is
//! in the database, and jobs are recreated from the optimiser state on resume.

use std::collections::{BTreeSet, HashMap};
use std::time::{Duration, Instant};

use dexopt_worker::convert::JobSpec;

#[derive(Clone, Debug, PartialEq)]
enum JobState {
    Queued,
    Leased { worker: String, deadline: Instant },
    Done,
    Failed,
}

#[derive(Clone, Debug)]
struct JobEntry {
    spec: JobSpec,
    priority: (u64, u32),
    state: JobState,
    failures: u32,
    last_error: String,
    /// Not needed any more (a discarded speculative candidate).
    cancelled: bool,
    /// The worker told to drop it (a heartbeat reply listed it as cancelled) while that
    /// worker may still list it: it must not adopt the job back.
    dropping: Option<String>,
}

#[derive(Clone, Debug)]
pub struct WorkerInfo {
    pub name: String,
    pub slots: u32,
    pub cores: u32,
    pub last_seen: Instant,
    /// A lease reply has told this worker that the run is over.
    pub told_finished: bool,
}

/// What a reported failure led to.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum FailureOutcome {
    Requeued {
        failures: u32,
    },
    GaveUp {
        failures: u32,
        error: String,
    },
    /// The job was cancelled (a discarded candidate): dropped, not retried.
    Dropped,
    /// The reporting worker does not hold the job's lease (it expired and went elsewhere):
    /// ignored, so a stale report cannot count against the job or re-queue it under its
    /// new holder.
    NotHolder,
    /// The job is over (its result is stored, or it was given up on): a stale report,
    /// ignored like [`Self::NotHolder`].
    Finished,
    Unknown,
}

/// What a heartbeat found.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Heartbeat {
    /// Jobs the worker should drop.
    pub cancelled: Vec<String>,
    /// Jobs this table does not hold.
    pub unknown: Vec<String>,
    /// Queued jobs the worker turned out to be running, now leased to it.
    pub adopted: u64,
}

/// Counters for status and metrics.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct JobCounts {
    pub queued: u64,
    pub leased: u64,
    pub done: u64,
    pub failed: u64,
    pub requeued: u64,
    pub adopted: u64,
}

#[derive(Debug)]
pub struct Scheduler {
    jobs: HashMap<String, JobEntry>,
    queue: BTreeSet<((u64, u32), String)>,
    workers: HashMap<String, WorkerInfo>,
    next_worker: u64,
    /// Distinguishes this coordinator process's worker ids from a predecessor's: a worker
    /// still using an id from before a restart gets `NotFound` and registers again, instead
    /// of being taken for the new worker that drew the same counter.
    epoch: String,
    lease_timeout: Duration,
    max_failures: u32,
    done: u64,
    failed: u64,
    requeued: u64,
    adopted: u64,
}

impl Scheduler {
    /// `lease_timeout`: a lease not heartbeaten for this long is re-queued.
    pub fn new(lease_timeout: Duration, max_failures: u32) -> Self {
        Self {
            jobs: HashMap::new(),
            queue: BTreeSet::new(),
            workers: HashMap::new(),
            next_worker: 1,
            epoch: {
                let t = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_nanos() as u64);
                let x = dexopt_common::rng::mix64(t ^ (u64::from(std::process::id()) << 32));
                format!("{:06x}", x & 0xff_ffff)
            },
            lease_timeout,
            max_failures: max_failures.max(1),
            done: 0,
            failed: 0,
            requeued: 0,
            adopted: 0,
        }
    }

    pub fn register(&mut self, name: &str, cores: u32, slots: u32) -> String {
        let id = format!("w{}.{}-{}", self.next_worker, self.epoch, name);
        self.next_worker += 1;
        self.workers.insert(
            id.clone(),
            WorkerInfo {
                name: name.to_string(),
                slots,
                cores,
                last_seen: Instant::now(),
                told_finished: false,
            },
        );
        id
    }

    pub fn knows_worker(&self, id: &str) -> bool {
        self.workers.contains_key(id)
    }

    fn touch(&mut self, worker: &str) {
        if let Some(w) = self.workers.get_mut(worker) {
            w.last_seen = Instant::now();
        }
    }

    /// Job slots of the workers seen within the last lease timeout.
    pub fn active_slots(&self) -> u32 {
        let now = Instant::now();
        self.workers
            .values()
            .filter(|w| now.duration_since(w.last_seen) <= self.lease_timeout)
            // (Saturating: a sum of registered slot counts must not panic under the lock.)
            .fold(0u32, |n, w| n.saturating_add(w.slots))
    }

    pub fn active_workers(&self) -> usize {
        let now = Instant::now();
        self.workers
            .values()
            .filter(|w| now.duration_since(w.last_seen) <= self.lease_timeout)
            .count()
    }

    /// Records that `worker` has been told the run is over.
    pub fn told_finished(&mut self, worker: &str) {
        if let Some(w) = self.workers.get_mut(worker) {
            w.told_finished = true;
        }
    }

    /// Whether every worker seen within `window` before `now` has been told the run is over.
    pub fn all_told_finished(&self, now: Instant, window: Duration) -> bool {
        self.workers
            .values()
            .filter(|w| now.duration_since(w.last_seen) <= window)
            .all(|w| w.told_finished)
    }

    /// Forgets the workers not heard from for longer than `idle` before `now` that hold no
    /// lease and are dropping no job, so that a long run whose workers come and go (a
    /// preemptible cluster, restarts) keeps a registry, and the scans of it that every lease
    /// makes, the size of its live workers. One that calls again is told it is unknown and
    /// registers anew, as after a coordinator restart. Returns how many were forgotten.
    pub fn forget_workers(&mut self, now: Instant, idle: Duration) -> usize {
        let before = self.workers.len();
        let mut busy: std::collections::HashSet<&str> = std::collections::HashSet::new();
        for j in self.jobs.values() {
            if let JobState::Leased { worker, .. } = &j.state {
                busy.insert(worker);
            }
            if let Some(w) = &j.dropping {
                busy.insert(w);
            }
        }
        self.workers.retain(|id, w| {
            now.saturating_duration_since(w.last_seen) <= idle || busy.contains(id.as_str())
        });
        before - self.workers.len()
    }

    /// A lease not heartbeaten for this long is re-queued.
    pub fn lease_timeout(&self) -> Duration {
        self.lease_timeout
    }

    /// Adds a job; one that exists only loses its cancellation. (A failed one stays failed:
    /// the caller asks [`Self::gave_up`] first.) A cancelled lease whose worker was already
    /// told to drop it goes back to the queue: that worker will not finish it, and waiting
    /// for the lease to expire would stall the run for the lease timeout. (Should the worker
    /// still report it, the result is stored like any other; results are idempotent.)
    pub fn enqueue(&mut self, spec: JobSpec, priority: (u64, u32)) {
        if let Some(j) = self.jobs.get_mut(&spec.job_id) {
            let told = matches!(
                (&j.state, &j.dropping),
                (JobState::Leased { worker, .. }, Some(d)) if worker == d
            );
            if j.cancelled && told {
                j.state = JobState::Queued;
                self.queue.insert((j.priority, spec.job_id.clone()));
            } else if j.cancelled {
                j.dropping = None;
            }
            j.cancelled = false;
            return;
        }
        self.queue.insert((priority, spec.job_id.clone()));
        self.jobs.insert(
            spec.job_id.clone(),
            JobEntry {
                spec,
                priority,
                state: JobState::Queued,
                failures: 0,
                last_error: String::new(),
                cancelled: false,
                dropping: None,
            },
        );
    }

    /// The failure count and last error of a job given up after `max_failures`.
    pub fn gave_up(&self, job_id: &str) -> Option<(u32, String)> {
        self.jobs
            .get(job_id)
            .filter(|j| j.state == JobState::Failed)
            .map(|j| (j.failures, j.last_error.clone()))
    }

    /// Drops a queued job that is no longer needed; a leased one is marked so the worker is
    /// told at its next heartbeat and drops it (a result that arrives first is still stored).
    pub fn cancel(&mut self, job_id: &str) {
        if let Some(j) = self.jobs.get_mut(job_id) {
            match j.state {
                JobState::Queued => {
                    self.queue.remove(&(j.priority, job_id.to_string()));
                    self.jobs.remove(job_id);
                }
                JobState::Leased { .. } => j.cancelled = true,
                _ => {}
            }
        }
    }

    /// Cancels every job that is queued or leased (the run is over).
    pub fn cancel_all(&mut self) {
        let open: Vec<String> = self
            .jobs
            .iter()
            .filter(|(_, j)| matches!(j.state, JobState::Queued | JobState::Leased { .. }))
            .map(|(id, _)| id.clone())
            .collect();
        for id in open {
            self.cancel(&id);
        }
    }

    pub fn spec(&self, job_id: &str) -> Option<&JobSpec> {
        self.jobs.get(job_id).map(|j| &j.spec)
    }

    pub fn lease(&mut self, worker: &str, max: usize) -> Vec<JobSpec> {
        self.touch(worker);
        // A worker asking for all its slots runs nothing (and sends no heartbeats): the
        // cancelled jobs it held are dropped.
        if self
            .workers
            .get(worker)
            .is_some_and(|w| max >= w.slots as usize)
        {
            self.release_cancelled(worker, &[]);
        }
        let deadline = Instant::now() + self.lease_timeout;
        // Not to the worker still dropping a job: its drop (or a reply telling it to) may yet
        // reach the new copy, and the job would sit leased to a worker that runs nothing. It
        // gets the job once its heartbeats no longer list the old copy.
        let picked: Vec<((u64, u32), String)> = self
            .queue
            .iter()
            .filter(|k| self.jobs[&k.1].dropping.as_deref() != Some(worker))
            .take(max)
            .cloned()
            .collect();
        let mut out = Vec::new();
        for key in picked {
            self.queue.remove(&key);
            let j = self.jobs.get_mut(&key.1).expect("queued jobs exist");
            j.state = JobState::Leased {
                worker: worker.to_string(),
                deadline,
            };
            out.push(j.spec.clone());
        }
        out
    }

    /// Extends the leases a worker holds and adopts the queued jobs it says it runs (after a
    /// coordinator restart, or a lease that expired under a slow heartbeat: the work in flight
    /// is kept instead of being leased out again). Returns the jobs it should drop, and the
    /// ids this table does not hold (the caller decides whether those are obsolete).
    pub fn heartbeat(&mut self, worker: &str, jobs: &[String]) -> Heartbeat {
        self.touch(worker);
        let deadline = Instant::now() + self.lease_timeout;
        let mut out = Heartbeat::default();
        self.release_cancelled(worker, jobs);
        for id in jobs {
            match self.jobs.get_mut(id) {
                Some(j) if j.dropping.as_deref() == Some(worker) && !j.cancelled => {
                    // Told to drop it and queued again since: the worker is stopping it, so
                    // it is not adopted back (it would sit leased to a worker that runs
                    // nothing until the lease expired); the reminder is harmless.
                    out.cancelled.push(id.clone());
                }
                Some(j) => {
                    match &mut j.state {
                        JobState::Leased {
                            worker: w,
                            deadline: d,
                        } if w == worker => *d = deadline,
                        JobState::Queued => {
                            self.queue.remove(&(j.priority, id.clone()));
                            j.state = JobState::Leased {
                                worker: worker.to_string(),
                                deadline,
                            };
                            out.adopted += 1;
                        }
                        _ => {}
                    }
                    if j.cancelled || matches!(j.state, JobState::Done | JobState::Failed) {
                        if j.cancelled
                            && matches!(&j.state, JobState::Leased { worker: w, .. } if w == worker)
                        {
                            j.dropping = Some(worker.to_string());
                        }
                        out.cancelled.push(id.clone());
                    }
                }
                None => out.unknown.push(id.clone()),
            }
        }
        self.adopted += out.adopted;
        out
    }

    /// Ends the leases of `worker`'s cancelled jobs that it no longer runs (not in `running`:
    /// it was told at an earlier heartbeat and dropped them), so the same job enqueued again
    /// (a candidate regenerated identically) is leased at once instead of at lease expiry.
    fn release_cancelled(&mut self, worker: &str, running: &[String]) {
        let released: Vec<String> = self
            .jobs
            .iter()
            .filter(|(id, j)| {
                j.cancelled
                    && matches!(&j.state, JobState::Leased { worker: w, .. } if w == worker)
                    && !running.contains(id)
            })
            .map(|(id, _)| id.clone())
            .collect();
        for id in &released {
            self.jobs.remove(id);
        }
        for (id, j) in self.jobs.iter_mut() {
            if j.dropping.as_deref() == Some(worker) && !running.contains(id) {
                j.dropping = None;
            }
        }
    }

    /// Marks a job done; `true` if this is its first result.
    pub fn complete(&mut self, job_id: &str) -> bool {
        match self.jobs.get_mut(job_id) {
            Some(j) if j.state != JobState::Done => {
                if j.state == JobState::Queued {
                    self.queue.remove(&(j.priority, job_id.to_string()));
                }
                if j.state == JobState::Failed {
                    // Given up on, then a result after all (a late worker's): counted once.
                    self.failed -= 1;
                }
                j.state = JobState::Done;
                self.done += 1;
                true
            }
            _ => false,
        }
    }

    /// A worker reports that a job failed: re-queued, or given up after `max_failures`.
    pub fn fail(&mut self, job_id: &str, worker: &str, error: &str) -> FailureOutcome {
        let max = self.max_failures;
        let Some(j) = self.jobs.get_mut(job_id) else {
            return FailureOutcome::Unknown;
        };
        match &j.state {
            JobState::Done | JobState::Failed => return FailureOutcome::Finished,
            JobState::Leased { worker: w, .. } if w == worker => {}
            _ => return FailureOutcome::NotHolder,
        }
        if j.cancelled {
            // Nobody needs it: a discarded speculative candidate must not end the run.
            self.jobs.remove(job_id);
            return FailureOutcome::Dropped;
        }
        j.failures += 1;
        j.last_error = error.to_string();
        if j.failures >= max {
            j.state = JobState::Failed;
            self.failed += 1;
            return FailureOutcome::GaveUp {
                failures: j.failures,
                error: error.to_string(),
            };
        }
        j.state = JobState::Queued;
        // The reporter may list the job in a heartbeat sent before it let go: it must not
        // adopt it back (it runs nothing, and the job would stall for a lease timeout), nor
        // lease it again before its heartbeats stop listing it.
        j.dropping = Some(worker.to_string());
        self.queue.insert((j.priority, job_id.to_string()));
        FailureOutcome::Requeued {
            failures: j.failures,
        }
    }

    /// Re-queues leases whose deadline passed (a lost worker does not count as a failure).
    pub fn expire(&mut self, now: Instant) -> Vec<String> {
        let mut out = Vec::new();
        let mut dropped = Vec::new();
        for (id, j) in self.jobs.iter_mut() {
            if let JobState::Leased { deadline, .. } = j.state
                && deadline < now
            {
                if j.cancelled {
                    dropped.push(id.clone());
                    continue;
                }
                j.state = JobState::Queued;
                self.queue.insert((j.priority, id.clone()));
                out.push(id.clone());
            }
        }
        for id in dropped {
            self.jobs.remove(&id);
        }
        self.requeued += out.len() as u64;
        out
    }

    pub fn counts(&self) -> JobCounts {
        let leased = self
            .jobs
            .values()
            .filter(|j| matches!(j.state, JobState::Leased { .. }))
            .count() as u64;
        JobCounts {
            queued: self.queue.len() as u64,
            leased,
            done: self.done,
            failed: self.failed,
            requeued: self.requeued,
            adopted: self.adopted,
        }
    }

    /// Forgets finished jobs of iterations before `iteration` (keeps memory bounded).
    pub fn forget_before(&mut self, iteration: u64) {
        self.jobs
            .retain(|_, j| !(j.priority.0 < iteration && matches!(j.state, JobState::Done)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dexopt_common::robot::Design;
    use dexopt_worker::{EvalRequest, Objective, PlannerSettings};

    fn job(id: &str) -> JobSpec {
        JobSpec {
            job_id: id.into(),
            run: "r".into(),
            iteration: 1,
            candidate: 0,
            anatomy_hash: "h".into(),
            request: EvalRequest {
                design: Design::new([1.0, 2.0, 3.0]).unwrap(),
                budget: 10,
                seed: 1,
                planner: PlannerSettings::default(),
                objective: Objective::Rvdsa,
            },
            robot: Default::default(),
        }
    }

    #[test]
    fn leases_in_priority_order_and_expire_without_counting_as_failures() {
        let mut s = Scheduler::new(Duration::from_millis(0), 2);
        let w = s.register("w", 4, 2);
        s.enqueue(job("b"), (2, 0));
        s.enqueue(job("a"), (1, 0));
        let got: Vec<String> = s.lease(&w, 5).into_iter().map(|j| j.job_id).collect();
        assert_eq!(got, vec!["a", "b"]);
        assert_eq!(s.counts().leased, 2);
        let expired = s.expire(Instant::now() + Duration::from_millis(5));
        assert_eq!(expired.len(), 2);
        assert_eq!(s.counts().queued, 2);
        assert_eq!(s.counts().failed, 0);
        assert!(s.complete("a"));
        assert!(!s.complete("a"), "a second result is not a first result");
    }

    /// Workers long silent are forgotten unless a job still names them; the live ones and
    /// the busy ones stay, and a forgotten one is unknown (it registers again).
    #[test]
    fn silent_workers_are_forgotten_unless_a_job_names_them() {
        let lease = Duration::from_secs(60);
        let mut s = Scheduler::new(lease, 2);
        let (gone, busy, dropping, live) = (
            s.register("gone", 4, 1),
            s.register("busy", 4, 1),
            s.register("dropping", 4, 1),
            s.register("live", 4, 1),
        );
        s.enqueue(job("held"), (1, 0));
        s.enqueue(job("dropped"), (1, 1));
        assert_eq!(s.lease(&busy, 1)[0].job_id, "held");
        assert_eq!(s.lease(&dropping, 1)[0].job_id, "dropped");
        // Cancelled and then told to the worker: it is the job's `dropping` worker.
        s.cancel("dropped");
        assert_eq!(
            s.heartbeat(&dropping, &["dropped".into()]).cancelled,
            ["dropped"]
        );
        let idle = Duration::from_secs(600);
        let later = Instant::now() + idle + Duration::from_secs(1);
        s.workers.get_mut(&live).unwrap().last_seen = later;
        assert_eq!(
            s.forget_workers(Instant::now(), idle),
            0,
            "none is idle yet"
        );
        assert_eq!(s.forget_workers(later, idle), 1);
        assert!(!s.knows_worker(&gone));
        for w in [&busy, &dropping, &live] {
            assert!(s.knows_worker(w), "{w}");
        }
        assert!(s.complete("held"));
        assert_eq!(s.forget_workers(later, idle), 1);
        assert!(!s.knows_worker(&busy), "its job is done");
        assert_eq!(s.workers.len(), 2);
        let again = s.register("gone", 4, 1);
        assert_ne!(again, gone, "a new registration gets a new id");
    }

    #[test]
    fn forgetting_takes_far_longer_than_any_live_silence() {
        let f = crate::driver::forget_workers_after;
        assert_eq!(
            f(Duration::from_secs(1), Duration::from_secs(1)),
            Duration::from_secs(600)
        );
        assert_eq!(
            f(Duration::from_secs(120), Duration::from_secs(60)),
            Duration::from_secs(720)
        );
    }

    #[test]
    fn repeated_failures_give_up_and_cancelled_leases_are_dropped() {
        let mut s = Scheduler::new(Duration::from_secs(60), 2);
        let w = s.register("w", 4, 1);
        s.enqueue(job("x"), (1, 0));
        s.lease(&w, 1);
        assert_eq!(
            s.fail("x", &w, "boom"),
            FailureOutcome::Requeued { failures: 1 }
        );
        // Queued again: a report now is stale.
        assert_eq!(s.fail("x", &w, "late"), FailureOutcome::NotHolder);
        s.lease(&w, 1);
        assert_eq!(s.fail("x", "w99-other", "?"), FailureOutcome::NotHolder);
        assert_eq!(
            s.fail("x", &w, "boom again"),
            FailureOutcome::GaveUp {
                failures: 2,
                error: "boom again".into()
            }
        );
        assert_eq!(s.fail("nope", &w, "?"), FailureOutcome::Unknown);
        // Given up, it stays so when enqueued again (a candidate regenerated identically
        // after its failure was ignored): the driver asks `gave_up` and ends the run.
        assert_eq!(s.gave_up("x"), Some((2, "boom again".to_string())));
        s.cancel("x");
        s.enqueue(job("x"), (1, 0));
        assert_eq!(s.gave_up("x"), Some((2, "boom again".to_string())));
        assert!(s.lease(&w, 1).is_empty());
        assert_eq!(s.gave_up("nope"), None);
        // A cancelled job that fails is dropped, however often it failed before.
        s.enqueue(job("z"), (3, 0));
        s.lease(&w, 1);
        assert_eq!(
            s.fail("z", &w, "boom"),
            FailureOutcome::Requeued { failures: 1 }
        );
        s.lease(&w, 1);
        s.cancel("z");
        assert_eq!(s.fail("z", &w, "boom"), FailureOutcome::Dropped);
        assert!(s.spec("z").is_none());
        assert_eq!(s.counts().failed, 1, "x only");
        s.enqueue(job("y"), (2, 0));
        s.lease(&w, 1);
        s.cancel("y");
        assert_eq!(
            s.heartbeat(&w, &["y".to_string()]).cancelled,
            vec!["y".to_string()]
        );
        // Told, the worker dropped it: its next heartbeat no longer lists it, which ends the
        // lease, and enqueued again the job is leasable at once.
        assert!(s.heartbeat(&w, &[]).cancelled.is_empty());
        s.enqueue(job("y"), (2, 0));
        assert_eq!(s.counts().queued, 1);
        assert_eq!(s.lease(&w, 1).len(), 1);
        s.complete("y");
        // An idle worker (asking for all its slots) sends no heartbeats: its lease request
        // ends its cancelled leases.
        s.enqueue(job("v"), (4, 0));
        assert_eq!(s.lease(&w, 1).len(), 1);
        s.cancel("v");
        assert!(s.lease(&w, 1).is_empty());
        assert!(s.spec("v").is_none());
        s.enqueue(job("z"), (3, 0));
        s.cancel("z");
        assert_eq!(s.counts().queued, 0);
    }

    #[test]
    fn a_cancelled_job_enqueued_again_after_its_worker_was_told_is_leased_at_once() {
        let mut s = Scheduler::new(Duration::from_secs(60), 2);
        let a = s.register("a", 1, 2);
        let b = s.register("b", 1, 1);
        s.enqueue(job("x"), (1, 0));
        assert_eq!(s.lease(&a, 1).len(), 1);
        s.cancel("x");
        assert_eq!(
            s.heartbeat(&a, &["x".to_string()]).cancelled,
            vec!["x".to_string()]
        );
        // Regenerated identically before `a`'s next heartbeat: `a` is dropping it, so it
        // is queued again instead of waiting 60 s for the lease to expire.
        s.enqueue(job("x"), (1, 0));
        assert_eq!(s.counts().queued, 1);
        // `a` has not stopped it yet and still lists it: it is reminded, not given it back.
        let h = s.heartbeat(&a, &["x".to_string()]);
        assert_eq!((h.cancelled, h.adopted), (vec!["x".to_string()], 0));
        assert_eq!(s.counts().queued, 1);
        assert!(
            s.lease(&a, 1).is_empty(),
            "not back to `a` while it drops x"
        );
        assert_eq!(s.lease(&b, 1)[0].job_id, "x");
        assert_eq!(
            s.heartbeat(&a, &["x".to_string()]).cancelled,
            vec!["x".to_string()],
            "leased to b now"
        );
        assert!(s.heartbeat(&a, &[]).cancelled.is_empty());
        assert!(s.heartbeat(&b, &["x".to_string()]).cancelled.is_empty());
        assert!(s.complete("x"));
        // Cancelled but not yet told: its worker keeps it, and nothing is queued twice.
        s.enqueue(job("y"), (2, 0));
        assert_eq!(s.lease(&a, 1).len(), 1);
        s.cancel("y");
        s.enqueue(job("y"), (2, 0));
        assert_eq!(s.counts().queued, 0);
        assert!(s.heartbeat(&a, &["y".to_string()]).cancelled.is_empty());
        assert!(s.complete("y"));
        // Told, queued again, and leased back by the same worker once it stopped (its
        // heartbeat no longer lists the old copy; until then it is not offered the job): its
        // own lease now, extended by its heartbeats.
        s.enqueue(job("z"), (3, 0));
        assert_eq!(s.lease(&a, 1).len(), 1);
        s.cancel("z");
        assert_eq!(s.heartbeat(&a, &["z".to_string()]).cancelled.len(), 1);
        s.enqueue(job("z"), (3, 0));
        assert!(s.lease(&a, 1).is_empty(), "a is still dropping z");
        assert!(s.heartbeat(&a, &[]).cancelled.is_empty());
        assert_eq!(s.lease(&a, 1)[0].job_id, "z");
        assert!(s.heartbeat(&a, &["z".to_string()]).cancelled.is_empty());
        assert!(
            s.expire(Instant::now() + Duration::from_secs(30))
                .is_empty()
        );
        assert!(s.complete("z"));
    }

    #[test]
    fn cancel_all_ends_every_open_job_and_workers_are_told_the_run_is_over() {
        let mut s = Scheduler::new(Duration::from_secs(60), 2);
        let a = s.register("a", 1, 1);
        let b = s.register("b", 1, 1);
        s.enqueue(job("leased"), (1, 0));
        s.enqueue(job("done"), (1, 1));
        s.enqueue(job("queued"), (2, 0));
        assert_eq!(s.lease(&a, 1)[0].job_id, "leased");
        assert_eq!(s.lease(&b, 1)[0].job_id, "done");
        assert!(s.complete("done"));
        s.cancel_all();
        assert_eq!(s.counts().queued, 0);
        assert!(s.lease(&b, 1).is_empty());
        assert_eq!(
            s.heartbeat(&a, &["leased".to_string()]).cancelled,
            vec!["leased".to_string()]
        );
        assert!(!s.complete("done"), "a done job stays done");
        let window = Duration::from_secs(60);
        assert!(!s.all_told_finished(Instant::now(), window));
        s.told_finished(&a);
        assert!(
            !s.all_told_finished(Instant::now(), window),
            "b was not told"
        );
        s.told_finished(&b);
        s.told_finished("unknown");
        assert!(s.all_told_finished(Instant::now(), window));
    }

    #[test]
    fn workers_not_seen_within_the_window_need_not_be_told() {
        let mut s = Scheduler::new(Duration::from_secs(1), 2);
        s.register("gone", 1, 1);
        let window = Duration::from_secs(3);
        assert!(!s.all_told_finished(Instant::now(), window));
        assert!(
            !s.all_told_finished(Instant::now() + Duration::from_secs(2), window),
            "past its lease timeout but within the window: maybe only slow"
        );
        assert!(s.all_told_finished(Instant::now() + Duration::from_secs(4), window));
    }

    /// A heartbeat sent before its worker let go of a failed job (it still lists it) does
    /// not take the re-queued job back, and the worker gets it again only once it no longer
    /// lists it; another worker can lease it at once. A result after all for a job given up
    /// on counts as done, not as failed too.
    #[test]
    fn a_failed_job_is_not_adopted_back_by_its_reporter() {
        let mut s = Scheduler::new(Duration::from_secs(60), 2);
        let a = s.register("a", 2, 2);
        let b = s.register("b", 2, 2);
        s.enqueue(job("x"), (1, 0));
        assert_eq!(s.lease(&a, 1).len(), 1);
        assert_eq!(
            s.fail("x", &a, "boom"),
            FailureOutcome::Requeued { failures: 1 }
        );
        let h = s.heartbeat(&a, &["x".to_string()]);
        assert_eq!(h.adopted, 0, "the reporter runs nothing");
        assert_eq!(s.counts().queued, 1);
        assert!(s.lease(&a, 1).is_empty(), "still listed by its reporter");
        assert!(s.heartbeat(&a, &[]).cancelled.is_empty());
        assert_eq!(s.lease(&a, 1).len(), 1, "no longer listed: leasable again");
        assert_eq!(
            s.fail("x", &a, "boom again"),
            FailureOutcome::GaveUp {
                failures: 2,
                error: "boom again".into()
            }
        );
        assert_eq!(s.counts().failed, 1);
        assert!(s.complete("x"), "a late result is the first result");
        let c = s.counts();
        assert_eq!((c.done, c.failed), (1, 0));
        assert_eq!(s.fail("x", &a, "late"), FailureOutcome::Finished, "stale");
        // Another worker is not held back by the reporter's heartbeats.
        s.enqueue(job("y"), (1, 1));
        assert_eq!(s.lease(&a, 1).len(), 1);
        s.fail("y", &a, "boom");
        assert_eq!(s.lease(&b, 1)[0].job_id, "y");
    }

    #[test]
    fn a_heartbeat_adopts_the_queued_jobs_its_worker_runs() {
        let mut s = Scheduler::new(Duration::from_secs(60), 2);
        let a = s.register("a", 1, 1);
        let b = s.register("b", 1, 1);
        s.enqueue(job("x"), (1, 0));
        s.enqueue(job("y"), (1, 1));
        // A restarted coordinator re-created `x` while `a` was still evaluating it.
        let h = s.heartbeat(&a, &["x".to_string(), "gone".to_string()]);
        assert_eq!(h.adopted, 1);
        assert!(h.cancelled.is_empty());
        assert_eq!(h.unknown, vec!["gone".to_string()]);
        let c = s.counts();
        assert_eq!((c.queued, c.leased, c.adopted), (1, 1, 1));
        // `b` gets the other job, not the one in flight on `a`.
        assert_eq!(s.lease(&b, 2)[0].job_id, "y");
        assert!(s.lease(&b, 2).is_empty());
        // An adopted lease is a lease: it expires if the worker goes quiet.
        assert_eq!(s.expire(Instant::now() + Duration::from_secs(61)).len(), 2);
    }
}
