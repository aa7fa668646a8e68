//! The job loop behind `dexopt worker`: register with the coordinator, lease jobs, fetch and
//! cache anatomies by content hash, evaluate on rayon pools off the async runtime (so
//! heartbeats stay on time), heartbeat the jobs held, submit results. A coordinator that
//! restarts or is briefly unreachable is waited for and re-registered with; no result is
//! dropped while the coordinator can still accept it. A job the coordinator cancels (in a
//! heartbeat reply: a discarded speculative candidate, or a run that is over) stops within one
//! planner batch and is not submitted.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use dexopt_common::anatomy::Anatomy;
use dexopt_common::environment::Environment;
use dexopt_proto::v1 as pb;
use dexopt_proto::v1::coordinator_client::CoordinatorClient;
use tokio::sync::watch;
use tokio::task::JoinSet;
use tonic::codegen::InterceptedService;
use tonic::service::Interceptor;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Code, Request, Status};
use tracing::{debug, info, warn};

use crate::convert::{JobSpec, submit_request};
use crate::error::{Result, WorkerError};
use crate::evaluate::{EvalOptions, MAX_THREADS, evaluate, thread_pool};

/// How a worker connects and how much it runs at once.
#[derive(Clone, Debug)]
pub struct WorkerConfig {
    /// `http://host:port` or `https://host:port`.
    pub coordinator: String,
    pub token: String,
    pub name: String,
    /// Evaluation threads in all.
    pub threads: usize,
    /// Jobs held at once (the threads are split between them: [`pool_sizes`]).
    pub slots: usize,
    /// PEM of the CA that signed the coordinator's certificate (for `https`).
    pub tls_ca: Option<Vec<u8>>,
    /// Exit when the coordinator says the run is over.
    pub exit_when_finished: bool,
    /// Touched at every heartbeat tick, for liveness probes (`dexopt health --file`).
    pub alive_file: Option<std::path::PathBuf>,
}

impl WorkerConfig {
    /// The checks the coordinator would make at registration, and the pools' limits, made
    /// before any thread is started: `threads` in `1 ..= MAX_THREADS`, `slots` in
    /// `1 ..= min(threads, MAX_JOBS)` (each job needs a thread of its own), and a name of 1
    /// to 200 printable characters without spaces.
    pub fn validate(&self) -> Result<()> {
        let bad = |field, reason: String| Err(WorkerError::InvalidSetting { field, reason });
        if !(1..=MAX_THREADS).contains(&self.threads) {
            return bad(
                "threads",
                format!("{} is not in 1 ..= {MAX_THREADS}", self.threads),
            );
        }
        if !(1..=MAX_JOBS).contains(&self.slots) {
            return bad("jobs", format!("{} is not in 1 ..= {MAX_JOBS}", self.slots));
        }
        if self.slots > self.threads {
            return bad(
                "jobs",
                format!(
                    "{} jobs on {} threads: each job needs a thread of its own",
                    self.slots, self.threads
                ),
            );
        }
        if self.name.is_empty()
            || self.name.len() > 200
            || !self.name.chars().all(|c| c.is_ascii_graphic())
        {
            return bad(
                "name",
                format!("'{}': 1 to 200 printable characters, no spaces", self.name),
            );
        }
        Ok(())
    }
}

/// Adds `authorization: Bearer <token>` to every request.
#[derive(Clone)]
pub struct BearerToken(tonic::metadata::MetadataValue<tonic::metadata::Ascii>);

impl BearerToken {
    pub fn new(token: &str) -> Result<Self> {
        let v = format!("Bearer {token}")
            .parse()
            .map_err(|_| WorkerError::InvalidSetting {
                field: "token",
                reason: "must be printable ASCII".into(),
            })?;
        Ok(Self(v))
    }
}

impl Interceptor for BearerToken {
    fn call(&mut self, mut req: Request<()>) -> std::result::Result<Request<()>, Status> {
        req.metadata_mut().insert("authorization", self.0.clone());
        Ok(req)
    }
}

pub type Client = CoordinatorClient<InterceptedService<Channel, BearerToken>>;

/// The longest a worker waits between two tries to reach its coordinator (its retries back
/// off from 100 ms up to this). A coordinator that restarts relies on it to hear from every
/// live worker soon: see [`reconnect_window`].
pub const MAX_RETRY_INTERVAL: Duration = Duration::from_secs(5);

