//! Storage of runs, anatomies, every evaluation and the optimiser state per iteration.
//!
//! One trait, two implementations (SQLite, the embedded default, and Postgres), exercised by
//! one generic test suite. The coordinator is the only writer.

mod any;
mod lock;
mod migrations;
mod postgres;
mod rows;
mod sql;
mod sqlite;

use std::future::Future;

use serde::{Deserialize, Serialize};

pub use any::AnyStore;
pub use lock::RunLock;
pub use postgres::{PgStore, redact};
pub use sqlite::SqliteStore;

use crate::error::Result;

/// A stored run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    pub id: i64,
    pub name: String,
    /// The run settings as JSON.
    pub settings: String,
    pub status: String,
    pub error: Option<String>,
    pub created_ms: i64,
    /// The heartbeat interval the run's coordinators have given their workers
    /// ([`Storage::set_serving_heartbeat`]); `None` if not known.
    pub serving_heartbeat_ms: Option<u64>,
}

/// One stored evaluation (one design on one anatomy, both arms).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvaluationRecord {
    pub run_id: i64,
    pub iteration: u64,
    pub candidate: u64,
    pub anatomy_hash: String,
    pub budget: u64,
    pub seed: u64,
    pub design: [f64; 3],
    pub rvdsa_sr: f64,
    pub voxel_coverage: f64,
    pub left_rvdsa_sr: f64,
    pub right_rvdsa_sr: f64,
    pub left_voxel: f64,
    pub right_voxel: f64,
    pub speculative: bool,
    pub worker: String,
    pub elapsed_s: f64,
    /// The full evaluation as JSON (empty where read by [`Storage::evaluations`]).
    pub result: String,
    pub created_ms: i64,
}

impl EvaluationRecord {
    /// The exact key of a design (bit patterns), used for uniqueness.
    pub fn design_key(design: &[f64; 3]) -> String {
        format!(
            "{:016x}{:016x}{:016x}",
            design[0].to_bits(),
            design[1].to_bits(),
            design[2].to_bits()
        )
    }

    /// The scores that must agree between two evaluations of the same job.
    pub fn same_scores(&self, other: &EvaluationRecord) -> bool {
        [
            self.rvdsa_sr,
            self.voxel_coverage,
            self.left_rvdsa_sr,
            self.right_rvdsa_sr,
            self.left_voxel,
            self.right_voxel,
        ]
        .iter()
        .zip([
            other.rvdsa_sr,
            other.voxel_coverage,
            other.left_rvdsa_sr,
            other.right_rvdsa_sr,
            other.left_voxel,
            other.right_voxel,
        ])
        .all(|(a, b)| a.to_bits() == b.to_bits())
    }
}

/// One decided iteration: the candidate, the decision and the optimiser state after it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IterationRecord {
    pub run_id: i64,
    pub iteration: u64,
    pub candidate: [f64; 3],
    pub objective: f64,
    pub accepted: bool,
    pub current: [f64; 3],
    pub current_objective: f64,
    pub best: [f64; 3],
    pub best_objective: f64,
    pub budget: u64,
    /// The generating temperature (first dimension) this iteration's candidate was drawn at:
    /// from the state before the decision (a re-anneal in the decision changes it after).
    pub temperature: f64,
    pub acceptance_temperature: f64,
    /// The optimiser state after this iteration, JSON.
    pub state: String,
    pub created_ms: i64,
}

impl IterationRecord {
    /// The same decision, bit for bit (the time it was stored aside).
    pub fn same_decision(&self, other: &IterationRecord) -> bool {
        let bits = |r: &IterationRecord| {
            let mut v: Vec<u64> = r.candidate.iter().map(|x| x.to_bits()).collect();
            v.push(r.objective.to_bits());
            v.extend(r.current.iter().map(|x| x.to_bits()));
            v.extend(r.best.iter().map(|x| x.to_bits()));
            v
        };
        (
            self.run_id,
            self.iteration,
            self.accepted,
            self.budget,
            &self.state,
        ) == (
            other.run_id,
            other.iteration,
            other.accepted,
            other.budget,
            &other.state,
        ) && bits(self) == bits(other)
    }
}

