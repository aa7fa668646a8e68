//! Scoring one design on one anatomy: both arms, and their mean.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use dexopt_common::coverage::cone_angle_deg;
use dexopt_common::environment::Environment;
use dexopt_common::kinematics::ArmKinematics;
use dexopt_common::robot::{Arm, Design, RobotModel};
use serde::{Deserialize, Serialize};

use crate::error::{Result, WorkerError};
use crate::planner::{RunOptions, run_arm};
use crate::result::ArmResult;
use crate::settings::{Objective, PlannerSettings};

/// Everything that determines an evaluation's scores.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalRequest {
    pub design: Design,
    /// Node budget per arm.
    pub budget: u64,
    pub seed: u64,
    pub planner: PlannerSettings,
    pub objective: Objective,
}

/// The largest node budget an evaluation accepts (2^31 - 1 per arm, a roadmap of ~480 GB):
/// node ids are `u32` with the top bit marking a node of the current batch, and a roadmap
/// holds at most `budget + 1` nodes, so every id stays below that bit.
pub const MAX_BUDGET: u64 = crate::planner::BATCH as u64 - 1;
const _: () = assert!(MAX_BUDGET < crate::planner::BATCH as u64 && MAX_BUDGET < u32::MAX as u64);

impl EvalRequest {
    pub fn validate(&self) -> Result<()> {
        Design::new(self.design.to_array())?;
        if self.budget == 0 {
            return Err(WorkerError::InvalidSetting {
                field: "budget",
                reason: "must be at least 1".into(),
            });
        }
        if self.budget > MAX_BUDGET {
            return Err(WorkerError::InvalidSetting {
                field: "budget",
                reason: format!("is unreasonably large (at most {MAX_BUDGET} nodes)"),
            });
        }
        self.planner.validate()
    }
}

/// Options that do not change the scores.
#[derive(Clone, Debug, Default)]
pub struct EvalOptions {
    /// Budgets at which to record the score; empty: 20 evenly spaced points.
    pub checkpoints: Vec<u64>,
    pub witnesses: bool,
    /// Set by another thread to stop the evaluation early: `evaluate` then returns
    /// [`WorkerError::Cancelled`] within one batch of planning.
    pub cancel: Option<Arc<AtomicBool>>,
    /// Measure each arm's work and span ([`crate::span`]; meaningful on a one-thread pool).
    /// Changes no result.
    pub measure_span: bool,
}

impl EvalOptions {
    /// `n` evenly spaced checkpoints up to `budget` (fewer, without repeats, when the budget
    /// is below `n`).
    pub fn even_checkpoints(budget: u64, n: u64) -> Vec<u64> {
        let mut v: Vec<u64> = (1..=n).map(|j| (budget * j).div_ceil(n)).collect();
        v.dedup();
        v
    }
}

/// The result of scoring one design on one anatomy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub design: [f64; 3],
    pub anatomy: String,
    pub anatomy_hash: String,
    pub budget: u64,
    pub seed: u64,
    pub strategy: String,
    pub objective: Objective,
    /// Mean RVDSA over both arms, steradians.
    pub rvdsa_sr: f64,
    pub rvdsa_area_sr: f64,
    pub cone_angle_deg: f64,
    /// Mean voxel coverage over both arms.
    pub voxel_coverage: f64,
    /// The objective's value (`rvdsa_sr` or `voxel_coverage`).
    pub objective_value: f64,
    pub arms: Vec<ArmResult>,
    pub planner: PlannerSettings,
    /// The robot, when it is not the SPEC's.
    #[serde(
        default,
        skip_serializing_if = "dexopt_common::robot::RobotModel::is_default"
    )]
    pub robot: RobotModel,
    pub elapsed_s: f64,
}

impl Evaluation {
    /// The two arms' score fields, for comparing evaluations bit for bit.
    pub fn scores(&self) -> Vec<u64> {
        self.arms
            .iter()
            .flat_map(|a| {
                [
                    a.rvdsa_sr.to_bits(),
                    a.rvdsa_area_sr.to_bits(),
                    a.voxel_coverage.to_bits(),
                    a.reached_cells,
                    a.roadmap_nodes,
                    a.start_component_nodes,
                    a.components,
                    a.edges_checked,
                ]
            })
            .collect()
    }
}