/// How long a connection attempt may take before it fails.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// Within this of a coordinator starting to serve, every live worker of its run has called it,
/// if the workers heartbeat every `heartbeat` (a busy worker, which does not poll for jobs,
/// is heard from at its next heartbeat) and the previous coordinator's connections were reset
/// when it went (a killed process, not a lost host): each worker tries again at least every
/// [`MAX_RETRY_INTERVAL`] or `heartbeat`, and a try fails within [`CONNECT_TIMEOUT`]. One
/// second more covers the call itself on a loaded machine.
pub fn reconnect_window(heartbeat: Duration) -> Duration {
    MAX_RETRY_INTERVAL.max(heartbeat) + CONNECT_TIMEOUT + Duration::from_secs(1)
}

/// A lazily connecting client (the channel reconnects by itself).
pub fn client(coordinator: &str, token: &str, tls_ca: Option<&[u8]>) -> Result<Client> {
    let bad = |reason: String| WorkerError::InvalidSetting {
        field: "coordinator",
        reason,
    };
    let mut ep = Endpoint::from_shared(coordinator.to_string())
        .map_err(|e| bad(format!("'{coordinator}': {e}")))?
        .connect_timeout(CONNECT_TIMEOUT)
        .timeout(Duration::from_secs(120))
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(20));
    if coordinator.starts_with("https://") {
        // This build trusts no system roots (tonic's `tls-ring` only): without the CA no
        // certificate could be verified, and every call would fail as `Unavailable`, which
        // looks like a coordinator that is merely down.
        let ca = tls_ca.ok_or_else(|| {
            bad(format!(
                "'{coordinator}' is https: give the CA that signed its certificate (--tls-ca)"
            ))
        })?;
        let tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca));
        ep = ep.tls_config(tls).map_err(|e| bad(e.to_string()))?;
    } else if tls_ca.is_some() {
        return Err(bad(format!(
            "'{coordinator}' is not https, but a TLS CA was given"
        )));
    }
    let channel = ep.connect_lazy();
    Ok(
        CoordinatorClient::with_interceptor(channel, BearerToken::new(token)?)
            .max_decoding_message_size(64 << 20),
    )
}

/// What a worker did before it stopped.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct WorkerSummary {
    pub jobs_done: u64,
    pub jobs_failed: u64,
    /// Jobs dropped because the coordinator no longer needed them (or the worker stopped).
    pub jobs_cancelled: u64,
}

/// How one job ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum JobOutcome {
    Submitted,
    Failed,
    Cancelled,
}

struct Shared {
    client: Client,
    worker_id: Mutex<String>,
    /// The jobs held, each with the flag that cancels its evaluation.
    held: Mutex<HashMap<String, Arc<AtomicBool>>>,
    /// Prepared anatomies by content hash with their last use, least recently used first
    /// (see [`MAX_CACHED_ANATOMIES`]).
    anatomies: tokio::sync::Mutex<Vec<(String, Arc<Environment>, std::time::Instant)>>,
    pools: Vec<Arc<rayon::ThreadPool>>,
    free_pools: Mutex<Vec<usize>>,
    /// Anatomy preprocessing runs here, on the worker's `--threads`, not on rayon's global
    /// pool (which would take every core of a machine the worker shares).
    prepare_pool: Arc<rayon::ThreadPool>,
    /// Held while registering, so the job loop and the heartbeats register once between them.
    registering: tokio::sync::Mutex<()>,
    /// The heartbeat interval the coordinator last asked for (a restarted one may ask for
    /// another: its leases expire by its own interval).
    heartbeat_ms: std::sync::atomic::AtomicU64,
    /// Signalled when a registration changes [`Shared::heartbeat_ms`]: the heartbeat loop
    /// takes the new interval at once, not after one more tick at the old one (a restarted
    /// coordinator counts on hearing from a busy worker at its own interval).
    interval_changed: tokio::sync::Notify,
}

impl Shared {
    /// Stops every evaluation held (their results are not needed).
    fn cancel_held(&self) {
        for cancel in self.held.lock().unwrap().values() {
            cancel.store(true, Ordering::Relaxed);
        }
    }

