//! Evaluation settings. Everything here except the thread count and output options is part of
//! an evaluation's identity: the same settings, design, anatomy and seed give the same scores.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::{Result, WorkerError};

/// How configurations are sampled (the paper's ablation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Strategy {
    /// A random configuration with probability `random_fraction`, else a goal-directed walk.
    Combined,
    RandomOnly,
    JacobianOnly,
}

impl Strategy {
    pub fn as_str(self) -> &'static str {
        match self {
            Strategy::Combined => "combined",
            Strategy::RandomOnly => "random-only",
            Strategy::JacobianOnly => "jacobian-only",
        }
    }
    pub const ALL: [Strategy; 3] = [
        Strategy::Combined,
        Strategy::RandomOnly,
        Strategy::JacobianOnly,
    ];
}

impl fmt::Display for Strategy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Strategy {
    type Err = WorkerError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "combined" => Ok(Strategy::Combined),
            "random-only" | "random" => Ok(Strategy::RandomOnly),
            "jacobian-only" | "jacobian" => Ok(Strategy::JacobianOnly),
            _ => Err(WorkerError::InvalidSetting {
                field: "strategy",
                reason: format!("'{s}' (expected combined, random-only or jacobian-only)"),
            }),
        }
    }
}

/// Which score an optimisation maximises (the evaluator always reports both).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Objective {
    /// Mean RVDSA, steradians (the paper's objective).
    Rvdsa,
    /// Mean fraction of goal voxels reached from any direction (the paper's baseline).
    Voxel,
}

impl Objective {
    pub fn as_str(self) -> &'static str {
        match self {
            Objective::Rvdsa => "rvdsa",
            Objective::Voxel => "voxel",
        }
    }
}

impl fmt::Display for Objective {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Objective {
    type Err = WorkerError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "rvdsa" => Ok(Objective::Rvdsa),
            "voxel" => Ok(Objective::Voxel),
            _ => Err(WorkerError::InvalidSetting {
                field: "objective",
                reason: format!("'{s}' (expected rvdsa or voxel)"),
            }),
        }
    }
}

/// The largest step size (`alpha_ik`, `alpha_null`).
pub const MAX_ALPHA: f64 = 100.0;
/// The largest metric weight (`w_rot`, `w_k`), mm.
pub const MAX_WEIGHT_MM: f64 = 1e4;

/// The largest batch validation accepts: 32 times 2048 (16 samples per thread at 128 threads).
pub const MAX_BATCH_SIZE: u32 = 1 << 16;

/// The most walk steps a batch may hold (`batch_size x walk_length`): the planner keeps them
/// all, about 1.5 KB each, so this bounds a batch's memory by ~400 MB (measured: batches of
/// 65,536 walks of 16, a million steps, took 1.5 GB).
pub const MAX_BATCH_STEPS: u64 = 1 << 18;

/// The range of [`PlannerSettings::damping`] that validation accepts (the paper: 1).
pub const DAMPING: (f64, f64) = (1e-6, 1e6);

/// The range of [`PlannerSettings::edge_resolution`] (mm) that validation accepts.
pub const EDGE_RESOLUTION_MM: (f64, f64) = (0.01, 10.0);

/// The planner's settings (SPEC section 5).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerSettings {
    pub strategy: Strategy,
    /// Probability of a uniformly random sample under `combined` (the paper: 1/2).
    pub random_fraction: f64,
    /// Samples per batch (a random configuration or a walk each) once the roadmap holds
    /// [`RAMP_NODES`](crate::planner::RAMP_NODES) nodes, and in proportion to the roadmap
    /// before ([`batch_len`](crate::planner::batch_len); throughout without the origin
    /// refresh, where the batches move results). Part of the identity, although no
    /// score depends on it (the batched planner is the sequential one): it sets how many
    /// threads a batch keeps busy, and the work that batching adds.
    pub batch_size: u32,
    /// Steps per goal-directed walk (1 is the paper's single step).
    pub walk_length: u32,
    /// Step size of the damped-least-squares step towards the goal voxel.
    pub alpha_ik: f64,
    /// Step size of the self-motion step (a unit null-space vector, raw joint units).
    pub alpha_null: f64,
    /// Damping `lambda` of `(J^T J + lambda^2 I)^-1 J^T` (the paper: 1).
    pub damping: f64,
    /// Radius (mm) of the circle on which rotations are measured.
    pub w_rot: f64,
    /// Scale (mm per 1/mm) of curvatures in the configuration metric.
    pub w_k: f64,
    /// Largest arm-point displacement (mm) between two checked configurations of an edge.
    pub edge_resolution: f64,
    /// Upper limit on the PRM* neighbour count.
    pub max_neighbours: u32,
    /// Tip-contact allowance (mm); `None`: the arm's inner radius.
    pub tip_contact: Option<f64>,
    /// Also query neighbours for walk steps already joined to the start component through
    /// their walk (they can then only merge other components into it).
    pub connect_linked_walks: bool,
    /// Re-run a walk from a node of an earlier walk of the same batch when that node is
    /// nearer its goal than every frozen node (what the sequential planner would do).
    pub refresh_origins: bool,
}

