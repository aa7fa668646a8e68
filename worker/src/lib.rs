//! The dexopt evaluator: the deterministic parallel PRM that scores one design on one anatomy
//! (SPEC sections 4-5), and the benchmark tables behind `dexopt bench`.
//!
//! * [`settings`]: strategies, objectives and planner settings (an evaluation's identity).
//! * [`forest`]: growing kd-tree indexes (static trees of our own, Bentley-Saxe).
//! * [`roadmap`]: node store, union-find with member lists, live coverage.
//! * [`edge`]: local-path checks with a displacement bound and clearance certification.
//! * [`planner`]: the batch-parallel PRM for one arm.
//! * [`evaluate`]: both arms of a design on an anatomy; [`result`]: what is reported.
//! * [`span`]: work and span of a run, for projecting its scaling to more threads.
//! * [`convert`]: gRPC contract to domain; [`job_loop`]: the worker process's job loop.

pub mod bench;
pub mod convert;
pub mod edge;
pub mod error;
pub mod evaluate;
pub mod forest;
pub mod goals;
pub mod growtree;
pub mod job_loop;
pub mod kdtree;
pub mod planner;
pub mod result;
pub mod roadmap;
pub mod settings;
pub mod span;

pub use error::{Result, WorkerError};
pub use evaluate::{EvalOptions, EvalRequest, Evaluation, evaluate, thread_pool};
pub use settings::{Objective, PlannerSettings, Strategy};

/// The evaluator's revision: raised with every change that moves a score (the golden test
/// pins it next to the golden scores, so changing those forces a look here). A coordinator
/// registers only workers of its own revision, so a cluster never mixes two evaluators'
/// numbers in one run.
pub const EVALUATOR_REVISION: u32 = 16;

/// The job contract's revision: raised when a job gains a field that changes what is
/// evaluated, which an older worker would ignore (protobuf drops unknown fields) and so score
/// the wrong thing. 2: jobs carry the robot (session 34).
pub const PROTOCOL_REVISION: u32 = 2;

/// What a worker sends at registration: crate version, [`EVALUATOR_REVISION`] and
/// [`PROTOCOL_REVISION`]; a coordinator registers only its own.
pub fn evaluator_version() -> String {
    format!(
        "{}+eval{EVALUATOR_REVISION}+proto{PROTOCOL_REVISION}",
        env!("CARGO_PKG_VERSION")
    )
}