    /// Takes a leased job into `held`, with the flag that cancels it; `None` if the same job
    /// already runs here and is not cancelled (a restarted coordinator re-created it and this
    /// worker leased it before its heartbeat adopted the one in flight): it is kept, and its
    /// heartbeats hold the new lease. A cancelled one that is still stopping is replaced.
    fn hold(&self, job_id: &str) -> Option<Arc<AtomicBool>> {
        let mut held = self.held.lock().unwrap();
        if held.get(job_id).is_some_and(|c| !c.load(Ordering::Relaxed)) {
            return None;
        }
        let cancel = Arc::new(AtomicBool::new(false));
        held.insert(job_id.to_string(), cancel.clone());
        Some(cancel)
    }

    /// Ends a job's entry in `held`, if it is still this task's (a replaced one is not).
    fn release(&self, job_id: &str, cancel: &Arc<AtomicBool>) {
        let mut held = self.held.lock().unwrap();
        if held.get(job_id).is_some_and(|c| Arc::ptr_eq(c, cancel)) {
            held.remove(job_id);
        }
    }
}

/// Cancels every evaluation held when the job loop ends, on every path (an error included):
/// evaluations run on blocking threads, which neither dropping their tasks nor the runtime's
/// shutdown stops, so an exiting worker would otherwise burn its cores on unwanted results.
struct CancelOnDrop(Arc<Shared>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.cancel_held();
    }
}

/// Errors worth retrying: the coordinator is unreachable, restarting, or cut a call short
/// (a server shutting down resets its streams, which arrives as `Cancelled`).
fn transient(s: &Status) -> bool {
    matches!(
        s.code(),
        Code::Unavailable
            | Code::DeadlineExceeded
            | Code::Unknown
            | Code::Aborted
            | Code::Internal
            | Code::Cancelled
    )
}

/// Threads per job that the default `--jobs` aims at. A design evaluation's critical path
/// (serial steps, each parallel region's longest task) is about 1/18 of its work at the
/// default batch size (`dexopt bench evaluate`, section A2), so one job's speed-up levels off
/// near 18 threads (Brent's bound: 52-100% efficiency at 16 threads, 36-61% at 32, 12-15% at
/// 128). Smaller jobs would use their threads better but hold more iterations in the
/// coordinator's speculation window, whose rest is dropped at every acceptance, and more
/// roadmaps in memory (docs/DEPLOY.md, "Sizing").
pub const THREADS_PER_JOB: usize = 16;

/// Prepared anatomies (each tens of MB) beyond which a worker that stays up for run after run
/// evicts the least recently used, once it has been idle for [`CACHE_IDLE`]: a run that
/// cycles through more anatomies than this keeps them all (its jobs come in anatomy order,
/// the worst case for plain LRU), and earlier runs' anatomies go.
pub const MAX_CACHED_ANATOMIES: usize = 16;
const CACHE_IDLE: Duration = Duration::from_secs(600);

/// The most jobs a worker may hold (the coordinator refuses more slots).
pub const MAX_JOBS: usize = 1024;

/// The default number of jobs held at once on `threads` threads: one per
/// [`THREADS_PER_JOB`] threads, at least one, at most [`MAX_JOBS`].
pub fn default_jobs(threads: usize) -> usize {
    threads.div_ceil(THREADS_PER_JOB).clamp(1, MAX_JOBS)
}

/// Threads of each job's pool: `threads` split as evenly as possible between `slots` jobs
/// (the first `threads % slots` get one more), at least one each. A job's results do not
/// depend on its thread count, so uneven pools change only its speed.
pub fn pool_sizes(threads: usize, slots: usize) -> Vec<usize> {
    let slots = slots.max(1);
    let (per, extra) = (threads / slots, threads % slots);
    (0..slots)
        .map(|i| (per + usize::from(i < extra)).max(1))
        .collect()
}