impl Default for PlannerSettings {
    fn default() -> Self {
        Self {
            strategy: Strategy::Combined,
            random_fraction: 0.5,
            batch_size: 256,
            walk_length: 16,
            alpha_ik: 0.7,
            alpha_null: 1.0,
            damping: 1.0,
            w_rot: 10.0,
            w_k: 50.0,
            edge_resolution: 1.0,
            max_neighbours: 48,
            tip_contact: None,
            connect_linked_walks: false,
            refresh_origins: true,
        }
    }
}

impl PlannerSettings {
    /// The paper's Algorithm 1 exactly: sequential, one step per goal-directed sample, `alpha =
    /// 0.01` for both steps, and every new node's neighbour edges tried (no shortcut for a step
    /// linked into the start component; it changed no score here, e.g. synthetic-0 and -2 at
    /// 2e4 nodes per arm, but "exactly" should not rest on that).
    pub fn paper() -> Self {
        Self {
            batch_size: 1,
            walk_length: 1,
            alpha_ik: 0.01,
            alpha_null: 0.01,
            connect_linked_walks: true,
            ..Self::default()
        }
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |field, reason: &str| {
            Err(WorkerError::InvalidSetting {
                field,
                reason: reason.to_string(),
            })
        };
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(0.0..=1.0).contains(&self.random_fraction) {
            return bad("random_fraction", "must be in [0, 1]");
        }
        if self.batch_size == 0 || self.batch_size > MAX_BATCH_SIZE {
            return bad("batch_size", &format!("must be in 1 ..= {MAX_BATCH_SIZE}"));
        }
        if self.walk_length == 0 || self.walk_length > 1024 {
            return bad("walk_length", "must be in 1 ..= 1024");
        }
        if u64::from(self.batch_size) * u64::from(self.walk_length) > MAX_BATCH_STEPS {
            return bad(
                "batch_size",
                &format!(
                    "batch_size x walk_length must be at most {MAX_BATCH_STEPS} (a batch holds \
                     all its walk steps in memory, about 1.5 KB each)"
                ),
            );
        }
        // Upper bounds far above any useful value (steps of 1 are already large: the sweep
        // tops out near 1), so that a step cannot overflow to infinity and wrap to NaN.
        for (f, v, max) in [
            ("alpha_ik", self.alpha_ik, MAX_ALPHA),
            ("alpha_null", self.alpha_null, MAX_ALPHA),
            ("w_rot", self.w_rot, MAX_WEIGHT_MM),
            ("w_k", self.w_k, MAX_WEIGHT_MM),
        ] {
            if !pos(v) || v > max {
                return bad(f, &format!("must be a positive number of at most {max}"));
            }
        }
        // Finer than 0.01 mm an edge would take millions of checks; coarser than 10 mm (20
        // voxels, wider than the colon's folds) it would no longer be a collision check.
        let (lo, hi) = EDGE_RESOLUTION_MM;
        if !(lo..=hi).contains(&self.edge_resolution) {
            return bad("edge_resolution", &format!("must be in {lo} ..= {hi} mm"));
        }
        // Undamped (0, or so small that its square underflows), the step's matrix is singular
        // wherever `J` loses rank, the straight start configuration included, and the step
        // would be NaN or infinite.
        if !(DAMPING.0..=DAMPING.1).contains(&self.damping) {
            return bad(
                "damping",
                &format!("must be in [{:e}, {:e}]", DAMPING.0, DAMPING.1),
            );
        }
        if self.max_neighbours == 0 || self.max_neighbours as usize > crate::forest::MAX_K {
            return bad("max_neighbours", "must be in 1 ..= 64");
        }
        if let Some(t) = self.tip_contact
            && !(t.is_finite() && t >= 0.0)
        {
            return bad("tip_contact", "must be a non-negative number");
        }
        Ok(())
    }
}
