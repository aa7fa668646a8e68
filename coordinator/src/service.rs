//! The gRPC service workers talk to, and the token check in front of it. Every request is
//! validated before anything is stored: bad fields are `InvalidArgument`, unknown workers,
//! jobs and anatomies `NotFound`, a missing or wrong token `Unauthenticated`.

use std::pin::Pin;
use std::sync::Arc;

use dexopt_proto::v1 as pb;
use dexopt_proto::v1::coordinator_server::Coordinator;
use dexopt_worker::convert::{SubmittedResult, check_hash, design_to};
use tokio_stream::Stream;
use tonic::{Request, Response, Status};
use tracing::{debug, info, warn};

use crate::asa::evaluation_seed;
use crate::hub::{DriverEvent, Hub, JobKey, parse_job_id};
use crate::scheduler::FailureOutcome;
use crate::storage::{EvaluationRecord, Inserted, Storage, now_ms};

/// Bytes per anatomy chunk.
const CHUNK: usize = 1 << 20;

pub struct CoordinatorService<S> {
    pub hub: Arc<Hub>,
    pub store: Arc<S>,
}

/// Checks `authorization: Bearer <token>` in constant time.
#[derive(Clone)]
pub struct TokenCheck {
    expected: Arc<Vec<u8>>,
}

impl TokenCheck {
    pub fn new(token: &str) -> Self {
        Self {
            expected: Arc::new(format!("Bearer {token}").into_bytes()),
        }
    }
}

impl tonic::service::Interceptor for TokenCheck {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let got = req
            .metadata()
            .get("authorization")
            .map(|v| v.as_bytes())
            .unwrap_or(b"");
        let e = &self.expected;
        let mut diff = (got.len() != e.len()) as u8;
        for (i, b) in e.iter().enumerate() {
            diff |= b ^ got.get(i).copied().unwrap_or(0);
        }
        if diff == 0 {
            Ok(req)
        } else {
            Err(Status::unauthenticated("missing or wrong token"))
        }
    }
}

impl<S: Storage> CoordinatorService<S> {
    /// Whether a job id this coordinator does not hold can no longer be needed: not one of the
    /// run's, of an iteration already decided, or the run is over.
    fn is_obsolete(&self, job_id: &str) -> bool {
        let hub = &self.hub;
        match parse_job_id(job_id) {
            None => true,
            Some(k) if k.run_tag != hub.run_tag => true,
            Some(JobKey { iteration, pos, .. }) => {
                hub.is_finished()
                    || iteration > hub.settings.iterations
                    || pos >= hub.anatomies.len()
                    || hub.decided.lock().unwrap().contains_key(&iteration)
            }
        }
    }

    fn known_worker(&self, id: &str) -> Result<(), Status> {
        if self.hub.scheduler.lock().unwrap().knows_worker(id) {
            Ok(())
        } else {
            Err(Status::not_found(format!(
                "unknown worker '{id}'; register first"
            )))
        }
    }
}

