//! A run's settings: everything that fixes its trajectory. Stored with the run (as JSON) and
//! compared when a run is resumed; only `iterations` may change between invocations.

use dexopt_worker::{Objective, PlannerSettings};
use serde::{Deserialize, Serialize};

use crate::error::{CoordinatorError, Result};

/// Adaptive simulated annealing settings (SPEC section 6).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AsaSettings {
    /// Initial generating temperature of every dimension.
    pub t0: f64,
    /// Generating temperatures reach `t0 * final_ratio` at iteration `anneal_iterations`.
    pub final_ratio: f64,
    /// Initial acceptance temperature, in objective units (steradians for RVDSA, a fraction
    /// of goal voxels for voxel coverage): [`AsaSettings::for_objective`] scales it.
    pub acceptance_t0: f64,
    /// Acceptance temperature reaches `acceptance_t0 * acceptance_final_ratio` at
    /// `anneal_iterations`.
    pub acceptance_final_ratio: f64,
    /// The annealing time scale (iterations). Stock ASA constants reach 1e-5 at ~100
    /// iterations, which would quench a long run; this stretches the schedule.
    pub anneal_iterations: u64,
    /// Probability of drawing a candidate uniformly from the whole design box (every
    /// neighbourhood is then sampled infinitely often: asymptotic optimality).
    pub uniform_probability: f64,
    /// Re-anneal every this many iterations (0: never).
    pub reanneal_interval: u64,
}

impl Default for AsaSettings {
    fn default() -> Self {
        Self {
            t0: 1.0,
            final_ratio: 1e-4,
            acceptance_t0: RVDSA_ACCEPTANCE_T0,
            acceptance_final_ratio: 1e-3,
            anneal_iterations: 4000,
            uniform_probability: 0.02,
            reanneal_interval: 0,
        }
    }
}

/// The default initial acceptance temperature of an RVDSA run, steradians.
pub const RVDSA_ACCEPTANCE_T0: f64 = 0.2;

/// The default initial acceptance temperature of a voxel-coverage run. The two objectives
/// differ in scale: over 24 random designs on the five synthetic anatomies at the default
/// initial budget (20,000 nodes per arm, seed 1), voxel coverage spread 4.5 times as widely
/// as RVDSA (standard deviations 0.205 and 0.0455), and between 12 of them and neighbours
/// 2 mm away it moved 4.2 times as far (mean |difference| 0.0306 against 0.0072). With
/// 0.2 for both, a voxel run would accept a typical worse move as if it were 4 to 5 times
/// colder, and the paper's comparison of the two objectives would compare two different
/// annealing schedules (docs/MODEL.md, "Optimiser").
pub const VOXEL_ACCEPTANCE_T0: f64 = 0.9;

impl AsaSettings {
    /// The defaults for `objective`: the acceptance temperature in that objective's units.
    pub fn for_objective(objective: Objective) -> Self {
        Self {
            acceptance_t0: match objective {
                Objective::Rvdsa => RVDSA_ACCEPTANCE_T0,
                Objective::Voxel => VOXEL_ACCEPTANCE_T0,
            },
            ..Self::default()
        }
    }
}

/// The most design iterations a run may ask for (2^32).
pub const MAX_ITERATIONS: u64 = 1 << 32;

/// Node budget per iteration: `initial + step * iteration` (non-decreasing, unbounded).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BudgetSchedule {
    pub initial: u64,
    pub step: u64,
}

impl BudgetSchedule {
    pub fn at(&self, iteration: u64) -> u64 {
        self.initial
            .saturating_add(self.step.saturating_mul(iteration))
    }
}

/// One anatomy of a run: the name the user gave and the content hash it resolved to.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunAnatomy {
    pub name: String,
    pub hash: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSettings {
    pub anatomies: Vec<RunAnatomy>,
    pub iterations: u64,
    pub seed: u64,
    pub budget: BudgetSchedule,
    pub planner: PlannerSettings,
    pub objective: Objective,
    pub asa: AsaSettings,
    /// [`dexopt_worker::EVALUATOR_REVISION`] of the evaluator that scores the run: part of its
    /// identity, so a run resumed by a coordinator of another revision is refused instead of
    /// mixing two evaluators' scores (runs stored before the field existed read as 0).
    #[serde(default)]
    pub evaluator: u32,
    /// The robot the designs are for. The SPEC's is left out of the stored settings, so a
    /// run stored before the robot was a setting keeps its identity (and job ids).
    #[serde(
        default,
        skip_serializing_if = "dexopt_common::robot::RobotModel::is_default"
    )]
    pub robot: dexopt_common::robot::RobotModel,
}

