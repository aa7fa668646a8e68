//! Conversions between the gRPC contract (`dexopt_proto::v1`) and domain types, in one place.
//! A missing or bad field becomes `Status::invalid_argument` naming the field; nothing here
//! panics on input.

use dexopt_common::robot::{Arm, ArmParams, Design, RobotModel};
use dexopt_proto::v1 as pb;
use tonic::Status;

use crate::evaluate::{EvalRequest, Evaluation};
use crate::settings::{Objective, PlannerSettings};

fn invalid(field: &str, reason: impl std::fmt::Display) -> Status {
    Status::invalid_argument(format!("{field}: {reason}"))
}

/// A content hash: 64 lowercase hex digits.
pub fn check_hash(field: &str, h: &str) -> Result<(), Status> {
    if h.len() == 64
        && h.bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
    {
        Ok(())
    } else {
        Err(invalid(field, "not a 64-digit lowercase hex content hash"))
    }
}

pub fn design_from(field: &str, d: Option<&pb::Design>) -> Result<Design, Status> {
    let d = d.ok_or_else(|| invalid(field, "missing"))?;
    Design::new([d.d1, d.d2, d.d3]).map_err(|e| invalid(field, e))
}

pub fn design_to(d: &Design) -> pb::Design {
    pb::Design {
        d1: d.d1,
        d2: d.d2,
        d3: d.d3,
    }
}

impl TryFrom<&pb::PlannerSettings> for PlannerSettings {
    type Error = Status;
    fn try_from(p: &pb::PlannerSettings) -> Result<Self, Status> {
        let s = PlannerSettings {
            strategy: p
                .strategy
                .parse()
                .map_err(|e| invalid("planner.strategy", e))?,
            random_fraction: p.random_fraction,
            batch_size: p.batch_size,
            walk_length: p.walk_length,
            alpha_ik: p.alpha_ik,
            alpha_null: p.alpha_null,
            damping: p.damping,
            w_rot: p.w_rot,
            w_k: p.w_k,
            edge_resolution: p.edge_resolution,
            max_neighbours: p.max_neighbours,
            tip_contact: p.tip_contact,
            connect_linked_walks: p.connect_linked_walks,
            refresh_origins: p.refresh_origins,
        };
        s.validate().map_err(|e| invalid("planner", e))?;
        Ok(s)
    }
}

impl From<&PlannerSettings> for pb::PlannerSettings {
    fn from(s: &PlannerSettings) -> Self {
        Self {
            strategy: s.strategy.to_string(),
            random_fraction: s.random_fraction,
            batch_size: s.batch_size,
            walk_length: s.walk_length,
            alpha_ik: s.alpha_ik,
            alpha_null: s.alpha_null,
            damping: s.damping,
            w_rot: s.w_rot,
            w_k: s.w_k,
            edge_resolution: s.edge_resolution,
            max_neighbours: s.max_neighbours,
            tip_contact: s.tip_contact,
            connect_linked_walks: s.connect_linked_walks,
            refresh_origins: s.refresh_origins,
        }
    }
}

/// A design-evaluation job as the domain sees it.
#[derive(Clone, Debug, PartialEq)]
pub struct JobSpec {
    pub job_id: String,
    pub run: String,
    pub iteration: u64,
    pub candidate: u64,
    pub anatomy_hash: String,
    pub request: EvalRequest,
    /// The robot the design is evaluated for (the run's).
    pub robot: RobotModel,
}

/// A robot from the contract: absent means the SPEC's; present, both arms are needed and
/// every value is validated.
pub fn robot_from(r: Option<&pb::RobotModel>) -> Result<RobotModel, Status> {
    let Some(r) = r else {
        return Ok(RobotModel::default());
    };
    let arm = |field: &'static str, a: Option<&pb::ArmModel>| {
        let a = a.ok_or_else(|| invalid(field, "missing"))?;
        Ok::<_, Status>(ArmParams {
            outer_curvature_max: a.outer_curvature_max,
            inner_curvature_max: a.inner_curvature_max,
            outer_radius: a.outer_radius,
            inner_radius: a.inner_radius,
            channel: [a.channel_x, a.channel_y],
        })
    };
    let m = RobotModel {
        left: arm("robot.left", r.left.as_ref())?,
        right: arm("robot.right", r.right.as_ref())?,
        insertion_max: r.insertion_max,
    };
    m.validate().map_err(|e| invalid("robot", e))?;
    Ok(m)
}