/// Runs the job loop until `shutdown` turns true (or the run is over, if so configured).
pub async fn run_worker(
    cfg: WorkerConfig,
    mut shutdown: watch::Receiver<bool>,
) -> Result<WorkerSummary> {
    cfg.validate()?;
    let slots = cfg.slots;
    let pools = pool_sizes(cfg.threads, slots)
        .into_iter()
        .map(|n| thread_pool(n).map(Arc::new))
        .collect::<Result<Vec<_>>>()?;
    let prepare_pool = Arc::new(thread_pool(cfg.threads.max(1))?);
    let shared = Arc::new(Shared {
        client: client(&cfg.coordinator, &cfg.token, cfg.tls_ca.as_deref())?,
        worker_id: Mutex::new(String::new()),
        held: Mutex::new(HashMap::new()),
        anatomies: tokio::sync::Mutex::new(Vec::new()),
        pools,
        free_pools: Mutex::new((0..slots).collect()),
        prepare_pool,
        registering: tokio::sync::Mutex::new(()),
        heartbeat_ms: std::sync::atomic::AtomicU64::new(2_000),
        interval_changed: tokio::sync::Notify::new(),
    });
    let _cancel_on_exit = CancelOnDrop(shared.clone());
    // The liveness file is kept fresh while the first registration waits for a coordinator
    // that is slow to come up (the heartbeat loop takes over once registered).
    let first_ticks = cfg.alive_file.clone().map(|f| {
        AbortOnDrop(tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(2));
            loop {
                tick.tick().await;
                touch_alive(&f);
            }
        }))
    });
    register(&shared, &cfg, &mut shutdown).await?;
    drop(first_ticks);
    // Aborted when this future is dropped: a killed worker stops heartbeating at once.
    let _heartbeats = AbortOnDrop(tokio::spawn(heartbeat_loop(
        shared.clone(),
        cfg.clone(),
        shutdown.clone(),
    )));
    let mut running: JoinSet<JobOutcome> = JoinSet::new();
    let mut summary = WorkerSummary::default();
    let mut backoff = Duration::from_millis(100);
    let mut unreachable = Unreachable::default();
    // Whether the last lease reply said the run is over. Kept across polls: a coordinator that
    // has told every worker may stop serving before a worker polls again.
    let mut run_over = false;
    loop {
        if *shutdown.borrow() {
            break;
        }
        let free = slots.saturating_sub(running.len());
        let mut wait = Duration::from_millis(500);
        if free > 0 {
            let worker_id = shared.worker_id.lock().unwrap().clone();
            let req = pb::LeaseRequest {
                worker_id: worker_id.clone(),
                max_jobs: free as u32,
            };
            match shared.client.clone().lease_jobs(req).await {
                Ok(resp) => {
                    backoff = Duration::from_millis(100);
                    unreachable = Unreachable::default();
                    let resp = resp.into_inner();
                    run_over = resp.finished;
                    if run_over {
                        // The run is decided: no result of a job still held is needed.
                        shared.cancel_held();
                    }
                    wait = Duration::from_millis(resp.retry_after_ms.clamp(10, 5000));
                    if resp.jobs.len() > free {
                        // More than asked for: the rest would overfill the slots (their
                        // leases, never heartbeaten, expire and are leased again).
                        warn!(
                            asked = free,
                            got = resp.jobs.len(),
                            "the coordinator leased more jobs than asked for; the rest are left"
                        );
                    }
                    for job in resp.jobs.into_iter().take(free) {
                        let id = job.job_id.clone();
                        match JobSpec::try_from(job) {
                            Ok(spec) => match shared.hold(&spec.job_id) {
                                Some(cancel) => {
                                    running.spawn(run_job(shared.clone(), spec, cancel));
                                }
                                None => debug!(job = %id, "already running here; kept"),
                            },
                            Err(e) => {
                                warn!(job = %id, error = %e, "refusing a malformed job");
                                report_failure(&shared, &id, &e.to_string()).await;
                            }
                        }
                    }
                }
                Err(s) if s.code() == Code::NotFound || s.code() == Code::FailedPrecondition => {
                    reregister(&shared, &cfg, &mut shutdown, &worker_id).await?;
                    continue;
                }
                Err(s) if transient(&s) => {
                    unreachable.note(&s);
                    wait = backoff;
                    backoff = (backoff * 2).min(MAX_RETRY_INTERVAL);
                }
                Err(s) => {
                    return Err(WorkerError::InvalidSetting {
                        field: "coordinator",
                        reason: format!("refused: {s}"),
                    });
                }
            }
        }
        if run_over && running.is_empty() {
            if cfg.exit_when_finished {
                info!("run finished; worker exits");
                break;
            }
            // Waiting for the next run: poll slowly.
            wait = Duration::from_secs(5);
        }
        tokio::select! {
            done = running.join_next(), if !running.is_empty() => {
                match done {
                    Some(Ok(JobOutcome::Submitted)) => summary.jobs_done += 1,
                    Some(Ok(JobOutcome::Failed)) => summary.jobs_failed += 1,
                    Some(Ok(JobOutcome::Cancelled)) => summary.jobs_cancelled += 1,
                    Some(Err(e)) => warn!(error = %e, "a job task panicked"),
                    None => {}
                }
            }
            _ = tokio::time::sleep(wait), if free > 0 || running.is_empty() => {}
            // (A dropped sender is a shutdown too: waiting on it again would spin.)
            changed = shutdown.changed() => if changed.is_err() { break },
        }
    }
    // The evaluations run on blocking threads, which aborting their tasks does not stop.
    shared.cancel_held();
    running.abort_all();
    Ok(summary)
}

struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Says, at `warn`, that the coordinator has been unreachable for a while, and why (a TLS or
/// address mistake looks like this too), then again every minute; the retries themselves log
/// at `debug`.
#[derive(Default)]
struct Unreachable {
    /// The first failure since the last success.
    since: Option<std::time::Instant>,
    next_warning: Duration,
}

impl Unreachable {
    fn note(&mut self, s: &Status) {
        let since = *self.since.get_or_insert_with(|| {
            self.next_warning = Duration::from_secs(30);
            std::time::Instant::now()
        });
        let waited = since.elapsed();
        if waited >= self.next_warning {
            warn!(error = %s, waited_s = waited.as_secs(), "coordinator unreachable; still retrying");
            self.next_warning = waited + Duration::from_secs(60);
        } else {
            debug!(error = %s, "coordinator unreachable; retrying");
        }
    }
}

fn touch_alive(f: &std::path::Path) {
    let _ = std::fs::write(f, format!("{:?}\n", std::time::SystemTime::now()));
}

/// Registers (waiting for a coordinator that is not up yet) and takes the heartbeat interval
/// it asks for.
async fn register(
    shared: &Shared,
    cfg: &WorkerConfig,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<()> {
    let mut backoff = Duration::from_millis(100);
    let mut unreachable = Unreachable::default();
    loop {
        let req = pb::RegisterRequest {
            name: cfg.name.clone(),
            cores: cfg.threads as u32,
            slots: cfg.slots.max(1) as u32,
            version: crate::evaluator_version(),
        };
        match shared.client.clone().register(req).await {
            Ok(r) => {
                let r = r.into_inner();
                info!(worker = %r.worker_id, heartbeat_ms = r.heartbeat_ms, "registered");
                *shared.worker_id.lock().unwrap() = r.worker_id;
                let every = r.heartbeat_ms.clamp(100, 600_000);
                if shared.heartbeat_ms.swap(every, Ordering::Relaxed) != every {
                    shared.interval_changed.notify_one();
                }
                return Ok(());
            }
            Err(s) if transient(&s) => {
                unreachable.note(&s);
                let dropped = tokio::select! {
                    _ = tokio::time::sleep(backoff) => false,
                    changed = shutdown.changed() => changed.is_err(),
                };
                if dropped || *shutdown.borrow() {
                    return Err(WorkerError::InvalidSetting {
                        field: "coordinator",
                        reason: "shut down before registering".into(),
                    });
                }
                backoff = (backoff * 2).min(MAX_RETRY_INTERVAL);
            }
            Err(s) => {
                return Err(WorkerError::InvalidSetting {
                    field: "coordinator",
                    reason: format!("registration refused: {s}"),
                });
            }
        }
    }
}

/// Registers again after the coordinator forgot the id `stale` (it restarted), unless the
/// other task (job loop or heartbeats) already has.
async fn reregister(
    shared: &Shared,
    cfg: &WorkerConfig,
    shutdown: &mut watch::Receiver<bool>,
    stale: &str,
) -> Result<()> {
    let _one = shared.registering.lock().await;
    if *shared.worker_id.lock().unwrap() != stale {
        return Ok(());
    }
    info!("coordinator does not know this worker (restarted?); registering again");
    register(shared, cfg, shutdown).await
}

async fn heartbeat_loop(
    shared: Arc<Shared>,
    cfg: WorkerConfig,
    mut shutdown: watch::Receiver<bool>,
) {
    let mut every_ms = shared.heartbeat_ms.load(Ordering::Relaxed);
    let mut tick = tokio::time::interval(Duration::from_millis(every_ms));
    // Registration retries while the coordinator is unreachable; on its own task, so that the
    // ticks (and the liveness file) go on meanwhile.
    let mut registering: Option<AbortOnDrop> = None;
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            // (Then a heartbeat goes out at once: the coordinator just registered with learns
            // of the jobs in flight without waiting for a tick.)
            _ = shared.interval_changed.notified() => {}
            _ = shutdown.changed() => return,
        }
        if let Some(f) = &cfg.alive_file {
            touch_alive(f);
        }
        // A coordinator registered with since then may ask for another interval.
        let want = shared.heartbeat_ms.load(Ordering::Relaxed);
        if want != every_ms {
            every_ms = want;
            tick = tokio::time::interval(Duration::from_millis(every_ms));
            tick.tick().await;
        }
        // The copies reported: a reply cancels only these, not a copy of the same job leased
        // again while the reply was on its way.
        let sent: Vec<(String, Arc<AtomicBool>)> = shared
            .held
            .lock()
            .unwrap()
            .iter()
            .map(|(id, c)| (id.clone(), c.clone()))
            .collect();
        if sent.is_empty() {
            continue;
        }
        let jobs: Vec<String> = sent.iter().map(|(id, _)| id.clone()).collect();
        let worker_id = shared.worker_id.lock().unwrap().clone();
        let req = pb::HeartbeatRequest {
            worker_id: worker_id.clone(),
            job_ids: jobs,
        };
        match shared.client.clone().heartbeat(req).await {
            Ok(r) => {
                for id in r.into_inner().cancelled {
                    if let Some((_, cancel)) = sent.iter().find(|(s, _)| *s == id) {
                        debug!(job = %id, "the coordinator no longer needs this job");
                        cancel.store(true, Ordering::Relaxed);
                    }
                }
            }
            // A busy worker does not poll for leases, so the heartbeats register it again:
            // the restarted coordinator then adopts the jobs in flight instead of leasing them
            // out a second time.
            Err(e) if e.code() == Code::NotFound => {
                if registering.as_ref().is_none_or(|r| r.0.is_finished()) {
                    let (shared, cfg, mut shutdown) =
                        (shared.clone(), cfg.clone(), shutdown.clone());
                    registering = Some(AbortOnDrop(tokio::spawn(async move {
                        if let Err(e) = reregister(&shared, &cfg, &mut shutdown, &worker_id).await {
                            warn!(error = %e, "could not register again");
                        }
                    })));
                }
            }
            Err(e) => debug!(error = %e, "heartbeat failed"),
        }
    }
}