/// Scores a design on an anatomy: both arms at once on `pool` (`rayon::join`, so each arm's
/// parallel phases fill the threads the other arm's sequential phases leave idle; with one
/// thread they run one after the other). Each arm's result depends only on its inputs.
pub fn evaluate(
    env: &Environment,
    model: &RobotModel,
    req: &EvalRequest,
    opts: &EvalOptions,
    pool: &rayon::ThreadPool,
    progress: Option<&(dyn Fn(u64, u64) + Sync)>,
) -> Result<Evaluation> {
    req.validate()?;
    model
        .validate()
        .map_err(|reason| dexopt_common::ModelError::Robot { reason })?;
    env.preprocess
        .admits(model)
        .map_err(|reason| dexopt_common::ModelError::Robot {
            reason: format!("{reason} ({})", env.name),
        })?;
    let start = std::time::Instant::now();
    let done = [AtomicU64::new(0), AtomicU64::new(0)];
    let shown = AtomicU64::new(0);
    let total = 2 * req.budget;
    let run_one = |i: usize, arm: Arm| {
        let kin = ArmKinematics::new(model, arm, req.design);
        let report = |e: u64, _b: u64| {
            done[i].store(e, Ordering::Relaxed);
            if let Some(p) = progress {
                // The arms report from two threads; only a sum larger than any reported so
                // far is passed on, so the count shown never goes back.
                let sum = done[0].load(Ordering::Relaxed) + done[1].load(Ordering::Relaxed);
                if shown.fetch_max(sum, Ordering::Relaxed) < sum {
                    p(sum, total);
                }
            }
        };
        let run = RunOptions {
            budget: req.budget,
            seed: req.seed,
            checkpoints: if opts.checkpoints.is_empty() {
                EvalOptions::even_checkpoints(req.budget, 20)
            } else {
                opts.checkpoints.clone()
            },
            witnesses: opts.witnesses,
            progress: Some(&report),
            cancel: opts.cancel.as_deref(),
            exhaustive_neighbours: false,
            eager_batch_edges: false,
            single_refresh_window: false,
            fixed_batches: false,
            measure_span: opts.measure_span,
        };
        run_arm(env, &kin, &req.planner, &run)
    };
    let [first, second] = Arm::BOTH;
    let (a, b) = pool.install(|| rayon::join(|| run_one(0, first), || run_one(1, second)));
    if opts
        .cancel
        .as_ref()
        .is_some_and(|c| c.load(Ordering::Relaxed))
    {
        return Err(WorkerError::Cancelled);
    }
    let arms = vec![a, b];
    let mean = |f: fn(&ArmResult) -> f64| arms.iter().map(f).sum::<f64>() / arms.len() as f64;
    let rvdsa = mean(|a| a.rvdsa_sr);
    let voxel = mean(|a| a.voxel_coverage);
    Ok(Evaluation {
        design: req.design.to_array(),
        anatomy: env.name.clone(),
        anatomy_hash: env.hash.clone(),
        budget: req.budget,
        seed: req.seed,
        strategy: req.planner.strategy.to_string(),
        objective: req.objective,
        rvdsa_sr: rvdsa,
        rvdsa_area_sr: mean(|a| a.rvdsa_area_sr),
        cone_angle_deg: cone_angle_deg(rvdsa),
        voxel_coverage: voxel,
        objective_value: match req.objective {
            Objective::Rvdsa => rvdsa,
            Objective::Voxel => voxel,
        },
        arms,
        planner: req.planner,
        robot: *model,
        elapsed_s: start.elapsed().as_secs_f64(),
    })
}

/// The most threads one pool may have: 8 per core of the largest machines this runs on
/// (thousands of OS threads took minutes to start, and more than the cores never helps).
pub const MAX_THREADS: usize = 1024;

/// A rayon pool of `threads` threads (`1 ..= MAX_THREADS`).
pub fn thread_pool(threads: usize) -> Result<rayon::ThreadPool> {
    if threads == 0 || threads > MAX_THREADS {
        return Err(WorkerError::InvalidSetting {
            field: "threads",
            reason: format!("must be in 1 ..= {MAX_THREADS}"),
        });
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("dexopt-eval-{i}"))
        .build()
        .map_err(|e| WorkerError::ThreadPool(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn even_checkpoints_are_increasing_and_end_at_the_budget() {
        assert_eq!(EvalOptions::even_checkpoints(100, 4), vec![25, 50, 75, 100]);
        assert_eq!(EvalOptions::even_checkpoints(3, 20), vec![1, 2, 3]);
        assert_eq!(EvalOptions::even_checkpoints(1, 20), vec![1]);
        for budget in 1..200 {
            let c = EvalOptions::even_checkpoints(budget, 20);
            assert!(c.windows(2).all(|w| w[0] < w[1]), "{budget}: {c:?}");
            assert_eq!(*c.last().unwrap(), budget);
            assert_eq!(c.len() as u64, budget.min(20));
        }
    }

    /// Node ids are `u32` with a batch bit: a budget that could reach it is refused.
    #[test]
    fn budgets_that_node_ids_cannot_hold_are_refused() {
        let mut r = EvalRequest {
            design: Design::new([20.0, 20.0, 30.0]).unwrap(),
            budget: MAX_BUDGET,
            seed: 1,
            planner: PlannerSettings::default(),
            objective: Objective::Rvdsa,
        };
        assert!(r.validate().is_ok());
        for budget in [1 << 31, 1 << 32, u64::MAX] {
            r.budget = budget;
            let e = r.validate().unwrap_err().to_string();
            assert!(e.contains("budget"), "{e}");
        }
    }
}