/// A robot for the contract: the SPEC's is sent as absent (as before robots were settings).
pub fn robot_to(m: &RobotModel) -> Option<pb::RobotModel> {
    let arm = |a: &ArmParams| pb::ArmModel {
        outer_curvature_max: a.outer_curvature_max,
        inner_curvature_max: a.inner_curvature_max,
        outer_radius: a.outer_radius,
        inner_radius: a.inner_radius,
        channel_x: a.channel[0],
        channel_y: a.channel[1],
    };
    (!m.is_default()).then(|| pb::RobotModel {
        left: Some(arm(&m.left)),
        right: Some(arm(&m.right)),
        insertion_max: m.insertion_max,
    })
}

impl TryFrom<pb::Job> for JobSpec {
    type Error = Status;
    fn try_from(j: pb::Job) -> Result<Self, Status> {
        if j.job_id.is_empty() {
            return Err(invalid("job_id", "missing"));
        }
        check_hash("anatomy_hash", &j.anatomy_hash)?;
        let planner = PlannerSettings::try_from(
            j.planner
                .as_ref()
                .ok_or_else(|| invalid("planner", "missing"))?,
        )?;
        let request = EvalRequest {
            design: design_from("design", j.design.as_ref())?,
            budget: j.budget,
            seed: j.seed,
            planner,
            objective: j
                .objective
                .parse::<Objective>()
                .map_err(|e| invalid("objective", e))?,
        };
        request.validate().map_err(|e| invalid("job", e))?;
        let robot = robot_from(j.robot.as_ref())?;
        Ok(Self {
            job_id: j.job_id,
            run: j.run,
            iteration: j.iteration,
            candidate: j.candidate,
            anatomy_hash: j.anatomy_hash,
            request,
            robot,
        })
    }
}

impl From<&JobSpec> for pb::Job {
    fn from(j: &JobSpec) -> Self {
        Self {
            job_id: j.job_id.clone(),
            run: j.run.clone(),
            iteration: j.iteration,
            candidate: j.candidate,
            design: Some(design_to(&j.request.design)),
            anatomy_hash: j.anatomy_hash.clone(),
            budget: j.request.budget,
            seed: j.request.seed,
            planner: Some((&j.request.planner).into()),
            objective: j.request.objective.to_string(),
            robot: robot_to(&j.robot),
        }
    }
}

/// Per-arm scores of a submitted result.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmScores {
    pub rvdsa_sr: f64,
    pub voxel_coverage: f64,
}

/// A result as the coordinator receives it, validated.
#[derive(Clone, Debug, PartialEq)]
pub struct SubmittedResult {
    pub worker_id: String,
    pub job_id: String,
    pub design: Design,
    pub anatomy_hash: String,
    pub budget: u64,
    pub seed: u64,
    pub rvdsa_sr: f64,
    pub voxel_coverage: f64,
    pub left: ArmScores,
    pub right: ArmScores,
    pub elapsed_s: f64,
    pub result_json: String,
}

/// The largest accepted result document.
pub const MAX_RESULT_JSON: usize = 1 << 20;

/// The longest accepted worker or job id (ours are far shorter: a job id is ~80 bytes).
pub const MAX_ID_LEN: usize = 512;