impl RunSettings {
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: &str| {
            Err(CoordinatorError::InvalidSetting {
                field,
                reason: reason.to_string(),
            })
        };
        if self.anatomies.is_empty() {
            return bad("anatomies", "at least one anatomy is needed");
        }
        if let Err(reason) = self.robot.validate() {
            return bad("robot", &reason);
        }
        if self.evaluator != dexopt_worker::EVALUATOR_REVISION {
            return Err(CoordinatorError::InvalidSetting {
                field: "evaluator",
                reason: format!(
                    "revision {} is not this build's ({})",
                    self.evaluator,
                    dexopt_worker::EVALUATOR_REVISION
                ),
            });
        }
        // One job per anatomy and candidate: the same anatomy twice would weigh it double
        // and give two positions one result (jobs are matched by content hash).
        for (i, a) in self.anatomies.iter().enumerate() {
            if let Some(first) = self.anatomies[..i].iter().find(|b| b.hash == a.hash) {
                return Err(CoordinatorError::InvalidSetting {
                    field: "anatomies",
                    reason: format!(
                        "'{}' and '{}' are the same anatomy (content hash {}); list each once",
                        first.name, a.name, a.hash
                    ),
                });
            }
        }
        if self.budget.initial == 0 {
            return bad("initial_budget", "must be at least 1");
        }
        // Far beyond any run (4,000 iterations take 100 hours), and small enough that
        // iteration counts, progress totals and `iteration + 1` never overflow.
        if self.iterations > MAX_ITERATIONS {
            return Err(CoordinatorError::InvalidSetting {
                field: "iterations",
                reason: format!("{} is above the limit of {MAX_ITERATIONS}", self.iterations),
            });
        }
        // Every job's budget must be one the evaluator accepts, up to the last iteration (a
        // resumed run is validated again with its new count), rather than the run failing
        // when the schedule first passes the limit, possibly hours in.
        let last = self.budget.at(self.iterations);
        if last > dexopt_worker::evaluate::MAX_BUDGET {
            return Err(CoordinatorError::InvalidSetting {
                field: "budget",
                reason: format!(
                    "the schedule reaches {last} nodes by iteration {}, above the evaluator's limit of {}",
                    self.iterations,
                    dexopt_worker::evaluate::MAX_BUDGET
                ),
            });
        }
        self.planner.validate()?;
        let a = &self.asa;
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(a.t0) {
            return bad("generating_t0", "must be positive and finite");
        }
        if !pos(a.acceptance_t0) {
            return bad("acceptance_t0", "must be positive and finite");
        }
        let ratio = |r: f64| pos(r) && r < 1.0;
        if !ratio(a.final_ratio) {
            return bad("generating_final_ratio", "must be in (0, 1)");
        }
        if !ratio(a.acceptance_final_ratio) {
            return bad("acceptance_final_ratio", "must be in (0, 1)");
        }
        if a.anneal_iterations == 0 {
            return bad("anneal_iterations", "must be at least 1");
        }
        if !(0.0..=1.0).contains(&a.uniform_probability) {
            return bad("uniform_probability", "must be in [0, 1]");
        }
        Ok(())
    }

    /// The settings that must match when a run is resumed (all but `iterations`).
    pub fn identity(&self) -> RunSettings {
        RunSettings {
            iterations: 0,
            ..self.clone()
        }
    }

    /// Describes how two settings' identities differ, if they do: every differing field by
    /// its path (`planner.strategy: stored "combined", requested "random-only"`), so that a
    /// refused resume says what to change rather than printing two whole settings.
    pub fn conflict(&self, other: &RunSettings) -> Option<String> {
        // The robot in full on both sides (the SPEC's is left out of stored settings), so a
        // difference is named down to its field.
        let full = |s: &RunSettings| {
            let mut v = serde_json::to_value(s.identity()).ok()?;
            v.as_object_mut()?
                .insert("robot".into(), serde_json::to_value(s.robot).ok()?);
            Some(v)
        };
        let (a, b) = (full(self)?, full(other)?);
        if a == b {
            return None;
        }
        let mut diffs = Vec::new();
        json_diff("", &a, &b, &mut diffs);
        Some(if diffs.is_empty() {
            "settings differ".into()
        } else {
            diffs.join("; ")
        })
    }
}