async fn report_failure(shared: &Shared, job_id: &str, error: &str) {
    let worker_id = shared.worker_id.lock().unwrap().clone();
    let req = pb::FailureRequest {
        worker_id,
        job_id: job_id.to_string(),
        error: error.to_string(),
    };
    if let Err(e) = shared.client.clone().report_failure(req).await {
        warn!(job = %job_id, error = %e, "could not report a failure");
    }
}

/// Fetches (once) and prepares the anatomy with `hash`. A coordinator that is unreachable
/// (restarting) is waited for, unless the job is cancelled meanwhile.
async fn environment(
    shared: &Shared,
    hash: &str,
    cancel: &AtomicBool,
) -> std::result::Result<Arc<Environment>, String> {
    let mut cache = shared.anatomies.lock().await;
    if let Some(i) = cache.iter().position(|(h, _, _)| h == hash) {
        let mut hit = cache.remove(i);
        hit.2 = std::time::Instant::now();
        let env = hit.1.clone();
        cache.push(hit);
        return Ok(env);
    }
    let mut backoff = Duration::from_millis(100);
    let bytes = loop {
        match fetch_anatomy(shared, hash).await {
            Ok(bytes) => break bytes,
            Err(s) if transient(&s) && !cancel.load(Ordering::Relaxed) => {
                debug!(anatomy = %hash, error = %s, "fetching the anatomy; retrying");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(MAX_RETRY_INTERVAL);
            }
            Err(s) => return Err(format!("fetching anatomy {hash}: {s}")),
        }
    };
    let want = hash.to_string();
    let pool = shared.prepare_pool.clone();
    let env = tokio::task::spawn_blocking(move || {
        pool.install(|| {
            let a = Anatomy::from_bytes(&bytes).map_err(|e| e.to_string())?;
            if a.hash != want {
                return Err(format!(
                    "anatomy hash {} is not the requested {want}",
                    a.hash
                ));
            }
            Ok(Arc::new(Environment::new(&a)))
        })
    })
    .await
    .map_err(|e| e.to_string())??;
    cache.push((hash.to_string(), env.clone(), std::time::Instant::now()));
    // (Jobs still running on an evicted one keep their own reference.)
    while cache.len() > MAX_CACHED_ANATOMIES && cache[0].2.elapsed() > CACHE_IDLE {
        cache.remove(0);
    }
    Ok(env)
}