/// What inserting an evaluation did.
#[derive(Clone, Debug, PartialEq)]
pub enum Inserted {
    New,
    /// A result for the same job was stored before; here it is.
    Existing(Box<EvaluationRecord>),
}

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// The storage contract.
pub trait Storage: Send + Sync + 'static {
    /// The run named `name`, created with `settings` if it does not exist. The caller compares
    /// the stored settings with its own.
    fn get_or_create_run(
        &self,
        name: &str,
        settings: &str,
    ) -> impl Future<Output = Result<RunRecord>> + Send;
    fn get_run(&self, name: &str) -> impl Future<Output = Result<Option<RunRecord>>> + Send;
    fn list_runs(&self) -> impl Future<Output = Result<Vec<RunRecord>>> + Send;
    fn set_run_status(
        &self,
        run_id: i64,
        status: &str,
        error: Option<&str>,
    ) -> impl Future<Output = Result<()>> + Send;
    /// Replaces a run's stored settings (a resume that extends the iteration count).
    fn set_run_settings(
        &self,
        run_id: i64,
        settings: &str,
    ) -> impl Future<Output = Result<()>> + Send;
    /// Records the heartbeat interval that workers of run `run_id` may still be using: a
    /// coordinator restarted with a shorter one waits for this one before it takes a busy
    /// worker for gone (`run::open_run`, `driver::drive`).
    fn set_serving_heartbeat(
        &self,
        run_id: i64,
        heartbeat_ms: u64,
    ) -> impl Future<Output = Result<()>> + Send;
    /// Stores a preprocessed anatomy (idempotent; the hash identifies it).
    fn put_anatomy(
        &self,
        hash: &str,
        name: &str,
        blob: &[u8],
    ) -> impl Future<Output = Result<()>> + Send;
    fn get_anatomy(&self, hash: &str) -> impl Future<Output = Result<Option<Vec<u8>>>> + Send;
    /// Stores an evaluation unless one exists for the same (run, iteration, design, anatomy).
    fn insert_evaluation(
        &self,
        rec: &EvaluationRecord,
    ) -> impl Future<Output = Result<Inserted>> + Send;
    /// A run's evaluations in (iteration, candidate, anatomy) order, each with its `result`
    /// left empty (what resume, exports and counts need; see
    /// [`Storage::evaluations_with_results`]).
    fn evaluations(
        &self,
        run_id: i64,
    ) -> impl Future<Output = Result<Vec<EvaluationRecord>>> + Send;
    /// As [`Storage::evaluations`], with each evaluation's full result JSON.
    fn evaluations_with_results(
        &self,
        run_id: i64,
    ) -> impl Future<Output = Result<Vec<EvaluationRecord>>> + Send;
    /// Stores a decided iteration and, in the same transaction, marks that iteration's other
    /// evaluations (discarded speculative candidates) as speculative. If the iteration is
    /// stored already, the same decision is accepted (decisions are deterministic) and another
    /// one is refused with [`CoordinatorError::IterationConflict`](crate::error::CoordinatorError::IterationConflict)
    /// (a second coordinator writing the run).
    fn insert_iteration(&self, rec: &IterationRecord) -> impl Future<Output = Result<()>> + Send;
    fn iterations(&self, run_id: i64) -> impl Future<Output = Result<Vec<IterationRecord>>> + Send;
    /// Takes the exclusive right to drive run `run_id` (decide its iterations) for as long as
    /// the returned lock lives; `None` while another holder has it. The lock dies with its
    /// holder's process, so a crashed coordinator's run can be resumed at once (`lock.rs`).
    fn lock_run(&self, run_id: i64) -> impl Future<Output = Result<Option<RunLock>>> + Send;
}