/// Appends `path: stored A, requested B` for every leaf where `a` and `b` differ (objects by
/// key; arrays and other values whole, since an anatomy list differs as a list).
fn json_diff(path: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
    use serde_json::Value;
    let join = |k: &str| {
        if path.is_empty() {
            k.to_string()
        } else {
            format!("{path}.{k}")
        }
    };
    match (a, b) {
        (Value::Object(ao), Value::Object(bo)) => {
            for (k, v) in ao {
                match bo.get(k) {
                    Some(w) => json_diff(&join(k), v, w, out),
                    None => out.push(format!("{}: stored {v}, requested nothing", join(k))),
                }
            }
            for (k, w) in bo {
                if !ao.contains_key(k) {
                    out.push(format!("{}: stored nothing, requested {w}", join(k)));
                }
            }
        }
        _ if a != b => out.push(format!("{path}: stored {a}, requested {b}")),
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings(anatomies: &[(&str, &str)]) -> RunSettings {
        RunSettings {
            anatomies: anatomies
                .iter()
                .map(|&(name, hash)| RunAnatomy {
                    name: name.into(),
                    hash: hash.into(),
                })
                .collect(),
            iterations: 3,
            seed: 1,
            budget: BudgetSchedule {
                initial: 100,
                step: 0,
            },
            planner: PlannerSettings::default(),
            objective: Objective::Rvdsa,
            asa: AsaSettings::default(),
            evaluator: dexopt_worker::EVALUATOR_REVISION,
            robot: Default::default(),
        }
    }

    /// A schedule that passes the evaluator's budget limit is refused when the run is set up,
    /// not when its first job over the limit fails hours in.
    #[test]
    fn a_schedule_past_the_evaluators_limit_is_refused() {
        let max = dexopt_worker::evaluate::MAX_BUDGET;
        let mut s = settings(&[("a", "h1")]);
        s.budget.initial = max;
        assert!(s.validate().is_ok());
        s.budget.initial = max + 1;
        let e = s.validate().unwrap_err().to_string();
        assert!(e.contains("above the evaluator's limit"), "{e}");
        // Reached by the step at the last iteration (3): 100 + 3 * step.
        s.budget = BudgetSchedule {
            initial: 100,
            step: (max - 100) / 3,
        };
        assert!(s.validate().is_ok());
        s.budget.step += 1;
        assert!(s.validate().is_err());
        s.budget.step = u64::MAX;
        assert!(s.validate().is_err());
    }

    /// A refused resume names each differing field by its path, and only those.
    #[test]
    fn a_conflict_names_every_differing_field() {
        let a = settings(&[("a", "h1")]);
        let mut b = a.clone();
        b.iterations = 99;
        assert_eq!(a.conflict(&b), None, "the iteration count is not identity");
        b.planner.strategy = dexopt_worker::Strategy::RandomOnly;
        b.budget.step = 7;
        assert_eq!(
            a.conflict(&b).unwrap(),
            "budget.step: stored 0, requested 7; \
             planner.strategy: stored \"combined\", requested \"random-only\""
        );
        let c = settings(&[("a", "h1"), ("b", "h2")]);
        let d = a.conflict(&c).unwrap();
        assert!(d.starts_with("anatomies: stored [{"), "{d}");
        assert!(!d.contains("planner"), "{d}");
    }

    /// The SPEC's robot is left out of the stored settings (runs stored before it was a
    /// setting keep their identity and job ids); another is stored, read back and, when it
    /// differs on resume, named field by field.
    #[test]
    fn the_robot_is_stored_only_when_it_is_not_the_specs() {
        let a = settings(&[("a", "h1")]);
        let json = serde_json::to_string(&a).unwrap();
        assert!(!json.contains("robot"), "{json}");
        let back: RunSettings = serde_json::from_str(&json).unwrap();
        assert_eq!(back, a);
        let mut b = a.clone();
        b.robot.right.inner_radius = 0.9;
        let json = serde_json::to_string(&b).unwrap();
        assert!(json.contains("\"robot\""), "{json}");
        assert_eq!(serde_json::from_str::<RunSettings>(&json).unwrap(), b);
        assert_eq!(
            a.conflict(&b).unwrap(),
            "robot.right.inner_radius: stored 1.0205, requested 0.9"
        );
        let mut c = b.clone();
        c.robot.insertion_max = 20.0;
        assert_eq!(
            b.conflict(&c).unwrap(),
            "robot.insertion_max: stored 28.0, requested 20.0"
        );
        c.robot.left.outer_radius = f64::NAN;
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("left.outer_radius")
        );
    }

    /// Two names for one anatomy would make two jobs per candidate that one result fills.
    #[test]
    fn the_same_anatomy_twice_is_refused() {
        assert!(settings(&[("a", "h1"), ("b", "h2")]).validate().is_ok());
        let err = settings(&[("a", "h1"), ("b", "h2"), ("c", "h1")])
            .validate()
            .unwrap_err()
            .to_string();
        assert!(err.contains("'a' and 'c' are the same anatomy"), "{err}");
    }
}