impl TryFrom<pb::SubmitRequest> for SubmittedResult {
    type Error = Status;
    fn try_from(r: pb::SubmitRequest) -> Result<Self, Status> {
        if r.worker_id.is_empty() {
            return Err(invalid("worker_id", "missing"));
        }
        // Both are stored or echoed: bounded, so a broken client cannot bloat the database
        // or the logs.
        if r.worker_id.len() > MAX_ID_LEN {
            return Err(invalid(
                "worker_id",
                format!("longer than {MAX_ID_LEN} bytes"),
            ));
        }
        if r.job_id.is_empty() {
            return Err(invalid("job_id", "missing"));
        }
        if r.job_id.len() > MAX_ID_LEN {
            return Err(invalid("job_id", format!("longer than {MAX_ID_LEN} bytes")));
        }
        check_hash("anatomy_hash", &r.anatomy_hash)?;
        let design = design_from("design", r.design.as_ref())?;
        // `v + 0.0` turns -0.0 into +0.0 (and changes nothing else): SQLite stores a whole
        // REAL as an integer and returns -0.0 as +0.0, so a signed zero would make the
        // stored result differ from the submitted one on one backend only.
        let sr = |f: &str, v: f64| {
            if v.is_finite() && (0.0..=dexopt_common::coverage::MAX_SCORE_SR).contains(&v) {
                Ok(v + 0.0)
            } else {
                Err(invalid(f, format!("{v} is not a solid angle in [0, 4 pi]")))
            }
        };
        let frac = |f: &str, v: f64| {
            if v.is_finite() && (0.0..=1.0).contains(&v) {
                Ok(v + 0.0)
            } else {
                Err(invalid(f, format!("{v} is not a fraction in [0, 1]")))
            }
        };
        let mut left = None;
        let mut right = None;
        for a in &r.arms {
            let arm: Arm = a.arm.parse().map_err(|e| invalid("arms.arm", e))?;
            let s = ArmScores {
                rvdsa_sr: sr("arms.rvdsa_sr", a.rvdsa_sr)?,
                voxel_coverage: frac("arms.voxel_coverage", a.voxel_coverage)?,
            };
            let slot = match arm {
                Arm::Left => &mut left,
                Arm::Right => &mut right,
            };
            if slot.replace(s).is_some() {
                return Err(invalid("arms", format!("{arm} arm given twice")));
            }
        }
        let (Some(left), Some(right)) = (left, right) else {
            return Err(invalid("arms", "need exactly one left and one right arm"));
        };
        let rvdsa_sr = sr("rvdsa_sr", r.rvdsa_sr)?;
        let voxel_coverage = frac("voxel_coverage", r.voxel_coverage)?;
        if (rvdsa_sr - 0.5 * (left.rvdsa_sr + right.rvdsa_sr)).abs() > 1e-9 {
            return Err(invalid("rvdsa_sr", "is not the mean of the arms"));
        }
        if (voxel_coverage - 0.5 * (left.voxel_coverage + right.voxel_coverage)).abs() > 1e-9 {
            return Err(invalid("voxel_coverage", "is not the mean of the arms"));
        }
        if r.budget == 0 {
            return Err(invalid("budget", "must be at least 1"));
        }
        if !r.elapsed_s.is_finite() || r.elapsed_s < 0.0 {
            return Err(invalid("elapsed_s", "must be a non-negative number"));
        }
        if r.result_json.len() > MAX_RESULT_JSON {
            return Err(invalid("result_json", "too large"));
        }
        // Stored for audit and exported parsed (`runs export --results`): one row that is not
        // a JSON object would fail the whole export.
        if !r.result_json.trim_start().starts_with('{') {
            return Err(invalid("result_json", "is not a JSON object"));
        }
        // Postgres text cannot hold NUL (SQLite can): refused here, so both backends store
        // the same rows and a client is told why instead of retrying a storage error.
        for (field, v) in [
            ("worker_id", &r.worker_id),
            ("job_id", &r.job_id),
            ("result_json", &r.result_json),
        ] {
            if v.contains('\0') {
                return Err(invalid(field, "contains a NUL character"));
            }
        }
        // The audit record must describe the row it is stored with: what it says of the job
        // and the scores is the submission's, to the bit (a worker writes both from one
        // evaluation, so anything else is a broken worker).
        let echo: Echo = serde_json::from_str(&r.result_json)
            .map_err(|e| invalid("result_json", format!("is not an evaluation summary: {e}")))?;
        let same = echo.design.map(f64::to_bits) == design.to_array().map(f64::to_bits)
            && echo.anatomy_hash == r.anatomy_hash
            && echo.budget == r.budget
            && echo.seed == r.seed
            && echo.rvdsa_sr == rvdsa_sr
            && echo.voxel_coverage == voxel_coverage;
        if !same {
            return Err(invalid(
                "result_json",
                "does not match the submission's design, anatomy, budget, seed or scores",
            ));
        }
        Ok(Self {
            worker_id: r.worker_id,
            job_id: r.job_id,
            design,
            anatomy_hash: r.anatomy_hash,
            budget: r.budget,
            seed: r.seed,
            rvdsa_sr,
            voxel_coverage,
            left,
            right,
            elapsed_s: r.elapsed_s,
            result_json: r.result_json,
        })
    }
}