#[tonic::async_trait]
impl<S: Storage> Coordinator for CoordinatorService<S> {
    async fn register(
        &self,
        req: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterResponse>, Status> {
        let r = req.into_inner();
        if r.name.is_empty() || r.name.len() > 200 || !r.name.chars().all(|c| c.is_ascii_graphic())
        {
            return Err(Status::invalid_argument(
                "name: 1 to 200 printable characters, no spaces",
            ));
        }
        if r.cores == 0 || r.cores > 1 << 16 {
            return Err(Status::invalid_argument("cores: must be in 1 ..= 65536"));
        }
        if r.slots == 0 || r.slots > 1024 {
            return Err(Status::invalid_argument("slots: must be in 1 ..= 1024"));
        }
        let ours = dexopt_worker::evaluator_version();
        if r.version != ours {
            let theirs: String = r.version.chars().take(64).collect();
            return Err(Status::failed_precondition(format!(
                "worker version '{theirs}' differs from the coordinator's '{ours}': one run must not mix two evaluators' scores"
            )));
        }
        let id = self
            .hub
            .scheduler
            .lock()
            .unwrap()
            .register(&r.name, r.cores, r.slots);
        info!(worker = %id, cores = r.cores, slots = r.slots, "worker registered");
        let _ = self.hub.events.send(DriverEvent::Capacity);
        Ok(Response::new(pb::RegisterResponse {
            worker_id: id,
            heartbeat_ms: self.hub.heartbeat_ms,
        }))
    }

    async fn lease_jobs(
        &self,
        req: Request<pb::LeaseRequest>,
    ) -> Result<Response<pb::LeaseResponse>, Status> {
        let r = req.into_inner();
        self.known_worker(&r.worker_id)?;
        if r.max_jobs == 0 || r.max_jobs > 1024 {
            return Err(Status::invalid_argument("max_jobs: must be in 1 ..= 1024"));
        }
        let finished = self.hub.is_finished();
        let jobs = {
            let mut s = self.hub.scheduler.lock().unwrap();
            if finished {
                s.told_finished(&r.worker_id);
            }
            s.lease(&r.worker_id, r.max_jobs as usize)
        };
        Ok(Response::new(pb::LeaseResponse {
            retry_after_ms: if jobs.is_empty() { 200 } else { 0 },
            jobs: jobs.iter().map(pb::Job::from).collect(),
            finished,
        }))
    }

    async fn heartbeat(
        &self,
        req: Request<pb::HeartbeatRequest>,
    ) -> Result<Response<pb::HeartbeatResponse>, Status> {
        let r = req.into_inner();
        self.known_worker(&r.worker_id)?;
        if r.job_ids.len() > 4096 {
            return Err(Status::invalid_argument("job_ids: too many"));
        }
        let hb = self
            .hub
            .scheduler
            .lock()
            .unwrap()
            .heartbeat(&r.worker_id, &r.job_ids);
        if hb.adopted > 0 {
            info!(worker = %r.worker_id, jobs = hb.adopted, "adopted jobs already in flight");
        }
        let mut cancelled = hb.cancelled;
        // A job this coordinator does not hold may be one it has yet to re-create after a
        // restart: only one that can no longer matter is dropped.
        cancelled.extend(hb.unknown.into_iter().filter(|id| self.is_obsolete(id)));
        Ok(Response::new(pb::HeartbeatResponse { cancelled }))
    }

    async fn submit_result(
        &self,
        req: Request<pb::SubmitRequest>,
    ) -> Result<Response<pb::SubmitResponse>, Status> {
        let r = SubmittedResult::try_from(req.into_inner())?;
        if !self.hub.is_loaded() {
            return Err(Status::unavailable(
                "the coordinator is loading the run; retry",
            ));
        }
        // The job id names the iteration, anatomy and design; check the submission against
        // what the run would have asked for (so results survive a coordinator restart).
        let short: String = r.job_id.chars().take(120).collect();
        let JobKey {
            run_tag,
            iteration,
            pos,
            design_key: key,
        } = parse_job_id(&r.job_id)
            .ok_or_else(|| Status::not_found(format!("unknown job '{short}'")))?;
        let hub = &self.hub;
        if run_tag != hub.run_tag {
            return Err(Status::not_found(format!(
                "job '{short}' belongs to another run (this is run '{}', tag {})",
                hub.run_name, hub.run_tag
            )));
        }
        if iteration > hub.settings.iterations || pos >= hub.anatomies.len() {
            return Err(Status::not_found(format!("unknown job '{short}'")));
        }
        if hub.anatomies[pos].0 != r.anatomy_hash {
            return Err(Status::invalid_argument(
                "anatomy_hash: does not match the job",
            ));
        }
        if EvaluationRecord::design_key(&r.design.to_array()) != key {
            return Err(Status::invalid_argument("design: does not match the job"));
        }
        if r.budget != hub.settings.budget.at(iteration) {
            return Err(Status::invalid_argument("budget: does not match the job"));
        }
        if r.seed != evaluation_seed(hub.settings.seed, iteration) {
            return Err(Status::invalid_argument("seed: does not match the job"));
        }
        let decision = hub.decision.read().await;
        // A job this coordinator does not hold (a restart has not re-created it yet, or it was
        // forgotten) takes its design's number, or the iteration's next one.
        let held = hub
            .scheduler
            .lock()
            .unwrap()
            .spec(&r.job_id)
            .map(|s| s.candidate);
        let candidate =
            held.unwrap_or_else(|| hub.candidates.lock().unwrap().number(iteration, &key));
        let rec = EvaluationRecord {
            run_id: hub.run_id,
            iteration,
            candidate,
            anatomy_hash: r.anatomy_hash.clone(),
            budget: r.budget,
            seed: r.seed,
            design: r.design.to_array(),
            rvdsa_sr: r.rvdsa_sr,
            voxel_coverage: r.voxel_coverage,
            left_rvdsa_sr: r.left.rvdsa_sr,
            right_rvdsa_sr: r.right.rvdsa_sr,
            left_voxel: r.left.voxel_coverage,
            right_voxel: r.right.voxel_coverage,
            speculative: hub.is_discarded(iteration, &key),
            worker: r.worker_id.clone(),
            elapsed_s: r.elapsed_s,
            result: r.result_json.clone(),
            created_ms: now_ms(),
        };
        let outcome = self
            .store
            .insert_evaluation(&rec)
            .await
            .map_err(|e| Status::unavailable(format!("storage: {e}")))?;
        drop(decision);
        hub.scheduler.lock().unwrap().complete(&r.job_id);
        match outcome {
            Inserted::New => {
                let _ = hub.events.send(DriverEvent::Evaluated(Box::new(rec)));
                Ok(Response::new(pb::SubmitResponse {
                    accepted: true,
                    duplicate: false,
                }))
            }
            Inserted::Existing(old) if old.same_scores(&rec) => {
                // The driver may never have heard of the stored row: a handler dropped
                // between the commit and its event (the client went away), or a commit whose
                // reply was lost (the worker retried). The event is idempotent.
                let _ = hub.events.send(DriverEvent::Evaluated(old));
                Ok(Response::new(pb::SubmitResponse {
                    accepted: true,
                    duplicate: true,
                }))
            }
            Inserted::Existing(old) => {
                warn!(
                    job = %r.job_id,
                    stored = old.rvdsa_sr,
                    submitted = rec.rvdsa_sr,
                    "a second result for a job differs from the stored one: the evaluation is not deterministic"
                );
                // The stored row stays authoritative, and the job is done: the driver must
                // hear of it even if the first submission's event was lost, or it would wait
                // for the job forever.
                let _ = hub.events.send(DriverEvent::Evaluated(old));
                Err(Status::failed_precondition(
                    "a different result for this job is stored; evaluations must be deterministic",
                ))
            }
        }
    }

    async fn report_failure(
        &self,
        req: Request<pb::FailureRequest>,
    ) -> Result<Response<pb::FailureResponse>, Status> {
        let r = req.into_inner();
        self.known_worker(&r.worker_id)?;
        // (NUL dropped: Postgres text cannot hold it, and the message may become the run's
        // stored status.)
        let error: String = r.error.chars().filter(|&c| c != '\0').take(2000).collect();
        if r.job_id.len() > dexopt_worker::convert::MAX_ID_LEN {
            return Err(Status::invalid_argument("job_id: too long"));
        }
        let outcome = self
            .hub
            .scheduler
            .lock()
            .unwrap()
            .fail(&r.job_id, &r.worker_id, &error);
        match outcome {
            FailureOutcome::Unknown => {
                return Err(Status::not_found(format!("unknown job '{}'", r.job_id)));
            }
            FailureOutcome::Dropped => {
                debug!(job = %r.job_id, error = %error, "a cancelled job failed; dropped");
            }
            FailureOutcome::NotHolder => {
                debug!(job = %r.job_id, worker = %r.worker_id, "failure report from a worker that no longer holds the job; ignored");
            }
            FailureOutcome::Finished => {
                debug!(job = %r.job_id, worker = %r.worker_id, "failure report for a job that is over; ignored");
            }
            FailureOutcome::Requeued { failures } => {
                warn!(job = %r.job_id, failures, error = %error, "job failed; re-queued");
            }
            FailureOutcome::GaveUp { failures, error } => {
                warn!(job = %r.job_id, failures, error = %error, "job failed too often");
                let _ = self.hub.events.send(DriverEvent::JobFailed {
                    job_id: r.job_id.clone(),
                    attempts: failures,
                    error,
                });
            }
        }
        Ok(Response::new(pb::FailureResponse {}))
    }

    type FetchAnatomyStream = Pin<Box<dyn Stream<Item = Result<pb::AnatomyChunk, Status>> + Send>>;

    async fn fetch_anatomy(
        &self,
        req: Request<pb::FetchAnatomyRequest>,
    ) -> Result<Response<Self::FetchAnatomyStream>, Status> {
        let hash = req.into_inner().hash;
        check_hash("hash", &hash)?;
        let blob = self
            .hub
            .anatomy_blob(&hash)
            .ok_or_else(|| Status::not_found(format!("unknown anatomy {hash}")))?;
        // Chunk by chunk as the client reads (each copied when it is sent): a slow or stalled
        // client holds the shared blob, not a copy of all of it.
        let total = blob.len();
        let chunks = (0..total.div_ceil(CHUNK)).map(move |i| {
            let data = blob[i * CHUNK..((i + 1) * CHUNK).min(total)].to_vec();
            Ok(pb::AnatomyChunk {
                total_size: total as u64,
                offset: (i * CHUNK) as u64,
                data,
            })
        });
        Ok(Response::new(Box::pin(tokio_stream::iter(chunks))))
    }

    async fn get_status(
        &self,
        _req: Request<pb::StatusRequest>,
    ) -> Result<Response<pb::StatusResponse>, Status> {
        let hub = &self.hub;
        let p = hub.progress.lock().unwrap().clone();
        let (c, workers) = {
            let s = hub.scheduler.lock().unwrap();
            (s.counts(), s.active_workers())
        };
        Ok(Response::new(pb::StatusResponse {
            run: hub.run_name.clone(),
            iteration: p.iteration,
            iterations: hub.settings.iterations,
            best_objective: p.best_objective,
            best_design: Some(design_to(&dexopt_common::robot::Design {
                d1: p.best_design[0],
                d2: p.best_design[1],
                d3: p.best_design[2],
            })),
            jobs_queued: c.queued,
            jobs_leased: c.leased,
            jobs_done: c.done,
            jobs_failed: c.failed,
            workers: workers as u64,
            finished: hub.is_finished(),
        }))
    }
}
