//! `dexopt runs show|export`: a run's iterations and evaluations in a stable JSON shape.

use serde::Serialize;

use crate::error::{CoordinatorError, Result};
use crate::storage::Storage;

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct IterationRow {
    pub iteration: u64,
    /// The candidate evaluated at this iteration.
    pub design: [f64; 3],
    pub accepted: bool,
    /// The candidate's objective: RVDSA in steradians, or the voxel-coverage fraction in a
    /// run with the voxel objective (the summary's `objective` says which).
    pub objective: f64,
    pub best_objective: f64,
    pub best_design: [f64; 3],
    pub current_design: [f64; 3],
    pub budget: u64,
    pub temperature: f64,
    pub acceptance_temperature: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct EvaluationRow {
    pub iteration: u64,
    pub candidate: u64,
    pub anatomy: String,
    pub budget: u64,
    pub seed: u64,
    pub design: [f64; 3],
    pub rvdsa_sr: f64,
    pub voxel_coverage: f64,
    pub left_rvdsa_sr: f64,
    pub right_rvdsa_sr: f64,
    pub left_voxel_coverage: f64,
    pub right_voxel_coverage: f64,
    pub speculative: bool,
    pub worker: String,
    pub elapsed_s: f64,
    /// The result the worker stored for audit (both arms' figures, timings and convergence
    /// curves, the planner settings: what `dexopt evaluate --json` prints less the
    /// per-triangle maps), verbatim; only with `runs export --results`. A stored text that is
    /// not JSON (submissions are checked since session 28) comes out as a JSON string.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub result: Option<Box<serde_json::value::RawValue>>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RunSummary {
    pub run: String,
    pub status: String,
    pub error: Option<String>,
    pub iterations: u64,
    pub iterations_done: u64,
    pub evaluations: u64,
    pub speculative: u64,
    /// What the optimiser maximises: `rvdsa` (steradians) or `voxel` (a fraction).
    pub objective: String,
    pub best_objective: f64,
    pub best_design: [f64; 3],
    /// The equivalent cone angle of the best RVDSA; `None` for the voxel objective, whose
    /// values are not solid angles.
    pub best_cone_angle_deg: Option<f64>,
    pub settings: serde_json::Value,
}

#[derive(Clone, Debug, Serialize)]
pub struct RunExport {
    pub summary: RunSummary,
    pub iterations: Vec<IterationRow>,
    pub evaluations: Vec<EvaluationRow>,
}

/// What [`export`] reads of the evaluations.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Results {
    /// The scores only.
    Omit,
    /// Each evaluation's whole stored result too.
    Include,
}

pub async fn export<S: Storage>(store: &S, name: &str, results: Results) -> Result<RunExport> {
    let run = store
        .get_run(name)
        .await?
        .ok_or_else(|| CoordinatorError::UnknownRun(name.to_string()))?;
    let its = store.iterations(run.id).await?;
    let evs = match results {
        Results::Omit => store.evaluations(run.id).await?,
        Results::Include => store.evaluations_with_results(run.id).await?,
    };
    let settings: serde_json::Value = serde_json::from_str(&run.settings)
        .map_err(|e| CoordinatorError::Corrupt(e.to_string()))?;
    let names: std::collections::HashMap<String, String> = settings["anatomies"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|x| {
                    Some((
                        x["hash"].as_str()?.to_string(),
                        x["name"].as_str()?.to_string(),
                    ))
                })
                .collect()
        })
        .unwrap_or_default();
    let last = its.last();
    let best = last.map_or(0.0, |l| l.best_objective);
    // (Settings written by this version always name it; `rvdsa` is the serde default.)
    let objective = settings["objective"]
        .as_str()
        .unwrap_or("rvdsa")
        .to_ascii_lowercase();
    let cone = (objective == "rvdsa").then(|| dexopt_common::coverage::cone_angle_deg(best));
    Ok(RunExport {
        summary: RunSummary {
            run: run.name.clone(),
            status: run.status.clone(),
            error: run.error.clone(),
            iterations: settings["iterations"].as_u64().unwrap_or(0),
            iterations_done: last.map_or(0, |l| l.iteration),
            evaluations: evs.len() as u64,
            speculative: evs.iter().filter(|e| e.speculative).count() as u64,
            objective,
            best_objective: best,
            best_design: last.map_or([0.0; 3], |l| l.best),
            best_cone_angle_deg: cone,
            settings,
        },
        iterations: its
            .iter()
            .map(|i| IterationRow {
                iteration: i.iteration,
                design: i.candidate,
                accepted: i.accepted,
                objective: i.objective,
                best_objective: i.best_objective,
                best_design: i.best,
                current_design: i.current,
                budget: i.budget,
                temperature: i.temperature,
                acceptance_temperature: i.acceptance_temperature,
            })
            .collect(),
        evaluations: evs
            .iter()
            .map(|e| {
                Ok(EvaluationRow {
                    iteration: e.iteration,
                    candidate: e.candidate,
                    anatomy: names
                        .get(&e.anatomy_hash)
                        .cloned()
                        .unwrap_or_else(|| e.anatomy_hash.clone()),
                    budget: e.budget,
                    seed: e.seed,
                    design: e.design,
                    rvdsa_sr: e.rvdsa_sr,
                    voxel_coverage: e.voxel_coverage,
                    left_rvdsa_sr: e.left_rvdsa_sr,
                    right_rvdsa_sr: e.right_rvdsa_sr,
                    left_voxel_coverage: e.left_voxel,
                    right_voxel_coverage: e.right_voxel,
                    speculative: e.speculative,
                    worker: e.worker.clone(),
                    elapsed_s: e.elapsed_s,
                    result: match results {
                        Results::Omit => None,
                        // Kept as text, not parsed into a tree: a long run holds tens of
                        // thousands.
                        Results::Include => Some(
                            serde_json::value::RawValue::from_string(e.result.clone())
                                .or_else(|_| serde_json::value::to_raw_value(&e.result))
                                .map_err(|err| {
                                    CoordinatorError::Corrupt(format!(
                                        "the stored result of iteration {} on {}: {err}",
                                        e.iteration, e.anatomy_hash
                                    ))
                                })?,
                        ),
                    },
                })
            })
            .collect::<Result<_>>()?,
    })
}