/// The submission for an evaluated job.
pub fn submit_request(worker_id: &str, job: &JobSpec, ev: &Evaluation) -> pb::SubmitRequest {
    pb::SubmitRequest {
        worker_id: worker_id.to_string(),
        job_id: job.job_id.clone(),
        design: Some(design_to(&job.request.design)),
        anatomy_hash: job.anatomy_hash.clone(),
        budget: job.request.budget,
        seed: job.request.seed,
        rvdsa_sr: ev.rvdsa_sr,
        voxel_coverage: ev.voxel_coverage,
        arms: ev
            .arms
            .iter()
            .map(|a| pb::ArmScore {
                arm: a.arm.to_string(),
                rvdsa_sr: a.rvdsa_sr,
                rvdsa_area_sr: a.rvdsa_area_sr,
                voxel_coverage: a.voxel_coverage,
                reached_cells: a.reached_cells,
                roadmap_nodes: a.roadmap_nodes,
                start_collides: a.start_collides,
            })
            .collect(),
        elapsed_s: ev.elapsed_s,
        result_json: serde_json::to_string(&Summary::of(ev)).unwrap_or_default(),
    }
}

/// What a submission's `result_json` must repeat of the submission itself.
#[derive(serde::Deserialize)]
struct Echo {
    design: [f64; 3],
    anatomy_hash: String,
    budget: u64,
    seed: u64,
    rvdsa_sr: f64,
    voxel_coverage: f64,
}

/// The smallest `result_json` a submission can carry: the fields it must repeat (for tools
/// and tests that submit without a full evaluation).
pub fn result_echo(r: &pb::SubmitRequest) -> String {
    let d = r.design.as_ref().map_or([0.0; 3], |d| [d.d1, d.d2, d.d3]);
    serde_json::json!({
        "design": d,
        "anatomy_hash": r.anatomy_hash,
        "budget": r.budget,
        "seed": r.seed,
        "rvdsa_sr": r.rvdsa_sr,
        "voxel_coverage": r.voxel_coverage,
    })
    .to_string()
}

/// What of an evaluation is stored for audit: everything but the per-triangle maps.
#[derive(serde::Serialize)]
struct Summary<'a> {
    design: [f64; 3],
    anatomy: &'a str,
    anatomy_hash: &'a str,
    budget: u64,
    seed: u64,
    strategy: &'a str,
    rvdsa_sr: f64,
    voxel_coverage: f64,
    arms: Vec<serde_json::Value>,
    planner: &'a PlannerSettings,
    elapsed_s: f64,
}