/// One attempt at streaming the anatomy blob with `hash`.
async fn fetch_anatomy(shared: &Shared, hash: &str) -> std::result::Result<Vec<u8>, Status> {
    let mut stream = shared
        .client
        .clone()
        .fetch_anatomy(pb::FetchAnatomyRequest {
            hash: hash.to_string(),
        })
        .await?
        .into_inner();
    let mut bytes = Vec::new();
    while let Some(chunk) = stream.message().await? {
        if chunk.offset as usize != bytes.len() {
            return Err(Status::data_loss(format!(
                "anatomy {hash}: chunk at offset {} after {} bytes",
                chunk.offset,
                bytes.len()
            )));
        }
        bytes.extend_from_slice(&chunk.data);
    }
    Ok(bytes)
}

/// Evaluates one job and submits its result, unless `cancel` is set first.
async fn run_job(shared: Arc<Shared>, job: JobSpec, cancel: Arc<AtomicBool>) -> JobOutcome {
    let outcome = async {
        let env = environment(&shared, &job.anatomy_hash, &cancel).await?;
        let pool_index = shared
            .free_pools
            .lock()
            .unwrap()
            .pop()
            .ok_or("no free evaluation pool")?;
        let pool = shared.pools[pool_index].clone();
        let (req, robot) = (job.request.clone(), job.robot);
        let opts = EvalOptions {
            cancel: Some(cancel.clone()),
            measure_span: false,
            ..EvalOptions::default()
        };
        let result =
            tokio::task::spawn_blocking(move || evaluate(&env, &robot, &req, &opts, &pool, None))
                .await;
        shared.free_pools.lock().unwrap().push(pool_index);
        result.map_err(|e| e.to_string())
    }
    .await;
    let outcome = match outcome {
        Ok(Err(WorkerError::Cancelled)) => {
            debug!(job = %job.job_id, "cancelled");
            JobOutcome::Cancelled
        }
        Ok(Ok(ev)) => {
            let mut backoff = Duration::from_millis(100);
            loop {
                // A coordinator that has gone for good never takes the result; one that
                // cancelled the job does not need it.
                if cancel.load(Ordering::Relaxed) {
                    break JobOutcome::Cancelled;
                }
                let worker_id = shared.worker_id.lock().unwrap().clone();
                let req = submit_request(&worker_id, &job, &ev);
                match shared.client.clone().submit_result(req).await {
                    Ok(r) => {
                        let r = r.into_inner();
                        debug!(job = %job.job_id, duplicate = r.duplicate, "submitted");
                        break JobOutcome::Submitted;
                    }
                    // NotFound and the rest are permanent: the job is not one of the run's.
                    Err(s) if transient(&s) => {
                        tokio::time::sleep(backoff).await;
                        backoff = (backoff * 2).min(MAX_RETRY_INTERVAL);
                    }
                    // Reported as a failure: the same inputs give the same result, so a
                    // refused one would otherwise be leased out and refused again for ever,
                    // where `max_failures` ends the run with the reason. (A job that is done
                    // already, or not the run's, makes the report a no-op.)
                    Err(s) => {
                        warn!(job = %job.job_id, error = %s, "result refused");
                        report_failure(&shared, &job.job_id, &format!("result refused: {s}")).await;
                        break JobOutcome::Failed;
                    }
                }
            }
        }
        _ if cancel.load(Ordering::Relaxed) => JobOutcome::Cancelled,
        Ok(Err(e)) => failed(&shared, &job.job_id, &e.to_string()).await,
        Err(e) => failed(&shared, &job.job_id, &e).await,
    };
    shared.release(&job.job_id, &cancel);
    outcome
}

