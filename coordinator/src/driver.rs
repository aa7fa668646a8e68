//! The run driver: the optimiser loop with speculative parallel evaluation (SPEC section 6).
//!
//! From the current state, candidates for iterations `j+1 .. j+B` are generated as if each
//! predecessor were rejected (a candidate depends only on the current design and its
//! iteration's random stream) and their jobs queued; results are decided in iteration order;
//! at the first acceptance (or re-anneal) the rest of the window is discarded and regenerated.
//! `B = ceil(worker slots / anatomies) + 1`, so every worker has work. The trajectory is that
//! of the sequential run for any `B`, any number of workers, and across crashes: each decided
//! iteration is stored with the optimiser state after it, every evaluation as it arrives, and a
//! resumed run continues from the last stored state, reusing every stored evaluation.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use dexopt_common::robot::Design;
use dexopt_worker::Objective;
use tokio::sync::mpsc;
use tracing::{debug, info, warn};

use crate::asa::{Asa, AsaState};
use crate::error::{CoordinatorError, Result};
use crate::hub::{DriverEvent, Hub};
use crate::storage::{EvaluationRecord, IterationRecord, RunLock, Storage, now_ms};

struct Pending {
    iteration: u64,
    design: Design,
    values: Vec<Option<f64>>,
}

/// How often the driver looks for workers to forget ([`crate::scheduler::Scheduler::forget_workers`]).
const FORGET_WORKERS_EVERY: Duration = Duration::from_secs(60);

/// A worker not heard from for this long is forgotten: far longer than any live worker's
/// silence (it calls at least once a lease timeout while busy, and a predecessor's workers
/// within the reconnect window), and never under ten minutes.
pub fn forget_workers_after(lease_timeout: Duration, reconnect_window: Duration) -> Duration {
    (4 * (lease_timeout + reconnect_window)).max(Duration::from_secs(600))
}

fn objective_of(objective: Objective, e: &EvaluationRecord) -> f64 {
    match objective {
        Objective::Rvdsa => e.rvdsa_sr,
        Objective::Voxel => e.voxel_coverage,
    }
}

/// Drives the run to its last iteration; returns the final optimiser state. The run's status
/// ends as "finished", or as "failed" with the error; both are written while this driver still
/// holds the run's lock (taken from the hub, released when it returns or is aborted), so a
/// coordinator that takes the run over next never has its status overwritten.
pub async fn drive<S: Storage>(
    hub: Arc<Hub>,
    store: Arc<S>,
    events: mpsc::UnboundedReceiver<DriverEvent>,
    on_progress: Option<crate::hub::ProgressFn>,
) -> Result<AsaState> {
    let Some(lock) = hub.lock.lock().unwrap().take() else {
        return Err(CoordinatorError::RunLocked {
            run: hub.run_name.clone(),
        });
    };
    let result = drive_locked(&hub, &store, &lock, events, on_progress).await;
    // A lost lock's status is the next holder's to write. An iteration conflict means another
    // coordinator writes the run, so its status is that one's too; any other error is
    // written only while the lock is still held.
    if let Err(e) = &result
        && !matches!(
            e,
            CoordinatorError::RunLockLost { .. } | CoordinatorError::IterationConflict { .. }
        )
        && lock.ensure_held().await.is_ok()
    {
        let _ = store
            .set_run_status(hub.run_id, "failed", Some(&e.to_string()))
            .await;
    }
    drop(lock);
    result
}