impl<'a> Summary<'a> {
    fn of(ev: &'a Evaluation) -> Self {
        Self {
            design: ev.design,
            anatomy: &ev.anatomy,
            anatomy_hash: &ev.anatomy_hash,
            budget: ev.budget,
            seed: ev.seed,
            strategy: &ev.strategy,
            rvdsa_sr: ev.rvdsa_sr,
            voxel_coverage: ev.voxel_coverage,
            arms: ev
                .arms
                .iter()
                .map(|a| {
                    let mut v = serde_json::to_value(a).unwrap_or_default();
                    if let Some(o) = v.as_object_mut() {
                        o.remove("triangle_coverage");
                    }
                    v
                })
                .collect(),
            planner: &ev.planner,
            elapsed_s: ev.elapsed_s,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request() -> pb::SubmitRequest {
        let arm = |name: &str| pb::ArmScore {
            arm: name.into(),
            rvdsa_sr: 0.5,
            voxel_coverage: 0.25,
            ..Default::default()
        };
        let mut r = pb::SubmitRequest {
            worker_id: "w".into(),
            job_id: "j".into(),
            design: Some(pb::Design {
                d1: 20.0,
                d2: 20.0,
                d3: 30.0,
            }),
            anatomy_hash: "0".repeat(64),
            budget: 1,
            seed: 1,
            rvdsa_sr: 0.5,
            voxel_coverage: 0.25,
            arms: vec![arm("left"), arm("right")],
            elapsed_s: 0.0,
            result_json: String::new(),
        };
        r.result_json = result_echo(&r);
        r
    }

    /// The SPEC's robot travels as an absent field (jobs as before); any other round-trips
    /// exactly, and a job's robot with a missing arm or a bad value is `InvalidArgument`.
    #[test]
    fn robots_round_trip_through_the_contract() {
        let spec = RobotModel::default();
        assert!(robot_to(&spec).is_none());
        assert_eq!(robot_from(None).unwrap(), spec);
        let mut m = spec;
        m.right.inner_radius = 0.9;
        m.left.channel = [-3.0, 0.5];
        m.insertion_max = 26.0;
        let wire = robot_to(&m).unwrap();
        assert_eq!(robot_from(Some(&wire)).unwrap(), m);
        let mut no_arm = wire;
        no_arm.left = None;
        let e = robot_from(Some(&no_arm)).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("robot.left"), "{}", e.message());
        for bad in [f64::NAN, -1.0, 11.0] {
            let mut w = wire;
            w.right.as_mut().unwrap().outer_radius = bad;
            let e = robot_from(Some(&w)).unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument);
            assert!(
                e.message().contains("right.outer_radius"),
                "{}",
                e.message()
            );
        }
    }

    #[test]
    fn nul_characters_are_refused_in_stored_strings() {
        assert!(SubmittedResult::try_from(request()).is_ok());
        let cases: [fn(&mut pb::SubmitRequest); 3] = [
            |r| r.worker_id = "w\0".into(),
            |r| r.job_id = "j\0x".into(),
            |r| r.result_json = r.result_json.replacen('{', "{\"a\":\"\0\",", 1),
        ];
        for (case, field) in cases.iter().zip(["worker_id", "job_id", "result_json"]) {
            let mut r = request();
            case(&mut r);
            let e = SubmittedResult::try_from(r).unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument);
            assert!(e.message().contains(field), "{}", e.message());
        }
    }

    /// A signed zero is stored as +0.0: SQLite would return -0.0 as +0.0, so a resubmitted
    /// duplicate would differ from the stored row on one backend only.
    #[test]
    fn submitted_scores_have_no_negative_zero() {
        let mut q = request();
        (q.rvdsa_sr, q.voxel_coverage) = (-0.0, -0.0);
        for a in &mut q.arms {
            (a.rvdsa_sr, a.voxel_coverage) = (-0.0, -0.0);
        }
        q.result_json = result_echo(&q);
        let r = SubmittedResult::try_from(q).unwrap();
        for v in [
            r.rvdsa_sr,
            r.voxel_coverage,
            r.left.rvdsa_sr,
            r.left.voxel_coverage,
            r.right.rvdsa_sr,
            r.right.voxel_coverage,
        ] {
            assert_eq!(v.to_bits(), 0);
        }
    }
}