async fn failed(shared: &Shared, job_id: &str, error: &str) -> JobOutcome {
    warn!(job = %job_id, error = %error, "evaluation failed");
    report_failure(shared, job_id, error).await;
    JobOutcome::Failed
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shared() -> Shared {
        Shared {
            client: client("http://127.0.0.1:1", "t", None).unwrap(),
            worker_id: Mutex::new(String::new()),
            held: Mutex::new(HashMap::new()),
            anatomies: tokio::sync::Mutex::new(Vec::new()),
            pools: Vec::new(),
            free_pools: Mutex::new(Vec::new()),
            prepare_pool: Arc::new(thread_pool(1).unwrap()),
            registering: tokio::sync::Mutex::new(()),
            heartbeat_ms: std::sync::atomic::AtomicU64::new(2_000),
            interval_changed: tokio::sync::Notify::new(),
        }
    }

    /// A job leased again while it runs here is kept, not run twice; one leased again while
    /// its cancelled predecessor is still stopping replaces it, and the predecessor's end
    /// does not remove the new entry (whose heartbeats hold the new lease).
    #[tokio::test]
    async fn a_job_leased_twice_is_held_once() {
        let s = shared();
        let first = s.hold("x").unwrap();
        assert!(s.hold("x").is_none(), "running and wanted: kept");
        first.store(true, Ordering::Relaxed);
        let second = s.hold("x").unwrap();
        assert!(!Arc::ptr_eq(&first, &second));
        s.release("x", &first);
        assert!(
            s.held.lock().unwrap().contains_key("x"),
            "the new entry stays"
        );
        s.cancel_held();
        assert!(second.load(Ordering::Relaxed));
        s.release("x", &second);
        assert!(s.held.lock().unwrap().is_empty());
    }

    #[tokio::test]
    async fn https_needs_its_ca_and_http_takes_none() {
        let e = client("https://127.0.0.1:1", "t", None)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("--tls-ca"), "{e}");
        let e = client("http://127.0.0.1:1", "t", Some(b"pem"))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("not https"), "{e}");
    }

    #[test]
    fn threads_are_split_evenly_between_jobs() {
        for threads in 1..=300 {
            for slots in 1..=40 {
                let p = pool_sizes(threads, slots);
                assert_eq!(p.len(), slots);
                let (lo, hi) = (*p.iter().min().unwrap(), *p.iter().max().unwrap());
                assert!(
                    lo >= 1 && hi - lo <= 1,
                    "{threads} threads, {slots} jobs: {p:?}"
                );
                // Every thread is used (each job has at least one even when there are fewer).
                assert_eq!(
                    p.iter().sum::<usize>(),
                    threads.max(slots),
                    "{threads}/{slots}"
                );
            }
        }
        assert_eq!(
            pool_sizes(124, 16),
            [8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 7, 7, 7, 7]
        );
        assert_eq!(pool_sizes(124, 8), [16, 16, 16, 16, 15, 15, 15, 15]);
    }

    #[test]
    fn default_jobs_give_each_about_sixteen_threads() {
        assert_eq!(default_jobs(0), 1);
        assert_eq!(default_jobs(1), 1);
        assert_eq!(default_jobs(2), 1);
        assert_eq!(default_jobs(16), 1);
        assert_eq!(default_jobs(17), 2);
        assert_eq!(default_jobs(124), 8);
        assert_eq!(default_jobs(128), 8);
        assert_eq!(default_jobs(1 << 20), MAX_JOBS);
        for t in 1..=1024 {
            let p = pool_sizes(t, default_jobs(t));
            assert!(p.iter().all(|&n| n <= THREADS_PER_JOB), "{t}: {p:?}");
            assert!(
                p.iter().all(|&n| n >= THREADS_PER_JOB / 2) || t < 16,
                "{t}: {p:?}"
            );
        }
    }
}