async fn drive_locked<S: Storage>(
    hub: &Arc<Hub>,
    store: &Arc<S>,
    lock: &RunLock,
    mut events: mpsc::UnboundedReceiver<DriverEvent>,
    on_progress: Option<crate::hub::ProgressFn>,
) -> Result<AsaState> {
    let settings = hub.settings.clone();
    let asa = Asa::new(settings.asa, settings.seed);
    let n_anat = hub.anatomies.len();
    let objective = settings.objective;

    // Resume: the last decided state, and every stored evaluation.
    let iterations = store.iterations(hub.run_id).await?;
    let mut known: HashMap<(u64, String, String), f64> = HashMap::new();
    for e in store.evaluations(hub.run_id).await? {
        let key = EvaluationRecord::design_key(&e.design);
        // A resumed run gives a design it generates again its stored number.
        hub.candidates
            .lock()
            .unwrap()
            .record(e.iteration, &key, e.candidate);
        known.insert(
            (e.iteration, key, e.anatomy_hash.clone()),
            objective_of(objective, &e),
        );
    }
    // Decisions are stored in order, one per iteration, each with the state after it: a gap,
    // or a state of another iteration, was not written by dexopt (a resume would skip or
    // repeat iterations).
    if let Some((i, it)) = (0u64..).zip(&iterations).find(|(i, it)| it.iteration != *i) {
        return Err(CoordinatorError::Corrupt(format!(
            "the stored decisions skip from iteration {} to {}",
            i.wrapping_sub(1),
            it.iteration
        )));
    }
    let mut state: Option<AsaState> = match iterations.last() {
        Some(last) => {
            let s: AsaState = serde_json::from_str(&last.state).map_err(|e| {
                CoordinatorError::Corrupt(format!("iteration {} state: {e}", last.iteration))
            })?;
            if s.iteration != last.iteration {
                return Err(CoordinatorError::Corrupt(format!(
                    "iteration {} holds the state of iteration {}",
                    last.iteration, s.iteration
                )));
            }
            Some(s)
        }
        None => None,
    };
    {
        let mut d = hub.decided.lock().unwrap();
        for it in &iterations {
            d.insert(it.iteration, EvaluationRecord::design_key(&it.candidate));
        }
    }
    // Submissions wait for this (see `Hub::loaded`): a result stored before `decided` and
    // the candidate numbers are known would be marked and numbered wrongly for good.
    hub.loaded.store(true, Ordering::SeqCst);
    if let (Some(s), Some(last)) = (&state, iterations.last()) {
        info!(run = %hub.run_name, iteration = s.iteration, evaluations = known.len(), "resuming");
        // Status and metrics show the stored run at once, not zeros until the next decision
        // (which a finished run, served on with `--stay`, never makes).
        *hub.progress.lock().unwrap() = crate::hub::Progress {
            iteration: s.iteration,
            iterations: settings.iterations,
            best_objective: s.best_value,
            best_design: s.best,
            current_design: s.current,
            temperature: last.temperature,
            acceptance_temperature: last.acceptance_temperature,
            evaluations: known.len() as u64,
            evaluations_per_s: 0.0,
            accepted: s.accepted,
        };
    }
    let mut next = state.as_ref().map_or(0, |s| s.iteration + 1);
    let mut window: Vec<Pending> = Vec::new();
    let started = Instant::now();
    let mut evaluated_here: u64 = 0;
    let mut lock_checked = Instant::now();
    let mut workers_forgotten = Instant::now();
    let mut heartbeat_settled = false;

    loop {
        if next > settings.iterations && window.is_empty() {
            break;
        }
        {
            let mut sch = hub.scheduler.lock().unwrap();
            for id in sch.expire(Instant::now()) {
                debug!(job = %id, "lease expired; job re-queued");
            }
            if workers_forgotten.elapsed() >= FORGET_WORKERS_EVERY {
                workers_forgotten = Instant::now();
                let idle = forget_workers_after(sch.lease_timeout(), hub.reconnect_window());
                let n = sch.forget_workers(Instant::now(), idle);
                if n > 0 {
                    debug!(workers = n, "forgot workers not heard from for {idle:?}");
                }
            }
        }
        // Fill the speculation window.
        let slots = hub.scheduler.lock().unwrap().active_slots().max(1) as usize;
        let depth = (slots.div_ceil(n_anat) + 1).min(64);
        while window.len() < depth {
            let i = window.last().map_or(next, |p| p.iteration + 1);
            // Nothing can be generated before the initial design has a value.
            if i > settings.iterations || (state.is_none() && i > 0) {
                break;
            }
            let design = match &state {
                None => asa.initial(),
                Some(s) => asa.candidate(s, i),
            };
            let key = EvaluationRecord::design_key(&design.to_array());
            let candidate = hub.candidates.lock().unwrap().number(i, &key);
            let mut values = vec![None; n_anat];
            for (pos, (hash, _)) in hub.anatomies.iter().enumerate() {
                match known.get(&(i, key.clone(), hash.clone())) {
                    Some(v) => values[pos] = Some(*v),
                    None => {
                        let job = hub.job(i, candidate, design, pos);
                        let mut sch = hub.scheduler.lock().unwrap();
                        // A job that failed for good while nothing waited for it (its
                        // candidate discarded, its failure ignored) and is wanted again,
                        // regenerated identically: the run cannot go on without it.
                        if let Some((attempts, error)) = sch.gave_up(&job.job_id) {
                            return Err(CoordinatorError::JobFailed {
                                job: job.job_id,
                                attempts,
                                error,
                            });
                        }
                        sch.enqueue(job, (i, pos as u32));
                    }
                }
            }
            window.push(Pending {
                iteration: i,
                design,
                values,
            });
        }
        // Decide every complete iteration at the head of the window.
        while let Some(head) = window.first() {
            if head.values.iter().any(Option::is_none) {
                break;
            }
            let i = head.iteration;
            let f = head.values.iter().map(|v| v.unwrap()).sum::<f64>() / n_anat as f64;
            let design = head.design;
            let (new_state, accepted) = match &state {
                None => (asa.initial_state(design, f), true),
                Some(s) => asa.decide(s, i, design, f),
            };
            let rec = IterationRecord {
                run_id: hub.run_id,
                iteration: i,
                candidate: design.to_array(),
                objective: f,
                accepted,
                current: new_state.current,
                current_objective: new_state.current_value,
                best: new_state.best,
                best_objective: new_state.best_value,
                budget: settings.budget.at(i),
                // The temperature the candidate was drawn at, before any re-anneal of this
                // decision (iteration 0's design is not drawn: its own state).
                temperature: asa.generating_temperature(state.as_ref().unwrap_or(&new_state), 0, i),
                acceptance_temperature: asa.acceptance_temperature(i),
                state: serde_json::to_string(&new_state).expect("state serialises"),
                created_ms: now_ms(),
            };
            {
                // With the service's submissions shut out (see `Hub::decision`), so that a
                // late result of a discarded candidate is either marked by this transaction
                // or sees the decision.
                let _decision = hub.decision.write().await;
                lock.ensure_held().await?;
                store.insert_iteration(&rec).await?;
                hub.decided
                    .lock()
                    .unwrap()
                    .insert(i, EvaluationRecord::design_key(&rec.candidate));
            }
            let regenerate = match &state {
                None => true,
                Some(before) => Asa::changes_generation(before, &new_state),
            };
            if regenerate {
                let mut sch = hub.scheduler.lock().unwrap();
                for p in window.drain(..).skip(1) {
                    for (pos, v) in p.values.iter().enumerate() {
                        if v.is_none() {
                            let key = EvaluationRecord::design_key(&p.design.to_array());
                            sch.cancel(&hub.job_id(p.iteration, pos, &key));
                        }
                    }
                }
            } else {
                window.remove(0);
            }
            hub.scheduler
                .lock()
                .unwrap()
                .forget_before(i.saturating_sub(2));
            state = Some(new_state);
            next = i + 1;
            let s = state.as_ref().unwrap();
            let progress = crate::hub::Progress {
                iteration: i,
                iterations: settings.iterations,
                best_objective: s.best_value,
                best_design: s.best,
                current_design: s.current,
                temperature: rec.temperature,
                acceptance_temperature: rec.acceptance_temperature,
                evaluations: known.len() as u64,
                evaluations_per_s: evaluated_here as f64
                    / started.elapsed().as_secs_f64().max(1e-9),
                accepted: s.accepted,
            };
            *hub.progress.lock().unwrap() = progress.clone();
            if let Some(cb) = &on_progress {
                cb(&progress);
            }
        }
        if next > settings.iterations && window.is_empty() {
            break;
        }
        // Between decisions too, so that a coordinator that lost its run says so within a
        // minute even while one iteration's evaluations take hours.
        if lock_checked.elapsed() >= Duration::from_millis(hub.lock_check_ms) {
            lock.ensure_held().await?;
            lock_checked = Instant::now();
        }
        // Once a predecessor's workers have all had the time to call back (and so to register
        // again at this coordinator's interval), the run's stored heartbeat is this one's.
        if !heartbeat_settled && let Some(ms) = hub.heartbeat_to_settle(started.elapsed()) {
            lock.ensure_held().await?;
            store.set_serving_heartbeat(hub.run_id, ms).await?;
            heartbeat_settled = true;
        }
        // Wait for results.
        let ev = tokio::select! {
            ev = events.recv() => ev,
            _ = tokio::time::sleep(Duration::from_millis(250)) => None,
        };
        let mut pending_events: Vec<DriverEvent> = ev.into_iter().collect();
        while let Ok(e) = events.try_recv() {
            pending_events.push(e);
        }
        for ev in pending_events {
            match ev {
                DriverEvent::Evaluated(e) => {
                    let key = EvaluationRecord::design_key(&e.design);
                    let v = objective_of(objective, &e);
                    for p in window.iter_mut() {
                        if p.iteration == e.iteration
                            && EvaluationRecord::design_key(&p.design.to_array()) == key
                            && let Some(pos) = hub.anatomy_position(&e.anatomy_hash)
                        {
                            p.values[pos] = Some(v);
                        }
                    }
                    // (A repeated submission of a stored result sends its event again.)
                    if known
                        .insert((e.iteration, key, e.anatomy_hash.clone()), v)
                        .is_none()
                    {
                        evaluated_here += 1;
                    }
                }
                DriverEvent::JobFailed {
                    job_id,
                    attempts,
                    error,
                } => {
                    // Only a job the optimiser still waits for can stop the run: one of a
                    // discarded candidate would never have run sequentially.
                    let wanted = crate::hub::parse_job_id(&job_id).is_some_and(|k| {
                        window.iter().any(|p| {
                            p.iteration == k.iteration
                                && p.values.get(k.pos).is_some_and(Option::is_none)
                                && EvaluationRecord::design_key(&p.design.to_array())
                                    == k.design_key
                        })
                    });
                    if !wanted {
                        warn!(job = %job_id, attempts, error = %error, "a job no longer needed failed for good; ignored");
                        continue;
                    }
                    return Err(CoordinatorError::JobFailed {
                        job: job_id,
                        attempts,
                        error,
                    });
                }
                DriverEvent::Capacity => {}
            }
        }
    }
    hub.finished.store(true, Ordering::SeqCst);
    // What is still queued or running is speculation on iterations that will never come.
    hub.scheduler.lock().unwrap().cancel_all();
    lock.ensure_held().await?;
    store.set_run_status(hub.run_id, "finished", None).await?;
    state.ok_or_else(|| CoordinatorError::Corrupt("no iteration was decided".into()))
}
